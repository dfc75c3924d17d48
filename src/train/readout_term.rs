//! The read-out term (`train.readout_weight`, `cknet train --readout-weight`): asks the encoder for
//! the recorded state through a fixed task read-out `y = C z + d`, the one `cknet readout` fitted
//! on the `--init-from` checkpoint, where the data records the state.
//!
//! The paper's loss asks the latent to predict the frames; a regulator on the read-out needs the
//! state in it linearly, and the encoders trained on frames alone hold a swinging pole's angle and
//! rate at R² 0.83 and 0.67 (docs/NOTES.md, "Hard starts"). Each output's error is measured in
//! units of its spread over the train split, so that a rate weighs as much as a position. The
//! read-out itself does not learn: LQR's gains were computed on it, and the run's checkpoints
//! carry it, so that a resumed run asks for the same one.

use super::{Error, Result};
use crate::analysis::expr::Expr;
use crate::analysis::Readout;
use crate::data::Dataset;
use candle_core::{Device, Tensor};

/// A fixed read-out and the recorded values it is asked to give.
pub struct ReadoutTerm {
    readout: Readout,
    /// Each output's formula over the dataset's state columns.
    outputs: Vec<Expr>,
    /// `Cᵀ`, `[L, m]`.
    c_t: Tensor,
    /// `d`, `[m]`.
    d: Tensor,
    /// 1 / each output's standard deviation over the train split, `[m]`.
    inv_spread: Tensor,
}

impl ReadoutTerm {
    /// The term for `readout` on `data`'s recorded states.
    pub fn new(readout: Readout, data: &Dataset, device: &Device) -> Result<Self> {
        let columns = &data.meta.system.states;
        if columns.is_empty() {
            return Err(Error::Config(format!(
                "train.readout_weight: {} records no states to ask the read-out for",
                data.path.display()
            )));
        }
        let outputs = readout
            .truth(columns)
            .into_iter()
            .enumerate()
            .map(|(i, expr)| {
                expr.ok_or_else(|| {
                    Error::Config(format!(
                        "train.readout_weight: the read-out's output {} ({}) needs a state column \
                         that {} does not record ({})",
                        readout.names[i],
                        readout.formula(i),
                        data.path.display(),
                        columns.join(", ")
                    ))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let inv_spread: Vec<f32> = outputs
            .iter()
            .map(|expr| 1.0 / spread(data, expr) as f32)
            .collect();
        let (m, l) = (readout.outputs(), readout.latent);
        let c: Vec<f32> = readout.c.iter().map(|&v| v as f32).collect();
        let c_t = Tensor::from_vec(c, (m, l), device)?.t()?.contiguous()?;
        let d: Vec<f32> = readout.d.iter().map(|&v| v as f32).collect();
        Ok(Self {
            c_t,
            d: Tensor::from_vec(d, m, device)?,
            inv_spread: Tensor::from_vec(inv_spread, m, device)?,
            outputs,
            readout,
        })
    }

    /// The read-out the term asks for (written into the run's checkpoints).
    pub fn readout(&self) -> &Readout {
        &self.readout
    }

    /// The recorded outputs `[B, count, m]` of the stacked states `x_0 .. x_{count-1}` of each
    /// window: the state at each one's newest frame, as `cknet readout` fits it.
    pub fn targets(
        &self,
        data: &Dataset,
        windows: &[(usize, usize)],
        (count, stack): (usize, usize),
        device: &Device,
    ) -> Result<Tensor> {
        let mut y = Vec::with_capacity(windows.len() * count * self.outputs.len());
        for &(e, t) in windows {
            for i in 0..count {
                let state = data.state(e, t + stack - 1 + i);
                y.extend(self.outputs.iter().map(|o| o.eval(state) as f32));
            }
        }
        Ok(Tensor::from_vec(
            y,
            (windows.len(), count, self.outputs.len()),
            device,
        )?)
    }

    /// Mean squared error, in units of each output's spread, of the read-out of `phi`
    /// `[B, count, L]` against `targets` `[B, count, m]`.
    pub fn loss(&self, phi: &Tensor, targets: &Tensor) -> Result<Tensor> {
        let (b, count, l) = phi.dims3()?;
        let y = phi
            .reshape((b * count, l))?
            .matmul(&self.c_t)?
            .broadcast_add(&self.d)?;
        let target = targets.reshape((b * count, self.readout.outputs()))?;
        Ok((y - target)?
            .broadcast_mul(&self.inv_spread)?
            .sqr()?
            .mean_all()?)
    }
}

/// The standard deviation of `expr` over every recorded frame of `data` (1 where it is constant,
/// so that a constant output is asked for in its own units).
fn spread(data: &Dataset, expr: &Expr) -> f64 {
    let values: Vec<f64> = (0..data.episodes())
        .flat_map(|e| (0..data.episode_len(e)).map(move |t| (e, t)))
        .map(|(e, t)| expr.eval(data.state(e, t)))
        .collect();
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    if sd > 1e-12 && sd.is_finite() {
        sd
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The loss is the mean of each output's squared error over its spread: zero where the
    /// read-out of the encodings is the record, and a miss of one unit in an output of spread 2 on
    /// one of two states counts (1/2)² over the four values.
    #[test]
    fn the_loss_is_the_read_outs_error_in_units_of_each_outputs_spread() {
        let dev = Device::Cpu;
        let term = ReadoutTerm {
            readout: Readout {
                names: vec!["a".into(), "b".into()],
                latent: 2,
                c: vec![1.0, 0.0, 0.0, 2.0],
                d: vec![0.5, 0.0],
                r2: vec![1.0, 1.0],
                samples: 0,
                fitted_on: String::new(),
                formulas: Vec::new(),
                quadratic: None,
                calibration: Vec::new(),
                filter: None,
            },
            outputs: Vec::new(),
            c_t: Tensor::new(&[[1f32, 0.0], [0.0, 2.0]], &dev).unwrap(),
            d: Tensor::new(&[0.5f32, 0.0], &dev).unwrap(),
            inv_spread: Tensor::new(&[1f32, 0.5], &dev).unwrap(),
        };
        let phi = Tensor::new(&[[[1f32, 2.0], [3.0, -1.0]]], &dev).unwrap();
        let exact = Tensor::new(&[[[1.5f32, 4.0], [3.5, -2.0]]], &dev).unwrap();
        let loss = |t: &Tensor| term.loss(&phi, t).unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(loss(&exact), 0.0);
        let missed = Tensor::new(&[[[1.5f32, 4.0], [3.5, -1.0]]], &dev).unwrap();
        assert_eq!(loss(&missed), 0.0625);
    }
}
