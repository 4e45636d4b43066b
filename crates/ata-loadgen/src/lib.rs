//! Load generator for the ata middleware (`AtaService`), loopback targets only.
//!
//! [`Args`] are the command-line options, [`LoadConfig::from_args`] validates them and
//! [`run`] drives the load and returns a [`Report`] (printed with `Display` or as JSON).
//! [`faultrun`] kills and restarts a backend process under that load (`ata-fault-run`).

pub mod faultrun;

use std::collections::BTreeMap;
use std::fmt;
use std::future::Future;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use ata_proto::v1 as pb;
use bytes::Bytes;
use hdrhistogram::Histogram;
use pb::ata_service_client::AtaServiceClient;
use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tonic::transport::{Channel, Endpoint};

/// Longest run accepted, seconds.
pub const MAX_DURATION_S: f64 = 3600.0;
/// Most concurrent episodes accepted.
pub const MAX_EPISODES: usize = 4096;
/// Highest target rate accepted, steps per second.
pub const MAX_RATE: f64 = 1_000_000.0;
/// How long the calls in flight when the run stops may take to finish before they are
/// abandoned (counted as cancelled).
pub const DRAIN: Duration = Duration::from_secs(2);
/// The Prometheus metric read for the server's memory.
pub const RSS_METRIC: &str = "process_resident_memory_bytes";

/// How the frames are encoded on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// Uncompressed RGB8.
    Raw,
    /// JPEG, encoded once before the run.
    Jpeg,
    /// PNG, encoded once before the run.
    Png,
}

/// Command-line options of `ata-loadgen`.
#[derive(Debug, Clone, clap::Parser)]
#[command(
    name = "ata-loadgen",
    version,
    about = "Load generator for the ata middleware (loopback only)"
)]
pub struct Args {
    /// Middleware address, `HOST:PORT` (`http://` optional). Loopback only (127.0.0.0/8, ::1,
    /// localhost).
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub target: String,
    /// Concurrent episodes (each StartEpisode, Act loop, EndEpisode, then a new episode).
    #[arg(long, default_value_t = 4)]
    pub episodes: usize,
    /// Target total rate, steps per second, spread evenly over the episodes (open loop,
    /// latency counted from each step's scheduled send time). Closed loop when absent.
    #[arg(long)]
    pub rate: Option<f64>,
    /// Run length, seconds (required; at most 3600).
    #[arg(long)]
    pub duration: f64,
    /// Stop after this many Act calls in total.
    #[arg(long)]
    pub max_requests: Option<u64>,
    /// Fraction of the episodes with attention guidance on every step (the others run
    /// without guidance), in [0, 1].
    #[arg(long, default_value_t = 0.5)]
    pub guided_fraction: f64,
    /// Act calls per episode before it is ended and a new one started (0: one episode per
    /// slot for the whole run).
    #[arg(long, default_value_t = 200)]
    pub episode_steps: u64,
    /// Frame size `WxH` (must match the backend's camera size).
    #[arg(long, default_value = "224x224")]
    pub frame: String,
    /// Wire encoding of the frames.
    #[arg(long, value_enum, default_value_t = Encoding::Raw)]
    pub encoding: Encoding,
    /// Camera names to send (repeatable); default: the backend's first camera (from Describe).
    #[arg(long = "camera")]
    pub cameras: Vec<String>,
    /// Per-call gRPC deadline, milliseconds.
    #[arg(long)]
    pub deadline_ms: Option<u64>,
    /// Stateless mode: no StartEpisode; each Act carries the step index and the overrides.
    #[arg(long)]
    pub stateless: bool,
    /// HTTP/2 connections, shared round-robin by the episodes.
    #[arg(long, default_value_t = 1)]
    pub connections: usize,
    /// The server's Prometheus endpoint, read for its memory at start and end (loopback
    /// only); `off` to skip.
    #[arg(long, default_value = "http://127.0.0.1:9464/metrics")]
    pub metrics_url: String,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// A validated run configuration.
#[derive(Debug, Clone)]
pub struct LoadConfig {
    /// Middleware address (loopback).
    pub target: SocketAddr,
    /// Concurrent episodes.
    pub episodes: usize,
    /// Total steps per second (open loop), or closed loop.
    pub rate: Option<f64>,
    /// Run length.
    pub duration: Duration,
    /// Bound on the number of Act calls.
    pub max_requests: Option<u64>,
    /// Fraction of guided episodes.
    pub guided_fraction: f64,
    /// Act calls per episode (0: unbounded).
    pub episode_steps: u64,
    /// Frame width and height.
    pub frame: (u32, u32),
    /// Frame encoding.
    pub encoding: Encoding,
    /// Cameras to send (empty: the backend's first).
    pub cameras: Vec<String>,
    /// Per-call deadline.
    pub deadline: Option<Duration>,
    /// Stateless mode.
    pub stateless: bool,
    /// HTTP/2 connections.
    pub connections: usize,
    /// Metrics endpoint (loopback), if any.
    pub metrics: Option<MetricsUrl>,
}

/// A parsed `http://HOST:PORT/PATH` on loopback.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetricsUrl {
    /// Socket address.
    pub addr: SocketAddr,
    /// Request path.
    pub path: String,
}

