//! The daemon's errors and their one mapping to gRPC statuses, with AIP-193 details: every status
//! carries a `google.rpc.ErrorInfo` (reason, domain `cknet.v1`), INVALID_ARGUMENT a `BadRequest`
//! naming the field, RESOURCE_EXHAUSTED a `RetryInfo` with the delay worth waiting, NOT_FOUND (an
//! unknown model) a `ResourceInfo`.

use std::time::Duration;
use tonic::{Code, Status};
use tonic_types::{ErrorDetails, StatusExt};

/// The `ErrorInfo.domain` of every error the daemon returns.
pub const ERROR_DOMAIN: &str = "cknet.v1";

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A request field is malformed; `field` names it as the client wrote it (e.g. `controls.shape`).
    #[error("{field}: {reason}")]
    InvalidArgument { field: String, reason: String },
    #[error("{0}")]
    FailedPrecondition(String),
    /// A request names a model the daemon does not serve.
    #[error("model `{name}` is not served here; this daemon serves: {known}")]
    ModelNotFound { name: String, known: String },
    #[error("server busy: {reason}")]
    ResourceExhausted {
        reason: String,
        retry_after: Duration,
    },
    #[error("the call was cancelled")]
    Cancelled,
    #[error("deadline exceeded after {0}")]
    DeadlineExceeded(String),
    #[error("server shutting down")]
    Unavailable,
    /// The daemon drains while a stream is open; the message says how to go on elsewhere.
    #[error("{0}")]
    Draining(String),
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

    /// No capacity now; a retry after `retry_after` has a fair chance.
    pub fn busy(reason: impl Into<String>, retry_after: Duration) -> Self {
        Self::ResourceExhausted {
            reason: reason.into(),
            retry_after,
        }
    }

    /// The gRPC status code this error maps to.
    pub fn code(&self) -> Code {
        match self {
            ServeError::InvalidArgument { .. } => Code::InvalidArgument,
            ServeError::FailedPrecondition(_) => Code::FailedPrecondition,
            ServeError::ModelNotFound { .. } => Code::NotFound,
            ServeError::ResourceExhausted { .. } => Code::ResourceExhausted,
            ServeError::Cancelled => Code::Cancelled,
            ServeError::DeadlineExceeded(_) => Code::DeadlineExceeded,
            ServeError::Unavailable | ServeError::Draining(_) => Code::Unavailable,
            ServeError::Internal(_) => Code::Internal,
        }
    }

    /// `ErrorInfo.reason`: a constant per kind of failure, for clients to branch on.
    pub fn reason(&self) -> &'static str {
        match self {
            ServeError::InvalidArgument { .. } => "INVALID_FIELD",
            ServeError::FailedPrecondition(_) => "FAILED_PRECONDITION",
            ServeError::ModelNotFound { .. } => "MODEL_NOT_FOUND",
            ServeError::ResourceExhausted { .. } => "OVERLOADED",
            ServeError::Cancelled => "CANCELLED",
            ServeError::DeadlineExceeded(_) => "DEADLINE_EXCEEDED",
            ServeError::Unavailable | ServeError::Draining(_) => "SHUTTING_DOWN",
            ServeError::Internal(_) => "INTERNAL",
        }
    }
}

impl From<crate::goal::Error> for ServeError {
    fn from(e: crate::goal::Error) -> Self {
        ServeError::invalid(e.field, e.reason)
    }
}

impl From<crate::wire::FieldError> for ServeError {
    fn from(e: crate::wire::FieldError) -> Self {
        ServeError::invalid(e.field, e.reason)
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
        let code = e.code();
        let mut details = ErrorDetails::new();
        details.set_error_info(e.reason(), ERROR_DOMAIN, std::collections::HashMap::new());
        match &e {
            ServeError::InvalidArgument { field, reason } => {
                details.add_bad_request_violation(
                    truncate(field.clone(), MAX_FIELD_BYTES),
                    truncate(reason.clone(), MAX_MESSAGE_BYTES),
                );
            }
            ServeError::ResourceExhausted { retry_after, .. } => {
                details.set_retry_info(Some(*retry_after));
            }
            ServeError::ModelNotFound { name, known } => {
                details.set_resource_info("cknet.v1.Model", name, "", format!("served: {known}"));
            }
            _ => {}
        }
        Status::with_error_details(code, truncate(e.to_string(), MAX_MESSAGE_BYTES), details)
    }
}

/// Longest status message (it travels as a header and is logged): a message that echoes a
/// 5-million-entry shape must not become a 50 MB header.
pub const MAX_MESSAGE_BYTES: usize = 1024;
/// Longest field name a `BadRequest` violation echoes.
const MAX_FIELD_BYTES: usize = 128;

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
