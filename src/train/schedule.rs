//! The learning rate of each step: a linear warm-up, then the base rate scaled down on validation
//! plateaus until the run counts as converged (`train.plateau`).

use crate::config::Plateau;
use serde::{Deserialize, Serialize};

/// Where the plateau schedule stands; saved beside the optimizer state so that a resumed run
/// continues it exactly.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlateauState {
    /// Multiplier of the base rate: 1, then `factor`, `factor²`, ...
    pub scale: f64,
    /// The lowest validation loss that counted as an improvement.
    pub best: Option<f64>,
    /// Validations since then.
    pub stale: usize,
}

impl Default for PlateauState {
    fn default() -> Self {
        Self {
            scale: 1.0,
            best: None,
            stale: 0,
        }
    }
}

/// What one validation did to the schedule.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Improved,
    Stale,
    /// The rate was cut.
    Decayed,
    /// The plateau came at the lowest allowed rate: training is done.
    Converged,
}

impl PlateauState {
    /// Takes one validation loss.
    pub fn observe(&mut self, val_loss: f64, p: &Plateau) -> Verdict {
        if self
            .best
            .is_none_or(|best| val_loss < best * (1.0 - p.min_improvement))
        {
            self.best = Some(val_loss);
            self.stale = 0;
            return Verdict::Improved;
        }
        self.stale += 1;
        if p.patience == 0 || self.stale < p.patience {
            return Verdict::Stale;
        }
        self.stale = 0;
        if self.at_floor(p) {
            return Verdict::Converged;
        }
        self.scale *= p.factor;
        Verdict::Decayed
    }

    /// Whether the next plateau would end the run rather than cut the rate.
    pub fn at_floor(&self, p: &Plateau) -> bool {
        // Relative slack so that factor^k == min_scale (e.g. 0.5³ vs 0.125) counts as allowed.
        p.patience > 0 && self.scale * p.factor < p.min_scale * (1.0 - 1e-9)
    }
}

/// Learning rate at `step` (0-based): linear warm-up to `base`, times the plateau scale.
pub fn learning_rate(base: f64, warmup: usize, step: usize, scale: f64) -> f64 {
    let warm = if warmup == 0 {
        1.0
    } else {
        ((step + 1) as f64 / warmup as f64).min(1.0)
    };
    base * warm * scale
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plateau(patience: usize) -> Plateau {
        Plateau {
            patience,
            min_improvement: 0.01,
            factor: 0.5,
            min_scale: 0.25,
            ..Default::default()
        }
    }

    #[test]
    fn cuts_the_rate_after_patience_stale_validations_and_converges_at_the_floor() {
        let p = plateau(2);
        let mut s = PlateauState::default();
        use Verdict::*;
        // 0.995 is below the best but by less than 1 %: stale, and the best stays 1.0.
        let verdicts: Vec<Verdict> = [1.0, 0.995, 0.999, 0.98, 0.975, 0.976, 0.9, 0.9, 0.9]
            .iter()
            .map(|&v| s.observe(v, &p))
            .collect();
        assert_eq!(
            verdicts,
            [Improved, Stale, Decayed, Improved, Stale, Decayed, Improved, Stale, Converged]
        );
        assert_eq!(s.scale, 0.25);
        assert_eq!(s.best, Some(0.9));
    }

    #[test]
    fn patience_zero_never_cuts() {
        let p = plateau(0);
        let mut s = PlateauState::default();
        for _ in 0..10 {
            s.observe(1.0, &p);
        }
        assert_eq!(s.scale, 1.0);
    }

    #[test]
    fn warm_up_then_scaled_base_rate() {
        assert_eq!(learning_rate(1e-3, 0, 0, 1.0), 1e-3);
        assert!((learning_rate(1e-3, 100, 49, 1.0) - 5e-4).abs() < 1e-15);
        assert_eq!(learning_rate(1e-3, 100, 500, 0.5), 5e-4);
    }
}
