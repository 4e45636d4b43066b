//! [`IpcBackend`]: a [`Backend`] that calls a policy server over the ata IPC protocol.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Duration;

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention,
    PredictRequest,
};
use ata_backend_grpc::{GrpcBackendOptions, call_with_retries, status_to_error};
use ata_proto::codec::WireLimits;
use ata_proto::convert::{
    attention_from_proto, attention_request_to_proto, info_from_proto, predict_request_to_proto,
    predict_response_from_proto,
};
use ata_proto::v1 as pb;
use bytes::Bytes;
use prost::Message;
use tokio::io::AsyncReadExt;
use tokio::net::UnixStream;

use crate::stream::IpcStream;
use crate::wire::{self, Header, MAGIC, Method};

/// The path of an `ipc:` target: `ipc:///abs/path.sock`, `ipc://rel/path.sock` or
/// `ipc:path.sock`; `None` for other schemes.
pub fn ipc_path(target: &str) -> Option<PathBuf> {
    let rest = target.strip_prefix("ipc:")?;
    Some(PathBuf::from(rest.strip_prefix("//").unwrap_or(rest)))
}

/// Most idle connections kept for reuse.
const MAX_IDLE: usize = 64;

/// One connection, used by one call at a time: the calling task writes its request and reads
/// its reply itself (no reader task, no hand-off between tasks).
struct Connection {
    stream: IpcStream,
    next_call: u32,
}

impl Connection {
    async fn open(path: &Path, timeout: Duration) -> Result<Self, BackendError> {
        let down = |what: String| {
            BackendError::Unavailable(format!("ipc socket {}: {what}", path.display()))
        };
        let handshake = async {
            let stream = UnixStream::connect(path).await.map_err(|e| down(e.to_string()))?;
            let mut stream = IpcStream::from_tokio(stream).map_err(|e| down(e.to_string()))?;
            stream.write_all([&MAGIC]).await.map_err(|e| down(e.to_string()))?;
            let mut hello = [0u8; MAGIC.len()];
            stream.read_exact(&mut hello).await.map_err(|e| down(format!("handshake: {e}")))?;
            if hello != MAGIC {
                return Err(BackendError::Internal(format!(
                    "ipc socket {}: the server is not an ata IPC v1 server (answered {hello:?})",
                    path.display()
                )));
            }
            Ok(stream)
        };
        let stream = tokio::time::timeout(timeout, handshake)
            .await
            .map_err(|_| down(format!("no connection within {timeout:?}")))??;
        Ok(Self { stream, next_call: 1 })
    }

    /// Whether the server closed this idle connection (or sent something unasked).
    fn is_stale(&self) -> bool {
        let mut probe = [0u8; 1];
        !matches!(
            self.stream.try_read(&mut probe),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock
        )
    }

    /// Sends one request frame and reads its reply (refusing one over `max_reply` bytes). An
    /// I/O failure leaves the connection unusable (the caller drops it); so does dropping this
    /// future part-way (a deadline).
    async fn call(
        &mut self,
        method: Method,
        body: &[u8],
        timeout: Duration,
        max_reply: usize,
    ) -> Result<(Header, Bytes), BackendError> {
        let call = self.next_call;
        self.next_call = self.next_call.wrapping_add(1);
        let len = u32::try_from(body.len()).map_err(|_| {
            BackendError::Overloaded(format!(
                "{} request of {} bytes does not fit a frame",
                method.name(),
                body.len()
            ))
        })?;
        let timeout_us = wire::timeout_micros(timeout);
        let header = Header { call, method: method.byte(), code: 0, timeout_us, len }.encode();
        let broken = |what: &str, e: std::io::Error| {
            BackendError::Unavailable(format!("{} ({what}): {e}", method.name()))
        };
        self.stream.write_all([&header, body]).await.map_err(|e| broken("sending", e))?;
        let reply = wire::read_header(&mut self.stream).await.map_err(|e| broken("reading", e))?;
        let reply = reply.ok_or_else(|| {
            BackendError::Unavailable(format!(
                "{}: the server closed the connection",
                method.name()
            ))
        })?;
        if reply.call != call || reply.method != method.byte() {
            return Err(BackendError::Internal(format!(
                "{} (call {call}) was answered as call {} method {}: the server is out of step",
                method.name(),
                reply.call,
                reply.method
            )));
        }
        if reply.len as usize > max_reply {
            return Err(BackendError::Internal(format!(
                "{} reply is {} bytes, over the {max_reply}-byte message limit",
                method.name(),
                reply.len
            )));
        }
        let body =
            self.stream.read_body(reply.len as usize).await.map_err(|e| broken("reading", e))?;
        Ok((reply, body))
    }
}

