//! The compute pool: model work runs on dedicated threads fed by a bounded queue, never on the async
//! runtime; a full queue sheds load instead of growing. Jobs get a [`CancelToken`] that says when the
//! caller went away or its deadline passed.

use super::error::{Result, ServeError};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// The shortest retry delay a shed call is told to wait (`RetryInfo`).
const MIN_RETRY: Duration = Duration::from_millis(10);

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

/// Microseconds a call's pool jobs spent waiting for a thread and running, summed over its jobs.
#[derive(Debug, Default)]
pub struct JobTimes {
    queue_us: AtomicU64,
    compute_us: AtomicU64,
}

impl JobTimes {
    fn add(&self, queued: Duration, ran: Duration) {
        self.queue_us
            .fetch_add(queued.as_micros() as u64, Ordering::Relaxed);
        self.compute_us
            .fetch_add(ran.as_micros() as u64, Ordering::Relaxed);
    }

    /// (queue µs, compute µs).
    pub fn get(&self) -> (u64, u64) {
        (
            self.queue_us.load(Ordering::Relaxed),
            self.compute_us.load(Ordering::Relaxed),
        )
    }
}

tokio::task_local! {
    /// The timer of the call whose future runs now, if it keeps one (`serve::call::Call::timed`).
    pub static JOB_TIMES: Arc<JobTimes>;
}

/// A fixed set of compute threads behind a bounded queue.
pub struct Pool {
    queue: Mutex<Option<mpsc::SyncSender<Job>>>,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    threads: usize,
    capacity: usize,
    closing: Arc<AtomicBool>,
    load: Arc<Load>,
    max_wait: Duration,
}

/// What the pool knows of its load: jobs queued or running, and a moving average of how long a job
/// runs, from which the wait of a new job is estimated.
#[derive(Default)]
struct Load {
    in_pool: AtomicUsize,
    /// Exponential moving average of job run time, in microseconds.
    mean_job_us: AtomicU64,
}

/// A job's place in [`Load::in_pool`], given back when dropped: after the job ran, or when it was
/// refused or discarded unrun.
struct InPool(Arc<Load>);

impl InPool {
    fn enter(load: &Arc<Load>) -> Self {
        load.in_pool.fetch_add(1, Ordering::Relaxed);
        Self(load.clone())
    }
}

impl Drop for InPool {
    fn drop(&mut self) {
        self.0.in_pool.fetch_sub(1, Ordering::Relaxed);
    }
}

impl Load {
    fn record(&self, ran: Duration) {
        let sample = ran.as_micros().min(u64::MAX as u128) as u64;
        let _ = self
            .mean_job_us
            .fetch_update(Ordering::Relaxed, Ordering::Relaxed, |mean| {
                Some(if mean == 0 {
                    sample
                } else {
                    // Weight 1/8 for the new sample.
                    mean - mean / 8 + sample / 8
                })
            });
    }

    /// The expected wait of a job queued now on `threads` threads: none while a thread is free, else
    /// one mean job time per `threads` jobs ahead of it.
    fn expected_wait(&self, threads: usize) -> Duration {
        let threads = threads.max(1) as u64;
        let ahead = (self.in_pool.load(Ordering::Relaxed) as u64 + 1).saturating_sub(threads);
        let mean = self.mean_job_us.load(Ordering::Relaxed);
        Duration::from_micros(ahead.saturating_mul(mean) / threads)
    }
}

impl Pool {
    /// Jobs in the pool now (queued or running) and the moving average of a job's run time.
    pub fn load(&self) -> (usize, Duration) {
        (
            self.load.in_pool.load(Ordering::Relaxed),
            Duration::from_micros(self.load.mean_job_us.load(Ordering::Relaxed)),
        )
    }

