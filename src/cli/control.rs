//! `cknet readout` (fit a checkpoint's task read-out) and `cknet control` (steer a built-in simulator
//! from its pixels).

use anyhow::{bail, Context, Result};
use cknet::analysis::readout::Output;
use cknet::checkpoint::Checkpoint;
use cknet::client::{RemoteController, SessionController, TaskRequest};
use cknet::control::episode::{self, Controller, Episode, LocalController};
use cknet::control::reference::{OnReadout, StateLqr};
use cknet::control::{CemSettings, Method, Planner, PlannerKind, Task};
use cknet::data::{Dataset, Split};
use cknet::env::{EnvKind, StartSpec};
use cknet::goal::{DefaultTask, Goal};
use cknet::infer::Inference;
use clap::Args;
use rand::SeedableRng;
use std::path::{Path, PathBuf};
use std::sync::Arc;

#[derive(Debug, Args)]
pub struct ReadoutArgs {
    /// Checkpoint whose encoder the read-out is fitted for.
    #[arg(long)]
    pub model: PathBuf,
    /// Dataset folder (`cknet import` or `cknet collect`) of the system the model was trained on.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_parser = super::values::parser::<Split>(), default_value = "train")]
    pub split: Split,
    /// An output of the read-out: a recorded state column (`velocity`) or a name for an expression
    /// over the columns (`height=sin(3*position)`; + - * / ^, sin cos tan exp ln sqrt abs atan2).
    /// Repeat for several, in order [default: every state column].
    #[arg(long = "output", value_name = "NAME[=EXPR]")]
    pub outputs: Vec<String>,
    /// Also fit on the latents the model predicts 1..=K steps ahead along the recorded controls,
    /// against the state at each step: the read-out then stays true on a planner's rollouts, whose
    /// latents drift off the encodings in directions the decoder ignores (0: encodings only). Set
    /// it to about the task's horizon when the goal is read off long rollouts.
    #[arg(long, default_value_t = 0, value_name = "K")]
    pub rollout_steps: usize,
    /// Fit every product z_j z_k too, beside the linear fit: for quantities a linear latent holds
    /// only as products of its coordinates (a pendulum's height or energy as it swings). Encode,
    /// Predict and CEM then use the second-order read-out; LQR and MPC the linear one.
    #[arg(long)]
    pub quadratic: bool,
    /// Calibrate for feedback: rescale each output so that it moves one for one with the truth on
    /// the fitted samples. A least-squares read-out moves only R² as far as the truth (a component
    /// read at R² 0.6 swings 0.6 as wide), so an LQR cost in the state's units underweighs it; the
    /// calibrated one is noisier (its R² is lower) and unbiased in scale. For regulating a state
    /// the latent holds in part (CartPole's pole rate). An output whose fit moves under 0.2 as far
    /// as the truth (about R² 0.2), or that does not vary, is refused.
    #[arg(long, conflicts_with = "quadratic")]
    pub calibrate: bool,
    /// Fit a Kalman filter on the read-out too, which feedback loops (`cknet control`, the Control
    /// RPC) run on it: a linear model of the outputs `s' = F s + G u + h` from the recorded states
    /// and controls, and the read-out's error on them, weigh each new read-out against the
    /// prediction from the last estimate. For outputs that single encodings read poorly (a rate two
    /// frames barely resolve); it prints each output's R² before and after. Plan and Predict stay
    /// unfiltered (they see one state at a time).
    #[arg(long, conflicts_with = "quadratic")]
    pub filter: bool,
    /// Where to write the checkpoint with its read-out [default: over --model, atomically].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Fits `y = C z + d` from the split's encodings to its recorded states and stores it in the
/// checkpoint.
pub fn readout(args: ReadoutArgs) -> Result<()> {
    let device = candle_core::Device::Cpu;
    let mut ckpt = Checkpoint::load(&args.model, &device)?;
    let data = Dataset::open_split(&args.data, args.split)?;
    data.check_fits(&ckpt.config.model)?;
    let columns = &data.meta.system.states;
    if columns.is_empty() {
        bail!(
            "{} records no states: a read-out needs state columns (states.csv when importing)",
            data.path.display()
        );
    }
    let outputs = if args.outputs.is_empty() {
        Output::columns(columns)
    } else {
        args.outputs
            .iter()
            .map(|o| Output::parse(o, columns))
            .collect::<std::result::Result<_, _>>()?
    };
    let model = Inference::from_checkpoint(ckpt.clone())?;
    let mut fit = cknet::eval::fit_readout(
        &model,
        &data,
        &outputs,
        cknet::eval::ReadoutOptions {
            rollout_steps: args.rollout_steps,
            terms: if args.quadratic {
                cknet::analysis::readout::Terms::Quadratic
            } else {
                cknet::analysis::readout::Terms::Linear
            },
            calibrate: args.calibrate,
        },
    )?;
    for (i, name) in fit.names.iter().enumerate() {
        match &fit.quadratic {
            None if args.calibrate => println!(
                "{name:>10}: R² {:.4} calibrated (the least-squares fit moved {:.3} as far as the truth)",
                fit.r2[i], fit.calibration[i]
            ),
            None => println!("{name:>10}: R² {:.4}", fit.r2[i]),
            Some(q) => println!(
                "{name:>10}: R² {:.4} (linear part, for LQR and MPC: {:.4})",
                q.r2[i], fit.r2[i]
            ),
        }
    }
    println!("fitted on {} samples of {}", fit.samples, fit.fitted_on);
    if args.filter {
        let filtered = cknet::eval::filter::fit_filter(&model, &data, &fit)?;
        let f = &filtered.filter;
        for (i, name) in fit.names.iter().enumerate() {
            println!(
                "{name:>10}: R² {:.4} read from single encodings, {:.4} filtered",
                filtered.raw_r2[i], f.r2[i]
            );
        }
        println!(
            "filter fitted on {} recorded transitions; its noise and R² measured on {} read-outs \
             along whole episodes (error decay per step {:.3})",
            f.transitions,
            f.readouts,
            f.error_dynamics_radius()
        );
        fit.filter = Some(filtered.filter);
    }
    if let Some(task) = &ckpt.task {
        if task.validate(&fit.names).is_err() {
            println!("the model's task was stated on other read-outs and is dropped (set one with `cknet task`)");
            ckpt.task = None;
        }
    }
    ckpt.readout = Some(fit);
    let out = args.out.unwrap_or(args.model);
    ckpt.save(&out)?;
    println!("wrote {}", out.display());
    Ok(())
}

#[derive(Debug, Args)]
#[command(after_help = "Examples:\n  \
cknet task --model m.safetensors --cost mountaincar-energy --horizon 60\n  \
cknet task --model m.safetensors --target 1,0,0 --q 10,1,0.1 --r 0.01 --horizon 40 --planner cem\n  \
cknet task --model m.safetensors            (prints the model's task)")]
pub struct TaskArgs {
    /// Checkpoint with a read-out (`cknet readout`).
    #[arg(long)]
    pub model: PathBuf,
    /// Target read-out, one value per output, comma-separated in the read-out's order.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        conflicts_with = "cost"
    )]
    pub target: Option<Vec<f64>>,
    /// Weights on (y - target)², one per output (negative ones reward distance; CEM only).
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        conflicts_with = "cost"
    )]
    pub q: Option<Vec<f64>>,
    /// Weights on y, one per output [default: none].
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        conflicts_with = "cost"
    )]
    pub linear: Option<Vec<f64>>,
    /// The weight on |u|² [default: 1e-3 with --cost, else 0.1].
    #[arg(long)]
    pub r: Option<f64>,
    /// A named cost instead of target/q/linear: mountaincar-energy (needs `height` and `velocity`
    /// read-outs).
    #[arg(long)]
    pub cost: Option<String>,
    /// Planning horizon in steps.
    #[arg(long, default_value_t = 30)]
    pub horizon: usize,
    /// Planner [default: lqr for a quadratic goal, cem otherwise].
    #[arg(long, value_parser = super::values::parser::<PlannerKind>())]
    pub planner: Option<PlannerKind>,
    /// CEM: leave out the LQR cost-to-go at the horizon's end. It is the linear model's idea of the
    /// cost after the horizon, misleading where the way to the goal is not linear (a swing-up).
    #[arg(long)]
    pub no_terminal_cost: bool,
    /// CEM: candidate sequences per round [default: 128].
    #[arg(long)]
    pub candidates: Option<usize>,
    /// CEM: rounds per plan [default: 3].
    #[arg(long)]
    pub iterations: Option<usize>,
    /// CEM: the first round's standard deviation, in half-ranges of each control [default: 0.5].
    /// Wider (1.0) explores pushes to either bound, which a swing-up needs.
    #[arg(long)]
    pub init_std: Option<f64>,
    /// Remove the model's task instead.
    #[arg(long, conflicts_with_all = ["target", "q", "linear", "cost", "r"])]
    pub clear: bool,
    /// Where to write the checkpoint [default: over --model, atomically].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Sets, clears or prints a checkpoint's default task.
