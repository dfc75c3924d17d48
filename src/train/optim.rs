//! Adam, the same update as candle-nn's `AdamW` with weight decay 0 (the L2 term of eq. 15 is explicit in
//! the loss), but with its moments exposed so that a run can be resumed exactly.

use candle_core::{Result, Tensor, Var};
use std::collections::BTreeMap;

pub const BETA1: f64 = 0.9;
pub const BETA2: f64 = 0.999;
pub const EPS: f64 = 1e-8;

pub struct Adam {
    /// Variables by name, with their first and second moments.
    vars: Vec<(String, Var, Var, Var)>,
    pub step: usize,
}

impl Adam {
    pub fn new(vars: &BTreeMap<String, Var>) -> Result<Self> {
        let vars = vars
            .iter()
            .map(|(name, v)| {
                let zeros = || Var::zeros(v.shape(), v.dtype(), v.device());
                Ok((name.clone(), v.clone(), zeros()?, zeros()?))
            })
            .collect::<Result<_>>()?;
        Ok(Self { vars, step: 0 })
    }

    /// One update with learning rate `lr` from the gradients of the loss.
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 / (1.0 - BETA1.powi(t)), 1.0 / (1.0 - BETA2.powi(t)));
        for (_, var, m, v) in &self.vars {
            let Some(g) = grads.get(var) else { continue };
            let m_next = ((m.as_tensor() * BETA1)? + (g * (1.0 - BETA1))?)?;
            let v_next = ((v.as_tensor() * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?;
            let update = ((&m_next * c1)? / ((&v_next * c2)?.sqrt()? + EPS)?)?;
            var.set(&(var.as_tensor() - (update * lr)?)?)?;
            m.set(&m_next)?;
            v.set(&v_next)?;
        }
        Ok(())
    }

    /// Moments as `m.<name>` and `v.<name>`.
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (name, _, m, v) in &self.vars {
            out.insert(format!("m.{name}"), m.as_tensor().clone());
            out.insert(format!("v.{name}"), v.as_tensor().clone());
        }
        out
    }

    /// Restores moments saved by [`Self::state`]; every variable must be present with its shape.
    pub fn load_state(&mut self, state: &BTreeMap<String, Tensor>, step: usize) -> Result<()> {
        for (name, _, m, v) in &self.vars {
            for (prefix, var) in [("m", m), ("v", v)] {
                let key = format!("{prefix}.{name}");
                let t = state.get(&key).ok_or_else(|| {
                    candle_core::Error::msg(format!("optimizer state lacks {key}"))
                })?;
                var.set(t)?;
            }
        }
        self.step = step;
        Ok(())
    }
}
