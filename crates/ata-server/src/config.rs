//! Configuration: defaults, then a TOML file, then environment variables and flags.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::{Context, bail};
use ata_guidance::{ActionCone, AttentionFrequency, AttentionMap, preset};
use serde::{Deserialize, Serialize};

pub use crate::backend_spec::BackendSpec;
use crate::settings::{FailMode, Fixed, Overrides};

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// Default guidance (`[guidance]` in the TOML file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuidanceSection {
    /// Preset name, or `none`.
    pub preset: String,
    /// Overrides the preset's frequency: `never`, `once` or n.
    pub attention_freq: Option<String>,
    /// Overrides the preset's layer.
    pub layer: Option<u32>,
    /// Overrides the preset's `i_act` (negative: off).
    pub action_step: Option<i64>,
    /// Guided cameras; empty = the backend's first camera.
    pub cameras: Vec<String>,
    /// Probe failure policy.
    pub fail_mode: FailMode,
    /// Probe budget, milliseconds.
    pub probe_budget_ms: u32,
    /// Cone opening, degrees.
    pub alpha_deg: f64,
    /// Cone length, metres.
    pub z_depth: f64,
    /// Cone axis in the end-effector frame.
    pub tool_axis: [f64; 3],
    /// Blend background RGB.
    pub background: [u8; 3],
    /// Ask backends for per-head attention (averaged by the middleware).
    pub per_head: bool,
    /// The map the attention mask is built from: `raw` (the paper's), `peak[:SIGMA]` (a
    /// Gaussian of SIGMA patches, default 1, on the attention's peak) or
    /// `peaks:K[:SIGMA[:MIN_RATIO]]` (Gaussians on its K highest peaks; later ones only at
    /// MIN_RATIO of the first's value or above).
    #[serde(with = "crate::settings::attention_map_text")]
    pub attention_map: AttentionMap,
    /// Blur ablation: `never`, `first`, `random:P:SEED`.
    pub blur: String,
}

impl Default for GuidanceSection {
    fn default() -> Self {
        Self {
            preset: "openvla-libero-spatial".into(),
            attention_freq: None,
            layer: None,
            action_step: None,
            cameras: Vec::new(),
            fail_mode: FailMode::Open,
            probe_budget_ms: 1000,
            alpha_deg: ActionCone::DEFAULT_ALPHA_DEG,
            z_depth: 0.1,
            tool_axis: [0.0, 0.0, 1.0],
            background: ata_guidance::DEFAULT_BACKGROUND,
            per_head: false,
            attention_map: AttentionMap::Raw,
            blur: "never".into(),
        }
    }
}

/// The built-in mock backend (`[mock]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MockSection {
    /// Added latency of each predict, microseconds.
    pub predict_latency_us: u64,
    /// Added latency of each attention probe, microseconds.
    pub attention_latency_us: u64,
}

/// The embedded ONNX Runtime backend (`[onnx]`); see `crates/ata-backend-onnx` for the model
/// contract.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnnxSection {
    /// `libonnxruntime.so.1.23.2`; unset: `ORT_DYLIB_PATH`, then the onnxruntime wheel of
    /// `$VIRTUAL_ENV` or of a `.venv` above the working directory or the executable.
    pub library: Option<PathBuf>,
    /// Inference threads, each with its own session.
    pub workers: usize,
    /// Calls that may wait for a free inference thread before RESOURCE_EXHAUSTED.
    pub queue_depth: usize,
    /// ONNX Runtime intra-op threads per session (0: cores / workers).
    pub intra_threads: usize,
    /// Let intra-op threads spin between calls.
    pub spinning: bool,
    /// Run the model once at start-up to check its real output shapes.
    pub warm_up: bool,
}

impl Default for OnnxSection {
    fn default() -> Self {
        let o = ata_backend_onnx::OnnxOptions::default();
        Self {
            library: o.library_path,
            workers: o.workers,
            queue_depth: o.queue_depth,
            intra_threads: o.intra_threads,
            spinning: o.spinning,
            warm_up: o.warm_up,
        }
    }
}

/// A pool of backend endpoints (`[pool]`; used with `backends = [...]` or
/// `backend = "pool:URI,URI,..."`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoolSection {
    /// `least_outstanding` (fewest calls in flight, ties round-robin) or `round_robin`.
    pub balance: String,
    /// Failed calls in a row (UNAVAILABLE or deadline) that eject an endpoint until its
    /// health probe answers again.
    pub eject_after: u32,
    /// Extra rounds over all endpoints when every one answered UNAVAILABLE.
    pub retries: u32,
}

