//! The controller-facing `ata.v1.AtaService` over ata's IPC framing on a Unix socket: for a
//! controller on the same host, the same calls as gRPC (same messages, validation, status
//! codes, `max_in_flight` and deadlines) without HTTP/2. The protocol: `proto/ata/v1/IPC.md`,
//! section "Controllers"; the Python client speaks it (`AtaClient("ipc:///path")`).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use ata_backend_ipc::{FrameService, decode, serve_frames};
use ata_proto::v1 as pb;
use bytes::Bytes;
use prost::Message;
use tokio::sync::watch;
use tonic::Status;

use crate::error::ServeError;
use crate::shutdown::until_true;
use crate::transport::grpc::{AtaServiceImpl, deadline_after};

/// What a controller and the server send first on the socket: `ATACTL`, 0, version 1.
pub const CONTROLLER_MAGIC: [u8; 8] = *b"ATACTL\x00\x01";

/// The method bytes of the controller protocol.
mod method {
    pub(super) const DESCRIBE: u8 = 1;
    pub(super) const START_EPISODE: u8 = 2;
    pub(super) const ACT: u8 = 3;
    pub(super) const END_EPISODE: u8 = 4;
}

/// `AtaService`'s unary calls on the framing, run by the gRPC transport's handler.
struct ControllerFrames {
    service: AtaServiceImpl,
}

impl ControllerFrames {
    async fn answer(
        &self,
        method: u8,
        body: Bytes,
        deadline: Option<Duration>,
    ) -> Result<(&'static str, Result<Vec<u8>, ServeError>), Status> {
        let s = &self.service;
        Ok(match method {
            method::DESCRIBE => {
                decode::<pb::DescribeRequest>(body)?;
                ("ipc.Describe", s.describe_reply().map(|m| m.encode_to_vec()))
            }
            method::START_EPISODE => {
                let r = decode::<pb::StartEpisodeRequest>(body)?;
                ("ipc.StartEpisode", s.start(&r).map(|(_, started)| started.encode_to_vec()))
            }
            method::ACT => {
                let r = decode::<pb::ActRequest>(body)?;
                let result = s.act_within(r, None, deadline.map(deadline_after)).await;
                ("ipc.Act", result.map(|m| m.encode_to_vec()))
            }
            method::END_EPISODE => {
                let r = decode::<pb::EndEpisodeRequest>(body)?;
                ("ipc.EndEpisode", s.end_reply(&r.episode_id).map(|m| m.encode_to_vec()))
            }
            other => {
                return Err(Status::unimplemented(format!(
                    "method: unknown method byte {other} (1 Describe, 2 StartEpisode, 3 Act, \
                     4 EndEpisode; the Episode stream is gRPC only)"
                )));
            }
        })
    }
}

#[async_trait::async_trait]
impl FrameService for ControllerFrames {
    async fn call(
        &self,
        method: u8,
        body: Bytes,
        deadline: Option<Duration>,
    ) -> Result<Bytes, Status> {
        let (name, result) = self.answer(method, body, deadline).await?;
        self.service.metrics().count(name, &result);
        result.map(Bytes::from).map_err(|e| e.to_status())
    }
}

/// Binds `ipc_listen` (when set), owner-only, and serves controllers on it until shutdown.
/// Returns the socket's path.
pub(crate) fn start_ipc(
    path: Option<PathBuf>,
    service: AtaServiceImpl,
    max_message_bytes: usize,
    shutdown: watch::Receiver<bool>,
) -> anyhow::Result<Option<PathBuf>> {
    let Some(path) = path else { return Ok(None) };
    let listener = ata_backend_grpc::net::bind_unix(&path)
        .with_context(|| format!("ipc_listen: binding {}", path.display()))?;
    owner_only(&path)?;
    tracing::info!(path = %path.display(), "controller IPC socket listening");
    let frames = Arc::new(ControllerFrames { service });
    tokio::spawn(async move {
        let serve = serve_frames(
            listener,
            CONTROLLER_MAGIC,
            frames,
            max_message_bytes,
            until_true(shutdown),
        );
        if let Err(e) = serve.await {
            tracing::error!(error = %e, "controller IPC socket failed");
        }
    });
    Ok(Some(path))
}

/// The socket file readable and writable by its owner only: on a Unix socket the file's
/// permissions are who may connect (the bearer token is not used there).
fn owner_only(path: &Path) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
        .with_context(|| format!("ipc_listen: making {} owner-only", path.display()))
}
