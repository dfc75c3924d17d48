//! Seeded parameter initialisation: candle's CPU RNG cannot be seeded, so fresh models draw their
//! initial weights here, which makes a training run a function of its config and seed.

use super::{Cknet, ModelConfig, A_NAME};
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use std::collections::BTreeMap;
use std::sync::Mutex;

/// A [`VarMap`] that fills missing variables from a seeded RNG.
struct SeededVarMap {
    vars: VarMap,
    rng: Mutex<StdRng>,
}

impl SimpleBackend for SeededVarMap {
    fn get(
        &self,
        shape: Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> Result<Tensor> {
        let mut data = self.vars.data().lock().expect("var map lock");
        if let Some(var) = data.get(name) {
            return Ok(var.as_tensor().clone());
        }
        let count = shape.elem_count();
        let mut rng = self.rng.lock().expect("rng lock");
        let values: Vec<f32> = match init {
            Init::Const(v) => vec![v as f32; count],
            Init::Uniform { lo, up } => (0..count)
                .map(|_| rng.random_range(lo..up) as f32)
                .collect(),
            Init::Randn { mean, stdev } => {
                let normal = Normal::new(mean, stdev).map_err(candle_core::Error::wrap)?;
                (0..count)
                    .map(|_| normal.sample(&mut *rng) as f32)
                    .collect()
            }
            Init::Kaiming { .. } => candle_core::bail!("{name}: Kaiming init is not used by cknet"),
        };
        let var = Var::from_tensor(&Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(tensor)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("{name}: no shape given for a fresh variable")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars
            .data()
            .lock()
            .expect("var map lock")
            .contains_key(name)
    }
}

/// A freshly initialised model and the variables it trains. A starts at `0.95·I + N(0, 0.01²)`: near
/// the identity, slightly contracting, so early rollouts neither vanish nor blow up.
pub fn fresh_model(config: &ModelConfig, seed: u64, device: &Device) -> Result<(VarMap, Cknet)> {
    let vars = VarMap::new();
    let backend = SeededVarMap {
        vars: vars.clone(),
        rng: Mutex::new(StdRng::seed_from_u64(seed)),
    };
    let vb = VarBuilder::from_backend(Box::new(backend), DType::F32, device.clone());
    let model = Cknet::new(vb, config)?;
    {
        let data = vars.data().lock().expect("var map lock");
        let a = &data[A_NAME];
        let eye = Tensor::eye(config.latent, DType::F32, device)?;
        a.set(&(a.as_tensor() + (eye * 0.95)?)?)?;
    }
    Ok((vars, model))
}

/// The weights of a trained model of `from` latent states placed into a fresh model of
/// `config.latent` > `from` states (`fresh`, e.g. from [`fresh_model`]), such that the wider model
/// computes what the narrower one did: its first `from` states are the old latent, A acts on them as
/// before and does not mix them with the new ones, and the decoder starts blind to the new states
/// (their columns zero). The new states' block of A keeps the fresh initialisation; their encoder
/// rows and rows of B are fresh ones rescaled to a tenth of the old rows' RMS, so that training has
/// something to grow them from but they start small against the trained states (at the fresh scale
/// B alone, 70 times the trained one on MountainCar, swamped the losses and undid the trained
/// encoder within 50 steps). A longer latent can then be fine-tuned from a converged shorter one
/// instead of trained from scratch.
pub fn widen_latent(
    old: &BTreeMap<String, Tensor>,
    fresh: &BTreeMap<String, Tensor>,
    config: &ModelConfig,
    from: usize,
) -> Result<BTreeMap<String, Tensor>> {
    let to = config.latent;
    if from >= to {
        candle_core::bail!("widening the latent needs more states than {from}, not {to}");
    }
    let encoder_out = format!("encoder.fc{}.", config.mlp_hidden.len());
    // The variational encoder's outputs are [μ, ln σ]: the old ln σ rows move past the new μ rows.
    let encoder_row = |i: usize| match config.encoder {
        super::EncoderKind::Variational if i >= from => i - from + to,
        _ => i,
    };
    let same = |i: usize| i;
    fresh
        .iter()
        .map(|(name, f)| {
            let o = old.get(name).ok_or_else(|| {
                candle_core::Error::msg(format!("the narrower model lacks {name}"))
            })?;
            let widened = if o.dims() == f.dims() {
                o.clone()
            } else if name.starts_with(&encoder_out) {
                embed(f, o, encoder_row, same, NewEntries::Small)?
            } else if name == "decoder.fc0.weight" || name == A_NAME {
                embed(f, o, same, same, NewEntries::Uncoupled)?
            } else if name == super::B_NAME {
                embed(f, o, same, same, NewEntries::Small)?
            } else {
                candle_core::bail!(
                    "{name}: shape {:?} in the narrower model, {:?} in the wider one; only the \
                     latent's own rows and columns may differ",
                    o.dims(),
                    f.dims()
                )
            };
            Ok((name.clone(), widened))
        })
        .collect()
}

/// The new states' encoder rows and rows of B start at this share of the old rows' RMS.
const NEW_TO_OLD_RMS: f64 = 0.1;

fn rms(values: &[f32]) -> f64 {
    let sum: f64 = values.iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    (sum / values.len().max(1) as f64).sqrt()
}

/// What a widened matrix holds outside the old entries.
#[derive(Clone, Copy)]
enum NewEntries {
    /// Zero where an old row meets a new column or the other way (the old states neither feed nor
    /// are fed by the new ones); the fresh values where a new row meets a new column.
    Uncoupled,
    /// The fresh values, all rescaled to [`NEW_TO_OLD_RMS`] of the old entries' RMS.
    Small,
}

/// `fresh` (a matrix, or a vector as one column) with `old`'s entry (i, j) at (`row(i)`, `col(j)`)
/// and the other entries as `new` says.
fn embed(
    fresh: &Tensor,
    old: &Tensor,
    row: impl Fn(usize) -> usize,
    col: impl Fn(usize) -> usize,
    new: NewEntries,
) -> Result<Tensor> {
    let as_matrix = |t: &Tensor| match t.dims() {
        [r] => Ok((*r, 1)),
        [r, c] => Ok((*r, *c)),
        d => Err(candle_core::Error::msg(format!(
            "cannot widen a tensor of shape {d:?}"
        ))),
    };
    let ((r, c), (r2, c2)) = (as_matrix(old)?, as_matrix(fresh)?);
    if (0..r).any(|i| row(i) >= r2) || (0..c).any(|j| col(j) >= c2) {
        candle_core::bail!("a [{r}, {c}] matrix does not fit into a [{r2}, {c2}] one");
    }
    let mut values: Vec<f32> = fresh.flatten_all()?.to_vec1()?;
    let mut old_row = vec![false; r2];
    let mut old_col = vec![false; c2];
    (0..r).for_each(|i| old_row[row(i)] = true);
    (0..c).for_each(|j| old_col[col(j)] = true);
    let old_values: Vec<f32> = old.flatten_all()?.to_vec1()?;
    // The entries `new` rescales (by `scale`, zero for the coupling ones).
    let rescaled = |k: usize| {
        let (old_r, old_c) = (old_row[k / c2], old_col[k % c2]);
        match new {
            NewEntries::Uncoupled => old_r != old_c,
            NewEntries::Small => !(old_r && old_c),
        }
    };
    let scale = match new {
        NewEntries::Uncoupled => 0.0,
        NewEntries::Small => {
            let new: Vec<f32> = (0..values.len())
                .filter(|&k| rescaled(k))
                .map(|k| values[k])
                .collect();
            (NEW_TO_OLD_RMS * rms(&old_values) / rms(&new).max(f64::MIN_POSITIVE)) as f32
        }
    };
    for (k, v) in values.iter_mut().enumerate() {
        if rescaled(k) {
            *v *= scale;
        }
    }
    for i in 0..r {
        for j in 0..c {
            values[row(i) * c2 + col(j)] = old_values[i * c + j];
        }
    }
    Tensor::from_vec(values, fresh.dims(), fresh.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;
    use crate::model::EncoderKind;
    use std::collections::HashMap;

    fn tensors_of(vars: &VarMap) -> BTreeMap<String, Tensor> {
        let data = vars.data().lock().expect("var map lock");
        data.iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    fn model_of(tensors: &BTreeMap<String, Tensor>, config: &ModelConfig) -> Cknet {
        let map: HashMap<String, Tensor> = tensors.clone().into_iter().collect();
        let vb = VarBuilder::from_tensors(map, DType::F32, &Device::Cpu);
        Cknet::new(vb, config).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    /// The widened model encodes, rolls out and decodes the old states as the old model did, for both
    /// encoder kinds, and its new states are not stuck at zero.
    #[test]
    fn a_widened_model_computes_what_the_narrower_one_did() {
        for kind in [EncoderKind::Deterministic, EncoderKind::Variational] {
            let mut narrow = Preset::Tiny.config().model;
            narrow.encoder = kind;
            let mut wide = narrow.clone();
            wide.latent = narrow.latent + 3;
            let (old_vars, old) = fresh_model(&narrow, 1, &Device::Cpu).unwrap();
            let (fresh_vars, _) = fresh_model(&wide, 2, &Device::Cpu).unwrap();
            let tensors = widen_latent(
                &tensors_of(&old_vars),
                &tensors_of(&fresh_vars),
                &wide,
                narrow.latent,
            )
            .unwrap();
            let new = model_of(&tensors, &wide);

            let dims = (narrow.stack, 3, narrow.height, narrow.width);
            let x = Tensor::rand(0f32, 1.0, dims, &Device::Cpu).unwrap();
            let (e_old, e_new) = (old.encode_cm(&x).unwrap(), new.encode_cm(&x).unwrap());
            let l = narrow.latent;
            let head = |t: &Tensor| t.narrow(1, 0, l).unwrap();
            assert!(max_diff(&e_old.mean, &head(&e_new.mean)) < 1e-6);
            if let (Some(a), Some(b)) = (&e_old.log_sigma, &e_new.log_sigma) {
                assert!(max_diff(a, &head(b)) < 1e-6, "{kind:?}: ln σ rows moved");
            }
            // The new states start small against the old ones, but not at zero (nothing would grow).
            let size = |t: &Tensor| {
                t.abs()
                    .unwrap()
                    .mean_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            };
            let tail = size(&e_new.mean.narrow(1, l, 3).unwrap());
            let head_size = size(&e_old.mean);
            assert!(
                tail > 1e-3 * head_size && tail < 0.5 * head_size,
                "{tail} vs {head_size}"
            );

            let u = Tensor::rand(-1f32, 1.0, (3, 5, 1), &Device::Cpu).unwrap();
            let r_old = old.rollout(&e_old.mean, Some(&u), 5).unwrap();
            let r_new = new.rollout(&e_new.mean, Some(&u), 5).unwrap();
            let r_head = r_new.narrow(2, 0, l).unwrap();
            assert!(
                max_diff(&r_old, &r_head) < 1e-5,
                "{kind:?}: A or B mixes states"
            );
            let flat = |r: &Tensor, w: usize| r.reshape((3 * 6, w)).unwrap();
            let d_old = old.decode_cm(&flat(&r_old, l)).unwrap();
            let d_new = new.decode_cm(&flat(&r_new, wide.latent)).unwrap();
            assert!(
                max_diff(&d_old, &d_new) < 1e-5,
                "{kind:?}: the decoder sees new states"
            );
        }
    }

    #[test]
    fn widening_refuses_a_shorter_latent_and_other_changes() {
        let narrow = Preset::Tiny.config().model;
        let (vars, _) = fresh_model(&narrow, 1, &Device::Cpu).unwrap();
        let t = tensors_of(&vars);
        let err = widen_latent(&t, &t, &narrow, narrow.latent).unwrap_err();
        assert!(err.to_string().contains("needs more states"), "{err}");
        let mut other = narrow.clone();
        other.latent += 2;
        other.mlp_hidden = vec![24];
        let (fresh, _) = fresh_model(&other, 2, &Device::Cpu).unwrap();
        let err = widen_latent(&t, &tensors_of(&fresh), &other, narrow.latent).unwrap_err();
        assert!(
            err.to_string().contains("only the latent's own rows"),
            "{err}"
        );
    }
}
