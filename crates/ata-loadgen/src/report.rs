//! What a run measured ([`Report`]) and the server memory reading.

use std::collections::BTreeMap;
use std::fmt;
use std::time::Duration;

use anyhow::{Context, anyhow, bail};
use hdrhistogram::Histogram;
use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::config::{Encoding, MetricsUrl, ensure_loopback};

/// The Prometheus metric read for the server's memory.
pub const RSS_METRIC: &str = "process_resident_memory_bytes";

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
    pub(crate) fn from_hist(h: &Histogram<u64>) -> Self {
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
