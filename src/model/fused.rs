//! The element-wise ends of a layer: bias + activation forward, activation gradient backward.
//!
//! On the CPU these run inside the fused layer ops of [`super::conv`] as single passes over a
//! channel-major feature map (`[C, plane]`, so a row is one channel and one bias). With candle's generic
//! ops the same work was four full-size passes forward and more backward (ReLU's gradient builds a zero
//! tensor, a comparison, a cast and a product), each followed by a zero-fill and an add where the
//! gradient is accumulated. [`bias_act`] is the composed version for other devices.
//! [`bias_act_unblocked`] and [`act_backward_blocked`] do the same work on the way out of and into
//! oneDNN's channel-blocked layouts (see [`super::onednn`]).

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

/// Elements below which a pass runs on the calling thread: handing it to rayon from a thread outside
/// its pool (the daemon's compute threads, a controller's encode) costs a round trip between threads
/// and wakes idle workers that then spin on the two cores, more than a second thread saves on so
/// little. candle's element-wise ops draw the line at the same size.
pub const PARALLEL_MIN: usize = 1 << 16;

/// `f(i, piece)` for each `chunk`-long piece of `data`, on rayon's threads if `data` has at least
/// [`PARALLEL_MIN`] elements, else in order on this one.
pub fn for_each_chunk<T: Send>(
    data: &mut [T],
    chunk: usize,
    f: impl Fn(usize, &mut [T]) + Send + Sync,
) {
    if data.len() >= PARALLEL_MIN {
        data.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, piece)| f(i, piece));
    } else {
        data.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, piece)| f(i, piece));
    }
}

