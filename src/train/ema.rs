//! An exponential moving average of the learned weights (`train.ema_decay`): the model a run
//! validates and checkpoints, beside the raw weights the optimiser steps on.

use candle_core::{Result, Tensor, Var};
use std::collections::BTreeMap;

pub(super) struct WeightAverage {
    decay: f64,
    /// The average of each learned variable, by name (detached: no autograd history).
    average: BTreeMap<String, Tensor>,
}

impl WeightAverage {
    /// An average over `vars` that starts at `start` (the run's starting or checkpointed weights).
    pub fn new(
        decay: f64,
        vars: &BTreeMap<String, Var>,
        start: &BTreeMap<String, Tensor>,
    ) -> Result<Self> {
        let average = vars
            .keys()
            .map(|name| {
                let t = start.get(name).ok_or_else(|| {
                    candle_core::Error::msg(format!("the weight average lacks {name}"))
                })?;
                Ok((name.clone(), t.detach().copy()?))
            })
            .collect::<Result<_>>()?;
        Ok(Self { decay, average })
    }

    /// `w̄ ← d w̄ + (1 − d) w` for every variable, after an optimiser step.
    pub fn update(&mut self, vars: &BTreeMap<String, Var>) -> Result<()> {
        for (name, avg) in self.average.iter_mut() {
            let w = vars[name].as_tensor().detach();
            *avg = (avg.affine(self.decay, 0.0)? + w.affine(1.0 - self.decay, 0.0)?)?.detach();
        }
        Ok(())
    }

    /// Exchanges the variables' values with the average: twice is the identity.
    pub fn swap(&mut self, vars: &BTreeMap<String, Var>) -> Result<()> {
        for (name, avg) in self.average.iter_mut() {
            let var = &vars[name];
            let raw = var.as_tensor().detach().copy()?;
            var.set(avg)?;
            *avg = raw;
        }
        Ok(())
    }

    /// `tensors` with the averaged ones in place of the raw ones.
    pub fn overlay(&self, tensors: &mut BTreeMap<String, Tensor>) {
        for (name, avg) in &self.average {
            tensors.insert(name.clone(), avg.clone());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn vars(values: &[(&str, Vec<f32>)]) -> BTreeMap<String, Var> {
        values
            .iter()
            .map(|(n, v)| {
                let t = Tensor::new(v.as_slice(), &Device::Cpu).unwrap();
                (n.to_string(), Var::from_tensor(&t).unwrap())
            })
            .collect()
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.to_vec1().unwrap()
    }

    #[test]
    fn the_average_follows_the_weights_and_a_double_swap_restores_them() {
        let v = vars(&[("a", vec![1.0, 2.0]), ("b", vec![0.0])]);
        let start: BTreeMap<_, _> = v
            .iter()
            .map(|(n, var)| (n.clone(), var.as_tensor().clone()))
            .collect();
        let mut avg = WeightAverage::new(0.75, &v, &start).unwrap();
        // The start is copied: moving the variables does not move the average.
        v["a"]
            .set(&Tensor::new(&[5.0f32, 6.0], &Device::Cpu).unwrap())
            .unwrap();
        v["b"]
            .set(&Tensor::new(&[4.0f32], &Device::Cpu).unwrap())
            .unwrap();
        avg.update(&v).unwrap();
        let mut out = BTreeMap::new();
        avg.overlay(&mut out);
        assert_eq!(values(&out["a"]), vec![2.0, 3.0]);
        assert_eq!(values(&out["b"]), vec![1.0]);
        avg.update(&v).unwrap();
        avg.overlay(&mut out);
        assert_eq!(values(&out["a"]), vec![2.75, 3.75]);

        avg.swap(&v).unwrap();
        assert_eq!(values(v["a"].as_tensor()), vec![2.75, 3.75]);
        assert_eq!(values(v["b"].as_tensor()), vec![1.75]);
        avg.swap(&v).unwrap();
        assert_eq!(values(v["a"].as_tensor()), vec![5.0, 6.0]);
        assert_eq!(values(v["b"].as_tensor()), vec![4.0]);
        avg.overlay(&mut out);
        assert_eq!(values(&out["b"]), vec![1.75]);
    }

    #[test]
    fn a_start_without_a_learned_variable_is_an_error_naming_it() {
        let v = vars(&[("a", vec![1.0]), ("koopman.a", vec![0.5])]);
        let start: BTreeMap<_, _> = [("a".to_string(), v["a"].as_tensor().clone())].into();
        let err = WeightAverage::new(0.9, &v, &start)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("koopman.a"), "{err}");
    }
}
