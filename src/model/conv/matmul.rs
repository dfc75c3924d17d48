//! The gemms of the layers, cut across threads here rather than by the gemm crate.

use crate::model::fused::Real;

/// A gemm operand: a matrix read from `data` through a row and a column stride.
#[derive(Clone, Copy)]
pub(super) struct Operand<'a, T> {
    pub(super) data: &'a [T],
    pub(super) row_stride: usize,
    pub(super) col_stride: usize,
}

impl<'a, T> Operand<'a, T> {
    /// The `[rows, cols]` matrix stored row-major in `data`.
    pub(super) fn row_major(data: &'a [T], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// The transpose of the `[cols, rows]` matrix stored row-major in `data`: no copy, only strides.
    pub(super) fn transposed(data: &'a [T], rows: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: rows,
        }
    }

    /// This matrix without its first `from` columns (the inner dimension of a left operand).
    pub(super) fn skip_cols(self, from: usize) -> Self {
        Self {
            data: &self.data[(from * self.col_stride).min(self.data.len())..],
            ..self
        }
    }

    /// This matrix without its first `from` rows (the inner dimension of a right operand).
    pub(super) fn skip_rows(self, from: usize) -> Self {
        Self {
            data: &self.data[(from * self.row_stride).min(self.data.len())..],
            ..self
        }
    }

    /// Whether a `[rows, cols]` matrix read through the strides stays inside `data`.
    pub(super) fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0
            || cols == 0
            || (rows - 1) * self.row_stride + (cols - 1) * self.col_stride < self.data.len()
    }
}

/// `a [m, k] · b [k, n]` as a new row-major `[m, n]` matrix, on all of candle's threads.
///
/// gemm's own threading splits these shapes poorly (on 2 cores it was slower than one thread alone;
/// docs/NOTES.md, "Kernel choices"), so the work is cut here, one slice per thread, each a single-threaded
/// gemm: a product with a small output and a long inner dimension (a weight gradient in f64 or
/// without AVX2, [`gemm_nt`]) is cut along the inner dimension and the partial products summed; a
/// layer's output (few channels, many pixels) is cut into column blocks.
pub(super) fn gemm<T: Real>(
    a: Operand<T>,
    b: Operand<T>,
    (m, n, k): (usize, usize, usize),
) -> Vec<T> {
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

/// `a [m, k] · bᵀ` for `b` `[n, k]`, both row-major and contiguous along k: a weight gradient,
/// on the dot-product kernels of [`super::dot`] where they run, else on the packing gemm.
pub(super) fn gemm_nt<T: Real>(a: &[T], b: &[T], (m, n, k): (usize, usize, usize)) -> Vec<T> {
    super::dot::dot_rows(a, b, (m, n, k)).unwrap_or_else(|| {
        gemm(
            Operand::row_major(a, k),
            Operand::transposed(b, k),
            (m, n, k),
        )
    })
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
