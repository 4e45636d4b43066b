//! The caller's deadline, carried to backend calls without changing the
//! [`Backend`](ata_backend_core::Backend) trait.
//!
//! The middleware runs each controller call inside [`scope`] with the instant its caller's
//! `grpc-timeout` runs out. [`GrpcBackend`](crate::GrpcBackend) reads it with [`current`]:
//! each attempt's `grpc-timeout` is the smaller of its own per-call timeout and the time left,
//! and it does not retry when the backoff would end past the deadline. In-process backends
//! need nothing: the middleware stops waiting for them at the deadline.

use std::future::Future;
use std::time::{Duration, Instant};

tokio::task_local! {
    static DEADLINE: Instant;
}

/// Runs `f` with `deadline` as the current deadline (`None`: runs `f` as it is, keeping an
/// enclosing scope's deadline).
pub async fn scope<F: Future>(deadline: Option<Instant>, f: F) -> F::Output {
    match deadline {
        Some(d) => DEADLINE.scope(d, f).await,
        None => f.await,
    }
}

/// The deadline of the enclosing [`scope`], if any.
pub fn current() -> Option<Instant> {
    DEADLINE.try_with(|d| *d).ok()
}

/// Time left before the current deadline (`None` without one; zero once it has passed).
pub fn remaining() -> Option<Duration> {
    current().map(|d| d.saturating_duration_since(Instant::now()))
}

/// Parses a `grpc-timeout` header value: 1 to 8 ASCII digits and a unit (`H`, `M`, `S`, `m`,
/// `u`, `n`), as in the gRPC over HTTP/2 spec. `None` when malformed.
pub fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    let unit = value.chars().last()?;
    let digits = &value[..value.len() - unit.len_utf8()];
    if digits.is_empty() || digits.len() > 8 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        'H' => Duration::from_secs(n * 3600),
        'M' => Duration::from_secs(n * 60),
        'S' => Duration::from_secs(n),
        'm' => Duration::from_millis(n),
        'u' => Duration::from_micros(n),
        'n' => Duration::from_nanos(n),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_values() {
        assert_eq!(parse_grpc_timeout("250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("99999999n"), Some(Duration::from_nanos(99_999_999)));
        for bad in ["", "m", "123456789m", "12x", "-1S", "1.5S", "५S"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{bad:?}");
        }
    }

    #[tokio::test]
    async fn scoped_deadline_is_visible_inside_only() {
        assert_eq!(current(), None);
        let d = Instant::now() + Duration::from_secs(5);
        let inner = scope(Some(d), async { (current(), remaining()) }).await;
        assert_eq!(inner.0, Some(d));
        assert!(inner.1.is_some_and(|r| r <= Duration::from_secs(5)));
        assert_eq!(scope(None, async { current() }).await, None);
        assert_eq!(current(), None);
    }
}
