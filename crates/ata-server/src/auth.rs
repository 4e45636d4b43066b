//! The optional bearer-token check on controller-facing calls.

use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::metadata::MetadataMap;
use tonic::service::Interceptor;
use tonic::{Request, Status};

use crate::error::ServeError;
use crate::metrics::Metrics;

/// A tonic interceptor that admits a call only when it carries
/// `authorization: Bearer <token>` with the configured token (compared in constant time).
/// The token is never logged nor echoed (its `Debug` shows nothing of it). Without a token
/// ([`BearerAuth::off`]) every call is admitted.
#[derive(Clone)]
pub struct BearerAuth {
    token: Option<Arc<[u8]>>,
    /// Where refused calls are counted (`ata_requests_total{method=LABEL,
    /// code="UNAUTHENTICATED"}`: an interceptor does not see the method, only the service).
    metrics: Option<(Arc<Metrics>, &'static str)>,
}

impl std::fmt::Debug for BearerAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BearerAuth").field("on", &self.token.is_some()).finish_non_exhaustive()
    }
}

impl BearerAuth {
    /// An interceptor expecting `token`.
    pub fn new(token: &str) -> Self {
        Self { token: Some(Arc::from(token.as_bytes())), metrics: None }
    }

    /// An interceptor that admits every call (auth off).
    pub fn off() -> Self {
        Self { token: None, metrics: None }
    }

    /// The same check, counting refused calls in `metrics` under method `label`.
    pub fn counted(&self, metrics: &Arc<Metrics>, label: &'static str) -> Self {
        Self { token: self.token.clone(), metrics: Some((Arc::clone(metrics), label)) }
    }

    /// Checks the `Authorization` header of an HTTP request (live view, `/metrics`):
    /// `Bearer <token>`, or `Basic` with the token as the password (what a browser sends
    /// after its login prompt; the user name is ignored).
    pub fn check_http(
        &self,
        header: Option<&hyper::header::HeaderValue>,
    ) -> Result<(), ServeError> {
        let Some(token) = &self.token else { return Ok(()) };
        let refused = || {
            ServeError::Unauthenticated(
                "needs `Authorization: Bearer <token>` (or Basic with the token as password)"
                    .into(),
            )
        };
        let value = header.map(|h| h.as_bytes()).ok_or_else(refused)?;
        let presented = match (value.get(..7), value.get(..6)) {
            (Some(s), _) if s.eq_ignore_ascii_case(b"bearer ") => value[7..].trim_ascii().to_vec(),
            (_, Some(s)) if s.eq_ignore_ascii_case(b"basic ") => {
                let decoded = base64_decode(value[6..].trim_ascii()).ok_or_else(refused)?;
                let colon = decoded.iter().position(|&b| b == b':').ok_or_else(refused)?;
                decoded[colon + 1..].to_vec()
            }
            _ => return Err(refused()),
        };
        if bool::from(presented.as_slice().ct_eq(token)) { Ok(()) } else { Err(refused()) }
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
                if let Some((metrics, label)) = &self.metrics {
                    metrics.request(label, e.code());
                }
                Err(e.to_status())
            }
        }
    }
}

/// Standard base64 (RFC 4648, padding optional); `None` on any other byte.
fn base64_decode(text: &[u8]) -> Option<Vec<u8>> {
    let value = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let text = text.strip_suffix(b"==").or_else(|| text.strip_suffix(b"=")).unwrap_or(text);
    let mut out = Vec::with_capacity(text.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0u32);
    for &c in text {
        acc = (acc << 6) | u32::from(value(c)?);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    Some(out)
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

    #[test]
    fn http_requests_take_bearer_or_basic() {
        use hyper::header::HeaderValue;
        let auth = BearerAuth::new("s3cret");
        let h = |v: &'static str| HeaderValue::from_static(v);
        assert!(auth.check_http(Some(&h("Bearer s3cret"))).is_ok());
        // base64("viewer:s3cret")
        assert!(auth.check_http(Some(&h("Basic dmlld2VyOnMzY3JldA=="))).is_ok());
        // base64("viewer:s3cre")
        assert!(auth.check_http(Some(&h("Basic dmlld2VyOnMzY3Jl"))).is_err());
        assert!(auth.check_http(Some(&h("Basic !!!"))).is_err());
        assert!(auth.check_http(None).is_err());
        assert!(BearerAuth::off().check_http(None).is_ok());
        assert_eq!(base64_decode(b"YWJj").as_deref(), Some(&b"abc"[..]));
    }
}
