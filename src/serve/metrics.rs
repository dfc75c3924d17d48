//! Prometheus metrics of one daemon, served as text on `--metrics-addr` (`GET /metrics`): calls by
//! method and status, their latency, queue and compute time, calls in flight, shed work, the compute
//! pool's load and the served model.

use super::budget::Budget;
use super::engine::{Lane, Pool};
use prometheus::{
    Encoder, GaugeVec, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, IntGaugeVec, Opts,
    Registry, TextEncoder,
};
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Seconds: from a latent-only Predict (~100 µs) to a batch of decoded images (seconds).
const LATENCY_BUCKETS: [f64; 14] = [
    0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0,
];

pub struct Metrics {
    registry: Registry,
    requests: IntCounterVec,
    latency: HistogramVec,
    queue: HistogramVec,
    compute: HistogramVec,
    in_flight: IntGaugeVec,
    shed: IntCounterVec,
    pool_jobs: IntGaugeVec,
    pool_mean_job: GaugeVec,
    request_bytes: IntGauge,
    model_info: IntGaugeVec,
    reloads: IntCounterVec,
}

/// The labels of `cknet_model_info`, one series per served model.
pub const MODEL_LABELS: [&str; 10] = [
    "model",
    "default",
    "name",
    "sha256",
    "env",
    "encoder",
    "latent",
    "controls",
    "steps",
    "cknet_version",
];

/// A call in flight, counted until dropped.
pub struct InFlight(IntGauge);

impl Drop for InFlight {
    fn drop(&mut self) {
        self.0.dec();
    }
}

impl Metrics {
    /// The daemon's metrics (the served models are set with [`Metrics::set_models`]).
    pub fn new() -> Arc<Self> {
        let registry = Registry::new();
        let counter = |name: &str, help: &str, labels: &[&str]| {
            let c = IntCounterVec::new(Opts::new(name, help), labels).expect("valid metric");
            registry.register(Box::new(c.clone())).expect("unique");
            c
        };
        let histogram = |name: &str, help: &str| {
            let opts = HistogramOpts::new(name, help).buckets(LATENCY_BUCKETS.to_vec());
            let h = HistogramVec::new(opts, &["method"]).expect("valid metric");
            registry.register(Box::new(h.clone())).expect("unique");
            h
        };
        let requests = counter(
            "cknet_requests_total",
            "Finished cknet.v1 and OIP v2 calls by method and gRPC status code (streams when they end).",
            &["method", "code"],
        );
        let shed = counter(
            "cknet_shed_total",
            "Work refused for lack of capacity: RESOURCE_EXHAUSTED calls, and Control frames answered stale.",
            &["method"],
        );
        let latency = histogram(
            "cknet_request_duration_seconds",
            "Wall time of a call, from its arrival to its reply (a stream: to its end).",
        );
        let queue = histogram(
            "cknet_queue_seconds",
            "Time a unary call's pool jobs waited for a compute thread.",
        );
        let compute = histogram(
            "cknet_compute_seconds",
            "Time a unary call's pool jobs ran on a compute thread.",
        );
        let in_flight = IntGaugeVec::new(
            Opts::new("cknet_in_flight_requests", "Calls being served now."),
            &["method"],
        )
        .expect("valid metric");
        let pool_jobs = IntGaugeVec::new(
            Opts::new(
                "cknet_pool_jobs",
                "Jobs in the compute pool, queued or running, by lane (fast, images).",
            ),
            &["lane"],
        )
        .expect("valid metric");
        let pool_mean_job = GaugeVec::new(
            Opts::new(
                "cknet_pool_mean_job_seconds",
                "Moving average of a pool job's run time by lane (what shedding by expected wait uses).",
            ),
            &["lane"],
        )
        .expect("valid metric");
        let request_bytes = IntGauge::new(
            "cknet_request_bytes_held",
            "Request bytes held by calls in progress (against --request-budget-mib).",
        )
        .expect("valid metric");
        let reloads = counter(
            "cknet_model_reloads_total",
            "Checkpoint files looked at again by a reload, by outcome (loaded, removed, failed).",
            &["outcome"],
        );
        let model_info = IntGaugeVec::new(
            Opts::new(
                "cknet_model_info",
                "One series per served model (always 1; `default` says which one requests naming no model get).",
            ),
            &MODEL_LABELS,
        )
        .expect("valid metric");
        for m in [
            Box::new(in_flight.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(pool_jobs.clone()),
            Box::new(pool_mean_job.clone()),
            Box::new(request_bytes.clone()),
            Box::new(model_info.clone()),
        ] {
            registry.register(m).expect("unique");
        }
        Arc::new(Self {
            registry,
            requests,
            latency,
            queue,
            compute,
            in_flight,
            shed,
            pool_jobs,
            pool_mean_job,
            request_bytes,
            model_info,
            reloads,
        })
    }

    /// Replaces the `cknet_model_info` series: one per model, its labels in [`MODEL_LABELS`] order.
    pub fn set_models(&self, models: &[[String; MODEL_LABELS.len()]]) {
        self.model_info.reset();
        for labels in models {
            let values: Vec<&str> = labels.iter().map(String::as_str).collect();
            self.model_info.with_label_values(&values).set(1);
        }
    }

    /// Counts what a reload did with the files it looked at.
    pub fn reloaded(&self, loaded: usize, removed: usize, failed: usize) {
        for (outcome, n) in [("loaded", loaded), ("removed", removed), ("failed", failed)] {
            self.reloads.with_label_values(&[outcome]).inc_by(n as u64);
        }
    }

    /// Counts a call of `method` in flight until the guard is dropped.
    pub fn started(&self, method: &str) -> InFlight {
        let gauge = self.in_flight.with_label_values(&[method]);
        gauge.inc();
        InFlight(gauge)
    }

    /// A finished call: its status, wall time and, for unary calls, pool queue and compute time.
    pub fn finished(
        &self,
        method: &str,
        code: tonic::Code,
        elapsed: Duration,
        pool_times: Option<(Duration, Duration)>,
    ) {
        self.requests
            .with_label_values(&[method, code_name(code)])
            .inc();
        self.latency
            .with_label_values(&[method])
            .observe(elapsed.as_secs_f64());
        if let Some((queued, ran)) = pool_times {
            self.queue
                .with_label_values(&[method])
                .observe(queued.as_secs_f64());
            self.compute
                .with_label_values(&[method])
                .observe(ran.as_secs_f64());
        }
        if code == tonic::Code::ResourceExhausted {
            self.shed.with_label_values(&[method]).inc();
        }
    }

    /// A Control frame the pool had no room for (answered stale; the session goes on).
    pub fn shed_frame(&self, method: &str) {
        self.shed.with_label_values(&[method]).inc();
    }

    /// The text exposition format, with the pool's load and the held request bytes read now.
    pub fn render(&self, load: &Load) -> String {
        self.request_bytes.set(load.request_bytes.used() as i64);
        for (lane, name) in [(Lane::Fast, "fast"), (Lane::Images, "images")] {
            let (jobs, mean_job) = load.pool.load(lane);
            self.pool_jobs.with_label_values(&[name]).set(jobs as i64);
            self.pool_mean_job
                .with_label_values(&[name])
                .set(mean_job.as_secs_f64());
        }
        let mut out = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut out)
            .expect("text encoding into memory");
        String::from_utf8(out).expect("the text format is UTF-8")
    }
}

