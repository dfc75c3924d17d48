//! The arithmetic of the convolution layers on the CPU: which kernels a model's layers run.

use super::{onednn, Cknet, ModelConfig};
use candle_core::{Device, Result, Tensor};

/// The arithmetic of the convolution layers on the CPU.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Precision {
    /// f32 operands and sums, cknet's own im2col + gemm (the gemm crate): needs no library.
    #[default]
    #[serde(rename = "f32")]
    F32,
    /// f32 operands and sums on oneDNN's convolutions (its AVX-512 / AVX2 JIT kernels), but for
    /// the passes with a one- or two-channel image, which the built-in gemm does faster: the same
    /// arithmetic as `F32` up to the order of the sums, faster. Needs `libdnnl.so.2`.
    #[serde(rename = "f32-onednn")]
    F32Onednn,
    /// oneDNN's convolutions on operands rounded to bf16, sums in f32 (AVX512-BF16 or AMX-BF16
    /// where the CPU has them), but for the weight gradients on a CPU without AMX, which are f32
    /// ([`onednn::Compute::weight_gradient`]), and the passes with a one- or two-channel image,
    /// which take the built-in f32 gemm; weights, activations and gradients stay f32 between the
    /// layers. Needs `libdnnl.so.2`.
    #[serde(rename = "bf16")]
    Bf16,
}

impl Precision {
    pub const ALL: [Precision; 3] = [Precision::F32, Precision::F32Onednn, Precision::Bf16];

    /// Whether this precision can run here: the oneDNN ones say why not (the library is missing, or
    /// the CPU has no such convolutions: bf16 on a CPU without AVX-512).
    pub fn check_available(self) -> Result<()> {
        match self.onednn() {
            None => Ok(()),
            Some(compute) => onednn::supports(compute),
        }
    }

    /// The oneDNN precisions that run on this machine, for tests that compare them with f32: each
    /// one that cannot run is skipped with a notice naming `test`, unless the library itself is
    /// missing while `CKNET_REQUIRE_ONEDNN` is set (CI sets it where it installed the library): then
    /// this panics. A CPU without bf16 convolutions (no AVX-512) skips bf16 either way.
    #[doc(hidden)]
    pub fn onednn_ones_here(test: &str) -> Vec<Precision> {
        let required = std::env::var_os("CKNET_REQUIRE_ONEDNN").is_some();
        if let Err(e) = onednn::available() {
            assert!(!required, "{test}: CKNET_REQUIRE_ONEDNN is set but {e}");
            eprintln!("{test}: the oneDNN precisions skipped, {e}");
            return Vec::new();
        }
        let runs = |p: &Precision| match p.check_available() {
            Ok(()) => true,
            Err(e) => {
                eprintln!("{test}: {p} skipped, {e}");
                false
            }
        };
        Precision::ALL
            .into_iter()
            .filter(|p| p.onednn().is_some())
            .filter(runs)
            .collect()
    }

    /// The operand type of oneDNN's convolutions, or None for the built-in gemm path.
    pub(crate) fn onednn(self) -> Option<onednn::Compute> {
        match self {
            Precision::F32 => None,
            Precision::F32Onednn => Some(onednn::Compute::F32),
            Precision::Bf16 => Some(onednn::Compute::Bf16),
        }
    }

    fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F32Onednn => "f32-onednn",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("unknown precision {s:?}: f32, f32-onednn or bf16"))
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How far bf16's latents of [`probe`] may be from f32's, relative (the 2-norm of the difference
/// over f32's), for `auto` to run a model in bf16. bf16 keeps 8 bits of mantissa (a relative
/// rounding of 2⁻⁹ per operand) and the sums stay f32, so a network whose latents move by more
/// than 2 % is one whose figures bf16 would change.
pub const BF16_TOLERANCE: f32 = 0.02;

/// A precision as asked for on the command line: one by name, or `auto`, the fastest that runs
/// here and keeps the model's figures.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Requested {
    /// For a trained model ([`Requested::resolve_for_inference`]), bf16 where the CPU has bf16
    /// instructions (AVX512-BF16 or AMX-BF16) and the model's latents in bf16 are within
    /// [`BF16_TOLERANCE`] of f32's ([`Resolved::apply`]); else, and for training, oneDNN's f32
    /// convolutions where `libdnnl.so.2` loads and runs them; else the built-in f32.
    #[default]
    Auto,
    Fixed(Precision),
}

