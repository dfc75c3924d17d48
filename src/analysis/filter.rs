//! A Kalman filter on the read-out: the state estimate a feedback controller acts on.
//!
//! A read-out of one encoding sees each quantity only as well as the last `c` frames show it: a
//! rate that two frames barely resolve (CartPole's pole rate, read at R² ~0.25 from 64×64 frames)
//! comes out mostly noise, and a regulator that acts on it kicks the plant with that noise. The
//! filter combines each new read-out with the prediction of the previous estimate through a linear
//! model of the read-out itself, `s' = F s + G u + h`, fitted on the recorded states and controls
//! (`cknet readout --filter`), weighting the two by their measured errors: `Q`, the covariance of
//! that model's one-step residual on the truth, and `R`, the covariance of the read-out's error on
//! the truth, less the part the control before the frame explains (`D`, below).
//!
//! The update is `x⁻ = F x + G u + h` ([`ReadoutFilter::predict`], once per control applied since
//! the previous estimate `x`), `x = x⁻ + K (y − x⁻)` ([`ReadoutFilter::correct`]) with `y` the
//! read-out of the newest encoding and `K` the Kalman gain of the estimate's covariance, which
//! starts large (the first frame fills the whole stack, so it shows no motion) and settles at the
//! steady-state gain within a few steps.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReadoutFilter {
    /// `F`, row-major `[m, m]`.
    pub f: Vec<f64>,
    /// `G`, row-major `[m, n]`.
    pub g: Vec<f64>,
    /// `h`, `[m]`.
    pub h: Vec<f64>,
    /// `D`, row-major `[m, n]`: the read-out's error that the control applied before its frame
    /// explains, `y = s + D u + v`. Two frames show the motion over the last step, not at its end,
    /// and the control changed it within the step: a push reads as less of a change than it made.
    pub feedthrough: Vec<f64>,
    /// The steady-state gain `K`, row-major `[m, m]`, which the per-step gain settles at.
    pub gain: Vec<f64>,
    /// `Q`, row-major `[m, m]`: the covariance of `F s + G u + h − s'` on the recorded states.
    pub process_noise: Vec<f64>,
    /// `R`, row-major `[m, m]`: the second moment of the read-out's error on the recorded states,
    /// less the part `D` explains.
    pub readout_noise: Vec<f64>,
    /// R² of each output, filtered along the episodes it was fitted on (the read-out's own `r2`
    /// is that of single encodings).
    pub r2: Vec<f64>,
    /// Transitions `F, G, h` and `Q` were fitted on, and read-outs `R` and `r2` were measured on.
    pub transitions: usize,
    pub readouts: usize,
}

impl ReadoutFilter {
    /// Outputs m.
    pub fn outputs(&self) -> usize {
        self.h.len()
    }

    /// Controls n.
    pub fn controls(&self) -> usize {
        self.g.len() / self.outputs().max(1)
    }

    /// The state of the filter on an episode's first read-out `y` `[m]`: the read-out as it is,
    /// with an uncertainty [`INITIAL_UNCERTAINTY`] times the read-out's, so that the next read-outs
    /// outweigh it at first (the first frame fills the whole stack, so its rates read as rest).
    pub fn start(&self, y: &[f64]) -> Estimate {
        Estimate {
            x: DVector::from_column_slice(y),
            p: self.matrix(&self.readout_noise) * INITIAL_UNCERTAINTY,
        }
    }

    /// Carries `estimate` one step on through control `u`: `x = F x + G u + h`, `P = F P Fᵀ + Q`.
    pub fn predict(&self, estimate: &mut Estimate, u: &[f64]) {
        let (m, n) = (self.outputs(), self.controls());
        let f = self.matrix(&self.f);
        let g = DMatrix::from_row_slice(m, n, &self.g);
        estimate.x = &f * &estimate.x
            + g * DVector::from_column_slice(u)
            + DVector::from_column_slice(&self.h);
        estimate.p = &f * &estimate.p * f.transpose() + self.matrix(&self.process_noise);
    }