impl LoadConfig {
    /// A configuration with the defaults of [`Args`] for `target` and `duration`.
    pub fn new(target: SocketAddr, duration: Duration) -> Self {
        Self {
            target,
            episodes: 4,
            rate: None,
            duration,
            max_requests: None,
            guided_fraction: 0.5,
            episode_steps: 200,
            frame: (224, 224),
            encoding: Encoding::Raw,
            cameras: Vec::new(),
            deadline: None,
            stateless: false,
            connections: 1,
            metrics: None,
        }
    }

    /// Validates the options (bounds, loopback-only addresses).
    pub fn from_args(a: &Args) -> anyhow::Result<Self> {
        let target = parse_loopback_target(&a.target)?;
        if !(a.duration.is_finite() && a.duration > 0.0 && a.duration <= MAX_DURATION_S) {
            bail!("--duration: must be in (0, {MAX_DURATION_S}] seconds, got {}", a.duration);
        }
        let metrics = match a.metrics_url.trim() {
            "" | "off" | "none" => None,
            u => Some(parse_metrics_url(u)?),
        };
        let cfg = Self {
            target,
            episodes: a.episodes,
            rate: a.rate,
            duration: Duration::from_secs_f64(a.duration),
            max_requests: a.max_requests,
            guided_fraction: a.guided_fraction,
            episode_steps: a.episode_steps,
            frame: parse_frame(&a.frame)?,
            encoding: a.encoding,
            cameras: a.cameras.clone(),
            deadline: a.deadline_ms.map(Duration::from_millis),
            stateless: a.stateless,
            connections: a.connections,
            metrics,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks the bounds; [`run`] calls it too.
    pub fn validate(&self) -> anyhow::Result<()> {
        ensure_loopback(self.target.ip(), "--target")?;
        if let Some(m) = &self.metrics {
            ensure_loopback(m.addr.ip(), "--metrics-url")?;
        }
        if self.episodes == 0 || self.episodes > MAX_EPISODES {
            bail!("--episodes: must be in 1..={MAX_EPISODES}, got {}", self.episodes);
        }
        if self.duration.is_zero() || self.duration.as_secs_f64() > MAX_DURATION_S {
            bail!("--duration: must be in (0, {MAX_DURATION_S}] seconds");
        }
        if let Some(r) = self.rate
            && !(r.is_finite() && r > 0.0 && r <= MAX_RATE)
        {
            bail!("--rate: must be in (0, {MAX_RATE}] steps/s, got {r}");
        }
        if self.max_requests == Some(0) {
            bail!("--max-requests: must be at least 1");
        }
        if !(0.0..=1.0).contains(&self.guided_fraction) {
            bail!("--guided-fraction: must be in [0, 1], got {}", self.guided_fraction);
        }
        if self.connections == 0 || self.connections > 64 {
            bail!("--connections: must be in 1..=64, got {}", self.connections);
        }
        if let Some(d) = self.deadline
            && d.is_zero()
        {
            bail!("--deadline-ms: must be at least 1");
        }
        let (w, h) = self.frame;
        if w == 0 || h == 0 || w > 8192 || h > 8192 {
            bail!("--frame: width and height must be in 1..=8192, got {w}x{h}");
        }
        Ok(())
    }

    /// Number of guided episode slots: `round(episodes * guided_fraction)`; slots
    /// `0..guided` are guided.
    pub fn guided_episodes(&self) -> usize {
        ((self.episodes as f64) * self.guided_fraction).round() as usize
    }
}

fn ensure_loopback(ip: IpAddr, flag: &str) -> anyhow::Result<()> {
    if ip.is_loopback() {
        Ok(())
    } else {
        bail!(
            "{flag}: {ip} is not a loopback address; this load generator only targets \
             127.0.0.0/8 or ::1 (other targets are forbidden here)"
        )
    }
}

fn split_host_port(s: &str, flag: &str) -> anyhow::Result<SocketAddr> {
    if let Ok(a) = s.parse::<SocketAddr>() {
        ensure_loopback(a.ip(), flag)?;
        return Ok(a);
    }
    let (host, port) =
        s.rsplit_once(':').ok_or_else(|| anyhow!("{flag}: expected HOST:PORT, got {s:?}"))?;
    let port: u16 = port.parse().with_context(|| format!("{flag}: bad port in {s:?}"))?;
    if host.eq_ignore_ascii_case("localhost") {
        return Ok(SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), port));
    }
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let ip: IpAddr = host.parse().map_err(|_| {
        anyhow!(
            "{flag}: {host:?} is not an IP literal or `localhost`; only loopback targets \
             (127.0.0.0/8, ::1) are allowed"
        )
    })?;
    ensure_loopback(ip, flag)?;
    Ok(SocketAddr::new(ip, port))
}

/// Parses `--target` (`HOST:PORT`, optional `http://`), refusing non-loopback addresses.
pub fn parse_loopback_target(s: &str) -> anyhow::Result<SocketAddr> {
    let s = s.trim();
    if s.starts_with("https://") {
        bail!("--target: TLS targets are not supported; use HOST:PORT");
    }
    let s = s.strip_prefix("http://").unwrap_or(s).trim_end_matches('/');
    split_host_port(s, "--target")
}

/// Parses `--metrics-url` (`http://HOST:PORT/PATH`), refusing non-loopback addresses.
pub fn parse_metrics_url(s: &str) -> anyhow::Result<MetricsUrl> {
    let rest = s
        .strip_prefix("http://")
        .ok_or_else(|| anyhow!("--metrics-url: expected http://HOST:PORT/PATH, got {s:?}"))?;
    let (hostport, path) = match rest.find('/') {
        Some(i) => (&rest[..i], rest[i..].to_string()),
        None => (rest, "/metrics".to_string()),
    };
    let addr = split_host_port(hostport, "--metrics-url")?;
    Ok(MetricsUrl { addr, path })
}

