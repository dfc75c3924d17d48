//! `cknet eval`: multi-step prediction error of a checkpoint on a dataset split, against baselines.
//!
//! From each start, the model encodes `c` true frames and rolls out `h` steps with the recorded
//! controls. Per step it measures the latent MAE (against the encoding of the true frames), the image MAE
//! of the decoded frame, and two object-aware errors, because a few dark pixels on a white frame make
//! the mean frame score well on pixel MAE: the true state recovered from the latent by a linear probe
//! fitted on the train split, and the distance between the dark-pixel centroids of predicted and true
//! frames, scored three ways: its mean where both objects are found (`centroid_error_px`), the share of
//! windows with the predicted object within 3 px and 1 px (`within_3px`, `within_1px`; a vanished
//! object is a miss, so a baseline that loses the object cannot look good), and the median distance
//! with a vanished object infinitely far (`centroid_distance_px`). Baselines on the same windows:
//! hold-last-frame, the train split's mean frame, and DMDc on PCA-projected pixels.

pub mod ablate;
pub mod baselines;
pub mod filter;
pub mod metrics;
pub mod report;

use crate::analysis::Readout;
use crate::data::{Dataset, Split};
use crate::infer::Inference;
use anyhow::{anyhow, bail, Result};
use baselines::Fitted;
use metrics::{mae, object_metrics, Accumulator, Curve};
use report::{strip_stride, write_outputs};
pub use report::{summary_table, ModelFacts, Report, SUMMARY_STEPS};
use std::collections::BTreeMap;
use std::path::PathBuf;

pub use crate::analysis::object::{centroid, DARK};

pub struct EvalOptions {
    pub model: PathBuf,
    pub data: PathBuf,
    pub split: Split,
    pub horizon: usize,
    pub episodes: usize,
    /// Frames between consecutive starts within an episode.
    pub start_every: usize,
    pub pca_rank: usize,
    pub out: PathBuf,
    pub progress: bool,
    /// The arithmetic of the model's encodes and decodes (`auto`'s choice is checked against this
    /// model: [`Resolved::apply`]).
    ///
    /// [`Resolved::apply`]: crate::model::precision::Resolved::apply
    pub precision: crate::model::precision::Resolved,
    /// Re-encode the model's rollouts every this many steps (0: the plain linear rollout), as a
    /// Predict with `reencode_every` does ([`Inference::predict_reencoded`]).
    pub reencode_every: usize,
}

/// Everything evaluation reads from the model side, with the frames of one split.
struct Evaluator<'a> {
    model: &'a Inference,
    data: &'a Dataset,
    /// The model's rollouts re-encode every this many steps (0: never).
    reencode_every: usize,
}

impl Evaluator<'_> {
    /// Stacked states starting at frames `t..t+count` of episode `e`: `[count, c, H, W]` values.
    fn states(&self, e: usize, t: usize, count: usize) -> Vec<f32> {
        let stack = self.model.config.model.stack;
        let mut v = Vec::with_capacity(count * self.model.state_len());
        for i in 0..count {
            for j in 0..stack {
                v.extend(
                    self.data
                        .frame(e, t + i + j)
                        .iter()
                        .map(|&p| p as f32 / 255.0),
                );
            }
        }
        v
    }

    fn encode(&self, states: &[f32]) -> Result<Vec<f32>> {
        Ok(self.model.encode(states)?.mean)
    }

    /// Decodes `[N, L]` and keeps the newest channel: `[N, H·W]` flattened.
    fn decode_newest(&self, z: &[f32]) -> Result<Vec<f32>> {
        let frames = self.model.decode(z, &|| false)?;
        let per_frame = self.model.frame_len();
        let hw = per_frame / self.model.config.model.out_channels;
        Ok(frames
            .chunks_exact(per_frame)
            .flat_map(|f| &f[per_frame - hw..])
            .copied()
            .collect())
    }
}

/// How [`fit_readout`] fits: on which latents, with which terms.
#[derive(Debug, Clone, Copy)]
pub struct ReadoutOptions {
    /// Also fit on the latents predicted 1..=K steps ahead (0: encodings only).
    pub rollout_steps: usize,
    pub terms: crate::analysis::readout::Terms,
    /// Divide each output's least-squares shrinkage out ([`Readout::calibrate`]).
    pub calibrate: bool,
}

