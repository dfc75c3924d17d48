//! Planners on a known linear system, the closed loop, and the read-out stored in a checkpoint.

mod common;

use cknet::analysis::{Readout, SystemFacts};
use cknet::checkpoint::Checkpoint;
use cknet::config::Preset;
use cknet::control::{lqr, CemSettings, Error, Method, Planner, Task};
use cknet::goal::Goal;
use cknet::infer::Inference;
use cknet::model::koopman::LatentSystem;
use nalgebra::DMatrix;
use std::sync::Arc;

/// A tiny model (L = 4, n = 1) whose dynamics are replaced by a known system
/// z' = A z + B u with A = diag(1.02, 0.9, 0.8, 0.5), B = (1, 0.5, 0, 0)ᵀ, read out as y = z₀ + 1.
fn known_system() -> Inference {
    let mut model =
        Inference::from_checkpoint(common::fresh_checkpoint(Preset::Tiny.config(), 5)).unwrap();
    let a = [
        1.02, 0.0, 0.0, 0.0, 0.0, 0.9, 0.0, 0.0, 0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 0.0, 0.5,
    ];
    let b = [1.0, 0.5, 0.0, 0.0];
    model.system = LatentSystem::new(a.to_vec(), b.to_vec(), 4, 1);
    let (a64, b64) = cknet::analysis::matrices_from_rows(&a, &b, 4, 1);
    model.facts = SystemFacts::of(a64, b64, 0.1, 1e-9).unwrap();
    model.readout = Some(Readout {
        names: vec!["x".into()],
        latent: 4,
        c: vec![1.0, 0.0, 0.0, 0.0],
        d: vec![1.0],
        r2: vec![1.0],
        samples: 0,
        fitted_on: "synthetic".into(),
        formulas: vec![],
        quadratic: None,
        calibration: Vec::new(),
        filter: None,
    });
    model
}

fn task(horizon: usize) -> Task {
    Task {
        goal: Goal {
            target: vec![3.0],
            q: vec![1.0],
            linear: vec![],
            r: 0.5,
        },
        u_min: vec![-10.0],
        u_max: vec![10.0],
        horizon,
        terminal_cost: true,
    }
}

#[test]
fn lqr_gain_is_the_dare_solution_and_drives_the_read_out_to_the_target() {
    let model = Arc::new(known_system());
    let mut planner = Planner::new(model.clone(), task(200), Method::Lqr).unwrap();
    let reg = planner.regulator().unwrap().clone();
    // The gain equals the one computed from an independent DARE solve of the same cost.
    let c = DMatrix::from_row_slice(1, 4, &[1.0, 0.0, 0.0, 0.0]);
    let q = c.transpose() * &c + DMatrix::identity(4, 4) * 1e-6;
    let sol = lqr::dare(
        &model.facts.a,
        &model.facts.b,
        &q,
        &DMatrix::from_element(1, 1, 0.5),
    )
    .unwrap();
    assert!((&reg.k - &sol.k).norm() < 1e-9 * sol.k.norm());
    // The steady state reads out as the target.
    assert!((reg.z_star[0] + 1.0 - 3.0).abs() < 1e-6, "{}", reg.z_star);
    let plan = planner.plan(&[0.0; 4]).unwrap();
    let last = *plan.readouts.last().unwrap();
    assert!((last - 3.0).abs() < 1e-3, "read-out after 200 steps {last}");
}

#[test]
fn bounds_are_respected_by_every_planner() {
    let model = Arc::new(known_system());
    let mut tight = task(20);
    tight.u_min = vec![-0.05];
    tight.u_max = vec![0.08];
    for method in [
        Method::Lqr,
        Method::Cem(CemSettings::default()),
        Method::Mpc,
    ] {
        let mut planner = Planner::new(model.clone(), tight.clone(), method).unwrap();
        let plan = planner.plan(&[0.0; 4]).unwrap();
        assert_eq!(plan.controls.len(), 20);
        assert!(
            plan.controls.iter().all(|&u| (-0.05..=0.08).contains(&u)),
            "{method:?}: {:?}",
            plan.controls
        );
        // The target is far above: LQR's first control is clipped at the upper bound; CEM's (three
        // rounds from a zero mean) pushes up.
        if method == Method::Lqr {
            assert!(
                (plan.controls[0] - 0.08).abs() < 1e-6,
                "{}",
                plan.controls[0]
            );
        } else {
            assert!(plan.controls[0] > 0.0, "{}", plan.controls[0]);
        }
    }
}

