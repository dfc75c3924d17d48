//! The `cknet.v1.Cknet` RPCs, one file each; `service.rs` holds the handlers that call them. A pool job
//! here turns a typed command (`convert.rs`) into its reply through the inference core.

pub mod control;
pub mod decode;
pub mod encode;
pub mod info;
pub mod plan;
pub mod predict;
pub mod predict_stream;

use std::time::Duration;

/// How long a streamed message (a PredictStream chunk, a Control action) may wait for the client to
/// read it before the stream is ended.
pub const STREAM_SEND_TIMEOUT: Duration = Duration::from_secs(10);
