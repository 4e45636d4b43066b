//! The load generator against an in-process middleware with the mock backend.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::sync::Arc;
use std::time::Duration;

use ata_backend_mock::MockBackend;
use ata_loadgen::{
    Args, Encoding, LoadConfig, MetricsUrl, ServerMemory, parse_loopback_target, parse_metrics_url,
};
use ata_server::{Config, RunningServer};
use clap::Parser;

async fn server() -> RunningServer {
    let mut c = Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        metrics_listen: "127.0.0.1:0".into(),
        health_interval_ms: 50,
        ..Config::default()
    };
    c.guidance.preset = "none".into();
    ata_server::start(c, Arc::new(MockBackend::new(Default::default()))).await.unwrap()
}

fn config(server: &RunningServer, seconds: f64) -> LoadConfig {
    let mut cfg = LoadConfig::new(server.addr, Duration::from_secs_f64(seconds));
    cfg.episodes = 4;
    cfg.guided_fraction = 0.5;
    cfg.episode_steps = 7;
    cfg.metrics = server.metrics_addr.map(|addr| MetricsUrl { addr, path: "/metrics".into() });
    cfg
}

fn check_consistent(r: &ata_loadgen::Report) {
    assert!(r.act_ok > 0, "{r}");
    assert_eq!(r.act_errors, 0, "{r}");
    assert_eq!(r.act_calls, r.act_ok + r.act_errors);
    assert_eq!(r.code_count("act", "OK"), r.act_ok);
    let all_act: u64 = r.codes.get("act").map(|m| m.values().sum()).unwrap_or(0);
    assert_eq!(all_act, r.act_calls, "{r}");
    assert_eq!(r.latency.count, r.act_calls);
    assert_eq!(r.guided_steps + r.unguided_steps, r.act_ok);
    assert_eq!(r.guided_slots, 2);
    // Guided episodes: attention scheduled and applied on every step; unguided: nothing.
    assert!(r.guided_steps > 0 && r.unguided_steps > 0, "{r}");
    assert_eq!(r.attention_scheduled_steps, r.guided_steps, "{r}");
    assert_eq!(r.attention_applied_steps, r.guided_steps, "{r}");
    assert_eq!(r.unguided_with_guidance, 0, "{r}");
    assert!(r.sample_errors.is_empty(), "{r}");
    assert!(r.warnings.is_empty(), "{r}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_episodes() {
    let s = server().await;
    let r = ata_loadgen::run(config(&s, 1.5), std::future::pending()).await.unwrap();
    check_consistent(&r);
    assert_eq!(r.stopped_by, "duration");
    // The calls in flight at the stop were drained, not abandoned.
    assert_eq!(r.act_cancelled, 0, "{r}");
    assert_eq!(r.guided_episodes + r.unguided_episodes, r.episodes_started);
    assert!(r.guided_episodes >= 2 && r.unguided_episodes >= 2, "{r}");
    // Every started episode was ended, none failed.
    assert_eq!(r.episodes_ended, r.episodes_started, "{r}");
    assert_eq!(r.code_count("start_episode", "OK"), r.episodes_started);
    assert_eq!(r.code_count("end_episode", "OK"), r.episodes_ended);
    // The server exports its resident set size (process metrics).
    assert!(matches!(r.server_memory_start, ServerMemory::Bytes { .. }), "{r}");
    assert!(matches!(r.server_memory_end, ServerMemory::Bytes { .. }), "{r}");
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["act_ok"].as_u64(), Some(r.act_ok));
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_loop_max_requests_stateless_png() {
    let s = server().await;
    let mut cfg = config(&s, 30.0);
    cfg.rate = Some(400.0);
    cfg.max_requests = Some(60);
    cfg.stateless = true;
    cfg.encoding = Encoding::Png;
    cfg.deadline = Some(Duration::from_secs(5));
    let r = ata_loadgen::run(cfg, std::future::pending()).await.unwrap();
    check_consistent(&r);
    assert_eq!(r.stopped_by, "max_requests", "{r}");
    assert_eq!(r.act_calls, 60, "{r}");
    assert_eq!(r.episodes_started, 0);
    assert!(!r.codes.contains_key("start_episode"));
    s.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn interrupt_stops_early_and_reports() {
    let s = server().await;
    let mut cfg = config(&s, 600.0);
    cfg.metrics = None;
    let r = ata_loadgen::run(cfg, tokio::time::sleep(Duration::from_millis(700))).await.unwrap();
    assert_eq!(r.stopped_by, "interrupted");
    check_consistent(&r);
    assert_eq!(r.episodes_ended, r.episodes_started, "{r}");
    assert_eq!(r.server_memory_end, ServerMemory::Skipped);
    s.stop().await.unwrap();
}

#[test]
fn non_loopback_targets_are_refused() {
    for bad in [
        "10.0.0.1:50051",
        "192.168.1.2:1",
        "[2001:db8::1]:50051",
        "example.com:50051",
        "0.0.0.0:50051",
        "http://8.8.8.8:80",
    ] {
        let e = parse_loopback_target(bad).unwrap_err().to_string();
        assert!(e.contains("--target"), "{bad}: {e}");
        assert!(e.contains("loopback"), "{bad}: {e}");
    }
    for good in
        ["127.0.0.1:50051", "127.1.2.3:9", "[::1]:50051", "localhost:50051", "http://127.0.0.1:1/"]
    {
        assert!(parse_loopback_target(good).unwrap().ip().is_loopback(), "{good}");
    }
    assert!(parse_metrics_url("http://10.1.1.1:9464/metrics").is_err());
    assert_eq!(parse_metrics_url("http://127.0.0.1:9464/metrics").unwrap().path, "/metrics");

    let args = Args::parse_from(["ata-loadgen", "--target", "10.0.0.1:50051", "--duration", "1"]);
    let e = LoadConfig::from_args(&args).unwrap_err().to_string();
    assert!(e.contains("not a loopback address"), "{e}");
    let args = Args::parse_from([
        "ata-loadgen",
        "--duration",
        "1",
        "--metrics-url",
        "http://172.16.0.1:9464/metrics",
    ]);
    assert!(LoadConfig::from_args(&args).is_err());
}

#[tokio::test]
async fn run_refuses_a_non_loopback_target() {
    let cfg = LoadConfig::new("192.0.2.1:50051".parse().unwrap(), Duration::from_secs(1));
    let e = ata_loadgen::run(cfg, std::future::pending()).await.unwrap_err().to_string();
    assert!(e.contains("not a loopback address"), "{e}");
}

#[test]
fn bounds_are_enforced() {
    let parse = |extra: &[&str]| {
        let mut v = vec!["ata-loadgen"];
        v.extend_from_slice(extra);
        LoadConfig::from_args(&Args::parse_from(v))
    };
    assert!(parse(&["--duration", "1"]).is_ok());
    assert!(parse(&["--duration", "0"]).is_err());
    assert!(parse(&["--duration", "3601"]).is_err());
    assert!(parse(&["--duration", "1", "--episodes", "0"]).is_err());
    assert!(parse(&["--duration", "1", "--guided-fraction", "1.5"]).is_err());
    assert!(parse(&["--duration", "1", "--rate", "0"]).is_err());
    assert!(parse(&["--duration", "1", "--max-requests", "0"]).is_err());
    assert!(parse(&["--duration", "1", "--frame", "224"]).is_err());
    assert_eq!(parse(&["--duration", "1", "--frame", "320x240"]).unwrap().frame, (320, 240));
    assert_eq!(
        ata_loadgen::parse_rss("# HELP x\nprocess_resident_memory_bytes 1.2e+07\n"),
        Some(12_000_000)
    );
    assert_eq!(ata_loadgen::parse_rss("ata_steps_total 3\n"), None);
}
