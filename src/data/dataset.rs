//! The dataset file format (safetensors) and a zero-copy window reader over a memory map.

use super::{Error, Result};
use crate::env::{EnvKind, Preprocess};
use crate::system::SystemSpec;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const FORMAT_NAME: &str = "cknet-dataset";
pub const FORMAT_VERSION: u32 = 2;
/// Version 1 named a built-in simulator (`env`) where version 2 describes the system (`system`);
/// both read.
pub const OLDEST_READABLE_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Test, Split::Val, Split::Train];

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    pub fn file_in(self, dir: &Path) -> PathBuf {
        dir.join(format!("{}.safetensors", self.name()))
    }
}

/// What a split file says about itself (stored as JSON in the safetensors metadata).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetMeta {
    pub format_version: u32,
    /// Identifies the collection run: system, seed, episode count and frame size.
    pub dataset_id: String,
    /// The recorded system (version 1 files name a built-in simulator here, as `env`).
    #[serde(
        alias = "env",
        deserialize_with = "crate::system::deserialize_required"
    )]
    pub system: SystemSpec,
    pub split: Split,
    pub seed: u64,
    pub preprocess: Preprocess,
    pub control_dim: usize,
    pub state_dim: usize,
    pub episodes: usize,
    pub frames: usize,
    /// Frame period in seconds.
    pub dt: f64,
    /// How the controls were produced.
    pub controller: String,
    /// Held ±1 segments mixed into the controls, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub holds: Option<HoldSegments>,
    /// Paired branches appended to the train split (its last `2 · count` episodes), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pairs: Option<PairBranches>,
    /// The episodes' start states where they are not the reset distribution's (`cknet collect
    /// --start`'s spec).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<String>,
}

/// Pairs of episodes that start from one simulator state and differ only in the control: the first
/// `hold` steps push at +1 in one and at −1 in the other, then the same controller (with the same
/// noise) goes on in both. Both episodes of a pair share their first [`PairBranches::prefix`] frames,
/// so a window of any stack up to it starts from the same stacked state; the difference between the
/// two is the control's effect alone, which [`crate::train`]'s pair loss fits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairBranches {
    /// Pairs in the train split.
    pub count: usize,
    /// Steps after the branch point (fewer where a CartPole pole fell in either branch).
    pub steps: usize,
    /// Length range of the opposite holds, in steps (inclusive).
    pub min_hold: usize,
    pub max_hold: usize,
    /// Frames both episodes of a pair share, up to and including the branch point.
    pub prefix: usize,
}

impl PairBranches {
    /// Frames shared before the branch: the largest frame stack a pair serves.
    pub const PREFIX: usize = 4;

    /// Per-env lengths: MountainCar's car needs a long push to move many pixels; a CartPole pole
    /// pushed for more than about 10 steps falls before the controller can catch it.
    pub fn default_for(env: EnvKind, count: usize) -> Self {
        let (steps, min_hold, max_hold) = match env {
            EnvKind::MountainCar => (60, 30, 60),
            EnvKind::CartPole => (30, 4, 10),
        };
        Self {
            count,
            steps,
            min_hold,
            max_hold,
            prefix: Self::PREFIX,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if self.count == 0 {
            return Err(Error::Options("--pairs must be at least 1".into()));
        }
        if self.min_hold == 0 || self.min_hold > self.max_hold || self.max_hold > self.steps {
            return Err(Error::Options(format!(
                "--pair-hold range {}..={} must be non-empty and within --pair-steps {}",
                self.min_hold, self.max_hold, self.steps
            )));
        }
        Ok(())
    }

    /// The episode indices of pair `k` in a split of `episodes` episodes.
    pub fn episodes_of(&self, episodes: usize, k: usize) -> (usize, usize) {
        let first = episodes - 2 * self.count + 2 * k;
        (first, first + 1)
    }
}

/// Segments in which the control is held at +1 or −1 (chosen at random) instead of the controller's
/// action: they make the control's effect visible over a window (a MountainCar car moves many pixels
/// under a held push, and barely under the controller's noisy one). Recorded in the dataset metadata.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct HoldSegments {
    /// Expected share of steps inside a held segment, in (0, 1).
    pub share: f64,
    /// Segment length range in steps (inclusive).
    pub min_steps: usize,
    pub max_steps: usize,
}

