//! The decoder's frame layer: a transposed convolution to the image's one or two channels,
//! computed directly from its input in whichever layout it arrives — channel-major, or linked in
//! oneDNN's channel-blocked layout ([`onednn::Link`]).
//!
//! oneDNN runs a one- or two-channel image's passes at a fraction of its rate (docs/NOTES.md,
//! "Kernel choices"), and the built-in route — the input made channel-major, a gemm to a column
//! matrix with a dozen rows, col2im — wrote a column matrix 16× the output and, for a linked input,
//! reordered it first. Here each input pixel's channels are read where they lie and multiplied into
//! the pixel's taps (one vector of K·K per output channel), eight pixels side by side, which are
//! added into the output plane; the weight gradient is the same walk with the output gradient's
//! taps, eight channels side by side. Images run in parallel; the weight gradient's parts are added
//! in a fixed order, so that training stays reproducible.
//!
//! The encoder's first layer, a convolution from the one- or two-channel image, is this layer's
//! adjoint: its weight gradient is [`FrameLayer::weight_gradient`] with the roles swapped (its
//! output gradient, linked or channel-major, where the frame layer reads its input; the image where
//! the frame layer reads its output gradient).

use super::unfold::Unfold;
use crate::model::fused::{ChannelBlocks, Real, PARALLEL_MIN};
use crate::model::onednn;
use rayon::prelude::*;

/// The kernel sizes [`FrameLayer`] runs (the only one CKNet's layers have, `ConvGeometry::HALVING`).
const KERNEL: usize = 4;
const TAPS: usize = KERNEL * KERNEL;
/// Images whose weight-gradient terms are summed together before the parts are added in order.
const IMAGES_PER_PART: usize = 8;

/// Where channel `c` of pixel `p` of image `n` lies in an input map `[C, N, H, W]`: at
/// `n · image + p · pixel + offset[c]`.
#[derive(Debug, Clone)]
struct MapLayout {
    image: usize,
    pixel: usize,
    offsets: Vec<usize>,
}

impl MapLayout {
    /// Channel-major `[C, N, plane]`.
    fn channel_major(c: usize, n: usize, plane: usize) -> Self {
        Self {
            image: plane,
            pixel: 1,
            offsets: (0..c).map(|c| c * n * plane).collect(),
        }
    }

    /// oneDNN's channel-blocked `[N, C / block, plane, block]`.
    fn blocked(g: ChannelBlocks) -> Self {
        let (plane, block) = (g.plane, g.block);
        Self {
            image: g.channels * plane,
            pixel: block,
            offsets: (0..g.channels)
                .map(|c| (c / block) * plane * block + c % block)
                .collect(),
        }
    }

    /// Image `n`'s channels from pixel `p` on: channel `c` of pixel `p + k` at
    /// `x[start + offsets[c] + k · pixel]`.
    fn view<'a, T>(&'a self, x: &'a [T], (n, p): (usize, usize)) -> Strided<'a, T> {
        Strided {
            x,
            start: n * self.image + p * self.pixel,
            offsets: &self.offsets,
            pixel: self.pixel,
        }
    }
}

/// Values `x[start + offsets[i] + k · pixel]` (channel `i`, pixel `k`) of a map.
#[derive(Clone, Copy)]
struct Strided<'a, T> {
    x: &'a [T],
    start: usize,
    offsets: &'a [usize],
    pixel: usize,
}

impl<T: Copy> Strided<'_, T> {
    /// Whether pixels `0..pixels` of every channel are inside `x`.
    fn holds(&self, pixels: usize) -> bool {
        let last = self
            .offsets
            .iter()
            .max()
            .map(|&o| self.start + o + (pixels.max(1) - 1) * self.pixel);
        last.is_none_or(|last| last < self.x.len())
    }

    #[inline(always)]
    fn at(&self, i: usize, k: usize) -> T {
        self.x[self.start + self.offsets[i] + k * self.pixel]
    }
}

/// A frame layer of a given geometry and input layout.
pub(super) struct FrameLayer {
    /// The layer as its unfold sees it: the output is the image (`c` channels, `h × w`), the input
    /// pixels the column positions (`oh × ow`).
    unfold: Unfold,
    in_channels: usize,
    layout: MapLayout,
}

