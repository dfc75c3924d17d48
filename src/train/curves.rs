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
    let mut series: [Vec<(f64, f64)>; 6] = Default::default();
    for &(_, rows) in stages {
        let x = |m: &StepMetrics| offset + m.step as f64;
        let terms: [fn(&StepMetrics) -> f64; 4] = [
            |m| m.linear as f64,
            |m| m.recon as f64,
            |m| m.mean_frame_mse as f64,
            |m| m.pred as f64,
        ];
        for (line, term) in series.iter_mut().zip(terms) {
            line.extend(rows.iter().enumerate().map(|(i, m)| {
                let window = &rows[i.saturating_sub(SMOOTHING - 1)..=i];
                let mean = window.iter().map(term).sum::<f64>() / window.len() as f64;
                (x(m), mean)
            }));
        }
        series[4].extend(rows.iter().filter_map(|m| m.val_loss.map(|v| (x(m), v))));
        series[5].extend(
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
        "validation (data terms)".into(),
        "long-horizon latent MAE (val)".into(),
    ];
    let lines: Vec<Line> = names
        .into_iter()
        .zip(series)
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
