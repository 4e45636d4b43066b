//! openpi's websocket policy server protocol (`openpi/serving/websocket_policy_server.py`):
//!
//! - `GET /healthz` answers `200 OK` (`503` while the policy is not ready);
//! - any other path upgrades to a websocket; the server first sends the metadata (msgpack);
//! - then each binary frame is one observation dict, answered by one binary frame
//!   `{"actions": float32 (H, D), ..., "server_timing": {"infer_ms": ...}}`;
//! - on an error the server sends the message as a text frame and closes with 1011.
//!
//! One connection is one episode.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};

use async_trait::async_trait;
use ata_backend_grpc::listen::{Acceptor, ListenLimits, http1};
use bytes::Bytes;
use futures_util::{SinkExt, StreamExt};
use http_body_util::Full;
use hyper::header::{CONNECTION, HeaderValue, SEC_WEBSOCKET_ACCEPT, SEC_WEBSOCKET_KEY, UPGRADE};
use hyper::service::service_fn;
use hyper::{Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use rmpv::Value;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};

use ata_proto::v1 as pb;

use crate::codec::{self, f32_array, str_map};
use crate::mapping::Mapper;

/// An opened episode.
pub struct Opened<E> {
    /// The policy's handle of the episode.
    pub episode: E,
    /// Sent to the client on connect (`get_server_metadata()`).
    pub metadata: Value,
    /// The backend's camera names (mapped cameras outside it are left out).
    pub cameras: Vec<String>,
}

/// One step's answer.
pub struct Reply {
    /// Action chunk: `horizon` rows of `dim` values.
    pub horizon: usize,
    /// Values per action.
    pub dim: usize,
    /// `horizon * dim` values, row-major.
    pub actions: Vec<f32>,
    /// More string-keyed entries of the reply (e.g. what guidance did).
    pub extra: Vec<(String, Value)>,
}

/// What the openpi server runs observations through.
#[async_trait]
pub trait Policy: Send + Sync + 'static {
    /// The policy's per-connection state.
    type Episode: Send + 'static;

    /// Opens an episode for a new connection; an error is sent to the client (close 1011).
    async fn open(&self) -> Result<Opened<Self::Episode>, String>;

    /// Runs one observation of `episode`.
    async fn infer(
        &self,
        episode: &mut Self::Episode,
        observation: pb::Observation,
    ) -> Result<Reply, String>;

    /// The connection closed.
    async fn close(&self, episode: Self::Episode);

    /// Whether `/healthz` reports ready.
    fn healthy(&self) -> bool;
}

/// Limits and access control of the openpi server.
#[derive(Clone)]
pub struct ServerOptions {
    /// Largest websocket message, bytes.
    pub max_message_bytes: usize,
    /// When set, the websocket upgrade must carry `Authorization: Api-Key <token>` (what
    /// `WebsocketClientPolicy(api_key=...)` sends) or `Bearer <token>`; `/healthz` stays open.
    pub token: Option<Arc<[u8]>>,
    /// Connection cap and timeouts of the listener (its idle timeout also ends a websocket
    /// episode whose controller went quiet).
    pub listen: ListenLimits,
}

impl std::fmt::Debug for ServerOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerOptions")
            .field("max_message_bytes", &self.max_message_bytes)
            .field("token", &self.token.is_some())
            .field("listen", &self.listen)
            .finish()
    }
}

struct Shared<P> {
    policy: Arc<P>,
    mapper: Arc<Mapper>,
    options: ServerOptions,
    shutdown: watch::Receiver<bool>,
}

fn text(status: StatusCode, body: &'static str) -> Response<Full<Bytes>> {
    let mut r = Response::new(Full::new(Bytes::from_static(body.as_bytes())));
    *r.status_mut() = status;
    r.headers_mut()
        .insert(hyper::header::CONTENT_TYPE, HeaderValue::from_static("text/plain; charset=utf-8"));
    r
}

fn authorized(token: &[u8], header: Option<&HeaderValue>) -> bool {
    use subtle::ConstantTimeEq;
    let Some(v) = header else { return false };
    let v = v.as_bytes();
    let presented = if v.len() > 8 && v[..8].eq_ignore_ascii_case(b"api-key ") {
        &v[8..]
    } else if v.len() > 7 && v[..7].eq_ignore_ascii_case(b"bearer ") {
        &v[7..]
    } else {
        return false;
    };
    bool::from(presented.trim_ascii().ct_eq(token))
}

