//! The reference a pixel controller is measured against: LQR on the simulator's true state, the
//! plant linearised at its upright equilibrium by central differences of its own step. It sees what
//! no camera gives (the exact state) and nothing a model could add, so "the model's LQR keeps N of
//! these starts, the true-state LQR M" separates what the learned model loses from what the plant
//! and the control bound make impossible.

use super::episode::{Action, Controller, FrameStack};
use super::{lqr, Error};
use crate::env::EnvKind;
use crate::infer::Inference;
use nalgebra::DMatrix;
use std::sync::Arc;

/// Step of the central differences: small beside the hard starts' 0.15 rad, large beside f64's
/// rounding of a step.
const DELTA: f64 = 1e-4;

/// `u = −K s` for the true state `s`, clamped to the control bound by the simulator.
#[derive(Debug, Clone)]
pub struct StateLqr {
    pub k: DMatrix<f64>,
    /// The linearised plant `s' ≈ A s + B u` at the origin.
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
}

impl StateLqr {
    /// The regulator of `env` to the origin with state weights `q` (one per state component, in
    /// [`EnvKind::state_names`] order) and control weight `r`.
    pub fn new(env: EnvKind, q: &[f64], r: f64) -> Result<Self, Error> {
        Self::check_env(env)?;
        let n = env.state_dim();
        if q.len() != n {
            return Err(Error::invalid(
                "q",
                format!(
                    "{} weights, {env}'s state has {n} ({})",
                    q.len(),
                    env.state_names().join(", ")
                ),
            ));
        }
        let (a, b) = linearise(env)?;
        let gains = lqr::dare(
            &a,
            &b,
            &DMatrix::from_diagonal(&q.to_vec().into()),
            &DMatrix::from_element(1, 1, r),
        )?;
        Ok(Self { k: gains.k, a, b })
    }

    /// Refuses a plant without an equilibrium to regulate to.
    pub fn check_env(env: EnvKind) -> Result<(), Error> {
        if env != EnvKind::CartPole {
            return Err(Error::invalid(
                "env",
                format!(
                    "the true-state reference regulates CartPole to its upright equilibrium; \
                     {env} has none to regulate to"
                ),
            ));
        }
        Ok(())
    }

    pub fn control(&self, state: &[f64]) -> f64 {
        -(0..state.len())
            .map(|j| self.k[(0, j)] * state[j])
            .sum::<f64>()
    }
}

/// The reference's gains on a model's read-out of the frames instead of the true state
/// (`cknet control --true-state --estimate`): with the exact plant's gains, what it loses against
/// [`StateLqr`] on the true state is what the state estimate loses, whatever the model's (A, B).
/// A read-out with a filter is filtered, as the planners' feedback loops filter it.
pub struct OnReadout<'a> {
    model: Arc<Inference>,
    stack: FrameStack,
    reference: &'a StateLqr,
    tracking: Option<super::tracking::Tracking>,
}

impl<'a> OnReadout<'a> {
    /// `model` must see camera frames and have a read-out of the state, in the reference's order.
    pub fn new(model: Arc<Inference>, reference: &'a StateLqr) -> Result<Self, Error> {
        let stack = FrameStack::of_model(&model).map_err(|e| Error::invalid("model", e))?;
        let readout = model.readout.as_ref().ok_or(Error::NoReadout)?;
        Ok(Self {
            tracking: super::tracking::Tracking::of(readout),
            model,
            stack,
            reference,
        })
    }
}

impl Controller for OnReadout<'_> {
    fn reset(&mut self) -> Result<(), Error> {
        self.stack.clear();
        if let Some(t) = &mut self.tracking {
            t.reset();
        }
        Ok(())
    }

    fn act(&mut self, frame: &image::RgbImage) -> Result<Action, Error> {
        let state = self.stack.push(frame);
        let z = self.model.encode(&state)?.mean;
        let readout = self.model.readout.as_ref().ok_or(Error::NoReadout)?;
        let y = match &mut self.tracking {
            Some(t) => {
                t.observe(readout, &z);
                t.estimate().expect("observed").to_vec()
            }
            None => readout.apply_rows(&z),
        };
        // The plant applies the control within its bounds; so does the filter's prediction.
        let (lo, hi) = self.model.control_bounds();
        let u = self.reference.control(&y).clamp(lo[0], hi[0]);
        if let Some(t) = &mut self.tracking {
            t.applied(&[u]);
        }
        Ok(Action {
            u: vec![u],
            readout: y,
            timing: Default::default(),
        })
    }
}

/// `(A, B)` of `s' = f(s, u)` at `s = 0, u = 0` by central differences of the simulator's step.
fn linearise(env: EnvKind) -> Result<(DMatrix<f64>, DMatrix<f64>), Error> {
    let n = env.state_dim();
    let step = |s: &[f64], u: f64| -> Result<Vec<f64>, Error> {
        let mut sim = env
            .simulator(s)
            .map_err(|e| Error::Planner(e.to_string()))?;
        sim.step(u);
        Ok(sim.state())
    };
    let mut a = DMatrix::zeros(n, n);
    for j in 0..n {
        let mut plus = vec![0.0; n];
        plus[j] = DELTA;
        let minus: Vec<f64> = plus.iter().map(|v| -v).collect();
        let (fp, fm) = (step(&plus, 0.0)?, step(&minus, 0.0)?);
        for i in 0..n {
            a[(i, j)] = (fp[i] - fm[i]) / (2.0 * DELTA);
        }
    }
    let zero = vec![0.0; n];
    let (fp, fm) = (step(&zero, DELTA)?, step(&zero, -DELTA)?);
    let b = DMatrix::from_fn(n, 1, |i, _| (fp[i] - fm[i]) / (2.0 * DELTA));
    Ok((a, b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::episode;

    #[test]
    fn the_linearised_cartpole_falls_as_the_plant_does_and_the_regulator_holds_it() {
        let reference = StateLqr::new(EnvKind::CartPole, &[1.0, 0.1, 10.0, 0.1], 0.1).unwrap();
        // The upright pole's mode grows about 1.08 per step (docs/NOTES.md).
        let eig = reference.a.clone().complex_eigenvalues();
        let fastest = eig.iter().map(|l| l.norm()).fold(0.0, f64::max);
        assert!((1.05..1.11).contains(&fastest), "{eig}");
        // Pushing right accelerates the cart right and tips the pole left.
        assert!(
            reference.b[(1, 0)] > 0.0 && reference.b[(3, 0)] < 0.0,
            "{}",
            reference.b
        );
        let closed = &reference.a - &reference.b * &reference.k;
        let worst = closed
            .complex_eigenvalues()
            .iter()
            .map(|l| l.norm())
            .fold(0.0, f64::max);
        assert!(worst < 1.0, "closed loop {worst}");
        let mut sim = EnvKind::CartPole.simulator(&[0.1, 0.0, 0.1, 0.0]).unwrap();
        let ep = episode::run_on_state(sim.as_mut(), &mut |s| reference.control(s), 500).unwrap();
        assert!(ep.success, "fell after {} steps", ep.steps);
    }

    #[test]
    fn refuses_a_plant_without_an_upright_equilibrium_and_wrong_weights() {
        let err = StateLqr::new(EnvKind::MountainCar, &[1.0, 1.0], 0.1).unwrap_err();
        assert!(err.to_string().starts_with("env:"), "{err}");
        let err = StateLqr::new(EnvKind::CartPole, &[1.0], 0.1).unwrap_err();
        assert!(
            err.to_string().contains("1 weights") && err.to_string().contains("theta"),
            "{err}"
        );
    }
}
