//! How the library's enums are spelled on the command line. The types themselves know nothing of
//! clap (and, living in the library, cannot implement its `ValueEnum` here): each gets [`Named`], and
//! an argument takes it with `value_parser = parser::<T>()`. The names are the same as in config
//! files and checkpoints (serde's lowercase).

use cknet::config::{PlateauMetric, Preset};
use cknet::data::Split;
use cknet::env::EnvKind;
use cknet::goal::PlannerKind;
use cknet::model::{EncoderKind, LatentActivation};
use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};

/// A library enum as the command line names it.
pub trait Named: Sized + Clone + Send + Sync + 'static {
    fn variants() -> &'static [Self];
    /// Its name on the command line, with help where the name does not say it all.
    fn value(&self) -> PossibleValue;
}

/// The value parser of a [`Named`] enum: one of its names (clap lists them when a value is wrong).
pub fn parser<T: Named>() -> impl TypedValueParser<Value = T> {
    PossibleValuesParser::new(T::variants().iter().map(Named::value)).map(|name| {
        T::variants()
            .iter()
            .find(|v| v.value().get_name() == name)
            .expect("the parser accepts only the variants' names")
            .clone()
    })
}

/// `impl Named for T` from its variants, each with its command-line name and optional help.
macro_rules! value_enum {
    ($ty:ident { $($variant:ident => $name:literal $(: $help:literal)?),+ $(,)? }) => {
        impl Named for $ty {
            fn variants() -> &'static [Self] {
                &[$($ty::$variant),+]
            }

            fn value(&self) -> PossibleValue {
                match self {
                    $($ty::$variant => PossibleValue::new($name)$(.help($help))?),+
                }
            }
        }
    };
}

value_enum!(EnvKind {
    CartPole => "cartpole",
    MountainCar => "mountaincar",
});

value_enum!(Split {
    Train => "train",
    Val => "val",
    Test => "test",
});

value_enum!(Preset {
    Cartpole => "cartpole",
    Mountaincar => "mountaincar",
    Tiny => "tiny",
});

value_enum!(EncoderKind {
    Deterministic => "deterministic": "The MLP outputs the latent directly",
    Variational => "variational": "The MLP outputs mean and ln σ; training samples (eq. 5), inference uses the mean",
});

value_enum!(PlateauMetric {
    Val => "val": "The data terms of the loss on the validation windows",
    LongLatent => "long-latent": "The long-horizon latent MAE (needs --long-val-steps)",
    LongObject => "long-object": "The long-horizon share of windows with the object off by more than 3 px",
});

value_enum!(PlannerKind {
    Lqr => "lqr": "Infinite-horizon LQR on (A, B) with the cost on the read-out (quadratic goals only)",
    Cem => "cem": "Cross-entropy sampling MPC over candidate control sequences (any goal)",
    Mpc => "mpc": "Box-constrained linear MPC solved as a QP (quadratic goals only)",
});

value_enum!(LatentActivation {
    None => "none",
    Tanh => "tanh",
});

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line accepts exactly the names the config files and checkpoints use.
    #[test]
    fn command_line_names_are_the_serde_names() {
        fn check<T: Named + serde::Serialize>() {
            for v in T::variants() {
                let cli = v.value().get_name().to_string();
                assert_eq!(serde_json::to_value(v).unwrap(), cli.as_str());
                let parsed = parser::<T>()
                    .parse_ref(&clap::Command::new("t"), None, std::ffi::OsStr::new(&cli))
                    .unwrap();
                assert_eq!(serde_json::to_value(parsed).unwrap(), cli.as_str());
            }
        }
        check::<EnvKind>();
        check::<PlannerKind>();
        check::<Split>();
        check::<EncoderKind>();
        check::<LatentActivation>();
        check::<PlateauMetric>();
        for p in Preset::variants() {
            let name = p.value().get_name().to_string();
            assert!(p.config().name.starts_with(&name), "{name}");
        }
    }
}
