/// Why a backend call failed. The middleware maps each variant to one gRPC status code.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BackendError {
    /// The backend cannot be reached (connection refused, reset, not started): retryable.
    #[error("backend unavailable: {0}")]
    Unavailable(String),
    /// The backend did not answer within its deadline.
    #[error("backend deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// The backend rejected the observation.
    #[error("backend: {field}: {reason}")]
    InvalidInput {
        /// The offending input, as the backend named it.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The backend does not implement this call (e.g. no attention probe).
    #[error("backend does not support {0}")]
    Unsupported(String),
    /// The backend is overloaded.
    #[error("backend overloaded: {0}")]
    Overloaded(String),
    /// The backend failed or answered something malformed.
    #[error("backend error: {0}")]
    Internal(String),
}

impl BackendError {
    /// Whether retrying the same call may succeed (only [`BackendError::Unavailable`]).
    pub fn is_retryable(&self) -> bool {
        matches!(self, Self::Unavailable(_))
    }

    /// A stable short label for metrics and reports.
    pub fn code(&self) -> &'static str {
        match self {
            Self::Unavailable(_) => "unavailable",
            Self::DeadlineExceeded(_) => "deadline_exceeded",
            Self::InvalidInput { .. } => "invalid_input",
            Self::Unsupported(_) => "unsupported",
            Self::Overloaded(_) => "overloaded",
            Self::Internal(_) => "internal",
        }
    }
}
