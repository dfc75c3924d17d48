//! The models one daemon serves, by name: one checkpoint file (`--model`) or every `*.safetensors`
//! in a folder (`--model-dir`), each under its file's stem. A reload (a file that changed, appeared or
//! went, found by polling or on SIGHUP) loads the new checkpoints off the request path and then swaps
//! the whole catalogue at once; a call holds the [`Served`] it started with, so in-flight calls finish
//! on the model they began on. A file that fails to load leaves its previous version serving.

use super::error::ServeError;
use super::shape::ModelShape;
use crate::checkpoint::{self, Checkpoint};
use crate::control::RegulatorCache;
use crate::infer::Inference;
use crate::model::precision::Resolved;
use crate::model::Precision;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::SystemTime;

/// Distinct Plan tasks whose LQR solution the daemon keeps per model.
const REGULATOR_CACHE: usize = 16;

/// What a checkpoint file's name must end with to be served from a folder.
pub const EXTENSION: &str = "safetensors";

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Io(#[from] crate::fsio::PathError),
    /// The reason is in the message, not a `source`: a chain printer would repeat it.
    #[error("model `{name}`: {reason}")]
    Load {
        name: String,
        reason: Box<checkpoint::Error>,
    },
    #[error("{0}: no *.{EXTENSION} checkpoint in the folder")]
    Empty(PathBuf),
    #[error("--default-model `{name}` is not among the served models ({known})")]
    UnknownDefault { name: String, known: String },
    #[error("{}: not a checkpoint file name (it needs a UTF-8 stem)", .0.display())]
    BadName(PathBuf),
}

/// One served model and what the daemon keeps beside it.
pub struct Served {
    /// What requests call it (`model` field): the checkpoint file's stem.
    pub name: String,
    /// Hex SHA-256 of the checkpoint file's bytes as loaded.
    pub sha256: String,
    pub model: Arc<Inference>,
    pub shape: ModelShape,
    /// LQR solutions of recent Plan tasks on this model.
    pub regulators: Arc<RegulatorCache>,
    /// When this version was loaded (Unix seconds).
    pub loaded_unix: u64,
    /// The arithmetic its convolutions run in.
    pub precision: Precision,
    /// Why it runs in that one (`auto`'s choice for this machine and this model, or as asked).
    pub precision_reason: String,
    /// The file's length and modification time when read; a change means reload.
    stamp: Option<Stamp>,
}

impl Served {
    fn new(
        name: String,
        sha256: String,
        model: Arc<Inference>,
        stamp: Option<Stamp>,
        precision_reason: String,
    ) -> Self {
        Self {
            precision_reason,
            shape: ModelShape::of(&model.config),
            regulators: Arc::new(RegulatorCache::new(REGULATOR_CACHE)),
            loaded_unix: SystemTime::now()
                .duration_since(SystemTime::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs()),
            name,
            sha256,
            stamp,
            precision: model.net.precision(),
            model,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Stamp {
    len: u64,
    modified: Option<SystemTime>,
}

impl Stamp {
    fn of(path: &Path) -> std::io::Result<Self> {
        let meta = std::fs::metadata(path)?;
        Ok(Self {
            len: meta.len(),
            modified: meta.modified().ok(),
        })
    }
}

/// Where the checkpoints come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// Models handed over in memory (tests, benchmarks): never reloaded.
    Memory,
    /// One file.
    File(PathBuf),
    /// Every `*.safetensors` file directly in the folder.
    Dir(PathBuf),
}

/// What one reload did.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Reload {
    /// Models loaded anew (new files or changed ones), by name.
    pub loaded: Vec<String>,
    /// Models whose file went away (the default model is never removed).
    pub removed: Vec<String>,
    /// Files that did not load, with the reason; their previous version (if any) still serves.
    pub failed: Vec<(String, String)>,
}

impl Reload {
    pub fn changed(&self) -> bool {
        !self.loaded.is_empty() || !self.removed.is_empty()
    }
}

type Catalogue = BTreeMap<String, Arc<Served>>;

pub struct Repository {
    source: Source,
    default: String,
    /// The precision asked for the models loaded from disk (at start and on reload); each model
    /// settles its own from it ([`Resolved::apply`], kept in [`Served::precision_reason`]).
    precision: Resolved,
    current: RwLock<Arc<Catalogue>>,
    /// One reload at a time.
    reloading: Mutex<()>,
}

impl Repository {
    /// Serves `model` alone, under its config's name.
    pub fn single(model: Arc<Inference>) -> Self {
        let name = model.config.name.clone();
        Self::memory(vec![(name, model)]).expect("one model")
    }

