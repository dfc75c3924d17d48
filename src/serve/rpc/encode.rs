//! Encode: frames (tensors or images) to latents, with the read-out when the model has one.

use super::Readouts;
use crate::infer::Inference;
use crate::serve::command::{self, EncodeCommand};
use crate::serve::engine::CancelToken;
use crate::serve::error::Result;
use crate::serve::images::DecodeLimits;
use crate::serve::reply;
use crate::serve::repository::Served;
use crate::serve::service::CknetService;
use crate::wire::{self, pb};
use std::time::Instant;

/// What an Encode computed: `count` latents of `latent` values, their log-variances (a variational
/// encoder's) and their read-outs.
pub(crate) struct Encoded {
    count: usize,
    latent: usize,
    mean: Vec<f32>,
    log_variance: Option<Vec<f32>>,
    readouts: Option<Readouts>,
}

impl Encoded {
    fn into_wire(self) -> pb::EncodeResponse {
        let shape = [self.count, self.latent];
        pb::EncodeResponse {
            readout: self.readouts.map(|r| r.into_wire(&[self.count])),
            latent: Some(wire::tensor_owned(&shape, self.mean)),
            log_variance: self.log_variance.map(|v| wire::tensor_owned(&shape, v)),
        }
    }
}

impl CknetService {
    /// An Encode of `served` (what the Encode handler and OIP's ModelInfer run).
    pub async fn encode_reply(
        &self,
        served: &Served,
        req: &pb::EncodeRequest,
        deadline: Option<Instant>,
    ) -> Result<pb::EncodeResponse> {
        let cmd = command::encode_command(req, &served.shape, &self.limits)?;
        let (model, decode) = (served.model.clone(), self.decode.clone());
        let encoded = self
            .pool
            .run_in(cmd.states.lane(), deadline, move |token| {
                encode_job(&model, &decode, cmd, token)
            })
            .await?;
        Ok(encoded.into_wire())
    }
}

/// The pool job of an Encode: resolve the states (decoding images), encode, read out.
fn encode_job(
    model: &Inference,
    decode: &DecodeLimits,
    cmd: EncodeCommand,
    token: &CancelToken,
) -> Result<Encoded> {
    let count = cmd.states.count;
    let states = cmd.states.resolve(decode, &|| token.stopped())?;
    let enc = model.encode(&states).map_err(|e| token.explain(e))?;
    reply::finite_result(&enc.mean, "frames")?;
    Ok(Encoded {
        count,
        latent: model.latent(),
        readouts: Readouts::of(model, &enc.mean),
        mean: enc.mean,
        log_variance: enc.log_variance,
    })
}
