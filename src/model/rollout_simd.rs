//! Register-blocked latent rollouts for the daemon's latent-only Predict, for latent sizes known at
//! compile time (16, 32, 64 on AVX-512; 8, 16, 32 on AVX2). The latent of a step lives in registers: `z_{i+1} = Σ_j z_i[j] Aᵀ_j +
//! Σ_j u_i[j] Bᵀ_j`, a broadcast and one fused multiply-add per register and j, with a group of
//! candidates advanced together (or one candidate's four partial sums) to hide the FMA latency. At
//! L = 32, n = 1, h = 120 on AVX-512 one candidate took 7.7 µs against the generic axpy loop's 22.5 µs,
//! and 64 candidates 162 µs against the gemm's 268 µs (best of 2000, same minutes). The group is as
//! large as the registers allow: AVX2 has 16, so at L = 32 (four registers a latent) two candidates
//! (8 accumulators, 4 columns, 2 broadcasts); four spilled, and 64 candidates took 652 µs (best of
//! 100, `cknet bench predict`, an AVX2-only EPYC) against two's 452 µs (one: 545 µs; three: 641 µs).
//! Other sizes and CPUs without AVX2 + FMA take the generic code.

/// The largest latent a kernel is compiled for (AVX-512, four registers).
const MAX_L: usize = 64;

/// One candidate's partial sums over j in flight (where fewer than a group of candidates is left).
const PARTS: usize = 4;

/// `z0` `[K, L]`, `controls` `[K, h, n]` → `[K, h + 1, L]`, or `None` where no kernel fits (the
/// caller takes the generic code). `cols` is `[Aᵀ; Bᵀ]` row-major, `[L + n, L]` (row j < L is
/// A's column j).
pub fn rollout(
    cols: &[f32],
    l: usize,
    n: usize,
    z0: &[f32],
    controls: &[f32],
    horizon: usize,
) -> Option<Vec<f32>> {
    let args = Args {
        cols,
        l,
        n,
        z0,
        controls,
        horizon,
    };
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma");
        // The kernel of (registers a latent, candidates a group).
        macro_rules! run {
            ($kernel:ident, $v:literal, $group:literal) => {
                // SAFETY: the CPU has the features the kernel is compiled for (checked above), and
                // `args`' slices have the sizes the kernels index (asserted by the caller,
                // `LatentSystem::rollout`).
                return Some(unsafe { x86::$kernel::<$v, $group>(&args) })
            };
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            match l {
                16 => run!(avx512, 1, 4),
                32 => run!(avx512, 2, 4),
                64 => run!(avx512, 4, 4),
                _ => {}
            }
        }
        if avx2 {
            match l {
                8 => run!(avx2, 1, 4),
                16 => run!(avx2, 2, 4),
                32 => run!(avx2, 4, 2),
                _ => {}
            }
        }
    }
    let _ = args;
    None
}

