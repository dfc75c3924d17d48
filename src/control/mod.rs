//! Control with a learned model: a goal and a cost stated in the task read-out `y = C z + d`, planners
//! that pick controls from a latent (LQR, sampling MPC), and the closed loop against a built-in
//! simulator seen only through its pixels (`cknet control`).
//!
//! Nothing here knows the wire: the daemon's Plan and Control RPCs and `cknet control --model` call
//! the same [`Planner`]; `crate::client` plans through the daemon instead.

pub mod episode;
pub mod lqr;
pub mod mpc;
pub mod response;

use crate::analysis::Readout;
use crate::infer::Inference;
use nalgebra::{DMatrix, DVector};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::sync::Arc;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A task field is malformed; `field` names it.
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error(
        "the model has no task read-out; fit one with `cknet readout --model CKPT --data DIR`"
    )]
    NoReadout,
    #[error("planner: {0}")]
    Planner(String),
    #[error(transparent)]
    Infer(#[from] crate::infer::Error),
}

impl Error {
    fn invalid(field: &str, reason: impl Into<String>) -> Self {
        Self::Invalid {
            field: field.to_string(),
            reason: reason.into(),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// A cost that an environment defines by itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NamedCost {
    /// MountainCar: maximise the car's mechanical energy `v²/2 + (0.0025/3)·sin(3x)` read from the
    /// latent, which pumps the car up the hill (a quadratic cost toward the flag cannot: the car must
    /// first move away from it).
    MountainCarEnergy,
}

impl NamedCost {
    pub fn parse(name: &str) -> Option<Self> {
        match name {
            "mountaincar-energy" => Some(Self::MountainCarEnergy),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::MountainCarEnergy => "mountaincar-energy",
        }
    }
}

/// What to achieve, in read-out space.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    /// Target read-out `y*`, one value per output.
    pub target: Vec<f64>,
    /// Diagonal weights on `y − y*` (non-negative).
    pub q: Vec<f64>,
    /// Weight on `u²` (positive).
    pub r: f64,
    /// Replaces the quadratic stage cost when set.
    pub named: Option<NamedCost>,
    /// Bounds on every control component.
    pub u_min: f64,
    pub u_max: f64,
    /// Planning horizon in steps.
    pub horizon: usize,
}

impl Task {
    /// The default task of each environment: MountainCar pumps energy; CartPole holds the pole upright at
    /// the centre.
    pub fn default_for(env: crate::env::EnvKind, horizon: usize) -> Self {
        match env {
            crate::env::EnvKind::MountainCar => Self {
                target: vec![],
                q: vec![],
                r: 1e-3,
                named: Some(NamedCost::MountainCarEnergy),
                u_min: -1.0,
                u_max: 1.0,
                horizon,
            },
            crate::env::EnvKind::CartPole => Self {
                target: vec![0.0; 4],
                q: vec![1.0, 0.1, 10.0, 0.1],
                r: 0.1,
                named: None,
                u_min: -1.0,
                u_max: 1.0,
                horizon,
            },
        }
    }
}

/// How to plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// The infinite-horizon LQR law around the steady state (bounds by clipping).
    Lqr,
    /// Cross-entropy sampling MPC with the LQR cost-to-go as terminal cost (quadratic tasks).
    Cem(CemSettings),
    /// Box-constrained linear MPC: the quadratic task over the horizon, LQR cost-to-go as terminal
    /// cost, solved exactly as a QP (quadratic tasks only).
    Mpc,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CemSettings {
    pub candidates: usize,
    pub iterations: usize,
    pub elites: usize,
    /// Initial standard deviation of the sampling distribution, in units of the control range.
    pub init_std: f64,
    pub seed: u64,
}

impl Default for CemSettings {
    fn default() -> Self {
        Self {
            candidates: 128,
            iterations: 3,
            elites: 12,
            init_std: 0.5,
            seed: 0,
        }
    }
}

/// A planned control sequence and what the model expects of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// `[h, n]`; the first row is the control to apply now.
    pub controls: Vec<f32>,
    /// Predicted read-outs `[h + 1, m]`, the start first.
    pub readouts: Vec<f64>,
    pub cost: f64,
}

