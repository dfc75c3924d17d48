//! `cknet train`, `cknet curves` and `cknet inspect`.

use anyhow::{Context, Result};
use cknet::checkpoint::Checkpoint;
use cknet::config::{Config, PlateauMetric, Preset};
use cknet::model::{EncoderKind, LatentActivation};
use cknet::model::{Precision, RequestedPrecision};
use cknet::train::{train as run_training, ScheduleChanges, TrainOptions};
use clap::Args;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

#[derive(Debug, Args)]
#[command(
    after_help = "Presets: see `cknet train --show-preset NAME`. The run folder gets checkpoint.safetensors, \
optimizer-<step>.safetensors, metrics.jsonl (one JSON object per step), curves.png (redrawn at each validation) and config.toml. Ctrl-C saves a checkpoint and \
exits; `--resume` continues exactly where the checkpoint stopped. A run ends at --steps or when it has converged: the \
learning rate is halved after --plateau-patience validations without a 1% gain in validation loss, and the plateau that \
would take it below --plateau-min-scale × --lr stops the run (`converged` in the checkpoint's provenance); resuming a \
converged run does nothing unless a lower --plateau-min-scale or --plateau-patience 0 allows more."
)]
pub struct TrainArgs {
    /// Dataset folder made by `cknet import` or `cknet collect`.
    #[arg(long, required_unless_present = "show_preset")]
    pub data: Option<PathBuf>,
    /// Run folder for checkpoints and metrics.
    #[arg(long, required_unless_present = "show_preset")]
    pub out: Option<PathBuf>,
    /// Starting configuration [default: the preset whose network takes the dataset's frame size:
    /// 64x64 mountaincar, 40x120 cartpole, 16x16 tiny; with --init-from, that preset's training
    /// settings and the checkpoint's network]. Its name becomes the model's unless --name is given;
    /// the dataset sets the system, dt, preprocessing and number of controls.
    #[arg(long, value_parser = super::values::parser::<Preset>(), conflicts_with_all = ["resume", "config"])]
    pub preset: Option<Preset>,
    /// A TOML config file (replaces the preset; see --show-preset for the layout).
    #[arg(long, conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// Continue the run in --out from its checkpoint with the run's own config; only --name, --steps,
    /// --lr, --val-every, --checkpoint-every, --long-val-*, --precision, --ema-decay and the --plateau-* flags
    /// may change it.
    #[arg(long)]
    pub resume: bool,
    /// Start a new run from this checkpoint's weights (its network unless --preset or --config names
    /// one, which must then match; fresh optimiser, step 0), e.g. longer prediction windows after a
    /// short-window run. With a larger --latent than the
    /// checkpoint's, its weights are widened: the new model computes what the old one did (the decoder
    /// starts blind to the new states, A does not mix them with the old) and training grows the rest.
    #[arg(long, conflicts_with = "resume")]
    pub init_from: Option<PathBuf>,
    /// Train in stages of these window lengths, e.g. 10,20,40,120: stage i sets p_l = p_p to the i-th
    /// value, starts from the previous stage's weights and runs to --steps or until it converges, in
    /// `OUT/stage<i>-p<w>/`; its batch keeps the first stage's frames per step (batch × first / w).
    /// With --resume, continues the stage it stopped in (the same list is required).
    #[arg(long, value_delimiter = ',', conflicts_with_all = ["linear_steps", "pred_steps"])]
    pub curriculum: Option<Vec<usize>>,
    /// Print a preset's config as TOML and exit.
    #[arg(long, value_parser = super::values::parser::<Preset>())]
    pub show_preset: Option<Preset>,
    /// Total optimiser steps of the run (counting steps done before a --resume).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Windows (trajectory snippets of Algorithm 1) per step.
    #[arg(long, conflicts_with = "resume")]
    pub batch_size: Option<usize>,
    /// Adam learning rate after warm-up.
    #[arg(long)]
    pub lr: Option<f64>,
    /// Steps of linear learning-rate warm-up from 0.
    #[arg(long, conflicts_with = "resume")]
    pub warmup_steps: Option<usize>,
    /// Seed of initialisation, window sampling and the variational noise.
    #[arg(long, conflicts_with = "resume")]
    pub seed: Option<u64>,
    /// Encoder head (eq. 5 for the variational one).
    #[arg(long, value_parser = super::values::parser::<EncoderKind>(), conflicts_with = "resume")]
    pub encoder: Option<EncoderKind>,
    /// Activation on the latent (the encoder's last layer).
    #[arg(long, value_parser = super::values::parser::<LatentActivation>(), conflicts_with = "resume")]
    pub latent_activation: Option<LatentActivation>,
    /// L, the latent dimension.
    #[arg(long, conflicts_with = "resume")]
    pub latent: Option<usize>,
    /// p, reconstructed steps per window.
    #[arg(long, conflicts_with = "resume")]
    pub recon_steps: Option<usize>,
    /// p_l, steps of the linearity loss.
    #[arg(long, conflicts_with = "resume")]
    pub linear_steps: Option<usize>,
    /// p_p, steps of the prediction loss.
    #[arg(long, conflicts_with = "resume")]
    pub pred_steps: Option<usize>,
    /// τ_l of the linearity weights 1 + tanh(τ_l i).
    #[arg(long, conflicts_with = "resume")]
    pub tau_linear: Option<f64>,
    /// τ_p of the prediction weights 1 + tanh(τ_p i).
    #[arg(long, conflicts_with = "resume")]
    pub tau_pred: Option<f64>,
    /// α1..α4 (linearity, reconstruction, prediction, L2), comma separated.
    #[arg(long, value_delimiter = ',', conflicts_with = "resume")]
    pub alpha: Option<Vec<f64>>,
    /// Weight of the KL term of a variational encoder (0 = the paper's loss).
    #[arg(long, conflicts_with = "resume")]
    pub kl_weight: Option<f64>,
    /// β of the motion-weighted image losses: a pixel's squared error weighs 1 + β |x_t − x_{t−1}|,
    /// its target's change from the frame before, normalised to a mean of one (0 = the paper's
    /// loss, which weighs every pixel alike; not in the paper): for a small moving part, such as
    /// CartPole's pole, whose motion changes few pixels. A CartPole model trained with 20 from the
    /// start read the pole's rate better (R² 0.38-0.41 against 0.32) but balanced fewer hard starts
    /// (docs/NOTES.md, "Hard starts").
    #[arg(long, conflicts_with = "resume")]
    pub motion_weight: Option<f64>,
    /// Weight of the long-horizon growth penalty max(ln σ(A^k)/k − ln(1 + margin), 0), which pushes
    /// modes with |λ| > 1 + margin back inside (0 = off, the paper's loss; try 0.1). With
    /// --anchor-modes it sees only the modes that are not anchored (try 1: CartPole's regulator
    /// needs the fall kept and no other mode growing).
    #[arg(long, conflicts_with = "resume")]
    pub growth_weight: Option<f64>,
    /// k of the growth penalty, about the longest horizon you predict [default: 128].
    #[arg(long, conflicts_with = "resume")]
    pub growth_steps: Option<usize>,
    /// Growth per step allowed without penalty [default: 0].
    #[arg(long, conflicts_with = "resume")]
    pub growth_margin: Option<f64>,
    /// Weight of the paired-branch difference loss: from the same start under opposite pushes, the
    /// difference of the two rollouts against the difference of the two encoded outcomes, which fits
    /// the control's effect B (needs data from `cknet collect --pairs`; 0 = off, the paper's loss).
    /// The loss is relative (1 predicts no response) while the window losses are about 1e-4, so try
    /// 1e-3, as the shipped MountainCar model was trained.
    #[arg(long, conflicts_with = "resume")]
    pub pair_weight: Option<f64>,
    /// Pairs per training step [default: 8].
    #[arg(long, conflicts_with = "resume")]
    pub pair_batch: Option<usize>,
    /// Steps after the branch point that the pair loss compares; pairs shorter than that are skipped
    /// (CartPole branches end when the pole falls, often within 10 steps: try 8) [default: 30].
    #[arg(long, conflicts_with = "resume")]
    pub pair_steps: Option<usize>,
    /// Keep the paired branches out of the ordinary windows of the linearity, reconstruction and
    /// prediction losses (by default they are train episodes like any other): those losses then see
    /// only the controller's data, and the branches only the pair loss.
    #[arg(long, conflicts_with = "resume")]
    pub no_pair_windows: bool,
    /// Keep A and B as --init-from gives them (needs --init-from); only the encoder and decoder
    /// learn. A fine-tune then keeps the modes of the latent dynamics (an upright
    /// pole's fall, a car's roll) and changes only how frames map onto them.
    #[arg(long, conflicts_with = "resume")]
    pub freeze_system: bool,
    /// The opposite of --freeze-system: only A and B learn (needs --init-from), the encoder and
    /// decoder keep their weights. Retunes the latent dynamics for long horizons, e.g. with
    /// --long-pred-object, without moving what the networks read and draw.
    #[arg(long, conflicts_with_all = ["resume", "freeze_system"])]
    pub system_only: bool,
    /// Keep the starting system's modes with |λ| ≥ --anchor-min-modulus exactly (needs
    /// --init-from): after every step (A, B) is projected back so that those modes' coordinates
    /// evolve, and respond to u, as they did. The modes (an upright pole's fall) and the control's
    /// grip on them stay while the rest of the system learns, e.g. under --long-pred-weight, which
    /// otherwise damps them.
    #[arg(long, conflicts_with_all = ["resume", "freeze_system"])]
    pub anchor_modes: bool,
    /// The smallest |λ| of an anchored mode [default: 1, the growing ones].
    #[arg(long, conflicts_with = "resume")]
    pub anchor_min_modulus: Option<f64>,
    /// Weight of the sparse long-horizon prediction loss: windows rolled out open loop over
    /// --long-pred-steps steps and scored (latent and image, as the linearity and prediction losses
    /// score theirs) at --long-pred-frames steps drawn across the horizon at every training step, so
    /// that training sees the horizons a controller plans over (0 = off, the paper's loss; try 1).
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_weight: Option<f64>,
    /// Horizon of the long prediction loss [default: 120].
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_steps: Option<usize>,
    /// Steps of each long rollout that are scored (each one encode and one decode per window) [default: 8].
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_frames: Option<usize>,
    /// Windows of the long prediction loss per training step [default: 8].
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_windows: Option<usize>,
    /// Weight of the long prediction's image term against its latent term (0: latents only; pixel
    /// error at long horizons rewards fading an object the model cannot place) [default: 1].
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_image: Option<f64>,
    /// Weight of the long prediction's object term: the decoded object's place against the true
    /// frame's, as a smooth share of misses at eval's 3 px, plus its darkness so that fading does not
    /// pay (0 = off; not in the paper). Against window losses of about 1e-4, try 0.01
    /// [default: 0].
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_object: Option<f64>,
    /// Weight, against the latent term, of the long prediction's re-encoding term: the encoding of
    /// the state made of the rollout's own decoded frames against the true encoding, which makes
    /// re-encoded rollouts (Predict's `reencode_every`) accurate (0 = off; not in the paper)
    /// [default: 0].
    #[arg(long, conflicts_with = "resume")]
    pub long_pred_reencode: Option<f64>,
    /// Weight of the read-out term: the encoder asked for the recorded state through the
    /// --init-from checkpoint's read-out (`cknet readout`), which stays fixed and is written into
    /// this run's checkpoints; each output's error in units of its spread over the train split.
    /// Needs a dataset that records the state (0 = off; not in the paper). On CartPole with A and B
    /// frozen, 0.01 moved the read-out little and 1 cost the latent its fit to (A, B)
    /// (docs/NOTES.md, "Hard starts") [default: 0].
    #[arg(long, conflicts_with = "resume")]
    pub readout_weight: Option<f64>,
    /// Steps between checkpoints (a checkpoint is also written at the end and on Ctrl-C).
    #[arg(long)]
    pub checkpoint_every: Option<usize>,
    /// Steps between validation losses and Kalman-rank / PBH checks.
    #[arg(long)]
    pub val_every: Option<usize>,
    /// Validations in a row without a 1% gain before the learning rate is halved (0: constant rate,
    /// train to --steps) [default: 4].
    #[arg(long)]
    pub plateau_patience: Option<usize>,
    /// The run has converged when a plateau would take the rate below this fraction of --lr
    /// [default: 0.1, i.e. three halvings].
    #[arg(long)]
    pub plateau_min_scale: Option<f64>,
    /// Which validation figure the plateau rule watches: the window loss, or (with --long-val-steps)
    /// the long-horizon latent MAE or object miss rate [default: val].
    #[arg(long, value_parser = super::values::parser::<PlateauMetric>())]
    pub plateau_metric: Option<PlateauMetric>,
    /// Also validate open-loop rollouts of this many steps (e.g. 120) on fixed val windows: latent
    /// MAE and the share within 3 px at steps 10/30/60/120, logged in metrics.jsonl [default: 0, off].
    #[arg(long)]
    pub long_val_steps: Option<usize>,
    /// Windows of the long-horizon validation [default: 32].
    #[arg(long)]
    pub long_val_windows: Option<usize>,
    /// The convolutions: auto (f32-onednn where libdnnl.so.2 loads, else f32; never bf16), f32
    /// (built in), f32-onednn (oneDNN's f32 convolutions: the same arithmetic, faster) or bf16
    /// (oneDNN's bf16 ones on AVX512-BF16 or AMX-BF16, the weight gradients f32 where the CPU has
    /// no AMX; slower than f32 on AVX-512 without them, refused without AVX-512). The oneDNN ones
    /// need libdnnl.so.2 (Debian's libdnnl2). Weights and the optimiser stay f32. A resumed run may
    /// switch [default: auto for a new run from a preset; the config file's or the resumed run's]
    #[arg(long)]
    pub precision: Option<RequestedPrecision>,
    /// Decay of an exponential moving average of the weights (e.g. 0.99, about the last 100 steps):
    /// validation, the plateau rule and checkpoint.safetensors then hold the average, which is
    /// steadier than the last step's weights; the raw weights stay in the optimizer file. A resumed
    /// run may switch it on (the average starts at the checkpoint) [default: 0, off].
    #[arg(long)]
    pub ema_decay: Option<f64>,
    /// A name for the model (the daemon's model info) [default: the preset's, or the resumed run's].
    #[arg(long)]
    pub name: Option<String>,
    /// Hide the progress bar.
    #[arg(long)]
    pub quiet: bool,
}

