//! `cknet collect`: episodes from the simulators under exploring controllers, split and saved.
//!
//! CartPole: an LQR on the true state (the gain comes from the discrete Riccati equation of the
//! simulator's own finite-difference linearisation), tracking a cart set-point redrawn every 40-80 steps
//! in [-1.5, 1.5] m, plus Ornstein-Uhlenbeck noise (σ = 0.35): the pole stays up while the cart travels
//! the track. MountainCar: energy pumping toward a target energy redrawn every 50-120 steps (uniform
//! between the valley floor and a little above the goal's potential), plus Gaussian noise (σ = 0.3):
//! the car sweeps the whole valley in both directions and reaches the goal in some episodes but not all.
//! Episodes are generated in parallel; each has its own RNG seeded from (seed, episode index), so the
//! bytes do not depend on the thread count.

use super::dataset::{write_split, DatasetMeta, EpisodeData, Split, FORMAT_VERSION};
pub use super::dataset::{HoldSegments, PairBranches};
use super::{Error, Result};
use crate::env::{cartpole, mountaincar::MountainCar, EnvKind, Preprocess, Simulator, StartSpec};
use nalgebra::{Matrix1, Matrix4, RowVector4, Vector4};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone)]
pub struct CollectOptions {
    pub env: EnvKind,
    pub out: PathBuf,
    /// Total episodes; `None` takes the paper's Table I (CartPole 250, MountainCar 240).
    pub episodes: Option<usize>,
    pub seed: u64,
    pub preprocess: Preprocess,
    /// Episode length range in steps (inclusive); `None` takes Table I.
    pub steps: Option<(usize, usize)>,
    /// Held ±1 segments mixed into the controller's actions; `None` keeps Table I's data byte for byte.
    pub holds: Option<HoldSegments>,
    /// Paired branches appended to the train split; `None` adds none.
    pub pairs: Option<PairBranches>,
    /// Start states other than the reset distribution's for the episodes (not the pairs' warm-ups);
    /// `None` keeps Table I's.
    pub start: Option<StartSpec>,
    pub progress: bool,
}

/// The hold schedule of one episode, drawn from its own RNG so that episodes without holds keep the
/// bytes they had before holds existed.
struct Holder {
    spec: HoldSegments,
    rng: StdRng,
    left: usize,
    value: f64,
}

impl Holder {
    fn new(spec: HoldSegments, seed: u64) -> Self {
        Self {
            spec,
            rng: StdRng::seed_from_u64(seed ^ 0x4F1D_5E67_0000_0001),
            left: 0,
            value: 0.0,
        }
    }

    /// The held value for this step, if a segment is on.
    fn next(&mut self) -> Option<f64> {
        if self.left == 0 && self.rng.random::<f64>() < self.spec.start_chance() {
            self.left = self
                .rng
                .random_range(self.spec.min_steps..=self.spec.max_steps);
            self.value = if self.rng.random::<bool>() { 1.0 } else { -1.0 };
        }
        (self.left > 0).then(|| {
            self.left -= 1;
            self.value
        })
    }
}

#[derive(Debug, Clone)]
pub struct CollectSummary {
    /// Ordinary episodes of (test, val, train).
    pub episodes: [usize; 3],
    /// Paired branches in the train split (two episodes each, beside `episodes`).
    pub pairs: usize,
    pub frames: usize,
    pub bytes_on_disk: u64,
    pub seconds: f64,
    /// CartPole: episodes ended early because the pole fell; MountainCar: episodes that reached the goal.
    pub notable_episodes: usize,
    pub notable_label: &'static str,
}

impl EnvKind {
    /// Table I: (test, val, train) episodes.
    pub fn table_one_split(self) -> (usize, usize, usize) {
        match self {
            EnvKind::CartPole => (25, 25, 200),
            EnvKind::MountainCar => (20, 20, 200),
        }
    }

    /// Table I: episode length range in steps.
    pub fn table_one_steps(self) -> (usize, usize) {
        match self {
            EnvKind::CartPole => (200, 300),
            EnvKind::MountainCar => (300, 400),
        }
    }