#[allow(dead_code)] // every field is read on x86_64 only
struct Args<'a> {
    /// `[Aᵀ; Bᵀ]`, `[L + n, L]` row-major.
    cols: &'a [f32],
    l: usize,
    n: usize,
    z0: &'a [f32],
    controls: &'a [f32],
    horizon: usize,
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Args, MAX_L, PARTS};
    use std::arch::x86_64::*;

    /// One kernel per instruction set: `V` registers of `$width` lanes hold a latent (L = V · width).
    macro_rules! kernel {
        ($name:ident, $features:literal, $vec:ty, $width:literal, $zero:ident, $set1:ident,
         $loadu:ident, $storeu:ident, $fmadd:ident, $add:ident) => {
            #[target_feature(enable = $features)]
            /// `GROUP` candidates advance together: `GROUP · V` accumulators in registers.
            pub unsafe fn $name<const V: usize, const GROUP: usize>(args: &Args) -> Vec<f32> {
                // Dereferencing the trajectory pointer and the loads and stores need `unsafe`.
                unsafe {
                    let &Args {
                        cols,
                        l,
                        n,
                        z0,
                        controls,
                        horizon,
                    } = args;
                    debug_assert_eq!(l, V * $width);
                    debug_assert_eq!(cols.len(), (l + n) * l);
                    let k = z0.len() / l;
                    let traj = (horizon + 1) * l;
                    // Every element is written below, so the buffer is not zeroed first: at 64 × 120
                    // steps that is a megabyte of memset.
                    let mut out = Vec::<f32>::with_capacity(k * traj);
                    let o = out.as_mut_ptr();
                    // Each candidate's latest state stays in `cur`, in L1, for the next step's
                    // broadcasts: read back from the trajectory (a megabyte at K = 64, h = 120) they
                    // waited on its cold stores, and the rollout took 1.8× as long in the daemon as
                    // in a benchmark loop that kept the buffer cached.
                    let mut cur = [[0f32; MAX_L]; GROUP];
                    // Rows j < L of [Aᵀ; Bᵀ] are scaled by z_i[j], the others by u_i[j − L] (a
                    // branch per row of columns, not per element).
                    let mut c = 0;
                    // GROUP candidates at once: GROUP · V independent accumulators.
                    while c + GROUP <= k {
                        for g in 0..GROUP {
                            let z = z0.as_ptr().add((c + g) * l);
                            std::ptr::copy_nonoverlapping(z, cur[g].as_mut_ptr(), l);
                            std::ptr::copy_nonoverlapping(z, o.add((c + g) * traj), l);
                        }
                        for i in 0..horizon {
                            let mut acc = [[$zero(); V]; GROUP];
                            for j in 0..l + n {
                                let row = cols.as_ptr().add(j * l);
                                let mut col = [$zero(); V];
                                for v in 0..V {
                                    col[v] = $loadu(row.add(v * $width));
                                }
                                let mut s = [$zero(); GROUP];
                                if j < l {
                                    for g in 0..GROUP {
                                        s[g] = $set1(*cur[g].as_ptr().add(j));
                                    }
                                } else {
                                    for g in 0..GROUP {
                                        s[g] = $set1(controls[((c + g) * horizon + i) * n + j - l]);
                                    }
                                }
                                for g in 0..GROUP {
                                    for v in 0..V {
                                        acc[g][v] = $fmadd(s[g], col[v], acc[g][v]);
                                    }
                                }
                            }
                            for (g, a) in acc.iter().enumerate() {
                                for v in 0..V {
                                    $storeu(cur[g].as_mut_ptr().add(v * $width), a[v]);
                                }
                                let dst = o.add((c + g) * traj + (i + 1) * l);
                                for v in 0..V {
                                    $storeu(dst.add(v * $width), a[v]);
                                }
                            }
                        }
                        c += GROUP;
                    }
                    // The rest one at a time, its sum over j split PARTS ways.
                    for c in c..k {
                        let z = &mut cur[0];
                        z[..l].copy_from_slice(&z0[c * l..][..l]);
                        std::ptr::copy_nonoverlapping(z.as_ptr(), o.add(c * traj), l);
                        for i in 0..horizon {
                            let mut part = [[$zero(); V]; PARTS];
                            let u = &controls[(c * horizon + i) * n..][..n];
                            for j in 0..l + n {
                                let row = cols.as_ptr().add(j * l);
                                let s = $set1(if j < l { *z.as_ptr().add(j) } else { u[j - l] });
                                let a = &mut part[j % PARTS];
                                for v in 0..V {
                                    a[v] = $fmadd(s, $loadu(row.add(v * $width)), a[v]);
                                }
                            }
                            for v in 0..V {
                                let sum = $add(
                                    $add(part[0][v], part[1][v]),
                                    $add(part[2][v], part[3][v]),
                                );
                                $storeu(z.as_mut_ptr().add(v * $width), sum);
                                $storeu(o.add(c * traj + (i + 1) * l + v * $width), sum);
                            }
                        }
                    }
                    out.set_len(k * traj);
                    out
                }
            }
        };
    }

    kernel!(
        avx512,
        "avx512f",
        __m512,
        16,
        _mm512_setzero_ps,
        _mm512_set1_ps,
        _mm512_loadu_ps,
        _mm512_storeu_ps,
        _mm512_fmadd_ps,
        _mm512_add_ps
    );
    kernel!(
        avx2,
        "avx2,fma",
        __m256,
        8,
        _mm256_setzero_ps,
        _mm256_set1_ps,
        _mm256_loadu_ps,
        _mm256_storeu_ps,
        _mm256_fmadd_ps,
        _mm256_add_ps
    );
}

#[cfg(test)]
mod tests {
    /// The rollout in f64, term by term.
    fn reference(
        a: &[f32],
        b: &[f32],
        l: usize,
        n: usize,
        z0: &[f32],
        u: &[f32],
        h: usize,
    ) -> Vec<f64> {
        let k = z0.len() / l;
        let mut out = Vec::with_capacity(k * (h + 1) * l);
        for c in 0..k {
            let mut z: Vec<f64> = z0[c * l..(c + 1) * l].iter().map(|&v| v as f64).collect();
            out.extend(&z);
            for i in 0..h {
                z = (0..l)
                    .map(|r| {
                        let az: f64 = (0..l).map(|j| a[r * l + j] as f64 * z[j]).sum();
                        let bu: f64 = (0..n)
                            .map(|j| b[r * n + j] as f64 * u[(c * h + i) * n + j] as f64)
                            .sum();
                        az + bu
                    })
                    .collect();
                out.extend(&z);
            }
        }
        out
    }