impl Default for PoolSection {
    fn default() -> Self {
        let o = ata_backend_pool::PoolOptions::default();
        Self { balance: "least_outstanding".into(), eject_after: o.eject_after, retries: o.retries }
    }
}

/// Most tokio worker threads `worker_threads` accepts.
pub const MAX_WORKER_THREADS: usize = 1024;

/// The whole server configuration. Every field has a working default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// gRPC listen address.
    pub listen: SocketAddr,
    /// Prometheus `/metrics` HTTP listen address; empty or `off` disables it.
    pub metrics_listen: String,
    /// `mock` (built-in), a remote PolicyBackend (`grpc://host:port` / `http://host:port`, or
    /// over TLS `grpc+tls://host:port` / `https://host:port`, or a co-located one on a
    /// Unix-domain socket `unix:///path/to.sock`, or over ata's IPC protocol
    /// `ipc:///path/to.sock`) or an embedded ONNX policy (`onnx:PATH`).
    pub backend: String,
    /// Several endpoints of the same policy used as one pool (client-side load balancing,
    /// ejection, failover; see `[pool]`); when non-empty, `backend` must stay `mock`.
    pub backends: Vec<String>,
    /// Deadline of each backend call, milliseconds.
    pub backend_timeout_ms: u64,
    /// Retries of a backend call answered UNAVAILABLE.
    pub backend_retries: u32,
    /// Most open episodes.
    pub max_episodes: u32,
    /// Idle episodes are closed after this many seconds.
    pub episode_idle_ttl_s: u64,
    /// Largest frame, width × height.
    pub max_pixels: u64,
    /// Largest gRPC message, bytes.
    pub max_message_bytes: usize,
    /// Most camera frames per observation.
    pub max_cameras: usize,
    /// Most `Act` calls (unary or episode-stream steps) in flight at once; beyond it a call
    /// is answered RESOURCE_EXHAUSTED at once, not queued.
    pub max_in_flight: usize,
    /// Tokio worker threads of the server; unset: one per CPU (or `TOKIO_WORKER_THREADS`).
    /// 1 beside a co-located policy server pinned to the same CPU keeps the IPC hop on it.
    pub worker_threads: Option<usize>,
    /// While serving, keep every CPU out of idle states that take longer than this many µs to
    /// leave (Linux PM QoS, `/dev/cpu_dma_latency`; 0: idle CPUs poll instead of halting).
    /// Cuts the wake-ups in each step where idle CPUs are slow to wake (virtual machines);
    /// costs power. Needs write access to the device. Unset: the host's idle states.
    pub cpu_wakeup_latency_us: Option<u32>,
    /// File holding the bearer token every controller call must carry
    /// (`authorization: Bearer <token>`); unset: no auth. Health checks stay open.
    pub auth_token_file: Option<PathBuf>,
    /// PEM certificate chain of the gRPC server; with `tls_key`, serves TLS only.
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle: when set, clients must present a certificate it signed (mTLS).
    pub tls_client_ca: Option<PathBuf>,
    /// PEM CA bundle for a TLS backend (`grpc+tls://` / `https://`); unset: system roots.
    pub backend_tls_ca: Option<PathBuf>,
    /// PEM client certificate for a TLS backend that requires mTLS (with `backend_tls_key`).
    pub backend_tls_cert: Option<PathBuf>,
    /// PEM private key of `backend_tls_cert`.
    pub backend_tls_key: Option<PathBuf>,
    /// How often the backend's health is checked, milliseconds.
    pub health_interval_ms: u64,
    /// Longest wait for in-flight calls at shutdown, seconds.
    pub shutdown_grace_s: u64,
    /// Log format.
    pub log_format: LogFormat,
    /// Log filter (`RUST_LOG` syntax); `RUST_LOG` wins when set.
    pub log_filter: String,
    /// Default guidance.
    pub guidance: GuidanceSection,
    /// Built-in mock backend settings.
    pub mock: MockSection,
    /// Embedded ONNX Runtime backend settings (`backend = "onnx:PATH"`).
    pub onnx: OnnxSection,
    /// Backend pool settings (`backends = [...]` / `backend = "pool:..."`).
    pub pool: PoolSection,
    /// Live view HTTP listen address (`/` page, `/api/episodes` JSON, PNG frames and masks);
    /// `off` or empty disables it (the default: no snapshot is kept then).
    pub view_listen: String,
    /// Controllers on this host: `ata.v1.AtaService` over ata's IPC framing on a Unix socket
    /// at this path (`ipc:///path` or `/path`; `proto/ata/v1/IPC.md`); `off` or empty
    /// disables it (the default). The socket file is made owner-only (0600).
    pub ipc_listen: String,
    /// openpi websocket protocol (`listen`, key preset, camera/state mapping, calibration).
    pub openpi: ata_openpi::OpenpiConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_listen: "127.0.0.1:9464".into(),
            backend: "mock".into(),
            backends: Vec::new(),
            backend_timeout_ms: 5000,
            backend_retries: 3,
            max_episodes: 1024,
            episode_idle_ttl_s: 600,
            max_pixels: 4096 * 4096,
            max_message_bytes: ata_backend_grpc::DEFAULT_MAX_MESSAGE_BYTES,
            max_cameras: ata_proto::convert::DEFAULT_MAX_CAMERAS,
            max_in_flight: 256,
            worker_threads: None,
            cpu_wakeup_latency_us: None,
            auth_token_file: None,
            tls_cert: None,
            tls_key: None,
            tls_client_ca: None,
            backend_tls_ca: None,
            backend_tls_cert: None,
            backend_tls_key: None,
            health_interval_ms: 1000,
            shutdown_grace_s: 30,
            log_format: LogFormat::Text,
            log_filter: "info".into(),
            guidance: GuidanceSection::default(),
            mock: MockSection::default(),
            onnx: OnnxSection::default(),
            pool: PoolSection::default(),
            view_listen: "off".into(),
            ipc_listen: "off".into(),
            openpi: ata_openpi::OpenpiConfig::default(),
        }
    }
}

