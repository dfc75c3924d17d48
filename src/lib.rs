//! cknet: CKNet (a convolutional Koopman network) for controlled systems seen through pixels.
//!
//! An encoder maps a stack of `c` frames to a latent `z`, a learned linear system `z' = A z + B u`
//! predicts it forward, and a decoder maps latents back to frames. This crate collects pixel data from
//! built-in simulators, trains the network (the paper's Algorithm 1), analyses the learned system and
//! serves it over gRPC.
//!
//! Module map (data flows top to bottom):
//! - [`env`](mod@env): CartPole and MountainCar physics (Gymnasium's), their 600×400 renderer, frame preprocessing.
//! - [`data`]: `cknet collect` (exploring controllers), the safetensors dataset format, the window reader.
//! - [`config`]: what a run is configured with (model sizes, Algorithm 1's hyperparameters, presets).
//! - [`model`]: the network in candle (config, fast CPU convolutions, encoder, decoder, Koopman rollout);
//!   no I/O.
//! - [`analysis`]: eigenvalues, Kalman rank and PBH test of (A, B) with nalgebra.
//! - [`checkpoint`]: the checkpoint file (weights + config + provenance).
//! - [`infer`]: the inference core (encode, roll out, decode, the analysis of (A, B)) on plain slices,
//!   with no transport; the daemon, eval and bench call it.
//! - [`train`]: losses (eqs. 10-16), Adam, the learning-rate schedule, the training loop with validation,
//!   metrics, training curves and resume.
//! - [`eval`]: `cknet eval`, multi-step errors against baselines (hold-last, mean frame, DMDc), plots.
//! - [`serve`]: the gRPC daemon; the only module that knows the wire format.
//! - [`control`]: goals and costs in the task read-out, planners (LQR, CEM), the closed loop against a
//!   simulator seen through pixels (`cknet control`).
//! - [`client`]: clients of the daemon (a controller that plans through it).
//! - [`gather`]: the socket of the daemon's connections and the client's, which sends what h2 writes
//!   between two flushes in one `write`.
//! - [`alloc`]: the global allocator (the system's, large blocks on cache lines, for oneDNN).
//! - [`fsio`], [`tensorfile`], [`imageio`], [`plot`], [`progress`]: atomic writes, the one-entry
//!   safetensors header, PNG helpers, plots, progress bars.
//!
//! The `cknet` binary (`main.rs` with `cli/`, the command line, and `bench/`, the timing harness of
//! `cknet bench`) is built on this library and is not part of it.

pub mod alloc;
pub mod analysis;
pub mod checkpoint;
pub mod client;
pub mod config;
pub mod control;
pub mod data;
pub mod env;
pub mod eval;
pub mod fsio;
pub mod gather;
pub mod goal;
pub mod imageio;
pub mod infer;
pub mod model;
pub mod plot;
pub mod progress;
pub mod serve;
pub mod system;
pub mod tensorfile;
pub mod train;
pub mod wire;

/// Large blocks on cache lines ([`alloc`]), for every binary built on this library.
#[global_allocator]
static GLOBAL: alloc::CacheLines = alloc::CacheLines;

/// Keeps freed tensor memory in the process instead of returning it to the kernel.
///
/// glibc serves every allocation above 32 MB with a fresh `mmap` and unmaps it on free, so each large
/// tensor of a training step cost page faults and TLB shootdowns: a third of the step time in `perf`.
/// Turning `mmap` off and raising the trim threshold took the reference 64×64 training step from
/// 4.7 s to 3.4 s. The binary calls this first thing; it changes nothing on other C libraries.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator tunables; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

/// Flushes subnormal floats to zero on this thread (x86-64: MXCSR's FTZ and DAZ bits; elsewhere a
/// no-op).
///
/// The decoder's activations can sink into the subnormal range, where every multiply-add takes a
/// microcode assist, and a decode took four times as long depending only on the input values. Values below 1.2e-38 carry nothing a frame or a latent needs.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: only sets the flush-to-zero (bit 15) and denormals-are-zero (bit 6) modes of this
    // thread's SSE control register; no memory is touched.
    #[allow(deprecated)]
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}

/// candle's setting for how long its CPU pool's idle workers spin before they park.
const CANDLE_SPIN_LIMIT: &str = "CANDLE_BARRIER_POOL_SPIN_LIMIT";

/// Makes every compute thread flush subnormals: this one and rayon's global pool (which the
/// convolutions and candle use). Call before any parallel work; later calls leave the pool as built.
///
/// Also parks candle's own pool's idle workers at once (unless `CANDLE_BARRIER_POOL_SPIN_LIMIT` is
/// set): by default each spins 25 000 rounds after every candle op, and on two cores that thread
/// takes a core from oneDNN's OpenMP threads in the convolution that follows (docs/NOTES.md,
/// "Kernel choices"); the built-in f32 path and one-frame predicts are unchanged by it.
///
/// And it pins candle's thread count in `RAYON_NUM_THREADS` (unless that is set), leaving rayon's
/// own pool at its default size as before: without it candle counts the physical cores anew on
/// every matrix product, and cknet's gemm on every layer (`candle_core::utils::get_num_threads`
/// then parses `/proc/cpuinfo`: perf of a one-state encode put ~10 % of its samples there).
pub fn init_compute_threads() {
    if std::env::var_os(CANDLE_SPIN_LIMIT).is_none() {
        // Read once, when candle's pool is built on its first parallel op, which is later.
        std::env::set_var(CANDLE_SPIN_LIMIT, "1");
    }
    let mut pool = rayon::ThreadPoolBuilder::new().start_handler(|_| flush_denormals());
    if std::env::var_os(RAYON_THREADS).is_none() {
        let threads = candle_core::utils::get_num_threads();
        std::env::set_var(RAYON_THREADS, threads.to_string());
        // rayon's own default, which the variable would otherwise replace.
        pool = pool.num_threads(std::thread::available_parallelism().map_or(1, |n| n.get()));
    }
    flush_denormals();
    // Fails only if the global pool exists already, in which case its threads keep their mode.
    let _ = pool.build_global();
}

/// The thread count rayon and candle read from the environment.
const RAYON_THREADS: &str = "RAYON_NUM_THREADS";
