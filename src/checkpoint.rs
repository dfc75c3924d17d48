//! Checkpoint files: one safetensors file with every weight (A and B included), the full config and
//! the training provenance in its metadata. Written atomically.

use crate::analysis::Readout;
use crate::config::Config;
use crate::goal::DefaultTask;
use crate::model::Cknet;
use candle_core::{DType, Device, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

pub const FORMAT_NAME: &str = "cknet-checkpoint";
pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Io(#[from] crate::fsio::PathError),
    #[error("{path}: not a cknet checkpoint ({reason})")]
    Format { path: PathBuf, reason: String },
    #[error("{path}: the weights do not fit the config: {error}")]
    Mismatch {
        path: PathBuf,
        error: candle_core::Error,
    },
    #[error("{path}: tensor {tensor} has a non-finite value ({value}) at element {index}")]
    NonFinite {
        path: PathBuf,
        tensor: String,
        index: usize,
        value: f32,
    },
    /// The analysis of the weights' (A, B) failed (it refuses what it cannot decompose).
    #[error("analysis of (A, B): {0}")]
    Analysis(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Where a checkpoint came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Provenance {
    pub dataset_id: Option<String>,
    /// Optimiser steps taken.
    pub steps: usize,
    pub val_loss: Option<f64>,
    /// Seconds since the Unix epoch when the file was written.
    pub created_unix: u64,
    /// Training wall time so far, resumed segments included.
    pub wall_seconds: f64,
    pub cknet_version: String,
    /// The checkpoint whose weights started this run (`cknet train --init-from`), if any.
    #[serde(default)]
    pub init_from: Option<String>,
    /// Training stopped because the validation loss plateaued at the lowest allowed learning rate
    /// (`train.plateau`), not at a step budget or by hand.
    #[serde(default)]
    pub converged: bool,
}

#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub config: Config,
    pub provenance: Provenance,
    /// f32 tensors by variable name.
    pub tensors: BTreeMap<String, Tensor>,
    /// The task read-out `y = C z + d`, once fitted (`cknet readout`); training drops it, because it
    /// belongs to the encoder it was fitted on.
    pub readout: Option<Readout>,
    /// The model's own task on that read-out (`cknet task`, `cknet readout --task`): what the daemon
    /// plans for when a request names no goal. Dropped with the read-out.
    pub task: Option<DefaultTask>,
}

/// Serialises named f32 tensors with one metadata entry, `format` → `payload` as JSON (checkpoints and
/// optimiser state share this). A single entry keeps the bytes deterministic: safetensors writes its
/// metadata map in hash order.
pub fn encode_tensors(
    tensors: &BTreeMap<String, Tensor>,
    format: &str,
    payload: &serde_json::Value,
) -> Result<Vec<u8>> {
    let metadata = crate::tensorfile::metadata(format, payload);
    let mut bytes = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let data: Vec<f32> = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()?;
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        bytes.push((name.clone(), t.dims().to_vec(), raw));
    }
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(n, shape, raw)| {
            let v = TensorView::new(Dtype::F32, shape.clone(), raw).expect("sizes agree");
            (n.clone(), v)
        })
        .collect();
    Ok(safetensors::serialize(views, Some(metadata)).expect("in-memory serialisation"))
}

/// Parses named f32 tensors and the JSON payload of the `format` entry.
pub fn decode_tensors(
    path: &Path,
    bytes: &[u8],
    format: &str,
    device: &Device,
) -> Result<(BTreeMap<String, Tensor>, serde_json::Value)> {
    let bad = |reason: String| Error::Format {
        path: path.to_path_buf(),
        reason,
    };
    let payload = crate::tensorfile::read_header(bytes, format)
        .map_err(bad)?
        .payload;
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
    let mut tensors = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(bad(format!(
                "tensor {name} is {:?}, expected F32",
                view.dtype()
            )));
        }
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        // A NaN weight would serve garbage silently and a NaN in A hangs eigen-solvers: refuse it here.
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite {
                path: path.to_path_buf(),
                value: values[index],
                tensor: name,
                index,
            });
        }
        tensors.insert(name, Tensor::from_vec(values, view.shape(), device)?);
    }
    Ok((tensors, payload))
}

