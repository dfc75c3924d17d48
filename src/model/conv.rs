//! Convolution and transposed convolution for the CPU whose forward and backward passes are gemms.
//!
//! candle's CPU `conv_transpose2d` is a plain loop and its `conv2d` backward uses it, which made a
//! training step ~7x slower than PyTorch's. Here each layer — im2col or col2im, one gemm over the whole
//! batch, bias and activation — is a single custom op with a hand-written backward (two gemms and the
//! adjoint unfold), so candle's graph holds one node per layer instead of five, without their
//! intermediate tensors and the zero-fill + add with which candle accumulates every gradient.
//! Activations are kept channel-major, `[C, N, H, W]`, so that the im2col matrix is `[C·K·K, N·OH·OW]`.
//! The gemms are cut across threads here rather than by the gemm crate (see [`gemm`]).
//! In the `f32-onednn` and `bf16` [`Precision`]s the same layers call oneDNN's convolutions instead
//! (see [`onednn`]); bias, activation and their gradients stay here.
//! On other devices (a `cuda` build) the layers call candle's own kernels.

use super::fused::{act_backward, bias_act, bias_act_in_place, for_each_chunk, Activation, Real};
use super::onednn;
use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Result, Shape, Storage, Tensor};
use candle_nn::{Init, VarBuilder};
use std::sync::{Arc, Mutex};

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

/// The arithmetic of the convolution layers on the CPU.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Precision {
    /// f32 operands and sums, cknet's own im2col + gemm (the gemm crate): needs no library.
    #[default]
    #[serde(rename = "f32")]
    F32,
    /// f32 operands and sums on oneDNN's convolutions (its AVX-512 / AVX2 JIT kernels), but for
    /// the passes with a one- or two-channel image, which the built-in gemm does faster: the same
    /// arithmetic as `F32` up to the order of the sums, faster. Needs `libdnnl.so.2`.
    #[serde(rename = "f32-onednn")]
    F32Onednn,
    /// oneDNN's convolutions on operands rounded to bf16, sums in f32 (AVX512-BF16 or AMX-BF16
    /// where the CPU has them), but for the weight gradients on a CPU without AMX, which are f32
    /// ([`onednn::Compute::weight_gradient`]), and the passes with a one- or two-channel image,
    /// which take the built-in f32 gemm; weights, activations and gradients stay f32 between the
    /// layers. Needs `libdnnl.so.2`.
    #[serde(rename = "bf16")]
    Bf16,
}

impl Precision {
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F32Onednn, Precision::Bf16];

    /// Whether this precision can run here: the oneDNN ones say why not (the library is missing, or
    /// the CPU has no such convolutions: bf16 on a CPU without AVX-512).
    pub fn check_available(self) -> Result<()> {
        match self.onednn() {
            None => Ok(()),
            Some(compute) => onednn::supports(compute),
        }
    }

    /// The oneDNN precisions that run on this machine, for tests that compare them with f32: each
    /// one that cannot run is skipped with a notice naming `test`, unless the library itself is
    /// missing while `CKNET_REQUIRE_ONEDNN` is set (CI sets it where it installed the library): then
    /// this panics. A CPU without bf16 convolutions (no AVX-512) skips bf16 either way.
    #[doc(hidden)]
    pub fn onednn_ones_here(test: &str) -> Vec<Precision> {
        let required = std::env::var_os("CKNET_REQUIRE_ONEDNN").is_some();
        if let Err(e) = onednn::available() {
            assert!(!required, "{test}: CKNET_REQUIRE_ONEDNN is set but {e}");
            eprintln!("{test}: the oneDNN precisions skipped, {e}");
            return Vec::new();
        }
        let runs = |p: &Precision| match p.check_available() {
            Ok(()) => true,
            Err(e) => {
                eprintln!("{test}: {p} skipped, {e}");
                false
            }
        };
        Precision::ALL
            .into_iter()
            .filter(|p| p.onednn().is_some())
            .filter(runs)
            .collect()
    }

    /// The operand type of oneDNN's convolutions, or None for the built-in gemm path.
    fn onednn(self) -> Option<onednn::Compute> {
        match self {
            Precision::F32 => None,
            Precision::F32Onednn => Some(onednn::Compute::F32),
            Precision::Bf16 => Some(onednn::Compute::Bf16),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F32Onednn => "f32-onednn",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown precision {s:?}: f32, f32-onednn or bf16"))
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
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
            };
            return FusedLayer::apply(kernel, act, oc, x, &self.weight, &self.bias);
        }
        let nchw = x.transpose(0, 1)?.contiguous()?;
        let y = nchw.conv2d(&self.weight, g.padding, g.stride, 1, 1)?;
        bias_act(&y.transpose(0, 1)?.contiguous()?, &self.bias, act)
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
    /// The convolution from this image to `out_channels` channels at the column positions.
    fn conv_shape(&self, out_channels: usize, compute: onednn::Compute) -> onednn::ConvShape {
        onednn::ConvShape {
            n: self.n,
            ic: self.c,
            oc: out_channels,
            h: self.h,
            w: self.w,
            oh: self.oh,
            ow: self.ow,
            kernel: self.g.kernel,
            stride: self.g.stride,
            padding: self.g.padding,
            compute,
        }
    }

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

    /// The output indices `o < outs` whose tap `t` lands inside the image (`0 ≤ s·o + t - p < size`),
    /// and the image index of the first one, so that the inner loops run without bounds tests.
    #[inline]
    fn inside(&self, t: usize, size: usize, outs: usize) -> (std::ops::Range<usize>, usize) {
        let (s, p) = (self.g.stride, self.g.padding);
        let lo = p.saturating_sub(t).div_ceil(s);
        let hi = match (size + p).checked_sub(t + 1) {
            Some(last) => (last / s + 1).min(outs),
            None => 0,
        };
        let lo = lo.min(hi);
        (lo..hi, (lo * s + t).saturating_sub(p).min(size))
    }

    fn im2col<T: Copy + Default + Send + Sync>(&self, x: &[T]) -> Vec<T> {
        use std::mem::MaybeUninit;
        let (k, s) = (self.g.kernel, self.g.stride);
        let (rows, cols) = self.cols_shape();
        // Every element is written below (taps inside the image get the pixel, taps in the padding
        // get zero), so the matrix, 4x the image, is not zero-filled first.
        let mut out = Vec::<T>::with_capacity(rows * cols);
        let zero =
            |dst: &mut [MaybeUninit<T>]| dst.iter_mut().for_each(|d| _ = d.write(T::default()));
        for_each_chunk(
            &mut out.spare_capacity_mut()[..rows * cols],
            cols,
            |r, row| {
                let (c, kh, kw) = (r / (k * k), (r / k) % k, r % k);
                let (range, first) = self.inside(kw, self.w, self.ow);
                for n in 0..self.n {
                    let plane = &x[(c * self.n + n) * self.h * self.w..][..self.h * self.w];
                    let dst = &mut row[n * self.oh * self.ow..][..self.oh * self.ow];
                    for (oh, dst) in dst.chunks_exact_mut(self.ow).enumerate() {
                        let Some(ih) = self.source(oh, kh, self.h) else {
                            zero(dst);
                            continue;
                        };
                        zero(&mut dst[..range.start]);
                        zero(&mut dst[range.end..]);
                        let src = &plane[ih * self.w + first..][..self.w - first];
                        gather_strided(&mut dst[range.clone()], src, s);
                    }
                }
            },
        );
        // SAFETY: the loop above wrote every one of the rows·cols elements.
        unsafe { out.set_len(rows * cols) };
        out
    }

    fn col2im<T: Copy + Default + Send + Sync + std::ops::AddAssign>(&self, cols: &[T]) -> Vec<T> {
        let (k, s) = (self.g.kernel, self.g.stride);
        let ncols = self.cols_shape().1;
        let mut out = vec![T::default(); self.c * self.n * self.h * self.w];
        // Each (c, n) image plane is written by one task.
        for_each_chunk(&mut out, self.h * self.w, |cn, plane| {
            let (c, n) = (cn / self.n, cn % self.n);
            for kh in 0..k {
                for kw in 0..k {
                    let (range, first) = self.inside(kw, self.w, self.ow);
                    let row = &cols[(c * k * k + kh * k + kw) * ncols + n * self.oh * self.ow..]
                        [..self.oh * self.ow];
                    for oh in 0..self.oh {
                        let Some(ih) = self.source(oh, kh, self.h) else {
                            continue;
                        };
                        let dst = &mut plane[ih * self.w + first..][..self.w - first];
                        scatter_add_strided(dst, &row[oh * self.ow..][range.clone()], s);
                    }
                }
            }
        });
        out
    }
}