#[test]
fn mpc_costs_no_more_than_the_lqr_law_or_cem_and_beats_clipped_lqr_under_a_binding_bound() {
    let model = Arc::new(known_system());
    let z0 = [0.5, -0.2, 0.1, 0.0];
    // Unconstrained, the finite-horizon optimum with the LQR cost-to-go as terminal cost is close
    // to the LQR law (not equal: the planners' cost weighs u², the law (u − u*)² and a tiny latent
    // regularisation), and the QP's plan, the exact optimum of that cost, costs no more than it.
    let mut lqr = Planner::new(model.clone(), task(15), Method::Lqr).unwrap();
    let mut mpc = Planner::new(model.clone(), task(15), Method::Mpc).unwrap();
    let (law, got) = (lqr.plan(&z0).unwrap(), mpc.plan(&z0).unwrap());
    for (u, w) in got.controls.iter().zip(&law.controls) {
        assert!(
            (u - w).abs() < 0.01,
            "{:?} vs {:?}",
            got.controls,
            law.controls
        );
    }
    assert!(got.cost <= law.cost, "{} vs {}", got.cost, law.cost);
    // Nor does any sequence CEM finds with many samples.
    let settings = CemSettings {
        candidates: 512,
        iterations: 12,
        elites: 32,
        init_std: 0.5,
        seed: 3,
        reencode_every: 0,
    };
    let sampled = Planner::new(model.clone(), task(15), Method::Cem(settings))
        .unwrap()
        .plan(&z0)
        .unwrap();
    assert!(got.cost <= sampled.cost, "{} vs {}", got.cost, sampled.cost);
    // With a bound that binds, the QP's optimum costs less than clipping the LQR law.
    let mut tight = task(15);
    (tight.u_min, tight.u_max) = (vec![-0.3], vec![0.3]);
    let clipped = Planner::new(model.clone(), tight.clone(), Method::Lqr)
        .unwrap()
        .plan(&z0)
        .unwrap();
    let optimal = Planner::new(model, tight, Method::Mpc)
        .unwrap()
        .plan(&z0)
        .unwrap();
    assert!(clipped.controls.contains(&0.3), "{:?}", clipped.controls);
    assert!(optimal.controls.iter().all(|u| u.abs() <= 0.3 + 1e-6));
    assert!(
        optimal.cost < clipped.cost,
        "{} vs {}",
        optimal.cost,
        clipped.cost
    );
}

#[test]
fn cem_finds_the_quadratic_optimum() {
    // With the LQR cost-to-go as terminal cost, the optimal finite-horizon sequence follows the LQR
    // law, so CEM's plan must match LQR's and cost no more.
    let model = Arc::new(known_system());
    let z0 = [0.5, -0.2, 0.1, 0.0];
    let mut lqr = Planner::new(model.clone(), task(3), Method::Lqr).unwrap();
    let best = lqr.plan(&z0).unwrap();
    let settings = CemSettings {
        candidates: 512,
        iterations: 12,
        elites: 32,
        init_std: 0.5,
        seed: 7,
        reencode_every: 0,
    };
    let mut cem = Planner::new(model.clone(), task(3), Method::Cem(settings)).unwrap();
    let found = cem.plan(&z0).unwrap();
    // CEM scores its candidates in the condensed form: its plan's read-outs are those of the plan's
    // controls rolled out step by step.
    let rolled = model.predict(&z0, &found.controls, 1, 3).unwrap();
    let want = model.readout.as_ref().unwrap().apply_rows(&rolled);
    assert_eq!(found.readouts.len(), want.len());
    for (got, want) in found.readouts.iter().zip(&want) {
        assert!(
            (got - want).abs() <= 1e-5 * want.abs().max(1.0),
            "{got} vs {want}"
        );
    }
    for (u, want) in found.controls.iter().zip(&best.controls) {
        assert!(
            (u - want).abs() < 0.05,
            "{:?} vs {:?}",
            found.controls,
            best.controls
        );
    }
    assert!(
        found.cost <= best.cost * (1.0 + 1e-3),
        "{} vs {}",
        found.cost,
        best.cost
    );
}

