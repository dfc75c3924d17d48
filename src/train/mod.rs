//! Algorithm 1: mini-batch training of CKNet on dataset windows, with validation, controllability
//! tracking, a metrics file, atomic checkpoints, exact resume, and a clean stop on Ctrl-C or a NaN.

pub mod cli;
pub mod curves;
pub mod loss;
pub mod optim;
pub mod schedule;

use crate::checkpoint::{self, Checkpoint, Provenance};
use crate::config::Config;
use crate::data::{Dataset, Split};
use crate::model::{init::fresh_model, Cknet};
use candle_core::{Device, Tensor, Var};
use loss::{losses, Batch};
use optim::Adam;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use schedule::{learning_rate, PlateauState, Verdict};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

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
const OPTIMIZER_FORMAT: &str = "cknet-optimizer";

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
    #[error("{checkpoint}: its model differs from this run's in {fields}; --init-from needs the same architecture")]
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
    pub total: f32,
    pub mean_frame_mse: f32,
    pub lr: f64,
    pub samples_per_s: f64,
    pub val_loss: Option<f64>,
    pub kalman_rank: Option<usize>,
    pub pbh_controllable: Option<bool>,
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

/// What a resumed run may change of its config: its name, when it stops, validates and saves, and its
/// learning-rate schedule. The model and the objective stay as they were trained (a new objective is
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
    }
}

/// The model being trained: its variables by name and the model built over them.
struct Trainee {
    vars: BTreeMap<String, Var>,
    model: Cknet,
    l2_params: Vec<Tensor>,
}

