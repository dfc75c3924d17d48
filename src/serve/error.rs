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
        Status::new(code, e.to_string())
    }
}

pub type Result<T> = std::result::Result<T, ServeError>;
