//! PredictStream: a rollout sent in chunks of steps, each with its decoded frames.

use super::predict::{decode_steps, frames_into_wire, start_latent, trajectories};
use crate::infer::Inference;
use crate::serve::budget::CallBytes;
use crate::serve::command::{PredictCommand, Rollout};
use crate::serve::engine::Pool;
use crate::serve::error::{Result, ServeError};
use crate::serve::images::DecodeLimits;
use crate::serve::reply;
use crate::serve::service::CknetService;
use crate::serve::shape::ModelShape;
use crate::wire::{self, pb};
use std::sync::Arc;
use std::time::Instant;
use tonic::Status;

impl CknetService {
    /// Holds what a PredictStream may buffer (its trajectories and the chunks in flight) against the
    /// request-bytes budget; a stream that could never fit is `INVALID_ARGUMENT`.
    pub(crate) fn hold_stream_bytes(
        &self,
        rollout: &Rollout,
        shape: &ModelShape,
        bytes: Option<&CallBytes>,
    ) -> Result<()> {
        let held = reply::predict_stream_bytes(rollout, shape);
        let budget = self.limits.request_budget();
        if held > budget {
            let mib = |b: usize| b as f64 / (1 << 20) as f64;
            return Err(ServeError::invalid(
                "horizon",
                format!(
                    "the stream would hold {:.1} MiB (its latent trajectories and {} chunks in \
                     flight), more than the request-bytes budget of {:.1} MiB; ask for fewer \
                     candidates, steps or chunk_steps",
                    mib(held),
                    reply::STREAM_CHUNKS_HELD,
                    mib(budget)
                ),
            ));
        }
        match bytes {
            Some(bytes) => bytes.hold(held),
            None => Ok(()),
        }
    }
}

/// One chunk of a streamed prediction: the latents `[K, len, L]` of steps `first..first + len` and
/// the decoded frames of the asked-for steps among them.
struct Chunk {
    first: usize,
    len: usize,
    latents: Vec<f32>,
    frame_steps: Vec<usize>,
    /// `[K, len(frame_steps), c', H, W]`.
    frames: Option<Vec<f32>>,
    /// The re-encoded steps among them.
    reencoded: Vec<usize>,
}

impl Chunk {
    fn into_wire(self, rollout: &Rollout, shape: &ModelShape) -> pb::PredictChunk {
        let dims = [rollout.candidates, self.len, shape.latent];
        let steps = self.frame_steps.len();
        pb::PredictChunk {
            first_step: self.first as u32,
            latents: Some(wire::tensor_as(rollout.latent_dtype, &dims, self.latents)),
            frame_steps: self.frame_steps.iter().map(|&s| s as u32).collect(),
            frames: self
                .frames
                .map(|f| frames_into_wire(rollout, shape, steps, f)),
            reencoded_steps: self.reencoded.iter().map(|&s| s as u32).collect(),
        }
    }
}

/// Sends a prediction in chunks of `chunk_steps` steps. The rollout is one pool job and each chunk's
/// frames another, while the sending happens here, on the runtime: a compute thread never waits for
/// the client to read. A client that reads nothing for [`STREAM_SEND_TIMEOUT`] loses the stream.
pub(crate) async fn stream_chunks(
    model: Arc<Inference>,
    pool: Arc<Pool>,
    decode: Arc<DecodeLimits>,
    shape: ModelShape,
    cmd: PredictCommand,
    deadline: Option<Instant>,
    tx: &tokio::sync::mpsc::Sender<std::result::Result<pb::PredictChunk, Status>>,
) -> Result<u64> {
    let PredictCommand { start, rollout } = cmd;
    let rollout = Arc::new(rollout);
    let (m, r) = (model.clone(), rollout.clone());
    let lane = start.lane();
    let (latents, reencoded) = pool
        .run_in(lane, deadline, move |token| {
            let z0 = start_latent(&m, &decode, start, token)?;
            trajectories(&m, &r, &z0, token)
        })
        .await?;
    let latents = Arc::new(latents);
    let (k, h, l) = (rollout.candidates, rollout.horizon, model.latent());
    let (mut first, mut sent) = (0, 0);
    while first <= h {
        let last = (first + rollout.chunk_steps).min(h + 1);
        let len = last - first;
        let mut chunk = Vec::with_capacity(k * len * l);
        for c in 0..k {
            let at = (c * (h + 1) + first) * l;
            chunk.extend_from_slice(&latents[at..at + len * l]);
        }
        let within = |steps: &[usize]| -> Vec<usize> {
            steps
                .iter()
                .copied()
                .filter(|s| (first..last).contains(s))
                .collect()
        };
        let steps = within(&rollout.frame_steps);
        let frames = if steps.is_empty() {
            None
        } else {
            let (m, r, z, s) = (
                model.clone(),
                rollout.clone(),
                latents.clone(),
                steps.clone(),
            );
            pool.run(deadline, move |token| decode_steps(&m, &r, &z, &s, token))
                .await?
        };
        let chunk = Chunk {
            first,
            len,
            latents: chunk,
            frame_steps: steps,
            frames,
            reencoded: within(&reencoded),
        };
        let message = chunk.into_wire(&rollout, &shape);
        super::send_or_end(tx, message, "the stream").await?;
        first = last;
        sent += 1;
    }
    Ok(sent)
}
