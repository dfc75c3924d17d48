//! What a reply is made of on the wire: its size before it is built, the check that a result stayed
//! finite, and decoded frames in the requested format.

use super::command::Rollout;
use super::error::{Result, ServeError};
use super::shape::ModelShape;
use crate::wire::{pb, tensor_owned};
use bytes::Bytes;

/// Bytes a unary Predict reply takes: the latents in their dtype and the frames as u8 (or PNG, counted
/// as raw u8: an upper bound for 8-bit gray) or f32.
pub fn predict_reply_bytes(rollout: &Rollout, model: &ModelShape) -> usize {
    wire_bytes(rollout, model, rollout.latents_out(), rollout.frames_out())
}

/// Bytes of `latents` latent rows and `frames` frames in `rollout`'s dtype and frame format.
fn wire_bytes(rollout: &Rollout, model: &ModelShape, latents: usize, frames: usize) -> usize {
    let latent_bytes = match rollout.latent_dtype {
        pb::Dtype::F16 => 2,
        _ => 4,
    };
    let frame_bytes = match rollout.format {
        pb::FrameFormat::U8 | pb::FrameFormat::Png => 1,
        _ => 4,
    };
    latents * model.latent * latent_bytes + frames * model.frame_values() * frame_bytes
}

/// PredictStream chunks that may exist at once: the channel's, the one being sent and the one being
/// built.
pub const STREAM_CHUNKS_HELD: usize = STREAM_BUFFER + 2;
/// Chunks a PredictStream buffers for a slow reader.
pub const STREAM_BUFFER: usize = 4;

/// Bytes a PredictStream holds at most: the whole latent trajectories (computed first, kept to the
/// end, f32) and [`STREAM_CHUNKS_HELD`] chunks, each counted twice (the message and its encoding).
pub fn predict_stream_bytes(rollout: &Rollout, model: &ModelShape) -> usize {
    let trajectories = rollout.candidates * (rollout.horizon + 1) * model.latent * 4;
    let steps = rollout.chunk_steps.min(rollout.horizon + 1);
    let frames = rollout.candidates * rollout.frame_steps.len().min(steps);
    let chunk = wire_bytes(rollout, model, rollout.candidates * steps, frames);
    trajectories + STREAM_CHUNKS_HELD * 2 * chunk
}

/// [`finite_result`] for `candidates` trajectories of the linear system, `[K, h + 1, L]`, looking at
/// each one's last state only: a non-finite z_i makes every coordinate of A z_i + B u_i non-finite
/// (inf times any entry of A, zero included, is ±inf or NaN, and sums with them stay so), so a
/// trajectory that left f32's range anywhere ends outside it. The full scan runs only to name the
/// first bad element.
pub fn finite_trajectories(
    latents: &[f32],
    candidates: usize,
    latent: usize,
    field: &str,
) -> Result<()> {
    let traj = latents.len() / candidates.max(1);
    let ends_finite = latents
        .chunks_exact(traj.max(1))
        .all(|t| t[traj - latent.min(traj)..].iter().all(|v| v.is_finite()));
    if ends_finite {
        return Ok(());
    }
    finite_result(latents, field)
}

/// Refuses results that left f32's range: finite inputs (e.g. latents of 3e38) can overflow.
pub fn finite_result(values: &[f32], field: &str) -> Result<()> {
    // Whole chunks without an early exit vectorise (a 64 × 120-step reply is 250 000 values); the
    // position is looked for only when there is something to report.
    let finite = |chunk: &[f32]| chunk.iter().fold(true, |ok, v| ok & v.is_finite());
    if values.chunks(256).all(finite) {
        return Ok(());
    }
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ServeError::invalid(
            field,
            format!(
                "the result overflowed f32 at element {i}; the input is too large for this model"
            ),
        )),
    }
}

/// Output frames `[lead..., c', H, W]` in the requested format.
pub fn decoded_frames(
    format: pb::FrameFormat,
    shape: &[usize],
    values: Vec<f32>,
) -> pb::DecodedFrames {
    let n = shape.len();
    let (h, w) = (shape[n - 2], shape[n - 1]);
    match format {
        pb::FrameFormat::Unspecified | pb::FrameFormat::F32 => pb::DecodedFrames {
            tensor: Some(tensor_owned(shape, values)),
            png: vec![],
        },
        pb::FrameFormat::U8 => pb::DecodedFrames {
            tensor: Some(pb::Tensor {
                shape: shape.iter().map(|&d| d as u32).collect(),
                dtype: pb::Dtype::U8 as i32,
                data: Bytes::from(
                    values
                        .iter()
                        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                        .collect::<Vec<u8>>(),
                ),
                values: vec![],
            }),
            png: vec![],
        },
        pb::FrameFormat::Png => pb::DecodedFrames {
            tensor: None,
            png: values
                .chunks_exact(h * w)
                .map(|plane| {
                    let img = crate::imageio::gray_from_unit(plane, h, w);
                    Bytes::from(crate::imageio::png_bytes(&image::DynamicImage::ImageLuma8(
                        img,
                    )))
                })
                .collect(),
        },
    }
}
