//! Assembling and running the servers: middleware, metrics, the standalone mock backend.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use ata_backend_core::{Backend, BackendError};
use ata_backend_grpc::listen::{Acceptor, ListenLimits};
use ata_backend_grpc::{
    DecodeLimits, GrpcBackend, GrpcBackendOptions, serve_backend, server_builder,
};
use ata_backend_mock::{MockBackend, MockConfig};
use ata_proto::v1::ata_service_server::AtaServiceServer;
use tokio::net::TcpListener;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tonic_health::ServingStatus;

use crate::app::{App, HEALTH_SERVICES};
use crate::auth::BearerAuth;
use crate::config::{BackendSpec, Config, LogFormat, ServeArgs};
use crate::cpu_latency::{CPU_LATENCY_DEVICE, CpuWakeupLatency};
use crate::metrics::Metrics;
use crate::pipeline::Pipeline;
use crate::shutdown::{shutdown_signal, until_true};
use crate::transport::decode::Decoder;
use crate::transport::grpc::AtaServiceImpl;
use crate::transport::ipc::start_ipc;
use crate::transport::live_view_http::start_live_view;
use crate::transport::metrics_http::serve_metrics;
use crate::transport::openpi::start_openpi;

/// The `grpc.health.v1` service name that reports SERVING as long as the process serves
/// (liveness probes); `""` and `ata.v1.AtaService` follow the backend (readiness probes).
pub const LIVENESS_SERVICE: &str = "liveness";

/// A running middleware. Dropping it does not stop it: call [`RunningServer::stop`].
pub struct RunningServer {
    /// The gRPC address it listens on.
    pub addr: SocketAddr,
    /// The `/metrics` address, when enabled.
    pub metrics_addr: Option<SocketAddr>,
    /// The openpi websocket address, when enabled (`openpi.listen`).
    pub openpi_addr: Option<SocketAddr>,
    /// The live view address, when enabled (`view_listen`).
    pub view_addr: Option<SocketAddr>,
    /// The controller IPC socket, when enabled (`ipc_listen`).
    pub ipc_path: Option<std::path::PathBuf>,
    shutdown: watch::Sender<bool>,
    task: JoinHandle<anyhow::Result<()>>,
}

impl RunningServer {
    /// Starts a graceful shutdown: stop accepting, report NOT_SERVING, end episode streams
    /// after their step in flight, finish in-flight calls (at most `shutdown_grace_s`).
    pub fn shutdown(&self) {
        self.shutdown.send_replace(true);
    }

    /// Waits until the server has stopped.
    pub async fn wait(self) -> anyhow::Result<()> {
        self.task.await.context("server task panicked")?
    }

    /// [`RunningServer::shutdown`], then [`RunningServer::wait`].
    pub async fn stop(self) -> anyhow::Result<()> {
        self.shutdown();
        self.wait().await
    }
}

/// The backend `config.backend` names. Must run inside a tokio runtime.
pub fn backend_from_config(config: &Config) -> anyhow::Result<Arc<dyn Backend>> {
    backend_from_spec(config, config.backend_spec()?)
}

/// A pool over `members`: each remote member without retries of its own (the pool fails
/// over to the next endpoint instead, then runs `pool.retries` extra rounds); `dns://`
/// members are re-resolved at every health check.
fn pool_from_config(
    config: &Config,
    members: Vec<BackendSpec>,
) -> anyhow::Result<Arc<ata_backend_pool::BackendPool>> {
    let single_retry = Arc::new(Config { backend_retries: 0, ..config.clone() });
    let mut endpoints = Vec::with_capacity(members.len());
    let mut discoveries = Vec::new();
    for member in members {
        match member {
            BackendSpec::Dns { host, port, tls } => {
                let scheme = if tls { "https" } else { "http" };
                let config = Arc::clone(&single_retry);
                let domain = host.clone();
                let connect: ata_backend_pool::Connect = Arc::new(move |addr| {
                    let mut options = grpc_options(&config)
                        .map_err(|e| BackendError::Internal(format!("{e:#}")))?;
                    if tls {
                        // The certificate names the Service, not the pod's address.
                        let mut t = options.tls.unwrap_or_default();
                        t.domain = Some(domain.clone());
                        options.tls = Some(t);
                    }
                    Ok(Arc::new(GrpcBackend::connect_lazy(&format!("{scheme}://{addr}"), options)?)
                        as Arc<dyn Backend>)
                });
                let resolver = Arc::new(ata_backend_pool::DnsResolver::new(host, port));
                discoveries.push(ata_backend_pool::Discovery { resolver, connect });
            }
            other => {
                let name = match &other {
                    BackendSpec::Grpc(uri) | BackendSpec::Ipc(uri) => uri.clone(),
                    other => format!("{other:?}").to_lowercase(),
                };
                endpoints.push((name, backend_from_spec(&single_retry, other)?));
            }
        }
    }
    let timeout = Duration::from_millis(config.backend_timeout_ms);
    let options = ata_backend_pool::PoolOptions {
        balance: ata_backend_pool::Balance::parse(&config.pool.balance)
            .map_err(|e| anyhow::anyhow!("pool.balance: {e}"))?,
        eject_after: config.pool.eject_after,
        retries: config.pool.retries,
        // Name resolution plus probes stay below the health check's own deadline, so one
        // hung endpoint or resolver cannot fail it.
        probe_timeout: (timeout / 3).max(Duration::from_millis(1)),
        ..ata_backend_pool::PoolOptions::default()
    };
    tracing::info!(
        endpoints = endpoints.len(),
        discoveries = discoveries.len(),
        balance = ?options.balance,
        "backend pool"
    );
    Ok(Arc::new(ata_backend_pool::BackendPool::with_discovery(endpoints, discoveries, options)?))
}