/// The LQR solution a quadratic task gives: steady state, gain, cost-to-go.
#[derive(Debug, Clone)]
pub struct Regulator {
    pub z_star: DVector<f64>,
    pub u_star: DVector<f64>,
    /// `[n, L]`, the law `u = u* − K (z − z*)`.
    pub k: DMatrix<f64>,
    /// `[L, L]` cost-to-go of `z − z*`.
    pub p: DMatrix<f64>,
}

/// Plans for one task with one model; keeps the previous plan to warm-start the next (one per
/// controlled system).
pub struct Planner {
    model: Arc<Inference>,
    task: Task,
    method: Method,
    regulator: Option<Arc<Regulator>>,
    /// Indices of position and velocity in the read-out (energy cost).
    energy_outputs: Option<(usize, usize)>,
    /// Mean of the sampling distribution from the previous plan, `[h, n]`.
    warm: Vec<f64>,
    rng: StdRng,
}

/// LQR solutions of recent tasks, so that a controller calling Plan every step does not solve the
/// DARE every step (about 100 ms at L = 32). The solution depends on the model and on the task's
/// target, q and r only; one cache belongs to one model.
pub struct RegulatorCache {
    entries: std::sync::Mutex<std::collections::VecDeque<(Vec<u64>, Arc<Regulator>)>>,
    capacity: usize,
}

impl RegulatorCache {
    pub fn new(capacity: usize) -> Self {
        Self {
            entries: Default::default(),
            capacity: capacity.max(1),
        }
    }

    fn key(task: &Task) -> Vec<u64> {
        task.target
            .iter()
            .chain(&task.q)
            .chain(std::iter::once(&task.r))
            .map(|v| v.to_bits())
            .chain(std::iter::once(task.target.len() as u64))
            .collect()
    }

    /// The cached solution for `task`, or a new one (solved outside the lock, then remembered).
    pub fn get_or_solve(
        &self,
        model: &Inference,
        readout: &Readout,
        task: &Task,
    ) -> Result<Arc<Regulator>> {
        let key = Self::key(task);
        if let Some((_, r)) = self
            .entries
            .lock()
            .expect("cache lock")
            .iter()
            .find(|(k, _)| *k == key)
        {
            return Ok(r.clone());
        }
        let solved = Arc::new(regulator(model, readout, task)?);
        let mut entries = self.entries.lock().expect("cache lock");
        if entries.len() == self.capacity {
            entries.pop_front();
        }
        entries.push_back((key, solved.clone()));
        Ok(solved)
    }

