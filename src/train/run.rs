//! One training run in its folder: opened fresh, resumed from its own checkpoint or started from
//! another's weights; it steps, validates, logs and saves. [`super::train`] is the loop around it.

use super::anchor::ModeAnchor;
use super::ema::WeightAverage;
use super::long_val::LongValidator;
use super::loss::{
    growth_penalty, long_prediction, losses, pair_difference, stratified_steps, Batch,
};
use super::optim::Adam;
use super::readout_term::ReadoutTerm;
use super::schedule::{learning_rate, PlateauState, Verdict};
use super::{
    curves, io_err, optimizer_file, Error, PairSampler, Result, Sampler, StepMetrics, TrainOptions,
    Trainee, CHECKPOINT_FILE, CURVES_FILE, METRICS_FILE,
};
use crate::checkpoint::{self, Checkpoint, Provenance};
use crate::config::{Config, PlateauMetric};
use crate::data::{Dataset, Split};
use candle_core::{Device, Tensor};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

const OPTIMIZER_FORMAT: &str = "cknet-optimizer";
/// The optimizer file's names of the raw weights of a run with a weight average (`w.<name>`).
const RAW_WEIGHT_PREFIX: &str = "w.";

pub(super) struct Run {
    out: PathBuf,
    pub config: Config,
    trainee: Trainee,
    adam: Adam,
    plateau: PlateauState,
    provenance: Provenance,
    train: Sampler,
    /// The paired branches of the train split, when the pair loss is on.
    pairs: Option<PairSampler>,
    /// Windows of `train.long_prediction.steps` steps, when the long prediction loss is on.
    long_windows: Option<Sampler>,
    val_batches: Vec<Batch>,
    long_validator: Option<LongValidator>,
    /// The read-out term, when `train.readout_weight` is on.
    readout_term: Option<ReadoutTerm>,
    /// The anchored modes of the starting system, when `train.anchor` is on.
    anchor: Option<ModeAnchor>,
    /// The moving average of the weights, when `train.ema_decay` is on: what validation and the
    /// checkpoint see.
    average: Option<WeightAverage>,
    /// Every step's metrics so far, for the curves.
    history: Vec<StepMetrics>,
    metrics: std::fs::File,
    /// Training wall time of the run's earlier invocations, and when this one began.
    wall_before: f64,
    started: Instant,
    pub latest_val: Option<f64>,
    /// The last long validation's figures, for the progress line.
    latest_long: Option<super::long_val::LongScores>,
    /// The plateau rule has ended the run.
    pub converged: bool,
    device: Device,
}