#[test]
fn cem_plans_on_a_second_order_read_out_and_can_leave_out_the_terminal_cost() {
    // y = z₀ + 1 + 0.5 z₀²: the same linear part as `known_system`'s read-out and a product term.
    let mut model = known_system();
    let l = 4;
    let mut q = vec![0.0; cknet::analysis::readout::triangle(l)];
    q[0] = 0.5;
    let linear = model.readout.clone().unwrap();
    model.readout.as_mut().unwrap().quadratic = Some(cknet::analysis::readout::Quadratic {
        c: linear.c.clone(),
        d: linear.d.clone(),
        q,
        r2: vec![1.0],
    });
    let model = Arc::new(model);
    let z0 = [0.5, -0.2, 0.1, 0.0];
    let settings = CemSettings {
        candidates: 64,
        iterations: 2,
        elites: 8,
        init_std: 0.5,
        seed: 3,
        reencode_every: 0,
    };
    for terminal_cost in [true, false] {
        let task = Task {
            terminal_cost,
            ..task(5)
        };
        let mut cem = Planner::new(model.clone(), task.clone(), Method::Cem(settings)).unwrap();
        let plan = cem.plan(&z0).unwrap();
        // Its read-outs are the second-order ones of its controls rolled out.
        let rolled = model.predict(&z0, &plan.controls, 1, 5).unwrap();
        let readout = model.readout.as_ref().unwrap();
        let want = readout.apply_rows(&rolled);
        for (i, (got, want)) in plan.readouts.iter().zip(&want).enumerate() {
            let z = rolled[i * l] as f64;
            assert!((want - (z + 1.0 + 0.5 * z * z)).abs() < 1e-5);
            assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        }
        // Its cost is the stage costs, plus the LQR cost-to-go only where the task asks for it.
        let stages: f64 = plan.readouts[1..]
            .iter()
            .map(|y| (y - 3.0).powi(2))
            .sum::<f64>()
            + plan
                .controls
                .iter()
                .map(|&u| 0.5 * (u as f64).powi(2))
                .sum::<f64>();
        let reg = cem.regulator().expect("a quadratic goal has a regulator");
        let dz = nalgebra::DVector::from_iterator(l, rolled[5 * l..].iter().map(|&v| v as f64))
            - &reg.z_star;
        let to_go = (dz.transpose() * &reg.p * &dz)[(0, 0)];
        let want = stages + if terminal_cost { to_go } else { 0.0 };
        assert!(
            (plan.cost - want).abs() < 1e-6 * want.abs().max(1.0),
            "terminal {terminal_cost}: {} vs {want}",
            plan.cost
        );
    }
}

