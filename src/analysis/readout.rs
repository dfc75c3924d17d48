//! Task read-outs: a linear map `y = C z + d` from the latent to physical quantities (the simulator's
//! state), fitted by ridge regression. A controller states its goal and its cost in `y`, which means
//! something to a person, instead of in the latent, which does not.
//!
//! A least-squares read-out shrinks each output toward its mean where the latent holds it only in
//! part: on the samples it was fitted on, its regression on the truth has slope R², not 1, so a
//! component read at R² 0.6 moves 0.6 as far as the truth does, and a cost or a gain stated in the
//! truth's units weighs it at 0.6 (or 0.36, squared). [`Readout::calibrate`] divides that slope
//! out: the read-out is noisier (a lower R²) but moves one for one with what it reads, which is what
//! feedback needs.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Ridge on the normal equations (bias column included), small against latent variances of ~1e-2.
pub const DEFAULT_RIDGE: f64 = 1e-3;

/// The smallest slope [`Readout::calibrate`] divides out: below it the latent holds too little of
/// the output, and the calibrated read-out would be mostly its noise magnified.
pub const MIN_CALIBRATION_SLOPE: f64 = 0.2;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    #[error("read-out fit: {0}")]
    Shape(String),
    #[error("read-out fit: the normal equations are singular (too few or identical samples)")]
    Singular,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Readout {
    /// What each output is (e.g. `position`, `velocity`).
    pub names: Vec<String>,
    /// Latent size L.
    pub latent: usize,
    /// `C`, row-major `[m, L]`.
    pub c: Vec<f64>,
    /// `d`, `[m]`.
    pub d: Vec<f64>,
    /// R² of each output on the samples it was fitted on.
    pub r2: Vec<f64>,
    /// How many samples, and from where (free text, e.g. the dataset id and split).
    pub samples: usize,
    pub fitted_on: String,
    /// What each output was fitted to, as an expression over the recorded state columns
    /// ([`Output`]); empty for a read-out of the state columns themselves, one per output.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub formulas: Vec<String>,
    /// The second-order fit on the same samples, for a read-out fitted with second-order terms
    /// (`cknet readout --quadratic`). Everything that evaluates the read-out (Encode, Predict, CEM,
    /// evaluation) uses it; `c` and `d` stay the first-order fit, which LQR and MPC need.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub quadratic: Option<Quadratic>,
    /// For a calibrated read-out ([`Readout::calibrate`]), the slope of each output's least-squares
    /// fit on the truth that was divided out; empty for a plain least-squares read-out.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub calibration: Vec<f64>,
    /// The Kalman filter a feedback controller runs on this read-out (`cknet readout --filter`),
    /// [`super::filter`]; refitting the read-out drops it, since its noise is the read-out's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter: Option<super::filter::ReadoutFilter>,
}

/// `y_i = d_i + C_i z + Σ_{j ≤ k} Q_i,jk z_j z_k`: a read-out of what a linear latent holds only
/// as a product of its coordinates (a pendulum's height and energy as it swings, say).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Quadratic {
    /// `C`, row-major `[m, L]`.
    pub c: Vec<f64>,
    /// `d`, `[m]`.
    pub d: Vec<f64>,
    /// `Q`, `[m, L(L+1)/2]`: each output's upper triangle `(j, k ≥ j)` row by row.
    pub q: Vec<f64>,
    /// R² of each output on the samples it was fitted on.
    pub r2: Vec<f64>,
}

impl Quadratic {
    /// `[S_1 … S_m]` `[L, m·L]` row-major, `S_i` the symmetric matrix with `zᵀ S_i z = Σ_{j ≤ k}
    /// Q_i,jk z_j z_k` (half of each off-diagonal coefficient on either side).
    fn symmetric(&self) -> Vec<f32> {
        let m = self.d.len();
        let l = self.c.len() / m.max(1);
        let p = triangle(l);
        let mut s = vec![0f32; l * m * l];
        for (i, q) in self.q.chunks_exact(p).enumerate() {
            let mut at = 0;
            for j in 0..l {
                for k in j..l {
                    let v = if j == k { q[at] } else { q[at] / 2.0 } as f32;
                    s[j * m * l + i * l + k] = v;
                    s[k * m * l + i * l + j] = v;
                    at += 1;
                }
            }
        }
        s
    }
}

