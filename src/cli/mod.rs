//! The `cknet` command line: argument definitions and dispatch into the library.

pub mod control;

use crate::data::{self, CollectOptions, Split};
use crate::env::{CropBand, EnvKind, Preprocess};
use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::io::BufRead;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "cknet",
    version,
    about = "Learn linear latent dynamics (z' = A z + B u) of controlled systems from pixels, and serve them over gRPC",
    long_about = "cknet implements CKNet (a convolutional Koopman network): a convolutional encoder maps stacks \
of frames to a latent z, a linear system z' = A z + B u predicts it forward, a decoder turns latents back into \
frames.\n\nTypical flow: `cknet collect` episodes from a built-in simulator, `cknet train` a checkpoint, \
`cknet inspect` it, `cknet serve` it over gRPC."
)]
pub struct Cli {
    /// Log format on stderr (filter with RUST_LOG, e.g. RUST_LOG=cknet=debug).
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Pretty)]
    pub log_format: LogFormat,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum LogFormat {
    Pretty,
    Json,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Collect pixel episodes from a built-in simulator into a dataset folder.
    Collect(CollectArgs),
    /// Step or render a built-in simulator directly.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Train a CKNet checkpoint on a dataset folder (Algorithm 1).
    Train(Box<crate::train::cli::TrainArgs>),
    /// Draw training curves (loss terms, mean-frame baseline, validation) from runs' metrics.jsonl.
    Curves(crate::train::cli::CurvesArgs),
    /// Print a checkpoint's config, parameter count, spectrum, controllability and provenance.
    Inspect(crate::train::cli::InspectArgs),
    /// Serve a checkpoint over gRPC (cknet.v1).
    Serve(crate::serve::cli::ServeArgs),
    /// Ask a running daemon whether it is SERVING (grpc.health.v1); exit status 0 if so.
    Health(crate::serve::cli::HealthArgs),
    /// Multi-step prediction error against baselines (hold-last, mean frame, DMDc), with plots.
    Eval(EvalArgs),
    /// Train and evaluate the Fig. 5 grid of auxiliary weights (τ_l, τ_p) for both encoders.
    Ablate(AblateArgs),
    /// Fit a checkpoint's task read-out y = C z + d (latent → simulator state) on a dataset split.
    Readout(control::ReadoutArgs),
    /// Steer a built-in simulator from its pixels with a model and a planner (LQR or sampling MPC).
    Control(control::ControlArgs),
    /// Compare a model's response to held u = +1 / -1 with the simulator's (read-out at the horizon).
    Response(control::ResponseArgs),
    /// Timings: training steps, inference, loopback RPC latency, a mixed load test.
    #[command(subcommand)]
    Bench(crate::bench::BenchCommand),
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Checkpoint to evaluate.
    #[arg(long)]
    pub model: PathBuf,
    /// Dataset folder made by `cknet collect`.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum, default_value_t = Split::Test)]
    pub split: Split,
    #[arg(long, default_value_t = 120)]
    pub horizon: usize,
    /// Episodes of the split to use (the paper: 30).
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    /// Frames between starts within an episode.
    #[arg(long, default_value_t = 40)]
    pub start_every: usize,
    /// PCA components per frame for the DMDc baseline.
    #[arg(long, default_value_t = 16)]
    pub pca_rank: usize,
    /// Report folder: report.json, metrics.csv, mae_image.png, mae_latent.png, strip.png, summary.md, ...
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct AblateArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Folder for the 18 runs, their evaluations and the combined plots (re-running resumes).
    #[arg(long)]
    pub out: PathBuf,
    /// Training steps per cell.
    #[arg(long)]
    pub steps: usize,
    #[arg(long, value_enum, default_value_t = crate::config::Preset::Mountaincar)]
    pub preset: crate::config::Preset,
    /// The three τ values (0, small, larger), comma separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 0.05, 0.2])]
    pub taus: Vec<f64>,
    #[arg(long, default_value_t = 120)]
    pub horizon: usize,
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct CollectArgs {
    #[arg(long, value_enum)]
    pub env: EnvKind,
    /// Output folder (created); gets train/val/test.safetensors.
    #[arg(long)]
    pub out: PathBuf,
    /// Total episodes, split in Table I's proportions [default: 250 for cartpole, 240 for mountaincar].
    #[arg(long)]
    pub episodes: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Episode length range in steps, e.g. 200..300 [default: Table I's range for the env].
    #[arg(long, value_parser = parse_range)]
    pub steps: Option<(usize, usize)>,
    #[command(flatten)]
    pub preprocess: PreprocessArgs,
    /// Share of steps in which the control is held at +1 or -1 instead of the controller's action,
    /// e.g. 0.3: makes the control's effect visible to training (recorded in the dataset metadata).
    #[arg(long)]
    pub hold_share: Option<f64>,
    /// Length range of a held segment in steps [default: 30..60 mountaincar, 4..10 cartpole].
    #[arg(long, value_parser = parse_range, requires = "hold_share")]
    pub hold_steps: Option<(usize, usize)>,
    /// Also write a contact sheet of frames from a few training episodes.
    #[arg(long)]
    pub preview: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Overrides of an environment's default preprocessing.
#[derive(Debug, Args, Clone)]
pub struct PreprocessArgs {
    /// Model input height in pixels [default: 40 cartpole, 64 mountaincar].
    #[arg(long)]
    pub height: Option<usize>,
    /// Model input width in pixels [default: 120 cartpole, 64 mountaincar].
    #[arg(long)]
    pub width: Option<usize>,
    /// Crop band as fractions top,bottom,left,right of the raw frame.
    #[arg(long, value_parser = parse_crop)]
    pub crop: Option<CropBand>,
}

impl PreprocessArgs {
    pub fn resolve(&self, env: EnvKind) -> Result<Preprocess> {
        let mut p = env.default_preprocess();
        p.height = self.height.unwrap_or(p.height);
        p.width = self.width.unwrap_or(p.width);
        p.crop = self.crop.unwrap_or(p.crop);
        p.validate()?;
        Ok(p)
    }
}

#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Integrate from a state under a control sequence; prints one JSON object per step.
    Rollout {
        #[arg(long, value_enum)]
        env: EnvKind,
        /// Start state, comma separated (cartpole: x,x_dot,theta,theta_dot; mountaincar: position,velocity).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f64>,
        /// File with one control per line, or - for stdin.
        #[arg(long)]
        actions: PathBuf,
        /// Stop after the first step that terminates.
        #[arg(long)]
        stop_on_terminate: bool,
    },
    /// Render a state to PNG: the raw 600x400 frame, or the model input with --preprocessed.
    Render {
        #[arg(long, value_enum)]
        env: EnvKind,
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f64>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        preprocessed: bool,
        #[command(flatten)]
        preprocess: PreprocessArgs,
    },
}

fn parse_range(s: &str) -> std::result::Result<(usize, usize), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("expected MIN..MAX, got '{s}'"))?;
    let a = a.trim().parse().map_err(|e| format!("{a}: {e}"))?;
    let b = b
        .trim()
        .trim_start_matches('=')
        .parse()
        .map_err(|e| format!("{b}: {e}"))?;
    Ok((a, b))
}

