//! Convolution and transposed convolution for the CPU whose forward and backward passes are gemms.
//!
//! candle's CPU `conv_transpose2d` is a plain loop and its `conv2d` backward uses it, which made a
//! training step ~7x slower than PyTorch's. Here both layers are one large matmul plus an im2col or
//! col2im custom op (each the other's gradient, both parallel over rows or image planes), so the
//! forward and backward passes of every layer are gemms. Activations are kept channel-major,
//! `[C, N, H, W]`, so that the im2col matrix is `[C·K·K, N·OH·OW]` and a layer is a single gemm over the
//! whole batch, which candle's CPU matmul splits across cores. On other devices (a `cuda` build) the layers call candle's own kernels.

use super::fused::{bias_act, Activation};
use candle_core::backend::BackendStorage;
use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// Geometry shared by both layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvGeometry {
    /// The geometry of every CKNet layer: kernel 4, stride 2, padding 1.
    pub const HALVING: Self = Self {
        kernel: 4,
        stride: 2,
        padding: 1,
    };

    pub fn conv_out(&self, size: usize) -> usize {
        (size + 2 * self.padding).saturating_sub(self.kernel) / self.stride + 1
    }

    /// Transposed-convolution output before output padding.
    pub fn transpose_out(&self, size: usize) -> usize {
        (size - 1) * self.stride + self.kernel - 2 * self.padding
    }
}

fn uniform_init(fan_in: usize) -> Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// 2-D convolution, weight `[OC, IC, K, K]` as in candle and PyTorch.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
    geometry: ConvGeometry,
}

impl Conv2d {
    /// PyTorch's default initialisation: U(±1/√fan_in) for weight and bias.
    pub fn new(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        geometry: ConvGeometry,
    ) -> Result<Self> {
        let k = geometry.kernel;
        let init = uniform_init(in_channels * k * k);
        let weight = vb.get_with_hints((out_channels, in_channels, k, k), "weight", init)?;
        let bias = vb.get_with_hints(out_channels, "bias", init)?;
        Ok(Self {
            weight,
            bias,
            geometry,
        })
    }

    pub fn from_tensors(weight: Tensor, bias: Tensor, geometry: ConvGeometry) -> Self {
        Self {
            weight,
            bias,
            geometry,
        }
    }

    /// `x`: `[IC, N, H, W]` (channel-major) → `act([OC, N, OH, OW] + bias)`.
    pub fn forward_cm(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        let (oc, ic, k, _) = self.weight.dims4()?;
        let (_, n, h, w) = x.dims4()?;
        let g = self.geometry;
        let (oh, ow) = (g.conv_out(h), g.conv_out(w));
        let y = if matches!(x.device(), Device::Cpu) {
            let cols = im2col_cm(x, g, oh, ow)?;
            self.weight.reshape((oc, ic * k * k))?.matmul(&cols)?
        } else {
            let nchw = x.transpose(0, 1)?.contiguous()?;
            let y = nchw.conv2d(&self.weight, g.padding, g.stride, 1, 1)?;
            y.transpose(0, 1)?.contiguous()?
        };
        bias_act(&y.reshape((oc, n, oh, ow))?, &self.bias, act)
    }
}

/// Sizes of one im2col/col2im pairing: an image `[C, N, H, W]` and its column matrix
/// `[C·K·K, N·OH·OW]`, where tap (kh, kw) of output pixel (oh, ow) reads image pixel
/// (s·oh + kh - p, s·ow + kw - p).
#[derive(Debug, Clone, Copy)]
struct Unfold {
    g: ConvGeometry,
    c: usize,
    n: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
}

impl Unfold {
    fn cols_shape(&self) -> (usize, usize) {
        let k = self.g.kernel;
        (self.c * k * k, self.n * self.oh * self.ow)
    }

    /// For output index `o` and tap `t`, the image index `s·o + t - p` if it is inside `0..size`.
    #[inline]
    fn source(&self, o: usize, t: usize, size: usize) -> Option<usize> {
        (o * self.g.stride + t)
            .checked_sub(self.g.padding)
            .filter(|&i| i < size)
    }

