//! Kill/restart under load, small: the middleware and the backend as real processes, the
//! backend SIGKILLed and restarted 3 times during continuous closed-loop load (the
//! 100-restart run is `scripts/fault-run.sh`). No middleware crash, every call answered OK,
//! UNAVAILABLE or DEADLINE_EXCEEDED within its deadline, episodes resume after each restart.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use ata_loadgen::faultrun::{FaultRunConfig, fault_run};

const MOCK_BIN: &str = env!("CARGO_BIN_EXE_ata-test-mock-backend");
const SERVE_BIN: &str = env!("CARGO_BIN_EXE_ata-test-serve");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn backend_killed_and_restarted_under_load() {
    let backend = vec![MOCK_BIN.to_string(), "--listen".into(), "{addr}".into()];
    let serve: Vec<String> = [
        SERVE_BIN,
        "--backend",
        "grpc://{backend}",
        "--listen",
        "127.0.0.1:0",
        "--metrics-listen",
        "127.0.0.1:0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut cfg = FaultRunConfig::new(backend, serve);
    cfg.restarts = 3;
    cfg.episodes = 4;
    cfg.frame = (224, 224);
    cfg.deadline = Duration::from_millis(1000);
    // Debug builds on a loaded CI machine: a generous slack; the bound is what is tested.
    cfg.slack = Duration::from_millis(500);
    let report = fault_run(cfg).await.unwrap();
    println!("{report}");
    assert!(report.passed, "{report}");
    assert_eq!((report.restarts, report.resumed, report.middleware_crashes), (3, 3, 0));
    assert_eq!((report.other, report.unanswered), (0, 0));
    assert!(report.ok > 0 && report.unavailable + report.deadline_exceeded > 0, "{report}");
    assert_eq!(report.sent, report.ok + report.unavailable + report.deadline_exceeded);
}