/// Extra Prometheus collectors for `/metrics`.
type Collectors = Vec<Box<dyn prometheus::core::Collector>>;

/// [`backend_from_config`], plus the per-endpoint metrics when it is a pool.
fn backend_and_collectors(config: &Config) -> anyhow::Result<(Arc<dyn Backend>, Collectors)> {
    let members = match config.backend_spec()? {
        BackendSpec::Pool(members) => members,
        dns @ BackendSpec::Dns { .. } => vec![dns],
        other => return Ok((backend_from_spec(config, other)?, Vec::new())),
    };
    let pool = pool_from_config(config, members)?;
    let collector = ata_backend_pool::PoolCollector::new(Arc::clone(&pool))?;
    Ok((pool, vec![Box::new(collector)]))
}

/// The gRPC client settings of `config`.
fn grpc_options(config: &Config) -> anyhow::Result<GrpcBackendOptions> {
    Ok(GrpcBackendOptions {
        timeout: Duration::from_millis(config.backend_timeout_ms),
        retries: config.backend_retries,
        max_message_bytes: config.max_message_bytes,
        tls: backend_tls(config)?,
        ..GrpcBackendOptions::default()
    })
}

fn backend_from_spec(config: &Config, spec: BackendSpec) -> anyhow::Result<Arc<dyn Backend>> {
    Ok(match spec {
        BackendSpec::Pool(members) => pool_from_config(config, members)?,
        dns @ BackendSpec::Dns { .. } => pool_from_config(config, vec![dns])?,
        BackendSpec::Mock => {
            let mock = MockConfig {
                predict_latency: Duration::from_micros(config.mock.predict_latency_us),
                attention_latency: Duration::from_micros(config.mock.attention_latency_us),
                ..MockConfig::default()
            };
            Arc::new(MockBackend::new(mock))
        }
        BackendSpec::Grpc(uri) => Arc::new(GrpcBackend::connect_lazy(&uri, grpc_options(config)?)?),
        BackendSpec::Ipc(uri) => {
            Arc::new(ata_backend_ipc::IpcBackend::connect_lazy(&uri, grpc_options(config)?)?)
        }
        BackendSpec::Onnx(path) => {
            let o = &config.onnx;
            let options = ata_backend_onnx::OnnxOptions {
                library_path: o.library.clone(),
                workers: o.workers,
                queue_depth: o.queue_depth,
                intra_threads: o.intra_threads,
                spinning: o.spinning,
                warm_up: o.warm_up,
                timeout: Duration::from_millis(config.backend_timeout_ms),
            };
            // Loading blocks for a moment (reads and warms up the model); it happens once, at
            // start-up, before any call is served.
            let backend = ata_backend_onnx::OnnxBackend::load(&path, &options)
                .with_context(|| format!("backend onnx:{}", path.display()))?;
            Arc::new(backend)
        }
    })
}

/// Binds `config.listen` (port 0 picks a free one) and starts serving with `backend`.
pub async fn start(config: Config, backend: Arc<dyn Backend>) -> anyhow::Result<RunningServer> {
    start_with_collectors(config, backend, Vec::new(), Startup::Lenient).await
}

/// What starting does when the backend answers but the configured guidance does not fit it.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Startup {
    /// Serve NOT_SERVING and answer FAILED_PRECONDITION until the backend changes (embedding).
    Lenient,
    /// Refuse to start, naming the setting (`ata serve`).
    Strict,
}

