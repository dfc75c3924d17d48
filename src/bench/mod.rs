//! `cknet bench`: training-step and inference timings on synthetic inputs, for the presets and for the
//! reference net compared with PyTorch (convolutions 2→32→64→64→128, MLP 256→32, c' = 1, windows of
//! 11 frame stacks).

pub mod capacity;
pub mod rpc;

use anyhow::Result;
use candle_core::{Device, Tensor, Var};
use cknet::checkpoint::Checkpoint;
use cknet::config::{Config, Preset};
use cknet::infer::Inference;
use cknet::model::init::fresh_model;
use cknet::model::Precision;
use cknet::train::{loss, optim::Adam};
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::time::Instant;

/// Percentile `p` of sorted samples (NaN for none).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Current and peak resident set in MiB of process `pid` ("self" for this one), from Linux's
/// `/proc/PID/status`; NaN where it cannot be read.
pub fn rss_mib(pid: &str) -> (f64, f64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<f64>().ok())
            .map_or(f64::NAN, |kb| kb / 1024.0)
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// The PyTorch comparison's reference net (convs 32-64-64-128, MLP 256) at `size`×`size`.
pub fn reference_net(size: usize) -> Config {
    let mut c = Preset::Mountaincar.config();
    c.name = format!("reference{size}");
    c.model.height = size;
    c.model.width = size;
    c.model.conv_channels = vec![32, 64, 64, 128];
    c.model.mlp_hidden = vec![256];
    c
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

/// A fresh model of `config` (seed 0) in `precision`, its variables by name, and a synthetic batch.
struct Bench {
    model: cknet::model::Cknet,
    vars: BTreeMap<String, Var>,
    batch: loss::Batch,
}

fn bench_setup(config: &Config, precision: Precision) -> Result<Bench> {
    let device = Device::Cpu;
    let (m, t) = (&config.model, &config.train);
    let (varmap, mut model) = fresh_model(m, 0, &device)?;
    model.set_precision(precision)?;
    let vars: BTreeMap<String, Var> = varmap
        .data()
        .lock()
        .expect("lock")
        .clone()
        .into_iter()
        .collect();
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
    Ok(Bench { model, vars, batch })
}

/// `cknet bench train`: times `steps` training steps (after one untimed warm-up) of `config` on a
/// synthetic batch and prints the spread.
pub fn train_steps(
    mut config: Config,
    steps: usize,
    batch_size: Option<usize>,
    precision: Precision,
) -> Result<()> {
    let threads = candle_core::utils::get_num_threads();
    if let Some(b) = batch_size {
        config.train.batch_size = b;
    }
    let Bench { model, vars, batch } = bench_setup(&config, precision)?;
    let (m, t) = (&config.model, &config.train);
    let l2 = cknet::train::l2_parameters(&vars);
    let mut adam = Adam::new(&vars)?;
    let ms = t.window_steps();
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
                "bench train {}: {}x{} c={} batch {} windows of {} stacks, {precision}, {threads} threads: step median {:.3} s (min {:.3}, max {:.3}), {:.1} windows/s",
                config.name, m.height, m.width, m.stack, t.batch_size, ms + 1, s.median, s.min, s.max,
                t.batch_size as f64 / s.median
            );
    Ok(())
}

/// The metadata entry of `bench train --dump`'s safetensors files.
const DUMP_FORMAT: &str = "cknet-bench-dump";

/// `cknet bench train --dump DIR`: the fresh weights, the synthetic batch and the loss terms on it,
/// so that the PyTorch twin can show it computes the same loss (`benches/pytorch_twin.py --check`).
pub fn dump_loss(
    mut config: Config,
    batch_size: Option<usize>,
    precision: Precision,
    dir: &std::path::Path,
) -> Result<()> {
    use anyhow::Context;
    if let Some(b) = batch_size {
        config.train.batch_size = b;
    }
    let Bench { model, vars, batch } = bench_setup(&config, precision)?;
    let l = loss::losses(
        &model,
        &batch,
        None,
        &config.train,
        &cknet::train::l2_parameters(&vars),
    )?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // Written whole or not at all, as every file cknet writes (the twin would read a torn file).
    let write = |name: &str, tensors: &std::collections::BTreeMap<String, Tensor>| -> Result<()> {
        let bytes =
            cknet::checkpoint::encode_tensors(tensors, DUMP_FORMAT, &serde_json::json!({}))?;
        let path = dir.join(name);
        cknet::fsio::atomic_write(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))
    };
    let weights = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    write("weights.safetensors", &weights)?;
    let mut data = std::collections::BTreeMap::from([("frames".to_string(), batch.frames.clone())]);
    if let Some(u) = &batch.controls {
        data.insert("controls".into(), u.clone());
    }
    write("batch.safetensors", &data)?;
    let scalar = |t: &Tensor| -> Result<f64> { Ok(t.to_scalar::<f32>()? as f64) };
    let terms = serde_json::json!({
        "net": config.name,
        "precision": precision.to_string(),
        "linear": scalar(&l.linear)?,
        "recon": scalar(&l.recon)?,
        "pred": scalar(&l.pred)?,
        "l2": scalar(&l.l2)?,
        "total": scalar(&l.total)?,
    });
    let path = dir.join("loss.json");
    cknet::fsio::atomic_write(&path, serde_json::to_string_pretty(&terms)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    println!("bench train --dump: {} ({terms})", dir.display());
    Ok(())
}

/// `cknet bench predict`: times encode + `horizon`-step rollout + decoded frames, and latent-only
/// rollouts of `candidates` control sequences, on fresh weights of `config`.
pub fn predict(
    config: Config,
    repeats: usize,
    horizon: usize,
    candidates: usize,
    precision: Precision,
) -> Result<()> {
    let threads = candle_core::utils::get_num_threads();
    let mut model = Inference::from_checkpoint(Checkpoint::fresh(config.clone(), 0)?)?;
    model.net.set_precision(precision)?;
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
                "bench predict {}: encode + {horizon}-step rollout + {horizon} decoded frames: median {:.2} ms (min {:.2}, max {:.2}); latent-only {candidates} candidates x {horizon} steps: median {:.1} us (min {:.1}, max {:.1}); {precision}, {threads} threads",
                config.name, f.median * 1e3, f.min * 1e3, f.max * 1e3, l.median * 1e6, l.min * 1e6, l.max * 1e6
            );
    Ok(())
}