/// Which terms a read-out is fitted with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Terms {
    Linear,
    /// The linear fit and, beside it, the fit with every product `z_j z_k` too.
    Quadratic,
}

/// Products in the upper triangle of `[L, L]`.
pub fn triangle(latent: usize) -> usize {
    latent * (latent + 1) / 2
}

/// One output of a read-out to fit: a name and what it is, a state column or an expression over
/// the columns (`height=sin(3*position)`).
#[derive(Debug, Clone, PartialEq)]
pub struct Output {
    pub name: String,
    pub expr: super::expr::Expr,
}

impl Output {
    /// Parses `name=expr` or a bare column `name`, against the state's `columns`.
    pub fn parse(spec: &str, columns: &[String]) -> Result<Self, Error> {
        let (name, source) = match spec.split_once('=') {
            Some((n, e)) => (n.trim(), e.trim()),
            None => (spec.trim(), spec.trim()),
        };
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(Error::Shape(format!(
                "output '{spec}': the name must be letters, digits, '_', '-' or '.'"
            )));
        }
        let expr = super::expr::Expr::parse(source, columns)
            .map_err(|e| Error::Shape(format!("output '{name}': {e}")))?;
        Ok(Self {
            name: name.to_string(),
            expr,
        })
    }

    /// Every state column as itself.
    pub fn columns(columns: &[String]) -> Vec<Self> {
        columns
            .iter()
            .map(|c| Self::parse(c, columns).expect("a column parses as itself"))
            .collect()
    }
}

impl Readout {
    /// Least squares with a ridge of `ridge` on `[z, 1]` (and, with [`Terms::Quadratic`], on
    /// `[z, z_j z_k, 1]` beside it): latents `z` `[N, L]`, targets `y` `[N, m]`.
    pub fn fit(
        z: &[f32],
        latent: usize,
        y: &[f64],
        names: Vec<String>,
        ridge: f64,
        fitted_on: String,
        terms: Terms,
    ) -> Result<Self, Error> {
        let m = names.len();
        if latent == 0 || m == 0 || !z.len().is_multiple_of(latent) {
            return Err(Error::Shape(format!(
                "{} latent values are not rows of L = {latent}, or no outputs",
                z.len()
            )));
        }
        let n = z.len() / latent;
        if y.len() != n * m {
            return Err(Error::Shape(format!(
                "{} target values, {n} samples of {m} outputs need {}",
                y.len(),
                n * m
            )));
        }
        let linear = least_squares(z, latent, y, m, ridge, Terms::Linear)?;
        let quadratic = match terms {
            Terms::Linear => None,
            Terms::Quadratic => {
                let full = least_squares(z, latent, y, m, ridge, Terms::Quadratic)?;
                let p = triangle(latent);
                let coef = &full.coef;
                let row = |r: usize, from: usize, len: usize| {
                    (0..len)
                        .map(move |j| coef[(from + j, r)])
                        .collect::<Vec<_>>()
                };
                Some(Quadratic {
                    c: (0..m).flat_map(|r| row(r, 0, latent)).collect(),
                    q: (0..m).flat_map(|r| row(r, latent, p)).collect(),
                    d: (0..m).map(|r| coef[(latent + p, r)]).collect(),
                    r2: full.r2.clone(),
                })
            }
        };
        Ok(Self {
            names,
            latent,
            c: (0..m)
                .flat_map(|r| (0..latent).map(move |j| (r, j)))
                .map(|(r, j)| linear.coef[(j, r)])
                .collect(),
            d: (0..m).map(|r| linear.coef[(latent, r)]).collect(),
            r2: linear.r2,
            samples: n,
            fitted_on,
            formulas: Vec::new(),
            quadratic,
            calibration: Vec::new(),
            filter: None,
        })
    }