fn parse_crop(s: &str) -> std::result::Result<CropBand, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("{x}: {e}")))
        .collect::<std::result::Result<_, _>>()?;
    match v[..] {
        [top, bottom, left, right] => Ok(CropBand {
            top,
            bottom,
            left,
            right,
        }),
        _ => Err(format!(
            "expected 4 fractions top,bottom,left,right, got {}",
            v.len()
        )),
    }
}

pub fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Pretty => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

impl Command {
    /// Whether the command opens sockets (a daemon, or a client of one).
    fn talks_to_sockets(&self) -> bool {
        match self {
            Command::Serve(_) | Command::Health(_) | Command::Bench(_) => true,
            Command::Control(args) => args.server.is_some(),
            _ => false,
        }
    }
}

/// Commands that open no socket end quietly when their reader goes away (`cknet inspect M | head`),
/// as Unix filters do, instead of panicking in `println!`. The others keep Rust's ignored SIGPIPE: a
/// peer closing a socket must be an error on that connection, not the end of the process.
fn die_quietly_on_broken_pipe(command: &Command) {
    if !command.talks_to_sockets() {
        // SAFETY: restores the default disposition of one signal before any thread is started.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
}

pub fn run(cli: Cli) -> Result<()> {
    die_quietly_on_broken_pipe(&cli.command);
    match cli.command {
        Command::Collect(args) => collect(args),
        Command::Env(cmd) => env(cmd),
        Command::Train(args) => crate::train::cli::train(*args),
        Command::Curves(args) => crate::train::cli::curves(args),
        Command::Inspect(args) => crate::train::cli::inspect(args),
        Command::Serve(args) => crate::serve::cli::serve(args),
        Command::Health(args) => crate::serve::cli::health(args),
        Command::Eval(args) => eval(args),
        Command::Ablate(args) => ablate(args),
        Command::Readout(args) => control::readout(args),
        Command::Control(args) => control::control(args),
        Command::Response(args) => control::response(args),
        Command::Bench(cmd) => crate::bench::run(cmd),
    }
}

fn eval(args: EvalArgs) -> Result<()> {
    let report = crate::eval::evaluate(&crate::eval::EvalOptions {
        model: args.model,
        data: args.data,
        split: args.split,
        horizon: args.horizon,
        episodes: args.episodes,
        start_every: args.start_every,
        pca_rank: args.pca_rank,
        out: args.out.clone(),
        progress: !args.quiet,
    })?;
    let pick = |metric: &str, model: &str| {
        report
            .metrics
            .get(metric)
            .and_then(|m| m.get(model))
            .map(|c| c.mean[report.horizon - 1])
    };
    println!(
        "{}: {} windows; at step {}: image MAE cknet {:.4} / hold-last {:.4} / mean-frame {:.4} / dmdc {:.4}; see summary.md",
        args.out.display(),
        report.windows,
        report.horizon,
        pick("image_mae", "cknet").unwrap_or(f64::NAN),
        pick("image_mae", "hold-last").unwrap_or(f64::NAN),
        pick("image_mae", "mean-frame").unwrap_or(f64::NAN),
        pick("image_mae", "dmdc").unwrap_or(f64::NAN),
    );
    Ok(())
}

fn ablate(args: AblateArgs) -> Result<()> {
    let taus: [f64; 3] = args
        .taus
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("--taus takes 3 values, got {}", args.taus.len()))?;
    let results = crate::eval::ablate::ablate(&crate::eval::ablate::AblateOptions {
        base: args.preset.config(),
        data: args.data,
        out: args.out.clone(),
        steps: args.steps,
        taus,
        horizon: args.horizon,
        episodes: args.episodes,
        progress: !args.quiet,
    })?;
    println!(
        "{}: {} cells; see ablation.md and ablation_*.png",
        args.out.display(),
        results.len()
    );
    Ok(())
}