/// `ata serve`: flags and environment variables override the TOML file, which overrides the
/// defaults.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// TOML configuration file (see `--print-config` for every key and its default).
    #[arg(long, env = "ATA_CONFIG")]
    pub config: Option<PathBuf>,
    /// gRPC listen address; port 0 picks a free port. Once bound, `ata serve` prints
    /// `listening on ADDR` (then `metrics on URL`, `openpi websocket on URL`, `live view on
    /// URL` for those enabled) on stdout, one line each.
    #[arg(long, env = "ATA_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Prometheus /metrics listen address (`off` disables).
    #[arg(long, env = "ATA_METRICS_LISTEN")]
    pub metrics_listen: Option<String>,
    /// Policy backend: `mock`, `grpc://host:port` for a remote ata.v1.PolicyBackend,
    /// `unix:///path/to.sock` for one on this host's Unix-domain socket (gRPC),
    /// `ipc:///path/to.sock` for one speaking ata's IPC protocol there (no HTTP/2: the
    /// lowest-latency remote backend),
    /// `pool:grpc://a:1,grpc://b:2` for several of them (load balancing, failover),
    /// `dns://name:port` for every address a name resolves to, or `onnx:PATH` for an ONNX
    /// policy run in-process.
    #[arg(long, env = "ATA_BACKEND")]
    pub backend: Option<String>,
    /// Default guidance preset (paper configuration) or `none`.
    #[arg(long, env = "ATA_PRESET")]
    pub preset: Option<String>,
    /// Camera(s) that get guidance (comma-separated; default: the backend's first camera).
    #[arg(long = "guide-cameras", env = "ATA_GUIDE_CAMERAS", value_delimiter = ',')]
    pub guide_cameras: Option<Vec<String>>,
    /// Attention-guided frequency: `never`, `once` or n.
    #[arg(long, env = "ATA_ATTENTION_FREQ")]
    pub attention_freq: Option<String>,
    /// Probed decoder layer.
    #[arg(long, env = "ATA_LAYER")]
    pub layer: Option<u32>,
    /// Action-guided step i_act (negative: off).
    #[arg(long, env = "ATA_ACTION_STEP", allow_hyphen_values = true)]
    pub action_step: Option<i64>,
    /// Probe failure policy.
    #[arg(long, env = "ATA_FAIL_MODE", value_enum)]
    pub fail_mode: Option<FailMode>,
    /// Attention probe time budget, milliseconds.
    #[arg(long, env = "ATA_PROBE_BUDGET_MS")]
    pub probe_budget_ms: Option<u32>,
    /// The map the attention mask is built from: `raw`, `peak[:SIGMA]` or
    /// `peaks:K[:SIGMA[:MIN_RATIO]]`.
    #[arg(long, env = "ATA_ATTENTION_MAP")]
    pub attention_map: Option<String>,
    /// Most open episodes.
    #[arg(long, env = "ATA_MAX_EPISODES")]
    pub max_episodes: Option<u32>,
    /// Tokio worker threads (default: one per CPU).
    #[arg(long, env = "ATA_WORKER_THREADS")]
    pub worker_threads: Option<usize>,
    /// Hold idle CPUs' wake-up latency at most this many µs while serving (Linux
    /// /dev/cpu_dma_latency; 0: idle CPUs poll; costs power).
    #[arg(long, env = "ATA_CPU_WAKEUP_LATENCY_US")]
    pub cpu_wakeup_latency_us: Option<u32>,
    /// Idle episode TTL, seconds.
    #[arg(long, env = "ATA_EPISODE_IDLE_TTL_S")]
    pub episode_idle_ttl_s: Option<u64>,
    /// Largest frame, width × height pixels.
    #[arg(long, env = "ATA_MAX_PIXELS")]
    pub max_pixels: Option<u64>,
    /// Most camera frames per observation.
    #[arg(long, env = "ATA_MAX_CAMERAS")]
    pub max_cameras: Option<usize>,
    /// Most Act calls in flight (beyond: RESOURCE_EXHAUSTED).
    #[arg(long, env = "ATA_MAX_IN_FLIGHT")]
    pub max_in_flight: Option<usize>,
    /// File holding the bearer token controllers must send (`authorization: Bearer ...`).
    #[arg(long, env = "ATA_AUTH_TOKEN_FILE")]
    pub auth_token_file: Option<PathBuf>,
    /// PEM certificate chain: serve TLS (needs `--tls-key`).
    #[arg(long, env = "ATA_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long, env = "ATA_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle: require client certificates signed by it (mTLS).
    #[arg(long, env = "ATA_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// PEM CA bundle of a TLS backend (`grpc+tls://host:port`).
    #[arg(long, env = "ATA_BACKEND_TLS_CA")]
    pub backend_tls_ca: Option<PathBuf>,
    /// PEM client certificate for a TLS backend (needs `--backend-tls-key`).
    #[arg(long, env = "ATA_BACKEND_TLS_CERT")]
    pub backend_tls_cert: Option<PathBuf>,
    /// PEM private key of `--backend-tls-cert`.
    #[arg(long, env = "ATA_BACKEND_TLS_KEY")]
    pub backend_tls_key: Option<PathBuf>,
    /// Backend call deadline, milliseconds.
    #[arg(long, env = "ATA_BACKEND_TIMEOUT_MS")]
    pub backend_timeout_ms: Option<u64>,
    /// Retries of a backend call answered UNAVAILABLE.
    #[arg(long, env = "ATA_BACKEND_RETRIES")]
    pub backend_retries: Option<u32>,
    /// Log format.
    #[arg(long, env = "ATA_LOG_FORMAT", value_enum)]
    pub log_format: Option<LogFormat>,
    /// Log filter, e.g. `info,ata_server=debug` (`RUST_LOG` wins when set).
    #[arg(long, env = "ATA_LOG")]
    pub log: Option<String>,
    /// Live view page listen address (`off` disables; loopback recommended). Without a value:
    /// 127.0.0.1:8080.
    #[arg(long, env = "ATA_VIEW_LISTEN", num_args = 0..=1, default_missing_value = "127.0.0.1:8080")]
    pub view_listen: Option<String>,
    /// Also serve openpi's websocket policy protocol on this address (`off` disables). Without
    /// a value: 127.0.0.1:8000 (openpi's port).
    #[arg(long, env = "ATA_OPENPI_LISTEN", num_args = 0..=1, default_missing_value = "127.0.0.1:8000")]
    pub openpi_listen: Option<String>,
    /// Also serve controllers on this host over ata's IPC framing on a Unix socket at this
    /// path (`ipc:///path` or `/path`; `off` disables): the same calls as gRPC, without HTTP/2.
    #[arg(long, env = "ATA_IPC_LISTEN")]
    pub ipc_listen: Option<String>,
    /// openpi observation key preset: `libero`, `droid`, `aloha` or `none`.
    #[arg(long, env = "ATA_OPENPI_PRESET")]
    pub openpi_preset: Option<String>,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl Config {
    /// Defaults, then `args.config` (if any), then the flags / environment in `args`.
    pub fn load(args: &ServeArgs) -> anyhow::Result<Self> {
        let mut c = match &args.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading config file {}", path.display()))?;
                Self::from_toml(&text).with_context(|| format!("in {}", path.display()))?
            }
            None => Self::default(),
        };
        macro_rules! set {
            ($($arg:ident => $($field:ident).+),* $(,)?) => {
                $(if let Some(v) = &args.$arg { c.$($field).+ = v.clone().into(); })*
            };
        }
        set!(listen => listen, metrics_listen => metrics_listen, backend => backend,
            preset => guidance.preset, max_episodes => max_episodes,
            episode_idle_ttl_s => episode_idle_ttl_s, max_pixels => max_pixels,
            backend_timeout_ms => backend_timeout_ms, backend_retries => backend_retries,
            log_format => log_format, log => log_filter, fail_mode => guidance.fail_mode,
            probe_budget_ms => guidance.probe_budget_ms, guide_cameras => guidance.cameras,
            max_cameras => max_cameras, max_in_flight => max_in_flight,
            auth_token_file => auth_token_file, tls_cert => tls_cert, tls_key => tls_key,
            tls_client_ca => tls_client_ca, backend_tls_ca => backend_tls_ca,
            backend_tls_cert => backend_tls_cert, backend_tls_key => backend_tls_key,
            worker_threads => worker_threads, cpu_wakeup_latency_us => cpu_wakeup_latency_us);
        set!(view_listen => view_listen, openpi_listen => openpi.listen,
            openpi_preset => openpi.preset, ipc_listen => ipc_listen);
        if args.backend.is_some() {
            // A backend named by flag / ATA_BACKEND replaces the file's pool.
            c.backends.clear();
        }
        if args.attention_freq.is_some() {
            c.guidance.attention_freq = args.attention_freq.clone();
        }
        if args.layer.is_some() {
            c.guidance.layer = args.layer;
        }
        if args.action_step.is_some() {
            c.guidance.action_step = args.action_step;
        }
        if let Some(text) = &args.attention_map {
            c.guidance.attention_map = AttentionMap::parse(text)
                .map_err(|e| anyhow::anyhow!("--attention-map: {}", e.reason))?;
        }
        c.validate()?;
        Ok(c)
    }

    /// Parses a TOML document (unknown keys are errors).
    pub fn from_toml(text: &str) -> anyhow::Result<Self> {
        Ok(toml::from_str(text)?)
    }

    /// The resolved configuration as TOML.
    pub fn to_toml(&self) -> anyhow::Result<String> {
        Ok(toml::to_string_pretty(self)?)
    }

    /// Checks everything that does not need the backend's description.
    pub fn validate(&self) -> anyhow::Result<()> {
        let g = &self.guidance;
        if g.preset != "none" {
            preset(&g.preset).map_err(|e| anyhow::anyhow!("guidance.{e}"))?;
        }
        if let Some(f) = &g.attention_freq {
            AttentionFrequency::parse(f).map_err(|e| anyhow::anyhow!("guidance.{e}"))?;
        }
        ActionCone::new(g.tool_axis, g.z_depth, g.alpha_deg)
            .map_err(|e| anyhow::anyhow!("guidance.{e}"))?;
        if g.probe_budget_ms == 0 {
            bail!("guidance.probe_budget_ms: must be > 0");
        }
        if self.max_episodes == 0 {
            bail!("max_episodes: must be > 0");
        }
        if let Some(n) = self.worker_threads
            && !(1..=MAX_WORKER_THREADS).contains(&n)
        {
            bail!("worker_threads: must be 1..={MAX_WORKER_THREADS}, got {n}");
        }
        if let Some(us) = self.cpu_wakeup_latency_us {
            crate::cpu_latency::check_limit(us)?;
        }
        if self.max_pixels == 0 {
            bail!("max_pixels: must be > 0");
        }
        if self.max_cameras == 0 || self.max_cameras > ata_proto::codec::MAX_WIRE_ENTRIES {
            bail!(
                "max_cameras: must be 1..={} (the wire limit), got {}",
                ata_proto::codec::MAX_WIRE_ENTRIES,
                self.max_cameras
            );
        }
        if self.max_in_flight == 0 {
            bail!("max_in_flight: must be > 0");
        }
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) => bail!("tls_key: required with tls_cert"),
            (None, Some(_)) => bail!("tls_cert: required with tls_key"),
            _ => {}
        }
        match (&self.backend_tls_cert, &self.backend_tls_key) {
            (Some(_), None) => bail!("backend_tls_key: required with backend_tls_cert"),
            (None, Some(_)) => bail!("backend_tls_cert: required with backend_tls_key"),
            _ => {}
        }
        if self.tls_client_ca.is_some() && self.tls_cert.is_none() {
            bail!("tls_client_ca: needs tls_cert and tls_key (mTLS runs over TLS)");
        }
        if self.backend_timeout_ms == 0 {
            bail!("backend_timeout_ms: must be > 0");
        }
        self.backend_spec()?;
        ata_backend_pool::Balance::parse(&self.pool.balance)
            .map_err(|e| anyhow::anyhow!("pool.balance: {e}"))?;
        if self.pool.eject_after == 0 {
            bail!("pool.eject_after: must be >= 1");
        }
        self.metrics_addr()?;
        self.view_addr()?;
        self.openpi_addr()?;
        self.ipc_path()?;
        ata_openpi::Mapper::new(&self.openpi).map_err(anyhow::Error::msg)?;
        Ok(())
    }

    /// The live view address, or `None` when disabled.
    pub fn view_addr(&self) -> anyhow::Result<Option<SocketAddr>> {
        optional_addr("view_listen", &self.view_listen)
    }

    /// The controller IPC socket's path, or `None` when disabled.
    pub fn ipc_path(&self) -> anyhow::Result<Option<PathBuf>> {
        let text = self.ipc_listen.trim();
        if matches!(text, "" | "off" | "none") {
            return Ok(None);
        }
        let path = text.strip_prefix("ipc://").unwrap_or(text);
        if !path.starts_with('/') {
            bail!(
                "ipc_listen: must be `off`, `ipc:///absolute/path` or `/absolute/path`, got {text:?}"
            );
        }
        Ok(Some(PathBuf::from(path)))
    }

    /// The openpi websocket address, or `None` when disabled.
    pub fn openpi_addr(&self) -> anyhow::Result<Option<SocketAddr>> {
        optional_addr("openpi.listen", &self.openpi.listen)
    }

    /// The backend `backend` / `backends` name: a pool when `backends` is non-empty.
    pub fn backend_spec(&self) -> anyhow::Result<BackendSpec> {
        if self.backends.is_empty() {
            return BackendSpec::parse(&self.backend);
        }
        if self.backend.trim() != "mock" {
            bail!(
                "backends: set either `backend` or `backends`, not both (backend = {:?})",
                self.backend
            );
        }
        BackendSpec::pool(self.backends.iter().map(String::as_str), "backends")
    }

    /// The metrics address, or `None` when disabled.
    pub fn metrics_addr(&self) -> anyhow::Result<Option<SocketAddr>> {
        match self.metrics_listen.trim() {
            "" | "off" | "none" => Ok(None),
            a => Ok(Some(a.parse().with_context(|| format!("metrics_listen: bad address {a:?}"))?)),
        }
    }

    /// The bearer token from `auth_token_file` (surrounding whitespace trimmed), or `None`
    /// when auth is off. Errors never contain the token.
    pub fn auth_token(&self) -> anyhow::Result<Option<String>> {
        let Some(path) = &self.auth_token_file else { return Ok(None) };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("auth_token_file: reading {}", path.display()))?;
        let token = text.trim();
        if token.is_empty() {
            bail!("auth_token_file: {} is empty", path.display());
        }
        if !token.bytes().all(|b| b.is_ascii_graphic()) {
            bail!(
                "auth_token_file: {} must hold one token of visible ASCII characters",
                path.display()
            );
        }
        Ok(Some(token.to_string()))
    }

    /// Server-only guidance settings.
    pub fn fixed(&self) -> Fixed {
        Fixed {
            tool_axis: self.guidance.tool_axis,
            background: self.guidance.background,
            per_head: self.guidance.per_head,
            attention_map: self.guidance.attention_map,
        }
    }

    /// The `[guidance]` section as overrides of the baseline.
    pub fn overrides(&self) -> Overrides {
        let g = &self.guidance;
        Overrides {
            preset: Some(g.preset.clone()),
            attention_freq: g.attention_freq.clone(),
            layer: g.layer,
            action_step: g.action_step,
            cameras: (!g.cameras.is_empty()).then(|| g.cameras.clone()),
            fail_mode: Some(g.fail_mode),
            probe_budget_ms: Some(g.probe_budget_ms),
            alpha_deg: Some(g.alpha_deg),
            z_depth: Some(g.z_depth),
            blur: Some(g.blur.clone()),
            // The server's background is a fixed setting (`Fixed::background`).
            background: None,
        }
    }
}