    fn im2col<T: Copy + Default + Send + Sync>(&self, x: &[T]) -> Vec<T> {
        use rayon::prelude::*;
        let k = self.g.kernel;
        let (rows, cols) = self.cols_shape();
        let mut out = vec![T::default(); rows * cols];
        out.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
            let (c, kh, kw) = (r / (k * k), (r / k) % k, r % k);
            for n in 0..self.n {
                let plane = &x[(c * self.n + n) * self.h * self.w..][..self.h * self.w];
                let dst = &mut row[n * self.oh * self.ow..][..self.oh * self.ow];
                for oh in 0..self.oh {
                    let Some(ih) = self.source(oh, kh, self.h) else {
                        continue;
                    };
                    let src = &plane[ih * self.w..][..self.w];
                    for ow in 0..self.ow {
                        if let Some(iw) = self.source(ow, kw, self.w) {
                            dst[oh * self.ow + ow] = src[iw];
                        }
                    }
                }
            }
        });
        out
    }

    fn col2im<T: Copy + Default + Send + Sync + std::ops::AddAssign>(&self, cols: &[T]) -> Vec<T> {
        use rayon::prelude::*;
        let k = self.g.kernel;
        let ncols = self.cols_shape().1;
        let mut out = vec![T::default(); self.c * self.n * self.h * self.w];
        // Each (c, n) image plane is written by one task.
        out.par_chunks_mut(self.h * self.w)
            .enumerate()
            .for_each(|(cn, plane)| {
                let (c, n) = (cn / self.n, cn % self.n);
                for kh in 0..k {
                    for kw in 0..k {
                        let row = &cols
                            [(c * k * k + kh * k + kw) * ncols + n * self.oh * self.ow..]
                            [..self.oh * self.ow];
                        for oh in 0..self.oh {
                            let Some(ih) = self.source(oh, kh, self.h) else {
                                continue;
                            };
                            let dst = &mut plane[ih * self.w..][..self.w];
                            for ow in 0..self.ow {
                                if let Some(iw) = self.source(ow, kw, self.w) {
                                    dst[iw] += row[oh * self.ow + ow];
                                }
                            }
                        }
                    }
                }
            });
        out
    }
}

fn contiguous_slice<'a, T>(data: &'a [T], layout: &candle_core::Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("im2col/col2im need contiguous input"),
    }
}

/// `[C, N, H, W]` → `[C·K·K, N·OH·OW]`; its gradient is [`Col2Im`].
struct Im2Col(Unfold);
/// `[C·K·K, N·OH·OW]` → `[C, N, H, W]` (scatter-add); its gradient is [`Im2Col`].
struct Col2Im(Unfold);

/// Implements an unfold op for f32 and f64 storage: forward calls the `Unfold` method, the gradient is the
/// other op of the pair.
macro_rules! unfold_op {
    ($op:ident, $name:literal, $method:ident, $out_shape:expr, $grad_op:ident) => {
        impl candle_core::CustomOp1 for $op {
            fn name(&self) -> &'static str {
                $name
            }

            fn cpu_fwd(
                &self,
                storage: &candle_core::CpuStorage,
                layout: &candle_core::Layout,
            ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
                use candle_core::CpuStorage as S;
                let out = match storage {
                    S::F32(v) => S::F32(self.0.$method(contiguous_slice(v, layout)?)),
                    S::F64(v) => S::F64(self.0.$method(contiguous_slice(v, layout)?)),
                    other => candle_core::bail!("{}: unsupported dtype {:?}", $name, other.dtype()),
                };
                let shape: fn(&Unfold) -> candle_core::Shape = $out_shape;
                Ok((out, shape(&self.0)))
            }

            fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
                Ok(Some(
                    grad.contiguous()?.apply_op1_no_bwd(&$grad_op(self.0))?,
                ))
            }
        }
    };
}

