//! Regressions of the hardening findings fixed so far: a deadline header that overflows, non-finite
//! checkpoints, image decoding off the async runtime, replies that cannot fit the message limit.

mod common;

use cknet::checkpoint::Checkpoint;
use cknet::serve::pb;
use cknet::serve::ServeOptions;
use cknet::wire;
use std::time::{Duration, Instant};
use tonic::Code;

#[tokio::test]
async fn a_grpc_timeout_too_large_to_represent_means_no_deadline() {
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    for raw in [
        "18446744073709551615S",
        "9223372036854775807S",
        "2562047788015216H",
    ] {
        let mut req = tonic::Request::new(pb::DecodeRequest {
            latent: Some(wire::tensor(&[4], &[0.1; 4])),
            format: 0,
            ..Default::default()
        });
        req.metadata_mut()
            .insert("grpc-timeout", raw.parse().unwrap());
        let reply = client.decode(req).await;
        assert!(reply.is_ok(), "{raw}: {:?}", reply.err());
    }
    server.shutdown().await;
}

#[test]
fn non_finite_weights_are_refused_at_load_naming_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    for (name, value) in [
        ("koopman.A", f32::NAN),
        ("decoder.deconv0.weight", f32::INFINITY),
    ] {
        let mut ckpt = Checkpoint::fresh(cknet::config::Preset::Tiny.config(), 1).unwrap();
        let t = &ckpt.tensors[name];
        let mut v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        v[1] = value;
        let bad = candle_core::Tensor::from_vec(v, t.dims(), &candle_core::Device::Cpu).unwrap();
        ckpt.tensors.insert(name.to_string(), bad);
        let path = dir.path().join("bad.safetensors");
        ckpt.save(&path).unwrap();
        let started = Instant::now();
        let err = cknet::infer::Inference::load(&path)
            .err()
            .unwrap()
            .to_string();
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "took {:?}",
            started.elapsed()
        );
        assert!(err.contains(name) && err.contains("element 1"), "{err}");
    }
}

#[tokio::test]
async fn health_answers_while_images_are_decoded() {
    // Encode calls with large PNGs keep both compute threads busy decoding; before, that work ran on
    // the async runtime and stalled every other call, health included.
    let server = common::start(ServeOptions::default()).await;
    let png = common::big_png();
    let mut calls = Vec::new();
    for _ in 0..4 {
        let mut client = server.client().await;
        let images = vec![png.clone(); 2 * 4];
        calls.push(tokio::spawn(async move {
            client.encode(common::images_request(images)).await
        }));
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut health = server.health().await;
    let mut worst = Duration::ZERO;
    for _ in 0..10 {
        let started = Instant::now();
        health
            .check(tonic_health::pb::HealthCheckRequest::default())
            .await
            .unwrap();
        worst = worst.max(started.elapsed());
    }
    let still_running = calls.iter().filter(|c| !c.is_finished()).count();
    for c in calls {
        let _ = c.await.unwrap();
    }
    assert!(
        still_running > 0,
        "the image work finished before health was asked"
    );
    assert!(
        worst < Duration::from_millis(100),
        "health took {worst:?} under image load"
    );
    server.shutdown().await;
}

#[tokio::test]
async fn a_reply_too_large_for_the_message_limit_is_refused_before_compute() {
    // The request (4 MB of controls) fits an 8 MiB limit; its reply (16 MB of latents) would not.
    let server = common::start(ServeOptions {
        limits: cknet::serve::Limits {
            max_message_bytes: 8 << 20,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    let (k, h) = (1024, 1000);
    let started = Instant::now();
    let status = client
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Latent(wire::tensor(
                &[4],
                &[0.1; 4],
            ))),
            horizon: h,
            controls: Some(wire::tensor(
                &[k, h as usize, 1],
                &vec![0.0; k * h as usize],
            )),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("horizon"),
        "{}",
        status.message()
    );
    assert!(status.message().contains("MiB"), "{}", status.message());
    assert!(started.elapsed() < Duration::from_secs(2));
    server.shutdown().await;
}

#[tokio::test]
async fn the_bearer_scheme_is_case_insensitive() {
    let server = common::start(ServeOptions {
        auth_token: Some("s3cret".into()),
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    for (value, ok) in [
        ("Bearer s3cret", true),
        ("bearer s3cret", true),
        ("BEARER  s3cret", true),
        ("Bearer wrong", false),
        ("Basic s3cret", false),
        ("Bearer", false),
    ] {
        let mut req = tonic::Request::new(pb::GetModelInfoRequest::default());
        req.metadata_mut()
            .insert("authorization", value.parse().unwrap());
        let reply = client.get_model_info(req).await;
        match reply {
            Ok(_) => assert!(ok, "{value} was accepted"),
            Err(status) => {
                assert!(!ok, "{value}: {status:?}");
                assert_eq!(status.code(), Code::Unauthenticated);
            }
        }
    }
    server.shutdown().await;
}

#[tokio::test]
async fn truncated_jpegs_and_overflowing_latents_are_invalid_arguments() {
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(60, 40, |x, _| {
        image::Rgb([(x * 4) as u8, 200, 30])
    }));
    let mut jpeg = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut jpeg),
        image::ImageFormat::Jpeg,
    )
    .unwrap();
    let encode = |images: Vec<Vec<u8>>| pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Images(pb::EncodedImages {
                images: images.into_iter().map(bytes::Bytes::from).collect(),
            })),
        }),
        ..Default::default()
    };
    client
        .encode(encode(vec![jpeg.clone(), jpeg.clone()]))
        .await
        .unwrap();
    let cut = jpeg[..jpeg.len() * 2 / 3].to_vec();
    let status = client
        .encode(encode(vec![jpeg.clone(), cut]))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("frames.images[1]"),
        "{}",
        status.message()
    );
    assert!(
        status.message().contains("truncated"),
        "{}",
        status.message()
    );

    server.shutdown().await;

    // A growing mode (|λ| = 2) from a large but finite start leaves f32's range within 50 steps.
    let mut model = std::sync::Arc::try_unwrap(common::tiny_model())
        .ok()
        .unwrap();
    let b = model.system.b().to_vec();
    model.system = cknet::model::koopman::LatentSystem::new(
        (0..16)
            .map(|i| if i % 5 == 0 { 2.0 } else { 0.0 })
            .collect(),
        b,
        4,
        1,
    );
    let server = common::start_model(std::sync::Arc::new(model), ServeOptions::default()).await;
    let mut client = server.client().await;
    let status = client
        .predict(pb::PredictRequest {
            start: Some(pb::predict_request::Start::Latent(wire::tensor(
                &[4],
                &[3e37; 4],
            ))),
            horizon: 50,
            controls: Some(wire::tensor(&[50, 1], &[1.0; 50])),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("overflowed"),
        "{}",
        status.message()
    );
    server.shutdown().await;
}

