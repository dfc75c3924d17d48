//! The state estimate a feedback loop carries from frame to frame: the read-out's Kalman filter
//! ([`crate::analysis::filter`]) run on each new encoding, and the latent moved onto the filtered
//! estimate for the planner.
//!
//! The planners work on the latent, the filter on the read-out `y = C z + d`; the latent handed to
//! the planner is the encoding moved by the least change that reads out as the estimate,
//! `z + C⁺ (x − y)` with `C⁺ = Cᵀ (C Cᵀ)⁻¹`. LQR, MPC and CEM then plan on `(A, B)` as before.

use crate::analysis::filter::{Estimate, ReadoutFilter};
use crate::analysis::Readout;
use nalgebra::{DMatrix, DVector};

/// One controlled system's filter state.
#[derive(Debug, Clone)]
pub struct Tracking {
    filter: ReadoutFilter,
    /// `C⁺` `[L, m]`.
    lift: DMatrix<f64>,
    /// The last estimate, `None` before an episode's first frame.
    estimate: Option<Estimate>,
    /// Controls applied since that estimate, oldest first.
    applied: Vec<Vec<f64>>,
}

/// Singular values of `C` below this share of the largest are left out of `C⁺`.
const LIFT_TOLERANCE: f64 = 1e-9;

impl Tracking {
    /// The tracking of `readout`'s filter, `None` for a read-out without one.
    pub fn of(readout: &Readout) -> Option<Self> {
        let filter = readout.filter.clone()?;
        let c = readout.c_matrix();
        let largest = c.norm();
        let lift = c
            .pseudo_inverse(LIFT_TOLERANCE * largest.max(f64::MIN_POSITIVE))
            .expect("a non-negative tolerance");
        Some(Self {
            filter,
            lift,
            estimate: None,
            applied: Vec::new(),
        })
    }

    /// A new episode.
    pub fn reset(&mut self) {
        self.estimate = None;
        self.applied.clear();
    }

    /// The control applied to the system after the last observed frame (every one, including a
    /// stale answer's).
    pub fn applied(&mut self, u: &[f64]) {
        if self.estimate.is_some() {
            self.applied.push(u.to_vec());
        }
    }

    /// Filters the read-out of encoding `z` `[L]`; returns the latent that reads out as the
    /// estimate.
    pub fn observe(&mut self, readout: &Readout, z: &[f32]) -> Vec<f32> {
        let y = readout.apply(z);
        let estimate = match self.estimate.as_mut() {
            None => self.estimate.insert(self.filter.start(&y)),
            Some(e) => {
                let last = self.applied.last().cloned();
                for u in self.applied.drain(..) {
                    self.filter.predict(e, &u);
                }
                let none = vec![0.0; self.filter.controls()];
                self.filter.correct(e, &y, last.as_deref().unwrap_or(&none));
                e
            }
        };
        let shift = &self.lift * (&estimate.x - DVector::from_column_slice(&y));
        z.iter()
            .zip(shift.iter())
            .map(|(&z, s)| (z as f64 + s) as f32)
            .collect()
    }

    /// The last estimate of the read-out.
    pub fn estimate(&self) -> Option<&[f64]> {
        self.estimate.as_ref().map(|e| e.x.as_slice())
    }
}