    /// The AVX2 kernel of `args.l`, where the CPU has AVX2 (the dispatch prefers AVX-512's).
    fn avx2(args: &super::Args) -> Option<Vec<f32>> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            use super::x86::avx2;
            // SAFETY: the features are there; the slices have the sizes of `l`, `n`, K and h.
            return unsafe {
                match args.l {
                    8 => Some(avx2::<1, 4>(args)),
                    16 => Some(avx2::<2, 4>(args)),
                    32 => Some(avx2::<4, 2>(args)),
                    _ => None,
                }
            };
        }
        let _ = args;
        None
    }

    #[test]
    fn a_trajectory_that_overflows_anywhere_ends_outside_f32s_range() {
        // What `convert::finite_trajectories` relies on: inf times any entry of A (zero included)
        // is ±inf or NaN, so one bad coordinate spoils every coordinate of every later state.
        // L = 5 takes the generic code (the axpy loop at K = 5, the gemm at K = 9), 16 and 32 the kernels.
        for (l, k) in [(5, 5), (5, 9), (16, 5), (32, 5)] {
            let a: Vec<f32> = (0..l * l)
                .map(|i| match i % 3 {
                    0 => 0.0,
                    1 => 2.0,
                    _ => -0.5,
                })
                .collect();
            let (n, h) = (1, 30);
            let b = vec![0.1f32; l * n];
            let mut z0 = vec![0.01f32; k * l];
            z0[3 * l + 1] = 3e37;
            let u = vec![1.0f32; k * h * n];
            let traj = super::super::koopman::LatentSystem::new(a, b, l, n).rollout(&z0, &u, h);
            let last = |c: usize| &traj[(c + 1) * (h + 1) * l - l..(c + 1) * (h + 1) * l];
            assert!(traj[..].iter().any(|v| !v.is_finite()));
            assert!(
                last(3).iter().all(|v| !v.is_finite()),
                "L {l}: {:?}",
                last(3)
            );
            // And so for every candidate: a bad element anywhere means a bad last state.
            for c in 0..k {
                let bad = traj[c * (h + 1) * l..(c + 1) * (h + 1) * l]
                    .iter()
                    .any(|v| !v.is_finite());
                assert_eq!(bad, last(c).iter().any(|v| !v.is_finite()), "L {l} c {c}");
            }
        }
    }

    #[test]
    fn every_kernel_rolls_out_as_the_f64_reference() {
        let value = |i: usize, scale: f32| ((i * 7919 % 101) as f32 / 101.0 - 0.5) * scale;
        let mut checked = 0;
        for l in [8, 16, 32, 64] {
            // A stable A (a scaled near-identity with small couplings), so 40 steps stay in range.
            let a: Vec<f32> = (0..l * l)
                .map(|i| {
                    if i / l == i % l {
                        0.97
                    } else {
                        value(i, 0.4 / l as f32)
                    }
                })
                .collect();
            for (n, k) in [(1, 1), (2, 5), (0, 4), (1, 9)] {
                let h = 40;
                let b: Vec<f32> = (0..l * n).map(|i| value(i + 3, 1.0)).collect();
                let z0: Vec<f32> = (0..k * l).map(|i| value(i + 11, 2.0)).collect();
                let u: Vec<f32> = (0..k * h * n).map(|i| value(i + 5, 2.0)).collect();
                let at = super::super::koopman::transpose(&a, l, l);
                let bt = super::super::koopman::transpose(&b, l, n);
                let want = reference(&a, &b, l, n, &z0, &u, h);
                let scale = want.iter().fold(0f64, |m, v| m.max(v.abs()));
                let cols = [at.as_slice(), bt.as_slice()].concat();
                let args = super::Args {
                    cols: &cols,
                    l,
                    n,
                    z0: &z0,
                    controls: &u,
                    horizon: h,
                };
                for got in [super::rollout(&cols, l, n, &z0, &u, h), avx2(&args)]
                    .into_iter()
                    .flatten()
                {
                    assert_eq!(got.len(), want.len());
                    for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            (g as f64 - w).abs() <= 1e-5 * scale,
                            "L {l} n {n} K {k} [{i}]: {g} vs {w}"
                        );
                    }
                    checked += 1;
                }
            }
        }
        // On x86_64 with AVX2 (every CI machine so far) at least the AVX2 sizes run.
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            assert!(checked >= 24, "only {checked} kernels ran");
        }
        let _ = checked;
    }
}
