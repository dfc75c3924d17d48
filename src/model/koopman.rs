//! The latent linear system: recursive rollouts (eq. 11) in candle for training, and in plain f32 for the
//! daemon's latent-only predictions, where candle's per-op overhead would dominate.

use candle_core::{Result, Tensor};
use std::sync::Arc;

/// `z_{i+1} = A z_i + B u_i` for a batch of row vectors: `z0` `[N, L]`, `controls` `[N, h, n]`
/// → `[N, h + 1, L]`. The control term `u B^T` is one matmul for all steps.
pub fn rollout(
    a: &Tensor,
    b: Option<&Tensor>,
    z0: &Tensor,
    controls: Option<&Tensor>,
    horizon: usize,
) -> Result<Tensor> {
    let (n, l) = z0.dims2()?;
    let at = a.t()?;
    let forcing = match (b, controls) {
        (Some(b), Some(u)) => {
            let (_, h, m) = u.dims3()?;
            Some(u.reshape((n * h, m))?.matmul(&b.t()?)?.reshape((n, h, l))?)
        }
        _ => None,
    };
    let mut states = Vec::with_capacity(horizon + 1);
    let mut z = z0.clone();
    states.push(z.clone());
    for i in 0..horizon {
        z = z.matmul(&at)?;
        if let Some(f) = &forcing {
            z = (z + f.narrow(1, i, 1)?.squeeze(1)?)?;
        }
        states.push(z.clone());
    }
    Tensor::stack(&states, 1)
}

/// `out [K, w] += controls [K, inner] × gains [inner, w]`, all row-major (any `[K, inner] ×
/// [inner, w]` product: the second-order read-out uses it too).
pub(crate) fn add_control_terms(
    controls: &[f32],
    gains: &[f32],
    out: &mut [f32],
    k: usize,
    inner: usize,
    w: usize,
) {
    if inner == 0 {
        return;
    }
    assert!(controls.len() >= k * inner && gains.len() >= inner * w && out.len() >= k * w);
    // SAFETY: the sizes are asserted above, and the strides are those of the row-major shapes.
    unsafe {
        matrixmultiply::sgemm(
            k,
            inner,
            w,
            1.0,
            controls.as_ptr(),
            inner as isize,
            1,
            gains.as_ptr(),
            w as isize,
            1,
            1.0,
            out.as_mut_ptr(),
            w as isize,
            1,
        );
    }
}

/// MPC's condensed form of h steps from one start `z0`: `z_h = A^h z0 + Σ_i A^(h-1-i) B u_i` and,
/// given an output `y = C z + d`, `y_i = C A^i z0 + d + Σ_(j<i) C A^(i-1-j) B u_j` (the Markov
/// parameters `C A^t B`). It maps any number of candidates' controls `[K, h, n]` to their last states
/// or outputs with one gemm and no chain of dependent steps: at K = 64, h = 120, L = 32, n = 1, m = 2
/// about 0.25 M multiply-adds for the last states and 1.9 M for the outputs, where rolling out takes
/// 8 M. Its gains do not depend on the start ([`CondensedGains`]): a daemon keeps them per horizon.
pub struct Condensed {
    gains: Arc<CondensedGains>,
    /// `A^h z0`, `[L]`.
    free_last: Vec<f32>,
    /// `C A^i z0 + d`, `[(h + 1)·m]`, when there is an output.
    free_out: Option<Vec<f32>>,
}

/// The start-independent part of [`Condensed`] for one horizon (and output): building it takes 2h
/// products of A with vectors (most of a served 64-candidate `LATENT_SELECTION_LAST` Predict beyond
/// the transport), applying it to a start
/// one product with `A^h` and, with an output, with the stacked `C A^i`.
pub struct CondensedGains {
    l: usize,
    /// h · n: the controls of a candidate.
    inner: usize,
    /// `A^h`, `[L, L]` row-major.
    power: Vec<f32>,
    /// Row (i, j), `[h·n, L]`: A^(h-1-i) times B's column j.
    gains_last: Vec<f32>,
    outputs: Option<OutputGains>,
}

