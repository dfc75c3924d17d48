//! Linear-systems analysis of a learned (A, B) with nalgebra, in f64: the Koopman spectrum,
//! controllability (Kalman rank of eq. 9 and the PBH test). [`SystemFacts::of`] is the one entry
//! point, shared by `cknet inspect`, training logs, `cknet eval` and the daemon.
//!
//! Every decomposition here is iterative; each runs under an iteration bound and refuses non-finite
//! input, so a corrupt matrix is an error instead of a hang.

pub mod expr;
pub mod filter;
pub mod object;
pub mod readout;

pub use readout::Readout;

use nalgebra::{Complex, DMatrix, DVector, Schur, SVD};
use serde::Serialize;

/// Iterations any one Schur or SVD may take (a 64×64 matrix converges in a few hundred).
const MAX_ITERATIONS: usize = 100_000;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    #[error("{matrix} has a non-finite entry at ({row}, {col})")]
    NonFinite {
        matrix: &'static str,
        row: usize,
        col: usize,
    },
    #[error("the {0} did not converge within {MAX_ITERATIONS} iterations")]
    NoConvergence(&'static str),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Everything the analysis says about a learned `(A, B)`: computed once, read by every caller.
#[derive(Debug, Clone, Serialize)]
pub struct SystemFacts {
    #[serde(skip)]
    pub a: DMatrix<f64>,
    #[serde(skip)]
    pub b: DMatrix<f64>,
    /// Sorted by decreasing magnitude.
    pub eigenvalues: Vec<Eigenvalue>,
    /// A unit right eigenvector per eigenvalue, in the same order.
    #[serde(skip)]
    pub eigenvectors: Vec<DVector<Complex<f64>>>,
    pub controllability: Controllability,
}

impl SystemFacts {
    /// The spectrum (with `dt` for its continuous-time form), eigenvectors and controllability
    /// (relative rank tolerance `tolerance`) of `(A, B)`. B may have zero columns.
    pub fn of(a: DMatrix<f64>, b: DMatrix<f64>, dt: f64, tolerance: f64) -> Result<Self> {
        check_finite("A", &a)?;
        check_finite("B", &b)?;
        let eigenvalues = eigenvalues(&a, dt)?;
        let eigenvectors = eigenvectors(&a, &eigenvalues)?;
        let controllability = controllability(&a, &b, tolerance)?;
        Ok(Self {
            a,
            b,
            eigenvalues,
            eigenvectors,
            controllability,
        })
    }

    /// The largest eigenvalue modulus (the spectral radius of A).
    pub fn spectral_radius(&self) -> f64 {
        self.eigenvalues.first().map_or(0.0, |e| e.magnitude)
    }
}

/// A `[L, L]` and B `[L, n]` from row-major f32 (as the model keeps them) to f64 matrices; B has zero
/// columns when `n = 0`.
pub fn matrices_from_rows(
    a: &[f32],
    b: &[f32],
    l: usize,
    n: usize,
) -> (DMatrix<f64>, DMatrix<f64>) {
    let widen = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<_>>();
    (
        DMatrix::from_row_slice(l, l, &widen(a)),
        DMatrix::from_row_slice(l, n, &widen(b)),
    )
}

fn check_finite(matrix: &'static str, m: &DMatrix<f64>) -> Result<()> {
    match m.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        // nalgebra is column-major.
        Some(i) => Err(Error::NonFinite {
            matrix,
            row: i % m.nrows(),
            col: i / m.nrows(),
        }),
    }
}

fn bounded_singular_values<D: nalgebra::ComplexField<RealField = f64>>(
    m: DMatrix<D>,
    what: &'static str,
) -> Result<Vec<f64>> {
    SVD::try_new(m, false, false, f64::EPSILON, MAX_ITERATIONS)
        .map(|svd| svd.singular_values.iter().copied().collect())
        .ok_or(Error::NoConvergence(what))
}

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
pub fn eigenvalues(a: &DMatrix<f64>, dt: f64) -> Result<Vec<Eigenvalue>> {
    check_finite("A", a)?;
    let schur = Schur::try_new(a.clone(), f64::EPSILON, MAX_ITERATIONS)
        .ok_or(Error::NoConvergence("Schur decomposition of A"))?;
    let mut values: Vec<Complex<f64>> = schur.complex_eigenvalues().iter().copied().collect();
    values.sort_by(|x, y| {
        y.norm()
            .total_cmp(&x.norm())
            .then(x.arg().total_cmp(&y.arg()))
    });
    Ok(values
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
        .collect())
}