    pub fn len(&self) -> usize {
        self.entries.lock().expect("cache lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Small diagonal weight on every latent in the LQR state cost, so that directions the read-out
/// does not see stay bounded (and the DARE well posed).
const LATENT_REGULARISATION: f64 = 1e-6;

impl Planner {
    /// Checks the task against the model (sizes, finiteness, signs) and solves the LQR problem for
    /// quadratic tasks.
    pub fn new(model: Arc<Inference>, task: Task, method: Method) -> Result<Self> {
        Self::with_cache(model, task, method, None)
    }

    /// As [`Planner::new`], taking the LQR solution from `cache` when it has solved this task before.
    pub fn with_cache(
        model: Arc<Inference>,
        task: Task,
        method: Method,
        cache: Option<&RegulatorCache>,
    ) -> Result<Self> {
        let readout = model.readout.as_ref().ok_or(Error::NoReadout)?;
        validate(&task, readout, model.controls())?;
        if let Method::Cem(s) = method {
            if s.candidates < 2 || s.elites == 0 || s.elites > s.candidates || s.iterations == 0 {
                return Err(Error::invalid(
                    "cem",
                    format!(
                        "{} candidates, {} elites, {} iterations: need 2 ≤ elites ≤ candidates and ≥ 1 iteration",
                        s.candidates, s.elites, s.iterations
                    ),
                ));
            }
        }
        let energy_outputs = match task.named {
            Some(NamedCost::MountainCarEnergy) => {
                let find = |name: &str| {
                    readout.names.iter().position(|n| n == name).ok_or_else(|| {
                        Error::invalid(
                            "cost",
                            format!("mountaincar-energy needs a `{name}` read-out"),
                        )
                    })
                };
                Some((find("position")?, find("velocity")?))
            }
            None => None,
        };
        let regulator = match (task.named, method) {
            (None, _) => Some(match cache {
                Some(cache) => cache.get_or_solve(&model, readout, &task)?,
                None => Arc::new(regulator(&model, readout, &task)?),
            }),
            (Some(_), Method::Lqr | Method::Mpc) => {
                return Err(Error::invalid(
                    "planner",
                    "LQR and MPC need a quadratic goal; plan a named cost with cem",
                ))
            }
            (Some(_), Method::Cem(_)) => None,
        };
        let seed = match method {
            Method::Cem(s) => s.seed,
            Method::Lqr | Method::Mpc => 0,
        };
        Ok(Self {
            warm: vec![0.0; task.horizon * model.controls()],
            model,
            task,
            method,
            regulator,
            energy_outputs,
            rng: StdRng::seed_from_u64(seed),
        })
    }

    pub fn task(&self) -> &Task {
        &self.task
    }

    pub fn regulator(&self) -> Option<&Regulator> {
        self.regulator.as_deref()
    }

    /// Starts the next CEM plan's sampling from `controls` `[h, n]` (clipped to the bounds).
    pub fn warm_start(&mut self, controls: &[f32]) -> Result<()> {
        if controls.len() != self.warm.len() {
            return Err(Error::invalid(
                "warm_start",
                format!(
                    "{} values, horizon × n needs {}",
                    controls.len(),
                    self.warm.len()
                ),
            ));
        }
        let (lo, hi) = (self.task.u_min, self.task.u_max);
        for (w, &u) in self.warm.iter_mut().zip(controls) {
            *w = (u as f64).clamp(lo, hi);
        }
        Ok(())
    }

    /// Forgets the warm start (a new episode).
    pub fn reset(&mut self) {
        self.warm.iter_mut().for_each(|v| *v = 0.0);
    }

    /// A plan from latent `z0` `[L]`.
    pub fn plan(&mut self, z0: &[f32]) -> Result<Plan> {
        if z0.len() != self.model.latent() {
            return Err(Error::invalid(
                "start",
                format!(
                    "{} values, the latent has {}",
                    z0.len(),
                    self.model.latent()
                ),
            ));
        }
        match self.method {
            Method::Lqr => self.plan_lqr(z0),
            Method::Cem(settings) => self.plan_cem(z0, settings),
            Method::Mpc => self.plan_mpc(z0),
        }
    }

    fn readout(&self) -> &Readout {
        self.model.readout.as_ref().expect("checked in new")
    }

    /// Rolls the LQR law forward on the model for the horizon.
    fn plan_lqr(&mut self, z0: &[f32]) -> Result<Plan> {
        let reg = self
            .regulator
            .as_ref()
            .expect("LQR planners have a regulator");
        let (h, n) = (self.task.horizon, self.model.controls());
        let mut z = z0.to_vec();
        let mut controls = Vec::with_capacity(h * n);
        let mut trajectory = z0.to_vec();
        for _ in 0..h {
            let dz = DVector::from_iterator(z.len(), z.iter().map(|&v| v as f64)) - &reg.z_star;
            let u = &reg.u_star - &reg.k * dz;
            let u: Vec<f32> = u
                .iter()
                .map(|v| v.clamp(self.task.u_min, self.task.u_max) as f32)
                .collect();
            let next = self.model.rollout(&z, &u, 1)?;
            z = next[z.len()..].to_vec();
            trajectory.extend_from_slice(&z);
            controls.extend(u);
        }
        let readouts = self.readout().apply_rows(&trajectory);
        let cost = self.cost(&readouts, &controls, &z);
        Ok(Plan {
            controls,
            readouts,
            cost,
        })
    }

    /// The QP's optimal sequence, rolled out on the model for its read-outs and cost.
    fn plan_mpc(&mut self, z0: &[f32]) -> Result<Plan> {
        let regulator = self
            .regulator
            .as_ref()
            .expect("MPC planners have a regulator");
        let readout = self.readout();
        let (c, d) = (readout.c_matrix(), readout.d_vector());
        let (target, q) = (
            DVector::from_column_slice(&self.task.target),
            DVector::from_column_slice(&self.task.q),
        );
        let problem = mpc::Problem {
            a: &self.model.facts.a,
            b: &self.model.facts.b,
            c: &c,
            d: &d,
            target: &target,
            q: &q,
            r: self.task.r,
            regulator,
            horizon: self.task.horizon,
            u_min: self.task.u_min,
            u_max: self.task.u_max,
        };
        let z = DVector::from_iterator(z0.len(), z0.iter().map(|&v| v as f64));
        let controls: Vec<f32> = problem.solve(&z)?.iter().map(|&u| u as f32).collect();
        let trajectory = self.model.rollout(z0, &controls, self.task.horizon)?;
        let l = z0.len();
        let readouts = self.readout().apply_rows(&trajectory);
        let cost = self.cost(&readouts, &controls, &trajectory[self.task.horizon * l..]);
        Ok(Plan {
            controls,
            readouts,
            cost,
        })
    }

    /// Cross-entropy method: sample candidates around the warm-started mean, keep the best, refit.
    fn plan_cem(&mut self, z0: &[f32], s: CemSettings) -> Result<Plan> {
        let (h, n, l) = (
            self.task.horizon,
            self.model.controls(),
            self.model.latent(),
        );
        let (lo, hi) = (self.task.u_min, self.task.u_max);
        let mut mean = self.warm.clone();
        let mut std = vec![s.init_std * (hi - lo) / 2.0; h * n];
        let mut best: Option<(f64, Vec<f32>, Vec<f64>)> = None;
        // The candidates' read-outs and last latents come from the condensed form, built once for
        // all iterations: two gemms an iteration instead of K rollouts and read-outs.
        let condensed = self.model.condensed(z0, h, true)?;
        let m = self.readout().outputs();
        for _ in 0..s.iterations {
            let mut controls = Vec::with_capacity(s.candidates * h * n);
            for k in 0..s.candidates {
                for i in 0..h * n {
                    // Candidate 0 is the mean itself, so a good warm start is never lost.
                    let noise: f64 = if k == 0 {
                        0.0
                    } else {
                        StandardNormal.sample(&mut self.rng)
                    };
                    controls.push((mean[i] + std[i] * noise).clamp(lo, hi) as f32);
                }
            }
            let outputs = condensed
                .outputs(&controls, s.candidates)
                .expect("built with the read-out");
            let last = condensed.last(&controls, s.candidates);
            let readouts_of = |k: usize| -> Vec<f64> {
                outputs[k * (h + 1) * m..][..(h + 1) * m]
                    .iter()
                    .map(|&y| y as f64)
                    .collect()
            };
            let mut scored: Vec<(f64, usize)> = (0..s.candidates)
                .map(|k| {
                    let u = &controls[k * h * n..(k + 1) * h * n];
                    (self.cost(&readouts_of(k), u, &last[k * l..(k + 1) * l]), k)
                })
                .collect();
            scored.sort_by(|a, b| a.0.total_cmp(&b.0));
            let (top_cost, top) = scored[0];
            if best.as_ref().is_none_or(|b| top_cost < b.0) {
                best = Some((
                    top_cost,
                    controls[top * h * n..(top + 1) * h * n].to_vec(),
                    readouts_of(top),
                ));
            }
            let elites = &scored[..s.elites];
            for i in 0..h * n {
                let values: Vec<f64> = elites
                    .iter()
                    .map(|&(_, k)| controls[k * h * n + i] as f64)
                    .collect();
                let m = values.iter().sum::<f64>() / values.len() as f64;
                let var = values.iter().map(|v| (v - m).powi(2)).sum::<f64>() / values.len() as f64;
                mean[i] = m;
                std[i] = var.sqrt().max(0.02 * (hi - lo));
            }
        }
        let (cost, controls, readouts) = best.expect("at least one iteration");
        // Warm start: the best plan shifted by one step, its last control repeated.
        self.warm = controls[n..]
            .iter()
            .chain(&controls[(h - 1) * n..])
            .map(|&v| v as f64)
            .collect();
        Ok(Plan {
            readouts,
            controls,
            cost,
        })
    }

    /// The task's cost of a trajectory: read-outs `[h + 1, m]` (the start's not counted), controls
    /// `[h, n]`, and the final latent for the LQR cost-to-go.
    fn cost(&self, readouts: &[f64], controls: &[f32], z_end: &[f32]) -> f64 {
        let m = self.readout().outputs();
        let control_cost: f64 = controls
            .iter()
            .map(|&u| self.task.r * (u as f64).powi(2))
            .sum();
        let steps = readouts.chunks_exact(m).skip(1);
        let state_cost: f64 = match self.energy_outputs {
            // Energy is ~1e-3 in the simulator's units; scaled so that r ~ 1e-3 is a light touch.
            Some((x, v)) => steps
                .map(|y| -1e3 * crate::env::MountainCar::energy(y[x], y[v]))
                .sum(),
            None => steps
                .map(|y| {
                    y.iter()
                        .zip(&self.task.target)
                        .zip(&self.task.q)
                        .map(|((y, t), q)| q * (y - t).powi(2))
                        .sum::<f64>()
                })
                .sum(),
        };
        let terminal = self.regulator.as_ref().map_or(0.0, |reg| {
            let dz =
                DVector::from_iterator(z_end.len(), z_end.iter().map(|&v| v as f64)) - &reg.z_star;
            (dz.transpose() * &reg.p * &dz)[(0, 0)]
        });
        state_cost + control_cost + terminal
    }
}

fn validate(task: &Task, readout: &Readout, controls: usize) -> Result<()> {
    let m = readout.outputs();
    if controls == 0 {
        return Err(Error::invalid(
            "model",
            "an unforced model (n = 0) cannot be steered",
        ));
    }
    if task.named.is_none() {
        if task.target.len() != m {
            return Err(Error::invalid(
                "goal.target",
                format!(
                    "{} values, the read-out has {m} ({})",
                    task.target.len(),
                    readout.names.join(", ")
                ),
            ));
        }
        if task.q.len() != m {
            return Err(Error::invalid(
                "weights.q",
                format!("{} values, the read-out has {m}", task.q.len()),
            ));
        }
    }
    if let Some(i) = task.target.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            "goal.target",
            format!("element {i} is not finite"),
        ));
    }
    if let Some(i) = task.q.iter().position(|v| !v.is_finite() || *v < 0.0) {
        return Err(Error::invalid(
            "weights.q",
            format!("element {i} is {}; weights are finite and ≥ 0", task.q[i]),
        ));
    }
    if !(task.r.is_finite() && task.r > 0.0) {
        return Err(Error::invalid(
            "weights.r",
            format!("{} must be finite and > 0", task.r),
        ));
    }
    if !(task.u_min.is_finite() && task.u_max.is_finite() && task.u_min < task.u_max) {
        return Err(Error::invalid(
            "bounds",
            format!("[{}, {}] is not a finite interval", task.u_min, task.u_max),
        ));
    }
    if task.horizon == 0 {
        return Err(Error::invalid("horizon", "must be at least 1"));
    }
    Ok(())
}

/// Steady state and DARE for a quadratic task on the model's (A, B) and read-out.
fn regulator(model: &Inference, readout: &Readout, task: &Task) -> Result<Regulator> {
    let (a, b) = (&model.facts.a, &model.facts.b);
    let c = readout.c_matrix();
    let q = DVector::from_column_slice(&task.q);
    let (z_star, u_star) = lqr::steady_state(
        a,
        b,
        &c,
        &readout.d_vector(),
        &DVector::from_column_slice(&task.target),
        &q,
    )?;
    let l = a.nrows();
    let state_cost = c.transpose() * DMatrix::from_diagonal(&q) * &c
        + DMatrix::identity(l, l) * LATENT_REGULARISATION;
    let control_cost = DMatrix::identity(b.ncols(), b.ncols()) * task.r;
    let sol = lqr::dare(a, b, &state_cost, &control_cost)?;
    Ok(Regulator {
        z_star,
        u_star,
        k: sol.k,
        p: sol.p,
    })
}