impl Checkpoint {
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut payload = serde_json::json!({
            "format_version": FORMAT_VERSION,
            "config": self.config,
            "provenance": self.provenance,
        });
        if let Some(readout) = &self.readout {
            payload["readout"] = serde_json::to_value(readout).expect("plain data");
        }
        if let Some(task) = &self.task {
            payload["task"] = serde_json::to_value(task).expect("plain data");
        }
        encode_tensors(&self.tensors, FORMAT_NAME, &payload)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_bytes()?;
        crate::fsio::atomic_write(path, &bytes).map_err(crate::fsio::at::<Error>(path))
    }

    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(crate::fsio::at::<Error>(path))?;
        Self::from_bytes(path, &bytes, device)
    }

    pub fn from_bytes(path: &Path, bytes: &[u8], device: &Device) -> Result<Self> {
        let bad = |reason: String| Error::Format {
            path: path.to_path_buf(),
            reason,
        };
        let (tensors, payload) = decode_tensors(path, bytes, FORMAT_NAME, device)?;
        let version = payload.get("format_version").and_then(|v| v.as_u64());
        if version != Some(FORMAT_VERSION as u64) {
            return Err(bad(format!(
                "format version {version:?}, this build reads {FORMAT_VERSION}"
            )));
        }
        let field = |k: &str| {
            payload
                .get(k)
                .cloned()
                .ok_or_else(|| bad(format!("no '{k}' entry")))
        };
        let config: Config =
            serde_json::from_value(field("config")?).map_err(|e| bad(format!("config: {e}")))?;
        config.validate().map_err(|e| bad(format!("config: {e}")))?;
        let provenance: Provenance = serde_json::from_value(field("provenance")?)
            .map_err(|e| bad(format!("provenance: {e}")))?;
        let readout: Option<Readout> = match payload.get("readout") {
            None => None,
            Some(v) => {
                let r: Readout =
                    serde_json::from_value(v.clone()).map_err(|e| bad(format!("readout: {e}")))?;
                r.validate(config.model.latent, config.model.controls)
                    .map_err(|e| bad(format!("readout: {e}")))?;
                Some(r)
            }
        };
        let task: Option<DefaultTask> = match (payload.get("task"), &readout) {
            (None, _) => None,
            (Some(_), None) => return Err(bad("a task without a read-out".into())),
            (Some(v), Some(r)) => {
                let t: DefaultTask =
                    serde_json::from_value(v.clone()).map_err(|e| bad(format!("task: {e}")))?;
                t.validate(&r.names)
                    .map_err(|e| bad(format!("task: {e}")))?;
                Some(t)
            }
        };
        let ckpt = Self {
            config,
            provenance,
            tensors,
            readout,
            task,
        };
        // Building the model checks every shape.
        ckpt.model(device).map_err(|e| match e {
            Error::Candle(error) => Error::Mismatch {
                path: path.to_path_buf(),
                error,
            },
            other => other,
        })?;
        Ok(ckpt)
    }

    /// The inference model built from these weights.
    pub fn model(&self, device: &Device) -> Result<Cknet> {
        let map: HashMap<String, Tensor> = self
            .tensors
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.to_device(device)?)))
            .collect::<candle_core::Result<_>>()?;
        let vb = candle_nn::VarBuilder::from_tensors(map, DType::F32, device);
        Ok(Cknet::new(vb, &self.config.model)?)
    }

    /// A randomly initialised checkpoint of `config` (seeded, as a fresh training run starts).
    pub fn fresh(config: Config, seed: u64) -> Result<Self> {
        let (vars, _) = crate::model::init::fresh_model(&config.model, seed, &Device::Cpu)?;
        let tensors = vars
            .data()
            .lock()
            .expect("var map lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
            .collect();
        Ok(Self {
            config,
            provenance: Provenance::default(),
            tensors,
            readout: None,
            task: None,
        })
    }

    pub fn parameter_count(&self) -> usize {
        self.tensors.values().map(|t| t.elem_count()).sum()
    }
}