    /// Rescales each output about its mean so that on the samples `z` `[N, L]`, `y` `[N, m]` its
    /// regression on the truth has slope 1 instead of the least-squares fit's (about its R²):
    /// `y'_i = ȳ_i + (ŷ_i − mean ŷ_i) / b_i`, `b_i = cov(ŷ_i, y_i) / var(y_i)`. `r2` becomes the
    /// calibrated read-out's own R² on the samples, `calibration` the slopes `b`. Linear read-outs
    /// only: a second-order one is evaluated by Encode and Predict, and LQR uses its linear part.
    pub fn calibrate(&mut self, z: &[f32], y: &[f64]) -> Result<(), Error> {
        if self.quadratic.is_some() {
            return Err(Error::Shape(
                "a second-order read-out cannot be calibrated (fit it without --quadratic)".into(),
            ));
        }
        let (m, l) = (self.outputs(), self.latent);
        let n = z.len() / l.max(1);
        if n < 2 || z.len() != n * l || y.len() != n * m {
            return Err(Error::Shape(format!(
                "calibration needs at least two samples of L = {l} latents and {m} targets, got {} \
                 latent and {} target values",
                z.len(),
                y.len()
            )));
        }
        let fitted = self.apply_rows(z);
        let mut slopes = Vec::with_capacity(m);
        for i in 0..m {
            let truth = y.iter().skip(i).step_by(m);
            let read = fitted.iter().skip(i).step_by(m);
            let (mean_y, mean_read) = (mean(truth.clone()), mean(read.clone()));
            let (mut cov, mut var) = (0.0, 0.0);
            for (&t, &r) in truth.zip(read) {
                cov += (r - mean_read) * (t - mean_y);
                var += (t - mean_y) * (t - mean_y);
            }
            if var <= 0.0 {
                return Err(Error::Shape(format!(
                    "output '{}' does not vary on these samples: nothing to calibrate against",
                    self.names[i]
                )));
            }
            let b = cov / var;
            if b.is_nan() || b < MIN_CALIBRATION_SLOPE {
                return Err(Error::Shape(format!(
                    "output '{}': the latent holds too little of it to calibrate (the read-out's \
                     slope on the truth is {b:.3}, under {MIN_CALIBRATION_SLOPE}; R² {:.3}); drop \
                     the output or fit without --calibrate",
                    self.names[i], self.r2[i]
                )));
            }
            for c in &mut self.c[i * l..(i + 1) * l] {
                *c /= b;
            }
            self.d[i] = mean_y + (self.d[i] - mean_read) / b;
            slopes.push(b);
        }
        self.r2 = r2_per_output(&self.apply_rows(z), y, m);
        self.calibration = slopes;
        Ok(())
    }

    /// R² of each output as the read-out is evaluated: the second-order fit's where there is one.
    pub fn applied_r2(&self) -> &[f64] {
        self.quadratic.as_ref().map_or(&self.r2, |q| &q.r2)
    }

    /// Number of outputs m.
    pub fn outputs(&self) -> usize {
        self.names.len()
    }

    /// `y` for one latent `[L]`: `C z + d`, or the second-order fit where there is one.
    pub fn apply(&self, z: &[f32]) -> Vec<f64> {
        self.apply_rows(z)
    }

