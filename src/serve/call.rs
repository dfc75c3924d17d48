//! One unary call's bookkeeping: its request id (the client's `x-request-id`, or one made here), when
//! it started, and the time its pool jobs spent queued and computing. The reply carries them as
//! metadata (`x-request-id`, `cknet-queue-us`, `cknet-compute-us`; on an error status they travel in
//! the trailers), and the request log line names them.

use super::engine::JobTimes;
use super::error::{Result, ServeError};
use super::metrics::{InFlight, Metrics};
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;
use tonic::metadata::MetadataValue;
use tonic::{Request, Response, Status};

pub const REQUEST_ID: &str = "x-request-id";
/// Longest client request id echoed; a longer one is replaced by a fresh id.
const MAX_REQUEST_ID: usize = 128;

pub struct Call {
    method: &'static str,
    id: String,
    started: Instant,
    times: Arc<JobTimes>,
    metrics: Arc<Metrics>,
    _in_flight: InFlight,
}

/// A process-unique id: start time and a counter, hex.
fn fresh_id() -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    static EPOCH: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    let epoch = EPOCH.get_or_init(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_micros() as u64)
    });
    format!("{epoch:x}-{:x}", NEXT.fetch_add(1, Ordering::Relaxed))
}

/// The client's id if it is short printable ASCII, else a fresh one.
pub fn request_id<T>(req: &Request<T>) -> String {
    req.metadata()
        .get(REQUEST_ID)
        .and_then(|v| v.to_str().ok())
        .filter(|s| !s.is_empty() && s.len() <= MAX_REQUEST_ID)
        .filter(|s| s.bytes().all(|b| b.is_ascii_graphic()))
        .map_or_else(fresh_id, str::to_string)
}

impl Call {
    pub fn start<T>(metrics: &Arc<Metrics>, method: &'static str, req: &Request<T>) -> Self {
        Self {
            method,
            id: request_id(req),
            started: Instant::now(),
            times: Arc::default(),
            _in_flight: metrics.started(method),
            metrics: metrics.clone(),
        }
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    /// Runs `work` with this call's job timer in scope, so that the pool adds to it.
    pub async fn timed<T>(&self, work: impl Future<Output = T>) -> T {
        super::engine::JOB_TIMES
            .scope(self.times.clone(), work)
            .await
    }

    /// The reply or error status, with the call's metadata; one log line.
    pub fn finish<T: prost::Message>(
        self,
        result: Result<T>,
    ) -> std::result::Result<Response<T>, Status> {
        let elapsed = self.started.elapsed();
        let micros = elapsed.as_micros() as u64;
        let (queue_us, compute_us) = self.times.get();
        let (method, id) = (self.method, self.id.as_str());
        let pool_times = self.times.any().then(|| {
            (
                std::time::Duration::from_micros(queue_us),
                std::time::Duration::from_micros(compute_us),
            )
        });
        let code = result
            .as_ref()
            .map_or_else(|e| e.code(), |_| tonic::Code::Ok);
        self.metrics.finished(method, code, elapsed, pool_times);
        match result {
            Ok(v) => {
                tracing::debug!(
                    method,
                    request_id = id,
                    micros,
                    queue_us,
                    compute_us,
                    status = "OK",
                    reply_bytes = v.encoded_len(),
                    "request"
                );
                let mut response = Response::new(v);
                self.stamp(response.metadata_mut(), queue_us, compute_us);
                Ok(response)
            }
            Err(e) => {
                let mut status: Status = e.into();
                tracing::info!(method, request_id = id, micros, queue_us, compute_us, status = ?status.code(), message = status.message(), "request failed");
                self.stamp(status.metadata_mut(), queue_us, compute_us);
                Err(status)
            }
        }
    }

    /// The end of a stream: its log line and metrics (no pool times: they belong to many jobs).
    pub fn finish_stream(self, result: &Result<u64>) {
        let elapsed = self.started.elapsed();
        let micros = elapsed.as_micros() as u64;
        let (method, request_id) = (self.method, self.id.as_str());
        match result {
            Ok(messages) => {
                tracing::debug!(method, request_id, micros, messages, "stream ended");
                self.metrics
                    .finished(method, tonic::Code::Ok, elapsed, None);
            }
            Err(e) => {
                let code = e.code();
                tracing::info!(method, request_id, micros, status = ?code, message = %e, "stream failed");
                self.metrics.finished(method, code, elapsed, None);
            }
        }
    }

    /// A stream refused before it opened: counted and logged as one that failed with `e`, whose
    /// status is returned for the handler to answer with.
    pub fn refuse_stream(self, e: ServeError) -> Status {
        let refused = Err(e);
        self.finish_stream(&refused);
        match refused {
            Err(e) => e.into(),
            Ok(_) => unreachable!("refused"),
        }
    }

    /// Puts the request id in `md` (all a streaming reply's headers carry).
    pub fn echo_id(&self, md: &mut tonic::metadata::MetadataMap) {
        if let Ok(v) = MetadataValue::try_from(self.id.as_str()) {
            md.insert(REQUEST_ID, v);
        }
    }

    fn stamp(&self, md: &mut tonic::metadata::MetadataMap, queue_us: u64, compute_us: u64) {
        self.echo_id(md);
        md.insert("cknet-queue-us", MetadataValue::from(queue_us));
        md.insert("cknet-compute-us", MetadataValue::from(compute_us));
    }
}
