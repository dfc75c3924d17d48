//! Bad requests are refused before compute, naming the field, with structured details; auth.

use super::*;

#[tokio::test]
async fn bad_input_gets_invalid_argument_naming_the_field() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let (l, n) = (4usize, 1usize);
    let latent = || Some(pb::predict_request::Start::Latent(tensor(&[l], &[0.1; 4])));
    let cases: Vec<(pb::PredictRequest, &str)> = vec![
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 0,
                ..Default::default()
            },
            "horizon",
        ),
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 5000,
                ..Default::default()
            },
            "horizon",
        ),
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 3,
                ..Default::default()
            },
            "controls",
        ),
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 3,
                controls: Some(tensor(&[4, n], &[0.0; 4])),
                ..Default::default()
            },
            "controls.shape",
        ),
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 2,
                controls: Some(tensor(&[2, n], &[0.0, f32::NAN])),
                ..Default::default()
            },
            "controls",
        ),
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 2,
                controls: Some(tensor(&[2, n], &[0.0, 0.0])),
                frame_selection: 42,
                ..Default::default()
            },
            "frame_selection",
        ),
        (
            pb::PredictRequest {
                start: Some(pb::predict_request::Start::Latent(tensor(
                    &[l + 1],
                    &[0.0; 5],
                ))),
                horizon: 2,
                controls: Some(tensor(&[2, n], &[0.0, 0.0])),
                ..Default::default()
            },
            "latent.shape",
        ),
        (
            pb::PredictRequest {
                horizon: 2,
                ..Default::default()
            },
            "start",
        ),
        // 64 candidates re-encoded at each of 999 steps: far more decoding than a call may ask.
        (
            pb::PredictRequest {
                start: latent(),
                horizon: 1000,
                controls: Some(tensor(&[64, 1000, n], &vec![0.0; 64_000])),
                reencode_every: 1,
                ..Default::default()
            },
            "reencode_every",
        ),
    ];
    for (request, field) in cases {
        let err = client.predict(request).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().starts_with(field),
            "{field}: {}",
            err.message()
        );
    }
    // Undecodable and truncated images.
    let png = cknet::imageio::png_bytes(&image::DynamicImage::ImageRgb8(image::RgbImage::new(
        60, 40,
    )));
    let images = |list: Vec<Vec<u8>>| pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Images(pb::EncodedImages {
                images: list.into_iter().map(bytes::Bytes::from).collect(),
            })),
        }),
        ..Default::default()
    };
    let ok = client
        .encode(images(vec![png.clone(), png.clone()]))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(ok.latent.unwrap().shape, vec![1, 4]);
    let err = client
        .encode(images(vec![png.clone(), png[..png.len() / 2].to_vec()]))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("frames.images[1]"),
        "{}",
        err.message()
    );
    let err = client.encode(images(vec![png.clone()])).await.unwrap_err();
    assert!(
        err.message().contains("c = 2 images per state"),
        "{}",
        err.message()
    );
    let err = client
        .decode(pb::DecodeRequest {
            latent: Some(pb::Tensor {
                shape: vec![2, 4],
                data: bytes::Bytes::from_static(&[0; 7]),
                ..Default::default()
            }),
            format: 0,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert!(
        err.message().starts_with("latent.data"),
        "{}",
        err.message()
    );
    server.shutdown().await;
}

/// Every error carries an ErrorInfo; INVALID_ARGUMENT also a BadRequest naming the field.
#[tokio::test]
async fn errors_carry_structured_details() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let status = client
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Latent(tensor(&[4], &[0.0; 4]))),
            horizon: 0,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    let details = status.get_error_details();
    assert_eq!(details.error_info().unwrap().reason, "INVALID_FIELD");
    let violations = &details.bad_request().unwrap().field_violations;
    assert_eq!(violations.len(), 1);
    assert_eq!(violations[0].field, "horizon");
    assert!(
        status.message().starts_with("horizon: "),
        "{}",
        status.message()
    );
    assert!(details.retry_info().is_none());
    server.shutdown().await;
}

#[tokio::test]
async fn auth_rejects_a_missing_or_wrong_token() {
    let server = start(ServeOptions {
        auth_token: Some("s3cret".into()),
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    let err = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let mut wrong = tonic::Request::new(pb::GetModelInfoRequest::default());
    wrong
        .metadata_mut()
        .insert("authorization", "Bearer nope".parse().unwrap());
    assert_eq!(
        client.get_model_info(wrong).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut right = tonic::Request::new(pb::GetModelInfoRequest::default());
    right
        .metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    assert!(client.get_model_info(right).await.is_ok());
    server.shutdown().await;
}
