//! A co-located policy server on a Unix-domain socket, over gRPC and over ata's IPC protocol:
//! the mock backend (a real process, `--unix PATH` / `--ipc PATH`) and `ata serve --backend
//! unix:///PATH` / `ipc:///PATH` (a real process). A whole guided
//! episode goes through; every action chunk is the one the mock computes for the core's
//! guided frame. Then the errors: with nothing at the socket path the middleware answers
//! UNAVAILABLE naming the path; after the backend is killed, UNAVAILABLE too, and once it is
//! restarted on the same path (over its stale socket file) the middleware serves again. A pool
//! of two IPC backends keeps serving, every call answered, when one of them is killed.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::SocketAddr;
use std::path::Path;
use std::process::Command;

use ata_tests::*;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

const MOCK_BIN: &str = env!("CARGO_BIN_EXE_ata-test-mock-backend");
const SERVE_BIN: &str = env!("CARGO_BIN_EXE_ata-test-serve");

/// `ata serve` in front of `backend`, unguided by default.
fn serve(backend: &str) -> ListeningProcess {
    let args: Vec<String> = [
        "--backend",
        backend,
        "--listen",
        "127.0.0.1:0",
        "--metrics-listen",
        "off",
        "--preset",
        "none",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    ListeningProcess::spawn("ata serve", SERVE_BIN, &args)
}

async fn client(serve: &ListeningProcess) -> Client {
    let addr: SocketAddr = serve.at.parse().unwrap();
    AtaServiceClient::new(connect(addr).await)
}

/// A stateless `Act` (the client's own `step`, no episode).
async fn act_stateless(
    client: &mut Client,
    observation: pb::Observation,
    step: u64,
) -> Result<pb::ActResponse, tonic::Status> {
    let request =
        pb::ActRequest { observation: Some(observation), step: Some(step), ..Default::default() };
    client.act(request).await.map(tonic::Response::into_inner)
}

/// How the policy server is reached on its socket.
#[derive(Clone, Copy)]
enum Transport {
    /// gRPC over the Unix-domain socket (`unix://`).
    Grpc,
    /// ata's IPC protocol (`ipc://`).
    Ipc,
}

impl Transport {
    fn uri(self, path: &Path) -> String {
        match self {
            Self::Grpc => format!("unix://{}", path.display()),
            Self::Ipc => format!("ipc://{}", path.display()),
        }
    }

    fn mock_args(self, path: &Path) -> Vec<String> {
        let flag = match self {
            Self::Grpc => "--unix",
            Self::Ipc => "--ipc",
        };
        vec![flag.into(), path.display().to_string()]
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_guided_episode_through_a_unix_socket_backend() {
    guided_episode_then_restart(Transport::Grpc).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_guided_episode_through_an_ipc_backend() {
    guided_episode_then_restart(Transport::Ipc).await;
}

async fn guided_episode_then_restart(transport: Transport) {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("policy.sock");
    let mut backend =
        ListeningProcess::spawn("mock backend", MOCK_BIN, &transport.mock_args(&socket));
    assert_eq!(backend.at, transport.uri(&socket));
    let middleware = serve(&transport.uri(&socket));
    let mut client = client(&middleware).await;
    wait_health(&connect(middleware.at.parse().unwrap()).await, "", ServingStatus::Serving).await;

    // Attention on every 3rd step, the action cone on step 4, on the overhead camera.
    let overrides = pb::GuidanceOverrides {
        attention_freq: Some("3".into()),
        action_step: Some(4),
        cameras: Some(pb::CameraList { names: vec!["agentview".into()] }),
        ..Default::default()
    };
    let started = client
        .start_episode(pb::StartEpisodeRequest { overrides: Some(overrides) })
        .await
        .unwrap()
        .into_inner();
    let mock = mock();
    for step in 0..8u64 {
        let sent = observation(step as u8);
        let reply = client
            .act(pb::ActRequest {
                episode_id: started.episode_id.clone(),
                observation: Some(sent.clone()),
                ..Default::default()
            })
            .await
            .unwrap_or_else(|s| panic!("step {step}: {s}"))
            .into_inner();
        let report = reply.guidance.unwrap();
        assert_eq!(report.step, step);
        let (attention, action) = (step % 3 == 0, step == 4);
        assert_eq!((report.attention_scheduled, report.action_scheduled), (attention, action));
        let applied = |s: pb::Strategy| {
            report
                .strategies
                .iter()
                .any(|r| r.strategy == s as i32 && r.outcome == pb::Outcome::Applied as i32)
        };
        assert_eq!(applied(pb::Strategy::Attention), attention, "step {step}");
        assert_eq!(applied(pb::Strategy::Action), action, "step {step}");
        // The actions are the mock's for the frame the guidance core computes: the guided
        // frame crossed the socket intact.
        let obs = decode(&sent);
        let cone = default_cone();
        let guided = expected_frame(&mock, &obs, "agentview", attention, action.then_some(&cone));
        let expected = expected_actions(&with_frame(&obs, "agentview", guided));
        assert_eq!(reply.actions.unwrap().values, expected, "step {step}: actions");
    }
    client.end_episode(pb::EndEpisodeRequest { episode_id: started.episode_id }).await.unwrap();

    // The policy server dies: UNAVAILABLE (after the middleware's bounded retries).
    backend.kill();
    let err = act_stateless(&mut client, observation(1), 0).await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err}");

    // Restarted on the same path (the killed server left its socket file behind): the
    // middleware reconnects and serves again.
    let _backend = ListeningProcess::spawn("mock backend", MOCK_BIN, &transport.mock_args(&socket));
    wait_health(&connect(middleware.at.parse().unwrap()).await, "", ServingStatus::Serving).await;
    let sent = observation(9);
    let reply = act_stateless(&mut client, sent.clone(), 1).await.unwrap();
    assert_eq!(reply.actions.unwrap().values, expected_actions(&decode(&sent)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_socket_is_unavailable_naming_the_path() {
    missing_socket(Transport::Grpc, "unix:").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_missing_ipc_socket_is_unavailable_naming_the_path() {
    missing_socket(Transport::Ipc, "ipc:").await;
}

async fn missing_socket(transport: Transport, bare_scheme: &str) {
    let dir = tempfile::tempdir().unwrap();
    let socket = dir.path().join("nobody-listens-here.sock");
    let middleware = serve(&transport.uri(&socket));
    let mut client = client(&middleware).await;
    let channel = connect(middleware.at.parse().unwrap()).await;
    assert_eq!(health(&channel, "").await, Some(ServingStatus::NotServing));
    let err = act_stateless(&mut client, observation(2), 0).await.unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{err}");
    let path = socket.display().to_string();
    assert!(err.message().contains(&path), "{:?} does not name {path}", err.message());
    // A bad address is refused at start-up, naming the setting and the expected form.
    let out = Command::new(SERVE_BIN).args(["--backend", bare_scheme]).output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let form = format!("{bare_scheme}///");
    assert!(stderr.contains("backend") && stderr.contains(&form), "{stderr}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pool_of_ipc_backends_fails_over_when_one_dies() {
    let dir = tempfile::tempdir().unwrap();
    let sockets = [dir.path().join("a.sock"), dir.path().join("b.sock")];
    let mut backends: Vec<ListeningProcess> = sockets
        .iter()
        .map(|s| ListeningProcess::spawn("mock backend", MOCK_BIN, &Transport::Ipc.mock_args(s)))
        .collect();
    let pool =
        format!("pool:{},{}", Transport::Ipc.uri(&sockets[0]), Transport::Ipc.uri(&sockets[1]));
    let middleware = serve(&pool);
    let mut client = client(&middleware).await;
    wait_health(&connect(middleware.at.parse().unwrap()).await, "", ServingStatus::Serving).await;
    for step in 0..12u64 {
        if step == 6 {
            backends[0].kill();
        }
        let sent = observation(step as u8);
        let reply = act_stateless(&mut client, sent.clone(), step)
            .await
            .unwrap_or_else(|s| panic!("step {step}: {s}"));
        assert_eq!(reply.actions.unwrap().values, expected_actions(&decode(&sent)), "step {step}");
    }
}
