//! openpi compatibility for ata: the websocket policy protocol of openpi's
//! `openpi-client` (msgpack with numpy arrays), served by `ata serve --openpi-listen ADDR`.
//!
//! - [`codec`]: openpi's msgpack-numpy encoding;
//! - [`mapping`]: the `[openpi]` configuration and presets (LIBERO, DROID, ALOHA) that turn an
//!   observation dict into an `ata.v1.Observation`;
//! - [`server`]: the websocket server (`/healthz`, metadata on connect, one reply per
//!   observation, errors as text then close 1011), generic over a [`server::Policy`].

pub mod codec;
pub mod mapping;
pub mod server;

pub use ata_backend_grpc::listen::ListenLimits;
pub use mapping::{CameraKey, CameraParamsConfig, Mapper, OpenpiConfig, StateKey};
/// The msgpack value types of replies and metadata.
pub use rmpv;
pub use server::{Opened, Policy, Reply, ServerOptions, serve};
