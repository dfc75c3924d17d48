//! `cknet serve` and `cknet health`.

use anyhow::{Context, Result};
use cknet::model::RequestedPrecision;
use cknet::serve::repository::Repository;
use cknet::serve::{serve as run_server, shutdown_signal, Limits, ServeOptions};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// The model `cknet serve` loads without `--model`: shipped in the repository, found relative to the
/// crate at build time (so `cargo run` works from any folder of a clone).
pub const DEFAULT_MODEL: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/models/mountaincar.safetensors"
);

#[derive(Debug, clap::Args)]
#[command(
    after_help = "Health (grpc.health.v1) and server reflection are served on the same port. Example:\n  \
grpcurl -plaintext 127.0.0.1:50051 list\n  grpcurl -plaintext 127.0.0.1:50051 cknet.v1.Cknet/GetModelInfo"
)]
pub struct ServeArgs {
    /// Checkpoint to serve [default: models/mountaincar.safetensors of this crate]. Requests reach it
    /// by its file stem or by naming no model.
    #[arg(long, env = "CKNET_MODEL", conflicts_with = "model_dir")]
    pub model: Option<PathBuf>,
    /// Serve every *.safetensors checkpoint in this folder, each under its file stem (the `model`
    /// field of a request; `ListModels` names them). Files that appear, change or go are picked up
    /// by the reload.
    #[arg(long, env = "CKNET_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,
    /// With --model-dir: the model of requests that name none [default: the first by name].
    #[arg(long, env = "CKNET_DEFAULT_MODEL", requires = "model_dir")]
    pub default_model: Option<String>,
    /// Seconds between looks at the model files; a changed file is loaded beside the old version and
    /// swapped in atomically (calls in flight finish on the old one), a file that fails to load leaves
    /// the old version serving. 0: only on SIGHUP, which always reloads.
    #[arg(long, env = "CKNET_RELOAD_INTERVAL", default_value_t = 2.0)]
    pub reload_interval: f64,
    /// Listen address; loopback unless you say otherwise.
    #[arg(long, env = "CKNET_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: SocketAddr,
    /// Compute threads.
    #[arg(long, env = "CKNET_WORKERS", default_value_t = 2)]
    pub workers: usize,
    /// Requests that may wait for a compute thread before the server sheds load (RESOURCE_EXHAUSTED).
    #[arg(long, env = "CKNET_QUEUE", default_value_t = Limits::default().queue)]
    pub queue: usize,
    /// Seconds a request may expect to wait for a compute thread (jobs ahead × mean job time /
    /// threads) before it is shed with RESOURCE_EXHAUSTED; a call whose deadline is nearer is shed too.
    #[arg(long, env = "CKNET_MAX_QUEUE_WAIT", default_value_t = Limits::default().max_queue_wait.as_secs_f64())]
    pub max_queue_wait: f64,
    /// Longest Predict horizon accepted (INVALID_ARGUMENT above it).
    #[arg(long, env = "CKNET_MAX_HORIZON", default_value_t = Limits::default().max_horizon)]
    pub max_horizon: usize,
    /// Most candidate control sequences in one Predict.
    #[arg(long, env = "CKNET_MAX_CANDIDATES", default_value_t = Limits::default().max_candidates)]
    pub max_candidates: usize,
    /// Most states (Encode) or latents (Decode) in one call.
    #[arg(long, env = "CKNET_MAX_BATCH", default_value_t = Limits::default().max_batch)]
    pub max_batch: usize,
    /// Largest request or response message in MiB.
    #[arg(long, env = "CKNET_MAX_MESSAGE_MIB", default_value_t = Limits::default().max_message_bytes >> 20)]
    pub max_message_mib: usize,
    /// Most pixels the PNG/JPEG images of one request may declare, checked from their headers before
    /// decoding (INVALID_ARGUMENT above it).
    #[arg(long, env = "CKNET_MAX_REQUEST_PIXELS", default_value_t = Limits::default().max_request_pixels)]
    pub max_request_pixels: u64,
    /// MiB of decoded images all calls together may hold at once; a decode that does not fit is
    /// refused with RESOURCE_EXHAUSTED (retryable) instead of risking the memory limit.
    #[arg(long, env = "CKNET_DECODE_BUDGET_MIB", default_value_t = Limits::default().decode_budget_bytes >> 20)]
    pub decode_budget_mib: u64,
    /// MiB of request bytes all calls together may hold, from their arrival to the end of the call,
    /// of Predict replies (counted twice: the message and its encoding exist at once) and of what
    /// PredictStreams may buffer; what does not fit is refused with RESOURCE_EXHAUSTED (retryable).
    /// At least twice --max-message-mib.
    #[arg(long, env = "CKNET_REQUEST_BUDGET_MIB", default_value_t = Limits::default().request_budget_bytes >> 20)]
    pub request_budget_mib: usize,
    /// Compute threads that calls decoding PNG/JPEG images may hold at once [default: all but one,
    /// so that tensor calls (a controller's) never wait for an image decode].
    #[arg(long, env = "CKNET_IMAGE_THREADS")]
    pub image_threads: Option<usize>,
    /// Seconds a Control session may stay silent before the server closes it.
    #[arg(long, env = "CKNET_CONTROL_IDLE", default_value_t = Limits::default().control_idle.as_secs_f64())]
    pub control_idle: f64,
    /// Control streams open at once; one more is refused with RESOURCE_EXHAUSTED and a RetryInfo
    /// (`cknet_in_flight_requests{method="Control"}` counts the open ones). On SIGTERM open streams
    /// end with UNAVAILABLE, telling the client to reconnect with its setup and last frames.
    #[arg(long, env = "CKNET_MAX_CONTROL_STREAMS", default_value_t = Limits::default().max_control_streams)]
    pub max_control_streams: usize,
    /// Open connections at most; further clients wait in the listen backlog until one closes.
    #[arg(long, env = "CKNET_MAX_CONNECTIONS", default_value_t = ServeOptions::default().max_connections)]
    pub max_connections: usize,
    /// Seconds in-flight calls get to finish after SIGTERM or Ctrl-C.
    #[arg(long, env = "CKNET_DRAIN_TIMEOUT", default_value_t = 10.0)]
    pub drain_timeout: f64,
    /// File holding a bearer token that cknet.v1 and OIP v2 (`inference`) calls must present
    /// (`authorization: Bearer <token>`); health and reflection stay open.
    #[arg(long, env = "CKNET_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// PEM certificate chain for TLS (with --tls-key).
    #[arg(long, env = "CKNET_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for TLS (with --tls-cert).
    #[arg(long, env = "CKNET_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP, no auth) on this address, e.g.
    /// 127.0.0.1:9090; off by default.
    #[arg(long, env = "CKNET_METRICS_ADDR")]
    pub metrics_addr: Option<SocketAddr>,
    /// The convolutions (Encode, Decode, frames of Predict): auto (bf16 on a CPU with AVX512-BF16
    /// or AMX-BF16 for each model whose latents of fixed probe frames stay within 2 % of f32's in
    /// it, else f32-onednn where libdnnl.so.2 loads, else f32; the choice and why in the log,
    /// GetModelInfo and /metrics, per model), f32 (built in),
    /// f32-onednn (oneDNN's f32 convolutions: the same arithmetic, faster; frames differ from f32's
    /// by ~1e-6) or bf16 (oneDNN, on AVX512-BF16 or AMX-BF16 where the CPU has them; frames differ
    /// by bf16 rounding, ~0.5 % of the largest value). The oneDNN ones need libdnnl.so.2 (Debian's
    /// libdnnl2); latents of Predict's rollouts are f32 in all of them.
    #[arg(long, env = "CKNET_PRECISION", default_value_t = RequestedPrecision::Auto)]
    pub precision: RequestedPrecision,
}

