//! Faults and bad input: kill -9 during training, corrupt files, unwritable outputs, random garbage at
//! the validation layer, TLS, and shutdown under load.

mod common;

use cknet::serve::pb;
use cknet::serve::{shape, states, ServeOptions};
use cknet::wire;
use rand::{Rng, SeedableRng};
use std::process::Command;
use std::time::{Duration, Instant};
use tonic::Code;

const BIN: &str = env!("CARGO_BIN_EXE_cknet");

fn metrics_steps(run: &std::path::Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn kill_9_during_training_then_resume_continues_from_the_last_checkpoint() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let run = tempfile::tempdir().unwrap();
    let run_dir = run.path().join("r");
    let args = |extra: &[&str]| {
        let mut c = Command::new(BIN);
        c.args(["train", "--data"])
            .arg(data.path())
            .arg("--out")
            .arg(&run_dir);
        c.args(["--checkpoint-every", "3", "--quiet"]).args(extra);
        c
    };
    let mut child = args(&["--preset", "tiny", "--steps", "100000"])
        .spawn()
        .unwrap();
    let started = Instant::now();
    while metrics_steps(&run_dir) < 10 {
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "training made no progress"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let ckpt = cknet::checkpoint::Checkpoint::load(
        &run_dir.join("checkpoint.safetensors"),
        &candle_core::Device::Cpu,
    )
    .expect("the checkpoint left by kill -9 loads");
    let at = ckpt.provenance.steps;
    assert!(at >= 3 && at.is_multiple_of(3), "checkpoint at step {at}");
    // A resumed run keeps its config: a preset or objective flag is refused.
    let refused = args(&["--resume", "--preset", "tiny"]).output().unwrap();
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("cannot be used with"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    let status = args(&["--resume", "--steps", &(at + 4).to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let resumed = cknet::checkpoint::Checkpoint::load(
        &run_dir.join("checkpoint.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert_eq!(resumed.provenance.steps, at + 4);
    // The metrics file was cut back to the checkpoint and continued: one line per step.
    assert_eq!(metrics_steps(&run_dir), at + 4);
}

#[test]
fn truncated_or_foreign_files_fail_with_a_clear_message_and_non_zero_exit() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("model.safetensors");
    std::fs::write(&bad, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"oops\": 1}").unwrap();
    let out = Command::new(BIN).arg("inspect").arg(&bad).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a cknet checkpoint"), "{err}");

    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let train = data.path().join("train.safetensors");
    let bytes = std::fs::read(&train).unwrap();
    std::fs::write(&train, &bytes[..bytes.len() / 3]).unwrap();
    let out = Command::new(BIN)
        .args(["train", "--preset", "tiny", "--quiet", "--data"])
        .arg(data.path())
        .arg("--out")
        .arg(dir.path().join("run"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("train.safetensors") && err.contains("not a cknet dataset"),
        "{err}"
    );

    let out = Command::new(BIN)
        .args(["serve", "--model"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a cknet checkpoint"));
}

#[test]
fn an_unwritable_output_is_an_error_and_the_previous_checkpoint_survives() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let out = Command::new(BIN)
        .args([
            "train",
            "--preset",
            "tiny",
            "--quiet",
            "--out",
            "/dev/null/run",
            "--data",
        ])
        .arg(data.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/dev/null/run"));

    // A run whose next checkpoint write fails: block the temp-file path the writer will use.
    let run = tempfile::tempdir().unwrap();
    let options = |steps: usize, resume: bool| {
        let mut config = cknet::config::Preset::Tiny.config();
        config.train.steps = steps;
        config.train.checkpoint_every = 5;
        cknet::train::TrainOptions {
            config,
            data: data.path().to_path_buf(),
            out: run.path().to_path_buf(),
            resume,
            schedule: cknet::train::ScheduleChanges {
                steps: Some(steps),
                ..Default::default()
            },
            progress: false,
            stop: Default::default(),
            max_steps_this_run: None,
            init_from: None,
        }
    };
    cknet::train::train(options(5, false)).unwrap();
    let before = std::fs::read(run.path().join("checkpoint.safetensors")).unwrap();
    let blocker = run.path().join(format!(
        ".optimizer-10.safetensors.tmp.{}",
        std::process::id()
    ));
    std::fs::create_dir(&blocker).unwrap();
    let err = cknet::train::train(options(10, true))
        .unwrap_err()
        .to_string();
    assert!(err.contains("optimizer-10.safetensors"), "{err}");
    assert_eq!(
        std::fs::read(run.path().join("checkpoint.safetensors")).unwrap(),
        before
    );
    std::fs::remove_dir(&blocker).unwrap();
    assert_eq!(cknet::train::train(options(10, true)).unwrap().steps, 10);
}

/// Random shapes, dtypes, byte lengths, NaN/Inf, empty and huge fields, garbage and truncated images:
/// the validation layer must answer every one with an error or a value, never a panic.
#[test]
fn random_garbage_at_the_validation_layer_never_panics() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(2026);
    let png = cknet::imageio::png_bytes(&image::DynamicImage::ImageRgb8(image::RgbImage::new(
        30, 20,
    )));
    let geo = shape::InputGeometry {
        stack: 2,
        height: 16,
        width: 16,
    };
    let mut pre = cknet::env::Preprocess::mountaincar();
    pre.height = 16;
    pre.width = 16;
    let (mut ok, mut rejected) = (0, 0);
    for _ in 0..3000 {
        let dims = rng.random_range(0..6);
        let shape: Vec<u32> = (0..dims)
            .map(|_| match rng.random_range(0..10) {
                0 => 0,
                1 => u32::MAX,
                2 => 16,
                3 => 2,
                _ => rng.random_range(1..20),
            })
            .collect();
        let count: usize = shape
            .iter()
            .fold(1usize, |a, &d| a.saturating_mul(d as usize))
            .min(4096);
        let mut values: Vec<f32> = (0..count).map(|_| rng.random_range(-2.0..2.0)).collect();
        if rng.random_bool(0.2) && !values.is_empty() {
            let i = rng.random_range(0..values.len());
            values[i] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][rng.random_range(0..3)];
        }
        let data: Vec<u8> = if rng.random_bool(0.5) {
            (0..rng.random_range(0..count * 4 + 8))
                .map(|_| rng.random())
                .collect()
        } else {
            vec![]
        };
        let tensor = pb::Tensor {
            shape,
            dtype: rng.random_range(-1..4),
            data: data.into(),
            values,
        };
        let images: Vec<bytes::Bytes> = (0..rng.random_range(0..5))
            .map(|_| match rng.random_range(0..3) {
                0 => bytes::Bytes::from(png.clone()),
                1 => bytes::Bytes::from(png[..rng.random_range(0..png.len())].to_vec()),
                _ => (0..rng.random_range(0..64))
                    .map(|_| rng.random::<u8>())
                    .collect::<Vec<u8>>()
                    .into(),
            })
            .collect();
        let frames = [
            pb::Frames {
                source: Some(pb::frames::Source::Tensor(tensor.clone())),
            },
            pb::Frames {
                source: Some(pb::frames::Source::Images(pb::EncodedImages { images })),
            },
            pb::Frames { source: None },
        ];
        let _ = wire::dense(&tensor, "t");
        let decode = cknet::serve::images::DecodeLimits::new(64 << 20, 4_000_000);
        for f in &frames {
            let resolved = states::states(f, "frames", geo, Some(&pre), 8)
                .and_then(|s| Ok((s.count, s.resolve(&decode, &|| false)?)));
            match resolved {
                Ok((n, v)) => {
                    assert_eq!(v.len(), n * 2 * 16 * 16);
                    ok += 1;
                }
                Err(e) => {
                    let status: tonic::Status = e.into();
                    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
                    assert!(
                        status.message().starts_with("frames"),
                        "{}",
                        status.message()
                    );
                    rejected += 1;
                }
            }
        }
    }
    assert!(ok > 50 && rejected > 1000, "ok {ok}, rejected {rejected}");
}

#[tokio::test]
async fn oversized_messages_are_refused() {
    let server = common::start(ServeOptions {
        limits: cknet::serve::Limits {
            max_message_bytes: 64 << 10,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let mut client = server.client().await;
    let big = pb::DecodeRequest {
        latent: Some(wire::tensor(&[20_000, 4], &vec![0.0; 80_000])),
        format: 0,
        ..Default::default()
    };
    let err = client.decode(big).await.unwrap_err();
    assert_eq!(err.code(), Code::OutOfRange, "{err:?}");
    assert!(client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .is_ok());
    server.shutdown().await;
}

#[tokio::test]
async fn tls_with_a_self_signed_certificate() {
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let (cert_pem, key_pem) = (cert.cert.pem(), cert.signing_key.serialize_pem());
    let server = common::start(ServeOptions {
        tls: Some((cert_pem.clone().into_bytes(), key_pem.into_bytes())),
        ..Default::default()
    })
    .await;
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(&cert_pem))
        .domain_name("localhost");
    let channel = tonic::transport::Endpoint::from_shared(format!("https://{}", server.addr))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = pb::cknet_client::CknetClient::new(channel);
    let info = client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.name, "tiny");
    // `cknet health --tls-ca` speaks TLS (a container health check of a TLS daemon).
    let status = cknet::client::check_health(
        server.addr,
        "cknet.v1.Cknet",
        Duration::from_secs(5),
        Some((cert_pem.clone().into_bytes(), "localhost".into())),
    )
    .await
    .unwrap();
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    // Plain text to a TLS port does not get an answer.
    let mut plain = server.client().await;
    assert!(plain
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .is_err());
    server.shutdown().await;
}

#[tokio::test]
async fn shutdown_under_load_completes_or_refuses_every_call_within_the_drain_timeout() {
    let server = common::start(ServeOptions {
        drain_timeout: Duration::from_secs(5),
        ..Default::default()
    })
    .await;
    let client = server.client().await;
    let calls: Vec<_> = (0..40)
        .map(|i| {
            let mut c = client.clone();
            tokio::spawn(async move {
                let request = pb::DecodeRequest {
                    latent: Some(wire::tensor(&[128, 4], &vec![0.01 * i as f32; 512])),
                    format: 0,
                    ..Default::default()
                };
                tokio::time::timeout(Duration::from_secs(10), c.decode(request)).await
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(10)).await;
    let started = Instant::now();
    server.shutdown().await;
    assert!(
        started.elapsed() < Duration::from_secs(8),
        "shutdown took {:?}",
        started.elapsed()
    );
    for call in calls {
        match call.await.unwrap() {
            Err(_) => panic!("a call hung past the drain timeout"),
            Ok(Ok(_)) => {}
            Ok(Err(status)) => assert!(
                matches!(
                    status.code(),
                    Code::Unavailable | Code::ResourceExhausted | Code::Cancelled | Code::Unknown
                ),
                "{status:?}"
            ),
        }
    }
}
