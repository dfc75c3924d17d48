//! `cknet bench serve` and `cknet bench load`: the daemon measured over loopback, in-process.

use anyhow::{Context, Result};
use cknet::checkpoint::Checkpoint;
use cknet::infer::Inference;
use cknet::model::Precision;
use cknet::serve::repository::Repository;
use cknet::serve::{serve, Limits, ServeOptions};
use cknet::wire;
use cknet::wire::pb::{self, cknet_client::CknetClient};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::transport::Channel;

use super::{percentile, rss_mib};

struct Harness {
    model: Arc<Inference>,
    addr: std::net::SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), cknet::serve::Error>>,
}

async fn start(model_path: &Path, options: ServeOptions, precision: Precision) -> Result<Harness> {
    let ckpt = Checkpoint::load(model_path, &candle_core::Device::Cpu)
        .with_context(|| format!("loading {}", model_path.display()))?;
    let mut model = Inference::from_checkpoint(ckpt)?;
    model.net.set_precision(precision)?;
    let model = Arc::new(model);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop, rx) = tokio::sync::oneshot::channel::<()>();
    let models = Arc::new(Repository::single(model.clone()));
    let server = tokio::spawn(serve(models, options, listener, async {
        let _ = rx.await;
    }));
    Ok(Harness {
        model,
        addr,
        stop,
        server,
    })
}

async fn connect(addr: std::net::SocketAddr) -> Result<Channel> {
    Ok(cknet::client::connect(format!("http://{addr}")).await?)
}

/// A Predict from a fixed latent with `candidates` control sequences of `horizon` steps.
pub(super) fn predict_request(
    model: &Inference,
    candidates: usize,
    horizon: usize,
    frames: bool,
) -> pb::PredictRequest {
    let (l, n) = (model.latent(), model.controls());
    let controls: Vec<f32> = (0..candidates * horizon * n)
        .map(|i| ((i % 7) as f32 - 3.0) / 3.0)
        .collect();
    pb::PredictRequest {
        start: Some(pb::predict_request::Start::Latent(wire::tensor(
            &[l],
            &vec![0.05; l],
        ))),
        horizon: horizon as u32,
        controls: (n > 0).then(|| wire::tensor(&[candidates, horizon, n], &controls)),
        frame_selection: if frames {
            pb::FrameSelection::Every as i32
        } else {
            pb::FrameSelection::None as i32
        },
        frame_stride: 1,
        ..Default::default()
    }
}

/// An Encode of one state of grey frames, the call a controller makes every step: every pixel 0.5 as
/// f32 values or, `u8_pixels`, 128 as the u8 pixels a camera gives (a quarter of the bytes on the
/// wire).
fn encode_request(model: &Inference, u8_pixels: bool) -> pb::EncodeRequest {
    let m = &model.config.model;
    let shape = [m.stack, m.height, m.width];
    let tensor = if u8_pixels {
        pb::Tensor {
            shape: shape.iter().map(|&d| d as u32).collect(),
            dtype: pb::Dtype::U8 as i32,
            data: vec![128u8; model.state_len()].into(),
            values: vec![],
        }
    } else {
        wire::tensor(&shape, &vec![0.5f32; model.state_len()])
    };
    pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Tensor(tensor)),
        }),
        ..Default::default()
    }
}

/// A tonic server with the health service alone, none of the daemon's layers, services or
/// connection handling (only `TCP_NODELAY`, as the daemon sets it), called through tonic's own
/// connector: what tonic's transport costs on this machine, to set the daemon's floor (cknet's
/// server and client sockets, [`cknet::gather`]) against.
struct Bare {
    addr: std::net::SocketAddr,
    stop: tokio::sync::oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

impl Bare {
    async fn start() -> Result<Bare> {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let incoming =
            tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
        let (_, health) = tonic_health::server::health_reporter();
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(health)
                .serve_with_incoming_shutdown(incoming, async {
                    let _ = rx.await;
                }),
        );
        Ok(Bare { addr, stop, server })
    }

