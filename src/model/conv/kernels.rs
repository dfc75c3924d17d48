//! Each layer's forward and hand-written backward passes, on the built-in unfold + gemm, on
//! oneDNN's convolutions, or on the frame kernels (`frame.rs`); `node.rs` makes a layer, or a stack
//! of them, one candle graph node.

use super::frame::FrameLayer;
use super::matmul::{gemm, gemm_nt, Operand};
use super::node::{Fused, Node};
use super::unfold::Unfold;
use crate::model::fused::{act_backward, bias_act_in_place, Activation, Real};
use crate::model::onednn;
use crate::model::Precision;
use candle_core::{CpuStorage, DType, Result, Shape, Tensor};
use std::sync::{Arc, Mutex};

/// The CPU arithmetic of one layer, written once for f32 and f64. `forward` and `backward` see the
/// layer's three inputs (activation `x`, weight, bias) as contiguous slices.
pub(super) trait LayerKernel: Send + Sync + 'static {
    const NAME: &'static str;
    fn out_shape(&self) -> Shape;
    /// The layer's output, `act(layer(x) + bias)`.
    fn forward<T: Real>(
        &self,
        x: &[T],
        weight: &[T],
        bias: &[T],
        act: Activation,
    ) -> Result<Vec<T>>;
    /// From the gradient before the activation, `gy`, the gradients of `x` (only when `need_x`; laid
    /// out as `gx_out` says, else channel-major) and of the weight; `kept` is the forward pass's
    /// reordered `x` ([`LayerKernel::take_kept_input`]); `weight` channel-major, `x` linked where
    /// [`LayerKernel::reads_linked_input`] says, `gy` where [`LayerKernel::gradient_link`] does,
    /// both channel-major otherwise.
    fn backward<T: Real>(
        &self,
        x: (&[T], Option<&onednn::Kept>),
        weight: &[T],
        gy: &[T],
        need_x: (bool, Option<onednn::Link>),
    ) -> Result<(Option<Vec<T>>, Vec<T>)>;
    /// The linked input as the forward pass made it channel-major for a pass of cknet's own, if
    /// it did. Taken, as [`LayerKernel::take_kept_input`].
    fn take_plain_input(&self) -> Option<Vec<f32>> {
        None
    }
    /// Whether the built-in backward pass reads a linked input as it lies (else it is made
    /// channel-major for it).
    fn reads_linked_input(&self) -> Result<bool> {
        Ok(false)
    }
    /// How the output gradient is handed to [`LayerKernel::backward`] when the output is linked:
    /// linked as it lies (`Some`), or channel-major.
    fn gradient_link(&self, _need_x: bool) -> Option<onednn::Link> {
        None
    }
    /// The input as the oneDNN forward pass reordered it, if it did: the weight gradient reads it
    /// in the same layout. Taken, so that it is freed with the backward pass.
    fn take_kept_input(&self) -> Option<onednn::Kept>;
    /// The layer's oneDNN convolution and the role its output gradient plays in it, where both
    /// backward passes run on oneDNN (and so can take the gradient staged, [`staged_backward`]).
    fn staged(&self) -> Option<(onednn::ConvShape, onednn::Role)>;
    /// How the layer's input and output lie.
    fn links(&self) -> Links;
    fn set_links(&mut self, links: Links);
}

/// How a layer's input arrives and its output leaves (and their gradients, the other way):
/// channel-major, or linked in oneDNN's layout between two layers on oneDNN ([`onednn::Link`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(super) struct Links {
    pub(super) input: Option<onednn::Link>,
    pub(super) output: Option<onednn::Link>,
}

/// A layer's gradients: of its input (when asked for), its weight and its bias.
pub(super) type Gradients<T> = (Option<Vec<T>>, Vec<T>, Vec<T>);

