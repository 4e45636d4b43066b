use std::future::Future;
use std::sync::Arc;
use std::time::Instant;

use ata_backend_core::{AttentionRequest, Backend, PredictRequest};
use ata_proto::v1 as pb;
use pb::policy_backend_server::{PolicyBackend, PolicyBackendServer};
use tokio::net::TcpListener;
use tonic::{Request, Response, Status};

use crate::{DEFAULT_MAX_MESSAGE_BYTES, deadline, error_to_status, server_builder};
use ata_proto::convert::{
    DecodeLimits, actions_to_proto, attention_to_proto, context_from_proto, info_to_proto,
    observation_from_proto,
};

/// Serves any [`Backend`] as `ata.v1.PolicyBackend`. Incoming observations are validated like
/// the middleware's (JPEG/PNG accepted too).
pub struct BackendService {
    backend: Arc<dyn Backend>,
    limits: DecodeLimits,
}

impl BackendService {
    /// Wraps `backend`.
    pub fn new(backend: Arc<dyn Backend>, limits: DecodeLimits) -> Self {
        Self { backend, limits }
    }

    fn observation(
        &self,
        obs: Option<pb::Observation>,
    ) -> Result<ata_backend_core::Observation, Status> {
        let obs = obs.ok_or_else(|| Status::invalid_argument("observation: is required"))?;
        observation_from_proto(obs, &self.limits)
            .map_err(|e| Status::invalid_argument(e.within("observation").to_string()))
    }
}

/// When the caller's `grpc-timeout` runs out: the served backend sees it as
/// [`deadline::current`] (so a backend that calls further services can pass it on).
fn request_deadline<T>(request: &Request<T>) -> Option<Instant> {
    let value = request.metadata().get("grpc-timeout")?.to_str().ok()?;
    Some(Instant::now() + deadline::parse_grpc_timeout(value)?)
}

#[tonic::async_trait]
impl PolicyBackend for BackendService {
    async fn info(
        &self,
        _request: Request<pb::InfoRequest>,
    ) -> Result<Response<pb::BackendInfo>, Status> {
        let info = self.backend.info().await.map_err(|e| error_to_status(&e))?;
        Ok(Response::new(info_to_proto(&info)))
    }

    async fn predict(
        &self,
        request: Request<pb::PredictRequest>,
    ) -> Result<Response<pb::PredictResponse>, Status> {
        let deadline = request_deadline(&request);
        let r = request.into_inner();
        let observation = self.observation(r.observation)?;
        let context = context_from_proto(r.context);
        let call =
            self.backend.predict(PredictRequest { observation: &observation, context: &context });
        let actions = deadline::scope(deadline, call).await.map_err(|e| error_to_status(&e))?;
        Ok(Response::new(pb::PredictResponse { actions: Some(actions_to_proto(&actions)) }))
    }

    async fn attention(
        &self,
        request: Request<pb::AttentionRequest>,
    ) -> Result<Response<pb::AttentionResponse>, Status> {
        let deadline = request_deadline(&request);
        let r = request.into_inner();
        let observation = self.observation(r.observation)?;
        let context = context_from_proto(r.context);
        let call = self.backend.attention(AttentionRequest {
            observation: &observation,
            layer: r.layer,
            cameras: &r.cameras,
            per_head: r.per_head,
            context: &context,
        });
        let grids = deadline::scope(deadline, call).await.map_err(|e| error_to_status(&e))?;
        Ok(Response::new(pb::AttentionResponse {
            cameras: grids.iter().map(attention_to_proto).collect(),
        }))
    }
}

/// The tonic service for `backend`, with 64 MiB message limits.
pub fn policy_backend_server(
    backend: Arc<dyn Backend>,
    limits: DecodeLimits,
) -> PolicyBackendServer<BackendService> {
    PolicyBackendServer::new(BackendService::new(backend, limits))
        .max_decoding_message_size(DEFAULT_MAX_MESSAGE_BYTES)
        .max_encoding_message_size(DEFAULT_MAX_MESSAGE_BYTES)
}

/// Serves `backend` on `listener` until `shutdown` resolves, then finishes in-flight calls.
pub async fn serve_backend(
    listener: TcpListener,
    backend: Arc<dyn Backend>,
    limits: DecodeLimits,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let incoming = crate::incoming(listener);
    server_builder()
        .add_service(policy_backend_server(backend, limits))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
}

