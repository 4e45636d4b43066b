//! The middleware connecting to a remote backend that requires a client certificate (mTLS),
//! with certificates generated in the test: served with the right client certificate,
//! refused (UNAVAILABLE, health NOT_SERVING, never a crash) without one or with one from
//! another CA.
#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use ata_tests::*;
use tonic::Code;
use tonic::transport::{Certificate, Identity, ServerTlsConfig};
use tonic_health::pb::health_check_response::ServingStatus;

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// A mock policy served over TLS that requires a client certificate signed by `client_ca`.
async fn mtls_backend(
    server_cert: &str,
    server_key: &str,
    client_ca: &str,
) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let tls = ServerTlsConfig::new()
        .identity(Identity::from_pem(server_cert, server_key))
        .client_ca_root(Certificate::from_pem(client_ca))
        .client_auth_optional(false);
    let (addr, stop_tx, _served) = serve_mock_backend_tls(tls);
    (addr, stop_tx)
}

fn stateless(seed: u8) -> pb::ActRequest {
    pb::ActRequest { observation: Some(observation(seed)), step: Some(0), ..Default::default() }
}

#[tokio::test]
async fn backend_requiring_a_client_certificate() {
    let dir = tempfile::tempdir().unwrap();
    let authority = test_ca("ata backend CA");
    let (server_cert, server_key) = test_leaf(&authority, &["localhost", "127.0.0.1"]);
    let (client_cert, client_key) = test_leaf(&authority, &["ata-middleware"]);
    let stranger = test_ca("someone else");
    let (bad_cert, bad_key) = test_leaf(&stranger, &["ata-middleware"]);
    let ca_path = write(dir.path(), "ca.pem", &authority.pem());
    let (addr, stop) = mtls_backend(&server_cert, &server_key, &authority.pem()).await;

    let base = || {
        let mut c = test_config();
        c.backend = format!("grpc+tls://localhost:{}", addr.port());
        c.backend_tls_ca = Some(ca_path.clone());
        c.backend_retries = 0;
        c.backend_timeout_ms = 2_000;
        c
    };

    // The right client certificate: served.
    let mut config = base();
    config.backend_tls_cert = Some(write(dir.path(), "client.pem", &client_cert));
    config.backend_tls_key = Some(write(dir.path(), "client.key", &client_key));
    let backend = ata_server::backend_from_config(&config).unwrap();
    let mut h = start(config, backend).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    for seed in 0..3 {
        let reply = h.client.act(stateless(seed)).await.unwrap().into_inner();
        assert_eq!(reply.actions.unwrap().values, expected_actions(&decode(&observation(seed))));
    }
    h.server.stop().await.unwrap();

    // No client certificate, or one from another CA: the backend refuses the handshake; the
    // middleware stays up, reports NOT_SERVING and answers UNAVAILABLE.
    let no_cert = base();
    let mut wrong_ca = base();
    wrong_ca.backend_tls_cert = Some(write(dir.path(), "bad.pem", &bad_cert));
    wrong_ca.backend_tls_key = Some(write(dir.path(), "bad.key", &bad_key));
    for (what, config) in [("no client certificate", no_cert), ("another CA", wrong_ca)] {
        let backend = ata_server::backend_from_config(&config).unwrap();
        let mut h = start(config, backend).await;
        tokio::time::sleep(std::time::Duration::from_millis(300)).await;
        assert_ne!(health(&h.channel, "").await, Some(ServingStatus::Serving), "{what}");
        let e = h.client.act(stateless(0)).await.unwrap_err();
        assert_eq!(e.code(), Code::Unavailable, "{what}: {}", e.message());
        let e = h.client.describe(pb::DescribeRequest {}).await.unwrap_err();
        assert_eq!(e.code(), Code::Unavailable, "{what}: {}", e.message());
        h.server.stop().await.unwrap();
    }
    let _ = stop.send(());
}
