//! Tasks stated as data: a cost on the task read-out `y = C z + d` that LQR, MPC and CEM all use.
//!
//! The stage cost of a step with read-out `y` and control `u` is
//! `Σᵢ qᵢ (yᵢ − tᵢ)² + Σᵢ linearᵢ yᵢ + r |u|²`. A quadratic goal (every `qᵢ ≥ 0`, a linear term
//! only where `qᵢ > 0`) is what LQR and MPC can solve: its linear terms only move the target.
//! Anything else (a negative weight, a linear term alone) is for CEM, which samples: MountainCar's
//! energy, `v²/2 + 0.0025/3 · sin 3x`, is a linear term in a `height = sin(3·position)` read-out
//! and a negative quadratic one in `velocity` ([`Goal::mountaincar_energy`]).
//!
//! A checkpoint may carry a [`DefaultTask`]: what the daemon plans for when a request names no goal.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct Error {
    /// The field at fault, as a request or a task file spells it.
    pub field: String,
    pub reason: String,
}

fn invalid(field: &str, reason: impl Into<String>) -> Error {
    Error {
        field: field.into(),
        reason: reason.into(),
    }
}

/// The cost of a task on the read-out (see the module doc).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    /// Target read-out `t`, one value per output.
    pub target: Vec<f64>,
    /// Weights on `(y − t)²`, one per output; negative weights reward distance (CEM only).
    pub q: Vec<f64>,
    /// Weights on `y`, one per output; empty means none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub linear: Vec<f64>,
    /// Weight on `|u|²` (> 0).
    pub r: f64,
}

/// How to plan.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlannerKind {
    /// Infinite-horizon LQR on (A, B) with the cost on the read-out (quadratic goals only).
    Lqr,
    /// Cross-entropy sampling MPC over candidate control sequences (any goal).
    Cem,
    /// Box-constrained linear MPC solved as a QP (quadratic goals only).
    Mpc,
}

impl PlannerKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Lqr => "lqr",
            Self::Cem => "cem",
            Self::Mpc => "mpc",
        }
    }
}

/// A model's own task, kept in its checkpoint (`cknet task`): used when a Plan, a Control session
/// or `cknet control` names no goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DefaultTask {
    pub goal: Goal,
    /// Planning horizon in steps.
    pub horizon: usize,
    /// The planner to use [default: LQR for a quadratic goal, CEM otherwise].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planner: Option<PlannerKind>,
    /// CEM: whether to add the LQR cost-to-go at the horizon's end [default: yes].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terminal_cost: Option<bool>,
    /// CEM's sampling where the task sets it [default: `CemSettings`'s].
    #[serde(default, skip_serializing_if = "CemTuning::is_empty")]
    pub cem: CemTuning,
}

/// CEM's widest first round, in half-ranges of each control: beyond a few the samples are
/// nearly all clipped to the bounds.
pub const MAX_INIT_STD: f64 = 10.0;

/// Whether `s` is a first-round spread CEM takes: finite, in (0, [`MAX_INIT_STD`]].
pub fn valid_init_std(s: f64) -> bool {
    s.is_finite() && s > 0.0 && s <= MAX_INIT_STD
}

/// The parts of CEM's settings a task may fix; each unset one takes the planner's default.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct CemTuning {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidates: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iterations: Option<usize>,
    /// The first round's standard deviation, in half-ranges of each control.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_std: Option<f64>,
}

impl CemTuning {
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }

    /// `base` with this tuning's values where it has them.
    pub fn over(&self, base: crate::control::CemSettings) -> crate::control::CemSettings {
        crate::control::CemSettings {
            candidates: self.candidates.unwrap_or(base.candidates),
            iterations: self.iterations.unwrap_or(base.iterations),
            init_std: self.init_std.unwrap_or(base.init_std),
            ..base
        }
    }

    fn validate(&self) -> Result<(), Error> {
        if self.candidates.is_some_and(|k| k < 2) {
            return Err(invalid("task.cem.candidates", "must be at least 2"));
        }
        if self.iterations == Some(0) {
            return Err(invalid("task.cem.iterations", "must be at least 1"));
        }
        if let Some(s) = self.init_std.filter(|&s| !valid_init_std(s)) {
            return Err(invalid(
                "task.cem.init_std",
                format!("{s} must be in (0, {MAX_INIT_STD}] half-ranges"),
            ));
        }
        Ok(())
    }
}

impl DefaultTask {
    pub fn planner(&self) -> PlannerKind {
        self.planner.unwrap_or_else(|| self.goal.default_planner())
    }