struct OutputGains {
    /// `C A^i` for i = 0..=h stacked, `[(h + 1)·m, L]`.
    free_rows: Vec<f32>,
    /// `d` repeated for each step, `[(h + 1)·m]`.
    offsets: Vec<f32>,
    /// Toeplitz `[h·n, (h + 1)·m]`: row (js, j) holds `C A^(i-1-js) B_j` at output step i > js.
    toeplitz: Vec<f32>,
}

impl CondensedGains {
    /// # Panics
    /// If the output's `c` is not `[m, L]` or `d` not `[m]`.
    pub fn new(system: &LatentSystem, horizon: usize, output: Option<(&[f32], &[f32])>) -> Self {
        let (l, n) = (system.l, system.n);
        let steps = horizon + 1;
        // A^t times B's columns, t = 0..h-1: the gains of the last state and the Markov parameters.
        let mut columns = system.b_columns();
        let mut powers = Vec::with_capacity(horizon);
        for _ in 0..horizon {
            powers.push(columns.clone());
            for w in &mut columns {
                *w = system.times_a(w);
            }
        }
        let mut gains_last = vec![0f32; horizon * n * l];
        for i in 0..horizon {
            for (j, w) in powers[horizon - 1 - i].iter().enumerate() {
                gains_last[(i * n + j) * l..][..l].copy_from_slice(w);
            }
        }
        let outputs = output.map(|(c, d)| {
            let m = d.len();
            assert_eq!(c.len(), m * l, "C must be [m, L]");
            let apply = |w: &[f32]| -> Vec<f32> {
                c.chunks_exact(l)
                    .map(|row| row.iter().zip(w).map(|(a, b)| a * b).sum::<f32>())
                    .collect()
            };
            let markov: Vec<Vec<Vec<f32>>> = powers
                .iter()
                .map(|ws| ws.iter().map(|w| apply(w)).collect())
                .collect();
            let mut toeplitz = vec![0f32; horizon * n * steps * m];
            for js in 0..horizon {
                for j in 0..n {
                    let row = &mut toeplitz[(js * n + j) * steps * m..][..steps * m];
                    for i in js + 1..steps {
                        row[i * m..][..m].copy_from_slice(&markov[i - 1 - js][j]);
                    }
                }
            }
            // C A^i by rows, r_(i+1) = r_i A, in f64 as the power below.
            let a = system.a.iter().map(|&v| v as f64).collect::<Vec<f64>>();
            let mut rows: Vec<f64> = c.iter().map(|&v| v as f64).collect();
            let mut free_rows = Vec::with_capacity(steps * m * l);
            for i in 0..steps {
                free_rows.extend(rows.iter().map(|&v| v as f32));
                if i < horizon {
                    rows = rows
                        .chunks_exact(l)
                        .flat_map(|r| row_times(r, &a, l))
                        .collect();
                }
            }
            OutputGains {
                free_rows,
                offsets: d.iter().copied().cycle().take(steps * m).collect(),
                toeplitz,
            }
        });
        Self {
            l,
            inner: horizon * n,
            power: matrix_power(&system.a, l, horizon),
            gains_last,
            outputs,
        }
    }

    /// The condensed form from the start `z0`.
    ///
    /// # Panics
    /// If `z0` is not `[L]`.
    pub fn start(self: &Arc<Self>, z0: &[f32]) -> Condensed {
        assert_eq!(z0.len(), self.l, "z0 must be [L]");
        let times = |m: &[f32]| -> Vec<f32> {
            m.chunks_exact(self.l)
                .map(|row| row.iter().zip(z0).map(|(a, b)| a * b).sum::<f32>())
                .collect()
        };
        Condensed {
            free_last: times(&self.power),
            free_out: self.outputs.as_ref().map(|o| {
                let mut y = times(&o.free_rows);
                for (y, d) in y.iter_mut().zip(&o.offsets) {
                    *y += d;
                }
                y
            }),
            gains: self.clone(),
        }
    }

    /// The bytes it holds (what a cache of them counts).
    pub fn bytes(&self) -> usize {
        let outputs = self.outputs.as_ref().map_or(0, |o| {
            o.free_rows.len() + o.offsets.len() + o.toeplitz.len()
        });
        4 * (self.power.len() + self.gains_last.len() + outputs)
    }
}