/// What a [`Requested`] precision is on this machine, and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Resolved {
    pub precision: Precision,
    /// One line for the startup log, `GetModelInfo` and the metrics.
    pub reason: String,
    /// `auto` chose bf16 for this CPU's bf16 instructions (named): each model still has to pass
    /// the check of [`Resolved::apply`], or runs f32-onednn.
    provisional: Option<&'static str>,
}

impl Default for Resolved {
    /// The built-in f32, as if asked for.
    fn default() -> Self {
        Precision::F32.into()
    }
}

impl From<Precision> for Resolved {
    /// A precision given by the caller, not checked here.
    fn from(precision: Precision) -> Self {
        Self {
            precision,
            reason: format!("{precision}, as asked"),
            provisional: None,
        }
    }
}

impl Requested {
    /// The precision to train or time in: `Auto` picks oneDNN's f32 where it runs, else the
    /// built-in f32 (never bf16: its rounding changes a training run's gradients, so training in
    /// it is asked for by name), and says why; a fixed one is checked to run here.
    pub fn resolve(self) -> Result<Resolved> {
        self.resolve_as(false)
    }

    /// The precision to serve or evaluate trained models in: as [`Requested::resolve`], but `Auto`
    /// takes bf16 where the CPU has bf16 instructions, provisionally: each model confirms it as it
    /// loads ([`Resolved::apply`]).
    pub fn resolve_for_inference(self) -> Result<Resolved> {
        self.resolve_as(true)
    }

    fn resolve_as(self, inference: bool) -> Result<Resolved> {
        match self {
            Requested::Fixed(precision) => {
                precision.check_available()?;
                Ok(precision.into())
            }
            Requested::Auto => {
                let f32_onednn = onednn::supports(onednn::Compute::F32);
                let bf16 = onednn::bf16_hardware()
                    .filter(|_| onednn::supports(onednn::Compute::Bf16).is_ok());
                Ok(auto_choice(f32_onednn, bf16, inference))
            }
        }
    }
}

/// `auto`'s pick from what this machine runs: oneDNN's f32 convolutions (or why not), the CPU's
/// bf16 instructions where oneDNN runs bf16 on them, and whether trained models are to run
/// (`inference`) or a model is to be trained.
fn auto_choice(
    f32_onednn: Result<()>,
    bf16_hardware: Option<&'static str>,
    inference: bool,
) -> Resolved {
    let (precision, reason, provisional) = match (f32_onednn, bf16_hardware) {
        (Ok(()), Some(hardware)) if inference => (
            Precision::Bf16,
            format!(
                "auto: oneDNN's bf16 convolutions ({hardware}), each model checked against f32 \
                 as it loads"
            ),
            Some(hardware),
        ),
        (Ok(()), hardware) => (
            Precision::F32Onednn,
            format!(
                "auto: oneDNN's f32 convolutions (libdnnl.so.2 loaded; the built-in f32's \
                 arithmetic, faster; {})",
                match hardware {
                    Some(_) => "bf16 only when asked for by name in training and benchmarks",
                    None => "no AVX512-BF16 or AMX-BF16 for bf16",
                }
            ),
            None,
        ),
        (Err(why), _) => (
            Precision::F32,
            format!(
                "auto: the built-in f32 convolutions (oneDNN: {why}; Debian's libdnnl2 gives the \
                 faster f32-onednn)"
            ),
            None,
        ),
    };
    Resolved {
        precision,
        reason,
        provisional,
    }
}

impl Resolved {
    /// Sets `net`'s convolutions to this precision and returns what they run and why. Where `auto`
    /// chose bf16, `net` first encodes [`probe`] in bf16 and in f32-onednn: it keeps bf16 if the
    /// latents are within [`BF16_TOLERANCE`], and runs f32-onednn otherwise, saying by how much
    /// bf16 missed.
    pub fn apply(&self, net: &mut Cknet) -> Result<Resolved> {
        let Some(hardware) = self.provisional else {
            net.set_precision(self.precision)?;
            return Ok(self.clone());
        };
        let gap = latent_gap(net, Precision::F32Onednn, Precision::Bf16)?;
        let settled = bf16_or_f32(hardware, gap);
        net.set_precision(settled.precision)?;
        Ok(settled)
    }
}

