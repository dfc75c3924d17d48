//! Decode: latents to frames, in the requested format.

use crate::infer::Inference;
use crate::serve::command::DecodeCommand;
use crate::serve::engine::CancelToken;
use crate::serve::error::Result;
use crate::serve::reply;
use crate::wire::pb;

/// The pool job of a Decode: the frames `[N, c', H, W]` of the command's latents.
pub(crate) fn decode_job(
    model: &Inference,
    cmd: &DecodeCommand,
    token: &CancelToken,
) -> Result<Vec<f32>> {
    let values = model
        .decode(&cmd.latents, &|| token.stopped())
        .map_err(|e| token.explain(e))?;
    reply::finite_result(&values, "latent")?;
    Ok(values)
}

/// Decoded frames on the wire, in the format the command asked for.
pub(crate) fn into_wire(
    model: &Inference,
    cmd: &DecodeCommand,
    frames: Vec<f32>,
) -> pb::DecodeResponse {
    let m = &model.config.model;
    let shape = [cmd.count, m.out_channels, m.height, m.width];
    pb::DecodeResponse {
        frames: Some(reply::decoded_frames(cmd.format, &shape, frames)),
    }
}