    /// Weighs read-out `y`, taken after control `u`, against the predicted `estimate`:
    /// `K = P (P + R)⁻¹`, `x = x + K (y − D u − x)`, `P = (I − K) P`. The gain tends to
    /// [`ReadoutFilter::gain`].
    pub fn correct(&self, estimate: &mut Estimate, y: &[f64], u: &[f64]) {
        let (m, n) = (self.outputs(), self.controls());
        let gain = Self::gain_of(&estimate.p, &self.matrix(&self.readout_noise))
            .unwrap_or_else(|_| self.matrix(&self.gain));
        let d = DMatrix::from_row_slice(m, n, &self.feedthrough);
        let y = DVector::from_column_slice(y) - d * DVector::from_column_slice(u);
        estimate.x += &gain * (y - &estimate.x);
        let p = (DMatrix::identity(m, m) - gain) * &estimate.p;
        estimate.p = (&p + p.transpose()) * 0.5;
    }

    /// A row-major `[m, m]` field as a matrix.
    fn matrix(&self, v: &[f64]) -> DMatrix<f64> {
        let m = self.outputs();
        DMatrix::from_row_slice(m, m, v)
    }

    /// The steady-state Kalman gain `K = P (P + R)⁻¹` of the prior covariance `P` that solves
    /// `P = F P Fᵀ + Q − F P (P + R)⁻¹ P Fᵀ` (`dare` solves its dual, the control DARE of `(Fᵀ, I)`).
    pub fn gain_of(
        p: &DMatrix<f64>,
        readout_noise: &DMatrix<f64>,
    ) -> Result<DMatrix<f64>, super::readout::Error> {
        // K = P S⁻¹ with S symmetric: Kᵀ = S⁻¹ P.
        let s = p + readout_noise;
        let chol = s.cholesky().ok_or_else(|| {
            super::readout::Error::Shape("filter: P + R is not positive definite".into())
        })?;
        Ok(chol.solve(p).transpose())
    }

    /// Checks the sizes against a read-out of `m` outputs and a model of `n` controls, that every
    /// number is finite, and that the filter is stable (the estimate forgets its start).
    pub fn validate(&self, m: usize, n: usize) -> Result<(), super::readout::Error> {
        let bad = |why: String| Err(super::readout::Error::Shape(format!("filter: {why}")));
        let square = [
            ("F", &self.f),
            ("gain", &self.gain),
            ("process_noise", &self.process_noise),
            ("readout_noise", &self.readout_noise),
        ];
        for (name, v) in square {
            if v.len() != m * m {
                return bad(format!(
                    "{name} has {} values, [m, m] needs {}",
                    v.len(),
                    m * m
                ));
            }
        }
        if self.g.len() != m * n
            || self.feedthrough.len() != m * n
            || self.h.len() != m
            || self.r2.len() != m
        {
            return bad(format!(
                "G {}, feedthrough {}, h {}, R² {} values for m = {m} outputs and n = {n} controls",
                self.g.len(),
                self.feedthrough.len(),
                self.h.len(),
                self.r2.len()
            ));
        }
        let all = square.iter().flat_map(|(_, v)| v.iter());
        if all
            .chain(&self.g)
            .chain(&self.feedthrough)
            .chain(&self.h)
            .any(|v| !v.is_finite())
        {
            return bad("a non-finite entry".into());
        }
        let radius = self.error_dynamics_radius();
        if radius.is_nan() || radius >= 1.0 {
            return bad(format!(
                "(I − K) F has spectral radius {radius:.4}: the estimate would not forget its start"
            ));
        }
        Ok(())
    }

    /// The spectral radius of `(I − K) F`, which carries the estimate's error from step to step.
    pub fn error_dynamics_radius(&self) -> f64 {
        let m = self.outputs();
        let e = (DMatrix::identity(m, m) - self.matrix(&self.gain)) * self.matrix(&self.f);
        e.complex_eigenvalues()
            .iter()
            .map(|l| l.norm())
            .fold(0.0, f64::max)
    }

