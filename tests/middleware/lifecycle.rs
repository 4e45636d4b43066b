//! The middleware's life: a remote backend killed mid-episode and restarted, health flips,
//! graceful shutdown that drains in-flight calls, metrics and reflection, guidance that does
//! not fit the backend refused at start-up.
// Helpers outside `#[test]` functions assert with unwrap too.
#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;

use ata_tests::*;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

const MOCK_BIN: &str = env!("CARGO_BIN_EXE_ata-test-mock-backend");

fn act(episode_id: &str, seed: u8) -> pb::ActRequest {
    pb::ActRequest {
        episode_id: episode_id.into(),
        observation: Some(observation(seed)),
        ..Default::default()
    }
}

#[tokio::test]
async fn remote_backend_killed_mid_episode_then_recovers() {
    let addr: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let mut backend = MockProcess::spawn(MOCK_BIN, addr);
    let mut config = test_config();
    config.backend = format!("grpc://{addr}");
    config.backend_retries = 2;
    config.guidance.attention_freq = Some("2".into());
    config.guidance.action_step = Some(3);
    let remote = ata_server::backend_from_config(&config).unwrap();
    let mut h = start(config, remote).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    wait_health(&h.channel, "ata.v1.AtaService", ServingStatus::Serving).await;

    let id = h
        .client
        .start_episode(pb::StartEpisodeRequest::default())
        .await
        .unwrap()
        .into_inner()
        .episode_id;
    // The reference policy, in-process, to know what the remote one must answer.
    let reference = mock();
    let cone = default_cone();
    let expect = |seed: u8, attention: bool, action: bool| {
        let obs = decode(&observation(seed));
        let frame =
            expected_frame(&reference, &obs, "agentview", attention, action.then_some(&cone));
        expected_actions(&with_frame(&obs, "agentview", frame))
    };
    for (seed, attention) in [(0u8, true), (1, false)] {
        let r = h.client.act(act(&id, seed)).await.unwrap().into_inner();
        assert_eq!(r.actions.unwrap().values, expect(seed, attention, false), "step {seed}");
    }

    backend.kill();
    let e = h.client.act(act(&id, 2)).await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{}", e.message());
    assert!(e.message().contains("attempt"), "{}", e.message());
    wait_health(&h.channel, "", ServingStatus::NotServing).await;

    let _backend = MockProcess::spawn(MOCK_BIN, addr);
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    // The failed call did not consume step 2: the retry is step 2 (attention), then step 3
    // (action).
    let r = h.client.act(act(&id, 2)).await.unwrap().into_inner();
    assert_eq!(r.guidance.unwrap().step, 2);
    assert_eq!(r.actions.unwrap().values, expect(2, true, false));
    let r = h.client.act(act(&id, 3)).await.unwrap().into_inner();
    assert_eq!(r.guidance.as_ref().unwrap().step, 3);
    assert_eq!(r.actions.unwrap().values, expect(3, false, true));
    let s = h.client.end_episode(pb::EndEpisodeRequest { episode_id: id }).await.unwrap();
    let s = s.into_inner().summary.unwrap();
    assert_eq!((s.steps, s.errors, s.attention_steps, s.action_steps), (4, 1, 2, 1));
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn health_follows_the_in_process_backend() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    mock.control().set_down(true);
    wait_health(&h.channel, "", ServingStatus::NotServing).await;
    wait_health(&h.channel, "ata.v1.AtaService", ServingStatus::NotServing).await;
    let e = h.client.act(act("", 0)).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "stateless without step");
    let r = pb::ActRequest { step: Some(0), ..act("", 0) };
    assert_eq!(h.client.act(r.clone()).await.unwrap_err().code(), Code::Unavailable);
    mock.control().set_down(false);
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    h.client.act(r).await.unwrap();
    let metrics = http_get(h.server.metrics_addr.unwrap(), "/metrics").await;
    assert!(metrics.contains("ata_backend_up 1"), "{metrics}");
    h.server.stop().await.unwrap();
}

