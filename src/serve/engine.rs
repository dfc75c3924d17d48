//! The loaded model and the compute pool: candle work runs on dedicated threads fed by a bounded
//! queue, never on the async runtime; a full queue sheds load instead of growing.

use super::error::{Result, ServeError};
use crate::analysis::{self, Controllability, Eigenvalue};
use crate::checkpoint::{Checkpoint, Provenance};
use crate::model::{koopman, Cknet, Config};
use candle_core::{Device, Tensor};
use nalgebra::{Complex, DVector};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Instant;

/// Latents decoded per candle call; cancellation is checked between chunks.
const DECODE_CHUNK: usize = 64;

/// A checkpoint ready to serve: the network, A and B as plain f32 for fast latent rollouts, and the
/// analysis of (A, B), computed once at load.
pub struct LoadedModel {
    pub config: Config,
    pub provenance: Provenance,
    pub net: Cknet,
    pub parameters: usize,
    /// Row-major `[L, L]` and `[L, n]`.
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub a_f64: nalgebra::DMatrix<f64>,
    pub b_f64: nalgebra::DMatrix<f64>,
    pub eigenvalues: Vec<Eigenvalue>,
    pub eigenvectors: Vec<DVector<Complex<f64>>>,
    pub controllability: Controllability,
}

impl LoadedModel {
    pub fn from_checkpoint(ckpt: Checkpoint) -> crate::checkpoint::Result<Self> {
        let device = Device::Cpu;
        let net = ckpt.model(&device)?;
        let (a_f64, b_f64) = ckpt.system_matrices()?;
        let flat = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>());
        let a = flat(&net.a)?;
        let b = match &net.b {
            Some(b) => flat(b)?,
            None => vec![],
        };
        let eigenvalues = analysis::eigenvalues(&a_f64, ckpt.config.model.dt);
        let eigenvectors = analysis::eigenvectors(&a_f64, &eigenvalues);
        let controllability =
            analysis::controllability(&a_f64, &b_f64, ckpt.config.train.rank_tolerance);
        Ok(Self {
            parameters: ckpt.parameter_count(),
            config: ckpt.config,
            provenance: ckpt.provenance,
            net,
            a,
            b,
            a_f64,
            b_f64,
            eigenvalues,
            eigenvectors,
            controllability,
        })
    }

    pub fn latent(&self) -> usize {
        self.config.model.latent
    }

    pub fn controls(&self) -> usize {
        self.config.model.controls
    }

    /// `states` `[N, c, H, W]` → means `[N, L]` and, for variational models, ln σ² `[N, L]`.
    pub fn encode(&self, n: usize, states: Vec<f32>) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
        let m = &self.config.model;
        let x = Tensor::from_vec(states, (n, m.stack, m.height, m.width), self.net.device())?;
        let enc = self.net.encode_cm(&Cknet::to_channel_major(&x)?)?;
        let mean = enc.mean.flatten_all()?.to_vec1()?;
        let log_var = enc
            .log_sigma
            .map(|ls| (ls * 2.0)?.flatten_all()?.to_vec1())
            .transpose()?;
        Ok((mean, log_var))
    }

    /// Latents `[N, L]` → frames `[N, c', H, W]`, in chunks so that `token` can stop it.
    pub fn decode(&self, latents: &[f32], token: &CancelToken) -> Result<Vec<f32>> {
        let l = self.latent();
        let m = &self.config.model;
        let mut out = Vec::with_capacity(latents.len() / l * m.out_channels * m.height * m.width);
        for chunk in latents.chunks(DECODE_CHUNK * l) {
            token.check()?;
            let z = Tensor::from_slice(chunk, (chunk.len() / l, l), self.net.device())?;
            let frames = self.net.decode_cm(&z)?.transpose(0, 1)?.contiguous()?;
            out.extend(frames.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Latent rollout of K candidates from one start: `[K, h + 1, L]`.
    pub fn rollout(
        &self,
        z0: &[f32],
        controls: &[f32],
        candidates: usize,
        horizon: usize,
    ) -> Vec<f32> {
        let starts: Vec<f32> = z0
            .iter()
            .copied()
            .cycle()
            .take(candidates * z0.len())
            .collect();
        koopman::rollout_f32(
            &self.a,
            &self.b,
            self.latent(),
            self.controls(),
            &starts,
            controls,
            horizon,
        )
    }
}

/// Set when the caller went away (its future was dropped) or its deadline passed.
#[derive(Clone)]
pub struct CancelToken {
    cancelled: Arc<AtomicBool>,
    deadline: Option<Instant>,
}

impl CancelToken {
    pub fn new(deadline: Option<Instant>) -> Self {
        Self {
            cancelled: Arc::new(AtomicBool::new(false)),
            deadline,
        }
    }

    pub fn cancel(&self) {
        self.cancelled.store(true, Ordering::SeqCst);
    }

    pub fn check(&self) -> Result<()> {
        if self.cancelled.load(Ordering::Relaxed) {
            return Err(ServeError::Cancelled);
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
        }
    }

    /// Runs `f` on a compute thread. `RESOURCE_EXHAUSTED` when the queue is full; the job is cancelled
    /// through its token if this future is dropped.
    pub async fn run<T, F>(&self, deadline: Option<Instant>, f: F) -> Result<T>
    where
        T: Send + 'static,
        F: FnOnce(&CancelToken) -> Result<T> + Send + 'static,
    {
        let token = CancelToken::new(deadline);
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

    /// Stops accepting work and waits for the queued and running jobs.
    pub fn shutdown(&self) {
        self.queue.lock().expect("queue lock").take();
        for h in self.workers.lock().expect("workers lock").drain(..) {
            let _ = h.join();
        }
    }
}