#[tokio::test]
async fn errors_do_not_echo_unbounded_input() {
    let server = common::start(ServeOptions::default()).await;
    let mut client = server.client().await;
    let status = client
        .decode(pb::DecodeRequest {
            latent: Some(pb::Tensor {
                shape: vec![1; 5_000_000],
                ..Default::default()
            }),
            format: 0,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(
        status.code(),
        Code::InvalidArgument,
        "{}",
        &status.message()[..100]
    );
    assert!(
        status.message().starts_with("latent"),
        "{}",
        &status.message()[..100]
    );
    assert!(
        status.message().len() <= 1100,
        "{} bytes",
        status.message().len()
    );
    assert!(status.message().contains("more bytes"));
    server.shutdown().await;
}

/// CRC-32 (IEEE) of PNG chunks.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

/// A PNG of a few dozen bytes whose header declares `width`×`height` at `depth` bits per channel
/// (colour type 6, RGBA); its pixel data is absent, so only a header check can judge it cheaply.
fn png_declaring(width: u32, height: u32, depth: u8) -> bytes::Bytes {
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(width.to_be_bytes());
    ihdr.extend(height.to_be_bytes());
    ihdr.extend([depth, 6, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(13u32.to_be_bytes());
    png.extend(&ihdr);
    png.extend(crc32(&ihdr).to_be_bytes());
    // One IDAT with an empty zlib stream: the decoder reads the header up to the first IDAT.
    let idat = b"IDAT\x78\x9c\x03\x00\x00\x00\x00\x01";
    png.extend(8u32.to_be_bytes());
    png.extend(idat);
    png.extend(crc32(idat).to_be_bytes());
    png.extend(0u32.to_be_bytes());
    png.extend(b"IEND");
    png.extend(crc32(b"IEND").to_be_bytes());
    bytes::Bytes::from(png)
}

async fn encode_images(
    client: &mut cknet::serve::pb::cknet_client::CknetClient<tonic::transport::Channel>,
    images: Vec<bytes::Bytes>,
) -> tonic::Status {
    client
        .encode(common::images_request(images))
        .await
        .unwrap_err()
}

#[tokio::test]
async fn image_bombs_are_refused_from_their_headers_before_decoding() {
    let server = common::start(ServeOptions {
        limits: cknet::serve::Limits {
            decode_budget_bytes: 64 << 20,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    // 16-bit RGBA at 6000×6000 would take 275 MiB to decode: more than one image may.
    let started = Instant::now();
    let status = encode_images(&mut client, vec![png_declaring(6000, 6000, 16); 2]).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("frames.images[0]") && status.message().contains("MiB"),
        "{}",
        status.message()
    );
    // 8-bit RGBA 4000×3000: 46 MiB, within the per-image cap, but with its 34 MiB RGB copy more
    // than this daemon's whole 64 MiB budget.
    let status = encode_images(&mut client, vec![png_declaring(4000, 3000, 8); 2]).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("decoded-image budget"),
        "{}",
        status.message()
    );
    // Many small declared images: over the per-request pixel limit (48 M) in all.
    let status = encode_images(&mut client, vec![png_declaring(2000, 2000, 8); 14]).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().starts_with("frames.images:")
            && status.message().contains("a request may decode"),
        "{}",
        status.message()
    );
    assert!(
        started.elapsed() < Duration::from_secs(2),
        "header checks took {:?}",
        started.elapsed()
    );
    server.shutdown().await;
}
