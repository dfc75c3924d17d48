//! Fused computations as candle graph nodes: one layer ([`super::kernels::FusedLayer`]) or a
//! chain of layers ([`FusedStack`]), each with a hand-written backward pass.
//!
//! candle's backward pass starts every gradient it stores as a zero tensor and adds the node's
//! gradient into it (`GradStore::or_insert`, then `add`), so a feature map between two layer nodes
//! has its gradient written three times. A stack hands each inner map's gradient from layer to
//! layer itself; candle sees only the stack's input, its output and the parameters.

use super::kernels::Gradients;
use crate::model::fused::Real;
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Result, Shape, Storage, Tensor};
use std::ops::Range;
use std::sync::Mutex;

/// What a fused node computes from its input `x`, weight and bias (contiguous slices), and its
/// hand-written backward pass.
pub(super) trait Fused: Send + Sync + 'static {
    fn name(&self) -> &'static str;
    fn out_shape(&self) -> Shape;
    fn forward<T: Real>(&self, x: &[T], weight: &[T], bias: &[T]) -> Result<Vec<T>>;
    /// The gradients of `x` (only when `need_x`), the weight and the bias, from the node's output
    /// `y` and the gradient `grad` of that output.
    fn gradients<T: Real>(
        &self,
        x_and_weight: (&[T], &[T]),
        y_and_grad: (&[T], &[T]),
        need_x: bool,
    ) -> Result<Gradients<T>>;
}

/// A [`Fused`] computation as candle's custom op on `(x, weight, bias)`.
pub(super) struct Node<F>(F);

impl<F: Fused> Node<F> {
    pub(super) fn apply(fused: F, x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
        x.contiguous()?
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, Self(fused))
    }

    fn fwd<T: Real>(
        &self,
        (x, w, b): (&CpuStorage, &CpuStorage, &CpuStorage),
        (lx, lw, lb): (&Layout, &Layout, &Layout),
    ) -> Result<CpuStorage> {
        let (x, w, b) = (cpu_slice::<T>(x, lx)?, cpu_slice(w, lw)?, cpu_slice(b, lb)?);
        Ok(T::to_cpu_storage_owned(self.0.forward(x, w, b)?))
    }

    fn bwd_t<T: Real>(
        &self,
        (x, w, b): (&Tensor, &Tensor, &Tensor),
        (y, grad): (&Tensor, &Tensor),
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (gs, gl) = grad.storage_and_layout();
        let (ys, yl) = y.storage_and_layout();
        let (grad, y) = (tensor_slice::<T>(&gs, gl)?, tensor_slice(&ys, yl)?);
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (xv, wv) = (tensor_slice::<T>(&xs, xl)?, tensor_slice(&ws, wl)?);
        let (gx, gw, gb) = self.0.gradients((xv, wv), (y, grad), x.track_op())?;
        let dev = &Device::Cpu;
        let gx = gx
            .map(|v| Tensor::from_vec(v, x.shape(), dev))
            .transpose()?;
        Ok((
            gx,
            Some(Tensor::from_vec(gw, w.shape(), dev)?),
            Some(Tensor::from_vec(gb, b.shape(), dev)?),
        ))
    }
}

impl<F: Fused> CustomOp3 for Node<F> {
    fn name(&self) -> &'static str {
        self.0.name()
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = match s1 {
            CpuStorage::F32(_) => self.fwd::<f32>((s1, s2, s3), (l1, l2, l3))?,
            CpuStorage::F64(_) => self.fwd::<f64>((s1, s2, s3), (l1, l2, l3))?,
            other => candle_core::bail!("{}: unsupported dtype {:?}", self.name(), other.dtype()),
        };
        Ok((out, self.0.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        match y.dtype() {
            DType::F32 => self.bwd_t::<f32>((x, w, b), (y, grad)),
            DType::F64 => self.bwd_t::<f64>((x, w, b), (y, grad)),
            other => candle_core::bail!("{}: unsupported dtype {other:?}", self.name()),
        }
    }
}

fn cpu_slice<'a, T: Real>(storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&T::cpu_storage_as_slice(storage)?[start..end]),
        None => candle_core::bail!("fused conv layers need contiguous operands"),
    }
}

/// The CPU slice behind a contiguous tensor (held by the read guard `storage`).
fn tensor_slice<'a, T: Real>(storage: &'a Storage, layout: &Layout) -> Result<&'a [T]> {
    match storage {
        Storage::Cpu(cpu) => cpu_slice(cpu, layout),
        _ => candle_core::bail!("fused conv layers run on the CPU only"),
    }
}

