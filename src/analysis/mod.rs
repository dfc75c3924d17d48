//! Linear-systems analysis of a learned (A, B) with nalgebra, in f64: the Koopman spectrum,
//! controllability (Kalman rank of eq. 9 and the PBH test). Shared by `cknet inspect`, training logs
//! and the daemon.

use nalgebra::{Complex, DMatrix, DVector};
use serde::Serialize;

#[derive(Debug, Clone, Serialize)]
pub struct Eigenvalue {
    pub re: f64,
    pub im: f64,
    pub magnitude: f64,
    /// Argument in radians.
    pub angle: f64,
    /// Continuous-time `ln(λ)/dt`: real part = growth rate (1/s), imaginary part = angular frequency.
    pub continuous_re: f64,
    pub continuous_im: f64,
}

/// Eigenvalues of `a`, sorted by decreasing magnitude (ties: by angle).
pub fn eigenvalues(a: &DMatrix<f64>, dt: f64) -> Vec<Eigenvalue> {
    let mut values: Vec<Complex<f64>> = a.complex_eigenvalues().iter().copied().collect();
    values.sort_by(|x, y| {
        y.norm()
            .total_cmp(&x.norm())
            .then(x.arg().total_cmp(&y.arg()))
    });
    values
        .into_iter()
        .map(|l| {
            let ln = l.ln();
            Eigenvalue {
                re: l.re,
                im: l.im,
                magnitude: l.norm(),
                angle: l.arg(),
                continuous_re: ln.re / dt,
                continuous_im: ln.im / dt,
            }
        })
        .collect()
}