impl Default for ReadoutOptions {
    fn default() -> Self {
        Self {
            rollout_steps: 0,
            terms: crate::analysis::readout::Terms::Linear,
            calibrate: false,
        }
    }
}

/// Samples of the probe: every 7th state of the split, at most this many.
const READOUT_SAMPLES: usize = 4000;

/// Fits the task read-out `y = C z + d` of `model` on a dataset split: the encodings of every 7th
/// state (at most 4 000) against the true simulator state at the state's newest frame. With
/// `rollout_steps` K > 0 it also fits on the latents the model predicts 1..=K steps ahead of each
/// of those states along the recorded controls, against the state at that step (only starts with K
/// recorded steps after them count). A planner reads its goal off predicted latents, and those leave
/// the encoder's manifold in directions the decoder ignores: a read-out fitted on encodings alone can
/// be far off there while the decoded frames are right.
pub fn fit_readout(
    model: &Inference,
    data: &Dataset,
    outputs: &[crate::analysis::readout::Output],
    options: ReadoutOptions,
) -> Result<Readout> {
    let (c, l, n) = (model.config.model.stack, model.latent(), model.controls());
    let k = options.rollout_steps;
    let ev = Evaluator {
        model,
        data,
        reencode_every: 0,
    };
    let samples: Vec<(usize, usize)> = (0..data.episodes())
        .flat_map(|e| {
            (0..data.episode_len(e).saturating_sub(c - 1 + k))
                .step_by(7)
                .map(move |t| (e, t))
        })
        .take(READOUT_SAMPLES)
        .collect();
    if samples.is_empty() {
        bail!(
            "no episode of {} has c + {k} = {} frames to fit a read-out on",
            data.path.display(),
            c + k
        );
    }
    // Rows are (start, step): the encoding at step 0, the rollout's latent after it.
    let mut z_rows = Vec::with_capacity(samples.len() * (k + 1) * l);
    for chunk in samples.chunks(256) {
        let mut states = Vec::new();
        for &(e, t) in chunk {
            states.extend(ev.states(e, t, 1));
        }
        let z0 = ev.encode(&states)?;
        if k == 0 {
            z_rows.extend(z0);
            continue;
        }
        let controls: Vec<f32> = chunk
            .iter()
            .flat_map(|&(e, t)| (0..k).flat_map(move |i| data.control(e, t + c - 1 + i)))
            .copied()
            .collect();
        debug_assert_eq!(controls.len(), chunk.len() * k * n);
        z_rows.extend(model.rollout(&z0, &controls, k)?);
    }
    let rows: Vec<(usize, usize, usize)> = samples
        .iter()
        .flat_map(|&(e, t)| (0..=k).map(move |i| (e, t, i)))
        .collect();
    let targets: Vec<f64> = rows
        .iter()
        .flat_map(|&(e, t, i)| {
            let state = data.state(e, t + c - 1 + i);
            outputs.iter().map(move |o| o.expr.eval(state))
        })
        .collect();
    if let Some(j) = targets.iter().position(|v| !v.is_finite()) {
        let (e, t, i) = rows[j / outputs.len()];
        bail!(
            "output '{}' is not finite on episode {e}, frame {} of {}",
            outputs[j % outputs.len()].name,
            t + c - 1 + i,
            data.path.display()
        );
    }
    let source = format!("{} {}", data.meta.dataset_id, data.meta.split.name());
    let mut fit = Readout::fit(
        &z_rows,
        l,
        &targets,
        outputs.iter().map(|o| o.name.clone()).collect(),
        crate::analysis::readout::DEFAULT_RIDGE,
        if k == 0 {
            source
        } else {
            format!("{source}, encodings and rollouts of 1..={k} steps")
        },
        options.terms,
    )?;
    if options.calibrate {
        fit.calibrate(&z_rows, &targets)?;
    }
    if outputs.iter().any(|o| o.expr.to_string() != o.name) {
        fit.formulas = outputs.iter().map(|o| o.expr.to_string()).collect();
    }
    Ok(fit)
}