/// A unit right eigenvector for each eigenvalue (the least singular direction of `A - λI`).
pub fn eigenvectors(a: &DMatrix<f64>, values: &[Eigenvalue]) -> Result<Vec<DVector<Complex<f64>>>> {
    let ac = a.map(|v| Complex::new(v, 0.0));
    values
        .iter()
        .map(|e| {
            let shifted = &ac - DMatrix::identity(a.nrows(), a.ncols()) * Complex::new(e.re, e.im);
            let svd = SVD::try_new(shifted, false, true, f64::EPSILON, MAX_ITERATIONS)
                .ok_or(Error::NoConvergence("SVD for an eigenvector"))?;
            let v_t = svd.v_t.expect("requested");
            let i = svd
                .singular_values
                .iter()
                .enumerate()
                .min_by(|x, y| x.1.total_cmp(y.1))
                .map(|(i, _)| i)
                .unwrap_or(0);
            Ok(v_t.row(i).adjoint())
        })
        .collect()
}

/// An orthonormal real basis `[L, r]` of the invariant subspace of `a`'s modes with |λ| ≥
/// `min_modulus`: a real mode gives its eigenvector, a complex pair the real and imaginary parts of
/// one of its eigenvectors (they span the pair's plane). Then `a V = V M` for an `r × r` M with those
/// eigenvalues, so any `a'` with `a' V = a V` keeps them. r = 0 when no mode is that large.
pub fn invariant_basis(a: &DMatrix<f64>, min_modulus: f64) -> Result<DMatrix<f64>> {
    check_finite("A", a)?;
    let values = eigenvalues(a, 1.0)?;
    let picked: Vec<Eigenvalue> = values
        .into_iter()
        .filter(|e| e.magnitude >= min_modulus && e.im >= 0.0)
        .collect();
    let vectors = eigenvectors(a, &picked)?;
    let mut columns: Vec<DVector<f64>> = Vec::new();
    for (e, v) in picked.iter().zip(&vectors) {
        let (re, im) = (v.map(|c| c.re), v.map(|c| c.im));
        if e.im > 1e-12 {
            columns.extend([re, im]);
        } else {
            // A real mode's eigenvector comes with an arbitrary complex phase: its larger part.
            columns.push(if re.norm() >= im.norm() { re } else { im });
        }
    }
    if columns.is_empty() {
        return Ok(DMatrix::zeros(a.nrows(), 0));
    }
    // Gram-Schmidt (twice, for orthogonality to working precision).
    let mut basis: Vec<DVector<f64>> = Vec::with_capacity(columns.len());
    for mut c in columns {
        for _ in 0..2 {
            for q in &basis {
                c -= q * q.dot(&c);
            }
        }
        let norm = c.norm();
        if norm > 1e-9 {
            basis.push(c / norm);
        }
    }
    Ok(DMatrix::from_columns(&basis))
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
pub fn controllability(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    tolerance: f64,
) -> Result<Controllability> {
    check_finite("A", a)?;
    check_finite("B", b)?;
    let l = a.nrows();
    let (singular_values, kalman_rank, condition_number) = if b.ncols() == 0 {
        (vec![], 0, f64::INFINITY)
    } else {
        let mut sv = bounded_singular_values(controllability_matrix(a, b), "SVD of S")?;
        sv.sort_by(|x, y| y.total_cmp(x));
        let max = sv.first().copied().unwrap_or(0.0);
        let rank = sv.iter().filter(|&&s| s > tolerance * max).count();
        let min = sv.get(l.saturating_sub(1)).copied().unwrap_or(0.0);
        (sv, rank, if min > 0.0 { max / min } else { f64::INFINITY })
    };
    let ac = a.map(|v| Complex::new(v, 0.0));
    let bc = b.map(|v| Complex::new(v, 0.0));
    let pbh: Vec<PbhMode> = eigenvalues(a, 1.0)?
        .iter()
        .map(|e| {
            let lambda = Complex::new(e.re, e.im);
            let mut m = DMatrix::<Complex<f64>>::zeros(l, l + b.ncols());
            m.view_mut((0, 0), (l, l))
                .copy_from(&(DMatrix::identity(l, l) * lambda - &ac));
            m.view_mut((0, l), (l, b.ncols())).copy_from(&bc);
            let sv = bounded_singular_values(m, "SVD of the PBH matrix")?;
            let max = sv.iter().copied().fold(0.0, f64::max);
            let min = if sv.len() >= l {
                sv.iter().copied().fold(f64::INFINITY, f64::min)
            } else {
                0.0
            };
            let relative_margin = if max > 0.0 { min / max } else { 0.0 };
            Ok(PbhMode {
                eigenvalue: (e.re, e.im),
                relative_margin,
                controllable: relative_margin > tolerance,
            })
        })
        .collect::<Result<_>>()?;
    let pbh_controllable = pbh.iter().all(|m| m.controllable) && (l == 0 || b.ncols() > 0);
    Ok(Controllability {
        dim: l,
        kalman_rank,
        tolerance,
        singular_values,
        condition_number,
        pbh,
        pbh_controllable,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_system_with_a_zero_row_in_b_is_not_controllable() {
        let a = DMatrix::from_diagonal(&DVector::from_vec(vec![0.9, 0.5, -0.3]));
        let b = DMatrix::from_column_slice(3, 1, &[1.0, 0.0, 1.0]);
        let c = controllability(&a, &b, 1e-9).unwrap();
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
        let c = controllability(&a, &b, 1e-9).unwrap();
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
        let ev = eigenvalues(&a, 0.1).unwrap();
        assert_eq!(ev.len(), 2);
        for e in &ev {
            assert!((e.magnitude - r).abs() < 1e-12);
            assert!((e.angle.abs() - th).abs() < 1e-12);
            assert!((e.continuous_re - r.ln() / 0.1).abs() < 1e-9);
        }
        let vecs = eigenvectors(&a, &ev).unwrap();
        for (e, v) in ev.iter().zip(&vecs) {
            let ac = a.map(|x| Complex::new(x, 0.0));
            let residual = &ac * v - v * Complex::new(e.re, e.im);
            assert!(residual.norm() < 1e-9);
        }
    }

    #[test]
    fn the_invariant_basis_spans_exactly_the_large_modes() {
        // A = S D S⁻¹ with a growing rotation (|λ| 1.02), a growing real mode (1.01) and three
        // decaying ones, mixed by a non-orthogonal S.
        let (r, th) = (1.02f64, 0.2f64);
        let mut d = DMatrix::<f64>::zeros(5, 5);
        d[(0, 0)] = r * th.cos();
        d[(0, 1)] = -r * th.sin();
        d[(1, 0)] = r * th.sin();
        d[(1, 1)] = r * th.cos();
        d[(2, 2)] = 1.01;
        d[(3, 3)] = 0.95;
        d[(4, 4)] = -0.5;
        let s = DMatrix::from_fn(5, 5, |i, j| {
            if i == j {
                2.0
            } else {
                0.3 * ((i * 5 + j) as f64).sin()
            }
        });
        let a = &s * d * s.clone().try_inverse().unwrap();
        let v = invariant_basis(&a, 1.0).unwrap();
        assert_eq!(v.ncols(), 3, "the pair and the real mode");
        assert!(
            (v.transpose() * &v - DMatrix::<f64>::identity(3, 3)).norm() < 1e-9,
            "orthonormal"
        );
        // Invariant: A V stays in span(V).
        let av = &a * &v;
        let outside = &av - &v * (v.transpose() * &av);
        assert!(outside.norm() < 1e-8, "{}", outside.norm());
        // It is the span of S's first three columns (the modes picked), none of the others.
        let s3 = s.columns(0, 3).into_owned();
        assert!((&s3 - &v * (v.transpose() * &s3)).norm() < 1e-8);
        let s4 = s.column(3).into_owned();
        assert!((&s4 - &v * (v.transpose() * &s4)).norm() > 0.1);
        assert_eq!(
            invariant_basis(&a, 1.015).unwrap().ncols(),
            2,
            "the pair only"
        );
        assert_eq!(invariant_basis(&a, 1.1).unwrap().ncols(), 0);
    }

    #[test]
    fn non_finite_matrices_are_refused_not_decomposed() {
        let mut a = DMatrix::<f64>::identity(4, 4);
        a[(2, 1)] = f64::NAN;
        let b = DMatrix::from_element(4, 1, 1.0);
        let err = SystemFacts::of(a.clone(), b.clone(), 0.1, 1e-9).unwrap_err();
        assert_eq!(
            err,
            Error::NonFinite {
                matrix: "A",
                row: 2,
                col: 1
            }
        );
        a[(2, 1)] = 0.0;
        let mut b_inf = b.clone();
        b_inf[(3, 0)] = f64::INFINITY;
        assert!(matches!(
            SystemFacts::of(a.clone(), b_inf, 0.1, 1e-9),
            Err(Error::NonFinite { matrix: "B", .. })
        ));
        let facts = SystemFacts::of(a, b, 0.1, 1e-9).unwrap();
        assert_eq!(facts.eigenvalues.len(), 4);
        assert!((facts.spectral_radius() - 1.0).abs() < 1e-12);
    }
}