    async fn stop(self) -> Result<()> {
        let _ = self.stop.send(());
        self.server.await??;
        Ok(())
    }
}

impl Harness {
    async fn stop(self) -> Result<()> {
        let _ = self.stop.send(());
        self.server.await??;
        Ok(())
    }
}

/// Sequential latencies (µs, sorted) of `calls` calls of `a` and of `b`, alternating so that both
/// see the same machine, after a warm-up.
async fn paired_latencies<A, FA, B, FB>(calls: usize, a: A, b: B) -> Result<(Vec<f64>, Vec<f64>)>
where
    A: FnMut() -> FA,
    FA: std::future::Future<Output = Result<()>>,
    B: FnMut() -> FB,
    FB: std::future::Future<Output = Result<()>>,
{
    paced_pairs(calls, None, a, b).await
}

/// [`paired_latencies`], paced when there is a `period`: `a`'s calls start one period apart and each
/// of `b`'s half a period after `a`'s, as a controller calls, with the machine doing other work in
/// between.
async fn paced_pairs<A, FA, B, FB>(
    calls: usize,
    period: Option<Duration>,
    mut a: A,
    mut b: B,
) -> Result<(Vec<f64>, Vec<f64>)>
where
    A: FnMut() -> FA,
    FA: std::future::Future<Output = Result<()>>,
    B: FnMut() -> FB,
    FB: std::future::Future<Output = Result<()>>,
{
    for _ in 0..calls.min(20) {
        a().await?;
        b().await?;
    }
    let mut ticks = period.map(|p| {
        let mut t = tokio::time::interval(p / 2);
        t.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        t
    });
    let mut tick = async || {
        if let Some(t) = ticks.as_mut() {
            t.tick().await;
        }
    };
    let (mut ta, mut tb) = (Vec::with_capacity(calls), Vec::with_capacity(calls));
    for _ in 0..calls {
        tick().await;
        ta.push(micros(a()).await?);
        tick().await;
        tb.push(micros(b()).await?);
    }
    ta.sort_by(f64::total_cmp);
    tb.sort_by(f64::total_cmp);
    Ok((ta, tb))
}

/// How long `call` takes, in µs.
async fn micros(call: impl std::future::Future<Output = Result<()>>) -> Result<f64> {
    let t = Instant::now();
    call.await?;
    Ok(t.elapsed().as_secs_f64() * 1e6)
}

/// Sequential latencies (µs, sorted) of `calls` calls, after a warm-up.
async fn latencies<F, Fut>(calls: usize, mut call: F) -> Result<Vec<f64>>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<()>>,
{
    for _ in 0..calls.min(20) {
        call().await?;
    }
    let mut out = Vec::with_capacity(calls);
    for _ in 0..calls {
        out.push(micros(call()).await?);
    }
    out.sort_by(f64::total_cmp);
    Ok(out)
}

fn print_latencies(what: &str, t: &[f64]) {
    println!(
        "bench serve {what}: p50 {:.0} us, p99 {:.0} us, min {:.0} us over {} calls (loopback, in-process server)",
        percentile(t, 0.5),
        percentile(t, 0.99),
        t[0],
        t.len()
    );
}

pub fn serve_latency(
    model_path: &Path,
    calls: usize,
    precision: Precision,
    only: Option<&str>,
) -> Result<()> {
    // The daemon's runtime, as `cknet serve` builds it; the client gets its own single-threaded
    // runtime on another thread, as a controller in its own process would have, so that its tasks
    // neither queue behind the daemon's nor hop between the daemon's workers.
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let h = rt.block_on(start(model_path, ServeOptions::default(), precision))?;
    let bare = rt.block_on(Bare::start())?;
    let (addr, bare_addr, model, only) =
        (h.addr, bare.addr, h.model.clone(), only.map(str::to_owned));
    let client = std::thread::spawn(move || -> Result<()> {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?
            .block_on(measure(addr, bare_addr, &model, calls, only.as_deref()))
    });
    let measured = client.join().expect("the bench client panicked");
    rt.block_on(bare.stop())?;
    rt.block_on(h.stop())?;
    measured
}

