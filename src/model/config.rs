//! The network's configuration: sizes of every block, stored in TOML files and in checkpoint metadata
//! (inside [`crate::config::Config`], beside the training hyperparameters).

use crate::env::Preprocess;
use crate::system::SystemSpec;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// The MLP outputs the latent directly.
    Deterministic,
    /// The MLP outputs mean and ln σ; training samples (eq. 5), inference uses the mean.
    Variational,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LatentActivation {
    None,
    Tanh,
}

/// The network: sizes of every block. Convolutions are all kernel 4, stride 2, padding 1 (each halves
/// the image); the decoder mirrors the encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The system the model was trained on (its controls' names and bounds, its state columns);
    /// `None` for synthetic data. Files written before descriptions existed name a built-in
    /// simulator instead (`env = "mountaincar"`), read as that simulator's description.
    #[serde(
        default,
        alias = "env",
        deserialize_with = "crate::system::deserialize_or_builtin",
        skip_serializing_if = "Option::is_none"
    )]
    pub system: Option<SystemSpec>,
    /// Input height and width in pixels.
    pub height: usize,
    pub width: usize,
    /// c: frames stacked as input channels.
    pub stack: usize,
    /// c': decoder output channels, c (all input frames) or 1 (the newest frame).
    pub out_channels: usize,
    /// L: latent dimension.
    pub latent: usize,
    /// n: control dimension (0 for unforced systems).
    pub controls: usize,
    /// Output channels of each encoder convolution.
    pub conv_channels: Vec<usize>,
    /// Hidden widths of the encoder MLP (the decoder MLP mirrors them).
    pub mlp_hidden: Vec<usize>,
    pub encoder: EncoderKind,
    pub latent_activation: LatentActivation,
    /// Initial bias of the decoder's last layer: sigmoid(4) ≈ 0.98, near the white background, which
    /// keeps the run off the all-white collapse (see the method notes' pitfalls).
    pub decoder_last_bias: f32,
    /// Frame period in seconds (for continuous-time eigenvalues ln(λ)/dt).
    pub dt: f64,
    /// How raw frames become input; `None` when the model was trained on synthetic data.
    pub preprocess: Option<Preprocess>,
}

impl ModelConfig {
    /// Spatial sizes after each convolution, input first.
    pub fn feature_sizes(&self) -> Vec<(usize, usize)> {
        let mut sizes = vec![(self.height, self.width)];
        for _ in &self.conv_channels {
            let (h, w) = *sizes.last().expect("non-empty");
            sizes.push((conv_out(h), conv_out(w)));
        }
        sizes
    }

    /// Length of the flattened convolutional features.
    pub fn flat_features(&self) -> usize {
        let (h, w) = *self.feature_sizes().last().expect("non-empty");
        h * w * self.conv_channels.last().copied().unwrap_or(self.stack)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.stack == 0 {
            return Err("model.stack (c) must be at least 1".into());
        }
        if self.out_channels != 1 && self.out_channels != self.stack {
            return Err(format!(
                "model.out_channels (c') must be 1 or c = {}, got {}",
                self.stack, self.out_channels
            ));
        }
        if self.latent == 0 || self.latent > 4096 {
            return Err(format!(
                "model.latent must be within 1..=4096, got {}",
                self.latent
            ));
        }
        if self.conv_channels.contains(&0) || self.mlp_hidden.contains(&0) {
            return Err("model.conv_channels and model.mlp_hidden must be positive".into());
        }
        for (i, (h, w)) in self.feature_sizes().into_iter().enumerate().skip(1) {
            if h == 0 || w == 0 {
                return Err(format!(
                    "{}x{} input is too small for {} convolutions (layer {i} has no pixels)",
                    self.height,
                    self.width,
                    self.conv_channels.len()
                ));
            }
        }
        if !(self.dt > 0.0 && self.dt.is_finite()) {
            return Err(format!("model.dt must be positive, got {}", self.dt));
        }
        Ok(())
    }
}

/// Output size of a kernel-4, stride-2, padding-1 convolution.
pub fn conv_out(size: usize) -> usize {
    (size + 2).saturating_sub(4) / 2 + 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conv_out_halves_with_kernel_4_stride_2_padding_1() {
        assert_eq!(conv_out(64), 32);
        assert_eq!(conv_out(5), 2);
        assert_eq!(conv_out(2), 1);
    }
}
