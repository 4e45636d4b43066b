//! Middleware benchmark, printed in one run (`cargo bench -p ata-server --bench middleware`):
//!
//! 1. Added latency of an unguided step (224×224 raw frame, loopback, p50/p99). The mock
//!    policy is served as `ata.v1.PolicyBackend`; the policy server and the middleware each
//!    run on their own tokio runtime (as separate processes would, built like `ata serve`
//!    builds its own), the client on a current-thread runtime. Baseline: the client calls
//!    `PolicyBackend.Predict` directly. (a) proxy: `AtaService.Act` on a middleware that
//!    forwards to that same server (one more gRPC hop); (b) embedded: `AtaService.Act` on a
//!    middleware running the same mock policy in-process (the deployment of the embedded ONNX
//!    backend); (c) proxy over UDS: the middleware reaches the same policy server on a
//!    Unix-domain socket (`--backend unix:///path`, a co-located policy process), the client
//!    still reaches the middleware over TCP; the direct-over-UDS baseline is printed too.
//!    Added = path − baseline. (d) a bare forwarder (`PolicyBackend` served over a
//!    `GrpcBackend`, no sessions, guidance or metrics) on the middleware's runtime: the cost of
//!    the extra hop by itself, which bounds what any proxy can add from below. (e) proxy over
//!    IPC: the middleware reaches the same policy server over ata's IPC protocol
//!    (`--backend ipc:///path`: the backend messages as frames on a Unix socket, no HTTP/2);
//!    the client still reaches the middleware over gRPC/TCP. (f) proxy over IPC co-located:
//!    (e) with the policy server and the middleware on one-worker runtimes pinned to one CPU,
//!    the client on the other; its own baseline, the same pinned policy server called directly.
//!    Beside it, a middleware embedding the same mock policy on the same pinned runtime: the
//!    difference between the two is what the IPC hop itself costs. (f) runs twice: with the
//!    host's CPU idle states, then with the CPUs' wake-up latency held at 0 µs
//!    (`ata serve --cpu-wakeup-latency-us 0`; skipped without write access to
//!    `/dev/cpu_dma_latency`).
//! 2. Guided-step throughput: 64 concurrent episodes, attention guidance on every step
//!    (probe + mask + blend) plus the action cone on step 0, with the in-process mock policy,
//!    the 64 clients in the same process.
//!
//! Environment: `ATA_BENCH_SAMPLES` (default 3000 per latency series), `ATA_BENCH_SECONDS`
//! (throughput window, default 5), `ATA_BENCH_THREADS` (tokio workers, default 2),
//! `ATA_BENCH_BLOCK` (latency paths take turns in blocks of this many calls, default 100: each
//! path is timed in steady state, as a controller calls one middleware, and every path sees
//! the same drift; 1 interleaves single calls, so each call follows other paths' work),
//! `ATA_BENCH_ONLY` (`components`, `latency`, `colocated` or `throughput`), `ATA_BENCH_VIEW=1`
//! (live view on: each step keeps its snapshot), `ATA_BENCH_CPU_WAKEUP_LATENCY_US` (hold this
//! limit through the whole run, as `--cpu-wakeup-latency-us` does).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention,
    PredictRequest,
};
use ata_backend_grpc::{DecodeLimits, GrpcBackend, GrpcBackendOptions, serve_backend};
use ata_backend_mock::MockBackend;
use ata_proto::v1 as pb;
use ata_server::Config;
use ata_server::cpu_latency::CpuWakeupLatency;
use bytes::Bytes;
use pb::ata_service_client::AtaServiceClient;
use pb::policy_backend_client::PolicyBackendClient;
use tonic::transport::{Channel, Endpoint};

const W: u32 = 224;

// The allocator `ata serve` runs with (crates/ata/src/main.rs): frame-sized buffers are
// recycled instead of page-faulted back from the kernel on every call.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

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

/// A `PolicyBackend.Predict` request for step `step` of a stateless episode.
fn predict_request(data: &Bytes, step: u64) -> pb::PredictRequest {
    pb::PredictRequest {
        observation: Some(observation(data.clone())),
        context: Some(pb::CallContext { episode_id: String::new(), step }),
    }
}

