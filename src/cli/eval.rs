//! `cknet eval` and `cknet ablate`.

use anyhow::Result;
use cknet::data::Split;
use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Checkpoint to evaluate.
    #[arg(long)]
    pub model: PathBuf,
    /// Dataset folder made by `cknet import` or `cknet collect`.
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_parser = super::values::parser::<Split>(), default_value = "test")]
    pub split: Split,
    #[arg(long, default_value_t = 120)]
    pub horizon: usize,
    /// The convolutions of the model's encodes and decodes: auto (bf16 on AVX512-BF16 or AMX-BF16
    /// if the model's latents in it stay within 2 % of f32's, else f32-onednn where libdnnl.so.2
    /// loads, else f32), f32, f32-onednn or bf16 (as `cknet serve --precision`).
    #[arg(long, default_value_t = cknet::model::RequestedPrecision::Auto)]
    pub precision: cknet::model::RequestedPrecision,
    /// Episodes of the split to use (the paper: 30).
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    /// Frames between starts within an episode.
    #[arg(long, default_value_t = 40)]
    pub start_every: usize,
    /// PCA components per frame for the DMDc baseline.
    #[arg(long, default_value_t = 16)]
    pub pca_rank: usize,
    /// Re-encode the model's rollouts every K steps (decode the newest frames, encode them again,
    /// go on linearly), as Predict's `reencode_every`; 0: the plain linear rollout.
    #[arg(long, default_value_t = 0, value_name = "K")]
    pub reencode_every: usize,
    /// Report folder: report.json, metrics.csv, mae_image.png, mae_latent.png, strip.png, summary.md, ...
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, Args)]
pub struct AblateArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Folder for the 18 runs, their evaluations and the combined plots (re-running resumes).
    #[arg(long)]
    pub out: PathBuf,
    /// Training steps per cell.
    #[arg(long)]
    pub steps: usize,
    #[arg(long, value_parser = super::values::parser::<cknet::config::Preset>(), default_value = "mountaincar")]
    pub preset: cknet::config::Preset,
    /// The three τ values (0, small, larger), comma separated.
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 0.05, 0.2])]
    pub taus: Vec<f64>,
    #[arg(long, default_value_t = 120)]
    pub horizon: usize,
    #[arg(long, default_value_t = 30)]
    pub episodes: usize,
    #[arg(long)]
    pub quiet: bool,
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let report = cknet::eval::evaluate(&cknet::eval::EvalOptions {
        model: args.model,
        data: args.data,
        split: args.split,
        horizon: args.horizon,
        episodes: args.episodes,
        start_every: args.start_every,
        pca_rank: args.pca_rank,
        out: args.out.clone(),
        progress: !args.quiet,
        precision: super::resolve_inference_precision(args.precision)?,
        reencode_every: args.reencode_every,
    })?;
    let pick = |metric: &str, model: &str| {
        report
            .metrics
            .get(metric)
            .and_then(|m| m.get(model))
            .map(|c| c.mean[report.horizon - 1])
    };
    println!(
        "{}: {} windows; at step {}: image MAE cknet {:.4} / hold-last {:.4} / mean-frame {:.4} / dmdc {:.4}; see summary.md",
        args.out.display(),
        report.windows,
        report.horizon,
        pick("image_mae", "cknet").unwrap_or(f64::NAN),
        pick("image_mae", "hold-last").unwrap_or(f64::NAN),
        pick("image_mae", "mean-frame").unwrap_or(f64::NAN),
        pick("image_mae", "dmdc").unwrap_or(f64::NAN),
    );
    Ok(())
}

pub fn ablate(args: AblateArgs) -> Result<()> {
    let taus: [f64; 3] = args
        .taus
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("--taus takes 3 values, got {}", args.taus.len()))?;
    let results = cknet::eval::ablate::ablate(&cknet::eval::ablate::AblateOptions {
        base: args.preset.config(),
        data: args.data,
        out: args.out.clone(),
        steps: args.steps,
        taus,
        horizon: args.horizon,
        episodes: args.episodes,
        progress: !args.quiet,
    })?;
    println!(
        "{}: {} cells; see ablation.md and ablation_*.png",
        args.out.display(),
        results.len()
    );
    Ok(())
}
