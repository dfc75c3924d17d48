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

use crate::analysis::{Readout, SystemFacts};
use crate::data::{Dataset, Split};
use crate::infer::Inference;
use crate::plot;
use anyhow::{bail, Context, Result};
use baselines::{Dmdc, Pca};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Steps at which the summary table reports.
pub const SUMMARY_STEPS: [usize; 4] = [10, 30, 60, 120];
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
}

/// Per-step mean, standard deviation and median over windows.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Infinite values (a vanished object's distance) sort last; JSON writes ±∞ as null.
    pub median: Vec<f64>,
    /// Windows that contributed at each step (centroids can be missing).
    pub count: Vec<usize>,
}

/// Every window's value at each step.
#[derive(Default, Clone)]
struct Accumulator {
    values: Vec<Vec<f64>>,
}

impl Accumulator {
    fn add(&mut self, step: usize, v: f64) {
        if self.values.len() <= step {
            self.values.resize(step + 1, Vec::new());
        }
        self.values[step].push(v);
    }

    fn curve(&self, steps: usize) -> Curve {
        let mut c = Curve {
            mean: vec![f64::NAN; steps],
            std: vec![f64::NAN; steps],
            median: vec![f64::NAN; steps],
            count: vec![0; steps],
        };
        for (s, values) in self.values.iter().enumerate().take(steps) {
            let n = values.len();
            if n == 0 {
                continue;
            }
            let m = values.iter().sum::<f64>() / n as f64;
            c.mean[s] = m;
            c.std[s] = (values.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / n as f64).sqrt();
            let mut sorted = values.clone();
            sorted.sort_by(f64::total_cmp);
            c.median[s] = if n % 2 == 1 || sorted[n / 2].is_infinite() {
                sorted[n / 2]
            } else {
                (sorted[n / 2 - 1] + sorted[n / 2]) / 2.0
            };
            c.count[s] = n;
        }
        c
    }
}

/// The share-of-windows thresholds of the object metric, in pixels.
pub const WITHIN_PX: [f64; 2] = [3.0, 1.0];