/// The gradients of `x` (only when `need_x`), the weight and the bias of a layer whose backward
/// passes run on oneDNN convolution `shape`, its output gradient in `role`, from `gradient`: the
/// gradient `grad` of the output `y = act(…)`, `(grad, y, act)`, both lying as `links.output`
/// says (linked, or channel-major and then staged). `None` where a channel-major gradient cannot be
/// staged, oneDNN's layouts not being channel-blocked ([`onednn::stage_gradient`]).
pub(super) fn staged_backward<T: Real>(
    (shape, role): (onednn::ConvShape, onednn::Role),
    (x, kept, weight): (&[T], Option<&onednn::Kept>, &[T]),
    (grad, y, act): (&[T], &[T], Activation),
    (need_x, links): (bool, Links),
) -> Result<Option<Gradients<T>>> {
    let (grad, y) = (as_f32(grad)?, as_f32(y)?);
    let x = match links.input {
        Some(link) => onednn::Input::Linked(as_f32(x)?, link),
        None => onednn_input(x, kept)?,
    };
    let weight = onednn::Input::Plain(as_f32(weight)?);
    let passes = (shape, role, links.input);
    // The gradient before the activation in the layout the output lies in, or staged from the
    // channel-major one into the passes' layouts.
    let (gx, gw, gb) = if let Some(out) = links.output {
        let (gy, gb) = onednn::linked_gradient(out, grad, y, act)?;
        let gy = onednn::Input::Linked(&gy, out);
        let (gx, gw) = onednn_backward(passes, (x, weight), gy, need_x)?;
        (gx, gw, gb)
    } else {
        let Some(staged) = onednn::stage_gradient(shape, role, grad, y, act)? else {
            return Ok(None);
        };
        let gy = onednn::Input::Staged(&staged);
        let (gx, gw) = onednn_backward(passes, (x, weight), gy, need_x)?;
        (gx, gw, staged.bias)
    };
    Ok(Some((gx.map(from_f32), from_f32(gw), from_f32(gb))))
}

/// The gradients of a layer's input (if `need_x`; laid out as `gx_out` says) and weight, both
/// backward passes on oneDNN, from the gradient before its activation `gy`.
fn onednn_backward(
    (shape, role, gx_out): (onednn::ConvShape, onednn::Role, Option<onednn::Link>),
    (x, weight): (onednn::Input, onednn::Input),
    gy: onednn::Input,
    need_x: bool,
) -> Result<(Option<Vec<f32>>, Vec<f32>)> {
    // A convolution's output gradient is diff_dst to backward data and backward weights; a
    // transposed convolution's is the image of the convolution it is the adjoint of.
    let (gw, gx) = match role {
        onednn::Role::Output => (
            onednn::conv_backward_weights(shape, x, gy)?,
            need_x.then(|| onednn::conv_backward_data(shape, gy, weight, (None, gx_out))),
        ),
        onednn::Role::Image => (
            onednn::conv_backward_weights(shape, gy, x)?,
            need_x.then(|| onednn::conv_forward(shape, gy, weight, (None, gx_out))),
        ),
    };
    Ok((gx.transpose()?, gw))
}

/// A layer's input as a oneDNN operand: the forward pass's reordered copy where there is one.
pub(super) fn onednn_input<'a, T: Real>(
    x: &'a [T],
    kept: Option<&'a onednn::Kept>,
) -> Result<onednn::Input<'a>> {
    let x = as_f32(x)?;
    Ok(match kept {
        Some(kept) => onednn::Input::Kept(x, kept),
        None => onednn::Input::Plain(x),
    })
}

/// A layer's output on oneDNN: `pass` (the convolution's forward pass, or for a transposed layer
/// its backward-data pass) with the bias and activation as its epilogue; its reordered input is
/// put in `keep` for the weight gradient.
pub(super) fn onednn_layer_forward<T: Real>(
    (shape, pass, links): (onednn::ConvShape, onednn::LayerPass, Links),
    (x, weight, bias): (&[T], onednn::Input, &[T]),
    act: Activation,
    keep: &Mutex<Option<onednn::Kept>>,
) -> Result<Vec<T>> {
    let epilogue = onednn::Epilogue {
        bias: as_f32(bias)?,
        act,
    };
    let links = (links.input, links.output);
    let (y, kept) = onednn::layer_forward(shape, pass, (as_f32(x)?, weight), epilogue, links)?;
    *keep.lock().expect("not poisoned") = kept;
    Ok(from_f32(y))
}

/// A layer's weight as a oneDNN operand: from its kept copies where the layer has them.
pub(super) fn onednn_weight<'a, T: Real>(
    weight: &'a [T],
    packed: &'a Option<Arc<onednn::PackedWeight>>,
) -> Result<onednn::Input<'a>> {
    let weight = as_f32(weight)?;
    Ok(match packed.as_deref() {
        Some(packed) => onednn::Input::Packed(weight, packed),
        None => onednn::Input::Plain(weight),
    })
}

