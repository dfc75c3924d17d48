//! `cknet serve`: the gRPC daemon. The only module that knows the wire format (`proto/cknet/v1`).
//!
//! Layout: [`pb`] is the generated code; [`command`] parses requests into typed commands (every bad
//! field is `INVALID_ARGUMENT` naming it), [`states`] the frames and latents in them, [`shape`] what
//! that validation knows of a model, [`limits`] what it enforces; [`reply`] sizes and encodes replies; [`engine`] is the compute pool
//! (dedicated threads behind a bounded queue: a full queue answers `RESOURCE_EXHAUSTED`); [`service`]
//! has one short adapter per RPC that runs a command through the inference core ([`crate::infer`]) on
//! the pool; [`error`] maps errors to status codes in one place; [`repository`] holds the served
//! models by name and reloads them; [`oip`] puts KServe's Open Inference Protocol v2 in front of the
//! same code. Health (tonic-health) and reflection (v1 and v1alpha) are served beside `cknet.v1.Cknet`.

pub mod budget;
pub mod call;
pub mod command;
pub mod engine;
pub mod error;
pub mod images;
pub mod incoming;
pub mod limits;
pub mod metrics;
pub mod oip;
pub mod reply;
pub mod repository;
pub mod rpc;
pub mod service;
pub mod shape;
pub mod states;

/// The wire messages, shared with the client ([`crate::wire::pb`]).
pub use crate::wire::pb;

pub use limits::Limits;
use repository::{Repository, Served};
use std::future::Future;
use std::sync::Arc;
use std::time::Duration;
use tonic::transport::{Identity, ServerTlsConfig};

/// After this long a connection is asked to go away (GOAWAY) and the client reconnects.
pub const MAX_CONNECTION_AGE: Duration = Duration::from_secs(30 * 60);
/// Concurrent calls on one HTTP/2 connection.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 256;

