//! Baselines that give CKNet's errors a scale: hold the last frame, the mean frame, and DMDc on
//! PCA-projected pixels (`s' = A s + B u` in the span of the top principal components).

use crate::data::Dataset;
use nalgebra::{DMatrix, DVector};

/// The baselines of one evaluation, fitted on the train split: its mean frame, and PCA + DMDc on
/// stacks of `stack` frames (hold-last needs no fitting).
pub struct Fitted {
    pub mean_frame: Vec<f32>,
    pca: Pca,
    dmdc: Dmdc,
    stack: usize,
}

impl Fitted {
    /// PCA on 1 000 frames and DMDc on 4 000 transitions, spread evenly over the split.
    pub fn fit(train: &Dataset, stack: usize, pca_rank: usize) -> Self {
        let (h, w) = train.frame_size();
        let hw = h * w;
        let every: Vec<(usize, usize)> = (0..train.episodes())
            .flat_map(|e| (0..train.episode_len(e)).map(move |t| (e, t)))
            .collect();
        let mut mean_frame = vec![0f64; hw];
        for &(e, t) in &every {
            for (m, &p) in mean_frame.iter_mut().zip(train.frame(e, t)) {
                *m += p as f64 / 255.0;
            }
        }
        let mean_frame = mean_frame
            .iter()
            .map(|v| (v / every.len() as f64) as f32)
            .collect();
        let pick = |count: usize| -> Vec<(usize, usize)> {
            let stride = (every.len() / count.max(1)).max(1);
            every.iter().copied().step_by(stride).take(count).collect()
        };
        let pca_frames = pick(1000);
        let pca_matrix = DMatrix::from_fn(hw, pca_frames.len(), |i, j| {
            let (e, t) = pca_frames[j];
            train.frame(e, t)[i] as f64 / 255.0
        });
        let pca = Pca::fit(&pca_matrix, pca_rank);
        let n = train.meta.control_dim;
        let (mut xs, mut ys, mut us) = (Vec::new(), Vec::new(), Vec::new());
        for (e, t) in pick(4000)
            .into_iter()
            .filter(|&(e, t)| t + stack < train.episode_len(e))
        {
            xs.push(stacked(&pca, stack, train, e, t));
            ys.push(stacked(&pca, stack, train, e, t + 1));
            us.push(control(train, e, t + stack - 1, n));
        }
        let dmdc = Dmdc::fit(
            &DMatrix::from_columns(&xs),
            &DMatrix::from_columns(&ys),
            &DMatrix::from_columns(&us),
        );
        Self {
            mean_frame,
            pca,
            dmdc,
            stack,
        }
    }

    /// Principal components kept per frame.
    pub fn pca_rank(&self) -> usize {
        self.pca.rank()
    }

    /// DMDc's newest frame at steps 1..=`horizon` of the window whose first stack starts at frame
    /// `t` of episode `e`, driven by the recorded controls.
    pub fn dmdc_frames(&self, data: &Dataset, e: usize, t: usize, horizon: usize) -> Vec<Vec<f32>> {
        let (c, r, n) = (self.stack, self.pca.rank(), data.meta.control_dim);
        let mut s = stacked(&self.pca, c, data, e, t);
        (0..horizon)
            .map(|i| {
                s = self.dmdc.step(&s, &control(data, e, t + c - 1 + i, n));
                self.pca.reconstruct(&s.rows((c - 1) * r, r).into_owned())
            })
            .collect()
    }
}

/// The PCA coefficients of the `stack` frames from frame `t` of episode `e`, stacked.
fn stacked(pca: &Pca, stack: usize, d: &Dataset, e: usize, t: usize) -> DVector<f64> {
    let r = pca.rank();
    let mut v = DVector::zeros(stack * r);
    for j in 0..stack {
        v.rows_mut(j * r, r)
            .copy_from(&pca.project(&d.frame_unit(e, t + j)));
    }
    v
}

fn control(d: &Dataset, e: usize, t: usize, n: usize) -> DVector<f64> {
    DVector::from_iterator(n, d.control(e, t).iter().map(|&v| v as f64))
}

/// Principal components of frames, from the Gram matrix of a sample (cheap when samples ≪ pixels).
pub struct Pca {
    pub mean: DVector<f64>,
    /// `[pixels, rank]`, orthonormal columns.
    pub basis: DMatrix<f64>,
}

impl Pca {
    /// `frames`: one frame per column, `[pixels, samples]`.
    pub fn fit(frames: &DMatrix<f64>, rank: usize) -> Self {
        let mean = frames.column_mean();
        let mut centred = frames.clone();
        for mut col in centred.column_iter_mut() {
            col -= &mean;
        }
        let gram = centred.transpose() * &centred;
        let eig = nalgebra::SymmetricEigen::new(gram);
        let mut order: Vec<usize> = (0..eig.eigenvalues.len()).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let rank = rank.min(order.len());
        let mut basis = DMatrix::zeros(frames.nrows(), rank);
        let mut kept = 0;
        for &i in order.iter() {
            if kept == rank || eig.eigenvalues[i] <= 1e-12 {
                break;
            }
            let v = &centred * eig.eigenvectors.column(i);
            let norm = v.norm();
            basis.set_column(kept, &(v / norm));
            kept += 1;
        }
        Self {
            mean,
            basis: basis.columns(0, kept).into_owned(),
        }
    }