    pub fn terminal_cost(&self) -> bool {
        self.terminal_cost.unwrap_or(true)
    }

    pub fn validate(&self, outputs: &[String]) -> Result<(), Error> {
        self.goal.validate(outputs)?;
        if self.horizon == 0 {
            return Err(invalid("task.horizon", "must be at least 1"));
        }
        self.cem.validate()?;
        if let Some(p @ (PlannerKind::Lqr | PlannerKind::Mpc)) = self.planner {
            self.goal
                .quadratic()
                .map_err(|e| invalid("task.planner", format!("{}: {}", p.name(), e.reason)))?;
        }
        Ok(())
    }
}

impl Goal {
    /// The alias `mountaincar-energy`: maximise `v²/2 + (0.0025/3)·height` with
    /// `height = sin(3·position)`, scaled by 10³ so that `r = 1e-3` is a light touch. Needs read-outs
    /// named `height` and `velocity`; every other output gets no weight.
    pub fn mountaincar_energy(outputs: &[String]) -> Result<Self, Error> {
        let find = |name: &str| {
            outputs.iter().position(|n| n == name).ok_or_else(|| {
                invalid(
                    "goal.cost",
                    format!(
                        "mountaincar-energy needs a `{name}` read-out (fit one with `cknet readout --output height=sin(3*position) --output velocity`); this model has {}",
                        outputs.join(", ")
                    ),
                )
            })
        };
        let (height, velocity) = (find("height")?, find("velocity")?);
        let m = outputs.len();
        let mut goal = Self {
            target: vec![0.0; m],
            q: vec![0.0; m],
            linear: vec![0.0; m],
            r: 1e-3,
        };
        goal.q[velocity] = -1e3 / 2.0;
        goal.linear[height] = -1e3 * 0.0025 / 3.0;
        Ok(goal)
    }

    /// The goal behind a named cost (the only one is `mountaincar-energy`).
    pub fn named(name: &str, outputs: &[String]) -> Result<Self, Error> {
        match name {
            "mountaincar-energy" => Self::mountaincar_energy(outputs),
            other => Err(invalid(
                "goal.cost",
                format!("unknown cost '{other}'; known: mountaincar-energy"),
            )),
        }
    }

    /// The linear weight of output `i` (0 when `linear` is empty).
    pub fn linear_at(&self, i: usize) -> f64 {
        self.linear.get(i).copied().unwrap_or(0.0)
    }

