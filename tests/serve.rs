//! The daemon over loopback: a random tiny checkpoint, the server in-process on 127.0.0.1:0, the
//! generated tonic client.

mod common;

use cknet::wire;
use common::start;

use candle_core::{Device, Tensor};
use cknet::infer::Inference;
use cknet::model::Cknet;
use cknet::serve::pb;
use cknet::serve::{Limits, ServeOptions};
use std::time::Duration;
use tonic::transport::Channel;
use tonic::Code;
use tonic_types::StatusExt;

fn values(t: &pb::Tensor) -> Vec<f32> {
    wire::dense(t, "reply").unwrap().values
}

fn tensor(shape: &[usize], v: &[f32]) -> pb::Tensor {
    wire::tensor(shape, v)
}

fn ramp(count: usize, scale: f32) -> Vec<f32> {
    (0..count)
        .map(|i| ((i * 37 % 101) as f32 / 101.0) * scale)
        .collect()
}

fn assert_close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * y.abs().max(1.0),
            "element {i}: {x} vs {y}"
        );
    }
}

/// The direct (in-process, candle) answers the server must reproduce.
fn direct_encode(model: &Inference, n: usize, states: &[f32]) -> Vec<f32> {
    let m = &model.config.model;
    let x = Tensor::from_slice(states, (n, m.stack, m.height, m.width), &Device::Cpu).unwrap();
    let z = model
        .net
        .encode_cm(&Cknet::to_channel_major(&x).unwrap())
        .unwrap()
        .mean;
    z.flatten_all().unwrap().to_vec1().unwrap()
}

fn direct_decode(model: &Inference, z: &[f32]) -> Vec<f32> {
    let l = model.latent();
    let t = Tensor::from_slice(z, (z.len() / l, l), &Device::Cpu).unwrap();
    let y = model.net.decode_cm(&t).unwrap().transpose(0, 1).unwrap();
    y.flatten_all().unwrap().to_vec1().unwrap()
}

/// z_{i+1} = A z_i + B u_i in f64, from the served A and B.
fn manual_rollout(
    a: &[f32],
    b: &[f32],
    l: usize,
    n: usize,
    z0: &[f32],
    u: &[f32],
    h: usize,
) -> Vec<f32> {
    let mut out: Vec<f32> = z0.to_vec();
    let mut z: Vec<f64> = z0.iter().map(|&v| v as f64).collect();
    for i in 0..h {
        let next: Vec<f64> = (0..l)
            .map(|r| {
                let az: f64 = (0..l).map(|j| a[r * l + j] as f64 * z[j]).sum();
                let bu: f64 = (0..n)
                    .map(|j| b[r * n + j] as f64 * u[i * n + j] as f64)
                    .sum();
                az + bu
            })
            .collect();
        out.extend(next.iter().map(|&v| v as f32));
        z = next;
    }
    out
}

#[tokio::test]
async fn model_info_health_and_reflection() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let info = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "tiny");
    assert_eq!((info.latent_dim, info.control_dim), (4, 1));
    assert_eq!(info.input_shape, vec![2, 16, 16]);
    assert_eq!(info.limits.unwrap().max_horizon, 1000);
    assert!(info.parameters > 0);

    let channel = Channel::from_shared(format!("http://{}", server.addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "cknet.v1.Cknet".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );

    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter(vec![request]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = reply.message_response else {
        panic!("unexpected reply")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"cknet.v1.Cknet".to_string()), "{names:?}");
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    server.shutdown().await;
}