    pub fn controller_description(self) -> &'static str {
        match self {
            EnvKind::CartPole => {
                "LQR on the true state tracking a random cart set-point + OU noise"
            }
            EnvKind::MountainCar => "energy pumping to a redrawn target energy + Gaussian noise",
        }
    }
}

/// Splits `total` episodes in Table I's proportions (test, val, train), each split at least one.
pub fn split_counts(env: EnvKind, total: usize) -> Result<(usize, usize, usize)> {
    let (te, va, tr) = env.table_one_split();
    if total == te + va + tr {
        return Ok((te, va, tr));
    }
    if total < 3 {
        return Err(Error::Options(format!(
            "--episodes must be at least 3 (one per split), got {total}"
        )));
    }
    let share = |k: usize| {
        ((total * k) as f64 / (te + va + tr) as f64)
            .round()
            .max(1.0) as usize
    };
    let (test, val) = (share(te), share(va));
    Ok((test, val, total - test - val))
}

pub fn collect(opts: &CollectOptions) -> Result<CollectSummary> {
    opts.preprocess.validate()?;
    if let Some(h) = &opts.holds {
        h.validate()?;
    }
    if let Some(p) = &opts.pairs {
        p.validate()?;
    }
    if let Some(start) = &opts.start {
        start
            .validate(opts.env)
            .map_err(|e| Error::Options(format!("start: {e}")))?;
    }
    let total = opts.episodes.unwrap_or_else(|| {
        let (a, b, c) = opts.env.table_one_split();
        a + b + c
    });
    let (test, val, train) = split_counts(opts.env, total)?;
    let (min_steps, max_steps) = opts.steps.unwrap_or_else(|| opts.env.table_one_steps());
    if min_steps == 0 || min_steps > max_steps {
        return Err(Error::Options(format!(
            "episode length range {min_steps}..={max_steps} is empty"
        )));
    }
    std::fs::create_dir_all(&opts.out).map_err(crate::fsio::at::<Error>(&opts.out))?;
    let started = std::time::Instant::now();
    let bar = crate::progress::bar(total as u64, "episodes", opts.progress);
    let episodes: Vec<(EpisodeData, bool)> = (0..total)
        .into_par_iter()
        .map(|i| {
            let ep = run_episode(opts, i, min_steps, max_steps);
            bar.inc(1);
            ep
        })
        .collect();
    bar.finish_and_clear();
    let notable_episodes = episodes.iter().filter(|e| e.1).count();
    let mut episodes: Vec<EpisodeData> = episodes.into_iter().map(|e| e.0).collect();
    if let Some(spec) = &opts.pairs {
        let bar = crate::progress::bar(spec.count as u64, "pairs", opts.progress);
        let pairs: Vec<[EpisodeData; 2]> = (0..spec.count)
            .into_par_iter()
            .map(|k| {
                let pair = run_pair(opts, spec, k, min_steps);
                bar.inc(1);
                pair
            })
            .collect();
        bar.finish_and_clear();
        episodes.extend(pairs.into_iter().flatten());
    }

    let mut bytes_on_disk = 0;
    let bounds = [
        (Split::Test, 0, test),
        (Split::Val, test, test + val),
        (Split::Train, test + val, episodes.len()),
    ];
    for (split, a, b) in bounds {
        let meta = DatasetMeta {
            format_version: FORMAT_VERSION,
            dataset_id: dataset_id(opts, total),
            system: crate::system::SystemSpec::builtin(opts.env),
            split,
            seed: opts.seed,
            preprocess: opts.preprocess,
            control_dim: opts.env.control_dim(),
            state_dim: opts.env.state_dim(),
            episodes: b - a,
            frames: 0,
            dt: opts.env.dt(),
            controller: opts.env.controller_description().into(),
            holds: opts.holds,
            pairs: opts.pairs.filter(|_| split == Split::Train),
            start: opts.start.as_ref().map(|s| s.to_string()),
        };
        bytes_on_disk += write_split(&opts.out, &meta, &episodes[a..b])?;
    }
    Ok(CollectSummary {
        episodes: [test, val, train],
        pairs: opts.pairs.map_or(0, |p| p.count),
        frames: episodes
            .iter()
            .map(|e| e.states.len() / opts.env.state_dim())
            .sum(),
        bytes_on_disk,
        seconds: started.elapsed().as_secs_f64(),
        notable_episodes,
        notable_label: match opts.env {
            EnvKind::CartPole => "ended early (pole fell)",
            EnvKind::MountainCar => "reached the goal",
        },
    })
}