    /// Sizes against the read-out's `outputs`, finiteness and `r > 0`.
    pub fn validate(&self, outputs: &[String]) -> Result<(), Error> {
        let m = outputs.len();
        let sized = |field: &str, v: &[f64], may_be_empty: bool| {
            if v.len() != m && !(may_be_empty && v.is_empty()) {
                return Err(invalid(
                    field,
                    format!(
                        "{} values, the read-out has {m} ({})",
                        v.len(),
                        outputs.join(", ")
                    ),
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(invalid(field, format!("element {i} is not finite")));
            }
            Ok(())
        };
        sized("goal.target", &self.target, false)?;
        sized("weights.q", &self.q, false)?;
        sized("goal.linear", &self.linear, true)?;
        if !(self.r.is_finite() && self.r > 0.0) {
            return Err(invalid(
                "weights.r",
                format!("{} must be finite and > 0", self.r),
            ));
        }
        Ok(())
    }

    /// LQR for a goal it can solve, CEM otherwise.
    pub fn default_planner(&self) -> PlannerKind {
        if self.quadratic().is_ok() {
            PlannerKind::Lqr
        } else {
            PlannerKind::Cem
        }
    }

    /// The pure quadratic `(target, q)` with the same minimisers: `q (y − t)² + l y` is
    /// `q (y − t + l / 2q)²` plus a constant. Refused (naming the output) where a weight is
    /// negative or a linear term has no quadratic weight beside it.
    pub fn quadratic(&self) -> Result<(Vec<f64>, Vec<f64>), Error> {
        let mut target = self.target.clone();
        for (i, (&q, t)) in self.q.iter().zip(target.iter_mut()).enumerate() {
            let l = self.linear_at(i);
            if q < 0.0 {
                return Err(invalid(
                    "weights.q",
                    format!("element {i} is {q}: a negative weight needs the cem planner"),
                ));
            }
            if l != 0.0 {
                if q == 0.0 {
                    return Err(invalid(
                        "goal.linear",
                        format!("element {i} has no quadratic weight beside it: plan it with cem"),
                    ));
                }
                *t -= l / (2.0 * q);
            }
        }
        Ok((target, self.q.clone()))
    }

    /// The stage cost of read-out `y` (the control's share is added by the planner).
    pub fn state_cost(&self, y: &[f64]) -> f64 {
        y.iter()
            .enumerate()
            .map(|(i, &y)| self.q[i] * (y - self.target[i]).powi(2) + self.linear_at(i) * y)
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: &[&str]) -> Vec<String> {
        n.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn the_energy_alias_is_mountaincars_energy() {
        let outputs = names(&["position", "height", "velocity"]);
        let goal = Goal::named("mountaincar-energy", &outputs).unwrap();
        let (x, v) = (-0.4f64, 0.03f64);
        let energy = v * v / 2.0 + 0.0025 / 3.0 * (3.0 * x).sin();
        let cost = goal.state_cost(&[x, (3.0 * x).sin(), v]);
        assert!(
            (cost + 1e3 * energy).abs() < 1e-12,
            "{cost} vs {}",
            -1e3 * energy
        );
        assert_eq!(goal.default_planner(), PlannerKind::Cem);
        let err = Goal::named("mountaincar-energy", &names(&["position", "velocity"])).unwrap_err();
        assert!(err.reason.contains("`height`"), "{err}");
        assert!(Goal::named("swing", &outputs).is_err());
    }

    #[test]
    fn a_linear_term_beside_a_quadratic_moves_the_target() {
        let goal = Goal {
            target: vec![1.0, 0.0],
            q: vec![2.0, 1.0],
            linear: vec![-4.0, 0.0],
            r: 0.1,
        };
        let (target, q) = goal.quadratic().unwrap();
        assert_eq!(target, vec![2.0, 0.0]);
        assert_eq!(q, goal.q);
        // Same cost up to a constant: differences between two read-outs agree.
        let pure = Goal {
            target,
            q,
            linear: vec![],
            r: 0.1,
        };
        let (a, b) = ([0.3, -1.0], [2.5, 0.4]);
        let d1 = goal.state_cost(&a) - goal.state_cost(&b);
        let d2 = pure.state_cost(&a) - pure.state_cost(&b);
        assert!((d1 - d2).abs() < 1e-12);
        assert_eq!(goal.default_planner(), PlannerKind::Lqr);
    }

    #[test]
    fn goals_lqr_cannot_solve_are_refused_naming_the_field() {
        let mut goal = Goal {
            target: vec![0.0],
            q: vec![-1.0],
            linear: vec![],
            r: 1.0,
        };
        assert_eq!(goal.quadratic().unwrap_err().field, "weights.q");
        goal.q = vec![0.0];
        goal.linear = vec![1.0];
        assert_eq!(goal.quadratic().unwrap_err().field, "goal.linear");
        let task = DefaultTask {
            goal,
            horizon: 10,
            planner: Some(PlannerKind::Lqr),
            terminal_cost: None,
            cem: CemTuning::default(),
        };
        assert_eq!(
            task.validate(&names(&["y"])).unwrap_err().field,
            "task.planner"
        );
        // A task's CEM spread has the bound a request's has.
        let mut task = DefaultTask {
            planner: Some(PlannerKind::Cem),
            ..task
        };
        for (s, ok) in [
            (1.0, true),
            (MAX_INIT_STD, true),
            (MAX_INIT_STD * 1.01, false),
            (0.0, false),
        ] {
            task.cem.init_std = Some(s);
            match task.validate(&names(&["y"])) {
                Ok(()) => assert!(ok, "{s}"),
                Err(e) => assert!(!ok && e.field == "task.cem.init_std", "{s}: {e:?}"),
            }
        }
    }

    #[test]
    fn sizes_and_values_are_checked() {
        let outputs = names(&["a", "b"]);
        let mut goal = Goal {
            target: vec![0.0, 0.0],
            q: vec![1.0],
            linear: vec![],
            r: 1.0,
        };
        assert_eq!(goal.validate(&outputs).unwrap_err().field, "weights.q");
        goal.q = vec![1.0, f64::NAN];
        assert_eq!(goal.validate(&outputs).unwrap_err().field, "weights.q");
        goal.q = vec![1.0, 1.0];
        goal.r = 0.0;
        assert_eq!(goal.validate(&outputs).unwrap_err().field, "weights.r");
        goal.r = 1.0;
        goal.linear = vec![1.0];
        assert_eq!(goal.validate(&outputs).unwrap_err().field, "goal.linear");
        goal.linear = vec![];
        goal.validate(&outputs).unwrap();
    }
}