fn is_upgrade(req: &Request<hyper::body::Incoming>) -> bool {
    let has = |name, want: &str| {
        req.headers().get_all(name).iter().any(|v| {
            v.to_str().is_ok_and(|s| s.split(',').any(|t| t.trim().eq_ignore_ascii_case(want)))
        })
    };
    req.method() == hyper::Method::GET && has(CONNECTION, "upgrade") && has(UPGRADE, "websocket")
}

async fn handle<P: Policy>(
    shared: Arc<Shared<P>>,
    mut req: Request<hyper::body::Incoming>,
) -> Result<Response<Full<Bytes>>, Infallible> {
    if req.uri().path() == "/healthz" && !is_upgrade(&req) {
        return Ok(if shared.policy.healthy() {
            text(StatusCode::OK, "OK\n")
        } else {
            text(StatusCode::SERVICE_UNAVAILABLE, "backend not ready\n")
        });
    }
    if !is_upgrade(&req) {
        return Ok(text(
            StatusCode::UPGRADE_REQUIRED,
            "openpi websocket policy server (ata): connect with a websocket client \
             (openpi_client.websocket_client_policy.WebsocketClientPolicy); GET /healthz\n",
        ));
    }
    let Some(key) = req.headers().get(SEC_WEBSOCKET_KEY).cloned() else {
        return Ok(text(StatusCode::BAD_REQUEST, "Sec-WebSocket-Key header is required\n"));
    };
    if req.headers().get("sec-websocket-version").map(HeaderValue::as_bytes) != Some(b"13") {
        return Ok(text(StatusCode::BAD_REQUEST, "Sec-WebSocket-Version must be 13\n"));
    }
    if let Some(token) = &shared.options.token
        && !authorized(token, req.headers().get(hyper::header::AUTHORIZATION))
    {
        return Ok(text(
            StatusCode::UNAUTHORIZED,
            "missing or wrong `Authorization: Api-Key <token>` (WebsocketClientPolicy(api_key=...))\n",
        ));
    }
    let upgrade = hyper::upgrade::on(&mut req);
    let config = WebSocketConfig::default()
        .max_message_size(Some(shared.options.max_message_bytes))
        .max_frame_size(Some(shared.options.max_message_bytes));
    tokio::spawn(async move {
        match upgrade.await {
            Ok(upgraded) => {
                let ws = WebSocketStream::from_raw_socket(
                    TokioIo::new(upgraded),
                    Role::Server,
                    Some(config),
                )
                .await;
                connection(shared, ws).await;
            }
            Err(e) => tracing::debug!(error = %e, "openpi websocket upgrade failed"),
        }
    });
    let mut r = Response::new(Full::new(Bytes::new()));
    *r.status_mut() = StatusCode::SWITCHING_PROTOCOLS;
    let h = r.headers_mut();
    h.insert(CONNECTION, HeaderValue::from_static("Upgrade"));
    h.insert(UPGRADE, HeaderValue::from_static("websocket"));
    if let Ok(accept) = HeaderValue::from_str(&derive_accept_key(key.as_bytes())) {
        h.insert(SEC_WEBSOCKET_ACCEPT, accept);
    }
    Ok(r)
}

/// Resolves once the flag is true (the guard is dropped before returning, so it is `Send`).
async fn until_true(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await.map(|_| ());
}

type Ws = WebSocketStream<TokioIo<hyper::upgrade::Upgraded>>;

/// Sends `message` as a text frame, then closes with 1011, as openpi's server does.
async fn fail(ws: &mut Ws, message: String) {
    tracing::info!(error = %message, "openpi episode failed; closing the connection (1011)");
    let _ = ws.send(Message::text(message)).await;
    let frame =
        CloseFrame { code: CloseCode::Error, reason: "ata: error in the previous frame".into() };
    let _ = ws.close(Some(frame)).await;
    // Wait (briefly) for the client's close frame so the close handshake completes.
    let _ =
        tokio::time::timeout(Duration::from_secs(2), async { while ws.next().await.is_some() {} })
            .await;
}

/// Reads and discards what the client is still sending (at most `limit` bytes, for at most
/// `for_at_most`): closing a socket with unread data resets the connection, and the client
/// would lose the error text before reading it.
async fn drain(ws: &mut Ws, limit: usize, for_at_most: Duration) {
    use tokio::io::AsyncRead;
    let io = ws.get_mut();
    let mut buf = vec![0u8; 64 * 1024];
    let mut total = 0usize;
    let _ = tokio::time::timeout(for_at_most, async {
        while total < limit {
            let mut read = tokio::io::ReadBuf::new(&mut buf);
            let polled =
                std::future::poll_fn(|cx| std::pin::Pin::new(&mut *io).poll_read(cx, &mut read))
                    .await;
            match polled {
                Ok(()) if !read.filled().is_empty() => total += read.filled().len(),
                _ => break,
            }
        }
    })
    .await;
}