pub fn task(args: TaskArgs) -> Result<()> {
    let mut ckpt = Checkpoint::load(&args.model, &candle_core::Device::Cpu)?;
    let set = args.target.is_some() || args.cost.is_some() || args.q.is_some();
    if !set && !args.clear {
        match &ckpt.task {
            None => println!("{}: no default task", args.model.display()),
            Some(t) => println!("{}", serde_json::to_string_pretty(t)?),
        }
        return Ok(());
    }
    if args.clear {
        ckpt.task = None;
    } else {
        let Some(readout) = &ckpt.readout else {
            bail!(
                "{} has no read-out; fit one first with `cknet readout`",
                args.model.display()
            );
        };
        let m = readout.outputs();
        let goal = match &args.cost {
            Some(name) => {
                let mut g = Goal::named(name, &readout.names)?;
                g.r = args.r.unwrap_or(g.r);
                g
            }
            None => Goal {
                target: args.target.clone().unwrap_or_else(|| vec![0.0; m]),
                q: args.q.clone().unwrap_or_else(|| vec![1.0; m]),
                linear: args.linear.clone().unwrap_or_default(),
                r: args.r.unwrap_or(0.1),
            },
        };
        let task = DefaultTask {
            goal,
            horizon: args.horizon,
            planner: args.planner,
            terminal_cost: args.no_terminal_cost.then_some(false),
            cem: cknet::goal::CemTuning {
                candidates: args.candidates,
                iterations: args.iterations,
                init_std: args.init_std,
            },
        };
        task.validate(&readout.names)?;
        println!("{}", serde_json::to_string_pretty(&task)?);
        ckpt.task = Some(task);
    }
    let out = args.out.unwrap_or(args.model);
    ckpt.save(&out)?;
    println!("wrote {}", out.display());
    Ok(())
}