/// The status code as grpc-go and Prometheus dashboards spell it (`OK`, `INVALID_ARGUMENT`, …).
fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// What the gauges read at scrape time.
pub struct Load {
    pub pool: Arc<Pool>,
    pub request_bytes: Arc<Budget>,
}

/// Longest request head the endpoint reads; a scrape is one short GET.
const MAX_REQUEST_HEAD: usize = 8 * 1024;
/// A scraper that has not sent its request head by then is dropped.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);

/// Answers `GET /metrics` on `listener` (HTTP/1.1, one request per connection) until the task is
/// dropped; anything else is 404, a slow or oversized request is dropped.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    load: Arc<Load>,
) {
    loop {
        let Ok((mut socket, _)) = listener.accept().await else {
            // Out of descriptors or similar: back off instead of spinning.
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let (metrics, load) = (metrics.clone(), load.clone());
        tokio::spawn(async move {
            let Ok(Some(path)) =
                tokio::time::timeout(REQUEST_TIMEOUT, read_path(&mut socket)).await
            else {
                return;
            };
            let (status, body) = if path == "/metrics" {
                ("200 OK", metrics.render(&load))
            } else {
                (
                    "404 Not Found",
                    "only /metrics is served here\n".to_string(),
                )
            };
            let head = format!(
                "HTTP/1.1 {status}\r\ncontent-type: text/plain; version=0.0.4; charset=utf-8\r\ncontent-length: {}\r\nconnection: close\r\n\r\n",
                body.len()
            );
            let _ = socket.write_all(head.as_bytes()).await;
            let _ = socket.write_all(body.as_bytes()).await;
            let _ = socket.shutdown().await;
        });
    }
}

/// The path of a `GET` request, once its head has arrived; `None` for anything else.
async fn read_path(socket: &mut tokio::net::TcpStream) -> Option<String> {
    let mut head = Vec::with_capacity(512);
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        let n = socket.read(&mut buf).await.ok()?;
        if n == 0 || head.len() + n > MAX_REQUEST_HEAD {
            return None;
        }
        head.extend_from_slice(&buf[..n]);
    }
    let line = head.split(|&b| b == b'\r').next()?;
    let mut parts = std::str::from_utf8(line).ok()?.split(' ');
    match (parts.next(), parts.next()) {
        (Some("GET"), Some(path)) => Some(path.split('?').next().unwrap_or(path).to_string()),
        _ => None,
    }
}