/// Names the collection: env, seed, episodes, frame size, and holds and pairs when there are any.
pub fn dataset_id(opts: &CollectOptions, episodes: usize) -> String {
    let p = &opts.preprocess;
    let mut id = format!(
        "{}-s{}-e{episodes}-{}x{}",
        opts.env, opts.seed, p.height, p.width
    );
    if let Some(h) = opts.holds {
        id += &format!("-hold{}x{}-{}", h.share, h.min_steps, h.max_steps);
    }
    if let Some(b) = opts.pairs {
        id += &format!(
            "-pairs{}x{}-hold{}-{}",
            b.count, b.steps, b.min_hold, b.max_hold
        );
    }
    if opts.start.is_some() {
        id += "-start";
    }
    id
}

/// One episode; the flag is [`CollectSummary::notable_episodes`]'s criterion.
fn run_episode(
    opts: &CollectOptions,
    index: usize,
    min_steps: usize,
    max_steps: usize,
) -> (EpisodeData, bool) {
    let episode_seed = opts.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut rng = StdRng::seed_from_u64(episode_seed);
    let mut holder = opts.holds.map(|h| Holder::new(h, episode_seed));
    let steps = rng.random_range(min_steps..=max_steps);
    let mut sim = match &opts.start {
        None => opts.env.reset(&mut rng),
        // `collect` validated the names, and the parser let only finite values in.
        Some(start) => start
            .reset(opts.env, &mut rng)
            .expect("a validated start spec draws a valid state"),
    };
    let mut controller = Controller::new(opts.env, &mut rng);
    let mut ep = EpisodeData::default();
    let record = |sim: &dyn Simulator, ep: &mut EpisodeData| {
        ep.frames.extend(opts.preprocess.apply(&sim.render()));
        ep.states.extend(sim.state());
    };
    record(sim.as_ref(), &mut ep);
    let mut flag = false;
    for _ in 0..steps {
        // Stored as f32, so apply the f32 value: the recorded data replay exactly.
        let action = controller.act(&sim.state(), &mut rng);
        let held = holder.as_mut().and_then(Holder::next);
        let u = held.unwrap_or(action) as f32;
        let outcome = sim.step(u as f64);
        ep.controls.push(u);
        record(sim.as_ref(), &mut ep);
        if outcome.terminated {
            flag = true;
            // A fallen pole ends a CartPole episode; MountainCar data goes on past the goal.
            if opts.env == EnvKind::CartPole {
                break;
            }
        }
    }
    (ep, flag)
}