/// Parses `WxH`.
pub fn parse_frame(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| anyhow!("--frame: expected WxH (e.g. 224x224), got {s:?}"))?;
    let w = w.trim().parse().with_context(|| format!("--frame: bad width in {s:?}"))?;
    let h = h.trim().parse().with_context(|| format!("--frame: bad height in {s:?}"))?;
    Ok((w, h))
}

/// Latency summary, microseconds.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Latency {
    /// Samples.
    pub count: u64,
    /// Mean.
    pub mean_us: f64,
    /// Median.
    pub p50_us: u64,
    /// 90th percentile.
    pub p90_us: u64,
    /// 99th percentile.
    pub p99_us: u64,
    /// 99.9th percentile.
    pub p999_us: u64,
    /// Largest.
    pub max_us: u64,
}

impl Latency {
    fn from_hist(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        Self {
            count: h.len(),
            mean_us: h.mean(),
            p50_us: h.value_at_quantile(0.5),
            p90_us: h.value_at_quantile(0.9),
            p99_us: h.value_at_quantile(0.99),
            p999_us: h.value_at_quantile(0.999),
            max_us: h.max(),
        }
    }
}

/// The server's resident memory as read from its metrics endpoint.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum ServerMemory {
    /// No metrics URL given.
    Skipped,
    /// The endpoint answered without `process_resident_memory_bytes`.
    NotExported,
    /// The endpoint could not be read.
    Unavailable {
        /// Why.
        reason: String,
    },
    /// The resident set size, bytes.
    Bytes {
        /// Value.
        rss_bytes: u64,
    },
}

impl fmt::Display for ServerMemory {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Skipped => write!(f, "not read (--metrics-url off)"),
            Self::NotExported => write!(f, "not exported ({RSS_METRIC} absent from /metrics)"),
            Self::Unavailable { reason } => write!(f, "unavailable ({reason})"),
            Self::Bytes { rss_bytes } => {
                write!(f, "{:.1} MiB ({rss_bytes} bytes)", *rss_bytes as f64 / 1048576.0)
            }
        }
    }
}

/// The outcome of a run.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Target address.
    pub target: String,
    /// `closed` or `open @ R steps/s`.
    pub mode: String,
    /// Stateless mode.
    pub stateless: bool,
    /// Frame encoding.
    pub encoding: Encoding,
    /// Frame size.
    pub frame: String,
    /// Cameras sent.
    pub cameras: Vec<String>,
    /// Concurrent episode slots.
    pub episode_slots: usize,
    /// Guided slots (attention every step).
    pub guided_slots: usize,
    /// Wall time of the load phase, seconds.
    pub elapsed_s: f64,
    /// Why it stopped: `duration`, `max_requests`, `interrupted` or `all_failed`.
    pub stopped_by: String,
    /// Act calls sent and answered.
    pub act_calls: u64,
    /// Act calls answered OK.
    pub act_ok: u64,
    /// Act calls answered with an error.
    pub act_errors: u64,
    /// Act calls still in flight [`DRAIN`] after the run stopped, abandoned (not in the other
    /// counts).
    pub act_cancelled: u64,
    /// Successful steps per second.
    pub throughput_steps_per_s: f64,
    /// Open loop: steps sent later than scheduled because the previous one of their episode
    /// was still in flight.
    pub late_steps: u64,
    /// Act latency (open loop: from the scheduled send time).
    pub latency: Latency,
    /// Act latency from the actual send (equal to `latency` in closed loop).
    pub service_time: Latency,
    /// Answers by RPC and gRPC code, e.g. `act` -> `OK` -> 1234.
    pub codes: BTreeMap<String, BTreeMap<String, u64>>,
    /// Episodes opened (StartEpisode OK; 0 in stateless mode).
    pub episodes_started: u64,
    /// Episodes ended (EndEpisode OK).
    pub episodes_ended: u64,
    /// Guided episodes opened (or stateless guided sequences run).
    pub guided_episodes: u64,
    /// Unguided episodes opened.
    pub unguided_episodes: u64,
    /// OK steps in guided episodes.
    pub guided_steps: u64,
    /// OK steps in unguided episodes.
    pub unguided_steps: u64,
    /// OK steps whose report says attention was scheduled.
    pub attention_scheduled_steps: u64,
    /// OK steps whose report has an APPLIED attention strategy.
    pub attention_applied_steps: u64,
    /// OK steps whose report has an attention strategy that FAILED_OPEN.
    pub attention_failed_open_steps: u64,
    /// OK steps in unguided episodes whose report scheduled any strategy (should be 0).
    pub unguided_with_guidance: u64,
    /// Server memory before the load.
    pub server_memory_start: ServerMemory,
    /// Server memory after the load.
    pub server_memory_end: ServerMemory,
    /// First distinct error messages seen (at most 5), for diagnosis.
    pub sample_errors: Vec<String>,
    /// Problems found before the run (e.g. a frame size the backend does not take).
    pub warnings: Vec<String>,
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "ata-loadgen: {} ({})", self.target, self.mode)?;
        writeln!(
            f,
            "  setup       {} episode slots ({} guided, {} unguided), {} {} frame(s) {}, {}",
            self.episode_slots,
            self.guided_slots,
            self.episode_slots - self.guided_slots,
            self.cameras.join("+"),
            self.frame,
            format!("{:?}", self.encoding).to_lowercase(),
            if self.stateless { "stateless" } else { "episodes" }
        )?;
        writeln!(f, "  ran         {:.3} s, stopped by {}", self.elapsed_s, self.stopped_by)?;
        writeln!(
            f,
            "  act calls   {} answered: {} ok, {} errors; {} cancelled at stop; {} late",
            self.act_calls, self.act_ok, self.act_errors, self.act_cancelled, self.late_steps
        )?;
        writeln!(f, "  throughput  {:.1} steps/s", self.throughput_steps_per_s)?;
        let l = &self.latency;
        let show = |f: &mut fmt::Formatter<'_>, name: &str, l: &Latency| {
            writeln!(
                f,
                "  {name:<11} p50 {} us  p90 {} us  p99 {} us  p999 {} us  max {} us  (mean {:.1} us, n={})",
                l.p50_us, l.p90_us, l.p99_us, l.p999_us, l.max_us, l.mean_us, l.count
            )
        };
        show(f, "latency", l)?;
        if self.rate_mode_open() {
            show(f, "service", &self.service_time)?;
        }
        for (method, codes) in &self.codes {
            let parts: Vec<String> = codes.iter().map(|(c, n)| format!("{c} {n}")).collect();
            writeln!(f, "  codes       {method:<14} {}", parts.join(", "))?;
        }
        writeln!(
            f,
            "  episodes    {} started ({} guided, {} unguided), {} ended",
            self.episodes_started,
            self.guided_episodes,
            self.unguided_episodes,
            self.episodes_ended
        )?;
        writeln!(
            f,
            "  guidance    steps: {} guided-episode, {} unguided-episode; attention scheduled {}, applied {}, failed open {}; unguided with guidance {}",
            self.guided_steps,
            self.unguided_steps,
            self.attention_scheduled_steps,
            self.attention_applied_steps,
            self.attention_failed_open_steps,
            self.unguided_with_guidance
        )?;
        writeln!(f, "  server mem  start: {}", self.server_memory_start)?;
        writeln!(f, "              end:   {}", self.server_memory_end)?;
        for e in &self.sample_errors {
            writeln!(f, "  error       {e}")?;
        }
        for w in &self.warnings {
            writeln!(f, "  warning     {w}")?;
        }
        Ok(())
    }
}