/// Layers one after the other as one node, on `(x, every weight flattened and concatenated,
/// every bias concatenated)`. Each layer's input and output links must already say how the maps
/// between them lie.
pub(super) struct FusedStack<L> {
    layers: Vec<L>,
    /// Each layer's weight and bias lengths, in the order they are concatenated.
    lens: Vec<(usize, usize)>,
    /// Every layer's output but the last, kept from the forward pass for the backward one (their
    /// values lie as the links between the layers say).
    maps: Mutex<Vec<CpuStorage>>,
}

impl<L: Fused> FusedStack<L> {
    /// `layers` on `x`, each with its `(weight, bias)` from `params`.
    pub(super) fn apply(
        layers: Vec<L>,
        x: &Tensor,
        params: &[(&Tensor, &Tensor)],
    ) -> Result<Tensor> {
        if layers.len() != params.len() || layers.is_empty() {
            candle_core::bail!(
                "a stack of {} layers given {} weights",
                layers.len(),
                params.len()
            );
        }
        let lens = params
            .iter()
            .map(|(w, b)| (w.elem_count(), b.elem_count()))
            .collect();
        let flat = |parts: Vec<&Tensor>| -> Result<Tensor> {
            let parts = parts.iter().map(|t| t.flatten_all());
            Tensor::cat(&parts.collect::<Result<Vec<_>>>()?, 0)
        };
        let weights = flat(params.iter().map(|p| p.0).collect())?;
        let biases = flat(params.iter().map(|p| p.1).collect())?;
        let stack = Self {
            layers,
            lens,
            maps: Mutex::new(Vec::new()),
        };
        Node::apply(stack, x, &weights, &biases)
    }

    /// Where layer `i`'s weight and bias lie in the concatenated ones.
    fn ranges(&self, i: usize) -> (Range<usize>, Range<usize>) {
        let before = &self.lens[..i];
        let (w0, b0) = before
            .iter()
            .fold((0, 0), |(w, b), &(lw, lb)| (w + lw, b + lb));
        let (lw, lb) = self.lens[i];
        (w0..w0 + lw, b0..b0 + lb)
    }
}

impl<L: Fused> Fused for FusedStack<L> {
    fn name(&self) -> &'static str {
        "cknet-conv-stack"
    }

    fn out_shape(&self) -> Shape {
        self.layers.last().expect("a stack has layers").out_shape()
    }

    fn forward<T: Real>(&self, x: &[T], weight: &[T], bias: &[T]) -> Result<Vec<T>> {
        let mut maps: Vec<CpuStorage> = Vec::with_capacity(self.layers.len());
        let mut output = Vec::new();
        for (i, layer) in self.layers.iter().enumerate() {
            let (w, b) = self.ranges(i);
            let (w, b) = (&weight[w], &bias[b]);
            let input = match maps.last() {
                Some(map) => T::cpu_storage_as_slice(map)?,
                None => x,
            };
            output = layer.forward(input, w, b)?;
            if i + 1 < self.layers.len() {
                maps.push(T::to_cpu_storage_owned(std::mem::take(&mut output)));
            }
        }
        *self.maps.lock().expect("not poisoned") = maps;
        Ok(output)
    }

    fn gradients<T: Real>(
        &self,
        (x, weight): (&[T], &[T]),
        (y, grad): (&[T], &[T]),
        need_x: bool,
    ) -> Result<Gradients<T>> {
        let maps = self.maps.lock().expect("not poisoned");
        let maps = maps
            .iter()
            .map(T::cpu_storage_as_slice)
            .collect::<Result<Vec<&[T]>>>()?;
        let count = self.layers.len();
        let (mut gws, mut gbs) = (Vec::with_capacity(count), Vec::with_capacity(count));
        // The gradient of the current layer's output: the stack's, then each inner map's.
        let mut upstream: Option<Vec<T>> = None;
        for (i, layer) in self.layers.iter().enumerate().rev() {
            let input = if i == 0 { x } else { maps[i - 1] };
            let output = maps.get(i).copied().unwrap_or(y);
            let g = upstream.as_deref().unwrap_or(grad);
            let w = &weight[self.ranges(i).0];
            let (gx, gw, gb) = layer.gradients((input, w), (output, g), i > 0 || need_x)?;
            gws.push(gw);
            gbs.push(gb);
            if gx.is_none() && i > 0 {
                candle_core::bail!("{}: layer {i} gave no input gradient", self.name());
            }
            upstream = gx;
        }
        let concat = |parts: Vec<Vec<T>>| parts.into_iter().rev().flatten().collect();
        Ok((upstream, concat(gws), concat(gbs)))
    }
}