    /// `y` for each row of latents `[N, L]`: `[N, m]`, in one buffer (planners call this for every
    /// candidate step).
    pub fn apply_rows(&self, z: &[f32]) -> Vec<f64> {
        let l = self.latent;
        let mut out = Vec::with_capacity(z.len() / l * self.outputs());
        let Some(quad) = &self.quadratic else {
            for row in z.chunks_exact(l) {
                out.extend(
                    self.c
                        .chunks_exact(l)
                        .zip(&self.d)
                        .map(|(c, d)| d + dot(c, row)),
                );
            }
            return out;
        };
        // y_i = d_i + z·(c_i + S_i z) with S_i the symmetric form of Q_i: one f32 gemm
        // Z [N, L] × [S_1 … S_m] [L, m·L] for all rows, then a dot per output. A CEM round
        // evaluates K·(h + 1) rows (128 × 21); a product buffer and a dot per row per output
        // took most of a control step.
        let m = self.outputs();
        let sym = quad.symmetric();
        let rows = z.len() / l;
        let mut v = vec![0f32; rows * m * l];
        crate::model::koopman::add_control_terms(z, &sym, &mut v, rows, l, m * l);
        for (row, vs) in z.chunks_exact(l).zip(v.chunks_exact(m * l)) {
            for (i, (c, vi)) in quad.c.chunks_exact(l).zip(vs.chunks_exact(l)).enumerate() {
                let y: f64 = row
                    .iter()
                    .zip(c.iter().zip(vi))
                    .map(|(&zj, (&cj, &sj))| zj as f64 * (cj + sj as f64))
                    .sum();
                out.push(quad.d[i] + y);
            }
        }
        out
    }

    /// Whether the read-out has second-order terms (then LQR and MPC use only its linear fit).
    pub fn is_quadratic(&self) -> bool {
        self.quadratic.is_some()
    }

    /// `C` as a matrix `[m, L]`.
    pub fn c_matrix(&self) -> DMatrix<f64> {
        DMatrix::from_row_slice(self.outputs(), self.latent, &self.c)
    }

    pub fn d_vector(&self) -> DVector<f64> {
        DVector::from_column_slice(&self.d)
    }

    /// What output `i` was fitted to (its formula, or its name for a state column).
    pub fn formula(&self, i: usize) -> &str {
        self.formulas.get(i).unwrap_or(&self.names[i])
    }

    /// The true value of each output on a recorded state with these `columns`; `None` for an
    /// output whose formula needs a column the state does not have.
    pub fn truth(&self, columns: &[String]) -> Vec<Option<super::expr::Expr>> {
        truth_of(&self.names, &self.formulas, columns)
    }

    /// Checks the sizes against a model of `latent` latents and `controls` controls, and that every
    /// number is finite (a read-out from a file).
    pub fn validate(&self, latent: usize, controls: usize) -> Result<(), Error> {
        let m = self.outputs();
        if !self.formulas.is_empty() && self.formulas.len() != m {
            return Err(Error::Shape(format!(
                "{} formulas for {m} outputs",
                self.formulas.len()
            )));
        }
        if self.latent != latent
            || self.c.len() != m * latent
            || self.d.len() != m
            || self.r2.len() != m
        {
            return Err(Error::Shape(format!(
                "C is {} values for {m} outputs of L = {} (the model's L is {latent}), d {}, R² {}",
                self.c.len(),
                self.latent,
                self.d.len(),
                self.r2.len()
            )));
        }
        if self.c.iter().chain(&self.d).any(|v| !v.is_finite()) {
            return Err(Error::Shape("C or d has a non-finite entry".into()));
        }
        if !(self.calibration.is_empty()
            || self.calibration.len() == m
                && self.calibration.iter().all(|b| b.is_finite() && *b > 0.0))
        {
            return Err(Error::Shape(format!(
                "calibration: {} slopes for {m} outputs, each finite and positive",
                self.calibration.len()
            )));
        }
        if let Some(filter) = &self.filter {
            if self.quadratic.is_some() {
                return Err(Error::Shape(
                    "a filter needs a linear read-out (the latent correction inverts C)".into(),
                ));
            }
            filter.validate(m, controls)?;
        }
        if let Some(q) = &self.quadratic {
            if q.c.len() != m * latent
                || q.d.len() != m
                || q.q.len() != m * triangle(latent)
                || q.r2.len() != m
            {
                return Err(Error::Shape(format!(
                    "quadratic: C {}, d {}, Q {}, R² {} values for {m} outputs of L = {latent} \
                     (Q needs m·L(L+1)/2 = {})",
                    q.c.len(),
                    q.d.len(),
                    q.q.len(),
                    q.r2.len(),
                    m * triangle(latent)
                )));
            }
            if q.c.iter().chain(&q.d).chain(&q.q).any(|v| !v.is_finite()) {
                return Err(Error::Shape("quadratic: a non-finite entry".into()));
            }
        }
        Ok(())
    }
}

