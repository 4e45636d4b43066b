//! Run options: the command line ([`Args`]) and its validation ([`LoadConfig`]).

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::time::Duration;

use anyhow::{Context, anyhow, bail};
use serde::Serialize;

/// Longest run accepted, seconds.
pub const MAX_DURATION_S: f64 = 3600.0;
/// Most concurrent episodes accepted.
pub const MAX_EPISODES: usize = 4096;
/// Highest target rate accepted, steps per second.
pub const MAX_RATE: f64 = 1_000_000.0;
/// How long the calls in flight when the run stops may take to finish before they are
/// abandoned (counted as cancelled).
pub const DRAIN: Duration = Duration::from_secs(2);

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

pub(crate) fn ensure_loopback(ip: IpAddr, flag: &str) -> anyhow::Result<()> {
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