#[derive(Clone)]
pub struct ServeOptions {
    pub limits: Limits,
    /// Compute threads.
    pub workers: usize,
    /// After a shutdown signal, how long in-flight calls may take to finish.
    pub drain_timeout: Duration,
    /// Require `authorization: Bearer <token>` on `cknet.v1` and `inference` (OIP v2) calls (health
    /// and reflection stay open for probes and tooling).
    pub auth_token: Option<String>,
    /// PEM certificate chain and key.
    pub tls: Option<(Vec<u8>, Vec<u8>)>,
    /// Open connections at most; more wait in the listen backlog until one closes.
    pub max_connections: usize,
    /// A connection that sends nothing this long after being accepted is closed.
    pub first_byte_timeout: Duration,
    /// Where `GET /metrics` (Prometheus text format) is answered; none: no metrics endpoint.
    pub metrics_listener: Option<Arc<std::net::TcpListener>>,
    /// How often the model files are looked at for changes; none: only on SIGHUP (if enabled).
    pub reload_interval: Option<Duration>,
    /// Reload the models on SIGHUP (the CLI turns it on; an embedding process may have its own use
    /// for the signal).
    pub reload_on_sighup: bool,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            workers: 2,
            drain_timeout: Duration::from_secs(10),
            auth_token: None,
            tls: None,
            max_connections: 1024,
            first_byte_timeout: incoming::FIRST_BYTE_TIMEOUT,
            metrics_listener: None,
            reload_interval: None,
            reload_on_sighup: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::Error),
    #[error(transparent)]
    Repository(#[from] repository::Error),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Whether an `authorization` value is `Bearer <expected>`; the scheme is case-insensitive (RFC 7235),
/// the token is compared in constant time.
fn bearer_matches(value: &[u8], expected: &[u8]) -> bool {
    const SCHEME: &[u8] = b"bearer ";
    value.len() > SCHEME.len()
        && value[..SCHEME.len()].eq_ignore_ascii_case(SCHEME)
        && constant_time_eq(value[SCHEME.len()..].trim_ascii_start(), expected)
}

/// Compares in time independent of where the first difference is.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Serves `models` on `listener` until `shutdown` resolves, then drains: health turns NOT_SERVING, new
/// connections are refused, in-flight calls get `drain_timeout` to finish.
pub async fn serve(
    models: Arc<Repository>,
    options: ServeOptions,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    let pool = Arc::new(engine::Pool::new(
        options.workers,
        options
            .limits
            .image_threads
            .unwrap_or_else(|| engine::default_image_threads(options.workers)),
        options.limits.queue,
        options.limits.max_queue_wait,
    ));
    let metrics = metrics::Metrics::new();
    metrics.set_models(&model_labels(&models));
    // The handler is installed before the first connection is accepted: a SIGHUP from then on
    // reloads instead of killing the process.
    let hangups = options
        .reload_on_sighup
        .then(Hangups::install)
        .transpose()?;
    let reload_task = tokio::spawn(watch_models(
        models.clone(),
        metrics.clone(),
        options.reload_interval,
        hangups,
    ));
    let request_bytes = budget::Budget::new(options.limits.request_budget());
    let metrics_task = match &options.metrics_listener {
        Some(listener) => {
            let listener = listener.try_clone()?;
            listener.set_nonblocking(true)?;
            let listener = tokio::net::TcpListener::from_std(listener)?;
            tracing::info!(addr = %listener.local_addr()?, "metrics on GET /metrics");
            let load = Arc::new(metrics::Load {
                pool: pool.clone(),
                request_bytes: request_bytes.clone(),
            });
            Some(tokio::spawn(metrics::serve_metrics(
                listener,
                metrics.clone(),
                load,
            )))
        }
        None => None,
    };
    let (draining_tx, draining) = tokio::sync::watch::channel(false);
    let service = Arc::new(service::CknetService::new(
        models.clone(),
        pool.clone(),
        options.limits,
        metrics.clone(),
        draining,
    ));
    let ready = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let inference = oip::OipService::new(service.clone(), ready.clone());
    let max = options.limits.max_message_bytes;
    let token = options.auth_token.clone().map(String::into_bytes);
    let auth = move |req: tonic::Request<()>| -> Result<tonic::Request<()>, tonic::Status> {
        let Some(expected) = &token else {
            return Ok(req);
        };
        match req.metadata().get("authorization") {
            Some(v) if bearer_matches(v.as_bytes(), expected) => Ok(req),
            Some(_) => Err(tonic::Status::unauthenticated("invalid bearer token")),
            None => Err(tonic::Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata",
            )),
        }
    };
    let cknet = tonic::service::interceptor::InterceptedService::new(
        pb::cknet_server::CknetServer::from_arc(service)
            .max_decoding_message_size(max)
            .max_encoding_message_size(max),
        auth.clone(),
    );
    let inference = tonic::service::interceptor::InterceptedService::new(
        pb::oip::grpc_inference_service_server::GrpcInferenceServiceServer::new(inference)
            .max_decoding_message_size(max)
            .max_encoding_message_size(max),
        auth,
    );
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<pb::cknet_server::CknetServer<service::CknetService>>()
        .await;
    health
        .set_service_status(OIP_SERVICE, tonic_health::ServingStatus::Serving)
        .await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;

    // Keepalive pings find dead peers; the connection age makes long-lived clients reconnect, so that
    // a balancer can spread them over new replicas.
    let mut builder = tonic::transport::Server::builder()
        .layer(budget::BudgetLayer::new(request_bytes))
        .http2_keepalive_interval(Some(Duration::from_secs(20)))
        .http2_keepalive_timeout(Some(Duration::from_secs(10)))
        .max_connection_age(MAX_CONNECTION_AGE)
        .max_connection_age_grace(options.drain_timeout)
        .max_concurrent_streams(Some(MAX_STREAMS_PER_CONNECTION));
    if let Some((cert, key)) = &options.tls {
        builder =
            builder.tls_config(ServerTlsConfig::new().identity(Identity::from_pem(cert, key)))?;
    }
    let addr = listener.local_addr()?;
    let incoming = incoming::incoming(
        listener,
        options.max_connections,
        options.first_byte_timeout,
    );
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let router = builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(cknet)
        .add_service(inference);
    let mut server = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async {
        let _ = stop_rx.await;
    }));
    let default = models.default_model();
    let m = &default.model.config.model;
    tracing::info!(
        models = models.list().len(),
        default = %default.name,
        system = m.system.as_ref().map_or("-", |s| s.name.as_str()),
        latent = m.latent,
        controls = m.controls,
        %addr,
        tls = options.tls.is_some(),
        auth = options.auth_token.is_some(),
        max_horizon = options.limits.max_horizon,
        max_candidates = options.limits.max_candidates,
        max_batch = options.limits.max_batch,
        queue = options.limits.queue,
        workers = options.workers,
        "serving"
    );
    shutdown.await;
    tracing::info!(
        drain_timeout_s = options.drain_timeout.as_secs_f64(),
        "shutting down: health NOT_SERVING, draining"
    );
    // Every name a balancer may probe says NOT_SERVING, the server as a whole ("") included.
    health
        .set_not_serving::<pb::cknet_server::CknetServer<service::CknetService>>()
        .await;
    for service in ["", OIP_SERVICE] {
        health
            .set_service_status(service, tonic_health::ServingStatus::NotServing)
            .await;
    }
    ready.store(false, std::sync::atomic::Ordering::Relaxed);
    // Open Control streams end now, with how to go on; unary calls and other streams finish.
    let _ = draining_tx.send(true);
    let _ = stop_tx.send(());
    tokio::select! {
        joined = &mut server => joined.map_err(|e| std::io::Error::other(e.to_string()))??,
        () = no_call_in_flight(&metrics) => {
            // Only connections without a call are left (idle clients, a peer that sent just the
            // HTTP/2 preface): nothing to wait for.
            tracing::info!("no call in flight; closing the idle connections");
            server.abort();
        }
        () = tokio::time::sleep(options.drain_timeout) => {
            // Time is up: stop the computations still running and drop every connection, busy,
            // idle or still in its handshake.
            tracing::warn!("drain timeout reached; cancelling the calls still in flight");
            pool.cancel_all();
            server.abort();
        }
    }
    if let Some(task) = metrics_task {
        task.abort();
    }
    reload_task.abort();
    let pool_for_join = pool.clone();
    let joined = tokio::task::spawn_blocking(move || pool_for_join.shutdown());
    if tokio::time::timeout(POOL_JOIN_GRACE, joined).await.is_err() {
        tracing::warn!("a compute thread did not stop in time; leaving it to the process exit");
    }
    tracing::info!("stopped");
    Ok(())
}