/// `y[c, i] = act(y[c, i] + bias[c])` in place, for `y` stored as `[bias.len(), plane]`.
pub fn bias_act_in_place<T: Real>(y: &mut [T], bias: &[T], act: Activation) {
    let plane = y.len() / bias.len();
    for_each_chunk(y, plane, |c, row| {
        for v in row {
            *v = act.apply(*v + bias[c]);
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

/// An element of a oneDNN operand buffer: f32, or bf16 rounded to nearest even (as oneDNN's own
/// reorders round).
pub trait Lane: Copy + Send + Sync + 'static {
    /// bf16 (else f32), for the vector kernels.
    const BF16: bool;
    fn from_f32(x: f32) -> Self;
    fn to_f32(self) -> f32;
}

impl Lane for f32 {
    const BF16: bool = false;
    #[inline]
    fn from_f32(x: f32) -> Self {
        x
    }
    #[inline]
    fn to_f32(self) -> f32 {
        self
    }
}

impl Lane for half::bf16 {
    const BF16: bool = true;
    #[inline]
    fn from_f32(x: f32) -> Self {
        half::bf16::from_f32(x)
    }
    #[inline]
    fn to_f32(self) -> f32 {
        half::bf16::to_f32(self)
    }
}

/// A feature map's sizes, for oneDNN's channel-blocked layout `aBcd{block}b` (nChw16c, nChw8c):
/// `[n, channels / block, plane, block]`, against the layers' channel-major `[channels, n, plane]`.
/// Blocked, each image is one contiguous run, so the kernels below split the work by images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelBlocks {
    pub n: usize,
    pub channels: usize,
    pub plane: usize,
    pub block: usize,
}

impl ChannelBlocks {
    fn len(&self) -> usize {
        self.n * self.channels * self.plane
    }

    /// Images per task: about four tasks per thread, so that a busy core does not hold the others.
    fn images_per_task(&self) -> usize {
        self.n.div_ceil(4 * rayon::current_num_threads()).max(1)
    }
}

/// The largest block the kernels below take (oneDNN's are 4, 8 and 16 channels).
const MAX_BLOCK: usize = 16;
/// Positions of a block that [`unblock_image`] moves together: a 16 × 16 tile is transposed in
/// registers (AVX-512) or through a small array, then written channel by channel, so that both
/// sides are read and written in contiguous runs rather than element by element with a stride.
const TILE: usize = 16;

/// Calls `$run!(block, f)` with `block` a constant where it is one of oneDNN's (8, 16; else 0,
/// and the kernel reads `g.block`) and `f(z, bias) = act(z + bias)` for a constant `act`.
macro_rules! per_block_and_activation {
    ($g:expr, $act:expr, $run:ident) => {
        match ($g.block, $act) {
            (16, Activation::Identity) => $run!(16, |z, b| Activation::Identity.apply(z + b)),
            (16, Activation::Relu) => $run!(16, |z, b| Activation::Relu.apply(z + b)),
            (16, Activation::Sigmoid) => $run!(16, |z, b| Activation::Sigmoid.apply(z + b)),
            (8, Activation::Identity) => $run!(8, |z, b| Activation::Identity.apply(z + b)),
            (8, Activation::Relu) => $run!(8, |z, b| Activation::Relu.apply(z + b)),
            (8, Activation::Sigmoid) => $run!(8, |z, b| Activation::Sigmoid.apply(z + b)),
            (_, act) => $run!(0, |z, b| act.apply(z + b)),
        }
    };
}

/// `act(x + bias)` of a blocked map `x`, written channel-major: the layout change out of a
/// convolution and the layer's element-wise end in one pass (reorder then [`bias_act_in_place`]
/// read and wrote the output twice more).
pub fn bias_act_unblocked<L: Lane>(
    x: &[L],
    g: ChannelBlocks,
    bias: &[f32],
    act: Activation,
) -> Vec<f32> {
    assert!(x.len() == g.len() && bias.len() == g.channels);
    assert!(g.block <= MAX_BLOCK && g.channels.is_multiple_of(g.block));
    let (per_task, plane) = (g.images_per_task(), g.plane);
    let mut out = Vec::<f32>::with_capacity(g.len());
    // Task t writes images [t·per_task, …) of every channel row: one piece of each row.
    let mut rows: Vec<_> = out.spare_capacity_mut()[..g.len()]
        .chunks_mut(g.n * plane)
        .map(|row| row.chunks_mut(per_task * plane))
        .collect();
    let tasks: Vec<Vec<_>> = (0..g.n.div_ceil(per_task))
        .map(|_| {
            rows.iter_mut()
                .map(|r| r.next().expect("a piece"))
                .collect()
        })
        .collect();
    let image = g.channels * plane;
    macro_rules! run {
        ($bl:literal, $f:expr) => {
            tasks
                .into_par_iter()
                .zip(x.par_chunks(per_task * image))
                .for_each(|(mut pieces, x)| {
                    for (i, x) in x.chunks(image).enumerate() {
                        unblock_image::<L, $bl>(x, &mut pieces, i * plane, g, bias, $f);
                    }
                })
        };
    }
    per_block_and_activation!(g, act, run);
    // SAFETY: the pieces cover every row, and every element of each piece was written.
    unsafe { out.set_len(g.len()) };
    out
}

/// One image `x` of [`bias_act_unblocked`] into the channel rows' `pieces` from `at` on, with
/// `f(x, bias)` the element-wise end; `BL` is the block when known at compile time, else 0 and
/// `g.block` is read.
fn unblock_image<L: Lane, const BL: usize>(
    x: &[L],
    pieces: &mut [&mut [std::mem::MaybeUninit<f32>]],
    at: usize,
    g: ChannelBlocks,
    bias: &[f32],
    f: impl Fn(f32, f32) -> f32,
) {
    let (block, plane) = (if BL == 0 { g.block } else { BL }, g.plane);
    for (cb, x) in x.chunks_exact(block * plane).enumerate() {
        let mut p0 = 0;
        while p0 < plane {
            let w = TILE.min(plane - p0);
            let lines = &x[p0 * block..][..w * block];
            let mut tile = [[0f32; TILE]; MAX_BLOCK];
            if block == 16 && w == TILE && avx512_here() {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: AVX-512F is present.
                unsafe {
                    avx512::load_tile(lines, &mut tile)
                };
            } else {
                for (i, line) in lines.chunks_exact(block).enumerate() {
                    for (l, v) in line.iter().enumerate() {
                        tile[l][i] = v.to_f32();
                    }
                }
            }
            for (l, tile) in tile[..block].iter().enumerate() {
                let c = cb * block + l;
                let dst = &mut pieces[c][at + p0..][..w];
                for (d, &v) in dst.iter_mut().zip(tile) {
                    d.write(f(v, bias[c]));
                }
            }
            p0 += w;
        }
    }
}

/// The gradient before the activation, `grad ⊙ act'(y)`, of channel-major `grad` and `y`, written
/// blocked into `a` and, when given, `b` (the two oneDNN passes that read it may want it in
/// different types), and its per-channel sums (the bias gradient). Every element of both outputs
/// is written.
pub fn act_backward_blocked<A: Lane, B: Lane>(
    grad: &[f32],
    y: &[f32],
    g: ChannelBlocks,
    act: Activation,
    a: &mut [std::mem::MaybeUninit<A>],
    mut b: Option<&mut [std::mem::MaybeUninit<B>]>,
) -> Vec<f32> {
    let len = g.len();
    assert!(grad.len() == len && y.len() == len && a.len() == len);
    assert!(b.as_ref().is_none_or(|b| b.len() == len));
    assert!(g.block <= MAX_BLOCK && g.channels.is_multiple_of(g.block));
    let (per_task, plane) = (g.images_per_task(), g.plane);
    let image = g.channels * plane;
    let chunk = per_task * image;
    let b_chunks: Vec<Option<_>> = match b.as_mut() {
        Some(b) => b.chunks_mut(chunk).map(Some).collect(),
        None => (0..len.div_ceil(chunk)).map(|_| None).collect(),
    };
    // Images whose rows are taken together: a span of about SPAN positions per channel.
    let group = (SPAN / plane).clamp(1, per_task);
    let kernel = match g.block {
        8 => block_images::<A, B, 8>,
        16 => block_images::<A, B, 16>,
        _ => block_images::<A, B, 0>,
    };
    a.par_chunks_mut(chunk)
        .zip(b_chunks)
        .enumerate()
        .map(|(t, (a, mut b))| {
            let mut sums = vec![0f32; g.channels];
            // Each row is written by gradient_row before it is read.
            let mut rows = Vec::<f32>::with_capacity(g.block * (group * plane + PAD));
            for (j, a) in a.chunks_mut(group * image).enumerate() {
                let b = b.as_mut().map(|b| &mut b[j * group * image..][..a.len()]);
                let at = (t * per_task + j * group) * plane;
                kernel(
                    (grad, y, at),
                    g,
                    act,
                    (a, b),
                    rows.spare_capacity_mut(),
                    &mut sums,
                );
            }
            sums
        })
        .reduce(
            || vec![0f32; g.channels],
            |mut x, y| {
                x.iter_mut().zip(y).for_each(|(x, y)| *x += y);
                x
            },
        )
}

/// Positions of a channel that [`act_backward_blocked`] makes in one go: long runs of each of a
/// block's 32 row streams of `grad` and `y` (taken 16 positions at a time, in a scratch benchmark
/// the kernel ran about 3x slower than the channel-major one), and a block of them (16 × 8192 f32,
/// 512 KiB) within the L2 cache.
const SPAN: usize = 8192;
/// Floats between the rows of [`block_images`]'s buffer past their span: one cache line.
const PAD: usize = 16;

/// Consecutive images of [`act_backward_blocked`] (the blocked `a`, `b` hold them), from position
/// `at` of the channel rows of `grad` and `y`: each channel's stretch made contiguous into `rows`
/// ([`gradient_row`], in vector registers, its sum added to `sums`), then a block's rows moved
/// position by position to their blocked places. `BL` is the block when known at compile time,
/// else 0 and `g.block` is read.
fn block_images<A: Lane, B: Lane, const BL: usize>(
    (grad, y, at): (&[f32], &[f32], usize),
    g: ChannelBlocks,
    act: Activation,
    (a, mut b): (
        &mut [std::mem::MaybeUninit<A>],
        Option<&mut [std::mem::MaybeUninit<B>]>,
    ),
    rows: &mut [std::mem::MaybeUninit<f32>],
    sums: &mut [f32],
) {
    let (block, plane, stride) = (if BL == 0 { g.block } else { BL }, g.plane, g.n * g.plane);
    let image = g.channels * plane;
    let span = a.len() / image * plane;
    // Rows a cache line longer than the span: rows a power of two apart share the L1 cache's sets.
    let pitch = span + PAD;
    for cb in 0..g.channels / block {
        for l in 0..block {
            let c = cb * block + l;
            let src = c * stride + at;
            let row = &mut rows[l * pitch..][..span];
            sums[c] += gradient_row(row, &grad[src..][..span], &y[src..][..span], act);
        }
        let first = cb * block * plane;
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        if block == 16 && avx512_here() {
            // SAFETY: AVX-512F is present; `rows` holds 16 written rows of `span`, `pitch` apart, and the lines the
            // kernel writes are inside `a` and `b` (checked by the slices it takes).
            done = unsafe {
                avx512::move_tiles(rows, (span, pitch), (plane, image, first), a, &mut b)
            };
        }
        let mut line = [0f32; MAX_BLOCK];
        for k in done..span {
            let (i, p) = (k / plane, k % plane);
            let out = i * image + first + p * block;
            for (l, v) in line[..block].iter_mut().enumerate() {
                // SAFETY: written by gradient_row above.
                *v = unsafe { rows[l * pitch + k].assume_init() };
            }
            for (d, &v) in a[out..][..block].iter_mut().zip(&line) {
                d.write(A::from_f32(v));
            }
            if let Some(b) = b.as_mut() {
                for (d, &v) in b[out..][..block].iter_mut().zip(&line) {
                    d.write(B::from_f32(v));
                }
            }
        }
    }
}

/// `y = act(y + bias)` in place on a blocked map (a feature map linked between two oneDNN
/// layers, [`super::onednn::Link`]): element-wise, the bias of position `p`'s lane `l` in block
/// `cb` being channel `cb · block + l`.
pub fn bias_act_blocked(y: &mut [f32], g: ChannelBlocks, bias: &[f32], act: Activation) {
    assert!(y.len() == g.len() && bias.len() == g.channels);
    assert!(g.block <= MAX_BLOCK && g.channels.is_multiple_of(g.block));
    let (block, blocks) = (g.block, g.channels / g.block);
    #[cfg(target_arch = "x86_64")]
    if block == 16 && act == Activation::Relu && avx512_here() {
        for_each_chunk(y, block * g.plane, |i, run| {
            let bias = &bias[(i % blocks) * block..][..block];
            // SAFETY: AVX-512F is present.
            unsafe { avx512::bias_relu_lines(run, bias) }
        });
        return;
    }
    macro_rules! run {
        ($bl:literal, $f:expr) => {
            for_each_chunk(y, block * g.plane, |i, run| {
                // A constant line length where the block is one (8, 16), so a line is a vector.
                let bl = if $bl == 0 { block } else { $bl };
                let bias = &bias[(i % blocks) * bl..][..bl];
                for line in run.chunks_exact_mut(bl) {
                    for (v, &b) in line.iter_mut().zip(bias) {
                        *v = $f(*v, b);
                    }
                }
            })
        };
    }
    per_block_and_activation!(g, act, run);
}

/// A blocked map of `L`s (a bf16 pass's output) widened to f32 in the same layout, with
/// `act(· + bias)` applied where `epilogue` is given: what a reorder into f32 and
/// [`bias_act_blocked`] do, in one pass.
pub fn widen_blocked<L: Lane>(
    raw: &[L],
    g: ChannelBlocks,
    epilogue: Option<(&[f32], Activation)>,
) -> Vec<f32> {
    assert!(raw.len() == g.len() && g.channels.is_multiple_of(g.block));
    let zeros;
    let (bias, act) = match epilogue {
        Some(e) => e,
        None => {
            zeros = vec![0f32; g.channels];
            (zeros.as_slice(), Activation::Identity)
        }
    };
    assert!(bias.len() == g.channels);
    let (block, blocks, run) = (g.block, g.channels / g.block, g.block * g.plane);
    let mut out = Vec::<f32>::with_capacity(g.len());
    let pieces = out.spare_capacity_mut()[..g.len()]
        .par_chunks_mut(run)
        .zip(raw.par_chunks(run))
        .enumerate();
    let bias_of = |i: usize| &bias[(i % blocks) * block..][..block];
    #[cfg(target_arch = "x86_64")]
    let vector = L::BF16 && block == 16 && act != Activation::Sigmoid && avx512_here();
    #[cfg(not(target_arch = "x86_64"))]
    let vector = false;
    macro_rules! widen {
        ($bl:literal, $f:expr) => {
            pieces.for_each(|(i, (dst, src))| {
                let bl = if $bl == 0 { block } else { $bl };
                let lines = dst.chunks_exact_mut(bl).zip(src.chunks_exact(bl));
                for (d, s) in lines {
                    for ((d, s), &b) in d.iter_mut().zip(s).zip(bias_of(i)) {
                        d.write($f(s.to_f32(), b));
                    }
                }
            })
        };
    }
    if vector {
        #[cfg(target_arch = "x86_64")]
        pieces.for_each(|(i, (dst, src))| {
            // SAFETY: AVX-512F is present (`vector`).
            unsafe { avx512::widen_lines(src, dst, bias_of(i), act == Activation::Relu) }
        });
    } else {
        per_block_and_activation!(g, act, widen);
    }
    // SAFETY: every run of the map was written (raw and out have the same length).
    unsafe { out.set_len(g.len()) };
    out
}

/// The gradient before the activation, `grad ⊙ act'(y)`, of a blocked map's `grad` and `y` in
/// the same layout, and its per-channel sums (the bias gradient).
pub fn act_backward_in_blocks(
    grad: &[f32],
    y: &[f32],
    g: ChannelBlocks,
    act: Activation,
) -> (Vec<f32>, Vec<f32>) {
    let len = g.len();
    assert!(grad.len() == len && y.len() == len);
    assert!(g.block <= MAX_BLOCK && g.channels.is_multiple_of(g.block));
    let (block, blocks, plane) = (g.block, g.channels / g.block, g.plane);
    let chunk = g.images_per_task() * g.channels * plane;
    let run = block * plane;
    // Written in full below, so not zero-filled first.
    let mut pre = Vec::<f32>::with_capacity(len);
    let sums = pre.spare_capacity_mut()[..len]
        .par_chunks_mut(chunk)
        .zip(grad.par_chunks(chunk).zip(y.par_chunks(chunk)))
        .map(|(dst, (grad, y))| {
            let mut sums = vec![0f32; g.channels];
            let runs = dst.chunks_mut(run).zip(grad.chunks(run).zip(y.chunks(run)));
            // A chunk starts at an image, so its i-th run is channel block i % blocks.
            for (i, (dst, (grad, y))) in runs.enumerate() {
                let acc = gradient_run(dst, (grad, y), block, act);
                let first = (i % blocks) * block;
                for (s, a) in sums[first..first + block].iter_mut().zip(acc) {
                    *s += a;
                }
            }
            sums
        })
        .reduce(
            || vec![0f32; g.channels],
            |mut x, y| {
                x.iter_mut().zip(y).for_each(|(x, y)| *x += y);
                x
            },
        );
    // SAFETY: every chunk of the map was written (grad, y and pre have the same length).
    unsafe { pre.set_len(len) };
    (pre, sums)
}

/// `grad ⊙ act'(y)` of one channel block's run of positions (lines of `block` lanes) into `dst`,
/// and each lane's sum; the block and the activation made constants for the common cases, so
/// that a line is one vector.
fn gradient_run(
    dst: &mut [std::mem::MaybeUninit<f32>],
    (grad, y): (&[f32], &[f32]),
    block: usize,
    act: Activation,
) -> [f32; MAX_BLOCK] {
    // BL is the block when known at compile time, else 0 and `block` is read.
    fn lines<const BL: usize>(
        dst: &mut [std::mem::MaybeUninit<f32>],
        (grad, y): (&[f32], &[f32]),
        block: usize,
        f: impl Fn(f32, f32) -> f32,
    ) -> [f32; MAX_BLOCK] {
        let block = if BL == 0 { block } else { BL };
        let mut acc = [0f32; MAX_BLOCK];
        let lines = dst
            .chunks_exact_mut(block)
            .zip(grad.chunks_exact(block).zip(y.chunks_exact(block)));
        for (d, (g, y)) in lines {
            for l in 0..block {
                let v = f(g[l], y[l]);
                d[l].write(v);
                acc[l] += v;
            }
        }
        acc
    }
    #[cfg(target_arch = "x86_64")]
    if block == 16 && act == Activation::Relu && avx512_here() {
        // SAFETY: AVX-512F is present.
        return unsafe { avx512::relu_gradient_lines(dst, (grad, y)) };
    }
    let relu = |g: f32, y: f32| if y > 0.0 { g } else { 0.0 };
    let gradient = |g, y| act.gradient(g, y);
    match (block, act) {
        (16, Activation::Relu) => lines::<16>(dst, (grad, y), block, relu),
        (8, Activation::Relu) => lines::<8>(dst, (grad, y), block, relu),
        (16, _) => lines::<16>(dst, (grad, y), block, gradient),
        (8, _) => lines::<8>(dst, (grad, y), block, gradient),
        _ => lines::<0>(dst, (grad, y), block, gradient),
    }
}

/// Whether the CPU has AVX-512F, which the 16-channel tile kernels of [`avx512`] need.
fn avx512_here() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// The AVX-512 parts of [`block_images`] and [`unblock_image`]: 16 × 16 tiles moved by a register
/// transpose.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::Lane;
    use std::arch::x86_64::*;
    use std::mem::MaybeUninit;

    /// Moves the whole 16-position tiles of the 16 rows of `rows` (each `span` long) to their
    /// blocked lines of `a` and `b` (position k of the span: image k / plane, position k % plane,
    /// at `i · image + first + p · 16`); returns the positions moved.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn move_tiles<A: Lane, B: Lane>(
        rows: &[MaybeUninit<f32>],
        (span, pitch): (usize, usize),
        (plane, image, first): (usize, usize, usize),
        a: &mut [MaybeUninit<A>],
        b: &mut Option<&mut [MaybeUninit<B>]>,
    ) -> usize {
        assert!(rows.len() >= 15 * pitch + span);
        let tiles = span / 16;
        for t in 0..tiles {
            let k0 = t * 16;
            // SAFETY: row l's positions k0..k0 + 16 are inside `rows` (asserted above) and
            // written (the caller's).
            let r: [__m512; 16] = std::array::from_fn(|l| unsafe {
                _mm512_loadu_ps(rows.as_ptr().add(l * pitch + k0).cast())
            });
            let lines = transpose(r);
            for (j, line) in lines.into_iter().enumerate() {
                let k = k0 + j;
                let out = (k / plane) * image + first + (k % plane) * 16;
                // SAFETY: store_line checks that the line is inside the slice.
                unsafe {
                    store_line(line, &mut a[out..out + 16]);
                    if let Some(b) = b.as_mut() {
                        store_line(line, &mut b[out..out + 16]);
                    }
                }
            }
        }
        tiles * 16
    }

    /// `max(v + bias, 0)` on each line of 16 of `run` (a channel block of a blocked map).
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn bias_relu_lines(run: &mut [f32], bias: &[f32]) {
        assert!(bias.len() == 16 && run.len().is_multiple_of(16));
        // SAFETY: 16 floats (asserted).
        let b = unsafe { _mm512_loadu_ps(bias.as_ptr()) };
        let zero = _mm512_setzero_ps();
        for line in run.chunks_exact_mut(16) {
            // SAFETY: a line is 16 floats.
            unsafe {
                let v = _mm512_add_ps(_mm512_loadu_ps(line.as_ptr()), b);
                _mm512_storeu_ps(line.as_mut_ptr(), _mm512_max_ps(v, zero));
            }
        }
    }

    /// Lines of 16 `L`s widened to f32 into `dst`, `bias` added and, if `relu`, clamped at 0.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn widen_lines<L: Lane>(
        src: &[L],
        dst: &mut [MaybeUninit<f32>],
        bias: &[f32],
        relu: bool,
    ) {
        assert!(L::BF16 && bias.len() == 16 && src.len() == dst.len());
        assert!(src.len().is_multiple_of(16));
        // SAFETY: 16 floats (asserted).
        let b = unsafe { _mm512_loadu_ps(bias.as_ptr()) };
        let zero = _mm512_setzero_ps();
        for k in (0..src.len()).step_by(16) {
            // SAFETY: positions k..k + 16 are inside both slices (asserted); bf16 is the top half
            // of an f32.
            unsafe {
                let half = _mm256_loadu_si256(src.as_ptr().add(k).cast());
                let wide = _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(half));
                let mut v = _mm512_add_ps(_mm512_castsi512_ps(wide), b);
                if relu {
                    v = _mm512_max_ps(v, zero);
                }
                _mm512_storeu_ps(dst.as_mut_ptr().add(k).cast(), v);
            }
        }
    }

    /// ReLU's gradient on lines of 16 (`grad` where `y > 0`, else 0) into `dst`, and each lane's
    /// sum.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn relu_gradient_lines(
        dst: &mut [MaybeUninit<f32>],
        (grad, y): (&[f32], &[f32]),
    ) -> [f32; 16] {
        assert!(dst.len().is_multiple_of(16) && grad.len() == dst.len() && y.len() == dst.len());
        let (zero, mut acc) = (_mm512_setzero_ps(), _mm512_setzero_ps());
        for k in (0..dst.len()).step_by(16) {
            // SAFETY: positions k..k + 16 are inside all three slices (asserted).
            unsafe {
                let g = _mm512_loadu_ps(grad.as_ptr().add(k));
                let up = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(_mm512_loadu_ps(y.as_ptr().add(k)), zero);
                let v = _mm512_maskz_mov_ps(up, g);
                _mm512_storeu_ps(dst.as_mut_ptr().add(k).cast(), v);
                acc = _mm512_add_ps(acc, v);
            }
        }
        let mut sums = [0f32; 16];
        // SAFETY: 16 floats.
        unsafe { _mm512_storeu_ps(sums.as_mut_ptr(), acc) };
        sums
    }

    /// The 16 lines of 16 `L`s in `lines` as 16 rows of f32: `tile[l][i] = lines[16 i + l]`.
    ///
    /// # Safety
    /// The CPU has AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn load_tile<L: Lane>(lines: &[L], tile: &mut [[f32; 16]; 16]) {
        assert_eq!(lines.len(), 256);
        let r: [__m512; 16] = std::array::from_fn(|i| {
            // SAFETY: line i's 16 values are inside `lines` (asserted above).
            unsafe {
                let at = lines.as_ptr().add(16 * i);
                if L::BF16 {
                    // bf16 is the top half of an f32.
                    let half = _mm256_loadu_si256(at.cast());
                    _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(half)))
                } else {
                    _mm512_loadu_ps(at.cast())
                }
            }
        });
        for (row, v) in tile.iter_mut().zip(transpose(r)) {
            // SAFETY: a row is 16 f32s.
            unsafe { _mm512_storeu_ps(row.as_mut_ptr(), v) };
        }
    }

    /// 16 `L`s from the lanes of `v` into `dst` (16 long): f32 as they are, bf16 rounded to
    /// nearest even as [`half::bf16::from_f32`] rounds (NaN stays a quiet NaN).
    #[target_feature(enable = "avx512f")]
    unsafe fn store_line<L: Lane>(v: __m512, dst: &mut [MaybeUninit<L>]) {
        assert_eq!(dst.len(), 16);
        if L::BF16 {
            let bits = _mm512_castps_si512(v);
            let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(bits), _mm512_set1_epi32(1));
            let rounded = _mm512_add_epi32(bits, _mm512_add_epi32(lsb, _mm512_set1_epi32(0x7fff)));
            let quiet = _mm512_or_si512(bits, _mm512_set1_epi32(0x40 << 16));
            let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(v, v);
            let chosen = _mm512_mask_blend_epi32(nan, rounded, quiet);
            let half = _mm512_cvtepi32_epi16(_mm512_srli_epi32::<16>(chosen));
            // SAFETY: 16 bf16s, 32 bytes, fit in `dst`.
            unsafe { _mm256_storeu_si256(dst.as_mut_ptr().cast(), half) };
        } else {
            // SAFETY: 16 f32s fit in `dst`.
            unsafe { _mm512_storeu_ps(dst.as_mut_ptr().cast(), v) };
        }
    }

    /// The 16 × 16 transpose: lane j of row l becomes lane l of line j (unpack, shuffle within
    /// 128-bit lanes, then two rounds across them).
    #[target_feature(enable = "avx512f")]
    fn transpose(r: [__m512; 16]) -> [__m512; 16] {
        let mut t = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
        }
        let mut u = [_mm512_setzero_ps(); 16];
        for i in 0..4 {
            let (a, b, c, d) = (t[4 * i], t[4 * i + 1], t[4 * i + 2], t[4 * i + 3]);
            u[4 * i] = _mm512_shuffle_ps::<0x44>(a, c);
            u[4 * i + 1] = _mm512_shuffle_ps::<0xee>(a, c);
            u[4 * i + 2] = _mm512_shuffle_ps::<0x44>(b, d);
            u[4 * i + 3] = _mm512_shuffle_ps::<0xee>(b, d);
        }
        let mut v = [_mm512_setzero_ps(); 16];
        for h in 0..2 {
            for i in 0..4 {
                let (a, b) = (u[8 * h + i], u[8 * h + 4 + i]);
                v[8 * h + i] = _mm512_shuffle_f32x4::<0x88>(a, b);
                v[8 * h + 4 + i] = _mm512_shuffle_f32x4::<0xdd>(a, b);
            }
        }
        let mut out = [_mm512_setzero_ps(); 16];
        for i in 0..8 {
            out[i] = _mm512_shuffle_f32x4::<0x88>(v[i], v[8 + i]);
            out[8 + i] = _mm512_shuffle_f32x4::<0xdd>(v[i], v[8 + i]);
        }
        out
    }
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

    /// Channel-major index → blocked index, straight from the layout's definition.
    fn blocked_index(g: ChannelBlocks, c: usize, i: usize, p: usize) -> usize {
        ((i * (g.channels / g.block) + c / g.block) * g.plane + p) * g.block + c % g.block
    }

    fn shapes() -> Vec<ChannelBlocks> {
        let mut all = Vec::new();
        for (block, channels) in [(16, 32), (16, 16), (8, 24), (4, 8)] {
            for (n, plane) in [(1, 1), (5, 7), (33, 16)] {
                all.push(ChannelBlocks {
                    n,
                    channels,
                    plane,
                    block,
                });
            }
        }
        all
    }

    #[test]
    fn bias_act_unblocked_reads_every_element_from_its_blocked_place() {
        for g in shapes() {
            let x: Vec<f32> = (0..g.len()).map(|i| ((i as f32) * 0.37).sin()).collect();
            let x16: Vec<half::bf16> = x.iter().map(|&v| half::bf16::from_f32(v)).collect();
            let bias: Vec<f32> = (0..g.channels).map(|c| c as f32 * 0.01 - 0.1).collect();
            for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
                let out = bias_act_unblocked(&x, g, &bias, act);
                let out16 = bias_act_unblocked(&x16, g, &bias, act);
                for (c, &b) in bias.iter().enumerate() {
                    for i in 0..g.n {
                        for p in 0..g.plane {
                            let at = c * g.n * g.plane + i * g.plane + p;
                            let src = blocked_index(g, c, i, p);
                            assert_eq!(out[at], act.apply(x[src] + b), "{g:?} {act:?}");
                            assert_eq!(out16[at], act.apply(x16[src].to_f32() + b));
                        }
                    }
                }
            }
        }
    }

    /// The in-layout kernels of linked maps against the definition, on blocks of 16 (AVX-512's
    /// kernels where the CPU has it), 8 (AVX2's oneDNN layouts) and 4 (the generic loop).
    #[test]
    fn blocked_kernels_apply_each_channels_bias_and_sum_each_channels_gradient() {
        for g in shapes() {
            let x: Vec<f32> = (0..g.len()).map(|i| ((i as f32) * 0.37).sin()).collect();
            let x16: Vec<half::bf16> = x.iter().map(|&v| half::bf16::from_f32(v)).collect();
            let grad: Vec<f32> = (0..g.len()).map(|i| ((i as f32) * 0.53).cos()).collect();
            let bias: Vec<f32> = (0..g.channels).map(|c| c as f32 * 0.01 - 0.1).collect();
            // The channel of each blocked position.
            let channel = |k: usize| {
                (k / (g.block * g.plane) % (g.channels / g.block)) * g.block + k % g.block
            };
            for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
                let case = (g, act);
                let mut y = x.clone();
                bias_act_blocked(&mut y, g, &bias, act);
                let widened = widen_blocked(&x16, g, Some((&bias, act)));
                for k in 0..g.len() {
                    let b = bias[channel(k)];
                    assert_eq!(y[k], act.apply(x[k] + b), "{case:?} at {k}");
                    assert_eq!(
                        widened[k],
                        act.apply(x16[k].to_f32() + b),
                        "{case:?} at {k}"
                    );
                }
                let plain = widen_blocked(&x16, g, None);
                assert!(
                    plain.iter().zip(&x16).all(|(&w, v)| w == v.to_f32()),
                    "{case:?}"
                );
                let (pre, sums) = act_backward_in_blocks(&grad, &y, g, act);
                let mut exact = vec![0f64; g.channels];
                for k in 0..g.len() {
                    let v = act.gradient(grad[k], y[k]);
                    assert_eq!(pre[k], v, "{case:?} at {k}");
                    exact[channel(k)] += v as f64;
                }
                for (c, (&sum, &e)) in sums.iter().zip(&exact).enumerate() {
                    assert!(
                        (sum as f64 - e).abs() <= 1e-5 * (1.0 + e.abs()),
                        "{case:?} channel {c}: {sum} against {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn act_backward_blocked_writes_every_element_to_its_blocked_place_and_sums_channels() {
        for g in shapes() {
            let grad: Vec<f32> = (0..g.len()).map(|i| ((i as f32) * 0.731).sin()).collect();
            let y: Vec<f32> = (0..g.len())
                .map(|i| 0.5 + 0.45 * (i as f32 * 0.3).cos())
                .collect();
            for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
                // NaN where the kernel wrote nothing, which no expected value equals.
                let mut a = vec![std::mem::MaybeUninit::new(half::bf16::NAN); g.len()];
                let mut b = vec![std::mem::MaybeUninit::new(f32::NAN); g.len()];
                let sums = act_backward_blocked(&grad, &y, g, act, &mut a, Some(&mut b));
                let mut alone = vec![std::mem::MaybeUninit::new(f32::NAN); g.len()];
                let same = act_backward_blocked::<f32, f32>(&grad, &y, g, act, &mut alone, None);
                assert_eq!(
                    sums, same,
                    "{g:?} {act:?}: the sums do not depend on the outputs"
                );
                let (pre, exact_sums) = act_backward(&grad, &y, g.channels, act);
                for c in 0..g.channels {
                    for i in 0..g.n {
                        for p in 0..g.plane {
                            let v = pre[c * g.n * g.plane + i * g.plane + p];
                            let at = blocked_index(g, c, i, p);
                            // SAFETY: initialised above (to NaN).
                            let (a, b, alone) = unsafe {
                                (
                                    a[at].assume_init(),
                                    b[at].assume_init(),
                                    alone[at].assume_init(),
                                )
                            };
                            assert_eq!(b, v, "{g:?} {act:?} c {c} i {i} p {p}");
                            assert_eq!(alone, v);
                            assert_eq!(a, half::bf16::from_f32(v));
                        }
                    }
                    let magnitude: f32 = (0..g.n * g.plane)
                        .map(|k| pre[c * g.n * g.plane + k].abs())
                        .sum();
                    assert!(
                        (sums[c] - exact_sums[c]).abs() <= 1e-5 * magnitude.max(1e-30),
                        "{g:?} {act:?} channel {c}: {} against {}",
                        sums[c],
                        exact_sums[c]
                    );
                }
            }
        }
    }
}