unfold_op!(
    Im2Col,
    "cknet-im2col",
    im2col,
    |u| u.cols_shape().into(),
    Col2Im
);
unfold_op!(
    Col2Im,
    "cknet-col2im",
    col2im,
    |u| (u.c, u.n, u.h, u.w).into(),
    Im2Col
);

/// im2col in channel-major layout: `[C, N, H, W]` → `[C·K·K, N·OH·OW]`, rows ordered (c, kh, kw) to match
/// a flattened `[OC, C, K, K]` weight.
fn im2col_cm(x: &Tensor, g: ConvGeometry, oh: usize, ow: usize) -> Result<Tensor> {
    let (c, n, h, w) = x.dims4()?;
    x.contiguous()?.apply_op1(Im2Col(Unfold {
        g,
        c,
        n,
        h,
        w,
        oh,
        ow,
    }))
}

/// col2im in channel-major layout: taps `[OC·K·K, N·H·W]` → `[OC, N, OH, OW]`, where tap (kh, kw) of input
/// pixel (i, j) lands on output pixel (s·i + kh - p, s·j + kw - p). It is im2col's adjoint with the
/// roles of input and output exchanged.
fn col2im_cm(
    cols: &Tensor,
    g: ConvGeometry,
    (oc, n, h, w): (usize, usize, usize, usize),
    oh: usize,
    ow: usize,
) -> Result<Tensor> {
    cols.contiguous()?.apply_op1(Col2Im(Unfold {
        g,
        c: oc,
        n,
        h: oh,
        w: ow,
        oh: h,
        ow: w,
    }))
}

/// 2-D transposed convolution, weight `[IC, OC, K, K]` as in candle and PyTorch.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    geometry: ConvGeometry,
}

impl ConvTranspose2d {
    /// PyTorch's default initialisation (fan-in = OC·K·K for a transposed convolution).
    pub fn new(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        geometry: ConvGeometry,
    ) -> Result<Self> {
        let k = geometry.kernel;
        let init = uniform_init(out_channels * k * k);
        let weight = vb.get_with_hints((in_channels, out_channels, k, k), "weight", init)?;
        let bias = vb.get_with_hints(out_channels, "bias", init)?;
        Ok(Self {
            weight,
            bias,
            geometry,
        })
    }

    /// Same as [`Self::new`] but with the bias initialised to `bias` (the decoder's last layer).
    pub fn with_bias_value(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        geometry: ConvGeometry,
        bias: f32,
    ) -> Result<Self> {
        let k = geometry.kernel;
        let weight = vb.get_with_hints(
            (in_channels, out_channels, k, k),
            "weight",
            uniform_init(out_channels * k * k),
        )?;
        let bias = vb.get_with_hints(out_channels, "bias", Init::Const(bias as f64))?;
        Ok(Self {
            weight,
            bias,
            geometry,
        })
    }

    pub fn from_tensors(weight: Tensor, bias: Tensor, geometry: ConvGeometry) -> Self {
        Self {
            weight,
            bias,
            geometry,
        }
    }

    /// `x`: `[IC, N, H, W]` → `[OC, N, OH, OW]` with `OH = (H-1)·s - 2p + K + out_h` (`out_h`, `out_w`
    /// are the output paddings that let the decoder reach odd sizes).
    pub fn forward_cm(
        &self,
        x: &Tensor,
        (out_h, out_w): (usize, usize),
        act: Activation,
    ) -> Result<Tensor> {
        let (ic, oc, k, _) = self.weight.dims4()?;
        let (_, n, h, w) = x.dims4()?;
        let g = self.geometry;
        let (oh, ow) = (g.transpose_out(h) + out_h, g.transpose_out(w) + out_w);
        let y = if matches!(x.device(), Device::Cpu) {
            // gemm: [OC·K·K, IC] x [IC, N·H·W], then scatter-add the taps (col2im).
            let wt = self.weight.reshape((ic, oc * k * k))?.t()?;
            let cols = wt.matmul(&x.reshape((ic, n * h * w))?)?;
            col2im_cm(&cols, g, (oc, n, h, w), oh, ow)?
        } else {
            let nchw = x.transpose(0, 1)?.contiguous()?;
            let y =
                nchw.conv_transpose2d(&self.weight, g.padding, out_h.max(out_w), g.stride, 1)?;
            y.narrow(2, 0, oh)?
                .narrow(3, 0, ow)?
                .transpose(0, 1)?
                .contiguous()?
        };
        bias_act(&y, &self.bias, act)
    }
}