/// `host:port`, or `None` for empty / `off` / `none`; errors name `key`.
fn optional_addr(key: &str, text: &str) -> anyhow::Result<Option<SocketAddr>> {
    match text.trim() {
        "" | "off" | "none" => Ok(None),
        a => Ok(Some(
            a.parse().with_context(|| format!("{key}: bad address {a:?} (want host:port)"))?,
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_then_flags() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ata.toml");
        std::fs::write(
            &path,
            "listen = \"127.0.0.1:6000\"\nmax_episodes = 3\n[guidance]\npreset = \"hybridvla-rlbench\"\ncameras = [\"wrist\"]\n",
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(path),
            max_episodes: Some(9),
            action_step: Some(-1),
            ..Default::default()
        };
        let c = Config::load(&args).unwrap();
        assert_eq!(c.listen.port(), 6000);
        assert_eq!(c.max_episodes, 9);
        assert_eq!(c.guidance.preset, "hybridvla-rlbench");
        assert_eq!(c.guidance.cameras, vec!["wrist"]);
        assert_eq!(c.guidance.action_step, Some(-1));
        let round = Config::from_toml(&c.to_toml().unwrap()).unwrap();
        assert_eq!(round, c);
    }

    #[test]
    fn worker_threads_from_file_and_flag() {
        assert_eq!(Config::default().worker_threads, None);
        let c = Config::from_toml("worker_threads = 2\n").unwrap();
        assert_eq!(c.worker_threads, Some(2));
        assert_eq!(Config::from_toml(&c.to_toml().unwrap()).unwrap(), c);
        let args = ServeArgs { worker_threads: Some(1), ..Default::default() };
        assert_eq!(Config::load(&args).unwrap().worker_threads, Some(1));
        for n in [0, 5000] {
            let args = ServeArgs { worker_threads: Some(n), ..Default::default() };
            let e = Config::load(&args).unwrap_err();
            assert!(format!("{e:#}").contains("worker_threads: must be 1..=1024"), "{e:#}");
        }
    }

    #[test]
    fn cpu_wakeup_latency_from_file_and_flag() {
        assert_eq!(Config::default().cpu_wakeup_latency_us, None);
        let c = Config::from_toml("cpu_wakeup_latency_us = 0\n").unwrap();
        assert_eq!(c.cpu_wakeup_latency_us, Some(0));
        assert_eq!(Config::from_toml(&c.to_toml().unwrap()).unwrap(), c);
        let args = ServeArgs { cpu_wakeup_latency_us: Some(20), ..Default::default() };
        assert_eq!(Config::load(&args).unwrap().cpu_wakeup_latency_us, Some(20));
        let args = ServeArgs { cpu_wakeup_latency_us: Some(2_000_000), ..Default::default() };
        let e = Config::load(&args).unwrap_err();
        assert_eq!(format!("{e:#}"), "cpu_wakeup_latency_us: must be <= 1000000, got 2000000");
    }

    #[test]
    fn attention_map_from_file_and_flag() {
        let c = Config::from_toml("[guidance]\nattention_map = \"peak:2\"\n").unwrap();
        assert_eq!(
            c.guidance.attention_map,
            AttentionMap::Peaks { count: 1, sigma: 2.0, min_ratio: 0.0 }
        );
        assert_eq!(Config::from_toml(&c.to_toml().unwrap()).unwrap(), c);
        let bad = Config::from_toml("[guidance]\nattention_map = \"gauss\"\n").unwrap_err();
        assert!(format!("{bad:#}").contains("attention_map"), "{bad:#}");
        let args = ServeArgs { attention_map: Some("peak".into()), ..Default::default() };
        let c = Config::load(&args).unwrap();
        assert_eq!(
            c.fixed().attention_map,
            AttentionMap::Peaks { count: 1, sigma: 1.0, min_ratio: 0.0 }
        );
        let args = ServeArgs { attention_map: Some("peak:-1".into()), ..Default::default() };
        let e = Config::load(&args).unwrap_err().to_string();
        assert!(e.starts_with("--attention-map:") && e.contains("> 0"), "{e}");
    }

    #[test]
    fn auth_token_is_read_from_its_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        assert_eq!(Config::default().auth_token().unwrap(), None);
        let c = Config { auth_token_file: Some(path.clone()), ..Config::default() };
        assert!(c.auth_token().unwrap_err().to_string().contains("auth_token_file"));
        std::fs::write(&path, "  \n").unwrap();
        assert!(c.auth_token().unwrap_err().to_string().contains("empty"));
        std::fs::write(&path, "two words\n").unwrap();
        let e = c.auth_token().unwrap_err().to_string();
        assert!(!e.contains("two words"), "{e}");
        std::fs::write(&path, "s3cret\n").unwrap();
        assert_eq!(c.auth_token().unwrap().as_deref(), Some("s3cret"));
    }

    #[test]
    fn backend_pools_from_the_flag_or_the_list() {
        let spec = BackendSpec::parse("pool:grpc://a:1, grpc+tls://b:2").unwrap();
        assert_eq!(
            spec,
            BackendSpec::Pool(vec![
                BackendSpec::Grpc("http://a:1".into()),
                BackendSpec::Grpc("https://b:2".into())
            ])
        );
        let c = Config::from_toml(
            "backends = [\"grpc://a:1\", \"grpc://b:2\"]\n[pool]\nbalance = \"round_robin\"\n",
        )
        .unwrap();
        c.validate().unwrap();
        assert!(matches!(c.backend_spec().unwrap(), BackendSpec::Pool(m) if m.len() == 2));
        let both = Config { backend: "grpc://c:3".into(), ..c.clone() };
        assert!(both.validate().unwrap_err().to_string().contains("not both"));
        assert_eq!(
            BackendSpec::parse("dns+tls://ata-policy.ns.svc:50052").unwrap(),
            BackendSpec::Dns { host: "ata-policy.ns.svc".into(), port: 50052, tls: true }
        );
        assert!(matches!(
            BackendSpec::parse("pool:dns://p:1,grpc://q:2").unwrap(),
            BackendSpec::Pool(m) if matches!(m[0], BackendSpec::Dns { .. })
        ));
        for (bad, needle) in [
            ("dns://p", "expected dns://host:port"),
            ("dns://:1", "expected dns://host:port"),
            ("dns://p:x", "expected dns://host:port"),
            ("pool:", "member 0 is empty"),
            ("pool:grpc://a:1,,grpc://b:2", "member 1 is empty"),
            ("pool:grpc://a:1,grpc://a:1", "listed twice"),
            ("pool:onnx:m.onnx", "no `onnx:`"),
            ("pool:tcp://a:1", "pool member 0"),
        ] {
            let e = BackendSpec::parse(bad).unwrap_err().to_string();
            assert!(e.contains(needle) && e.starts_with("backend"), "{bad}: {e}");
        }
        let mut c = Config { backends: vec!["grpc://a:1".into()], ..Config::default() };
        c.pool.balance = "random".into();
        assert!(c.validate().unwrap_err().to_string().contains("pool.balance"));
        c.pool.balance = "least_outstanding".into();
        c.pool.eject_after = 0;
        assert!(c.validate().unwrap_err().to_string().contains("pool.eject_after"));
    }

    #[test]
    fn bad_config_is_an_error() {
        assert!(Config::from_toml("nope = 1").is_err());
        let mut c = Config::default();
        c.guidance.preset = "bogus".into();
        assert!(c.validate().unwrap_err().to_string().contains("guidance.preset"));
        c = Config { backend: "tcp://x".into(), ..Config::default() };
        assert!(c.validate().is_err());
        c = Config { tls_cert: Some("c.pem".into()), ..Config::default() };
        assert!(c.validate().unwrap_err().to_string().contains("tls_key"));
        c = Config { max_cameras: 0, ..Config::default() };
        assert!(c.validate().is_err());
        c = Config { ipc_listen: "ata.sock".into(), ..Config::default() };
        assert!(c.validate().unwrap_err().to_string().starts_with("ipc_listen: must be"));
        c = Config { ipc_listen: "ipc:///run/ata.sock".into(), ..Config::default() };
        assert_eq!(c.ipc_path().unwrap(), Some("/run/ata.sock".into()));
        assert_eq!(Config::default().ipc_path().unwrap(), None);
        assert!(Config::default().validate().is_ok());
    }
}