pub fn evaluate(opts: &EvalOptions) -> Result<Report> {
    let mut model = Inference::load(&opts.model)?;
    let settled = opts.precision.apply(&mut model.net)?;
    if settled != opts.precision {
        tracing::info!(precision = %settled.precision, "{}", settled.reason);
    }
    let cfg = &model.config.model;
    let test = Dataset::open_split(&opts.data, opts.split)?;
    let train = Dataset::open_split(&opts.data, Split::Train)?;
    test.check_fits(cfg)?;
    train.check_fits(cfg)?;
    if opts.horizon == 0 {
        bail!("--horizon must be at least 1");
    }
    // Windows first, so an impossible request fails before the slow fitting.
    let windows = test_windows(&test, opts, cfg.stack)?;
    model
        .reencoded_steps(opts.horizon, opts.reencode_every)
        .map_err(|e| anyhow!("--reencode-every {e}"))?;

    let bar = crate::progress::bar(windows.len() as u64 + 2, "stages", opts.progress);
    bar.set_message("fitting the linear probe on train encodings");
    // A dataset without recorded states has no probe: the state errors are left out.
    let columns = &train.meta.system.states;
    let probe = if columns.is_empty() {
        None
    } else {
        Some(fit_readout(
            &model,
            &train,
            &crate::analysis::readout::Output::columns(columns),
            ReadoutOptions::default(),
        )?)
    };
    bar.inc(1);
    bar.set_message("mean frame, PCA + DMDc on train frames");
    let baselines = Fitted::fit(&train, cfg.stack, opts.pca_rank);
    bar.inc(1);

    let ev = Evaluator {
        model: &model,
        data: &test,
        reencode_every: opts.reencode_every,
    };
    let mut scores = Scores::default();
    let mut strip_rows = None;
    bar.set_message("rolling out test windows");
    for &(e, t) in &windows {
        let window = ev.window(e, t, opts.horizon, &baselines)?;
        window.score(&ev, probe.as_ref(), &baselines, &mut scores);
        strip_rows.get_or_insert_with(|| window.strip_rows(&ev));
        bar.inc(1);
    }
    bar.finish_and_clear();

    let (h, w) = test.frame_size();
    let report = Report {
        model: model.config.name.clone(),
        checkpoint: opts.model.display().to_string(),
        dataset_id: test.meta.dataset_id.clone(),
        split: opts.split,
        horizon: opts.horizon,
        reencode_every: opts.reencode_every,
        windows: windows.len(),
        episodes: test.episodes().min(opts.episodes),
        state_names: test.meta.system.states.clone(),
        probe_r2: probe.as_ref().map_or_else(Vec::new, |p| p.r2.clone()),
        pca_rank: baselines.pca_rank(),
        facts: ModelFacts::of(&model, &opts.model),
        metrics: scores.curves(opts.horizon),
    };
    write_outputs(&report, &opts.out, strip_rows.unwrap_or_default(), h, w)?;
    Ok(report)
}

/// The test windows: starts every `start_every` frames of the first `episodes` episodes, each with
/// room for `stack + horizon` frames.
fn test_windows(test: &Dataset, opts: &EvalOptions, stack: usize) -> Result<Vec<(usize, usize)>> {
    let horizon = opts.horizon;
    let windows: Vec<(usize, usize)> = (0..test.episodes().min(opts.episodes))
        .flat_map(|e| {
            let len = test.episode_len(e);
            (0..len)
                .step_by(opts.start_every.max(1))
                .take_while(move |&t| t + stack + horizon <= len)
                .map(move |t| (e, t))
        })
        .collect();
    if windows.is_empty() {
        bail!(
            "no {} episode is long enough for c + horizon = {} frames; lower --horizon",
            opts.split.name(),
            stack + horizon
        );
    }
    Ok(windows)
}

/// Every window's value of every (metric, model) pair at each step.
#[derive(Default)]
struct Scores(BTreeMap<(String, String), Accumulator>);

impl Scores {
    fn record(&mut self, metric: &str, model: &str, step: usize, v: f64) {
        self.0
            .entry((metric.to_string(), model.to_string()))
            .or_default()
            .add(step, v);
    }

    /// metric → model → curve over steps 1..=`horizon`.
    fn curves(&self, horizon: usize) -> BTreeMap<String, BTreeMap<String, Curve>> {
        let mut metrics: BTreeMap<String, BTreeMap<String, Curve>> = BTreeMap::new();
        for ((metric, model), a) in &self.0 {
            metrics
                .entry(metric.clone())
                .or_default()
                .insert(model.clone(), a.curve(horizon));
        }
        metrics
    }
}

