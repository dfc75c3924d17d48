//! How well a model's response to the control matches the simulator's: from the same start, hold
//! u = +1 and u = −1 for `horizon` steps in the simulator and in the model, and compare the read-out
//! of the model's rollout with the true state (`cknet response`). A model whose B is weakly identified
//! predicts the wrong separation between the two outcomes, however well it predicts either alone.

use super::episode::FrameStack;
use super::{Error, Result};
use crate::analysis::object::centroid;
use crate::env::{EnvKind, Simulator};
use crate::infer::Inference;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The held controls compared.
pub const HELD: [f64; 2] = [1.0, -1.0];

#[derive(Debug, Clone)]
pub struct ResponseOptions {
    /// Start states, each reset from Gymnasium's distribution and then driven for a random warm-up
    /// (MountainCar: up to 80 steps of random pushes, so starts have speed; CartPole: up to 10 steps
    /// at u = 0, so the pole has not fallen).
    pub starts: usize,
    pub horizon: usize,
    pub seed: u64,
    /// Random plans per start whose outcomes the model must rank as the simulator does (0: none).
    pub plans: usize,
}

/// One read-out component's figures at the horizon, averaged over the starts.
#[derive(Debug, Clone, serde::Serialize)]
pub struct OutputResponse {
    pub name: String,
    /// Mean of y(+1) − y(−1) in the simulator.
    pub true_separation: f64,
    /// Mean of ŷ(+1) − ŷ(−1) read from the model's rollouts.
    pub model_separation: f64,
    /// Mean |(ŷ(+1) − ŷ(−1)) − (y(+1) − y(−1))|: the error of the response itself.
    pub separation_error: f64,
    /// Mean |ŷ − y| under u = +1 and under u = −1.
    pub error_plus: f64,
    pub error_minus: f64,
    /// Mean |y(0) − y_start| under u = 0 in the simulator: how far the system moves on its own.
    pub true_drift: f64,
    /// The same from the model's read-outs of its rollout and of the encoded start: below
    /// `true_drift`, the model thinks the system calmer than it is (an LQR on it acts too little).
    pub model_drift: f64,
    /// Mean |ŷ(0) − y(0)| at the horizon.
    pub drift_error: f64,
    /// Share of starts where the model's separation has the simulator's sign.
    pub sign_agreement: f64,
    /// Mean over starts of the Spearman correlation between the model's and the simulator's
    /// values at the horizon under random plans: 1 ranks every plan as the simulator does, −1
    /// backwards (what a planner needs). NaN without plans.
    pub plan_rank_correlation: f64,
}

/// The same comparison on the object's column in the frames: the true frame at the horizon against
/// the model's decoded prediction (what the prediction loss trains), in pixels of the model's frame.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ObjectResponse {
    /// Mean column(+1) − column(−1) in the true frames.
    pub true_separation_px: f64,
    /// The same in the decoded predictions, over starts where both predicted objects were found.
    pub model_separation_px: f64,
    pub separation_error_px: f64,
    /// Mean distance of the predicted from the true object (both branches), where found.
    pub error_px: f64,
    /// Starts where a predicted object vanished (they count in no mean above).
    pub vanished: usize,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ResponseReport {
    pub env: EnvKind,
    pub horizon: usize,
    pub starts: usize,
    pub outputs: Vec<OutputResponse>,
    pub object: ObjectResponse,
}

/// Per start: the true and the read-out state at the horizon under each held control, and the
/// object's centroid in the true and the predicted frame.
struct Outcome {
    truth: [Vec<f64>; 2],
    model: [Vec<f64>; 2],
    true_object: [Option<(f64, f64)>; 2],
    model_object: [Option<(f64, f64)>; 2],
    /// The true and the read-out state at the start and, under u = 0, at the horizon.
    start: [Vec<f64>; 2],
    unforced: [Vec<f64>; 2],
    /// Under each random plan: the true and the read-out state at the horizon.
    plan_truth: Vec<Vec<f64>>,
    plan_model: Vec<Vec<f64>>,
}

