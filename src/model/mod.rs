//! CKNet in candle: encoder, decoder and the Koopman linear system `z' = A z + B u`.
//!
//! Tensors here are f32. Images enter and leave channel-major (`[C, N, H, W]`, see [`conv`]); latents are
//! rows, `[N, L]`. The model code does no I/O and knows nothing of datasets, checkpoints or the wire.

pub mod config;
pub mod conv;
pub mod fused;
pub mod init;
pub mod koopman;
pub mod onednn;
pub mod precision;
mod rollout_simd;

pub use config::{EncoderKind, LatentActivation, ModelConfig};
pub use precision::{Precision, Requested as RequestedPrecision};

use candle_core::{Device, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};
use conv::{Conv2d, ConvGeometry, ConvTranspose2d};
use fused::Activation;

/// What the encoder returns for a batch.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// The latent: φ(x) for the deterministic encoder, μ(x) for the variational one. `[N, L]`.
    pub mean: Tensor,
    /// ln σ(x) of the variational encoder. `[N, L]`.
    pub log_sigma: Option<Tensor>,
}

impl Encoded {
    /// Eq. 5: `μ + exp(ln σ) ⊙ ξ` for the variational encoder (with `xi` ~ N(0, I) drawn by the caller,
    /// so that training stays reproducible), the latent itself otherwise.
    pub fn sample(&self, xi: &Tensor) -> Result<Tensor> {
        match &self.log_sigma {
            Some(ls) => self.mean.add(&ls.exp()?.mul(xi)?),
            None => Ok(self.mean.clone()),
        }
    }
}

/// Fully connected layers `fc{i}` from `widths[i]` to `widths[i + 1]`, PyTorch's initialisation.
fn mlp(vb: &VarBuilder, widths: &[usize]) -> Result<Vec<Linear>> {
    widths
        .windows(2)
        .enumerate()
        .map(|(i, w)| {
            let (fan_in, fan_out) = (w[0], w[1]);
            let vb = vb.pp(format!("fc{i}"));
            let init = conv::uniform_init(fan_in);
            let weight = vb.get_with_hints((fan_out, fan_in), "weight", init)?;
            let bias = vb.get_with_hints(fan_out, "bias", init)?;
            Ok(Linear::new(weight, Some(bias)))
        })
        .collect()
}

/// Convolutions (ReLU, no pooling), then an MLP to the latent.
#[derive(Debug, Clone)]
pub struct Encoder {
    convs: Vec<Conv2d>,
    mlp: Vec<Linear>,
    kind: EncoderKind,
    activation: LatentActivation,
    latent: usize,
}

impl Encoder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let mut convs = Vec::new();
        let mut channels = cfg.stack;
        for (i, &oc) in cfg.conv_channels.iter().enumerate() {
            convs.push(Conv2d::new(
                vb.pp(format!("conv{i}")),
                channels,
                oc,
                ConvGeometry::HALVING,
            )?);
            channels = oc;
        }
        let outputs = match cfg.encoder {
            EncoderKind::Deterministic => cfg.latent,
            EncoderKind::Variational => 2 * cfg.latent,
        };
        let widths: Vec<usize> = std::iter::once(cfg.flat_features())
            .chain(cfg.mlp_hidden.iter().copied())
            .chain(std::iter::once(outputs))
            .collect();
        let mlp = mlp(&vb, &widths)?;
        Ok(Self {
            convs,
            mlp,
            kind: cfg.encoder,
            activation: cfg.latent_activation,
            latent: cfg.latent,
        })
    }

    /// `x`: stacked frames `[c, N, H, W]`, values in [0, 1].
    pub fn forward_cm(&self, x: &Tensor) -> Result<Encoded> {
        let h = Conv2d::forward_stack(&self.convs, x, Activation::Relu)?;
        let n = h.dim(1)?;
        // Flatten each sample in NCHW order, as PyTorch's nn.Flatten would.
        let mut h = h.transpose(0, 1)?.contiguous()?.reshape((n, ()))?;
        let last = self.mlp.len() - 1;
        for (i, fc) in self.mlp.iter().enumerate() {
            h = fc.forward(&h)?;
            if i < last {
                h = h.relu()?;
            }
        }
        let squash = |t: Tensor| match self.activation {
            LatentActivation::None => Ok(t),
            LatentActivation::Tanh => t.tanh(),
        };
        Ok(match self.kind {
            EncoderKind::Deterministic => Encoded {
                mean: squash(h)?,
                log_sigma: None,
            },
            EncoderKind::Variational => Encoded {
                mean: squash(h.narrow(1, 0, self.latent)?)?,
                log_sigma: Some(h.narrow(1, self.latent, self.latent)?),
            },
        })
    }
}