/// Pair `k`: the data controller runs from a reset for a random warm-up (as long as an episode at
/// most), then the simulator state is branched; each branch holds its sign for the same number of
/// steps and then follows the same controller with the same noise. Seeded from (seed, k) apart from
/// the episodes' seeds.
fn run_pair(
    opts: &CollectOptions,
    spec: &PairBranches,
    k: usize,
    max_warmup: usize,
) -> [EpisodeData; 2] {
    let pair_seed =
        (opts.seed ^ 0x5041_4952_0000_0000) ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
    let mut rng = StdRng::seed_from_u64(pair_seed);
    let record = |sim: &dyn Simulator, ep: &mut EpisodeData| {
        ep.frames.extend(opts.preprocess.apply(&sim.render()));
        ep.states.extend(sim.state());
    };
    // The warm-up renders only the frames the pair shares. A CartPole warm-up whose pole falls is
    // drawn again.
    let (shared, controller, hold) = loop {
        let warmup = rng.random_range(spec.prefix - 1..=max_warmup.max(spec.prefix - 1));
        let mut sim = opts.env.reset(&mut rng);
        let mut controller = Controller::new(opts.env, &mut rng);
        let mut shared = EpisodeData::default();
        let first_kept = warmup + 1 - spec.prefix;
        let mut fell = false;
        for t in 0..=warmup {
            if t >= first_kept {
                record(sim.as_ref(), &mut shared);
            }
            if t == warmup {
                break;
            }
            let u = controller.act(&sim.state(), &mut rng) as f32;
            if t >= first_kept {
                shared.controls.push(u);
            }
            fell |= sim.step(u as f64).terminated && opts.env == EnvKind::CartPole;
        }
        if !fell {
            break (
                shared,
                controller,
                rng.random_range(spec.min_hold..=spec.max_hold),
            );
        }
    };
    let n = opts.env.state_dim();
    let branch_state = shared.states[shared.states.len() - n..].to_vec();
    let branch = |sign: f64| {
        let mut sim = opts
            .env
            .simulator(&branch_state)
            .expect("a recorded state rebuilds its simulator");
        let (mut controller, mut rng) = (controller.clone(), rng.clone());
        let mut ep = shared.clone();
        for j in 0..spec.steps {
            let action = controller.act(&sim.state(), &mut rng);
            let u = if j < hold { sign } else { action } as f32;
            let outcome = sim.step(u as f64);
            ep.controls.push(u);
            record(sim.as_ref(), &mut ep);
            if outcome.terminated && opts.env == EnvKind::CartPole {
                break;
            }
        }
        ep
    };
    let (mut plus, mut minus) = (branch(1.0), branch(-1.0));
    // Both branches keep the length of the shorter one, so that every window fits both.
    let frames = plus.controls.len().min(minus.controls.len()) + 1;
    for ep in [&mut plus, &mut minus] {
        let frame_bytes = ep.frames.len() / (ep.controls.len() + 1);
        ep.frames.truncate(frames * frame_bytes);
        ep.states.truncate(frames * n);
        ep.controls.truncate(frames - 1);
    }
    [plus, minus]
}

#[derive(Clone)]
enum Controller {
    CartPole {
        gain: RowVector4<f64>,
        setpoint: f64,
        until_redraw: usize,
        noise: f64,
    },
    MountainCar {
        target_energy: f64,
        until_redraw: usize,
    },
}

impl Controller {
    fn new(env: EnvKind, rng: &mut StdRng) -> Self {
        match env {
            EnvKind::CartPole => Controller::CartPole {
                gain: cartpole_lqr_gain(),
                setpoint: 0.0,
                until_redraw: rng.random_range(40..=80),
                noise: 0.0,
            },
            EnvKind::MountainCar => Controller::MountainCar {
                target_energy: draw_target_energy(rng),
                until_redraw: rng.random_range(50..=120),
            },
        }
    }

    fn act(&mut self, state: &[f64], rng: &mut StdRng) -> f64 {
        let gauss =
            |rng: &mut StdRng, sigma: f64| Normal::new(0.0, sigma).expect("sigma > 0").sample(rng);
        match self {
            Controller::CartPole {
                gain,
                setpoint,
                until_redraw,
                noise,
            } => {
                *until_redraw -= 1;
                if *until_redraw == 0 {
                    *setpoint = rng.random_range(-1.5..=1.5);
                    *until_redraw = rng.random_range(40..=80);
                }
                // Ornstein-Uhlenbeck exploration noise, stationary σ = 0.35.
                *noise += -0.15 * *noise + gauss(rng, 0.35 * (1.0f64 - 0.85 * 0.85).sqrt());
                let error = Vector4::new(
                    (state[0] - *setpoint).clamp(-0.5, 0.5),
                    state[1],
                    state[2],
                    state[3],
                );
                (-(*gain * error)[0] + *noise).clamp(-1.0, 1.0)
            }
            Controller::MountainCar {
                target_energy,
                until_redraw,
            } => {
                *until_redraw -= 1;
                if *until_redraw == 0 {
                    *target_energy = draw_target_energy(rng);
                    *until_redraw = rng.random_range(50..=120);
                }
                let (x, v) = (state[0], state[1]);
                let direction = if v >= 0.0 { 1.0 } else { -1.0 };
                let deficit = *target_energy - MountainCar::energy(x, v);
                let u = if deficit > 0.0 {
                    direction
                } else {
                    -direction * (deficit.abs() / 2e-4).min(1.0)
                };
                (u + gauss(rng, 0.3)).clamp(-1.0, 1.0)
            }
        }
    }
}