/// An `AtaService.Act` request for step `step` (stateless: the step travels with the call).
fn act_request(data: &Bytes, step: u64) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(observation(data.clone())),
        step: Some(step),
        ..Default::default()
    }
}

/// What the middleware reports of an `Act` call: its backend call and the whole call.
fn reported(r: &pb::ActResponse) -> (Duration, Duration) {
    let t = r.guidance.as_ref().unwrap().timings.unwrap();
    (Duration::from_micros(t.predict_us), Duration::from_micros(t.total_us))
}

/// Both paths use the same tuned client transport as the middleware's own backend client.
async fn channel(addr: std::net::SocketAddr) -> Channel {
    ata_backend_grpc::channel(Endpoint::from_shared(format!("http://{addr}")).unwrap())
}

/// A client channel to the policy server's Unix-domain socket (same HTTP/2 settings).
fn unix_channel(path: &std::path::Path) -> Channel {
    let connector =
        ata_backend_grpc::net::UnixConnector::new(path.to_path_buf(), Duration::from_secs(1));
    ata_backend_grpc::channel_with(Endpoint::from_static("http://localhost"), connector)
}

/// Runs `$call`, adds its wall time to `$series` and gives its value.
macro_rules! timed {
    ($series:expr, $call:expr) => {{
        let t = Instant::now();
        let value = $call;
        $series.push(t.elapsed());
        value
    }};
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
    if std::env::var("ATA_BENCH_VIEW").is_ok_and(|v| v == "1") {
        // The live view on: every step keeps its snapshot (see src/live_view.rs).
        c.view_listen = "127.0.0.1:0".into();
    }
    c
}

struct Series(Vec<Duration>);

impl Series {
    fn p(&self, q: f64) -> Duration {
        let mut v = self.0.clone();
        v.sort();
        percentile(&v, q)
    }
    fn show(&self, name: &str) {
        println!(
            "  {name:<44} p50 {:8.1} us   p99 {:8.1} us",
            micros(self.p(0.5)),
            micros(self.p(0.99))
        );
    }
    fn added(&self, base: &Series, name: &str) {
        println!(
            "  added: {name:<37} p50 {:8.1} us   p99 {:8.1} us   (targets: <= 100 / <= 500)",
            micros(self.p(0.5).saturating_sub(base.p(0.5))),
            micros(self.p(0.99).saturating_sub(base.p(0.99)))
        );
    }
}

/// Serves `backend` as `ata.v1.PolicyBackend` on a loopback TCP port of `rt`; its address.
fn serve_tcp(rt: &tokio::runtime::Runtime, backend: Arc<dyn Backend>) -> std::net::SocketAddr {
    let listener =
        rt.block_on(async { ata_backend_grpc::net::bind("127.0.0.1:0".parse().unwrap()) }).unwrap();
    let addr = listener.local_addr().unwrap();
    rt.spawn(serve_backend(listener, backend, DecodeLimits::default(), std::future::pending()));
    addr
}

/// A server task on a Unix-domain socket and how to stop it.
struct SocketServer<E> {
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), E>>,
}

/// What a server on a [`SocketServer`] waits on to stop.
type StopSignal = std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send>>;

impl<E: std::fmt::Debug + Send + 'static> SocketServer<E> {
    /// Spawns `serve(stop signal)` on `rt`.
    fn spawn<F>(rt: &tokio::runtime::Runtime, serve: impl FnOnce(StopSignal) -> F) -> Self
    where
        F: std::future::Future<Output = Result<(), E>> + Send + 'static,
    {
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = rt.spawn(serve(Box::pin(async {
            let _ = stopped.await;
        })));
        Self { stop, task }
    }

    fn stop(self, rt: &tokio::runtime::Runtime) {
        let _ = self.stop.send(());
        rt.block_on(self.task).unwrap().unwrap();
    }
}

/// Serves `backend` over ata's IPC protocol on `socket`, on `rt`.
fn serve_ipc(
    rt: &tokio::runtime::Runtime,
    backend: Arc<dyn Backend>,
    socket: &std::path::Path,
) -> SocketServer<std::io::Error> {
    let listener = rt.block_on(async { ata_backend_grpc::net::bind_unix(socket) }).unwrap();
    SocketServer::spawn(rt, |stopped| {
        ata_backend_ipc::serve_backend_ipc(listener, backend, DecodeLimits::default(), stopped)
    })
}

