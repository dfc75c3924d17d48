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
        .for_each(|((dst, (g, y)), sum)| {
            let mut acc = T::zero();
            for ((d, &g), &y) in dst.iter_mut().zip(g).zip(y) {
                let v = act.gradient(g, y);
                d.write(v);
                acc += v;
            }
            *sum = acc;
        });
    // SAFETY: every chunk of `plane` elements was written (grad, y and pre have the same length).
    unsafe { pre.set_len(y.len()) };
    (pre, bias)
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
