//! The server's transports, each converting its own wire format to the domain calls of
//! [`App`](crate::app::App): gRPC (`ata.v1.AtaService`), the same calls over ata's IPC
//! framing for controllers on the host, openpi's websocket, the live view and the metrics over
//! HTTP.

pub(crate) mod decode;
pub(crate) mod grpc;
#[cfg(unix)]
pub(crate) mod ipc;
pub(crate) mod live_view_http;
pub(crate) mod metrics_http;
pub(crate) mod openpi;
pub(crate) mod proto;
