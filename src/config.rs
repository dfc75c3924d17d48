//! What a run is configured with: the model's sizes ([`ModelConfig`]) and Algorithm 1's
//! hyperparameters ([`TrainConfig`]), the presets and their validation. Stored in TOML files and in
//! every checkpoint's metadata.
//!
//! It sits below `train/` (not in it) because the checkpoint, which the daemon and evaluation read
//! too, records the whole config; under `train/` it would make the checkpoint import the trainer.
//! The paper's Tables II and III did not survive text extraction; the presets below are this project's
//! choices (see `preset_notes`), every value overridable from a TOML file or the command line.

use crate::env::{EnvKind, Preprocess};
use crate::model::{EncoderKind, LatentActivation, ModelConfig};
use crate::system::SystemSpec;
use serde::{Deserialize, Serialize};

/// Algorithm 1's hyperparameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// p: reconstructed steps of each window.
    pub recon_steps: usize,
    /// p_l: steps of the linearity loss.
    pub linear_steps: usize,
    /// p_p: steps of the prediction loss.
    pub pred_steps: usize,
    /// τ_l: auxiliary weight ρ_i = 1 + tanh(τ_l i) on the linearity loss (eq. 14).
    pub tau_linear: f64,
    /// τ_p: auxiliary weight ι_i = 1 + tanh(τ_p i) on the prediction loss (eq. 14).
    pub tau_pred: f64,
    /// α1..α4 of eq. 16: linearity, reconstruction, prediction, L2.
    pub alpha: [f64; 4],
    /// Weight of the optional KL term of the variational encoder (the paper uses none).
    pub kl_weight: f64,
    /// β of the motion-weighted image losses: each pixel's squared error weighs `1 + β |x_t −
    /// x_{t−1}|` (the change of its target from the frame before), normalised to a mean weight of
    /// one, so that what moves counts for more than what stands still (0 = the paper's loss).
    #[serde(default)]
    pub motion_weight: f64,
    pub learning_rate: f64,
    /// Linear learning-rate warm-up from 0 over this many steps.
    pub warmup_steps: usize,
    pub batch_size: usize,
    pub steps: usize,
    pub seed: u64,
    /// Validation every this many steps, on this many batches of the val split.
    pub val_every: usize,
    pub val_batches: usize,
    /// Checkpoint every this many steps (and at the end).
    pub checkpoint_every: usize,
    /// Relative tolerance of the Kalman rank: singular values below `tol * σ_max` count as zero.
    pub rank_tolerance: f64,
    /// Learning-rate decay on validation plateaus and the convergence stop it ends in.
    #[serde(default)]
    pub plateau: Plateau,
    /// A penalty on A's growth over long horizons (off by default; not in the paper).
    #[serde(default)]
    pub growth: GrowthPenalty,
    /// Open-loop validation over long horizons, beside the window loss (off by default).
    #[serde(default)]
    pub long_validation: LongValidation,
    /// The paired-branch difference loss (off by default; not in the paper).
    #[serde(default)]
    pub pairs: PairLoss,
    /// The sparse long-horizon prediction loss (off by default; not in the paper).
    #[serde(default)]
    pub long_prediction: LongPrediction,
    /// The convolutions: f32 (built in), or f32-onednn / bf16 on oneDNN's convolutions (f32 by
    /// default).
    #[serde(default)]
    pub precision: crate::model::Precision,
    /// Keep A and B as the run started (from `--init-from`): only the encoder and decoder learn.
    /// A fine-tune then cannot change the latent dynamics' modes (their growth and decay), only
    /// how the frames map onto them (off by default).
    #[serde(default)]
    pub freeze_system: bool,
    /// The opposite of `freeze_system`: only A and B learn, from `--init-from`'s, while the encoder
    /// and decoder stay as they are (off by default; not in the paper). A retune of the latent
    /// dynamics, e.g. under the long prediction's object term, for the price of no weight change
    /// in the networks.
    #[serde(default)]
    pub system_only: bool,
    /// Keep the large modes' rows of (A, B) as the run started (from `--init-from`) while the rest
    /// learns (off by default; not in the paper).
    #[serde(default)]
    pub anchor: ModeAnchor,
    /// Decay d of an exponential moving average of the learned weights, `w̄ ← d w̄ + (1 − d) w`
    /// after every step (0 = off, the paper's training). With it on, validation, the plateau rule
    /// and the checkpoint see the average; the raw weights the optimiser steps on are kept in the
    /// optimizer file, so a resumed run continues both. Why: a long-horizon fine-tune's 120-step
    /// figures moved by ±0.1 between checkpoints 250 steps apart, and the average of two of them
    /// was better than either on θ (docs/NOTES.md).
    #[serde(default)]
    pub ema_decay: f64,
    /// Weight of the read-out term (0 = off, the paper's loss): the encoder asked for the recorded
    /// state through the `--init-from` checkpoint's fixed read-out `y = C z + d`, each output's
    /// error in units of its spread over the train split (`crate::train::readout_term`). Why: the
    /// encoders trained on frames alone hold a swinging pole's angle and rate too loosely for LQR
    /// from hard starts (docs/NOTES.md, "Hard starts").
    #[serde(default)]
    pub readout_weight: f64,
}

