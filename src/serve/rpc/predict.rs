//! Predict: a rollout of K candidates from a start (frames or a latent), with the selected latents,
//! read-outs and decoded frames.

use super::Readouts;
use crate::infer::Inference;
use crate::serve::budget::CallBytes;
use crate::serve::command::{self, PredictCommand, Rollout, Start};
use crate::serve::engine::CancelToken;
use crate::serve::error::{Result, ServeError};
use crate::serve::images::DecodeLimits;
use crate::serve::reply;
use crate::serve::repository::Served;
use crate::serve::service::CknetService;
use crate::serve::shape::ModelShape;
use crate::wire::{self, pb};
use std::sync::Arc;
use std::time::Instant;

/// Candidate-steps of a latent-only Predict answered on the async runtime (64 candidates × 128
/// steps: a fraction of a millisecond, less than the hop to the pool and back costs in latency).
const INLINE_ROLLOUT_STEPS: usize = 64 * 128;

/// What a Predict computed, before it goes on the wire.
#[derive(Default)]
pub(crate) struct Prediction {
    /// The latents the rollout selects, `[K, steps, L]`: `(steps, values)`.
    latents: Option<(usize, Vec<f32>)>,
    /// `[K, h + 1, m]`, when asked for and the model has a read-out.
    readouts: Option<Readouts>,
    /// `[K, len(frame_steps), c', H, W]`, when any step's frames are asked for.
    frames: Option<Vec<f32>>,
    /// The steps whose latents are re-encodings.
    reencoded: Vec<usize>,
}

impl Prediction {
    fn into_wire(self, rollout: &Rollout, shape: &ModelShape) -> pb::PredictResponse {
        let (k, l) = (rollout.candidates, shape.latent);
        pb::PredictResponse {
            latents: self
                .latents
                .map(|(steps, z)| wire::tensor_as(rollout.latent_dtype, &[k, steps, l], z)),
            readouts: self
                .readouts
                .map(|r| r.into_wire(&[k, rollout.horizon + 1])),
            frame_steps: rollout.frame_steps.iter().map(|&s| s as u32).collect(),
            frames: self
                .frames
                .map(|f| frames_into_wire(rollout, shape, rollout.frame_steps.len(), f)),
            reencoded_steps: self.reencoded.iter().map(|&s| s as u32).collect(),
        }
    }
}

/// Decoded frames `[K, steps, c', H, W]` of a rollout on the wire, in its format.
pub(crate) fn frames_into_wire(
    rollout: &Rollout,
    shape: &ModelShape,
    steps: usize,
    frames: Vec<f32>,
) -> pb::DecodedFrames {
    let (h, w) = (shape.input.height, shape.input.width);
    let dims = [rollout.candidates, steps, shape.out_channels, h, w];
    reply::decoded_frames(rollout.format, &dims, frames)
}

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
            command::predict_command(req, &served.shape, &self.limits)?;
        let reply_bytes = reply::predict_reply_bytes(&rollout, &served.shape);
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
        let rollout = Arc::new(rollout);
        let prediction = match start {
            // Small latent-only predictions are microseconds of work: answer on this thread and skip
            // the hop to the pool. Large ones (up to 1024 × 1000 steps) go to the pool, so that no
            // request holds an async worker for milliseconds.
            Start::Latent(z0)
                if rollout.frame_steps.is_empty()
                    && rollout.reencode_every == 0
                    && rollout.candidates * rollout.horizon <= INLINE_ROLLOUT_STEPS
                    && linear_readouts(&model, &rollout) =>
            {
                roll_out(&model, &rollout, &z0, &CancelToken::new(deadline))?
            }
            start => {
                let lane = start.lane();
                let (decode, job) = (self.decode.clone(), rollout.clone());
                self.pool
                    .run_in(lane, deadline, move |token| {
                        let z0 = start_latent(&model, &decode, start, token)?;
                        roll_out(&model, &job, &z0, token)
                    })
                    .await?
            }
        };
        Ok(prediction.into_wire(&rollout, &served.shape))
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

/// Whether the rollout's read-outs (if asked for) are linear in the latent: a second-order read-out
/// of K·(h + 1) rows is milliseconds of gemm, pool work, and not linear in the controls.
fn linear_readouts(model: &Inference, rollout: &Rollout) -> bool {
    !rollout.readouts || model.readout.as_ref().is_none_or(|r| !r.is_quadratic())
}