impl Report {
    fn rate_mode_open(&self) -> bool {
        self.mode.starts_with("open")
    }

    /// Count of answers to `method` (`act`, `start_episode`, `end_episode`) with `code`
    /// (e.g. `OK`).
    pub fn code_count(&self, method: &str, code: &str) -> u64 {
        self.codes.get(method).and_then(|m| m.get(code)).copied().unwrap_or(0)
    }
}

/// The canonical gRPC name of a status code (`OK`, `INVALID_ARGUMENT`, ...).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code as C;
    match code {
        C::Ok => "OK",
        C::Cancelled => "CANCELLED",
        C::Unknown => "UNKNOWN",
        C::InvalidArgument => "INVALID_ARGUMENT",
        C::DeadlineExceeded => "DEADLINE_EXCEEDED",
        C::NotFound => "NOT_FOUND",
        C::AlreadyExists => "ALREADY_EXISTS",
        C::PermissionDenied => "PERMISSION_DENIED",
        C::ResourceExhausted => "RESOURCE_EXHAUSTED",
        C::FailedPrecondition => "FAILED_PRECONDITION",
        C::Aborted => "ABORTED",
        C::OutOfRange => "OUT_OF_RANGE",
        C::Unimplemented => "UNIMPLEMENTED",
        C::Internal => "INTERNAL",
        C::Unavailable => "UNAVAILABLE",
        C::DataLoss => "DATA_LOSS",
        C::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Reads `process_resident_memory_bytes` from a Prometheus text endpoint (HTTP/1.0 GET).
pub async fn read_server_memory(url: Option<&MetricsUrl>) -> ServerMemory {
    let Some(url) = url else {
        return ServerMemory::Skipped;
    };
    match tokio::time::timeout(Duration::from_secs(2), scrape(url)).await {
        Err(_) => ServerMemory::Unavailable { reason: format!("{} timed out", url.addr) },
        Ok(Err(e)) => ServerMemory::Unavailable { reason: format!("{e:#}") },
        Ok(Ok(body)) => match parse_rss(&body) {
            Some(rss_bytes) => ServerMemory::Bytes { rss_bytes },
            None => ServerMemory::NotExported,
        },
    }
}

pub(crate) async fn scrape(url: &MetricsUrl) -> anyhow::Result<String> {
    ensure_loopback(url.addr.ip(), "--metrics-url")?;
    let mut s = tokio::net::TcpStream::connect(url.addr)
        .await
        .with_context(|| format!("connecting to {}", url.addr))?;
    let req = format!(
        "GET {} HTTP/1.0\r\nHost: {}\r\nConnection: close\r\nAccept: text/plain\r\n\r\n",
        url.path, url.addr
    );
    s.write_all(req.as_bytes()).await?;
    let mut buf = Vec::new();
    s.take(64 << 20).read_to_end(&mut buf).await?;
    let text = String::from_utf8_lossy(&buf);
    let (head, body) =
        text.split_once("\r\n\r\n").ok_or_else(|| anyhow!("malformed HTTP reply"))?;
    let status = head.lines().next().unwrap_or_default();
    if status.split_whitespace().nth(1) != Some("200") {
        bail!("{} answered {status:?}", url.addr);
    }
    Ok(body.to_string())
}

/// The value of `process_resident_memory_bytes` in a Prometheus text exposition.
pub fn parse_rss(body: &str) -> Option<u64> {
    body.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        let mut it = l.split_whitespace();
        let name = it.next()?;
        if name != RSS_METRIC && !name.starts_with(&format!("{RSS_METRIC}{{")) {
            return None;
        }
        let v: f64 = it.next()?.parse().ok()?;
        (v.is_finite() && v >= 0.0).then_some(v as u64)
    })
}

