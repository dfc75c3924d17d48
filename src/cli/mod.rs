//! The `cknet` command line: argument definitions and dispatch into the library.

pub mod bench;
pub mod control;
pub mod data;
pub mod eval;
pub mod serve;
pub mod train;
mod values;

use anyhow::Result;
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Debug, Parser)]
#[command(
    name = "cknet",
    version,
    about = "Learn linear latent dynamics (z' = A z + B u) of controlled systems from pixels, and serve them over gRPC",
    long_about = "cknet implements CKNet (a convolutional Koopman network): a convolutional encoder maps stacks \
of frames to a latent z, a linear system z' = A z + B u predicts it forward, a decoder turns latents back into \
frames.\n\nTypical flow: `cknet import` your recorded frames and controls (or `cknet collect` episodes from a \
built-in simulator), `cknet train` a checkpoint, `cknet readout` and `cknet task` to say what to steer for, \
`cknet serve` it over gRPC."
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
    Collect(data::CollectArgs),
    /// Import recorded episodes of any system (frames, controls, optional states) into a dataset.
    Import(data::ImportArgs),
    /// Step or render a built-in simulator directly.
    #[command(subcommand)]
    Env(data::EnvCommand),
    /// Train a CKNet checkpoint on a dataset folder (Algorithm 1).
    Train(Box<train::TrainArgs>),
    /// Draw training curves (loss terms, mean-frame baseline, validation) from runs' metrics.jsonl.
    Curves(train::CurvesArgs),
    /// Print a checkpoint's config, parameter count, spectrum, controllability and provenance.
    Inspect(train::InspectArgs),
    /// Serve a checkpoint over gRPC (cknet.v1).
    Serve(serve::ServeArgs),
    /// Ask a running daemon whether it is SERVING (grpc.health.v1); exit status 0 if so.
    Health(serve::HealthArgs),
    /// Multi-step prediction error against baselines (hold-last, mean frame, DMDc), with plots.
    Eval(eval::EvalArgs),
    /// Train and evaluate the Fig. 5 grid of auxiliary weights (τ_l, τ_p) for both encoders.
    Ablate(eval::AblateArgs),
    /// Fit a checkpoint's task read-out y = C z + d (latent → named functions of the recorded state).
    Readout(control::ReadoutArgs),
    /// Set or print a checkpoint's default task: the goal on its read-out that Plan, Control and
    /// `cknet control` use when none is given.
    Task(control::TaskArgs),
    /// Steer a built-in simulator from its pixels with a model and a planner (LQR or sampling MPC).
    Control(control::ControlArgs),
    /// Compare a model's response to held u = +1 / -1, and its motion under u = 0, with the simulator's.
    Response(control::ResponseArgs),
    /// Timings: training steps, inference, loopback RPC latency, a mixed load test.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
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
        Command::Collect(args) => data::collect(args),
        Command::Import(args) => data::import(args),
        Command::Env(cmd) => data::env(cmd),
        Command::Train(args) => train::train(*args),
        Command::Curves(args) => train::curves(args),
        Command::Inspect(args) => train::inspect(args),
        Command::Serve(args) => serve::serve(args),
        Command::Health(args) => serve::health(args),
        Command::Eval(args) => eval::eval(args),
        Command::Ablate(args) => eval::ablate(args),
        Command::Readout(args) => control::readout(args),
        Command::Task(args) => control::task(args),
        Command::Control(args) => control::control(args),
        Command::Response(args) => control::response(args),
        Command::Bench(cmd) => bench::run(cmd),
    }
}

/// `--precision` resolved on this machine for running trained models (bf16 possible, each model
/// then checked as it loads), the choice and its reason in the log.
fn resolve_inference_precision(
    requested: cknet::model::RequestedPrecision,
) -> anyhow::Result<cknet::model::precision::Resolved> {
    logged(requested.resolve_for_inference())
}

/// `--precision` resolved on this machine for training or timing, the choice and its reason in
/// the log.
fn resolve_precision(
    requested: cknet::model::RequestedPrecision,
) -> anyhow::Result<cknet::model::Precision> {
    Ok(logged(requested.resolve())?.precision)
}

/// A resolved `--precision`, its choice and reason logged.
fn logged(
    resolved: candle_core::Result<cknet::model::precision::Resolved>,
) -> anyhow::Result<cknet::model::precision::Resolved> {
    use anyhow::Context;
    let resolved = resolved.context("--precision")?;
    tracing::info!(precision = %resolved.precision, "{}", resolved.reason);
    Ok(resolved)
}
