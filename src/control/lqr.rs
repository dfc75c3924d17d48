//! Linear-quadratic regulation of the learned latent system: the discrete algebraic Riccati equation,
//! the steady state that puts the read-out at a target, and the feedback law around it.

use super::Error;
use nalgebra::{DMatrix, DVector};

/// Riccati iterations before giving up (a stabilisable 32-state system converges in a few hundred).
const MAX_ITERATIONS: usize = 20_000;
/// Relative change of P between iterations at which the recursion has converged.
const TOLERANCE: f64 = 1e-11;

/// The stabilising solution `P` of `P = Q + Aᵀ P A − Aᵀ P B (R + Bᵀ P B)⁻¹ Bᵀ P A` and its gain
/// `K = (R + Bᵀ P B)⁻¹ Bᵀ P A` (the law is `u = −K z`).
#[derive(Debug, Clone)]
pub struct Dare {
    pub p: DMatrix<f64>,
    pub k: DMatrix<f64>,
    pub iterations: usize,
}

/// Solves the DARE by the Riccati recursion from `P = Q`, which converges to the stabilising solution
/// when (A, B) is stabilisable and (A, Q^{1/2}) detectable.
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<Dare, Error> {
    let at = a.transpose();
    let bt = b.transpose();
    let mut p = q.clone();
    for iteration in 1..=MAX_ITERATIONS {
        let s = r + &bt * &p * b;
        let s_inv = s
            .clone()
            .cholesky()
            .ok_or_else(|| Error::Planner("R + BᵀPB is not positive definite".into()))?;
        let bpa = &bt * &p * a;
        let next = q + &at * &p * a - bpa.transpose() * s_inv.solve(&bpa);
        let next = (&next + next.transpose()) * 0.5;
        if !next.iter().all(|v| v.is_finite()) {
            return Err(Error::Planner(
                "the Riccati recursion diverged: (A, B) is not stabilisable for this cost".into(),
            ));
        }
        let change = (&next - &p).norm() / next.norm().max(1e-300);
        p = next;
        if change < TOLERANCE {
            let bpa = &bt * &p * a;
            let k = (r + &bt * &p * b)
                .cholesky()
                .ok_or_else(|| Error::Planner("R + BᵀPB is not positive definite".into()))?
                .solve(&bpa);
            return Ok(Dare {
                p,
                k,
                iterations: iteration,
            });
        }
    }
    Err(Error::Planner(format!(
        "the Riccati recursion did not converge in {MAX_ITERATIONS} iterations"
    )))
}

/// The steady state `(z*, u*)` with `z* = A z* + B u*` whose read-out `C z* + d` is closest to `y*` in
/// the weights `q`. The fixed-point equations are imposed with a large weight, the target with `q`;
/// the least-squares solution of minimum norm is taken (many latents read out the same).
pub fn steady_state(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    c: &DMatrix<f64>,
    d: &DVector<f64>,
    target: &DVector<f64>,
    q: &DVector<f64>,
) -> Result<(DVector<f64>, DVector<f64>), Error> {
    const HARD: f64 = 1e4;
    let (l, n, m) = (a.nrows(), b.ncols(), c.nrows());
    let mut lhs = DMatrix::zeros(l + m, l + n);
    let mut rhs = DVector::zeros(l + m);
    lhs.view_mut((0, 0), (l, l))
        .copy_from(&((a - DMatrix::identity(l, l)) * HARD));
    lhs.view_mut((0, l), (l, n)).copy_from(&(b * HARD));
    for i in 0..m {
        let w = q[i].sqrt();
        for j in 0..l {
            lhs[(l + i, j)] = c[(i, j)] * w;
        }
        rhs[l + i] = (target[i] - d[i]) * w;
    }
    let svd = lhs.svd(true, true);
    let x = svd
        .solve(&rhs, 1e-10)
        .map_err(|e| Error::Planner(format!("steady state: {e}")))?;
    Ok((x.rows(0, l).into_owned(), x.rows(l, n).into_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_dare_matches_the_closed_form() {
        // b²p² + (r − q b² − a² r) p − q r = 0, positive root.
        let (a, b, q, r) = (1.2f64, 0.5f64, 2.0f64, 0.3f64);
        let (qa, qb, qc) = (b * b, r - q * b * b - a * a * r, -q * r);
        let p = (-qb + (qb * qb - 4.0 * qa * qc).sqrt()) / (2.0 * qa);
        let k = b * p * a / (r + b * b * p);
        let m = |v: f64| DMatrix::from_element(1, 1, v);
        let sol = dare(&m(a), &m(b), &m(q), &m(r)).unwrap();
        assert!(
            (sol.p[(0, 0)] - p).abs() < 1e-9 * p,
            "{} vs {p}",
            sol.p[(0, 0)]
        );
        assert!((sol.k[(0, 0)] - k).abs() < 1e-9, "{} vs {k}", sol.k[(0, 0)]);
        // The closed loop is stable.
        assert!((a - b * k).abs() < 1.0);
    }

    #[test]
    fn double_integrator_gain_stabilises_and_satisfies_the_riccati_equation() {
        let dt = 0.1;
        let a = DMatrix::from_row_slice(2, 2, &[1.0, dt, 0.0, 1.0]);
        let b = DMatrix::from_row_slice(2, 1, &[0.5 * dt * dt, dt]);
        let q = DMatrix::identity(2, 2);
        let r = DMatrix::from_element(1, 1, 0.1);
        let sol = dare(&a, &b, &q, &r).unwrap();
        let p = &sol.p;
        let residual = &q + a.transpose() * p * &a
            - a.transpose()
                * p
                * &b
                * (&r + b.transpose() * p * &b).try_inverse().unwrap()
                * b.transpose()
                * p
                * &a
            - p;
        assert!(residual.norm() < 1e-8 * p.norm());
        let closed = &a - &b * &sol.k;
        let radius = closed
            .complex_eigenvalues()
            .iter()
            .map(|e| e.norm())
            .fold(0.0, f64::max);
        assert!(radius < 1.0, "closed-loop spectral radius {radius}");
    }

    #[test]
    fn steady_state_reaches_a_reachable_target() {
        // z' = 0.9 z + u, y = 2 z + 1: y* = 5 needs z* = 2, u* = 0.2.
        let m = |v: f64| DMatrix::from_element(1, 1, v);
        let (z, u) = steady_state(
            &m(0.9),
            &m(1.0),
            &m(2.0),
            &DVector::from_element(1, 1.0),
            &DVector::from_element(1, 5.0),
            &DVector::from_element(1, 1.0),
        )
        .unwrap();
        assert!(
            (z[0] - 2.0).abs() < 1e-6 && (u[0] - 0.2).abs() < 1e-6,
            "{z} {u}"
        );
    }
}
