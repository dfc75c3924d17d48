//! Encode: frames (tensors or images) to latents, with the read-out when the model has one.

use super::plan::readouts;
use crate::infer::Inference;
use crate::serve::convert::{self, EncodeCommand};
use crate::serve::engine::CancelToken;
use crate::serve::error::Result;
use crate::serve::images::DecodeLimits;
use crate::serve::repository::Served;
use crate::serve::service::CknetService;
use crate::wire::{self, pb};
use std::time::Instant;

impl CknetService {
    /// An Encode of `served` (what the Encode handler and OIP's ModelInfer run).
    pub async fn encode_reply(
        &self,
        served: &Served,
        req: &pb::EncodeRequest,
        deadline: Option<Instant>,
    ) -> Result<pb::EncodeResponse> {
        let cmd = convert::encode_command(req, &served.shape, &self.limits)?;
        let (model, decode) = (served.model.clone(), self.decode.clone());
        self.pool
            .run_in(cmd.states.lane(), deadline, move |token| {
                encode_job(&model, &decode, cmd, token)
            })
            .await
    }
}

/// The pool job of an Encode: resolve the states (decoding images), encode, build the reply.
fn encode_job(
    model: &Inference,
    decode: &DecodeLimits,
    cmd: EncodeCommand,
    token: &CancelToken,
) -> Result<pb::EncodeResponse> {
    let (n, l) = (cmd.states.count, model.latent());
    let states = cmd.states.resolve(decode, &|| token.stopped())?;
    let enc = model.encode(&states).map_err(|e| token.explain(e))?;
    convert::finite_result(&enc.mean, "frames")?;
    Ok(pb::EncodeResponse {
        readout: readouts(model, &enc.mean, &[n]),
        latent: Some(wire::tensor_owned(&[n, l], enc.mean)),
        log_variance: enc.log_variance.map(|v| wire::tensor_owned(&[n, l], v)),
    })
}