/// A whole layer — gemm, im2col or col2im, bias and activation — as one graph node with a hand-written
/// backward. Compared with composing candle ops, this saves the graph's zero-fill + add for every
/// intermediate gradient (the column matrix is 4x the activation) and the intermediate tensors.
pub(super) struct FusedLayer<K> {
    pub(super) kernel: K,
    pub(super) act: Activation,
    pub(super) out_channels: usize,
}

impl<K: LayerKernel> FusedLayer<K> {
    /// `act(layer(x) + bias)` as one graph node.
    pub(super) fn apply(self, x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
        Node::apply(self, x, weight, bias)
    }
}

impl<K: LayerKernel> Fused for FusedLayer<K> {
    fn name(&self) -> &'static str {
        K::NAME
    }

    fn out_shape(&self) -> Shape {
        self.kernel.out_shape()
    }

    fn forward<T: Real>(&self, x: &[T], weight: &[T], bias: &[T]) -> Result<Vec<T>> {
        self.kernel.forward(x, weight, bias, self.act)
    }

    fn gradients<T: Real>(
        &self,
        (x, w): (&[T], &[T]),
        (y, grad): (&[T], &[T]),
        need_x: bool,
    ) -> Result<Gradients<T>> {
        let kept = self.kernel.take_kept_input();
        let kept = kept.as_ref();
        let links = self.kernel.links();
        let staged = match self.kernel.staged() {
            Some(conv) => {
                staged_backward(conv, (x, kept, w), (grad, y, self.act), (need_x, links))?
            }
            None => None,
        };
        match staged {
            Some(gradients) => Ok(gradients),
            None => self.unlinked_backward((x, kept, w), (grad, y), need_x),
        }
    }
}

impl<K: LayerKernel> FusedLayer<K> {
    /// The gradients on the kernel's own backward passes, from channel-major maps: the layer's
    /// linked input and its output gradient (before the activation, taken in the layout the output
    /// lies in) made channel-major first, the input gradient laid out as the input is.
    fn unlinked_backward<T: Real>(
        &self,
        (x, kept, weight): (&[T], Option<&onednn::Kept>, &[T]),
        (grad, y): (&[T], &[T]),
        need_x: bool,
    ) -> Result<Gradients<T>> {
        let links = self.kernel.links();
        let x_plain = match links.input {
            Some(_) if self.kernel.reads_linked_input()? => None,
            Some(link) => Some(match self.kernel.take_plain_input() {
                Some(plain) => from_f32(plain),
                None => from_f32(onednn::unlink(link, as_f32(x)?)?),
            }),
            None => None,
        };
        let x = x_plain.as_deref().unwrap_or(x);
        // A kept copy is of the plain input only.
        let kept = kept.filter(|_| links.input.is_none());
        let (gy, gb) = match links.output {
            Some(link) => {
                let (gy, gb) = onednn::linked_gradient(link, as_f32(grad)?, as_f32(y)?, self.act)?;
                let gy = match self.kernel.gradient_link(need_x) {
                    Some(_) => gy,
                    None => onednn::unlink(link, &gy)?,
                };
                (from_f32(gy), from_f32(gb))
            }
            None => act_backward(grad, y, self.out_channels, self.act),
        };
        let (gx, gw) = self
            .kernel
            .backward((x, kept), weight, &gy, (need_x, links.input))?;
        Ok((gx, gw, gb))
    }
}

/// The f32 slice behind a `T` slice, for the oneDNN paths (they take f32 operands).
pub(super) fn as_f32<T: Real>(x: &[T]) -> Result<&[f32]> {
    if T::DTYPE != DType::F32 {
        candle_core::bail!(
            "the oneDNN precisions run on f32 tensors, not {:?}",
            T::DTYPE
        );
    }
    // SAFETY: T is f32 (its dtype says so), so the slice is one of f32s.
    Ok(unsafe { std::slice::from_raw_parts(x.as_ptr().cast(), x.len()) })
}

