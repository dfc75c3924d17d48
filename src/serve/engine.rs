//! The compute pool: model work runs on dedicated threads fed by a bounded queue, never on the async
//! runtime; a full queue sheds load instead of growing. Jobs get a [`CancelToken`] that says when the
//! caller went away or its deadline passed.

use super::error::{Result, ServeError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Instant;

/// Set when the caller went away (its future was dropped), its deadline passed, or the server's drain
/// ran out of time.
#[derive(Clone)]
pub struct CancelToken {
    cancelled: Arc<AtomicBool>,
    deadline: Option<Instant>,
    /// The pool's: set once, for every job, when the drain timeout is reached.
    closing: Option<Arc<AtomicBool>>,
}

impl CancelToken {
    pub fn new(deadline: Option<Instant>) -> Self {
        Self {
            cancelled: Arc::new(AtomicBool::new(false)),
            deadline,
            closing: None,
        }
    }

    pub fn cancel(&self) {
        self.cancelled.store(true, Ordering::SeqCst);
    }

    /// Whether the job should stop (for the inference core's stop closures).
    pub fn stopped(&self) -> bool {
        self.check().is_err()
    }

    /// A serve error for an inference error; a stop is reported with this token's reason (cancelled
    /// or past the deadline).
    pub fn explain(&self, e: crate::infer::Error) -> ServeError {
        match e {
            crate::infer::Error::Stopped => self.check().err().unwrap_or(ServeError::Cancelled),
            other => other.into(),
        }
    }

    /// The reason to stop, if there is one.
    pub fn check(&self) -> Result<()> {
        if self.cancelled.load(Ordering::Relaxed) {
            return Err(ServeError::Cancelled);
        }
        if self
            .closing
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
        {
            return Err(ServeError::Unavailable);
        }
        if let Some(d) = self.deadline {
            if Instant::now() > d {
                return Err(ServeError::DeadlineExceeded(
                    "the client's grpc-timeout".into(),
                ));
            }
        }
        Ok(())
    }
}

/// Cancels the token when dropped: a handler future dropped by tonic (client cancel) stops its job.
struct CancelOnDrop(CancelToken);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

type Job = Box<dyn FnOnce() + Send>;

/// A fixed set of compute threads behind a bounded queue.
pub struct Pool {
    queue: Mutex<Option<mpsc::SyncSender<Job>>>,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    capacity: usize,
    closing: Arc<AtomicBool>,
}

impl Pool {
    /// `workers` threads; at most `queue` jobs wait beyond the running ones.
    pub fn new(workers: usize, queue: usize) -> Self {
        let (tx, rx) = mpsc::sync_channel::<Job>(queue);
        let rx = Arc::new(Mutex::new(rx));
        let handles = (0..workers.max(1))
            .map(|i| {
                let rx = rx.clone();
                std::thread::Builder::new()
                    .name(format!("cknet-compute-{i}"))
                    .spawn(move || loop {
                        let job = match rx.lock().expect("queue lock").recv() {
                            Ok(job) => job,
                            Err(_) => return,
                        };
                        job();
                    })
                    .expect("spawning a compute thread")
            })
            .collect();
        Self {
            queue: Mutex::new(Some(tx)),
            workers: Mutex::new(handles),
            capacity: queue,
            closing: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Runs `f` on a compute thread. `RESOURCE_EXHAUSTED` when the queue is full; the job is cancelled
    /// through its token if this future is dropped.
    pub async fn run<T, F>(&self, deadline: Option<Instant>, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce(&CancelToken) -> Result<T> + Send + 'static,
    {
        let token = CancelToken {
            closing: Some(self.closing.clone()),
            ..CancelToken::new(deadline)
        };
        let guard = CancelOnDrop(token.clone());
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move || {
            let result = token.check().and_then(|()| {
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&token))).unwrap_or_else(
                    |_| Err(ServeError::Internal("the computation panicked".into())),
                )
            });
            let _ = tx.send(result);
        });
        {
            let queue = self.queue.lock().expect("queue lock");
            let Some(sender) = queue.as_ref() else {
                return Err(ServeError::Unavailable);
            };
            sender.try_send(job).map_err(|e| match e {
                mpsc::TrySendError::Full(_) => ServeError::ResourceExhausted(format!(
                    "{} requests are already queued for compute; retry with backoff",
                    self.capacity
                )),
                mpsc::TrySendError::Disconnected(_) => ServeError::Unavailable,
            })?;
        }
        let result = rx
            .await
            .unwrap_or(Err(ServeError::Internal("compute thread stopped".into())));
        drop(guard);
        result
    }

    /// Tells every running and queued job to stop at its next check (`UNAVAILABLE`): the drain's time
    /// is up.
    pub fn cancel_all(&self) {
        self.closing.store(true, Ordering::SeqCst);
    }

    /// Stops accepting work and waits for the queued and running jobs.
    pub fn shutdown(&self) {
        self.queue.lock().expect("queue lock").take();
        for h in self.workers.lock().expect("workers lock").drain(..) {
            let _ = h.join();
        }
    }
}