/// bf16 (on `hardware`) if its latents were `gap` from f32's, relative, within [`BF16_TOLERANCE`];
/// else f32-onednn. Either way the reason says the gap.
fn bf16_or_f32(hardware: &str, gap: f32) -> Resolved {
    let (precision, reason) = if gap <= BF16_TOLERANCE {
        let reason = format!(
            "auto: oneDNN's bf16 convolutions ({hardware}; the model's latents of the probe frames \
             {gap:.1e} from f32's, within {BF16_TOLERANCE})"
        );
        (Precision::Bf16, reason)
    } else {
        let reason = format!(
            "auto: oneDNN's f32 convolutions (bf16 on {hardware} put the model's latents of the \
             probe frames {gap:.1e} from f32's, beyond the {BF16_TOLERANCE} allowed)"
        );
        (Precision::F32Onednn, reason)
    };
    Resolved {
        precision,
        reason,
        provisional: None,
    }
}

/// Four fixed frame stacks of `config`'s input shape, `[stack, 4, H, W]` channel-major, pixels in
/// [0, 1]: a bright background with a dark disc that moves between the stacked frames, at four
/// places — the kind of image the encoders are trained on, the same on every machine.
pub fn probe(config: &ModelConfig, device: &Device) -> Result<Tensor> {
    let (c, n, h, w) = (config.stack, 4, config.height, config.width);
    let mut pixels = Vec::with_capacity(c * n * h * w);
    for frame in 0..c {
        for i in 0..n {
            let cy = h as f32 * (0.25 + 0.5 * (i / 2) as f32) + frame as f32;
            let cx = w as f32 * (0.25 + 0.5 * (i % 2) as f32) + 2.0 * frame as f32;
            let r = 0.15 * h.min(w) as f32 + 1.0;
            for y in 0..h {
                for x in 0..w {
                    let d = ((y as f32 - cy).powi(2) + (x as f32 - cx).powi(2)).sqrt();
                    pixels.push((0.1 + 0.9 * ((d - r) / 2.0).tanh().max(0.0)).min(1.0));
                }
            }
        }
    }
    Tensor::from_vec(pixels, (c, n, h, w), device)
}

/// The gap between `net`'s latents of [`probe`] in `other` and in `reference` precision, relative
/// to the reference's (2-norms); `net` is left in `other`.
pub fn latent_gap(net: &mut Cknet, reference: Precision, other: Precision) -> Result<f32> {
    let x = probe(&net.config, net.device())?;
    net.set_precision(reference)?;
    let expected = net.encode_cm(&x)?.mean;
    net.set_precision(other)?;
    let got = net.encode_cm(&x)?.mean;
    let norm = |t: &Tensor| -> Result<f32> { t.sqr()?.sum_all()?.sqrt()?.to_scalar() };
    Ok(norm(&(&got - &expected)?)? / norm(&expected)?.max(f32::MIN_POSITIVE))
}

impl std::str::FromStr for Requested {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(Requested::Auto),
            name => name
                .parse()
                .map(Requested::Fixed)
                .map_err(|_| format!("unknown precision {s:?}: auto, f32, f32-onednn or bf16")),
        }
    }
}

impl std::fmt::Display for Requested {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Requested::Auto => f.write_str("auto"),
            Requested::Fixed(p) => p.fmt(f),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_is_the_fastest_precision_that_runs_here_and_says_why() {
        let onednn = onednn::supports(onednn::Compute::F32).is_ok();
        let bf16 =
            onednn::bf16_hardware().is_some() && onednn::supports(onednn::Compute::Bf16).is_ok();
        let f32_here = if onednn {
            Precision::F32Onednn
        } else {
            Precision::F32
        };
        let training = Requested::Auto.resolve().unwrap();
        assert_eq!(training.precision, f32_here);
        assert_eq!(training.provisional, None);
        let inference = Requested::Auto.resolve_for_inference().unwrap();
        let expected = if onednn && bf16 {
            Precision::Bf16
        } else {
            f32_here
        };
        assert_eq!(inference.precision, expected);
        assert_eq!(inference.provisional.is_some(), expected == Precision::Bf16);
        for r in [&training, &inference] {
            assert!(r.reason.starts_with("auto: "), "{}", r.reason);
        }
        let fixed = Requested::Fixed(Precision::F32).resolve().unwrap();
        assert_eq!(fixed.precision, Precision::F32);
        assert_eq!(fixed.reason, "f32, as asked");
    }

