//! `cknet bench`: timings of training steps, inference, loopback RPC latency and a mixed load.

use crate::bench;
use anyhow::Result;
use cknet::config::{Config, Preset};
use cknet::model::RequestedPrecision;
use clap::{Subcommand, ValueEnum};
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum BenchNet {
    Cartpole,
    Mountaincar,
    Tiny,
    /// The PyTorch comparison's reference net (convs 32-64-64-128, MLP 256) at 32x32.
    Reference32,
    /// The PyTorch comparison's reference net at 64x64.
    Reference64,
}

impl BenchNet {
    pub fn config(self) -> Config {
        match self {
            BenchNet::Cartpole => Preset::Cartpole.config(),
            BenchNet::Mountaincar => Preset::Mountaincar.config(),
            BenchNet::Tiny => Preset::Tiny.config(),
            BenchNet::Reference32 => bench::reference_net(32),
            BenchNet::Reference64 => bench::reference_net(64),
        }
    }
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// Time training steps (forward, backward, Adam) on a synthetic batch.
    Train {
        #[arg(long, value_enum, default_value_t = BenchNet::Mountaincar)]
        preset: BenchNet,
        /// Timed steps (after one untimed warm-up step).
        #[arg(long, default_value_t = 5)]
        steps: usize,
        #[arg(long)]
        batch_size: Option<usize>,
        /// The convolutions: auto (f32-onednn where libdnnl.so.2 loads, else f32), f32 (built in),
        /// f32-onednn (oneDNN's f32 convolutions: the same arithmetic, faster) or bf16 (oneDNN's
        /// bf16 ones on AVX512-BF16 or AMX-BF16, the weight gradients f32 where the CPU has no AMX;
        /// slower than f32 on AVX-512 without them, refused without AVX-512). The oneDNN ones need
        /// libdnnl.so.2 (Debian's libdnnl2).
        #[arg(long, default_value_t = RequestedPrecision::Auto)]
        precision: RequestedPrecision,
        /// Instead of timing, write the fresh weights, the synthetic batch and the loss terms on it
        /// (weights.safetensors, batch.safetensors, loss.json) to this folder, for
        /// `benches/pytorch_twin.py --check DIR` to recompute in PyTorch.
        #[arg(long)]
        dump: Option<PathBuf>,
    },
    /// Time inference: encode + 120-step rollout + 120 decoded frames, and latent-only rollouts.
    Predict {
        #[arg(long, value_enum, default_value_t = BenchNet::Mountaincar)]
        preset: BenchNet,
        #[arg(long, default_value_t = 20)]
        repeats: usize,
        #[arg(long, default_value_t = 120)]
        horizon: usize,
        /// Candidate control sequences for the latent-only batch rollout.
        #[arg(long, default_value_t = 64)]
        candidates: usize,
        /// The convolutions: auto (f32-onednn where libdnnl.so.2 loads, else f32), f32 (built in),
        /// f32-onednn (oneDNN's f32 convolutions: the same arithmetic, faster) or bf16 (oneDNN's
        /// bf16 ones on AVX512-BF16 or AMX-BF16, the weight gradients f32 where the CPU has no AMX;
        /// slower than f32 on AVX-512 without them, refused without AVX-512). The oneDNN ones need
        /// libdnnl.so.2 (Debian's libdnnl2).
        #[arg(long, default_value_t = RequestedPrecision::Auto)]
        precision: RequestedPrecision,
    },
    /// Predict and Encode latency over loopback against an in-process daemon (p50/p99): the
    /// transport's floor (a health check, beside the same check on a bare tonic server), then each
    /// Predict case and an Encode of one state (f32 values, then u8 pixels) with its cost over the
    /// floor, timed call for call beside a floor call, and the daemon's own queue and compute times
    /// from its replies. The frames case and the Encodes are also computed in process (the Encodes
    /// back to back and beside floor calls), and the Encodes timed at a controller's rate, one call
    /// per 20 ms, served and in process in turn.
    Serve {
        /// Checkpoint [default: the shipped default model].
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value_t = 2000)]
        calls: usize,
        /// The daemon's convolutions (Encode, frames of Predict): auto, f32, f32-onednn or bf16 (as
        /// `cknet serve --precision`).
        #[arg(long, default_value_t = RequestedPrecision::Auto)]
        precision: RequestedPrecision,
        /// Time only the cases whose name contains this, e.g. "K=1", "frames" or "Encode" (the
        /// transport floor always runs) [default: all].
        #[arg(long)]
        only: Option<String>,
    },
    /// Calls per second per core of each call a controller makes (Encode, Predict K=1 and K=64,
    /// Plan by LQR, MPC and CEM, a Control step): starts `cknet serve` pinned to the first
    /// --daemon-cores CPUs, drives it from the others with --clients closed loops per case, and
    /// divides the calls by the daemon's CPU time. What a fleet is sized by (docs/BENCHMARKS.md).
    Capacity {
        /// Checkpoint [default: the shipped default model].
        #[arg(long)]
        model: Option<PathBuf>,
        /// Seconds per case, after one second of warm-up.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Concurrent clients per case, each one call (or one Control stream) at a time.
        #[arg(long, default_value_t = 4)]
        clients: usize,
        /// CPUs given to the daemon (and its --workers); the clients get the rest.
        #[arg(long, default_value_t = 1)]
        daemon_cores: usize,
        /// The daemon's convolutions (as `cknet serve --precision`).
        #[arg(long, default_value_t = RequestedPrecision::Auto)]
        precision: RequestedPrecision,
        /// Time only the cases whose name contains this, e.g. "Plan" or "Control" [default: all].
        #[arg(long)]
        only: Option<String>,
    },
    /// Mixed load from many concurrent clients against an in-process daemon.
    Load {
        /// Checkpoint [default: the shipped default model].
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value_t = 64)]
        clients: usize,
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
    },
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    let default_model = || PathBuf::from(super::serve::DEFAULT_MODEL);
    match cmd {
        BenchCommand::Train {
            preset,
            batch_size,
            precision,
            dump: Some(dir),
            ..
        } => bench::dump_loss(
            preset.config(),
            batch_size,
            super::resolve_precision(precision)?,
            &dir,
        ),
        BenchCommand::Train {
            preset,
            steps,
            batch_size,
            precision,
            dump: None,
        } => bench::train_steps(
            preset.config(),
            steps,
            batch_size,
            super::resolve_precision(precision)?,
        ),
        BenchCommand::Predict {
            preset,
            repeats,
            horizon,
            candidates,
            precision,
        } => bench::predict(
            preset.config(),
            repeats,
            horizon,
            candidates,
            super::resolve_precision(precision)?,
        ),
        BenchCommand::Serve {
            model,
            calls,
            precision,
            only,
        } => bench::rpc::serve_latency(
            &model.unwrap_or_else(default_model),
            calls,
            super::resolve_precision(precision)?,
            only.as_deref(),
        ),
        BenchCommand::Capacity {
            model,
            seconds,
            clients,
            daemon_cores,
            precision,
            only,
        } => bench::capacity::capacity(bench::capacity::Options {
            model: model.unwrap_or_else(default_model),
            seconds,
            clients: clients.max(1),
            daemon_cores: daemon_cores.max(1),
            precision,
            only,
        }),
        BenchCommand::Load {
            model,
            clients,
            seconds,
        } => bench::rpc::load(&model.unwrap_or_else(default_model), clients, seconds),
    }
}