impl Trainee {
    fn new(config: &Config, device: &Device) -> Result<Self> {
        let (varmap, model) = fresh_model(&config.model, config.train.seed, device)?;
        let vars: BTreeMap<String, Var> = varmap
            .data()
            .lock()
            .expect("var map lock")
            .clone()
            .into_iter()
            .collect();
        let l2_params = vars
            .iter()
            .filter(|(name, _)| name.ends_with(".weight") || name.starts_with("koopman."))
            .map(|(_, v)| v.as_tensor().clone())
            .collect();
        Ok(Self {
            vars,
            model,
            l2_params,
        })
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

/// Draws a batch of windows and (for variational models) the noise ξ.
struct Sampler<'a> {
    data: &'a Dataset,
    starts: Vec<(usize, usize)>,
    steps: usize,
    stack: usize,
    controls: usize,
    device: Device,
}

impl Sampler<'_> {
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

/// The RNG of step `step`: batches and noise depend only on (seed, step), so a resumed run draws what an
/// uninterrupted one would.
fn step_rng(seed: u64, step: usize) -> StdRng {
    StdRng::seed_from_u64(seed ^ (step as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    crate::fsio::at(path)
}

pub fn train(opts: TrainOptions) -> Result<TrainSummary> {
    let device = Device::Cpu;
    let ckpt_path = opts.out.join(CHECKPOINT_FILE);

    let metrics_path = opts.out.join(METRICS_FILE);

    let train_data = Dataset::open_split(&opts.data, Split::Train)?;
    let val_data = Dataset::open_split(&opts.data, Split::Val)?;

    let (config, resumed) = if opts.resume {
        if !ckpt_path.exists() {
            return Err(Error::NothingToResume(opts.out.clone()));
        }
        let ckpt = Checkpoint::load(&ckpt_path, &device)?;
        let trained_on = ckpt.provenance.dataset_id.as_deref();
        if trained_on.is_some_and(|id| id != train_data.meta.dataset_id) {
            return Err(Error::DatasetMismatch {
                dataset: train_data.path.clone(),
                reason: format!(
                    "the run was trained on dataset {}, this is {}; resume with the same data",
                    trained_on.unwrap_or("-"),
                    train_data.meta.dataset_id
                ),
            });
        }
        let mut config = ckpt.config.clone();
        opts.schedule.apply(&mut config);
        (config, Some(ckpt))
    } else {
        if ckpt_path.exists() {
            return Err(Error::RunExists {
                out: opts.out.clone(),
            });
        }
        let mut config = opts.config.clone();
        opts.schedule.apply(&mut config);
        // The data decide what the model's frames mean.
        config.model.env = Some(train_data.meta.env);
        config.model.dt = train_data.meta.dt;
        config.model.preprocess = Some(train_data.meta.preprocess);
        (config, None)
    };
    config.validate().map_err(Error::Config)?;
    train_data.check_fits(&config.model)?;
    val_data.check_fits(&config.model)?;
    std::fs::create_dir_all(&opts.out).map_err(io_err(&opts.out))?;

    let t = config.train.clone();
    let m = config.model.clone();
    let ms = t.window_steps();
    let trainee = Trainee::new(&config, &device)?;
    let mut adam = Adam::new(&trainee.vars)?;
    let mut plateau = PlateauState::default();
    let mut provenance = Provenance {
        dataset_id: Some(train_data.meta.dataset_id.clone()),
        cknet_version: env!("CARGO_PKG_VERSION").into(),
        ..Default::default()
    };
    if let Some(ckpt) = &resumed {
        trainee.load(&ckpt.tensors)?;
        let optim_path = opts.out.join(optimizer_file(ckpt.provenance.steps));
        let bytes = std::fs::read(&optim_path).map_err(io_err(&optim_path))?;
        let (state, meta) =
            checkpoint::decode_tensors(&optim_path, &bytes, OPTIMIZER_FORMAT, &device)?;
        let saved_step = meta
            .get("step")
            .and_then(|s| s.as_u64())
            .map_or(usize::MAX, |s| s as usize);
        if saved_step != ckpt.provenance.steps {
            return Err(Error::Config(format!(
                "optimizer state is for step {saved_step}, the checkpoint for step {}",
                ckpt.provenance.steps
            )));
        }
        adam.load_state(&state, saved_step)?;
        // Optimizer files from before the schedule existed have no state: it starts afresh.
        if let Some(saved) = meta.get("plateau") {
            plateau = serde_json::from_value(saved.clone()).map_err(|e| {
                Error::Config(format!("{}: plateau state: {e}", optim_path.display()))
            })?;
        }
        provenance = ckpt.provenance.clone();
        truncate_metrics(&metrics_path, saved_step)?;
    } else {
        if let Some(init) = &opts.init_from {
            let ckpt = Checkpoint::load(init, &device)?;
            let differing = differing_fields(&ckpt.config.model, &config.model);
            if !differing.is_empty() {
                return Err(Error::InitMismatch {
                    checkpoint: init.clone(),
                    fields: differing.join(", "),
                });
            }
            trainee.load(&ckpt.tensors)?;
            provenance.init_from = Some(format!(
                "{} (model {}, step {}, {:.0} s of training)",
                recorded_path(init),
                ckpt.config.name,
                ckpt.provenance.steps,
                ckpt.provenance.wall_seconds
            ));
        }
        let _ = std::fs::remove_file(&metrics_path);
    }
    // The effective config, schedule changes of a resume included (the checkpoint holds it too).
    let config_path = opts.out.join("config.toml");
    crate::fsio::atomic_write(
        &config_path,
        toml::to_string(&config).expect("serialisable").as_bytes(),
    )
    .map_err(io_err(&config_path))?;

    fn make_sampler<'d>(
        data: &'d Dataset,
        ms: usize,
        m: &crate::model::ModelConfig,
        device: &Device,
    ) -> Result<Sampler<'d>> {
        let starts = data.window_starts(ms, m.stack);
        if starts.is_empty() {
            return Err(Error::DatasetMismatch {
                dataset: data.path.clone(),
                reason: format!("no episode has the {} frames a window needs", ms + m.stack),
            });
        }
        Ok(Sampler {
            data,
            starts,
            steps: ms,
            stack: m.stack,
            controls: m.controls,
            device: device.clone(),
        })
    }
    let train_sampler = make_sampler(&train_data, ms, &m, &device)?;
    let val_sampler = make_sampler(&val_data, ms, &m, &device)?;
    let val_batches: Vec<Batch> = {
        let mut rng = StdRng::seed_from_u64(t.seed ^ 0x005E_ED0F_7A11);
        (0..t.val_batches)
            .map(|_| val_sampler.batch(&val_sampler.random_windows(&mut rng, t.batch_size)))
            .collect::<Result<_>>()?
    };

    let start_step = adam.step;
    // A converged run stays done, unless its plateau settings now allow another cut.
    let mut converged =
        resumed.as_ref().is_some_and(|c| c.provenance.converged) && plateau.at_floor(&t.plateau);
    let end_step = match opts.max_steps_this_run {
        _ if converged => start_step,
        Some(k) => (start_step + k).min(t.steps),
        None => t.steps,
    };
    // Every step's metrics so far, for the curves.
    let mut history = if resumed.is_some() {
        curves::read_metrics(&opts.out)?
    } else {
        Vec::new()
    };
    let mut metrics_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io_err(&metrics_path))?;
    let bar = crate::progress::bar(t.steps as u64, "steps", opts.progress);
    bar.set_position(start_step as u64);
    let wall_before = provenance.wall_seconds;
    let run_started = Instant::now();
    let mut last = None;
    let mut interrupted = false;
    let encoded_states = t.recon_steps.max(t.linear_steps) + 1;

