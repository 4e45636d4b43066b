//! The openpi websocket server against a scripted policy: `/healthz`, metadata on connect, one
//! reply per observation, errors as a text frame then close 1011, the API key.

#![allow(clippy::unwrap_used)]

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use ata_openpi::codec::{self, f32_array, str_map};
use ata_openpi::rmpv::{Value, ValueRef};
use ata_openpi::{Mapper, Opened, OpenpiConfig, Policy, Reply, ServerOptions};
use ata_proto::v1 as pb;
use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

/// Counts steps per connection; fails on a prompt of "fail".
struct Scripted {
    opened: AtomicU64,
    closed: AtomicU64,
}

#[async_trait::async_trait]
impl Policy for Scripted {
    type Episode = u64;

    async fn open(&self) -> Result<Opened<u64>, String> {
        self.opened.fetch_add(1, Ordering::SeqCst);
        Ok(Opened {
            episode: 0,
            metadata: str_map(vec![("server", Value::from("test"))]),
            cameras: vec!["agentview".into()],
        })
    }

    async fn infer(&self, step: &mut u64, obs: pb::Observation) -> Result<Reply, String> {
        if obs.instruction == "fail" {
            return Err("policy failed on purpose".into());
        }
        let width = obs.cameras[0].image.as_ref().map_or(0, |i| i.width);
        let reply = Reply {
            horizon: 2,
            dim: 2,
            actions: vec![*step as f32, width as f32, 0.5, -1.0],
            extra: vec![("step".into(), Value::from(*step))],
        };
        *step += 1;
        Ok(reply)
    }

    async fn close(&self, _episode: u64) {
        self.closed.fetch_add(1, Ordering::SeqCst);
    }

    fn healthy(&self) -> bool {
        true
    }
}

async fn start(
    token: Option<&str>,
) -> (SocketAddr, Arc<Scripted>, tokio::sync::watch::Sender<bool>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let policy = Arc::new(Scripted { opened: AtomicU64::new(0), closed: AtomicU64::new(0) });
    let mapper = Arc::new(Mapper::new(&OpenpiConfig::default()).unwrap());
    let options = ServerOptions {
        max_message_bytes: 1 << 20,
        token: token.map(|t| Arc::from(t.as_bytes().to_vec().into_boxed_slice())),
        listen: ata_openpi::ListenLimits::HTTP,
    };
    let (tx, rx) = tokio::sync::watch::channel(false);
    tokio::spawn(ata_openpi::serve(listener, Arc::clone(&policy), mapper, options, rx));
    (addr, policy, tx)
}

fn observation(prompt: &str) -> Vec<u8> {
    let image = Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(vec![7; 4 * 3 * 3])),
        (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
        (Value::Binary(b"shape".to_vec()), Value::Array(vec![4.into(), 3.into(), 3.into()])),
    ]);
    codec::encode(&str_map(vec![
        ("observation/image", image),
        ("observation/state", f32_array(&[8], &[0.0; 8])),
        ("prompt", Value::from(prompt)),
    ]))
}

