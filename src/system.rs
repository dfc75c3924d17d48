//! What a dataset and a model know of the system they were recorded from: its name, its controls
//! (names and bounds) and the names of the recorded state columns.
//!
//! Nothing in it is tied to a built-in simulator: the two simulators in [`crate::env`] are two
//! producers of such descriptions ([`SystemSpec::builtin`]), `cknet import` another (from a user's
//! folder of frames and controls). The frame period and the preprocessing live beside it in the
//! dataset metadata and in the model config, as they always have.

use crate::env::EnvKind;
use serde::{Deserialize, Deserializer, Serialize};

/// One control input: its name and the interval the plant accepts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlSpec {
    pub name: String,
    pub low: f64,
    pub high: f64,
}

/// A system seen through a camera: what its controls are and which state columns were recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SystemSpec {
    /// A short name (`cartpole`, `pendulum`, `my-arm`): shown by the daemon's model info.
    pub name: String,
    /// One entry per control component, in order.
    pub controls: Vec<ControlSpec>,
    /// Names of the recorded state columns (may be empty: states are optional), in order.
    #[serde(default)]
    pub states: Vec<String>,
}

impl SystemSpec {
    /// The description of a built-in simulator (one control in [-1, 1]).
    pub fn builtin(env: EnvKind) -> Self {
        Self {
            name: env.name().to_string(),
            controls: vec![ControlSpec {
                name: match env {
                    EnvKind::CartPole => "force",
                    EnvKind::MountainCar => "push",
                }
                .into(),
                low: -1.0,
                high: 1.0,
            }],
            states: env.state_names().iter().map(|s| s.to_string()).collect(),
        }
    }

    /// The built-in simulator of this name, if there is one.
    pub fn builtin_kind(&self) -> Option<EnvKind> {
        self.name.parse().ok()
    }

    pub fn control_dim(&self) -> usize {
        self.controls.len()
    }

    /// The lower and upper control bounds, one per component.
    pub fn bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (
            self.controls.iter().map(|c| c.low).collect(),
            self.controls.iter().map(|c| c.high).collect(),
        )
    }

    /// Checks names and bounds; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        let name_ok = |s: &str| {
            !s.is_empty()
                && s.len() <= 64
                && s.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        };
        if !name_ok(&self.name) {
            return Err(format!(
                "system.name '{}' must be 1-64 characters of letters, digits, '_', '-' or '.'",
                self.name
            ));
        }
        for (i, c) in self.controls.iter().enumerate() {
            if !name_ok(&c.name) {
                return Err(format!(
                    "system.controls[{i}].name '{}' must be 1-64 characters of letters, digits, '_', '-' or '.'",
                    c.name
                ));
            }
            if !(c.low.is_finite() && c.high.is_finite() && c.low < c.high) {
                return Err(format!(
                    "system.controls[{i}] ({}): bounds [{}, {}] are not a finite interval",
                    c.name, c.low, c.high
                ));
            }
        }
        for (i, s) in self.states.iter().enumerate() {
            if !name_ok(s) {
                return Err(format!(
                    "system.states[{i}] '{s}' must be 1-64 characters of letters, digits, '_', '-' or '.'"
                ));
            }
        }
        let mut names: Vec<&str> = self.controls.iter().map(|c| c.name.as_str()).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            return Err(format!("system.controls: '{}' is named twice", w[0]));
        }
        let mut names: Vec<&str> = self.states.iter().map(String::as_str).collect();
        names.sort_unstable();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            return Err(format!("system.states: '{}' is named twice", w[0]));
        }
        Ok(())
    }
}

/// Reads a system description, or the name of a built-in simulator as files written before
/// descriptions existed stored it (`env = "mountaincar"`).
pub fn deserialize_or_builtin<'de, D: Deserializer<'de>>(
    d: D,
) -> Result<Option<SystemSpec>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum SpecOrName {
        Name(String),
        Spec(SystemSpec),
    }
    match Option::<SpecOrName>::deserialize(d)? {
        None => Ok(None),
        Some(SpecOrName::Spec(s)) => Ok(Some(s)),
        Some(SpecOrName::Name(n)) => n
            .parse::<EnvKind>()
            .map(|e| Some(SystemSpec::builtin(e)))
            .map_err(serde::de::Error::custom),
    }
}

/// As [`deserialize_or_builtin`], for a description that must be there.
pub fn deserialize_required<'de, D: Deserializer<'de>>(d: D) -> Result<SystemSpec, D::Error> {
    deserialize_or_builtin(d)?.ok_or_else(|| serde::de::Error::custom("system: missing"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_descriptions_are_valid_and_name_their_simulator() {
        for env in [EnvKind::CartPole, EnvKind::MountainCar] {
            let s = SystemSpec::builtin(env);
            s.validate().unwrap();
            assert_eq!(s.builtin_kind(), Some(env));
            assert_eq!(s.states.len(), env.state_dim());
            assert_eq!(s.bounds(), (vec![-1.0], vec![1.0]));
        }
    }

    #[test]
    fn bad_descriptions_name_the_field() {
        let mut s = SystemSpec::builtin(EnvKind::MountainCar);
        s.controls[0].high = f64::NAN;
        assert!(s.validate().unwrap_err().contains("system.controls[0]"));
        let mut s = SystemSpec::builtin(EnvKind::MountainCar);
        s.states[1] = "position".into();
        assert!(s.validate().unwrap_err().contains("named twice"));
        let mut s = SystemSpec::builtin(EnvKind::MountainCar);
        s.name = "has space".into();
        assert!(s.validate().unwrap_err().contains("system.name"));
    }

    #[test]
    fn a_builtin_name_or_a_description_is_read() {
        #[derive(Deserialize)]
        struct Holder {
            #[serde(default, deserialize_with = "deserialize_or_builtin")]
            system: Option<SystemSpec>,
        }
        let old: Holder = serde_json::from_str(r#"{"system": "cartpole"}"#).unwrap();
        assert_eq!(old.system, Some(SystemSpec::builtin(EnvKind::CartPole)));
        let spec = SystemSpec {
            name: "pendulum".into(),
            controls: vec![ControlSpec {
                name: "torque".into(),
                low: -2.0,
                high: 2.0,
            }],
            states: vec!["cos_theta".into()],
        };
        let new: Holder = serde_json::from_value(serde_json::json!({ "system": spec })).unwrap();
        assert_eq!(new.system, Some(spec));
        assert!(serde_json::from_str::<Holder>(r#"{"system": "pendulum"}"#).is_err());
        assert!(serde_json::from_str::<Holder>("{}")
            .unwrap()
            .system
            .is_none());
    }
}