/// `r A` for a row vector `r` `[L]` and A `[L, L]` row-major: a sum of A's rows.
fn row_times(r: &[f64], a: &[f64], l: usize) -> Vec<f64> {
    let mut y = vec![0f64; l];
    for (j, &rj) in r.iter().enumerate() {
        for (yi, aj) in y.iter_mut().zip(&a[j * l..(j + 1) * l]) {
            *yi += rj * aj;
        }
    }
    y
}

/// `A^h` (`[L, L]` row-major) by repeated squaring in f64, rounded to f32 once.
fn matrix_power(a: &[f32], l: usize, h: usize) -> Vec<f32> {
    let product = |x: &[f64], y: &[f64]| -> Vec<f64> {
        let mut out = vec![0f64; l * l];
        for (row, x_row) in out.chunks_exact_mut(l).zip(x.chunks_exact(l)) {
            for (&xk, y_row) in x_row.iter().zip(y.chunks_exact(l)) {
                for (o, yj) in row.iter_mut().zip(y_row) {
                    *o += xk * yj;
                }
            }
        }
        out
    };
    let mut result: Vec<f64> = (0..l * l)
        .map(|i| if i / l == i % l { 1.0 } else { 0.0 })
        .collect();
    let mut base: Vec<f64> = a.iter().map(|&v| v as f64).collect();
    let mut e = h;
    while e > 0 {
        if e & 1 == 1 {
            result = product(&result, &base);
        }
        e >>= 1;
        if e > 0 {
            base = product(&base, &base);
        }
    }
    result.into_iter().map(|v| v as f32).collect()
}

impl Condensed {
    /// Built from scratch for one start (a caller with many starts keeps the [`CondensedGains`]).
    ///
    /// # Panics
    /// If `z0` is not `[L]` or the output's `c` is not `[m, L]`.
    pub fn new(
        system: &LatentSystem,
        z0: &[f32],
        horizon: usize,
        output: Option<(&[f32], &[f32])>,
    ) -> Self {
        Arc::new(CondensedGains::new(system, horizon, output)).start(z0)
    }

    /// The last states `[K, L]` of `candidates` control sequences `[K, h, n]`.
    ///
    /// # Panics
    /// If `controls` is not `[K, h, n]`.
    pub fn last(&self, controls: &[f32], candidates: usize) -> Vec<f32> {
        self.apply(
            &self.free_last,
            &self.gains.gains_last,
            controls,
            candidates,
        )
    }

    /// The outputs `[K, h + 1, m]`, or `None` if built without an output.
    ///
    /// # Panics
    /// If `controls` is not `[K, h, n]`.
    pub fn outputs(&self, controls: &[f32], candidates: usize) -> Option<Vec<f32>> {
        let free = self.free_out.as_ref()?;
        let gains = &self.gains.outputs.as_ref()?.toeplitz;
        Some(self.apply(free, gains, controls, candidates))
    }

    fn apply(&self, free: &[f32], gains: &[f32], controls: &[f32], k: usize) -> Vec<f32> {
        let inner = self.gains.inner;
        assert_eq!(controls.len(), k * inner, "controls must be [K, h, n]");
        let mut out: Vec<f32> = free.iter().copied().cycle().take(k * free.len()).collect();
        add_control_terms(controls, gains, &mut out, k, inner, free.len());
        out
    }
}

/// Each trajectory's last state: `[K, h + 1, L]` → `[K, L]`.
pub fn last_states(trajectories: &[f32], l: usize, horizon: usize) -> Vec<f32> {
    let row = (horizon + 1) * l;
    trajectories
        .chunks_exact(row)
        .flat_map(|t| &t[row - l..])
        .copied()
        .collect()
}

/// Candidates from which a rollout step is worth a gemm call (below, a call's fixed cost dominates).
const GEMM_MIN_CANDIDATES: usize = 8;