/// The `T` slice behind an f32 slice: the other way of [`as_f32`].
pub(super) fn as_real<T: Real>(x: &[f32]) -> Result<&[T]> {
    if T::DTYPE != DType::F32 {
        candle_core::bail!("oneDNN's f32 results read as {:?}", T::DTYPE);
    }
    // SAFETY: T is f32 (its dtype says so).
    Ok(unsafe { std::slice::from_raw_parts(x.as_ptr().cast(), x.len()) })
}

/// `v` as `T`s; `T` is f32 wherever oneDNN ran ([`as_f32`] checked it), and then `v` itself.
pub(super) fn from_f32<T: Real>(v: Vec<f32>) -> Vec<T> {
    if T::DTYPE == DType::F32 {
        let mut v = std::mem::ManuallyDrop::new(v);
        // SAFETY: T is f32 (its dtype says so): the same allocation, length and capacity.
        return unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity()) };
    }
    v.into_iter().map(|x| T::from_f64(x as f64)).collect()
}

/// A channel-major input gradient `gx` from a pass of cknet's own, laid out as `out` says.
fn laid_out<T: Real>(gx: Vec<T>, out: Option<onednn::Link>) -> Result<Vec<T>> {
    match out {
        Some(link) => Ok(from_f32(onednn::relink(link, as_f32(&gx)?)?)),
        None => Ok(gx),
    }
}

/// Whether a oneDNN convolution has an image of at most two channels: oneDNN runs its weight
/// gradient, and the backward-data pass of the decoder's last layer, at a fraction of the rate of
/// the other passes in both precisions, so those passes take the built-in f32 gemm, which does them
/// faster (docs/NOTES.md, "Kernel choices").
pub(super) fn few_image_channels(shape: &onednn::ConvShape) -> bool {
    shape.ic <= 2
}

/// Convolution: `y [OC, N·OH·OW] = W [OC, C·K·K] · im2col(x)`.
pub(super) struct ConvKernel {
    pub(super) unfold: Unfold,
    pub(super) out_channels: usize,
    pub(super) precision: Precision,
    pub(super) packed: Option<Arc<onednn::PackedWeight>>,
    /// The column matrix of the f32 forward pass, kept for the weight gradient.
    pub(super) cols: Mutex<Option<CpuStorage>>,
    /// The input as oneDNN's forward pass reordered it, kept for the weight gradient.
    pub(super) kept: Mutex<Option<onednn::Kept>>,
    pub(super) links: Links,
}

impl ConvKernel {
    /// This layer as oneDNN's convolution, in the oneDNN precisions.
    pub(super) fn onednn_shape(&self) -> Option<onednn::ConvShape> {
        let compute = self.precision.onednn()?;
        Some(self.unfold.conv_shape(self.out_channels, compute))
    }

    /// The layer of a one- or two-channel image as the frame layer it is the adjoint of (the
    /// transposed layer from this output back to the image): its weight gradient, with this
    /// layer's output gradient lying as [`LayerKernel::gradient_link`] says (linked only where
    /// [`FrameLayer`] runs the layer), where [`FrameLayer`] runs it.
    fn adjoint_frame(&self, need_x: bool) -> Result<Option<FrameLayer>> {
        FrameLayer::reading(self.unfold, self.out_channels, self.gradient_link(need_x))
    }
}

impl LayerKernel for ConvKernel {
    const NAME: &'static str = "cknet-conv2d";

    fn out_shape(&self) -> Shape {
        let u = &self.unfold;
        (self.out_channels, u.n, u.oh, u.ow).into()
    }

    fn forward<T: Real>(
        &self,
        x: &[T],
        weight: &[T],
        bias: &[T],
        act: Activation,
    ) -> Result<Vec<T>> {
        if let Some(shape) = self.onednn_shape() {
            let weight = onednn_weight(weight, &self.packed)?;
            let pass = (shape, onednn::LayerPass::Forward, self.links);
            return onednn_layer_forward(pass, (x, weight, bias), act, &self.kept);
        }
        if self.links != Links::default() {
            candle_core::bail!("{}: a linked map on the built-in pass", Self::NAME);
        }
        let cols = self.unfold.im2col(x);
        let (rows, pixels) = self.unfold.cols_shape();
        let mut y = gemm(
            Operand::row_major(weight, rows),
            Operand::row_major(&cols, pixels),
            (self.out_channels, pixels, rows),
        );
        // The image's layer takes its weight gradient on the frame kernel, without the columns.
        if !FrameLayer::runs(&self.unfold) {
            *self.cols.lock().expect("not poisoned") = Some(T::to_cpu_storage_owned(cols));
        }
        bias_act_in_place(&mut y, bias, act);
        Ok(y)
    }

