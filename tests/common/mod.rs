//! Helpers shared by the integration tests: a tiny synthetic dataset.
#![allow(dead_code)]

use cknet::checkpoint::Checkpoint;
use cknet::config::Preset;
use cknet::data::dataset::{write_split, DatasetMeta, EpisodeData, FORMAT_VERSION};
use cknet::data::Split;
use cknet::env::EnvKind;
use cknet::env::Preprocess;
use cknet::infer::Inference;
use cknet::serve::pb::cknet_client::CknetClient;
use cknet::serve::repository::Repository;
use cknet::serve::{serve, ServeOptions};
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tonic::transport::Channel;

/// A 16×16 dataset: a dark 3×3 square whose column follows `c' = c + 1.5 u` (clamped) and whose row
/// drifts down one pixel every four steps. `nan_control` plants a NaN control in the train split.
pub fn synthetic_dataset(dir: &Path, nan_control: bool) {
    let (h, w) = (16usize, 16usize);
    let mut pre = EnvKind::MountainCar.default_preprocess();
    pre.height = h;
    pre.width = w;
    for (split, episodes, seed) in [
        (Split::Train, 6, 1u64),
        (Split::Val, 2, 2),
        (Split::Test, 2, 3),
    ] {
        let eps: Vec<EpisodeData> = (0..episodes)
            .map(|e| {
                let len = 24;
                let mut col = 3.0 + ((e as u64 * 5 + seed) % 8) as f64;
                let mut ep = EpisodeData::default();
                for t in 0..len {
                    let row = ((t / 4) % 10) + 2;
                    let mut frame = vec![255u8; h * w];
                    let c = col.round() as usize;
                    for r in row..row + 3 {
                        for x in c..c + 3 {
                            frame[r * w + x] = 20;
                        }
                    }
                    ep.frames.extend(frame);
                    ep.states.extend([col, row as f64]);
                    if t + 1 < len {
                        let u = (((t as u64 * 7 + e as u64 * 3 + seed) % 5) as f32 - 2.0) / 2.0;
                        ep.controls
                            .push(if nan_control && t == 5 { f32::NAN } else { u });
                        col = (col + 1.5 * u as f64).clamp(0.0, (w - 3) as f64);
                    }
                }
                ep
            })
            .collect();
        let meta = DatasetMeta {
            format_version: FORMAT_VERSION,
            dataset_id: "synthetic-square".into(),
            system: cknet::system::SystemSpec::builtin(EnvKind::MountainCar),
            split,
            seed,
            preprocess: pre,
            control_dim: 1,
            state_dim: 2,
            episodes,
            frames: 0,
            dt: 0.1,
            controller: "synthetic".into(),
            holds: None,
            pairs: None,
            start: None,
        };
        write_split(dir, &meta, &eps).unwrap();
    }
}

pub struct Running {
    pub addr: std::net::SocketAddr,
    pub model: Arc<Inference>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    server: tokio::task::JoinHandle<()>,
}

impl Running {
    pub async fn client(&self) -> CknetClient<Channel> {
        CknetClient::connect(format!("http://{}", self.addr))
            .await
            .unwrap()
    }

    /// A grpc.health.v1 client on its own connection.
    pub async fn health(&self) -> tonic_health::pb::health_client::HealthClient<Channel> {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", self.addr))
            .unwrap()
            .connect()
            .await
            .unwrap();
        tonic_health::pb::health_client::HealthClient::new(channel)
    }

    pub async fn shutdown(mut self) {
        let _ = self.stop.take().unwrap().send(());
        tokio::time::timeout(Duration::from_secs(20), self.server)
            .await
            .unwrap()
            .unwrap();
    }
}

/// A 3000×2000 PNG that takes a while to decode (a varied pattern, so that it
/// does not compress to nothing).
pub fn big_png() -> bytes::Bytes {
    let img = image::RgbImage::from_fn(3000, 2000, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, 90])
    });
    bytes::Bytes::from(cknet::imageio::png_bytes(&image::DynamicImage::ImageRgb8(
        img,
    )))
}

/// An Encode request carrying `images` (PNG or JPEG bytes).
pub fn images_request(images: Vec<bytes::Bytes>) -> cknet::serve::pb::EncodeRequest {
    use cknet::serve::pb;
    pb::EncodeRequest {
        frames: Some(pb::Frames {
            source: Some(pb::frames::Source::Images(pb::EncodedImages { images })),
        }),
        ..Default::default()
    }
}

/// A randomly initialised checkpoint of `config`.
pub fn fresh_checkpoint(config: cknet::config::Config, seed: u64) -> Checkpoint {
    Checkpoint::fresh(config, seed).unwrap()
}

/// A tiny trained run of `steps` steps on `data`.
pub fn tiny_run(data: &Path, steps: usize) -> tempfile::TempDir {
    let run = tempfile::tempdir().unwrap();
    let mut config = Preset::Tiny.config();
    config.train.steps = steps;
    cknet::train::train(cknet::train::TrainOptions {
        config,
        data: data.to_path_buf(),
        out: run.path().to_path_buf(),
        resume: false,
        schedule: Default::default(),
        progress: false,
        stop: Default::default(),
        max_steps_this_run: None,
        init_from: None,
    })
    .unwrap();
    run
}

/// A tiny random model that knows how to preprocess 60×40 RGB images to its 16×16 input.
pub fn tiny_model() -> Arc<Inference> {
    let mut config = Preset::Tiny.config();
    let mut pre = Preprocess::mountaincar();
    pre.height = 16;
    pre.width = 16;
    config.model.preprocess = Some(pre);
    let ckpt = fresh_checkpoint(config, 11);
    Arc::new(Inference::from_checkpoint(ckpt).unwrap())
}