/// The latent system (A, B) of a loaded model as plain row-major f32 (`a` `[L, L]`, `b` `[L, n]`),
/// with `[Aᵀ; Bᵀ]`, the rows a rollout step scales, built once here rather than on every Predict.
#[derive(Clone, Debug)]
pub struct LatentSystem {
    a: Vec<f32>,
    b: Vec<f32>,
    l: usize,
    n: usize,
    /// `[Aᵀ; Bᵀ]`, `[L + n, L]` row-major.
    columns: Vec<f32>,
}

impl LatentSystem {
    /// # Panics
    /// If `a` is not `[L, L]` or `b` not `[L, n]`.
    pub fn new(a: Vec<f32>, b: Vec<f32>, l: usize, n: usize) -> Self {
        assert_eq!(a.len(), l * l, "A must be [L, L]");
        assert_eq!(b.len(), l * n, "B must be [L, n]");
        let columns = [transpose(&a, l, l), transpose(&b, l, n)].concat();
        Self {
            a,
            b,
            l,
            n,
            columns,
        }
    }

    /// A, row-major `[L, L]`.
    pub fn a(&self) -> &[f32] {
        &self.a
    }

    /// B, row-major `[L, n]` (empty when n = 0).
    pub fn b(&self) -> &[f32] {
        &self.b
    }

    /// The rollout on plain slices: `z0` `[K, L]`, `controls` `[K, h, n]` → `[K, h + 1, L]`. Latent
    /// sizes with a register-blocked kernel take it (`rollout_simd.rs`); otherwise few candidates
    /// take vectorised axpys over rows of Aᵀ, without the gemm's per-call cost, and many take two small
    /// gemms per step over all of them, `Z_{i+1} = Z_i Aᵀ + U_i Bᵀ`, in place in the trajectory buffer.
    ///
    /// # Panics
    /// If `z0` is not whole rows of L or `controls` is not `[K, h, n]`.
    pub fn rollout(&self, z0: &[f32], controls: &[f32], horizon: usize) -> Vec<f32> {
        let (a, b, l, n) = (&self.a, &self.b, self.l, self.n);
        assert_eq!(z0.len() % l, 0, "z0 must be [K, L]");
        let k = z0.len() / l;
        assert_eq!(
            controls.len(),
            k * horizon * n,
            "controls must be [K, h, n]"
        );
        let cols = &self.columns;
        if let Some(out) = super::rollout_simd::rollout(cols, l, n, z0, controls, horizon) {
            return out;
        }
        if k < GEMM_MIN_CANDIDATES {
            return rollout_axpy(cols, l, n, z0, controls, horizon);
        }
        rollout_gemm(a, b, l, n, z0, controls, horizon)
    }

    /// y = A x, as a sum of A's columns (rows of Aᵀ), which vectorises.
    fn times_a(&self, x: &[f32]) -> Vec<f32> {
        let l = self.l;
        let mut y = vec![0f32; l];
        for (j, &xj) in x.iter().enumerate() {
            axpy(&mut y, xj, &self.columns[j * l..(j + 1) * l]);
        }
        y
    }

    /// B's columns, `n` vectors of L.
    fn b_columns(&self) -> Vec<Vec<f32>> {
        (0..self.n)
            .map(|j| (0..self.l).map(|r| self.b[r * self.n + j]).collect())
            .collect()
    }
}

/// Many candidates: two small gemms per step over all of them, `Z_{i+1} = Z_i Aᵀ + U_i Bᵀ`, in place in
/// the trajectory buffer (`a` `[L, L]`, `b` `[L, n]` row-major).
fn rollout_gemm(
    a: &[f32],
    b: &[f32],
    l: usize,
    n: usize,
    z0: &[f32],
    controls: &[f32],
    horizon: usize,
) -> Vec<f32> {
    let k = z0.len() / l;
    let row = ((horizon + 1) * l) as isize;
    let mut out = vec![0f32; k * (horizon + 1) * l];
    for c in 0..k {
        out[c * (horizon + 1) * l..][..l].copy_from_slice(&z0[c * l..(c + 1) * l]);
    }
    for i in 0..horizon {
        let (done, rest) = out.split_at_mut((i + 1) * l);
        let z = done[i * l..].as_ptr();
        let next = rest.as_mut_ptr();
        // SAFETY: every index the strides reach lies inside `out` (rows c < K of width `row`) or
        // inside `a`, `b`, `controls` (sizes asserted by `LatentSystem`); the read rows (step i) and the
        // written rows (step i + 1) do not overlap.
        unsafe {
            matrixmultiply::sgemm(
                k,
                l,
                l,
                1.0,
                z,
                row,
                1,
                a.as_ptr(),
                1,
                l as isize,
                0.0,
                next,
                row,
                1,
            );
            if n > 0 {
                let u = controls.as_ptr().add(i * n);
                let u_row = (horizon * n) as isize;
                matrixmultiply::sgemm(
                    k,
                    n,
                    l,
                    1.0,
                    u,
                    u_row,
                    1,
                    b.as_ptr(),
                    1,
                    n as isize,
                    1.0,
                    next,
                    row,
                    1,
                );
            }
        }
    }
    out
}

