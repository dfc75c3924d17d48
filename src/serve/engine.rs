//! The compute pool: model work runs on dedicated threads fed by bounded queues, never on the async
//! runtime; a full queue sheds load instead of growing. Jobs get a [`CancelToken`] that says when the
//! caller went away or its deadline passed.
//!
//! The compute threads are plain threads, not tasks of a rayon pool: a rayon thread that waits for a
//! stolen piece of its job runs any task queued in its pool, so a job could run inside another (an
//! image decode of seconds inside a controller's encode). Their parallel passes go to rayon's global
//! pool. Giving each its own rayon pool instead was measured and did not help served encodes (docs/BENCHMARKS.md,
//! "Serving").
//!
//! Two lanes: jobs that decode PNG/JPEG images (up to seconds each) wait apart from everything else
//! (tensor input, latents, plans, control steps: milliseconds). Threads take the fast lane first, but
//! never more than [`FAST_STREAK`] fast jobs in a row while an image job waits, and each lane is
//! admitted by its own expected wait: a controller's call passes a queue of image decodes instead of
//! being shed behind it, and image calls still progress.

use super::error::{Result, ServeError};
use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Which queue a job waits in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// Milliseconds of work: tensors, latents, plans, control steps.
    Fast = 0,
    /// Decoding PNG/JPEG images: up to seconds per call.
    Images = 1,
}

/// Fast jobs a thread takes in a row while an image job waits.
pub const FAST_STREAK: usize = 4;

/// Threads image jobs may hold at once by default: all but one (at least one), so that a fast call
/// never waits for an image decode to end.
pub fn default_image_threads(workers: usize) -> usize {
    workers.saturating_sub(1).max(1)
}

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
    jobs: AtomicU64,
    queue_us: AtomicU64,
    compute_us: AtomicU64,
}

impl JobTimes {
    fn add(&self, queued: Duration, ran: Duration) {
        self.jobs.fetch_add(1, Ordering::Relaxed);
        self.queue_us
            .fetch_add(queued.as_micros() as u64, Ordering::Relaxed);
        self.compute_us
            .fetch_add(ran.as_micros() as u64, Ordering::Relaxed);
    }

