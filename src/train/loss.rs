//! The CKNet losses of eqs. 10 and 12-16 on a batch of windows.

use crate::config::TrainConfig;
use crate::model::Cknet;
use candle_core::{Result, Tensor, D};

/// Eq. 14: `1 + tanh(τ i)` for i = 1..=steps.
pub fn auxiliary_weights(tau: f64, steps: usize) -> Vec<f32> {
    (1..=steps)
        .map(|i| (1.0 + (tau * i as f64).tanh()) as f32)
        .collect()
}

/// A batch of training windows: `frames` `[B, ms + c, H, W]` in [0, 1], `controls` `[B, ms, n]`
/// (`None` for unforced models).
pub struct Batch {
    pub frames: Tensor,
    pub controls: Option<Tensor>,
}

/// Every term, as scalar tensors (for backprop) of the batch.
pub struct Losses {
    pub linear: Tensor,
    pub recon: Tensor,
    pub pred: Tensor,
    pub l2: Tensor,
    pub kl: Option<Tensor>,
    /// The weighted sum of the terms above (the growth penalty and the other regularisers of A are
    /// added by the trainer, which knows the anchor).
    pub total: Tensor,
    /// MSE of predicting the batch's mean frame everywhere: the plateau a stuck run sits on.
    pub mean_frame_mse: f32,
    /// The encodings `[B, max(p, p_l) + 1, L]` of each window's stacked states (sampled, for a
    /// variational encoder in training), for terms the trainer adds.
    pub phi: Tensor,
}

/// Per-step mean squared error: `a`, `b` `[c', B, steps, H, W]` → `[steps]`; each element's
/// squared error times `weights` (of the same shape, mean one) where they are given.
fn per_step_mse(a: &Tensor, b: &Tensor, weights: Option<&Tensor>) -> Result<Tensor> {
    let mut squared = (a - b)?.sqr()?;
    if let Some(w) = weights {
        squared = (squared * w)?;
    }
    squared
        .mean_keepdim(4)?
        .mean_keepdim(3)?
        .mean_keepdim(1)?
        .mean_keepdim(0)?
        .flatten_all()
}

/// `[c', B·k, H, W]` decoder output → `[c', B, k, H, W]`.
fn unflatten(x: &Tensor, batch: usize, steps: usize) -> Result<Tensor> {
    let (c, _, h, w) = x.dims4()?;
    x.reshape((c, batch, steps, h, w))
}

/// Decoder targets for states `x_first .. x_{first+steps-1}`: the newest frame (c' = 1) or all c frames.
fn targets(
    frames: &Tensor,
    first: usize,
    steps: usize,
    stack: usize,
    out_channels: usize,
) -> Result<Tensor> {
    let channels: Vec<Tensor> = (stack - out_channels..stack)
        .map(|j| frames.narrow(1, first + j, steps))
        .collect::<Result<_>>()?;
    Tensor::stack(&channels, 0)
}

/// The weights of a motion-weighted image loss on the decoder targets of states `1 ..= steps`,
/// `target` (as [`targets`] makes them from `frames`): `1 + β |x_t − x_{t−1}|` per pixel, the
/// target's change from the frame one step before it, divided by their mean.
fn motion_weights(
    frames: &Tensor,
    target: &Tensor,
    (steps, stack, out_channels): (usize, usize, usize),
    beta: f64,
) -> Result<Tensor> {
    // The targets start at state 1, so the frames before them start at state 0.
    let before = targets(frames, 0, steps, stack, out_channels)?;
    let w = (target - before)?.abs()?.affine(beta, 1.0)?;
    Ok(w.broadcast_div(&w.mean_all()?)?.detach())
}

/// Stacked states `x_0 .. x_{count-1}` of every window, channel-major: `[c, B·count, H, W]`.
pub fn stacked_states(frames: &Tensor, count: usize, stack: usize) -> Result<Tensor> {
    let (b, _, h, w) = frames.dims4()?;
    let channels: Vec<Tensor> = (0..stack)
        .map(|j| frames.narrow(1, j, count)?.reshape((b * count, h, w)))
        .collect::<Result<_>>()?;
    Tensor::stack(&channels, 0)
}