#[derive(Debug, Args)]
pub struct ResponseArgs {
    /// The simulator whose response is the reference.
    #[arg(long, value_parser = super::values::parser::<EnvKind>())]
    pub env: EnvKind,
    /// Checkpoint with a task read-out [default: the shipped model for --env].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Start states (reset, then a random warm-up).
    #[arg(long, default_value_t = 50)]
    pub starts: usize,
    /// Steps the control is held at +1, at -1 and at 0.
    #[arg(long, default_value_t = 30)]
    pub horizon: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Random plans per start (three constant pushes each): the model must rank their outcomes at
    /// the horizon as the simulator does (Spearman's correlation, the `rank` column).
    #[arg(long, default_value_t = 16)]
    pub plans: usize,
    /// Also score the model's loss terms on fixed batches of this dataset's validation split with
    /// its B and with B = 0: how much the control matters to each loss.
    #[arg(long)]
    pub data: Option<PathBuf>,
}

/// Prints how the model's response to held u = ±1, and its motion under u = 0, compare with the
/// simulator's; JSON last.
pub fn response(args: ResponseArgs) -> Result<()> {
    let path = args.model.unwrap_or_else(|| default_model(args.env));
    let model = Inference::load(&path).with_context(|| format!("loading {}", path.display()))?;
    let report = cknet::control::response::measure(
        &model,
        args.env,
        &cknet::control::response::ResponseOptions {
            starts: args.starts,
            horizon: args.horizon,
            seed: args.seed,
            plans: args.plans,
        },
    )?;
    println!(
        "{}: u held at +1, at -1 and at 0 for {} steps from {} starts; the model's read-out against the simulator",
        path.display(),
        report.horizon,
        report.starts
    );
    println!(
        "{:>10}  {:>12} {:>12} {:>10}  {:>9} {:>9}  {:>5}  {:>5}  {:>9} {:>9} {:>9}",
        "output",
        "separation",
        "model",
        "sep. err",
        "err(+1)",
        "err(-1)",
        "sign",
        "rank",
        "drift(0)",
        "model",
        "err(0)"
    );
    for o in &report.outputs {
        println!(
            "{:>10}  {:>12.4} {:>12.4} {:>10.4}  {:>9.4} {:>9.4}  {:>4.0}%  {:>+5.2}  {:>9.4} {:>9.4} {:>9.4}",
            o.name,
            o.true_separation,
            o.model_separation,
            o.separation_error,
            o.error_plus,
            o.error_minus,
            100.0 * o.sign_agreement,
            o.plan_rank_correlation,
            o.true_drift,
            o.model_drift,
            o.drift_error
        );
    }
    let o = &report.object;
    println!(
        "{:>10}  {:>10.2}px {:>10.2}px {:>8.2}px  error {:.2} px, vanished in {} of {} starts",
        "object",
        o.true_separation_px,
        o.model_separation_px,
        o.separation_error_px,
        o.error_px,
        o.vanished,
        report.starts
    );
    let sensitivity = match &args.data {
        Some(dir) => {
            let ckpt = Checkpoint::load(&path, &candle_core::Device::Cpu)?;
            let s = cknet::train::control_sensitivity(&ckpt, dir, Split::Val, 8)?;
            println!(
                "loss terms on {} validation windows of {} (with B / with B = 0 / ratio):",
                s.windows,
                dir.display()
            );
            for (i, name) in ["linear", "recon", "pred"].iter().enumerate() {
                println!(
                    "{name:>10}  {:.4e} / {:.4e} / {:.3}",
                    s.with_b[i],
                    s.without_b[i],
                    s.without_b[i] / s.with_b[i]
                );
            }
            Some(s)
        }
        None => None,
    };
    println!(
        "{}",
        serde_json::json!({ "response": report, "loss_sensitivity": sensitivity })
    );
    Ok(())
}