#[test]
fn bad_tasks_are_refused_naming_the_field() {
    let model = Arc::new(known_system());
    let field = |t: Task, method: Method| match Planner::new(model.clone(), t, method) {
        Err(Error::Invalid { field, .. }) => field,
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("accepted"),
    };
    let mut t = task(5);
    t.goal.target = vec![f64::NAN];
    assert_eq!(field(t, Method::Lqr), "goal.target");
    let mut t = task(5);
    t.goal.target = vec![1.0, 2.0];
    assert_eq!(field(t, Method::Lqr), "goal.target");
    // A negative weight is for CEM: LQR and MPC refuse it, CEM plans it.
    let mut t = task(5);
    t.goal.q = vec![-1.0];
    assert_eq!(field(t.clone(), Method::Lqr), "weights.q");
    assert_eq!(field(t.clone(), Method::Mpc), "weights.q");
    assert!(Planner::new(model.clone(), t, Method::Cem(CemSettings::default())).is_ok());
    // So is a linear term with no quadratic weight beside it.
    let mut t = task(5);
    (t.goal.q, t.goal.linear) = (vec![0.0], vec![1.0]);
    assert_eq!(field(t, Method::Lqr), "goal.linear");
    let mut t = task(5);
    t.goal.linear = vec![1.0, 2.0];
    assert_eq!(field(t, Method::Cem(CemSettings::default())), "goal.linear");
    let mut t = task(5);
    t.goal.r = 0.0;
    assert_eq!(field(t, Method::Lqr), "weights.r");
    let mut t = task(5);
    t.u_min = vec![1.0];
    t.u_max = vec![-1.0];
    assert_eq!(field(t, Method::Lqr), "bounds");
    let mut t = task(5);
    t.u_min = vec![-1.0, -1.0];
    assert_eq!(field(t, Method::Lqr), "u_min");
    assert_eq!(field(task(0), Method::Lqr), "horizon");
    assert_eq!(field(task(0), Method::Mpc), "horizon");
    // The energy alias needs `height` and `velocity` read-outs.
    let names = model.readout.as_ref().unwrap().names.clone();
    assert_eq!(
        Goal::named("mountaincar-energy", &names).unwrap_err().field,
        "goal.cost"
    );
    // No read-out at all.
    let mut bare = known_system();
    bare.readout = None;
    assert!(matches!(
        Planner::new(Arc::new(bare), task(5), Method::Lqr),
        Err(Error::NoReadout)
    ));
}

/// The known system's read-out with a Kalman filter in read-out space: `y' = 1.02 y + u − 0.02`
/// (the latent's first mode, moved by the read-out's offset of 1), process noise 1e-4, read-out
/// noise 1e-2.
fn filtered_known_system() -> Inference {
    use cknet::analysis::filter::ReadoutFilter;
    let mut model = known_system();
    let (f, q, r) = (1.02, 1e-4, 1e-2);
    let dare = lqr::dare(
        &DMatrix::from_element(1, 1, f),
        &DMatrix::identity(1, 1),
        &DMatrix::from_element(1, 1, q),
        &DMatrix::from_element(1, 1, r),
    )
    .unwrap();
    let gain = ReadoutFilter::gain_of(&dare.p, &DMatrix::from_element(1, 1, r)).unwrap();
    let readout = model.readout.as_mut().unwrap();
    readout.filter = Some(ReadoutFilter {
        f: vec![f],
        g: vec![1.0],
        h: vec![-0.02],
        feedthrough: vec![0.0],
        gain: vec![gain[(0, 0)]],
        process_noise: vec![q],
        readout_noise: vec![r],
        r2: vec![0.9],
        transitions: 0,
        readouts: 0,
    });
    readout.validate(4, 1).unwrap();
    model
}

#[test]
fn a_feedback_loop_plans_on_the_filtered_estimate_and_plan_alone_does_not() {
    let model = Arc::new(filtered_known_system());
    let mut plain = Planner::new(Arc::new(known_system()), task(20), Method::Lqr).unwrap();
    let mut looped = Planner::new(model.clone(), task(20), Method::Lqr).unwrap();
    assert!(looped.filters() && !plain.filters());
    let filter = model.readout.as_ref().unwrap().filter.clone().unwrap();
    // The first frame is taken as it is read.
    let z0 = [0.5f32, 0.0, 0.0, 0.0];
    let first = looped.plan_observed(&z0).unwrap();
    assert_eq!(first, plain.plan(&z0).unwrap());
    let u0 = first.controls[0] as f64;
    // The next read-out is off the model's prediction by 0.3: the estimate moves only part of the
    // way, and the early gain (large start uncertainty) is above the steady state's.
    let predicted = 1.02 * 1.5 + u0 - 0.02;
    let z1 = [(predicted - 1.0 + 0.3) as f32, 0.0, 0.0, 0.0];
    let second = looped.plan_observed(&z1).unwrap();
    let estimate = second.readouts[0];
    let read = z1[0] as f64 + 1.0;
    assert!(
        estimate > predicted + 1e-6 && estimate < read - 1e-6,
        "estimate {estimate} between prediction {predicted} and read-out {read}"
    );
    assert!((estimate - predicted) / 0.3 > filter.gain[0]);
    assert_ne!(second, plain.plan(&z1).unwrap());
    // Plan on its own, a stateless call, never filters.
    assert_eq!(looped.plan(&z1).unwrap(), plain.plan(&z1).unwrap());
    // A new episode starts from its read-out again.
    looped.reset();
    assert_eq!(looped.plan_observed(&z1).unwrap(), plain.plan(&z1).unwrap());
    // A control applied without a plan (a stale answer) is predicted through: once the gain has
    // settled below one, the estimate follows it.
    let after = |stale: bool| {
        let mut p = Planner::new(model.clone(), task(20), Method::Lqr).unwrap();
        for z in [z0, z1, z1] {
            p.plan_observed(&z).unwrap();
        }
        if stale {
            p.applied(&[2.0]);
        }
        p.plan_observed(&z1).unwrap().readouts[0]
    };
    let (with_stale, without) = (after(true), after(false));
    assert!(with_stale > without + 0.5, "{with_stale} vs {without}");
}