/// A `grpc.health.v1` Check on `channel`.
async fn health_check(
    client: &tonic_health::pb::health_client::HealthClient<Channel>,
) -> Result<()> {
    client
        .clone()
        .check(tonic_health::pb::HealthCheckRequest::default())
        .await?;
    Ok(())
}

async fn measure(
    addr: std::net::SocketAddr,
    bare_addr: std::net::SocketAddr,
    model: &Inference,
    calls: usize,
    only: Option<&str>,
) -> Result<()> {
    let channel = connect(addr).await?;
    // The floor: a health check crosses the same transport, layers and runtime with no work; the
    // same check on a bare tonic server through tonic's own client, call for call in turn, tells
    // what the daemon's layers and cknet's sockets (both ends) make of tonic's own floor.
    let health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let bare = tonic_health::pb::health_client::HealthClient::new(
        cknet::client::endpoint(format!("http://{bare_addr}"))?
            .connect()
            .await?,
    );
    let (t, t_bare) =
        paired_latencies(calls, || health_check(&health), || health_check(&bare)).await?;
    print_latencies("transport floor (grpc.health.v1 Check)", &t);
    print_latencies(
        "bare tonic floor (tonic's own server and client, health alone)",
        &t_bare,
    );
    let client = CknetClient::new(channel);
    let cases = [
        // One step: the reply is a few hundred bytes, so this is the floor plus a Predict's own work.
        (
            "latent-only h=1, K=1",
            Rpc::Predict(predict_request(model, 1, 1, false)),
            calls,
        ),
        (
            "latent-only h=120, K=1",
            Rpc::Predict(predict_request(model, 1, 120, false)),
            calls,
        ),
        (
            "h=120, K=1, re-encoded every 10",
            Rpc::Predict(pb::PredictRequest {
                reencode_every: 10,
                ..predict_request(model, 1, 120, false)
            }),
            (calls / 10).max(10),
        ),
        (
            "latent-only h=120, K=64",
            Rpc::Predict(predict_request(model, 64, 120, false)),
            calls,
        ),
        (
            "latent-only h=120, K=64, f16 latents",
            Rpc::Predict(pb::PredictRequest {
                latent_dtype: pb::Dtype::F16 as i32,
                ..predict_request(model, 64, 120, false)
            }),
            calls,
        ),
        (
            "latent-only h=120, K=64, last latents only",
            Rpc::Predict(pb::PredictRequest {
                latent_selection: pb::LatentSelection::Last as i32,
                ..predict_request(model, 64, 120, false)
            }),
            calls,
        ),
        (
            "latent-only h=120, K=64, read-outs only",
            Rpc::Predict(pb::PredictRequest {
                latent_selection: pb::LatentSelection::None as i32,
                readouts: true,
                ..predict_request(model, 64, 120, false)
            }),
            calls,
        ),
        (
            "h=120 with 120 decoded frames, K=1",
            Rpc::Predict(predict_request(model, 1, 120, true)),
            (calls / 20).max(10),
        ),
        (
            "h=120 with 120 decoded frames, K=1, re-encoded every 10",
            Rpc::Predict(pb::PredictRequest {
                reencode_every: 10,
                ..predict_request(model, 1, 120, true)
            }),
            (calls / 20).max(10),
        ),
        (
            "Encode of one state",
            Rpc::Encode(encode_request(model, false)),
            calls,
        ),
        (
            "Encode of one state as u8 pixels",
            Rpc::Encode(encode_request(model, true)),
            calls,
        ),
    ];
    for (name, rpc, n) in cases {
        if only.is_some_and(|o| !name.contains(o)) {
            continue;
        }
        let label = format!("{} {name}", model.config.name);
        let pool_times = std::cell::RefCell::new(Vec::with_capacity(n));
        let t = beside_the_floor(&label, n, &health, || async {
            if let Some(times) = rpc.clone().send(client.clone()).await? {
                pool_times.borrow_mut().push(times);
            }
            Ok(())
        })
        .await?;
        print_pool_times(&pool_times.into_inner());
        match &rpc {
            Rpc::Predict(request)
                if request.frame_selection == pb::FrameSelection::Every as i32 =>
            {
                in_process(model, request, &t).await?
            }
            Rpc::Encode(request) => {
                let state = encoded_state(request)?;
                // The daemon's compute threads flush subnormals; so must this one (rayon's pool
                // already does).
                cknet::flush_denormals();
                encode_in_process(model, &health, &state, &t).await?;
                encode_at_control_rate(model, &client, request, &state, n).await?;
            }
            Rpc::Predict(_) => {}
        }
    }
    Ok(())
}

