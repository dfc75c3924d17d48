//! What `cknet eval` writes: the report (JSON), the per-step CSV, summary.md with the model card's
//! facts, and the plots.

use super::metrics::Curve;
use crate::analysis::SystemFacts;
use crate::data::Split;
use crate::infer::Inference;
use crate::plot;
use anyhow::{Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// Steps at which the summary table reports.
pub use crate::analysis::object::HORIZON_STEPS as SUMMARY_STEPS;

#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub checkpoint: String,
    pub dataset_id: String,
    pub split: Split,
    pub horizon: usize,
    /// The model's rollouts were re-encoded every this many steps (0: the plain linear rollout).
    pub reencode_every: usize,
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
    pub fn of(model: &Inference, path: &Path) -> Self {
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
        let extra = terms_beyond_the_paper(t);
        if !extra.is_empty() {
            let _ = writeln!(md, "| beyond the paper | {} |", extra.join("; "));
        }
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

/// The training terms and constraints a run used that the paper's loss (eq. 16) does not have, as
/// the card names them; empty for the paper's objective.
pub fn terms_beyond_the_paper(t: &crate::config::TrainConfig) -> Vec<String> {
    let mut terms = Vec::new();
    if t.pairs.weight > 0.0 {
        terms.push(format!(
            "pair loss {} over {} steps",
            t.pairs.weight, t.pairs.steps
        ));
    }
    let lp = &t.long_prediction;
    if lp.weight > 0.0 {
        let mut object = if lp.object > 0.0 {
            format!(", object ×{}", lp.object)
        } else {
            String::new()
        };
        if lp.reencode > 0.0 {
            object += &format!(", re-encoding ×{}", lp.reencode);
        }
        terms.push(format!(
            "long prediction loss {} over {} steps ({} scored, {} windows, image ×{}{object})",
            lp.weight, lp.steps, lp.frames, lp.windows, lp.image
        ));
    }
    if t.growth.weight > 0.0 {
        terms.push(format!(
            "growth penalty {} (k = {}, margin {}){}",
            t.growth.weight,
            t.growth.steps,
            t.growth.margin,
            if t.anchor.enabled {
                " on the modes not anchored"
            } else {
                ""
            }
        ));
    }
    if t.anchor.enabled {
        terms.push(format!(
            "the starting system's modes with |λ| ≥ {} anchored",
            t.anchor.min_modulus
        ));
    }
    if t.freeze_system {
        terms.push("A and B frozen".into());
    }
    if t.system_only {
        terms.push("only A and B learned".into());
    }
    terms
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
pub fn strip_stride(horizon: usize) -> usize {
    (horizon / 12).max(1)
}

/// Writes every output of `report` into `out`: report.json, metrics.csv, summary.md, the plots, the
/// strip of the first window (`strip_rows`: rows of `h`×`w` frames) and the eigenvalue plot.
pub fn write_outputs(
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
        "# Evaluation of `{}`\n\nCheckpoint `{}`, dataset `{}` split `{}`: {} windows from {} episodes, horizon {}{}.\n\
Linear probe R² on train encodings: {}. DMDc rank {} per frame.\n\n",
        report.model,
        report.checkpoint,
        report.dataset_id,
        report.split.name(),
        report.windows,
        report.episodes,
        report.horizon,
        match report.reencode_every {
            0 => String::new(),
            k => format!(", cknet's rollouts re-encoded every {k} steps"),
        },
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
    let eig: Vec<(f64, f64)> = report
        .facts
        .system
        .eigenvalues
        .iter()
        .map(|e| (e.re, e.im))
        .collect();
    plot::eigenvalue_plot(
        &out.join("eigenvalues.png"),
        &format!("Eigenvalues of A ({})", report.model),
        &eig,
    )
    .context("writing eigenvalues.png")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_card_names_every_term_beyond_the_paper_and_none_for_the_papers_loss() {
        let mut t = crate::config::Preset::Cartpole.config().train;
        assert!(terms_beyond_the_paper(&t).is_empty());
        t.pairs.weight = 1e-2;
        t.pairs.steps = 8;
        t.long_prediction.weight = 1.0;
        t.growth.weight = 1.0;
        t.anchor.enabled = true;
        t.anchor.min_modulus = 0.99;
        let terms = terms_beyond_the_paper(&t);
        assert_eq!(terms.len(), 4, "{terms:?}");
        assert_eq!(terms[0], "pair loss 0.01 over 8 steps");
        assert!(
            terms[2].ends_with("on the modes not anchored"),
            "{}",
            terms[2]
        );
        assert!(terms[3].contains("≥ 0.99"), "{}", terms[3]);
        assert!(!terms[1].contains("object"), "{}", terms[1]);
        t.long_prediction.object = 0.01;
        t.system_only = true;
        let terms = terms_beyond_the_paper(&t);
        assert!(
            terms[1].ends_with("image ×1, object ×0.01)"),
            "{}",
            terms[1]
        );
        assert_eq!(terms.last().unwrap(), "only A and B learned");
    }
}