/// `dst[j] = src[s·j]` for every `j` (`src` holds at least `s·(dst.len() - 1) + 1` elements): every
/// s-th pixel of an image row into a column-matrix row. Stride 2, every CKNet layer's, reads
/// fixed-size pairs, a loop the compiler unrolls with no chunk length to test per pixel (im2col
/// fell from 13.8 % to 11.8 % of a built-in f32 32×32 training step's `perf` samples); other strides
/// take the first element of each s-chunk (chunks, not step_by, whose per-element arithmetic
/// showed in perf).
#[inline]
fn gather_strided<T: Copy>(dst: &mut [std::mem::MaybeUninit<T>], src: &[T], s: usize) {
    if s == 2 {
        let (pairs, rest) = src.as_chunks::<2>();
        let whole = pairs.len().min(dst.len());
        for (d, pair) in dst[..whole].iter_mut().zip(pairs) {
            d.write(pair[0]);
        }
        if let Some(last) = dst.get_mut(whole) {
            last.write(rest[0]);
        }
        return;
    }
    for (d, v) in dst.iter_mut().zip(src.chunks(s)) {
        d.write(v[0]);
    }
}

/// `dst[s·j] += src[j]` for every `j` (`dst` holds at least `s·(src.len() - 1) + 1` elements): the
/// adjoint of [`gather_strided`], one column-matrix row added into an image row.
#[inline]
fn scatter_add_strided<T: Copy + std::ops::AddAssign>(dst: &mut [T], src: &[T], s: usize) {
    if s == 2 {
        let (pairs, rest) = dst.as_chunks_mut::<2>();
        let whole = pairs.len().min(src.len());
        for (pair, &v) in pairs.iter_mut().zip(&src[..whole]) {
            pair[0] += v;
        }
        if let Some(&v) = src.get(whole) {
            rest[0] += v;
        }
        return;
    }
    for (d, &v) in dst.chunks_mut(s).zip(src) {
        d[0] += v;
    }
}

/// A gemm operand: a matrix read from `data` through a row and a column stride.
#[derive(Clone, Copy)]
struct Operand<'a, T> {
    data: &'a [T],
    row_stride: usize,
    col_stride: usize,
}

impl<'a, T> Operand<'a, T> {
    /// The `[rows, cols]` matrix stored row-major in `data`.
    fn row_major(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of the `[cols, rows]` matrix stored row-major in `data`: no copy, only strides.
    fn transposed(data: &'a [T], rows: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: rows,
        }
    }

    /// This matrix without its first `from` columns (the inner dimension of a left operand).
    fn skip_cols(self, from: usize) -> Self {
        Self {
            data: &self.data[(from * self.col_stride).min(self.data.len())..],
            ..self
        }
    }

    /// This matrix without its first `from` rows (the inner dimension of a right operand).
    fn skip_rows(self, from: usize) -> Self {
        Self {
            data: &self.data[(from * self.row_stride).min(self.data.len())..],
            ..self
        }
    }

    /// Whether a `[rows, cols]` matrix read through the strides stays inside `data`.
    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0
            || cols == 0
            || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
    }
}