#[derive(Debug, Args)]
pub struct ControlArgs {
    /// The plant: a built-in simulator, reset from Gymnasium's distribution each episode.
    #[arg(long, value_parser = super::values::parser::<EnvKind>())]
    pub env: EnvKind,
    /// Checkpoint with a task read-out, planned with in this process [default: the shipped model for
    /// --env].
    #[arg(long, conflicts_with = "server")]
    pub model: Option<PathBuf>,
    /// Plan through a running `cknet serve` at this address (host:port) instead: each step sends the
    /// preprocessed frame stack in a Plan call. `dns:///host:port` spreads the calls over every
    /// address the name resolves to (a Kubernetes headless Service's pods).
    #[arg(long)]
    pub server: Option<String>,
    /// With --server: hold one Control session per episode (only the newest frame per step) instead
    /// of a Plan call with the whole frame stack per step.
    #[arg(long, requires = "server")]
    pub session: bool,
    /// With --server: which of the daemon's models to plan with (`cknet serve --model-dir`)
    /// [default: the daemon's default].
    #[arg(long, requires = "server", default_value = "")]
    pub server_model: String,
    /// Planner [default: cem for mountaincar (its energy cost), lqr for cartpole].
    #[arg(long, value_parser = super::values::parser::<PlannerKind>())]
    pub planner: Option<PlannerKind>,
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Episode i starts from the reset distribution seeded with seed + i.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start states other than the reset distribution's: components by name, each `lo:hi`
    /// (uniform) or `a|b|…` (one of them), the rest as reset draws them. CartPole's hard starts:
    /// `theta=0.15|-0.15,theta_dot=-0.3:0.3,x_dot=-0.3:0.3,x=-0.5:0.5`.
    #[arg(long, value_parser = |s: &str| s.parse::<StartSpec>())]
    pub start: Option<StartSpec>,
    /// Instead of a model: LQR on the simulator's true state, the plant linearised at the upright
    /// equilibrium, weights --q and --r (default: the model's task's). The reference a pixel
    /// controller is measured against on the same starts (CartPole only).
    #[arg(long, conflicts_with = "server")]
    pub true_state: bool,
    /// With --true-state: feed the reference the model's read-out of the frames instead of the
    /// true state (the same gains): separates what the state estimate loses from what the model's
    /// (A, B) does.
    #[arg(long, requires = "true_state")]
    pub estimate: bool,
    /// Planning horizon in steps [default: 30 for cem, 10 for lqr].
    #[arg(long)]
    pub horizon: Option<usize>,
    /// CEM: candidate sequences per iteration.
    #[arg(long, default_value_t = 128)]
    pub candidates: usize,
    /// CEM: sampling rounds per control step.
    #[arg(long, default_value_t = 3)]
    pub iterations: usize,
    /// Quadratic tasks: weights on each read-out's distance from its target, comma-separated in the
    /// read-out's order [default: the env's task, 1,0.1,10,0.1 on cartpole's x, x_dot, theta,
    /// theta_dot].
    #[arg(long, value_delimiter = ',')]
    pub q: Option<Vec<f64>>,
    /// The weight on u² [default: the env's task, 0.1 for cartpole, 1e-3 for mountaincar].
    #[arg(long)]
    pub r: Option<f64>,
    /// Steps before an episode is cut [default: Gymnasium's, 999 for mountaincar, 500 for cartpole].
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Draw the first episode's frames every 10 steps, preprocessed as the model sees them (with
    /// --env's default preprocessing), to this PNG.
    #[arg(long)]
    pub strip: Option<PathBuf>,
    /// Plot the first episode's true state against the controller's read-out to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// A fresh simulator for episode `i`: the reset distribution seeded with seed + i, with --start's
/// components.
fn start_episode(args: &ControlArgs, i: usize) -> Result<Box<dyn cknet::env::Simulator>> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed + i as u64);
    match &args.start {
        None => Ok(args.env.reset(&mut rng)),
        Some(spec) => spec
            .reset(args.env, &mut rng)
            .map_err(|e| anyhow::anyhow!("--start: {e}")),
    }
}