    let save = |provenance: &mut Provenance,
                adam: &Adam,
                plateau: &PlateauState,
                step: usize,
                val_loss: Option<f64>,
                converged: bool|
     -> Result<()> {
        provenance.steps = step;
        provenance.converged = converged;
        provenance.val_loss = val_loss.or(provenance.val_loss);
        provenance.created_unix = unix_now();
        provenance.wall_seconds = wall_before + run_started.elapsed().as_secs_f64();
        // Optimizer state first, under its step's name; older ones go once the checkpoint is written.
        let optim_path = opts.out.join(optimizer_file(step));
        let bytes = checkpoint::encode_tensors(
            &adam.state(),
            OPTIMIZER_FORMAT,
            &serde_json::json!({ "step": step, "plateau": plateau }),
        )?;
        crate::fsio::atomic_write(&optim_path, &bytes).map_err(io_err(&optim_path))?;
        Checkpoint {
            config: config.clone(),
            provenance: provenance.clone(),
            tensors: trainee.tensors(),
            readout: None,
        }
        .save(&ckpt_path)?;
        remove_stale_optimizer_files(&opts.out, step);
        Ok(())
    };

    let mut latest_val = provenance.val_loss;
    for step in start_step..end_step {
        let step_started = Instant::now();
        let mut rng = step_rng(t.seed, step);
        let batch = train_sampler.batch(&train_sampler.random_windows(&mut rng, t.batch_size))?;
        let noise = match m.encoder {
            crate::model::EncoderKind::Variational => {
                let count = t.batch_size * encoded_states * m.latent;
                let v: Vec<f32> = (0..count)
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect();
                Some(Tensor::from_vec(
                    v,
                    (t.batch_size * encoded_states, m.latent),
                    &device,
                )?)
            }
            crate::model::EncoderKind::Deterministic => None,
        };
        let l = losses(
            &trainee.model,
            &batch,
            noise.as_ref(),
            &t,
            &trainee.l2_params,
        )?;
        let scalar = |x: &Tensor| x.to_scalar::<f32>();
        let (linear, recon, pred, l2, total) = (
            scalar(&l.linear)?,
            scalar(&l.recon)?,
            scalar(&l.pred)?,
            scalar(&l.l2)?,
            scalar(&l.total)?,
        );
        for (term, value) in [
            ("linearity", linear),
            ("reconstruction", recon),
            ("prediction", pred),
            ("total", total),
        ] {
            if !value.is_finite() {
                bar.abandon();
                return Err(Error::NonFinite {
                    step: step + 1,
                    term,
                    value,
                    checkpoint: if ckpt_path.exists() {
                        format!("{} at step {}", ckpt_path.display(), provenance.steps)
                    } else {
                        "none was written yet".into()
                    },
                });
            }
        }
        let grads = l.total.backward()?;
        let lr = learning_rate(t.learning_rate, t.warmup_steps, step, plateau.scale);
        adam.step(&grads, lr)?;
        let done = step + 1;

        let mut record = StepMetrics {
            step: done,
            linear,
            recon,
            pred,
            l2,
            kl: l.kl.as_ref().map(scalar).transpose()?,
            growth: l.growth.as_ref().map(scalar).transpose()?,
            total,
            mean_frame_mse: l.mean_frame_mse,
            lr,
            samples_per_s: t.batch_size as f64 / step_started.elapsed().as_secs_f64(),
            val_loss: None,
            kalman_rank: None,
            pbh_controllable: None,
            wall_seconds: wall_before + run_started.elapsed().as_secs_f64(),
        };
        let is_last = done == end_step;
        // Validation depends only on the step number, so an interrupted run logs what an uninterrupted one would.
        if done % t.val_every == 0 || done == t.steps {
            let val = validation_loss(&trainee, &val_batches, &t)?;
            let (a, b) = trainee.model.flat_matrices()?;
            let m = &trainee.model.config;
            let (a, b) = crate::analysis::matrices_from_rows(&a, &b, m.latent, m.controls);
            let c = crate::analysis::controllability(&a, &b, t.rank_tolerance)?;
            record.val_loss = Some(val);
            record.kalman_rank = Some(c.kalman_rank);
            record.pbh_controllable = Some(c.pbh_controllable);
            latest_val = Some(val);
            tracing::debug!(step = done, val, rank = c.kalman_rank, "validation");
            match plateau.observe(val, &t.plateau) {
                Verdict::Decayed => tracing::info!(
                    step = done,
                    val,
                    lr = t.learning_rate * plateau.scale,
                    "validation plateau: learning rate cut"
                ),
                Verdict::Converged => {
                    tracing::info!(
                        step = done,
                        val,
                        "validation plateau at the lowest rate: converged"
                    );
                    converged = true;
                }
                Verdict::Improved | Verdict::Stale => {}
            }
        }
        writeln!(
            metrics_file,
            "{}",
            serde_json::to_string(&record).expect("serialisable")
        )
        .map_err(io_err(&metrics_path))?;
        let validated = record.val_loss.is_some();
        history.push(record.clone());
        if validated {
            let path = opts.out.join(CURVES_FILE);
            if let Err(error) = curves::draw(&path, &[(&config.name, &history)]) {
                // A picture is not worth stopping a run for.
                tracing::warn!(path = %path.display(), %error, "could not draw the training curves");
            }
        }
        bar.set_position(done as u64);
        bar.set_message(format!(
            "lin {linear:.2e} rec {recon:.2e} (mean frame {:.2e}) pred {pred:.2e} val {} rank {}",
            l.mean_frame_mse,
            latest_val.map_or("-".into(), |v| format!("{v:.2e}")),
            record
                .kalman_rank
                .map_or("-".into(), |r| format!("{r}/{}", m.latent)),
        ));
        let stop = opts.stop.load(Ordering::SeqCst);
        if done % t.checkpoint_every == 0 || is_last || stop || converged {
            save(
                &mut provenance,
                &adam,
                &plateau,
                done,
                latest_val,
                converged,
            )?;
        }
        last = Some(record);
        if converged {
            break;
        }
        if stop {
            interrupted = true;
            break;
        }
    }
    if start_step == end_step && !ckpt_path.exists() {
        save(
            &mut provenance,
            &adam,
            &plateau,
            start_step,
            latest_val,
            false,
        )?;
    }
    bar.finish_and_clear();
    Ok(TrainSummary {
        steps: adam.step,
        last,
        val_loss: latest_val,
        interrupted,
        converged,
        checkpoint: ckpt_path,
    })
}

