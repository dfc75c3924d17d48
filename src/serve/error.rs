//! The daemon's errors and their one mapping to gRPC status codes.

use tonic::{Code, Status};

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A request field is malformed; `field` names it as the client wrote it (e.g. `controls.shape`).
    #[error("{field}: {reason}")]
    InvalidArgument { field: String, reason: String },
    #[error("{0}")]
    FailedPrecondition(String),
    #[error("server busy: {0}")]
    ResourceExhausted(String),
    #[error("the call was cancelled")]
    Cancelled,
    #[error("deadline exceeded after {0}")]
    DeadlineExceeded(String),
    #[error("server shutting down")]
    Unavailable,
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServeError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

impl From<crate::infer::Error> for ServeError {
    fn from(e: crate::infer::Error) -> Self {
        match e {
            // The closure that stopped it was a CancelToken; the handler reports the token's reason.
            crate::infer::Error::Stopped => Self::Cancelled,
            other => Self::Internal(other.to_string()),
        }
    }
}

impl From<crate::control::Error> for ServeError {
    fn from(e: crate::control::Error) -> Self {
        use crate::control::Error as C;
        match e {
            C::Invalid { field, reason } => Self::InvalidArgument { field, reason },
            C::NoReadout | C::Planner(_) => Self::FailedPrecondition(e.to_string()),
            C::Infer(e) => e.into(),
        }
    }
}

impl From<candle_core::Error> for ServeError {
    fn from(e: candle_core::Error) -> Self {
        Self::Internal(e.to_string())
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        let code = match &e {
            ServeError::InvalidArgument { .. } => Code::InvalidArgument,
            ServeError::FailedPrecondition(_) => Code::FailedPrecondition,
            ServeError::ResourceExhausted(_) => Code::ResourceExhausted,
            ServeError::Cancelled => Code::Cancelled,
            ServeError::DeadlineExceeded(_) => Code::DeadlineExceeded,
            ServeError::Unavailable => Code::Unavailable,
            ServeError::Internal(_) => Code::Internal,
        };
        Status::new(code, truncate(e.to_string(), MAX_MESSAGE_BYTES))
    }
}

/// Longest status message (it travels as a header and is logged): a message that echoes a
/// 5-million-entry shape must not become a 50 MB header.
pub const MAX_MESSAGE_BYTES: usize = 1024;

/// `text` cut to at most `max` bytes at a character boundary, marked when cut.
pub fn truncate(mut text: String, max: usize) -> String {
    if text.len() <= max {
        return text;
    }
    let mut end = max.saturating_sub(40);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let cut = text.len() - end;
    text.truncate(end);
    text.push_str(&format!(" … ({cut} more bytes)"));
    text
}

pub type Result<T> = std::result::Result<T, ServeError>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncation_keeps_short_text_and_cuts_long_text_at_a_char_boundary() {
        assert_eq!(truncate("short".into(), 1024), "short");
        let long = "λ".repeat(2000); // 2 bytes each
        let cut = truncate(long, 101);
        assert!(cut.len() <= 101 + 30, "{}", cut.len());
        assert!(cut.ends_with("more bytes)"), "{cut}");
        assert!(cut.starts_with("λλ"));
    }
}