#[tokio::test]
async fn shutdown_drains_in_flight_calls() {
    let mock = mock();
    let mut h = start(test_config(), mock.clone()).await;
    let id = h
        .client
        .start_episode(pb::StartEpisodeRequest::default())
        .await
        .unwrap()
        .into_inner()
        .episode_id;
    // A unary call and a stream step, both held inside the policy.
    mock.control().hold();
    let mut unary_client = h.client.clone();
    let unary = tokio::spawn(async move { unary_client.act(act(&id, 1)).await });
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    use pb::episode_request::Kind;
    let a = pb::ActRequest { observation: Some(observation(2)), ..Default::default() };
    tx.send(pb::EpisodeRequest { kind: Some(Kind::Act(a)) }).await.unwrap();
    let mut stream = h
        .client
        .episode(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    mock.control().wait_in_flight(2).await;

    h.server.shutdown();
    mock.control().release();

    let reply = unary.await.unwrap().unwrap().into_inner();
    assert_eq!(reply.guidance.unwrap().step, 0);
    use tokio_stream::StreamExt;
    let started = stream.next().await.unwrap().unwrap();
    assert!(matches!(started.kind, Some(pb::episode_response::Kind::Started(_))));
    let step = stream.next().await.unwrap().unwrap();
    assert!(matches!(step.kind, Some(pb::episode_response::Kind::Act(_))), "{step:?}");
    let end = stream.next().await.unwrap().unwrap_err();
    assert_eq!(end.code(), Code::Unavailable);
    assert!(end.message().contains("shutting down"), "{}", end.message());
    drop(tx);
    let addr = h.server.addr;
    h.server.wait().await.unwrap();
    // Nothing listens any more.
    assert!(tokio::net::TcpStream::connect(addr).await.is_err());
}

#[tokio::test]
async fn metrics_and_reflection() {
    let mock = mock();
    let mut config = test_config();
    config.guidance.attention_freq = Some("1".into());
    let mut h = start(config, mock).await;
    let r = pb::ActRequest { step: Some(0), ..act("", 0) };
    h.client.act(r).await.unwrap();
    let m = http_get(h.server.metrics_addr.unwrap(), "/metrics").await;
    assert!(m.starts_with("HTTP/1.1 200"), "{m}");
    for needle in [
        "ata_requests_total{code=\"OK\",method=\"Act\"} 1",
        "ata_stage_duration_seconds_bucket{stage=\"decode\"",
        "ata_stage_duration_seconds_count{stage=\"probe\"} 1",
        "ata_stage_duration_seconds_count{stage=\"mask\"} 1",
        "ata_stage_duration_seconds_count{stage=\"predict\"} 1",
        "ata_stage_duration_seconds_count{stage=\"total\"} 1",
        "ata_guided_steps_total 1",
        "ata_guidance_outcomes_total{outcome=\"applied\",strategy=\"attention\"} 1",
        "ata_steps_total 1",
    ] {
        assert!(m.contains(needle), "{needle} missing in\n{m}");
    }
    assert!(http_get(h.server.metrics_addr.unwrap(), "/nope").await.starts_with("HTTP/1.1 404"));

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut refl = ServerReflectionClient::new(h.channel.clone());
    let req = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut out =
        refl.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
    let first = out.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = first.message_response else {
        panic!()
    };
    let names: Vec<_> = list.service.iter().map(|s| s.name.as_str()).collect();
    for want in ["ata.v1.AtaService", "grpc.health.v1.Health"] {
        assert!(names.contains(&want), "{want} not in {names:?}");
    }
    h.server.stop().await.unwrap();
}

/// `ata serve` whose guidance does not fit the backend it reaches refuses to start, naming the
/// setting, the backend's range and the flags that fix it; one that fits starts.
#[test]
fn guidance_that_does_not_fit_the_backend_fails_at_start_up() {
    let serve = env!("CARGO_BIN_EXE_ata-test-serve");
    let out = std::process::Command::new(serve)
        .args(["--backend", "mock", "--listen", "127.0.0.1:0", "--metrics-listen", "off"])
        .args(["--preset", "none", "--attention-freq", "1", "--layer", "99"])
        .env("ATA_LOG", "error")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "started: {stderr}");
    assert!(out.stdout.is_empty(), "printed an address: {}", String::from_utf8_lossy(&out.stdout));
    for needle in ["does not fit the backend", "guidance.layer", "layer 99 out of range", "--layer"]
    {
        assert!(stderr.contains(needle), "{needle:?} not in {stderr}");
    }
}
