//! Decode: latents to frames, in the requested format.

use crate::infer::Inference;
use crate::serve::convert::{self, DecodeCommand};
use crate::serve::engine::CancelToken;
use crate::serve::error::Result;
use crate::wire::pb;

/// The pool job of a Decode: decode, encode the frames in the requested format.
pub(crate) fn decode_job(
    model: &Inference,
    cmd: DecodeCommand,
    token: &CancelToken,
) -> Result<pb::DecodeResponse> {
    let values = model
        .decode(&cmd.latents, &|| token.stopped())
        .map_err(|e| token.explain(e))?;
    convert::finite_result(&values, "latent")?;
    let m = &model.config.model;
    Ok(pb::DecodeResponse {
        frames: Some(convert::decoded_frames(
            cmd.format,
            &[cmd.count, m.out_channels, m.height, m.width],
            values,
        )),
    })
}