/// `cknet control --true-state`: the reference regulator on the same starts.
fn control_true_state(args: &ControlArgs) -> Result<()> {
    StateLqr::check_env(args.env)?;
    let path = args
        .model
        .clone()
        .unwrap_or_else(|| default_model(args.env));
    let model = Inference::load(&path).with_context(|| format!("loading {}", path.display()))?;
    let task = Task::default_of(&model, None).with_context(|| format!("{}", path.display()))?;
    let names = model
        .readout
        .as_ref()
        .map(|r| r.names.clone())
        .unwrap_or_default();
    let q = match &args.q {
        Some(q) => q.clone(),
        None if names == args.env.state_names() => task.goal.q.clone(),
        None => bail!(
            "the model's read-out ({}) is not {}'s state ({}): give --q",
            names.join(", "),
            args.env,
            args.env.state_names().join(", ")
        ),
    };
    let r = args.r.unwrap_or(task.goal.r);
    let reference = StateLqr::new(args.env, &q, r)?;
    let max_steps = args.max_steps.unwrap_or(episode::step_limit(args.env));
    let mut episodes = Vec::with_capacity(args.episodes);
    let model = Arc::new(model);
    let mut estimated = match args.estimate {
        true => Some(OnReadout::new(model.clone(), &reference)?),
        false => None,
    };
    for i in 0..args.episodes {
        let mut sim = start_episode(args, i)?;
        let ep = match &mut estimated {
            Some(c) => episode::run(sim.as_mut(), c, max_steps, None)?,
            None => episode::run_on_state(sim.as_mut(), &mut |s| reference.control(s), max_steps)?,
        };
        println!(
            "episode {i}: {} after {} steps (true-state LQR{}, q {q:?}, r {r})",
            if ep.success { "success" } else { "failure" },
            ep.steps,
            if args.estimate {
                " on the model's read-out"
            } else {
                ""
            }
        );
        episodes.push(ep);
    }
    println!("{}", summary(args.env, PlannerKind::Lqr, &episodes));
    Ok(())
}

