//! Request bytes have a process-wide budget: clients that send large messages slowly (or never finish
//! them) hold it, and beyond it calls are refused with RESOURCE_EXHAUSTED instead of the daemon's
//! memory growing with connections × streams × the message limit. Raw `h2` clients, because grpc
//! clients always finish the messages they start.

mod common;

use cknet::serve::pb;
use cknet::serve::{Limits, ServeOptions};
use cknet::wire;
use std::time::{Duration, Instant};
use tonic::Code;

const MIB: usize = 1 << 20;

/// A raw HTTP/2 connection with one Encode call that sent `sent` bytes of a `declared`-byte
/// message and then stopped.
struct Unfinished {
    conn: tokio::task::JoinHandle<()>,
    _response: h2::client::ResponseFuture,
    _send: h2::SendStream<bytes::Bytes>,
    _client: h2::client::SendRequest<bytes::Bytes>,
}

impl Drop for Unfinished {
    fn drop(&mut self) {
        self.conn.abort();
    }
}

async fn unfinished_encode(addr: std::net::SocketAddr, declared: usize, sent: usize) -> Unfinished {
    let (mut client, conn) = common::raw_h2(addr, false).await;
    let request = common::grpc_head(addr, "Encode");
    let (response, mut send) = client.send_request(request, false).unwrap();
    let mut frame = vec![0u8];
    frame.extend((declared as u32).to_be_bytes());
    frame.resize(5 + sent, 0x0a);
    send.reserve_capacity(frame.len());
    send.send_data(bytes::Bytes::from(frame), false).unwrap();
    Unfinished {
        conn,
        _response: response,
        _send: send,
        _client: client,
    }
}

/// Server options with a 1 MiB message limit, a request-bytes budget of `budget` and a metrics
/// endpoint (its address returned beside them).
fn small_budget(budget: usize) -> (ServeOptions, std::net::SocketAddr) {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let metrics = listener.local_addr().unwrap();
    let options = ServeOptions {
        limits: Limits {
            max_message_bytes: MIB,
            request_budget_bytes: budget,
            ..Default::default()
        },
        metrics_listener: Some(std::sync::Arc::new(listener)),
        ..Default::default()
    };
    (options, metrics)
}

/// An Encode of `n` states of the tiny model (n × 2 KiB of f32).
fn encode(n: usize) -> pb::EncodeRequest {
    let state = 2 * 16 * 16;
    pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Tensor(wire::tensor(
                &[n, 2, 16, 16],
                &vec![0.5f32; n * state],
            ))),
        }),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_large_requests_hold_the_budget_and_further_ones_are_refused() {
    let (options, metrics) = small_budget(2 * MIB);
    let held_bytes = || async move {
        let (_, text) = common::http_get(metrics, "/metrics").await;
        common::sample(&text, "cknet_request_bytes_held", &[]).unwrap() as usize
    };
    let server = common::start(options).await;
    let mut client = server.client().await;
    // 256 states: half a MiB, within the message limit; answered while nobody holds the budget.
    client.encode(encode(256)).await.unwrap();

    let held: Vec<Unfinished> = vec![
        unfinished_encode(server.addr, MIB - 16, 900 * 1024).await,
        unfinished_encode(server.addr, MIB - 16, 900 * 1024).await,
    ];
    // Once their bytes have arrived, a half-MiB call no longer fits (1.76 + 0.5 > 2 MiB).
    let started = Instant::now();
    while held_bytes().await < 2 * 900 * 1024 {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the unfinished requests' bytes are not counted"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let refused = client.encode(encode(256)).await.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(
        refused.message().contains("request bytes"),
        "{}",
        refused.message()
    );
    // Small calls still fit.
    client.encode(encode(1)).await.unwrap();
    client
        .get_model_info(pb::GetModelInfoRequest::default())
        .await
        .unwrap();

    // The clients go away: their bytes come back and the large call is answered again.
    drop(held);
    let started = Instant::now();
    while held_bytes().await > 0 {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the budget was not given back"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    client.encode(encode(256)).await.unwrap();
    server.shutdown().await;
}

#[tokio::test]
async fn a_control_session_holds_only_its_last_messages() {
    // Many frames through one session never add up against a budget of a few frames.
    let options = ServeOptions {
        limits: Limits {
            max_message_bytes: 64 * 1024,
            request_budget_bytes: 64 * 1024,
            ..Default::default()
        },
        ..Default::default()
    };
    let server = common::start_model(common::plannable_model(), options).await;
    let mut client = server.client().await;
    let first = pb::Observation {
        setup: Some(common::control_setup(pb::PlanMethod::Lqr)),
        frame: None,
    };
    let (tx, mut actions) = common::open_control(&mut client, first).await;
    // 200 frames of 1 KiB (plus framing) through a 64 KiB budget: each is given back.
    for k in 0..200 {
        tx.send(common::control_frame(k)).await.unwrap();
        let action = actions.message().await.unwrap().unwrap();
        assert_eq!(action.step, k as u64);
        assert!(!action.stale);
    }
    drop(tx);
    assert!(actions.message().await.unwrap().is_none());
    server.shutdown().await;
}

/// The daemon binary under test (`CKNET_BIN` to measure another build).
fn daemon_binary() -> String {
    std::env::var("CKNET_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_cknet").to_string())
}

