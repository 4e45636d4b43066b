use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention,
    PredictRequest,
};
use ata_proto::v1 as pb;
use hyper_util::client::legacy::connect::HttpConnector;
use hyper_util::rt::{TokioExecutor, TokioTimer};
use pb::policy_backend_client::PolicyBackendClient;

/// The plaintext HTTP/2 transport: hyper's pooled client directly.
type PlainTransport = hyper_util::client::legacy::Client<HttpConnector, tonic::body::Body>;

/// The transport under the generated client: hyper's pooled client for plaintext TCP, a tonic
/// channel for TLS (rustls over [`crate::net::Connector`]) and for Unix-domain sockets
/// ([`crate::net::UnixConnector`]).
// The plaintext client is the hot path: boxing it would add an indirection per call to save
// stack space on a value that lives once per backend.
#[allow(clippy::large_enum_variant)]
#[derive(Clone)]
enum Transport {
    Plain(PlainTransport),
    Channel(tonic::transport::Channel),
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;
type Req = tonic::codegen::http::Request<tonic::body::Body>;
type Resp = tonic::codegen::http::Response<tonic::body::Body>;

impl tonic::codegen::Service<Req> for Transport {
    type Response = Resp;
    type Error = BoxError;
    type Future = Pin<Box<dyn Future<Output = Result<Resp, BoxError>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), BoxError>> {
        match self {
            Self::Plain(c) => {
                tonic::codegen::Service::<Req>::poll_ready(c, cx).map_err(BoxError::from)
            }
            Self::Channel(c) => {
                tonic::codegen::Service::<Req>::poll_ready(c, cx).map_err(BoxError::from)
            }
        }
    }

    fn call(&mut self, request: Req) -> Self::Future {
        match self {
            Self::Plain(c) => {
                let f = tonic::codegen::Service::call(c, request);
                Box::pin(async move { Ok(f.await?.map(tonic::body::Body::new)) })
            }
            Self::Channel(c) => {
                let f = tonic::codegen::Service::call(c, request);
                Box::pin(async move { Ok(f.await?) })
            }
        }
    }
}

/// TLS settings of the connection to a remote backend (`https://` / `grpc+tls://`).
#[derive(Clone, Default, PartialEq, Eq)]
pub struct BackendTls {
    /// PEM CA bundle that signed the backend's certificate; `None`: the system's roots.
    pub ca_pem: Option<Vec<u8>>,
    /// PEM client certificate chain and private key, for a backend that requires mTLS.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// Name checked against the backend's certificate; `None`: the URI's host.
    pub domain: Option<String>,
}

impl std::fmt::Debug for BackendTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never prints the private key.
        f.debug_struct("BackendTls")
            .field("ca", &self.ca_pem.is_some())
            .field("client_identity", &self.identity.is_some())
            .field("domain", &self.domain)
            .finish()
    }
}

use crate::{DEFAULT_MAX_MESSAGE_BYTES, HTTP2_MAX_FRAME, HTTP2_WINDOW, status_to_error};
use ata_proto::convert::{
    attention_from_proto, attention_request_to_proto, info_from_proto, predict_request_to_proto,
    predict_response_from_proto,
};

/// Deadlines and retry policy of a [`GrpcBackend`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrpcBackendOptions {
    /// Deadline of one attempt (sent as `grpc-timeout` and enforced locally).
    pub timeout: Duration,
    /// TCP connect timeout.
    pub connect_timeout: Duration,
    /// Extra attempts after an UNAVAILABLE answer (0 = no retry).
    pub retries: u32,
    /// Backoff before the first retry; doubled after each, up to `backoff_max`.
    pub backoff_initial: Duration,
    /// Longest backoff.
    pub backoff_max: Duration,
    /// Largest message sent or accepted, bytes.
    pub max_message_bytes: usize,
    /// TLS settings, used when the target is `https://` (`None`: the system's roots, no
    /// client certificate).
    pub tls: Option<BackendTls>,
}

impl Default for GrpcBackendOptions {
    /// 5 s deadline, 1 s connect timeout, 3 retries from 10 ms doubling to 200 ms, 64 MiB.
    fn default() -> Self {
        Self {
            timeout: Duration::from_secs(5),
            connect_timeout: Duration::from_secs(1),
            retries: 3,
            backoff_initial: Duration::from_millis(10),
            backoff_max: Duration::from_millis(200),
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            tls: None,
        }
    }
}

impl GrpcBackendOptions {
    /// The wait before retry number `attempt` (0-based).
    pub fn backoff(&self, attempt: u32) -> Duration {
        let factor = 1u32.checked_shl(attempt.min(30)).unwrap_or(u32::MAX);
        self.backoff_initial.saturating_mul(factor).min(self.backoff_max)
    }
}