/// Computes every loss term. `noise` is ξ for the variational encoder, `[B·(max(p, p_l) + 1), L]`;
/// `None` uses the mean (validation). `l2_params` are the tensors of eq. 15.
pub fn losses(
    model: &Cknet,
    batch: &Batch,
    noise: Option<&Tensor>,
    cfg: &TrainConfig,
    l2_params: &[Tensor],
) -> Result<Losses> {
    let m = &model.config;
    let (b, _, _, _) = batch.frames.dims4()?;
    let (p, pl, pp) = (cfg.recon_steps, cfg.linear_steps, cfg.pred_steps);
    let encoded_states = p.max(pl) + 1;
    let x = stacked_states(&batch.frames, encoded_states, m.stack)?;
    let enc = model.encode_cm(&x)?;
    let phi = match noise {
        Some(xi) => enc.sample(xi)?,
        None => enc.mean.clone(),
    };
    let phi = phi.reshape((b, encoded_states, m.latent))?;
    let horizon = pl.max(pp);
    let controls = batch
        .controls
        .as_ref()
        .map(|u| u.narrow(1, 0, horizon))
        .transpose()?;
    let traj = model.rollout(
        &phi.narrow(1, 0, 1)?.squeeze(1)?,
        controls.as_ref(),
        horizon,
    )?;
    let device = phi.device();

    // Eq. 10: weighted multi-step linearity in the latent space.
    let lin_err = (traj.narrow(1, 1, pl)? - phi.narrow(1, 1, pl)?)?
        .sqr()?
        .mean_keepdim(D::Minus1)?
        .mean_keepdim(0)?
        .flatten_all()?;
    let rho = Tensor::new(auxiliary_weights(cfg.tau_linear, pl), device)?;
    let linear = ((lin_err * rho)?.sum_all()? / pl as f64)?;

    // Eqs. 12 and 13: one decoder pass over the encoded states x_1..x_p and the predictions G^i Ψ.
    let dec_in = Tensor::cat(
        &[
            phi.narrow(1, 1, p)?.reshape((b * p, m.latent))?,
            traj.narrow(1, 1, pp)?.reshape((b * pp, m.latent))?,
        ],
        0,
    )?;
    let decoded = model.decode_cm(&dec_in)?;
    let recon_out = unflatten(&decoded.narrow(1, 0, b * p)?, b, p)?;
    let pred_out = unflatten(&decoded.narrow(1, b * p, b * pp)?, b, pp)?;
    let recon_target = targets(&batch.frames, 1, p, m.stack, m.out_channels)?;
    let pred_target = targets(&batch.frames, 1, pp, m.stack, m.out_channels)?;
    let motion = |target: &Tensor, steps| {
        let sizes = (steps, m.stack, m.out_channels);
        (cfg.motion_weight > 0.0)
            .then(|| motion_weights(&batch.frames, target, sizes, cfg.motion_weight))
            .transpose()
    };
    let (recon_w, pred_w) = (motion(&recon_target, p)?, motion(&pred_target, pp)?);
    let recon = per_step_mse(&recon_out, &recon_target, recon_w.as_ref())?.mean_all()?;
    let iota = Tensor::new(auxiliary_weights(cfg.tau_pred, pp), device)?;
    let pred_err = per_step_mse(&pred_out, &pred_target, pred_w.as_ref())?;
    let pred = ((pred_err * iota)?.sum_all()? / pp as f64)?;

    // Eq. 15: squared L2 norm of the weights (biases excluded) of encoder, decoder, A and B.
    let mut l2 = Tensor::zeros((), candle_core::DType::F32, device)?;
    for w in l2_params {
        l2 = (l2 + w.sqr()?.sum_all()?)?;
    }
    let kl = match (&enc.log_sigma, cfg.kl_weight > 0.0) {
        (Some(ls), true) => {
            // KL(N(μ, σ²) || N(0, I)) per element, averaged.
            let mu2 = enc.mean.sqr()?;
            let s2 = (ls * 2.0)?.exp()?;
            Some(((mu2 + s2)? - (ls * 2.0)?)?.affine(0.5, -0.5)?.mean_all()?)
        }
        _ => None,
    };
    // Eq. 16.
    let [a1, a2, a3, a4] = cfg.alpha;
    let mut total =
        ((linear.affine(a1, 0.0)? + recon.affine(a2, 0.0)?)? + pred.affine(a3, 0.0)?)?;
    total = (total + l2.affine(a4, 0.0)?)?;
    if let Some(kl) = &kl {
        total = (&total + kl.affine(cfg.kl_weight, 0.0)?)?;
    }
    let target = recon_target.detach();
    let mean_frame = target.mean_keepdim(2)?.mean_keepdim(1)?;
    let mean_frame_mse = target
        .broadcast_sub(&mean_frame)?
        .sqr()?
        .mean_all()?
        .to_scalar::<f32>()?;
    Ok(Losses {
        linear,
        recon,
        pred,
        l2,
        kl,
        total,
        mean_frame_mse,
        phi,
    })
}