    #[test]
    fn auto_takes_bf16_only_with_bf16_instructions_and_onednn() {
        let bf16 = auto_choice(Ok(()), Some("AVX512-BF16"), true);
        assert_eq!(bf16.precision, Precision::Bf16);
        assert_eq!(bf16.provisional, Some("AVX512-BF16"));
        assert!(bf16.reason.contains("AVX512-BF16"), "{}", bf16.reason);
        let training = auto_choice(Ok(()), Some("AVX512-BF16"), false);
        assert_eq!(training.precision, Precision::F32Onednn);
        assert!(
            training.reason.contains("asked for by name"),
            "{}",
            training.reason
        );
        for inference in [false, true] {
            let f32_onednn = auto_choice(Ok(()), None, inference);
            assert_eq!(f32_onednn.precision, Precision::F32Onednn);
            assert_eq!(f32_onednn.provisional, None);
            let missing = Err(candle_core::Error::msg("libdnnl.so.2 not found"));
            let built_in = auto_choice(missing, Some("AMX-BF16"), inference);
            assert_eq!(built_in.precision, Precision::F32);
            assert_eq!(built_in.provisional, None);
            assert!(
                built_in.reason.contains("libdnnl.so.2 not found"),
                "{}",
                built_in.reason
            );
        }
    }

    #[test]
    fn a_model_keeps_bf16_only_within_the_tolerance() {
        let kept = bf16_or_f32("AMX-BF16", 3e-3);
        assert_eq!(kept.precision, Precision::Bf16);
        assert!(kept.reason.contains("3.0e-3"), "{}", kept.reason);
        let edge = bf16_or_f32("AMX-BF16", BF16_TOLERANCE);
        assert_eq!(edge.precision, Precision::Bf16);
        let refused = bf16_or_f32("AMX-BF16", 0.05);
        assert_eq!(refused.precision, Precision::F32Onednn);
        assert!(refused.reason.contains("5.0e-2"), "{}", refused.reason);
        assert!(refused.reason.contains("beyond"), "{}", refused.reason);
        assert_eq!(refused.provisional, None);
    }

    /// The check's measure on the precisions this machine has: zero against itself, and
    /// f32-onednn's latents within f32 rounding of the built-in's (the same arithmetic).
    #[test]
    fn the_latent_gap_is_zero_for_the_same_arithmetic_and_small_for_f32_onednn() {
        let config = crate::config::Preset::Tiny.config().model;
        let vb = candle_nn::VarBuilder::from_varmap(
            &candle_nn::VarMap::new(),
            candle_core::DType::F32,
            &Device::Cpu,
        );
        let mut net = Cknet::new(vb, &config).unwrap();
        let x = probe(&config, &Device::Cpu).unwrap();
        assert_eq!(x.dims(), [config.stack, 4, config.height, config.width]);
        let (lo, hi) = (x.min_all().unwrap(), x.max_all().unwrap());
        let (lo, hi): (f32, f32) = (lo.to_scalar().unwrap(), hi.to_scalar().unwrap());
        assert!(lo >= 0.0 && hi <= 1.0 && hi - lo > 0.5, "{lo}..{hi}");
        let same = latent_gap(&mut net, Precision::F32, Precision::F32).unwrap();
        assert_eq!(same, 0.0);
        for p in Precision::onednn_ones_here("latent_gap") {
            let gap = latent_gap(&mut net, Precision::F32, p).unwrap();
            let bound = if p == Precision::F32Onednn {
                1e-4
            } else {
                BF16_TOLERANCE
            };
            assert!(gap < bound, "{p}: {gap}");
            assert_eq!(net.precision(), p);
        }
    }

    #[test]
    fn requested_precisions_parse_by_name() {
        assert_eq!("auto".parse::<Requested>(), Ok(Requested::Auto));
        for p in Precision::ALL {
            let requested: Requested = p.to_string().parse().unwrap();
            assert_eq!(requested, Requested::Fixed(p));
            assert_eq!(requested.to_string(), p.to_string());
        }
        let err = "f64".parse::<Requested>().unwrap_err();
        assert!(err.contains("auto, f32, f32-onednn or bf16"), "{err}");
    }
}