/// Keeps the dynamics of the system's modes with |λ| ≥ `min_modulus` as the run started (from
/// `--init-from`): their growth and how the control drives them. W (`[L, r]`, orthonormal) spans the
/// starting A₀'s left eigenvectors of those modes ([`crate::analysis::invariant_basis`] of A₀ᵀ), so
/// their coordinates `ξ = Wᵀ z` follow `ξ' = Wᵀ A z + Wᵀ B u`; after every optimiser step
/// `[A B] ← [A B] − W (Wᵀ [A B] − Wᵀ [A₀ B₀])`, the nearest system with `Wᵀ [A B] = Wᵀ [A₀ B₀]`.
/// Those eigenvalues, and the control's grip on them, then stay A₀'s and B₀'s exactly, while the
/// other rows change freely. Why: a long-horizon loss rewards a model that damps every mode that
/// makes rollout errors grow, the upright pole's fall among them, and CartPole's regulator fails on
/// such models. (Measured, docs/NOTES.md: a penalty on `‖(A − A₀) V‖²`, V the right invariant
/// subspace, let the pole's mode fall from |λ| 1.0068 to 1.0032 in 125 steps at weight 1000; the
/// projection onto `A V = A₀ V` kept the mode exactly but its PBH margin fell 9× as the left
/// eigenvector moved, and LQR failed.) W is computed once, when the run starts, and kept in the run
/// folder (`anchor.safetensors`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeAnchor {
    /// Off by default.
    pub enabled: bool,
    pub min_modulus: f64,
}

impl Default for ModeAnchor {
    fn default() -> Self {
        Self {
            enabled: false,
            min_modulus: 1.0,
        }
    }
}

/// `weight · mean ‖(ẑ⁺_i − ẑ⁻_i) − (φ(x⁺_i) − φ(x⁻_i))‖² / mean ‖φ(x⁺_i) − φ(x⁻_i)‖²` over `batch`
/// paired branches of the train split (`cknet collect --pairs`) and their first `steps` steps: two
/// rollouts of the same start under opposite pushes against the encodings of what the simulator did,
/// relative to the size of the true difference (1: no response predicted; 0: exact). The difference of two rollouts
/// from one start is `Σ A^(i−1−j) B Δu_j`, the control's effect alone, which the window losses see
/// only beside the (much larger) drift error both rollouts share. 0 weight: off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairLoss {
    pub weight: f64,
    pub batch: usize,
    pub steps: usize,
    /// Whether the paired branches also feed the ordinary windows of the other losses (they are
    /// episodes of the train split like any other; off keeps those losses on the controller's data).
    #[serde(default = "yes")]
    pub in_windows: bool,
}

fn yes() -> bool {
    true
}

impl Default for PairLoss {
    fn default() -> Self {
        Self {
            weight: 0.0,
            batch: 8,
            steps: 30,
            in_windows: true,
        }
    }
}