impl FrameLayer {
    /// The frame layer of `unfold` (a transposed layer's: [`super::ConvTranspose2d`]) reading
    /// `in_channels` channels laid out as `blocks` says (`None`: channel-major), if this kernel
    /// runs it: a kernel of 4 and at most two output channels.
    pub(super) fn new(
        unfold: Unfold,
        in_channels: usize,
        blocks: Option<ChannelBlocks>,
    ) -> Option<Self> {
        if !Self::runs(&unfold) {
            return None;
        }
        let plane = unfold.oh * unfold.ow;
        let layout = match blocks {
            Some(g) if g.channels == in_channels && g.plane == plane && g.n == unfold.n => {
                MapLayout::blocked(g)
            }
            Some(_) => return None,
            None => MapLayout::channel_major(in_channels, unfold.n, plane),
        };
        Some(Self {
            unfold,
            in_channels,
            layout,
        })
    }

    /// [`FrameLayer::new`] for a map lying as `link` says (`None`: channel-major).
    pub(super) fn reading(
        unfold: Unfold,
        in_channels: usize,
        link: Option<onednn::Link>,
    ) -> candle_core::Result<Option<Self>> {
        let blocks = link.map(onednn::linked_blocks).transpose()?;
        Ok(Self::new(unfold, in_channels, blocks))
    }

    /// Whether this kernel runs the layer of `unfold`: a kernel of 4, at most two image channels.
    pub(super) fn runs(unfold: &Unfold) -> bool {
        unfold.g.kernel == KERNEL && unfold.c <= 2 && unfold.oh > 0 && unfold.ow > 0
    }

    /// The output plane with a margin: `(oh - 1)·s + K` rows of `(ow - 1)·s + K`, so that every tap
    /// of every input pixel lands inside it, `(iy, ix)`'s tap `(ky, kx)` at row `iy·s + ky`, column
    /// `ix·s + kx`; the output's row `y` is the margin's row `y + padding`.
    fn margin(&self) -> (usize, usize) {
        let u = &self.unfold;
        let s = u.g.stride;
        ((u.oh - 1) * s + KERNEL, (u.ow - 1) * s + KERNEL)
    }

    /// The output's positions in the margin: `(margin row, output row)` pairs.
    fn inside(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        let u = &self.unfold;
        let (rows, _) = self.margin();
        (0..u.h).filter_map(move |y| Some((y + u.g.padding, y)).filter(|(m, _)| *m < rows))
    }

    /// Where an output row's columns lie in the margin's row: `(first column, count)` (the
    /// columns past the margin receive no tap).
    fn columns(&self) -> (usize, usize) {
        let u = &self.unfold;
        let (_, cols) = self.margin();
        let p = u.g.padding;
        (p, u.w.min(cols.saturating_sub(p)))
    }

    /// The layer's output before bias and activation, channel-major `[OC, N, H, W]`, from `x` and
    /// the weight `[IC, OC, K, K]`.
    pub(super) fn forward<T: Real>(&self, x: &[T], weight: &[T]) -> Vec<T> {
        let u = &self.unfold;
        let (oc, out_plane) = (u.c, u.h * u.w);
        // Each output channel's weights, a row of taps per input channel.
        let rows: Vec<Vec<[T; TAPS]>> = (0..oc)
            .map(|o| {
                let tap_row = |c: usize| -> [T; TAPS] {
                    std::array::from_fn(|t| weight[(c * oc + o) * TAPS + t])
                };
                (0..self.in_channels).map(tap_row).collect()
            })
            .collect();
        let isa = Isa::here();
        let mut y = vec![T::zero(); oc * u.n * out_plane];
        let plane = |(i, out): (usize, &mut [T])| {
            let (o, n) = (i / u.n, i % u.n);
            self.forward_plane(isa, (x, &rows[o]), n, out);
        };
        if y.len() >= PARALLEL_MIN {
            y.par_chunks_mut(out_plane).enumerate().for_each(plane);
        } else {
            y.chunks_mut(out_plane).enumerate().for_each(plane);
        }
        y
    }

    /// Output channel `o`'s plane of image `n` (`rows`: that channel's weights), into `out`.
    fn forward_plane<T: Real>(
        &self,
        isa: Isa,
        (x, rows): (&[T], &[[T; TAPS]]),
        n: usize,
        out: &mut [T],
    ) {
        let u = &self.unfold;
        let (margin_rows, cols) = self.margin();
        let s = u.g.stride;
        let mut sums = vec![T::zero(); margin_rows * cols];
        let mut taps = [[T::zero(); TAPS]; GROUP];
        for iy in 0..u.oh {
            for ix0 in (0..u.ow).step_by(GROUP) {
                let group = GROUP.min(u.ow - ix0);
                let pixels = self.layout.view(x, (n, iy * u.ow + ix0));
                group_taps(isa, rows, (pixels, group), &mut taps);
                for (q, acc) in taps.iter().take(group).enumerate() {
                    for (ky, line) in acc.chunks_exact(KERNEL).enumerate() {
                        let at = (iy * s + ky) * cols + (ix0 + q) * s;
                        for (m, &t) in sums[at..at + KERNEL].iter_mut().zip(line) {
                            *m += t;
                        }
                    }
                }
            }
        }
        let (m0, count) = self.columns();
        for (m, row) in self.inside() {
            out[row * u.w..][..count].copy_from_slice(&sums[m * cols + m0..][..count]);
        }
    }