/// `a [m, k] · b [k, n]` as a new row-major `[m, n]` matrix, on all of candle's threads.
///
/// gemm's own threading splits these shapes poorly (measured: 60-90 GFLOP/s on 2 cores where one
/// thread alone reaches ~100), so the work is cut here, one slice per thread, each a single-threaded
/// gemm: a weight gradient (small output, inner dimension = every pixel of the batch) is cut along
/// the inner dimension and the partial products summed; a layer's output (few channels, many pixels)
/// is cut into column blocks.
fn gemm<T: Real>(a: Operand<T>, b: Operand<T>, (m, n, k): (usize, usize, usize)) -> Vec<T> {
    use rayon::prelude::*;
    let threads = candle_core::utils::get_num_threads();
    let slices = |len: usize| {
        let slice = len.div_ceil(threads);
        (0..threads).map(move |i| (i * slice, ((i + 1) * slice).min(len)))
    };
    if threads > 1 && k >= 8192 && m * n <= 1 << 17 {
        let partials: Vec<Vec<T>> = slices(k)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|(from, to)| {
                let mut part = Vec::with_capacity(m * n);
                // SAFETY: `part` has room for the m·n elements gemm_into writes.
                unsafe {
                    gemm_into(
                        part.as_mut_ptr(),
                        n,
                        a.skip_cols(from),
                        b.skip_rows(from),
                        (m, n, to.saturating_sub(from)),
                    );
                    part.set_len(m * n);
                }
                part
            })
            .collect();
        let mut partials = partials.into_iter();
        let mut sum = partials.next().expect("threads > 1");
        for part in partials {
            sum.iter_mut().zip(&part).for_each(|(s, &p)| *s += p);
        }
        return sum;
    }
    let mut dst = Vec::<T>::with_capacity(m * n);
    let blocks: Vec<(usize, usize)> = if threads > 1 && n >= 1024 * threads {
        slices(n).collect()
    } else {
        vec![(0, n)]
    };
    /// The output pointer, shared by the tasks that write disjoint column blocks.
    struct Dst<T>(*mut T);
    // SAFETY: each task writes only its own column block.
    unsafe impl<T> Sync for Dst<T> {}
    impl<T> Dst<T> {
        fn at(&self, col: usize) -> *mut T {
            self.0.wrapping_add(col)
        }
    }
    if let [(0, to)] = blocks[..] {
        // One block runs here: handing it to rayon from a thread outside its pool (the daemon's
        // compute threads, the trainer's) costs a round trip between threads per layer.
        // SAFETY: `dst` has room for the m·n elements gemm_into writes.
        unsafe {
            gemm_into(dst.as_mut_ptr(), n, a, b, (m, to, k));
            dst.set_len(m * n);
        }
        return dst;
    }
    let out = Dst(dst.as_mut_ptr());
    blocks.par_iter().for_each(|&(from, to)| {
        // SAFETY: `out` has room for m·n elements; this block writes columns from..to of each row.
        unsafe { gemm_into(out.at(from), n, a, b.skip_cols(from), (m, to - from, k)) }
    });
    // SAFETY: the blocks cover every column of every row.
    unsafe { dst.set_len(m * n) };
    dst
}

/// Single-threaded `dst = a [m, k] · b [k, n]` into a row-major `dst` with row stride `dst_row_stride`;
/// `dst` is written, never read, so it need not be initialised (on a training step the zeroing was
/// most of the time spent in memset).
///
/// # Safety
/// `dst` must be valid for writes of `m` rows of `n` elements, `dst_row_stride` apart.
unsafe fn gemm_into<T: Real>(
    dst: *mut T,
    dst_row_stride: usize,
    a: Operand<T>,
    b: Operand<T>,
    (m, n, k): (usize, usize, usize),
) {
    assert!(a.covers(m, k) && b.covers(k, n));
    if k == 0 {
        for i in 0..m {
            std::slice::from_raw_parts_mut(dst.add(i * dst_row_stride), n).fill(T::zero());
        }
        return;
    }
    // SAFETY: `covers` bounds every index the strides reach by the operands' lengths; the caller
    // vouches for dst.
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_row_stride as isize,
        false,
        a.data.as_ptr(),
        a.col_stride as isize,
        a.row_stride as isize,
        b.data.as_ptr(),
        b.col_stride as isize,
        b.row_stride as isize,
        T::zero(),
        T::one(),
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// The CPU arithmetic of one layer, written once for f32 and f64. `forward` and `backward` see the
/// layer's three inputs (activation `x`, weight, bias) as contiguous slices.
trait LayerKernel: Send + Sync + 'static {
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
    /// From the gradient before the activation, `gy`, the gradients of `x` (only when `need_x`) and of
    /// the weight.
    fn backward<T: Real>(
        &self,
        x: &[T],
        weight: &[T],
        gy: &[T],
        need_x: bool,
    ) -> Result<(Option<Vec<T>>, Vec<T>)>;
    /// The layer's oneDNN convolution and the role its output gradient plays in it, where both
    /// backward passes run on oneDNN (and so can take the gradient staged, [`staged_backward`]).
    fn staged(&self) -> Option<(onednn::ConvShape, onednn::Role)>;
}

/// A layer's gradients: of its input (when asked for), its weight and its bias.
type Gradients<T> = (Option<Vec<T>>, Vec<T>, Vec<T>);

/// The gradients of `x` (only when `need_x`), the weight and the bias of a layer whose backward
/// passes run on oneDNN convolution `shape`, its output gradient in `role`, from `gradient`: the
/// gradient `grad` of the output `y = act(…)`, `(grad, y, act)`. `None` where oneDNN's layouts are
/// not channel-blocked ([`onednn::stage_gradient`]).
fn staged_backward<T: Real>(
    (shape, role): (onednn::ConvShape, onednn::Role),
    (x, weight): (&[T], &[T]),
    (grad, y, act): (&[T], &[T], Activation),
    need_x: bool,
) -> Result<Option<Gradients<T>>> {
    let Some(staged) = onednn::stage_gradient(shape, role, as_f32(grad)?, as_f32(y)?, act)? else {
        return Ok(None);
    };
    let (gy, x, weight) = (
        onednn::Input::Staged(&staged),
        onednn::Input::Plain(as_f32(x)?),
        onednn::Input::Plain(as_f32(weight)?),
    );
    // A convolution's output gradient is diff_dst to backward data and backward weights; a
    // transposed convolution's is the image of the convolution it is the adjoint of.
    let (gw, gx) = match role {
        onednn::Role::Output => (
            onednn::conv_backward_weights(shape, x, gy)?,
            need_x.then(|| onednn::conv_backward_data(shape, gy, weight, None)),
        ),
        onednn::Role::Image => (
            onednn::conv_backward_weights(shape, gy, x)?,
            need_x.then(|| onednn::conv_forward(shape, gy, weight, None)),
        ),
    };
    let gx = gx.transpose()?.map(from_f32);
    Ok(Some((gx, from_f32(gw), from_f32(staged.bias))))
}

/// A oneDNN pass that gives an image: [`onednn::conv_forward`] or [`onednn::conv_backward_data`].
type OnednnPass = fn(
    onednn::ConvShape,
    onednn::Input,
    onednn::Input,
    Option<onednn::Epilogue>,
) -> Result<Vec<f32>>;

