//! Built-in simulators of the two classic-control systems the paper uses, rendered to pixels.
//!
//! Physics follows Gymnasium's `CartPole-v1` (with a continuous force) and `MountainCarContinuous-v0`
//! constant for constant; [`Simulator::render`] draws the same 600×400 scene as Gymnasium's `rgb_array` mode, and
//! [`preprocess`] turns any RGB frame (simulated or from a camera) into the model's grayscale input.
//! Nothing here knows about models, datasets or the wire format.

pub mod cartpole;
pub mod mountaincar;
pub mod preprocess;
pub mod raster;
pub mod start;

use rand::RngCore;
use serde::{Deserialize, Serialize};

pub use cartpole::CartPole;
pub use mountaincar::MountainCar;
pub use preprocess::{CropBand, Preprocess};
pub use start::StartSpec;

/// Errors of the simulator layer.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{env} state needs {expected} values, got {got}")]
    StateLength {
        env: EnvKind,
        expected: usize,
        got: usize,
    },
    #[error("{env} state value {index} is not finite ({value})")]
    NonFiniteState {
        env: EnvKind,
        index: usize,
        value: f64,
    },
    #[error("control at step {step} is not finite ({value})")]
    NonFiniteControl { step: usize, value: f64 },
    #[error("unknown environment '{0}' (expected cartpole or mountaincar)")]
    UnknownEnv(String),
    #[error("invalid preprocessing: {0}")]
    Preprocess(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Which built-in simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvKind {
    CartPole,
    MountainCar,
}

impl std::fmt::Display for EnvKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for EnvKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "cartpole" => Ok(Self::CartPole),
            "mountaincar" => Ok(Self::MountainCar),
            _ => Err(Error::UnknownEnv(s.to_string())),
        }
    }
}

impl EnvKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::CartPole => "cartpole",
            Self::MountainCar => "mountaincar",
        }
    }

    /// Length of the true state vector.
    pub fn state_dim(self) -> usize {
        match self {
            Self::CartPole => 4,
            Self::MountainCar => 2,
        }
    }

    /// Both systems take one scalar control in [-1, 1].
    pub fn control_dim(self) -> usize {
        1
    }

    /// Frame period in seconds: `tau` for CartPole; Gymnasium's render rate (30 fps) for MountainCar,
    /// whose physics has no time unit of its own.
    pub fn dt(self) -> f64 {
        match self {
            Self::CartPole => cartpole::TAU,
            Self::MountainCar => 1.0 / 30.0,
        }
    }

    /// Names of the state components, in order.
    pub fn state_names(self) -> &'static [&'static str] {
        match self {
            Self::CartPole => &["x", "x_dot", "theta", "theta_dot"],
            Self::MountainCar => &["position", "velocity"],
        }
    }

    /// A fresh simulator in `state` (checked for length and finiteness).
    pub fn simulator(self, state: &[f64]) -> Result<Box<dyn Simulator>> {
        let expected = self.state_dim();
        if state.len() != expected {
            return Err(Error::StateLength {
                env: self,
                expected,
                got: state.len(),
            });
        }
        if let Some((index, &value)) = state.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(Error::NonFiniteState {
                env: self,
                index,
                value,
            });
        }
        Ok(match self {
            Self::CartPole => Box::new(CartPole::new([state[0], state[1], state[2], state[3]])),
            Self::MountainCar => Box::new(MountainCar::new(state[0], state[1])),
        })
    }

    /// A simulator in Gymnasium's reset distribution.
    pub fn reset(self, rng: &mut dyn RngCore) -> Box<dyn Simulator> {
        match self {
            Self::CartPole => Box::new(CartPole::reset(rng)),
            Self::MountainCar => Box::new(MountainCar::reset(rng)),
        }
    }

    /// The default preprocessing for this environment's frames (see [`preprocess`]).
    pub fn default_preprocess(self) -> Preprocess {
        match self {
            Self::CartPole => Preprocess::cartpole(),
            Self::MountainCar => Preprocess::mountaincar(),
        }
    }
}

/// What one step returned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    pub reward: f64,
    pub terminated: bool,
}

/// A simulated system with a scalar control.
pub trait Simulator: Send {
    fn kind(&self) -> EnvKind;
    /// The true state, widened to f64.
    fn state(&self) -> Vec<f64>;
    /// Advances one step with control `u` (clamped to [-1, 1]).
    fn step(&mut self, u: f64) -> StepOutcome;
    /// Gymnasium's `rgb_array` frame of the current state, 600×400.
    fn render(&self) -> image::RgbImage;
}

/// Uniform sample in [lo, hi).
pub(crate) fn uniform(rng: &mut dyn RngCore, lo: f64, hi: f64) -> f64 {
    // 53 random bits, as numpy's random() does.
    let unit = (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
    lo + (hi - lo) * unit
}