impl TrainArgs {
    /// The precision this run changes to, if any: `--precision` resolved here, or `auto` for a new
    /// run from a preset (a config file and a resumed run keep theirs).
    fn precision(&self) -> Result<Option<Precision>> {
        let requested = match (self.precision, self.resume || self.config.is_some()) {
            (Some(requested), _) => requested,
            (None, false) => RequestedPrecision::Auto,
            (None, true) => return Ok(None),
        };
        super::resolve_precision(requested).map(Some)
    }

    fn config(&self, precision: Option<Precision>) -> Result<Config> {
        let mut c = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
            }
            None => {
                let mut c = self.preset_or_from_data()?.config();
                if let (None, false) = (&self.name, self.resume) {
                    // A preset names the network, not the system: the model takes the data's name.
                    c.name = self.train_split()?.meta.system.name.clone();
                }
                if let (Some(init), None) = (&self.init_from, self.preset) {
                    // A run from a checkpoint continues its network (a three-frame model is not
                    // the preset's two-frame one); --latent may still widen it below.
                    c.model = Checkpoint::load(init, &candle_core::Device::Cpu)
                        .with_context(|| format!("reading --init-from {}", init.display()))?
                        .config
                        .model;
                }
                c
            }
        };
        self.schedule(precision).apply(&mut c);
        let t = &mut c.train;
        macro_rules! set {
            ($field:expr, $value:expr) => {
                if let Some(v) = $value.clone() {
                    $field = v;
                }
            };
        }
        set!(t.batch_size, self.batch_size);
        set!(t.warmup_steps, self.warmup_steps);
        set!(t.seed, self.seed);
        set!(t.recon_steps, self.recon_steps);
        set!(t.linear_steps, self.linear_steps);
        set!(t.pred_steps, self.pred_steps);
        set!(t.tau_linear, self.tau_linear);
        set!(t.tau_pred, self.tau_pred);
        set!(t.kl_weight, self.kl_weight);
        set!(t.motion_weight, self.motion_weight);
        set!(t.growth.weight, self.growth_weight);
        set!(t.growth.steps, self.growth_steps);
        set!(t.growth.margin, self.growth_margin);
        set!(t.pairs.weight, self.pair_weight);
        set!(t.pairs.batch, self.pair_batch);
        set!(t.pairs.steps, self.pair_steps);
        set!(t.long_prediction.weight, self.long_pred_weight);
        set!(t.long_prediction.steps, self.long_pred_steps);
        set!(t.long_prediction.frames, self.long_pred_frames);
        set!(t.long_prediction.windows, self.long_pred_windows);
        set!(t.long_prediction.image, self.long_pred_image);
        set!(t.long_prediction.object, self.long_pred_object);
        set!(t.long_prediction.reencode, self.long_pred_reencode);
        set!(t.readout_weight, self.readout_weight);
        if self.anchor_modes {
            t.anchor.enabled = true;
        }
        set!(t.anchor.min_modulus, self.anchor_min_modulus);
        if self.no_pair_windows {
            t.pairs.in_windows = false;
        }
        if self.freeze_system {
            t.freeze_system = true;
        }
        if self.system_only {
            t.system_only = true;
        }
        if let Some(a) = &self.alpha {
            t.alpha = a
                .as_slice()
                .try_into()
                .map_err(|_| anyhow::anyhow!("--alpha takes 4 values, got {}", a.len()))?;
        }
        set!(c.model.encoder, self.encoder);
        set!(c.model.latent_activation, self.latent_activation);
        set!(c.model.latent, self.latent);
        c.validate()
            .map_err(|e| anyhow::anyhow!("invalid config: {e}"))?;
        Ok(c)
    }

    /// `--preset`, or the one the dataset's frame size calls for.
    fn preset_or_from_data(&self) -> Result<Preset> {
        if let Some(p) = self.preset {
            return Ok(p);
        }
        if self.resume {
            // The run's own config is used; the preset only has to be valid.
            return Ok(Preset::Mountaincar);
        }
        let data = self.data.as_ref().expect("clap requires --data");
        let (h, w) = self.train_split()?.frame_size();
        Preset::for_frames(h, w).ok_or_else(|| {
            anyhow::anyhow!(
                "{}: no preset takes {h}x{w} frames (mountaincar 64x64, cartpole 40x120, tiny 16x16); \
                 import with --size 64x64, or give --config (see --show-preset)",
                data.display()
            )
        })
    }

    fn train_split(&self) -> Result<cknet::data::Dataset> {
        let data = self.data.as_ref().expect("clap requires --data");
        Ok(cknet::data::Dataset::open_split(
            data,
            cknet::data::Split::Train,
        )?)
    }

    fn schedule(&self, precision: Option<Precision>) -> ScheduleChanges {
        ScheduleChanges {
            name: self.name.clone(),
            steps: self.steps,
            learning_rate: self.lr,
            val_every: self.val_every,
            checkpoint_every: self.checkpoint_every,
            plateau_patience: self.plateau_patience,
            plateau_min_scale: self.plateau_min_scale,
            plateau_metric: self.plateau_metric,
            long_val_steps: self.long_val_steps,
            long_val_windows: self.long_val_windows,
            precision,
            ema_decay: self.ema_decay,
        }
    }
}