/// A deterministic RGB pattern.
fn pattern(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let mut v = Vec::with_capacity(w as usize * h as usize * 3);
    for r in 0..h {
        for c in 0..w {
            v.push((r.wrapping_mul(7).wrapping_add(c.wrapping_mul(3)) as u8).wrapping_add(seed));
            v.push((r.wrapping_mul(5) as u8).wrapping_add(seed.wrapping_mul(3)));
            v.push(c.wrapping_mul(11).wrapping_add(r) as u8);
        }
    }
    v
}

fn make_image(w: u32, h: u32, seed: u8, enc: Encoding) -> anyhow::Result<pb::Image> {
    let data = pattern(w, h, seed);
    let (encoding, format) = match enc {
        Encoding::Raw => {
            return Ok(pb::Image {
                encoding: pb::ImageEncoding::RawRgb8 as i32,
                width: w,
                height: h,
                data: Bytes::from(data),
            });
        }
        Encoding::Jpeg => (pb::ImageEncoding::Jpeg, image::ImageFormat::Jpeg),
        Encoding::Png => (pb::ImageEncoding::Png, image::ImageFormat::Png),
    };
    let img = image::RgbImage::from_raw(w, h, data).ok_or_else(|| anyhow!("frame buffer size"))?;
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut std::io::Cursor::new(&mut out), format)
        .context("encoding the frame")?;
    Ok(pb::Image { encoding: encoding as i32, width: w, height: h, data: Bytes::from(out) })
}

/// One observation with a frame per camera, an overhead calibration and an EEF pose.
fn observation(cameras: &[String], cfg: &LoadConfig) -> anyhow::Result<pb::Observation> {
    let (w, h) = cfg.frame;
    let mut frames = Vec::with_capacity(cameras.len());
    for (i, name) in cameras.iter().enumerate() {
        frames.push(pb::CameraFrame {
            name: name.clone(),
            image: Some(make_image(w, h, (i as u8).wrapping_mul(97), cfg.encoding)?),
            params: Some(pb::CameraParams {
                intrinsics: Some(pb::Intrinsics {
                    fx: f64::from(w.max(h)),
                    fy: f64::from(w.max(h)),
                    cx: f64::from(w) / 2.0,
                    cy: f64::from(h) / 2.0,
                }),
                camera_to_world: vec![
                    1.0, 0.0, 0.0, 0.0, //
                    0.0, -1.0, 0.0, 0.0, //
                    0.0, 0.0, -1.0, 1.0, //
                    0.0, 0.0, 0.0, 1.0,
                ],
                image_transform: pb::ImageTransform::None as i32,
            }),
        });
    }
    Ok(pb::Observation {
        cameras: frames,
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
    })
}

/// The overrides of a guided (attention every step on `cameras`) or unguided episode.
fn overrides(guided: bool, cameras: &[String]) -> pb::GuidanceOverrides {
    pb::GuidanceOverrides {
        preset: Some("none".into()),
        attention_freq: Some(if guided { "1" } else { "never" }.into()),
        action_step: Some(-1),
        blur: Some("never".into()),
        cameras: guided.then(|| pb::CameraList { names: cameras.to_vec() }),
        ..Default::default()
    }
}

/// Per-worker tallies, merged at the end.
struct Tally {
    latency: Histogram<u64>,
    service: Histogram<u64>,
    codes: BTreeMap<String, BTreeMap<String, u64>>,
    act_ok: u64,
    act_errors: u64,
    act_cancelled: u64,
    late: u64,
    episodes_started: u64,
    episodes_ended: u64,
    guided_episodes: u64,
    unguided_episodes: u64,
    guided_steps: u64,
    unguided_steps: u64,
    attention_scheduled: u64,
    attention_applied: u64,
    attention_failed_open: u64,
    unguided_with_guidance: u64,
    errors: Vec<String>,
}

impl Tally {
    fn new() -> anyhow::Result<Self> {
        let hist = || Histogram::<u64>::new_with_bounds(1, 3_600_000_000, 3);
        Ok(Self {
            latency: hist()?,
            service: hist()?,
            codes: BTreeMap::new(),
            act_ok: 0,
            act_errors: 0,
            act_cancelled: 0,
            late: 0,
            episodes_started: 0,
            episodes_ended: 0,
            guided_episodes: 0,
            unguided_episodes: 0,
            guided_steps: 0,
            unguided_steps: 0,
            attention_scheduled: 0,
            attention_applied: 0,
            attention_failed_open: 0,
            unguided_with_guidance: 0,
            errors: Vec::new(),
        })
    }