/// `1 − SSE / SST` of each of `m` outputs, `estimate` and `truth` `[N, m]` row by row.
pub fn r2_per_output(estimate: &[f64], truth: &[f64], m: usize) -> Vec<f64> {
    (0..m)
        .map(|i| {
            let truth = || truth.iter().skip(i).step_by(m);
            let mean_y = mean(truth());
            let (sse, sst) = truth()
                .zip(estimate.iter().skip(i).step_by(m))
                .fold((0.0, 0.0), |(sse, sst), (&t, &x)| {
                    (sse + (t - x) * (t - x), sst + (t - mean_y) * (t - mean_y))
                });
            1.0 - sse / sst.max(1e-300)
        })
        .collect()
}

fn mean<'a>(values: impl Iterator<Item = &'a f64> + Clone) -> f64 {
    let n = values.clone().count();
    values.sum::<f64>() / n as f64
}

/// The products `z_j z_k`, `j ≤ k`, row by row: `[L(L+1)/2]` into `out`.
fn upper_products(z: &[f32], out: &mut [f32]) {
    let mut at = 0;
    for (j, &a) in z.iter().enumerate() {
        for &b in &z[j..] {
            out[at] = a * b;
            at += 1;
        }
    }
}

/// A ridge fit's coefficients `[features, m]` (the bias last) and the R² of each output.
struct Solved {
    coef: DMatrix<f64>,
    r2: Vec<f64>,
}

/// Rows of features at a time: the normal equations are summed block by block, so a second-order
/// fit of 124 000 rows of L = 32 (561 features) never holds its whole design matrix.
const BLOCK: usize = 2048;

fn least_squares(
    z: &[f32],
    latent: usize,
    y: &[f64],
    m: usize,
    ridge: f64,
    terms: Terms,
) -> Result<Solved, Error> {
    let width = latent
        + match terms {
            Terms::Linear => 0,
            Terms::Quadratic => triangle(latent),
        }
        + 1;
    let mut gram = DMatrix::<f64>::zeros(width, width);
    let mut moment = DMatrix::<f64>::zeros(width, m);
    let (mut sum, mut sum_sq) = (vec![0f64; m], vec![0f64; m]);
    let mut products = vec![0f32; triangle(latent)];
    for (rows, targets) in z.chunks(BLOCK * latent).zip(y.chunks(BLOCK * m)) {
        let count = rows.len() / latent;
        let mut design = DMatrix::<f64>::zeros(count, width);
        for (i, row) in rows.chunks_exact(latent).enumerate() {
            for (j, &v) in row.iter().enumerate() {
                design[(i, j)] = v as f64;
            }
            if terms == Terms::Quadratic {
                upper_products(row, &mut products);
                for (j, &v) in products.iter().enumerate() {
                    design[(i, latent + j)] = v as f64;
                }
            }
            design[(i, width - 1)] = 1.0;
        }
        let targets = DMatrix::from_row_slice(count, m, targets);
        gram += design.transpose() * &design;
        moment += design.transpose() * &targets;
        for (j, col) in targets.column_iter().enumerate() {
            sum[j] += col.sum();
            sum_sq[j] += col.iter().map(|v| v * v).sum::<f64>();
        }
    }
    let coef = (gram.clone() + DMatrix::identity(width, width) * ridge)
        .cholesky()
        .ok_or(Error::Singular)?
        .solve(&moment);
    let n = (z.len() / latent) as f64;
    // Residual sum of squares from the normal equations: y·y − 2 w·Xᵀy + wᵀ XᵀX w.
    let r2 = (0..m)
        .map(|j| {
            let w = coef.column(j);
            let residual =
                sum_sq[j] - 2.0 * w.dot(&moment.column(j)) + (w.transpose() * &gram * w)[(0, 0)];
            let total = sum_sq[j] - sum[j] * sum[j] / n;
            1.0 - residual.max(0.0) / total.max(1e-300)
        })
        .collect();
    Ok(Solved { coef, r2 })
}