/// `weight · mean_k (α1 ‖ẑ_k − φ(x_k)‖² + image · α3 ‖ψ(ẑ_k) − x_k‖²)` over `windows` train windows of `steps`
/// steps each, rolled out open loop from their first state with the recorded controls: the
/// linearity (eq. 10) and prediction (eq. 13) terms at `frames` steps k drawn afresh every step, one
/// in each of `frames` equal stretches of 1..=steps. The window losses see p_l, p_p ≈ 10–20 steps;
/// this reaches the horizon a controller plans over for the price of `frames` encodes and decodes per
/// window instead of `steps`. 0 weight: off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LongPrediction {
    pub weight: f64,
    pub windows: usize,
    pub steps: usize,
    pub frames: usize,
    /// Scales the image term against the latent one (1: as the window losses weigh them; 0: latents
    /// only). Pixel MSE at long horizons rewards a model that fades an object it cannot place.
    #[serde(default = "one")]
    pub image: f64,
    /// Weight of the object term (not in the paper; 0: off): where the decoded object lies against
    /// the true frame's, as a smooth share of misses at `cknet eval`'s 3 px, plus its dark mass (see
    /// `train::loss::object_error`). Unlike pixel MSE it does not reward fading the object.
    #[serde(default)]
    pub object: f64,
    /// Weight of the re-encoding term against the latent term (not in the paper; 0: off): the
    /// encoding of the state stacked from the rollout's own decoded frames against the true
    /// encoding, so that re-encoded rollouts (`reencode_every`) land where the encoder would.
    #[serde(default)]
    pub reencode: f64,
}

fn one() -> f64 {
    1.0
}

impl Default for LongPrediction {
    fn default() -> Self {
        Self {
            weight: 0.0,
            windows: 8,
            steps: 120,
            frames: 8,
            image: 1.0,
            object: 0.0,
            reencode: 0.0,
        }
    }
}

/// At every validation, `windows` fixed windows of the val split rolled out `steps` steps from their
/// first state with the recorded controls and scored as `cknet eval` scores them: latent MAE against
/// the encoded true states and the share of windows whose decoded object lies within 3 px of the true
/// one (a vanished object a miss), at steps 10, 30, 60, 120 up to `steps`. 0 steps: off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LongValidation {
    pub steps: usize,
    pub windows: usize,
}

impl Default for LongValidation {
    fn default() -> Self {
        Self {
            steps: 0,
            windows: 32,
        }
    }
}

/// Which validation figure the plateau rule watches (lower is better for each).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlateauMetric {
    /// The data terms of the loss on the validation windows.
    #[default]
    Val,
    /// The long-horizon latent MAE, averaged over its steps.
    LongLatent,
    /// One minus the long-horizon share of windows with the object within 3 px, averaged over steps.
    LongObject,
}

/// `weight · max(ln σ(A^k) / k − ln(1 + margin), 0)`, σ the largest singular value: σ(A^k)^(1/k) tends
/// to A's spectral radius as k grows (Gelfand), and at k near the prediction horizon it is the growth
/// a k-step rollout can show. A model whose modes have |λ| > 1 drifts off over long rollouts while
/// scoring well on short windows; this pushes those modes back inside the margin. With
/// [`ModeAnchor`] on, it acts on A's other modes only (the block `Uᵀ A U` that holds them, U the
/// anchored modes' complement), so that the anchored ones keep growing and the rest cannot start to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrowthPenalty {
    /// 0 turns the penalty off.
    pub weight: f64,
    /// k, rounded up to a power of two (A^k by repeated squaring).
    pub steps: usize,
    /// Growth per step allowed without penalty: σ(A^k)^(1/k) ≤ 1 + margin.
    pub margin: f64,
}

impl Default for GrowthPenalty {
    fn default() -> Self {
        Self {
            weight: 0.0,
            steps: 128,
            margin: 0.0,
        }
    }
}

/// When a run is done. Not in the paper, which trains at a fixed rate for a fixed budget: here the
/// rate is cut by `factor` after `patience` validations in a row that miss the best loss so far by
/// less than `min_improvement` (relative), and the run has converged, and stops with a checkpoint,
/// when the next cut would take the rate below `min_scale` × `learning_rate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plateau {
    /// Validations without enough improvement before a cut; 0 keeps the rate constant until `steps`.
    pub patience: usize,
    pub min_improvement: f64,
    pub factor: f64,
    pub min_scale: f64,
    /// The figure whose plateaus cut the rate.
    #[serde(default)]
    pub metric: PlateauMetric,
}

impl Default for Plateau {
    /// Four validations (1 000 steps at the presets' `val_every`) without a 1 % gain halve the rate;
    /// three halvings (1/8) are allowed, the fourth plateau ends the run.
    fn default() -> Self {
        Self {
            patience: 4,
            min_improvement: 0.01,
            factor: 0.5,
            min_scale: 0.1,
            metric: PlateauMetric::Val,
        }
    }
}