    fn staged(&self) -> Option<(onednn::ConvShape, onednn::Role)> {
        let shape = self.onednn_shape().filter(|s| !few_image_channels(s))?;
        Some((shape, onednn::Role::Output))
    }

    fn links(&self) -> Links {
        self.links
    }

    fn set_links(&mut self, links: Links) {
        self.links = links;
    }

    fn take_kept_input(&self) -> Option<onednn::Kept> {
        self.kept.lock().expect("not poisoned").take()
    }

    /// Linked only for the weight gradient alone of an image's layer (the input gradient's
    /// passes read it channel-major).
    fn gradient_link(&self, need_x: bool) -> Option<onednn::Link> {
        let image = FrameLayer::runs(&self.unfold);
        self.links.output.filter(|_| image && !need_x)
    }

    fn backward<T: Real>(
        &self,
        (x, kept): (&[T], Option<&onednn::Kept>),
        weight: &[T],
        gy: &[T],
        (need_x, gx_out): (bool, Option<onednn::Link>),
    ) -> Result<(Option<Vec<T>>, Vec<T>)> {
        let shape = self.onednn_shape();
        let (rows, pixels) = self.unfold.cols_shape();
        let gw = match shape.filter(|s| !few_image_channels(s)) {
            Some(shape) => from_f32(onednn::conv_backward_weights(
                shape,
                onednn_input(x, kept)?,
                onednn::Input::Plain(as_f32(gy)?),
            )?),
            None => match self.adjoint_frame(need_x)? {
                // The image's layer: the frame layer's weight gradient with the roles swapped.
                Some(frame) => frame.weight_gradient(gy, x),
                None => {
                    let cached = self.cols.lock().expect("not poisoned").take();
                    let cols = match cached {
                        Some(storage) => T::cpu_storage_data(storage)?,
                        None => self.unfold.im2col(x),
                    };
                    gemm_nt(gy, &cols, (self.out_channels, rows, pixels))
                }
            },
        };
        let gx = match (need_x, shape) {
            (false, _) => None,
            (true, Some(shape)) => Some(from_f32(onednn::conv_backward_data(
                shape,
                onednn::Input::Plain(as_f32(gy)?),
                onednn::Input::Plain(as_f32(weight)?),
                (None, gx_out),
            )?)),
            (true, None) => {
                let gcols = gemm(
                    Operand::transposed(weight, rows),
                    Operand::row_major(gy, pixels),
                    (rows, pixels, self.out_channels),
                );
                Some(laid_out(self.unfold.col2im(&gcols), gx_out)?)
            }
        };
        Ok((gx, gw))
    }
}

/// Transposed convolution: `y = col2im(Wᵀ [OC·K·K, IC] · x [IC, N·H·W])`; here `unfold` describes the
/// output as the image and the input pixels as the column positions.
pub(super) struct ConvTransposeKernel {
    pub(super) unfold: Unfold,
    pub(super) in_channels: usize,
    pub(super) precision: Precision,
    pub(super) packed: Option<Arc<onednn::PackedWeight>>,
    /// The input as oneDNN's backward-data pass reordered it, kept for the weight gradient.
    pub(super) kept: Mutex<Option<onednn::Kept>>,
    /// A linked input made channel-major for the built-in forward pass (a frame's layer), kept
    /// for the weight gradient.
    pub(super) plain_input: Mutex<Option<Vec<f32>>>,
    pub(super) links: Links,
}

impl ConvTransposeKernel {
    /// The convolution whose adjoint this layer is, as oneDNN's (in the oneDNN precisions): from
    /// the output (the unfold's image) to the input (its column positions).
    pub(super) fn onednn_shape(&self) -> Option<onednn::ConvShape> {
        let compute = self.precision.onednn()?;
        Some(self.unfold.conv_shape(self.in_channels, compute))
    }

    /// This layer as a frame layer on its input as it lies, where [`FrameLayer`] runs it.
    fn frame(&self) -> Result<Option<FrameLayer>> {
        FrameLayer::reading(self.unfold, self.in_channels, self.links.input)
    }
}