    /// Runs the filter along one episode's read-outs `[T, m]` and controls `[T, n]` (control `t`
    /// applied after read-out `t`): the estimates `[T, m]`.
    pub fn run(&self, readouts: &[f64], controls: &[f64]) -> Vec<f64> {
        let (m, n) = (self.outputs(), self.controls());
        let mut out = Vec::with_capacity(readouts.len());
        let mut estimate: Option<(Estimate, &[f64])> = None;
        for (y, u) in readouts.chunks_exact(m).zip(controls.chunks_exact(n)) {
            let e = match estimate.as_mut() {
                None => &mut estimate.insert((self.start(y), u)).0,
                Some((e, previous)) => {
                    self.correct(e, y, previous);
                    *previous = u;
                    e
                }
            };
            out.extend(e.x.iter());
            self.predict(e, u);
        }
        out
    }
}

/// What the filter knows of the system between frames: the estimate and its covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    pub x: DVector<f64>,
    pub p: DMatrix<f64>,
}

/// The first read-out's uncertainty, in units of the read-out's own error covariance.
pub const INITIAL_UNCERTAINTY: f64 = 1e4;

/// The outputs' one-step model `s' = F s + G u + h` and its residual's covariance `Q`.
#[derive(Debug, Clone)]
pub struct Transitions {
    pub f: DMatrix<f64>,
    pub g: DMatrix<f64>,
    pub h: DVector<f64>,
    pub q: DMatrix<f64>,
}

