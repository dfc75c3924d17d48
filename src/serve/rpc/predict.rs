//! Predict: a rollout of K candidates from a start (frames or a latent), with the selected latents,
//! read-outs and decoded frames.

use super::plan::readouts;
use crate::infer::Inference;
use crate::serve::budget::CallBytes;
use crate::serve::convert::{self, PredictCommand, Rollout, Start};
use crate::serve::engine::CancelToken;
use crate::serve::error::{Result, ServeError};
use crate::serve::images::DecodeLimits;
use crate::serve::repository::Served;
use crate::serve::service::CknetService;
use crate::wire::{self, pb};
use std::time::Instant;

/// Candidate-steps of a latent-only Predict answered on the async runtime (64 candidates × 128 steps;
/// 64 × 120 takes about 0.25 ms).
const INLINE_ROLLOUT_STEPS: usize = 64 * 128;

impl CknetService {
    /// A Predict of `served` (what the Predict handler and OIP's ModelInfer run); its reply is
    /// reserved against the request-bytes budget (`bytes`) before anything is computed.
    pub async fn predict_reply(
        &self,
        served: &Served,
        req: &pb::PredictRequest,
        deadline: Option<Instant>,
        bytes: Option<&CallBytes>,
    ) -> Result<pb::PredictResponse> {
        let PredictCommand { start, rollout } =
            convert::predict_command(req, &served.shape, &self.limits)?;
        let reply_bytes = convert::predict_reply_bytes(&rollout, &served.shape);
        if reply_bytes > self.limits.max_message_bytes {
            return Err(ServeError::invalid(
                "horizon",
                format!(
                    "the reply would take at least {:.1} MiB, above the message limit of {:.1} MiB; \
                     ask for fewer candidates, steps or frames, or use PredictStream",
                    reply_bytes as f64 / (1 << 20) as f64,
                    self.limits.max_message_bytes as f64 / (1 << 20) as f64
                ),
            ));
        }
        if let Some(bytes) = bytes {
            bytes.reserve(reply_bytes)?;
        }
        let model = served.model.clone();
        match start {
            // Small latent-only predictions are microseconds of work: answer on this thread and skip
            // the hop to the pool. Large ones (up to 1024 × 1000 steps) go to the pool, so that no
            // request holds an async worker for milliseconds.
            Start::Latent(z0)
                if rollout.frame_steps.is_empty()
                    && rollout.candidates * rollout.horizon <= INLINE_ROLLOUT_STEPS =>
            {
                rollout_reply(&model, &rollout, &z0, &CancelToken::new(deadline))
            }
            start => {
                let cmd = PredictCommand { start, rollout };
                let lane = cmd.start.lane();
                let decode = self.decode.clone();
                self.pool
                    .run_in(lane, deadline, move |token| {
                        predict_job(&model, &decode, cmd, token)
                    })
                    .await
            }
        }
    }
}

/// The start latent of a prediction (encoding its state if it has one).
pub(crate) fn start_latent(
    model: &Inference,
    decode: &DecodeLimits,
    start: Start,
    token: &CancelToken,
) -> Result<Vec<f32>> {
    match start {
        Start::Latent(z) => Ok(z),
        Start::States(states) => {
            let states = states.resolve(decode, &|| token.stopped())?;
            Ok(model.encode(&states).map_err(|e| token.explain(e))?.mean)
        }
    }
}

/// The latent trajectories `[K, h + 1, L]` of a rollout from `z0`.
pub(crate) fn trajectories(model: &Inference, rollout: &Rollout, z0: &[f32]) -> Result<Vec<f32>> {
    Ok(model.predict(z0, &rollout.controls, rollout.candidates, rollout.horizon)?)
}

/// The pool job of a Predict: start latent, rollout, decoded frames of the selected steps.
pub(crate) fn predict_job(
    model: &Inference,
    decode: &DecodeLimits,
    cmd: PredictCommand,
    token: &CancelToken,
) -> Result<pb::PredictResponse> {
    let z0 = start_latent(model, decode, cmd.start, token)?;
    rollout_reply(model, &cmd.rollout, &z0, token)
}

