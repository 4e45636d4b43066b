//! Middleware benchmark, printed in one run (`cargo bench -p ata-server --bench middleware`):
//!
//! 1. Added latency of an unguided step: a 224×224 raw frame sent (a) straight to the mock
//!    policy served as `ata.v1.PolicyBackend` on loopback, and (b) through the middleware
//!    (`Act`, preset `none`) to that same backend. Added = (b) − (a), p50 and p99.
//! 2. Guided-step throughput: 64 concurrent episodes, attention guidance on every step
//!    (probe + mask + blend) plus the action cone on step 0, with the in-process mock policy.
//!
//! Environment: `ATA_BENCH_SAMPLES` (default 3000 per latency series), `ATA_BENCH_SECONDS`
//! (throughput window, default 5), `ATA_BENCH_THREADS` (tokio workers, default 2).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ata_backend_core::Backend;
use ata_backend_grpc::{DecodeLimits, GrpcBackend, GrpcBackendOptions, serve_backend};
use ata_backend_mock::MockBackend;
use ata_proto::v1 as pb;
use ata_server::Config;
use bytes::Bytes;
use pb::ata_service_client::AtaServiceClient;
use pb::policy_backend_client::PolicyBackendClient;
use tonic::transport::{Channel, Endpoint};

const W: u32 = 224;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn frame(seed: u8) -> Bytes {
    let mut v = Vec::with_capacity((W * W * 3) as usize);
    for r in 0..W {
        for c in 0..W {
            v.extend_from_slice(&[(r + c) as u8 ^ seed, (r * 3) as u8, (c * 5) as u8]);
        }
    }
    Bytes::from(v)
}

fn observation(data: Bytes) -> pb::Observation {
    pb::Observation {
        cameras: vec![pb::CameraFrame {
            name: "agentview".into(),
            image: Some(pb::Image {
                encoding: pb::ImageEncoding::RawRgb8 as i32,
                width: W,
                height: W,
                data,
            }),
            params: Some(pb::CameraParams {
                intrinsics: Some(pb::Intrinsics { fx: 200.0, fy: 200.0, cx: 112.0, cy: 112.0 }),
                camera_to_world: vec![
                    1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0,
                    1.0,
                ],
                image_transform: 0,
            }),
        }],
        instruction: "pick up the red block".into(),
        state: Some(pb::RobotState {
            eef: Some(pb::EefPose {
                position: Some(pb::Vec3 { x: 0.05, y: 0.02, z: 0.3 }),
                orientation: Some(pb::eef_pose::Orientation::AxisAngle(pb::Vec3 {
                    x: 0.0,
                    y: std::f64::consts::FRAC_PI_2,
                    z: 0.0,
                })),
            }),
            gripper: vec![0.04, -0.04],
            ..Default::default()
        }),
    }
}

async fn channel(addr: std::net::SocketAddr) -> Channel {
    Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .tcp_nodelay(true)
        .initial_stream_window_size(ata_backend_grpc::HTTP2_WINDOW)
        .initial_connection_window_size(ata_backend_grpc::HTTP2_WINDOW * 2)
        .connect()
        .await
        .unwrap()
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn micros(d: Duration) -> f64 {
    d.as_secs_f64() * 1e6
}

fn bench_config() -> Config {
    let mut c = Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        metrics_listen: "off".into(),
        max_episodes: 256,
        ..Config::default()
    };
    c.guidance.preset = "none".into();
    c
}