/// A call the bench times.
#[derive(Clone)]
enum Rpc {
    Predict(pb::PredictRequest),
    Encode(pb::EncodeRequest),
}

impl Rpc {
    /// Makes the call; the daemon's queue and compute µs from the reply's metadata when the call ran
    /// on its compute pool.
    async fn send(self, mut client: CknetClient<Channel>) -> Result<Option<(f64, f64)>> {
        let metadata = match self {
            Rpc::Predict(request) => client.predict(request).await?.into_parts().0,
            Rpc::Encode(request) => client.encode(request).await?.into_parts().0,
        };
        let micros = |key| {
            metadata
                .get(key)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.parse::<f64>().ok())
        };
        Ok(micros("cknet-queue-us").zip(micros("cknet-compute-us")))
    }
}

/// The p50s of the daemon's own queue and compute times of a case's calls; nothing for a case the
/// daemon answers on its runtime (small latent-only predictions), whose replies say 0 and 0.
fn print_pool_times(times: &[(f64, f64)]) {
    if times
        .iter()
        .all(|&(queue, compute)| queue == 0.0 && compute == 0.0)
    {
        return;
    }
    let p50 = |pick: fn(&(f64, f64)) -> f64| {
        let mut v: Vec<f64> = times.iter().map(pick).collect();
        v.sort_by(f64::total_cmp);
        percentile(&v, 0.5)
    };
    println!(
        "bench serve   of which on the daemon's compute pool (its reply's cknet-queue-us and \
         cknet-compute-us): queue p50 {:.0} us, compute p50 {:.0} us",
        p50(|t| t.0),
        p50(|t| t.1)
    );
}

/// The bench's Encode (one constant state) computed here, timed against its served latencies: back
/// to back, and each beside a floor call as the served ones were. Back to back, the encoder's
/// weights (4 MiB in the fully connected layer of the shipped MountainCar models) stay in the
/// caches; between calls over a socket the other work evicts some, and the in-process figure to set
/// a served one against is the one with the same calls in between.
async fn encode_in_process(
    model: &Inference,
    health: &tonic_health::pb::health_client::HealthClient<Channel>,
    state: &[f32],
    served: &[f64],
) -> Result<()> {
    let encode = || encode_here(model, state);
    let back_to_back = latencies(served.len(), encode).await?;
    print_latencies(
        &format!("{} the same in process, back to back", model.config.name),
        &back_to_back,
    );
    let (beside, _) = paired_latencies(served.len(), encode, || health_check(health)).await?;
    print_against_in_process(
        &format!(
            "{} the same in process, each beside a floor call",
            model.config.name
        ),
        served,
        &beside,
    );
    Ok(())
}

/// `state` encoded here, as the daemon's compute thread would.
async fn encode_here(model: &Inference, state: &[f32]) -> Result<()> {
    std::hint::black_box(model.encode(state)?);
    Ok(())
}

