//! How well can any predictor that sees only a model's two input frames place the MountainCar car
//! k steps later? For each eval window, every state (x, v) on a fine grid around the true one
//! whose two frames are byte-identical to the window's two input frames is equally plausible from
//! the pixels; each is simulated forward under the window's recorded controls. A predictor must
//! commit to one frame, so its chance to be within 3 px of the car is at most the largest share of
//! those states whose car falls in one 3-px disk, which is at most the largest share within 6 px of
//! one of them. Averaged over the windows, that bounds the share within 3 px of `cknet eval`.
//!
//! `cargo run --release --example frame_information -- DATA_DIR [start_every]`

use cknet::analysis::object::{centroid, HORIZON_STEPS};
use cknet::data::dataset::{Dataset, Split};
use cknet::env::{mountaincar, EnvKind, Simulator};

/// The car's dark-pixel centroid in the preprocessed frame of position `x`.
fn car_at(pre: &cknet::env::Preprocess, x: f64) -> Option<(f64, f64)> {
    let frame: Vec<f32> = pre
        .apply(&mountaincar::render(x))
        .iter()
        .map(|&b| b as f32 / 255.0)
        .collect();
    centroid(&frame, pre.width)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("usage: DATA_DIR [start_every]"));
    let start_every: usize = args.get(2).map_or(10, |s| s.parse().expect("start_every"));
    let data = Dataset::open_split(&dir, Split::Test).expect("test split");
    assert_eq!(data.meta.env, EnvKind::MountainCar, "MountainCar data only");
    let pre = data.meta.preprocess;
    let frame_of = |x: f64| pre.apply(&mountaincar::render(x));
    let horizon = *HORIZON_STEPS.last().unwrap();
    // Grid steps and half-widths (in steps) in position and velocity, the simulator's units: 5e-5
    // in position is 0.002 px of the 64-px frame, yet the frames single out one grid state in
    // most windows (the area-resized gray levels of the car's edges carry sub-pixel position).
    let (dx, nx): (f64, i32) = (0.00005, 40);
    let (dv, nv): (f64, i32) = (0.00002, 60);
    let mut est = vec![0.0; HORIZON_STEPS.len()];
    let mut upper = vec![0.0; HORIZON_STEPS.len()];
    let (mut windows, mut sizes, mut at_edge) = (0usize, Vec::new(), 0usize);
    for e in 0..data.episodes() {
        let len = data.episode_len(e);
        for t in (0..len).step_by(start_every) {
            if t + 2 + horizon > len {
                break;
            }
            let (s0, s1) = (data.state(e, t), data.state(e, t + 1));
            assert_eq!(
                frame_of(s0[0]),
                data.frame(e, t),
                "frames are renders of the states"
            );
            let u = |k: usize| data.control(e, t + k)[0] as f64;
            // Positions (of frame t) on the grid whose frame matches.
            let mut consistent = Vec::new();
            let mut edge = false;
            for i in -nx..=nx {
                let x0 = s0[0] + i as f64 * dx;
                if frame_of(x0) != data.frame(e, t) {
                    continue;
                }
                for j in -nv..=nv {
                    let mut sim = mountaincar::MountainCar::new(x0, s0[1] + j as f64 * dv);
                    sim.step(u(0));
                    if frame_of(sim.position as f64) == data.frame(e, t + 1) {
                        edge |= i.abs() == nx || j.abs() == nv;
                        consistent.push(sim);
                    }
                }
            }
            assert!(
                !consistent.is_empty(),
                "the true state must be consistent (e{e} t{t}: {s1:?})"
            );
            sizes.push(consistent.len());
            at_edge += usize::from(edge);
            // Roll every consistent state forward; the car at each reported horizon.
            let mut cars: Vec<Vec<Option<(f64, f64)>>> = vec![Vec::new(); HORIZON_STEPS.len()];
            for mut sim in consistent {
                let mut h = 0;
                for k in 1..=horizon {
                    sim.step(u(k));
                    if k == HORIZON_STEPS[h] {
                        cars[h].push(car_at(&pre, sim.position as f64));
                        h += 1;
                    }
                }
            }
            for (h, c) in cars.iter().enumerate() {
                let share = |radius: f64| {
                    c.iter()
                        .flatten()
                        .map(|a| {
                            c.iter()
                                .flatten()
                                .filter(|b| (a.0 - b.0).hypot(a.1 - b.1) <= radius)
                                .count()
                        })
                        .max()
                        .unwrap_or(0) as f64
                        / c.len() as f64
                };
                est[h] += share(3.0);
                upper[h] += share(6.0);
            }
            windows += 1;
        }
    }
    sizes.sort_unstable();
    println!(
        "{windows} windows of {} (test split, a start every {start_every} frames); states consistent with the two input frames per window: median {} (grid {}×{} at {dx}, {dv})",
        dir.display(),
        sizes[sizes.len() / 2],
        2 * nx + 1,
        2 * nv + 1
    );
    println!(
        "windows whose consistent states reach the grid's edge (bound then too high): {at_edge}"
    );
    for (h, k) in HORIZON_STEPS.iter().enumerate() {
        println!(
            "step {k:>3}: best share within 3 px ≈ {:.3} (at most {:.3})",
            est[h] / windows as f64,
            upper[h] / windows as f64
        );
    }
}