    /// The weight's gradient `[IC, OC, K, K]` from `x` and the channel-major gradient `gy` of the
    /// output before its activation.
    pub(super) fn weight_gradient<T: Real>(&self, x: &[T], gy: &[T]) -> Vec<T> {
        let u = &self.unfold;
        let (oc, ic) = (u.c, self.in_channels);
        let isa = Isa::here();
        // Parts of a fixed number of images summed in order, so that the gradient depends neither
        // on rayon's scheduling nor on the number of threads.
        let starts: Vec<usize> = (0..u.n).step_by(IMAGES_PER_PART).collect();
        let part_at =
            |n0: usize| self.gradient_part(isa, (x, gy), n0..(n0 + IMAGES_PER_PART).min(u.n));
        let parts: Vec<_> = if u.n * u.h * u.w >= PARALLEL_MIN {
            starts.into_par_iter().map(part_at).collect()
        } else {
            starts.into_iter().map(part_at).collect()
        };
        let mut sums = vec![[T::zero(); TAPS]; ic * oc];
        for part in parts {
            for (a, b) in sums.iter_mut().zip(&part) {
                for (a, &b) in a.iter_mut().zip(b) {
                    *a += b;
                }
            }
        }
        sums.into_iter().flatten().collect()
    }

    /// Images `range`'s part of the weight gradient, `[IC · OC]` rows of taps: each output
    /// gradient plane put in the margin (zero around the image), each input pixel's taps read from
    /// it, then each group of channels' values times them, summed over the pixels.
    fn gradient_part<T: Real>(
        &self,
        isa: Isa,
        (x, gy): (&[T], &[T]),
        range: std::ops::Range<usize>,
    ) -> Vec<[T; TAPS]> {
        let u = &self.unfold;
        let (oc, ic, plane) = (u.c, self.in_channels, u.oh * u.ow);
        let out_plane = u.h * u.w;
        let (rows, cols) = self.margin();
        let s = u.g.stride;
        let mut sums = vec![[T::zero(); TAPS]; ic * oc];
        let mut margin = vec![T::zero(); rows * cols];
        let mut taps = vec![[T::zero(); TAPS]; plane];
        let (m0, count) = self.columns();
        for n in range {
            for o in 0..oc {
                let g = &gy[(o * u.n + n) * out_plane..][..out_plane];
                for (m, row) in self.inside() {
                    margin[m * cols + m0..][..count].copy_from_slice(&g[row * u.w..][..count]);
                }
                for (p, tap) in taps.iter_mut().enumerate() {
                    let (iy, ix) = (p / u.ow, p % u.ow);
                    *tap = std::array::from_fn(|t| {
                        margin[(iy * s + t / KERNEL) * cols + ix * s + t % KERNEL]
                    });
                }
                // GROUP channels at a time, their sums independent of each other.
                let mut acc = [[T::zero(); TAPS]; GROUP];
                let image = self.layout.view(x, (n, 0));
                for c0 in (0..ic).step_by(GROUP) {
                    let group = GROUP.min(ic - c0);
                    let offsets = &image.offsets[c0..c0 + group];
                    let channels = Strided { offsets, ..image };
                    group_gradient(isa, &taps, channels, &mut acc);
                    for (j, a) in acc.iter().take(group).enumerate() {
                        for (s, &a) in sums[(c0 + j) * oc + o].iter_mut().zip(a) {
                            *s += a;
                        }
                    }
                }
            }
        }
        sums
    }
}

/// Pixels (forward) or channels (weight gradient) whose sums run side by side, so that the
/// vector unit has independent additions in flight.
const GROUP: usize = 8;

/// The vector instructions [`FrameLayer`]'s loops are compiled for, picked at run time.
#[derive(Debug, Clone, Copy)]
enum Isa {
    Avx512,
    Avx2,
    Baseline,
}

impl Isa {
    fn here() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Baseline
    }
}