/// Records the object metrics of one predicted frame against the true object position: the error
/// where both are found, the distance with a vanished object counted as infinitely far, and whether
/// it lies within each of [`WITHIN_PX`] (a vanished object is a miss). Frames without a true object
/// score nothing.
fn object_metrics(
    predicted: Option<(f64, f64)>,
    truth: Option<(f64, f64)>,
    mut record: impl FnMut(&str, f64),
) {
    let Some(b) = truth else {
        return;
    };
    let distance = match predicted {
        Some(a) => {
            let d = (a.0 - b.0).hypot(a.1 - b.1);
            record("centroid_error_px", d);
            d
        }
        None => f64::INFINITY,
    };
    record("centroid_missing", f64::from(predicted.is_none()));
    record("centroid_distance_px", distance);
    for px in WITHIN_PX {
        record(&format!("within_{px}px"), f64::from(distance <= px));
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub checkpoint: String,
    pub dataset_id: String,
    pub split: Split,
    pub horizon: usize,
    pub windows: usize,
    pub episodes: usize,
    pub state_names: Vec<String>,
    /// Train-split R² of the linear probe, per state component.
    pub probe_r2: Vec<f64>,
    pub pca_rank: usize,
    pub facts: ModelFacts,
    /// metric → model → curve over steps 1..=h.
    pub metrics: BTreeMap<String, BTreeMap<String, Curve>>,
}

/// What a model card states besides the errors: the model's config, how it was trained, and its
/// learned linear system.
#[derive(Debug, Clone, Serialize)]
pub struct ModelFacts {
    pub config: crate::config::Config,
    pub parameters: usize,
    pub file_bytes: u64,
    pub provenance: crate::checkpoint::Provenance,
    /// The eigenvalues (by decreasing magnitude) and the Kalman rank and PBH test at the config's
    /// `rank_tolerance`.
    #[serde(flatten)]
    pub system: SystemFacts,
}

impl ModelFacts {
    fn of(model: &Inference, path: &Path) -> Self {
        Self {
            config: model.config.clone(),
            parameters: model.parameters,
            file_bytes: std::fs::metadata(path).map(|m| m.len()).unwrap_or(0),
            provenance: model.provenance.clone(),
            system: model.facts.clone(),
        }
    }

    /// The card's fact table in markdown.
    fn markdown(&self) -> String {
        let m = &self.config.model;
        let (p, t) = (&self.provenance, &self.config.train);
        let c = &self.system.controllability;
        let join = |v: &[usize]| {
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join("-")
        };
        let modes = c.pbh.iter().filter(|m| m.controllable).count();
        let slowest: Vec<String> = self
            .system
            .eigenvalues
            .iter()
            .take(4)
            .map(|e| {
                format!(
                    "{:.4}{:+.4}i (modulus {:.4}, ln λ/dt = {:.3}{:+.3}i s⁻¹)",
                    e.re, e.im, e.magnitude, e.continuous_re, e.continuous_im
                )
            })
            .collect();
        let mut md = String::from(
            "## model

| | |
|---|---|
",
        );
        let _ = writeln!(
            md,
            "| config | `{}`: {}×{} input, c = {}, c' = {}, L = {}, n = {}, {} encoder, latent activation {}, convs {} (k4 s2 p1), MLP {} hidden, mirrored decoder |",
            self.config.name,
            m.height,
            m.width,
            m.stack,
            m.out_channels,
            m.latent,
            m.controls,
            format!("{:?}", m.encoder).to_lowercase(),
            format!("{:?}", m.latent_activation).to_lowercase(),
            join(&m.conv_channels),
            join(&m.mlp_hidden),
        );
        let _ = writeln!(
            md,
            "| size | {} parameters, {:.1} MB |",
            self.parameters,
            self.file_bytes as f64 / 1e6
        );
        let _ = writeln!(
            md,
            "| training | {} steps of p = {}, p_l = {}, p_p = {}, {:.2} h of training wall time, val loss {}, data `{}`, seed {}{} |",
            p.steps,
            t.recon_steps,
            t.linear_steps,
            t.pred_steps,
            p.wall_seconds / 3600.0,
            p.val_loss.map_or("-".into(), |v| format!("{v:.3e}")),
            p.dataset_id.as_deref().unwrap_or("-"),
            t.seed,
            p.init_from
                .as_deref()
                .map_or(String::new(), |f| format!("; started from {f}")),
        );
        let _ = writeln!(
            md,
            "| converged | {} |",
            if p.converged {
                format!(
                    "yes: the validation loss plateaued ({} validations without a {} % gain) at the lowest allowed learning rate",
                    t.plateau.patience,
                    t.plateau.min_improvement * 100.0
                )
            } else {
                "no: stopped at its step budget or by hand, not by the validation-plateau rule (`train.plateau`)"
                    .into()
            }
        );
        let _ = writeln!(
            md,
            "| Kalman rank(S) | {} / {} at relative tolerance {:e}; cond(S) {} |",
            c.kalman_rank,
            c.dim,
            c.tolerance,
            if c.condition_number.is_finite() {
                format!("{:.3e}", c.condition_number)
            } else {
                "∞ (smallest singular value 0 in f64)".into()
            }
        );
        let _ = writeln!(
            md,
            "| PBH test | {} ({modes} of {} modes controllable) |",
            if c.pbh_controllable {
                "controllable"
            } else {
                "not controllable"
            },
            c.pbh.len()
        );
        let _ = writeln!(
            md,
            "| slowest modes | {} |
",
            slowest.join("; ")
        );
        md
    }
}

fn mae(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / a.len() as f64
}

/// Everything evaluation reads from the model side, with the frames of one split.
struct Evaluator<'a> {
    model: &'a Inference,
    data: &'a Dataset,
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

/// Samples of the probe: every 7th state of the split, at most this many.
const READOUT_SAMPLES: usize = 4000;

/// Fits the task read-out `y = C z + d` of `model` on a dataset split: the encodings of every 7th
/// state (at most 4 000) against the true simulator state at the state's newest frame.
pub fn fit_readout(model: &Inference, data: &Dataset) -> Result<Readout> {
    let (c, l) = (model.config.model.stack, model.latent());
    let ev = Evaluator { model, data };
    let samples: Vec<(usize, usize)> = (0..data.episodes())
        .flat_map(|e| {
            (0..data.episode_len(e).saturating_sub(c - 1))
                .step_by(7)
                .map(move |t| (e, t))
        })
        .take(READOUT_SAMPLES)
        .collect();
    let mut z_rows = Vec::with_capacity(samples.len() * l);
    for chunk in samples.chunks(256) {
        let mut states = Vec::new();
        for &(e, t) in chunk {
            states.extend(ev.states(e, t, 1));
        }
        z_rows.extend(ev.encode(&states)?);
    }
    let targets: Vec<f64> = samples
        .iter()
        .flat_map(|&(e, t)| data.state(e, t + c - 1).to_vec())
        .collect();
    Ok(Readout::fit(
        &z_rows,
        l,
        &targets,
        data.meta
            .env
            .state_names()
            .iter()
            .map(|s| s.to_string())
            .collect(),
        crate::analysis::readout::DEFAULT_RIDGE,
        format!("{} {}", data.meta.dataset_id, data.meta.split.name()),
    )?)
}

pub fn evaluate(opts: &EvalOptions) -> Result<Report> {
    let model = Inference::load(&opts.model)?;
    let cfg = &model.config.model;
    let test = Dataset::open_split(&opts.data, opts.split)?;
    let train = Dataset::open_split(&opts.data, Split::Train)?;
    test.check_fits(cfg)?;
    train.check_fits(cfg)?;
    let (h, w) = test.frame_size();
    if opts.horizon == 0 {
        bail!("--horizon must be at least 1");
    }
    let (l, c, n) = (cfg.latent, cfg.stack, test.meta.control_dim);
    let horizon = opts.horizon;
    let hw = h * w;
    let ev = Evaluator {
        model: &model,
        data: &test,
    };

    // Windows first, so an impossible request fails before the slow fitting.
    let windows: Vec<(usize, usize)> = (0..test.episodes().min(opts.episodes))
        .flat_map(|e| {
            let len = test.episode_len(e);
            (0..len)
                .step_by(opts.start_every.max(1))
                .take_while(move |&t| t + c + horizon <= len)
                .map(move |t| (e, t))
        })
        .collect();
    if windows.is_empty() {
        bail!(
            "no {} episode is long enough for c + horizon = {} frames; lower --horizon",
            opts.split.name(),
            c + horizon
        );
    }

    // Fits on the train split: the probe, the mean frame, PCA + DMDc.
    let bar = crate::progress::bar(windows.len() as u64 + 3, "stages", opts.progress);
    bar.set_message("fitting the linear probe on train encodings");
    let names = test.meta.env.state_names();
    let probe = fit_readout(&model, &train)?;
    let probe_r2 = probe.r2.clone();
    let probe_state = |z: &[f32]| probe.apply(z);
    bar.inc(1);

    bar.set_message("mean frame");
    let mut mean_frame = vec![0f64; hw];
    let mut frames_seen = 0usize;
    for e in 0..train.episodes() {
        for t in 0..train.episode_len(e) {
            for (m, &p) in mean_frame.iter_mut().zip(train.frame(e, t)) {
                *m += p as f64 / 255.0;
            }
            frames_seen += 1;
        }
    }
    let mean_frame: Vec<f32> = mean_frame
        .iter()
        .map(|v| (v / frames_seen as f64) as f32)
        .collect();
    bar.inc(1);

    bar.set_message("PCA + DMDc on train frames");
    let every: Vec<(usize, usize)> = (0..train.episodes())
        .flat_map(|e| (0..train.episode_len(e)).map(move |t| (e, t)))
        .collect();
    let pick = |count: usize| -> Vec<(usize, usize)> {
        let stride = (every.len() / count.max(1)).max(1);
        every.iter().copied().step_by(stride).take(count).collect()
    };
    let pca_frames: Vec<(usize, usize)> = pick(1000);
    let pca_matrix = DMatrix::from_fn(hw, pca_frames.len(), |i, j| {
        let (e, t) = pca_frames[j];
        train.frame(e, t)[i] as f64 / 255.0
    });
    let pca = Pca::fit(&pca_matrix, opts.pca_rank);
    let r = pca.rank();
    let frame_f32 = |d: &Dataset, e: usize, t: usize| -> Vec<f32> {
        d.frame(e, t).iter().map(|&p| p as f32 / 255.0).collect()
    };
    let stacked = |d: &Dataset, e: usize, t: usize| -> DVector<f64> {
        let mut v = DVector::zeros(c * r);
        for j in 0..c {
            v.rows_mut(j * r, r)
                .copy_from(&pca.project(&frame_f32(d, e, t + j)));
        }
        v
    };
    let transitions: Vec<(usize, usize)> = pick(4000)
        .into_iter()
        .filter(|&(e, t)| t + c < train.episode_len(e))
        .collect();
    let (mut xs, mut ys, mut us) = (Vec::new(), Vec::new(), Vec::new());
    for &(e, t) in &transitions {
        xs.push(stacked(&train, e, t));
        ys.push(stacked(&train, e, t + 1));
        us.push(DVector::from_iterator(
            n,
            train.control(e, t + c - 1).iter().map(|&v| v as f64),
        ));
    }
    let dmdc = Dmdc::fit(
        &DMatrix::from_columns(&xs),
        &DMatrix::from_columns(&ys),
        &DMatrix::from_columns(&us),
    );
    bar.inc(1);

    // The windows.
    let mut acc: BTreeMap<(String, String), Accumulator> = BTreeMap::new();
    let mut record = |metric: &str, model: &str, step: usize, v: f64| {
        acc.entry((metric.to_string(), model.to_string()))
            .or_default()
            .add(step, v);
    };
    let mut strip_rows: Option<Vec<Vec<Vec<f32>>>> = None;
    bar.set_message("rolling out test windows");
    for &(e, t) in &windows {
        let states = ev.states(e, t, horizon + 1);
        let z_true = ev.encode(&states)?;
        let z0 = &z_true[..l];
        let controls: Vec<f32> = (0..horizon)
            .flat_map(|i| test.control(e, t + c - 1 + i).to_vec())
            .collect();
        let z_pred = model.predict(
            z0,
            if cfg.controls > 0 { &controls } else { &[] },
            1,
            horizon,
        )?;
        let decoded = ev.decode_newest(&z_pred[l..])?;
        let last_seen = frame_f32(&test, e, t + c - 1);
        let mut s = stacked(&test, e, t);
        let mut dmdc_frames = Vec::with_capacity(horizon);
        for i in 0..horizon {
            let u =
                DVector::from_iterator(n, test.control(e, t + c - 1 + i).iter().map(|&v| v as f64));
            s = dmdc.step(&s, &u);
            dmdc_frames.push(pca.reconstruct(&s.rows((c - 1) * r, r).into_owned()));
        }
        for i in 1..=horizon {
            let step = i - 1;
            let truth = frame_f32(&test, e, t + c - 1 + i);
            let true_state = test.state(e, t + c - 1 + i);
            let pred = &decoded[step * hw..i * hw];
            let candidates: [(&str, &[f32]); 4] = [
                ("cknet", pred),
                ("hold-last", &last_seen),
                ("mean-frame", &mean_frame),
                ("dmdc", &dmdc_frames[step]),
            ];
            let true_centroid = centroid(&truth, w);
            for (name, frame) in candidates {
                record("image_mae", name, step, mae(frame, &truth));
                object_metrics(centroid(frame, w), true_centroid, |metric, v| {
                    record(metric, name, step, v)
                });
            }
            let zp = &z_pred[i * l..(i + 1) * l];
            let zt = &z_true[i * l..(i + 1) * l];
            record("latent_mae", "cknet", step, mae(zp, zt));
            record("latent_mae", "hold-last", step, mae(z0, zt));
            for (name, z) in [("cknet", zp), ("hold-last", z0)] {
                for (j, v) in probe_state(z).iter().enumerate() {
                    record(
                        &format!("state_error_{}", names[j]),
                        name,
                        step,
                        (v - true_state[j]).abs(),
                    );
                }
            }
        }
        if strip_rows.is_none() {
            let stride = strip_stride(horizon);
            let picks: Vec<usize> = (stride..=horizon).step_by(stride).collect();
            let row =
                |f: &dyn Fn(usize) -> Vec<f32>| picks.iter().map(|&i| f(i)).collect::<Vec<_>>();
            strip_rows = Some(vec![
                row(&|i| frame_f32(&test, e, t + c - 1 + i)),
                row(&|i| decoded[(i - 1) * hw..i * hw].to_vec()),
                row(&|i| dmdc_frames[i - 1].clone()),
            ]);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let mut metrics: BTreeMap<String, BTreeMap<String, Curve>> = BTreeMap::new();
    for ((metric, model), a) in &acc {
        metrics
            .entry(metric.clone())
            .or_default()
            .insert(model.clone(), a.curve(horizon));
    }
    let report = Report {
        model: model.config.name.clone(),
        checkpoint: opts.model.display().to_string(),
        dataset_id: test.meta.dataset_id.clone(),
        split: opts.split,
        horizon,
        windows: windows.len(),
        episodes: test.episodes().min(opts.episodes),
        state_names: names.iter().map(|s| s.to_string()).collect(),
        probe_r2,
        pca_rank: r,
        facts: ModelFacts::of(&model, &opts.model),
        metrics,
    };
    write_outputs(&report, &opts.out, strip_rows.unwrap_or_default(), h, w)?;
    let eig: Vec<(f64, f64)> = report
        .facts
        .system
        .eigenvalues
        .iter()
        .map(|e| (e.re, e.im))
        .collect();
    plot::eigenvalue_plot(
        &opts.out.join("eigenvalues.png"),
        &format!("Eigenvalues of A ({})", report.model),
        &eig,
    )
    .context("writing eigenvalues.png")?;
    Ok(report)
}

/// A markdown table of `rows` (name, per-step values) at [`SUMMARY_STEPS`] up to `horizon`.
pub fn summary_table(rows: &[(String, Vec<f64>)], horizon: usize) -> String {
    let steps: Vec<usize> = SUMMARY_STEPS
        .iter()
        .copied()
        .filter(|&s| s <= horizon)
        .collect();
    let mut md = format!(
        "| model | {} |\n|---|{}\n",
        steps
            .iter()
            .map(|s| format!("step {s}"))
            .collect::<Vec<_>>()
            .join(" | "),
        "---|".repeat(steps.len())
    );
    for (name, ys) in rows {
        let cells: Vec<String> = steps.iter().map(|&s| format!("{:.4}", ys[s - 1])).collect();
        let _ = writeln!(md, "| {name} | {} |", cells.join(" | "));
    }
    md
}

/// Strip columns every this many steps: 10 for the paper's 120-step horizon.
fn strip_stride(horizon: usize) -> usize {
    (horizon / 12).max(1)
}

fn write_outputs(
    report: &Report,
    out: &Path,
    strip_rows: Vec<Vec<Vec<f32>>>,
    h: usize,
    w: usize,
) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let write = |name: &str, bytes: &[u8]| {
        let path = out.join(name);
        crate::fsio::atomic_write(&path, bytes)
            .with_context(|| format!("writing {}", path.display()))
    };
    write(
        "report.json",
        serde_json::to_string_pretty(report)?.as_bytes(),
    )?;
    let mut csv = String::from("metric,model,step,mean,std,count\n");
    for (metric, models) in &report.metrics {
        for (model, curve) in models {
            for s in 0..curve.mean.len() {
                let _ = writeln!(
                    csv,
                    "{metric},{model},{},{},{},{}",
                    s + 1,
                    curve.mean[s],
                    curve.std[s],
                    curve.count[s]
                );
            }
        }
    }
    write("metrics.csv", csv.as_bytes())?;
    let plot = |metric: &str, file: &str, title: &str, y: &str| -> Result<()> {
        if let Some(models) = report.metrics.get(metric) {
            let series: Vec<(String, Vec<f64>)> = models
                .iter()
                .map(|(k, v)| (k.clone(), v.mean.clone()))
                .collect();
            plot::line_plot(&out.join(file), title, y, &series)
                .with_context(|| format!("plotting {file}"))?;
        }
        Ok(())
    };
    plot(
        "image_mae",
        "mae_image.png",
        "Decoded-frame MAE per prediction step",
        "pixel MAE",
    )?;
    plot(
        "latent_mae",
        "mae_latent.png",
        "Latent MAE per prediction step",
        "latent MAE",
    )?;
    plot(
        "centroid_error_px",
        "centroid_error.png",
        "Object centroid error (dark pixels)",
        "pixels",
    )?;
    plot(
        "within_3px",
        "within_3px.png",
        "Windows with the predicted object within 3 px (vanished = miss)",
        "share of windows",
    )?;
    for name in &report.state_names {
        let metric = format!("state_error_{name}");
        plot(
            &metric,
            &format!("{metric}.png"),
            &format!("Linear-probe error of {name}"),
            &format!("|{name} error|"),
        )?;
    }
    plot::strip(&out.join("strip.png"), &strip_rows, h, w, 2).context("writing strip.png")?;

    let mut md = format!(
        "# Evaluation of `{}`\n\nCheckpoint `{}`, dataset `{}` split `{}`: {} windows from {} episodes, horizon {}.\n\
Linear probe R² on train encodings: {}. DMDc rank {} per frame.\n\n",
        report.model,
        report.checkpoint,
        report.dataset_id,
        report.split.name(),
        report.windows,
        report.episodes,
        report.horizon,
        report
            .state_names
            .iter()
            .zip(&report.probe_r2)
            .map(|(n, r)| format!("{n} {r:.3}"))
            .collect::<Vec<_>>()
            .join(", "),
        report.pca_rank,
    );
    md.push_str(&report.facts.markdown());
    for (metric, models) in &report.metrics {
        // Distances with vanished objects at infinity only have a meaningful median.
        let median = metric == "centroid_distance_px";
        let rows: Vec<(String, Vec<f64>)> = models
            .iter()
            .map(|(k, c)| (k.clone(), if median { &c.median } else { &c.mean }.clone()))
            .collect();
        let _ = writeln!(
            md,
            "## {metric}{}\n\n{}",
            if median {
                " (median over windows; a vanished object counts as infinitely far)"
            } else {
                ""
            },
            summary_table(&rows, report.horizon)
        );
    }
    let stride = strip_stride(report.horizon);
    let _ = writeln!(
        md,
        "`strip.png`: rows are the true frames, CKNet's predictions and DMDc's, at steps {stride}, {}, ... of the first window.",
        2 * stride
    );
    write("summary.md", md.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scored(predicted: Option<(f64, f64)>, truth: Option<(f64, f64)>) -> BTreeMap<String, f64> {
        let mut out = BTreeMap::new();
        object_metrics(predicted, truth, |m, v| {
            out.insert(m.to_string(), v);
        });
        out
    }

    #[test]
    fn a_vanished_object_is_a_miss_and_infinitely_far() {
        let near = scored(Some((10.0, 10.0)), Some((10.0, 12.0)));
        assert_eq!(near["within_3px"], 1.0);
        assert_eq!(near["within_1px"], 0.0);
        assert_eq!(near["centroid_error_px"], 2.0);
        assert_eq!(near["centroid_missing"], 0.0);
        let gone = scored(None, Some((10.0, 12.0)));
        assert_eq!(gone["within_3px"], 0.0);
        assert_eq!(gone["centroid_distance_px"], f64::INFINITY);
        assert!(!gone.contains_key("centroid_error_px"));
        assert_eq!(gone["centroid_missing"], 1.0);
        assert!(scored(Some((1.0, 1.0)), None).is_empty());
    }

    #[test]
    fn medians_put_infinities_last() {
        let mut acc = Accumulator::default();
        for v in [1.0, f64::INFINITY, 3.0] {
            acc.add(0, v);
        }
        for v in [2.0, f64::INFINITY, f64::INFINITY, 0.0] {
            acc.add(1, v);
        }
        let c = acc.curve(2);
        assert_eq!(c.median, vec![3.0, f64::INFINITY]);
        assert_eq!(c.count, vec![3, 4]);
    }
}
