//! [`IpcBackend`]: a [`Backend`] that calls a policy server over the ata IPC protocol.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention,
    PredictRequest,
};
use ata_backend_grpc::convert::{
    actions_from_proto, attention_from_proto, context_to_proto, info_from_proto,
    observation_to_proto,
};
use ata_backend_grpc::{GrpcBackendOptions, call_with_retries, status_to_error};
use ata_proto::v1 as pb;
use bytes::{Buf, Bytes};
use prost::Message;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::UnixStream;
use tokio::net::unix::OwnedWriteHalf;
use tokio::sync::oneshot;

use crate::wire::{self, Header, MAGIC, Method};

/// The path of an `ipc:` target: `ipc:///abs/path.sock`, `ipc://rel/path.sock` or
/// `ipc:path.sock`; `None` for other schemes.
pub fn ipc_path(target: &str) -> Option<PathBuf> {
    let rest = target.strip_prefix("ipc:")?;
    Some(PathBuf::from(rest.strip_prefix("//").unwrap_or(rest)))
}

/// A reply frame's header and body, or why none came.
type Reply = Result<(Header, Bytes), BackendError>;

/// Calls waiting for their reply on one connection.
#[derive(Default)]
struct Waiting {
    /// False once the connection broke: no new call may wait on it.
    open: bool,
    calls: HashMap<u32, oneshot::Sender<Reply>>,
}

/// Closes `waiting` and fails every call still waiting with `why`.
fn fail_all(waiting: &Mutex<Waiting>, why: &str) {
    let calls = {
        let mut w = waiting.lock().unwrap_or_else(|p| p.into_inner());
        w.open = false;
        std::mem::take(&mut w.calls)
    };
    for (_, tx) in calls {
        let _ = tx.send(Err(BackendError::Unavailable(why.to_string())));
    }
}

/// One connection: a writer shared by the calls and a reader task that hands each reply to
/// its call.
struct Connection {
    writer: tokio::sync::Mutex<OwnedWriteHalf>,
    waiting: Arc<Mutex<Waiting>>,
    next_call: AtomicU32,
    reader: tokio::task::JoinHandle<()>,
}

impl Drop for Connection {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

impl Connection {
    async fn open(path: &Path, timeout: Duration) -> Result<Self, BackendError> {
        let down = |what: String| {
            BackendError::Unavailable(format!("ipc socket {}: {what}", path.display()))
        };
        let handshake = async {
            let mut stream = UnixStream::connect(path).await.map_err(|e| down(e.to_string()))?;
            ata_backend_grpc::net::unix_buffers(&stream);
            stream.write_all(&MAGIC).await.map_err(|e| down(e.to_string()))?;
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
        let (mut reader, writer) = stream.into_split();
        let waiting = Arc::new(Mutex::new(Waiting { open: true, ..Waiting::default() }));
        let for_reader = Arc::clone(&waiting);
        let reader = tokio::spawn(async move {
            let why = loop {
                let header = match wire::read_header(&mut reader).await {
                    Ok(Some(h)) => h,
                    Ok(None) => break "the server closed the connection".to_string(),
                    Err(e) => break format!("reading a reply: {e}"),
                };
                let body = match wire::read_body(&mut reader, header.len).await {
                    Ok(b) => b,
                    Err(e) => break format!("reading a reply: {e}"),
                };
                let tx =
                    for_reader.lock().unwrap_or_else(|p| p.into_inner()).calls.remove(&header.call);
                // No one waiting: the call gave up (its deadline) before the reply came.
                if let Some(tx) = tx {
                    let _ = tx.send(Ok((header, body)));
                }
            };
            fail_all(&for_reader, &why);
        });
        Ok(Self {
            writer: tokio::sync::Mutex::new(writer),
            waiting,
            next_call: AtomicU32::new(1),
            reader,
        })
    }

    fn is_open(&self) -> bool {
        self.waiting.lock().unwrap_or_else(|p| p.into_inner()).open
    }

    /// Sends one request frame and waits for its reply.
    async fn call(&self, method: Method, body: &[u8], timeout: Duration) -> Reply {
        let call = self.next_call.fetch_add(1, Ordering::Relaxed);
        let (tx, rx) = oneshot::channel();
        {
            let mut w = self.waiting.lock().unwrap_or_else(|p| p.into_inner());
            if !w.open {
                return Err(BackendError::Unavailable("the connection closed".into()));
            }
            w.calls.insert(call, tx);
        }
        // Forgets the call however this future ends (reply, error, deadline).
        let _forget = Forget { waiting: &self.waiting, call };
        let len = u32::try_from(body.len()).map_err(|_| {
            BackendError::Overloaded(format!(
                "{} request of {} bytes does not fit a frame",
                method.name(),
                body.len()
            ))
        })?;
        let header = Header {
            call,
            method: method.byte(),
            code: 0,
            timeout_us: wire::timeout_micros(timeout),
            len,
        }
        .encode();
        {
            let mut writer = self.writer.lock().await;
            // A write cut short (this call's deadline) leaves half a frame: the stream is
            // then unusable, so the connection is closed for new calls.
            let mut torn = Torn { waiting: &self.waiting, armed: true };
            let mut frame = Buf::chain(&header[..], body);
            let written = writer.write_all_buf(&mut frame).await;
            torn.armed = false;
            if let Err(e) = written {
                fail_all(&self.waiting, &format!("sending a request: {e}"));
                return Err(BackendError::Unavailable(format!("sending {}: {e}", method.name())));
            }
        }
        rx.await.unwrap_or_else(|_| Err(BackendError::Unavailable("the connection closed".into())))
    }
}

struct Forget<'a> {
    waiting: &'a Mutex<Waiting>,
    call: u32,
}

impl Drop for Forget<'_> {
    fn drop(&mut self) {
        self.waiting.lock().unwrap_or_else(|p| p.into_inner()).calls.remove(&self.call);
    }
}