/// A layer's output on oneDNN: `pass` (the convolution's forward pass, or for a transposed layer
/// its backward-data pass) with the bias and activation as its epilogue.
fn onednn_layer_forward<T: Real>(
    pass: OnednnPass,
    shape: onednn::ConvShape,
    (x, weight, bias): (&[T], onednn::Input, &[T]),
    act: Activation,
) -> Result<Vec<T>> {
    let epilogue = onednn::Epilogue {
        bias: as_f32(bias)?,
        act,
    };
    let x = onednn::Input::Plain(as_f32(x)?);
    Ok(from_f32(pass(shape, x, weight, Some(epilogue))?))
}

/// A layer's weight as a oneDNN operand: from its kept copies where the layer has them.
fn onednn_weight<'a, T: Real>(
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
struct FusedLayer<K> {
    kernel: K,
    act: Activation,
    out_channels: usize,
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

impl<K: LayerKernel> FusedLayer<K> {
    /// `act(layer(x) + bias)` as one graph node.
    fn apply(
        kernel: K,
        act: Activation,
        out_channels: usize,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
    ) -> Result<Tensor> {
        let layer = Self {
            kernel,
            act,
            out_channels,
        };
        x.contiguous()?
            .apply_op3(&weight.contiguous()?, &bias.contiguous()?, layer)
    }

    fn fwd<T: Real>(
        &self,
        (x, w, b): (&CpuStorage, &CpuStorage, &CpuStorage),
        (lx, lw, lb): (&Layout, &Layout, &Layout),
    ) -> Result<CpuStorage> {
        let (x, w, b) = (cpu_slice::<T>(x, lx)?, cpu_slice(w, lw)?, cpu_slice(b, lb)?);
        let y = self.kernel.forward(x, w, b, self.act)?;
        Ok(T::to_cpu_storage_owned(y))
    }

    fn bwd_t<T: Real>(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let (gs, gl) = grad.storage_and_layout();
        let (ys, yl) = y.storage_and_layout();
        let (grad, y) = (tensor_slice::<T>(&gs, gl)?, tensor_slice(&ys, yl)?);
        let (xs, xl) = x.storage_and_layout();
        let (ws, wl) = w.storage_and_layout();
        let (xv, wv) = (tensor_slice::<T>(&xs, xl)?, tensor_slice(&ws, wl)?);
        let need_x = x.track_op();
        let staged = match self.kernel.staged() {
            Some(conv) => staged_backward(conv, (xv, wv), (grad, y, self.act), need_x)?,
            None => None,
        };
        let (gx, gw, gb) = match staged {
            Some(gradients) => gradients,
            None => {
                let (gy, gb) = act_backward(grad, y, self.out_channels, self.act);
                let (gx, gw) = self.kernel.backward(xv, wv, &gy, need_x)?;
                (gx, gw, gb)
            }
        };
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

impl<K: LayerKernel> CustomOp3 for FusedLayer<K> {
    fn name(&self) -> &'static str {
        K::NAME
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
            other => candle_core::bail!("{}: unsupported dtype {:?}", K::NAME, other.dtype()),
        };
        Ok((out, self.kernel.out_shape()))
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
            DType::F32 => self.bwd_t::<f32>(x, w, b, y, grad),
            DType::F64 => self.bwd_t::<f64>(x, w, b, y, grad),
            other => candle_core::bail!("{}: unsupported dtype {other:?}", K::NAME),
        }
    }
}

/// The f32 slice behind a `T` slice, for the oneDNN paths (they take f32 operands).
fn as_f32<T: Real>(x: &[T]) -> Result<&[f32]> {
    if T::DTYPE != DType::F32 {
        candle_core::bail!(
            "the oneDNN precisions run on f32 tensors, not {:?}",
            T::DTYPE
        );
    }
    // SAFETY: T is f32 (its dtype says so), so the slice is one of f32s.
    Ok(unsafe { std::slice::from_raw_parts(x.as_ptr().cast(), x.len()) })
}

/// `v` as `T`s; `T` is f32 wherever oneDNN ran ([`as_f32`] checked it).
fn from_f32<T: Real>(v: Vec<f32>) -> Vec<T> {
    v.into_iter().map(|x| T::from_f64(x as f64)).collect()
}

/// Whether a oneDNN convolution has an image of at most two channels: its weight gradient, and
/// the backward-data pass of the decoder's last layer, ran at 6–12 GFLOP/s in f32 on an AVX2 EPYC
/// against 32–69 for the other passes (`ONEDNN_VERBOSE=1 cknet bench train --preset reference32
/// --precision f32-onednn`), and the latter at 17 GFLOP/s in bf16 on an AVX512-BF16 Zen 4, so
/// those passes take the built-in f32 gemm, which does them faster in both precisions (Zen 4,
/// `cknet bench predict --preset reference64 --precision bf16`: 36.5–41.7 ms against 40.3–45.7).
fn few_image_channels(shape: &onednn::ConvShape) -> bool {
    shape.ic <= 2
}

/// Convolution: `y [OC, N·OH·OW] = W [OC, C·K·K] · im2col(x)`.
struct ConvKernel {
    unfold: Unfold,
    out_channels: usize,
    precision: Precision,
    packed: Option<Arc<onednn::PackedWeight>>,
    /// The column matrix of the f32 forward pass, kept for the weight gradient.
    cols: Mutex<Option<CpuStorage>>,
}

