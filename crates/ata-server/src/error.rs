//! The one place where middleware errors become gRPC status codes.

use ata_backend_core::{BackendError, GuidanceError};
use tonic::{Code, Status};

/// Longest message of a status the middleware answers, bytes (what a message quotes from
/// the request is cut shorter still, see [`ata_backend_core::clip`]).
pub const MAX_STATUS_MESSAGE: usize = 1024;

/// Every way a middleware call can fail. [`ServeError::code`] is the only mapping to gRPC codes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServeError {
    /// Malformed request; `field` is the path of the offending field.
    #[error("{field}: {reason}")]
    InvalidArgument {
        /// Field path, e.g. `observation.cameras[0].image.data`.
        field: String,
        /// What is wrong, with the limit it broke.
        reason: String,
    },
    /// Unknown or expired episode.
    #[error("episode_id: {0}")]
    NotFound(String),
    /// A server limit was reached (episode cap).
    #[error("{0}")]
    ResourceExhausted(String),
    /// The call cannot run in the current state (fail-closed without attention support, a
    /// configuration that does not fit the backend).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A time budget ran out (fail-closed attention probe).
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The server cannot serve right now (shutting down, backend not yet described).
    #[error("{0}")]
    Unavailable(String),
    /// The backend failed.
    #[error("{0}")]
    Backend(#[from] BackendError),
    /// The call carries no bearer token, or a wrong one (the message never holds the token).
    #[error("unauthenticated: {0}")]
    Unauthenticated(String),
    /// A bug or a malformed backend answer.
    #[error("internal: {0}")]
    Internal(String),
}

impl ServeError {
    /// An INVALID_ARGUMENT for `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), reason: reason.into() }
    }

    /// A validation error from the guidance core or the wire conversions, under `prefix`
    /// (empty for none).
    pub fn from_field(e: GuidanceError, prefix: &str) -> Self {
        let e = if prefix.is_empty() { e } else { e.within(prefix) };
        Self::InvalidArgument { field: e.field, reason: e.reason }
    }

    /// The gRPC status code of this error.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument { .. } => Code::InvalidArgument,
            Self::NotFound(_) => Code::NotFound,
            Self::ResourceExhausted(_) => Code::ResourceExhausted,
            Self::FailedPrecondition(_) => Code::FailedPrecondition,
            Self::DeadlineExceeded(_) => Code::DeadlineExceeded,
            Self::Unavailable(_) => Code::Unavailable,
            Self::Unauthenticated(_) => Code::Unauthenticated,
            Self::Internal(_) => Code::Internal,
            Self::Backend(b) => match b {
                BackendError::Unavailable(_) => Code::Unavailable,
                BackendError::DeadlineExceeded(_) => Code::DeadlineExceeded,
                BackendError::InvalidInput { .. } => Code::InvalidArgument,
                BackendError::Unsupported(_) => Code::FailedPrecondition,
                BackendError::Overloaded(_) => Code::ResourceExhausted,
                BackendError::Internal(_) => Code::Internal,
            },
        }
    }

    /// The gRPC status sent to the controller; its message is at most
    /// [`MAX_STATUS_MESSAGE`] bytes (clients refuse oversized `grpc-message` headers).
    pub fn to_status(&self) -> Status {
        Status::new(self.code(), self.message())
    }

    /// The error's text, at most [`MAX_STATUS_MESSAGE`] bytes.
    pub fn message(&self) -> String {
        ata_backend_core::limits::truncate_message(&self.to_string(), MAX_STATUS_MESSAGE)
    }
}

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Self {
        e.to_status()
    }
}

/// The metrics label of a status code (`OK` for success).
pub fn code_label(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_and_messages() {
        let e = ServeError::from_field(GuidanceError::new("fx", "must be > 0, got 0"), "camera");
        assert_eq!(e.code(), Code::InvalidArgument);
        assert_eq!(e.to_status().message(), "camera.fx: must be > 0, got 0");
        let b = ServeError::Backend(BackendError::InvalidInput {
            field: "observation".into(),
            reason: "no".into(),
        });
        assert_eq!(b.code(), Code::InvalidArgument);
        assert!(b.to_string().starts_with("backend: observation"));
        assert_eq!(
            ServeError::Backend(BackendError::Unavailable("x".into())).code(),
            Code::Unavailable
        );
        assert_eq!(code_label(ServeError::NotFound("x".into()).code()), "NOT_FOUND");
    }
}
