//! `cknet ablate`: the paper's Fig. 5 grid. τ_l and τ_p each in {0, small, larger} for the
//! deterministic and the variational encoder, trained with one step budget, evaluated on the same
//! windows, drawn on one plot per metric and tabulated.

use super::{evaluate, summary_table, EvalOptions, Report};
use crate::config::Config;
use crate::data::Split;
use crate::model::EncoderKind;
use crate::plot;
use crate::train::{train, ScheduleChanges, TrainOptions, CHECKPOINT_FILE};
use anyhow::{Context, Result};
use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

pub struct AblateOptions {
    pub base: Config,
    pub data: PathBuf,
    pub out: PathBuf,
    pub steps: usize,
    /// The three τ values: 0, "small", "larger".
    pub taus: [f64; 3],
    pub horizon: usize,
    pub episodes: usize,
    pub progress: bool,
}

/// One grid cell's name, e.g. `det_tl0.05_tp0`.
fn cell_name(kind: EncoderKind, tau_l: f64, tau_p: f64) -> String {
    let k = match kind {
        EncoderKind::Deterministic => "det",
        EncoderKind::Variational => "var",
    };
    format!("{k}_tl{tau_l}_tp{tau_p}")
}

pub fn ablate(opts: &AblateOptions) -> Result<Vec<(String, Report)>> {
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let mut results = Vec::new();
    for kind in [EncoderKind::Deterministic, EncoderKind::Variational] {
        for &tau_l in &opts.taus {
            for &tau_p in &opts.taus {
                let name = cell_name(kind, tau_l, tau_p);
                let run = opts.out.join(&name);
                let mut config = opts.base.clone();
                config.name = name.clone();
                config.model.encoder = kind;
                config.train.tau_linear = tau_l;
                config.train.tau_pred = tau_p;
                config.train.steps = opts.steps;
                let resume = run.join(CHECKPOINT_FILE).exists();
                tracing::info!(cell = %name, resume, "training");
                train(TrainOptions {
                    config,
                    data: opts.data.clone(),
                    out: run.clone(),
                    resume,
                    schedule: ScheduleChanges {
                        steps: Some(opts.steps),
                        ..Default::default()
                    },
                    progress: opts.progress,
                    stop: Arc::new(AtomicBool::new(false)),
                    max_steps_this_run: None,
                    init_from: None,
                })?;
                let report = evaluate(&EvalOptions {
                    model: run.join(CHECKPOINT_FILE),
                    data: opts.data.clone(),
                    split: Split::Test,
                    horizon: opts.horizon,
                    episodes: opts.episodes,
                    start_every: 40,
                    pca_rank: 16,
                    out: run.join("eval"),
                    progress: opts.progress,
                    precision: Default::default(),
                    reencode_every: 0,
                })?;
                results.push((name, report));
            }
        }
    }
    let metrics = ["image_mae", "latent_mae", "centroid_error_px"];
    let mut md = format!(
        "# Ablation of the auxiliary weights ({} steps per cell)\n\n",
        opts.steps
    );
    for metric in metrics {
        let series: Vec<(String, Vec<f64>)> = results
            .iter()
            .filter_map(|(n, r)| {
                r.metrics
                    .get(metric)?
                    .get("cknet")
                    .map(|c| (n.clone(), c.mean.clone()))
            })
            .collect();
        plot::line_plot(
            &opts.out.join(format!("ablation_{metric}.png")),
            &format!("Ablation: {metric}"),
            metric,
            &series,
        )?;
        let _ = writeln!(
            md,
            "## {metric} (CKNet)\n\n{}",
            summary_table(&series, opts.horizon)
        );
    }
    crate::fsio::atomic_write(&opts.out.join("ablation.md"), md.as_bytes())?;
    Ok(results)
}
