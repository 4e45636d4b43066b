//! Controllers on the same host over ata's IPC framing (`ipc_listen`): the same calls, replies
//! and errors as gRPC, owner-only socket, a foreign handshake refused.
// Helpers outside `#[test]` functions assert with unwrap too.
#![allow(clippy::unwrap_used)]

use std::os::unix::fs::PermissionsExt;

use ata_proto::v1 as pb;
use ata_tests::*;
use prost::Message;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::UnixStream;

const MAGIC: &[u8; 8] = b"ATACTL\x00\x01";

/// One call: the reply's status code and body.
async fn call(
    s: &mut UnixStream,
    id: u32,
    method: u8,
    body: &[u8],
    timeout_us: u32,
) -> (u8, Vec<u8>) {
    let mut header = [0u8; 16];
    header[0..4].copy_from_slice(&id.to_le_bytes());
    header[4] = method;
    header[8..12].copy_from_slice(&timeout_us.to_le_bytes());
    header[12..16].copy_from_slice(&(body.len() as u32).to_le_bytes());
    s.write_all(&header).await.unwrap();
    s.write_all(body).await.unwrap();
    let mut reply = [0u8; 16];
    s.read_exact(&mut reply).await.unwrap();
    assert_eq!(u32::from_le_bytes(reply[0..4].try_into().unwrap()), id);
    assert_eq!(reply[4], method);
    let len = u32::from_le_bytes(reply[12..16].try_into().unwrap()) as usize;
    let mut out = vec![0u8; len];
    s.read_exact(&mut out).await.unwrap();
    (reply[5], out)
}

async fn connect(path: &std::path::Path) -> UnixStream {
    let mut s = UnixStream::connect(path).await.unwrap();
    s.write_all(MAGIC).await.unwrap();
    let mut hello = [0u8; 8];
    s.read_exact(&mut hello).await.unwrap();
    assert_eq!(&hello, MAGIC);
    s
}

#[tokio::test]
async fn controllers_on_the_host_get_the_grpc_calls_over_ipc() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ata.sock");
    let mut config = test_config();
    config.ipc_listen = format!("ipc://{}", path.display());
    let mock = mock();
    let mut h = start(config, mock.clone()).await;
    assert_eq!(h.server.ipc_path.as_deref(), Some(path.as_path()));
    let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "the socket is owner-only");
    let mut s = connect(&path).await;

    let (code, body) = call(&mut s, 1, 1, &pb::DescribeRequest {}.encode_to_vec(), 0).await;
    assert_eq!(code, 0);
    let over_grpc = h.client.describe(pb::DescribeRequest {}).await.unwrap().into_inner();
    assert_eq!(pb::DescribeResponse::decode(body.as_slice()).unwrap(), over_grpc);

    let overrides = pb::GuidanceOverrides {
        attention_freq: Some("2".into()),
        layer: Some(5),
        ..Default::default()
    };
    let start = pb::StartEpisodeRequest { overrides: Some(overrides) };
    let (code, body) = call(&mut s, 2, 2, &start.encode_to_vec(), 0).await;
    assert_eq!(code, 0);
    let started = pb::StartEpisodeResponse::decode(body.as_slice()).unwrap();
    assert_eq!(started.guidance.as_ref().unwrap().attention_freq, "2");
    for step in 0..3u8 {
        let act = pb::ActRequest {
            episode_id: started.episode_id.clone(),
            observation: Some(observation(step)),
            ..Default::default()
        };
        let (code, body) =
            call(&mut s, 10 + u32::from(step), 3, &act.encode_to_vec(), 5_000_000).await;
        assert_eq!(code, 0, "{}", String::from_utf8_lossy(&body));
        let reply = pb::ActResponse::decode(body.as_slice()).unwrap();
        let report = reply.guidance.unwrap();
        assert_eq!(report.step, u64::from(step));
        assert_eq!(report.attention_scheduled, step % 2 == 0);
        let obs = decode(&observation(step));
        assert_eq!(
            reply.actions.unwrap().values,
            expected_actions(&mock.control().received()[usize::from(step)].observation)
        );
        assert_eq!(
            mock.control().received()[usize::from(step)].observation.instruction,
            obs.instruction
        );
    }

    // Errors are gRPC's: the same code, the message naming the field.
    let bad = pb::ActRequest { episode_id: started.episode_id.clone(), ..Default::default() };
    let (code, body) = call(&mut s, 20, 3, &bad.encode_to_vec(), 0).await;
    assert_eq!(code, tonic::Code::InvalidArgument as u8);
    assert!(
        String::from_utf8_lossy(&body).contains("observation"),
        "{}",
        String::from_utf8_lossy(&body)
    );
    let (code, body) = call(&mut s, 21, 9, b"", 0).await;
    assert_eq!(code, tonic::Code::Unimplemented as u8);
    assert!(String::from_utf8_lossy(&body).contains("unknown method byte 9"));
    let (code, _) = call(&mut s, 22, 3, b"\xff\xff\xff", 0).await;
    assert_eq!(code, tonic::Code::InvalidArgument as u8, "malformed protobuf");

    let end = pb::EndEpisodeRequest { episode_id: started.episode_id.clone() };
    let (code, body) = call(&mut s, 30, 4, &end.encode_to_vec(), 0).await;
    assert_eq!(code, 0);
    let summary = pb::EndEpisodeResponse::decode(body.as_slice()).unwrap().summary.unwrap();
    assert_eq!((summary.steps, summary.attention_steps, summary.errors), (3, 2, 0));
    let (code, _) = call(&mut s, 31, 4, &end.encode_to_vec(), 0).await;
    assert_eq!(code, tonic::Code::NotFound as u8);

    // A policy-backend client (ATAIPC) is not a controller: the connection is closed.
    let mut other = UnixStream::connect(&path).await.unwrap();
    other.write_all(b"ATAIPC\x00\x01").await.unwrap();
    let mut buf = [0u8; 8];
    assert_eq!(other.read(&mut buf).await.unwrap(), 0, "closed without an answer");

    let metrics = http_get(h.server.metrics_addr.unwrap(), "/metrics").await;
    assert!(metrics.contains(r#"ata_requests_total{code="OK",method="ipc.Act"} 3"#), "{metrics}");
    drop(s);
    h.server.stop().await.unwrap();
    assert!(!path.exists(), "the socket file is removed on shutdown");
}