/// One test window rolled out by the model and by DMDc: the true latents of its states, the model's
/// predicted latents and newest frames, DMDc's frames.
struct Window {
    e: usize,
    /// The frame the window's first stack starts at.
    t: usize,
    horizon: usize,
    z_true: Vec<f32>,
    z_pred: Vec<f32>,
    decoded: Vec<f32>,
    dmdc: Vec<Vec<f32>>,
}

impl Evaluator<'_> {
    fn window(&self, e: usize, t: usize, horizon: usize, baselines: &Fitted) -> Result<Window> {
        let (l, c) = (self.model.latent(), self.model.config.model.stack);
        let z_true = self.encode(&self.states(e, t, horizon + 1))?;
        let controls: Vec<f32> = if self.model.config.model.controls > 0 {
            (0..horizon)
                .flat_map(|i| self.data.control(e, t + c - 1 + i).to_vec())
                .collect()
        } else {
            Vec::new()
        };
        let (z_pred, _) = self.model.predict_reencoded(
            &z_true[..l],
            &controls,
            (1, horizon),
            self.reencode_every,
            &|| false,
        )?;
        let decoded = self.decode_newest(&z_pred[l..])?;
        Ok(Window {
            e,
            t,
            horizon,
            dmdc: baselines.dmdc_frames(self.data, e, t, horizon),
            z_true,
            z_pred,
            decoded,
        })
    }

    /// Frame index of the window's newest observed frame plus `i` steps.
    fn newest(&self, w: &Window, i: usize) -> usize {
        w.t + self.model.config.model.stack - 1 + i
    }
}

impl Window {
    /// Scores every step of the window for the model and each baseline.
    fn score(
        &self,
        ev: &Evaluator,
        probe: Option<&Readout>,
        baselines: &Fitted,
        scores: &mut Scores,
    ) {
        let data = ev.data;
        let l = ev.model.latent();
        let (_, w) = data.frame_size();
        let hw = self.decoded.len() / self.horizon;
        let names = &data.meta.system.states;
        let last_seen = data.frame_unit(self.e, ev.newest(self, 0));
        let z0 = &self.z_true[..l];
        for i in 1..=self.horizon {
            let step = i - 1;
            let truth = data.frame_unit(self.e, ev.newest(self, i));
            let true_state = data.state(self.e, ev.newest(self, i));
            let candidates: [(&str, &[f32]); 4] = [
                ("cknet", &self.decoded[step * hw..i * hw]),
                ("hold-last", &last_seen),
                ("mean-frame", &baselines.mean_frame),
                ("dmdc", &self.dmdc[step]),
            ];
            let true_centroid = centroid(&truth, w);
            for (name, frame) in candidates {
                scores.record("image_mae", name, step, mae(frame, &truth));
                object_metrics(centroid(frame, w), true_centroid, |metric, v| {
                    scores.record(metric, name, step, v)
                });
            }
            let zp = &self.z_pred[i * l..(i + 1) * l];
            let zt = &self.z_true[i * l..(i + 1) * l];
            scores.record("latent_mae", "cknet", step, mae(zp, zt));
            scores.record("latent_mae", "hold-last", step, mae(z0, zt));
            for (name, z) in [("cknet", zp), ("hold-last", z0)] {
                let Some(probe) = probe else { break };
                for (j, v) in probe.apply(z).iter().enumerate() {
                    let metric = format!("state_error_{}", names[j]);
                    scores.record(&metric, name, step, (v - true_state[j]).abs());
                }
            }
        }
    }

    /// The strip's rows: true frames, the model's and DMDc's, every [`strip_stride`] steps.
    fn strip_rows(&self, ev: &Evaluator) -> Vec<Vec<Vec<f32>>> {
        let hw = self.decoded.len() / self.horizon;
        let stride = strip_stride(self.horizon);
        let picks: Vec<usize> = (stride..=self.horizon).step_by(stride).collect();
        let row = |f: &dyn Fn(usize) -> Vec<f32>| picks.iter().map(|&i| f(i)).collect::<Vec<_>>();
        vec![
            row(&|i| ev.data.frame_unit(self.e, ev.newest(self, i))),
            row(&|i| self.decoded[(i - 1) * hw..i * hw].to_vec()),
            row(&|i| self.dmdc[i - 1].clone()),
        ]
    }
}