/// [`start`], with extra collectors on `/metrics` (a backend pool's per-endpoint metrics).
async fn start_with_collectors(
    config: Config,
    backend: Arc<dyn Backend>,
    collectors: Collectors,
    startup: Startup,
) -> anyhow::Result<RunningServer> {
    config.validate()?;
    let auth = match config.auth_token()? {
        Some(token) => BearerAuth::new(&token),
        None => BearerAuth::off(),
    };
    let tls = server_tls(&config)?;
    if !config.listen.ip().is_loopback() && (!auth.is_on() || tls.is_none()) {
        tracing::warn!(
            listen = %config.listen,
            auth = auth.is_on(),
            tls = tls.is_some(),
            "listening on a non-loopback address without both a bearer token \
             (auth_token_file) and TLS (tls_cert/tls_key): anyone on the network can reach \
             the robot's policy"
        );
    }
    let listener = ata_backend_grpc::net::bind(config.listen)
        .with_context(|| format!("binding listen address {}", config.listen))?;
    let addr = listener.local_addr()?;
    let metrics = Arc::new(Metrics::new()?);
    for c in collectors {
        metrics.register(c).context("registering backend metrics")?;
    }
    let metrics_listener = match config.metrics_addr()? {
        Some(a) => Some(
            TcpListener::bind(a).await.with_context(|| format!("binding metrics address {a}"))?,
        ),
        None => None,
    };
    let metrics_addr = match &metrics_listener {
        Some(l) => Some(l.local_addr()?),
        None => None,
    };
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    for name in HEALTH_SERVICES {
        health_reporter.set_service_status(name, ServingStatus::NotServing).await;
    }
    // Liveness: SERVING while the process serves, whatever the backend does (a liveness
    // probe must not restart the middleware because the policy server is down).
    health_reporter.set_service_status(LIVENESS_SERVICE, ServingStatus::Serving).await;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let limits = DecodeLimits { max_pixels: config.max_pixels, max_cameras: config.max_cameras };
    let max_in_flight = config.max_in_flight;
    let view = config.view_addr()?.map(|_| Arc::new(crate::live_view::LiveView::new()));
    let decoder = Decoder::new(limits);
    let pipeline = Pipeline::new(backend, Arc::clone(&metrics)).with_live_view(view);
    let grace = Duration::from_secs(config.shutdown_grace_s);
    let max_message = config.max_message_bytes;
    let app = Arc::new(App::new(
        config,
        pipeline,
        Arc::clone(&metrics),
        health_reporter,
        shutdown_rx.clone(),
    ));
    if !app.refresh_backend().await {
        if let (Startup::Strict, Some(misfit)) = (startup, app.guidance_misfit()) {
            anyhow::bail!(
                "{misfit}. Set the guidance for this backend (--preset, --layer, \
                 --attention-freq, --guide-cameras, or the [guidance] section; --preset none \
                 turns guidance off) and start again"
            );
        }
        tracing::warn!(
            "the backend is not ready (no answer yet, or the guidance does not fit it); \
             serving NOT_SERVING until it is"
        );
    }
    tokio::spawn(Arc::clone(&app).background());
    if let Some(l) = metrics_listener {
        tokio::spawn(serve_metrics(l, Arc::clone(&metrics), auth.clone(), shutdown_rx.clone()));
    }
    let openpi_addr = start_openpi(&app, &decoder, shutdown_rx.clone()).await?;
    let view_addr = start_live_view(&app, auth.clone(), shutdown_rx.clone()).await?;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ata_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(ata_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let handler = AtaServiceImpl::new(Arc::clone(&app), decoder, max_in_flight);
    let ipc_path =
        start_ipc(app.config.ipc_path()?, handler.clone(), max_message, shutdown_rx.clone())?;
    let service = AtaServiceServer::new(handler)
        .max_decoding_message_size(max_message)
        .max_encoding_message_size(max_message);
    use tonic::service::interceptor::InterceptedService;
    let mut builder = server_builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls).context("TLS configuration")?;
    }
    // Health stays open (probes carry no token); everything else needs the token when set.
    let router = builder
        .add_service(health_service)
        .add_service(InterceptedService::new(reflection_v1, auth.counted(&metrics, "reflection")))
        .add_service(InterceptedService::new(
            reflection_v1alpha,
            auth.counted(&metrics, "reflection"),
        ))
        .add_service(InterceptedService::new(service, auth.counted(&metrics, "AtaService")));
    let rx = shutdown_rx.clone();
    let task = tokio::spawn(async move {
        let serve = router.serve_with_incoming_shutdown(
            Acceptor::new(listener, "grpc", ListenLimits::GRPC).into_stream(),
            until_true(rx.clone()),
        );
        tokio::pin!(serve);
        tokio::select! {
            r = &mut serve => r.context("gRPC server failed")?,
            _ = async { until_true(rx).await; tokio::time::sleep(grace).await } => {
                tracing::warn!(grace_s = grace.as_secs(), "shutdown grace period over; dropping calls still in flight");
            }
        }
        tracing::info!("server stopped");
        Ok(())
    });
    let kernels = ata_guidance::KernelPath::current();
    tracing::info!(%addr, metrics = ?metrics_addr, %kernels, "ata middleware listening");
    Ok(RunningServer {
        addr,
        metrics_addr,
        openpi_addr,
        view_addr,
        ipc_path,
        shutdown: shutdown_tx,
        task,
    })
}

