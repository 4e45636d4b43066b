use ata_backend_core::BackendError;
use tonic::{Code, Status};

/// How a backend's gRPC status is read by the middleware.
pub fn status_to_error(status: &Status) -> BackendError {
    let msg = status.message().to_string();
    match status.code() {
        Code::InvalidArgument => match msg.split_once(": ") {
            Some((field, reason)) if !field.contains(' ') => {
                BackendError::InvalidInput { field: field.into(), reason: reason.into() }
            }
            _ => BackendError::InvalidInput { field: "observation".into(), reason: msg },
        },
        Code::Unavailable => BackendError::Unavailable(msg),
        Code::DeadlineExceeded => BackendError::DeadlineExceeded(msg),
        Code::Unimplemented => BackendError::Unsupported(msg),
        Code::ResourceExhausted => BackendError::Overloaded(msg),
        // A connection torn down mid-call surfaces as UNKNOWN/CANCELLED with a transport
        // message; it is an outage, not a model error.
        Code::Unknown | Code::Cancelled if is_transport(&msg) => BackendError::Unavailable(msg),
        // tonic answers a call that ran past its grpc-timeout with CANCELLED "Timeout expired".
        Code::Cancelled if msg.eq_ignore_ascii_case("timeout expired") => {
            BackendError::DeadlineExceeded(format!("backend: {msg}"))
        }
        other => BackendError::Internal(format!("{other:?}: {msg}")),
    }
}

fn is_transport(msg: &str) -> bool {
    let m = msg.to_ascii_lowercase();
    ["transport", "connect", "client error", "broken pipe", "h2 protocol", "stream closed"]
        .iter()
        .any(|k| m.contains(k))
}

/// How a backend served over gRPC reports a [`BackendError`].
pub fn error_to_status(e: &BackendError) -> Status {
    match e {
        BackendError::InvalidInput { field, reason } => {
            Status::invalid_argument(format!("{field}: {reason}"))
        }
        BackendError::Unavailable(m) => Status::unavailable(m.clone()),
        BackendError::DeadlineExceeded(m) => Status::deadline_exceeded(m.clone()),
        BackendError::Unsupported(m) => Status::unimplemented(m.clone()),
        BackendError::Overloaded(m) => Status::resource_exhausted(m.clone()),
        BackendError::Internal(m) => Status::internal(m.clone()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        let all = [
            BackendError::InvalidInput { field: "observation.x".into(), reason: "bad".into() },
            BackendError::Unavailable("down".into()),
            BackendError::DeadlineExceeded("slow".into()),
            BackendError::Unsupported("attention".into()),
            BackendError::Overloaded("busy".into()),
        ];
        for e in all {
            assert_eq!(status_to_error(&error_to_status(&e)), e);
        }
        let t = Status::unknown("transport error: connection reset");
        assert!(status_to_error(&t).is_retryable());
        assert!(!status_to_error(&Status::internal("x")).is_retryable());
        let expired = status_to_error(&Status::cancelled("Timeout expired"));
        assert!(matches!(expired, BackendError::DeadlineExceeded(_)), "{expired:?}");
    }
}