struct Torn<'a> {
    waiting: &'a Mutex<Waiting>,
    armed: bool,
}

impl Drop for Torn<'_> {
    fn drop(&mut self) {
        if self.armed {
            fail_all(self.waiting, "a request was cut off mid-frame");
        }
    }
}

/// A policy server on this host, over the ata IPC protocol (`ipc:///path/to.sock`): the
/// `ata.v1.PolicyBackend` messages as length-prefixed frames on a Unix-domain socket, with
/// the deadlines, reconnection and bounded retries of [`ata_backend_grpc::GrpcBackend`]. One
/// connection carries every concurrent call; it opens on the first call and again on the next
/// call after it broke.
pub struct IpcBackend {
    path: PathBuf,
    target: String,
    options: GrpcBackendOptions,
    current: Mutex<Option<Arc<Connection>>>,
    connecting: tokio::sync::Mutex<()>,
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
            current: Mutex::new(None),
            connecting: tokio::sync::Mutex::new(()),
        })
    }

    /// The target, `ipc:///path`.
    pub fn target(&self) -> &str {
        &self.target
    }

    fn open_connection(&self) -> Option<Arc<Connection>> {
        self.current
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .as_ref()
            .filter(|c| c.is_open())
            .cloned()
    }

    async fn connection(&self) -> Result<Arc<Connection>, BackendError> {
        if let Some(c) = self.open_connection() {
            return Ok(c);
        }
        let _one_at_a_time = self.connecting.lock().await;
        if let Some(c) = self.open_connection() {
            return Ok(c);
        }
        let c = Arc::new(Connection::open(&self.path, self.options.connect_timeout).await?);
        *self.current.lock().unwrap_or_else(|p| p.into_inner()) = Some(Arc::clone(&c));
        Ok(c)
    }

    async fn call<Req: Message, Resp: Message + Default>(
        &self,
        method: Method,
        message: &Req,
    ) -> Result<Resp, BackendError> {
        let body = message.encode_to_vec();
        if body.len() > self.options.max_message_bytes {
            return Err(BackendError::Overloaded(format!(
                "{} request is {} bytes, over the {}-byte message limit",
                method.name(),
                body.len(),
                self.options.max_message_bytes
            )));
        }
        let (header, reply) =
            call_with_retries(&self.options, &self.target, method.name(), |timeout| {
                let body = &body;
                async move {
                    let (header, reply) =
                        self.connection().await?.call(method, body, timeout).await?;
                    if header.code != 0 {
                        let message = String::from_utf8_lossy(&reply).into_owned();
                        return Err(status_to_error(&tonic::Status::new(
                            tonic::Code::from(i32::from(header.code)),
                            message,
                        )));
                    }
                    Ok((header, reply))
                }
            })
            .await?;
        if header.method != method.byte() {
            return Err(BackendError::Internal(format!(
                "{} answered with method byte {} (a mismatched reply)",
                method.name(),
                header.method
            )));
        }
        if reply.len() > self.options.max_message_bytes {
            return Err(BackendError::Internal(format!(
                "{} reply is {} bytes, over the {}-byte message limit",
                method.name(),
                reply.len(),
                self.options.max_message_bytes
            )));
        }
        let mut reply = reply;
        let out = Resp::decode(&mut reply).map_err(|e| {
            BackendError::Internal(format!("{} reply: malformed protobuf: {e}", method.name()))
        })?;
        Ok(out)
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
        let message = pb::PredictRequest {
            observation: Some(observation_to_proto(request.observation)),
            context: Some(context_to_proto(request.context)),
        };
        let out: pb::PredictResponse = self.call(Method::Predict, &message).await?;
        out.actions
            .map(actions_from_proto)
            .ok_or_else(|| BackendError::Internal("Predict answered without `actions`".into()))
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        let message = pb::AttentionRequest {
            observation: Some(observation_to_proto(request.observation)),
            layer: request.layer,
            cameras: request.cameras.to_vec(),
            per_head: request.per_head,
            context: Some(context_to_proto(request.context)),
        };
        let out: pb::AttentionResponse = self.call(Method::Attention, &message).await?;
        Ok(out.cameras.into_iter().map(attention_from_proto).collect())
    }
}
