//! What validation knows of a served model: its input geometry, latent and control sizes and image
//! preprocessing.

use crate::env::Preprocess;

/// The model's input geometry.
#[derive(Debug, Clone, Copy)]
pub struct InputGeometry {
    pub stack: usize,
    pub height: usize,
    pub width: usize,
}

/// Everything validation needs to know about the served model.
#[derive(Debug, Clone)]
pub struct ModelShape {
    pub input: InputGeometry,
    pub latent: usize,
    pub controls: usize,
    pub out_channels: usize,
    pub preprocess: Option<Preprocess>,
}

impl ModelShape {
    pub fn of(config: &crate::config::Config) -> Self {
        let m = &config.model;
        Self {
            input: InputGeometry {
                stack: m.stack,
                height: m.height,
                width: m.width,
            },
            latent: m.latent,
            controls: m.controls,
            out_channels: m.out_channels,
            preprocess: m.preprocess,
        }
    }

    pub(crate) fn frame_values(&self) -> usize {
        self.out_channels * self.input.height * self.input.width
    }
}
