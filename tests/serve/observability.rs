//! Metrics, request ids and the daemon's own timings, and `cknet bench serve` that reads them.

use super::*;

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
            &["name=\"tiny\"", "latent=\"4\"", "precision=\"f32\""]
        ),
        Some(1.0),
        "{text}"
    );
    let (status, _) = common::http_get(metrics_addr, "/other").await;
    assert!(status.contains("404"), "{status}");
    // A scraper that connects and sends nothing holds no one up, and a head larger than the
    // endpoint reads is refused (hyper answers 431) or dropped, never buffered without bound.
    let _silent = tokio::net::TcpStream::connect(metrics_addr).await.unwrap();
    let (status, _) = common::http_get(metrics_addr, "/metrics").await;
    assert!(status.contains("200"), "{status}");
    let huge = format!("/metrics?{}", "x".repeat(64 * 1024));
    let oversized = tokio::time::timeout(Duration::from_secs(10), async {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let mut socket = tokio::net::TcpStream::connect(metrics_addr).await.unwrap();
        let _ = socket
            .write_all(format!("GET {huge} HTTP/1.1\r\nhost: x\r\n\r\n").as_bytes())
            .await;
        let mut reply = Vec::new();
        let _ = socket.read_to_end(&mut reply).await;
        String::from_utf8_lossy(&reply).to_string()
    })
    .await
    .expect("an oversized request is answered or dropped at once");
    assert!(
        oversized.is_empty() || oversized.starts_with("HTTP/1.1 431"),
        "{oversized}"
    );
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