impl TrainConfig {
    /// ms = max(p, p_l, p_p): the window's number of transitions.
    pub fn window_steps(&self) -> usize {
        self.recon_steps.max(self.linear_steps).max(self.pred_steps)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// A name for the model (checkpoint metadata, the daemon's model info).
    pub name: String,
    pub model: ModelConfig,
    pub train: TrainConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    Cartpole,
    Mountaincar,
    Tiny,
}

impl Preset {
    /// The preset whose network takes frames of `height × width`, if one does: the geometry decides,
    /// whatever system the frames show.
    pub fn for_frames(height: usize, width: usize) -> Option<Preset> {
        [Preset::Cartpole, Preset::Mountaincar, Preset::Tiny]
            .into_iter()
            .find(|p| {
                let m = p.config().model;
                (m.height, m.width) == (height, width)
            })
    }

    pub fn config(self) -> Config {
        match self {
            Preset::Cartpole => cartpole(),
            Preset::Mountaincar => mountaincar(),
            Preset::Tiny => tiny(),
        }
    }
}

/// Why the presets are what they are.
pub fn preset_notes() -> &'static str {
    "cartpole: 40x120 input, c=2, c'=1, four convolutions 32-32-64-64 (the paper's CartPole net has one \
more than MountainCar's) down to 64x2x7, MLP 896-256-32. mountaincar: 64x64, c=2, c'=1, three convolutions \
32-32-64 down to 64x8x8, MLP 4096-256-32. Both: L=32, p=p_l=p_p=10, tau_l=tau_p=0.05, alpha=(1,1,1,1e-7), \
Adam lr 1e-3 with 100 warm-up steps, halved after 4 validations (1000 steps) without a 1% gain, \
converged (stop) at the plateau after the third halving, batch 32. Sizes were picked so that a training step fits a 2-core CPU \
budget (see `cknet bench train`) and a checkpoint stays a few MB; p=10 rather than the reference run's 20 \
halves the step cost. tiny: 16x16, c=2, two convolutions 4-8, L=4, for tests."
}

fn base_train() -> TrainConfig {
    TrainConfig {
        recon_steps: 10,
        linear_steps: 10,
        pred_steps: 10,
        tau_linear: 0.05,
        tau_pred: 0.05,
        alpha: [1.0, 1.0, 1.0, 1e-7],
        kl_weight: 0.0,
        motion_weight: 0.0,
        learning_rate: 1e-3,
        warmup_steps: 100,
        batch_size: 32,
        steps: 20_000,
        seed: 0,
        val_every: 250,
        val_batches: 4,
        checkpoint_every: 250,
        rank_tolerance: 1e-7,
        plateau: Plateau::default(),
        growth: GrowthPenalty::default(),
        pairs: PairLoss::default(),
        long_prediction: LongPrediction::default(),
        long_validation: LongValidation::default(),
        precision: Default::default(),
        freeze_system: false,
        system_only: false,
        anchor: ModeAnchor::default(),
        ema_decay: 0.0,
        readout_weight: 0.0,
    }
}

fn cartpole() -> Config {
    Config {
        name: "cartpole".into(),
        model: ModelConfig {
            system: Some(SystemSpec::builtin(EnvKind::CartPole)),
            height: 40,
            width: 120,
            stack: 2,
            out_channels: 1,
            latent: 32,
            controls: 1,
            conv_channels: vec![32, 32, 64, 64],
            mlp_hidden: vec![256],
            encoder: EncoderKind::Deterministic,
            latent_activation: LatentActivation::None,
            decoder_last_bias: 4.0,
            dt: EnvKind::CartPole.dt(),
            preprocess: Some(Preprocess::cartpole()),
        },
        train: base_train(),
    }
}

fn mountaincar() -> Config {
    Config {
        name: "mountaincar".into(),
        model: ModelConfig {
            system: Some(SystemSpec::builtin(EnvKind::MountainCar)),
            height: 64,
            width: 64,
            stack: 2,
            out_channels: 1,
            latent: 32,
            controls: 1,
            conv_channels: vec![32, 32, 64],
            mlp_hidden: vec![256],
            encoder: EncoderKind::Deterministic,
            latent_activation: LatentActivation::None,
            decoder_last_bias: 4.0,
            dt: EnvKind::MountainCar.dt(),
            preprocess: Some(Preprocess::mountaincar()),
        },
        train: base_train(),
    }
}

