//! The `cknet.v1.Cknet` RPCs, one file each; `service.rs` holds the handlers that call them. A pool job
//! here turns a typed command (`command.rs`) into a domain result through the inference core; the
//! result is put on the wire once, by its `into_wire`, after the job.

pub mod control;
pub mod decode;
pub mod encode;
pub mod info;
pub mod plan;
pub mod predict;
pub mod predict_stream;

use crate::infer::Inference;
use crate::serve::error::{Result, ServeError};
use crate::wire::{self, pb};
use std::time::Duration;
use tonic::Status;

/// How long a streamed message (a PredictStream chunk, a Control action) may wait for the client to
/// read it before the stream is ended.
pub const STREAM_SEND_TIMEOUT: Duration = Duration::from_secs(10);

/// Sends one message of a server stream: a client gone is `Cancelled`, one that has not read for
/// [`STREAM_SEND_TIMEOUT`] ends the stream (`what` says what it did not read).
pub async fn send_or_end<T>(
    tx: &tokio::sync::mpsc::Sender<std::result::Result<T, Status>>,
    message: T,
    what: &str,
) -> Result<()> {
    match tokio::time::timeout(STREAM_SEND_TIMEOUT, tx.send(Ok(message))).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => Err(ServeError::Cancelled),
        Err(_) => Err(ServeError::DeadlineExceeded(format!(
            "{} s waiting for the client to read {what}",
            STREAM_SEND_TIMEOUT.as_secs()
        ))),
    }
}

/// Read-outs of latents, `m` values per latent (rows in the latents' order).
pub(crate) struct Readouts {
    pub m: usize,
    pub values: Vec<f32>,
}

impl Readouts {
    /// The model's task read-out of latents `[rows, L]`, when it has one.
    pub fn of(model: &Inference, latents: &[f32]) -> Option<Self> {
        let r = model.readout.as_ref()?;
        let values = r
            .apply_rows(latents)
            .into_iter()
            .map(|v| v as f32)
            .collect();
        Some(Self {
            m: r.outputs(),
            values,
        })
    }

    /// `[lead..., m]` on the wire.
    pub fn into_wire(self, lead: &[usize]) -> pb::Tensor {
        let mut shape = lead.to_vec();
        shape.push(self.m);
        wire::tensor_owned(&shape, self.values)
    }
}
