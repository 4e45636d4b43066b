//! Scale-out on loopback: two middleware replicas (real processes, stateless mode) in front
//! of a pool of two mock backends (real processes). Episodes are spread over the replicas
//! with client-supplied step indices; one replica is SIGKILLed mid-run and, later, one
//! backend. Every episode finishes on the surviving replica, every step has guidance on
//! exactly its scheduled strategies, and every action chunk is the one the mock computes for
//! the core's guided frame: no step lost, repeated out of schedule or guided wrongly.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use ata_tests::*;
use tonic::Code;

const EPISODES: u64 = 6;
const STEPS: u64 = 24;
/// Completed steps (all episodes) after which replica A is killed, then backend 1.
const KILL_REPLICA_AT: u64 = EPISODES * STEPS / 3;
const KILL_BACKEND_AT: u64 = EPISODES * STEPS * 2 / 3;

/// Episode `e`'s schedule: Freq 3..5, layer, i_act spread over the run.
fn schedule(e: u64) -> (u64, u32, u64) {
    (3 + e % 3, 2 + e as u32, 5 + 3 * e)
}

fn request(e: u64, step: u64) -> pb::ActRequest {
    let (freq, layer, action_step) = schedule(e);
    pb::ActRequest {
        episode_id: String::new(),
        step: Some(step),
        observation: Some(observation((e * 37 + step) as u8)),
        overrides: Some(pb::GuidanceOverrides {
            attention_freq: Some(freq.to_string()),
            layer: Some(layer),
            action_step: Some(action_step as i64),
            cameras: Some(pb::CameraList { names: vec!["agentview".into()] }),
            ..Default::default()
        }),
    }
}

/// What one episode saw.
struct EpisodeLog {
    replies: Vec<pb::ActResponse>,
    /// Replica index that answered each step.
    served_by: Vec<usize>,
    /// Client-visible errors (each followed by a retry on the other replica).
    errors: Vec<(u64, Code)>,
}