/// `cols` = `[Aᵀ; Bᵀ]`.
fn rollout_axpy(
    cols: &[f32],
    l: usize,
    n: usize,
    z0: &[f32],
    controls: &[f32],
    horizon: usize,
) -> Vec<f32> {
    let k = z0.len() / l;
    let (at, bt) = cols.split_at(l * l);
    let mut out = vec![0f32; k * (horizon + 1) * l];
    for c in 0..k {
        let traj = &mut out[c * (horizon + 1) * l..(c + 1) * (horizon + 1) * l];
        traj[..l].copy_from_slice(&z0[c * l..(c + 1) * l]);
        for i in 0..horizon {
            let (done, rest) = traj.split_at_mut((i + 1) * l);
            let (z, next) = (&done[i * l..], &mut rest[..l]);
            for (j, &zj) in z.iter().enumerate() {
                axpy(next, zj, &at[j * l..(j + 1) * l]);
            }
            let u = &controls[(c * horizon + i) * n..(c * horizon + i + 1) * n];
            for (j, &uj) in u.iter().enumerate() {
                axpy(next, uj, &bt[j * l..(j + 1) * l]);
            }
        }
    }
    out
}

#[inline]
fn axpy(y: &mut [f32], alpha: f32, x: &[f32]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

pub(super) fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    fn closed_form(a: &Tensor, b: &Tensor, z0: &Tensor, u: &Tensor, i: usize) -> Tensor {
        // A^i z0 + sum_{j=1..i} A^{j-1} B u_{i-j}, with row vectors.
        let l = a.dim(0).unwrap();
        let eye = Tensor::eye(l, candle_core::DType::F32, &Device::Cpu).unwrap();
        let pow = |p: usize| (0..p).fold(eye.clone(), |m, _| m.matmul(a).unwrap());
        let mut z = z0.matmul(&pow(i).t().unwrap()).unwrap();
        for j in 1..=i {
            let uk = u.narrow(1, i - j, 1).unwrap().squeeze(1).unwrap();
            let term = uk
                .matmul(&b.t().unwrap())
                .unwrap()
                .matmul(&pow(j - 1).t().unwrap())
                .unwrap();
            z = (z + term).unwrap();
        }
        z
    }

    #[test]
    fn condensed_forms_equal_the_rollouts_states_and_outputs() {
        let value = |i: usize, scale: f32| ((i * 7919 % 101) as f32 / 101.0 - 0.5) * scale;
        // L = 32 has a rollout kernel, 5 does not; n = 0 has no gains; one A grows (|λ| near 1.01).
        for (l, n, k, diagonal) in [
            (32, 1, 64, 0.97),
            (32, 2, 3, 1.01),
            (5, 2, 9, 0.9),
            (5, 0, 2, 1.0),
        ] {
            let h = 120;
            let a: Vec<f32> = (0..l * l)
                .map(|i| {
                    if i / l == i % l {
                        diagonal
                    } else {
                        value(i, 0.3 / l as f32)
                    }
                })
                .collect();
            let b: Vec<f32> = (0..l * n).map(|i| value(i + 3, 1.0)).collect();
            let z0: Vec<f32> = (0..l).map(|i| value(i + 11, 2.0)).collect();
            let u: Vec<f32> = (0..k * h * n).map(|i| value(i + 5, 2.0)).collect();
            let system = LatentSystem::new(a, b, l, n);
            let starts: Vec<f32> = z0.iter().copied().cycle().take(k * l).collect();
            let want = last_states(&system.rollout(&starts, &u, h), l, h);
            let got = Condensed::new(&system, &z0, h, None).last(&u, k);
            let got_last = got.clone();
            assert_eq!(got.len(), k * l);
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!(scale > 0.1, "L {l}: the states vanished ({scale})");
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - w).abs() <= 1e-5 * scale,
                    "L {l} n {n} K {k} [{i}]: {g} vs {w}"
                );
            }
            // Three outputs y = C z + d along every step, against C and d applied to the rollout.
            let m = 3;
            let c: Vec<f32> = (0..m * l).map(|i| value(i + 17, 1.0)).collect();
            let d = [0.5f32, -0.25, 2.0];
            let want: Vec<f32> = system
                .rollout(&starts, &u, h)
                .chunks_exact(l)
                .flat_map(|z| {
                    c.chunks_exact(l)
                        .zip(&d)
                        .map(|(row, di)| di + row.iter().zip(z).map(|(a, b)| a * b).sum::<f32>())
                        .collect::<Vec<f32>>()
                })
                .collect();
            let condensed = Condensed::new(&system, &z0, h, Some((&c, &d)));
            assert_eq!(
                condensed.last(&u, k),
                got_last,
                "an output changes no state"
            );
            let got = condensed.outputs(&u, k).unwrap();
            assert_eq!(got.len(), k * (h + 1) * m);
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert!(
                    (g - w).abs() <= 2e-5 * scale,
                    "outputs L {l} n {n} K {k} [{i}]: {g} vs {w}"
                );
            }
        }
    }

    #[test]
    fn recursive_rollout_equals_closed_form_and_plain_version() {
        // K = 3 takes the axpy kernel of `LatentSystem::rollout`, K = 12 the gemm kernel.
        for k in [3, 12] {
            check_rollouts(k);
        }
    }

    fn check_rollouts(k: usize) {
        let dev = Device::Cpu;
        let (l, n, h) = (5, 2, 6);
        let a = (Tensor::randn(0f32, 0.3, (l, l), &dev).unwrap()
            + Tensor::eye(l, candle_core::DType::F32, &dev).unwrap())
        .unwrap();
        let b = Tensor::randn(0f32, 1.0, (l, n), &dev).unwrap();
        let z0 = Tensor::randn(0f32, 1.0, (k, l), &dev).unwrap();
        let u = Tensor::randn(0f32, 1.0, (k, h, n), &dev).unwrap();
        let traj = rollout(&a, Some(&b), &z0, Some(&u), h).unwrap();
        assert_eq!(traj.dims(), &[k, h + 1, l]);
        for i in 0..=h {
            let want = closed_form(&a, &b, &z0, &u, i);
            let got = traj.narrow(1, i, 1).unwrap().squeeze(1).unwrap();
            let err: f32 = (got - &want)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar()
                .unwrap();
            assert!(err < 1e-4, "step {i}: {err}");
        }
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let plain = LatentSystem::new(flat(&a), flat(&b), l, n).rollout(&flat(&z0), &flat(&u), h);
        let reference = flat(&traj);
        for (p, r) in plain.iter().zip(&reference) {
            assert!((p - r).abs() < 1e-4 * r.abs().max(1.0), "{p} vs {r}");
        }
    }

    #[test]
    fn unforced_rollout_is_powers_of_a() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[0.5f32, 0.0], [0.0, 2.0]], &dev).unwrap();
        let z0 = Tensor::new(&[[1f32, 1.0]], &dev).unwrap();
        let traj = rollout(&a, None, &z0, None, 3).unwrap();
        let v: Vec<Vec<f32>> = traj.squeeze(0).unwrap().to_vec2().unwrap();
        assert_eq!(
            v,
            vec![
                vec![1.0, 1.0],
                vec![0.5, 2.0],
                vec![0.25, 4.0],
                vec![0.125, 8.0]
            ]
        );
    }
}
