//! Register-blocked latent rollouts for the daemon's latent-only Predict, for latent sizes known at
//! compile time (16, 32, 64 on AVX-512; 8, 16, 32 on AVX2). The latent of a step lives in registers: `z_{i+1} = Σ_j z_i[j] Aᵀ_j +
//! Σ_j u_i[j] Bᵀ_j`, a broadcast and one fused multiply-add per register and j, with a group of
//! candidates advanced together (or one candidate's four partial sums) to hide the FMA latency; this
//! beats both the generic axpy loop and the gemm. The group is as large as the registers allow
//! without spilling: AVX2 has 16, so at L = 32 (four registers a latent) two candidates (8
//! accumulators, 4 columns, 2 broadcasts). Other sizes and CPUs without AVX2 + FMA take the generic
//! code. A rollout of more than ~10⁶ multiply-adds is split by candidates over rayon's threads. The
//! measurements behind each choice are in docs/NOTES.md ("Kernel choices").

use std::mem::MaybeUninit;

/// The largest latent a kernel is compiled for (AVX-512, four registers).
const MAX_L: usize = 64;

/// One candidate's partial sums over j in flight (where fewer than a group of candidates is left).
const PARTS: usize = 4;

/// Multiply-adds below which a rollout runs on the calling thread: waking rayon's threads costs a few
/// tens of µs, about the time of 10⁶ multiply-adds here.
const PARALLEL_MIN_MACS: usize = 1 << 20;

/// A kernel: the candidates of `args` into `out`, `[K, h + 1, L]`, every element written.
type Kernel = unsafe fn(&Args, &mut [MaybeUninit<f32>]);

/// `z0` `[K, L]`, `controls` `[K, h, n]` → `[K, h + 1, L]`, or `None` where no kernel fits (the
/// caller takes the generic code). `cols` is `[Aᵀ; Bᵀ]` row-major, `[L + n, L]` (row j < L is
/// A's column j). Many candidates are split over rayon's threads: the candidates are independent,
/// and a controller waiting on one Predict of 64 candidates leaves the other core idle otherwise.
pub fn rollout(
    cols: &[f32],
    l: usize,
    n: usize,
    z0: &[f32],
    controls: &[f32],
    horizon: usize,
) -> Option<Vec<f32>> {
    let (kernel, group) = kernel_for(l)?;
    let k = z0.len() / l;
    let traj = (horizon + 1) * l;
    let mut out = Vec::<f32>::with_capacity(k * traj);
    // Every element is written by the kernels, so the buffer is not zeroed first: at 64 × 120 steps
    // that is a megabyte of memset.
    let spare = &mut out.spare_capacity_mut()[..k * traj];
    let chunk = candidates_per_task(k, group, horizon * (l + n) * l);
    let run = |first: usize, part: &mut [MaybeUninit<f32>]| {
        let count = part.len() / traj;
        let args = Args {
            cols,
            l,
            n,
            z0: &z0[first * l..][..count * l],
            controls: &controls[first * horizon * n..][..count * horizon * n],
            horizon,
        };
        // SAFETY: `kernel_for` checked that the CPU has the kernel's features; the slices hold
        // `count` candidates of `l`, `horizon` and `n` (asserted by the caller,
        // `LatentSystem::rollout`), and `part` is `count` trajectories long.
        unsafe { kernel(&args, part) }
    };
    if chunk >= k {
        run(0, spare);
    } else {
        use rayon::prelude::*;
        spare
            .par_chunks_mut(chunk * traj)
            .enumerate()
            .for_each(|(i, part)| run(i * chunk, part));
    }
    // SAFETY: the kernels wrote all `k * traj` elements.
    unsafe { out.set_len(k * traj) };
    Some(out)
}

/// Candidates per parallel task: all of them when the rollout is small (or rayon has one thread),
/// otherwise an equal share per thread rounded up to whole groups.
fn candidates_per_task(k: usize, group: usize, macs_per_candidate: usize) -> usize {
    let threads = rayon::current_num_threads();
    if threads < 2 || k.saturating_mul(macs_per_candidate) < PARALLEL_MIN_MACS {
        return k.max(1);
    }
    k.div_ceil(threads).div_ceil(group).max(1) * group
}