/// The encoder's mirror: MLP (ReLU), transposed convolutions (ReLU, Sigmoid last) to `c'` channels.
#[derive(Debug, Clone)]
pub struct Decoder {
    mlp: Vec<Linear>,
    deconvs: Vec<ConvTranspose2d>,
    /// Output padding of each transposed convolution, so that sizes retrace the encoder's exactly.
    output_padding: Vec<(usize, usize)>,
    /// Shape of the first feature map, `(C, h, w)`.
    feature: (usize, usize, usize),
}

impl Decoder {
    pub fn new(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let widths: Vec<usize> = std::iter::once(cfg.latent)
            .chain(cfg.mlp_hidden.iter().rev().copied())
            .chain(std::iter::once(cfg.flat_features()))
            .collect();
        let mlp = mlp(&vb, &widths)?;
        let sizes = cfg.feature_sizes();
        let g = ConvGeometry::HALVING;
        let mut channels: Vec<usize> = vec![cfg.out_channels];
        channels.extend(
            cfg.conv_channels
                .iter()
                .take(cfg.conv_channels.len().saturating_sub(1)),
        );
        // Layer j maps sizes[j+1] → sizes[j] and channels conv_channels[j] → channels[j], deepest first.
        let layers = cfg.conv_channels.len();
        let mut deconvs = Vec::new();
        let mut output_padding = Vec::new();
        for (i, j) in (0..layers).rev().enumerate() {
            let (ic, oc) = (cfg.conv_channels[j], channels[j]);
            let last_bias = (j == 0).then_some(cfg.decoder_last_bias);
            deconvs.push(ConvTranspose2d::new(
                vb.pp(format!("deconv{i}")),
                ic,
                oc,
                g,
                last_bias,
            )?);
            let ((th, tw), (sh, sw)) = (sizes[j], sizes[j + 1]);
            output_padding.push((th - g.transpose_out(sh), tw - g.transpose_out(sw)));
        }
        let (fh, fw) = *sizes.last().expect("non-empty");
        let fc = cfg.conv_channels.last().copied().unwrap_or(cfg.stack);
        Ok(Self {
            mlp,
            deconvs,
            output_padding,
            feature: (fc, fh, fw),
        })
    }

    /// `z`: `[N, L]` → frames `[c', N, H, W]` in (0, 1).
    pub fn forward_cm(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = z.clone();
        for fc in &self.mlp {
            h = fc.forward(&h)?.relu()?;
        }
        let n = h.dim(0)?;
        let (c, fh, fw) = self.feature;
        let h = h.reshape((n, c, fh, fw))?.transpose(0, 1)?.contiguous()?;
        let last = self.deconvs.len().saturating_sub(1);
        let settings: Vec<_> = (self.output_padding.iter().enumerate())
            .map(|(i, &padding)| {
                let act = if i < last {
                    Activation::Relu
                } else {
                    Activation::Sigmoid
                };
                (padding, act)
            })
            .collect();
        let mut h = ConvTranspose2d::forward_stack(&self.deconvs, &settings, &h)?;
        if self.deconvs.is_empty() {
            h = candle_nn::ops::sigmoid(&h)?;
        }
        Ok(h)
    }
}