/// The values the bench's Encode `request` sends (its f32 values, or its u8 pixels scaled to [0, 1]).
fn encoded_state(request: &pb::EncodeRequest) -> Result<Vec<f32>> {
    match request.frames.as_ref().and_then(|f| f.source.as_ref()) {
        Some(pb::frames::Source::Tensor(t)) => Ok(wire::dense(t, "frames.tensor")?.values),
        _ => anyhow::bail!("the bench's Encode sends a tensor"),
    }
}

/// A controller's period: CartPole's step (τ = 0.02 s).
const CONTROL_PERIOD: Duration = Duration::from_millis(20);

/// The Encode of one state at a controller's rate, one call per [`CONTROL_PERIOD`], served and in
/// process in turn: with milliseconds between calls the caches hold other work, and both take
/// longer than back to back.
async fn encode_at_control_rate(
    model: &Inference,
    client: &CknetClient<Channel>,
    request: &pb::EncodeRequest,
    state: &[f32],
    calls: usize,
) -> Result<()> {
    let calls = (calls / 15).clamp(10, 100);
    let (served, local) = paced_pairs(
        calls,
        Some(CONTROL_PERIOD),
        || async {
            Rpc::Encode(request.clone()).send(client.clone()).await?;
            Ok(())
        },
        || encode_here(model, state),
    )
    .await?;
    let rate = format!(
        "one call per {} ms (a controller at {:.0} Hz)",
        CONTROL_PERIOD.as_millis(),
        1.0 / CONTROL_PERIOD.as_secs_f64()
    );
    let name = &model.config.name;
    print_latencies(&format!("{name} Encode of one state, {rate}"), &served);
    print_against_in_process(
        &format!("{name} the same in process, {rate}"),
        &served,
        &local,
    );
    Ok(())
}

/// The latencies (µs, sorted) of `calls` calls of `call`, each followed by a floor call (a health
/// check on `health`) so that "over the floor" compares like with like on a machine whose floor
/// moves by tens of microseconds from minute to minute; both printed as case `label`.
async fn beside_the_floor<F, Fut>(
    label: &str,
    calls: usize,
    health: &tonic_health::pb::health_client::HealthClient<Channel>,
    call: F,
) -> Result<Vec<f64>>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<()>>,
{
    let (t, floor) = paired_latencies(calls, call, || health_check(health)).await?;
    print_latencies(label, &t);
    println!(
        "bench serve   over the floor measured call for call beside it (p50 {:.0} us): {:+.0} us",
        percentile(&floor, 0.5),
        percentile(&t, 0.5) - percentile(&floor, 0.5)
    );
    Ok(t)
}

/// The same work timed in process, `local` (printed as `label`), against its served latencies
/// `served`.
fn print_against_in_process(label: &str, served: &[f64], local: &[f64]) {
    print_latencies(label, local);
    println!(
        "bench serve served / in-process p50: {:.2}",
        percentile(served, 0.5) / percentile(local, 0.5)
    );
}

/// The rollout (re-encoded as the request asks) and decoded frames of `request` (a latent start)
/// computed here, as a compute thread of the daemon would, timed against its served latencies
/// `served`: what the transport and the reply cost on top of the work.
async fn in_process(model: &Inference, request: &pb::PredictRequest, served: &[f64]) -> Result<()> {
    let Some(pb::predict_request::Start::Latent(z0)) = &request.start else {
        anyhow::bail!("the bench's frame case starts from a latent");
    };
    let z0 = wire::dense(z0, "latent")?.values;
    let controls = match &request.controls {
        Some(u) => wire::dense(u, "controls")?.values,
        None => Vec::new(),
    };
    let horizon = request.horizon as usize;
    // The daemon's compute threads flush subnormals; so must this one (rayon's pool already does).
    cknet::flush_denormals();
    let every = request.reencode_every as usize;
    let t = latencies(served.len(), || async {
        let (traj, _) = model.predict_reencoded(&z0, &controls, (1, horizon), every, &|| false)?;
        std::hint::black_box(model.decode(&traj, &|| false)?);
        Ok(())
    })
    .await?;
    print_against_in_process(
        &format!("{} the same in process", model.config.name),
        served,
        &t,
    );
    Ok(())
}