    fn code(&mut self, method: &str, code: tonic::Code) {
        *self
            .codes
            .entry(method.into())
            .or_default()
            .entry(code_name(code).to_string())
            .or_default() += 1;
    }

    fn error(&mut self, method: &str, status: &tonic::Status) {
        self.code(method, status.code());
        let e = format!("{method}: {}: {}", code_name(status.code()), status.message());
        if self.errors.len() < 5 && !self.errors.contains(&e) {
            self.errors.push(e);
        }
    }

    fn step_ok(&mut self, guided: bool, resp: &pb::ActResponse) {
        self.act_ok += 1;
        let report = resp.guidance.clone().unwrap_or_default();
        if guided {
            self.guided_steps += 1;
        } else {
            self.unguided_steps += 1;
            if report.attention_scheduled
                || report.action_scheduled
                || report.blur_scheduled
                || !report.strategies.is_empty()
            {
                self.unguided_with_guidance += 1;
            }
        }
        if report.attention_scheduled {
            self.attention_scheduled += 1;
        }
        let attention = pb::Strategy::Attention as i32;
        let has = |o: pb::Outcome| {
            report.strategies.iter().any(|s| s.strategy == attention && s.outcome == o as i32)
        };
        if has(pb::Outcome::Applied) {
            self.attention_applied += 1;
        }
        if has(pb::Outcome::FailedOpen) {
            self.attention_failed_open += 1;
        }
    }

    fn merge(&mut self, o: Tally) -> anyhow::Result<()> {
        self.latency.add(&o.latency).map_err(|e| anyhow!("merging histograms: {e:?}"))?;
        self.service.add(&o.service).map_err(|e| anyhow!("merging histograms: {e:?}"))?;
        for (m, codes) in o.codes {
            let mine = self.codes.entry(m).or_default();
            for (c, n) in codes {
                *mine.entry(c).or_default() += n;
            }
        }
        self.act_ok += o.act_ok;
        self.act_errors += o.act_errors;
        self.act_cancelled += o.act_cancelled;
        self.late += o.late;
        self.episodes_started += o.episodes_started;
        self.episodes_ended += o.episodes_ended;
        self.guided_episodes += o.guided_episodes;
        self.unguided_episodes += o.unguided_episodes;
        self.guided_steps += o.guided_steps;
        self.unguided_steps += o.unguided_steps;
        self.attention_scheduled += o.attention_scheduled;
        self.attention_applied += o.attention_applied;
        self.attention_failed_open += o.attention_failed_open;
        self.unguided_with_guidance += o.unguided_with_guidance;
        for e in o.errors {
            if self.errors.len() < 5 && !self.errors.contains(&e) {
                self.errors.push(e);
            }
        }
        Ok(())
    }
}

/// What every worker shares.
struct Shared {
    cfg: LoadConfig,
    cameras: Vec<String>,
    observation: pb::Observation,
    /// Act calls claimed so far (bounded by `max_requests`).
    claimed: AtomicU64,
    /// Set when `max_requests` was reached.
    hit_max: std::sync::atomic::AtomicBool,
}

fn request<T>(msg: T, deadline: Option<Duration>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    if let Some(d) = deadline {
        r.set_timeout(d);
    }
    r
}

/// Resolves when `stop` turns true.
async fn stopped(stop: &mut watch::Receiver<bool>) {
    // An error means the sender is gone, which also means stop.
    let _ = stop.wait_for(|s| *s).await;
}

enum Claim {
    Go,
    Stop,
}

impl Shared {
    fn claim(&self) -> Claim {
        match self.cfg.max_requests {
            None => Claim::Go,
            Some(max) => {
                if self.claimed.fetch_add(1, Ordering::Relaxed) < max {
                    Claim::Go
                } else {
                    self.hit_max.store(true, Ordering::Relaxed);
                    Claim::Stop
                }
            }
        }
    }
}

