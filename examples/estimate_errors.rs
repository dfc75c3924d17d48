//! Which part of the state estimate loses CartPole's hard starts? The true-state reference LQR
//! (`cknet control --true-state`'s gains) is fed a mix: the model's read-out of the frames (raw, or
//! through the read-out's Kalman filter where it has one), with chosen components, or the first K
//! steps, replaced by the true state. It prints how many of the 50 hard starts (`--seed 0`'s) stay
//! up for 500 steps, and the read-out's error against the truth at chosen steps: root mean square
//! and mean signed toward the truth's sign (negative: the read-out shrinks toward zero), raw and
//! filtered, for x, ẋ, θ, θ̇.
//!
//! `cargo run --release --example estimate_errors -- MODEL [raw|filtered] [TRUE_COMPONENTS] [K]`
//! with TRUE_COMPONENTS like `3` (θ̇) or `2+3` (θ and θ̇), or `-` for none.

use cknet::control::episode::FrameStack;
use cknet::control::reference::StateLqr;
use cknet::control::tracking::Tracking;
use cknet::env::{start::StartSpec, EnvKind};
use cknet::infer::Inference;
use rand::SeedableRng;

const HARD_STARTS: &str = "theta=0.15|-0.15,theta_dot=-0.3:0.3,x_dot=-0.3:0.3,x=-0.5:0.5";
const REPORTED: [usize; 9] = [0, 1, 2, 3, 5, 8, 12, 20, 40];

/// Sums of squared and signed errors per component at one step, over the episodes alive then.
#[derive(Default, Clone, Copy)]
struct Errors {
    squared: [f64; 4],
    signed: [f64; 4],
    count: usize,
}

impl Errors {
    fn add(&mut self, estimate: &[f64], truth: &[f64]) {
        for j in 0..4 {
            let e = estimate[j] - truth[j];
            self.squared[j] += e * e;
            self.signed[j] += e * truth[j].signum();
        }
        self.count += 1;
    }

    fn show(&self) -> String {
        let n = self.count.max(1) as f64;
        (0..4)
            .map(|j| {
                format!(
                    "{:.3} ({:+.3})",
                    (self.squared[j] / n).sqrt(),
                    self.signed[j] / n
                )
            })
            .collect::<Vec<_>>()
            .join("  ")
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        eprintln!("usage: estimate_errors MODEL [raw|filtered] [TRUE_COMPONENTS|-] [K]");
        std::process::exit(2);
    };
    let model = Inference::load(std::path::Path::new(path)).expect("a CartPole checkpoint");
    let filtered = args.get(1).is_some_and(|a| a == "filtered");
    let truth_of: Vec<usize> = match args.get(2).map(String::as_str) {
        None | Some("-") => vec![],
        Some(list) => list.split('+').map(|j| j.parse().expect("0..3")).collect(),
    };
    let true_first: usize = args.get(3).map_or(0, |k| k.parse().expect("a step count"));
    let readout = model.readout.as_ref().expect("a model with a read-out");
    let spec: StartSpec = HARD_STARTS.parse().unwrap();
    let reference = StateLqr::new(EnvKind::CartPole, &[1.0, 0.1, 10.0, 0.1], 0.1).unwrap();
    let steps = REPORTED[REPORTED.len() - 1] + 1;
    let (mut raw, mut filt) = (
        vec![Errors::default(); steps],
        vec![Errors::default(); steps],
    );
    let mut balanced = 0;
    for i in 0..50u64 {
        let mut sim = spec
            .reset(EnvKind::CartPole, &mut rand::rngs::StdRng::seed_from_u64(i))
            .unwrap();
        let mut stack = FrameStack::of_model(&model).unwrap();
        let mut tracking = Tracking::of(readout);
        let mut up = true;
        for t in 0..500 {
            let s = sim.state();
            let z = model.encode(&stack.push(&sim.render())).unwrap().mean;
            let y = readout.apply(&z);
            let x = match &mut tracking {
                Some(tr) => {
                    tr.observe(readout, &z);
                    tr.estimate().unwrap().to_vec()
                }
                None => y.clone(),
            };
            if t < steps {
                raw[t].add(&y, &s);
                filt[t].add(&x, &s);
            }
            let mut fed = if filtered { x } else { y };
            for &j in &truth_of {
                fed[j] = s[j];
            }
            if t < true_first {
                fed = s.clone();
            }
            let u = reference.control(&fed).clamp(-1.0, 1.0);
            if let Some(tr) = &mut tracking {
                tr.applied(&[u]);
            }
            if sim.step(u).terminated {
                up = false;
                break;
            }
        }
        balanced += up as usize;
    }
    println!("balanced {balanced} of 50");
    println!("step  alive  raw rms (signed) x, x_dot, theta, theta_dot  |  filtered");
    for t in REPORTED {
        println!(
            "{t:>4}  {:>5}  {}  |  {}",
            raw[t].count,
            raw[t].show(),
            filt[t].show()
        );
    }
}
