//! Serves any [`Backend`] over the ata IPC protocol on a Unix-domain socket, and any other
//! [`FrameService`] over the same framing (the middleware's controller-facing socket).

use std::future::Future;
use std::io;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::time::Duration;

use ata_backend_core::Backend;
use ata_backend_grpc::{BackendService, DEFAULT_MAX_MESSAGE_BYTES, DecodeLimits};
use ata_proto::v1 as pb;
use bytes::Bytes;
use futures_util::FutureExt;
use pb::policy_backend_server::PolicyBackend;
use prost::Message;
use tokio::io::AsyncReadExt;
use tokio::sync::{mpsc, watch};
use tonic::{Code, Status};

use crate::stream::IpcStream;
use crate::wire::{self, Header, MAGIC, Method};

/// How long a new connection may take to send the handshake.
const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// Answers the calls of one IPC protocol: each frame's method byte and body, within the
/// deadline the frame carries.
#[async_trait::async_trait]
pub trait FrameService: Send + Sync + 'static {
    /// The reply body of one call, or its status. `deadline` is the caller's, from the frame.
    async fn call(
        &self,
        method: u8,
        body: Bytes,
        deadline: Option<Duration>,
    ) -> Result<Bytes, Status>;
}

/// Serves `backend` on `listener` (bound with `ata_backend_grpc::net::bind_unix`) until
/// `shutdown` resolves; then stops reading new calls, finishes the calls already read and
/// removes the socket file. Observations are validated as by the gRPC adapter
/// ([`BackendService`]), with the same error codes.
pub async fn serve_backend_ipc(
    listener: tokio::net::UnixListener,
    backend: Arc<dyn Backend>,
    limits: DecodeLimits,
    shutdown: impl Future<Output = ()> + Send,
) -> io::Result<()> {
    let service = Arc::new(BackendFrames(BackendService::new(backend, limits)));
    serve_frames(listener, MAGIC, service, DEFAULT_MAX_MESSAGE_BYTES, shutdown).await
}

/// Serves `service` on `listener` with the handshake `magic` until `shutdown` resolves, as
/// [`serve_backend_ipc`] does; bodies over `max_message_bytes` are refused
/// (RESOURCE_EXHAUSTED) without closing the connection.
pub async fn serve_frames(
    listener: tokio::net::UnixListener,
    magic: [u8; 8],
    service: Arc<dyn FrameService>,
    max_message_bytes: usize,
    shutdown: impl Future<Output = ()> + Send,
) -> io::Result<()> {
    let path = listener.local_addr().ok().and_then(|a| a.as_pathname().map(|p| p.to_path_buf()));
    let protocol = Protocol { magic, max_message_bytes };
    let (stop, stopped) = watch::channel(false);
    // Every connection and call holds a clone; `recv` returns `None` once all are done.
    let (alive, mut all_done) = mpsc::channel::<()>(1);
    tokio::pin!(shutdown);
    let result = loop {
        tokio::select! {
            () = &mut shutdown => break Ok(()),
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => {
                    let stream = match IpcStream::from_tokio(stream) {
                        Ok(stream) => stream,
                        Err(e) => {
                            tracing::warn!(error = %e, "ipc: could not set up a connection");
                            continue;
                        }
                    };
                    let connection = serve_connection(
                        stream,
                        protocol,
                        Arc::clone(&service),
                        stopped.clone(),
                        alive.clone(),
                    );
                    tokio::spawn(connection);
                }
                Err(e) if is_transient(&e) => {
                    tracing::warn!(error = %e, "ipc accept failed; retrying");
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                Err(e) => break Err(e),
            },
        }
    };
    drop(listener);
    if let Some(path) = path {
        let _ = std::fs::remove_file(path);
    }
    let _ = stop.send(true);
    drop(alive);
    let _ = all_done.recv().await;
    result
}

fn is_transient(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::Interrupted
    ) || e.raw_os_error().is_some_and(|code| code == 24 || code == 23) // EMFILE, ENFILE
}

/// One client connection: reads calls until the client closes, the stream breaks or the
/// server stops, and answers each before reading the next (the client opens a connection per
/// concurrent call), so a call runs in the task that read it.
async fn serve_connection(
    mut stream: IpcStream,
    protocol: Protocol,
    service: Arc<dyn FrameService>,
    mut stopped: watch::Receiver<bool>,
    alive: mpsc::Sender<()>,
) {
    let mut hello = [0u8; 8];
    match tokio::time::timeout(HANDSHAKE_TIMEOUT, stream.read_exact(&mut hello)).await {
        Ok(Ok(_)) if hello == protocol.magic => {}
        Ok(Ok(_)) => {
            tracing::warn!(
                got = ?hello, want = ?protocol.magic,
                "ipc: the client speaks another protocol; closing"
            );
            return;
        }
        Ok(Err(_)) | Err(_) => return,
    }
    if stream.write_all([&protocol.magic]).await.is_err() {
        return;
    }
    loop {
        // A call half-received when the server stops is not accepted: it is dropped with its
        // connection; one fully read is answered.
        let call = tokio::select! {
            biased;
            _ = stopped.wait_for(|s| *s) => break,
            call = read_call(&mut stream, protocol.max_message_bytes) => call,
        };
        let (header, body) = match call {
            Ok(Some(call)) => call,
            Ok(None) => break,
            Err(e) => {
                tracing::debug!(error = %e, "ipc: connection ended");
                break;
            }
        };
        let answer = match body {
            Ok(body) => {
                // A panic in the backend becomes INTERNAL for this call, not a lost connection.
                let deadline = (header.timeout_us > 0)
                    .then(|| Duration::from_micros(u64::from(header.timeout_us)));
                let call =
                    AssertUnwindSafe(service.call(header.method, body, deadline)).catch_unwind();
                call.await.unwrap_or_else(|_| {
                    Err(Status::internal("the backend panicked while serving the call"))
                })
            }
            Err(refused) => Err(refused),
        };
        if reply(&stream, header, answer).await.is_err() {
            break;
        }
    }
    drop(alive);
}

