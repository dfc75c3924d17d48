//! How well can any predictor that sees only a model's two input frames (and the recorded controls)
//! place the object k steps later? For each eval window, the states whose two frames are
//! byte-identical to the window's two input frames are equally plausible from the pixels. Along
//! each state component, in both directions, the farthest such state is found by bisection; those
//! 2n states and the true one are simulated forward under the window's recorded controls. A
//! predictor must commit to one frame, so its chance to be within 3 px of the object is at most the
//! largest share of those states whose object falls in one 3-px disk, which is at most the largest
//! share within 6 px of one of them. Averaged over the windows, that bounds the share within 3 px
//! of `cknet eval`. It also prints how far apart the indistinguishable states' state components
//! drift: half their spread, the error the best single guess must leave on one of them.
//!
//! `cargo run --release --example frame_information -- DATA_DIR [start_every]`

use cknet::analysis::object::{centroid, HORIZON_STEPS};
use cknet::data::dataset::{Dataset, Split};
use cknet::env::{Preprocess, Simulator};

/// The object's dark-pixel centroid in the preprocessed frame of `sim`'s state.
fn object(pre: &Preprocess, sim: &dyn Simulator) -> Option<(f64, f64)> {
    let frame: Vec<f32> = pre
        .apply(&sim.render())
        .iter()
        .map(|&b| b as f32 / 255.0)
        .collect();
    centroid(&frame, pre.width)
}

/// Largest share of `points` within `radius` px of one of them (0 if none was found).
fn largest_cluster(points: &[Option<(f64, f64)>], radius: f64) -> f64 {
    let found: Vec<_> = points.iter().flatten().collect();
    let best = found
        .iter()
        .map(|a| {
            found
                .iter()
                .filter(|b| (a.0 - b.0).hypot(a.1 - b.1) <= radius)
                .count()
        })
        .max()
        .unwrap_or(0);
    best as f64 / points.len() as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("usage: DATA_DIR [start_every]"));
    let start_every: usize = args.get(2).map_or(40, |s| s.parse().expect("start_every"));
    let data = Dataset::open_split(&dir, Split::Test).expect("test split");
    let env = data
        .meta
        .system
        .builtin_kind()
        .expect("a dataset of a built-in simulator (cknet collect)");
    let pre = data.meta.preprocess;
    let sim_at = |s: &[f64]| env.simulator(s).expect("finite state");
    let frame_of = |sim: &dyn Simulator| pre.apply(&sim.render());
    let horizon = *HORIZON_STEPS.last().unwrap();
    let n = env.state_dim();
    let (mut bound3, mut bound6) = (
        vec![0.0; HORIZON_STEPS.len()],
        vec![0.0; HORIZON_STEPS.len()],
    );
    let mut spread: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); n]; HORIZON_STEPS.len()];
    let mut resolution: Vec<Vec<f64>> = vec![Vec::new(); n];
    let mut windows = 0usize;
    for e in 0..data.episodes() {
        let len = data.episode_len(e);
        for t in (0..len).step_by(start_every) {
            if t + 2 + horizon > len {
                break;
            }
            let s0 = data.state(e, t).to_vec();
            let u = |k: usize| data.control(e, t + k)[0] as f64;
            let consistent = |s: &[f64]| {
                let mut sim = sim_at(s);
                if frame_of(sim.as_ref()) != data.frame(e, t) {
                    return false;
                }
                sim.step(u(0));
                frame_of(sim.as_ref()) == data.frame(e, t + 1)
            };
            assert!(
                consistent(&s0),
                "frames are renders of the states (e{e} t{t})"
            );
            let mut candidates = vec![s0.clone()];
            for i in 0..n {
                let mut widest = 0.0f64;
                for sign in [-1.0, 1.0] {
                    let moved = |d: f64| {
                        let mut s = s0.clone();
                        s[i] += sign * d;
                        s
                    };
                    // Grow until the frames change, then bisect the edge (40 halvings).
                    let (mut inside, mut outside) = (0.0, 1e-7);
                    while consistent(&moved(outside)) && outside < 1.0 {
                        inside = outside;
                        outside *= 2.0;
                    }
                    for _ in 0..40 {
                        let mid = 0.5 * (inside + outside);
                        if consistent(&moved(mid)) {
                            inside = mid;
                        } else {
                            outside = mid;
                        }
                    }
                    widest = widest.max(inside);
                    if inside > 0.0 {
                        candidates.push(moved(inside));
                    }
                }
                resolution[i].push(widest);
            }
            // Roll every candidate forward; objects and states at each reported horizon.
            let mut objects = vec![Vec::new(); HORIZON_STEPS.len()];
            let mut states = vec![Vec::new(); HORIZON_STEPS.len()];
            for s in &candidates {
                let mut sim = sim_at(s);
                sim.step(u(0));
                let mut h = 0;
                for k in 1..=horizon {
                    sim.step(u(k));
                    if k == HORIZON_STEPS[h] {
                        objects[h].push(object(&pre, sim.as_ref()));
                        states[h].push(sim.state());
                        h += 1;
                    }
                }
            }
            for h in 0..HORIZON_STEPS.len() {
                bound3[h] += largest_cluster(&objects[h], 3.0);
                bound6[h] += largest_cluster(&objects[h], 6.0);
                for (i, per) in spread[h].iter_mut().enumerate() {
                    let v: Vec<f64> = states[h].iter().map(|s| s[i]).collect();
                    let (lo, hi) = v
                        .iter()
                        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                            (a.min(x), b.max(x))
                        });
                    per.push(0.5 * (hi - lo));
                }
            }
            windows += 1;
        }
    }
    let names = env.state_names();
    println!(
        "{windows} windows of {} ({env} test split, a start every {start_every} frames)",
        dir.display()
    );
    let widths: Vec<String> = names
        .iter()
        .zip(&resolution)
        .map(|(name, r)| format!("{name} {:.2e}", median(r.clone())))
        .collect();
    println!(
        "median half-width of the states the two input frames cannot tell apart: {}",
        widths.join(", ")
    );
    for (h, k) in HORIZON_STEPS.iter().enumerate() {
        let drift: Vec<String> = names
            .iter()
            .zip(&spread[h])
            .map(|(name, s)| format!("{name} {:.2e}", median(s.clone())))
            .collect();
        println!(
            "step {k:>3}: best share within 3 px ≈ {:.3} (at most {:.3}); median half-spread {}",
            bound3[h] / windows as f64,
            bound6[h] / windows as f64,
            drift.join(", ")
        );
    }
}
