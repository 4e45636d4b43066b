//! Remote policy backend over gRPC, the `PolicyBackend` server adapter, and proto conversions.
//!
//! - [`GrpcBackend`]: a [`Backend`](ata_backend_core::Backend) that calls a remote
//!   `ata.v1.PolicyBackend` with per-call deadlines, automatic reconnection (hyper's pooled
//!   HTTP/2 client opens a new connection on the next call after one is lost) and bounded
//!   retries with exponential backoff on UNAVAILABLE; `unix:///path` targets a co-located
//!   server on a Unix-domain socket.
//! - [`BackendService`] / [`serve_backend`] (TCP) / `serve_backend_unix` (Unix-domain
//!   socket): serves any `Backend` as `ata.v1.PolicyBackend` (how the mock runs as a
//!   standalone process).
//!
//! The wire ↔ domain conversions it uses live in `ata_proto::convert`, shared with the
//! middleware.

mod client;
pub mod deadline;
pub mod listen;
pub mod net;
mod server;
mod status;

pub use ata_proto::convert::DecodeLimits;
pub use client::{BackendTls, GrpcBackend, GrpcBackendOptions, call_with_retries};
#[cfg(unix)]
pub use server::serve_backend_unix;
pub use server::{BackendService, policy_backend_server, serve_backend};
pub use status::{error_to_status, status_to_error};

/// HTTP/2 flow-control window used by both ends (8 MiB): a 224×224 RGB8 frame (147 KiB) then
/// never waits for a WINDOW_UPDATE round trip.
pub const HTTP2_WINDOW: u32 = 8 << 20;

/// Largest HTTP/2 frame either end accepts (1 MiB): a frame arrives in one DATA frame
/// instead of ten 16 KiB ones, so the receiving task wakes once per message.
pub const HTTP2_MAX_FRAME: u32 = 1 << 20;

/// Default largest gRPC message, bytes (64 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Accepted connections from `listener` with TCP_NODELAY set (a custom incoming stream does
/// not get the builder's `tcp_nodelay`; without it 150 KB replies stall on Nagle's algorithm).
pub fn incoming(listener: tokio::net::TcpListener) -> tonic::transport::server::TcpIncoming {
    tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// A lazily connecting channel to `endpoint` through [`net::Connector`] (large socket
/// buffers, TCP_NODELAY) with the HTTP/2 settings of [`server_builder`]. Needs a tokio runtime.
pub fn channel(endpoint: tonic::transport::Endpoint) -> tonic::transport::Channel {
    channel_with(endpoint.tcp_nodelay(true), net::Connector)
}

/// [`channel`] through another connector (e.g. [`net::UnixConnector`]).
pub fn channel_with<C>(
    endpoint: tonic::transport::Endpoint,
    connector: C,
) -> tonic::transport::Channel
where
    C: tonic::codegen::Service<tonic::transport::Uri> + Send + 'static,
    C::Response: hyper::rt::Read + hyper::rt::Write + Send + Unpin + 'static,
    C::Future: Send,
    C::Error: std::error::Error + Send + Sync + 'static,
{
    endpoint
        .initial_stream_window_size(HTTP2_WINDOW)
        .initial_connection_window_size(HTTP2_WINDOW * 2)
        .max_frame_size(HTTP2_MAX_FRAME)
        .connect_with_connector_lazy(connector)
}

/// A tonic server builder tuned for loopback/LAN frames: TCP_NODELAY, large HTTP/2 windows,
/// keep-alive pings.
pub fn server_builder() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .initial_stream_window_size(HTTP2_WINDOW)
        .initial_connection_window_size(HTTP2_WINDOW * 2)
        .max_frame_size(HTTP2_MAX_FRAME)
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
}