/// Rollout and selected frames from a known start latent.
fn rollout_reply(
    model: &Inference,
    rollout: &Rollout,
    z0: &[f32],
    token: &CancelToken,
) -> Result<pb::PredictResponse> {
    if rollout.frame_steps.is_empty() && rollout.latents != pb::LatentSelection::All {
        return condensed_reply(model, rollout, z0);
    }
    let latents = trajectories(model, rollout, z0)?;
    convert::finite_trajectories(&latents, rollout.candidates, model.latent(), "latent")?;
    let frames = decode_steps(model, rollout, &latents, &rollout.frame_steps, token)?;
    let lead = [rollout.candidates, rollout.horizon + 1];
    Ok(pb::PredictResponse {
        readouts: rollout
            .readouts
            .then(|| readouts(model, &latents, &lead))
            .flatten(),
        latents: selected_latents(model, rollout, latents),
        frame_steps: rollout.frame_steps.iter().map(|&s| s as u32).collect(),
        frames,
    })
}

/// The reply of a Predict without frames that returns at most each candidate's last latent (`LAST`,
/// `NONE`), and the read-outs if asked: no trajectory is rolled out, the last states and read-outs
/// come from MPC's condensed form ([`Inference::condensed`], built once for both).
fn condensed_reply(
    model: &Inference,
    rollout: &Rollout,
    z0: &[f32],
) -> Result<pb::PredictResponse> {
    let (k, h, l) = (rollout.candidates, rollout.horizon, model.latent());
    model.check_controls(k, &rollout.controls, h)?;
    let condensed = model.condensed(z0, h, rollout.readouts)?;
    let latents = match rollout.latents {
        pb::LatentSelection::Last => {
            let last = condensed.last(&rollout.controls, k);
            convert::finite_trajectories(&last, k, l, "latent")?;
            Some(wire::tensor_as(rollout.latent_dtype, &[k, 1, l], last))
        }
        _ => None,
    };
    let readouts = match condensed.outputs(&rollout.controls, k) {
        Some(y) => {
            convert::finite_result(&y, "readouts")?;
            let m = y.len() / (k * (h + 1));
            Some(wire::tensor_owned(&[k, h + 1, m], y))
        }
        None => None,
    };
    Ok(pb::PredictResponse {
        latents,
        readouts,
        ..Default::default()
    })
}

/// The reply's latents of trajectories `[K, h + 1, L]`, as `rollout.latents` selects.
fn selected_latents(
    model: &Inference,
    rollout: &Rollout,
    trajectories: Vec<f32>,
) -> Option<pb::Tensor> {
    let (k, l) = (rollout.candidates, model.latent());
    let (steps, values) = match rollout.latents {
        pb::LatentSelection::None => return None,
        pb::LatentSelection::Last => (
            1,
            crate::model::koopman::last_states(&trajectories, l, rollout.horizon),
        ),
        pb::LatentSelection::All | pb::LatentSelection::Unspecified => {
            (rollout.horizon + 1, trajectories)
        }
    };
    Some(wire::tensor_as(
        rollout.latent_dtype,
        &[k, steps, l],
        values,
    ))
}

/// Decodes the latents of `steps` for every candidate of a rollout `[K, h + 1, L]`:
/// `[K, len(steps), c', H, W]` in the rollout's format, or `None` when no step is asked for.
pub(crate) fn decode_steps(
    model: &Inference,
    rollout: &Rollout,
    latents: &[f32],
    steps: &[usize],
    token: &CancelToken,
) -> Result<Option<pb::DecodedFrames>> {
    if steps.is_empty() {
        return Ok(None);
    }
    let (l, m) = (model.latent(), &model.config.model);
    let mut selected = Vec::with_capacity(rollout.candidates * steps.len() * l);
    for k in 0..rollout.candidates {
        for &s in steps {
            let at = (k * (rollout.horizon + 1) + s) * l;
            selected.extend_from_slice(&latents[at..at + l]);
        }
    }
    let values = model
        .decode(&selected, &|| token.stopped())
        .map_err(|e| token.explain(e))?;
    let shape = [
        rollout.candidates,
        steps.len(),
        m.out_channels,
        m.height,
        m.width,
    ];
    Ok(Some(convert::decoded_frames(
        rollout.format,
        &shape,
        values,
    )))
}
