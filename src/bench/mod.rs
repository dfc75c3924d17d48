//! `cknet bench`: training-step and inference timings on synthetic inputs, for the presets and for the
//! reference net compared with PyTorch (convolutions 2→32→64→64→128, MLP 256→32, c' = 1, windows of
//! 11 frame stacks).

mod rpc;

use crate::checkpoint::Checkpoint;
use crate::config::{Config, Preset};
use crate::infer::Inference;
use crate::model::init::fresh_model;
use crate::train::{loss, optim::Adam};
use anyhow::Result;
use candle_core::{Device, Tensor, Var};
use clap::{Subcommand, ValueEnum};
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::time::Instant;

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
        let reference = |size: usize| {
            let mut c = Preset::Mountaincar.config();
            c.name = format!("reference{size}");
            c.model.height = size;
            c.model.width = size;
            c.model.conv_channels = vec![32, 64, 64, 128];
            c.model.mlp_hidden = vec![256];
            c
        };
        match self {
            BenchNet::Cartpole => Preset::Cartpole.config(),
            BenchNet::Mountaincar => Preset::Mountaincar.config(),
            BenchNet::Tiny => Preset::Tiny.config(),
            BenchNet::Reference32 => reference(32),
            BenchNet::Reference64 => reference(64),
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
    },
    /// Predict latency over loopback against an in-process daemon (p50/p99).
    Serve {
        /// Checkpoint [default: the shipped default model].
        #[arg(long)]
        model: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 2000)]
        calls: usize,
    },
    /// Mixed load from many concurrent clients against an in-process daemon.
    Load {
        #[arg(long)]
        model: Option<std::path::PathBuf>,
        #[arg(long, default_value_t = 64)]
        clients: usize,
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
    },
}

/// Median, minimum and maximum of durations in seconds.
pub struct Spread {
    pub median: f64,
    pub min: f64,
    pub max: f64,
}

pub fn spread(mut samples: Vec<f64>) -> Spread {
    samples.sort_by(f64::total_cmp);
    Spread {
        median: samples[samples.len() / 2],
        min: samples[0],
        max: samples[samples.len() - 1],
    }
}

fn uniform(shape: &[usize], device: &Device) -> Result<Tensor> {
    Ok(Tensor::rand(0f32, 1.0, shape, device)?)
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    let default_model = || std::path::PathBuf::from(crate::serve::cli::DEFAULT_MODEL);
    let device = Device::Cpu;
    let threads = candle_core::utils::get_num_threads();
    match cmd {
        BenchCommand::Serve { model, calls } => {
            rpc::serve_latency(&model.unwrap_or_else(default_model), calls)?
        }
        BenchCommand::Load {
            model,
            clients,
            seconds,
        } => rpc::load(&model.unwrap_or_else(default_model), clients, seconds)?,
        BenchCommand::Train {
            preset,
            steps,
            batch_size,
        } => {
            let mut config = preset.config();
            if let Some(b) = batch_size {
                config.train.batch_size = b;
            }
            let (m, t) = (&config.model, &config.train);
            let (varmap, model) = fresh_model(m, 0, &device)?;
            let vars: BTreeMap<String, Var> = varmap
                .data()
                .lock()
                .expect("lock")
                .clone()
                .into_iter()
                .collect();
            let l2: Vec<Tensor> = vars.values().map(|v| v.as_tensor().clone()).collect();
            let mut adam = Adam::new(&vars)?;
            let ms = t.window_steps();
            let batch = loss::Batch {
                frames: uniform(&[t.batch_size, ms + m.stack, m.height, m.width], &device)?,
                controls: Some(Tensor::rand(
                    -1f32,
                    1.0,
                    (t.batch_size, ms, m.controls.max(1)),
                    &device,
                )?),
            };
            let mut times = Vec::new();
            for i in 0..=steps {
                let started = Instant::now();
                let l = loss::losses(&model, &batch, None, t, &l2)?;
                let grads = l.total.backward()?;
                adam.step(&grads, 1e-4)?;
                if i > 0 {
                    times.push(started.elapsed().as_secs_f64());
                }
            }
            let s = spread(times);
            println!(
                "bench train {}: {}x{} c={} batch {} windows of {} stacks, {threads} threads: step median {:.3} s (min {:.3}, max {:.3}), {:.1} windows/s",
                config.name, m.height, m.width, m.stack, t.batch_size, ms + 1, s.median, s.min, s.max,
                t.batch_size as f64 / s.median
            );
        }
        BenchCommand::Predict {
            preset,
            repeats,
            horizon,
            candidates,
        } => {
            let config = preset.config();
            let model = Inference::from_checkpoint(Checkpoint::fresh(config.clone(), 0)?)?;
            let m = &config.model;
            let mut rng = rand::rngs::StdRng::seed_from_u64(0);
            let state: Vec<f32> = (0..model.state_len()).map(|_| rng.random()).collect();
            let u: Vec<f32> = (0..horizon * m.controls)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let mut full = Vec::new();
            for i in 0..=repeats {
                let started = Instant::now();
                let z = model.encode(&state)?.mean;
                let traj = model.predict(&z, &u, 1, horizon)?;
                let frames = model.decode(&traj[m.latent..], &|| false)?;
                std::hint::black_box(frames);
                if i > 0 {
                    full.push(started.elapsed().as_secs_f64());
                }
            }
            let z0 = vec![0.1f32; m.latent];
            let controls = vec![0.5f32; candidates * horizon * m.controls];
            let mut latent = Vec::new();
            for _ in 0..repeats.max(100) {
                let started = Instant::now();
                let out = model.predict(&z0, &controls, candidates, horizon)?;
                std::hint::black_box(out);
                latent.push(started.elapsed().as_secs_f64());
            }
            let (f, l) = (spread(full), spread(latent));
            println!(
                "bench predict {}: encode + {horizon}-step rollout + {horizon} decoded frames: median {:.2} ms (min {:.2}, max {:.2}); latent-only {candidates} candidates x {horizon} steps: median {:.1} us (min {:.1}, max {:.1}); {threads} threads",
                config.name, f.median * 1e3, f.min * 1e3, f.max * 1e3, l.median * 1e6, l.min * 1e6, l.max * 1e6
            );
        }
    }
    Ok(())
}