impl HoldSegments {
    /// Per-env segment lengths: long enough to move the car across the MountainCar frame; short enough
    /// that a CartPole pole can be caught again.
    pub fn default_for(env: EnvKind, share: f64) -> Self {
        let (min_steps, max_steps) = match env {
            EnvKind::MountainCar => (30, 60),
            EnvKind::CartPole => (4, 10),
        };
        Self {
            share,
            min_steps,
            max_steps,
        }
    }

    pub fn validate(&self) -> Result<()> {
        if !(self.share > 0.0 && self.share < 1.0) {
            return Err(Error::Options(format!(
                "--hold-share must be in (0, 1), got {}",
                self.share
            )));
        }
        if self.min_steps == 0 || self.min_steps > self.max_steps {
            return Err(Error::Options(format!(
                "--hold-steps range {}..={} is empty",
                self.min_steps, self.max_steps
            )));
        }
        Ok(())
    }

    /// Per-step chance of starting a segment, so that `share` of the steps are held on average:
    /// segments of mean length m starting with chance p per free step hold p·m / (1 + p·m) of them.
    pub(super) fn start_chance(&self) -> f64 {
        let mean = (self.min_steps + self.max_steps) as f64 / 2.0;
        self.share / (mean * (1.0 - self.share))
    }
}

/// One recorded episode, as collection produces it.
#[derive(Debug, Clone, Default)]
pub struct EpisodeData {
    /// `T` frames of `H*W` bytes, concatenated.
    pub frames: Vec<u8>,
    /// `T - 1` controls of `n` values, concatenated.
    pub controls: Vec<f32>,
    /// `T` true states of `s` values, concatenated.
    pub states: Vec<f64>,
}

/// Serialises one split to bytes (the caller writes them atomically).
pub fn encode_split(meta: &DatasetMeta, episodes: &[EpisodeData]) -> Result<Vec<u8>> {
    let (h, w) = (meta.preprocess.height, meta.preprocess.width);
    let mut frames = Vec::new();
    let mut controls = Vec::new();
    let mut states = Vec::new();
    let mut offsets = vec![0i64];
    for ep in episodes {
        frames.extend_from_slice(&ep.frames);
        controls.extend(ep.controls.iter().flat_map(|v| v.to_le_bytes()));
        states.extend(ep.states.iter().flat_map(|v| v.to_le_bytes()));
        offsets.push((frames.len() / (h * w)) as i64);
    }
    let total = frames.len() / (h * w);
    let n_controls = total - episodes.len();
    let offset_bytes: Vec<u8> = offsets.iter().flat_map(|v| v.to_le_bytes()).collect();
    fn view(dtype: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>> {
        TensorView::new(dtype, shape, data).map_err(|e| Error::Options(e.to_string()))
    }
    let mut meta = meta.clone();
    meta.frames = total;
    meta.episodes = episodes.len();
    let tensors = vec![
        ("frames", view(Dtype::U8, vec![total, h, w], &frames)?),
        (
            "controls",
            view(Dtype::F32, vec![n_controls, meta.control_dim], &controls)?,
        ),
        (
            "states",
            view(Dtype::F64, vec![total, meta.state_dim], &states)?,
        ),
        (
            "episode_offsets",
            view(Dtype::I64, vec![episodes.len() + 1], &offset_bytes)?,
        ),
    ];
    let info = crate::tensorfile::metadata(
        FORMAT_NAME,
        &serde_json::to_value(&meta).expect("meta serialises"),
    );
    safetensors::serialize(tensors, Some(info)).map_err(|e| Error::Options(e.to_string()))
}

/// Writes one split into `dir` atomically; returns the bytes written.
pub fn write_split(dir: &Path, meta: &DatasetMeta, episodes: &[EpisodeData]) -> Result<u64> {
    let bytes = encode_split(meta, episodes)?;
    let path = meta.split.file_in(dir);
    crate::fsio::atomic_write(&path, &bytes).map_err(crate::fsio::at::<Error>(&path))?;
    Ok(bytes.len() as u64)
}

/// A split opened for reading: frames stay in the memory map, the small arrays are decoded.
pub struct Dataset {
    pub meta: DatasetMeta,
    pub path: PathBuf,
    mmap: memmap2::Mmap,
    frames_range: std::ops::Range<usize>,
    controls: Vec<f32>,
    states: Vec<f64>,
    offsets: Vec<usize>,
}

impl std::fmt::Debug for Dataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dataset")
            .field("path", &self.path)
            .field("meta", &self.meta)
            .finish()
    }
}