/// Unguided-step latency. The policy server and the middleware each run on their own runtime
/// (as separate processes would, built by [`ata_server::server_runtime`] as `ata serve` and
/// `ata mock-backend` build theirs); the client is a current-thread runtime. The policy server
/// listens on TCP and on a Unix-domain socket; the client always reaches the middleware over
/// TCP.
fn latency(samples: usize, threads: usize, block: usize) {
    let backend_rt = ata_server::server_runtime(Some(threads)).unwrap();
    let middleware_rt = ata_server::server_runtime(Some(threads)).unwrap();
    // The policy server, on loopback TCP and on a Unix-domain socket.
    let mock: Arc<dyn Backend> = Arc::new(MockBackend::default());
    let backend_addr = serve_tcp(&backend_rt, Arc::clone(&mock));
    let dir = std::env::temp_dir().join(format!("ata-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket = dir.join("policy.sock");
    let unix_listener =
        backend_rt.block_on(async { ata_backend_grpc::net::bind_unix(&socket) }).unwrap();
    let unix_server = SocketServer::spawn(&backend_rt, |stopped| {
        ata_backend_grpc::serve_backend_unix(unix_listener, mock, DecodeLimits::default(), stopped)
    });
    let unix_target = format!("unix://{}", socket.display());
    // And over ata's IPC protocol.
    let ipc_socket = dir.join("policy.ipc");
    let ipc_server = serve_ipc(&backend_rt, Arc::new(MockBackend::default()), &ipc_socket);
    let ipc_target = format!("ipc://{}", ipc_socket.display());
    let ipc_backend = || {
        ata_backend_ipc::IpcBackend::connect_lazy(&ipc_target, GrpcBackendOptions::default())
            .unwrap()
    };
    // Each caller gets its own client (and connection) to the TCP policy server.
    let tcp_backend = || {
        GrpcBackend::connect_lazy(&format!("http://{backend_addr}"), GrpcBackendOptions::default())
            .unwrap()
    };
    // A bare forwarder on the middleware's runtime: `PolicyBackend` served over a
    // `GrpcBackend` to the same server (decode, forward, encode; no sessions, guidance or
    // metrics): what one more gRPC hop costs by itself.
    let forwarder_addr = middleware_rt.block_on(async {
        let listener = ata_backend_grpc::net::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(serve_backend(
            listener,
            Arc::new(tcp_backend()),
            DecodeLimits::default(),
            std::future::pending(),
        ));
        addr
    });
    // (a) the middleware as a proxy in front of that server (TCP, then UDS); (b) the
    // middleware with the same policy embedded (the in-process backend, as the ONNX backend
    // runs). All unguided.
    let (proxy, proxy_uds, proxy_ipc, embedded) = middleware_rt.block_on(async {
        let proxy = ata_server::start(bench_config(), Arc::new(tcp_backend())).await.unwrap();
        let remote_uds =
            GrpcBackend::connect_lazy(&unix_target, GrpcBackendOptions::default()).unwrap();
        let proxy_uds = ata_server::start(bench_config(), Arc::new(remote_uds)).await.unwrap();
        let proxy_ipc = ata_server::start(bench_config(), Arc::new(ipc_backend())).await.unwrap();
        let embedded =
            ata_server::start(bench_config(), Arc::new(MockBackend::default())).await.unwrap();
        (proxy, proxy_uds, proxy_ipc, embedded)
    });
    let client_rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let s = client_rt.block_on(async {
        let mut direct = PolicyBackendClient::new(channel(backend_addr).await);
        let mut direct_uds = PolicyBackendClient::new(unix_channel(&socket));
        let mut forwarded = PolicyBackendClient::new(channel(forwarder_addr).await);
        let mut proxy_client = AtaServiceClient::new(channel(proxy.addr).await);
        let mut proxy_uds_client = AtaServiceClient::new(channel(proxy_uds.addr).await);
        let mut embedded_client = AtaServiceClient::new(channel(embedded.addr).await);
        let mut proxy_ipc_client = AtaServiceClient::new(channel(proxy_ipc.addr).await);
        let direct_ipc = ipc_backend();
        let data = frame(1);
        // The proxy's own client (GrpcBackend), called from this thread: separates what the
        // client library costs from what running inside the server costs.
        let via_client = tcp_backend();
        let domain_obs = ata_proto::convert::observation_from_proto(
            observation(data.clone()),
            &DecodeLimits::default(),
        )
        .unwrap();
        let context = |step: u64| ata_backend_core::CallContext { episode_id: String::new(), step };
        let predict = |step: u64| predict_request(&data, step);
        let act = |step: u64| act_request(&data, step);
        // Warm up, then interleave the paths so drift and neighbours hit all alike.
        for i in 0..300 {
            direct.predict(predict(i)).await.unwrap();
            direct_uds.predict(predict(i)).await.unwrap();
            forwarded.predict(predict(i)).await.unwrap();
            proxy_client.act(act(i)).await.unwrap();
            proxy_uds_client.act(act(i)).await.unwrap();
            embedded_client.act(act(i)).await.unwrap();
            proxy_ipc_client.act(act(i)).await.unwrap();
            let ctx = context(i);
            direct_ipc
                .predict(PredictRequest { observation: &domain_obs, context: &ctx })
                .await
                .unwrap();
            via_client
                .predict(PredictRequest { observation: &domain_obs, context: &ctx })
                .await
                .unwrap();
        }
        // The middleware's own backend round trip, as it reports it.
        let inner = |r: &pb::ActResponse| reported(r).0;
        let mut s: [Vec<Duration>; 13] = Default::default();
        // Paths take turns in blocks of `block` calls (1: strictly interleaved).
        let rounds = samples.div_ceil(block);
        for round in 0..rounds {
            for path in 0..10 {
                for j in 0..block {
                    let i = (round * block + j) as u64;
                    let ctx = context(i);
                    let request = PredictRequest { observation: &domain_obs, context: &ctx };
                    match path {
                        0 => drop(timed!(s[0], direct.info(pb::InfoRequest {}).await.unwrap())),
                        1 => drop(timed!(s[1], direct.predict(predict(i)).await.unwrap())),
                        2 => {
                            let r = timed!(s[2], proxy_client.act(act(i)).await.unwrap());
                            let r = r.into_inner();
                            s[5].push(inner(&r));
                            assert!(r.guidance.unwrap().strategies.is_empty());
                        }
                        3 => drop(timed!(s[3], embedded_client.act(act(i)).await.unwrap())),
                        4 => drop(timed!(s[4], direct_uds.predict(predict(i)).await.unwrap())),
                        5 => {
                            let r = timed!(s[6], proxy_uds_client.act(act(i)).await.unwrap());
                            s[7].push(inner(r.get_ref()));
                        }
                        6 => drop(timed!(s[8], via_client.predict(request).await.unwrap())),
                        7 => drop(timed!(s[9], forwarded.predict(predict(i)).await.unwrap())),
                        8 => {
                            let r = timed!(s[10], proxy_ipc_client.act(act(i)).await.unwrap());
                            s[11].push(inner(r.get_ref()));
                        }
                        _ => drop(timed!(s[12], direct_ipc.predict(request).await.unwrap())),
                    }
                }
            }
        }
        s.map(Series)
    });
    let [
        info,
        direct,
        through_proxy,
        through_embedded,
        direct_uds,
        inner,
        proxy_uds_s,
        inner_uds,
        via,
        through_forwarder,
        proxy_ipc_s,
        inner_ipc,
        direct_ipc_s,
    ] = s;
    println!(
        "unguided step, 224x224 RAW_RGB8, loopback, {samples} samples each ({threads} worker threads per server):"
    );
    info.show("PolicyBackend.Info, empty (gRPC floor)");
    direct.show("direct: PolicyBackend.Predict");
    through_proxy.show("middleware proxy: Act -> remote Predict");
    through_embedded.show("middleware, policy embedded: Act");
    through_proxy.added(&direct, "proxy (one more gRPC hop)");
    through_embedded.added(&direct, "embedded (same hop count)");
    through_forwarder.show("bare forwarder: Predict -> remote Predict");
    through_forwarder.added(&direct, "bare forwarder (the hop alone)");
    through_proxy.added(&through_forwarder, "proxy vs bare forwarder");
    println!(
        "  co-located policy server on a Unix-domain socket (client -> middleware stays TCP):"
    );
    direct_uds.show("direct over UDS: PolicyBackend.Predict");
    proxy_uds_s.show("middleware proxy over UDS: Act -> Predict");
    inner.show("inside the proxy: its Predict over TCP");
    inner_uds.show("inside the proxy: its Predict over UDS");
    via.show("the proxy's client (GrpcBackend) from the bench thread: Predict over TCP");
    proxy_uds_s.added(&direct, "proxy over UDS (vs direct TCP)");
    proxy_uds_s.added(&direct_uds, "proxy over UDS (vs direct UDS)");
    println!("  co-located policy server over ata IPC (client -> middleware stays gRPC/TCP):");
    proxy_ipc_s.show("middleware proxy over IPC: Act -> Predict");
    inner_ipc.show("inside the proxy: its Predict over IPC");
    direct_ipc_s.show("IpcBackend from the bench thread: Predict");
    proxy_ipc_s.added(&direct, "proxy over IPC (vs direct gRPC)");
    middleware_rt.block_on(async {
        proxy.stop().await.unwrap();
        proxy_uds.stop().await.unwrap();
        proxy_ipc.stop().await.unwrap();
        embedded.stop().await.unwrap();
    });
    unix_server.stop(&backend_rt);
    ipc_server.stop(&backend_rt);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The mock policy, timing each of its own `predict` calls (the policy's compute, as seen
/// inside whichever server runs it).
#[derive(Default)]
struct TimedMock {
    mock: MockBackend,
    predicts: std::sync::Mutex<Vec<Duration>>,
}

impl TimedMock {
    fn series(&self) -> Series {
        Series(self.predicts.lock().unwrap().clone())
    }
}

#[async_trait::async_trait]
impl Backend for TimedMock {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        self.mock.info().await
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        let t = Instant::now();
        let out = self.mock.predict(request).await;
        self.predicts.lock().unwrap().push(t.elapsed());
        out
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        self.mock.attention(request).await
    }
}

/// A one-worker runtime (built as [`ata_server::server_runtime`] builds `ata serve`'s) whose
/// threads run only on `core`.
fn pinned_runtime(core: core_affinity::CoreId) -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .on_thread_start(move || {
            core_affinity::set_for_current(core);
        })
        .enable_all()
        .build()
        .unwrap()
}

/// Unguided-step latency with the middleware and the policy server co-located on one CPU, each
/// on a one-worker runtime pinned there (as `taskset -c 1 ata serve --worker-threads 1`
/// beside a policy server under the same `taskset`, or one compose `cpuset`, would run them),
/// the client on another CPU. The IPC hop between middleware and policy then wakes a thread on
/// the CPU that is about to wait, not an idle one. Baseline: the client calls the same policy
/// server's `PolicyBackend.Predict` over gRPC/TCP. Beside the proxy, a middleware on the same
/// runtime embedding the same policy (no hop). Where the proxy's time goes: the policy's
/// compute (timed inside each server), the proxy's backend call and whole call as it reports
/// them, and the rest (the gRPC legs to the client), against the embedded middleware's.
fn colocated(samples: usize, block: usize, idle: &str) {
    let Some(cores) = core_affinity::get_core_ids().filter(|c| c.len() >= 2) else {
        println!("co-located on one CPU: skipped (needs 2 CPUs)");
        return;
    };
    let (client_core, server_core) = (cores[0], cores[1]);
    let backend_rt = pinned_runtime(server_core);
    let middleware_rt = pinned_runtime(server_core);
    let (served, behind_ipc, embedded_mock) = (
        Arc::new(TimedMock::default()),
        Arc::new(TimedMock::default()),
        Arc::new(TimedMock::default()),
    );
    let backend_addr = serve_tcp(&backend_rt, served.clone());
    let dir = std::env::temp_dir().join(format!("ata-bench-pinned-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket = dir.join("policy.ipc");
    let ipc_server = serve_ipc(&backend_rt, behind_ipc.clone(), &socket);
    let target = format!("ipc://{}", socket.display());
    let (proxy, embedded) = middleware_rt.block_on(async {
        let ipc = ata_backend_ipc::IpcBackend::connect_lazy(&target, Default::default()).unwrap();
        let proxy = ata_server::start(bench_config(), Arc::new(ipc)).await.unwrap();
        (proxy, ata_server::start(bench_config(), embedded_mock.clone()).await.unwrap())
    });
    let (proxy_addr, embedded_addr) = (proxy.addr, embedded.addr);
    let client = std::thread::spawn(move || {
        core_affinity::set_for_current(client_core);
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            let mut direct = PolicyBackendClient::new(channel(backend_addr).await);
            let mut through = AtaServiceClient::new(channel(proxy_addr).await);
            let mut in_process = AtaServiceClient::new(channel(embedded_addr).await);
            let data = frame(1);
            let predict = |step: u64| predict_request(&data, step);
            let act = |step: u64| act_request(&data, step);
            for i in 0..300 {
                direct.predict(predict(i)).await.unwrap();
                through.act(act(i)).await.unwrap();
                in_process.act(act(i)).await.unwrap();
            }
            // direct, proxy, proxy's backend call, proxy outside its call, embedded, embedded
            // outside its call.
            let mut s: [Vec<Duration>; 6] = Default::default();
            for round in 0..samples.div_ceil(block) {
                for j in 0..block {
                    let i = (round * block + j) as u64;
                    drop(timed!(s[0], direct.predict(predict(i)).await.unwrap()));
                }
                for j in 0..block {
                    let i = (round * block + j) as u64;
                    let r = timed!(s[1], through.act(act(i)).await.unwrap());
                    let (call, whole) = reported(r.get_ref());
                    s[2].push(call);
                    s[3].push(s[1].last().unwrap().saturating_sub(whole));
                }
                for j in 0..block {
                    let i = (round * block + j) as u64;
                    let r = timed!(s[4], in_process.act(act(i)).await.unwrap());
                    let (_, whole) = reported(r.get_ref());
                    s[5].push(s[4].last().unwrap().saturating_sub(whole));
                }
            }
            s.map(Series)
        })
    });
    let [direct, through, call, outside, through_embedded, outside_embedded] =
        client.join().unwrap();
    println!(
        "co-located on one CPU (policy server and middleware: one worker each, pinned to CPU {}; client on CPU {}), {idle}:",
        server_core.id, client_core.id
    );
    direct.show("direct: PolicyBackend.Predict");
    through.show("middleware proxy over IPC: Act -> Predict");
    through_embedded.show("middleware, policy embedded: Act");
    through.added(&direct, "proxy over IPC, co-located");
    through_embedded.added(&direct, "embedded, co-located");
    println!("  where the proxy's time goes:");
    served.series().show("policy compute, direct (inside the server)");
    behind_ipc.series().show("policy compute, behind the IPC proxy");
    embedded_mock.series().show("policy compute, embedded");
    call.show("the proxy's backend call (IPC hop + policy)");
    outside.show("outside the proxy's call (gRPC legs)");
    outside_embedded.show("outside the embedded middleware's call");
    middleware_rt.block_on(async {
        proxy.stop().await.unwrap();
        embedded.stop().await.unwrap();
    });
    ipc_server.stop(&backend_rt);
    let _ = std::fs::remove_dir_all(&dir);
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
    let stage_us = Arc::new([(); 5].map(|()| AtomicU64::new(0)));
    let measuring = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let mut tasks = Vec::new();
    for e in 0..episodes {
        let mut client = AtaServiceClient::new(ch.clone());
        let frames = frames.clone();
        let (done, guided, measuring, stop, stage_us) =
            (done.clone(), guided.clone(), measuring.clone(), stop.clone(), stage_us.clone());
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
                    let t = g.timings.unwrap_or_default();
                    for (slot, v) in stage_us.iter().zip([
                        t.decode_us,
                        t.probe_us,
                        t.mask_us,
                        t.predict_us,
                        t.total_us,
                    ]) {
                        slot.fetch_add(v, Ordering::Relaxed);
                    }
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
    let mean = |i: usize| stage_us[i].load(Ordering::Relaxed) as f64 / n.max(1) as f64;
    println!(
        "  server-side mean per step: decode {:.0} us, probe {:.0} us, mask+blend {:.0} us, predict {:.0} us, total {:.0} us",
        mean(0),
        mean(1),
        mean(2),
        mean(3),
        mean(4)
    );
    server.stop().await.unwrap();
}

/// Single-threaded cost of the pieces of a guided step, to read the totals against.
fn components() {
    use ata_guidance::{AttentionGrid, AttentionMasker, DEFAULT_BACKGROUND, RgbFrame, blend};
    use prost::Message;
    let n = 300;
    let time = |f: &mut dyn FnMut()| {
        f();
        let t = Instant::now();
        for _ in 0..n {
            f();
        }
        micros(t.elapsed()) / f64::from(n)
    };
    let mock = MockBackend::default();
    let values = mock.attention_values("agentview", 1).unwrap();
    let grid = AttentionGrid::from_heads(1, 16, 16, &values).unwrap();
    let mut masker = AttentionMasker::new();
    let mask = masker.mask(&grid, W, W).unwrap().into_mask_or_ones(W, W);
    let data = frame(3);
    let t_mask = time(&mut || {
        std::hint::black_box(masker.mask(&grid, W, W).unwrap());
    });
    let t_blend = time(&mut || {
        let mut f = RgbFrame::new(W, W, data.to_vec()).unwrap();
        blend(&mut f, &mask, DEFAULT_BACKGROUND).unwrap();
        std::hint::black_box(f);
    });
    let t_policy = time(&mut || {
        std::hint::black_box(ata_backend_mock::frame_features(&data));
    });
    let msg = pb::ActRequest {
        observation: Some(observation(data.clone())),
        step: Some(1),
        ..Default::default()
    };
    let encoded = Bytes::from(msg.encode_to_vec());
    let t_encode = time(&mut || {
        std::hint::black_box(msg.encode_to_vec());
    });
    let t_decode = time(&mut || {
        std::hint::black_box(pb::ActRequest::decode(encoded.clone()).unwrap());
    });
    println!(
        "components, one thread, 224x224: attention mask {t_mask:.0} us, blend {t_blend:.0} us, mock policy {t_policy:.0} us, proto encode {t_encode:.0} us, proto decode {t_decode:.0} us"
    );
}

fn main() {
    // `cargo bench` passes `--bench`; `cargo test --benches` passes nothing we need.
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let threads = env_or("ATA_BENCH_THREADS", 2usize);
    let samples = env_or("ATA_BENCH_SAMPLES", 3000usize);
    let seconds = env_or("ATA_BENCH_SECONDS", 5.0f64);
    // The throughput series runs the middleware (and its clients) on the runtime `ata serve`
    // builds.
    let rt = ata_server::server_runtime(Some(threads)).unwrap();
    println!(
        "ata middleware benchmark ({threads} tokio worker threads, {} CPUs visible)",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    let held = std::env::var("ATA_BENCH_CPU_WAKEUP_LATENCY_US").ok().map(|us| {
        let held = CpuWakeupLatency::hold(us.parse().unwrap()).unwrap();
        println!("CPUs' wake-up latency held at {} µs through the run", held.limit_us());
        held
    });
    let only = std::env::var("ATA_BENCH_ONLY").unwrap_or_default();
    if only.is_empty() || only == "components" {
        components();
    }
    let block = env_or("ATA_BENCH_BLOCK", 100usize).max(1);
    if only.is_empty() || only == "latency" {
        latency(samples, threads, block);
    }
    if only.is_empty() || only == "colocated" {
        let held_at = |us: u32| format!("with the CPUs' wake-up latency held at {us} µs");
        match &held {
            Some(held) => colocated(samples, block, &held_at(held.limit_us())),
            None => {
                colocated(samples, block, "with the host's CPU idle states");
                match CpuWakeupLatency::hold(0) {
                    Ok(_held) => colocated(samples, block, &held_at(0)),
                    Err(e) => println!("co-located, wake-up latency held: skipped ({e})"),
                }
            }
        }
    }
    rt.block_on(async {
        if only.is_empty() || only == "throughput" {
            throughput(64, Duration::from_secs_f64(seconds)).await;
        }
    });
}