/// The latent trajectories `[K, h + 1, L]` of a rollout from `z0`, re-encoded every
/// `rollout.reencode_every` steps, and the steps that were.
pub(crate) fn trajectories(
    model: &Inference,
    rollout: &Rollout,
    z0: &[f32],
    token: &CancelToken,
) -> Result<(Vec<f32>, Vec<usize>)> {
    let (latents, reencoded) = model
        .predict_reencoded(
            z0,
            &rollout.controls,
            (rollout.candidates, rollout.horizon),
            rollout.reencode_every,
            &|| token.stopped(),
        )
        .map_err(|e| token.explain(e))?;
    reply::finite_trajectories(&latents, rollout.candidates, model.latent(), "latent")?;
    Ok((latents, reencoded))
}

/// The rollout, its selected latents, read-outs and frames from a known start latent.
fn roll_out(
    model: &Inference,
    rollout: &Rollout,
    z0: &[f32],
    token: &CancelToken,
) -> Result<Prediction> {
    // The condensed form's read-outs are linear in the controls: a second-order read-out's are not.
    // Re-encoding leaves the linear form.
    if rollout.frame_steps.is_empty()
        && rollout.latents != pb::LatentSelection::All
        && rollout.reencode_every == 0
        && linear_readouts(model, rollout)
    {
        return condensed(model, rollout, z0);
    }
    let (latents, reencoded) = trajectories(model, rollout, z0, token)?;
    Ok(Prediction {
        readouts: rollout
            .readouts
            .then(|| Readouts::of(model, &latents))
            .flatten(),
        frames: decode_steps(model, rollout, &latents, &rollout.frame_steps, token)?,
        latents: selected_latents(model, rollout, latents),
        reencoded,
    })
}

/// A Predict without frames that returns at most each candidate's last latent (`LAST`, `NONE`), and
/// the read-outs if asked: no trajectory is rolled out, the last states and read-outs come from MPC's
/// condensed form ([`Inference::condensed`], built once for both).
fn condensed(model: &Inference, rollout: &Rollout, z0: &[f32]) -> Result<Prediction> {
    let (k, h, l) = (rollout.candidates, rollout.horizon, model.latent());
    model.check_controls(k, &rollout.controls, h)?;
    let condensed = model.condensed(z0, h, rollout.readouts)?;
    let latents = match rollout.latents {
        pb::LatentSelection::Last => {
            let last = condensed.last(&rollout.controls, k);
            reply::finite_trajectories(&last, k, l, "latent")?;
            Some((1, last))
        }
        _ => None,
    };
    let readouts = match condensed.outputs(&rollout.controls, k) {
        Some(y) => {
            reply::finite_result(&y, "readouts")?;
            Some(Readouts {
                m: y.len() / (k * (h + 1)),
                values: y,
            })
        }
        None => None,
    };
    Ok(Prediction {
        latents,
        readouts,
        frames: None,
        reencoded: Vec::new(),
    })
}

/// The latents of trajectories `[K, h + 1, L]` that `rollout.latents` selects: `(steps, values)`.
fn selected_latents(
    model: &Inference,
    rollout: &Rollout,
    trajectories: Vec<f32>,
) -> Option<(usize, Vec<f32>)> {
    match rollout.latents {
        pb::LatentSelection::None => None,
        pb::LatentSelection::Last => Some((
            1,
            crate::model::koopman::last_states(&trajectories, model.latent(), rollout.horizon),
        )),
        pb::LatentSelection::All | pb::LatentSelection::Unspecified => {
            Some((rollout.horizon + 1, trajectories))
        }
    }
}

/// Decodes the latents of `steps` for every candidate of a rollout `[K, h + 1, L]`:
/// `[K, len(steps), c', H, W]`, or `None` when no step is asked for.
pub(crate) fn decode_steps(
    model: &Inference,
    rollout: &Rollout,
    latents: &[f32],
    steps: &[usize],
    token: &CancelToken,
) -> Result<Option<Vec<f32>>> {
    if steps.is_empty() {
        return Ok(None);
    }
    let l = model.latent();
    let mut selected = Vec::with_capacity(rollout.candidates * steps.len() * l);
    for k in 0..rollout.candidates {
        for &s in steps {
            let at = (k * (rollout.horizon + 1) + s) * l;
            selected.extend_from_slice(&latents[at..at + l]);
        }
    }
    let frames = model
        .decode(&selected, &|| token.stopped())
        .map_err(|e| token.explain(e))?;
    Ok(Some(frames))
}