/// The paired-branch difference loss of [`crate::config::PairLoss`] (unweighted), relative to the
/// power of the encoded difference: `plus` and `minus` hold the same windows' frames
/// (`[P, k + c, H, W]`, the first stacked state the same) under different controls (`[P, k, n]`). One encoder pass covers both, one rollout both; the encoder
/// means are the targets, so a variational encoder's noise stays out of the difference.
pub fn pair_difference(model: &Cknet, plus: &Batch, minus: &Batch) -> Result<Tensor> {
    let m = &model.config;
    let (p, frames, _, _) = plus.frames.dims4()?;
    let k = frames - m.stack;
    let both = Tensor::cat(&[&plus.frames, &minus.frames], 0)?;
    let phi = model
        .encode_cm(&stacked_states(&both, k + 1, m.stack)?)?
        .mean
        .reshape((2 * p, k + 1, m.latent))?;
    let start = phi.narrow(1, 0, 1)?.squeeze(1)?.narrow(0, 0, p)?;
    let controls = match (&plus.controls, &minus.controls) {
        (Some(a), Some(b)) => Tensor::cat(&[a, b], 0)?,
        _ => candle_core::bail!("the pair loss needs a model with controls"),
    };
    let traj = model.rollout(&Tensor::cat(&[&start, &start], 0)?, Some(&controls), k)?;
    let difference = |x: &Tensor| -> Result<Tensor> {
        let x = x.narrow(1, 1, k)?;
        x.narrow(0, 0, p)? - x.narrow(0, p, p)?
    };
    let truth = difference(&phi)?;
    // Relative to the true difference's power, so that shrinking the latent scale (which the
    // decoder can undo) does not lower it: 1 is a model that predicts no response, 0 the exact one.
    let power = truth.sqr()?.mean_all()?;
    (difference(&traj)? - truth)?.sqr()?.mean_all()? / (power + 1e-12)?
}

/// The three parts of [`crate::config::LongPrediction`], unweighted.
pub struct LongTerms {
    /// Mean ‖ẑ_k − φ(x_k)‖² over the picked steps (eq. 10's error, at long horizons).
    pub latent: Tensor,
    /// Mean ‖ψ(ẑ_k) − x_k‖² per pixel over the picked steps (eq. 13's error).
    pub image: Tensor,
    /// [`object_error`] of the decoded against the true frames over the picked steps, when asked
    /// for (`with_object`).
    pub object: Option<Tensor>,
    /// Mean ‖φ(x̂_k) − φ(x_k)‖² over the picked steps, x̂_k the state stacked from the decoded newest
    /// frames of the rollout's steps k − c + 1 ..= k (what a re-encoded rollout encodes), when asked
    /// for (`with_reencode`).
    pub reencode: Option<Tensor>,
}

