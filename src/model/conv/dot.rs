//! The weight gradients' product `a [m, k] · bᵀ` with `b` `[n, k]`, both rows contiguous along k:
//! every entry a dot product of two rows, on AVX-512 or AVX2 + FMA for f32.
//!
//! A weight gradient multiplies two matrices that are both contiguous along the long inner
//! dimension (every pixel of the batch) into a small output. A packing gemm gathers both operands
//! into its panels across their rows first, as much memory traffic as the arithmetic at these
//! shapes (docs/NOTES.md, "Kernel choices"). Here blocks of rows of `a` and `b` are read along k
//! directly: a chunk of k at a time, so that the chunk of `a` stays in L2 and the block of `b`
//! rows in L1 while every block of `a` passes it; the block's sums stay in registers for the
//! chunk. Other element types and CPUs take the packing gemm (`None`).

use crate::model::fused::Real;

/// Columns of k per chunk: a block of `b` rows (four of 8 KiB) stays in L1, the chunk of `a` (8
/// KiB a row) in L2, and the sums of a block are reduced once per 2 048 multiply-adds of each.
const KC: usize = 2048;

/// Multiply-adds below which the product runs on the calling thread.
const PARALLEL_MIN_MACS: usize = 1 << 20;

/// `a [m, k] · bᵀ` (`b` `[n, k]`, both row-major) as a row-major `[m, n]`, or `None` where no
/// kernel fits (not f32, or the CPU lacks AVX2 + FMA).
pub(super) fn dot_rows<T: Real>(
    a: &[T],
    b: &[T],
    (m, n, k): (usize, usize, usize),
) -> Option<Vec<T>> {
    assert!(
        a.len() >= m * k && b.len() >= n * k,
        "operands shorter than [m, k] and [n, k]"
    );
    let kernel = kernel_here()?;
    if T::DTYPE != candle_core::DType::F32 {
        return None;
    }
    // SAFETY: T is f32 (its dtype says so).
    let (a, b) = unsafe { (cast::<T, f32>(a), cast::<T, f32>(b)) };
    let out = dot_rows_f32(kernel, a, b, (m, n, k));
    // SAFETY: as above, the other way.
    Some(unsafe { cast_vec::<f32, T>(out) })
}

/// The product on `kernel`, cut across candle's threads: along k (partial sums added) where k is
/// long, else into column blocks.
fn dot_rows_f32(
    kernel: Kernel,
    a: &[f32],
    b: &[f32],
    (m, n, k): (usize, usize, usize),
) -> Vec<f32> {
    use rayon::prelude::*;
    let threads = candle_core::utils::get_num_threads();
    let slices = |len: usize, align: usize| -> Vec<(usize, usize)> {
        let slice = len.div_ceil(threads).div_ceil(align) * align;
        (0..threads)
            .map(|i| ((i * slice).min(len), ((i + 1) * slice).min(len)))
            .filter(|(from, to)| from < to)
            .collect()
    };
    // Columns j0..j1 of the product over k0..k1.
    let part = |(j0, j1): (usize, usize), (k0, k1): (usize, usize)| {
        let mut out = vec![0f32; m * (j1 - j0)];
        let args = Args {
            a,
            b: &b[j0 * k..],
            k,
            m,
            n: j1 - j0,
            k0,
            k1,
        };
        // SAFETY: `kernel_here` checked the CPU's features; `args` describes slices that hold
        // the rows and columns it names (asserted by `dot_rows`), and `out` is [m, n].
        unsafe { kernel(&args, &mut out) };
        out
    };
    if threads < 2 || m * n * k < PARALLEL_MIN_MACS {
        return part((0, n), (0, k));
    }
    if k >= threads * KC {
        let partials: Vec<Vec<f32>> = slices(k, KC)
            .into_par_iter()
            .map(|ks| part((0, n), ks))
            .collect();
        let mut partials = partials.into_iter();
        let mut sum = partials.next().expect("k > 0");
        for p in partials {
            sum.iter_mut().zip(&p).for_each(|(s, v)| *s += v);
        }
        return sum;
    }
    let blocks = slices(n, 4);
    let parts: Vec<Vec<f32>> = blocks.par_iter().map(|&cols| part(cols, (0, k))).collect();
    let mut out = vec![0f32; m * n];
    for (&(from, to), p) in blocks.iter().zip(&parts) {
        for (row, src) in out.chunks_exact_mut(n).zip(p.chunks_exact(to - from)) {
            row[from..to].copy_from_slice(src);
        }
    }
    out
}