/// The whole network.
#[derive(Debug, Clone)]
pub struct Cknet {
    pub config: ModelConfig,
    pub encoder: Encoder,
    pub decoder: Decoder,
    /// System matrix A, `[L, L]`.
    pub a: Tensor,
    /// Control matrix B, `[L, n]`; `None` for unforced models (n = 0).
    pub b: Option<Tensor>,
}

/// Variable names of the Koopman matrices (the rest are `encoder.*` and `decoder.*`).
pub const A_NAME: &str = "koopman.A";
pub const B_NAME: &str = "koopman.B";

impl Cknet {
    pub fn new(vb: VarBuilder, config: &ModelConfig) -> Result<Self> {
        config.validate().map_err(candle_core::Error::msg)?;
        let l = config.latent;
        let koopman = vb.pp("koopman");
        // Small random entries; training code starts A near the identity (see `init::fresh_model`).
        let a = koopman.get_with_hints(
            (l, l),
            "A",
            Init::Randn {
                mean: 0.0,
                stdev: 0.01,
            },
        )?;
        let b = if config.controls > 0 {
            let stdev = 1.0 / (l as f64).sqrt();
            Some(koopman.get_with_hints(
                (l, config.controls),
                "B",
                Init::Randn { mean: 0.0, stdev },
            )?)
        } else {
            None
        };
        Ok(Self {
            config: config.clone(),
            encoder: Encoder::new(vb.pp("encoder"), config)?,
            decoder: Decoder::new(vb.pp("decoder"), config)?,
            a,
            b,
        })
    }

    pub fn device(&self) -> &Device {
        self.a.device()
    }

    /// The arithmetic of every convolution on the CPU; refuses a oneDNN precision where oneDNN
    /// cannot be loaded or has no such convolutions for this CPU, saying why.
    pub fn set_precision(&mut self, precision: Precision) -> Result<()> {
        precision.check_available()?;
        for conv in &mut self.encoder.convs {
            conv.set_precision(precision);
        }
        for deconv in &mut self.decoder.deconvs {
            deconv.set_precision(precision);
        }
        Ok(())
    }

    /// The arithmetic of the convolutions ([`Cknet::set_precision`]).
    pub fn precision(&self) -> Precision {
        let mut layers = self.encoder.convs.iter().map(|c| c.precision());
        layers.next().unwrap_or_default()
    }

    /// Promises that the weights will not change ([`conv::ConvLayer::keep_packed_weight`]): the
    /// oneDNN precisions then reorder each convolution's weight once, not on every call.
    pub fn keep_packed_weights(&mut self) {
        for conv in &mut self.encoder.convs {
            conv.keep_packed_weight();
        }
        for deconv in &mut self.decoder.deconvs {
            deconv.keep_packed_weight();
        }
    }

    /// Encodes stacked frames `[c, N, H, W]`.
    pub fn encode_cm(&self, x: &Tensor) -> Result<Encoded> {
        self.encoder.forward_cm(x)
    }

    /// Decodes latents `[N, L]` to `[c', N, H, W]`.
    pub fn decode_cm(&self, z: &Tensor) -> Result<Tensor> {
        self.decoder.forward_cm(z)
    }

    /// Eq. 11 for a batch: `z0` `[N, L]`, `controls` `[N, h, n]` (ignored when n = 0; pass `None`)
    /// → `[N, h + 1, L]` with `z0` first.
    pub fn rollout(
        &self,
        z0: &Tensor,
        controls: Option<&Tensor>,
        horizon: usize,
    ) -> Result<Tensor> {
        koopman::rollout(&self.a, self.b.as_ref(), z0, controls, horizon)
    }

    /// A `[L, L]` and B `[L, n]` as row-major f32 (B empty for unforced models).
    pub fn flat_matrices(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        let a = self.a.flatten_all()?.to_vec1()?;
        let b = match &self.b {
            Some(b) => b.flatten_all()?.to_vec1()?,
            None => vec![],
        };
        Ok((a, b))
    }

    /// Converts NCHW frames to the channel-major layout the model uses.
    pub fn to_channel_major(x: &Tensor) -> Result<Tensor> {
        x.transpose(0, 1)?.contiguous()
    }
}