/// `picks` steps (each in 1..=steps of the windows in `batch`, `[B, steps + c, H, W]`): one open-loop
/// rollout from every window's first state, scored at those steps only against the encoded and the
/// true states. One encoder pass covers the starts and the targets; the object term is computed
/// only `with_object`.
pub fn long_prediction(
    model: &Cknet,
    batch: &Batch,
    picks: &[usize],
    (with_object, with_reencode): (bool, bool),
) -> Result<LongTerms> {
    let m = &model.config;
    let (b, frames, _, _) = batch.frames.dims4()?;
    let steps = frames - m.stack;
    let k = picks.len();
    let starts = stacked_states(&batch.frames, 1, m.stack)?;
    let picked = picked_states(&batch.frames, picks, m.stack)?;
    let phi = model.encode_cm(&Tensor::cat(&[&starts, &picked], 1)?)?.mean;
    let traj = model.rollout(&phi.narrow(0, 0, b)?, batch.controls.as_ref(), steps)?;
    let index = Tensor::new(
        picks.iter().map(|&i| i as u32).collect::<Vec<_>>(),
        phi.device(),
    )?;
    let predicted = traj.index_select(&index, 1)?.reshape((b * k, m.latent))?;
    let latent = (&predicted - phi.narrow(0, b, b * k)?)?.sqr()?.mean_all()?;
    let decoded = model.decode_cm(&predicted)?;
    let target = picked.narrow(0, m.stack - m.out_channels, m.out_channels)?;
    let image = (&decoded - &target)?.sqr()?.mean_all()?;
    let newest = |x: &Tensor| x.narrow(0, m.out_channels - 1, 1)?.squeeze(0);
    let object = with_object
        .then(|| object_error(&newest(&decoded)?, &newest(&target)?))
        .transpose()?;
    let reencode = with_reencode
        .then(|| {
            let state = decoded_states(model, &traj, picks, &decoded)?;
            let again = model.encode_cm(&state)?.mean;
            (again - phi.narrow(0, b, b * k)?)?.sqr()?.mean_all()
        })
        .transpose()?;
    Ok(LongTerms {
        latent,
        image,
        object,
        reencode,
    })
}

/// The states `[c, B·k, H, W]` a re-encoded rollout would encode at the `picks` steps of `traj`
/// (`[B, h + 1, L]`): the decoded newest frames of steps k − c + 1 ..= k (`decoded` holds step k's),
/// or step k's decoded stack where the decoder gives all c frames. A step before the start is the
/// start's (the picks begin at 1).
fn decoded_states(
    model: &Cknet,
    traj: &Tensor,
    picks: &[usize],
    decoded: &Tensor,
) -> Result<Tensor> {
    let m = &model.config;
    let (b, _, l) = traj.dims3()?;
    let behind = crate::infer::frames_behind(m.stack, m.out_channels);
    let mut channels = Vec::with_capacity(behind + 1);
    for j in (1..=behind).rev() {
        let index: Vec<u32> = picks.iter().map(|&i| i.saturating_sub(j) as u32).collect();
        let index = Tensor::new(index, traj.device())?;
        let z = traj
            .index_select(&index, 1)?
            .reshape((b * picks.len(), l))?;
        channels.push(model.decode_cm(&z)?);
    }
    channels.push(decoded.clone());
    Tensor::cat(&channels, 0)
}

/// The radius `cknet eval` scores the object within (its "within 3 px" share).
pub const OBJECT_RADIUS_PX: f64 = 3.0;