async fn connection<P: Policy>(shared: Arc<Shared<P>>, mut ws: Ws) {
    let opened = match shared.policy.open().await {
        Ok(o) => o,
        Err(m) => return fail(&mut ws, m).await,
    };
    let Opened { mut episode, metadata, cameras } = opened;
    if ws.send(Message::binary(codec::encode(&metadata))).await.is_err() {
        shared.policy.close(episode).await;
        return;
    }
    let mut shutdown = shared.shutdown.clone();
    let mut prev_total: Option<Duration> = None;
    loop {
        let message = tokio::select! {
            biased;
            _ = until_true(&mut shutdown) => {
                let frame = CloseFrame { code: CloseCode::Away, reason: "ata: server shutting down".into() };
                let _ = ws.close(Some(frame)).await;
                break;
            }
            m = ws.next() => m,
        };
        let data = match message {
            Some(Ok(Message::Binary(data))) => data,
            Some(Ok(Message::Text(_))) => {
                fail(
                    &mut ws,
                    "expected a binary msgpack frame (openpi_client msgpack_numpy), got text"
                        .into(),
                )
                .await;
                break;
            }
            Some(Ok(Message::Close(_))) | None => break,
            Some(Ok(_)) => continue, // ping/pong: answered by tungstenite
            Some(Err(tokio_tungstenite::tungstenite::Error::Capacity(e))) => {
                let limit = shared.options.max_message_bytes;
                fail(&mut ws, format!("message too large: {e} (max_message_bytes = {limit})"))
                    .await;
                drain(&mut ws, limit.saturating_mul(4), Duration::from_secs(2)).await;
                break;
            }
            Some(Err(e)) => {
                tracing::debug!(error = %e, "openpi connection error");
                break;
            }
        };
        let start = Instant::now();
        let result = step(&shared, &mut episode, &data, &cameras).await;
        match result {
            Ok(mut reply) => {
                let infer = start.elapsed();
                let mut timing = vec![("infer_ms", Value::F64(infer.as_secs_f64() * 1e3))];
                if let Some(p) = prev_total {
                    timing.push(("prev_total_ms", Value::F64(p.as_secs_f64() * 1e3)));
                }
                reply.push(("server_timing".into(), str_map(timing)));
                let bytes = codec::encode(&Value::Map(
                    reply.into_iter().map(|(k, v)| (Value::from(k), v)).collect(),
                ));
                if ws.send(Message::binary(bytes)).await.is_err() {
                    break;
                }
                prev_total = Some(start.elapsed());
            }
            Err(m) => {
                fail(&mut ws, m).await;
                break;
            }
        }
    }
    shared.policy.close(episode).await;
}

async fn step<P: Policy>(
    shared: &Shared<P>,
    episode: &mut P::Episode,
    data: &[u8],
    cameras: &[String],
) -> Result<Vec<(String, Value)>, String> {
    let value = codec::decode_observation(data).map_err(|e| format!("bad observation: {e}"))?;
    let observation =
        shared.mapper.map(&value, cameras).map_err(|e| format!("bad observation: {e}"))?;
    let reply = shared.policy.infer(episode, observation).await?;
    let mut out =
        vec![("actions".to_string(), f32_array(&[reply.horizon, reply.dim], &reply.actions))];
    out.extend(reply.extra);
    Ok(out)
}

/// Serves openpi's websocket protocol on `listener` until `shutdown` turns true.
pub async fn serve<P: Policy>(
    listener: TcpListener,
    policy: Arc<P>,
    mapper: Arc<Mapper>,
    options: ServerOptions,
    shutdown: watch::Receiver<bool>,
) {
    let limits = options.listen;
    let shared = Arc::new(Shared { policy, mapper, options, shutdown: shutdown.clone() });
    let mut acceptor = Acceptor::new(listener, "openpi", limits);
    let mut stop = shutdown;
    loop {
        let (stream, _peer) = tokio::select! {
            a = acceptor.accept() => a,
            _ = until_true(&mut stop) => return,
        };
        let shared = Arc::clone(&shared);
        tokio::spawn(async move {
            let service = service_fn(move |req| handle(Arc::clone(&shared), req));
            if let Err(e) = http1(limits.first_bytes_within)
                .serve_connection(TokioIo::new(stream), service)
                .with_upgrades()
                .await
            {
                tracing::debug!(error = %e, "openpi http connection ended with an error");
            }
        });
    }
}
