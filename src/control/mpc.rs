//! Box-constrained linear MPC for quadratic tasks: the cost over the horizon, with the LQR cost-to-go
//! as terminal cost, condensed onto the control sequence and solved as a QP with clarabel's
//! interior-point method. Unlike LQR with clipping, the bounds are part of the optimisation.
//!
//! With `z_k = A^k z0 + Σ_{j<k} A^{k-1-j} B u_j` and `e_k = C z_k + d − y*`, the cost
//! `Σ_{k=1..h} e_kᵀ Q e_k + r Σ |u_j|² + (z_h − z*)ᵀ P (z_h − z*)` is `Uᵀ H U + 2 gᵀ U + const`.

use super::{Error, Regulator, Result};
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus,
};
use nalgebra::{DMatrix, DVector};

/// The linear system and the quadratic task the QP is built from.
pub struct Problem<'a> {
    pub a: &'a DMatrix<f64>,
    pub b: &'a DMatrix<f64>,
    /// Read-out `y = C z + d`.
    pub c: &'a DMatrix<f64>,
    pub d: &'a DVector<f64>,
    pub target: &'a DVector<f64>,
    /// Diagonal of Q.
    pub q: &'a DVector<f64>,
    pub r: f64,
    pub regulator: &'a Regulator,
    pub horizon: usize,
    /// Bounds of each control component, `n` values each.
    pub u_min: &'a [f64],
    pub u_max: &'a [f64],
}

/// Interior-point iterations allowed; a box QP of this size converges in 10–30.
const MAX_ITERATIONS: u32 = 200;

impl Problem<'_> {
    /// The optimal control sequence `[h·n]` from `z0` (row-major `[h, n]`).
    pub fn solve(&self, z0: &DVector<f64>) -> Result<Vec<f64>> {
        let (h, g) = self.condensed(z0);
        let vars = h.nrows();
        // clarabel minimises ½ xᵀ P x + qᵀ x subject to A x + s = b, s ≥ 0.
        let p = upper_triangle(&(h * 2.0));
        let q: Vec<f64> = (g * 2.0).iter().copied().collect();
        let mut a = DMatrix::zeros(2 * vars, vars);
        let mut bounds = vec![0.0; 2 * vars];
        for i in 0..vars {
            a[(i, i)] = 1.0;
            a[(vars + i, i)] = -1.0;
            let n = self.u_max.len();
            bounds[i] = self.u_max[i % n];
            bounds[vars + i] = -self.u_min[i % n];
        }
        let settings = DefaultSettingsBuilder::default()
            .verbose(false)
            .max_iter(MAX_ITERATIONS)
            .build()
            .map_err(|e| Error::Planner(format!("mpc settings: {e}")))?;
        let mut solver = DefaultSolver::new(
            &p,
            &q,
            &dense_csc(&a),
            &bounds,
            &[NonnegativeConeT(2 * vars)],
            settings,
        )
        .map_err(|e| Error::Planner(format!("mpc: {e}")))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(solver
                .solution
                .x
                .iter()
                .enumerate()
                .map(|(i, u)| {
                    let n = self.u_max.len();
                    u.clamp(self.u_min[i % n], self.u_max[i % n])
                })
                .collect()),
            status => Err(Error::Planner(format!("mpc: the QP ended {status:?}"))),
        }
    }

    /// `(H, g)` of the cost `Uᵀ H U + 2 gᵀ U + const`.
    fn condensed(&self, z0: &DVector<f64>) -> (DMatrix<f64>, DVector<f64>) {
        let (l, n, hz) = (self.a.nrows(), self.b.ncols(), self.horizon);
        let qc = DMatrix::from_diagonal(self.q) * self.c;
        // Free response F_k = A^k z0 and impulse responses M_j = A^j B, j = 0..h-1.
        let mut free = Vec::with_capacity(hz + 1);
        free.push(z0.clone());
        let mut impulse = Vec::with_capacity(hz);
        impulse.push(self.b.clone());
        for k in 1..=hz {
            free.push(self.a * &free[k - 1]);
            if k < hz {
                impulse.push(self.a * &impulse[k - 1]);
            }
        }
        // z_k = F_k + Σ_{j<k} M_{k-1-j} u_j: the block of u_j in z_k is M_{k-1-j}.
        let mut hess = DMatrix::identity(hz * n, hz * n) * self.r;
        let mut grad = DVector::zeros(hz * n);
        let weighted: Vec<DMatrix<f64>> = impulse
            .iter()
            .map(|m| self.c.transpose() * &qc * m)
            .collect();
        for k in 1..=hz {
            let e0 = self.c * &free[k] + self.d - self.target;
            let qe = qc.transpose() * &e0;
            for i in 0..k {
                let mi = &impulse[k - 1 - i];
                grad.rows_mut(i * n, n)
                    .axpy(1.0, &(mi.transpose() * &qe), 1.0);
                let wi = mi.transpose();
                for j in 0..k {
                    let mut block = hess.view_mut((i * n, j * n), (n, n));
                    block += &wi * &weighted[k - 1 - j];
                }
            }
        }
        // Terminal cost on z_h − z*.
        let reg = self.regulator;
        let gh = DMatrix::from_fn(l, hz * n, |row, col| {
            let (j, c) = (col / n, col % n);
            impulse[hz - 1 - j][(row, c)]
        });
        let pg = &reg.p * &gh;
        hess += gh.transpose() * &pg;
        grad += pg.transpose() * (&free[hz] - &reg.z_star);
        (hess, grad)
    }
}

/// The upper triangle of a symmetric matrix (clarabel reads only that), column-compressed.
fn upper_triangle(m: &DMatrix<f64>) -> CscMatrix<f64> {
    csc(m, |row, col| row <= col)
}

fn dense_csc(m: &DMatrix<f64>) -> CscMatrix<f64> {
    csc(m, |_, _| true)
}

/// The non-zero entries of `m` that `keep` admits, column by column.
fn csc(m: &DMatrix<f64>, keep: impl Fn(usize, usize) -> bool) -> CscMatrix<f64> {
    let (mut colptr, mut rowval, mut nzval) = (vec![0], Vec::new(), Vec::new());
    for col in 0..m.ncols() {
        for row in 0..m.nrows() {
            let v = m[(row, col)];
            if v != 0.0 && keep(row, col) {
                rowval.push(row);
                nzval.push(v);
            }
        }
        colptr.push(rowval.len());
    }
    CscMatrix::new(m.nrows(), m.ncols(), colptr, rowval, nzval)
}