/// `F, G, h` by least squares of `s'` on `[s, u, 1]` over the transitions `(s, u, s')` (states
/// `[N, m]`, controls `[N, n]`, next states `[N, m]`) and `Q`, the covariance of the residual.
pub fn fit_transitions(
    s: &[f64],
    u: &[f64],
    next: &[f64],
    m: usize,
    n: usize,
) -> Result<Transitions, super::readout::Error> {
    let rows = s.len() / m.max(1);
    let width = m + n + 1;
    if rows < width + 1 || s.len() != rows * m || u.len() != rows * n || next.len() != rows * m {
        return Err(super::readout::Error::Shape(format!(
            "filter: {rows} transitions of {m} outputs and {n} controls; at least {} are needed",
            width + 1
        )));
    }
    let design = DMatrix::from_fn(rows, width, |r, j| match j {
        j if j < m => s[r * m + j],
        j if j < m + n => u[r * n + j - m],
        _ => 1.0,
    });
    let target = DMatrix::from_row_slice(rows, m, next);
    // A tiny ridge keeps a constant output (or control) from making the normal equations singular.
    let gram = design.transpose() * &design + DMatrix::identity(width, width) * 1e-9;
    let coef = gram
        .cholesky()
        .ok_or(super::readout::Error::Singular)?
        .solve(&(design.transpose() * &target));
    let residual = target - &design * &coef;
    let mean = residual.row_mean();
    let centred = DMatrix::from_fn(rows, m, |r, j| residual[(r, j)] - mean[j]);
    let q = centred.transpose() * centred / rows as f64;
    let t = coef.transpose();
    Ok(Transitions {
        f: t.columns(0, m).into_owned(),
        g: t.columns(m, n).into_owned(),
        h: t.column(m + n).into_owned(),
        q,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A noisy measurement of a slowly drifting scalar: the filter follows the truth closer than
    /// the measurement does.
    #[test]
    fn the_filter_beats_a_noisy_read_out_of_a_known_system() {
        let noise = |i: usize, k: f64| ((i as f64 * k).sin() * 43758.5453).fract() - 0.5;
        let (m, n, len) = (2, 1, 3000);
        // Position and velocity of a damped cart driven by u.
        let (dt, damping) = (0.05, 0.98);
        let mut truth = vec![0.0, 0.0];
        let (mut s, mut u, mut next, mut y) = (vec![], vec![], vec![], vec![]);
        for i in 0..len {
            let control = (i as f64 / 40.0).sin();
            let v = damping * truth[1] + dt * control + 0.002 * noise(i, 12.9898);
            let x = truth[0] + dt * truth[1];
            s.extend(&truth);
            u.push(control);
            // The read-out of velocity is poor, of position good.
            y.extend([
                truth[0] + 0.01 * noise(i, 78.233),
                truth[1] + 0.2 * noise(i, 37.719),
            ]);
            truth = vec![x, v];
            next.extend(&truth);
        }
        let Transitions { f, g, h, q } = fit_transitions(&s, &u, &next, m, n).unwrap();
        assert!(
            (f[(0, 1)] - dt).abs() < 1e-3 && (f[(1, 1)] - damping).abs() < 1e-2,
            "{f}"
        );
        assert!((g[(1, 0)] - dt).abs() < 1e-2, "{g}");
        let errors: Vec<f64> = y.iter().zip(&s).map(|(y, s)| y - s).collect();
        let e = DMatrix::from_row_slice(len, m, &errors);
        let r = e.transpose() * &e / len as f64;
        let dare =
            crate::control::lqr::dare(&f.transpose(), &DMatrix::identity(m, m), &q, &r).unwrap();
        let gain = ReadoutFilter::gain_of(&dare.p, &r).unwrap();
        let rows = |m: DMatrix<f64>| m.transpose().iter().copied().collect::<Vec<_>>();
        let filter = ReadoutFilter {
            f: rows(f),
            g: rows(g),
            h: h.iter().copied().collect(),
            feedthrough: vec![0.0; m * n],
            gain: rows(gain),
            process_noise: rows(q),
            readout_noise: rows(r),
            r2: vec![0.0; m],
            transitions: len,
            readouts: len,
        };
        filter.validate(m, n).unwrap();
        let estimates = filter.run(&y, &u);
        let rms = |v: &[f64], j: usize| {
            let sq: f64 = v
                .iter()
                .zip(&s)
                .skip(j)
                .step_by(m)
                .map(|(a, b)| (a - b).powi(2))
                .sum();
            (sq / len as f64).sqrt()
        };
        let (raw, filtered) = (rms(&y, 1), rms(&estimates, 1));
        assert!(
            filtered < raw / 3.0,
            "velocity error {filtered} filtered, {raw} raw"
        );
        assert!(rms(&estimates, 0) <= rms(&y, 0) * 1.05, "position");
        assert_eq!(estimates[..2], y[..2], "the first frame as it is read");
        let mut e = filter.start(&y[..2]);
        for (t, u) in u.iter().enumerate().take(200) {
            filter.predict(&mut e, &[*u]);
            filter.correct(&mut e, &y[2 * t + 2..2 * t + 4], &[*u]);
        }
        let settled = ReadoutFilter::gain_of(
            &(filter.matrix(&filter.f) * &e.p * filter.matrix(&filter.f).transpose()
                + filter.matrix(&filter.process_noise)),
            &filter.matrix(&filter.readout_noise),
        )
        .unwrap();
        assert!(
            (settled - filter.matrix(&filter.gain)).abs().max() < 1e-3,
            "the gain settles at the steady state"
        );

        let mut unstable = filter.clone();
        unstable.gain = vec![0.0; m * m];
        unstable.f = vec![1.1, 0.0, 0.0, 1.0];
        assert!(unstable
            .validate(m, n)
            .unwrap_err()
            .to_string()
            .contains("spectral radius"));
        let mut short = filter;
        short.h.pop();
        assert!(short.validate(m, n).is_err());
    }

    #[test]
    fn too_few_transitions_are_refused() {
        let err = fit_transitions(&[0.0; 4], &[0.0; 2], &[0.0; 4], 2, 1).unwrap_err();
        assert!(err.to_string().contains("at least"), "{err}");
    }
}
