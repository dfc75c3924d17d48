//! Long-horizon validation (`train.long_validation`): fixed windows of the val split rolled out
//! open-loop from their first state with the recorded controls, scored as `cknet eval` scores them —
//! latent MAE against the encoded true states, and the share of windows whose decoded object lies
//! within 3 px of the true one (a vanished object a miss) — at the horizon steps up to `steps`.
//! The window losses see at most p_p steps; this sees what a 120-step rollout does.

use super::{Error, Result};
use crate::analysis::object::{object_within, HORIZON_STEPS};
use crate::checkpoint::{Checkpoint, Provenance};
use crate::config::{Config, LongValidation};
use crate::data::Dataset;
use crate::infer::Inference;
use candle_core::Tensor;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The object metric's threshold, as in `cknet eval`'s `within_3px`.
const WITHIN_PX: f64 = 3.0;

/// One long validation's figures, at each of `steps`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LongScores {
    pub steps: Vec<usize>,
    pub latent_mae: Vec<f64>,
    /// Share of the windows with a true object whose predicted object is within 3 px.
    pub within_3px: Vec<f64>,
}

impl LongScores {
    /// The figure [`crate::config::PlateauMetric::LongLatent`] watches.
    pub fn mean_latent_mae(&self) -> f64 {
        mean(&self.latent_mae)
    }

    /// The figure [`crate::config::PlateauMetric::LongObject`] watches (lower is better).
    pub fn object_miss(&self) -> f64 {
        1.0 - mean(&self.within_3px)
    }
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The fixed windows and the split they come from.
pub struct LongValidator {
    data: Dataset,
    windows: Vec<(usize, usize)>,
    steps: usize,
    scored: Vec<usize>,
}

impl LongValidator {
    /// `settings.windows` windows of `settings.steps` transitions drawn once from `seed`; refuses a
    /// split whose episodes are all too short.
    pub fn new(data: Dataset, settings: &LongValidation, stack: usize, seed: u64) -> Result<Self> {
        let starts = data.window_starts(settings.steps, stack);
        if starts.is_empty() {
            return Err(Error::DatasetMismatch {
                dataset: data.path.clone(),
                reason: format!(
                    "train.long_validation.steps = {}: no val episode has the {} frames it needs",
                    settings.steps,
                    settings.steps + stack
                ),
            });
        }
        let mut rng = StdRng::seed_from_u64(seed ^ 0x0104_E7A1);
        let windows = (0..settings.windows)
            .map(|_| starts[rng.random_range(0..starts.len())])
            .collect();
        let mut scored: Vec<usize> = HORIZON_STEPS
            .iter()
            .copied()
            .filter(|&s| s <= settings.steps)
            .collect();
        if scored.last() != Some(&settings.steps) {
            scored.push(settings.steps);
        }
        Ok(Self {
            data,
            windows,
            steps: settings.steps,
            scored,
        })
    }

    /// Scores the model whose weights are `tensors` under `config`.
    pub fn score(&self, config: &Config, tensors: BTreeMap<String, Tensor>) -> Result<LongScores> {
        let model = Inference::from_checkpoint(Checkpoint {
            config: config.clone(),
            provenance: Provenance::default(),
            tensors,
            readout: None,
            task: None,
        })?;
        let (c, l, n) = (config.model.stack, model.latent(), model.controls());
        let (h, w) = self.data.frame_size();
        let per_frame = model.frame_len();
        let mut latent_err = vec![0.0; self.scored.len()];
        let (mut hits, mut counted) = (
            vec![0usize; self.scored.len()],
            vec![0usize; self.scored.len()],
        );
        for &(e, t) in &self.windows {
            // The first state and the true states at the scored steps, encoded in one batch.
            let mut states = Vec::with_capacity((1 + self.scored.len()) * model.state_len());
            for i in std::iter::once(0).chain(self.scored.iter().copied()) {
                for j in 0..c {
                    states.extend(self.data.frame_unit(e, t + i + j));
                }
            }
            let z_true = model.encode(&states)?.mean;
            let controls: Vec<f32> = if n > 0 {
                (0..self.steps)
                    .flat_map(|i| self.data.control(e, t + c - 1 + i).to_vec())
                    .collect()
            } else {
                Vec::new()
            };
            let z_pred = model.predict(&z_true[..l], &controls, 1, self.steps)?;
            let picked: Vec<f32> = self
                .scored
                .iter()
                .flat_map(|&s| z_pred[s * l..(s + 1) * l].iter().copied())
                .collect();
            let frames = model.decode(&picked, &|| false)?;
            for (k, &s) in self.scored.iter().enumerate() {
                let (zp, zt) = (
                    &picked[k * l..(k + 1) * l],
                    &z_true[(k + 1) * l..(k + 2) * l],
                );
                latent_err[k] += zp
                    .iter()
                    .zip(zt)
                    .map(|(a, b)| (a - b).abs() as f64)
                    .sum::<f64>()
                    / l as f64;
                // The newest channel of the decoded frame against the true newest frame.
                let decoded = &frames[(k + 1) * per_frame - h * w..(k + 1) * per_frame];
                let truth = self.data.frame_unit(e, t + c - 1 + s);
                if let Some(hit) = object_within(decoded, &truth, w, WITHIN_PX) {
                    counted[k] += 1;
                    hits[k] += usize::from(hit);
                }
            }
        }
        let windows = self.windows.len() as f64;
        Ok(LongScores {
            steps: self.scored.clone(),
            latent_mae: latent_err.iter().map(|v| v / windows).collect(),
            within_3px: hits
                .iter()
                .zip(&counted)
                .map(|(&h, &c)| if c == 0 { 0.0 } else { h as f64 / c as f64 })
                .collect(),
        })
    }
}