/// Soft stand-in for [`crate::analysis::object::centroid`]: every pixel weighs by how dark it is,
/// `max(1 − x, 0)`, so that the centroid moves smoothly with the frame. Frames `[N, H, W]` →
/// (rows `[N]`, columns `[N]`, dark mass `[N]`).
fn soft_object(frames: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
    let (_, h, w) = frames.dims3()?;
    let dark = frames.affine(-1.0, 1.0)?.relu()?;
    let mass = dark.sum((1, 2))?;
    let rows = Tensor::arange(0u32, h as u32, frames.device())?
        .to_dtype(frames.dtype())?
        .reshape((1, h, 1))?;
    let cols = Tensor::arange(0u32, w as u32, frames.device())?
        .to_dtype(frames.dtype())?
        .reshape((1, 1, w))?;
    let safe = mass.affine(1.0, 1e-6)?;
    let r = (dark.broadcast_mul(&rows)?.sum((1, 2))? / &safe)?;
    let c = (dark.broadcast_mul(&cols)?.sum((1, 2))? / &safe)?;
    Ok((r, c, mass))
}

/// Mean over frames `[N, H, W]` of `d² / (d² + r²)`, d the distance between the predicted and the
/// true frame's soft object centroids and r = [`OBJECT_RADIUS_PX`], plus `ln((m̂ + 1) / (m + 1))²` of
/// their dark masses. The first is a smooth count of the frames `cknet eval` calls misses (0 on
/// target, ½ at r, towards 1 far off), so it pulls hardest on the windows near the radius and does
/// not chase the hopeless ones the way a squared distance does; the second keeps a fading object from
/// being a cheap way to a near centroid. Pixel MSE, by contrast, rewards fading an object that cannot
/// be placed.
pub fn object_error(predicted: &Tensor, truth: &Tensor) -> Result<Tensor> {
    let (pr, pc, pm) = soft_object(predicted)?;
    let (tr, tc, tm) = soft_object(truth)?;
    let d2 = ((pr - tr)?.sqr()? + (pc - tc)?.sqr()?)?;
    let miss = (&d2 / d2.affine(1.0, OBJECT_RADIUS_PX * OBJECT_RADIUS_PX)?)?;
    let fade = (pm.affine(1.0, 1.0)? / tm.affine(1.0, 1.0)?)?
        .log()?
        .sqr()?;
    (miss + fade)?.mean_all()
}

/// Stacked states `x_i` for i in `picks` of every window, channel-major: `[c, B·picks, H, W]`.
fn picked_states(frames: &Tensor, picks: &[usize], stack: usize) -> Result<Tensor> {
    let (b, _, h, w) = frames.dims4()?;
    let channels: Vec<Tensor> = (0..stack)
        .map(|j| {
            let index: Vec<u32> = picks.iter().map(|&i| (i + j) as u32).collect();
            let index = Tensor::new(index, frames.device())?;
            frames
                .index_select(&index, 1)?
                .reshape((b * picks.len(), h, w))
        })
        .collect::<Result<_>>()?;
    Tensor::stack(&channels, 0)
}

/// `count` steps of 1..=`steps`, one drawn uniformly from each of `count` equal stretches (the last
/// stretches take the remainder), so that every horizon is scored at every training step.
pub fn stratified_steps(rng: &mut impl rand::Rng, steps: usize, count: usize) -> Vec<usize> {
    (0..count)
        .map(|i| {
            let (lo, hi) = (i * steps / count, (i + 1) * steps / count);
            1 + rng.random_range(lo..hi)
        })
        .collect()
}

/// Power iterations for σ(M); a few suffice since only the penalty's direction matters.
const POWER_ITERATIONS: usize = 12;

