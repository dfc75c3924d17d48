//! Control with a learned model: a goal and a cost stated in the task read-out `y = C z + d`, planners
//! that pick controls from a latent (LQR, sampling MPC), and the closed loop against a built-in
//! simulator seen only through its pixels (`cknet control`).
//!
//! Nothing here knows the wire: the daemon's Plan and Control RPCs and `cknet control --model` call
//! the same [`Planner`]; `crate::client` plans through the daemon instead.

pub mod episode;
pub mod lqr;
pub mod mpc;
pub mod reference;
pub mod response;
pub mod tracking;

use crate::analysis::Readout;
use crate::goal::Goal;
pub use crate::goal::PlannerKind;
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

impl From<crate::goal::Error> for Error {
    fn from(e: crate::goal::Error) -> Self {
        Self::Invalid {
            field: e.field,
            reason: e.reason,
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// What to achieve: a goal on the read-out (see [`crate::goal`]), the control bounds and the
/// horizon.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    pub goal: Goal,
    /// Bounds of each control component (one value each, or one for all).
    pub u_min: Vec<f64>,
    pub u_max: Vec<f64>,
    /// Planning horizon in steps.
    pub horizon: usize,
    /// CEM: add the LQR cost-to-go of each candidate's last latent (quadratic goals). It is the
    /// linear model's idea of the cost after the horizon: a good guide where the model is linear
    /// over the way to the goal, a misleading one where the way is not (a swing-up).
    pub terminal_cost: bool,
}

impl Task {
    /// The task of a model: its checkpoint's default task with `horizon` (when given), within the
    /// system's control bounds ([-1, 1] for a model that names none).
    pub fn default_of(model: &Inference, horizon: Option<usize>) -> Result<Self> {
        let default = model
            .default_task()
            .ok_or_else(|| {
                Error::invalid(
                    "goal",
                    "required: this model has no default task (set one with `cknet task`)",
                )
            })?
            .clone();
        let terminal_cost = default.terminal_cost();
        let mut task = Self::within(model, default.goal, horizon.unwrap_or(default.horizon));
        task.terminal_cost = terminal_cost;
        Ok(task)
    }

    /// `goal` over `horizon` steps within the model's control bounds.
    pub fn within(model: &Inference, goal: Goal, horizon: usize) -> Self {
        let (u_min, u_max) = model.control_bounds();
        Self {
            goal,
            u_min,
            u_max,
            horizon,
            terminal_cost: true,
        }
    }

    /// The bounds of control component `i`.
    pub fn bounds_at(&self, i: usize) -> (f64, f64) {
        let pick = |v: &[f64]| if v.len() == 1 { v[0] } else { v[i] };
        (pick(&self.u_min), pick(&self.u_max))
    }
}

/// How to plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// The infinite-horizon LQR law around the steady state (bounds by clipping).
    Lqr,
    /// Cross-entropy sampling MPC on any goal, with the LQR cost-to-go as terminal cost where the
    /// goal is quadratic.
    Cem(CemSettings),
    /// Box-constrained linear MPC: the quadratic task over the horizon, LQR cost-to-go as terminal
    /// cost, solved exactly as a QP (quadratic tasks only).
    Mpc,
}

impl Method {
    /// The method of a planner kind, CEM with `cem`'s settings.
    pub fn of(kind: PlannerKind, cem: CemSettings) -> Self {
        match kind {
            PlannerKind::Lqr => Self::Lqr,
            PlannerKind::Cem => Self::Cem(cem),
            PlannerKind::Mpc => Self::Mpc,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CemSettings {
    pub candidates: usize,
    pub iterations: usize,
    pub elites: usize,
    /// Initial standard deviation of the sampling distribution, in units of the control range.
    pub init_std: f64,
    pub seed: u64,
    /// Roll the candidates out re-encoded every this many steps (0: linearly, by the condensed
    /// form where the read-out is linear), [`Inference::predict_reencoded`].
    pub reencode_every: usize,
}

impl Default for CemSettings {
    fn default() -> Self {
        Self {
            candidates: 128,
            iterations: 3,
            elites: 12,
            init_std: 0.5,
            seed: 0,
            reencode_every: 0,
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
    /// Mean of the sampling distribution from the previous plan, `[h, n]`.
    warm: Vec<f64>,
    rng: StdRng,
    /// The read-out filter's state, made by the first [`Planner::plan_observed`] of a read-out with
    /// a filter (a Plan call's planner, which never filters, does not build it).
    tracking: Option<tracking::Tracking>,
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
        let g = &task.goal;
        g.target
            .iter()
            .chain(&g.q)
            .chain(&g.linear)
            .chain(std::iter::once(&g.r))
            .map(|v| v.to_bits())
            .chain([g.target.len() as u64, g.linear.len() as u64])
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
        // LQR solves the goal's quadratic equivalent; so does CEM's terminal cost, when the goal
        // has one (a goal CEM alone can plan has none).
        let quadratic = task.goal.quadratic();
        let regulator = match (quadratic, method) {
            (Ok(_), _) => Some(match cache {
                Some(cache) => cache.get_or_solve(&model, readout, &task)?,
                None => Arc::new(regulator(&model, readout, &task)?),
            }),
            (Err(e), Method::Lqr | Method::Mpc) => {
                return Err(Error::invalid(
                    &e.field,
                    format!("{} (LQR and MPC need a quadratic goal)", e.reason),
                ))
            }
            (Err(_), Method::Cem(_)) => None,
        };
        let seed = match method {
            Method::Cem(s) => s.seed,
            Method::Lqr | Method::Mpc => 0,
        };
        Ok(Self {
            warm: vec![0.0; task.horizon * model.controls()],
            tracking: None,
            model,
            task,
            method,
            regulator,
            rng: StdRng::seed_from_u64(seed),
        })
    }

    pub fn task(&self) -> &Task {
        &self.task
    }

    pub fn regulator(&self) -> Option<&Arc<Regulator>> {
        self.regulator.as_ref()
    }

    /// The regulator whose cost-to-go CEM adds at the horizon's end, unless the task turns it off.
    fn terminal_regulator(&self) -> Option<&Arc<Regulator>> {
        self.regulator.as_ref().filter(|_| self.task.terminal_cost)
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
        let n = self.model.controls();
        for (i, (w, &u)) in self.warm.iter_mut().zip(controls).enumerate() {
            let (lo, hi) = self.task.bounds_at(i % n);
            *w = (u as f64).clamp(lo, hi);
        }
        Ok(())
    }

    /// Forgets the warm start and the filtered estimate (a new episode).
    pub fn reset(&mut self) {
        self.warm.iter_mut().for_each(|v| *v = 0.0);
        if let Some(t) = &mut self.tracking {
            t.reset();
        }
    }

    /// Whether [`Planner::plan_observed`] filters (the read-out has a filter).
    pub fn filters(&self) -> bool {
        self.readout().filter.is_some()
    }

    /// A plan for the newest frame of a feedback loop, from its encoding `z` `[L]`: on the read-out
    /// filter's estimate where the read-out has a filter (the estimate carried from the previous
    /// frames of the episode through the controls applied since), as [`Planner::plan`] where not.
    /// The plan's first control counts as applied; the plan's first read-out is the estimate.
    pub fn plan_observed(&mut self, z: &[f32]) -> Result<Plan> {
        if !self.filters() {
            return self.plan(z);
        }
        check_latent(z, self.model.latent())?;
        let readout = self.model.readout.as_ref().expect("checked in new");
        let tracking = self
            .tracking
            .get_or_insert_with(|| tracking::Tracking::of(readout).expect("a filter"));
        let z = tracking.observe(readout, z);
        let plan = self.plan(&z)?;
        self.applied(&plan.controls[..self.model.controls()]);
        Ok(plan)
    }

    /// Tells the filter of a control applied without a plan of its own (a stale answer's).
    pub fn applied(&mut self, u: &[f32]) {
        if let Some(t) = &mut self.tracking {
            t.applied(&u.iter().map(|&v| v as f64).collect::<Vec<_>>());
        }
    }

    /// A plan from latent `z0` `[L]`.
    pub fn plan(&mut self, z0: &[f32]) -> Result<Plan> {
        check_latent(z0, self.model.latent())?;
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
                .enumerate()
                .map(|(i, v)| {
                    let (lo, hi) = self.task.bounds_at(i);
                    v.clamp(lo, hi) as f32
                })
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
        let (target, q) = self.task.goal.quadratic().expect("checked in new");
        let (target, q) = (
            DVector::from_column_slice(&target),
            DVector::from_column_slice(&q),
        );
        let n = self.model.controls();
        let (u_min, u_max): (Vec<f64>, Vec<f64>) = (0..n).map(|i| self.task.bounds_at(i)).unzip();
        let problem = mpc::Problem {
            a: &self.model.facts.a,
            b: &self.model.facts.b,
            c: &c,
            d: &d,
            target: &target,
            q: &q,
            r: self.task.goal.r,
            regulator,
            horizon: self.task.horizon,
            u_min: &u_min,
            u_max: &u_max,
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
        let bounds: Vec<(f64, f64)> = (0..h * n).map(|i| self.task.bounds_at(i % n)).collect();
        let mut mean = self.warm.clone();
        let mut std: Vec<f64> = bounds
            .iter()
            .map(|(lo, hi)| s.init_std * (hi - lo) / 2.0)
            .collect();
        let mut best: Option<(f64, Vec<f32>, Vec<f64>)> = None;
        // The candidates' read-outs and last latents come from the condensed form, built once for
        // all iterations: two gemms an iteration instead of K rollouts and read-outs. A
        // second-order read-out is not linear in the controls, and re-encoded rollouts are not
        // linear at all: those candidates are rolled out.
        let rolled_out = self.readout().is_quadratic() || s.reencode_every > 0;
        let condensed = if rolled_out {
            None
        } else {
            Some(self.model.condensed(z0, h, true)?)
        };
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
                    let (lo, hi) = bounds[i];
                    controls.push((mean[i] + std[i] * noise).clamp(lo, hi) as f32);
                }
            }
            let (outputs, last) = if let Some(condensed) = &condensed {
                let outputs = condensed
                    .outputs(&controls, s.candidates)
                    .expect("built with the read-out");
                (outputs, condensed.last(&controls, s.candidates))
            } else {
                let (latents, _) = self.model.predict_reencoded(
                    z0,
                    &controls,
                    (s.candidates, h),
                    s.reencode_every,
                    &|| false,
                )?;
                let outputs: Vec<f32> = self
                    .readout()
                    .apply_rows(&latents)
                    .into_iter()
                    .map(|y| y as f32)
                    .collect();
                let last = latents
                    .chunks_exact((h + 1) * l)
                    .flat_map(|k| &k[h * l..])
                    .copied()
                    .collect();
                (outputs, last)
            };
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
                let (lo, hi) = bounds[i];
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
            .map(|&u| self.task.goal.r * (u as f64).powi(2))
            .sum();
        let state_cost: f64 = readouts
            .chunks_exact(m)
            .skip(1)
            .map(|y| self.task.goal.state_cost(y))
            .sum();
        let terminal = self.terminal_regulator().map_or(0.0, |reg| {
            let dz =
                DVector::from_iterator(z_end.len(), z_end.iter().map(|&v| v as f64)) - &reg.z_star;
            (dz.transpose() * &reg.p * &dz)[(0, 0)]
        });
        state_cost + control_cost + terminal
    }
}

fn validate(task: &Task, readout: &Readout, controls: usize) -> Result<()> {
    if controls == 0 {
        return Err(Error::invalid(
            "model",
            "an unforced model (n = 0) cannot be steered",
        ));
    }
    task.goal.validate(&readout.names)?;
    for (field, v) in [("u_min", &task.u_min), ("u_max", &task.u_max)] {
        if v.len() != 1 && v.len() != controls {
            return Err(Error::invalid(
                field,
                format!("{} values, the model has {controls} controls", v.len()),
            ));
        }
    }
    for i in 0..controls {
        let (lo, hi) = task.bounds_at(i);
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(Error::invalid(
                "bounds",
                format!("control {i}: [{lo}, {hi}] is not a finite interval"),
            ));
        }
    }
    if task.horizon == 0 {
        return Err(Error::invalid("horizon", "must be at least 1"));
    }
    Ok(())
}

fn check_latent(z: &[f32], latent: usize) -> Result<()> {
    if z.len() != latent {
        return Err(Error::invalid(
            "start",
            format!("{} values, the latent has {latent}", z.len()),
        ));
    }
    Ok(())
}

/// Steady state and DARE for a quadratic task on the model's (A, B) and read-out.
fn regulator(model: &Inference, readout: &Readout, task: &Task) -> Result<Regulator> {
    let (a, b) = (&model.facts.a, &model.facts.b);
    let c = readout.c_matrix();
    let (target, q) = task.goal.quadratic()?;
    let q = DVector::from_column_slice(&q);
    let (z_star, u_star) = lqr::steady_state(
        a,
        b,
        &c,
        &readout.d_vector(),
        &DVector::from_column_slice(&target),
        &q,
    )?;
    let l = a.nrows();
    let state_cost = c.transpose() * DMatrix::from_diagonal(&q) * &c
        + DMatrix::identity(l, l) * LATENT_REGULARISATION;
    let control_cost = DMatrix::identity(b.ncols(), b.ncols()) * task.goal.r;
    let sol = lqr::dare(a, b, &state_cost, &control_cost)?;
    Ok(Regulator {
        z_star,
        u_star,
        k: sol.k,
        p: sol.p,
    })
}