    /// Serves in-memory models; the first is the default. `None` when the list is empty.
    pub fn memory(models: Vec<(String, Arc<Inference>)>) -> Option<Self> {
        let default = models.first()?.0.clone();
        let catalogue = models
            .into_iter()
            .map(|(name, model)| {
                let reason = format!("{}, as handed to the daemon", model.net.precision());
                let served = Served::new(name.clone(), String::new(), model, None, reason);
                (name, Arc::new(served))
            })
            .collect();
        Some(Self::with(Source::Memory, default, catalogue))
    }

    /// Loads one checkpoint file, its convolutions in `precision`.
    pub fn open_file(path: &Path, precision: impl Into<Resolved>) -> Result<Self, Error> {
        let precision = precision.into();
        let name = name_of(path)?;
        let served = load(&name, path, &precision)?;
        Ok(Self {
            precision,
            ..Self::with(
                Source::File(path.to_path_buf()),
                name.clone(),
                BTreeMap::from([(name, Arc::new(served))]),
            )
        })
    }

    /// Loads every checkpoint in `dir`; any that fails to load is an error here (at start-up an
    /// operator wants to know), unlike on reload. The default is `default`, or the only model, or
    /// the first by name.
    pub fn open_dir(
        dir: &Path,
        default: Option<&str>,
        precision: impl Into<Resolved>,
    ) -> Result<Self, Error> {
        let precision = precision.into();
        let mut catalogue = Catalogue::new();
        for path in checkpoint_files(dir)? {
            let name = name_of(&path)?;
            catalogue.insert(name.clone(), Arc::new(load(&name, &path, &precision)?));
        }
        let first = catalogue
            .keys()
            .next()
            .cloned()
            .ok_or_else(|| Error::Empty(dir.to_path_buf()))?;
        let default = match default {
            None => first,
            Some(name) if catalogue.contains_key(name) => name.to_string(),
            Some(name) => {
                return Err(Error::UnknownDefault {
                    name: name.to_string(),
                    known: names(&catalogue),
                })
            }
        };
        // Reloads load in the same precision as the start did.
        Ok(Self {
            precision,
            ..Self::with(Source::Dir(dir.to_path_buf()), default, catalogue)
        })
    }

    fn with(source: Source, default: String, catalogue: Catalogue) -> Self {
        Self {
            source,
            default,
            precision: Precision::F32.into(),
            current: RwLock::new(Arc::new(catalogue)),
            reloading: Mutex::new(()),
        }
    }

    /// The name requests get when they name none.
    pub fn default_name(&self) -> &str {
        &self.default
    }

    /// Whether there is anything to watch (a file or a folder).
    pub fn reloadable(&self) -> bool {
        !matches!(self.source, Source::Memory)
    }