/// Mean over the fixed validation batches of `α1 L_linear + α2 L_recon + α3 L_pred` (the data terms),
/// with the encoder's mean as the latent.
fn validation_loss(
    trainee: &Trainee,
    batches: &[Batch],
    t: &crate::config::TrainConfig,
) -> Result<f64> {
    let mut sum = 0.0;
    for batch in batches {
        let l = losses(&trainee.model, batch, None, t, &[])?;
        let [a1, a2, a3, _] = t.alpha;
        let v = |x: &Tensor| x.to_scalar::<f32>().map(|v| v as f64);
        sum += a1 * v(&l.linear)? + a2 * v(&l.recon)? + a3 * v(&l.pred)?;
    }
    Ok(sum / batches.len().max(1) as f64)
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
    data.check_fits(&ckpt.config.model)?;
    let t = &ckpt.config.train;
    let m = &ckpt.config.model;
    let steps = t.window_steps();
    let sampler = Sampler {
        starts: data.window_starts(steps, m.stack),
        data: &data,
        steps,
        stack: m.stack,
        controls: m.controls,
        device: device.clone(),
    };
    if sampler.starts.is_empty() || m.controls == 0 {
        return Err(Error::DatasetMismatch {
            dataset: data.path.clone(),
            reason: "no windows, or a model without controls".into(),
        });
    }
    let mut rng = StdRng::seed_from_u64(0x5E_4517);
    let fixed: Vec<Batch> = (0..batches.max(1))
        .map(|_| sampler.batch(&sampler.random_windows(&mut rng, t.batch_size)))
        .collect::<Result<_>>()?;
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

/// Deletes `optimizer-<k>.safetensors` for every `k != step` (best effort: a leftover costs disk only).
fn remove_stale_optimizer_files(dir: &Path, step: usize) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let keep = optimizer_file(step);
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("optimizer-") && name.ends_with(".safetensors") && name != keep {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

/// The top-level fields in which two model configs differ.
fn differing_fields(a: &crate::model::ModelConfig, b: &crate::model::ModelConfig) -> Vec<String> {
    let (a, b) = (serde_json::to_value(a), serde_json::to_value(b));
    match (a, b) {
        (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) => a
            .iter()
            .filter(|(k, v)| b.get(*k) != Some(v))
            .map(|(k, _)| k.clone())
            .collect(),
        _ => vec!["(unserialisable config)".into()],
    }
}

/// Drops metric lines after `step` (and any torn last line) so that a resumed run continues the file.
fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|line| {
            serde_json::from_str::<serde_json::Value>(line)
                .ok()
                .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                .is_some_and(|s| s as usize <= step)
        })
        .map(|line| format!("{line}\n"))
        .collect();
    crate::fsio::atomic_write(path, kept.as_bytes()).map_err(io_err(path))
}

/// Seconds since the Unix epoch (0 if the clock is before it), for checkpoint provenance.
fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// A path as a checkpoint records it: relative paths as given, absolute ones by their last two
/// components (run folder and file), so that no build machine's layout ends up in a shipped file.
fn recorded_path(path: &std::path::Path) -> String {
    if path.is_relative() {
        return path.display().to_string();
    }
    let tail: Vec<_> = path.components().rev().take(2).collect();
    tail.iter()
        .rev()
        .map(|c| c.as_os_str().to_string_lossy())
        .collect::<Vec<_>>()
        .join("/")
}