/// `max(ln σ(A^k) / k − ln(1 + margin), 0)` with k = `steps` rounded up to a power of two (see
/// [`crate::config::GrowthPenalty`]). σ comes from power iteration on MᵀM with the vector detached, the
/// spectral-normalisation trick: the gradient flows through ‖M v‖ only.
pub fn growth_penalty(a: &Tensor, steps: usize, margin: f64) -> Result<Tensor> {
    let squarings = steps.max(1).next_power_of_two().trailing_zeros() as usize;
    let k = (1usize << squarings) as f64;
    let mut m = a.clone();
    for _ in 0..squarings {
        m = m.matmul(&m)?;
    }
    let n = a.dim(0)?;
    let detached = m.detach();
    let mut v =
        Tensor::ones((n, 1), a.dtype(), a.device())?.affine(1.0 / (n as f64).sqrt(), 0.0)?;
    for _ in 0..POWER_ITERATIONS {
        let w = detached.t()?.matmul(&detached.matmul(&v)?)?;
        // A nilpotent-looking M (every mode decayed to zero in f32) has nothing to penalise.
        let norm = w.sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()?;
        if !(norm > 0.0 && norm.is_finite()) {
            return Tensor::zeros((), a.dtype(), a.device());
        }
        v = (w / norm as f64)?;
    }
    let sigma = m.matmul(&v)?.sqr()?.sum_all()?.sqrt()?;
    (sigma.log()? / k)?
        .affine(1.0, -(1.0 + margin).ln())?
        .relu()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn motion_weights_favour_the_pixels_whose_target_changed() {
        let dev = candle_core::Device::Cpu;
        // One window of four 2 × 2 frames; pixel (0, 1) darkens by 0.5 from frame 1 to frame 2,
        // nothing else changes. Stack 2, one output channel: the target of state i is frame i + 1.
        let mut frames = vec![1f32; 16];
        for f in 2..4 {
            frames[f * 4 + 1] = 0.5;
        }
        let frames = Tensor::from_vec(frames, (1, 4, 2, 2), &dev).unwrap();
        let beta = 4.0;
        let weights = || {
            let now = targets(&frames, 1, 2, 2, 1).unwrap();
            motion_weights(&frames, &now, (2, 2, 1), beta).unwrap()
        };
        let w = weights();
        assert_eq!(w.dims(), &[1, 1, 2, 2, 2]);
        let w: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
        // Target frames 2 and 3: only frame 2's pixel 1 changed (by 0.5), so it weighs 1 + 4 · 0.5
        // = 3 before the division by the mean weight, (3 + 7) / 8.
        let mean = 10.0 / 8.0;
        for (i, &v) in w.iter().enumerate() {
            let raw = if i == 1 { 3.0 } else { 1.0 };
            assert!((v - raw / mean).abs() < 1e-6, "weight {i}: {v}");
        }
        // The weighted error of a miss at that pixel counts three times one elsewhere.
        let target = Tensor::zeros((1, 1, 2, 2, 2), candle_core::DType::F32, &dev).unwrap();
        let miss = |at: usize| {
            let mut v = vec![0f32; 8];
            v[at] = 1.0;
            let out = Tensor::from_vec(v, (1, 1, 2, 2, 2), &dev).unwrap();
            per_step_mse(&out, &target, Some(&weights()))
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let (moving, still) = (miss(1), miss(2));
        assert!(
            (moving[0] - 3.0 * still[0]).abs() < 1e-6,
            "{moving:?} vs {still:?}"
        );
        assert_eq!(moving[1], 0.0);
    }

    #[test]
    fn growth_penalty_is_the_excess_of_the_spectral_radius() {
        let dev = candle_core::Device::Cpu;
        // A rotation scaled by r has σ(A^k) = r^k exactly: the penalty is ln r above 1, zero below.
        for (r, want) in [(1.02f64, 1.02f64.ln()), (0.97, 0.0), (1.0, 0.0)] {
            let (c, s) = (r * 0.3f64.cos(), r * 0.3f64.sin());
            let a = Tensor::new(&[[c as f32, -s as f32], [s as f32, c as f32]], &dev).unwrap();
            let g = growth_penalty(&a, 100, 0.0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64;
            assert!((g - want).abs() < 1e-4, "r = {r}: {g} vs {want}");
        }
        // A non-normal A with ρ < 1 but a large transient: at k = 128 the transient has died out.
        let a = Tensor::new(&[[0.95f32, 5.0], [0.0, 0.9]], &dev).unwrap();
        let g = growth_penalty(&a, 128, 0.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(g, 0.0);
        // The margin allows growth up to 1 + margin per step.
        let a = Tensor::new(&[[1.01f32, 0.0], [0.0, 0.5]], &dev).unwrap();
        let g = growth_penalty(&a, 64, 0.02)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(g, 0.0);
        // And the gradient points toward a smaller A.
        let v = candle_core::Var::from_tensor(&a).unwrap();
        let g = growth_penalty(v.as_tensor(), 64, 0.0).unwrap();
        let grads = g.backward().unwrap();
        let da = grads.get(v.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        assert!(da[0][0] > 0.0, "{da:?}");
    }

    /// A dark square of `side` px at (`row`, `col`) on a white `[1, h, w]` frame, scaled to `shade`.
    fn square(h: usize, w: usize, row: usize, col: usize, side: usize, shade: f32) -> Tensor {
        let mut v = vec![1f32; h * w];
        for r in row..row + side {
            for c in col..col + side {
                v[r * w + c] = 1.0 - shade;
            }
        }
        Tensor::from_vec(v, (1, h, w), &candle_core::Device::Cpu).unwrap()
    }

    #[test]
    fn the_object_term_counts_misses_at_the_radius_and_charges_for_fading() {
        let err = |a: &Tensor, b: &Tensor| object_error(a, b).unwrap().to_scalar::<f32>().unwrap();
        let truth = square(32, 32, 10, 10, 4, 1.0);
        assert!(err(&truth, &truth).abs() < 1e-6);
        // Moved by d px along a row: d² / (d² + 9), so ½ exactly at the 3 px radius.
        for (d, want) in [(3usize, 0.5f32), (1, 0.1), (12, 144.0 / 153.0)] {
            let moved = square(32, 32, 10, 10 + d, 4, 1.0);
            let e = err(&moved, &truth);
            assert!((e - want).abs() < 1e-4, "moved {d} px: {e} vs {want}");
        }
        // A faded object in the right place costs its log mass ratio, a lighter one more.
        let faded = square(32, 32, 10, 10, 4, 0.5);
        let want = ((8.0f32 + 1.0) / (16.0 + 1.0)).ln().powi(2);
        assert!((err(&faded, &truth) - want).abs() < 1e-4);
        assert!(err(&square(32, 32, 10, 10, 4, 0.25), &truth) > err(&faded, &truth));
        // Means over the frames of a batch.
        let batch = |xs: &[&Tensor]| Tensor::cat(xs, 0).unwrap();
        let one = square(32, 32, 10, 13, 4, 1.0);
        let e = err(&batch(&[&one, &truth]), &batch(&[&truth, &truth]));
        assert!((e - 0.25).abs() < 1e-4, "{e}");
    }

    #[test]
    fn the_reencoding_term_encodes_the_decoded_frames_of_the_step_and_the_one_before() {
        let dev = candle_core::Device::Cpu;
        let c = crate::config::Preset::Tiny.config();
        let m = &c.model;
        let (_, model) = crate::model::init::fresh_model(m, 5, &dev).unwrap();
        let (b, steps) = (2, 7);
        let frames =
            Tensor::rand(0f32, 1.0, (b, steps + m.stack, m.height, m.width), &dev).unwrap();
        let controls = (m.controls > 0)
            .then(|| Tensor::randn(0f32, 1.0, (b, steps, m.controls), &dev).unwrap());
        let batch = Batch { frames, controls };
        let picks = [1, 4, 7];
        let terms = long_prediction(&model, &batch, &picks, (false, true)).unwrap();
        let plain = long_prediction(&model, &batch, &picks, (false, false)).unwrap();
        assert!(plain.reencode.is_none());
        // By hand, window by window and step by step: the tiny model stacks 2 frames and decodes
        // the newest, so step k's state is [ψ(ẑ_{k−1}), ψ(ẑ_k)].
        let starts = stacked_states(&batch.frames, 1, m.stack).unwrap();
        let z0 = model.encode_cm(&starts).unwrap().mean;
        let traj = model.rollout(&z0, batch.controls.as_ref(), steps).unwrap();
        let mut sum = 0.0;
        for w in 0..b {
            for &k in &picks {
                let newest = |step: usize| {
                    let z = traj
                        .get(w)
                        .unwrap()
                        .get(step)
                        .unwrap()
                        .unsqueeze(0)
                        .unwrap();
                    model.decode_cm(&z).unwrap()
                };
                let state = Tensor::cat(&[newest(k - 1), newest(k)], 0).unwrap();
                let again = model.encode_cm(&state).unwrap().mean;
                let truth =
                    picked_states(&batch.frames.narrow(0, w, 1).unwrap(), &[k], m.stack).unwrap();
                let want = model.encode_cm(&truth).unwrap().mean;
                let err = (again - want).unwrap().sqr().unwrap().sum_all().unwrap();
                sum += err.to_scalar::<f32>().unwrap();
            }
        }
        let by_hand = sum / (b * picks.len() * m.latent) as f32;
        let got = terms.reencode.unwrap().to_scalar::<f32>().unwrap();
        assert!(
            got > 0.0 && (got - by_hand).abs() <= 1e-4 * by_hand,
            "{got} vs {by_hand}"
        );
    }

    #[test]
    fn the_long_prediction_at_every_step_is_the_unweighted_window_losses() {
        use crate::config::Preset;
        use rand::SeedableRng;
        let dev = candle_core::Device::Cpu;
        let mut c = Preset::Tiny.config();
        let t = &mut c.train;
        let steps = 6;
        (t.recon_steps, t.linear_steps, t.pred_steps) = (2, steps, steps);
        (t.tau_linear, t.tau_pred) = (0.0, 0.0);
        let m = &c.model;
        let (_, model) = crate::model::init::fresh_model(m, 3, &dev).unwrap();
        let b = 3;
        let frames =
            Tensor::rand(0f32, 1.0, (b, steps + m.stack, m.height, m.width), &dev).unwrap();
        let controls = (m.controls > 0)
            .then(|| Tensor::randn(0f32, 1.0, (b, steps, m.controls), &dev).unwrap());
        let batch = Batch { frames, controls };
        let window = losses(&model, &batch, None, &c.train, &[]).unwrap();
        let every: Vec<usize> = (1..=steps).collect();
        let long = long_prediction(&model, &batch, &every, (false, false)).unwrap();
        let close = |a: &Tensor, b: &Tensor| {
            let (a, b) = (a.to_scalar::<f32>().unwrap(), b.to_scalar::<f32>().unwrap());
            assert!(a > 0.0 && (a - b).abs() <= 1e-5 * b.abs(), "{a} vs {b}");
        };
        // With τ = 0 the window losses are the plain means over steps 1..=p_l (p_p).
        close(&long.latent, &window.linear);
        close(&long.image, &window.pred);
        // A subset of the steps scores those steps alone: step 1 is the one-step error.
        let one = long_prediction(&model, &batch, &[1], (false, false)).unwrap();
        let mut first = c.train.clone();
        (first.linear_steps, first.pred_steps) = (1, 1);
        let window1 = losses(&model, &batch, None, &first, &[]).unwrap();
        close(&one.latent, &window1.linear);
        close(&one.image, &window1.pred);

        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        for _ in 0..50 {
            let picks = stratified_steps(&mut rng, 120, 8);
            assert_eq!(picks.len(), 8);
            for (i, &k) in picks.iter().enumerate() {
                assert!((i * 15 + 1..=(i + 1) * 15).contains(&k), "{picks:?}");
            }
        }
        assert_eq!(stratified_steps(&mut rng, 3, 3), vec![1, 2, 3]);
    }

    #[test]
    fn auxiliary_weights_follow_eq_14() {
        let w = auxiliary_weights(0.3, 4);
        for (i, v) in w.iter().enumerate() {
            let want = 1.0 + (0.3 * (i + 1) as f64).tanh();
            assert!((*v as f64 - want).abs() < 1e-6);
            assert!((1.0..=2.0).contains(v));
        }
        assert!(auxiliary_weights(0.0, 5).iter().all(|&v| v == 1.0));
    }
}