#[tokio::test]
async fn encode_decode_and_predict_match_the_model() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n) = (model.latent(), model.controls());
    let states = ramp(2 * 2 * 16 * 16, 1.0);
    let enc = client
        .encode(pb::EncodeRequest {
            frames: Some(pb::Frames {
                source: Some(pb::frames::Source::Tensor(tensor(&[2, 2, 16, 16], &states))),
            }),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let z = values(enc.latent.as_ref().unwrap());
    assert_eq!(enc.latent.unwrap().shape, vec![2, l as u32]);
    assert_close(&z, &direct_encode(&model, 2, &states), 1e-5);

    let dec = client
        .decode(pb::DecodeRequest {
            latent: Some(tensor(&[2, l], &z)),
            format: pb::FrameFormat::F32 as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let frames = dec.frames.unwrap().tensor.unwrap();
    assert_eq!(frames.shape, vec![2, 1, 16, 16]);
    assert_close(&values(&frames), &direct_decode(&model, &z), 1e-5);

    // Predict from frames with one control sequence and every 4th frame.
    let h = 12;
    let u = ramp(h * n, 2.0).iter().map(|v| v - 1.0).collect::<Vec<_>>();
    let reply = client
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Frames(pb::Frames {
                source: Some(pb::frames::Source::Tensor(tensor(
                    &[2, 16, 16],
                    &states[..2 * 16 * 16],
                ))),
            })),
            horizon: h as u32,
            controls: Some(tensor(&[h, n], &u)),
            frame_selection: pb::FrameSelection::Every as i32,
            frame_stride: 4,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let lat = values(reply.latents.as_ref().unwrap());
    assert_eq!(
        reply.latents.unwrap().shape,
        vec![1, h as u32 + 1, l as u32]
    );
    let want = manual_rollout(model.system.a(), model.system.b(), l, n, &z[..l], &u, h);
    assert_close(&lat, &want, 1e-4);
    assert_eq!(reply.frame_steps, vec![4, 8, 12]);
    let picked: Vec<f32> = [4, 8, 12]
        .iter()
        .flat_map(|&s| lat[s * l..(s + 1) * l].to_vec())
        .collect();
    let frames = reply.frames.unwrap().tensor.unwrap();
    assert_eq!(frames.shape, vec![1, 3, 1, 16, 16]);
    assert_close(&values(&frames), &direct_decode(&model, &picked), 1e-5);

    // PNG output decodes to 16×16 grayscale images.
    let png = client
        .decode(pb::DecodeRequest {
            latent: Some(tensor(&[l], &z[..l])),
            format: pb::FrameFormat::Png as i32,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner()
        .frames
        .unwrap()
        .png;
    assert_eq!(png.len(), 1);
    let img = image::load_from_memory(&png[0]).unwrap();
    assert_eq!((img.width(), img.height()), (16, 16));
    server.shutdown().await;
}

#[tokio::test]
async fn k_candidates_equal_k_single_calls_and_the_stream_equals_predict() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k) = (model.latent(), model.controls(), 20, 5);
    let z0 = ramp(l, 0.5);
    let controls: Vec<f32> = ramp(k * h * n, 2.0).iter().map(|v| v - 1.0).collect();
    let batch = |controls: pb::Tensor| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(&[l], &z0))),
        horizon: h as u32,
        controls: Some(controls),
        frame_selection: pb::FrameSelection::Last as i32,
        ..Default::default()
    };
    let all = client
        .predict(batch(tensor(&[k, h, n], &controls)))
        .await
        .unwrap()
        .into_inner();
    let all_latents = values(all.latents.as_ref().unwrap());
    let all_frames = values(all.frames.as_ref().unwrap().tensor.as_ref().unwrap());
    let frame_len = 16 * 16;
    for c in 0..k {
        let one = client
            .predict(batch(tensor(
                &[h, n],
                &controls[c * h * n..(c + 1) * h * n],
            )))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(
            values(one.latents.as_ref().unwrap()),
            all_latents[c * (h + 1) * l..(c + 1) * (h + 1) * l]
        );
        assert_close(
            &values(one.frames.unwrap().tensor.as_ref().unwrap()),
            &all_frames[c * frame_len..(c + 1) * frame_len],
            1e-6,
        );
    }
    let mut request = batch(tensor(&[k, h, n], &controls));
    request.chunk_steps = 6;
    let mut stream = client.predict_stream(request).await.unwrap().into_inner();
    let mut per_candidate: Vec<Vec<f32>> = vec![vec![]; k];
    let mut firsts = vec![];
    while let Some(chunk) = stream.message().await.unwrap() {
        firsts.push(chunk.first_step);
        let t = chunk.latents.unwrap();
        let len = t.shape[1] as usize;
        let v = values(&t);
        for (c, acc) in per_candidate.iter_mut().enumerate() {
            acc.extend_from_slice(&v[c * len * l..(c + 1) * len * l]);
        }
    }
    assert_eq!(firsts, vec![0, 6, 12, 18]);
    assert_eq!(per_candidate.concat(), all_latents);
    server.shutdown().await;
}

