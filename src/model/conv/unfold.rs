//! im2col and col2im: an image `[C, N, H, W]` and its column matrix, stride-2 pixel pairs read and
//! written together.

use super::ConvGeometry;
use crate::model::fused::for_each_chunk;
use crate::model::onednn;
use std::mem::MaybeUninit;

/// Sizes of one im2col/col2im pairing: an image `[C, N, H, W]` and its column matrix
/// `[C·K·K, N·OH·OW]`, where tap (kh, kw) of output pixel (oh, ow) reads image pixel
/// (s·oh + kh - p, s·ow + kw - p).
#[derive(Debug, Clone, Copy)]
pub(super) struct Unfold {
    pub(super) g: ConvGeometry,
    pub(super) c: usize,
    pub(super) n: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) oh: usize,
    pub(super) ow: usize,
}

impl Unfold {
    /// The convolution from this image to `out_channels` channels at the column positions.
    pub(super) fn conv_shape(
        &self,
        out_channels: usize,
        compute: onednn::Compute,
    ) -> onednn::ConvShape {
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

    pub(super) fn cols_shape(&self) -> (usize, usize) {
        let k = self.g.kernel;
        (self.c * k * k, self.n * self.oh * self.ow)
    }

    /// For output index `o` and tap `t`, the image index `s·o + t - p` if it is inside `0..size`.
    #[inline]
    pub(super) fn source(&self, o: usize, t: usize, size: usize) -> Option<usize> {
        (o * self.g.stride + t)
            .checked_sub(self.g.padding)
            .filter(|&i| i < size)
    }

    /// The output indices `o < outs` whose tap `t` lands inside the image (`0 ≤ s·o + t - p < size`),
    /// and the image index of the first one, so that the inner loops run without bounds tests.
    #[inline]
    pub(super) fn inside(
        &self,
        t: usize,
        size: usize,
        outs: usize,
    ) -> (std::ops::Range<usize>, usize) {
        let (s, p) = (self.g.stride, self.g.padding);
        let lo = p.saturating_sub(t).div_ceil(s);
        let hi = match (size + p).checked_sub(t + 1) {
            Some(last) => (last / s + 1).min(outs),
            None => 0,
        };
        let lo = lo.min(hi);
        (lo..hi, (lo * s + t).saturating_sub(p).min(size))
    }

    /// Whether this is a CKNet layer's geometry (kernel 4, stride 2, padding 1) at the sizes it
    /// gives (`oh = h / 2`, `ow = w / 2`), which the row-at-a-time passes below take.
    fn halves(&self) -> bool {
        self.g == ConvGeometry::HALVING
            && self.oh == self.h / 2
            && self.ow == self.w / 2
            && self.oh > 0
            && self.ow > 0
    }

    pub(super) fn im2col<T: Copy + Default + Send + Sync>(&self, x: &[T]) -> Vec<T> {
        if self.halves() {
            return self.im2col_halving(x);
        }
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

    pub(super) fn col2im<T: Copy + Default + Send + Sync + std::ops::AddAssign>(
        &self,
        cols: &[T],
    ) -> Vec<T> {
        if self.halves() {
            return self.col2im_halving(cols);
        }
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

    /// [`Unfold::im2col`] for [`Unfold::halves`]: each image row read once into the four rows of
    /// its (channel, kh), one task per (channel, kh). The generic pass spent most of its time on
    /// per-row bookkeeping at these layers' short rows (16 down to 2 pixels at 32×32).
    fn im2col_halving<T: Copy + Default + Send + Sync>(&self, x: &[T]) -> Vec<T> {
        let (rows, cols) = self.cols_shape();
        let (plane, block) = (self.h * self.w, self.oh * self.ow);
        let mut out = Vec::<T>::with_capacity(rows * cols);
        for_each_chunk(
            &mut out.spare_capacity_mut()[..rows * cols],
            4 * cols,
            |ckh, four| {
                let (c, kh) = (ckh / 4, ckh % 4);
                let (d0, rest) = four.split_at_mut(cols);
                let (d1, rest) = rest.split_at_mut(cols);
                let (d2, d3) = rest.split_at_mut(cols);
                for n in 0..self.n {
                    let image = &x[(c * self.n + n) * plane..][..plane];
                    for oh in 0..self.oh {
                        let at = n * block + oh * self.ow;
                        let dst = [&mut *d0, &mut *d1, &mut *d2, &mut *d3]
                            .map(|d| &mut d[at..at + self.ow]);
                        match (2 * oh + kh).checked_sub(1).filter(|&ih| ih < self.h) {
                            Some(ih) => unfold_row(&image[ih * self.w..][..self.w], dst),
                            None => dst.into_iter().flatten().for_each(|d| {
                                d.write(T::default());
                            }),
                        }
                    }
                }
            },
        );
        // SAFETY: every (channel, kh) task wrote its four rows in full: each (n, oh) segment of
        // each of them is written by `unfold_row` or zeroed.
        unsafe { out.set_len(rows * cols) };
        out
    }

    /// [`Unfold::col2im`] for [`Unfold::halves`]: each image row gathered from the (at most two)
    /// (kh, oh) of the column matrix that land on it, one task per (channel, image) plane.
    fn col2im_halving<T: Copy + Default + Send + Sync + std::ops::AddAssign>(
        &self,
        cols: &[T],
    ) -> Vec<T> {
        let ncols = self.cols_shape().1;
        let block = self.oh * self.ow;
        let mut out = vec![T::default(); self.c * self.n * self.h * self.w];
        for_each_chunk(&mut out, self.h * self.w, |cn, plane| {
            let (c, n) = (cn / self.n, cn % self.n);
            for (ih, dst) in plane.chunks_exact_mut(self.w).enumerate() {
                // Row ih = 2·oh + kh - 1: kh = (ih + 1) % 2 at oh = (ih + 1) / 2, and kh + 2 at oh - 1.
                let below = ih + 1;
                let (a, b) = (below / 2, below % 2);
                for (kh, oh) in [(b, Some(a)), (b + 2, a.checked_sub(1))] {
                    let Some(oh) = oh.filter(|&oh| oh < self.oh) else {
                        continue;
                    };
                    let at = n * block + oh * self.ow;
                    let row = |kw: usize| &cols[(c * 16 + kh * 4 + kw) * ncols + at..][..self.ow];
                    fold_row(dst, [row(0), row(1), row(2), row(3)]);
                }
            }
        });
        out
    }
}

/// One image row `src` (`w` pixels) into its four column-matrix rows `d[kw]` of `w / 2` entries,
/// `d[kw][j] = src[2j + kw - 1]` (zero outside the row): the odd pixels shifted right, the even
/// ones, the odd ones, the even ones shifted left.
#[inline]
fn unfold_row<T: Copy + Default>(src: &[T], [d0, d1, d2, d3]: [&mut [MaybeUninit<T>]; 4]) {
    let (pairs, rest) = src.as_chunks::<2>();
    let ow = d1.len();
    let pairs = &pairs[..ow];
    for ((a, b), p) in d1.iter_mut().zip(d2.iter_mut()).zip(pairs) {
        a.write(p[0]);
        b.write(p[1]);
    }
    d0[0].write(T::default());
    for (d, p) in d0[1..].iter_mut().zip(pairs) {
        d.write(p[1]);
    }
    for (d, p) in d3.iter_mut().zip(&pairs[1..]) {
        d.write(p[0]);
    }
    // The last tap reads the row's odd last pixel when the width is odd, the padding when even.
    d3[ow - 1].write(rest.first().copied().unwrap_or_default());
}

/// The adjoint of [`unfold_row`]: the four column-matrix rows `r[kw]` of `w / 2` entries added
/// into the image row `dst` (`w` pixels), `dst[2j + kw - 1] += r[kw][j]`.
#[inline]
fn fold_row<T: Copy + std::ops::AddAssign>(dst: &mut [T], [r0, r1, r2, r3]: [&[T]; 4]) {
    let (pairs, rest) = dst.as_chunks_mut::<2>();
    let ow = r1.len();
    let pairs = &mut pairs[..ow];
    for ((p, &a), &b) in pairs.iter_mut().zip(r1).zip(r2) {
        p[0] += a;
        p[1] += b;
    }
    for (p, &v) in pairs.iter_mut().zip(&r0[1..]) {
        p[1] += v;
    }
    for (p, &v) in pairs[1..].iter_mut().zip(r3) {
        p[0] += v;
    }
    if let Some(last) = rest.first_mut() {
        *last += r3[ow - 1];
    }
}

/// `dst[j] = src[s·j]` for every `j` (`src` holds at least `s·(dst.len() - 1) + 1` elements): every
/// s-th pixel of an image row into a column-matrix row. Stride 2, every CKNet layer's, reads
/// fixed-size pairs, a loop the compiler unrolls with no chunk length to test per pixel (im2col
/// fell from 13.8 % to 11.8 % of a built-in f32 32×32 training step's `perf` samples); other strides
/// take the first element of each s-chunk (chunks, not step_by, whose per-element arithmetic
/// showed in perf).
#[inline]
pub(super) fn gather_strided<T: Copy>(dst: &mut [MaybeUninit<T>], src: &[T], s: usize) {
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
pub(super) fn scatter_add_strided<T: Copy + std::ops::AddAssign>(
    dst: &mut [T],
    src: &[T],
    s: usize,
) {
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
