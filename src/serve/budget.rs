//! A process-wide bound on request bytes held in memory. Every request body's bytes are counted as
//! they arrive and held until the call is over (the decoded message lives that long); a client stream
//! (Control) holds only its last two messages (the one being handled and the one arriving). A large
//! reply is reserved against the same budget before it is computed ([`CallBytes::reserve`], twice its
//! size: the message and its encoding), and a PredictStream holds what it may buffer
//! ([`CallBytes::hold`]), so that replies waiting for slow readers are bounded too. A body that would take the
//! total past the budget fails at once with `RESOURCE_EXHAUSTED` and a retry delay, instead of the
//! process growing by `connections × streams × --max-message-mib`.

use super::error::ServeError;
use bytes::{Buf, Bytes};
use http_body::Frame;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tonic::body::Body;

/// How long a refused client is told to wait before trying again.
const RETRY_AFTER: Duration = Duration::from_millis(250);

/// Bytes all calls together may hold.
///
/// A counter rather than a `tokio::sync::Semaphore`: nothing ever waits for bytes (a call that does
/// not fit is refused at once), a call gives back part of what it holds while its client stream goes
/// on (each message once the next begins), and its share grows from the body, the reply and the
/// stream's buffers on different tasks. With permits that would be an `OwnedSemaphorePermit` behind a
/// mutex per call, split on every release and merged on every take, and u32 conversions besides; the
/// compare-and-swap below is the same check without them.
#[derive(Debug)]
pub struct Budget {
    limit: usize,
    used: AtomicUsize,
}

impl Budget {
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(Self {
            limit,
            used: AtomicUsize::new(0),
        })
    }

    /// Takes `n` bytes if they fit.
    fn try_take(&self, n: usize) -> bool {
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |used| {
                used.checked_add(n).filter(|&total| total <= self.limit)
            })
            .is_ok()
    }

    fn give(&self, n: usize) {
        self.used.fetch_sub(n, Ordering::AcqRel);
    }

    /// Bytes held now.
    pub fn used(&self) -> usize {
        self.used.load(Ordering::Acquire)
    }

    pub fn limit(&self) -> usize {
        self.limit
    }
}

/// What one call holds; given back when the request body and the response are both gone.
#[derive(Debug)]
struct Held {
    budget: Arc<Budget>,
    bytes: AtomicUsize,
}

impl Held {
    /// Takes `n` bytes of `what` (request, reply), or says why not with a retry delay.
    fn take_or_refuse(&self, n: usize, what: &str) -> Result<(), ServeError> {
        if self.take(n) {
            return Ok(());
        }
        let mib = |b: usize| b as f64 / (1 << 20) as f64;
        let b = &self.budget;
        Err(ServeError::busy(
            format!(
                "{what} bytes: {:.1} MiB do not fit beside the {:.1} of {:.1} MiB held by calls in progress",
                mib(n),
                mib(b.used()),
                mib(b.limit())
            ),
            RETRY_AFTER,
        ))
    }

    fn take(&self, n: usize) -> bool {
        let ok = self.budget.try_take(n);
        if ok {
            self.bytes.fetch_add(n, Ordering::AcqRel);
        }
        ok
    }

    fn give(&self, n: usize) {
        self.bytes.fetch_sub(n, Ordering::AcqRel);
        self.budget.give(n);
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        self.budget.give(*self.bytes.get_mut());
    }
}

/// Where a gRPC body is in its length-prefixed messages (1 flag byte, 4 length bytes, payload).
#[derive(Debug, Default)]
struct Framing {
    /// Header bytes of the current message seen so far (0..5) and the header itself.
    header: [u8; 5],
    header_len: usize,
    /// Payload bytes still to come of the current message.
    remaining: usize,
    /// Bytes of the messages before the current one not yet given back.
    finished: usize,
    /// Bytes of the current message so far (header included).
    current: usize,
}

impl Framing {
    /// Follows `chunk` through the framing; returns the bytes of messages that ended before it and
    /// that the caller may now give back (a message's bytes are kept until the next one begins).
    fn advance(&mut self, mut chunk: &[u8]) -> usize {
        let mut release = 0;
        while !chunk.is_empty() {
            if self.header_len == 0 && self.remaining == 0 && self.current > 0 {
                // A new message begins: the previous one has been handed to the handler.
                release += self.finished;
                self.finished = self.current;
                self.current = 0;
            }
            if self.header_len < 5 {
                let n = (5 - self.header_len).min(chunk.len());
                self.header[self.header_len..self.header_len + n].copy_from_slice(&chunk[..n]);
                self.header_len += n;
                self.current += n;
                chunk = &chunk[n..];
                if self.header_len == 5 {
                    let len = u32::from_be_bytes(self.header[1..5].try_into().expect("4 bytes"));
                    self.remaining = len as usize;
                    if self.remaining == 0 {
                        self.header_len = 0;
                    }
                }
                continue;
            }
            let n = self.remaining.min(chunk.len());
            self.remaining -= n;
            self.current += n;
            chunk = &chunk[n..];
            if self.remaining == 0 {
                self.header_len = 0;
            }
        }
        release
    }
}