/// Mixed traffic from `clients` concurrent clients for `seconds`.
pub fn load(model_path: &Path, clients: usize, seconds: f64) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async {
        let (rss_start, _) = rss_mib("self");
        let options = ServeOptions {
            limits: Limits {
                queue: 32,
                ..Default::default()
            },
            ..Default::default()
        };
        let h = Arc::new(start(model_path, options, Precision::F32).await?);
        // The clients share one connection, as the tasks of one controller process would.
        let channel = connect(h.addr).await?;
        let deadline = Instant::now() + Duration::from_secs_f64(seconds);
        let encode = encode_request(&h.model, false);
        let tasks: Vec<_> = (0..clients)
            .map(|i| {
                let (h, channel) = (h.clone(), channel.clone());
                let encode = encode.clone();
                tokio::spawn(async move {
                    let mut client = CknetClient::new(channel);
                    let latent = predict_request(&h.model, 1, 120, false);
                    let batch = predict_request(&h.model, 64, 120, false);
                    let frames = predict_request(&h.model, 1, 30, true);
                    let mut samples: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
                    let (mut shed, mut errors) = (0usize, Vec::new());
                    let mut k = i;
                    while Instant::now() < deadline {
                        k += 1;
                        let t = Instant::now();
                        let (name, result) = match k % 10 {
                            0..=3 => (
                                "Predict latent K=1",
                                client.predict(latent.clone()).await.map(|_| ()),
                            ),
                            4..=5 => (
                                "Predict latent K=64",
                                client.predict(batch.clone()).await.map(|_| ()),
                            ),
                            6 => (
                                "Predict 30 frames",
                                client.predict(frames.clone()).await.map(|_| ()),
                            ),
                            7..=8 => ("Encode", client.encode(encode.clone()).await.map(|_| ())),
                            _ => (
                                "GetEigenvalues",
                                client
                                    .get_eigenvalues(pb::GetEigenvaluesRequest::default())
                                    .await
                                    .map(|_| ()),
                            ),
                        };
                        match result {
                            Ok(()) => samples
                                .entry(name)
                                .or_default()
                                .push(t.elapsed().as_secs_f64() * 1e6),
                            Err(s) if s.code() == tonic::Code::ResourceExhausted => {
                                shed += 1;
                                tokio::time::sleep(Duration::from_millis(5)).await;
                            }
                            Err(s) => errors.push(format!("{name}: {s}")),
                        }
                    }
                    (samples, shed, errors)
                })
            })
            .collect();
        let mut all: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
        let (mut shed, mut errors) = (0, Vec::new());
        for t in tasks {
            let (s, sh, e) = t.await?;
            for (k, v) in s {
                all.entry(k).or_default().extend(v);
            }
            shed += sh;
            errors.extend(e);
        }
        let (rss_end, rss_peak) = rss_mib("self");
        println!(
            "bench load: {clients} clients for {seconds:.0} s, model {}",
            h.model.config.name
        );
        for (name, mut v) in all {
            v.sort_by(f64::total_cmp);
            println!(
                "  {name:<20} {:>7} calls  p50 {:>8.0} us  p99 {:>8.0} us",
                v.len(),
                percentile(&v, 0.5),
                percentile(&v, 0.99)
            );
        }
        println!(
            "  load shed (RESOURCE_EXHAUSTED): {shed}; other errors: {}",
            errors.len()
        );
        for e in errors.iter().take(5) {
            println!("    {e}");
        }
        println!(
            "  RSS: {rss_start:.0} MiB at start, {rss_end:.0} MiB at end, {rss_peak:.0} MiB peak"
        );
        let h = Arc::into_inner(h).context("clients still hold the harness")?;
        h.stop().await?;
        anyhow::ensure!(
            errors.is_empty(),
            "{} calls failed with errors other than load shedding",
            errors.len()
        );
        Ok(())
    })
}