impl ConvKernel {
    /// This layer as oneDNN's convolution, in the oneDNN precisions.
    fn onednn_shape(&self) -> Option<onednn::ConvShape> {
        let compute = self.precision.onednn()?;
        Some(self.unfold.conv_shape(self.out_channels, compute))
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
            return onednn_layer_forward(onednn::conv_forward, shape, (x, weight, bias), act);
        }
        let cols = self.unfold.im2col(x);
        let (rows, pixels) = self.unfold.cols_shape();
        let mut y = gemm(
            Operand::row_major(weight, rows),
            Operand::row_major(&cols, pixels),
            (self.out_channels, pixels, rows),
        );
        *self.cols.lock().expect("not poisoned") = Some(T::to_cpu_storage_owned(cols));
        bias_act_in_place(&mut y, bias, act);
        Ok(y)
    }

    fn staged(&self) -> Option<(onednn::ConvShape, onednn::Role)> {
        let shape = self.onednn_shape().filter(|s| !few_image_channels(s))?;
        Some((shape, onednn::Role::Output))
    }

    fn backward<T: Real>(
        &self,
        x: &[T],
        weight: &[T],
        gy: &[T],
        need_x: bool,
    ) -> Result<(Option<Vec<T>>, Vec<T>)> {
        let shape = self.onednn_shape();
        let (rows, pixels) = self.unfold.cols_shape();
        let gw = match shape.filter(|s| !few_image_channels(s)) {
            Some(shape) => from_f32(onednn::conv_backward_weights(
                shape,
                onednn::Input::Plain(as_f32(x)?),
                onednn::Input::Plain(as_f32(gy)?),
            )?),
            None => {
                let cached = self.cols.lock().expect("not poisoned").take();
                let cols = match cached {
                    Some(storage) => T::cpu_storage_data(storage)?,
                    None => self.unfold.im2col(x),
                };
                gemm(
                    Operand::row_major(gy, pixels),
                    Operand::transposed(&cols, pixels),
                    (self.out_channels, rows, pixels),
                )
            }
        };
        let gx = match (need_x, shape) {
            (false, _) => None,
            (true, Some(shape)) => Some(from_f32(onednn::conv_backward_data(
                shape,
                onednn::Input::Plain(as_f32(gy)?),
                onednn::Input::Plain(as_f32(weight)?),
                None,
            )?)),
            (true, None) => {
                let gcols = gemm(
                    Operand::transposed(weight, rows),
                    Operand::row_major(gy, pixels),
                    (rows, pixels, self.out_channels),
                );
                Some(self.unfold.col2im(&gcols))
            }
        };
        Ok((gx, gw))
    }
}

/// Transposed convolution: `y = col2im(Wᵀ [OC·K·K, IC] · x [IC, N·H·W])`; here `unfold` describes the
/// output as the image and the input pixels as the column positions.
struct ConvTransposeKernel {
    unfold: Unfold,
    in_channels: usize,
    precision: Precision,
    packed: Option<Arc<onednn::PackedWeight>>,
}