/// A call's share of the budget, in its request extensions: handlers reserve their reply with it.
#[derive(Debug, Clone)]
pub struct CallBytes(Arc<Held>);

impl CallBytes {
    /// Reserves a reply of `bytes` until the call is over, or refuses the call (RESOURCE_EXHAUSTED)
    /// when it does not fit beside what other calls hold. A reply counts twice: while tonic encodes
    /// it, the message and its encoded copy exist at once.
    pub fn reserve(&self, bytes: usize) -> Result<(), ServeError> {
        self.0.take_or_refuse(bytes.saturating_mul(2), "reply")
    }

    /// Holds `bytes` until the call is over (what a stream may buffer), or refuses the call.
    pub fn hold(&self, bytes: usize) -> Result<(), ServeError> {
        self.0.take_or_refuse(bytes, "stream")
    }

    /// The call's share, when the server put one in the request (not for calls made in-process).
    pub fn of<T>(req: &tonic::Request<T>) -> Option<&CallBytes> {
        req.extensions().get::<CallBytes>()
    }
}

/// A request body that counts its bytes against the budget.
struct Counted {
    inner: Body,
    held: Arc<Held>,
    framing: Framing,
}

impl http_body::Body for Counted {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    let n = data.remaining();
                    let release = this.framing.advance(data.chunk());
                    if release > 0 {
                        this.held.give(release);
                    }
                    if let Err(refused) = this.held.take_or_refuse(n, "request") {
                        return Poll::Ready(Some(Err(refused.into())));
                    }
                }
                Poll::Ready(Some(Ok(frame)))
            }
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// A response body that keeps the call's bytes held until it is sent or dropped.
struct Holding {
    inner: Body,
    _held: Arc<Held>,
}

impl http_body::Body for Holding {
    type Data = Bytes;
    type Error = tonic::Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        Pin::new(&mut self.inner).poll_frame(cx)
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// The tower layer that puts every request of the server under one [`Budget`].
#[derive(Clone)]
pub struct BudgetLayer {
    budget: Arc<Budget>,
}

impl BudgetLayer {
    pub fn new(budget: Arc<Budget>) -> Self {
        Self { budget }
    }
}

impl<S> tower_layer::Layer<S> for BudgetLayer {
    type Service = Budgeted<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Budgeted {
            inner,
            budget: self.budget.clone(),
        }
    }
}

#[derive(Clone)]
pub struct Budgeted<S> {
    inner: S,
    budget: Arc<Budget>,
}

impl<S> tower_service::Service<http::Request<Body>> for Budgeted<S>
where
    S: tower_service::Service<http::Request<Body>, Response = http::Response<Body>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future =
        Pin<Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        let held = Arc::new(Held {
            budget: self.budget.clone(),
            bytes: AtomicUsize::new(0),
        });
        let for_response = held.clone();
        let mut req = req;
        req.extensions_mut().insert(CallBytes(held.clone()));
        let req = req.map(|inner| {
            Body::new(Counted {
                inner,
                held,
                framing: Framing::default(),
            })
        });
        let response = self.inner.call(req);
        Box::pin(async move {
            let response = response.await?;
            Ok(response.map(|inner| {
                Body::new(Holding {
                    inner,
                    _held: for_response,
                })
            }))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(len: usize) -> Vec<u8> {
        let mut m = vec![0u8];
        m.extend_from_slice(&(len as u32).to_be_bytes());
        m.extend(std::iter::repeat_n(7u8, len));
        m
    }

    #[test]
    fn framing_gives_back_a_message_once_the_next_begins_whatever_the_chunks() {
        let stream: Vec<u8> = [message(10), message(3), message(0), message(4)].concat();
        for cut in [1, 2, 5, 7, 100] {
            let mut f = Framing::default();
            let released: usize = stream.chunks(cut).map(|c| f.advance(c)).sum();
            // Every message but the last two has been given back (the one before the current is
            // kept until the current one ends and a further one begins).
            assert_eq!(released, 15 + 8, "chunks of {cut}");
            assert_eq!(f.finished + f.current, 5 + 9);
        }
    }

    #[test]
    fn the_budget_refuses_what_does_not_fit_and_gets_it_back_on_drop() {
        let budget = Budget::new(100);
        let held = Held {
            budget: budget.clone(),
            bytes: AtomicUsize::new(0),
        };
        assert!(held.take(60));
        assert!(!held.take(41));
        assert!(held.take(40));
        held.give(50);
        assert_eq!(budget.used(), 50);
        drop(held);
        assert_eq!(budget.used(), 0);
    }
}