    fn catalogue(&self) -> Arc<Catalogue> {
        // A poisoned lock only means a panic elsewhere while swapping a pointer: the map is whole.
        self.current
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    /// The model a request names (`""`: the default), or NOT_FOUND naming the known ones.
    pub fn get(&self, name: &str) -> Result<Arc<Served>, ServeError> {
        let name = if name.is_empty() { &self.default } else { name };
        let catalogue = self.catalogue();
        catalogue
            .get(name)
            .cloned()
            .ok_or_else(|| ServeError::ModelNotFound {
                name: super::error::truncate(name.to_string(), 128),
                known: names(&catalogue),
            })
    }

    /// The default model now.
    pub fn default_model(&self) -> Arc<Served> {
        self.get("").expect("the default model is never removed")
    }

    /// Every served model, by name.
    pub fn list(&self) -> Vec<Arc<Served>> {
        self.catalogue().values().cloned().collect()
    }

    /// Looks at the files again and loads what changed; blocking (a load takes up to a second).
    /// The catalogue is swapped once, after every load finished.
    pub fn reload(&self) -> Reload {
        let _one = self.reloading.lock().unwrap_or_else(|e| e.into_inner());
        let old = self.catalogue();
        let files = match &self.source {
            Source::Memory => return Reload::default(),
            Source::File(path) => Ok(vec![path.clone()]),
            Source::Dir(dir) => checkpoint_files(dir),
        };
        let mut report = Reload::default();
        let files = match files {
            Ok(files) => files,
            Err(e) => {
                report.failed.push((String::new(), e.to_string()));
                return report;
            }
        };
        let mut next = Catalogue::new();
        for path in files {
            let Ok(name) = name_of(&path) else { continue };
            let stamp = Stamp::of(&path).ok();
            if let Some(served) = old.get(&name) {
                if stamp.is_some() && served.stamp == stamp {
                    next.insert(name, served.clone());
                    continue;
                }
            }
            match load(&name, &path, &self.precision) {
                // A rewrite with the same bytes (touch, copy) keeps the loaded model and its caches.
                Ok(fresh) => match old.get(&name) {
                    Some(served) if served.sha256 == fresh.sha256 => {
                        let same = Served {
                            name: name.clone(),
                            sha256: served.sha256.clone(),
                            model: served.model.clone(),
                            shape: served.shape.clone(),
                            regulators: served.regulators.clone(),
                            loaded_unix: served.loaded_unix,
                            precision: served.precision,
                            precision_reason: served.precision_reason.clone(),
                            stamp: fresh.stamp,
                        };
                        next.insert(name, Arc::new(same));
                    }
                    _ => {
                        report.loaded.push(name.clone());
                        next.insert(name, Arc::new(fresh));
                    }
                },
                Err(e) => {
                    report.failed.push((name.clone(), e.to_string()));
                    if let Some(served) = old.get(&name) {
                        next.insert(name, served.clone());
                    }
                }
            }
        }
        for (name, served) in old.iter() {
            if !next.contains_key(name) {
                if *name == self.default {
                    // Never leave requests without a default: it stays until a new file appears.
                    next.insert(name.clone(), served.clone());
                } else {
                    report.removed.push(name.clone());
                }
            }
        }
        *self.current.write().unwrap_or_else(|e| e.into_inner()) = Arc::new(next);
        report
    }
}

/// `a, b, c`, for messages.
fn names(catalogue: &Catalogue) -> String {
    catalogue.keys().cloned().collect::<Vec<_>>().join(", ")
}

/// The name a checkpoint file is served under: its stem.
fn name_of(path: &Path) -> Result<String, Error> {
    path.file_stem()
        .and_then(|s| s.to_str())
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .ok_or_else(|| Error::BadName(path.to_path_buf()))
}

/// The `*.safetensors` files directly in `dir`, sorted (temporary files of atomic writes end in
/// `.tmp` and are skipped).
fn checkpoint_files(dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let entries = std::fs::read_dir(dir).map_err(crate::fsio::at::<Error>(dir))?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == EXTENSION))
        .collect();
    files.sort();
    Ok(files)
}

/// Reads, hashes and loads one checkpoint (hash and weights from the same bytes), its convolutions
/// in `precision` (where `auto` chose bf16, if this model passes its check: [`Resolved::apply`]).
fn load(name: &str, path: &Path, precision: &Resolved) -> Result<Served, Error> {
    let stamp = Stamp::of(path).ok();
    let bytes = std::fs::read(path).map_err(crate::fsio::at::<Error>(path))?;
    let sha256 = hex(ring::digest::digest(&ring::digest::SHA256, &bytes).as_ref());
    let model = Checkpoint::from_bytes(path, &bytes, &candle_core::Device::Cpu)
        .and_then(Inference::from_checkpoint)
        .and_then(|mut model| {
            let settled = precision.apply(&mut model.net)?;
            Ok((model, settled))
        })
        .map_err(|reason| Error::Load {
            name: name.to_string(),
            reason: Box::new(reason),
        })?;
    let (model, settled) = model;
    if settled != *precision {
        tracing::info!(model = name, precision = %settled.precision, "{}", settled.reason);
    }
    Ok(Served::new(
        name.to_string(),
        sha256,
        Arc::new(model),
        stamp,
        settled.reason,
    ))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_known_bytes() {
        let d = ring::digest::digest(&ring::digest::SHA256, b"abc");
        assert_eq!(
            hex(d.as_ref()),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
