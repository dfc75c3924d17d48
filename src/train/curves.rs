//! Training curves: the loss terms of `metrics.jsonl` (smoothed), the reconstruction's mean-frame
//! baseline and the validation loss in one PNG; several runs are drawn as consecutive stages.

use super::{io_err, Result, StepMetrics, METRICS_FILE};
use crate::plot::{lines_plot, Axes, Line};
use std::path::Path;

/// Trailing mean over this many steps: the per-step losses of one batch are noisy.
const SMOOTHING: usize = 25;

/// The metrics of the run in `run` (skipping a torn last line).
pub fn read_metrics(run: &Path) -> Result<Vec<StepMetrics>> {
    let path = run.join(METRICS_FILE);
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    Ok(text
        .lines()
        .filter_map(|line| serde_json::from_str(line).ok())
        .collect())
}

/// Draws `stages` (name, metrics) one after the other on a log axis: a later stage's steps continue
/// from the last step of the stage before.
pub fn draw(path: &Path, stages: &[(&str, &[StepMetrics])]) -> std::io::Result<()> {
    let mut offset = 0.0;
    let mut series: [Vec<(f64, f64)>; 8] = Default::default();
    for &(_, rows) in stages {
        let x = |m: &StepMetrics| offset + m.step as f64;
        // The optional terms (pair and long prediction losses) are drawn where a run has them.
        let terms: [fn(&StepMetrics) -> Option<f32>; 6] = [
            |m| Some(m.linear),
            |m| Some(m.recon),
            |m| Some(m.mean_frame_mse),
            |m| Some(m.pred),
            |m| m.pair,
            |m| m.long_prediction,
        ];
        for (line, term) in series.iter_mut().zip(terms) {
            line.extend(rows.iter().enumerate().filter_map(|(i, m)| {
                let window = &rows[i.saturating_sub(SMOOTHING - 1)..=i];
                let values: Vec<f64> = window.iter().filter_map(term).map(f64::from).collect();
                term(m).map(|_| (x(m), values.iter().sum::<f64>() / values.len() as f64))
            }));
        }
        series[6].extend(rows.iter().filter_map(|m| m.val_loss.map(|v| (x(m), v))));
        series[7].extend(
            rows.iter()
                .filter_map(|m| m.long.as_ref().map(|l| (x(m), l.mean_latent_mae()))),
        );
        offset += rows.last().map_or(0.0, |m| m.step as f64);
    }
    let names = [
        "linearity".to_string(),
        "reconstruction".into(),
        "mean frame (reconstruction baseline)".into(),
        "prediction".into(),
        "pair difference (relative, unweighted)".into(),
        "long prediction (unweighted)".into(),
        "validation (data terms)".into(),
        "long-horizon latent MAE (val)".into(),
    ];
    let lines: Vec<Line> = names
        .into_iter()
        .zip(series)
        .filter(|(_, points)| !points.is_empty())
        .map(|(name, points)| Line { name, points })
        .collect();
    let title = format!(
        "Training: {} ({SMOOTHING}-step means)",
        stages
            .iter()
            .map(|(name, _)| *name)
            .collect::<Vec<_>>()
            .join(" → ")
    );
    let axes = Axes {
        title: &title,
        x_label: "optimiser step",
        y_label: "loss",
        log_y: true,
    };
    lines_plot(path, &axes, &lines)
}