fn read_pem(path: &std::path::Path, key: &str) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("{key}: reading {}", path.display()))
}

/// The TLS settings for a remote backend, or `None` when none are configured.
fn backend_tls(config: &Config) -> anyhow::Result<Option<ata_backend_grpc::BackendTls>> {
    let ca = match &config.backend_tls_ca {
        Some(p) => Some(read_pem(p, "backend_tls_ca")?),
        None => None,
    };
    let identity = match (&config.backend_tls_cert, &config.backend_tls_key) {
        (Some(c), Some(k)) => {
            Some((read_pem(c, "backend_tls_cert")?, read_pem(k, "backend_tls_key")?))
        }
        _ => None,
    };
    if ca.is_none() && identity.is_none() {
        return Ok(None);
    }
    Ok(Some(ata_backend_grpc::BackendTls { ca_pem: ca, identity, domain: None }))
}

/// The server TLS settings of `config`, or `None` for plaintext.
fn server_tls(config: &Config) -> anyhow::Result<Option<tonic::transport::ServerTlsConfig>> {
    use tonic::transport::{Certificate, Identity, ServerTlsConfig};
    let (Some(cert), Some(key)) = (&config.tls_cert, &config.tls_key) else { return Ok(None) };
    let identity = Identity::from_pem(read_pem(cert, "tls_cert")?, read_pem(key, "tls_key")?);
    let mut tls = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = &config.tls_client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read_pem(ca, "tls_client_ca")?));
    }
    Ok(Some(tls))
}

/// Sets up tracing: `RUST_LOG` (or `filter`) and text or JSON lines on stderr. A second call
/// is a no-op.
pub fn init_tracing(format: LogFormat, filter: &str) -> anyhow::Result<()> {
    use tracing_subscriber::EnvFilter;
    let filter = match EnvFilter::try_from_default_env() {
        Ok(f) => f,
        Err(_) => EnvFilter::try_new(filter).with_context(|| format!("log filter {filter:?}"))?,
    };
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    // An already installed subscriber (tests, embedding) is kept.
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Text => builder.try_init(),
    };
    Ok(())
}

/// The tokio runtime `ata serve` (and `ata mock-backend`) runs on: multi-threaded, one worker
/// per CPU unless `worker_threads` says otherwise (the benchmark builds its middleware with
/// this too, so it measures what ships). Tokio's default scheduler settings measured best
/// (`event_interval`, `global_queue_interval` and a single worker made no difference or
/// were slower in `benches/middleware.rs` on 2 vCPUs).
pub fn server_runtime(worker_threads: Option<usize>) -> std::io::Result<tokio::runtime::Runtime> {
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    if let Some(n) = worker_threads {
        builder.worker_threads(n.max(1));
    }
    builder.enable_all().build()
}

/// `ata serve`: loads the configuration, serves until SIGINT/SIGTERM, drains, exits. Prints
/// `listening on ADDR` on stdout once the gRPC port is bound (scripts wait for that line).
pub fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config = Config::load(&args)?;
    if args.print_config {
        print!("{}", config.to_toml()?);
        return Ok(());
    }
    init_tracing(config.log_format, &config.log_filter)?;
    let _wakeup_latency = match config.cpu_wakeup_latency_us {
        Some(us) => {
            let held = CpuWakeupLatency::hold(us)?;
            tracing::info!(
                limit_us = us,
                in_force_us = held.in_force_us().ok(),
                "holding the CPUs' wake-up latency ({CPU_LATENCY_DEVICE}) while serving"
            );
            Some(held)
        }
        None => None,
    };
    server_runtime(config.worker_threads)?.block_on(async move {
        let (backend, collectors) = backend_and_collectors(&config)?;
        let server = start_with_collectors(config, backend, collectors, Startup::Strict).await?;
        // A closed stdout (a script that read the first line and went) must not kill the
        // server: write errors are ignored, unlike println!'s panic.
        let say = |line: String| {
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{line}").and_then(|()| out.flush());
        };
        say(format!("listening on {}", server.addr));
        if let Some(a) = server.metrics_addr {
            say(format!("metrics on http://{a}/metrics"));
        }
        if let Some(a) = server.openpi_addr {
            say(format!("openpi websocket on ws://{a}"));
        }
        if let Some(a) = server.view_addr {
            say(format!("live view on http://{a}/"));
        }
        if let Some(p) = &server.ipc_path {
            say(format!("controller ipc on ipc://{}", p.display()));
        }
        shutdown_signal().await;
        tracing::info!("signal received: draining in-flight calls");
        server.stop().await
    })
}