/// Runs episode `e` from replica `e % 2`; on a transport-level failure, moves to the other
/// replica and repeats the same step (its index is the client's, so any replica can serve it).
async fn run_episode(e: u64, clients: [Client; 2], done: Arc<AtomicU64>) -> EpisodeLog {
    let mut current = (e % 2) as usize;
    let mut log = EpisodeLog { replies: Vec::new(), served_by: Vec::new(), errors: Vec::new() };
    for step in 0..STEPS {
        let mut attempts = 0;
        loop {
            let mut client = clients[current].clone();
            match client.act(request(e, step)).await {
                Ok(r) => {
                    log.replies.push(r.into_inner());
                    log.served_by.push(current);
                    break;
                }
                Err(s)
                    if matches!(s.code(), Code::Unavailable | Code::Unknown | Code::Cancelled) =>
                {
                    log.errors.push((step, s.code()));
                    attempts += 1;
                    assert!(attempts < 200, "episode {e} step {step}: no replica answers: {s}");
                    current = 1 - current;
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                Err(s) => panic!("episode {e} step {step}: {s}"),
            }
        }
        done.fetch_add(1, Ordering::SeqCst);
        // Some pacing, so that the kills land while every episode is mid-run.
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    log
}

/// Waits until `n` steps are done; an error if every episode stopped first (they panicked)
/// or after a minute, instead of hanging.
async fn wait_until(
    done: &AtomicU64,
    n: u64,
    tasks: &[tokio::task::JoinHandle<EpisodeLog>],
) -> Result<(), String> {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
    while done.load(Ordering::SeqCst) < n {
        if tasks.iter().all(|t| t.is_finished()) {
            return Err(format!(
                "the episodes ended before step {n} of the run (see their panics)"
            ));
        }
        if tokio::time::Instant::now() > deadline {
            return Err(format!("only {} steps done in 60 s", done.load(Ordering::SeqCst)));
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    Ok(())
}

async fn client(addr: SocketAddr) -> Client {
    let channel = connect(addr).await;
    wait_health(&channel, "", tonic_health::pb::health_check_response::ServingStatus::Serving)
        .await;
    AtaServiceClient::new(channel)
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn episodes_survive_a_replica_and_a_backend_dying() {
    let mock_bin = env!("CARGO_BIN_EXE_ata-test-mock-backend");
    let serve_bin = env!("CARGO_BIN_EXE_ata-test-serve");
    let backend_addrs: Vec<SocketAddr> =
        (0..2).map(|_| format!("127.0.0.1:{}", free_port()).parse().unwrap()).collect();
    let mut backends: Vec<ListeningProcess> = backend_addrs
        .iter()
        .map(|a| ListeningProcess::spawn("backend", mock_bin, &["--listen".into(), a.to_string()]))
        .collect();

    // Replica A reads the pool from its TOML file (`backends = [...]`), replica B from the
    // flag (`--backend pool:...`); both stateless (no episodes opened), no default guidance.
    let dir = tempfile::tempdir().unwrap();
    let toml = dir.path().join("replica-a.toml");
    std::fs::write(
        &toml,
        format!(
            "health_interval_ms = 100\nmetrics_listen = \"off\"\nbackends = [\"grpc://{}\", \
             \"grpc://{}\"]\n[guidance]\npreset = \"none\"\n[pool]\nbalance = \"round_robin\"\n",
            backend_addrs[0], backend_addrs[1]
        ),
    )
    .unwrap();
    let replica_addrs: Vec<SocketAddr> =
        (0..2).map(|_| format!("127.0.0.1:{}", free_port()).parse().unwrap()).collect();
    let metrics_b: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
    let mut replica_a = ListeningProcess::spawn(
        "replica A",
        serve_bin,
        &[
            "--config".into(),
            toml.display().to_string(),
            "--listen".into(),
            replica_addrs[0].to_string(),
        ],
    );
    let mut replica_b = ListeningProcess::spawn(
        "replica B",
        serve_bin,
        &[
            "--listen".into(),
            replica_addrs[1].to_string(),
            "--metrics-listen".into(),
            metrics_b.to_string(),
            "--preset".into(),
            "none".into(),
            "--backend".into(),
            format!("pool:grpc://{},grpc://{}", backend_addrs[0], backend_addrs[1]),
        ],
    );
    let clients = [client(replica_addrs[0]).await, client(replica_addrs[1]).await];

    let done = Arc::new(AtomicU64::new(0));
    let tasks: Vec<_> = (0..EPISODES)
        .map(|e| tokio::spawn(run_episode(e, clients.clone(), Arc::clone(&done))))
        .collect();
    let replica_b_status = |b: &mut ListeningProcess| format!("replica B: {:?}", b.try_wait());
    if let Err(e) = wait_until(&done, KILL_REPLICA_AT, &tasks).await {
        panic!("{e}; {}", replica_b_status(&mut replica_b));
    }
    replica_a.kill();
    if let Err(e) = wait_until(&done, KILL_BACKEND_AT, &tasks).await {
        panic!("{e}; {}", replica_b_status(&mut replica_b));
    }
    backends[0].kill();
    let mut logs = Vec::new();
    for t in tasks {
        match t.await {
            Ok(log) => logs.push(log),
            Err(e) => panic!("{e}; {}", replica_b_status(&mut replica_b)),
        }
    }

    // Every step of every episode: the right step index, guidance on exactly the scheduled
    // strategies, each applied, and the mock's actions for the core's guided frame.
    let mock = mock();
    let cone = default_cone();
    for (e, log) in logs.iter().enumerate() {
        let e = e as u64;
        let (freq, layer, action_step) = schedule(e);
        assert_eq!(log.replies.len() as u64, STEPS, "episode {e} did not finish");
        for (step, reply) in log.replies.iter().enumerate() {
            let step = step as u64;
            let report = reply.guidance.as_ref().unwrap();
            let (attention, action) = (step.is_multiple_of(freq), step == action_step);
            assert_eq!(report.step, step, "episode {e}");
            assert_eq!(report.attention_scheduled, attention, "episode {e} step {step}");
            assert_eq!(report.action_scheduled, action, "episode {e} step {step}");
            assert_eq!(
                report.strategies.len(),
                usize::from(attention) + usize::from(action),
                "episode {e} step {step}: {:?}",
                report.strategies
            );
            for s in &report.strategies {
                assert_eq!(
                    s.outcome,
                    pb::Outcome::Applied as i32,
                    "episode {e} step {step}: {s:?}"
                );
            }
            if attention {
                assert_eq!(report.layer, layer);
            }
            let obs = decode(request(e, step).observation.as_ref().unwrap());
            let guided =
                expected_frame(&mock, &obs, "agentview", attention, action.then_some(&cone));
            let expected = expected_actions(&with_frame(&obs, "agentview", guided));
            assert_eq!(
                reply.actions.as_ref().unwrap().values,
                expected,
                "episode {e} step {step}: actions differ from the guided frame's"
            );
        }
        // After the kill, only replica B answers.
        let last = *log.served_by.last().unwrap();
        assert_eq!(last, 1, "episode {e} ended on the killed replica");
    }
    // Episodes that started on A moved to B (each after at least one failed call); the
    // backend's death never reached a client: the pool failed over inside replica B.
    for (e, log) in logs.iter().enumerate() {
        if e % 2 == 0 {
            assert!(!log.errors.is_empty(), "episode {e} never saw replica A die");
            assert!(log.served_by.contains(&0) && log.served_by.contains(&1), "episode {e}");
            let first_on_b = log.served_by.iter().position(|&r| r == 1).unwrap();
            assert!(log.served_by[first_on_b..].iter().all(|&r| r == 1), "episode {e} went back");
        } else {
            assert!(log.errors.is_empty(), "episode {e} on replica B saw errors: {:?}", log.errors);
            assert!(log.served_by.iter().all(|&r| r == 1));
        }
    }
    // Replica B still serves with one backend left, and its per-endpoint metrics say which.
    let channel = connect(replica_addrs[1]).await;
    assert_eq!(
        health(&channel, "").await,
        Some(tonic_health::pb::health_check_response::ServingStatus::Serving)
    );
    let metrics = http_get(metrics_b, "/metrics").await;
    let sample = |name: &str, backend: SocketAddr| -> f64 {
        let key = format!("{name}{{endpoint=\"http://{backend}\"}} ");
        let line = metrics.lines().find(|l| l.starts_with(&key));
        line.unwrap_or_else(|| panic!("no {key} in\n{metrics}"))[key.len()..].parse().unwrap()
    };
    assert_eq!(sample("ata_backend_endpoint_up", backend_addrs[0]), 0.0);
    assert_eq!(sample("ata_backend_endpoint_up", backend_addrs[1]), 1.0);
    assert!(sample("ata_backend_endpoint_ejections_total", backend_addrs[0]) >= 1.0);
    assert!(sample("ata_backend_endpoint_calls_total", backend_addrs[1]) > 0.0);
}