#[test]
fn a_readout_survives_the_checkpoint_file_and_training_drops_it() {
    let data = tempfile::tempdir().unwrap();
    common::synthetic_dataset(data.path(), false);
    let run = common::tiny_run(data.path(), 2);
    let path = run.path().join("checkpoint.safetensors");
    let mut ckpt = Checkpoint::load(&path, &candle_core::Device::Cpu).unwrap();
    assert!(ckpt.readout.is_none());
    let model = Inference::from_checkpoint(ckpt.clone()).unwrap();
    let train = cknet::data::Dataset::open_split(data.path(), cknet::data::Split::Train).unwrap();
    let columns = &train.meta.system.states;
    let fit = cknet::eval::fit_readout(
        &model,
        &train,
        &cknet::analysis::readout::Output::columns(columns),
        cknet::eval::ReadoutOptions::default(),
    )
    .unwrap();
    assert_eq!(fit.outputs(), 2);
    // Fitted on rollouts too: each start gives its encoding and 3 predicted latents.
    let along = cknet::eval::fit_readout(
        &model,
        &train,
        &cknet::analysis::readout::Output::columns(columns),
        cknet::eval::ReadoutOptions {
            rollout_steps: 3,
            terms: cknet::analysis::readout::Terms::Quadratic,
            calibrate: false,
        },
    )
    .unwrap();
    assert_eq!(along.samples % 4, 0, "{} rows", along.samples);
    assert!(along.samples >= 4 && along.fitted_on.ends_with("rollouts of 1..=3 steps"));
    assert_ne!(along.c, fit.c);
    let second = along
        .quadratic
        .as_ref()
        .expect("fitted with second-order terms");
    let l = model.latent();
    assert_eq!(second.q.len(), 2 * l * (l + 1) / 2);
    // More terms on the same rows never fit worse.
    for (full, first) in second.r2.iter().zip(&along.r2) {
        assert!(full >= &(first - 1e-9), "{full} < {first}");
    }
    // `cknet readout --filter`'s fit on the same split: one R² per output, a stable filter.
    let mut fit = fit;
    let filtered = cknet::eval::filter::fit_filter(&model, &train, &fit).unwrap();
    assert_eq!(filtered.filter.r2.len(), 2);
    assert_eq!(filtered.raw_r2.len(), 2);
    assert!(filtered.filter.error_dynamics_radius() < 1.0);
    fit.filter = Some(filtered.filter);
    ckpt.readout = Some(fit.clone());
    ckpt.save(&path).unwrap();
    let back = Checkpoint::load(&path, &candle_core::Device::Cpu).unwrap();
    assert_eq!(back.readout, Some(fit.clone()));
    // `cknet inspect` shows it, as text and as JSON.
    let inspect = |json: bool| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"));
        c.arg("inspect").arg(&path);
        if json {
            c.arg("--json");
        }
        let out = c.output().unwrap();
        assert!(out.status.success());
        String::from_utf8(out.stdout).unwrap()
    };
    let line = format!("{} R² {:.3}", fit.names[0], fit.r2[0]);
    assert!(
        inspect(false).contains(&line),
        "{line} not in\n{}",
        inspect(false)
    );
    assert!(inspect(false).contains("filtered in feedback loops"));
    let json: serde_json::Value = serde_json::from_str(&inspect(true)).unwrap();
    assert_eq!(
        json["readout"]["filter"]["r2"],
        serde_json::json!(fit.filter.as_ref().unwrap().r2)
    );
    assert_eq!(json["readout"]["names"], serde_json::json!(fit.names));
    assert_eq!(json["readout"]["samples"], fit.samples);
}