#[tokio::test]
async fn f16_latents_halve_the_reply_and_round_the_f32_ones() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k) = (model.latent(), model.controls(), 30, 8);
    let request = |dtype: pb::Dtype| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(
            &[l],
            &ramp(l, 0.5),
        ))),
        horizon: h as u32,
        controls: Some(tensor(&[k, h, n], &ramp(k * h * n, 1.0))),
        latent_dtype: dtype as i32,
        ..Default::default()
    };
    let f32_reply = client
        .predict(request(pb::Dtype::Unspecified))
        .await
        .unwrap()
        .into_inner();
    let f16_reply = client
        .predict(request(pb::Dtype::F16))
        .await
        .unwrap()
        .into_inner();
    let (wide, narrow) = (f32_reply.latents.unwrap(), f16_reply.latents.unwrap());
    assert_eq!(wide.dtype, pb::Dtype::F32 as i32);
    assert_eq!(narrow.dtype, pb::Dtype::F16 as i32);
    assert_eq!(narrow.shape, wide.shape);
    assert_eq!(narrow.data.len() * 2, wide.data.len());
    for (a, b) in values(&wide).iter().zip(values(&narrow)) {
        assert_eq!(
            b,
            half::f16::from_f32(*a).to_f32(),
            "f16 is the f32 value rounded"
        );
    }
    // The stream's chunks come in the same dtype.
    let mut stream = client
        .predict_stream(request(pb::Dtype::F16))
        .await
        .unwrap()
        .into_inner();
    while let Some(chunk) = stream.message().await.unwrap() {
        assert_eq!(chunk.latents.unwrap().dtype, pb::Dtype::F16 as i32);
    }
    let err = client.predict(request(pb::Dtype::U8)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("latent_dtype"),
        "{}",
        err.message()
    );
    server.shutdown().await;
}

#[tokio::test]
async fn latent_selection_returns_all_the_last_or_no_latents() {
    // A model with a read-out, so that the reply's read-outs can be compared.
    let server = common::start_model(common::plannable_model(), ServeOptions::default()).await;
    let client = server.client().await;
    let model = server.model.clone();
    let (l, n, h, k) = (model.latent(), model.controls(), 30, 5);
    let request = |selection: pb::LatentSelection| pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(
            &[l],
            &ramp(l, 0.5),
        ))),
        horizon: h as u32,
        controls: Some(tensor(&[k, h, n], &ramp(k * h * n, 1.0))),
        latent_selection: selection as i32,
        readouts: true,
        ..Default::default()
    };
    let predict = |req: pb::PredictRequest| {
        let mut client = client.clone();
        async move { client.predict(req).await.map(|r| r.into_inner()) }
    };
    let all = predict(request(pb::LatentSelection::Unspecified))
        .await
        .unwrap();
    let all_latents = all.latents.as_ref().unwrap();
    assert_eq!(all_latents.shape, [k as u32, h as u32 + 1, l as u32]);
    assert_eq!(
        predict(request(pb::LatentSelection::All))
            .await
            .unwrap()
            .latents,
        all.latents,
        "ALL is the default"
    );
    let last = predict(request(pb::LatentSelection::Last)).await.unwrap();
    let last_latents = last.latents.as_ref().unwrap();
    assert_eq!(last_latents.shape, [k as u32, 1, l as u32]);
    let every = values(all_latents);
    let want: Vec<f32> = every
        .chunks_exact((h + 1) * l)
        .flat_map(|t| t[h * l..].to_vec())
        .collect();
    // LAST and NONE come from the condensed form (`Inference::condensed`; no trajectory
    // is rolled out): the same values as ALL's up to rounding.
    assert_close(&values(last_latents), &want, 1e-5);
    let mut without_readouts = request(pb::LatentSelection::Last);
    without_readouts.readouts = false;
    let without_readouts = predict(without_readouts).await.unwrap();
    assert_eq!(without_readouts.readouts, None);
    assert_eq!(without_readouts.latents, last.latents);
    let mut nothing = request(pb::LatentSelection::None);
    nothing.readouts = false;
    let nothing = predict(nothing).await.unwrap();
    assert_eq!((nothing.latents, nothing.readouts), (None, None));
    let none = predict(request(pb::LatentSelection::None)).await.unwrap();
    assert_eq!(none.latents, None);
    // The read-outs still follow every step.
    let readouts = all.readouts.as_ref().expect("the model has a read-out");
    assert_eq!(readouts.shape, [k as u32, h as u32 + 1, 2]);
    for reply in [&none, &last] {
        let got = reply.readouts.as_ref().unwrap();
        assert_eq!(got.shape, readouts.shape);
        assert_close(&values(got), &values(readouts), 1e-5);
    }
    let err = client
        .clone()
        .predict_stream(request(pb::LatentSelection::Last))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("latent_selection"),
        "{}",
        err.message()
    );
    let mut bad = request(pb::LatentSelection::All);
    bad.latent_selection = 9;
    let err = predict(bad).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("latent_selection"),
        "{}",
        err.message()
    );
    server.shutdown().await;
}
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

/// A Decode big enough to keep a compute thread busy for a while.
fn slow_decode() -> pb::DecodeRequest {
    pb::DecodeRequest {
        latent: Some(tensor(&[256, 4], &ramp(256 * 4, 1.0))),
        format: 0,
        ..Default::default()
    }
}