    pub fn rank(&self) -> usize {
        self.basis.ncols()
    }

    pub fn project(&self, frame: &[f32]) -> DVector<f64> {
        let x = DVector::from_iterator(frame.len(), frame.iter().map(|&v| v as f64)) - &self.mean;
        self.basis.transpose() * x
    }

    pub fn reconstruct(&self, coeffs: &DVector<f64>) -> Vec<f32> {
        (&self.mean + &self.basis * coeffs)
            .iter()
            .map(|&v| v as f32)
            .collect()
    }
}

/// `s' = A s + B u + c`, fitted by least squares. The offset `c` is there because PCA coordinates are
/// centred on the sample mean, which turns linear pixel dynamics into affine coordinate dynamics.
pub struct Dmdc {
    pub a: DMatrix<f64>,
    pub b: DMatrix<f64>,
    pub c: DVector<f64>,
}

impl Dmdc {
    /// `states`, `next`: `[d, T]`; `controls`: `[n, T]`. Solves `next ≈ [A B] [states; controls]` with a
    /// tiny ridge so that rank-deficient data still give an answer.
    pub fn fit(states: &DMatrix<f64>, next: &DMatrix<f64>, controls: &DMatrix<f64>) -> Self {
        let (d, n) = (states.nrows(), controls.nrows() + 1);
        let mut omega = DMatrix::from_element(d + n, states.ncols(), 1.0);
        omega
            .view_mut((0, 0), (d, states.ncols()))
            .copy_from(states);
        omega
            .view_mut((d, 0), (n - 1, states.ncols()))
            .copy_from(controls);
        let gram = &omega * omega.transpose();
        let ridge = 1e-10 * gram.trace().max(1e-300) / (d + n) as f64;
        let regularised = gram + DMatrix::identity(d + n, d + n) * ridge;
        let inverse = regularised
            .clone()
            .cholesky()
            .map(|c| c.inverse())
            .unwrap_or_else(|| regularised.pseudo_inverse(1e-12).expect("SVD converges"));
        let g = next * omega.transpose() * inverse;
        Self {
            a: g.columns(0, d).into_owned(),
            b: g.columns(d, n - 1).into_owned(),
            c: g.column(d + n - 1).into_owned(),
        }
    }

    pub fn step(&self, s: &DVector<f64>, u: &DVector<f64>) -> DVector<f64> {
        &self.a * s + &self.b * u + &self.c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dmdc_recovers_an_exactly_linear_pixel_system() {
        // Pixels = mean + basis · s, with s' = A s + B u: PCA finds the span, DMDc the dynamics.
        let (pixels, r, steps) = (50, 3, 200);
        let basis = DMatrix::from_fn(pixels, r, |i, j| ((i * (j + 2)) as f64 * 0.37).sin());
        let mean = DVector::from_fn(pixels, |i, _| 0.5 + 0.01 * i as f64);
        let a = DMatrix::from_row_slice(r, r, &[0.9, 0.1, 0.0, -0.1, 0.9, 0.0, 0.0, 0.0, 0.7]);
        let b = DMatrix::from_column_slice(r, 1, &[0.0, 0.5, 1.0]);
        let mut s = DVector::from_vec(vec![1.0, -0.5, 0.2]);
        let mut frames = DMatrix::zeros(pixels, steps + 1);
        let mut controls = DMatrix::zeros(1, steps);
        for t in 0..=steps {
            frames.set_column(t, &(&mean + &basis * &s));
            if t < steps {
                let u = ((t * 7 % 11) as f64 - 5.0) / 5.0;
                controls[(0, t)] = u;
                s = &a * &s + &b * u;
            }
        }
        let pca = Pca::fit(&frames, r);
        assert_eq!(pca.rank(), r);
        let coeffs: Vec<DVector<f64>> = (0..=steps)
            .map(|t| {
                pca.project(
                    &frames
                        .column(t)
                        .iter()
                        .map(|&v| v as f32)
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        let x = DMatrix::from_columns(&coeffs[..steps]);
        let y = DMatrix::from_columns(&coeffs[1..]);
        let model = Dmdc::fit(&x, &y, &controls);
        // Roll out 50 steps from the first state and compare pixels.
        let mut z = coeffs[0].clone();
        let mut worst: f64 = 0.0;
        for t in 0..50 {
            z = model.step(&z, &DVector::from_element(1, controls[(0, t)]));
            let pred = pca.reconstruct(&z);
            for (p, q) in pred.iter().zip(frames.column(t + 1).iter()) {
                worst = worst.max((*p as f64 - q).abs());
            }
        }
        assert!(worst < 1e-4, "max pixel error {worst}");
    }
}