impl Run {
    /// Opens the run `opts` describe: checks the data against the config, restores a resumed run's
    /// weights, optimiser and schedule (or loads `init_from`'s weights), and writes the effective
    /// config beside the checkpoint.
    pub fn open(opts: &TrainOptions) -> Result<Self> {
        let device = Device::Cpu;
        let ckpt_path = opts.out.join(CHECKPOINT_FILE);
        let metrics_path = opts.out.join(METRICS_FILE);
        let train_data = Dataset::open_split(&opts.data, Split::Train)?;
        let val_data = Dataset::open_split(&opts.data, Split::Val)?;
        let resumed = if opts.resume {
            if !ckpt_path.exists() {
                return Err(Error::NothingToResume(opts.out.clone()));
            }
            Some(Checkpoint::load(&ckpt_path, &device)?)
        } else if ckpt_path.exists() {
            return Err(Error::RunExists {
                out: opts.out.clone(),
            });
        } else {
            None
        };
        let config = effective_config(opts, resumed.as_ref(), &train_data)?;
        // Settings that only make sense on trained weights, each with why.
        let t = &config.train;
        let need_weights = [
            (
                t.freeze_system,
                "train.freeze_system keeps A and B as --init-from gives them; without --init-from \
                 they would stay at their random initialisation",
            ),
            (
                t.system_only,
                "train.system_only learns A and B around the encoder and decoder --init-from \
                 gives; without --init-from those would stay at their random initialisation",
            ),
            (
                t.anchor.enabled,
                "train.anchor keeps modes of the A that --init-from gives; without --init-from \
                 there is no trained A to keep",
            ),
        ];
        if resumed.is_none() && opts.init_from.is_none() {
            if let Some((_, why)) = need_weights.iter().find(|(on, _)| *on) {
                return Err(Error::Config((*why).into()));
            }
        }
        let ms = config.train.window_steps();
        let train = Sampler::with_pairs(
            train_data,
            ms,
            &config.model,
            &device,
            config.train.pairs.in_windows,
        )?;
        let val = Sampler::new(val_data, ms, &config.model, &device)?;
        let t = &config.train;
        let pairs = (t.pairs.weight > 0.0)
            .then(|| {
                let data = Dataset::open_split(&opts.data, Split::Train)?;
                PairSampler::new(data, t.pairs.steps, &config.model, &device)
            })
            .transpose()?;
        let long_windows = (t.long_prediction.weight > 0.0)
            .then(|| {
                let data = Dataset::open_split(&opts.data, Split::Train)?;
                Sampler::with_pairs(
                    data,
                    t.long_prediction.steps,
                    &config.model,
                    &device,
                    t.pairs.in_windows,
                )
            })
            .transpose()?;
        let val_batches =
            val.fixed_batches(t.seed ^ 0x005E_ED0F_7A11, t.val_batches, t.batch_size)?;
        let long_validator = (t.long_validation.steps > 0)
            .then(|| {
                let data = Dataset::open_split(&opts.data, Split::Val)?;
                LongValidator::new(data, &t.long_validation, config.model.stack, t.seed)
            })
            .transpose()?;
        let readout_term = (t.readout_weight > 0.0)
            .then(|| {
                let readout = readout_to_ask_for(resumed.as_ref(), opts.init_from.as_deref())?;
                readout
                    .validate(config.model.latent, config.model.controls)
                    .map_err(|e| Error::Config(format!("train.readout_weight: {e}")))?;
                ReadoutTerm::new(readout, &train.data, &device)
            })
            .transpose()?;
        std::fs::create_dir_all(&opts.out).map_err(io_err(&opts.out))?;

        let trainee = Trainee::new(&config, &device)?;
        let mut run = Self {
            out: opts.out.clone(),
            adam: Adam::new(&trainee.learned(t))?,
            trainee,
            plateau: PlateauState::default(),
            provenance: Provenance {
                dataset_id: Some(train.data.meta.dataset_id.clone()),
                cknet_version: env!("CARGO_PKG_VERSION").into(),
                ..Default::default()
            },
            train,
            pairs,
            long_windows,
            val_batches,
            long_validator,
            readout_term,
            anchor: None,
            average: None,
            history: Vec::new(),
            metrics: open_append(&metrics_path)?,
            wall_before: 0.0,
            started: Instant::now(),
            latest_val: None,
            latest_long: None,
            converged: false,
            device,
            config,
        };
        match &resumed {
            Some(ckpt) => run.restore(ckpt)?,
            None => {
                if let Some(init) = &opts.init_from {
                    run.init_from(init)?;
                }
                // A fresh run starts a fresh metrics file.
                run.metrics =
                    std::fs::File::create(&metrics_path).map_err(io_err(&metrics_path))?;
            }
        }
        if run.config.train.anchor.enabled {
            run.anchor = Some(match &resumed {
                Some(_) => {
                    let m = &run.config.model;
                    ModeAnchor::load(&run.out, m.latent, m.controls, &run.device)?
                }
                None => {
                    let model = &run.trainee.model;
                    let min_modulus = run.config.train.anchor.min_modulus;
                    let anchor = ModeAnchor::of(&model.a, model.b.as_ref(), min_modulus)?;
                    anchor.save(&run.out)?;
                    tracing::info!(
                        rank = anchor.rank(),
                        "anchored the starting system's large modes"
                    );
                    anchor
                }
            });
        }
        if run.config.train.ema_decay > 0.0 {
            // A resumed run's checkpoint holds the average (or, if it is new, the weights).
            let start = match &resumed {
                Some(ckpt) => ckpt.tensors.clone(),
                None => run.trainee.tensors(),
            };
            let learned = run.trainee.learned(&run.config.train);
            run.average = Some(WeightAverage::new(
                run.config.train.ema_decay,
                &learned,
                &start,
            )?);
        }
        run.wall_before = run.provenance.wall_seconds;
        run.latest_val = run.provenance.val_loss;
        // The effective config, schedule changes of a resume included (the checkpoint holds it too).
        let config_path = run.out.join("config.toml");
        crate::fsio::atomic_write(
            &config_path,
            toml::to_string(&run.config)
                .expect("serialisable")
                .as_bytes(),
        )
        .map_err(io_err(&config_path))?;
        Ok(run)
    }