    /// `workers` threads; at most `queue` jobs wait beyond the running ones, and none is queued whose
    /// expected wait exceeds `max_wait` (or its own deadline).
    pub fn new(workers: usize, queue: usize, max_wait: Duration) -> Self {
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
            threads: workers.max(1),
            capacity: queue,
            closing: Arc::new(AtomicBool::new(false)),
            load: Arc::default(),
            max_wait,
        }
    }

    /// Runs `f` on a compute thread. `RESOURCE_EXHAUSTED` when the queue is full; the job is cancelled
    /// through its token if this future is dropped.
    pub async fn run<T, F>(&self, deadline: Option<Instant>, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce(&CancelToken) -> Result<T> + Send + 'static,
    {
        self.admit(deadline)?;
        let token = CancelToken {
            closing: Some(self.closing.clone()),
            ..CancelToken::new(deadline)
        };
        let guard = CancelOnDrop(token.clone());
        let (tx, rx) = tokio::sync::oneshot::channel();
        let place = InPool::enter(&self.load);
        let times = JOB_TIMES.try_with(Arc::clone).ok();
        let queued = Instant::now();
        let job: Job = Box::new(move || {
            let started = Instant::now();
            let result = token.check().and_then(|()| {
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| f(&token))).unwrap_or_else(
                    |_| Err(ServeError::Internal("the computation panicked".into())),
                )
            });
            let ran = started.elapsed();
            place.0.record(ran);
            drop(place);
            if let Some(t) = &times {
                t.add(started - queued, ran);
            }
            let _ = tx.send(result);
        });
        {
            let queue = self.queue.lock().expect("queue lock");
            let Some(sender) = queue.as_ref() else {
                return Err(ServeError::Unavailable);
            };
            sender.try_send(job).map_err(|e| match e {
                mpsc::TrySendError::Full(_) => ServeError::busy(
                    format!(
                        "{} requests are already queued for compute; retry with backoff",
                        self.capacity
                    ),
                    self.load.expected_wait(self.threads).max(MIN_RETRY),
                ),
                mpsc::TrySendError::Disconnected(_) => ServeError::Unavailable,
            })?;
        }
        let result = rx
            .await
            .unwrap_or(Err(ServeError::Internal("compute thread stopped".into())));
        drop(guard);
        result
    }

    /// Sheds a job that would wait longer than the pool allows or than its caller has left.
    fn admit(&self, deadline: Option<Instant>) -> Result<()> {
        let wait = self.load.expected_wait(self.threads);
        if let Some(d) = deadline {
            if Instant::now() + wait > d {
                return Err(ServeError::busy(
                    format!(
                        "the expected wait for a compute thread ({} ms) is longer than the call's deadline",
                        wait.as_millis()
                    ),
                    wait.max(MIN_RETRY),
                ));
            }
        }
        if wait > self.max_wait {
            return Err(ServeError::busy(
                format!(
                    "the expected wait for a compute thread is {} ms, over the daemon's {} ms; retry with backoff",
                    wait.as_millis(),
                    self.max_wait.as_millis()
                ),
                // Until the queue ahead has drained below the bound, at this pace.
                (wait - self.max_wait).max(MIN_RETRY),
            ));
        }
        Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    fn sleeper(ms: u64) -> impl FnOnce(&CancelToken) -> Result<()> + Send + 'static {
        move |_| {
            std::thread::sleep(Duration::from_millis(ms));
            Ok(())
        }
    }

    #[tokio::test]
    async fn jobs_are_shed_by_their_expected_wait_not_only_by_queue_length() {
        let pool = Arc::new(Pool::new(1, 64, Duration::from_millis(150)));
        // Teach the pool that a job takes about 100 ms; an idle pool admits at once.
        pool.run(None, sleeper(100)).await.unwrap();
        let busy = {
            let pool = pool.clone();
            tokio::spawn(async move { pool.run(None, sleeper(300)).await })
        };
        tokio::time::sleep(Duration::from_millis(30)).await;
        // One job ahead: 100 ms expected, admitted.
        let second = {
            let pool = pool.clone();
            tokio::spawn(async move { pool.run(None, sleeper(10)).await })
        };
        tokio::time::sleep(Duration::from_millis(30)).await;
        // Two ahead: 200 ms expected, over 150 ms, shed with far fewer than 64 queued.
        let err = pool.run(None, sleeper(10)).await.unwrap_err();
        assert!(matches!(err, ServeError::ResourceExhausted { .. }), "{err}");
        assert!(err.to_string().contains("expected wait"), "{err}");
        // A deadline nearer than the expected wait is shed too.
        let soon = Instant::now() + Duration::from_millis(50);
        let err = pool.run(Some(soon), sleeper(10)).await.unwrap_err();
        assert!(err.to_string().contains("deadline"), "{err}");
        busy.await.unwrap().unwrap();
        second.await.unwrap().unwrap();
        pool.run(None, sleeper(1)).await.unwrap();
        // Every place was given back, shed jobs' included.
        assert_eq!(pool.load.in_pool.load(Ordering::Relaxed), 0);
        // A job refused after shutdown gives its place back too.
        pool.shutdown();
        assert!(matches!(
            pool.run(None, sleeper(1)).await,
            Err(ServeError::Unavailable)
        ));
        assert_eq!(pool.load.in_pool.load(Ordering::Relaxed), 0);
    }
}