/// `Σ c_j v_j` in f64 over four partial sums, which vectorise (a single sum is one chain of
/// dependent adds; a 64-candidate, 120-step Predict with read-outs takes 7 744 rows × m of them).
fn dot(c: &[f64], v: &[f32]) -> f64 {
    let mut parts = [0f64; 4];
    let (c4, v4) = (c.chunks_exact(4), v.chunks_exact(4));
    let tail: f64 = c4
        .remainder()
        .iter()
        .zip(v4.remainder())
        .map(|(c, &v)| c * v as f64)
        .sum();
    for (c, v) in c4.zip(v4) {
        for i in 0..4 {
            parts[i] += c[i] * v[i] as f64;
        }
    }
    (parts[0] + parts[1]) + (parts[2] + parts[3]) + tail
}

/// [`Readout::truth`] of outputs known only by their `names` and `formulas` (a served model's):
/// each output's formula (its name where it has none) on a state with these `columns`.
pub fn truth_of(
    names: &[String],
    formulas: &[String],
    columns: &[String],
) -> Vec<Option<super::expr::Expr>> {
    names
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let formula = formulas.get(i).unwrap_or(name);
            super::expr::Expr::parse(formula, columns).ok()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_synthetic_linear_map_is_recovered_exactly() {
        let (l, n) = (3, 40);
        let c = [0.5, -1.0, 2.0, 0.0, 3.0, 0.25];
        let d = [0.1, -0.7];
        let mut z = Vec::new();
        let mut y = Vec::new();
        for i in 0..n {
            let row: Vec<f32> = (0..l)
                .map(|j| ((i * 7 + j * 13) % 17) as f32 / 17.0 - 0.5)
                .collect();
            for r in 0..2 {
                y.push(d[r] + (0..l).map(|j| c[r * l + j] * row[j] as f64).sum::<f64>());
            }
            z.extend(row);
        }
        let names = vec!["a".to_string(), "b".to_string()];
        let fit = Readout::fit(&z, l, &y, names, 1e-12, "synthetic".into(), Terms::Linear).unwrap();
        for (got, want) in fit.c.iter().zip(&c) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        for (got, want) in fit.d.iter().zip(&d) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert!(fit.r2.iter().all(|&r| r > 1.0 - 1e-9));
        let y0 = fit.apply(&z[..l]);
        assert!((y0[0] - y[0]).abs() < 1e-6 && (y0[1] - y[1]).abs() < 1e-6);
        fit.validate(l, 1).unwrap();
        assert!(fit.validate(l + 1, 1).is_err());
    }

    #[test]
    fn mismatched_targets_are_errors() {
        let err = Readout::fit(
            &[0.0; 6],
            3,
            &[0.0; 3],
            vec!["a".into()],
            1e-3,
            String::new(),
            Terms::Linear,
        );
        assert!(matches!(err, Err(Error::Shape(_))));
    }

    #[test]
    fn a_synthetic_product_is_recovered_by_the_second_order_fit_only() {
        let (l, n) = (3, 200);
        let mut z = Vec::new();
        let mut y = Vec::new();
        for i in 0..n {
            let row: Vec<f32> = (0..l)
                .map(|j| ((i * 7 + j * 13 + i * i * j) % 29) as f32 / 29.0 - 0.5)
                .collect();
            // y = 0.3 + z0 − 2 z0 z2 + z1²
            let (a, b, c) = (row[0] as f64, row[1] as f64, row[2] as f64);
            y.push(0.3 + a - 2.0 * a * c + b * b);
            z.extend(row);
        }
        let fit = Readout::fit(
            &z,
            l,
            &y,
            vec!["y".into()],
            1e-12,
            String::new(),
            Terms::Quadratic,
        )
        .unwrap();
        fit.validate(l, 1).unwrap();
        let q = fit.quadratic.as_ref().unwrap();
        // Upper triangle of L = 3: (0,0) (0,1) (0,2) (1,1) (1,2) (2,2).
        let want = [0.0, 0.0, -2.0, 1.0, 0.0, 0.0];
        for (got, want) in q.q.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{:?}", q.q);
        }
        assert!(
            q.r2[0] > 1.0 - 1e-9 && fit.r2[0] < 0.99,
            "{:?} {:?}",
            q.r2,
            fit.r2
        );
        assert_eq!(fit.applied_r2(), &q.r2[..]);
        for (row, want) in z.chunks_exact(l).zip(&y).take(20) {
            assert!((fit.apply(row)[0] - want).abs() < 1e-5);
        }
        let mut broken = fit.clone();
        broken.quadratic.as_mut().unwrap().q.pop();
        assert!(broken.validate(l, 1).is_err());
    }

    /// A latent that holds the state with noise of its own: the least-squares read-out moves
    /// R² as far as the truth, the calibrated one as far (slope 1 on the samples), noisier.
    #[test]
    fn calibration_divides_out_the_least_squares_shrinkage() {
        let (l, n) = (2, 400);
        let noise = |i: usize, k: f64| ((i as f64 * k).sin() * 43758.5453).fract() - 0.5;
        let (mut z, mut y) = (Vec::new(), Vec::new());
        for i in 0..n {
            let s = 2.0 * noise(i, 12.9898) + 3.0;
            // z0 reads s with noise of half its spread; z1 is noise alone.
            z.extend([
                (0.5 * s + 0.5 * noise(i, 78.233)) as f32,
                noise(i, 37.719) as f32,
            ]);
            y.push(s);
        }
        let fit = |z: &[f32]| {
            Readout::fit(
                z,
                l,
                &y,
                vec!["s".into()],
                1e-12,
                String::new(),
                Terms::Linear,
            )
            .unwrap()
        };
        let plain = fit(&z);
        let slope = |r: &Readout| {
            let read = r.apply_rows(&z);
            let (my, mr) = (mean(y.iter()), mean(read.iter()));
            let cov: f64 = y.iter().zip(&read).map(|(t, p)| (t - my) * (p - mr)).sum();
            let var: f64 = y.iter().map(|t| (t - my) * (t - my)).sum();
            (cov / var, mr - my)
        };
        let (b, _) = slope(&plain);
        assert!(
            b < 0.9 && (b - plain.r2[0]).abs() < 1e-6,
            "slope {b}, R² {}",
            plain.r2[0]
        );
        let mut calibrated = plain.clone();
        calibrated.calibrate(&z, &y).unwrap();
        let (b1, offset) = slope(&calibrated);
        assert!(
            (b1 - 1.0).abs() < 1e-9 && offset.abs() < 1e-9,
            "slope {b1}, mean off by {offset}"
        );
        assert!((calibrated.calibration[0] - b).abs() < 1e-12);
        assert!(
            calibrated.r2[0] < plain.r2[0],
            "{:?} vs {:?}",
            calibrated.r2,
            plain.r2
        );
        calibrated.validate(l, 1).unwrap();
        // An output the latent does not hold is refused by name.
        let unrelated: Vec<f64> = (0..n).map(|i| noise(i, 3.1)).collect();
        let mut blind = Readout::fit(
            &z,
            l,
            &unrelated,
            vec!["blind".into()],
            1e-12,
            String::new(),
            Terms::Linear,
        )
        .unwrap();
        let err = blind.calibrate(&z, &unrelated).unwrap_err().to_string();
        assert!(
            err.contains("'blind'") && err.contains("too little"),
            "{err}"
        );
        let err = plain.clone().calibrate(&z, &vec![1.5; n]).unwrap_err();
        assert!(err.to_string().contains("does not vary"), "{err}");
        let mut broken = calibrated;
        broken.calibration = vec![0.0];
        assert!(broken.validate(l, 1).is_err());
    }
}