impl LayerKernel for ConvTransposeKernel {
    const NAME: &'static str = "cknet-conv-transpose2d";

    fn out_shape(&self) -> Shape {
        let u = &self.unfold;
        (u.c, u.n, u.h, u.w).into()
    }

    fn forward<T: Real>(
        &self,
        x: &[T],
        weight: &[T],
        bias: &[T],
        act: Activation,
    ) -> Result<Vec<T>> {
        if let Some(shape) = self.onednn_shape().filter(|s| !few_image_channels(s)) {
            let weight = onednn_weight(weight, &self.packed)?;
            let pass = (shape, onednn::LayerPass::BackwardData, self.links);
            return onednn_layer_forward(pass, (x, weight, bias), act, &self.kept);
        }
        if self.links.output.is_some() {
            candle_core::bail!("{}: a linked output from the built-in pass", Self::NAME);
        }
        if let Some(frame) = self.frame()? {
            let mut y = frame.forward(x, weight);
            bias_act_in_place(&mut y, bias, act);
            return Ok(y);
        }
        let plain = match self.links.input {
            Some(link) => Some(onednn::unlink(link, as_f32(x)?)?),
            None => None,
        };
        let x = match &plain {
            Some(plain) => as_real(plain)?,
            None => x,
        };
        let (rows, pixels) = self.unfold.cols_shape();
        let cols = gemm(
            Operand::transposed(weight, rows),
            Operand::row_major(x, pixels),
            (rows, pixels, self.in_channels),
        );
        *self.plain_input.lock().expect("not poisoned") = plain;
        let mut y = self.unfold.col2im(&cols);
        bias_act_in_place(&mut y, bias, act);
        Ok(y)
    }

    fn staged(&self) -> Option<(onednn::ConvShape, onednn::Role)> {
        let shape = self.onednn_shape().filter(|s| !few_image_channels(s))?;
        Some((shape, onednn::Role::Image))
    }

    fn links(&self) -> Links {
        self.links
    }

    fn set_links(&mut self, links: Links) {
        self.links = links;
    }

    fn take_kept_input(&self) -> Option<onednn::Kept> {
        self.kept.lock().expect("not poisoned").take()
    }

    fn take_plain_input(&self) -> Option<Vec<f32>> {
        self.plain_input.lock().expect("not poisoned").take()
    }

    fn reads_linked_input(&self) -> Result<bool> {
        Ok(self.links.input.is_some() && self.frame()?.is_some())
    }

    fn backward<T: Real>(
        &self,
        (x, kept): (&[T], Option<&onednn::Kept>),
        weight: &[T],
        gy: &[T],
        (need_x, gx_out): (bool, Option<onednn::Link>),
    ) -> Result<(Option<Vec<T>>, Vec<T>)> {
        let shape = self.onednn_shape();
        let (rows, pixels) = self.unfold.cols_shape();
        // The image of the adjoint convolution is this layer's output, its output this input.
        // im2col(gy) at most once, for whichever built-in passes run.
        let unfolded = std::cell::OnceCell::new();
        let gcols = || unfolded.get_or_init(|| self.unfold.im2col(gy)).as_slice();
        let gw = match shape.filter(|s| !few_image_channels(s)) {
            Some(shape) => from_f32(onednn::conv_backward_weights(
                shape,
                onednn::Input::Plain(as_f32(gy)?),
                onednn_input(x, kept)?,
            )?),
            None => match self.frame()? {
                Some(frame) => frame.weight_gradient(x, gy),
                None => gemm_nt(x, gcols(), (self.in_channels, rows, pixels)),
            },
        };
        let gx = match (need_x, shape) {
            (false, _) => None,
            (true, Some(shape)) => Some(from_f32(onednn::conv_forward(
                shape,
                onednn::Input::Plain(as_f32(gy)?),
                onednn::Input::Plain(as_f32(weight)?),
                (None, gx_out),
            )?)),
            (true, None) => {
                let gx = gemm(
                    Operand::row_major(weight, rows),
                    Operand::row_major(gcols(), pixels),
                    (self.in_channels, pixels, rows),
                );
                Some(laid_out(gx, gx_out)?)
            }
        };
        Ok((gx, gw))
    }
}