    /// A resumed run: its weights, optimiser state, plateau state, provenance and metrics so far.
    fn restore(&mut self, ckpt: &Checkpoint) -> Result<()> {
        self.trainee.load(&ckpt.tensors)?;
        let optim_path = self.out.join(optimizer_file(ckpt.provenance.steps));
        let bytes = std::fs::read(&optim_path).map_err(io_err(&optim_path))?;
        let (state, meta) =
            checkpoint::decode_tensors(&optim_path, &bytes, OPTIMIZER_FORMAT, &self.device)?;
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
        self.adam.load_state(&state, saved_step)?;
        // With a weight average the checkpoint holds the average; the raw weights are here.
        let raw: BTreeMap<String, Tensor> = state
            .iter()
            .filter_map(|(k, t)| Some((k.strip_prefix(RAW_WEIGHT_PREFIX)?.to_string(), t.clone())))
            .collect();
        if !raw.is_empty() {
            self.trainee.load(&raw)?;
        }
        // Optimizer files from before the schedule existed have no state: it starts afresh.
        if let Some(saved) = meta.get("plateau") {
            self.plateau = serde_json::from_value(saved.clone()).map_err(|e| {
                Error::Config(format!("{}: plateau state: {e}", optim_path.display()))
            })?;
        }
        self.provenance = ckpt.provenance.clone();
        // A converged run stays done, unless its plateau settings now allow another cut.
        self.converged =
            ckpt.provenance.converged && self.plateau.at_floor(&self.config.train.plateau);
        let metrics_path = self.out.join(METRICS_FILE);
        truncate_metrics(&metrics_path, saved_step)?;
        self.metrics = open_append(&metrics_path)?;
        self.history = curves::read_metrics(&self.out)?;
        Ok(())
    }

    /// A new run from another checkpoint's weights (fresh optimiser, step 0): the same architecture,
    /// or one whose only difference is a longer latent (the checkpoint's weights are then widened,
    /// `model::init::widen_latent`).
    fn init_from(&mut self, init: &Path) -> Result<()> {
        let ckpt = Checkpoint::load(init, &self.device)?;
        let differing = differing_fields(&ckpt.config.model, &self.config.model);
        let (from, to) = (ckpt.config.model.latent, self.config.model.latent);
        let widening = differing == ["latent"] && from < to;
        if !differing.is_empty() && !widening {
            return Err(Error::InitMismatch {
                checkpoint: init.to_path_buf(),
                fields: differing.join(", "),
            });
        }
        let widened = if widening {
            let fresh = self.trainee.tensors();
            let model = &self.config.model;
            let tensors = crate::model::init::widen_latent(&ckpt.tensors, &fresh, model, from)?;
            tracing::info!(from, to, "widening the checkpoint's latent");
            self.trainee.load(&tensors)?;
            format!(", latent widened from {from} to {to}")
        } else {
            self.trainee.load(&ckpt.tensors)?;
            String::new()
        };
        self.provenance.init_from = Some(format!(
            "{} (model {}, step {}, {:.0} s of training{widened})",
            recorded_path(init),
            ckpt.config.name,
            ckpt.provenance.steps,
            ckpt.provenance.wall_seconds
        ));
        Ok(())
    }

    /// Optimiser steps taken so far.
    pub fn step(&self) -> usize {
        self.adam.step
    }

    pub fn checkpoint_path(&self) -> PathBuf {
        self.out.join(CHECKPOINT_FILE)
    }