#[test]
fn the_mountaincar_model_pumps_the_car_to_the_flag_from_pixels() {
    // The shipped model with its read-out, in process: a short version of `cknet control`.
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/mountaincar.safetensors");
    let model = Arc::new(Inference::load(&path).unwrap());
    let settings = CemSettings {
        candidates: 64,
        iterations: 2,
        elites: 6,
        ..Default::default()
    };
    let planner = Planner::new(
        model.clone(),
        Task::default_of(&model, Some(30)).unwrap(),
        Method::Cem(settings),
    )
    .unwrap();
    let mut controller = cknet::control::episode::LocalController::new(model, planner).unwrap();
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(3);
    let mut sim = cknet::env::EnvKind::MountainCar.reset(&mut rng);
    let ep = cknet::control::episode::run(sim.as_mut(), &mut controller, 400, None).unwrap();
    assert!(ep.success, "not at the flag after {} steps", ep.steps);
}

#[test]
fn rank_correlation_is_spearmans() {
    use cknet::control::response::rank_correlation;
    let a = [0.1, 0.5, 0.3, 0.9];
    assert!((rank_correlation(&a, &[1.0, 3.0, 2.0, 8.0]) - 1.0).abs() < 1e-12);
    assert!((rank_correlation(&a, &[4.0, 2.0, 3.0, 1.0]) + 1.0).abs() < 1e-12);
    // Ranks 0 2 1 3 against 1 0 3 2: Σd² = 1 + 4 + 4 + 1 = 10, ρ = 1 − 6·10 / (4·15) = 0.
    assert!(rank_correlation(&a, &[2.0, 1.0, 4.0, 3.0]).abs() < 1e-12);
}

/// A shipped model's response to held pushes from 6 starts over `horizon` steps, with 8 plans each.
fn shipped_response(
    file: &str,
    env: cknet::env::EnvKind,
    horizon: usize,
) -> (
    Inference,
    cknet::control::response::ResponseOptions,
    cknet::control::response::ResponseReport,
) {
    use cknet::control::response::{measure, ResponseOptions};
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(file);
    let model = Inference::load(&path).unwrap();
    let opts = ResponseOptions {
        starts: 6,
        horizon,
        seed: 0,
        plans: 8,
    };
    let report = measure(&model, env, &opts).unwrap();
    (model, opts, report)
}

#[test]
fn the_shipped_mountaincar_model_responds_to_a_push_as_the_simulator_does() {
    use cknet::control::response::{measure, ResponseOptions};
    let env = cknet::env::EnvKind::MountainCar;
    let (model, opts, report) = shipped_response("mountaincar.safetensors", env, 30);
    let names: Vec<&str> = report.outputs.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(names, ["position", "height", "velocity"]);
    let position = &report.outputs[0];
    assert_eq!(position.name, "position");
    assert!(position.true_separation > 0.5, "{position:?}");
    assert_eq!(position.sign_agreement, 1.0);
    // Within a quarter of the true separation (the model shipped before the pair loss: 3.1×).
    assert!(
        position.separation_error < 0.25 * position.true_separation,
        "{position:?}"
    );
    assert!(position.plan_rank_correlation > 0.8, "{position:?}");
    // Unforced, the car rolls under gravity (about 0.29 in 30 steps); the model knows it (0.25).
    assert!(position.true_drift > 0.1, "{position:?}");
    assert!(
        (position.model_drift / position.true_drift - 1.0).abs() < 0.25,
        "{position:?}"
    );
    assert!(
        position.drift_error < 0.4 * position.true_drift,
        "{position:?}"
    );
    let bad = ResponseOptions { starts: 0, ..opts };
    let err = measure(&model, env, &bad).unwrap_err();
    assert!(err.to_string().contains("starts"), "{err}");
}

