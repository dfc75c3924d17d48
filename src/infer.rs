//! The inference core: a checkpoint made ready to encode, roll out, decode and read out, with no
//! transport. The daemon, `cknet eval` and `cknet bench` call it; none of them touches the network
//! or A and B directly.
//!
//! Layouts are the wire's and the dataset's: states `[N, c, H, W]` with values in [0, 1], latents rows
//! `[N, L]`, controls `[K, h, n]`, frames `[N, c', H, W]`. Everything is plain `f32` slices, so a
//! caller needs no candle.

use crate::analysis::{self, Readout, SystemFacts};
use crate::checkpoint::{self, Checkpoint, Provenance};
use crate::config::Config;
use crate::model::koopman::{Condensed, CondensedGains, LatentSystem};
use crate::model::Cknet;
use candle_core::{Device, Tensor};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// Latents decoded per candle call; the stop closure is asked between chunks.
const DECODE_CHUNK: usize = 64;
/// States encoded per candle call, for the temporaries' sake: a whole batch of 256 at once added
/// 352 MiB to the daemon's peak RSS, in chunks of 32 it adds 100 (`benches/job_memory.py`).
const ENCODE_CHUNK: usize = 32;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The caller's stop closure said so (a cancelled call, a passed deadline).
    #[error("stopped before the computation finished")]
    Stopped,
    /// A slice whose length does not fit the model; the message names it.
    #[error("{0}")]
    Shape(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

/// What the encoder says of a batch of states.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoding {
    /// `[N, L]`: φ(x), or μ(x) for variational models.
    pub mean: Vec<f32>,
    /// `[N, L]` ln σ² of variational models.
    pub log_variance: Option<Vec<f32>>,
}

/// A loaded model: the network, A and B as plain f32 for fast rollouts, and the analysis of (A, B),
/// computed once.
pub struct Inference {
    pub config: Config,
    pub provenance: Provenance,
    pub net: Cknet,
    pub parameters: usize,
    /// (A, B) as the daemon's rollouts use them.
    pub system: LatentSystem,
    pub facts: SystemFacts,
    /// The task read-out `y = C z + d`, if the checkpoint has one.
    pub readout: Option<Readout>,
    /// The model's own task on the read-out, if the checkpoint has one.
    pub task: Option<crate::goal::DefaultTask>,
    /// The condensed forms' gains of the horizons asked for lately ([`Self::condensed`]).
    gains: GainsCache,
}

/// Condensed gains per horizon and output, the most recently used first: a controller asks for
/// the same horizon call after call, and building them was most of such a call's compute (a
/// 64-candidate h = 120 `LATENT_SELECTION_LAST` Predict). Bounded in entries and bytes,
/// so that a client cycling through horizons costs at most what rebuilding did before.
#[derive(Default)]
struct GainsCache {
    entries: Mutex<Vec<CachedGains>>,
}

struct CachedGains {
    horizon: usize,
    /// `C` then `d` as the gains were built with (a changed read-out is a miss), or `None`.
    output: Option<Vec<f32>>,
    gains: Arc<CondensedGains>,
}

/// Horizons kept at once.
const GAINS_CACHE_ENTRIES: usize = 8;
/// Bytes the kept gains may hold together (h = 1000 with a two-output read-out takes about 8 MiB).
const GAINS_CACHE_BYTES: usize = 32 << 20;

impl GainsCache {
    fn get_or_build(
        &self,
        horizon: usize,
        output: Option<(&[f32], &[f32])>,
        build: impl FnOnce() -> CondensedGains,
    ) -> Arc<CondensedGains> {
        let key = output.map(|(c, d)| [c, d].concat());
        let lock = || self.entries.lock().unwrap_or_else(|e| e.into_inner());
        {
            let mut entries = lock();
            if let Some(i) = entries
                .iter()
                .position(|e| e.horizon == horizon && e.output == key)
            {
                let hit = entries.remove(i);
                let gains = hit.gains.clone();
                entries.insert(0, hit);
                return gains;
            }
        }
        // Built outside the lock: two calls missing at once both build, neither waits.
        let gains = Arc::new(build());
        if gains.bytes() <= GAINS_CACHE_BYTES {
            let mut entries = lock();
            entries.insert(
                0,
                CachedGains {
                    horizon,
                    output: key,
                    gains: gains.clone(),
                },
            );
            let mut total = 0;
            let keep = entries
                .iter()
                .take(GAINS_CACHE_ENTRIES)
                .take_while(|e| {
                    total += e.gains.bytes();
                    total <= GAINS_CACHE_BYTES
                })
                .count();
            entries.truncate(keep);
        }
        gains
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.entries.lock().unwrap_or_else(|e| e.into_inner()).len()
    }
}