    /// One optimiser step on the batch of step `step`; a non-finite loss stops before the update.
    pub fn train_step(&mut self, step: usize) -> Result<StepMetrics> {
        let (t, m) = (&self.config.train, &self.config.model);
        let step_started = Instant::now();
        let mut rng = step_rng(t.seed, step);
        let windows = self.train.random_windows(&mut rng, t.batch_size);
        let batch = self.train.batch(&windows)?;
        let noise = match m.encoder {
            crate::model::EncoderKind::Variational => {
                let rows = t.batch_size * (t.recon_steps.max(t.linear_steps) + 1);
                let v: Vec<f32> = (0..rows * m.latent)
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect();
                Some(Tensor::from_vec(v, (rows, m.latent), &self.device)?)
            }
            crate::model::EncoderKind::Deterministic => None,
        };
        let l = losses(
            &self.trainee.model,
            &batch,
            noise.as_ref(),
            t,
            &self.trainee.l2_params,
        )?;
        // Of the window batch's own encodings; it draws nothing.
        let readout = self
            .readout_term
            .as_ref()
            .map(|term| {
                let count = l.phi.dim(1)?;
                let shape = (count, m.stack);
                let targets = term.targets(&self.train.data, &windows, shape, &self.device)?;
                term.loss(&l.phi, &targets)
            })
            .transpose()?;
        // Drawn after the window batch and its noise, so that runs without pairs keep their batches.
        let pair = self
            .pairs
            .as_ref()
            .map(|pairs| {
                let (plus, minus) = pairs.batch(&mut rng, t.pairs.batch)?;
                Ok::<_, Error>(pair_difference(&self.trainee.model, &plus, &minus)?)
            })
            .transpose()?;
        // Drawn after the pairs, so that runs without it keep their batches and pairs.
        let long = self
            .long_windows
            .as_ref()
            .map(|windows| {
                let lp = &t.long_prediction;
                let batch = windows.batch(&windows.random_windows(&mut rng, lp.windows))?;
                let picks = stratified_steps(&mut rng, lp.steps, lp.frames);
                // The object and re-encoding terms only when on, so that runs without them keep
                // their figures to the bit and do not compute them.
                let with = (lp.object > 0.0, lp.reencode > 0.0);
                let terms = long_prediction(&self.trainee.model, &batch, &picks, with)?;
                let [a1, _, a3, _] = t.alpha;
                let mut sum =
                    (terms.latent.affine(a1, 0.0)? + terms.image.affine(a3 * lp.image, 0.0)?)?;
                if let Some(object) = &terms.object {
                    sum = (sum + object.affine(lp.object, 0.0)?)?;
                }
                // A latent error like the latent term's, so weighed by α1 as well.
                if let Some(reencode) = &terms.reencode {
                    sum = (sum + reencode.affine(a1 * lp.reencode, 0.0)?)?;
                }
                Ok::<_, Error>(sum)
            })
            .transpose()?;
        // With the anchor on, the anchored modes are meant to grow: the penalty sees the others.
        let growth = (t.growth.weight > 0.0)
            .then(|| {
                let a = &self.trainee.model.a;
                let free = match &self.anchor {
                    Some(anchor) => anchor.free_block(a)?,
                    None => a.clone(),
                };
                Ok::<_, Error>(growth_penalty(&free, t.growth.steps, t.growth.margin)?)
            })
            .transpose()?;
        let mut objective = l.total.clone();
        if let Some(g) = &growth {
            objective = (&objective + g.affine(t.growth.weight, 0.0)?)?;
        }
        if let Some(d) = &pair {
            objective = (&objective + d.affine(t.pairs.weight, 0.0)?)?;
        }
        if let Some(g) = &long {
            objective = (&objective + g.affine(t.long_prediction.weight, 0.0)?)?;
        }
        if let Some(r) = &readout {
            objective = (&objective + r.affine(t.readout_weight, 0.0)?)?;
        }
        let scalar = |x: &Tensor| x.to_scalar::<f32>();
        let (linear, recon, pred, l2, total) = (
            scalar(&l.linear)?,
            scalar(&l.recon)?,
            scalar(&l.pred)?,
            scalar(&l.l2)?,
            scalar(&objective)?,
        );
        let pair = pair.as_ref().map(scalar).transpose()?;
        let long_prediction = long.as_ref().map(scalar).transpose()?;
        let readout = readout.as_ref().map(scalar).transpose()?;
        for (term, value) in [
            ("linearity", linear),
            ("reconstruction", recon),
            ("prediction", pred),
            ("pair difference", pair.unwrap_or(0.0)),
            ("long prediction", long_prediction.unwrap_or(0.0)),
            ("read-out", readout.unwrap_or(0.0)),
            ("total", total),
        ] {
            if !value.is_finite() {
                let ckpt_path = self.checkpoint_path();
                return Err(Error::NonFinite {
                    step: step + 1,
                    term,
                    value,
                    checkpoint: if ckpt_path.exists() {
                        format!("{} at step {}", ckpt_path.display(), self.provenance.steps)
                    } else {
                        "none was written yet".into()
                    },
                });
            }
        }
        let grads = objective.backward()?;
        let lr = learning_rate(t.learning_rate, t.warmup_steps, step, self.plateau.scale);
        self.adam.step(&grads, lr)?;
        if let Some(anchor) = &self.anchor {
            self.trainee.project_system(anchor)?;
        }
        if let Some(average) = &mut self.average {
            average.update(&self.trainee.vars)?;
        }
        Ok(StepMetrics {
            step: step + 1,
            linear,
            recon,
            pred,
            l2,
            kl: l.kl.as_ref().map(scalar).transpose()?,
            growth: growth.as_ref().map(scalar).transpose()?,
            pair,
            long_prediction,
            readout,
            total,
            mean_frame_mse: l.mean_frame_mse,
            lr,
            samples_per_s: t.batch_size as f64 / step_started.elapsed().as_secs_f64(),
            val_loss: None,
            kalman_rank: None,
            pbh_controllable: None,
            long: None,
            wall_seconds: self.wall_seconds(),
        })
    }

