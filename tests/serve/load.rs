//! Load shedding, cancellation and drain: the pool stays bounded and says when to retry.

use super::*;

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

#[test]
fn bench_capacity_measures_every_controller_call_against_its_own_daemon() {
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cartpole.safetensors");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
        .args([
            "bench",
            "capacity",
            "--seconds",
            "0.3",
            "--clients",
            "2",
            "--model",
        ])
        .arg(&model)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let cases = [
        "Encode",
        "Predict K=1 h=120",
        "Predict K=64 h=120",
        "Plan LQR",
        "Plan MPC",
        "Plan CEM",
        "Control step",
    ];
    for case in cases {
        let line = stdout
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("{case} ")))
            .unwrap_or_else(|| panic!("no {case} line in\n{stdout}"));
        let fields: Vec<&str> = line.trim_start()[case.len()..].split_whitespace().collect();
        // calls/s, daemon CPU, %, calls per core-second, p50, p99, controllers per core.
        let number = |i: usize| -> f64 {
            fields
                .get(i)
                .and_then(|v| v.parse().ok())
                .unwrap_or_else(|| panic!("{case}: field {i} of {fields:?}"))
        };
        assert!(number(0) > 0.0 && number(3) > 0.0, "{line}");
        assert!(number(1) > 0.0 && number(1) <= 110.0, "{line}");
        assert!(number(4) > 0.0 && number(4) <= number(5), "{line}");
    }
    assert!(stdout.contains("peak resident memory"), "{stdout}");
}

#[test]
fn bench_capacity_takes_its_daemon_with_it_when_killed() {
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/cartpole.safetensors");
    let mut bench = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
        .args(["bench", "capacity", "--seconds", "30", "--model"])
        .arg(&model)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let children = format!("/proc/{0}/task/{0}/children", bench.id());
    let started = std::time::Instant::now();
    let daemon: u32 = loop {
        let listed = std::fs::read_to_string(&children).unwrap_or_default();
        if let Some(pid) = listed.split_whitespace().next() {
            break pid.parse().unwrap();
        }
        assert!(started.elapsed().as_secs() < 30, "no daemon started");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    // SIGKILL: no Drop, no handler runs in the bench.
    bench.kill().unwrap();
    bench.wait().unwrap();
    let gone = std::time::Instant::now();
    while std::path::Path::new(&format!("/proc/{daemon}")).exists() {
        // A zombie until its new parent reaps it still counts as gone.
        let stat = std::fs::read_to_string(format!("/proc/{daemon}/stat")).unwrap_or_default();
        if stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z'))
        {
            break;
        }
        assert!(
            gone.elapsed().as_secs() < 15,
            "the daemon {daemon} outlived its bench"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
}
