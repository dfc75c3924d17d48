//! The arithmetic of the convolution layers on the CPU: which kernels a model's layers run.

use super::onednn;
use candle_core::Result;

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

/// A precision as asked for on the command line: one by name, or `auto`, the fastest exact one that
/// runs here.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Requested {
    /// oneDNN's f32 convolutions where `libdnnl.so.2` loads and runs them, else the built-in f32.
    /// Never bf16: it rounds, so a user asks for it by name.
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
}

impl From<Precision> for Resolved {
    /// A precision given by the caller, not checked here.
    fn from(precision: Precision) -> Self {
        Self {
            precision,
            reason: format!("{precision}, as asked"),
        }
    }
}

impl Requested {
    /// The precision to run: `Auto` picks (and says why), a fixed one is checked to run here.
    pub fn resolve(self) -> Result<Resolved> {
        match self {
            Requested::Fixed(precision) => {
                precision.check_available()?;
                Ok(precision.into())
            }
            Requested::Auto => Ok(match onednn::supports(onednn::Compute::F32) {
                Ok(()) => Resolved {
                    precision: Precision::F32Onednn,
                    reason: "auto: oneDNN's f32 convolutions (libdnnl.so.2 loaded; the built-in \
                             f32's arithmetic, faster)"
                        .into(),
                },
                Err(why) => Resolved {
                    precision: Precision::F32,
                    reason: format!(
                        "auto: the built-in f32 convolutions (oneDNN: {why}; Debian's libdnnl2 \
                         gives the faster f32-onednn)"
                    ),
                },
            }),
        }
    }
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
    fn auto_is_onednn_f32_exactly_where_it_runs_and_says_why() {
        let resolved = Requested::Auto.resolve().unwrap();
        let onednn = onednn::supports(onednn::Compute::F32).is_ok();
        let expected = if onednn {
            Precision::F32Onednn
        } else {
            Precision::F32
        };
        assert_eq!(resolved.precision, expected);
        assert!(resolved.reason.starts_with("auto: "), "{}", resolved.reason);
        let fixed = Requested::Fixed(Precision::F32).resolve().unwrap();
        assert_eq!(fixed.precision, Precision::F32);
        assert_eq!(fixed.reason, "f32, as asked");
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