/// A policy server on this host, over the ata IPC protocol (`ipc:///path/to.sock`): the
/// `ata.v1.PolicyBackend` messages as length-prefixed frames on a Unix-domain socket, with
/// the deadlines, reconnection and bounded retries of [`ata_backend_grpc::GrpcBackend`]. Each
/// call has a connection to itself: an idle one from the pool (up to 64 are kept) or a new
/// one; a connection that failed or whose call was abandoned is closed, not reused.
pub struct IpcBackend {
    path: PathBuf,
    target: String,
    options: GrpcBackendOptions,
    idle: Mutex<Vec<Connection>>,
}

impl std::fmt::Debug for IpcBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcBackend").field("target", &self.target).finish_non_exhaustive()
    }
}

impl IpcBackend {
    /// A backend at `target` (`ipc:///path/to.sock`). Does not connect yet.
    pub fn connect_lazy(target: &str, options: GrpcBackendOptions) -> Result<Self, BackendError> {
        let path = ipc_path(target).filter(|p| !p.as_os_str().is_empty()).ok_or_else(|| {
            BackendError::Internal(format!(
                "backend address {target:?}: expected ipc:///path/to.sock"
            ))
        })?;
        Ok(Self {
            target: format!("ipc://{}", path.display()),
            path,
            options,
            idle: Mutex::new(Vec::new()),
        })
    }

    /// The target, `ipc:///path`.
    pub fn target(&self) -> &str {
        &self.target
    }

    /// An idle connection that is still open, or a new one.
    async fn connection(&self) -> Result<Connection, BackendError> {
        loop {
            let idle = self.idle.lock().unwrap_or_else(|p| p.into_inner()).pop();
            match idle {
                Some(c) if c.is_stale() => continue,
                Some(c) => return Ok(c),
                None => return Connection::open(&self.path, self.options.connect_timeout).await,
            }
        }
    }

    fn put_back(&self, connection: Connection) {
        let mut idle = self.idle.lock().unwrap_or_else(|p| p.into_inner());
        if idle.len() < MAX_IDLE {
            idle.push(connection);
        }
    }

    async fn call<Req: Message, Resp: Message + Default + WireLimits>(
        &self,
        method: Method,
        message: &Req,
    ) -> Result<Resp, BackendError> {
        let max = self.options.max_message_bytes;
        let body = message.encode_to_vec();
        if body.len() > max {
            return Err(BackendError::Overloaded(format!(
                "{} request is {} bytes, over the {max}-byte message limit",
                method.name(),
                body.len(),
            )));
        }
        let mut reply = call_with_retries(&self.options, &self.target, method.name(), |timeout| {
            let body = &body;
            async move {
                let mut connection = self.connection().await?;
                let (header, reply) = connection.call(method, body, timeout, max).await?;
                self.put_back(connection);
                if header.code != 0 {
                    let message = String::from_utf8_lossy(&reply).into_owned();
                    let code = tonic::Code::from(i32::from(header.code));
                    return Err(status_to_error(&tonic::Status::new(code, message)));
                }
                Ok(reply)
            }
        })
        .await?;
        Resp::check_wire(&reply).map_err(|s| {
            BackendError::Internal(format!("{} reply: {}", method.name(), s.message()))
        })?;
        Resp::decode(&mut reply).map_err(|e| {
            BackendError::Internal(format!("{} reply: malformed protobuf: {e}", method.name()))
        })
    }
}

#[async_trait::async_trait]
impl Backend for IpcBackend {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        let info: pb::BackendInfo = self.call(Method::Info, &pb::InfoRequest {}).await?;
        let info = info_from_proto(info);
        info.validate()?;
        Ok(info)
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        let message = predict_request_to_proto(&request);
        predict_response_from_proto(self.call(Method::Predict, &message).await?)
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        let message = attention_request_to_proto(&request);
        let out: pb::AttentionResponse = self.call(Method::Attention, &message).await?;
        Ok(out.cameras.into_iter().map(attention_from_proto).collect())
    }
}