fn collect(args: CollectArgs) -> Result<()> {
    let opts = CollectOptions {
        env: args.env,
        out: args.out.clone(),
        episodes: args.episodes,
        seed: args.seed,
        preprocess: args.preprocess.resolve(args.env)?,
        steps: args.steps,
        holds: args.hold_share.map(|share| {
            let mut h = data::collect::HoldSegments::default_for(args.env, share);
            if let Some((lo, hi)) = args.hold_steps {
                (h.min_steps, h.max_steps) = (lo, hi);
            }
            h
        }),
        progress: !args.quiet,
    };
    let s = data::collect(&opts)?;
    println!(
        "{}: {} episodes (test {}, val {}, train {}), {} frames in {:.1} s ({:.0} frames/s), {:.1} MB on disk; {} episodes {}",
        args.out.display(),
        s.episodes.iter().sum::<usize>(),
        s.episodes[0],
        s.episodes[1],
        s.episodes[2],
        s.frames,
        s.seconds,
        s.frames as f64 / s.seconds,
        s.bytes_on_disk as f64 / 1e6,
        s.notable_episodes,
        s.notable_label
    );
    if let Some(path) = args.preview {
        let train = data::Dataset::open_split(&args.out, Split::Train)?;
        data::collect::preview(&train, 6, 10, &path)?;
        println!("preview: {}", path.display());
    }
    Ok(())
}

fn env(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::Rollout {
            env,
            state,
            actions,
            stop_on_terminate,
        } => {
            let mut sim = env.simulator(&state)?;
            let reader: Box<dyn BufRead> = if actions.as_os_str() == "-" {
                Box::new(std::io::stdin().lock())
            } else {
                Box::new(std::io::BufReader::new(
                    std::fs::File::open(&actions)
                        .with_context(|| format!("opening actions file {}", actions.display()))?,
                ))
            };
            let mut out = std::io::BufWriter::new(std::io::stdout().lock());
            let mut step = 0;
            for (line_no, line) in reader.lines().enumerate() {
                let line = line?;
                let text = line.trim();
                if text.is_empty() || text.starts_with('#') {
                    continue;
                }
                let u: f64 = text.parse().with_context(|| {
                    format!("actions line {}: '{text}' is not a number", line_no + 1)
                })?;
                if !u.is_finite() {
                    Err(crate::env::Error::NonFiniteControl { step, value: u })?;
                }
                let outcome = sim.step(u);
                step += 1;
                let record = serde_json::json!({
                    "step": step,
                    "state": sim.state(),
                    "reward": outcome.reward,
                    "terminated": outcome.terminated,
                });
                use std::io::Write;
                writeln!(out, "{record}")?;
                if outcome.terminated && stop_on_terminate {
                    break;
                }
            }
            Ok(())
        }
        EnvCommand::Render {
            env,
            state,
            out,
            preprocessed,
            preprocess,
        } => {
            let sim = env.simulator(&state)?;
            let frame = sim.render();
            let img = if preprocessed {
                let p = preprocess.resolve(env)?;
                image::DynamicImage::ImageLuma8(
                    image::GrayImage::from_raw(p.width as u32, p.height as u32, p.apply(&frame))
                        .expect("size matches"),
                )
            } else {
                image::DynamicImage::ImageRgb8(frame)
            };
            crate::imageio::save_png_atomic(&img, &out)
                .with_context(|| format!("writing {}", out.display()))?;
            Ok(())
        }
    }
}