/// The next call's header and body (or why its body is refused); `None` at a clean end.
async fn read_call(
    stream: &mut IpcStream,
    max_message_bytes: usize,
) -> io::Result<Option<(Header, Result<Bytes, Status>)>> {
    let Some(header) = wire::read_header(stream).await? else {
        return Ok(None);
    };
    if header.len as usize > max_message_bytes {
        wire::skip_body(stream, header.len).await?;
        let refused = Status::resource_exhausted(format!(
            "request: {} bytes, over the server's {max_message_bytes}-byte message limit",
            header.len
        ));
        return Ok(Some((header, Err(refused))));
    }
    Ok(Some((header, Ok(stream.read_body(header.len as usize).await?))))
}

/// The handshake and message limit of one protocol on the framing.
#[derive(Clone, Copy)]
struct Protocol {
    magic: [u8; 8],
    max_message_bytes: usize,
}

/// `PolicyBackend` on the framing: each call runs on the gRPC adapter, so validation and error
/// mapping are the gRPC server's.
struct BackendFrames(BackendService);

#[async_trait::async_trait]
impl FrameService for BackendFrames {
    async fn call(
        &self,
        method: u8,
        body: Bytes,
        deadline: Option<Duration>,
    ) -> Result<Bytes, Status> {
        dispatch(&self.0, method, body, deadline).await
    }
}

async fn dispatch(
    service: &BackendService,
    method: u8,
    body: Bytes,
    deadline: Option<Duration>,
) -> Result<Bytes, Status> {
    let method = Method::from_byte(method)
        .ok_or_else(|| Status::unimplemented(format!("method: unknown method byte {method}")))?;
    let call = async {
        match method {
            Method::Info => {
                let r = service.info(request(decode::<pb::InfoRequest>(body)?, deadline)).await?;
                Ok(r.into_inner().encode_to_vec())
            }
            Method::Predict => {
                let r =
                    service.predict(request(decode::<pb::PredictRequest>(body)?, deadline)).await?;
                Ok(r.into_inner().encode_to_vec())
            }
            Method::Attention => {
                let m = decode::<pb::AttentionRequest>(body)?;
                let r = service.attention(request(m, deadline)).await?;
                Ok(r.into_inner().encode_to_vec())
            }
        }
    };
    match deadline {
        None => call.await.map(Bytes::from),
        Some(d) => match tokio::time::timeout(d, call).await {
            Ok(r) => r.map(Bytes::from),
            Err(_) => Err(Status::deadline_exceeded(format!(
                "{}: the call's {d:?} deadline passed in the backend",
                method.name()
            ))),
        },
    }
}

/// `body` as the request message `M`: its wire limits checked, then decoded; errors are the
/// protocol's INVALID_ARGUMENT.
pub fn decode<M: Message + Default + ata_proto::codec::WireLimits>(
    body: Bytes,
) -> Result<M, Status> {
    M::check_wire(&body)?;
    M::decode(body)
        .map_err(|e| Status::invalid_argument(format!("request: malformed protobuf: {e}")))
}

/// A tonic request carrying the frame's deadline as `grpc-timeout`, as a gRPC call would.
fn request<M>(message: M, deadline: Option<Duration>) -> tonic::Request<M> {
    let mut r = tonic::Request::new(message);
    if let Some(d) = deadline {
        r.set_timeout(d);
    }
    r
}

/// Writes the reply of `request`: the response message, or the status code and message.
async fn reply(
    stream: &IpcStream,
    request: Header,
    answer: Result<Bytes, Status>,
) -> io::Result<()> {
    let (code, body) = match answer {
        Ok(body) if u32::try_from(body.len()).is_ok() => (Code::Ok, body),
        Ok(body) => {
            let message = format!("reply of {} bytes does not fit a frame", body.len());
            (Code::Internal, Bytes::from(message))
        }
        Err(status) => (status.code(), Bytes::from(status.message().to_string())),
    };
    let len = u32::try_from(body.len()).unwrap_or(0);
    let header =
        Header { call: request.call, method: request.method, code: code as u8, timeout_us: 0, len };
    stream.write_all([&header.encode(), &body]).await
}