/// One kernel's operands: rows `0..m` of `a` and `0..n` of `b`, each `k` long, over columns
/// `k0..k1`.
struct Args<'a> {
    a: &'a [f32],
    b: &'a [f32],
    k: usize,
    m: usize,
    n: usize,
    k0: usize,
    k1: usize,
}

/// A kernel: `out [m, n] += a[.., k0..k1] · b[.., k0..k1]ᵀ`.
type Kernel = unsafe fn(&Args, &mut [f32]);

/// The kernel for this CPU, if there is one.
fn kernel_here() -> Option<Kernel> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Some(x86::avx512);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Some(x86::avx2);
        }
    }
    None
}

/// `x` viewed as a slice of `U`.
///
/// # Safety
/// `T` and `U` are the same type.
unsafe fn cast<T, U>(x: &[T]) -> &[U] {
    // SAFETY: the caller's.
    unsafe { std::slice::from_raw_parts(x.as_ptr().cast(), x.len()) }
}

/// `v` as a `Vec<U>`.
///
/// # Safety
/// `T` and `U` are the same type.
unsafe fn cast_vec<T, U>(v: Vec<T>) -> Vec<U> {
    let mut v = std::mem::ManuallyDrop::new(v);
    // SAFETY: the caller's; the allocation is handed over whole.
    unsafe { Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity()) }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Args, KC};
    use std::arch::x86_64::*;

    /// Lanes to one f32 of an AVX2 register.
    #[target_feature(enable = "avx2,fma")]
    fn hsum256(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)))
    }

    /// One kernel per instruction set, with blocks of `$r` rows of `a` by `$c` rows of `b` (their
    /// `$r · $c` sums and the `$r + $c` loads fit the registers: 16 + 8 of AVX-512's 32, 8 + 6 of
    /// AVX2's 16).
    macro_rules! kernel {
        ($name:ident, $block:ident, $features:literal, $vec:ty, $width:literal, $r:literal,
         $c:literal, $zero:ident, $loadu:ident, $fmadd:ident, $hsum:expr) => {
            /// `out [m, n] += a · bᵀ` over columns `k0..k1`, chunk by chunk.
            ///
            /// # Safety
            /// The CPU has the features; `args`' slices hold `m` and `n` rows of `k`, `k1 ≤ k`,
            /// and `out` is `[m, n]`.
            #[target_feature(enable = $features)]
            pub unsafe fn $name(args: &Args, out: &mut [f32]) {
                let &Args {
                    a,
                    b,
                    k,
                    m,
                    n,
                    k0,
                    k1,
                } = args;
                assert!(a.len() >= m * k && b.len() >= n * k && k1 <= k && out.len() == m * n);
                let mut kc = k0;
                while kc < k1 {
                    let len = KC.min(k1 - kc);
                    for j in (0..n).step_by($c) {
                        for i in (0..m).step_by($r) {
                            // SAFETY: rows i.., j.. and columns kc..kc + len are inside the
                            // operands, and the block inside `out` (asserted above).
                            unsafe {
                                let at = (a.as_ptr().add(i * k + kc), b.as_ptr().add(j * k + kc));
                                let o = out.as_mut_ptr().add(i * n + j);
                                match ((m - i).min($r), (n - j).min($c)) {
                                    ($r, $c) => $block::<$r, $c>(at, k, len, o, n),
                                    (r, c) => edge!($block, r, c, at, k, len, o, n),
                                }
                            }
                        }
                    }
                    kc += len;
                }
            }

            /// `out[r][c] += Σ_p a[r][p] b[c][p]` over `p < len` for a block of `R` rows of `a`
            /// and `C` of `b` (`ld` apart) into `out` (rows `ldo` apart).
            ///
            /// # Safety
            /// The CPU has the features; the rows hold `len` values; `out` holds the block.
            #[target_feature(enable = $features)]
            #[inline]
            unsafe fn $block<const R: usize, const C: usize>(
                (a, b): (*const f32, *const f32),
                ld: usize,
                len: usize,
                out: *mut f32,
                ldo: usize,
            ) {
                // SAFETY: the caller's.
                unsafe {
                    let mut acc = [[$zero(); C]; R];
                    let mut p = 0;
                    while p + $width <= len {
                        let mut bv = [$zero(); C];
                        for c in 0..C {
                            bv[c] = $loadu(b.add(c * ld + p));
                        }
                        for r in 0..R {
                            let av = $loadu(a.add(r * ld + p));
                            for c in 0..C {
                                acc[r][c] = $fmadd(av, bv[c], acc[r][c]);
                            }
                        }
                        p += $width;
                    }
                    for r in 0..R {
                        for c in 0..C {
                            let mut s = $hsum(acc[r][c]);
                            for q in p..len {
                                s += *a.add(r * ld + q) * *b.add(c * ld + q);
                            }
                            *out.add(r * ldo + c) += s;
                        }
                    }
                }
            }
        };
    }

    /// The block function of a partial block of `r` by `c` rows (at the bottom and right edges).
    macro_rules! edge {
        ($block:ident, $r:expr, $c:expr, $($arg:expr),*) => {
            match ($r, $c) {
                (1, 1) => $block::<1, 1>($($arg),*),
                (1, 2) => $block::<1, 2>($($arg),*),
                (1, 3) => $block::<1, 3>($($arg),*),
                (1, 4) => $block::<1, 4>($($arg),*),
                (2, 1) => $block::<2, 1>($($arg),*),
                (2, 2) => $block::<2, 2>($($arg),*),
                (2, 3) => $block::<2, 3>($($arg),*),
                (2, 4) => $block::<2, 4>($($arg),*),
                (3, 1) => $block::<3, 1>($($arg),*),
                (3, 2) => $block::<3, 2>($($arg),*),
                (3, 3) => $block::<3, 3>($($arg),*),
                (3, 4) => $block::<3, 4>($($arg),*),
                (4, 1) => $block::<4, 1>($($arg),*),
                (4, 2) => $block::<4, 2>($($arg),*),
                (4, 3) => $block::<4, 3>($($arg),*),
                (4, 4) => $block::<4, 4>($($arg),*),
                _ => unreachable!("blocks are at most 4 by 4"),
            }
        };
    }
    kernel!(
        avx512,
        block512,
        "avx512f",
        __m512,
        16,
        4,
        4,
        _mm512_setzero_ps,
        _mm512_loadu_ps,
        _mm512_fmadd_ps,
        _mm512_reduce_add_ps
    );
    kernel!(
        avx2,
        block256,
        "avx2,fma",
        __m256,
        8,
        2,
        4,
        _mm256_setzero_ps,
        _mm256_loadu_ps,
        _mm256_fmadd_ps,
        hsum256
    );

    #[cfg(test)]
    pub(super) fn kernels_here() -> Vec<(&'static str, super::Kernel)> {
        let mut k: Vec<(&'static str, super::Kernel)> = Vec::new();
        if std::arch::is_x86_feature_detected!("avx512f") {
            k.push(("avx512", avx512));
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            k.push(("avx2", avx2));
        }
        k
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(a: &[f32], b: &[f32], (m, n, k): (usize, usize, usize)) -> Vec<f64> {
        let mut out = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                out[i * n + j] = (0..k)
                    .map(|p| a[i * k + p] as f64 * b[j * k + p] as f64)
                    .sum();
            }
        }
        out
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                ((i as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) as f32
                    / (1 << 24) as f32
                    - 0.5
            })
            .collect()
    }

    #[test]
    fn every_kernel_matches_the_dot_products_at_edges_and_across_chunks_and_threads() {
        #[cfg(target_arch = "x86_64")]
        let kernels = x86::kernels_here();
        #[cfg(not(target_arch = "x86_64"))]
        let kernels: Vec<(&str, Kernel)> = Vec::new();
        // Blocks and partial blocks on both sides, k below one vector, across a chunk, and long
        // enough to be cut along k or into column blocks over threads.
        let shapes = [
            (1, 1, 1),
            (3, 5, 7),
            (4, 4, 16),
            (5, 9, 33),
            (32, 32, 2 * KC + 37),
            (7, 13, 3 * KC + 1),
            (64, 96, 300),
            (16, 4100, 40),
        ];
        for (name, kernel) in kernels {
            for (m, n, k) in shapes {
                let (a, b) = (values(m * k, 1), values(n * k, 2));
                let got = dot_rows_f32(kernel, &a, &b, (m, n, k));
                let want = reference(&a, &b, (m, n, k));
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    let tol = 1e-5 * (k as f64).sqrt() + 1e-6;
                    assert!(
                        (*g as f64 - w).abs() <= tol,
                        "{name} {m}x{n}x{k}: entry {i} {g} against {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn other_types_take_the_packing_gemm() {
        let (a, b) = (vec![1f64; 6], vec![2f64; 6]);
        assert!(dot_rows(&a, &b, (2, 2, 3)).is_none());
    }
}