pub fn train(args: TrainArgs) -> Result<()> {
    if let Some(p) = args.show_preset {
        print!("{}", toml::to_string(&p.config())?);
        println!("# {}", cknet::config::preset_notes());
        return Ok(());
    }
    let precision = args.precision()?;
    let config = args.config(precision)?;
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || {
            if stop.swap(true, std::sync::atomic::Ordering::SeqCst) {
                std::process::exit(130);
            }
            eprintln!(
                "\nstopping after this step (checkpoint follows); Ctrl-C again to quit at once"
            );
        })
        .context("installing the Ctrl-C handler")?;
    }
    let out = args.out.clone().expect("clap requires --out");
    let opts = TrainOptions {
        config,
        data: args.data.clone().expect("clap requires --data"),
        out: out.clone(),
        resume: args.resume,
        schedule: args.schedule(precision),
        progress: !args.quiet,
        stop,
        max_steps_this_run: None,
        init_from: args.init_from.clone(),
    };
    if let Some(windows) = &args.curriculum {
        let summary = cknet::train::curriculum::train_curriculum(opts, windows)?;
        for stage in &summary.stages {
            print_summary(&stage.run);
        }
        if summary.interrupted {
            println!("curriculum interrupted; the same command with --resume continues it");
        } else if let Some(path) = summary.checkpoint() {
            println!("curriculum done: the model is {}", path.display());
        }
        return Ok(());
    }
    print_summary(&run_training(opts)?);
    Ok(())
}

