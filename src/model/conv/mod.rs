//! Convolution and transposed convolution for the CPU whose forward and backward passes are gemms.
//!
//! candle's CPU `conv_transpose2d` is a plain loop and its `conv2d` backward uses it, which made a
//! training step ~7x slower than PyTorch's. Here each layer — im2col or col2im, one gemm over the whole
//! batch, bias and activation — is a single custom op with a hand-written backward (two gemms and the
//! adjoint unfold), so candle's graph holds one node per layer instead of five, without their
//! intermediate tensors and the zero-fill + add with which candle accumulates every gradient.
//! Activations are kept channel-major, `[C, N, H, W]`, so that the im2col matrix is `[C·K·K, N·OH·OW]`.
//! In the `f32-onednn` and `bf16` [`Precision`]s the same layers call oneDNN's convolutions instead
//! (see [`onednn`]); bias, activation and their gradients stay here.
//! On other devices (a `cuda` build) the layers call candle's own kernels.
//!
//! This file is the layer API (weights, geometry, `forward_cm`); `kernels.rs` the custom ops and
//! their backward passes, `unfold.rs` im2col/col2im, `matmul.rs` the gemms, cut across threads here
//! rather than by the gemm crate, `dot.rs` the weight gradients' products (rows by rows along k,
//! without packing).

mod dot;
mod kernels;
mod matmul;
mod unfold;

