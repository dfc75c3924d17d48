//! im2col and col2im: an image `[C, N, H, W]` and its column matrix, stride-2 pixel pairs read and
//! written together.

use super::ConvGeometry;
use crate::model::fused::for_each_chunk;
use crate::model::onednn;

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

    pub(super) fn im2col<T: Copy + Default + Send + Sync>(&self, x: &[T]) -> Vec<T> {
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

    pub(super) fn col2im<T: Copy + Default + Send + Sync + std::ops::AddAssign>(
        &self,
        cols: &[T],
    ) -> Vec<T> {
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
pub(super) fn gather_strided<T: Copy>(dst: &mut [std::mem::MaybeUninit<T>], src: &[T], s: usize) {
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