async fn worker(
    slot: usize,
    guided: bool,
    mut client: AtaServiceClient<Channel>,
    shared: Arc<Shared>,
    mut stop: watch::Receiver<bool>,
    t0: Instant,
) -> anyhow::Result<Tally> {
    let mut t = Tally::new()?;
    let cfg = &shared.cfg;
    let period = cfg.rate.map(|r| Duration::from_secs_f64(cfg.episodes as f64 / r));
    // Stagger the open-loop schedules across the slots.
    let mut next = match period {
        Some(p) => t0 + p.mul_f64(slot as f64 / cfg.episodes as f64),
        None => t0,
    };
    let mut step_in_episode: u64 = 0;
    let mut episode_id: Option<String> = None;
    let mut sequences_started = false;
    let deadline = cfg.deadline;
    let method_act = "act";
    'outer: loop {
        if *stop.borrow() {
            break;
        }
        // Open an episode when needed.
        if cfg.stateless {
            if !sequences_started || (cfg.episode_steps > 0 && step_in_episode >= cfg.episode_steps)
            {
                sequences_started = true;
                step_in_episode = 0;
                if guided {
                    t.guided_episodes += 1;
                } else {
                    t.unguided_episodes += 1;
                }
            }
        } else if episode_id.is_none() {
            let req =
                pb::StartEpisodeRequest { overrides: Some(overrides(guided, &shared.cameras)) };
            let r = tokio::select! {
                r = client.start_episode(request(req, deadline)) => r,
                _ = stopped(&mut stop) => break 'outer,
            };
            match r {
                Ok(resp) => {
                    t.code("start_episode", tonic::Code::Ok);
                    t.episodes_started += 1;
                    if guided {
                        t.guided_episodes += 1;
                    } else {
                        t.unguided_episodes += 1;
                    }
                    episode_id = Some(resp.into_inner().episode_id);
                    step_in_episode = 0;
                }
                Err(s) => {
                    t.error("start_episode", &s);
                    // Back off a little so a refusing server is not spun on.
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_millis(10)) => {}
                        _ = stopped(&mut stop) => break 'outer,
                    }
                    continue;
                }
            }
        }
        // Pace (open loop).
        if period.is_some() {
            let now = Instant::now();
            if next > now {
                tokio::select! {
                    _ = tokio::time::sleep_until(next.into()) => {}
                    _ = stopped(&mut stop) => break 'outer,
                }
            } else if now.duration_since(next) > Duration::from_millis(1) {
                t.late += 1;
            }
        }
        if let Claim::Stop = shared.claim() {
            break;
        }
        let scheduled = if period.is_some() { next } else { Instant::now() };
        let req = pb::ActRequest {
            episode_id: episode_id.clone().unwrap_or_default(),
            observation: Some(shared.observation.clone()),
            step: cfg.stateless.then_some(step_in_episode),
            overrides: cfg.stateless.then(|| overrides(guided, &shared.cameras)),
        };
        let sent = Instant::now();
        let r = {
            let call = client.act(request(req, deadline));
            tokio::pin!(call);
            tokio::select! {
                r = &mut call => r,
                _ = stopped(&mut stop) => {
                    // Let the call in flight finish (bounded) so that its answer is counted.
                    match tokio::time::timeout(DRAIN, &mut call).await {
                        Ok(r) => r,
                        Err(_) => {
                            t.act_cancelled += 1;
                            break 'outer;
                        }
                    }
                }
            }
        };
        let done = Instant::now();
        let us = |d: Duration| u64::try_from(d.as_micros()).unwrap_or(u64::MAX).max(1);
        t.latency.saturating_record(us(done.saturating_duration_since(scheduled)));
        t.service.saturating_record(us(done.saturating_duration_since(sent)));
        if let Some(p) = period {
            next += p;
        }
        match r {
            Ok(resp) => {
                t.code(method_act, tonic::Code::Ok);
                t.step_ok(guided, &resp.into_inner());
                step_in_episode += 1;
            }
            Err(s) => {
                t.act_errors += 1;
                t.error(method_act, &s);
                if s.code() == tonic::Code::NotFound {
                    // The episode expired or the server restarted: open a new one.
                    episode_id = None;
                }
                if period.is_none() {
                    // Closed loop: do not spin on a failing server.
                    tokio::select! {
                        _ = tokio::time::sleep(Duration::from_millis(1)) => {}
                        _ = stopped(&mut stop) => break 'outer,
                    }
                }
            }
        }
        if !cfg.stateless
            && cfg.episode_steps > 0
            && step_in_episode >= cfg.episode_steps
            && let Some(id) = episode_id.take()
        {
            end_episode(&mut client, id, deadline, &mut t).await;
        }
    }
    if let Some(id) = episode_id.take() {
        end_episode(&mut client, id, deadline, &mut t).await;
    }
    Ok(t)
}

async fn end_episode(
    client: &mut AtaServiceClient<Channel>,
    id: String,
    deadline: Option<Duration>,
    t: &mut Tally,
) {
    let req = request(
        pb::EndEpisodeRequest { episode_id: id },
        Some(deadline.unwrap_or(Duration::from_secs(2))),
    );
    match client.end_episode(req).await {
        Ok(_) => {
            t.code("end_episode", tonic::Code::Ok);
            t.episodes_ended += 1;
        }
        Err(s) => t.error("end_episode", &s),
    }
}

/// One `Describe` call to the middleware at `target` (5 s deadline): whether it is up and
/// has described its backend.
pub(crate) async fn probe_describe(target: SocketAddr) -> anyhow::Result<()> {
    let channel = Endpoint::from_shared(format!("http://{target}"))?
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await?;
    AtaServiceClient::new(channel)
        .describe(request(pb::DescribeRequest {}, Some(Duration::from_secs(5))))
        .await?;
    Ok(())
}