    /// Whether any pool job of the call ran (calls answered on the runtime have no pool times).
    pub fn any(&self) -> bool {
        self.jobs.load(Ordering::Relaxed) > 0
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

/// A fixed set of compute threads behind two bounded queues.
pub struct Pool {
    queue: Arc<Queue>,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    threads: usize,
    capacity: usize,
    closing: Arc<AtomicBool>,
    /// Per lane ([`Lane`] as index).
    loads: [Arc<Load>; 2],
    max_wait: Duration,
}

/// The jobs waiting for a thread, by lane.
struct Queue {
    state: Mutex<Lanes>,
    ready: Condvar,
    /// Threads image jobs may hold at once.
    image_threads: usize,
}

struct Lanes {
    jobs: [VecDeque<Job>; 2],
    /// Fast jobs taken in a row while an image job waited.
    streak: usize,
    open: bool,
    images_running: usize,
}

impl Queue {
    /// The next job for a thread and its lane, or `None` once the queue is closed and empty.
    fn take(&self) -> Option<(Job, Lane)> {
        let mut lanes = self.state.lock().expect("queue lock");
        loop {
            let (fast, images) = (Lane::Fast as usize, Lane::Images as usize);
            let images_ready =
                !lanes.jobs[images].is_empty() && lanes.images_running < self.image_threads;
            let lane =
                if images_ready && (lanes.jobs[fast].is_empty() || lanes.streak >= FAST_STREAK) {
                    lanes.streak = 0;
                    lanes.images_running += 1;
                    Some(Lane::Images)
                } else if !lanes.jobs[fast].is_empty() {
                    lanes.streak += usize::from(images_ready);
                    Some(Lane::Fast)
                } else {
                    None
                };
            if let Some(lane) = lane {
                let job = lanes.jobs[lane as usize]
                    .pop_front()
                    .expect("checked non-empty");
                return Some((job, lane));
            }
            if !lanes.open && lanes.jobs.iter().all(VecDeque::is_empty) {
                return None;
            }
            lanes = self.ready.wait(lanes).expect("queue lock");
        }
    }

    /// An image job ended: its place among the image threads is free again.
    fn image_done(&self) {
        self.state.lock().expect("queue lock").images_running -= 1;
        self.ready.notify_all();
    }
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

    fn jobs(&self) -> usize {
        self.in_pool.load(Ordering::Relaxed)
    }

    fn mean_us(&self) -> u64 {
        self.mean_job_us.load(Ordering::Relaxed)
    }
}

impl Pool {
    /// Jobs of `lane` in the pool now (queued or running) and the moving average of their run time.
    pub fn load(&self, lane: Lane) -> (usize, Duration) {
        let load = &self.loads[lane as usize];
        (load.jobs(), Duration::from_micros(load.mean_us()))
    }

    /// `workers` threads, of which image jobs may hold `image_threads` at once; at most `queue` jobs
    /// wait in each lane beyond the running ones, and none is queued whose expected wait exceeds
    /// `max_wait` (or its own deadline).
    pub fn new(workers: usize, image_threads: usize, queue: usize, max_wait: Duration) -> Self {
        let workers = workers.max(1);
        let image_threads = image_threads.clamp(1, workers);
        let shared = Arc::new(Queue {
            state: Mutex::new(Lanes {
                jobs: [VecDeque::new(), VecDeque::new()],
                streak: 0,
                open: true,
                images_running: 0,
            }),
            ready: Condvar::new(),
            image_threads,
        });
        let handles = (0..workers)
            .map(|i| {
                let queue = shared.clone();
                std::thread::Builder::new()
                    .name(format!("cknet-compute-{i}"))
                    .spawn(move || {
                        crate::flush_denormals();
                        while let Some((job, lane)) = queue.take() {
                            job();
                            if lane == Lane::Images {
                                queue.image_done();
                            }
                        }
                    })
                    .expect("spawning a compute thread")
            })
            .collect();
        Self {
            queue: shared,
            workers: Mutex::new(handles),
            threads: workers,
            capacity: queue,
            closing: Arc::new(AtomicBool::new(false)),
            loads: Default::default(),
            max_wait,
        }
    }

    /// The expected wait of a job queued now in `lane`. A fast job has the threads image jobs do
    /// not hold: it waits for the fast jobs ahead beyond those, and for the first image job to end
    /// when image jobs hold every thread. An image job has `image_threads`: it waits for the image
    /// jobs ahead beyond those.
    fn expected_wait(&self, lane: Lane) -> Duration {
        let [fast, images] = &self.loads;
        let (threads, image_threads) = (self.threads as u64, self.queue.image_threads as u64);
        let (nf, ni) = (fast.jobs() as u64, images.jobs() as u64);
        let (mf, mi) = (fast.mean_us(), images.mean_us());
        let us = match lane {
            Lane::Fast => {
                let free = threads - ni.min(image_threads);
                let behind_images = if free == 0 { mi / (threads + 1) } else { 0 };
                (nf + 1).saturating_sub(free) * mf / free.max(1) + behind_images
            }
            Lane::Images => (ni + 1).saturating_sub(image_threads) * mi / image_threads,
        };
        Duration::from_micros(us)
    }

    /// Runs `f` on a compute thread from the fast lane (see [`Pool::run_in`]).
    pub async fn run<T, F>(&self, deadline: Option<Instant>, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce(&CancelToken) -> Result<T> + Send + 'static,
    {
        self.run_in(Lane::Fast, deadline, f).await
    }

    /// Runs `f` on a compute thread, queued in `lane`. `RESOURCE_EXHAUSTED` when the lane is full or
    /// its expected wait too long; the job is cancelled through its token if this future is dropped.
    pub async fn run_in<T, F>(&self, lane: Lane, deadline: Option<Instant>, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce(&CancelToken) -> Result<T> + Send + 'static,
    {
        self.admit(lane, deadline)?;
        let token = CancelToken {
            closing: Some(self.closing.clone()),
            ..CancelToken::new(deadline)
        };
        let guard = CancelOnDrop(token.clone());
        let (tx, rx) = tokio::sync::oneshot::channel();
        let place = InPool::enter(&self.loads[lane as usize]);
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
            let mut lanes = self.queue.state.lock().expect("queue lock");
            if !lanes.open {
                return Err(ServeError::Unavailable);
            }
            let waiting = &mut lanes.jobs[lane as usize];
            if waiting.len() >= self.capacity {
                drop(lanes);
                return Err(ServeError::busy(
                    format!(
                        "{} requests are already queued for compute; retry with backoff",
                        self.capacity
                    ),
                    self.expected_wait(lane).max(MIN_RETRY),
                ));
            }
            waiting.push_back(job);
        }
        self.queue.ready.notify_one();
        let result = rx
            .await
            .unwrap_or(Err(ServeError::Internal("compute thread stopped".into())));
        drop(guard);
        result
    }

    /// Sheds a job that would wait longer than the pool allows or than its caller has left.
    fn admit(&self, lane: Lane, deadline: Option<Instant>) -> Result<()> {
        let wait = self.expected_wait(lane);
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
        self.queue.state.lock().expect("queue lock").open = false;
        self.queue.ready.notify_all();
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

    /// A job that records its name in `order` after sleeping `ms`.
    fn named(
        order: &Arc<Mutex<Vec<&'static str>>>,
        name: &'static str,
        ms: u64,
    ) -> impl FnOnce(&CancelToken) -> Result<()> + Send + 'static {
        let order = order.clone();
        move |_| {
            std::thread::sleep(Duration::from_millis(ms));
            order.lock().unwrap().push(name);
            Ok(())
        }
    }

    /// 1e-30 · 1e-10 is subnormal (1e-40): zero where subnormals are flushed.
    fn subnormal_product() -> f32 {
        std::hint::black_box(1e-30f32) * std::hint::black_box(1e-10f32)
    }

    #[tokio::test]
    async fn compute_threads_flush_subnormals_to_zero() {
        #[cfg(target_arch = "x86_64")]
        {
            let plain = std::thread::spawn(subnormal_product).join().unwrap();
            assert!(plain > 0.0, "a plain thread keeps subnormals");
            let pool = Pool::new(1, 1, 4, Duration::from_secs(1));
            let product = pool.run(None, |_| Ok(subnormal_product())).await.unwrap();
            assert_eq!(product, 0.0);
        }
    }

    #[tokio::test]
    async fn fast_jobs_pass_queued_image_jobs_but_do_not_starve_them() {
        let pool = Arc::new(Pool::new(1, 1, 64, Duration::from_secs(1)));
        let order = Arc::new(Mutex::new(Vec::new()));
        // Teach the lanes their job times: images ~200 ms, fast ~1 ms.
        pool.run_in(Lane::Images, None, sleeper(200)).await.unwrap();
        pool.run(None, sleeper(1)).await.unwrap();
        let spawn = |lane, name, ms| {
            let (pool, job) = (pool.clone(), named(&order, name, ms));
            tokio::spawn(async move { pool.run_in(lane, None, job).await })
        };
        let mut jobs = vec![spawn(Lane::Images, "image-running", 200)];
        tokio::time::sleep(Duration::from_millis(30)).await;
        jobs.push(spawn(Lane::Images, "image-queued", 10));
        tokio::time::sleep(Duration::from_millis(10)).await;
        // Fast jobs arrive behind a queued image job; each waits only for the running image job.
        for name in ["fast-1", "fast-2", "fast-3", "fast-4", "fast-5", "fast-6"] {
            jobs.push(spawn(Lane::Fast, name, 1));
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        for j in jobs {
            j.await.unwrap().unwrap();
        }
        let order = order.lock().unwrap().clone();
        assert_eq!(
            order,
            [
                "image-running",
                "fast-1",
                "fast-2",
                "fast-3",
                "fast-4",
                "image-queued",
                "fast-5",
                "fast-6"
            ],
            "fast jobs first, but at most FAST_STREAK in a row while an image job waits"
        );
        assert_eq!(pool.load(Lane::Fast).0 + pool.load(Lane::Images).0, 0);
    }

    #[tokio::test]
    async fn image_jobs_leave_a_thread_to_fast_ones() {
        // Two threads, image jobs may hold one: with image jobs queued, a fast job starts at once.
        let pool = Arc::new(Pool::new(2, 1, 64, Duration::from_secs(5)));
        let order = Arc::new(Mutex::new(Vec::new()));
        let spawn = |lane, name, ms| {
            let (pool, job) = (pool.clone(), named(&order, name, ms));
            tokio::spawn(async move { pool.run_in(lane, None, job).await })
        };
        let begun = Instant::now();
        let images = [
            spawn(Lane::Images, "image-1", 150),
            spawn(Lane::Images, "image-2", 150),
        ];
        tokio::time::sleep(Duration::from_millis(20)).await;
        let started = Instant::now();
        pool.run(None, sleeper(1)).await.unwrap();
        assert!(
            started.elapsed() < Duration::from_millis(100),
            "a fast job waited {:?} beside image jobs",
            started.elapsed()
        );
        for j in images {
            j.await.unwrap().unwrap();
        }
        // The image jobs ran one after the other, on one thread: 2 × 150 ms, not 150.
        assert!(
            begun.elapsed() >= Duration::from_millis(290),
            "{:?}",
            begun.elapsed()
        );
        assert_eq!(*order.lock().unwrap(), ["image-1", "image-2"]);
        assert_eq!(pool.load(Lane::Fast).0 + pool.load(Lane::Images).0, 0);
    }

    #[tokio::test]
    async fn each_lane_is_admitted_by_its_own_expected_wait() {
        let pool = Arc::new(Pool::new(1, 1, 64, Duration::from_millis(250)));
        pool.run_in(Lane::Images, None, sleeper(200)).await.unwrap();
        pool.run(None, sleeper(1)).await.unwrap();
        let busy = {
            let pool = pool.clone();
            tokio::spawn(async move { pool.run_in(Lane::Images, None, sleeper(300)).await })
        };
        tokio::time::sleep(Duration::from_millis(30)).await;
        let queued = {
            let pool = pool.clone();
            tokio::spawn(async move { pool.run_in(Lane::Images, None, sleeper(10)).await })
        };
        tokio::time::sleep(Duration::from_millis(30)).await;
        // Two image jobs ahead: ~400 ms for another image job, over 250 ms: shed.
        let err = pool
            .run_in(Lane::Images, None, sleeper(10))
            .await
            .unwrap_err();
        assert!(matches!(err, ServeError::ResourceExhausted { .. }), "{err}");
        // A fast job waits for the running image job only (~100 ms): admitted, and done before the
        // queued image job.
        let started = Instant::now();
        pool.run(None, sleeper(1)).await.unwrap();
        assert!(!queued.is_finished());
        assert!(started.elapsed() < Duration::from_millis(400));
        busy.await.unwrap().unwrap();
        queued.await.unwrap().unwrap();
    }

    #[tokio::test]
    async fn jobs_are_shed_by_their_expected_wait_not_only_by_queue_length() {
        let pool = Arc::new(Pool::new(1, 1, 64, Duration::from_millis(150)));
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
        assert_eq!(pool.load(Lane::Fast).0 + pool.load(Lane::Images).0, 0);
        // A job refused after shutdown gives its place back too.
        pool.shutdown();
        assert!(matches!(
            pool.run(None, sleeper(1)).await,
            Err(ServeError::Unavailable)
        ));
        assert_eq!(pool.load(Lane::Fast).0 + pool.load(Lane::Images).0, 0);
    }
}