/// The peak resident set of a process, MiB.
fn peak_rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = status
        .lines()
        .find(|l| l.starts_with("VmHWM:"))
        .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        .unwrap();
    kb / 1024.0
}

/// `cknet serve` with default flags and the shipped MountainCar model (L = 32) on a free port.
async fn spawn_daemon() -> (std::process::Child, std::net::SocketAddr) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let addr: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/models/mountaincar.safetensors"
    );
    let child = std::process::Command::new(daemon_binary())
        .args(["serve", "--model", model, "--addr", &addr.to_string()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = Instant::now();
    while tokio::net::TcpStream::connect(addr).await.is_err() {
        assert!(started.elapsed() < Duration::from_secs(30), "no daemon");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    (child, addr)
}

/// Peak RSS of the daemon after `load` has had 3 s to arrive; the daemon is stopped after.
async fn peak_under<T>(child: std::process::Child, baseline: f64, load: T, what: &str) -> f64 {
    tokio::time::sleep(Duration::from_secs(3)).await;
    let peak = peak_rss_mib(child.id());
    drop(load);
    eprintln!("daemon RSS: {baseline:.0} MiB at start, peak {peak:.0} MiB with {what}");
    // SAFETY: signalling a child process we own.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let mut child = child;
    child.wait().unwrap();
    peak
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_stays_under_512_mib_with_sixteen_unfinished_60_mib_requests() {
    let (child, addr) = spawn_daemon().await;
    let baseline = peak_rss_mib(child.id());
    // 16 × 60 MiB would be 960 MiB held if every byte that arrives were kept.
    let mut held = Vec::new();
    for _ in 0..16 {
        held.push(unfinished_encode(addr, 62 * MIB, 60 * MIB).await);
    }
    let peak = peak_under(child, baseline, held, "16 unfinished 60 MiB requests").await;
    assert!(peak < 512.0, "peak RSS {peak:.0} MiB");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_stays_under_512_mib_with_sixteen_60_mib_replies_nobody_reads() {
    let (child, addr) = spawn_daemon().await;
    let baseline = peak_rss_mib(child.id());
    // 1024 candidates × 480 steps × 32 latents × 4 bytes = 60 MiB of reply each, 960 MiB in all.
    let mut held = Vec::new();
    for _ in 0..16 {
        held.push(never_read_predict(addr, 32, 1024, 479).await);
    }
    let peak = peak_under(child, baseline, held, "16 unread 60 MiB replies").await;
    assert!(peak < 512.0, "peak RSS {peak:.0} MiB");
}

/// Every kind of large call at once: a 40 MiB request that never finishes and a 30 MiB reply nobody
/// reads (counted twice: together most of the request-bytes budget), and beside them clients calling
/// in a loop with PNGs of 23 MiB decoded each, Encode batches of 128 states and Predicts of 480
/// decoded frames. The budget's remaining ~25 MiB decides which of them run at a time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_daemon_stays_under_512_mib_with_every_large_call_at_once() {
    let (child, addr) = spawn_daemon().await;
    let baseline = peak_rss_mib(child.id());
    let mut held = Vec::new();
    held.push(unfinished_encode(addr, 42 * MIB, 40 * MIB).await);
    held.push(never_read_predict(addr, 32, 1024, 239).await);
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    // 3800×2100 RGB: 23 MiB decoded, within the default 64 MiB budget.
    let png = {
        let img = image::RgbImage::from_fn(3800, 2100, |x, y| {
            image::Rgb([(x % 251) as u8, (y % 241) as u8, 90])
        });
        bytes::Bytes::from(cknet::imageio::png_bytes(&image::DynamicImage::ImageRgb8(
            img,
        )))
    };
    let state = 2 * 64 * 64;
    let mut frames = predict(32, 4, 120);
    frames.frame_selection = pb::FrameSelection::Every as i32;
    // As u8: 1.9 MiB of reply, which fits beside the others in what the budget has left.
    frames.format = pb::FrameFormat::U8 as i32;
    let calls = [
        ("images", Call::Encode(common::images_request(vec![png; 4]))),
        (
            "batch",
            Call::Encode(pb::EncodeRequest {
                frames: Some(pb::Frames {
                    source: Some(pb::frames::Source::Tensor(wire::tensor(
                        &[128, 2, 64, 64],
                        &vec![0.5f32; 128 * state],
                    ))),
                }),
                ..Default::default()
            }),
        ),
        ("frames", Call::Predict(frames)),
    ];
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    // Calls answered so far, per kind: the window below lasts until each kind has one.
    let tally: std::sync::Arc<[std::sync::atomic::AtomicUsize; 3]> = Default::default();
    let mut loops = Vec::new();
    for (kind, (what, call)) in calls.into_iter().enumerate() {
        for _ in 0..2 {
            let (stop, channel, call) = (stop.clone(), channel.clone(), call.clone());
            let tally = tally.clone();
            loops.push(tokio::spawn(async move {
                let mut client =
                    pb::cknet_client::CknetClient::new(channel).max_decoding_message_size(64 * MIB);
                let mut answered = 0;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    let ok = match call.clone() {
                        Call::Encode(r) => client.encode(r).await.map(drop),
                        Call::Predict(r) => client.predict(r).await.map(drop),
                    };
                    match ok {
                        Ok(()) => {
                            answered += 1;
                            tally[kind].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        }
                        Err(s) if s.code() == Code::ResourceExhausted => {
                            tokio::time::sleep(Duration::from_millis(20)).await
                        }
                        Err(s) => panic!("{what}: {s:?}"),
                    }
                }
                (what, answered)
            }));
        }
    }
    // At least 3 s of every large call at once; longer (up to 30 s) while some kind is still waiting
    // for its first answer, as on a loaded 2-core machine, where a fixed 3 s once saw none for one kind.
    let started = std::time::Instant::now();
    while started.elapsed() < Duration::from_secs(3)
        || (tally
            .iter()
            .any(|n| n.load(std::sync::atomic::Ordering::Relaxed) == 0)
            && started.elapsed() < Duration::from_secs(30))
    {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let mut answered = std::collections::BTreeMap::new();
    for l in loops {
        let (what, n) = l.await.unwrap();
        *answered.entry(what).or_insert(0) += n;
    }
    let peak = peak_under(child, baseline, held, "every large call at once").await;
    eprintln!("answered meanwhile: {answered:?}");
    assert!(peak < 512.0, "peak RSS {peak:.0} MiB");
    assert!(answered.values().all(|&n| n > 0), "{answered:?}");
}

#[derive(Clone)]
enum Call {
    Encode(pb::EncodeRequest),
    Predict(pb::PredictRequest),
}

/// A raw HTTP/2 connection that sends a whole Predict for a `candidates` × `horizon` latent reply
/// of the tiny model and never opens its receive window, so the reply can never leave.
async fn never_read_predict(
    addr: std::net::SocketAddr,
    latent: usize,
    candidates: usize,
    horizon: usize,
) -> Unfinished {
    never_read(addr, "Predict", &predict(latent, candidates, horizon)).await
}

/// A raw HTTP/2 connection that sends a whole `request` to `method` and never opens its receive
/// window.
async fn never_read(
    addr: std::net::SocketAddr,
    method: &str,
    request: &pb::PredictRequest,
) -> Unfinished {
    let (mut client, conn) = common::raw_h2(addr, true).await;
    let (response, mut send) = client
        .send_request(common::grpc_head(addr, method), false)
        .unwrap();
    let body = prost::Message::encode_to_vec(request);
    let mut frame = vec![0u8];
    frame.extend((body.len() as u32).to_be_bytes());
    frame.extend(body);
    send.send_data(bytes::Bytes::from(frame), true).unwrap();
    Unfinished {
        conn,
        _response: response,
        _send: send,
        _client: client,
    }
}

/// A latent-only Predict of a model with `latent` dimensions and one control: its reply is
/// K·(h + 1)·L·4 bytes.
fn predict(latent: usize, candidates: usize, horizon: usize) -> pb::PredictRequest {
    pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(wire::tensor(
            &[latent],
            &vec![0.1; latent],
        ))),
        horizon: horizon as u32,
        controls: Some(wire::tensor(
            &[candidates, horizon, 1],
            &vec![0.5; candidates * horizon],
        )),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replies_that_wait_for_a_reader_hold_the_budget_too() {
    let (options, metrics) = small_budget(5 * MIB);
    let server = common::start(options).await;
    let mut client = server.client().await;
    // 1024 × 56 × 16 = 896 KiB of reply, counted twice (the message and its encoding), and 220 KiB
    // of request: 2 MiB each.
    let (k, h) = (1024, 55);
    client.predict(predict(4, k, h)).await.unwrap();
    let held: Vec<Unfinished> = vec![
        never_read_predict(server.addr, 4, k, h).await,
        never_read_predict(server.addr, 4, k, h).await,
    ];
    let started = Instant::now();
    loop {
        let (_, text) = common::http_get(metrics, "/metrics").await;
        if common::sample(&text, "cknet_request_bytes_held", &[]).unwrap() as usize >= 2 * 2_000_000
        {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the unread replies are not counted"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let refused = client.predict(predict(4, k, h)).await.unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(
        refused.message().contains("reply bytes"),
        "{}",
        refused.message()
    );
    client.predict(predict(4, 1, h)).await.unwrap();
    drop(held);
    let started = Instant::now();
    while client.predict(predict(4, k, h)).await.is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the unread replies' bytes were not given back"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_holds_its_trajectories_and_chunks_in_flight() {
    let (options, metrics) = small_budget(6 * MIB);
    let server = common::start(options).await;
    let mut client = server.client().await;
    // 1024 × 101 × 4 latents of f32 (1.6 MB) and 6 chunks of 10 steps counted twice (1.9 MB), beside
    // its 0.4 MB request: a second such stream does not fit in 6 MiB.
    let unread = never_read(server.addr, "PredictStream", &predict(4, 1024, 100)).await;
    let started = Instant::now();
    loop {
        let (_, text) = common::http_get(metrics, "/metrics").await;
        if common::sample(&text, "cknet_request_bytes_held", &[]).unwrap() > 3e6 {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(10),
            "the stream holds nothing"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let refused = client
        .predict_stream(predict(4, 1024, 100))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(
        refused.message().contains("stream bytes"),
        "{}",
        refused.message()
    );
    // One that could never fit is a bad request, not a busy server: chunks of 1000 steps × 64
    // candidates, 12 times 1 MB.
    let mut whole = predict(4, 64, 1000);
    whole.chunk_steps = 1000;
    let never = client.predict_stream(whole).await.unwrap_err();
    assert_eq!(never.code(), Code::InvalidArgument, "{never:?}");
    assert!(
        never.message().starts_with("horizon"),
        "{}",
        never.message()
    );
    drop(unread);
    let started = Instant::now();
    loop {
        match client.predict_stream(predict(4, 1024, 100)).await {
            Ok(_) => break,
            Err(s) if s.code() == Code::ResourceExhausted => {
                assert!(
                    started.elapsed() < Duration::from_secs(10),
                    "never given back"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(s) => panic!("{s:?}"),
        }
    }
    server.shutdown().await;
}