pub fn measure(model: &Inference, env: EnvKind, opts: &ResponseOptions) -> Result<ResponseReport> {
    let readout = model.readout.as_ref().ok_or(Error::NoReadout)?;
    // Each output's true value is its formula on the simulator's state.
    let columns: Vec<String> = env.state_names().iter().map(|s| s.to_string()).collect();
    let formulas = readout
        .truth(&columns)
        .into_iter()
        .enumerate()
        .map(|(i, f)| {
            f.ok_or_else(|| {
                Error::invalid(
                    "env",
                    format!(
                        "read-out output '{}' ({}) is not a function of {env}'s state ({})",
                        readout.names[i],
                        readout.formula(i),
                        columns.join(", ")
                    ),
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let truth_of =
        |state: Vec<f64>| -> Vec<f64> { formulas.iter().map(|f| f.eval(&state)).collect() };
    if opts.starts == 0 {
        return Err(Error::invalid("starts", "must be at least 1"));
    }
    if opts.horizon == 0 {
        return Err(Error::invalid("horizon", "must be at least 1"));
    }
    let m = &model.config.model;
    let preprocess = m
        .preprocess
        .ok_or_else(|| Error::invalid("model", "the model records no image preprocessing"))?;
    let mut rng = StdRng::seed_from_u64(opts.seed);
    // Plans have their own RNG, so that the starts do not depend on how many plans there are.
    let mut plan_rng = StdRng::seed_from_u64(opts.seed ^ 0x504C_414E);
    let mut outcomes = Vec::with_capacity(opts.starts);
    for _ in 0..opts.starts {
        let mut sim = env.reset(&mut rng);
        let mut stack = FrameStack::new(preprocess, m.stack);
        let state = warm_up(sim.as_mut(), env, m.stack, &mut stack, &mut rng);
        let z0 = model.encode(&state)?.mean;
        let start = sim.state();
        let mut truth: [Vec<f64>; 2] = Default::default();
        let mut predicted: [Vec<f64>; 2] = Default::default();
        let (mut true_object, mut model_object) = ([None; 2], [None; 2]);
        // u held for the horizon from the start: the simulator's branch and the model's last latent.
        let hold = |u: f64| -> Result<_> {
            let mut branch = env
                .simulator(&start)
                .map_err(|e| Error::Planner(e.to_string()))?;
            for _ in 0..opts.horizon {
                branch.step(u);
            }
            let controls = vec![u as f32; opts.horizon * model.controls()];
            let traj = model.predict(&z0, &controls, 1, opts.horizon)?;
            Ok((branch, traj[opts.horizon * model.latent()..].to_vec()))
        };
        for (i, &u) in HELD.iter().enumerate() {
            let (branch, last) = hold(u)?;
            truth[i] = truth_of(branch.state());
            let seen: Vec<f32> = preprocess
                .apply(&branch.render())
                .into_iter()
                .map(|v| v as f32 / 255.0)
                .collect();
            true_object[i] = centroid(&seen, m.width);
            predicted[i] = readout.apply(&last);
            let decoded = model.decode(&last, &|| false)?;
            let newest = &decoded[decoded.len() - m.height * m.width..];
            model_object[i] = centroid(newest, m.width);
        }
        let unforced = {
            let (branch, last) = hold(0.0)?;
            [truth_of(branch.state()), readout.apply(&last)]
        };
        let plans: Vec<Vec<f32>> = (0..opts.plans)
            .map(|_| random_plan(opts.horizon, model.controls(), &mut plan_rng))
            .collect();
        let mut plan_truth = Vec::with_capacity(plans.len());
        for plan in &plans {
            let mut branch = env
                .simulator(&start)
                .map_err(|e| Error::Planner(e.to_string()))?;
            for &u in plan.iter().step_by(model.controls()) {
                branch.step(u as f64);
            }
            plan_truth.push(truth_of(branch.state()));
        }
        let traj = model.predict(&z0, &plans.concat(), plans.len(), opts.horizon)?;
        let per_plan = (opts.horizon + 1) * model.latent();
        let plan_model = traj
            .chunks_exact(per_plan)
            .map(|t| readout.apply(&t[per_plan - model.latent()..]))
            .collect();
        outcomes.push(Outcome {
            truth,
            model: predicted,
            true_object,
            model_object,
            start: [truth_of(start.clone()), readout.apply(&z0)],
            unforced,
            plan_truth,
            plan_model,
        });
    }
    let outputs = readout
        .names
        .iter()
        .enumerate()
        .map(|(j, name)| summarise(name, j, &outcomes))
        .collect();
    Ok(ResponseReport {
        env,
        horizon: opts.horizon,
        starts: opts.starts,
        outputs,
        object: summarise_object(&outcomes),
    })
}

/// A plan of three equal segments, each a constant push drawn from U(−1, 1) (the first control
/// value of each step; further ones, if any, the same).
fn random_plan(horizon: usize, controls: usize, rng: &mut StdRng) -> Vec<f32> {
    let pushes: [f32; 3] = std::array::from_fn(|_| rng.random_range(-1.0..=1.0));
    (0..horizon)
        .flat_map(|t| std::iter::repeat_n(pushes[t * 3 / horizon], controls))
        .collect()
}

/// Spearman's correlation of two samples (ties ranked in order; NaN if either is constant).
pub fn rank_correlation(a: &[f64], b: &[f64]) -> f64 {
    let ranks = |x: &[f64]| {
        let mut order: Vec<usize> = (0..x.len()).collect();
        order.sort_by(|&i, &j| x[i].total_cmp(&x[j]));
        let mut r = vec![0.0; x.len()];
        for (rank, &i) in order.iter().enumerate() {
            r[i] = rank as f64;
        }
        r
    };
    let (ra, rb) = (ranks(a), ranks(b));
    let n = a.len() as f64;
    let mean = (n - 1.0) / 2.0;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        sab += (x - mean) * (y - mean);
        saa += (x - mean).powi(2);
        sbb += (y - mean).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

/// Drives `sim` to a start state and returns the model state `[c, H, W]` of its last c frames.
fn warm_up(
    sim: &mut dyn Simulator,
    env: EnvKind,
    stack: usize,
    frames: &mut FrameStack,
    rng: &mut StdRng,
) -> Vec<f32> {
    let extra = match env {
        EnvKind::MountainCar => rng.random_range(0..=80),
        EnvKind::CartPole => rng.random_range(0..=10),
    };
    let mut push = 0.0;
    let mut state = frames.push(&sim.render());
    for t in 0..stack - 1 + extra {
        if env == EnvKind::MountainCar && t % 20 == 0 {
            push = rng.random_range(-1.0..=1.0);
        }
        sim.step(push);
        state = frames.push(&sim.render());
    }
    state
}

fn summarise_object(outcomes: &[Outcome]) -> ObjectResponse {
    let column_gap = |o: &[Option<(f64, f64)>; 2]| Some(o[0]?.1 - o[1]?.1);
    let (mut n, mut sums, mut vanished) = (0usize, [0.0; 4], 0);
    for o in outcomes {
        let (Some(t), Some(p)) = (column_gap(&o.true_object), column_gap(&o.model_object)) else {
            vanished += usize::from(o.model_object.iter().any(Option::is_none));
            continue;
        };
        let miss = |i: usize| {
            let (a, b) = (o.model_object[i].unwrap(), o.true_object[i].unwrap());
            (a.0 - b.0).hypot(a.1 - b.1)
        };
        n += 1;
        sums[0] += t;
        sums[1] += p;
        sums[2] += (p - t).abs();
        sums[3] += (miss(0) + miss(1)) / 2.0;
    }
    let mean = |s: f64| if n == 0 { f64::NAN } else { s / n as f64 };
    ObjectResponse {
        true_separation_px: mean(sums[0]),
        model_separation_px: mean(sums[1]),
        separation_error_px: mean(sums[2]),
        error_px: mean(sums[3]),
        vanished,
    }
}

fn summarise(name: &str, j: usize, outcomes: &[Outcome]) -> OutputResponse {
    let n = outcomes.len() as f64;
    let mean = |f: &dyn Fn(&Outcome) -> f64| outcomes.iter().map(f).sum::<f64>() / n;
    let true_sep = |o: &Outcome| o.truth[0][j] - o.truth[1][j];
    let model_sep = |o: &Outcome| o.model[0][j] - o.model[1][j];
    OutputResponse {
        name: name.to_string(),
        true_separation: mean(&true_sep),
        model_separation: mean(&model_sep),
        separation_error: mean(&|o| (model_sep(o) - true_sep(o)).abs()),
        error_plus: mean(&|o| (o.model[0][j] - o.truth[0][j]).abs()),
        error_minus: mean(&|o| (o.model[1][j] - o.truth[1][j]).abs()),
        true_drift: mean(&|o| (o.unforced[0][j] - o.start[0][j]).abs()),
        model_drift: mean(&|o| (o.unforced[1][j] - o.start[1][j]).abs()),
        drift_error: mean(&|o| (o.unforced[1][j] - o.unforced[0][j]).abs()),
        sign_agreement: mean(&|o| f64::from(model_sep(o) * true_sep(o) > 0.0)),
        plan_rank_correlation: mean(&|o| {
            let column = |rows: &[Vec<f64>]| rows.iter().map(|y| y[j]).collect::<Vec<_>>();
            rank_correlation(&column(&o.plan_model), &column(&o.plan_truth))
        }),
    }
}