/// `out[q] = Σ_c rows[c] · pixels(c, q)` for the first `group` of [`GROUP`] pixels: each pixel's
/// taps.
fn group_taps<T: Real>(
    isa: Isa,
    rows: &[[T; TAPS]],
    (pixels, group): (Strided<T>, usize),
    out: &mut [[T; TAPS]; GROUP],
) {
    assert!(pixels.offsets.len() == rows.len() && group <= GROUP && pixels.holds(group));
    // SAFETY (`at`): `holds` checked every read.
    #[cfg(target_arch = "x86_64")]
    if let (GROUP, Some((rows, pixels, out))) = (group, as_f32(rows, pixels, out)) {
        return x86::weighted_rows(isa, rows, |c, q| unsafe { x86::at(&pixels, c, q) }, out);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = isa;
    weighted_rows(rows, group, |c, q| pixels.at(c, q), out);
}

/// `out[j] = Σ_p channels(j, p) · taps[p]` for the channels of `channels`: their weight-gradient
/// terms over an image.
fn group_gradient<T: Real>(
    isa: Isa,
    taps: &[[T; TAPS]],
    channels: Strided<T>,
    out: &mut [[T; TAPS]; GROUP],
) {
    let group = channels.offsets.len();
    assert!(group <= GROUP && channels.holds(taps.len()));
    // SAFETY (`at`): `holds` checked every read.
    #[cfg(target_arch = "x86_64")]
    if let (GROUP, Some((taps, channels, out))) = (group, as_f32(taps, channels, out)) {
        return x86::weighted_rows(isa, taps, |p, j| unsafe { x86::at(&channels, j, p) }, out);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = isa;
    weighted_rows(taps, group, |p, j| channels.at(j, p), out);
}

/// `out[j] = Σ_i rows[i] · value(i, j)` for `j < count`, the rest of `out` zero: the sums of both
/// group kernels.
fn weighted_rows<T: Real>(
    rows: &[[T; TAPS]],
    count: usize,
    value: impl Fn(usize, usize) -> T,
    out: &mut [[T; TAPS]; GROUP],
) {
    *out = [[T::zero(); TAPS]; GROUP];
    for (i, row) in rows.iter().enumerate() {
        for (j, acc) in out.iter_mut().take(count).enumerate() {
            let v = value(i, j);
            for (a, &w) in acc.iter_mut().zip(row) {
                *a += w * v;
            }
        }
    }
}

/// The operands as f32 where `T` is f32, for the vector kernels.
#[allow(clippy::type_complexity)]
fn as_f32<'a, T: Real>(
    rows: &'a [[T; TAPS]],
    values: Strided<'a, T>,
    out: &'a mut [[T; TAPS]; GROUP],
) -> Option<(
    &'a [[f32; TAPS]],
    Strided<'a, f32>,
    &'a mut [[f32; TAPS]; GROUP],
)> {
    if T::DTYPE != candle_core::DType::F32 {
        return None;
    }
    // SAFETY: T is f32 (its dtype says so): the same memory, read as what it is.
    unsafe {
        let x = std::slice::from_raw_parts(values.x.as_ptr().cast(), values.x.len());
        Some((
            std::slice::from_raw_parts(rows.as_ptr().cast(), rows.len()),
            Strided {
                x,
                start: values.start,
                offsets: values.offsets,
                pixel: values.pixel,
            },
            &mut *(out as *mut [[T; TAPS]; GROUP]).cast(),
        ))
    }
}

/// The frame layer's vector kernel: 16 taps are one AVX-512 register or two AVX2 ones, and a
/// group's eight sums run side by side (FMA's latency hidden).
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Isa, Strided, GROUP, TAPS};
    use std::arch::x86_64::*;

    /// `v.at(i, k)` without the bounds check.
    ///
    /// # Safety
    /// The value is inside the slice.
    #[inline(always)]
    pub(super) unsafe fn at(v: &Strided<f32>, i: usize, k: usize) -> f32 {
        // SAFETY: the caller's.
        unsafe {
            *v.x.get_unchecked(v.start + *v.offsets.get_unchecked(i) + k * v.pixel)
        }
    }

    /// [`super::weighted_rows`] of a whole group on `isa`'s vector unit, or on the generic loop
    /// where the CPU has neither.
    pub(super) fn weighted_rows(
        isa: Isa,
        rows: &[[f32; TAPS]],
        value: impl Fn(usize, usize) -> f32,
        out: &mut [[f32; TAPS]; GROUP],
    ) {
        // SAFETY: `Isa::here` found the features on this CPU.
        match isa {
            Isa::Avx512 => unsafe { weighted_rows_avx512(rows, value, out) },
            Isa::Avx2 => unsafe { weighted_rows_avx2(rows, value, out) },
            Isa::Baseline => super::weighted_rows(rows, GROUP, value, out),
        }
    }

    /// One kernel per vector width: the taps in pieces of `$lanes`, a piece's eight sums side by
    /// side.
    macro_rules! kernel {
        ($name:ident, $features:literal, $vec:ty, $lanes:literal, $zero:ident, $loadu:ident,
         $storeu:ident, $set1:ident, $fmadd:ident) => {
            /// # Safety
            /// The CPU has the features.
            #[target_feature(enable = $features)]
            unsafe fn $name(
                rows: &[[f32; TAPS]],
                value: impl Fn(usize, usize) -> f32,
                out: &mut [[f32; TAPS]; GROUP],
            ) {
                for piece in (0..TAPS).step_by($lanes) {
                    let mut acc: [$vec; GROUP] = [$zero(); GROUP];
                    for (i, row) in rows.iter().enumerate() {
                        // SAFETY: `piece + $lanes ≤ 16`, a row's length.
                        let w = unsafe { $loadu(row.as_ptr().add(piece)) };
                        for (j, a) in acc.iter_mut().enumerate() {
                            *a = $fmadd(w, $set1(value(i, j)), *a);
                        }
                    }
                    for (o, a) in out.iter_mut().zip(acc) {
                        // SAFETY: as above.
                        unsafe { $storeu(o.as_mut_ptr().add(piece), a) };
                    }
                }
            }
        };
    }

    kernel!(
        weighted_rows_avx512,
        "avx512f",
        __m512,
        16,
        _mm512_setzero_ps,
        _mm512_loadu_ps,
        _mm512_storeu_ps,
        _mm512_set1_ps,
        _mm512_fmadd_ps
    );
    kernel!(
        weighted_rows_avx2,
        "avx2,fma",
        __m256,
        8,
        _mm256_setzero_ps,
        _mm256_loadu_ps,
        _mm256_storeu_ps,
        _mm256_set1_ps,
        _mm256_fmadd_ps
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every instruction set this CPU has: the AVX-512 machines also run the AVX2 kernels here,
    /// which an AVX2-only machine would take.
    fn isas_here() -> Vec<Isa> {
        let mut isas = vec![Isa::Baseline];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                isas.push(Isa::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                isas.push(Isa::Avx512);
            }
        }
        isas
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len as u32)
            .map(|i| {
                ((i.wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    /// The vector kernels give each group's sums as the definition does (to f32 rounding: FMA
    /// against a multiply and an add), whole groups and part ones, from strided values.
    #[test]
    fn group_kernels_of_every_instruction_set_sum_as_defined() {
        let (channels, pixels, pixel) = (12, 40, 3);
        let offsets: Vec<usize> = (0..channels).map(|c| c * (pixels * pixel + 1)).collect();
        let x = values(channels * (pixels * pixel + 1), 1);
        let rows: Vec<[f32; TAPS]> = values(channels * TAPS, 2)
            .chunks_exact(TAPS)
            .map(|r| r.try_into().unwrap())
            .collect();
        let taps: Vec<[f32; TAPS]> = values(pixels * TAPS, 3)
            .chunks_exact(TAPS)
            .map(|r| r.try_into().unwrap())
            .collect();
        let view = |start, offsets| Strided {
            x: &x,
            start,
            offsets,
            pixel,
        };
        let close = |got: &[[f32; TAPS]; GROUP], want: &dyn Fn(usize, usize) -> f64, n: usize| {
            for (j, row) in got.iter().take(n).enumerate() {
                for (t, &g) in row.iter().enumerate() {
                    let w = want(j, t);
                    assert!(
                        (g as f64 - w).abs() < 1e-5 * (1.0 + w.abs()),
                        "{j} {t}: {g} vs {w}"
                    );
                }
            }
        };
        for isa in isas_here() {
            for group in [GROUP, 3] {
                let start = 5;
                let mut out = [[0f32; TAPS]; GROUP];
                group_taps(isa, &rows, (view(start, &offsets), group), &mut out);
                let want = |q: usize, t: usize| -> f64 {
                    (0..channels)
                        .map(|c| rows[c][t] as f64 * x[start + offsets[c] + q * pixel] as f64)
                        .sum()
                };
                close(&out, &want, group);
                let chosen = &offsets[2..2 + group];
                group_gradient(isa, &taps, view(start, chosen), &mut out);
                let want = |j: usize, t: usize| -> f64 {
                    (0..pixels)
                        .map(|p| taps[p][t] as f64 * x[start + chosen[j] + p * pixel] as f64)
                        .sum()
                };
                close(&out, &want, group);
            }
        }
    }
}