impl Inference {
    pub fn load(path: &Path) -> checkpoint::Result<Self> {
        Self::from_checkpoint(Checkpoint::load(path, &Device::Cpu)?)
    }

    pub fn from_checkpoint(ckpt: Checkpoint) -> checkpoint::Result<Self> {
        let mut net = ckpt.model(&Device::Cpu)?;
        // A model that serves or is evaluated keeps its weights: the checkpoint's must not change
        // while it lives (a trainer scoring its current weights makes a new one each time).
        net.keep_packed_weights();
        let (a, b) = net.flat_matrices()?;
        let m = &ckpt.config.model;
        let (a64, b64) = analysis::matrices_from_rows(&a, &b, m.latent, m.controls);
        let facts = SystemFacts::of(a64, b64, m.dt, ckpt.config.train.rank_tolerance)
            .map_err(|e| checkpoint::Error::Analysis(e.to_string()))?;
        let system = LatentSystem::new(a, b, m.latent, m.controls);
        Ok(Self {
            parameters: ckpt.parameter_count(),
            config: ckpt.config,
            provenance: ckpt.provenance,
            net,
            system,
            facts,
            readout: ckpt.readout,
            task: ckpt.task,
            gains: GainsCache::default(),
        })
    }

    pub fn latent(&self) -> usize {
        self.config.model.latent
    }

    pub fn controls(&self) -> usize {
        self.config.model.controls
    }

    /// The model's own task, if its checkpoint has one.
    pub fn default_task(&self) -> Option<&crate::goal::DefaultTask> {
        self.task.as_ref()
    }