/// Between the valley floor (-8.3e-4) and a little above the goal's potential (8.1e-4).
fn draw_target_energy(rng: &mut StdRng) -> f64 {
    rng.random_range(-7.0e-4..=1.0e-3)
}

/// Discrete LQR gain (in units of the normalised control) for the simulator linearised at upright,
/// Q = diag(1, 1, 10, 1), R = 1, from iterating the Riccati equation to convergence.
pub fn cartpole_lqr_gain() -> RowVector4<f64> {
    let f = |s: [f64; 4], u: f64| {
        let mut sim = cartpole::CartPole::new(s);
        sim.step(u);
        Vector4::from(sim.state)
    };
    let eps = 1e-6;
    let base = f([0.0; 4], 0.0);
    let mut a = Matrix4::zeros();
    for j in 0..4 {
        let mut s = [0.0; 4];
        s[j] = eps;
        a.set_column(j, &((f(s, 0.0) - base) / eps));
    }
    let b = (f([0.0; 4], eps) - base) / eps;
    let q = Matrix4::from_diagonal(&Vector4::new(1.0, 1.0, 10.0, 1.0));
    let r = Matrix1::new(1.0);
    let mut p = q;
    let mut k = RowVector4::zeros();
    for _ in 0..10_000 {
        let s = r + b.transpose() * p * b;
        k = (b.transpose() * p * a) / s[0];
        let next = q + a.transpose() * p * (a - b * k);
        let done = (next - p).abs().max() < 1e-10;
        p = next;
        if done {
            break;
        }
    }
    k
}

/// A contact sheet: `rows` episodes from `path`'s split, `cols` frames each, evenly spaced.
pub fn preview(dataset: &super::Dataset, rows: usize, cols: usize, out: &Path) -> Result<()> {
    let (h, w) = dataset.frame_size();
    let rows = rows.min(dataset.episodes()).max(1);
    let gap = 2;
    let mut sheet = image::GrayImage::from_pixel(
        (cols * (w + gap) + gap) as u32,
        (rows * (h + gap) + gap) as u32,
        image::Luma([96]),
    );
    for r in 0..rows {
        let e = r * dataset.episodes() / rows;
        let len = dataset.episode_len(e);
        for c in 0..cols {
            let t = c * (len - 1) / (cols - 1).max(1);
            let frame = dataset.frame(e, t);
            for y in 0..h {
                for x in 0..w {
                    sheet.put_pixel(
                        (gap + c * (w + gap) + x) as u32,
                        (gap + r * (h + gap) + y) as u32,
                        image::Luma([frame[y * w + x]]),
                    );
                }
            }
        }
    }
    crate::imageio::save_png_atomic(&image::DynamicImage::ImageLuma8(sheet), out)
        .map_err(crate::fsio::at(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lqr_gain_stabilises_the_linearised_pole() {
        let k = cartpole_lqr_gain();
        let mut sim = cartpole::CartPole::new([0.0, 0.0, 0.1, 0.0]);
        for _ in 0..500 {
            let u = (-(k * Vector4::from(sim.state))[0]).clamp(-1.0, 1.0);
            assert!(!sim.step(u).terminated, "pole fell at {:?}", sim.state);
        }
        assert!(sim.state[2].abs() < 1e-3, "theta {}", sim.state[2]);
    }

    #[test]
    fn split_counts_follow_table_one() {
        assert_eq!(split_counts(EnvKind::CartPole, 250).unwrap(), (25, 25, 200));
        assert_eq!(
            split_counts(EnvKind::MountainCar, 240).unwrap(),
            (20, 20, 200)
        );
        let (a, b, c) = split_counts(EnvKind::CartPole, 10).unwrap();
        assert_eq!(a + b + c, 10);
        assert!(a >= 1 && b >= 1 && c >= 1);
        assert!(split_counts(EnvKind::CartPole, 2).is_err());
    }
}