/// Runs the load described by `cfg` until its duration passes, `max_requests` Act calls
/// were made, or `interrupt` resolves (e.g. Ctrl-C); then ends the open episodes and
/// returns the report.
pub async fn run(
    cfg: LoadConfig,
    interrupt: impl Future<Output = ()> + Send,
) -> anyhow::Result<Report> {
    cfg.validate()?;
    let endpoint = Endpoint::from_shared(format!("http://{}", cfg.target))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true);
    let mut channels = Vec::with_capacity(cfg.connections);
    for _ in 0..cfg.connections {
        channels.push(
            endpoint
                .connect()
                .await
                .with_context(|| format!("connecting to the middleware at {}", cfg.target))?,
        );
    }
    let client_for = |c: &Channel| {
        AtaServiceClient::new(c.clone())
            .max_decoding_message_size(256 << 20)
            .max_encoding_message_size(256 << 20)
    };
    let mut probe = client_for(&channels[0]);
    let info = probe
        .describe(request(pb::DescribeRequest {}, Some(Duration::from_secs(5))))
        .await
        .context("Describe failed")?
        .into_inner();
    let cameras = if cfg.cameras.is_empty() {
        let first = info
            .backend
            .as_ref()
            .and_then(|b| b.cameras.first())
            .map(|c| c.name.clone())
            .ok_or_else(|| anyhow!("the backend lists no cameras; pass --camera"))?;
        vec![first]
    } else {
        cfg.cameras.clone()
    };
    let mut warnings = Vec::new();
    if let Some(backend) = &info.backend {
        for name in &cameras {
            match backend.cameras.iter().find(|c| &c.name == name) {
                None => warnings.push(format!("the backend has no camera {name:?}")),
                Some(c) => {
                    let (w, h) = cfg.frame;
                    if (c.width != 0 && c.width != w) || (c.height != 0 && c.height != h) {
                        warnings.push(format!(
                            "--frame {w}x{h} does not match camera {name:?} ({}x{}): expect INVALID_ARGUMENT",
                            c.width, c.height
                        ));
                    }
                }
            }
        }
    }
    let obs = observation(&cameras, &cfg)?;
    let mem_start = read_server_memory(cfg.metrics.as_ref()).await;

    let guided_slots = cfg.guided_episodes();
    let shared = Arc::new(Shared {
        cfg: cfg.clone(),
        cameras: cameras.clone(),
        observation: obs,
        claimed: AtomicU64::new(0),
        hit_max: std::sync::atomic::AtomicBool::new(false),
    });
    let (stop_tx, stop_rx) = watch::channel(false);
    let t0 = Instant::now();
    let mut tasks = tokio::task::JoinSet::new();
    for slot in 0..cfg.episodes {
        let client = client_for(&channels[slot % channels.len()]);
        tasks.spawn(worker(
            slot,
            slot < guided_slots,
            client,
            Arc::clone(&shared),
            stop_rx.clone(),
            t0,
        ));
    }
    let mut total = Tally::new()?;
    let mut stopped_by = "all_workers_done".to_string();
    let mut worker_error: Option<anyhow::Error> = None;
    let end = tokio::time::sleep_until((t0 + cfg.duration).into());
    tokio::pin!(end);
    tokio::pin!(interrupt);
    let mut stop_sent = false;
    let mut load_elapsed = None;
    loop {
        tokio::select! {
            _ = &mut end, if !stop_sent => {
                stopped_by = "duration".into();
                stop_sent = true;
                load_elapsed = Some(t0.elapsed());
                let _ = stop_tx.send(true);
            }
            _ = &mut interrupt, if !stop_sent => {
                stopped_by = "interrupted".into();
                stop_sent = true;
                load_elapsed = Some(t0.elapsed());
                let _ = stop_tx.send(true);
            }
            j = tasks.join_next() => match j {
                None => break,
                Some(Ok(Ok(t))) => total.merge(t)?,
                Some(Ok(Err(e))) => { worker_error.get_or_insert(e); }
                Some(Err(e)) => { worker_error.get_or_insert(anyhow!("worker panicked: {e}")); }
            }
        }
    }
    let elapsed = load_elapsed.unwrap_or_else(|| t0.elapsed());
    if let Some(e) = worker_error {
        return Err(e);
    }
    if shared.hit_max.load(Ordering::Relaxed) && !stop_sent {
        stopped_by = "max_requests".into();
    }
    let mem_end = read_server_memory(cfg.metrics.as_ref()).await;
    let secs = elapsed.as_secs_f64().max(1e-9);
    Ok(Report {
        target: cfg.target.to_string(),
        mode: match cfg.rate {
            Some(r) => format!("open loop @ {r} steps/s"),
            None => "closed loop".into(),
        },
        stateless: cfg.stateless,
        encoding: cfg.encoding,
        frame: format!("{}x{}", cfg.frame.0, cfg.frame.1),
        cameras,
        episode_slots: cfg.episodes,
        guided_slots,
        elapsed_s: secs,
        stopped_by,
        act_calls: total.act_ok + total.act_errors,
        act_ok: total.act_ok,
        act_errors: total.act_errors,
        act_cancelled: total.act_cancelled,
        throughput_steps_per_s: total.act_ok as f64 / secs,
        late_steps: total.late,
        latency: Latency::from_hist(&total.latency),
        service_time: Latency::from_hist(&total.service),
        codes: total.codes,
        episodes_started: total.episodes_started,
        episodes_ended: total.episodes_ended,
        guided_episodes: total.guided_episodes,
        unguided_episodes: total.unguided_episodes,
        guided_steps: total.guided_steps,
        unguided_steps: total.unguided_steps,
        attention_scheduled_steps: total.attention_scheduled,
        attention_applied_steps: total.attention_applied,
        attention_failed_open_steps: total.attention_failed_open,
        unguided_with_guidance: total.unguided_with_guidance,
        server_memory_start: mem_start,
        server_memory_end: mem_end,
        sample_errors: total.errors,
        warnings,
    })
}

/// The command-line entry point: validates `args`, runs until done or Ctrl-C, prints the
/// report (text or JSON).
pub async fn main_with_args(args: Args) -> anyhow::Result<()> {
    let cfg = LoadConfig::from_args(&args)?;
    let report = run(cfg, async {
        if tokio::signal::ctrl_c().await.is_err() {
            // No signal handler: never interrupt.
            std::future::pending::<()>().await;
        }
    })
    .await?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{report}");
    }
    Ok(())
}