    /// Each control's bounds, from the system the model was trained on ([-1, 1] for a model whose
    /// checkpoint describes none).
    pub fn control_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        match &self.config.model.system {
            Some(s) if s.control_dim() == self.controls() => s.bounds(),
            _ => (vec![-1.0; self.controls()], vec![1.0; self.controls()]),
        }
    }

    /// Values in one input state, `c·H·W`.
    pub fn state_len(&self) -> usize {
        let m = &self.config.model;
        m.stack * m.height * m.width
    }

    /// Values in one decoded frame stack, `c'·H·W`.
    pub fn frame_len(&self) -> usize {
        let m = &self.config.model;
        m.out_channels * m.height * m.width
    }

    /// States `[N, c, H, W]` → latents.
    pub fn encode(&self, states: &[f32]) -> Result<Encoding> {
        let n = rows(states.len(), self.state_len(), "states")?;
        let m = &self.config.model;
        let mut out = Encoding {
            mean: Vec::with_capacity(n * self.latent()),
            log_variance: None,
        };
        for chunk in states.chunks(ENCODE_CHUNK * self.state_len()) {
            let rows = chunk.len() / self.state_len();
            let x =
                Tensor::from_slice(chunk, (rows, m.stack, m.height, m.width), self.net.device())?;
            let enc = self.net.encode_cm(&Cknet::to_channel_major(&x)?)?;
            out.mean.extend(enc.mean.flatten_all()?.to_vec1::<f32>()?);
            if let Some(ls) = enc.log_sigma {
                let log_variance = (ls * 2.0)?.flatten_all()?.to_vec1::<f32>()?;
                out.log_variance
                    .get_or_insert_with(|| Vec::with_capacity(n * self.latent()))
                    .extend(log_variance);
            }
        }
        Ok(out)
    }

    /// Latents `[N, L]` → frames `[N, c', H, W]`, in chunks; `stop` is asked before each chunk.
    pub fn decode(&self, latents: &[f32], stop: &dyn Fn() -> bool) -> Result<Vec<f32>> {
        let l = self.latent();
        let n = rows(latents.len(), l, "latents")?;
        let mut out = Vec::with_capacity(n * self.frame_len());
        for chunk in latents.chunks(DECODE_CHUNK * l) {
            if stop() {
                return Err(Error::Stopped);
            }
            let z = Tensor::from_slice(chunk, (chunk.len() / l, l), self.net.device())?;
            let frames = self.net.decode_cm(&z)?.transpose(0, 1)?.contiguous()?;
            out.extend(frames.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Rolls K starts `[K, L]` forward under controls `[K, h, n]`: `[K, h + 1, L]`, each start first.
    pub fn rollout(&self, starts: &[f32], controls: &[f32], horizon: usize) -> Result<Vec<f32>> {
        let k = rows(starts.len(), self.latent(), "starts")?;
        self.check_controls(k, controls, horizon)?;
        Ok(self.system.rollout(starts, controls, horizon))
    }

    /// The controls `[K, h, n]` of K starts, or a shape error naming them.
    pub fn check_controls(&self, k: usize, controls: &[f32], horizon: usize) -> Result<()> {
        let want = k * horizon * self.controls();
        if controls.len() != want {
            return Err(Error::Shape(format!(
                "controls: {} values, {k} starts × {horizon} steps × n = {} need {want}",
                controls.len(),
                self.controls()
            )));
        }
        Ok(())
    }

    /// K candidate control sequences `[K, h, n]` from one start `[L]`: `[K, h + 1, L]`.
    pub fn predict(
        &self,
        z0: &[f32],
        controls: &[f32],
        candidates: usize,
        horizon: usize,
    ) -> Result<Vec<f32>> {
        self.check_start(z0)?;
        let starts: Vec<f32> = z0
            .iter()
            .copied()
            .cycle()
            .take(candidates * z0.len())
            .collect();
        self.rollout(&starts, controls, horizon)
    }

    /// [`Self::predict`] with re-encoding (course correction): at every `every`-th step t < h each
    /// candidate's latent is replaced by the encoding of its own decoded state at t, the decoded
    /// newest frames of steps t − c + 1 ..= t (or the c frames decoded from z_t where the decoder
    /// gives all c), and the linear rollout goes on from there. A fixed (A, B) drifts in phase on a
    /// system whose motion is not linear; the encoder pulls the latent back onto the states it knows.
    /// `every` 0 is the plain rollout. Returns `[K, h + 1, L]` and the re-encoded steps.
    pub fn predict_reencoded(
        &self,
        z0: &[f32],
        controls: &[f32],
        (candidates, horizon): (usize, usize),
        every: usize,
        stop: &dyn Fn() -> bool,
    ) -> Result<(Vec<f32>, Vec<usize>)> {
        let mut latents = self.predict(z0, controls, candidates, horizon)?;
        let steps = self.reencoded_steps(horizon, every)?;
        let (l, n) = (self.latent(), self.controls());
        let (k, row) = (candidates, horizon + 1);
        for (i, &t) in steps.iter().enumerate() {
            let encoded = self.reencode(&latents, (k, row), t, stop)?;
            let end = steps.get(i + 1).copied().unwrap_or(horizon);
            // Steps t + 1 ..= end from the re-encoded latent, each candidate under its own controls.
            let segment: Vec<f32> = (0..k)
                .flat_map(|c| &controls[(c * horizon + t) * n..(c * horizon + end) * n])
                .copied()
                .collect();
            let rolled = self.rollout(&encoded, &segment, end - t)?;
            for c in 0..k {
                let at = (c * row + t) * l;
                let from = c * (end - t + 1) * l;
                latents[at..at + (end - t + 1) * l]
                    .copy_from_slice(&rolled[from..from + (end - t + 1) * l]);
            }
        }
        Ok((latents, steps))
    }

    /// The steps a rollout of `horizon` re-encodes every `every` steps: `every, 2·every, … < h`; an
    /// error where a step would need frames from before the start (a decoder that gives only the
    /// newest frame needs c − 1 steps behind each re-encoding).
    pub fn reencoded_steps(&self, horizon: usize, every: usize) -> Result<Vec<usize>> {
        if every == 0 {
            return Ok(Vec::new());
        }
        let m = &self.config.model;
        let behind = frames_behind(m.stack, m.out_channels);
        if every < behind {
            return Err(Error::Shape(format!(
                "reencode_every: {every} steps, the model stacks {} frames and decodes the newest: \
                 at least {behind}",
                m.stack
            )));
        }
        Ok((every..horizon).step_by(every).collect())
    }

    /// Each candidate's state at step `t` of trajectories `[K, row, L]`, decoded and encoded again:
    /// `[K, L]`.
    fn reencode(
        &self,
        latents: &[f32],
        (k, row): (usize, usize),
        t: usize,
        stop: &dyn Fn() -> bool,
    ) -> Result<Vec<f32>> {
        let (l, m) = (self.latent(), &self.config.model);
        // The latents whose decoded frames make the state: c of them (newest frame each) or one.
        let first = t - frames_behind(m.stack, m.out_channels);
        let picked: Vec<f32> = (0..k)
            .flat_map(|c| &latents[(c * row + first) * l..(c * row + t + 1) * l])
            .copied()
            .collect();
        // [K·(t + 1 − first), c', H, W] in candidate-major order: exactly K states [c, H, W].
        let states = self.decode(&picked, stop)?;
        Ok(self.encode(&states)?.mean)
    }

    /// MPC's condensed form of `horizon` steps from one start `z0` `[L]` ([`Condensed`]): any number
    /// of candidates' last states, and with `readouts` (where the model has a linear read-out) their
    /// read-outs along every step, each by one gemm and no rollout. Equal to [`Self::predict`]'s up to
    /// rounding. A second-order read-out is not linear in the controls: it gets no outputs here.
    /// Its candidates' controls must be `[K, h, n]` ([`Self::check_controls`]).
    pub fn condensed(&self, z0: &[f32], horizon: usize, readouts: bool) -> Result<Condensed> {
        self.check_start(z0)?;
        let narrow = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        let output = self
            .readout
            .as_ref()
            .filter(|r| readouts && !r.is_quadratic())
            .map(|r| (narrow(&r.c), narrow(&r.d)));
        let output = output.as_ref().map(|(c, d)| (c.as_slice(), d.as_slice()));
        let gains = self.gains.get_or_build(horizon, output, || {
            CondensedGains::new(&self.system, horizon, output)
        });
        Ok(gains.start(z0))
    }

    /// A start `[L]`, or a shape error.
    fn check_start(&self, z0: &[f32]) -> Result<()> {
        if z0.len() != self.latent() {
            return Err(Error::Shape(format!(
                "start: {} values, the latent has {}",
                z0.len(),
                self.latent()
            )));
        }
        Ok(())
    }
}

/// The steps behind a re-encoded step whose decoded frames make its state: c − 1 where the decoder
/// gives the newest of the c stacked frames, none where it gives all c.
pub fn frames_behind(stack: usize, out_channels: usize) -> usize {
    if out_channels == 1 {
        stack - 1
    } else {
        0
    }
}

/// How many rows of `width` values `len` holds; an error naming `what` if it is not a whole number.
fn rows(len: usize, width: usize, what: &str) -> Result<usize> {
    if width == 0 || !len.is_multiple_of(width) {
        return Err(Error::Shape(format!(
            "{what}: {len} values are not whole rows of {width}"
        )));
    }
    Ok(len / width)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    fn tiny() -> Inference {
        Inference::from_checkpoint(Checkpoint::fresh(Preset::Tiny.config(), 3).unwrap()).unwrap()
    }

    #[test]
    fn condensed_gains_are_kept_per_horizon_and_read_out() {
        let mut inf = tiny();
        let (l, n, k, h) = (inf.latent(), inf.controls(), 3, 7);
        let start = |s: f32| {
            (0..l)
                .map(|i| s * (i as f32 * 0.7).cos())
                .collect::<Vec<f32>>()
        };
        let u: Vec<f32> = (0..k * h * n).map(|i| (i as f32 * 0.37).sin()).collect();
        for (i, z0) in [start(0.1), start(-0.2)].iter().enumerate() {
            let fresh = Condensed::new(&inf.system, z0, h, None).last(&u, k);
            assert_eq!(
                inf.condensed(z0, h, false).unwrap().last(&u, k),
                fresh,
                "start {i}"
            );
            assert_eq!(inf.gains.len(), 1, "one horizon, one entry");
        }
        for horizon in 1..=GAINS_CACHE_ENTRIES + 3 {
            inf.condensed(&start(0.1), horizon, false).unwrap();
        }
        assert_eq!(inf.gains.len(), GAINS_CACHE_ENTRIES);
        // With a read-out the outputs are those of a form built for it; another read-out is another
        // entry, not the first one's outputs.
        let m = 2;
        let readout = |scale: f64| Readout {
            names: vec!["a".into(), "b".into()],
            latent: l,
            c: (0..m * l).map(|i| scale * (i as f64 * 0.3).sin()).collect(),
            d: vec![0.5, -1.0],
            r2: vec![1.0; m],
            formulas: vec![],
            samples: 1,
            fitted_on: "test".into(),
            quadratic: None,
            calibration: Vec::new(),
            filter: None,
        };
        let z0 = start(0.1);
        for scale in [1.0, -2.0] {
            inf.readout = Some(readout(scale));
            let r = inf.readout.as_ref().unwrap();
            let narrow = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            let (c, d) = (narrow(&r.c), narrow(&r.d));
            let fresh = Condensed::new(&inf.system, &z0, h, Some((&c, &d)));
            let got = inf.condensed(&z0, h, true).unwrap();
            assert_eq!(
                got.outputs(&u, k),
                fresh.outputs(&u, k),
                "read-out x{scale}"
            );
            assert_eq!(got.last(&u, k), fresh.last(&u, k));
        }
    }

    #[test]
    fn shapes_that_do_not_fit_are_errors_naming_the_input() {
        let inf = tiny();
        let err = inf.encode(&vec![0.5; inf.state_len() + 1]).unwrap_err();
        assert!(err.to_string().starts_with("states:"), "{err}");
        let err = inf.decode(&[0.0; 3], &|| false).unwrap_err();
        assert!(err.to_string().starts_with("latents:"), "{err}");
        let z0 = vec![0.0; inf.latent()];
        let err = inf.predict(&z0, &[0.0; 5], 2, 3).unwrap_err();
        assert!(err.to_string().starts_with("controls:"), "{err}");
    }

    #[test]
    fn reencoding_every_zero_is_the_plain_rollout_and_too_few_frames_behind_is_refused() {
        let inf = tiny();
        let (l, n, k, h) = (inf.latent(), inf.controls(), 2, 9);
        let z0: Vec<f32> = (0..l).map(|i| 0.2 * i as f32 - 0.3).collect();
        let u: Vec<f32> = (0..k * h * n).map(|i| (i as f32 * 0.61).sin()).collect();
        let plain = inf.predict(&z0, &u, k, h).unwrap();
        let (same, steps) = inf
            .predict_reencoded(&z0, &u, (k, h), 0, &|| false)
            .unwrap();
        assert_eq!((same, steps), (plain.clone(), vec![]));
        let (z, steps) = inf
            .predict_reencoded(&z0, &u, (k, h), 4, &|| false)
            .unwrap();
        assert_eq!(steps, vec![4, 8]);
        // The first four steps are untouched; the re-encoded ones are the encoder's.
        for c in 0..k {
            let at = c * (h + 1) * l;
            assert_eq!(z[at..at + 4 * l], plain[at..at + 4 * l]);
            assert_ne!(z[at + 4 * l..at + 5 * l], plain[at + 4 * l..at + 5 * l]);
        }
        assert!(matches!(
            inf.predict_reencoded(&z0, &u, (k, h), 4, &|| true),
            Err(Error::Stopped)
        ));
        // Three stacked frames, the newest decoded: a re-encoding needs two steps behind it.
        let mut config = Preset::Tiny.config();
        config.model.stack = 3;
        let three = Inference::from_checkpoint(Checkpoint::fresh(config, 3).unwrap()).unwrap();
        let err = three.reencoded_steps(h, 1).unwrap_err().to_string();
        assert!(
            err.starts_with("reencode_every: 1") && err.contains("at least 2"),
            "{err}"
        );
        assert_eq!(three.reencoded_steps(h, 2).unwrap(), vec![2, 4, 6, 8]);
    }

    #[test]
    fn decode_stops_when_asked_and_predict_repeats_the_start() {
        let inf = tiny();
        let z = vec![0.1; inf.latent() * 3];
        assert!(matches!(inf.decode(&z, &|| true), Err(Error::Stopped)));
        let frames = inf.decode(&z, &|| false).unwrap();
        assert_eq!(frames.len(), 3 * inf.frame_len());
        let (k, h, n) = (2, 4, inf.controls());
        let u: Vec<f32> = (0..k * h * n).map(|i| i as f32 * 0.1).collect();
        let traj = inf.predict(&z[..inf.latent()], &u, k, h).unwrap();
        assert_eq!(traj.len(), k * (h + 1) * inf.latent());
        assert_eq!(&traj[..inf.latent()], &z[..inf.latent()]);
        let second = (h + 1) * inf.latent();
        assert_eq!(&traj[second..second + inf.latent()], &z[..inf.latent()]);
    }
}