    /// Validation loss and controllability into `record`, of the weight average when there is one;
    /// the plateau rule sees the loss.
    pub fn validate(&mut self, record: &mut StepMetrics) -> Result<()> {
        self.swap_average()?;
        let result = self.validate_current(record);
        self.swap_average()?;
        result
    }

    /// Exchanges the trainee's weights with the average (twice: back to the raw weights).
    fn swap_average(&mut self) -> Result<()> {
        if let Some(average) = &mut self.average {
            average.swap(&self.trainee.vars)?;
        }
        Ok(())
    }

    fn validate_current(&mut self, record: &mut StepMetrics) -> Result<()> {
        let t = &self.config.train;
        let val = validation_loss(&self.trainee, &self.val_batches, t)?;
        let (a, b) = self.trainee.model.flat_matrices()?;
        let m = &self.config.model;
        let (a, b) = crate::analysis::matrices_from_rows(&a, &b, m.latent, m.controls);
        let c = crate::analysis::controllability(&a, &b, t.rank_tolerance)?;
        record.val_loss = Some(val);
        record.kalman_rank = Some(c.kalman_rank);
        record.pbh_controllable = Some(c.pbh_controllable);
        if let Some(lv) = &self.long_validator {
            record.long = Some(lv.score(&self.config, self.trainee.tensors())?);
        }
        self.latest_val = Some(val);
        self.latest_long = record.long.clone();
        let done = record.step;
        tracing::debug!(step = done, val, rank = c.kalman_rank, long = ?record.long, "validation");
        let watched = match (t.plateau.metric, &record.long) {
            (PlateauMetric::LongLatent, Some(long)) => long.mean_latent_mae(),
            (PlateauMetric::LongObject, Some(long)) => long.object_miss(),
            _ => val,
        };
        match self.plateau.observe(watched, &t.plateau) {
            Verdict::Decayed => tracing::info!(
                step = done,
                val,
                lr = t.learning_rate * self.plateau.scale,
                "validation plateau: learning rate cut"
            ),
            Verdict::Converged => {
                tracing::info!(
                    step = done,
                    val,
                    "validation plateau at the lowest rate: converged"
                );
                self.converged = true;
            }
            Verdict::Improved | Verdict::Stale => {}
        }
        Ok(())
    }

    /// Appends `record` to metrics.jsonl and, after a validation, redraws the curves.
    pub fn log(&mut self, record: &StepMetrics) -> Result<()> {
        let metrics_path = self.out.join(METRICS_FILE);
        writeln!(
            self.metrics,
            "{}",
            serde_json::to_string(record).expect("serialisable")
        )
        .map_err(io_err(&metrics_path))?;
        self.history.push(record.clone());
        if record.val_loss.is_some() {
            let path = self.out.join(CURVES_FILE);
            if let Err(error) = curves::draw(&path, &[(&self.config.name, &self.history)]) {
                // A picture is not worth stopping a run for.
                tracing::warn!(path = %path.display(), %error, "could not draw the training curves");
            }
        }
        Ok(())
    }

