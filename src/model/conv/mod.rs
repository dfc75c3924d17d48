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
//! While a stack of layers trains, it is one graph node (`node.rs`) that hands the inner maps'
//! gradients from layer to layer itself, instead of candle's zero-fill + add for each.
//!
//! This file is the layer API (weights, geometry, `forward_cm`, `forward_stack`); `node.rs` the
//! generic custom op and the stack node, `kernels.rs` each layer's passes, `frame.rs` the decoder's
//! one- or two-channel layer on kernels of its own, `unfold.rs` im2col/col2im, `matmul.rs` the gemms,
//! cut across threads here rather than by the gemm crate, `dot.rs` the weight gradients' products
//! (rows by rows along k, without packing).

mod dot;
mod frame;
mod kernels;
mod matmul;
mod node;
mod unfold;

use super::fused::{bias_act, Activation};
use super::onednn;
use super::Precision;
use candle_core::{Device, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use kernels::{ConvKernel, ConvTransposeKernel, FusedLayer, LayerKernel, Links};
use node::FusedStack;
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

/// A layer's node for the map it is given, and the oneDNN pass that can hand its output on
/// linked (`None` off oneDNN).
struct Step<K> {
    layer: FusedLayer<K>,
    pass: Option<(onednn::ConvShape, onednn::LayerPass)>,
}

impl<K: LayerKernel> Step<K> {
    /// The link of this layer's output where `link_out` asks for one and its pass can give it.
    fn output_link(&self, link_out: bool) -> Result<Option<onednn::Link>> {
        match self.pass {
            Some((shape, pass)) if link_out => onednn::link(shape, pass),
            _ => Ok(None),
        }
    }

    /// The layer on the map `x` as one graph node: its input lying as `x` does, its output linked
    /// where `link_out` asks and the pass can hand it on so.
    fn apply(
        mut self,
        x: &FeatureMap,
        link_out: bool,
        params: (&Tensor, &Tensor),
    ) -> Result<FeatureMap> {
        let output = self.output_link(link_out)?;
        self.layer.kernel.set_links(Links {
            input: x.link,
            output,
        });
        let y = self.layer.apply(&x.tensor, params.0, params.1)?;
        Ok(FeatureMap {
            tensor: y,
            link: output,
        })
    }
}

/// A layer with what it runs with in a stack (its activation, and a transposed layer's output
/// padding).
trait Stacked {
    type Kernel: LayerKernel;
    type Kind;
    fn layer(&self) -> &ConvLayer<Self::Kind>;
    fn takes_linked_input(&self) -> bool;
    /// The layer's node for a CPU input of `dims`, `[C, N, H, W]`.
    fn step(&self, dims: (usize, usize, usize, usize)) -> Result<Step<Self::Kernel>>;
    fn forward_map(&self, map: &FeatureMap, link_out: bool) -> Result<FeatureMap>;
}

/// `layers` one after the other on the channel-major `x`, the maps between them linked where both
/// sides run on oneDNN. While the layers train (on the CPU) the stack is one graph node whose
/// backward pass hands each inner map's gradient from layer to layer, so that candle does not
/// accumulate those ([`node`]); otherwise each layer is its own node.
fn forward_stack<L: Stacked>(layers: &[L], x: &Tensor) -> Result<Tensor> {
    let trains = layers.iter().any(|l| l.layer().trains());
    if layers.is_empty() || !trains || !matches!(x.device(), Device::Cpu) {
        return layer_nodes(layers, x);
    }
    stack_node(layers, x)
}

/// Whether the layer after the `i`-th of `layers` reads a linked input.
fn next_takes_link<L: Stacked>(layers: &[L], i: usize) -> bool {
    layers.get(i + 1).is_some_and(L::takes_linked_input)
}

/// [`forward_stack`] as one node per layer.
fn layer_nodes<L: Stacked>(layers: &[L], x: &Tensor) -> Result<Tensor> {
    let mut map = FeatureMap::plain(x.clone());
    for (i, layer) in layers.iter().enumerate() {
        map = layer.forward_map(&map, next_takes_link(layers, i))?;
    }
    map.into_plain()
}

/// [`forward_stack`] as one node ([`FusedStack`]), on the CPU.
fn stack_node<L: Stacked>(layers: &[L], x: &Tensor) -> Result<Tensor> {
    let (mut dims, mut input) = (x.dims4()?, None);
    let mut fused = Vec::with_capacity(layers.len());
    for (i, layer) in layers.iter().enumerate() {
        let mut step = layer.step(dims)?;
        let output = step.output_link(next_takes_link(layers, i))?;
        step.layer.kernel.set_links(Links { input, output });
        input = output;
        dims = step.layer.kernel.out_shape().dims4()?;
        fused.push(step.layer);
    }
    let params: Vec<_> = layers.iter().map(|l| l.layer().params()).collect();
    FusedStack::apply(fused, x, &params)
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

    fn params(&self) -> (&Tensor, &Tensor) {
        (&self.weight, &self.bias)
    }

    /// Whether the weight can change and take gradients ([`ConvLayer::keep_packed_weight`] not
    /// called, the weight a variable or made from one).
    fn trains(&self) -> bool {
        self.packed.is_none() && (self.weight.track_op() || self.bias.track_op())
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
        if matches!(x.device(), Device::Cpu) {
            let params = self.params();
            return self.step(x.dims4()?, act)?.apply(map, link_out, params);
        }
        let g = self.geometry;
        let nchw = map.clone().into_plain()?.transpose(0, 1)?.contiguous()?;
        let y = nchw.conv2d(&self.weight, g.padding, g.stride, 1, 1)?;
        let y = bias_act(&y.transpose(0, 1)?.contiguous()?, &self.bias, act)?;
        Ok(FeatureMap::plain(y))
    }

    /// `layers` one after the other on `x` (channel-major), each followed by `act`: one graph node
    /// while they train, the maps between them linked where both sides run on oneDNN.
    pub fn forward_stack(layers: &[Conv2d], x: &Tensor, act: Activation) -> Result<Tensor> {
        let layers: Vec<_> = layers.iter().map(|layer| (layer, act)).collect();
        forward_stack(&layers, x)
    }

    /// This layer's node for a CPU input of `(IC, N, H, W)`.
    fn step(
        &self,
        (_, n, h, w): (usize, usize, usize, usize),
        act: Activation,
    ) -> Result<Step<ConvKernel>> {
        let (oc, ic, _, _) = self.weight.dims4()?;
        let g = self.geometry;
        let unfold = Unfold {
            g,
            c: ic,
            n,
            h,
            w,
            oh: g.conv_out(h),
            ow: g.conv_out(w),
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
        let layer = FusedLayer {
            kernel,
            act,
            out_channels: oc,
        };
        Ok(Step { layer, pass })
    }
}

impl Stacked for (&Conv2d, Activation) {
    type Kernel = ConvKernel;
    type Kind = Forward;

    fn layer(&self) -> &ConvLayer<Forward> {
        self.0
    }

    fn takes_linked_input(&self) -> bool {
        self.0.takes_linked_input()
    }

    fn step(&self, dims: (usize, usize, usize, usize)) -> Result<Step<ConvKernel>> {
        self.0.step(dims, self.1)
    }

    fn forward_map(&self, map: &FeatureMap, link_out: bool) -> Result<FeatureMap> {
        self.0.forward_map(map, self.1, link_out)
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
        output_padding: (usize, usize),
        act: Activation,
        link_out: bool,
    ) -> Result<FeatureMap> {
        let x = &map.tensor;
        if matches!(x.device(), Device::Cpu) {
            let params = self.params();
            let step = self.step(x.dims4()?, output_padding, act)?;
            return step.apply(map, link_out, params);
        }
        let (_, _, h, w) = x.dims4()?;
        let (out_h, out_w) = output_padding;
        let g = self.geometry;
        let (oh, ow) = (g.transpose_out(h) + out_h, g.transpose_out(w) + out_w);
        let nchw = map.clone().into_plain()?.transpose(0, 1)?.contiguous()?;
        let y = nchw.conv_transpose2d(&self.weight, g.padding, out_h.max(out_w), g.stride, 1)?;
        let y = y.narrow(2, 0, oh)?.narrow(3, 0, ow)?;
        let y = bias_act(&y.transpose(0, 1)?.contiguous()?, &self.bias, act)?;
        Ok(FeatureMap::plain(y))
    }

    /// `layers` one after the other on `x` (channel-major), each with its output padding and
    /// activation from `settings`: one graph node while they train, the maps between them linked
    /// where both sides run on oneDNN.
    pub fn forward_stack(
        layers: &[ConvTranspose2d],
        settings: &[((usize, usize), Activation)],
        x: &Tensor,
    ) -> Result<Tensor> {
        if layers.len() != settings.len() {
            candle_core::bail!(
                "{} transposed layers given {} settings",
                layers.len(),
                settings.len()
            );
        }
        let layers: Vec<_> = layers
            .iter()
            .zip(settings)
            .map(|(layer, &(padding, act))| (layer, padding, act))
            .collect();
        forward_stack(&layers, x)
    }

    /// This layer's node for a CPU input of `(IC, N, H, W)`.
    fn step(
        &self,
        (_, n, h, w): (usize, usize, usize, usize),
        (out_h, out_w): (usize, usize),
        act: Activation,
    ) -> Result<Step<ConvTransposeKernel>> {
        let (ic, oc, _, _) = self.weight.dims4()?;
        let g = self.geometry;
        // The output plays the image of the unfold, the input pixels its column positions.
        let unfold = Unfold {
            g,
            c: oc,
            n,
            h: g.transpose_out(h) + out_h,
            w: g.transpose_out(w) + out_w,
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
        let layer = FusedLayer {
            kernel,
            act,
            out_channels: oc,
        };
        Ok(Step { layer, pass })
    }
}

impl Stacked for (&ConvTranspose2d, (usize, usize), Activation) {
    type Kernel = ConvTransposeKernel;
    type Kind = Transposed;

    fn layer(&self) -> &ConvLayer<Transposed> {
        self.0
    }

    fn takes_linked_input(&self) -> bool {
        self.0.takes_linked_input()
    }

    fn step(&self, dims: (usize, usize, usize, usize)) -> Result<Step<ConvTransposeKernel>> {
        self.0.step(dims, self.1, self.2)
    }

    fn forward_map(&self, map: &FeatureMap, link_out: bool) -> Result<FeatureMap> {
        self.0.forward_map(map, self.1, self.2, link_out)
    }
}

#[cfg(test)]
mod tests;
