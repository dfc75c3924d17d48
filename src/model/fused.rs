//! Bias + activation as one pass over a channel-major feature map, with a one-pass gradient.
//!
//! With candle's generic ops a convolution's `broadcast_add(bias)` and `relu` cost four full-size
//! passes forward and more backward (ReLU's gradient builds a zero tensor, a comparison, a cast and a
//! product): 15-20% of a training step in `perf`. Here forward writes `act(x + b)` once and backward
//! computes `grad · act'(y)` from the saved output once; the bias gradient is one row sum.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    Relu,
    Sigmoid,
}

/// Elements per parallel task.
const CHUNK: usize = 1 << 14;

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        (CpuStorage::F32(_), None) => candle_core::bail!("bias_act needs contiguous input"),
        (other, _) => candle_core::bail!("bias_act: unsupported dtype {:?}", other.dtype()),
    }
}

/// `(x [C, ...], bias [C]) → act(x + bias)`.
struct BiasAct(Activation);

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "cknet-bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, bias) = (contiguous(s1, l1)?, contiguous(s2, l2)?);
        let plane = x.len() / bias.len();
        let mut out = vec![0f32; x.len()];
        let act = self.0;
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(i, dst)| {
            let start = i * CHUNK;
            let src = &x[start..start + dst.len()];
            for (k, (d, &v)) in dst.iter_mut().zip(src).enumerate() {
                let z = v + bias[(start + k) / plane];
                *d = match act {
                    Activation::Identity => z,
                    Activation::Relu => z.max(0.0),
                    Activation::Sigmoid => 1.0 / (1.0 + (-z).exp()),
                };
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        bias: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gx = grad.contiguous()?.apply_op2_no_bwd(y, &ActGrad(self.0))?;
        let channels = bias.elem_count();
        let gb = gx.reshape((channels, ()))?.sum(1)?;
        Ok((Some(gx), Some(gb)))
    }
}

/// `(grad, y) → grad · act'(x)`, written in terms of the output `y`.
struct ActGrad(Activation);

impl CustomOp2 for ActGrad {
    fn name(&self) -> &'static str {
        "cknet-act-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (g, y) = (contiguous(s1, l1)?, contiguous(s2, l2)?);
        let mut out = vec![0f32; g.len()];
        let act = self.0;
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(i, dst)| {
            let start = i * CHUNK;
            let (gs, ys) = (&g[start..start + dst.len()], &y[start..start + dst.len()]);
            for ((d, &gv), &yv) in dst.iter_mut().zip(gs).zip(ys) {
                *d = match act {
                    Activation::Identity => gv,
                    Activation::Relu => {
                        if yv > 0.0 {
                            gv
                        } else {
                            0.0
                        }
                    }
                    Activation::Sigmoid => gv * yv * (1.0 - yv),
                };
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// `act(x + bias)` with `bias` broadcast along dim 0 of `x` (`[C, ...]`). f32 on the CPU goes through
/// the fused op; anything else through candle's own ops.
pub fn bias_act(x: &Tensor, bias: &Tensor, act: Activation) -> Result<Tensor> {
    let fused =
        matches!(x.device(), candle_core::Device::Cpu) && x.dtype() == candle_core::DType::F32;
    if fused {
        return x.contiguous()?.apply_op2(&bias.contiguous()?, BiasAct(act));
    }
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
    use candle_core::{Device, Var};

    #[test]
    fn fused_bias_act_matches_candle_ops_and_gradients() {
        let dev = Device::Cpu;
        for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
            let x =
                Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 5, 7, 9), &dev).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, 3, &dev).unwrap()).unwrap();
            let probe = Tensor::randn(0f32, 1.0, (3, 5, 7, 9), &dev).unwrap();
            let ours = bias_act(x.as_tensor(), b.as_tensor(), act).unwrap();
            let z = x.broadcast_add(&b.reshape((3, 1, 1, 1)).unwrap()).unwrap();
            let theirs = match act {
                Activation::Identity => z,
                Activation::Relu => z.relu().unwrap(),
                Activation::Sigmoid => candle_nn::ops::sigmoid(&z).unwrap(),
            };
            let diff = |a: &Tensor, c: &Tensor| {
                (a - c)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            };
            assert!(diff(&ours, &theirs) < 1e-6, "{act:?} forward");
            let g1 = (ours * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (theirs * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for v in [&x, &b] {
                assert!(
                    diff(g1.get(v).unwrap(), g2.get(v).unwrap()) < 1e-4,
                    "{act:?} gradient"
                );
            }
        }
    }
}