async fn latency(samples: usize) {
    // The policy server, on loopback.
    let mock: Arc<dyn Backend> = Arc::new(MockBackend::default());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let backend_addr = listener.local_addr().unwrap();
    tokio::spawn(serve_backend(listener, mock, DecodeLimits::default(), std::future::pending()));
    // The middleware in front of it (unguided: preset none).
    let mut config = bench_config();
    config.backend = format!("grpc://{backend_addr}");
    let remote = GrpcBackend::connect_lazy(
        &config.backend.replace("grpc://", "http://"),
        GrpcBackendOptions::default(),
    )
    .unwrap();
    let server = ata_server::start(config, Arc::new(remote)).await.unwrap();

    let mut direct = PolicyBackendClient::new(channel(backend_addr).await);
    let mut through = AtaServiceClient::new(channel(server.addr).await);
    let data = frame(1);
    let predict = |step: u64| pb::PredictRequest {
        observation: Some(observation(data.clone())),
        context: Some(pb::CallContext { episode_id: String::new(), step }),
    };
    let act = |step: u64| pb::ActRequest {
        observation: Some(observation(data.clone())),
        step: Some(step),
        ..Default::default()
    };
    // Warm up both paths, then interleave them so drift and neighbours hit both alike.
    for i in 0..200 {
        direct.predict(predict(i)).await.unwrap();
        through.act(act(i)).await.unwrap();
    }
    let mut d_direct = Vec::with_capacity(samples);
    let mut d_through = Vec::with_capacity(samples);
    for i in 0..samples as u64 {
        let t = Instant::now();
        direct.predict(predict(i)).await.unwrap();
        d_direct.push(t.elapsed());
        let t = Instant::now();
        let r = through.act(act(i)).await.unwrap().into_inner();
        d_through.push(t.elapsed());
        assert!(r.guidance.unwrap().strategies.is_empty());
    }
    d_direct.sort();
    d_through.sort();
    let (p50d, p99d) = (percentile(&d_direct, 0.50), percentile(&d_direct, 0.99));
    let (p50t, p99t) = (percentile(&d_through, 0.50), percentile(&d_through, 0.99));
    println!("unguided step, 224x224 RAW_RGB8, loopback, {samples} samples each:");
    println!(
        "  direct  PolicyBackend.Predict     p50 {:8.1} us   p99 {:8.1} us",
        micros(p50d),
        micros(p99d)
    );
    println!(
        "  through AtaService.Act (+backend) p50 {:8.1} us   p99 {:8.1} us",
        micros(p50t),
        micros(p99t)
    );
    println!(
        "  added by the middleware           p50 {:8.1} us   p99 {:8.1} us   (targets: <= 100 / <= 500)",
        micros(p50t.saturating_sub(p50d)),
        micros(p99t.saturating_sub(p99d))
    );
    server.stop().await.unwrap();
}

async fn throughput(episodes: usize, window: Duration) {
    let mut config = bench_config();
    config.guidance.attention_freq = Some("1".into());
    config.guidance.action_step = Some(0);
    config.guidance.layer = Some(20);
    let server = ata_server::start(config, Arc::new(MockBackend::default())).await.unwrap();
    let ch = channel(server.addr).await;
    let frames: Vec<Bytes> = (0..8).map(frame).collect();
    let done = Arc::new(AtomicU64::new(0));
    let guided = Arc::new(AtomicU64::new(0));
    let measuring = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for e in 0..episodes {
        let mut client = AtaServiceClient::new(ch.clone());
        let frames = frames.clone();
        let (done, guided, measuring, stop) =
            (done.clone(), guided.clone(), measuring.clone(), stop.clone());
        tasks.push(tokio::spawn(async move {
            let id = client
                .start_episode(pb::StartEpisodeRequest::default())
                .await
                .unwrap()
                .into_inner()
                .episode_id;
            let mut i = 0usize;
            while !stop.load(Ordering::Relaxed) {
                let r = pb::ActRequest {
                    episode_id: id.clone(),
                    observation: Some(observation(frames[(e + i) % frames.len()].clone())),
                    ..Default::default()
                };
                let reply = client.act(r).await.unwrap().into_inner();
                if measuring.load(Ordering::Relaxed) {
                    done.fetch_add(1, Ordering::Relaxed);
                    let g = reply.guidance.unwrap();
                    if g.strategies.iter().any(|s| s.outcome == pb::Outcome::Applied as i32) {
                        guided.fetch_add(1, Ordering::Relaxed);
                    }
                }
                i += 1;
            }
            client.end_episode(pb::EndEpisodeRequest { episode_id: id }).await.unwrap();
        }));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    measuring.store(true, Ordering::Relaxed);
    let t = Instant::now();
    tokio::time::sleep(window).await;
    measuring.store(false, Ordering::Relaxed);
    let elapsed = t.elapsed();
    stop.store(true, Ordering::Relaxed);
    for t in tasks {
        t.await.unwrap();
    }
    let n = done.load(Ordering::Relaxed);
    let g = guided.load(Ordering::Relaxed);
    println!(
        "guided steps, {episodes} concurrent episodes, attention every step (probe+mask+blend), in-process mock policy, client in the same process:"
    );
    println!(
        "  {n} steps ({g} guided) in {:.2} s = {:.0} guided frames/s   (target: >= 3000 on 2 cores)",
        elapsed.as_secs_f64(),
        g as f64 / elapsed.as_secs_f64()
    );
    server.stop().await.unwrap();
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` passes nothing we need.
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let threads = env_or("ATA_BENCH_THREADS", 2usize);
    let samples = env_or("ATA_BENCH_SAMPLES", 3000usize);
    let seconds = env_or("ATA_BENCH_SECONDS", 5.0f64);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(threads)
        .enable_all()
        .build()
        .unwrap();
    println!(
        "ata middleware benchmark ({threads} tokio worker threads, {} CPUs visible)",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    rt.block_on(async {
        latency(samples).await;
        throughput(64, Duration::from_secs_f64(seconds)).await;
    });
}