pub fn control(args: ControlArgs) -> Result<()> {
    if let Some(spec) = &args.start {
        spec.validate(args.env)
            .map_err(|e| anyhow::anyhow!("--start: {e}"))?;
    }
    if args.true_state {
        return control_true_state(&args);
    }
    let cem = CemSettings {
        candidates: args.candidates,
        iterations: args.iterations,
        elites: (args.candidates / 10).max(2),
        seed: args.seed,
        ..Default::default()
    };
    let method = args.planner.map(|kind| Method::of(kind, cem));
    // The model's own task, with the overrides given here.
    let request = TaskRequest {
        q: args.q.clone(),
        r: args.r,
        horizon: args.horizon,
        method,
        ..Default::default()
    };
    let (mut controller, names, model_name, model_env, kind): (Box<dyn Controller>, _, _, _, _) =
        match &args.server {
            Some(addr) if args.session => {
                let remote = SessionController::connect(addr, &args.server_model, &request)?;
                let m = remote.model.clone();
                let kind = args.planner.or(m.planner).unwrap_or(PlannerKind::Lqr);
                (
                    Box::new(remote),
                    (m.readout_names, m.readout_formulas),
                    m.name,
                    m.env,
                    kind,
                )
            }
            Some(addr) => {
                let remote = RemoteController::connect(addr, &args.server_model, &request)?;
                let m = remote.model.clone();
                let kind = args.planner.or(m.planner).unwrap_or(PlannerKind::Lqr);
                (
                    Box::new(remote),
                    (m.readout_names, m.readout_formulas),
                    m.name,
                    m.env,
                    kind,
                )
            }
            None => {
                let path = args
                    .model
                    .clone()
                    .unwrap_or_else(|| default_model(args.env));
                let model = Arc::new(
                    Inference::load(&path)
                        .with_context(|| format!("loading {}", path.display()))?,
                );
                let mut task = Task::default_of(&model, args.horizon)
                    .with_context(|| format!("{}", path.display()))?;
                if let Some(q) = &args.q {
                    task.goal.q.clone_from(q);
                }
                if let Some(r) = args.r {
                    task.goal.r = r;
                }
                let kind = args.planner.unwrap_or_else(|| {
                    model
                        .default_task()
                        .map_or(PlannerKind::Lqr, |t| t.planner())
                });
                let method = method.unwrap_or(Method::of(kind, cem));
                let planner = Planner::new(model.clone(), task, method)?;
                let names = model
                    .readout
                    .as_ref()
                    .map(|r| (r.names.clone(), r.formulas.clone()))
                    .unwrap_or_default();
                let env = model.config.model.system.as_ref().map(|s| s.name.clone());
                let name = model.config.name.clone();
                let local = LocalController::new(model, planner).map_err(anyhow::Error::msg)?;
                (Box::new(local), names, name, env.unwrap_or_default(), kind)
            }
        };
    if !model_env.is_empty() && model_env != args.env.name() {
        bail!(
            "the model {model_name} was trained on {model_env}, not {}",
            args.env
        );
    }
    let max_steps = args.max_steps.unwrap_or(episode::step_limit(args.env));
    let mut episodes = Vec::with_capacity(args.episodes);
    for i in 0..args.episodes {
        let mut sim = start_episode(&args, i)?;
        let keep = (i == 0 && args.strip.is_some()).then_some(10);
        let ep = episode::run(sim.as_mut(), controller.as_mut(), max_steps, keep)?;
        println!("episode {i}: {}", describe(&ep));
        if i == 0 {
            draw_first_episode(&args, &ep, &names.0, &names.1, &model_name)?;
        }
        episodes.push(ep);
    }
    println!("{}", summary(args.env, kind, &episodes));
    Ok(())
}