/// A unit right eigenvector for each eigenvalue (the least singular direction of `A - λI`).
pub fn eigenvectors(a: &DMatrix<f64>, values: &[Eigenvalue]) -> Vec<DVector<Complex<f64>>> {
    let ac = a.map(|v| Complex::new(v, 0.0));
    values
        .iter()
        .map(|e| {
            let shifted = &ac - DMatrix::identity(a.nrows(), a.ncols()) * Complex::new(e.re, e.im);
            let svd = shifted.svd(false, true);
            let v_t = svd.v_t.expect("requested");
            let i = svd
                .singular_values
                .iter()
                .enumerate()
                .min_by(|x, y| x.1.total_cmp(y.1))
                .map(|(i, _)| i)
                .unwrap_or(0);
            v_t.row(i).adjoint()
        })
        .collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct PbhMode {
    pub eigenvalue: (f64, f64),
    /// Smallest singular value of `[λI - A, B]`, relative to the largest.
    pub relative_margin: f64,
    pub controllable: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct Controllability {
    pub dim: usize,
    /// rank(S) of eq. 9 from the singular values of S with the relative tolerance below.
    pub kalman_rank: usize,
    pub tolerance: f64,
    pub singular_values: Vec<f64>,
    /// σ_max / σ_min of S (infinite when S is rank deficient to working precision).
    pub condition_number: f64,
    /// The PBH test per eigenvalue; the system is controllable iff every mode is.
    pub pbh: Vec<PbhMode>,
    pub pbh_controllable: bool,
}

/// `S = [B, AB, ..., A^{L-1} B]`.
pub fn controllability_matrix(a: &DMatrix<f64>, b: &DMatrix<f64>) -> DMatrix<f64> {
    let l = a.nrows();
    let n = b.ncols();
    let mut s = DMatrix::zeros(l, l * n);
    let mut block = b.clone();
    for k in 0..l {
        s.view_mut((0, k * n), (l, n)).copy_from(&block);
        block = a * &block;
    }
    s
}

/// Kalman rank and PBH test of (A, B). A system with n = 0 is controllable only if L = 0.
pub fn controllability(a: &DMatrix<f64>, b: &DMatrix<f64>, tolerance: f64) -> Controllability {
    let l = a.nrows();
    let (singular_values, kalman_rank, condition_number) = if b.ncols() == 0 {
        (vec![], 0, f64::INFINITY)
    } else {
        let mut sv: Vec<f64> = controllability_matrix(a, b)
            .singular_values()
            .iter()
            .copied()
            .collect();
        sv.sort_by(|x, y| y.total_cmp(x));
        let max = sv.first().copied().unwrap_or(0.0);
        let rank = sv.iter().filter(|&&s| s > tolerance * max).count();
        let min = sv.get(l.saturating_sub(1)).copied().unwrap_or(0.0);
        (sv, rank, if min > 0.0 { max / min } else { f64::INFINITY })
    };
    let ac = a.map(|v| Complex::new(v, 0.0));
    let bc = b.map(|v| Complex::new(v, 0.0));
    let pbh: Vec<PbhMode> = eigenvalues(a, 1.0)
        .iter()
        .map(|e| {
            let lambda = Complex::new(e.re, e.im);
            let mut m = DMatrix::<Complex<f64>>::zeros(l, l + b.ncols());
            m.view_mut((0, 0), (l, l))
                .copy_from(&(DMatrix::identity(l, l) * lambda - &ac));
            m.view_mut((0, l), (l, b.ncols())).copy_from(&bc);
            let sv = m.singular_values();
            let max = sv.iter().copied().fold(0.0, f64::max);
            let min = if sv.len() >= l {
                sv.iter().copied().fold(f64::INFINITY, f64::min)
            } else {
                0.0
            };
            let relative_margin = if max > 0.0 { min / max } else { 0.0 };
            PbhMode {
                eigenvalue: (e.re, e.im),
                relative_margin,
                controllable: relative_margin > tolerance,
            }
        })
        .collect();
    let pbh_controllable = pbh.iter().all(|m| m.controllable) && (l == 0 || b.ncols() > 0);
    Controllability {
        dim: l,
        kalman_rank,
        tolerance,
        singular_values,
        condition_number,
        pbh,
        pbh_controllable,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_system_with_a_zero_row_in_b_is_not_controllable() {
        let a = DMatrix::from_diagonal(&DVector::from_vec(vec![0.9, 0.5, -0.3]));
        let b = DMatrix::from_column_slice(3, 1, &[1.0, 0.0, 1.0]);
        let c = controllability(&a, &b, 1e-9);
        assert_eq!(c.kalman_rank, 2);
        assert!(!c.pbh_controllable);
        let bad: Vec<_> = c
            .pbh
            .iter()
            .filter(|m| !m.controllable)
            .map(|m| m.eigenvalue)
            .collect();
        assert_eq!(bad, vec![(0.5, 0.0)]);
    }

    #[test]
    fn companion_system_is_controllable() {
        let a = DMatrix::from_row_slice(3, 3, &[0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.2, -0.5, 0.9]);
        let b = DMatrix::from_column_slice(3, 1, &[0.0, 0.0, 1.0]);
        let c = controllability(&a, &b, 1e-9);
        assert_eq!(c.kalman_rank, 3);
        assert!(c.pbh_controllable);
        assert!(c.condition_number.is_finite());
    }

    #[test]
    fn eigenvalues_of_a_rotation_and_their_continuous_time_form() {
        let (r, th) = (0.9f64, 0.3f64);
        let a = DMatrix::from_row_slice(
            2,
            2,
            &[r * th.cos(), -r * th.sin(), r * th.sin(), r * th.cos()],
        );
        let ev = eigenvalues(&a, 0.1);
        assert_eq!(ev.len(), 2);
        for e in &ev {
            assert!((e.magnitude - r).abs() < 1e-12);
            assert!((e.angle.abs() - th).abs() < 1e-12);
            assert!((e.continuous_re - r.ln() / 0.1).abs() < 1e-9);
        }
        let vecs = eigenvectors(&a, &ev);
        for (e, v) in ev.iter().zip(&vecs) {
            let ac = a.map(|x| Complex::new(x, 0.0));
            let residual = &ac * v - v * Complex::new(e.re, e.im);
            assert!(residual.norm() < 1e-9);
        }
    }
}
