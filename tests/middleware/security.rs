//! Security and limits: bearer-token auth on every controller RPC (health stays open), TLS and
//! mTLS with certificates generated here, a remote backend over TLS, the camera cap and the
//! in-flight cap.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use ata_tests::*;
use tonic::Code;
use tonic::metadata::MetadataValue;
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};
use tonic_health::pb::health_check_response::ServingStatus;

const TOKEN: &str = "t0ken-for-tests-only";
const CALLS: usize = 50;

/// An Act request; an empty `episode_id` is a stateless call (step 0).
fn act(episode_id: &str, seed: u8) -> pb::ActRequest {
    pb::ActRequest {
        episode_id: episode_id.into(),
        observation: Some(observation(seed)),
        step: episode_id.is_empty().then_some(0),
        ..Default::default()
    }
}

fn with_auth<T>(message: T, header: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    if let Some(h) = header {
        r.metadata_mut().insert("authorization", MetadataValue::try_from(h).unwrap());
    }
    r
}

/// Calls every controller RPC once with `header`; returns each outcome's code.
async fn every_rpc(client: &mut Client, header: Option<&str>, episode_id: &str) -> Vec<Code> {
    let code = |r: Result<_, tonic::Status>| r.map(|_| Code::Ok).unwrap_or_else(|s| s.code());
    let mut out = vec![
        code(client.describe(with_auth(pb::DescribeRequest {}, header)).await.map(|_| ())),
        code(
            client
                .start_episode(with_auth(pb::StartEpisodeRequest::default(), header))
                .await
                .map(|_| ()),
        ),
        code(client.act(with_auth(act(episode_id, 1), header)).await.map(|_| ())),
    ];
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    drop(tx);
    let stream = tokio_stream::wrappers::ReceiverStream::new(rx);
    out.push(code(client.episode(with_auth(stream, header)).await.map(|_| ())));
    let end = pb::EndEpisodeRequest { episode_id: "no-such-episode".into() };
    let end = client.end_episode(with_auth(end, header)).await;
    // NOT_FOUND means the call got through to the handler.
    out.push(match end {
        Err(s) if s.code() == Code::NotFound => Code::Ok,
        r => code(r.map(|_| ())),
    });
    out
}

fn token_file(dir: &tempfile::TempDir) -> PathBuf {
    let path = dir.path().join("token");
    std::fs::write(&path, format!("{TOKEN}\n")).unwrap();
    path
}

#[tokio::test]
async fn auth_refuses_every_unauthenticated_or_wrong_call() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = test_config();
    config.auth_token_file = Some(token_file(&dir));
    let mock = mock();
    let mut h = start(config, mock.clone()).await;
    // Health stays open without a token.
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    let good = format!("Bearer {TOKEN}");
    let id = h
        .client
        .start_episode(with_auth(pb::StartEpisodeRequest::default(), Some(&good)))
        .await
        .unwrap()
        .into_inner()
        .episode_id;
    let predicts = mock.control().predict_calls();
    let wrong = format!("Bearer {TOKEN}x");
    let cases: [(Option<&str>, &str); 4] = [
        (None, "missing"),
        (Some(wrong.as_str()), "wrong"),
        (Some("Bearer "), "wrong"),
        (Some(TOKEN), "Bearer"),
    ];
    let mut refused = 0;
    for (header, says) in cases {
        for _ in 0..CALLS {
            for code in every_rpc(&mut h.client, header, &id).await {
                assert_eq!(code, Code::Unauthenticated, "{header:?}");
                refused += 1;
            }
        }
        let s = h.client.describe(with_auth(pb::DescribeRequest {}, header)).await.unwrap_err();
        assert!(s.message().contains(says), "{header:?}: {}", s.message());
        assert!(!s.message().contains(TOKEN), "the token is echoed: {}", s.message());
    }
    assert_eq!(refused, 4 * CALLS * 5);
    // Not one refused call reached the policy.
    assert_eq!(mock.control().predict_calls(), predicts);
    for _ in 0..CALLS {
        for code in every_rpc(&mut h.client, Some(&good), &id).await {
            assert_eq!(code, Code::Ok);
        }
    }
    assert_eq!(health(&h.channel, "").await, Some(ServingStatus::Serving));
    h.server.stop().await.unwrap();
}

/// A CA, a server certificate for `localhost` and a client certificate, as PEM files.
struct Pki {
    _dir: tempfile::TempDir,
    ca: PathBuf,
    server_cert: PathBuf,
    server_key: PathBuf,
    client_cert: String,
    client_key: String,
    other_ca: String,
}

fn pki() -> Pki {
    let dir = tempfile::tempdir().unwrap();
    let authority = test_ca("ata test CA");
    let (server_cert, server_key) = test_leaf(&authority, &["localhost", "127.0.0.1"]);
    let (client_cert, client_key) = test_leaf(&authority, &["controller"]);
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    Pki {
        ca: write("ca.pem", &authority.pem()),
        server_cert: write("server.pem", &server_cert),
        server_key: write("server.key", &server_key),
        client_cert,
        client_key,
        other_ca: test_ca("someone else").pem(),
        _dir: dir,
    }
}