/// A remote `ata.v1.PolicyBackend`. The channel connects lazily and reconnects by itself
/// after the server goes away; calls fail fast with UNAVAILABLE while it is down.
#[derive(Clone)]
pub struct GrpcBackend {
    client: PolicyBackendClient<Transport>,
    options: GrpcBackendOptions,
    target: String,
}

impl std::fmt::Debug for GrpcBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GrpcBackend").field("target", &self.target).finish_non_exhaustive()
    }
}

impl GrpcBackend {
    /// A backend at `target` (`http://host:port`, `https://host:port` for TLS, `host:port`,
    /// or `unix:///path/to.sock` for a co-located server on a Unix-domain socket). Does not
    /// connect yet.
    pub fn connect_lazy(target: &str, options: GrpcBackendOptions) -> Result<Self, BackendError> {
        if let Some(path) = crate::net::unix_path(target) {
            return Self::unix(target, path, options);
        }
        let uri = match target.strip_prefix("grpc+tls://") {
            Some(rest) => format!("https://{rest}"),
            None if target.contains("://") => target.to_string(),
            None => format!("http://{target}"),
        };
        let origin: tonic::transport::Uri = uri
            .parse()
            .map_err(|e| BackendError::Internal(format!("backend address {target:?}: {e}")))?;
        if origin.scheme_str() == Some("https") {
            let transport = Transport::Channel(tls_channel(&origin, &options)?);
            let client = PolicyBackendClient::with_origin(transport, origin)
                .max_decoding_message_size(options.max_message_bytes)
                .max_encoding_message_size(options.max_message_bytes);
            return Ok(Self { client, options, target: uri });
        }
        // hyper's pooled HTTP/2 client directly (no tower buffer task between the caller and
        // the connection): reconnects on the next call after a connection is lost.
        let mut connector = HttpConnector::new();
        connector.set_nodelay(true);
        connector.set_connect_timeout(Some(options.connect_timeout));
        connector.set_send_buffer_size(Some(crate::net::SOCKET_BUFFER as usize));
        connector.set_recv_buffer_size(Some(crate::net::SOCKET_BUFFER as usize));
        let transport = hyper_util::client::legacy::Client::builder(TokioExecutor::new())
            .timer(TokioTimer::new())
            .pool_timer(TokioTimer::new())
            .http2_only(true)
            .http2_initial_stream_window_size(HTTP2_WINDOW)
            .http2_initial_connection_window_size(HTTP2_WINDOW * 2)
            .http2_max_frame_size(HTTP2_MAX_FRAME)
            .http2_keep_alive_interval(Duration::from_secs(30))
            .http2_keep_alive_while_idle(true)
            .build(connector);
        let client = PolicyBackendClient::with_origin(Transport::Plain(transport), origin)
            .max_decoding_message_size(options.max_message_bytes)
            .max_encoding_message_size(options.max_message_bytes);
        Ok(Self { client, options, target: uri })
    }

    /// A plaintext HTTP/2 channel over the Unix-domain socket at `path` (`:authority`
    /// `localhost`); reconnects on the next call after the server went away.
    #[cfg(unix)]
    fn unix(
        target: &str,
        path: std::path::PathBuf,
        options: GrpcBackendOptions,
    ) -> Result<Self, BackendError> {
        if path.as_os_str().is_empty() {
            return Err(BackendError::Internal(format!(
                "backend address {target:?}: no socket path (expected unix:///path/to.sock)"
            )));
        }
        let origin = tonic::transport::Uri::from_static("http://localhost");
        let endpoint = tonic::transport::Endpoint::from(origin.clone())
            .http2_keep_alive_interval(Duration::from_secs(30))
            .keep_alive_while_idle(true);
        let connector = crate::net::UnixConnector::new(path.clone(), options.connect_timeout);
        let transport = Transport::Channel(crate::channel_with(endpoint, connector));
        let client = PolicyBackendClient::with_origin(transport, origin)
            .max_decoding_message_size(options.max_message_bytes)
            .max_encoding_message_size(options.max_message_bytes);
        Ok(Self { client, options, target: format!("unix://{}", path.display()) })
    }

    #[cfg(not(unix))]
    fn unix(
        target: &str,
        _path: std::path::PathBuf,
        _options: GrpcBackendOptions,
    ) -> Result<Self, BackendError> {
        Err(BackendError::Internal(format!(
            "backend address {target:?}: Unix-domain sockets need a Unix system"
        )))
    }

    /// The target URI.
    pub fn target(&self) -> &str {
        &self.target
    }

    async fn call<Req, Resp, F, Fut>(
        &self,
        method: &'static str,
        message: Req,
        f: F,
    ) -> Result<Resp, BackendError>
    where
        Req: Clone,
        F: Fn(PolicyBackendClient<Transport>, tonic::Request<Req>) -> Fut,
        Fut: Future<Output = Result<tonic::Response<Resp>, tonic::Status>>,
    {
        call_with_retries(&self.options, &self.target, method, |timeout| {
            let mut request = tonic::Request::new(message.clone());
            request.set_timeout(timeout);
            let call = f(self.client.clone(), request);
            async move { call.await.map(tonic::Response::into_inner).map_err(|s| status_to_error(&s)) }
        })
        .await
    }
}