#[tokio::test]
async fn over_the_queue_limit_the_server_sheds_load() {
    let server = start(ServeOptions {
        workers: 1,
        limits: Limits {
            queue: 1,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let client = server.client().await;
    let calls: Vec<_> = (0..12)
        .map(|_| {
            let mut c = client.clone();
            tokio::spawn(async move { c.decode(slow_decode()).await.map(|_| ()) })
        })
        .collect();
    let mut shed = 0;
    let mut ok = 0;
    for call in calls {
        match call.await.unwrap() {
            Ok(()) => ok += 1,
            Err(e) if e.code() == Code::ResourceExhausted => shed += 1,
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    assert!(ok >= 1 && shed >= 1, "ok {ok}, shed {shed}");
    server.shutdown().await;
}

#[tokio::test]
async fn shutdown_drains_an_in_flight_call() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let call = tokio::spawn(async move { client.decode(slow_decode()).await });
    tokio::time::sleep(Duration::from_millis(5)).await;
    server.shutdown().await;
    let reply = call.await.unwrap();
    assert!(reply.is_ok(), "{reply:?}");
}

#[tokio::test]
async fn system_matrices_eigenvalues_and_controllability_match_the_analysis() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let model = server.model.clone();
    let m = client
        .get_system_matrices(pb::GetSystemMatricesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(values(m.a.as_ref().unwrap()), model.system.a());
    assert_eq!(values(m.b.as_ref().unwrap()), model.system.b());
    assert_eq!(m.a.unwrap().shape, vec![4, 4]);
    assert_eq!(m.dt, model.config.model.dt);

    let e = client
        .get_eigenvalues(pb::GetEigenvaluesRequest {
            eigenvectors: true,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let want = cknet::analysis::eigenvalues(&model.facts.a, model.config.model.dt).unwrap();
    assert_eq!(e.eigenvalues.len(), want.len());
    for (got, want) in e.eigenvalues.iter().zip(&want) {
        assert_eq!(
            (got.re, got.im, got.magnitude),
            (want.re, want.im, want.magnitude)
        );
        assert_eq!(got.eigenvector_re.len(), 4);
        // A v = λ v for the returned eigenvector.
        let (vr, vi) = (&got.eigenvector_re, &got.eigenvector_im);
        for r in 0..4 {
            let (mut re, mut im) = (0.0, 0.0);
            for j in 0..4 {
                re += model.facts.a[(r, j)] * vr[j];
                im += model.facts.a[(r, j)] * vi[j];
            }
            assert!((re - (got.re * vr[r] - got.im * vi[r])).abs() < 1e-6);
            assert!((im - (got.re * vi[r] + got.im * vr[r])).abs() < 1e-6);
        }
    }
    let magnitudes: Vec<f64> = e.eigenvalues.iter().map(|v| v.magnitude).collect();
    assert!(
        magnitudes.windows(2).all(|p| p[0] >= p[1]),
        "sorted by magnitude"
    );
    let plain = client
        .get_eigenvalues(pb::GetEigenvaluesRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert!(plain.eigenvalues[0].eigenvector_re.is_empty());

    let c = client
        .get_controllability(pb::GetControllabilityRequest::default())
        .await
        .unwrap()
        .into_inner();
    let want = cknet::analysis::controllability(
        &model.facts.a,
        &model.facts.b,
        model.config.train.rank_tolerance,
    )
    .unwrap();
    assert_eq!((c.dim, c.kalman_rank), (4, want.kalman_rank as u32));
    assert_eq!(c.controllable, want.pbh_controllable);
    assert_eq!(c.pbh.len(), 4);
    assert_eq!(c.singular_values, want.singular_values);
    server.shutdown().await;
}

#[tokio::test]
async fn a_cancelled_stream_frees_the_compute_thread() {
    // One compute thread: if the abandoned stream kept computing, the next call would wait for it.
    let server = start(ServeOptions {
        workers: 1,
        limits: Limits {
            max_batch: 20_000,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    let (h, k) = (1000, 256);
    let request = pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(&[4], &[0.1; 4]))),
        horizon: h as u32,
        controls: Some(tensor(&[k, h, 1], &vec![0.0; k * h])),
        frame_selection: pb::FrameSelection::Every as i32,
        frame_stride: 1,
        chunk_steps: 1,
        ..Default::default()
    };
    let mut stream = client.predict_stream(request).await.unwrap().into_inner();
    assert!(stream.message().await.unwrap().is_some());
    drop(stream);
    // 256 000 frames would keep the single thread busy for seconds; the next call must not wait for them.
    let started = std::time::Instant::now();
    let reply = tokio::time::timeout(
        Duration::from_secs(5),
        client.decode(pb::DecodeRequest {
            latent: Some(tensor(&[4], &[0.0; 4])),
            format: 0,
            ..Default::default()
        }),
    )
    .await
    .expect("the compute thread is still busy with the cancelled stream");
    assert!(reply.is_ok(), "{reply:?}");
    assert!(
        started.elapsed() < Duration::from_secs(1),
        "{:?}",
        started.elapsed()
    );
    server.shutdown().await;
}

/// The tiny model with a read-out y = (z₀ + z₁, z₂) and stable dynamics, for Plan.

#[tokio::test]
async fn plan_answers_lqr_and_cem_and_names_bad_fields() {
    let server = common::start_model(common::plannable_model(), ServeOptions::default()).await;
    let mut client = server.client().await;
    let info = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.readout.unwrap().names, vec!["position", "velocity"]);
    let request = |method: pb::PlanMethod| pb::PlanRequest {
        start: Some(pb::plan_request::Start::Latent(tensor(
            &[4],
            &[0.1, 0.0, 0.0, 0.0],
        ))),
        goal: Some(pb::Goal {
            target: vec![1.0, 0.0],
            cost: String::new(),
            linear: vec![],
        }),
        q: vec![1.0, 0.1],
        r: 0.1,
        u_min: Some(-0.5),
        u_max: Some(0.5),
        horizon: 8,
        method: method as i32,
        ..Default::default()
    };
    for method in [pb::PlanMethod::Lqr, pb::PlanMethod::Cem] {
        let reply = client.plan(request(method)).await.unwrap().into_inner();
        let controls = reply.controls.unwrap();
        assert_eq!(controls.shape, vec![8, 1]);
        assert!(values(&controls).iter().all(|u| (-0.5..=0.5).contains(u)));
        assert_eq!(reply.readouts.unwrap().shape, vec![9, 2]);
        let gain = reply.gain.unwrap();
        assert_eq!(gain.shape, vec![1, 4]);
        assert!(reply.cost.is_finite());
        // The gain is the planner's own K, row-major.
        let task = cknet::control::Task {
            goal: cknet::goal::Goal {
                target: vec![1.0, 0.0],
                q: vec![1.0, 0.1],
                linear: vec![],
                r: 0.1,
            },
            u_min: vec![-0.5],
            u_max: vec![0.5],
            horizon: 8,
        };
        let local =
            cknet::control::Planner::new(server.model.clone(), task, cknet::control::Method::Lqr)
                .unwrap();
        let k = &local.regulator().unwrap().k;
        let want: Vec<f32> = (0..4).map(|j| k[(0, j)] as f32).collect();
        assert_eq!(values(&gain), want);
    }
    // Encode and Predict carry the read-out too.
    let predict = pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(tensor(
            &[4],
            &[1.0, 2.0, 3.0, 0.0],
        ))),
        horizon: 2,
        controls: Some(tensor(&[2, 1], &[0.0, 0.0])),
        ..Default::default()
    };
    let p = client
        .predict(pb::PredictRequest {
            readouts: true,
            ..predict.clone()
        })
        .await
        .unwrap()
        .into_inner();
    let y = p.readouts.unwrap();
    assert_eq!(y.shape, vec![1, 3, 2]);
    assert_eq!(&values(&y)[..2], &[3.0, 3.0]);
    // Unasked, Predict spends nothing on them.
    let plain = client.predict(predict).await.unwrap().into_inner();
    assert!(plain.readouts.is_none());

    let bad = |mutate: fn(&mut pb::PlanRequest)| {
        let mut r = request(pb::PlanMethod::Lqr);
        mutate(&mut r);
        r
    };
    let cases: Vec<(pb::PlanRequest, &str)> = vec![
        (
            bad(|r| r.goal.as_mut().unwrap().target[0] = f64::NAN),
            "goal.target",
        ),
        (
            bad(|r| r.goal.as_mut().unwrap().target.push(1.0)),
            "goal.target",
        ),
        (bad(|r| r.q[1] = -1.0), "weights.q"),
        (bad(|r| r.r = f64::NAN), "weights.r"),
        (bad(|r| r.u_max = Some(-1.0)), "bounds"),
        (bad(|r| r.horizon = 0), "horizon"),
        (bad(|r| r.goal = None), "goal"),
        (
            bad(|r| r.goal.as_mut().unwrap().cost = "mountaincar-energy".into()),
            "goal.cost",
        ),
        (
            bad(|r| {
                let goal = r.goal.as_mut().unwrap();
                goal.target.clear();
                goal.cost = "nope".into();
            }),
            "goal.cost",
        ),
        (bad(|r| r.method = 9), "method"),
        (
            bad(|r| r.warm_start = Some(wire::tensor(&[3, 1], &[0.0; 3]))),
            "warm_start.shape",
        ),
    ];
    for (req, field) in cases {
        let status = client.plan(req).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
        assert!(
            status.message().starts_with(field),
            "{field}: {}",
            status.message()
        );
    }
    server.shutdown().await;

    // A model without a read-out cannot plan.
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let status = client.plan(request(pb::PlanMethod::Lqr)).await.unwrap_err();
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    server.shutdown().await;
}

#[tokio::test]
async fn raw_rgb_frames_encode_as_their_png_images_do() {
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let frames: Vec<image::RgbImage> = (0..2)
        .map(|k| {
            image::RgbImage::from_fn(60, 40, |x, y| {
                let dark = (x as i32 - 20 - 5 * k).abs() < 4 && (y as i32 - 25).abs() < 3;
                image::Rgb(if dark { [10, 10, 10] } else { [250, 250, 250] })
            })
        })
        .collect();
    let frames_request = |source| pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(source),
        }),
        ..Default::default()
    };
    let pngs = frames
        .iter()
        .map(|f| {
            bytes::Bytes::from(cknet::imageio::png_bytes(&image::DynamicImage::ImageRgb8(
                f.clone(),
            )))
        })
        .collect();
    let from_png = client
        .encode(frames_request(pb::frames::Source::Images(
            pb::EncodedImages { images: pngs },
        )))
        .await
        .unwrap()
        .into_inner();
    let raw: Vec<u8> = frames.iter().flat_map(|f| f.as_raw().clone()).collect();
    let rgb = pb::Tensor {
        shape: vec![2, 40, 60, 3],
        dtype: pb::Dtype::U8 as i32,
        data: raw.into(),
        values: vec![],
    };
    let from_rgb = client
        .encode(frames_request(pb::frames::Source::Rgb(rgb.clone())))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        values(from_rgb.latent.as_ref().unwrap()),
        values(from_png.latent.as_ref().unwrap())
    );
    // Wrong shape, dtype and length are named.
    let mut bad = rgb.clone();
    bad.shape = vec![2, 40, 60, 4];
    let mut f32_data = rgb.clone();
    f32_data.dtype = pb::Dtype::F32 as i32;
    let mut short = rgb.clone();
    short.data = short.data.slice(1..);
    let mut odd = rgb;
    odd.shape = vec![1, 40, 60, 3];
    odd.data = odd.data.slice(..40 * 60 * 3);
    for (t, field) in [
        (bad, "frames.rgb.shape"),
        (f32_data, "frames.rgb.dtype"),
        (short, "frames.rgb.data"),
        (odd, "frames.rgb.shape"),
    ] {
        let err = client
            .encode(frames_request(pb::frames::Source::Rgb(t)))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{field}: {err:?}");
        assert!(
            err.message().starts_with(field),
            "{field}: {}",
            err.message()
        );
    }
    server.shutdown().await;
}