/// `ata mock-backend`: the deterministic mock policy served as `ata.v1.PolicyBackend`.
#[derive(Debug, Clone, clap::Args)]
pub struct MockBackendArgs {
    /// Listen address.
    #[arg(long, env = "ATA_MOCK_LISTEN", default_value = "127.0.0.1:50052")]
    pub listen: SocketAddr,
    /// Added latency of each predict, microseconds.
    #[arg(long, default_value_t = 0)]
    pub predict_latency_us: u64,
    /// Added latency of each attention probe, microseconds.
    #[arg(long, default_value_t = 0)]
    pub attention_latency_us: u64,
    /// Serve without the attention probe (answers UNIMPLEMENTED).
    #[arg(long)]
    pub no_attention: bool,
    /// Serve on this Unix-domain socket instead of `--listen` (for a middleware on the same
    /// host: `ata serve --backend unix:///PATH`). A stale socket file is replaced.
    #[arg(long, env = "ATA_MOCK_UNIX", conflicts_with = "ipc")]
    pub unix: Option<std::path::PathBuf>,
    /// Serve over ata's IPC protocol on this Unix-domain socket instead of gRPC
    /// (`ata serve --backend ipc:///PATH`). A stale socket file is replaced.
    #[arg(long, env = "ATA_MOCK_IPC")]
    pub ipc: Option<std::path::PathBuf>,
    /// Tokio worker threads (default: one per CPU).
    #[arg(long, env = "ATA_MOCK_WORKER_THREADS", value_parser = clap::value_parser!(u16).range(1..))]
    pub worker_threads: Option<u16>,
}

/// Runs the standalone mock backend until SIGINT/SIGTERM. Prints `listening on ADDR` on
/// stdout once bound.
pub fn mock_backend(args: MockBackendArgs) -> anyhow::Result<()> {
    init_tracing(LogFormat::Text, "info")?;
    server_runtime(args.worker_threads.map(usize::from))?.block_on(async move {
        let config = MockConfig {
            predict_latency: Duration::from_micros(args.predict_latency_us),
            attention_latency: Duration::from_micros(args.attention_latency_us),
            supports_attention: !args.no_attention,
            ..MockConfig::default()
        };
        #[cfg(unix)]
        let on_socket = match (&args.unix, &args.ipc) {
            (Some(path), _) => Some(("unix", path)),
            (None, Some(path)) => Some(("ipc", path)),
            (None, None) => None,
        };
        #[cfg(unix)]
        if let Some((scheme, path)) = on_socket {
            let listener = ata_backend_grpc::net::bind_unix(path)
                .with_context(|| format!("--{scheme} {}", path.display()))?;
            println!("listening on {scheme}://{}", path.display());
            use std::io::Write;
            std::io::stdout().flush()?;
            let (mock, limits) = (Arc::new(MockBackend::new(config)), DecodeLimits::default());
            let served = if scheme == "ipc" {
                ata_backend_ipc::serve_backend_ipc(listener, mock, limits, shutdown_signal())
                    .await
                    .map_err(anyhow::Error::from)
            } else {
                ata_backend_grpc::serve_backend_unix(listener, mock, limits, shutdown_signal())
                    .await
                    .map_err(anyhow::Error::from)
            };
            return served.context("mock backend server failed");
        }
        #[cfg(not(unix))]
        if args.unix.is_some() || args.ipc.is_some() {
            anyhow::bail!("--unix/--ipc: Unix-domain sockets need a Unix system");
        }
        let listener = ata_backend_grpc::net::bind(args.listen)
            .with_context(|| format!("binding {}", args.listen))?;
        let addr = listener.local_addr()?;
        println!("listening on {addr}");
        use std::io::Write;
        std::io::stdout().flush()?;
        serve_backend(
            listener,
            Arc::new(MockBackend::new(config)),
            DecodeLimits::default(),
            shutdown_signal(),
        )
        .await
        .context("mock backend server failed")
    })
}
