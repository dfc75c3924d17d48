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
    /// The sum of `in_flight` over methods (not exported: the series add up to it).
    calls_in_flight: IntGauge,
    shed: IntCounterVec,
    pool_jobs: IntGaugeVec,
    pool_mean_job: GaugeVec,
    request_bytes: IntGauge,
    model_info: IntGaugeVec,
    reloads: IntCounterVec,
}

/// The labels of `cknet_model_info`, one series per served model.
pub const MODEL_LABELS: [&str; 12] = [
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
    "precision",
    "precision_reason",
];

/// A call in flight, counted (by method and in all) until dropped.
pub struct InFlight {
    method: IntGauge,
    total: IntGauge,
}

impl Drop for InFlight {
    fn drop(&mut self) {
        self.method.dec();
        self.total.dec();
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
            calls_in_flight: IntGauge::new("calls_in_flight", "calls in flight").expect("valid"),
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
        self.calls_in_flight.inc();
        InFlight {
            method: gauge,
            total: self.calls_in_flight.clone(),
        }
    }

    /// Calls of `cknet.v1` and OIP in flight now, streams included (what a drain waits for).
    pub fn calls_in_flight(&self) -> i64 {
        self.calls_in_flight.get()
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

/// Longest request head the endpoint reads (hyper's smallest read buffer); a scrape is one short GET.
const MAX_REQUEST_HEAD: usize = 8 * 1024;
/// A scraper that has not sent its request and read the reply by then is dropped.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);

/// Answers `GET /metrics` on `listener` (HTTP/1.1 by hyper, one request per connection) until the
/// task is dropped; any other path is 404, a slow or oversized request is dropped.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    load: Arc<Load>,
) {
    loop {
        let Ok((socket, _)) = listener.accept().await else {
            // Out of descriptors or similar: back off instead of spinning.
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let (metrics, load) = (metrics.clone(), load.clone());
        tokio::spawn(async move {
            let service = hyper::service::service_fn(move |req: http::Request<_>| {
                let reply = scrape(&metrics, &load, &req);
                async move { Ok::<_, std::convert::Infallible>(reply) }
            });
            let connection = hyper::server::conn::http1::Builder::new()
                .keep_alive(false)
                .max_buf_size(MAX_REQUEST_HEAD)
                .serve_connection(hyper_util::rt::TokioIo::new(socket), service);
            let _ = tokio::time::timeout(REQUEST_TIMEOUT, connection).await;
        });
    }
}

/// The reply to one request: the metrics for `GET /metrics`, 404 for any other path, 405 for any
/// other method.
fn scrape<B>(metrics: &Metrics, load: &Load, req: &http::Request<B>) -> http::Response<String> {
    let (status, body) = match (req.method(), req.uri().path()) {
        (&http::Method::GET, "/metrics") => (http::StatusCode::OK, metrics.render(load)),
        (_, "/metrics") => (
            http::StatusCode::METHOD_NOT_ALLOWED,
            "GET /metrics\n".to_string(),
        ),
        _ => (
            http::StatusCode::NOT_FOUND,
            "only /metrics is served here\n".to_string(),
        ),
    };
    let mut reply = http::Response::new(body);
    *reply.status_mut() = status;
    reply.headers_mut().insert(
        http::header::CONTENT_TYPE,
        http::HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"),
    );
    reply
}
