//! Task read-outs: a linear map `y = C z + d` from the latent to physical quantities (the simulator's
//! state), fitted by ridge regression. A controller states its goal and its cost in `y`, which means
//! something to a person, instead of in the latent, which does not.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

/// Ridge on the normal equations (bias column included), small against latent variances of ~1e-2.
pub const DEFAULT_RIDGE: f64 = 1e-3;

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
    /// Least squares with a ridge of `ridge` on `[z, 1]`: latents `z` `[N, L]`, targets `y` `[N, m]`.
    pub fn fit(
        z: &[f32],
        latent: usize,
        y: &[f64],
        names: Vec<String>,
        ridge: f64,
        fitted_on: String,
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
        let design = DMatrix::from_fn(n, latent + 1, |i, j| {
            if j < latent {
                z[i * latent + j] as f64
            } else {
                1.0
            }
        });
        let targets = DMatrix::from_row_slice(n, m, y);
        let gram = design.transpose() * &design + DMatrix::identity(latent + 1, latent + 1) * ridge;
        let coef = gram
            .cholesky()
            .ok_or(Error::Singular)?
            .solve(&(design.transpose() * &targets)); // [L + 1, m]
        let fitted = &design * &coef;
        let r2 = (0..m)
            .map(|j| {
                let col = targets.column(j);
                let mean = col.mean();
                let total: f64 = col.iter().map(|v| (v - mean).powi(2)).sum();
                let residual: f64 = col
                    .iter()
                    .zip(fitted.column(j).iter())
                    .map(|(a, b)| (a - b).powi(2))
                    .sum();
                1.0 - residual / total.max(1e-300)
            })
            .collect();
        Ok(Self {
            names,
            latent,
            c: (0..m)
                .flat_map(|r| (0..latent).map(move |j| (r, j)))
                .map(|(r, j)| coef[(j, r)])
                .collect(),
            d: (0..m).map(|r| coef[(latent, r)]).collect(),
            r2,
            samples: n,
            fitted_on,
            formulas: Vec::new(),
        })
    }

    /// Number of outputs m.
    pub fn outputs(&self) -> usize {
        self.names.len()
    }

    /// `y = C z + d` for one latent `[L]`.
    pub fn apply(&self, z: &[f32]) -> Vec<f64> {
        self.apply_rows(z)
    }

    /// `y` for each row of latents `[N, L]`: `[N, m]`, in one buffer (planners call this for every
    /// candidate step).
    pub fn apply_rows(&self, z: &[f32]) -> Vec<f64> {
        let mut out = Vec::with_capacity(z.len() / self.latent * self.outputs());
        for row in z.chunks_exact(self.latent) {
            out.extend(
                self.c
                    .chunks_exact(self.latent)
                    .zip(&self.d)
                    .map(|(c, d)| d + dot(c, row)),
            );
        }
        out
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

    /// Checks the sizes and that every number is finite (a read-out from a file).
    pub fn validate(&self, latent: usize) -> Result<(), Error> {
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
        Ok(())
    }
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
        let fit = Readout::fit(&z, l, &y, names, 1e-12, "synthetic".into()).unwrap();
        for (got, want) in fit.c.iter().zip(&c) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        for (got, want) in fit.d.iter().zip(&d) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert!(fit.r2.iter().all(|&r| r > 1.0 - 1e-9));
        let y0 = fit.apply(&z[..l]);
        assert!((y0[0] - y[0]).abs() < 1e-6 && (y0[1] - y[1]).abs() < 1e-6);
        fit.validate(l).unwrap();
        assert!(fit.validate(l + 1).is_err());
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
        );
        assert!(matches!(err, Err(Error::Shape(_))));
    }
}
