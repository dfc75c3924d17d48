//! The `cknet.v1.Cknet` RPCs, one file each; `service.rs` holds the handlers that call them. A pool job
//! here turns a typed command (`convert.rs`) into its reply through the inference core.

pub mod control;
pub mod decode;
pub mod encode;
pub mod info;
pub mod plan;
pub mod predict;
pub mod predict_stream;

use crate::serve::error::{Result, ServeError};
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