/// The `k`-th frame of a Control session on the tiny model: a ramp that moves with `k`.

#[tokio::test]
async fn a_control_session_answers_each_frame_and_a_quiet_one_is_closed() {
    let server = common::start_model(
        common::plannable_model(),
        ServeOptions {
            limits: Limits {
                control_idle: Duration::from_millis(300),
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .await;
    let mut client = server.client().await;
    let setup = common::control_setup(pb::PlanMethod::Cem);
    let first = pb::Observation {
        setup: Some(setup.clone()),
        frame: None,
    };
    let (tx, mut actions) = common::open_control(&mut client, first).await;
    for k in 0..3 {
        tx.send(common::control_frame(k)).await.unwrap();
        let action = actions.message().await.unwrap().unwrap();
        assert_eq!(action.step, k as u64);
        let u = values(action.control.as_ref().unwrap());
        assert_eq!(u.len(), 1);
        assert!((-1.0..=1.0).contains(&u[0]));
        assert_eq!(action.readouts.unwrap().shape, vec![6, 2]);
    }
    // Silence: the server closes the session.
    let started = std::time::Instant::now();
    let status = actions.message().await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(started.elapsed() < Duration::from_secs(5));
    drop(tx);

    // A bad setup is refused naming the field.
    let mut bad = setup;
    bad.goal.as_mut().unwrap().target[1] = f64::NAN;
    let stream = tokio_stream::iter(vec![pb::Observation {
        setup: Some(bad),
        frame: None,
    }]);
    let status = client
        .control(stream)
        .await
        .unwrap()
        .into_inner()
        .message()
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("goal.target"),
        "{}",
        status.message()
    );
    server.shutdown().await;
}

#[tokio::test]
async fn metrics_count_calls_by_method_and_status() {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let metrics_addr = listener.local_addr().unwrap();
    let server = start(ServeOptions {
        metrics_listener: Some(std::sync::Arc::new(listener)),
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    let frames = wire::tensor(&[3, 2, 16, 16], &vec![0.5; 3 * 2 * 16 * 16]);
    for _ in 0..2 {
        client
            .encode(pb::EncodeRequest {
                frames: Some(pb::Frames {
                    source: Some(pb::frames::Source::Tensor(frames.clone())),
                }),
                ..Default::default()
            })
            .await
            .unwrap();
    }
    let bad = client
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Latent(tensor(&[4], &[0.0; 4]))),
            horizon: 0,
            ..Default::default()
        })
        .await;
    assert!(bad.is_err());
    client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap();

    let (status, text) = common::http_get(metrics_addr, "/metrics").await;
    assert!(status.contains("200"), "{status}");
    let requests = |method: &str, code: &str| {
        common::sample(
            &text,
            "cknet_requests_total",
            &[&format!("method=\"{method}\""), &format!("code=\"{code}\"")],
        )
    };
    assert_eq!(requests("Encode", "OK"), Some(2.0), "{text}");
    assert_eq!(requests("Predict", "INVALID_ARGUMENT"), Some(1.0));
    assert_eq!(requests("Predict", "OK"), None);
    let encode = ["method=\"Encode\""];
    assert_eq!(
        common::sample(&text, "cknet_request_duration_seconds_count", &encode),
        Some(2.0)
    );
    assert_eq!(
        common::sample(&text, "cknet_compute_seconds_count", &encode),
        Some(2.0)
    );
    assert!(common::sample(&text, "cknet_compute_seconds_sum", &encode).unwrap() > 0.0);
    assert_eq!(
        common::sample(&text, "cknet_in_flight_requests", &encode),
        Some(0.0)
    );
    // A call answered without the pool has no pool times.
    assert_eq!(requests("GetModelInfo", "OK"), Some(1.0));
    let info = ["method=\"GetModelInfo\""];
    assert_eq!(
        common::sample(&text, "cknet_compute_seconds_count", &info),
        None
    );
    for lane in ["lane=\"fast\"", "lane=\"images\""] {
        assert_eq!(
            common::sample(&text, "cknet_pool_jobs", &[lane]),
            Some(0.0),
            "{text}"
        );
    }
    assert!(
        common::sample(&text, "cknet_pool_mean_job_seconds", &["lane=\"fast\""]).unwrap() > 0.0
    );
    assert_eq!(
        common::sample(
            &text,
            "cknet_model_info",
            &["name=\"tiny\"", "latent=\"4\""]
        ),
        Some(1.0),
        "{text}"
    );
    let (status, _) = common::http_get(metrics_addr, "/other").await;
    assert!(status.contains("404"), "{status}");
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

/// A frame the pool sheds does not end the session: it is answered with the previous plan's next
/// control, marked stale, and the session goes on planning once the pool has room again.
#[tokio::test]
async fn shed_calls_say_when_to_retry_and_a_control_session_outlives_shed_frames() {
    let server = common::start_model(
        common::plannable_model(),
        ServeOptions {
            workers: 1,
            limits: Limits {
                // Any job behind a running one is shed.
                max_queue_wait: Duration::from_micros(1),
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .await;
    let mut client = server.client().await;
    let first = pb::Observation {
        setup: Some(common::control_setup(pb::PlanMethod::Lqr)),
        frame: Some(common::control_frame(0).frame.unwrap()),
    };
    let (tx, mut actions) = common::open_control(&mut client, first).await;
    let first = actions.message().await.unwrap().unwrap();
    assert!(!first.stale);

    // Keep the only compute thread busy decoding large images.
    let mut loader = server.client().await;
    let busy = tokio::spawn(async move {
        for _ in 0..4 {
            let _ = loader
                .encode(common::images_request(vec![common::big_png(); 2]))
                .await;
        }
    });
    let (mut stale, mut step, mut shed_calls) = (0, 1, 0);
    let small = pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Tensor(tensor(
                &[2, 16, 16],
                &ramp(512, 0.0),
            ))),
        }),
        ..Default::default()
    };
    while !busy.is_finished() {
        // A unary call shed meanwhile says why, and when to retry (AIP-193 details).
        if let Err(status) = client.encode(small.clone()).await {
            assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
            let details = status.get_error_details();
            let info = details.error_info().expect("ErrorInfo");
            assert_eq!(
                (info.reason.as_str(), info.domain.as_str()),
                ("OVERLOADED", "cknet.v1")
            );
            let retry = details.retry_info().expect("RetryInfo").retry_delay;
            assert!(
                retry.is_some_and(|d| d >= Duration::from_millis(10)),
                "{retry:?}"
            );
            shed_calls += 1;
        }
        tx.send(common::control_frame(step)).await.unwrap();
        let action = actions.message().await.unwrap().unwrap();
        assert_eq!(action.step, step as u64);
        if action.stale {
            stale += 1;
            assert!(action.readouts.is_none() && action.cost.is_nan());
            assert_eq!(values(action.control.as_ref().unwrap()).len(), 1);
        }
        step += 1;
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(stale > 0, "no frame was shed in {step} steps");
    assert!(shed_calls > 0, "no Encode call was shed");
    // With the pool free again the session plans as before, from every frame it was sent.
    tx.send(common::control_frame(step)).await.unwrap();
    let action = actions.message().await.unwrap().unwrap();
    assert!(!action.stale && action.readouts.is_some());
    assert_eq!(action.step, step as u64);
    drop(tx);
    server.shutdown().await;
}

#[tokio::test]
async fn calls_carry_a_request_id_and_their_queue_and_compute_times() {
    let server = start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let frames = wire::tensor(&[3, 2, 16, 16], &vec![0.5; 3 * 2 * 16 * 16]);
    let mut req = tonic::Request::new(pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Tensor(frames)),
        }),
        ..Default::default()
    });
    req.metadata_mut()
        .insert("x-request-id", "controller-7".parse().unwrap());
    let reply = client.encode(req).await.unwrap();
    let md = reply.metadata();
    assert_eq!(md.get("x-request-id").unwrap(), "controller-7");
    let micros = |key: &str| -> u64 { md.get(key).unwrap().to_str().unwrap().parse().unwrap() };
    assert!(
        micros("cknet-compute-us") > 0,
        "an Encode computes on the pool"
    );
    // Present and a number (it may be 0 on an idle pool).
    let _queue = micros("cknet-queue-us");
    // Without one, the daemon makes an id, different per call.
    let ids: Vec<String> = model_info_ids(&mut client).await;
    assert!(!ids[0].is_empty() && ids[0] != ids[1], "{ids:?}");
    // Errors carry it too.
    let mut bad = tonic::Request::new(pb::EncodeRequest {
        frames: None,
        ..Default::default()
    });
    bad.metadata_mut()
        .insert("x-request-id", "bad-1".parse().unwrap());
    let status = client.encode(bad).await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert_eq!(status.metadata().get("x-request-id").unwrap(), "bad-1");
    server.shutdown().await;
}