impl Dataset {
    /// Opens one split file of a dataset folder.
    pub fn open_split(dir: &Path, split: Split) -> Result<Self> {
        Self::open(&split.file_in(dir))
    }

    /// Opens and checks a split file: a truncated, foreign or inconsistent file is a [`Error::Format`].
    pub fn open(path: &Path) -> Result<Self> {
        let bad = |reason: String| Error::Format {
            path: path.to_path_buf(),
            reason,
        };
        let file = std::fs::File::open(path).map_err(crate::fsio::at::<Error>(path))?;
        // SAFETY: the map is read-only; cknet writes datasets by rename, never in place.
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(crate::fsio::at::<Error>(path))?;
        let crate::tensorfile::Header {
            header_len,
            meta: st_meta,
            payload: raw,
        } = crate::tensorfile::read_header(&mmap, FORMAT_NAME).map_err(bad)?;
        let found = raw.get("format_version").and_then(|v| v.as_u64());
        if !found
            .is_some_and(|v| (OLDEST_READABLE_VERSION as u64..=FORMAT_VERSION as u64).contains(&v))
        {
            return Err(Error::Version {
                path: path.to_path_buf(),
                found: found.map_or("none".into(), |v| v.to_string()),
                expected: FORMAT_VERSION,
            });
        }
        let meta: DatasetMeta =
            serde_json::from_value(raw).map_err(|e| bad(format!("meta: {e}")))?;
        let st = safetensors::SafeTensors::deserialize(&mmap).map_err(|e| bad(e.to_string()))?;
        let tensor = |name: &str, dtype: Dtype| {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("missing tensor '{name}'")))?;
            if t.dtype() != dtype {
                return Err(bad(format!(
                    "tensor '{name}' is {:?}, not {dtype:?}",
                    t.dtype()
                )));
            }
            Ok(t)
        };
        let (h, w) = (meta.preprocess.height, meta.preprocess.width);
        let frames = tensor("frames", Dtype::U8)?;
        if frames.shape().len() != 3 || frames.shape()[1] != h || frames.shape()[2] != w {
            return Err(bad(format!(
                "frames shape {:?} does not match {h}x{w}",
                frames.shape()
            )));
        }
        let total = frames.shape()[0];
        let data_start = 8 + header_len;
        let frames_offset = st_meta
            .tensors()
            .get("frames")
            .map(|info| info.data_offsets.0)
            .ok_or_else(|| bad("missing frames".into()))?;
        let frames_range = data_start + frames_offset..data_start + frames_offset + total * h * w;
        let controls: Vec<f32> = tensor("controls", Dtype::F32)?
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        let states: Vec<f64> = tensor("states", Dtype::F64)?
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        let offsets_i64: Vec<i64> = tensor("episode_offsets", Dtype::I64)?
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().expect("8 bytes")))
            .collect();
        let episodes = offsets_i64.len().saturating_sub(1);
        let monotone = offsets_i64.windows(2).all(|p| p[1] > p[0]);
        if offsets_i64.first() != Some(&0)
            || offsets_i64.last() != Some(&(total as i64))
            || !monotone
        {
            return Err(bad(
                "episode offsets are inconsistent with the frames".into()
            ));
        }
        if controls.len() != (total - episodes) * meta.control_dim
            || states.len() != total * meta.state_dim
        {
            return Err(bad("controls or states do not match the frame count".into()));
        }
        Ok(Self {
            meta,
            path: path.to_path_buf(),
            mmap,
            frames_range,
            controls,
            states,
            offsets: offsets_i64.into_iter().map(|v| v as usize).collect(),
        })
    }

    pub fn episodes(&self) -> usize {
        self.offsets.len() - 1
    }

    pub fn frame_size(&self) -> (usize, usize) {
        (self.meta.preprocess.height, self.meta.preprocess.width)
    }

    /// Refuses a split whose frames or controls are not what `model` takes: the one check that
    /// training, evaluation and read-out fitting make before they read windows.
    pub fn check_fits(&self, model: &crate::model::ModelConfig) -> Result<()> {
        let mismatch = |reason: String| Error::DoesNotFit {
            dataset: self.path.clone(),
            reason,
        };
        let (h, w) = self.frame_size();
        if (h, w) != (model.height, model.width) {
            return Err(mismatch(format!(
                "frames are {h}x{w}, the model takes {}x{} (set model.height/width or collect with --height/--width)",
                model.height, model.width
            )));
        }
        if model.controls != 0 && model.controls != self.meta.control_dim {
            return Err(mismatch(format!(
                "{} control values per step, the model takes {}",
                self.meta.control_dim, model.controls
            )));
        }
        Ok(())
    }

    /// Frames in episode `e`.
    pub fn episode_len(&self, e: usize) -> usize {
        self.offsets[e + 1] - self.offsets[e]
    }

    /// Frame `t` of episode `e` as `H*W` bytes, borrowed from the map.
    pub fn frame(&self, e: usize, t: usize) -> &[u8] {
        let (h, w) = self.frame_size();
        let i = self.offsets[e] + t;
        let start = self.frames_range.start + i * h * w;
        &self.mmap[start..start + h * w]
    }

    /// Frame `t` of episode `e` as values in [0, 1], as the model sees it.
    pub fn frame_unit(&self, e: usize, t: usize) -> Vec<f32> {
        self.frame(e, t).iter().map(|&p| p as f32 / 255.0).collect()
    }

    /// Control applied between frames `t` and `t + 1` of episode `e`.
    pub fn control(&self, e: usize, t: usize) -> &[f32] {
        let n = self.meta.control_dim;
        let i = self.offsets[e] - e + t;
        &self.controls[i * n..(i + 1) * n]
    }

    /// True state at frame `t` of episode `e`.
    pub fn state(&self, e: usize, t: usize) -> &[f64] {
        let s = self.meta.state_dim;
        let i = self.offsets[e] + t;
        &self.states[i * s..(i + 1) * s]
    }

    /// Every (episode, first frame) at which a window of `steps + stack` frames fits.
    pub fn window_starts(&self, steps: usize, stack: usize) -> Vec<(usize, usize)> {
        (0..self.episodes())
            .flat_map(|e| {
                let fits = (self.episode_len(e) + 1).saturating_sub(steps + stack);
                (0..fits).map(move |t| (e, t))
            })
            .collect()
    }

    /// Copies the window starting at frame `t` of episode `e` into `frames` (`steps + stack` frames,
    /// scaled to [0, 1]) and `controls` (`steps` rows). The control that moves stacked state `x_i` to
    /// `x_{i+1}` is the one applied after the newest frame of `x_i`, frame `t + stack - 1 + i`.
    pub fn fill_window(
        &self,
        (e, t): (usize, usize),
        steps: usize,
        stack: usize,
        frames: &mut [f32],
        controls: &mut [f32],
    ) {
        let (h, w) = self.frame_size();
        for (k, dst) in frames
            .chunks_exact_mut(h * w)
            .take(steps + stack)
            .enumerate()
        {
            for (d, &s) in dst.iter_mut().zip(self.frame(e, t + k)) {
                *d = s as f32 / 255.0;
            }
        }
        let n = self.meta.control_dim;
        for (i, dst) in controls.chunks_exact_mut(n).take(steps).enumerate() {
            dst.copy_from_slice(self.control(e, t + stack - 1 + i));
        }
    }
}