/// The kernel for latent size `l` on this CPU and its group of candidates, if there is one.
fn kernel_for(l: usize) -> Option<(Kernel, usize)> {
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma");
        // (registers a latent, candidates a group).
        macro_rules! pick {
            ($kernel:ident, $v:literal, $group:literal) => {
                return Some((x86::$kernel::<$v, $group> as Kernel, $group))
            };
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            match l {
                16 => pick!(avx512, 1, 4),
                32 => pick!(avx512, 2, 4),
                64 => pick!(avx512, 4, 4),
                _ => {}
            }
        }
        if avx2 {
            match l {
                8 => pick!(avx2, 1, 4),
                16 => pick!(avx2, 2, 4),
                32 => pick!(avx2, 4, 2),
                _ => {}
            }
        }
    }
    let _ = l;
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
    use std::mem::MaybeUninit;

    /// One kernel per instruction set: `V` registers of `$width` lanes hold a latent (L = V · width).
    macro_rules! kernel {
        ($name:ident, $features:literal, $vec:ty, $width:literal, $zero:ident, $set1:ident,
         $loadu:ident, $storeu:ident, $fmadd:ident, $add:ident) => {
            #[target_feature(enable = $features)]
            /// `GROUP` candidates advance together: `GROUP · V` accumulators in registers. `out`
            /// is `[K, h + 1, L]`; every element is written.
            pub unsafe fn $name<const V: usize, const GROUP: usize>(
                args: &Args,
                out: &mut [MaybeUninit<f32>],
            ) {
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
                    assert_eq!(out.len(), k * traj, "out must be [K, h + 1, L]");
                    let o = out.as_mut_ptr().cast::<f32>();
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
            let kernel: super::Kernel = match args.l {
                8 => avx2::<1, 4>,
                16 => avx2::<2, 4>,
                32 => avx2::<4, 2>,
                _ => return None,
            };
            let len = args.z0.len() / args.l * (args.horizon + 1) * args.l;
            let mut out = Vec::with_capacity(len);
            // SAFETY: the features are there; the slices have the sizes of `l`, `n`, K and h, and
            // the kernel writes all `len` elements.
            unsafe {
                kernel(args, &mut out.spare_capacity_mut()[..len]);
                out.set_len(len);
            }
            return Some(out);
        }
        let _ = args;
        None
    }

    #[test]
    fn a_trajectory_that_overflows_anywhere_ends_outside_f32s_range() {
        // What `serve::reply::finite_trajectories` relies on: inf times any entry of A (zero included)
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
    fn many_candidates_split_over_threads_roll_out_as_on_one() {
        // Split work must match the kernel on one thread bit for bit: each candidate is computed by
        // the same code either way (the tasks are whole groups, so the remainder is the same too).
        let value = |i: usize, scale: f32| ((i * 7919 % 101) as f32 / 101.0 - 0.5) * scale;
        let (l, n, h) = (32, 1, 120);
        let a: Vec<f32> = (0..l * l)
            .map(|i| if i / l == i % l { 0.97 } else { value(i, 0.01) })
            .collect();
        let cols = [
            super::super::koopman::transpose(&a, l, l),
            (0..l).map(|i| value(i, 1.0)).collect(),
        ]
        .concat();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        for k in [64, 67, 5] {
            let z0: Vec<f32> = (0..k * l).map(|i| value(i + 11, 2.0)).collect();
            let u: Vec<f32> = (0..k * h * n).map(|i| value(i + 5, 2.0)).collect();
            let args = super::Args {
                cols: &cols,
                l,
                n,
                z0: &z0,
                controls: &u,
                horizon: h,
            };
            let Some(one) = avx2(&args) else { return };
            let split = pool.install(|| {
                let per_task = super::candidates_per_task(k, 2, h * (l + n) * l);
                assert_eq!(
                    per_task < k,
                    k * h * (l + n) * l >= super::PARALLEL_MIN_MACS
                );
                assert!(
                    per_task >= k || per_task.is_multiple_of(2),
                    "tasks are whole groups"
                );
                super::rollout(&cols, l, n, &z0, &u, h)
            });
            let split = split.expect("an AVX2 kernel for L = 32");
            // Where AVX-512 is there the dispatch takes its kernel: same sums up to their order.
            let exact = !std::arch::is_x86_feature_detected!("avx512f");
            assert_eq!(split.len(), one.len());
            for (i, (s, o)) in split.iter().zip(&one).enumerate() {
                if exact {
                    assert_eq!(s.to_bits(), o.to_bits(), "K {k} [{i}]");
                } else {
                    assert!((s - o).abs() <= 1e-4 * o.abs().max(1.0), "K {k} [{i}]");
                }
            }
        }
    }

    #[test]
    fn a_task_is_whole_groups_and_the_tasks_cover_every_candidate() {
        for threads in [1, 2, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                for (k, group) in [(64, 2), (65, 4), (1, 4), (7, 2)] {
                    let per = super::candidates_per_task(k, group, super::PARALLEL_MIN_MACS);
                    let tasks = k.div_ceil(per);
                    assert!(
                        tasks <= threads,
                        "{k} in {tasks} tasks on {threads} threads"
                    );
                    assert!(per >= k || per.is_multiple_of(group), "K {k}: {per}");
                    assert!(per * tasks >= k);
                    // Small rollouts stay on the calling thread.
                    assert_eq!(super::candidates_per_task(k, group, 1), k);
                }
            });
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