    /// The progress bar's line after `record`: the step's losses, the last validation's, and the
    /// last long validation's object share at its longest horizon.
    pub fn progress_message(&self, record: &StepMetrics) -> String {
        let long = self.latest_long.as_ref().map_or(String::new(), |l| {
            match (l.steps.last(), l.within_3px.last()) {
                (Some(k), Some(share)) => format!(" within 3 px @{k} {share:.2}"),
                _ => String::new(),
            }
        });
        format!(
            "lin {:.2e} rec {:.2e} (mean frame {:.2e}) pred {:.2e} val {} rank {}{long}",
            record.linear,
            record.recon,
            record.mean_frame_mse,
            record.pred,
            self.latest_val.map_or("-".into(), |v| format!("{v:.2e}")),
            record
                .kalman_rank
                .map_or("-".into(), |r| format!("{r}/{}", self.config.model.latent)),
        )
    }

    /// Writes the optimiser state, then the checkpoint, then deletes older optimiser files: whichever
    /// checkpoint a crash leaves has its optimiser state beside it.
    pub fn save(&mut self) -> Result<()> {
        let step = self.adam.step;
        let wall_seconds = self.wall_seconds();
        let p = &mut self.provenance;
        p.steps = step;
        p.converged = self.converged;
        p.val_loss = self.latest_val.or(p.val_loss);
        p.created_unix = unix_now();
        p.wall_seconds = wall_seconds;
        let optim_path = self.out.join(optimizer_file(step));
        let mut state = self.adam.state();
        let mut tensors = self.trainee.tensors();
        if let Some(average) = &self.average {
            for (name, t) in &tensors {
                state.insert(format!("{RAW_WEIGHT_PREFIX}{name}"), t.clone());
            }
            average.overlay(&mut tensors);
        }
        let bytes = checkpoint::encode_tensors(
            &state,
            OPTIMIZER_FORMAT,
            &serde_json::json!({ "step": step, "plateau": self.plateau }),
        )?;
        crate::fsio::atomic_write(&optim_path, &bytes).map_err(io_err(&optim_path))?;
        Checkpoint {
            config: self.config.clone(),
            provenance: self.provenance.clone(),
            tensors,
            // The read-out the run asks for: a resumed run asks for the same one.
            readout: self.readout_term.as_ref().map(|t| t.readout().clone()),
            task: None,
        }
        .save(&self.checkpoint_path())?;
        remove_stale_optimizer_files(&self.out, step);
        Ok(())
    }

    fn wall_seconds(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }
}

/// The config the run trains with: a resumed run's own (checked against the data it was trained
/// on), or the options' config with the data's environment, frame period and preprocessing; both
/// with the schedule changes applied, validated.
fn effective_config(
    opts: &TrainOptions,
    resumed: Option<&Checkpoint>,
    train_data: &Dataset,
) -> Result<Config> {
    let mut config = match resumed {
        Some(ckpt) => {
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
            ckpt.config.clone()
        }
        None => {
            let mut config = opts.config.clone();
            // The data decide what the model's frames mean.
            config.model.system = Some(train_data.meta.system.clone());
            config.model.dt = train_data.meta.dt;
            config.model.preprocess = Some(train_data.meta.preprocess);
            // The data decide how many controls there are; 0 asks for an unforced model.
            if config.model.controls != 0 {
                config.model.controls = train_data.meta.control_dim;
            }
            config
        }
    };
    opts.schedule.apply(&mut config);
    config.validate().map_err(Error::Config)?;
    Ok(config)
}

/// The read-out a run with `train.readout_weight` asks for: the resumed run's own, or the
/// `--init-from` checkpoint's.
fn readout_to_ask_for(
    resumed: Option<&Checkpoint>,
    init_from: Option<&Path>,
) -> Result<crate::analysis::Readout> {
    let (readout, from) = match (resumed, init_from) {
        (Some(ckpt), _) => (ckpt.readout.clone(), "the resumed checkpoint".to_string()),
        (None, Some(init)) => {
            let ckpt = Checkpoint::load(init, &Device::Cpu)?;
            (ckpt.readout, init.display().to_string())
        }
        (None, None) => {
            return Err(Error::Config(
                "train.readout_weight asks for the read-out of the --init-from checkpoint; give                  --init-from"
                    .into(),
            ))
        }
    };
    readout.ok_or_else(|| {
        Error::Config(format!(
            "train.readout_weight: {from} has no read-out to ask for; fit one with `cknet readout              --model CKPT --data DIR`"
        ))
    })
}

fn open_append(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(io_err(path))
}

/// The RNG of step `step`: batches and noise depend only on (seed, step), so a resumed run draws what an
/// uninterrupted one would.
fn step_rng(seed: u64, step: usize) -> StdRng {
    StdRng::seed_from_u64(seed ^ (step as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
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