fn http_get(addr: SocketAddr, path: &str) -> String {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn healthz_metadata_steps_and_errors() {
    let (addr, policy, _stop) = start(None).await;
    let health = tokio::task::spawn_blocking(move || http_get(addr, "/healthz")).await.unwrap();
    assert!(health.starts_with("HTTP/1.1 200"), "{health}");
    assert!(health.ends_with("OK\n"), "{health}");

    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}")).await.unwrap();
    let Some(Ok(Message::Binary(meta))) = ws.next().await else { panic!("no metadata") };
    let meta = codec::decode(&meta).unwrap();
    let ValueRef::Map(m) = &meta else { panic!("metadata is not a map") };
    assert_eq!(codec::key_str(codec::map_get(m, "server").unwrap()), Some("test"));
    for step in 0..3u64 {
        ws.send(Message::binary(observation("go"))).await.unwrap();
        let Some(Ok(Message::Binary(reply))) = ws.next().await else { panic!("no reply") };
        let reply = codec::decode(&reply).unwrap();
        let ValueRef::Map(r) = &reply else { panic!("reply is not a map") };
        let actions =
            codec::decode_array("actions", codec::map_get(r, "actions").unwrap()).unwrap();
        assert_eq!(actions.shape(), &[2, 2]);
        assert_eq!(actions.to_f32(), vec![step as f32, 3.0, 0.5, -1.0]);
        let Some(ValueRef::Map(timing)) = codec::map_get(r, "server_timing") else { panic!() };
        assert!(codec::map_get(timing, "infer_ms").is_some());
    }
    // A policy error: the message as text, then close 1011.
    ws.send(Message::binary(observation("fail"))).await.unwrap();
    let Some(Ok(Message::Text(text))) = ws.next().await else { panic!("no error text") };
    assert_eq!(text.as_str(), "policy failed on purpose");
    let Some(Ok(Message::Close(Some(frame)))) = ws.next().await else { panic!("no close") };
    assert_eq!(frame.code, CloseCode::Error);
    assert_eq!(u16::from(frame.code), 1011);

    // A bad observation names the key.
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}")).await.unwrap();
    let _meta = ws.next().await;
    ws.send(Message::binary(codec::encode(&str_map(vec![("prompt", Value::from("x"))]))))
        .await
        .unwrap();
    let Some(Ok(Message::Text(text))) = ws.next().await else { panic!("no error text") };
    assert!(text.starts_with("bad observation: observation/image: missing"), "{text}");
    // Text frames are refused the same way.
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}")).await.unwrap();
    let _meta = ws.next().await;
    ws.send(Message::text("hello")).await.unwrap();
    let Some(Ok(Message::Text(text))) = ws.next().await else { panic!("no error text") };
    assert!(text.contains("expected a binary msgpack frame"), "{text}");
    drop(ws);
    for _ in 0..100 {
        if policy.closed.load(Ordering::SeqCst) == 3 {
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    assert_eq!(policy.opened.load(Ordering::SeqCst), 3);
    assert_eq!(policy.closed.load(Ordering::SeqCst), 3, "every episode is closed");
    let plain = tokio::task::spawn_blocking(move || http_get(addr, "/")).await.unwrap();
    assert!(plain.starts_with("HTTP/1.1 426"), "{plain}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_is_required_when_set() {
    let (addr, _policy, _stop) = start(Some("k3y")).await;
    let e = tokio_tungstenite::connect_async(format!("ws://{addr}")).await.unwrap_err();
    assert!(e.to_string().contains("401"), "{e}");
    let mut request = format!("ws://{addr}").into_client_request().unwrap();
    request.headers_mut().insert("authorization", "Api-Key k3y".parse().unwrap());
    let (mut ws, _) = tokio_tungstenite::connect_async(request).await.unwrap();
    assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))));
    let mut wrong = format!("ws://{addr}").into_client_request().unwrap();
    wrong.headers_mut().insert("authorization", "Api-Key nope".parse().unwrap());
    assert!(tokio_tungstenite::connect_async(wrong).await.is_err());
    // Health stays open.
    let health = tokio::task::spawn_blocking(move || http_get(addr, "/healthz")).await.unwrap();
    assert!(health.starts_with("HTTP/1.1 200"), "{health}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_are_refused_with_the_limit() {
    let (addr, _policy, _stop) = start(None).await;
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{addr}")).await.unwrap();
    let _meta = ws.next().await;
    ws.send(Message::binary(vec![0u8; 2 << 20])).await.unwrap();
    let Some(Ok(Message::Text(text))) = ws.next().await else { panic!("no error text") };
    assert!(text.starts_with("message too large"), "{text}");
    assert!(text.contains("max_message_bytes = 1048576"), "{text}");
}