pub async fn start(options: ServeOptions) -> Running {
    start_model(tiny_model(), options).await
}

/// Serves `model` in-process on 127.0.0.1:0.
pub async fn start_model(model: Arc<Inference>, options: ServeOptions) -> Running {
    start_models(Arc::new(Repository::single(model)), options).await
}

/// Serves a repository in-process on 127.0.0.1:0 (`Running::model` is its default model at start).
pub async fn start_models(models: Arc<Repository>, options: ServeOptions) -> Running {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let model = models.default_model().model.clone();
    let server = tokio::spawn(async move {
        serve(models, options, listener, async {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    // The listener is bound already; the first connect succeeds once the router runs.
    Running {
        addr,
        model,
        stop: Some(tx),
        server,
    }
}

/// The tiny model with a stable (A, B) and a two-output read-out, so that it can plan.
pub fn plannable_model() -> Arc<Inference> {
    let mut model = Arc::try_unwrap(tiny_model()).ok().unwrap();
    let a: Vec<f32> = (0..16)
        .map(|i| if i % 5 == 0 { 0.95 } else { 0.0 })
        .collect();
    let b = vec![1.0, 0.5, 0.25, 0.0];
    let (a64, b64) = cknet::analysis::matrices_from_rows(&a, &b, 4, 1);
    model.system = cknet::model::koopman::LatentSystem::new(a, b, 4, 1);
    model.facts = cknet::analysis::SystemFacts::of(a64, b64, 0.1, 1e-9).unwrap();
    model.readout = Some(cknet::analysis::Readout {
        names: vec!["position".into(), "velocity".into()],
        latent: 4,
        c: vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        d: vec![0.0, 0.0],
        r2: vec![1.0, 1.0],
        samples: 0,
        formulas: vec![],
        fitted_on: "synthetic".into(),
        quadratic: None,
        calibration: Vec::new(),
        filter: None,
    });
    Arc::new(model)
}

/// The `k`-th frame of a Control session of the tiny model (one 16×16 plane).
pub fn control_frame(k: usize) -> cknet::serve::pb::Observation {
    use cknet::serve::pb;
    let plane: Vec<f32> = (0..256)
        .map(|i| ((i * 37 % 101) as f32 / 101.0) * 0.1 * k as f32)
        .collect();
    pb::Observation {
        setup: None,
        frame: Some(pb::Frames {
            source: Some(pb::frames::Source::Tensor(cknet::wire::tensor(
                &[1, 16, 16],
                &plane,
            ))),
        }),
    }
}

/// `GET path` against a plain-HTTP endpoint (the metrics): (status line, body).
pub async fn http_get(addr: std::net::SocketAddr, path: &str) -> (String, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
    socket
        .write_all(format!("GET {path} HTTP/1.1\r\nhost: x\r\n\r\n").as_bytes())
        .await
        .unwrap();
    let mut reply = String::new();
    socket.read_to_string(&mut reply).await.unwrap();
    let (head, body) = reply.split_once("\r\n\r\n").unwrap();
    (head.lines().next().unwrap().to_string(), body.to_string())
}

/// The value of the sample of `name` whose labels include every one of `labels`.
pub fn sample(text: &str, name: &str, labels: &[&str]) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter(|l| l.starts_with(&format!("{name}{{")) || l.starts_with(&format!("{name} ")))
        .find(|l| labels.iter().all(|want| l.contains(want)))
        .and_then(|l| l.rsplit(' ').next()?.parse().ok())
}

/// The plannable model's Control task: position 0.5 at rest, horizon 5, planned with `method`.
pub fn control_setup(method: cknet::serve::pb::PlanMethod) -> cknet::serve::pb::PlanRequest {
    use cknet::serve::pb;
    pb::PlanRequest {
        goal: Some(pb::Goal {
            target: vec![0.5, 0.0],
            cost: String::new(),
            linear: vec![],
        }),
        q: vec![1.0, 0.1],
        r: 0.1,
        horizon: 5,
        method: method as i32,
        ..Default::default()
    }
}

/// Opens a Control session whose first message is `first`: the sender of further observations and
/// the stream of actions.
pub async fn open_control(
    client: &mut CknetClient<Channel>,
    first: cknet::serve::pb::Observation,
) -> (
    tokio::sync::mpsc::Sender<cknet::serve::pb::Observation>,
    tonic::Streaming<cknet::serve::pb::Action>,
) {
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    tx.send(first).await.unwrap();
    let actions = client
        .control(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    (tx, actions)
}

/// The head of a gRPC call to `/cknet.v1.Cknet/{method}`, for raw `h2` clients.
pub fn grpc_head(addr: std::net::SocketAddr, method: &str) -> http::Request<()> {
    http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}/cknet.v1.Cknet/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap()
}

/// A raw HTTP/2 client connection to `addr` (its driver task is returned to be aborted); with
/// `zero_window` it never lets the server send it any data.
pub async fn raw_h2(
    addr: std::net::SocketAddr,
    zero_window: bool,
) -> (
    h2::client::SendRequest<bytes::Bytes>,
    tokio::task::JoinHandle<()>,
) {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let mut builder = h2::client::Builder::new();
    if zero_window {
        builder
            .initial_window_size(0)
            .initial_connection_window_size(0);
    }
    let (client, conn) = builder.handshake::<_, bytes::Bytes>(tcp).await.unwrap();
    let conn = tokio::spawn(async move {
        let _ = conn.await;
    });
    (client.ready().await.unwrap(), conn)
}