/// A duration flag in seconds: finite and not negative (`Duration::from_secs_f64` would panic).
fn seconds(value: f64, flag: &str) -> Result<Duration> {
    Duration::try_from_secs_f64(value).map_err(|_| {
        anyhow::anyhow!("{flag} must be a finite, non-negative number of seconds, got {value}")
    })
}

pub fn serve(args: ServeArgs) -> Result<()> {
    let precision = super::resolve_inference_precision(args.precision)?;
    let models = Arc::new(match &args.model_dir {
        Some(dir) => Repository::open_dir(dir, args.default_model.as_deref(), precision)
            .with_context(|| format!("loading the models to serve ({})", dir.display()))?,
        None => {
            let path = args
                .model
                .clone()
                .unwrap_or_else(|| PathBuf::from(DEFAULT_MODEL));
            Repository::open_file(&path, precision)
                .with_context(|| format!("loading the model to serve ({})", path.display()))?
        }
    });
    let reload_interval = seconds(args.reload_interval, "--reload-interval")?;
    let read = |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    let auth_token = args
        .auth_token_file
        .as_ref()
        .map(|p| read(p).map(|b| String::from_utf8_lossy(&b).trim().to_string()))
        .transpose()?;
    if auth_token.as_deref() == Some("") {
        anyhow::bail!("--auth-token-file is empty");
    }
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(c), Some(k)) => Some((read(c)?, read(k)?)),
        _ => None,
    };
    anyhow::ensure!(
        args.request_budget_mib >= 2 * args.max_message_mib,
        "--request-budget-mib ({}) must be at least twice --max-message-mib ({}), or no reply of the \
         largest size could ever be sent (a reply counts twice: the message and its encoding)",
        args.request_budget_mib,
        args.max_message_mib
    );
    if let Some(n) = args.image_threads {
        anyhow::ensure!(
            (1..=args.workers.max(1)).contains(&n),
            "--image-threads must be within 1..=--workers ({}), got {n}",
            args.workers.max(1)
        );
    }
    let options = ServeOptions {
        limits: Limits {
            max_horizon: args.max_horizon,
            max_candidates: args.max_candidates,
            max_batch: args.max_batch,
            max_message_bytes: args.max_message_mib << 20,
            queue: args.queue,
            max_queue_wait: seconds(args.max_queue_wait, "--max-queue-wait")?,
            control_idle: seconds(args.control_idle, "--control-idle")?,
            max_control_streams: args.max_control_streams,
            max_request_pixels: args.max_request_pixels,
            decode_budget_bytes: args.decode_budget_mib << 20,
            image_threads: args.image_threads,
            request_budget_bytes: args.request_budget_mib << 20,
        },
        workers: args.workers,
        drain_timeout: seconds(args.drain_timeout, "--drain-timeout")?,
        auth_token,
        tls,
        max_connections: args.max_connections,
        metrics_listener: args
            .metrics_addr
            .map(|addr| {
                std::net::TcpListener::bind(addr)
                    .map(Arc::new)
                    .with_context(|| format!("binding --metrics-addr {addr}"))
            })
            .transpose()?,
        reload_interval: (!reload_interval.is_zero()).then_some(reload_interval),
        reload_on_sighup: true,
        ..ServeOptions::default()
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let result = runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(args.addr)
            .await
            .with_context(|| format!("binding {}", args.addr))?;
        run_server(models, options, listener, shutdown_signal()).await?;
        Ok(())
    });
    // Dropping a runtime waits for its blocking tasks without limit; the drain is already bounded.
    runtime.shutdown_timeout(Duration::from_millis(200));
    result
}

