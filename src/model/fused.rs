//! The element-wise ends of a layer: bias + activation forward, activation gradient backward.
//!
//! On the CPU these run inside the fused layer ops of [`super::conv`] as single passes over a
//! channel-major feature map (`[C, plane]`, so a row is one channel and one bias). With candle's generic
//! ops the same work was four full-size passes forward and more backward (ReLU's gradient builds a zero
//! tensor, a comparison, a cast and a product), each followed by a zero-fill and an add where the
//! gradient is accumulated. [`bias_act`] is the composed version for other devices.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    Relu,
    Sigmoid,
}

/// The floats the CPU kernels run on: f32 for training and serving, f64 for gradient checks.
pub trait Real:
    candle_core::WithDType + num_traits::Float + std::ops::AddAssign + Default + Send + Sync
{
}
impl Real for f32 {}
impl Real for f64 {}

impl Activation {
    #[inline]
    fn apply<T: Real>(self, z: T) -> T {
        match self {
            Activation::Identity => z,
            Activation::Relu => num_traits::Float::max(z, T::zero()),
            Activation::Sigmoid => T::one() / (T::one() + (-z).exp()),
        }
    }

    /// `grad · act'(x)`, written in terms of the output `y = act(x)`.
    #[inline]
    fn gradient<T: Real>(self, grad: T, y: T) -> T {
        match self {
            Activation::Identity => grad,
            Activation::Relu => {
                if y > T::zero() {
                    grad
                } else {
                    T::zero()
                }
            }
            Activation::Sigmoid => grad * y * (T::one() - y),
        }
    }
}

/// `y[c, i] = act(y[c, i] + bias[c])` in place, for `y` stored as `[bias.len(), plane]`.
pub fn bias_act_in_place<T: Real>(y: &mut [T], bias: &[T], act: Activation) {
    let plane = y.len() / bias.len();
    y.par_chunks_mut(plane).zip(bias).for_each(|(row, &b)| {
        for v in row {
            *v = act.apply(*v + b);
        }
    });
}

/// The gradient before the activation, `grad ⊙ act'(y)`, and its row sums (the bias gradient), for
/// `grad` and `y` stored as `[channels, plane]`.
pub fn act_backward<T: Real>(
    grad: &[T],
    y: &[T],
    channels: usize,
    act: Activation,
) -> (Vec<T>, Vec<T>) {
    let plane = y.len() / channels;
    // Written in full below, so not zero-filled first.
    let mut pre = Vec::<T>::with_capacity(y.len());
    let mut bias = vec![T::zero(); channels];
    pre.spare_capacity_mut()[..y.len()]
        .par_chunks_mut(plane)
        .zip(grad.par_chunks(plane).zip(y.par_chunks(plane)))
        .zip(bias.par_iter_mut())
        .for_each(|((dst, (g, y)), sum)| *sum = gradient_row(dst, g, y, act));
    // SAFETY: every chunk of `plane` elements was written (grad, y and pre have the same length).
    unsafe { pre.set_len(y.len()) };
    (pre, bias)
}

/// Partial sums kept apart in [`gradient_row`]: one running sum is a chain of dependent adds that
/// keeps the loop scalar (f32 adds are not reassociated), 16 of them let it run in vector registers.
const LANES: usize = 16;

/// Writes `grad ⊙ act'(y)` of one channel into `dst` and returns its sum.
#[inline]
fn gradient_row<T: Real>(
    dst: &mut [std::mem::MaybeUninit<T>],
    grad: &[T],
    y: &[T],
    act: Activation,
) -> T {
    let mut acc = [T::zero(); LANES];
    let mut dst_chunks = dst.chunks_exact_mut(LANES);
    let (mut grad_chunks, mut y_chunks) = (grad.chunks_exact(LANES), y.chunks_exact(LANES));
    for ((d, g), y) in (&mut dst_chunks).zip(&mut grad_chunks).zip(&mut y_chunks) {
        for i in 0..LANES {
            let v = act.gradient(g[i], y[i]);
            d[i].write(v);
            acc[i] += v;
        }
    }
    let rest = dst_chunks.into_remainder().iter_mut();
    for ((d, &g), &y) in rest.zip(grad_chunks.remainder()).zip(y_chunks.remainder()) {
        let v = act.gradient(g, y);
        d.write(v);
        acc[0] += v;
    }
    acc.into_iter().fold(T::zero(), |s, a| s + a)
}

/// `act(x + bias)` with `bias` broadcast along dim 0 of `x` (`[C, ...]`), in candle ops; the layers use
/// it on devices other than the CPU.
pub fn bias_act(x: &Tensor, bias: &Tensor, act: Activation) -> Result<Tensor> {
    let mut shape = vec![1usize; x.rank()];
    shape[0] = bias.elem_count();
    let z = x.broadcast_add(&bias.reshape(shape)?)?;
    match act {
        Activation::Identity => Ok(z),
        Activation::Relu => z.relu(),
        Activation::Sigmoid => candle_nn::ops::sigmoid(&z),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn act_backward_matches_the_plain_loop_on_rows_of_any_length() {
        // Rows shorter than, equal to and past a multiple of the 16 lanes, and with a remainder.
        for plane in [1, 15, 16, 17, 50, 256] {
            let channels = 3;
            let n = plane * channels;
            let wave = |k: f32| (0..n).map(move |i| ((i as f32 + k) * 0.731).sin());
            let grad: Vec<f32> = wave(0.0).collect();
            let y: Vec<f32> = wave(0.3).map(|v| 0.5 + 0.45 * v).collect();
            for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
                let (pre, bias) = act_backward(&grad, &y, channels, act);
                let expected: Vec<f32> = grad
                    .iter()
                    .zip(&y)
                    .map(|(&g, &y)| act.gradient(g, y))
                    .collect();
                assert_eq!(pre, expected, "{act:?}, plane {plane}");
                for (c, &sum) in bias.iter().enumerate() {
                    let row = &expected[c * plane..][..plane];
                    let exact: f64 = row.iter().map(|&v| v as f64).sum();
                    let magnitude: f64 = row.iter().map(|&v| (v as f64).abs()).sum();
                    let err = (sum as f64 - exact).abs();
                    assert!(
                        err <= 1e-6 * magnitude.max(1e-30),
                        "{act:?}, plane {plane}, channel {c}: {sum} against {exact}"
                    );
                }
            }
        }
    }
}