/// A conv layer as a [`Module`] in candle's NCHW layout, for comparisons with candle's own op.
pub struct Nchw<'a>(pub &'a Conv2d);

impl Module for Nchw<'_> {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0
            .forward_cm(&x.transpose(0, 1)?.contiguous()?, Activation::Identity)?
            .transpose(0, 1)?
            .contiguous()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Var};

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        let diff = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap();
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap().max(1e-12)
    }

    const SHAPES: [(usize, usize, usize, usize, usize); 5] = [
        // (N, IC, OC, H, W)
        (2, 2, 3, 8, 8),
        (3, 1, 4, 7, 9),
        (1, 3, 2, 5, 5),
        (2, 4, 4, 6, 11),
        (1, 2, 2, 2, 7),
    ];

    #[test]
    fn conv2d_matches_candle_forward_and_gradients() {
        let g = ConvGeometry::HALVING;
        for (i, &(n, ic, oc, h, w)) in SHAPES.iter().enumerate() {
            let x = Var::from_tensor(&rand(&[n, ic, h, w], i as u64)).unwrap();
            let wt = Var::from_tensor(&rand(&[oc, ic, 4, 4], 100 + i as u64)).unwrap();
            let b = Var::from_tensor(&rand(&[oc], 200 + i as u64)).unwrap();
            let layer = Conv2d::from_tensors(wt.as_tensor().clone(), b.as_tensor().clone(), g);
            let ours = Nchw(&layer).forward(x.as_tensor()).unwrap();
            let theirs = x
                .conv2d(&wt, 1, 2, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap())
                .unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            assert!(max_rel(&ours, &theirs) < 1e-5, "forward {:?}", SHAPES[i]);
            // Gradients of a random linear functional of the output.
            let probe = rand(ours.dims(), 300 + i as u64);
            let g_ours = (ours * &probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            // candle 0.11's own conv2d backward fails on some odd sizes ("shape mismatch in add"); there
            // only the finite-difference check below vouches for our gradient.
            let Ok(g_theirs) = (theirs * &probe).unwrap().sum_all().unwrap().backward() else {
                assert!(
                    h % 2 == 1 || w % 2 == 1,
                    "candle backward failed on even shape {:?}",
                    SHAPES[i]
                );
                continue;
            };
            for v in [&x, &wt, &b] {
                let (a, c) = (g_ours.get(v).unwrap(), g_theirs.get(v).unwrap());
                assert!(
                    max_rel(a, c) < 1e-5,
                    "grad {:?} rel {}",
                    SHAPES[i],
                    max_rel(a, c)
                );
            }
        }
    }

    #[test]
    fn conv_transpose_matches_candle_forward_and_gradients() {
        let g = ConvGeometry::HALVING;
        for (i, &(n, ic, oc, h, w)) in SHAPES.iter().enumerate() {
            for out_pad in [(0, 0), (1, 1), (1, 0)] {
                let x = Var::from_tensor(&rand(&[n, ic, h, w], i as u64)).unwrap();
                let wt = Var::from_tensor(&rand(&[ic, oc, 4, 4], 100 + i as u64)).unwrap();
                let b = Var::from_tensor(&rand(&[oc], 200 + i as u64)).unwrap();
                let layer =
                    ConvTranspose2d::from_tensors(wt.as_tensor().clone(), b.as_tensor().clone(), g);
                let ours = layer
                    .forward_cm(
                        &x.transpose(0, 1).unwrap().contiguous().unwrap(),
                        out_pad,
                        Activation::Identity,
                    )
                    .unwrap()
                    .transpose(0, 1)
                    .unwrap();
                // candle takes one output padding for both axes: compute with the larger and crop.
                let (oh, ow) = (
                    g.transpose_out(h) + out_pad.0,
                    g.transpose_out(w) + out_pad.1,
                );
                let theirs = x
                    .conv_transpose2d(&wt, 1, out_pad.0.max(out_pad.1), 2, 1)
                    .unwrap()
                    .narrow(2, 0, oh)
                    .unwrap()
                    .narrow(3, 0, ow)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap())
                    .unwrap();
                assert_eq!(ours.dims(), theirs.dims());
                assert!(
                    max_rel(&ours, &theirs) < 1e-5,
                    "forward {:?} {out_pad:?}",
                    SHAPES[i]
                );
                let probe = rand(ours.dims(), 300 + i as u64);
                let g_ours = (ours * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let g_theirs = (theirs * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                for v in [&x, &wt, &b] {
                    let (a, c) = (g_ours.get(v).unwrap(), g_theirs.get(v).unwrap());
                    assert!(
                        max_rel(a, c) < 1e-5,
                        "grad {:?} {out_pad:?}: {}",
                        SHAPES[i],
                        max_rel(a, c)
                    );
                }
            }
        }
    }

    #[test]
    fn finite_difference_gradient_check() {
        // f64 so the central difference is accurate.
        let g = ConvGeometry::HALVING;
        let x = rand(&[2, 2, 6, 5], 7).to_dtype(DType::F64).unwrap();
        let w0 = rand(&[3, 2, 4, 4], 8).to_dtype(DType::F64).unwrap();
        let t0 = rand(&[3, 2, 4, 4], 9).to_dtype(DType::F64).unwrap();
        let bias = Tensor::zeros(3, DType::F64, &Device::Cpu).unwrap();
        let cm = x.transpose(0, 1).unwrap().contiguous().unwrap();
        let loss = |wc: &Tensor, wt: &Tensor| {
            let conv = Conv2d::from_tensors(wc.clone(), bias.clone(), g);
            let y = conv.forward_cm(&cm, Activation::Relu).unwrap();
            let tconv = ConvTranspose2d::from_tensors(
                wt.clone(),
                Tensor::zeros(2, DType::F64, &Device::Cpu).unwrap(),
                g,
            );
            let z = tconv.forward_cm(&y, (0, 1), Activation::Identity).unwrap();
            z.sqr().unwrap().sum_all().unwrap()
        };
        let wc = Var::from_tensor(&w0).unwrap();
        let wt = Var::from_tensor(&t0).unwrap();
        let grads = loss(wc.as_tensor(), wt.as_tensor()).backward().unwrap();
        let eps = 1e-6;
        for (var, base, other_is_conv) in [(&wc, &w0, false), (&wt, &t0, true)] {
            let analytic: Vec<f64> = grads
                .get(var)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let flat: Vec<f64> = base.flatten_all().unwrap().to_vec1().unwrap();
            for idx in [0, 5, 17, 40, 77] {
                let bump = |d: f64| {
                    let mut v = flat.clone();
                    v[idx] += d;
                    let t = Tensor::from_vec(v, base.dims(), &Device::Cpu).unwrap();
                    let l = if other_is_conv {
                        loss(&w0, &t)
                    } else {
                        loss(&t, &t0)
                    };
                    l.to_scalar::<f64>().unwrap()
                };
                let numeric = (bump(eps) - bump(-eps)) / (2.0 * eps);
                let tol = 1e-5 * numeric.abs().max(1.0);
                assert!(
                    (numeric - analytic[idx]).abs() < tol,
                    "idx {idx}: {numeric} vs {}",
                    analytic[idx]
                );
            }
        }
    }
}