/// [`serve_backend`] on a Unix-domain socket (see [`crate::net::bind_unix`]), for a policy
/// server on the same host as the middleware (`--backend unix:///path/to.sock`): no TCP/IP
/// stack between them. The socket file is removed when serving ends.
#[cfg(unix)]
pub async fn serve_backend_unix(
    listener: tokio::net::UnixListener,
    backend: Arc<dyn Backend>,
    limits: DecodeLimits,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), tonic::transport::Error> {
    let path = listener.local_addr().ok().and_then(|a| a.as_pathname().map(|p| p.to_path_buf()));
    use tokio_stream::StreamExt;
    let incoming = tokio_stream::wrappers::UnixListenerStream::new(listener)
        .map(|stream| stream.inspect(crate::net::unix_buffers));
    let result = server_builder()
        .add_service(policy_backend_server(backend, limits))
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await;
    if let Some(path) = path {
        let _ = std::fs::remove_file(path);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GrpcBackend, GrpcBackendOptions};
    use ata_backend_core::{CallContext, Observation};
    use ata_backend_mock::MockBackend;

    /// One 224×224 `agentview` frame of `fill`, instruction "go".
    fn observation(fill: u8) -> Observation {
        ata_backend_mock::uniform_observation(fill, "go")
    }

    #[tokio::test]
    async fn mock_over_loopback_matches_in_process() {
        let mock = Arc::new(MockBackend::default());
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let server =
            tokio::spawn(serve_backend(listener, mock.clone(), DecodeLimits::default(), async {
                let _ = rx.await;
            }));
        let remote =
            GrpcBackend::connect_lazy(&addr.to_string(), GrpcBackendOptions::default()).unwrap();
        assert_eq!(remote.info().await.unwrap(), mock.info().await.unwrap());
        let obs = observation(3);
        let ctx = CallContext { episode_id: "e".into(), step: 4 };
        let req = PredictRequest { observation: &obs, context: &ctx };
        assert_eq!(remote.predict(req).await.unwrap(), mock.predict(req).await.unwrap());
        let cams = vec!["wrist".to_string()];
        let areq = AttentionRequest {
            observation: &obs,
            layer: 1,
            cameras: &cams,
            per_head: false,
            context: &ctx,
        };
        assert_eq!(remote.attention(areq).await.unwrap(), mock.attention(areq).await.unwrap());
        // Errors keep their class across the wire.
        mock.control().fail_next_predict(1, ata_backend_core::BackendError::Internal("x".into()));
        assert!(matches!(
            remote.predict(req).await,
            Err(ata_backend_core::BackendError::Internal(_))
        ));
        let bad = AttentionRequest { layer: 99, ..areq };
        assert!(matches!(
            remote.attention(bad).await,
            Err(ata_backend_core::BackendError::InvalidInput { .. })
        ));
        tx.send(()).unwrap();
        server.await.unwrap().unwrap();
        // Server gone: UNAVAILABLE after the bounded retries.
        let err = remote.info().await.unwrap_err();
        assert!(err.is_retryable(), "{err}");
    }

    #[cfg(unix)]
    #[tokio::test]
    async fn mock_over_a_unix_socket_and_a_missing_socket_names_its_path() {
        let dir = std::env::temp_dir().join(format!("ata-uds-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("policy.sock");
        let mock = Arc::new(MockBackend::default());
        let listener = crate::net::bind_unix(&path).unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_backend_unix(
            listener,
            mock.clone(),
            DecodeLimits::default(),
            async {
                let _ = rx.await;
            },
        ));
        let target = format!("unix://{}", path.display());
        let options = GrpcBackendOptions { retries: 0, ..GrpcBackendOptions::default() };
        let remote = GrpcBackend::connect_lazy(&target, options.clone()).unwrap();
        assert_eq!(remote.target(), target);
        assert_eq!(remote.info().await.unwrap(), mock.info().await.unwrap());
        let obs = observation(9);
        let ctx = CallContext { episode_id: "e".into(), step: 1 };
        let req = PredictRequest { observation: &obs, context: &ctx };
        assert_eq!(remote.predict(req).await.unwrap(), mock.predict(req).await.unwrap());
        tx.send(()).unwrap();
        server.await.unwrap().unwrap();
        assert!(!path.exists(), "the socket file is removed when serving ends");
        // Nothing at the path: UNAVAILABLE, and the message names the path.
        let gone = GrpcBackend::connect_lazy(&format!("unix:{}", path.display()), options).unwrap();
        let err = gone.predict(req).await.unwrap_err();
        assert!(matches!(err, ata_backend_core::BackendError::Unavailable(_)), "{err}");
        assert!(err.to_string().contains(&path.display().to_string()), "{err}");
        // A regular file at the path is never replaced by bind_unix.
        std::fs::write(&path, b"not a socket").unwrap();
        let e = crate::net::bind_unix(&path).unwrap_err();
        assert!(e.to_string().contains("not a socket"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(GrpcBackend::connect_lazy("unix:", GrpcBackendOptions::default()).is_err());
    }
}