async fn model_info_ids(
    client: &mut cknet::serve::pb::cknet_client::CknetClient<tonic::transport::Channel>,
) -> Vec<String> {
    let mut ids = Vec::new();
    for _ in 0..2 {
        let reply = client
            .get_model_info(pb::GetModelInfoRequest::default())
            .await
            .unwrap();
        ids.push(
            reply
                .metadata()
                .get("x-request-id")
                .unwrap()
                .to_str()
                .unwrap()
                .to_string(),
        );
    }
    ids
}

/// `cknet bench serve` on an Encode case: the served call, what of it the daemon's pool reported
/// (parsed from the reply's metadata; the line is missing if that stops working), the same encode in
/// process back to back and beside floor calls, and both at a controller's rate.
#[test]
fn bench_serve_times_an_encode_with_the_daemons_own_times_and_at_a_controllers_rate() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    common::fresh_checkpoint(cknet::config::Preset::Tiny.config(), 5)
        .save(&path)
        .unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
        .args([
            "bench",
            "serve",
            "--calls",
            "12",
            "--only",
            "as u8 pixels",
            "--model",
        ])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    // The figure after `key` on the line that contains `line`.
    let figure = |line: &str, key: &str| -> f64 {
        let l = stdout
            .lines()
            .find(|l| l.contains(line))
            .unwrap_or_else(|| panic!("no line with {line:?} in:\n{stdout}"));
        let rest = &l[l.find(key).unwrap_or_else(|| panic!("no {key:?} in {l:?}")) + key.len()..];
        rest.split_whitespace().next().unwrap().parse().unwrap()
    };
    let served = figure("Encode of one state as u8 pixels: p50", "p50 ");
    let compute = figure("on the daemon's compute pool", "compute p50 ");
    // The daemon's times are within the call's: p50s of parts of each call stay below its p50.
    let queue = figure("on the daemon's compute pool", "queue p50 ");
    assert!(
        compute > 0.0 && queue + compute < served,
        "queue {queue} and compute {compute} of {served} us"
    );
    for line in [
        "the same in process, back to back: p50",
        "the same in process, each beside a floor call: p50",
        "Encode of one state, one call per 20 ms (a controller at 50 Hz): p50",
        "the same in process, one call per 20 ms (a controller at 50 Hz): p50",
    ] {
        assert!(figure(line, "p50 ") > 0.0, "{line}");
    }
    assert!(
        !stdout.contains("K=64"),
        "--only ran other cases:\n{stdout}"
    );
}