impl ConvTransposeKernel {
    /// The convolution whose adjoint this layer is, as oneDNN's (in the oneDNN precisions): from
    /// the output (the unfold's image) to the input (its column positions).
    fn onednn_shape(&self) -> Option<onednn::ConvShape> {
        let compute = self.precision.onednn()?;
        Some(self.unfold.conv_shape(self.in_channels, compute))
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
            return onednn_layer_forward(onednn::conv_backward_data, shape, (x, weight, bias), act);
        }
        let (rows, pixels) = self.unfold.cols_shape();
        let cols = gemm(
            Operand::transposed(weight, rows),
            Operand::row_major(x, pixels),
            (rows, pixels, self.in_channels),
        );
        let mut y = self.unfold.col2im(&cols);
        bias_act_in_place(&mut y, bias, act);
        Ok(y)
    }

    fn staged(&self) -> Option<(onednn::ConvShape, onednn::Role)> {
        let shape = self.onednn_shape().filter(|s| !few_image_channels(s))?;
        Some((shape, onednn::Role::Image))
    }

    fn backward<T: Real>(
        &self,
        x: &[T],
        weight: &[T],
        gy: &[T],
        need_x: bool,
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
                onednn::Input::Plain(as_f32(x)?),
            )?),
            None => gemm(
                Operand::row_major(x, pixels),
                Operand::transposed(gcols(), pixels),
                (self.in_channels, rows, pixels),
            ),
        };
        let gx = match (need_x, shape) {
            (false, _) => None,
            (true, Some(shape)) => Some(from_f32(onednn::conv_forward(
                shape,
                onednn::Input::Plain(as_f32(gy)?),
                onednn::Input::Plain(as_f32(weight)?),
                None,
            )?)),
            (true, None) => Some(gemm(
                Operand::row_major(weight, rows),
                Operand::row_major(gcols(), pixels),
                (self.in_channels, pixels, rows),
            )),
        };
        Ok((gx, gw))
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
        (out_h, out_w): (usize, usize),
        act: Activation,
    ) -> Result<Tensor> {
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
            };
            return FusedLayer::apply(kernel, act, oc, x, &self.weight, &self.bias);
        }
        let nchw = x.transpose(0, 1)?.contiguous()?;
        let y = nchw.conv_transpose2d(&self.weight, g.padding, out_h.max(out_w), g.stride, 1)?;
        let y = y.narrow(2, 0, oh)?.narrow(3, 0, ow)?;
        bias_act(&y.transpose(0, 1)?.contiguous()?, &self.bias, act)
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

    fn max_abs(t: &Tensor) -> f32 {
        let max = t.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        max.to_scalar::<f32>().unwrap()
    }

    fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
        max_abs(&(a - b).unwrap()) / max_abs(b).max(1e-12)
    }

    #[test]
    fn gemm_paths_equal_the_textbook_product() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        // Split along k, split into column blocks (both only with > 1 thread), and one plain gemm.
        for (m, n, k) in [(3, 5, 9000), (4, 5000, 7), (3, 4, 5)] {
            let a: Vec<f64> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f64> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            // The same matrices stored transposed.
            let at: Vec<f64> = (0..m * k).map(|i| a[(i % m) * k + i / m]).collect();
            let bt: Vec<f64> = (0..k * n).map(|i| b[(i % k) * n + i / k]).collect();
            let expected: Vec<f64> = (0..m * n)
                .map(|i| (0..k).map(|d| a[(i / n) * k + d] * b[d * n + i % n]).sum())
                .collect();
            for (lhs, rhs) in [
                (Operand::row_major(&a, k), Operand::row_major(&b, n)),
                (Operand::transposed(&at, m), Operand::transposed(&bt, k)),
            ] {
                let got = gemm(lhs, rhs, (m, n, k));
                let worst = got
                    .iter()
                    .zip(&expected)
                    .map(|(g, e)| (g - e).abs())
                    .fold(0.0, f64::max);
                assert!(worst < 1e-9, "({m}, {n}, {k}): {worst}");
            }
        }
    }

    /// A layer run in a precision.
    type LayerIn<'a> = &'a dyn Fn(&Tensor, Precision) -> Tensor;

    /// A layer's output and the gradients of a random functional of it with respect to x, the
    /// weight and the bias, in `precision`.
    fn output_and_gradients(
        forward: LayerIn,
        x: &Var,
        weight: &Var,
        bias: &Var,
        precision: Precision,
    ) -> Vec<Tensor> {
        let y = forward(x.as_tensor(), precision);
        let probe = gradient_probe(&y);
        let grads = (&y * &probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let mut out = vec![y];
        out.extend([x, weight, bias].map(|v| grads.get(v).unwrap().clone()));
        out
    }

    /// The random functional's weights on a layer's output.
    fn gradient_probe(y: &Tensor) -> Tensor {
        rand(y.dims(), 77)
    }

    /// The bias gradient of a channel-major output `[oc, n, h, w]` is a sum over n·h·w terms of
    /// either sign; its rounding error scales with the terms' magnitudes, not with the sum, which
    /// cancels (a one-channel output's bias gradient is one such sum). Their largest per-channel
    /// sum, `|probe ⊙ act'|` with `act'` taken from the exact output `y`.
    fn bias_gradient_terms(y: &Tensor, activation: Activation) -> f32 {
        let slope = match activation {
            Activation::Identity => y.ones_like().unwrap(),
            Activation::Sigmoid => (y * (1.0 - y).unwrap()).unwrap(),
            other => panic!("no slope for {other:?} here"),
        };
        let terms = (gradient_probe(y) * slope).unwrap().abs().unwrap();
        let per_channel = terms.flatten_from(1).unwrap().sum(1).unwrap();
        max_abs(&per_channel)
    }

    #[test]
    fn onednn_layers_agree_with_f32_within_their_rounding() {
        let here =
            Precision::onednn_ones_here("onednn_layers_agree_with_f32_within_their_rounding");
        let g = ConvGeometry::HALVING;
        // Smooth activations: a ReLU's gradient flips where rounding moves an output across 0.
        const CONV_ACTIVATION: Activation = Activation::Identity;
        const DECONV_ACTIVATION: Activation = Activation::Sigmoid;
        // (N, IC, OC, H, W): a small odd one, one whose products oneDNN blocks, and two with a
        // one-channel image (the convolution's input, as the encoder's first layer; the transposed
        // one's output, as the decoder's last), whose slow passes both oneDNN precisions leave to the gemm.
        let shapes = [
            (2, 3, 5, 7, 9),
            (4, 16, 32, 16, 16),
            (3, 1, 32, 16, 12),
            (3, 32, 1, 8, 6),
        ];
        for (i, (n, ic, oc, h, w)) in shapes.into_iter().enumerate() {
            let seed = 10 * i as u64;
            let x = Var::from_tensor(&rand(&[ic, n, h, w], seed)).unwrap();
            let conv_w = Var::from_tensor(&rand(&[oc, ic, 4, 4], seed + 1)).unwrap();
            let deconv_w = Var::from_tensor(&rand(&[ic, oc, 4, 4], seed + 2)).unwrap();
            let b = Var::from_tensor(&rand(&[oc], seed + 3)).unwrap();
            let conv = |x: &Tensor, p: Precision| {
                let mut layer =
                    Conv2d::from_tensors(conv_w.as_tensor().clone(), b.as_tensor().clone(), g);
                layer.set_precision(p);
                layer.forward_cm(x, CONV_ACTIVATION).unwrap()
            };
            let deconv = |x: &Tensor, p: Precision| {
                let mut layer = ConvTranspose2d::from_tensors(
                    deconv_w.as_tensor().clone(),
                    b.as_tensor().clone(),
                    g,
                );
                layer.set_precision(p);
                layer.forward_cm(x, (1, 0), DECONV_ACTIVATION).unwrap()
            };
            let cases: [(&str, LayerIn, &Var, Activation); 2] = [
                ("conv", &conv, &conv_w, CONV_ACTIVATION),
                ("deconv", &deconv, &deconv_w, DECONV_ACTIVATION),
            ];
            // The passes that are the built-in gemm's own arithmetic ([`few_image_channels`]).
            let built_in = |name: &str, what: &str| match name {
                "conv" => ic <= 2 && what == "grad weight",
                _ => oc <= 2 && (what == "grad weight" || what == "output"),
            };
            for precision in here.iter().copied() {
                let bf16 = precision == Precision::Bf16;
                let f32_weight_gradient =
                    precision.onednn().map(|c| c.weight_gradient()) == Some(onednn::Compute::F32);
                for (name, forward, weight, activation) in cases {
                    let exact = output_and_gradients(forward, &x, weight, &b, Precision::F32);
                    let other = output_and_gradients(forward, &x, weight, &b, precision);
                    // What went through bf16: the convolution's gradients take `probe` itself (an
                    // identity activation) and its bias gradient sums it in f32; the transposed
                    // one's gradients take the sigmoid's slope at its output, so they are rounded
                    // where that is.
                    let rounded_output = bf16 && !built_in(name, "output");
                    let rounded = |what: &str| {
                        bf16 && !built_in(name, what)
                            && match (name, what) {
                                ("conv", "grad weight") => !f32_weight_gradient,
                                ("conv", "grad bias") => false,
                                ("deconv", "grad weight") => rounded_output || !f32_weight_gradient,
                                ("deconv", "grad bias") => rounded_output,
                                _ => true,
                            }
                    };
                    for (what, (r, e)) in ["output", "grad x", "grad weight", "grad bias"]
                        .into_iter()
                        .zip(other.iter().zip(&exact))
                    {
                        let rel = if what == "grad bias" {
                            max_abs(&(r - e).unwrap()) / bias_gradient_terms(&exact[0], activation)
                        } else {
                            max_rel(r, e)
                        };
                        let case = (precision, name, what, (n, ic, oc, h, w));
                        // bf16 keeps 8 significant bits: each operand is off by up to 2^-9
                        // relative. oneDNN's f32 differs from the gemm only in the order of the sums.
                        let tolerance = if rounded(what) { 1e-2 } else { 1e-5 };
                        assert!(rel < tolerance, "{case:?}: {rel}");
                        if rounded(what) {
                            assert!(rel > 0.0, "{case:?}: bf16 gave f32's result exactly");
                        }
                        if built_in(name, what) {
                            assert_eq!(rel, 0.0, "{case:?}: not the built-in gemm's result");
                        }
                    }
                }
            }
        }
    }

    /// The layers' blocked paths ([`onednn::stage_gradient`], and the forward epilogue, which makes
    /// the same layout check) only run where oneDNN picks its channel-blocked layouts; a change that
    /// made it pick another (or compare descriptors wrongly) would fall back silently and only be
    /// slower.
    #[test]
    fn onednn_gradients_are_staged_in_channel_blocked_layouts() {
        let here =
            Precision::onednn_ones_here("onednn_gradients_are_staged_in_channel_blocked_layouts");
        for precision in here {
            let compute = precision.onednn().expect("a oneDNN precision");
            let shape = onednn::ConvShape {
                n: 3,
                ic: 32,
                oc: 64,
                h: 16,
                w: 16,
                oh: 8,
                ow: 8,
                kernel: 4,
                stride: 2,
                padding: 1,
                compute,
            };
            let len = |c: usize, plane: usize| c * shape.n * plane;
            for (role, channels, plane) in [
                (onednn::Role::Output, shape.oc, 64),
                (onednn::Role::Image, shape.ic, 256),
            ] {
                let grad = vec![0.5f32; len(channels, plane)];
                let staged =
                    onednn::stage_gradient(shape, role, &grad, &grad, Activation::Identity)
                        .unwrap();
                let staged = staged.unwrap_or_else(|| {
                    panic!("{precision}, {role:?}: not staged in a channel-blocked layout")
                });
                // Every element is 0.5 (exact in bf16): the bias gradient is the count.
                assert!(staged
                    .bias
                    .iter()
                    .all(|&b| b == 0.5 * (shape.n * plane) as f32));
            }
        }
    }

    /// A layer told its weight no longer changes gives the same output from the copies it keeps
    /// (the same reorder made once), makes them once (one layout a layer for its forward pass),
    /// and a layer not told so keeps none.
    #[test]
    fn packed_weights_are_made_once_and_give_the_same_layers() {
        let here =
            Precision::onednn_ones_here("packed_weights_are_made_once_and_give_the_same_layers");
        let g = ConvGeometry {
            kernel: 4,
            stride: 2,
            padding: 1,
        };
        let values = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for precision in here {
            let (x, y) = (rand(&[32, 3, 16, 16], 1), rand(&[64, 3, 8, 8], 2));
            let conv = |packed: bool| {
                let mut l = Conv2d::from_tensors(rand(&[64, 32, 4, 4], 3), rand(&[64], 4), g);
                l.set_precision(precision);
                if packed {
                    l.keep_packed_weight();
                }
                l
            };
            let deconv = |packed: bool| {
                let mut l =
                    ConvTranspose2d::from_tensors(rand(&[64, 32, 4, 4], 5), rand(&[32], 6), g);
                l.set_precision(precision);
                if packed {
                    l.keep_packed_weight();
                }
                l
            };
            let (plain, packed) = (conv(false), conv(true));
            let expected = values(plain.forward_cm(&x, Activation::Relu).unwrap());
            for _ in 0..3 {
                let got = values(packed.forward_cm(&x, Activation::Relu).unwrap());
                assert_eq!(got, expected, "{precision}: conv from its packed weight");
            }
            assert_eq!(
                packed.packed_weight().unwrap().copies(),
                1,
                "{precision}: conv"
            );
            assert!(plain.packed_weight().is_none());
            let (plain, packed) = (deconv(false), deconv(true));
            let expected = values(plain.forward_cm(&y, (0, 0), Activation::Sigmoid).unwrap());
            for _ in 0..3 {
                let got = values(packed.forward_cm(&y, (0, 0), Activation::Sigmoid).unwrap());
                assert_eq!(got, expected, "{precision}: deconv from its packed weight");
            }
            assert_eq!(
                packed.packed_weight().unwrap().copies(),
                1,
                "{precision}: deconv"
            );
        }
    }

    #[test]
    fn onednn_convolutions_run_on_several_threads_at_once() {
        let here =
            Precision::onednn_ones_here("onednn_convolutions_run_on_several_threads_at_once");
        for precision in here {
            // The decoder's layers as their adjoint convolutions, (in, out, image size), on a
            // batch of 121 frames (a 120-step Predict): Debian's oneDNN shares one scratch memory
            // among all primitives unless told otherwise, and the daemon crashed on this.
            for (ic, oc, h) in [(1, 32, 64), (32, 64, 32), (64, 64, 16), (64, 128, 8)] {
                let shape = onednn::ConvShape {
                    n: 121,
                    ic,
                    oc,
                    h,
                    w: h,
                    oh: h / 2,
                    ow: h / 2,
                    kernel: 4,
                    stride: 2,
                    padding: 1,
                    compute: precision.onednn().unwrap(),
                };
                let values = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                let gy = values(rand(&[oc, shape.n, h / 2, h / 2], 5));
                let weight = values(rand(&[oc, ic, 4, 4], 6));
                let (gy_in, weight_in) = (onednn::Input::Plain(&gy), onednn::Input::Plain(&weight));
                let alone = onednn::conv_backward_data(shape, gy_in, weight_in, None).unwrap();
                let together: Vec<Vec<Vec<f32>>> = std::thread::scope(|scope| {
                    let runs: Vec<_> = (0..2)
                        .map(|_| {
                            scope.spawn(|| {
                                (0..10)
                                    .map(|_| {
                                        onednn::conv_backward_data(shape, gy_in, weight_in, None)
                                            .unwrap()
                                    })
                                    .collect()
                            })
                        })
                        .collect();
                    runs.into_iter().map(|r| r.join().unwrap()).collect()
                });
                for out in together.iter().flatten() {
                    let worst = out
                        .iter()
                        .zip(&alone)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0f32, f32::max);
                    assert!(
                        worst < 1e-5,
                        "{precision} {shape:?}: {worst} off when run at once"
                    );
                }
            }
        }
    }

    const ACTIVATIONS: [Activation; 3] =
        [Activation::Identity, Activation::Relu, Activation::Sigmoid];

    /// The activation in candle's own ops, the reference for the fused layers.
    fn candle_act(t: Tensor, act: Activation) -> Tensor {
        match act {
            Activation::Identity => t,
            Activation::Relu => t.relu().unwrap(),
            Activation::Sigmoid => candle_nn::ops::sigmoid(&t).unwrap(),
        }
    }

    const SHAPES: [(usize, usize, usize, usize, usize); 5] = [
        // (N, IC, OC, H, W)
        (2, 2, 3, 8, 8),
        (3, 1, 4, 7, 9),
        (1, 3, 2, 5, 5),
        (2, 4, 4, 6, 11),
        (1, 2, 2, 2, 7),
    ];

    /// Unfoldings over strides, paddings, kernels and sizes with and without remainders, odd and
    /// even widths among them.
    fn unfoldings() -> Vec<Unfold> {
        let mut all = Vec::new();
        for (k, s, p) in [
            (4usize, 2usize, 1usize),
            (3, 1, 1),
            (2, 2, 0),
            (3, 3, 2),
            (4, 2, 2),
            (5, 2, 1),
        ] {
            for (h, w, n, c) in [
                (8usize, 8usize, 2, 3),
                (7, 9, 1, 2),
                (5, 6, 3, 1),
                (2, 3, 1, 1),
                (6, 17, 2, 2),
                (3, 32, 1, 1),
            ] {
                let Some((oh, ow)) = (h + 2 * p)
                    .checked_sub(k)
                    .zip((w + 2 * p).checked_sub(k))
                    .map(|(a, b)| (a / s + 1, b / s + 1))
                else {
                    continue;
                };
                let g = ConvGeometry {
                    kernel: k,
                    stride: s,
                    padding: p,
                };
                all.push(Unfold {
                    g,
                    c,
                    n,
                    h,
                    w,
                    oh,
                    ow,
                });
            }
        }
        all
    }

    /// For each entry of `u`'s column matrix, its index there and the image index it reads, if the
    /// tap lands inside the image.
    fn taps(u: &Unfold) -> impl Iterator<Item = (usize, Option<usize>)> + '_ {
        let (k, s, p) = (u.g.kernel, u.g.stride, u.g.padding);
        let ncols = u.cols_shape().1;
        column_entries(u.c, u.n, k, u.oh, u.ow).map(move |(ci, ni, kh, kw, y, x)| {
            let (iy, ix) = (
                (y * s + kh) as isize - p as isize,
                (x * s + kw) as isize - p as isize,
            );
            let col = (ci * k * k + kh * k + kw) * ncols + (ni * u.oh + y) * u.ow + x;
            let inside = (0..u.h as isize).contains(&iy) && (0..u.w as isize).contains(&ix);
            let pixel = || ((ci * u.n + ni) * u.h + iy as usize) * u.w + ix as usize;
            (col, inside.then(pixel))
        })
    }

    /// im2col against the textbook gather (every tap the pixel it reads, zero in the padding); exact.
    #[test]
    fn im2col_is_the_textbook_gather() {
        for u in unfoldings() {
            let x: Vec<f64> = (0..u.c * u.n * u.h * u.w).map(|i| i as f64 + 1.0).collect();
            let (rows, ncols) = u.cols_shape();
            let mut expected = vec![0.0; rows * ncols];
            for (col, pixel) in taps(&u) {
                expected[col] = pixel.map_or(0.0, |i| x[i]);
            }
            assert_eq!(u.im2col(&x), expected, "{u:?}");
        }
    }

    /// col2im against the textbook scatter (every tap added into the pixel it reads); exact, the
    /// sums being of small integers.
    #[test]
    fn col2im_is_the_adjoint_scatter() {
        for u in unfoldings() {
            let (rows, ncols) = u.cols_shape();
            let cols: Vec<f64> = (0..rows * ncols).map(|i| (i % 13) as f64 - 6.0).collect();
            let mut expected = vec![0.0; u.c * u.n * u.h * u.w];
            for (col, pixel) in taps(&u) {
                if let Some(i) = pixel {
                    expected[i] += cols[col];
                }
            }
            assert_eq!(u.col2im(&cols), expected, "{u:?}");
        }
    }

    /// Every (channel, image, kh, kw, oh, ow) of a column matrix.
    fn column_entries(
        c: usize,
        n: usize,
        k: usize,
        oh: usize,
        ow: usize,
    ) -> impl Iterator<Item = (usize, usize, usize, usize, usize, usize)> {
        (0..c).flat_map(move |ci| {
            (0..n).flat_map(move |ni| {
                (0..k * k).flat_map(move |t| {
                    (0..oh * ow).map(move |o| (ci, ni, t / k, t % k, o / ow, o % ow))
                })
            })
        })
    }

    #[test]
    fn conv2d_matches_candle_forward_and_gradients() {
        let g = ConvGeometry::HALVING;
        for (i, &(n, ic, oc, h, w)) in SHAPES.iter().enumerate() {
            let x = Var::from_tensor(&rand(&[n, ic, h, w], i as u64)).unwrap();
            let wt = Var::from_tensor(&rand(&[oc, ic, 4, 4], 100 + i as u64)).unwrap();
            let b = Var::from_tensor(&rand(&[oc], 200 + i as u64)).unwrap();
            let layer = Conv2d::from_tensors(wt.as_tensor().clone(), b.as_tensor().clone(), g);
            let act = ACTIVATIONS[i % 3];
            let ours = layer
                .forward_cm(&x.transpose(0, 1).unwrap().contiguous().unwrap(), act)
                .unwrap()
                .transpose(0, 1)
                .unwrap();
            let theirs = candle_act(
                x.conv2d(&wt, 1, 2, 1, 1)
                    .unwrap()
                    .broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap())
                    .unwrap(),
                act,
            );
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
                let act = ACTIVATIONS[(i + out_pad.0 + 2 * out_pad.1) % 3];
                let ours = layer
                    .forward_cm(
                        &x.transpose(0, 1).unwrap().contiguous().unwrap(),
                        out_pad,
                        act,
                    )
                    .unwrap()
                    .transpose(0, 1)
                    .unwrap();
                // candle takes one output padding for both axes: compute with the larger and crop.
                let (oh, ow) = (
                    g.transpose_out(h) + out_pad.0,
                    g.transpose_out(w) + out_pad.1,
                );
                let theirs = candle_act(
                    x.conv_transpose2d(&wt, 1, out_pad.0.max(out_pad.1), 2, 1)
                        .unwrap()
                        .narrow(2, 0, oh)
                        .unwrap()
                        .narrow(3, 0, ow)
                        .unwrap()
                        .broadcast_add(&b.reshape((1, oc, 1, 1)).unwrap())
                        .unwrap(),
                    act,
                );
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