#[derive(Debug, clap::Args)]
pub struct HealthArgs {
    /// Address of a running `cknet serve`.
    #[arg(long, env = "CKNET_HEALTH_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: SocketAddr,
    /// Service to check ("" is the whole server).
    #[arg(long, default_value = "cknet.v1.Cknet")]
    pub service: String,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 3.0)]
    pub timeout: f64,
    /// Speak TLS, trusting this PEM certificate (the daemon's own, or the CA that signed it). From
    /// the environment too, so that a container's HEALTHCHECK works once TLS is turned on.
    #[arg(long, env = "CKNET_HEALTH_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// The name the daemon's certificate is issued to (with --tls-ca).
    #[arg(long, env = "CKNET_HEALTH_TLS_DOMAIN", default_value = "localhost")]
    pub tls_domain: String,
}

/// `cknet health`: a grpc.health.v1 check, exit status 0 when SERVING (for container health checks).
pub fn health(args: HealthArgs) -> Result<()> {
    use tonic_health::pb::health_check_response::ServingStatus;
    let tls = match &args.tls_ca {
        Some(path) => Some((
            std::fs::read(path).with_context(|| format!("reading {}", path.display()))?,
            args.tls_domain.clone(),
        )),
        None => None,
    };
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let timeout = seconds(args.timeout, "--timeout")?;
    let status = runtime.block_on(cknet::client::check_health(
        args.addr,
        &args.service,
        timeout,
        tls,
    ))?;
    let name = ServingStatus::try_from(status)
        .map(|s| s.as_str_name())
        .unwrap_or("UNKNOWN");
    println!("{name}");
    anyhow::ensure!(
        status == ServingStatus::Serving as i32,
        "{} is {name}",
        args.addr
    );
    Ok(())
}
