//! Remote policy backend over gRPC, the `PolicyBackend` server adapter, and proto conversions.
//!
//! - [`GrpcBackend`]: a [`Backend`](ata_backend_core::Backend) that calls a remote
//!   `ata.v1.PolicyBackend` with per-call deadlines, automatic reconnection (tonic's lazy
//!   channel) and bounded retries with exponential backoff on UNAVAILABLE.
//! - [`BackendService`] / [`serve_backend`]: serves any `Backend` as `ata.v1.PolicyBackend`
//!   (how the mock runs as a standalone process).
//! - [`convert`]: wire ↔ domain conversions and input validation shared with the middleware.

mod client;
pub mod convert;
mod server;
mod status;

pub use client::{GrpcBackend, GrpcBackendOptions};
pub use convert::DecodeLimits;
pub use server::{BackendService, policy_backend_server, serve_backend};
pub use status::{error_to_status, status_to_error};

/// HTTP/2 flow-control window used by both ends (8 MiB): a 224×224 RGB8 frame (147 KiB) then
/// never waits for a WINDOW_UPDATE round trip.
pub const HTTP2_WINDOW: u32 = 8 << 20;

/// Default largest gRPC message, bytes (64 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

/// A tonic server builder tuned for loopback/LAN frames: TCP_NODELAY, large HTTP/2 windows,
/// keep-alive pings.
pub fn server_builder() -> tonic::transport::Server {
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .initial_stream_window_size(HTTP2_WINDOW)
        .initial_connection_window_size(HTTP2_WINDOW * 2)
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
}