async fn tls_channel(
    addr: std::net::SocketAddr,
    ca_pem: &str,
    identity: Option<(&str, &str)>,
) -> Result<tonic::transport::Channel, tonic::transport::Error> {
    let mut tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(ca_pem))
        .domain_name("localhost");
    if let Some((cert, key)) = identity {
        tls = tls.identity(Identity::from_pem(cert, key));
    }
    Endpoint::from_shared(format!("https://localhost:{}", addr.port()))
        .unwrap()
        .tls_config(tls)?
        .connect()
        .await
}

async fn describe(channel: tonic::transport::Channel) -> Result<(), tonic::Status> {
    AtaServiceClient::new(channel).describe(pb::DescribeRequest {}).await.map(|_| ())
}

#[tokio::test]
async fn tls_serves_and_plaintext_is_refused() {
    let pki = pki();
    let mut config = test_config();
    config.tls_cert = Some(pki.server_cert.clone());
    config.tls_key = Some(pki.server_key.clone());
    let server = ata_server::start(config, mock()).await.unwrap();
    let ca_pem = std::fs::read_to_string(&pki.ca).unwrap();
    let channel = tls_channel(server.addr, &ca_pem, None).await.unwrap();
    wait_health(&channel, "", ServingStatus::Serving).await;
    describe(channel.clone()).await.unwrap();
    let mut client = AtaServiceClient::new(channel)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let reply = client.act(act("", 3)).await.unwrap().into_inner();
    assert!(reply.actions.is_some());
    // A plaintext client gets nothing.
    let plain = Endpoint::from_shared(format!("http://{}", server.addr)).unwrap().connect().await;
    if let Ok(plain) = plain {
        assert!(describe(plain).await.is_err());
    }
    // A client that does not trust the server's CA cannot connect.
    let untrusted = tls_channel(server.addr, &pki.other_ca, None).await;
    if let Ok(untrusted) = untrusted {
        assert!(describe(untrusted).await.is_err());
    }
    server.stop().await.unwrap();
}

#[tokio::test]
async fn mtls_requires_a_client_certificate() {
    let pki = pki();
    let mut config = test_config();
    config.tls_cert = Some(pki.server_cert.clone());
    config.tls_key = Some(pki.server_key.clone());
    config.tls_client_ca = Some(pki.ca.clone());
    let server = ata_server::start(config, mock()).await.unwrap();
    let ca_pem = std::fs::read_to_string(&pki.ca).unwrap();
    let identity = Some((pki.client_cert.as_str(), pki.client_key.as_str()));
    let channel = tls_channel(server.addr, &ca_pem, identity).await.unwrap();
    wait_health(&channel, "", ServingStatus::Serving).await;
    describe(channel).await.unwrap();
    // Without a client certificate: refused (at the handshake or on the first call).
    for _ in 0..5 {
        if let Ok(bare) = tls_channel(server.addr, &ca_pem, None).await {
            assert!(describe(bare).await.is_err());
        }
    }
    // A certificate from another CA: refused too.
    let stranger = test_ca("stranger");
    let (cert, key) = test_leaf(&stranger, &["controller"]);
    if let Ok(c) = tls_channel(server.addr, &ca_pem, Some((&cert, &key))).await {
        assert!(describe(c).await.is_err());
    }
    server.stop().await.unwrap();
}

#[tokio::test]
async fn too_many_cameras_is_invalid_argument() {
    let mut config = test_config();
    config.max_cameras = 2;
    let mut h = start(config, mock()).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    let mut request = act("", 1);
    let obs = request.observation.as_mut().unwrap();
    let mut extra = obs.cameras[0].clone();
    extra.name = "third".into();
    obs.cameras.push(extra);
    let s = h.client.act(request).await.unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().starts_with("observation.cameras:"), "{}", s.message());
    assert!(s.message().contains("limit of 2"), "{}", s.message());
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn in_flight_limit_answers_resource_exhausted() {
    let mut config = test_config();
    config.max_in_flight = 2;
    let mock = mock();
    let mut h = start(config, mock.clone()).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    mock.control().hold();
    let mut held = Vec::new();
    for seed in 0..2 {
        let mut c = h.client.clone();
        held.push(tokio::spawn(async move { c.act(act("", seed)).await }));
    }
    mock.control().wait_in_flight(2).await;
    for seed in 0..20 {
        let s = h.client.act(act("", seed)).await.unwrap_err();
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert!(s.message().contains("max_in_flight"), "{}", s.message());
    }
    mock.control().release();
    for call in held {
        call.await.unwrap().unwrap();
    }
    // Slots are given back.
    h.client.act(act("", 9)).await.unwrap();
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn remote_backend_over_tls() {
    let pki = pki();
    let identity = Identity::from_pem(
        std::fs::read(&pki.server_cert).unwrap(),
        std::fs::read(&pki.server_key).unwrap(),
    );
    let (addr, stop_tx, served) =
        serve_mock_backend_tls(tonic::transport::ServerTlsConfig::new().identity(identity));
    let mut config = test_config();
    config.backend = format!("grpc+tls://localhost:{}", addr.port());
    config.backend_tls_ca = Some(pki.ca.clone());
    let backend = ata_server::backend_from_config(&config).unwrap();
    let mut h = start(config, backend).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    let reply = h.client.act(act("", 4)).await.unwrap().into_inner();
    assert!(reply.actions.is_some());
    h.server.stop().await.unwrap();
    let _ = stop_tx.send(());
    served.await.unwrap().unwrap();
}