/// The `cknet_model_info` labels of every served model, in [`metrics::MODEL_LABELS`] order.
fn model_labels(models: &Repository) -> Vec<[String; metrics::MODEL_LABELS.len()]> {
    let labels = |s: &Served| {
        let m = &s.model.config.model;
        [
            s.name.clone(),
            (s.name == models.default_name()).to_string(),
            s.model.config.name.clone(),
            s.sha256.clone(),
            m.system
                .as_ref()
                .map_or("-", |s| s.name.as_str())
                .to_string(),
            format!("{:?}", m.encoder).to_lowercase(),
            m.latent.to_string(),
            m.controls.to_string(),
            s.model.provenance.steps.to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
            s.precision.to_string(),
            s.precision_reason.clone(),
        ]
    };
    models.list().iter().map(|s| labels(s)).collect()
}

/// SIGHUPs received since installation (on other platforms: none ever arrive).
struct Hangups {
    #[cfg(unix)]
    signal: tokio::signal::unix::Signal,
}

impl Hangups {
    fn install() -> std::io::Result<Self> {
        Ok(Self {
            #[cfg(unix)]
            signal: tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?,
        })
    }

    async fn next(&mut self) {
        #[cfg(unix)]
        self.signal.recv().await;
        #[cfg(not(unix))]
        std::future::pending::<()>().await;
    }
}

/// Reloads the models every `interval` and on SIGHUP (if `hangups`), off the runtime's threads;
/// logs and counts what each reload did. Runs until aborted.
async fn watch_models(
    models: Arc<Repository>,
    metrics: Arc<metrics::Metrics>,
    interval: Option<Duration>,
    mut hangups: Option<Hangups>,
) {
    if !models.reloadable() || (interval.is_none() && hangups.is_none()) {
        return;
    }
    loop {
        let tick = async {
            match interval {
                Some(d) => tokio::time::sleep(d).await,
                None => std::future::pending().await,
            }
        };
        let signal = async {
            match hangups.as_mut() {
                Some(h) => h.next().await,
                None => std::future::pending().await,
            }
        };
        let by_signal = tokio::select! {
            _ = tick => false,
            _ = signal => true,
        };
        let repo = models.clone();
        let Ok(report) = tokio::task::spawn_blocking(move || repo.reload()).await else {
            continue;
        };
        for (name, reason) in &report.failed {
            tracing::error!(model = %name, %reason, "reload failed; the previous version keeps serving");
        }
        if report.changed() || by_signal {
            tracing::info!(
                loaded = ?report.loaded,
                removed = ?report.removed,
                failed = report.failed.len(),
                by_signal,
                "models reloaded"
            );
        }
        metrics.reloaded(
            report.loaded.len(),
            report.removed.len(),
            report.failed.len(),
        );
        if report.changed() {
            metrics.set_models(&model_labels(&models));
        }
    }
}

/// The Open Inference Protocol's service name in grpc.health.v1.
const OIP_SERVICE: &str = "inference.GRPCInferenceService";

/// Resolves once no `cknet.v1` or OIP call has been in flight for [`DRAIN_QUIET`] (a call that was
/// arriving as the drain began has then reached its handler and is counted).
async fn no_call_in_flight(metrics: &metrics::Metrics) {
    let mut quiet_since = None;
    loop {
        if metrics.calls_in_flight() > 0 {
            quiet_since = None;
        } else if quiet_since
            .get_or_insert_with(std::time::Instant::now)
            .elapsed()
            >= DRAIN_QUIET
        {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// How long a drain sees no call in flight before it closes the idle connections.
const DRAIN_QUIET: Duration = Duration::from_millis(100);

/// How long the compute threads get, after the drain, to notice they were cancelled.
const POOL_JOIN_GRACE: Duration = Duration::from_millis(500);

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}