/// One episode's line: outcome, steps and where the step time went.
fn describe(ep: &Episode) -> String {
    let (p50, p95) = percentiles(ep);
    let part = |f: fn(&episode::StepTiming) -> f64| median(ep.timings.iter().map(f));
    let split = if part(|t| t.rpc_ms) > 0.0 {
        format!(
            "preprocess {:.2}, daemon call (encode + plan) {:.2}",
            part(|t| t.preprocess_ms),
            part(|t| t.rpc_ms)
        )
    } else {
        format!(
            "preprocess {:.2}, encode {:.2}, plan {:.2}",
            part(|t| t.preprocess_ms),
            part(|t| t.encode_ms),
            part(|t| t.plan_ms)
        )
    };
    format!(
        "{} after {} steps; control step p50 {p50:.2} ms, p95 {p95:.2} ms ({split}, medians)",
        if ep.success { "success" } else { "failure" },
        ep.steps,
    )
}

fn default_model(env: EnvKind) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models")
        .join(format!("{}.safetensors", env.name()))
}

fn median(values: impl Iterator<Item = f64>) -> f64 {
    quantile(values.collect(), 0.5)
}

fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// p50 and p95 of an episode's control step time.
fn percentiles(ep: &Episode) -> (f64, f64) {
    let t: Vec<f64> = ep.timings.iter().map(|t| t.control_ms()).collect();
    (quantile(t.clone(), 0.5), quantile(t, 0.95))
}

/// The JSON summary line.
pub fn summary(env: EnvKind, planner: PlannerKind, episodes: &[Episode]) -> serde_json::Value {
    let successes = episodes.iter().filter(|e| e.success).count();
    let times: Vec<f64> = episodes
        .iter()
        .flat_map(|e| e.timings.iter().map(|t| t.control_ms()))
        .collect();
    let n = episodes.len().max(1) as f64;
    serde_json::json!({
        "env": env.name(),
        "planner": planner.name(),
        "episodes": episodes.len(),
        "successes": successes,
        "success_rate": successes as f64 / n,
        "mean_steps": episodes.iter().map(|e| e.steps as f64).sum::<f64>() / n,
        "step_ms_p50": quantile(times.clone(), 0.5),
        "step_ms_p95": quantile(times, 0.95),
    })
}

fn draw_first_episode(
    args: &ControlArgs,
    ep: &Episode,
    names: &[String],
    formulas: &[String],
    model_name: &str,
) -> Result<()> {
    if let Some(path) = &args.strip {
        let pre = args.env.default_preprocess();
        let row: Vec<Vec<f32>> = ep
            .frames
            .iter()
            .take(24)
            .map(|f| pre.apply(f).into_iter().map(|v| v as f32 / 255.0).collect())
            .collect();
        cknet::plot::strip(path, &[row], pre.height, pre.width, 2)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.plot {
        // Outputs differ in scale by orders of magnitude: each is divided by its largest true |value|.
        let mut lines = Vec::new();
        let columns: Vec<String> = args
            .env
            .state_names()
            .iter()
            .map(|s| s.to_string())
            .collect();
        // The true value of a derived output is its formula on the state (as fitted).
        let truths = cknet::analysis::readout::truth_of(names, formulas, &columns);
        for (j, (name, expr)) in names.iter().zip(truths).enumerate() {
            let Some(expr) = expr else {
                continue;
            };
            let truth: Vec<f64> = ep.states.iter().map(|s| expr.eval(s)).collect();
            let scale = truth.iter().map(|v| v.abs()).fold(1e-12, f64::max);
            let line = |label: String, ys: Vec<f64>| cknet::plot::Line {
                name: label,
                points: ys
                    .into_iter()
                    .enumerate()
                    .map(|(k, y)| (k as f64, y / scale))
                    .collect(),
            };
            lines.push(line(format!("{name} (true, /{scale:.3})"), truth));
            lines.push(line(
                format!("{name} (read-out)"),
                ep.readouts.iter().map(|y| y[j]).collect(),
            ));
        }
        lines.push(cknet::plot::Line {
            name: "control u".into(),
            points: ep
                .controls
                .iter()
                .enumerate()
                .map(|(k, &u)| (k as f64, u))
                .collect(),
        });
        let title = format!("{} under {model_name} control, episode 0", args.env);
        let axes = cknet::plot::Axes {
            title: &title,
            x_label: "control step",
            y_label: "value / largest true |value|",
            log_y: false,
        };
        cknet::plot::lines_plot(path, &axes, &lines)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