/// Runs a backend call with `options`' deadline and retry policy: each attempt gets
/// `options.timeout` (capped by the caller's remaining [`crate::deadline`]), is passed that
/// timeout (to send on), and is abandoned with DEADLINE_EXCEEDED when it runs past it;
/// UNAVAILABLE answers are retried `options.retries` times with [`GrpcBackendOptions::backoff`]
/// while the caller's deadline leaves time. Shared by every transport to a remote backend.
pub async fn call_with_retries<T, F, Fut>(
    options: &GrpcBackendOptions,
    target: &str,
    method: &'static str,
    mut attempt_once: F,
) -> Result<T, BackendError>
where
    F: FnMut(Duration) -> Fut,
    Fut: Future<Output = Result<T, BackendError>>,
{
    let mut attempt = 0u32;
    loop {
        // The caller's remaining time (crate::deadline) caps each attempt's deadline.
        let left = crate::deadline::remaining();
        let (timeout, capped) = match left {
            Some(left) if left < options.timeout => (left, true),
            _ => (options.timeout, false),
        };
        if timeout.is_zero() {
            return Err(BackendError::DeadlineExceeded(format!(
                "{method} at {target}: the caller's deadline passed before attempt {}",
                attempt + 1
            )));
        }
        let error = match tokio::time::timeout(timeout, attempt_once(timeout)).await {
            Ok(Ok(out)) => return Ok(out),
            Ok(Err(error)) => error,
            Err(_) => BackendError::DeadlineExceeded(format!(
                "{method} at {target}: no answer within {timeout:?}{}",
                if capped { " (the caller's remaining deadline)" } else { "" }
            )),
        };
        let wait = options.backoff(attempt);
        let time_for_retry = crate::deadline::remaining().is_none_or(|left| left > wait);
        if error.is_retryable() && attempt < options.retries && time_for_retry {
            tracing::debug!(method, attempt, ?wait, %error, "retrying backend call");
            tokio::time::sleep(wait).await;
            attempt += 1;
            continue;
        }
        return Err(match error {
            BackendError::Unavailable(m) => BackendError::Unavailable(format!(
                "{method} at {target} failed after {} attempt(s): {m}",
                attempt + 1
            )),
            other => other,
        });
    }
}

/// A lazily connecting rustls channel to `origin` through [`crate::net::Connector`].
fn tls_channel(
    origin: &tonic::transport::Uri,
    options: &GrpcBackendOptions,
) -> Result<tonic::transport::Channel, BackendError> {
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};
    let bad = |e: tonic::transport::Error| BackendError::Internal(format!("backend TLS: {e}"));
    let settings = options.tls.clone().unwrap_or_default();
    let mut tls = ClientTlsConfig::new();
    tls = match &settings.ca_pem {
        Some(ca) => tls.ca_certificate(Certificate::from_pem(ca)),
        None => tls.with_native_roots(),
    };
    if let Some((cert, key)) = &settings.identity {
        tls = tls.identity(Identity::from_pem(cert, key));
    }
    if let Some(domain) = &settings.domain {
        tls = tls.domain_name(domain.clone());
    }
    let endpoint = Endpoint::from(origin.clone())
        .connect_timeout(options.connect_timeout)
        .tls_config(tls)
        .map_err(bad)?;
    Ok(crate::channel(endpoint))
}

#[async_trait::async_trait]
impl Backend for GrpcBackend {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        let info = self
            .call("Info", pb::InfoRequest {}, |mut c, r| async move { c.info(r).await })
            .await?;
        let info = info_from_proto(info);
        info.validate()?;
        Ok(info)
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        let message = predict_request_to_proto(&request);
        let out =
            self.call("Predict", message, |mut c, r| async move { c.predict(r).await }).await?;
        predict_response_from_proto(out)
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        let message = attention_request_to_proto(&request);
        let out =
            self.call("Attention", message, |mut c, r| async move { c.attention(r).await }).await?;
        Ok(out.cameras.into_iter().map(attention_from_proto).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_caps() {
        let o = GrpcBackendOptions::default();
        assert_eq!(o.backoff(0), Duration::from_millis(10));
        assert_eq!(o.backoff(1), Duration::from_millis(20));
        assert_eq!(o.backoff(10), Duration::from_millis(200));
        assert_eq!(o.backoff(u32::MAX), Duration::from_millis(200));
    }

    #[test]
    fn bad_addresses_are_errors_not_panics() {
        assert!(GrpcBackend::connect_lazy("http://[::1", GrpcBackendOptions::default()).is_err());
    }
}
