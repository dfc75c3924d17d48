//! The request limits of a daemon; every one is enforced before compute.

use std::time::Duration;

/// Request limits; every one is enforced before compute.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_horizon: usize,
    pub max_candidates: usize,
    /// Most states (Encode) or latents (Decode) in one call.
    pub max_batch: usize,
    /// Largest request or response message.
    pub max_message_bytes: usize,
    /// Compute jobs that may wait for a thread; beyond that, `RESOURCE_EXHAUSTED`.
    pub queue: usize,
    /// A job whose expected wait for a thread (jobs ahead × mean job time / threads) exceeds this,
    /// or its own deadline, is shed at once with `RESOURCE_EXHAUSTED`.
    pub max_queue_wait: Duration,
    /// A Control session that sends nothing for this long is closed.
    pub control_idle: Duration,
    /// Control streams open at once; one more is `RESOURCE_EXHAUSTED` with a `RetryInfo`.
    pub max_control_streams: usize,
    /// Most pixels the images of one request may declare (checked from their headers).
    pub max_request_pixels: u64,
    /// Decoded image bytes all calls together may hold; a decode beyond it is `RESOURCE_EXHAUSTED`.
    pub decode_budget_bytes: u64,
    /// Compute threads calls that decode PNG/JPEG images may hold at once [default: all but one].
    pub image_threads: Option<usize>,
    /// Request bytes all calls together may hold (from arrival to the end of the call); a request
    /// beyond it is `RESOURCE_EXHAUSTED`. Predict replies count twice (the message and its encoding
    /// exist at once). At least twice `max_message_bytes`.
    pub request_budget_bytes: usize,
}

impl Limits {
    /// The request-bytes budget in force: at least twice the message limit, so that a reply of the
    /// largest size (counted twice) can be sent.
    pub fn request_budget(&self) -> usize {
        self.request_budget_bytes.max(2 * self.max_message_bytes)
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_horizon: 1000,
            max_candidates: 1024,
            max_batch: 256,
            max_message_bytes: 64 << 20,
            queue: 64,
            max_queue_wait: Duration::from_secs(2),
            control_idle: Duration::from_secs(30),
            // A stream holds its planner and frame stack (well under a megabyte at 64×64).
            max_control_streams: 256,
            // 200 camera frames of 600×400 (100 states of c = 2).
            max_request_pixels: 48_000_000,
            // A 4K RGBA frame (33 MB) with its RGB copy fits; with the request budget and the
            // compute threads' temporaries the daemon stays under 512 MiB (README, "Memory").
            decode_budget_bytes: 64 << 20,
            image_threads: None,
            request_budget_bytes: 128 << 20,
        }
    }
}
