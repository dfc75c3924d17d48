//! Start states other than Gymnasium's reset distribution: some components of the state drawn from a
//! range or a set, the rest from the reset, e.g. CartPole's hard starts
//! `theta=0.15|-0.15,theta_dot=-0.3:0.3,x_dot=-0.3:0.3,x=-0.5:0.5`.

use super::{uniform, EnvKind, Simulator};
use rand::RngCore;

/// How one state component is drawn.
#[derive(Debug, Clone, PartialEq)]
pub enum Draw {
    /// Uniform in `[lo, hi)`.
    Uniform(f64, f64),
    /// One of these values, each as likely.
    OneOf(Vec<f64>),
}

/// Components of the start state, by name, drawn as given; the others from the reset distribution.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StartSpec {
    pub draws: Vec<(String, Draw)>,
}

impl std::str::FromStr for StartSpec {
    type Err = String;

    /// `name=lo:hi` (uniform), `name=v` or `name=a|b|…` (one of them), comma-separated.
    fn from_str(s: &str) -> Result<Self, String> {
        let number = |v: &str, part: &str| {
            v.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("'{part}': '{}' is not a finite number", v.trim()))
        };
        let mut draws = Vec::new();
        for part in s.split(',').filter(|p| !p.trim().is_empty()) {
            let (name, value) = part
                .split_once('=')
                .ok_or_else(|| format!("'{part}' is not name=value (e.g. theta=-0.2:0.2)"))?;
            let draw = match value.split_once(':') {
                Some((lo, hi)) => {
                    let (lo, hi) = (number(lo, part)?, number(hi, part)?);
                    if lo > hi {
                        return Err(format!(
                            "'{part}': the range's low end is above its high end"
                        ));
                    }
                    Draw::Uniform(lo, hi)
                }
                None => Draw::OneOf(
                    value
                        .split('|')
                        .map(|v| number(v, part))
                        .collect::<Result<_, _>>()?,
                ),
            };
            draws.push((name.trim().to_string(), draw));
        }
        Ok(StartSpec { draws })
    }
}

impl std::fmt::Display for StartSpec {
    /// The spec as [`str::parse`] reads it.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (i, (name, draw)) in self.draws.iter().enumerate() {
            let sep = if i == 0 { "" } else { "," };
            match draw {
                Draw::Uniform(lo, hi) => write!(f, "{sep}{name}={lo}:{hi}")?,
                Draw::OneOf(values) => {
                    let values: Vec<String> = values.iter().map(f64::to_string).collect();
                    write!(f, "{sep}{name}={}", values.join("|"))?
                }
            }
        }
        Ok(())
    }
}

impl StartSpec {
    /// Checks every name against `env`'s state.
    pub fn validate(&self, env: EnvKind) -> Result<(), String> {
        for (name, _) in &self.draws {
            if !env.state_names().contains(&name.as_str()) {
                return Err(format!(
                    "{env} has no state component '{name}' (it has {})",
                    env.state_names().join(", ")
                ));
            }
        }
        Ok(())
    }

    /// A simulator of `env` in a start drawn from the reset distribution with these components
    /// replaced.
    pub fn reset(&self, env: EnvKind, rng: &mut dyn RngCore) -> Result<Box<dyn Simulator>, String> {
        self.validate(env)?;
        let mut state = env.reset(rng).state();
        for (name, draw) in &self.draws {
            let i = env
                .state_names()
                .iter()
                .position(|n| n == name)
                .expect("validated");
            state[i] = match draw {
                Draw::Uniform(lo, hi) => uniform(rng, *lo, *hi),
                Draw::OneOf(values) => values[(rng.next_u64() % values.len() as u64) as usize],
            };
        }
        env.simulator(&state).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn parses_ranges_sets_and_single_values() {
        let spec: StartSpec = "theta=0.15|-0.15, x=-0.5:0.5,x_dot=0.1".parse().unwrap();
        assert_eq!(
            spec.draws,
            vec![
                ("theta".into(), Draw::OneOf(vec![0.15, -0.15])),
                ("x".into(), Draw::Uniform(-0.5, 0.5)),
                ("x_dot".into(), Draw::OneOf(vec![0.1])),
            ]
        );
        assert_eq!(spec.to_string(), "theta=0.15|-0.15,x=-0.5:0.5,x_dot=0.1");
        assert_eq!(spec.to_string().parse::<StartSpec>().unwrap(), spec);
    }

    #[test]
    fn refuses_what_it_cannot_read_naming_the_part() {
        for (bad, says) in [
            ("theta", "not name=value"),
            ("theta=abc", "'abc' is not a finite number"),
            ("theta=1:0", "low end is above"),
            ("theta=nan", "not a finite number"),
        ] {
            let err = bad.parse::<StartSpec>().unwrap_err();
            assert!(err.contains(says), "{bad}: {err}");
        }
        let spec: StartSpec = "angle=0.1".parse().unwrap();
        let err = spec.validate(EnvKind::CartPole).unwrap_err();
        assert!(
            err.contains("no state component 'angle'") && err.contains("theta"),
            "{err}"
        );
    }

    #[test]
    fn drawn_components_keep_to_their_spec_and_the_rest_to_the_reset() {
        let spec: StartSpec = "theta=0.15|-0.15,theta_dot=-0.3:0.3".parse().unwrap();
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let mut signs = [0, 0];
        for _ in 0..200 {
            let s = spec.reset(EnvKind::CartPole, &mut rng).unwrap().state();
            // The simulator keeps its state in f32, as Gymnasium does.
            assert!((s[2].abs() - 0.15).abs() < 1e-6, "{s:?}");
            signs[(s[2] > 0.0) as usize] += 1;
            assert!((-0.3..0.3).contains(&s[3]), "{s:?}");
            // Gymnasium's reset: every component within ±0.05.
            assert!(s[0].abs() <= 0.05 && s[1].abs() <= 0.05, "{s:?}");
        }
        assert!(signs[0] > 60 && signs[1] > 60, "{signs:?}");
    }
}
