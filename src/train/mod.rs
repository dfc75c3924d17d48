//! Algorithm 1: mini-batch training of CKNet on dataset windows, with validation, controllability
//! tracking, a metrics file, atomic checkpoints, exact resume, and a clean stop on Ctrl-C or a NaN.

pub mod anchor;
pub mod curriculum;
pub mod curves;
mod ema;
pub mod long_val;
pub mod loss;
pub mod optim;
pub mod readout_term;
mod run;
pub mod schedule;

use crate::checkpoint::{self, Checkpoint};
use crate::config::Config;
use crate::data::{Dataset, Split};
use crate::model::{init::fresh_model, Cknet};
use candle_core::{Device, Tensor, Var};
use loss::{losses, Batch};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use run::Run;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// Optimizer state of the checkpoint at `step`. Each save writes a new one and deletes the older ones
/// only after the checkpoint that supersedes them is on disk, so whichever checkpoint a crash leaves has
/// its optimizer state beside it.
pub fn optimizer_file(step: usize) -> String {
    format!("optimizer-{step}.safetensors")
}
pub const METRICS_FILE: &str = "metrics.jsonl";
/// The run's training curves, redrawn at every validation.
pub const CURVES_FILE: &str = "curves.png";

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Data(#[from] crate::data::Error),
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::Error),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Io(#[from] crate::fsio::PathError),
    #[error("invalid config: {0}")]
    Config(String),
    #[error("long-horizon validation: {0}")]
    Infer(#[from] crate::infer::Error),
    #[error("analysis of the learned (A, B): {0}")]
    Analysis(#[from] crate::analysis::Error),
    #[error("dataset {dataset} does not fit the model: {reason}")]
    DatasetMismatch { dataset: PathBuf, reason: String },
    #[error("the {term} loss became {value} at step {step}; stopped without updating the weights. The last good checkpoint ({checkpoint}) is kept. Lower the learning rate or raise the warm-up and resume.")]
    NonFinite {
        step: usize,
        term: &'static str,
        value: f32,
        checkpoint: String,
    },
    #[error("{0}: nothing to resume (no checkpoint.safetensors); start without --resume")]
    NothingToResume(PathBuf),
    #[error("{out}: a run is already there; pass --resume to continue it or choose another --out")]
    RunExists { out: PathBuf },
    #[error("{checkpoint}: its model differs from this run's in {fields}; --init-from needs the same architecture (or only a longer latent)")]
    InitMismatch { checkpoint: PathBuf, fields: String },
}

pub type Result<T> = std::result::Result<T, Error>;

pub struct TrainOptions {
    pub config: Config,
    pub data: PathBuf,
    pub out: PathBuf,
    /// Continue the run in `out` from its checkpoint with the checkpoint's config (`config` is not
    /// used) changed by `schedule`.
    pub resume: bool,
    pub schedule: ScheduleChanges,
    pub progress: bool,
    /// Set to stop after the current step with a checkpoint (Ctrl-C).
    pub stop: Arc<AtomicBool>,
    /// Stop (with a checkpoint) after this many steps of this invocation, whatever `train.steps` says.
    pub max_steps_this_run: Option<usize>,
    /// Start a new run from this checkpoint's weights (same model config; fresh optimiser, step 0):
    /// a curriculum stage, e.g. longer prediction windows after a short-window run.
    pub init_from: Option<PathBuf>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct StepMetrics {
    pub step: usize,
    pub linear: f32,
    pub recon: f32,
    pub pred: f32,
    pub l2: f32,
    pub kl: Option<f32>,
    /// The growth penalty (unweighted), when `train.growth` is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub growth: Option<f32>,
    /// The paired-branch difference loss (unweighted), when `train.pairs` is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pair: Option<f32>,
    /// The long prediction loss (α1 latent + α3 image, before its weight), when
    /// `train.long_prediction` is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub long_prediction: Option<f32>,
    /// The read-out term (unweighted), when `train.readout_weight` is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub readout: Option<f32>,
    pub total: f32,
    pub mean_frame_mse: f32,
    pub lr: f64,
    pub samples_per_s: f64,
    pub val_loss: Option<f64>,
    pub kalman_rank: Option<usize>,
    pub pbh_controllable: Option<bool>,
    /// The long-horizon validation, when `train.long_validation` is on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub long: Option<long_val::LongScores>,
    pub wall_seconds: f64,
}

#[derive(Debug, Clone)]
pub struct TrainSummary {
    pub steps: usize,
    pub last: Option<StepMetrics>,
    pub val_loss: Option<f64>,
    pub interrupted: bool,
    /// The plateau schedule ended the run (`train.plateau`).
    pub converged: bool,
    pub checkpoint: PathBuf,
}

/// What a resumed run may change of its config: its name, when it stops, validates and saves, what it
/// validates, its learning-rate schedule and the arithmetic of its products. The model and the objective stay as they were trained (a new objective is
/// a new stage: `init_from`). Applied to fresh runs too, so one set of flags means the same either way.
#[derive(Debug, Clone, Default)]
pub struct ScheduleChanges {
    pub name: Option<String>,
    pub steps: Option<usize>,
    pub learning_rate: Option<f64>,
    pub val_every: Option<usize>,
    pub checkpoint_every: Option<usize>,
    pub plateau_patience: Option<usize>,
    pub plateau_min_scale: Option<f64>,
    pub plateau_metric: Option<crate::config::PlateauMetric>,
    pub long_val_steps: Option<usize>,
    pub long_val_windows: Option<usize>,
    pub precision: Option<crate::model::Precision>,
    pub ema_decay: Option<f64>,
}

impl ScheduleChanges {
    pub fn apply(&self, config: &mut Config) {
        fn set<T: Clone>(field: &mut T, value: &Option<T>) {
            if let Some(v) = value {
                *field = v.clone();
            }
        }
        set(&mut config.name, &self.name);
        let t = &mut config.train;
        set(&mut t.steps, &self.steps);
        set(&mut t.learning_rate, &self.learning_rate);
        set(&mut t.val_every, &self.val_every);
        set(&mut t.checkpoint_every, &self.checkpoint_every);
        set(&mut t.plateau.patience, &self.plateau_patience);
        set(&mut t.plateau.min_scale, &self.plateau_min_scale);
        set(&mut t.plateau.metric, &self.plateau_metric);
        set(&mut t.long_validation.steps, &self.long_val_steps);
        set(&mut t.long_validation.windows, &self.long_val_windows);
        set(&mut t.precision, &self.precision);
        set(&mut t.ema_decay, &self.ema_decay);
    }
}

/// The tensors of eq. 15's L2 term: every weight (biases excluded) of encoder, decoder, A and B.
pub fn l2_parameters(vars: &BTreeMap<String, Var>) -> Vec<Tensor> {
    vars.iter()
        .filter(|(name, _)| name.ends_with(".weight") || name.starts_with("koopman."))
        .map(|(_, v)| v.as_tensor().clone())
        .collect()
}

/// The model being trained: its variables by name and the model built over them.
struct Trainee {
    vars: BTreeMap<String, Var>,
    model: Cknet,
    l2_params: Vec<Tensor>,
}

impl Trainee {
    fn new(config: &Config, device: &Device) -> Result<Self> {
        let (varmap, mut model) = fresh_model(&config.model, config.train.seed, device)?;
        model.set_precision(config.train.precision)?;
        let vars: BTreeMap<String, Var> = varmap
            .data()
            .lock()
            .expect("var map lock")
            .clone()
            .into_iter()
            .collect();
        let l2_params = l2_parameters(&vars);
        Ok(Self {
            vars,
            model,
            l2_params,
        })
    }

    /// The variables the optimiser updates: all of them, all but A and B (`freeze_system`), or
    /// only A and B (`system_only`).
    fn learned(&self, t: &crate::config::TrainConfig) -> BTreeMap<String, Var> {
        let system = [crate::model::A_NAME, crate::model::B_NAME];
        self.vars
            .iter()
            .filter(|(name, _)| {
                let in_system = system.contains(&name.as_str());
                !(t.freeze_system && in_system || t.system_only && !in_system)
            })
            .map(|(name, var)| (name.clone(), var.clone()))
            .collect()
    }

    /// Puts (A, B) back onto the anchored modes' rows (`train.anchor`).
    fn project_system(&self, anchor: &anchor::ModeAnchor) -> Result<()> {
        let a = &self.vars[crate::model::A_NAME];
        let b = self.vars.get(crate::model::B_NAME);
        let (new_a, new_b) = anchor.project(a.as_tensor(), b.map(|b| b.as_tensor()))?;
        a.set(&new_a)?;
        if let (Some(b), Some(new_b)) = (b, new_b) {
            b.set(&new_b)?;
        }
        Ok(())
    }

    fn tensors(&self) -> BTreeMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    fn load(&self, tensors: &BTreeMap<String, Tensor>) -> Result<()> {
        for (name, var) in &self.vars {
            let t = tensors
                .get(name)
                .ok_or_else(|| candle_core::Error::msg(format!("checkpoint lacks {name}")))?;
            var.set(t)?;
        }
        Ok(())
    }
}

/// Draws batches of windows from one split.
struct Sampler {
    data: Dataset,
    starts: Vec<(usize, usize)>,
    steps: usize,
    stack: usize,
    controls: usize,
    device: Device,
}

impl Sampler {
    /// Windows of `steps` transitions of `model`'s stacks; refuses a split without one.
    fn new(
        data: Dataset,
        steps: usize,
        model: &crate::model::ModelConfig,
        device: &Device,
    ) -> Result<Self> {
        Self::with_pairs(data, steps, model, device, true)
    }

    /// The same, with or without windows from the split's paired branches (`cknet collect --pairs`).
    fn with_pairs(
        data: Dataset,
        steps: usize,
        model: &crate::model::ModelConfig,
        device: &Device,
        pair_windows: bool,
    ) -> Result<Self> {
        data.check_fits(model)?;
        let mut starts = data.window_starts(steps, model.stack);
        let first_pair = match data.meta.pairs {
            Some(spec) if !pair_windows => spec.episodes_of(data.episodes(), 0).0,
            _ => data.episodes(),
        };
        starts.retain(|&(e, _)| e < first_pair);
        if starts.is_empty() {
            let which = if first_pair < data.episodes() {
                "outside the paired branches (--no-pair-windows) "
            } else {
                ""
            };
            return Err(Error::DatasetMismatch {
                dataset: data.path.clone(),
                reason: format!(
                    "no episode {which}has the {} frames a window needs",
                    steps + model.stack
                ),
            });
        }
        Ok(Self {
            data,
            starts,
            steps,
            stack: model.stack,
            controls: model.controls,
            device: device.clone(),
        })
    }

    /// `count` batches of fixed windows, drawn from `seed`: the same ones at every call.
    fn fixed_batches(&self, seed: u64, count: usize, batch_size: usize) -> Result<Vec<Batch>> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..count)
            .map(|_| self.batch(&self.random_windows(&mut rng, batch_size)))
            .collect()
    }

    fn batch(&self, windows: &[(usize, usize)]) -> Result<Batch> {
        let (h, w) = self.data.frame_size();
        let (b, frames_per) = (windows.len(), self.steps + self.stack);
        let n = self.data.meta.control_dim;
        let mut frames = vec![0f32; b * frames_per * h * w];
        let mut controls = vec![0f32; b * self.steps * n];
        for (i, &start) in windows.iter().enumerate() {
            self.data.fill_window(
                start,
                self.steps,
                self.stack,
                &mut frames[i * frames_per * h * w..(i + 1) * frames_per * h * w],
                &mut controls[i * self.steps * n..(i + 1) * self.steps * n],
            );
        }
        let frames = Tensor::from_vec(frames, (b, frames_per, h, w), &self.device)?;
        let controls = (self.controls > 0)
            .then(|| Tensor::from_vec(controls, (b, self.steps, n), &self.device))
            .transpose()?;
        Ok(Batch { frames, controls })
    }

    fn random_windows(&self, rng: &mut StdRng, count: usize) -> Vec<(usize, usize)> {
        (0..count)
            .map(|_| self.starts[rng.random_range(0..self.starts.len())])
            .collect()
    }
}

/// Draws batches of paired branches (`cknet collect --pairs`) from the train split: the `plus` and
/// `minus` episodes' windows that start at the same stacked state, the branch point's.
struct PairSampler {
    windows: Sampler,
    pairs: Vec<(usize, usize)>,
    /// The windows' first frame: the stack ends at the branch point.
    first: usize,
}

impl PairSampler {
    /// Pairs with `steps` steps after the branch; refuses a split without any (naming the flag).
    fn new(
        data: Dataset,
        steps: usize,
        model: &crate::model::ModelConfig,
        device: &Device,
    ) -> Result<Self> {
        let refuse = |data: &Dataset, reason: String| Error::DatasetMismatch {
            dataset: data.path.clone(),
            reason: format!("--pair-weight: {reason}"),
        };
        let Some(spec) = data.meta.pairs else {
            return Err(refuse(
                &data,
                "the split has no paired branches (collect with --pairs)".into(),
            ));
        };
        if model.controls == 0 {
            return Err(refuse(&data, "the model takes no controls".into()));
        }
        if model.stack > spec.prefix {
            return Err(refuse(
                &data,
                format!(
                    "the pairs share {} frames before the branch, the model stacks {}",
                    spec.prefix, model.stack
                ),
            ));
        }
        let first = spec.prefix - model.stack;
        let pairs: Vec<(usize, usize)> = (0..spec.count)
            .map(|k| spec.episodes_of(data.episodes(), k))
            .filter(|&(a, _)| data.episode_len(a) >= first + model.stack + steps)
            .collect();
        if pairs.is_empty() {
            return Err(refuse(
                &data,
                format!("no pair has {steps} steps after the branch (lower --pair-steps)"),
            ));
        }
        Ok(Self {
            windows: Sampler::new(data, steps, model, device)?,
            pairs,
            first,
        })
    }

    /// `count` random pairs as (plus, minus) batches.
    fn batch(&self, rng: &mut StdRng, count: usize) -> Result<(Batch, Batch)> {
        let picked: Vec<(usize, usize)> = (0..count)
            .map(|_| self.pairs[rng.random_range(0..self.pairs.len())])
            .collect();
        let side = |pick: fn(&(usize, usize)) -> usize| -> Vec<(usize, usize)> {
            picked.iter().map(|p| (pick(p), self.first)).collect()
        };
        Ok((
            self.windows.batch(&side(|p| p.0))?,
            self.windows.batch(&side(|p| p.1))?,
        ))
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    crate::fsio::at(path)
}

pub fn train(opts: TrainOptions) -> Result<TrainSummary> {
    let mut run = Run::open(&opts)?;
    let t = run.config.train.clone();
    let start_step = run.step();
    let end_step = match opts.max_steps_this_run {
        _ if run.converged => start_step,
        Some(k) => (start_step + k).min(t.steps),
        None => t.steps,
    };
    let bar = crate::progress::bar(t.steps as u64, "steps", opts.progress);
    bar.set_position(start_step as u64);
    let mut last = None;
    let mut interrupted = false;
    for step in start_step..end_step {
        let mut record = run.train_step(step).inspect_err(|_| bar.abandon())?;
        let done = record.step;
        // Validation depends only on the step number, so an interrupted run logs what an uninterrupted one would.
        if done % t.val_every == 0 || done == t.steps {
            run.validate(&mut record)?;
        }
        run.log(&record)?;
        bar.set_position(done as u64);
        bar.set_message(run.progress_message(&record));
        let stop = opts.stop.load(Ordering::SeqCst);
        if done % t.checkpoint_every == 0 || done == end_step || stop || run.converged {
            run.save()?;
        }
        last = Some(record);
        if run.converged {
            break;
        }
        if stop {
            interrupted = true;
            break;
        }
    }
    if start_step == end_step && !run.checkpoint_path().exists() {
        run.save()?;
    }
    bar.finish_and_clear();
    Ok(TrainSummary {
        steps: run.step(),
        last,
        val_loss: run.latest_val,
        interrupted,
        converged: run.converged,
        checkpoint: run.checkpoint_path(),
    })
}

/// The data terms (linearity, reconstruction, prediction) of a checkpoint on `batches` fixed batches
/// of a split, with its own B and with B = 0: how much the control matrix matters to each loss.
#[derive(Debug, Clone, Serialize)]
pub struct ControlSensitivity {
    pub windows: usize,
    /// `[linear, recon, pred]` with the checkpoint's B.
    pub with_b: [f64; 3],
    /// The same with B set to zero.
    pub without_b: [f64; 3],
}

pub fn control_sensitivity(
    ckpt: &Checkpoint,
    data_dir: &Path,
    split: Split,
    batches: usize,
) -> Result<ControlSensitivity> {
    let device = Device::Cpu;
    let data = Dataset::open_split(data_dir, split)?;
    let t = &ckpt.config.train;
    let m = &ckpt.config.model;
    if m.controls == 0 {
        return Err(Error::Config(format!(
            "{}: the model takes no controls",
            ckpt.config.name
        )));
    }
    let sampler = Sampler::new(data, t.window_steps(), m, &device)?;
    let fixed = sampler.fixed_batches(0x5E_4517, batches.max(1), t.batch_size)?;
    let terms = |model: &Cknet| -> Result<[f64; 3]> {
        let mut sum = [0.0; 3];
        for batch in &fixed {
            let l = losses(model, batch, None, t, &[])?;
            for (s, x) in sum.iter_mut().zip([&l.linear, &l.recon, &l.pred]) {
                *s += x.to_scalar::<f32>()? as f64 / fixed.len() as f64;
            }
        }
        Ok(sum)
    };
    let with_b = terms(&ckpt.model(&device)?)?;
    let mut zeroed = ckpt.clone();
    let b = zeroed
        .tensors
        .get_mut(crate::model::B_NAME)
        .ok_or_else(|| candle_core::Error::msg("the checkpoint has no koopman.B"))?;
    *b = b.zeros_like()?;
    let without_b = terms(&zeroed.model(&device)?)?;
    Ok(ControlSensitivity {
        windows: fixed.len() * t.batch_size,
        with_b,
        without_b,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paired_branches_can_be_kept_out_of_the_ordinary_windows() {
        let dir = tempfile::tempdir().unwrap();
        let mut preprocess = crate::env::EnvKind::MountainCar.default_preprocess();
        (preprocess.height, preprocess.width) = (16, 16);
        let pairs = crate::data::collect::PairBranches {
            count: 2,
            steps: 12,
            min_hold: 4,
            max_hold: 8,
            prefix: 4,
        };
        crate::data::collect(&crate::data::CollectOptions {
            env: crate::env::EnvKind::MountainCar,
            out: dir.path().to_path_buf(),
            episodes: Some(5),
            seed: 1,
            preprocess,
            steps: Some((20, 30)),
            holds: None,
            pairs: Some(pairs),
            start: None,
            progress: false,
        })
        .unwrap();
        let model = crate::config::Preset::Tiny.config().model;
        let sampler = |pair_windows: bool| {
            let data = Dataset::open_split(dir.path(), Split::Train).unwrap();
            Sampler::with_pairs(data, 4, &model, &Device::Cpu, pair_windows)
                .unwrap()
                .starts
        };
        let data = Dataset::open_split(dir.path(), Split::Train).unwrap();
        let first_pair = pairs.episodes_of(data.episodes(), 0).0;
        let (with, without) = (sampler(true), sampler(false));
        assert!(with.iter().any(|&(e, _)| e >= first_pair), "{with:?}");
        assert!(without.iter().all(|&(e, _)| e < first_pair), "{without:?}");
        // The ordinary episodes' windows are the same either way.
        let ordinary: Vec<_> = with.into_iter().filter(|&(e, _)| e < first_pair).collect();
        assert_eq!(ordinary, without);
        assert!(!without.is_empty());
    }
}
