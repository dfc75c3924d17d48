//! Seeded parameter initialisation: candle's CPU RNG cannot be seeded, so fresh models draw their
//! initial weights here, which makes a training run a function of its config and seed.

use super::{Cknet, ModelConfig, A_NAME};
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::{var_builder::SimpleBackend, Init, VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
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