#[test]
fn the_shipped_cartpole_model_pushes_cart_and_pole_the_simulators_way() {
    // 8 steps: most pushed poles have not fallen yet.
    let (_, _, report) = shipped_response("cartpole.safetensors", cknet::env::EnvKind::CartPole, 8);
    for name in ["x", "theta"] {
        let o = report.outputs.iter().find(|o| o.name == name).unwrap();
        // The model shipped before the pair loss: sign agreement 0 for both, errors 1.8x and 1.3x the
        // true separation.
        assert_eq!(o.sign_agreement, 1.0, "{o:?}");
        assert!(o.separation_error < 0.6 * o.true_separation.abs(), "{o:?}");
        assert!(o.plan_rank_correlation > 0.6, "{o:?}");
    }
    // Unforced, the pole falls on its own (θ moves 0.022 rad in 8 steps from these starts). The
    // model sees a third of that (0.007): calmer than the system, but not frozen.
    let theta = report.outputs.iter().find(|o| o.name == "theta").unwrap();
    assert!(theta.true_drift > 0.01, "{theta:?}");
    assert!(theta.model_drift > 0.2 * theta.true_drift, "{theta:?}");
}

#[test]
fn both_daemon_clients_reach_the_flag_through_a_loopback_daemon() {
    // The daemon on its own runtime, the blocking clients of `cknet control --server` on this thread.
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/mountaincar.safetensors");
    let model = Arc::new(Inference::load(&path).unwrap());
    let server = runtime.block_on(common::start_model(model, Default::default()));
    let addr = server.addr.to_string();
    let settings = CemSettings {
        candidates: 64,
        iterations: 2,
        elites: 6,
        ..Default::default()
    };
    // The model's own task (its checkpoint's), with a cheaper CEM.
    let task = cknet::client::TaskRequest {
        horizon: Some(30),
        method: Some(Method::Cem(settings)),
        ..Default::default()
    };
    let plan = cknet::client::RemoteController::connect(&addr, "", &task).unwrap();
    let session = cknet::client::SessionController::connect(&addr, "", &task).unwrap();
    let controllers: Vec<Box<dyn cknet::control::episode::Controller>> =
        vec![Box::new(plan), Box::new(session)];
    for (i, mut controller) in controllers.into_iter().enumerate() {
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(4);
        let mut sim = cknet::env::EnvKind::MountainCar.reset(&mut rng);
        let ep =
            cknet::control::episode::run(sim.as_mut(), controller.as_mut(), 400, None).unwrap();
        assert!(
            ep.success,
            "client {i}: not at the flag after {} steps",
            ep.steps
        );
        assert!(ep.timings.iter().all(|t| t.rpc_ms > 0.0));
    }
    runtime.block_on(server.shutdown());
}