fn print_summary(summary: &cknet::train::TrainSummary) {
    let last = summary.last.as_ref();
    println!(
        "{} at step {}{}: total {} val {} rank {}",
        summary.checkpoint.display(),
        summary.steps,
        if summary.interrupted {
            " (interrupted; --resume continues)"
        } else if summary.converged {
            " (converged: validation loss plateaued at the lowest learning rate)"
        } else {
            ""
        },
        last.map_or("-".into(), |m| format!("{:.4e}", m.total)),
        summary.val_loss.map_or("-".into(), |v| format!("{v:.4e}")),
        last.and_then(|m| m.kalman_rank)
            .map_or("-".into(), |r| r.to_string()),
    );
}

#[derive(Debug, Args)]
pub struct CurvesArgs {
    /// Run folders (each with a metrics.jsonl); several are drawn one after the other as stages of
    /// one model, e.g. a run and the `--init-from` run that continued it.
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// PNG to write [default: curves.png in the last run folder].
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn curves(args: CurvesArgs) -> Result<()> {
    let mut stages = Vec::new();
    for run in &args.runs {
        let name = run.file_name().map_or_else(
            || run.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        let rows = cknet::train::curves::read_metrics(run)?;
        anyhow::ensure!(!rows.is_empty(), "{}: no metrics yet", run.display());
        stages.push((name, rows));
    }
    let out = args.out.unwrap_or_else(|| {
        args.runs
            .last()
            .expect("clap requires a run")
            .join(cknet::train::CURVES_FILE)
    });
    let borrowed: Vec<(&str, &[cknet::train::StepMetrics])> = stages
        .iter()
        .map(|(name, rows)| (name.as_str(), rows.as_slice()))
        .collect();
    cknet::train::curves::draw(&out, &borrowed)
        .with_context(|| format!("writing {}", out.display()))?;
    println!("{}", out.display());
    Ok(())
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Checkpoint file.
    pub checkpoint: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn inspect(args: InspectArgs) -> Result<()> {
    let model = cknet::infer::Inference::load(&args.checkpoint)?;
    let (eig, ctrl) = (&model.facts.eigenvalues, &model.facts.controllability);
    if args.json {
        let report = serde_json::json!({
            "config": model.config,
            "parameters": model.parameters,
            "provenance": model.provenance,
            "eigenvalues": eig,
            "controllability": ctrl,
            "readout": model.readout.as_ref().map(|r| serde_json::json!({
                "names": r.names,
                "r2": r.applied_r2(),
                "linear_r2": r.r2,
                "quadratic": r.is_quadratic(),
                "samples": r.samples,
                "fitted_on": r.fitted_on,
                "formulas": r.formulas,
                "calibration": r.calibration,
                "filter": r.filter.as_ref().map(|f| serde_json::json!({
                    "r2": f.r2,
                    "transitions": f.transitions,
                    "readouts": f.readouts,
                })),
            })),
            "task": model.task,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    let m = &model.config.model;
    println!(
        "model      {} ({:?} encoder, latent activation {:?})",
        model.config.name, m.encoder, m.latent_activation
    );
    println!(
        "input      c={} x {}x{}, output c'={}, L={}, n={}, dt={} s",
        m.stack, m.height, m.width, m.out_channels, m.latent, m.controls, m.dt
    );
    println!(
        "layers     conv {:?}, mlp {:?}, flat features {}",
        m.conv_channels,
        m.mlp_hidden,
        m.flat_features()
    );
    if let Some(system) = &m.system {
        let controls: Vec<String> = system
            .controls
            .iter()
            .map(|c| format!("{} in [{}, {}]", c.name, c.low, c.high))
            .collect();
        println!(
            "system     {} (controls: {}; states: {})",
            system.name,
            controls.join(", "),
            if system.states.is_empty() {
                "none".to_string()
            } else {
                system.states.join(", ")
            }
        );
    }
    println!("parameters {}", model.parameters);
    let p = &model.provenance;
    println!(
        "trained    {} steps, val loss {}, {:.0} s wall, dataset {}, {}",
        p.steps,
        p.val_loss.map_or("-".into(), |v| format!("{v:.4e}")),
        p.wall_seconds,
        p.dataset_id.as_deref().unwrap_or("-"),
        if p.converged {
            "converged"
        } else {
            "not converged"
        }
    );
    println!(
        "control    Kalman rank(S) = {}/{} (tol {:.0e}), PBH: {}, cond(S) = {:.3e}",
        ctrl.kalman_rank,
        ctrl.dim,
        ctrl.tolerance,
        if ctrl.pbh_controllable {
            "controllable".to_string()
        } else {
            format!(
                "{} uncontrollable modes",
                ctrl.pbh.iter().filter(|m| !m.controllable).count()
            )
        },
        ctrl.condition_number
    );
    match &model.readout {
        Some(r) => {
            let r2 = r.applied_r2();
            let fits: Vec<String> = (0..r.names.len())
                .map(|i| match r.formula(i) {
                    f if f == r.names[i] => format!("{f} R² {:.3}", r2[i]),
                    f => format!("{} = {f} R² {:.3}", r.names[i], r2[i]),
                })
                .collect();
            println!(
                "read-out   {}: {} ({} samples of {})",
                if r.is_quadratic() {
                    "y = C z + zᵀQz + d (LQR and MPC use its linear fit)"
                } else {
                    "y = C z + d"
                },
                fits.join(", "),
                r.samples,
                r.fitted_on
            );
            if !r.calibration.is_empty() {
                let slopes: Vec<String> = (0..r.names.len())
                    .map(|i| format!("{} {:.3}", r.names[i], r.calibration[i]))
                    .collect();
                println!(
                    "           calibrated for feedback; the least-squares slopes it divided out: {}",
                    slopes.join(", ")
                );
            }
            if let Some(f) = &r.filter {
                let r2: Vec<String> = (0..r.names.len())
                    .map(|i| format!("{} {:.3}", r.names[i], f.r2[i]))
                    .collect();
                println!(
                    "           filtered in feedback loops (Kalman, {} transitions); R² filtered: {}",
                    f.transitions,
                    r2.join(", ")
                );
            }
        }
        None => println!("read-out   none (fit one with `cknet readout`)"),
    }
    match &model.task {
        Some(task) => {
            let mut planner = task.planner().name().to_string();
            if !task.terminal_cost() {
                planner.push_str(", no terminal cost");
            }
            if !task.cem.is_empty() {
                planner = format!("{planner}, {}", serde_json::to_string(&task.cem)?);
            }
            println!(
                "task       {} over {} steps ({planner})",
                serde_json::to_string(&task.goal)?,
                task.horizon,
            )
        }
        None => println!("task       none (set one with `cknet task`)"),
    }
    println!("eigenvalues of A (|λ|, angle rad, ln(λ)/dt):");
    for e in eig {
        println!(
            "  {:+.5} {:+.5}i   |λ| {:.5}  ∠ {:+.4}   {:+.4} {:+.4}i /s",
            e.re, e.im, e.magnitude, e.angle, e.continuous_re, e.continuous_im
        );
    }
    Ok(())
}
