//! Pixel episode datasets: collection from the simulators, the on-disk format, and the window reader.
//!
//! A dataset is a folder with one safetensors file per split (`train`, `val`, `test`). Each holds
//! single preprocessed frames (`u8 [T, H, W]`), the controls (`f32 [T - E, n]`: an episode of `T_e`
//! frames has `T_e - 1` controls), the true states (`f64 [T, s]`) and the episode offsets into the
//! frames (`i64 [E + 1]`). Frame stacks of `c` channels are formed only when windows are read.

pub mod collect;
pub mod dataset;
pub mod import;

pub use collect::{collect, CollectOptions, CollectSummary};
pub use dataset::{Dataset, DatasetMeta, EpisodeData, Split};
pub use import::{import, ImportOptions, ImportSummary};

use std::path::PathBuf;

/// Errors of the data layer.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Io(#[from] crate::fsio::PathError),
    #[error("{path}: not a cknet dataset ({reason})")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: dataset format version {found}, this build reads versions 1 to {expected}")]
    Version {
        path: PathBuf,
        found: String,
        expected: u32,
    },
    #[error("dataset {dataset} does not fit the model: {reason}")]
    DoesNotFit { dataset: PathBuf, reason: String },
    /// Bad input to `cknet import`: the file (or folder) and what is wrong, with the row or frame.
    #[error("{}: {reason}", path.display())]
    Input { path: PathBuf, reason: String },
    #[error("invalid options: {0}")]
    Options(String),
    #[error(transparent)]
    Env(#[from] crate::env::Error),
}

pub type Result<T> = std::result::Result<T, Error>;