fn tiny() -> Config {
    Config {
        name: "tiny".into(),
        model: ModelConfig {
            system: None,
            height: 16,
            width: 16,
            stack: 2,
            out_channels: 1,
            latent: 4,
            controls: 1,
            conv_channels: vec![4, 8],
            mlp_hidden: vec![16],
            encoder: EncoderKind::Deterministic,
            latent_activation: LatentActivation::None,
            decoder_last_bias: 0.0,
            dt: 0.1,
            preprocess: None,
        },
        train: TrainConfig {
            recon_steps: 3,
            linear_steps: 3,
            pred_steps: 3,
            batch_size: 4,
            steps: 30,
            warmup_steps: 0,
            val_every: 10,
            val_batches: 1,
            checkpoint_every: 10,
            learning_rate: 3e-3,
            ..base_train()
        },
    }
}

impl Config {
    pub fn validate(&self) -> Result<(), String> {
        self.model.validate()?;
        let t = &self.train;
        if t.recon_steps == 0 || t.linear_steps == 0 || t.pred_steps == 0 {
            return Err("train.recon_steps, linear_steps and pred_steps must be at least 1".into());
        }
        if t.batch_size == 0 || t.val_every == 0 || t.checkpoint_every == 0 {
            return Err(
                "train.batch_size, val_every and checkpoint_every must be at least 1".into(),
            );
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return Err(format!(
                "train.learning_rate must be positive, got {}",
                t.learning_rate
            ));
        }
        if t.alpha.iter().any(|a| !a.is_finite() || *a < 0.0) {
            return Err(format!(
                "train.alpha must be non-negative, got {:?}",
                t.alpha
            ));
        }
        let p = &t.plateau;
        if !(p.factor > 0.0 && p.factor < 1.0) {
            return Err(format!(
                "train.plateau.factor must be in (0, 1), got {}",
                p.factor
            ));
        }
        if !(p.min_scale > 0.0 && p.min_scale <= 1.0) {
            return Err(format!(
                "train.plateau.min_scale must be in (0, 1], got {}",
                p.min_scale
            ));
        }
        if !(0.0..1.0).contains(&p.min_improvement) {
            return Err(format!(
                "train.plateau.min_improvement must be in [0, 1), got {}",
                p.min_improvement
            ));
        }
        if p.metric != PlateauMetric::Val && t.long_validation.steps == 0 {
            return Err(format!(
                "train.plateau.metric {:?} watches the long-horizon validation: set train.long_validation.steps",
                p.metric
            ));
        }
        let lv = &t.long_validation;
        if lv.steps > 0 && lv.windows == 0 {
            return Err("train.long_validation.windows must be at least 1".into());
        }
        let g = &t.growth;
        if !(g.weight.is_finite() && g.weight >= 0.0) {
            return Err(format!(
                "train.growth.weight must be non-negative, got {}",
                g.weight
            ));
        }
        if !(1..=4096).contains(&g.steps) {
            return Err(format!(
                "train.growth.steps must be in 1..=4096, got {}",
                g.steps
            ));
        }
        if !(g.margin.is_finite() && g.margin >= 0.0) {
            return Err(format!(
                "train.growth.margin must be non-negative, got {}",
                g.margin
            ));
        }
        if t.freeze_system && t.system_only {
            return Err(
                "train.freeze_system keeps A and B fixed and train.system_only learns only them: \
                 set one of them"
                    .into(),
            );
        }
        if t.freeze_system && g.weight > 0.0 {
            return Err(format!(
                "train.growth.weight {} penalises A, which train.freeze_system keeps fixed: set one of them",
                g.weight
            ));
        }
        let an = &t.anchor;
        if !(an.min_modulus.is_finite() && an.min_modulus > 0.0) {
            return Err(format!(
                "train.anchor.min_modulus must be positive, got {}",
                an.min_modulus
            ));
        }
        if t.freeze_system && an.enabled {
            return Err(
                "train.anchor.enabled keeps some modes of A, which train.freeze_system keeps \
                 fixed whole: set one of them"
                    .into(),
            );
        }
        if !(t.readout_weight.is_finite() && t.readout_weight >= 0.0) {
            return Err(format!(
                "train.readout_weight must be 0 (off) or more, got {}",
                t.readout_weight
            ));
        }
        if !(t.motion_weight.is_finite() && t.motion_weight >= 0.0) {
            return Err(format!(
                "train.motion_weight must be 0 (off) or more, got {}",
                t.motion_weight
            ));
        }
        if !(0.0..1.0).contains(&t.ema_decay) {
            return Err(format!(
                "train.ema_decay must be in [0, 1) (0 = off; try 0.99), got {}",
                t.ema_decay
            ));
        }
        let pl = &t.pairs;
        if !(pl.weight.is_finite() && pl.weight >= 0.0) {
            return Err(format!(
                "train.pairs.weight must be non-negative, got {}",
                pl.weight
            ));
        }
        if pl.batch == 0 || pl.steps == 0 {
            return Err(format!(
                "train.pairs.batch and train.pairs.steps must be at least 1, got {} and {}",
                pl.batch, pl.steps
            ));
        }
        let lp = &t.long_prediction;
        if !(lp.weight.is_finite() && lp.weight >= 0.0) {
            return Err(format!(
                "train.long_prediction.weight must be non-negative, got {}",
                lp.weight
            ));
        }
        for (name, v) in [
            ("image", lp.image),
            ("object", lp.object),
            ("reencode", lp.reencode),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!(
                    "train.long_prediction.{name} must be non-negative, got {v}"
                ));
            }
        }
        if lp.windows == 0 || lp.frames == 0 || lp.frames > lp.steps {
            return Err(format!(
                "train.long_prediction needs windows ≥ 1 and 1 ≤ frames ≤ steps, got windows {}, frames {}, steps {}",
                lp.windows, lp.frames, lp.steps
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_long_prediction_settings_are_checked_and_old_configs_read_as_before() {
        let mut c = Preset::Mountaincar.config();
        c.train.long_prediction.weight = 1.0;
        c.validate().unwrap();
        for bad in [
            |l: &mut LongPrediction| l.image = -1.0,
            |l: &mut LongPrediction| l.object = -0.01,
            |l: &mut LongPrediction| l.object = f64::INFINITY,
            |l: &mut LongPrediction| l.frames = 0,
            |l: &mut LongPrediction| l.frames = l.steps + 1,
            |l: &mut LongPrediction| l.windows = 0,
            |l: &mut LongPrediction| l.weight = f64::NAN,
        ] {
            let mut c = c.clone();
            bad(&mut c.train.long_prediction);
            let e = c.validate().unwrap_err();
            assert!(e.contains("train.long_prediction"), "{e}");
        }
        // A run configured before `image` existed weighs its image term as it did.
        let old: LongPrediction =
            toml::from_str("weight = 1.0\nwindows = 16\nsteps = 120\nframes = 8").unwrap();
        assert_eq!(old.image, 1.0);
        assert_eq!(old.object, 0.0);
    }

    #[test]
    fn the_motion_weight_is_checked_and_off_in_old_configs() {
        let mut c = Preset::Cartpole.config();
        assert_eq!(c.train.motion_weight, 0.0);
        c.train.motion_weight = 20.0;
        c.validate().unwrap();
        for bad in [-1.0, f64::NAN, f64::INFINITY] {
            c.train.motion_weight = bad;
            let e = c.validate().unwrap_err();
            assert!(e.contains("train.motion_weight"), "{e}");
        }
        // A config written before the field existed reads as the paper's loss.
        let mut t = toml::to_string(&Preset::Cartpole.config().train).unwrap();
        t = t.replace("motion_weight = 0.0\n", "");
        assert!(!t.contains("motion_weight"));
        let old: TrainConfig = toml::from_str(&t).unwrap();
        assert_eq!(old.motion_weight, 0.0);
    }

    #[test]
    fn presets_are_valid_and_round_trip_through_toml() {
        for p in [Preset::Cartpole, Preset::Mountaincar, Preset::Tiny] {
            let c = p.config();
            c.validate().unwrap();
            let text = toml::to_string(&c).unwrap();
            assert_eq!(toml::from_str::<Config>(&text).unwrap(), c);
        }
        assert_eq!(Preset::Cartpole.config().model.flat_features(), 64 * 2 * 7);
        assert_eq!(
            Preset::Mountaincar.config().model.flat_features(),
            64 * 8 * 8
        );
    }

    #[test]
    fn a_preset_is_found_from_the_frame_size() {
        assert_eq!(Preset::for_frames(64, 64), Some(Preset::Mountaincar));
        assert_eq!(Preset::for_frames(40, 120), Some(Preset::Cartpole));
        assert_eq!(Preset::for_frames(16, 16), Some(Preset::Tiny));
        assert_eq!(Preset::for_frames(48, 48), None);
    }

    #[test]
    fn rejects_bad_out_channels() {
        let mut c = Preset::Tiny.config();
        c.model.out_channels = 3;
        assert!(c.validate().unwrap_err().contains("out_channels"));
    }
}
