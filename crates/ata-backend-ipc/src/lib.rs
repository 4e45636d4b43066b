//! ata's IPC backend transport: `ata.v1.PolicyBackend` over length-prefixed frames on a Unix socket.
//!
//! For a policy server on the same host as the middleware (`ata serve --backend
//! ipc:///path/to.sock`). The messages are the protobuf messages of `proto/ata/v1/backend.proto`;
//! only HTTP/2 and gRPC's framing are replaced, which is what a gRPC hop costs beyond moving the
//! bytes (see `proto/ata/v1/IPC.md` for the protocol, which Python policy servers speak too).
//!
//! - [`IpcBackend`]: the client, a [`Backend`](ata_backend_core::Backend) with the deadlines,
//!   reconnection and retries of the gRPC backend.
//! - [`serve_backend_ipc`]: serves any `Backend` (how `ata mock-backend --ipc` runs), with the
//!   gRPC adapter's validation and error codes.
//! - [`serve_frames`]: the same framing for another service ([`FrameService`]; the
//!   middleware serves controllers' `ata.v1.AtaService` with it, handshake `ATACTL`).

mod client;
mod server;
mod stream;
pub mod wire;

pub use client::{IpcBackend, ipc_path};
pub use server::{FrameService, decode, serve_backend_ipc, serve_frames};

#[cfg(test)]
mod tests;