#[test]
fn a_session_waits_out_a_busy_daemon_and_gives_up_after_its_limit() {
    // One Control stream at a time: a second session is refused RESOURCE_EXHAUSTED with a RetryInfo
    // delay (1 s) until the first closes.
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/mountaincar.safetensors");
    let model = Arc::new(Inference::load(&path).unwrap());
    let options = cknet::serve::ServeOptions {
        limits: cknet::serve::Limits {
            max_control_streams: 1,
            ..Default::default()
        },
        ..Default::default()
    };
    let server = runtime.block_on(common::start_model(model, options));
    let addr = server.addr.to_string();
    let task = cknet::client::TaskRequest::default();
    use cknet::control::episode::Controller;
    let mut first = cknet::client::SessionController::connect(&addr, "", &task).unwrap();
    first.reset().unwrap();

    let mut impatient = cknet::client::SessionController::connect(&addr, "", &task).unwrap();
    impatient.busy_retry_limit = 1;
    let err = impatient.reset().unwrap_err().to_string();
    assert!(err.contains("ResourceExhausted"), "{err}");
    assert_eq!(impatient.busy_retries, 1);

    let waiting = std::thread::spawn({
        let addr = addr.clone();
        move || {
            let mut second = cknet::client::SessionController::connect(&addr, "", &task).unwrap();
            let started = std::time::Instant::now();
            second.reset().unwrap();
            (second.busy_retries, started.elapsed())
        }
    });
    std::thread::sleep(std::time::Duration::from_millis(1500));
    drop(first);
    let (retries, waited) = waiting.join().unwrap();
    assert!(retries >= 1, "opened without a refusal");
    assert!(waited >= std::time::Duration::from_secs(1), "{waited:?}");
    runtime.block_on(server.shutdown());
}

#[test]
fn control_takes_the_tasks_weights_from_its_flags() {
    let control = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
            .args(["control", "--episodes", "1", "--seed", "3"])
            .args(args)
            .output()
            .unwrap();
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        (out.status.success(), text(&out.stdout), text(&out.stderr))
    };
    let (ok, _, err) = control(&["--env", "cartpole", "--q", "1,2"]);
    assert!(!ok && err.contains("weights.q"), "{err}");
    let (ok, _, err) = control(&["--env", "mountaincar", "--q", "1,1"]);
    assert!(
        !ok && err.contains("weights.q") && err.contains("(position, height, velocity)"),
        "{err}"
    );
    // An LQR for which a push costs a trillion times more does not push: the pole falls, where the
    // default weights balance it for the whole episode.
    let steps = |args: &[&str]| {
        let (ok, out, err) =
            control(&[&["--env", "cartpole", "--max-steps", "200"], args].concat());
        assert!(ok, "{err}");
        let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
        summary["mean_steps"].as_f64().unwrap()
    };
    assert_eq!(steps(&[]), 200.0);
    assert!(steps(&["--r", "1e12", "--q", "1,0.1,10,0.1"]) < 150.0);
}

#[test]
fn control_starts_where_start_says_and_the_true_state_reference_balances_them() {
    let control = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_cknet"))
            .args(["control", "--episodes", "3", "--max-steps", "200"])
            .args(args)
            .output()
            .unwrap();
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        (out.status.success(), text(&out.stdout), text(&out.stderr))
    };
    let start = "theta=0.1|-0.1,theta_dot=-0.1:0.1";
    let (ok, out, err) = control(&["--env", "cartpole", "--true-state", "--start", start]);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(summary["successes"], 3, "{out}");
    assert!(
        out.contains("true-state LQR, q [1.0, 0.1, 10.0, 0.1], r 0.1"),
        "{out}"
    );
    // The same gains fed the shipped model's read-out of the frames balance these easy starts too.
    let estimate = [
        "--env",
        "cartpole",
        "--true-state",
        "--estimate",
        "--start",
        start,
    ];
    let (ok, out, err) = control(&estimate);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(summary["successes"], 3, "{out}");
    assert!(
        out.contains("true-state LQR on the model's read-out"),
        "{out}"
    );
    // A start past CartPole's 12° ends the episode at its first step: the start is the one asked.
    let (ok, out, err) = control(&["--env", "cartpole", "--true-state", "--start", "theta=0.3"]);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(summary["successes"], 0, "{out}");
    assert_eq!(summary["mean_steps"], 1.0, "{out}");
    let (ok, _, err) = control(&["--env", "cartpole", "--start", "angle=0.1"]);
    assert!(
        !ok && err.contains("--start: cartpole has no state component 'angle'"),
        "{err}"
    );
    let (ok, _, err) = control(&["--env", "cartpole", "--start", "theta=0.2:0.1"]);
    assert!(!ok && err.contains("low end is above"), "{err}");
    let (ok, _, err) = control(&["--env", "mountaincar", "--true-state"]);
    assert!(!ok && err.contains("upright equilibrium"), "{err}");
}
