//! How the library's enums are spelled on the command line. The types themselves know nothing of
//! clap; the names are the same as in config files and checkpoints (serde's lowercase).

use crate::config::{PlateauMetric, Preset};
use crate::data::Split;
use crate::env::EnvKind;
use crate::goal::PlannerKind;
use crate::model::{EncoderKind, LatentActivation};
use clap::builder::PossibleValue;
use clap::ValueEnum;

/// `impl ValueEnum for T` from its variants, each with its command-line name and optional help.
macro_rules! value_enum {
    ($ty:ident { $($variant:ident => $name:literal $(: $help:literal)?),+ $(,)? }) => {
        impl ValueEnum for $ty {
            fn value_variants<'a>() -> &'a [Self] {
                &[$($ty::$variant),+]
            }

            fn to_possible_value(&self) -> Option<PossibleValue> {
                Some(match self {
                    $($ty::$variant => PossibleValue::new($name)$(.help($help))?),+
                })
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
        fn check<T: ValueEnum + serde::Serialize>() {
            for v in T::value_variants() {
                let cli = v.to_possible_value().unwrap().get_name().to_string();
                assert_eq!(serde_json::to_value(v).unwrap(), cli.as_str());
                assert!(T::from_str(&cli, false).is_ok());
            }
        }
        check::<EnvKind>();
        check::<PlannerKind>();
        check::<Split>();
        check::<EncoderKind>();
        check::<LatentActivation>();
        check::<PlateauMetric>();
        for p in Preset::value_variants() {
            let name = p.to_possible_value().unwrap().get_name().to_string();
            assert!(p.config().name.starts_with(&name), "{name}");
        }
    }
}