use super::fused::{bias_act, Activation};
use super::onednn;
use super::Precision;
use candle_core::{Device, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use kernels::{ConvKernel, ConvTransposeKernel, FusedLayer, LayerKernel, Links};
use std::sync::{Arc, Mutex};
use unfold::Unfold;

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

/// A feature map between layers, `[C, N, H, W]`: channel-major, or, between two layers on oneDNN's
/// convolutions, in the layout of the pass that produced it ([`onednn::Link`]), which only the
/// next layer can read (its values are in another order than the shape says).
#[derive(Debug, Clone)]
pub struct FeatureMap {
    tensor: Tensor,
    link: Option<onednn::Link>,
}

impl FeatureMap {
    pub fn plain(tensor: Tensor) -> Self {
        Self { tensor, link: None }
    }

    /// The channel-major tensor; an error if the map is linked (a stack must hand its last
    /// layer's output on channel-major).
    pub fn into_plain(self) -> Result<Tensor> {
        match self.link {
            None => Ok(self.tensor),
            Some(link) => candle_core::bail!("a feature map linked as {link:?} read as a tensor"),
        }
    }

    pub fn is_linked(&self) -> bool {
        self.link.is_some()
    }
}

/// `kernel` on the map `x` as one graph node: its input lying as `x` does, its output linked
/// where `link_out` asks and the pass that gives it (`pass`, on oneDNN) can hand it on so.
fn apply_on_map<K: LayerKernel>(
    mut kernel: K,
    pass: Option<(onednn::ConvShape, onednn::LayerPass)>,
    x: &FeatureMap,
    (act, out_channels, link_out): (Activation, usize, bool),
    (weight, bias): (&Tensor, &Tensor),
) -> Result<FeatureMap> {
    let output = match pass {
        Some((shape, pass)) if link_out => onednn::link(shape, pass)?,
        _ => None,
    };
    kernel.set_links(Links {
        input: x.link,
        output,
    });
    let y = FusedLayer::apply(kernel, act, out_channels, &x.tensor, weight, bias)?;
    Ok(FeatureMap {
        tensor: y,
        link: output,
    })
}

/// PyTorch's default initialisation of weights and biases: U(±1/√fan_in).
pub(crate) fn uniform_init(fan_in: usize) -> Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// A layer's weight of `shape` and its bias of `shape.1` or `shape.0` values (`bias_len`), both
/// U(±1/√fan_in); the bias is the constant `bias` instead when one is given.
fn parameters(
    vb: &VarBuilder,
    shape: (usize, usize, usize, usize),
    bias_len: usize,
    fan_in: usize,
    bias: Option<f32>,
) -> Result<(Tensor, Tensor)> {
    let init = uniform_init(fan_in);
    let weight = vb.get_with_hints(shape, "weight", init)?;
    let bias_init = bias.map_or(init, |b| Init::Const(b as f64));
    let bias = vb.get_with_hints(bias_len, "bias", bias_init)?;
    Ok((weight, bias))
}

/// The weights of a convolution layer; `K` says which way it runs ([`Forward`] or [`Transposed`]).
#[derive(Debug, Clone)]
pub struct ConvLayer<K> {
    weight: Tensor,
    bias: Tensor,
    geometry: ConvGeometry,
    precision: Precision,
    /// The weight's oneDNN copies, kept once [`ConvLayer::keep_packed_weight`] says the weight no
    /// longer changes.
    packed: Option<Arc<onednn::PackedWeight>>,
    kind: std::marker::PhantomData<K>,
}

#[derive(Debug, Clone)]
pub struct Forward;
#[derive(Debug, Clone)]
pub struct Transposed;

/// 2-D convolution, weight `[OC, IC, K, K]` as in candle and PyTorch.
pub type Conv2d = ConvLayer<Forward>;
/// 2-D transposed convolution, weight `[IC, OC, K, K]` as in candle and PyTorch.
pub type ConvTranspose2d = ConvLayer<Transposed>;

impl<K> ConvLayer<K> {
    pub fn from_tensors(weight: Tensor, bias: Tensor, geometry: ConvGeometry) -> Self {
        Self {
            weight,
            bias,
            geometry,
            precision: Precision::F32,
            packed: None,
            kind: std::marker::PhantomData,
        }
    }

    /// The arithmetic of this layer on the CPU (f32 unless set).
    pub fn set_precision(&mut self, precision: Precision) {
        self.precision = precision;
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Promises that the weight will not change (a model that serves or is evaluated), so that the
    /// oneDNN precisions reorder it into each layout their passes want once, not on every call.
    /// A layer that trains must not be told this: its passes would go on reading the old weight.
    pub fn keep_packed_weight(&mut self) {
        self.packed.get_or_insert_with(Default::default);
    }

    /// The weight's kept oneDNN copies, if [`ConvLayer::keep_packed_weight`] was called.
    pub fn packed_weight(&self) -> Option<&onednn::PackedWeight> {
        self.packed.as_deref()
    }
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
        let (weight, bias) = parameters(
            &vb,
            (out_channels, in_channels, k, k),
            out_channels,
            in_channels * k * k,
            None,
        )?;
        Ok(Self::from_tensors(weight, bias, geometry))
    }

    /// `x`: `[IC, N, H, W]` (channel-major) → `act([OC, N, OH, OW] + bias)`.
    pub fn forward_cm(&self, x: &Tensor, act: Activation) -> Result<Tensor> {
        self.forward_map(&FeatureMap::plain(x.clone()), act, false)?
            .into_plain()
    }

    /// Whether this layer reads a linked input: on oneDNN, and not the image (whose layer's
    /// weight gradient runs on cknet's own kernels).
    pub fn takes_linked_input(&self) -> bool {
        let ic = self.weight.dims().get(1).copied().unwrap_or(0);
        self.precision.onednn().is_some() && ic > 2
    }

    /// [`Conv2d::forward_cm`] on a feature map, the output linked where `link_out` asks (the
    /// next layer [takes it](Conv2d::takes_linked_input)) and this layer can.
    pub fn forward_map(
        &self,
        map: &FeatureMap,
        act: Activation,
        link_out: bool,
    ) -> Result<FeatureMap> {
        let x = &map.tensor;
        let (oc, ic, _, _) = self.weight.dims4()?;
        let (_, n, h, w) = x.dims4()?;
        let g = self.geometry;
        let (oh, ow) = (g.conv_out(h), g.conv_out(w));
        if matches!(x.device(), Device::Cpu) {
            let unfold = Unfold {
                g,
                c: ic,
                n,
                h,
                w,
                oh,
                ow,
            };
            let kernel = ConvKernel {
                unfold,
                out_channels: oc,
                precision: self.precision,
                packed: self.packed.clone(),
                cols: Mutex::new(None),
                kept: Mutex::new(None),
                links: Links::default(),
            };
            let pass = kernel
                .onednn_shape()
                .map(|s| (s, onednn::LayerPass::Forward));
            let params = (&self.weight, &self.bias);
            return apply_on_map(kernel, pass, map, (act, oc, link_out), params);
        }
        let nchw = map.clone().into_plain()?.transpose(0, 1)?.contiguous()?;
        let y = nchw.conv2d(&self.weight, g.padding, g.stride, 1, 1)?;
        let y = bias_act(&y.transpose(0, 1)?.contiguous()?, &self.bias, act)?;
        Ok(FeatureMap::plain(y))
    }
}

impl ConvTranspose2d {
    /// PyTorch's default initialisation (fan-in = OC·K·K for a transposed convolution), or the
    /// constant `bias` for the bias (the decoder's last layer starts near the white background).
    pub fn new(
        vb: VarBuilder,
        in_channels: usize,
        out_channels: usize,
        geometry: ConvGeometry,
        bias: Option<f32>,
    ) -> Result<Self> {
        let k = geometry.kernel;
        let (weight, bias) = parameters(
            &vb,
            (in_channels, out_channels, k, k),
            out_channels,
            out_channels * k * k,
            bias,
        )?;
        Ok(Self::from_tensors(weight, bias, geometry))
    }

    /// `x`: `[IC, N, H, W]` → `[OC, N, OH, OW]` with `OH = (H-1)·s - 2p + K + out_h` (`out_h`, `out_w`
    /// are the output paddings that let the decoder reach odd sizes).
    pub fn forward_cm(
        &self,
        x: &Tensor,
        output_padding: (usize, usize),
        act: Activation,
    ) -> Result<Tensor> {
        let x = FeatureMap::plain(x.clone());
        self.forward_map(&x, output_padding, act, false)?
            .into_plain()
    }

    /// Whether this layer reads a linked input: on oneDNN (a frame's layer, whose forward pass is
    /// cknet's own, makes it channel-major for it and keeps that for its weight gradient; its
    /// input gradient comes out of oneDNN linked).
    pub fn takes_linked_input(&self) -> bool {
        self.precision.onednn().is_some()
    }

    /// [`ConvTranspose2d::forward_cm`] on a feature map, the output linked where `link_out` asks
    /// (the next layer [takes it](ConvTranspose2d::takes_linked_input)) and this layer can.
    pub fn forward_map(
        &self,
        map: &FeatureMap,
        (out_h, out_w): (usize, usize),
        act: Activation,
        link_out: bool,
    ) -> Result<FeatureMap> {
        let x = &map.tensor;
        let (ic, oc, _, _) = self.weight.dims4()?;
        let (_, n, h, w) = x.dims4()?;
        let g = self.geometry;
        let (oh, ow) = (g.transpose_out(h) + out_h, g.transpose_out(w) + out_w);
        if matches!(x.device(), Device::Cpu) {
            // The output plays the image of the unfold, the input pixels its column positions.
            let unfold = Unfold {
                g,
                c: oc,
                n,
                h: oh,
                w: ow,
                oh: h,
                ow: w,
            };
            let kernel = ConvTransposeKernel {
                unfold,
                in_channels: ic,
                precision: self.precision,
                packed: self.packed.clone(),
                kept: Mutex::new(None),
                plain_input: Mutex::new(None),
                links: Links::default(),
            };
            let pass = kernel
                .onednn_shape()
                .filter(|s| !kernels::few_image_channels(s))
                .map(|s| (s, onednn::LayerPass::BackwardData));
            let params = (&self.weight, &self.bias);
            return apply_on_map(kernel, pass, map, (act, oc, link_out), params);
        }
        let nchw = map.clone().into_plain()?.transpose(0, 1)?.contiguous()?;
        let y = nchw.conv_transpose2d(&self.weight, g.padding, out_h.max(out_w), g.stride, 1)?;
        let y = y.narrow(2, 0, oh)?.narrow(3, 0, ow)?;
        let y = bias_act(&y.transpose(0, 1)?.contiguous()?, &self.bias, act)?;
        Ok(FeatureMap::plain(y))
    }
}

#[cfg(test)]
mod tests;
