//! The optional bearer-token check on controller-facing calls.

use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::metadata::MetadataMap;
use tonic::service::Interceptor;
use tonic::{Request, Status};

use crate::error::ServeError;

/// A tonic interceptor that admits a call only when it carries
/// `authorization: Bearer <token>` with the configured token (compared in constant time).
/// The token is never logged nor echoed (its `Debug` shows nothing of it). Without a token
/// ([`BearerAuth::off`]) every call is admitted.
#[derive(Clone)]
pub struct BearerAuth {
    token: Option<Arc<[u8]>>,
}

impl std::fmt::Debug for BearerAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BearerAuth").field("on", &self.token.is_some()).finish_non_exhaustive()
    }
}

impl BearerAuth {
    /// An interceptor expecting `token`.
    pub fn new(token: &str) -> Self {
        Self { token: Some(Arc::from(token.as_bytes())) }
    }

    /// An interceptor that admits every call (auth off).
    pub fn off() -> Self {
        Self { token: None }
    }

    /// Whether a token is required.
    pub fn is_on(&self) -> bool {
        self.token.is_some()
    }

    /// Checks the `authorization` header of a call.
    pub fn check(&self, metadata: &MetadataMap) -> Result<(), ServeError> {
        let Some(token) = &self.token else { return Ok(()) };
        let Some(value) = metadata.get("authorization") else {
            return Err(ServeError::Unauthenticated(
                "missing `authorization: Bearer <token>` metadata".into(),
            ));
        };
        let value = value.as_bytes();
        let presented = match value.get(..7) {
            Some(scheme) if scheme.eq_ignore_ascii_case(b"bearer ") => value[7..].trim_ascii(),
            _ => {
                return Err(ServeError::Unauthenticated(
                    "the `authorization` metadata must be `Bearer <token>`".into(),
                ));
            }
        };
        if bool::from(presented.ct_eq(token)) {
            Ok(())
        } else {
            Err(ServeError::Unauthenticated("wrong bearer token".into()))
        }
    }
}

impl Interceptor for BearerAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        match self.check(request.metadata()) {
            Ok(()) => Ok(request),
            Err(e) => {
                tracing::debug!(error = %e, "call refused");
                Err(e.to_status())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(value: &str) -> MetadataMap {
        let mut m = MetadataMap::new();
        m.insert("authorization", value.parse().unwrap());
        m
    }

    #[test]
    fn tokens_are_checked() {
        let auth = BearerAuth::new("s3cret");
        assert!(auth.check(&with("Bearer s3cret")).is_ok());
        assert!(auth.check(&with("bearer s3cret")).is_ok());
        let missing = auth.check(&MetadataMap::new()).unwrap_err();
        assert!(missing.to_string().contains("missing"));
        let wrong = auth.check(&with("Bearer s3cre")).unwrap_err();
        assert!(wrong.to_string().contains("wrong"));
        assert!(!wrong.to_string().contains("s3cr"));
        assert!(auth.check(&with("Basic s3cret")).is_err());
        assert!(auth.check(&with("Bearer")).is_err());
        assert_eq!(wrong.code(), tonic::Code::Unauthenticated);
        assert!(BearerAuth::off().check(&MetadataMap::new()).is_ok());
    }
}
