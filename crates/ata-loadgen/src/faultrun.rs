//! Kill/restart run: continuous closed-loop load through a middleware process against a
//! remote backend process that is killed (SIGKILL) and restarted again and again.
//!
//! What it checks: the middleware never exits (crashes), every Act call is answered (none
//! left in flight), every answer is OK, UNAVAILABLE or DEADLINE_EXCEEDED (nothing else), no
//! answer takes longer than the call's deadline plus a small slack, and after each restart
//! the episodes resume: the middleware answers Act OK again, and no episode had to be
//! reopened (the load runs one episode per slot for the whole run).
//!
//! [`fault_run`] takes the two commands as argument vectors, so the same driver runs the
//! release binaries (`ata-fault-run`, `scripts/fault-run.sh`) and the test binaries.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use serde::Serialize;
use tokio::sync::oneshot;

use crate::{LoadConfig, MetricsUrl, Report, parse_metrics_url};

/// Most restarts one run may do.
pub const MAX_RESTARTS: u32 = 10_000;

/// A fault run's settings.
#[derive(Debug, Clone)]
pub struct FaultRunConfig {
    /// The backend's command; `{addr}` is replaced by its `HOST:PORT` (fixed for the run).
    pub backend_cmd: Vec<String>,
    /// The middleware's command; `{backend}` is replaced by the backend's `HOST:PORT`. It must
    /// print `listening on ADDR` and `metrics on http://ADDR/metrics` on stdout.
    pub serve_cmd: Vec<String>,
    /// Kill/restart cycles.
    pub restarts: u32,
    /// Concurrent episodes.
    pub episodes: usize,
    /// Deadline of every call.
    pub deadline: Duration,
    /// How long the backend stays dead each time.
    pub down: Duration,
    /// How long the load runs with the backend up after the episodes resumed, each cycle.
    pub up: Duration,
    /// Longest wait for the episodes to resume after a restart.
    pub resume_timeout: Duration,
    /// Answers may come this much later than their deadline.
    pub slack: Duration,
    /// Frame size sent.
    pub frame: (u32, u32),
    /// Where the middleware's stderr goes (`None`: discarded).
    pub serve_log: Option<std::path::PathBuf>,
}

impl FaultRunConfig {
    /// 100 restarts, 8 episodes, 500 ms deadlines, 150 ms down, 250 ms up, 224×224 frames.
    pub fn new(backend_cmd: Vec<String>, serve_cmd: Vec<String>) -> Self {
        Self {
            backend_cmd,
            serve_cmd,
            restarts: 100,
            episodes: 8,
            deadline: Duration::from_millis(500),
            down: Duration::from_millis(150),
            up: Duration::from_millis(250),
            resume_timeout: Duration::from_secs(10),
            slack: Duration::from_millis(250),
            frame: (224, 224),
            serve_log: None,
        }
    }

    fn validate(&self) -> anyhow::Result<()> {
        if self.backend_cmd.is_empty() || self.serve_cmd.is_empty() {
            bail!("the backend and middleware commands must not be empty");
        }
        if self.restarts > MAX_RESTARTS {
            bail!("--restarts: at most {MAX_RESTARTS}, got {}", self.restarts);
        }
        if self.deadline.is_zero() {
            bail!("--deadline-ms: must be at least 1");
        }
        Ok(())
    }
}

/// The outcome of a fault run.
#[derive(Debug, Clone, Serialize)]
pub struct FaultReport {
    /// Kill/restart cycles completed.
    pub restarts: u32,
    /// Times the middleware process exited during the run (must be 0).
    pub middleware_crashes: u32,
    /// How the middleware exited, if it did.
    pub middleware_exit: Option<String>,
    /// Cycles after which Act answered OK again within `resume_timeout`.
    pub resumed: u32,
    /// Cycles (1-based) after which the episodes did not resume in time.
    pub not_resumed: Vec<u32>,
    /// Act calls sent (answered + unanswered).
    pub sent: u64,
    /// Act calls answered OK.
    pub ok: u64,
    /// Act calls answered UNAVAILABLE.
    pub unavailable: u64,
    /// Act calls answered DEADLINE_EXCEEDED.
    pub deadline_exceeded: u64,
    /// Act calls answered with any other code (must be 0).
    pub other: u64,
    /// Act calls left without an answer (must be 0).
    pub unanswered: u64,
    /// The deadline of every call, ms.
    pub deadline_ms: u64,
    /// Slowest answer, ms (must be under the deadline plus the slack).
    pub max_latency_ms: f64,
    /// Episodes opened; equal to the slots when none had to be reopened.
    pub episodes_started: u64,
    /// Concurrent episode slots.
    pub episode_slots: usize,
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// Whether every check passed.
    pub passed: bool,
    /// The checks that failed.
    pub failures: Vec<String>,
    /// The load generator's full report.
    pub load: Report,
}

/// A child process killed (SIGKILL) and reaped on drop.
struct Proc {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
}

impl Proc {
    fn spawn(argv: &[String], stderr: Option<&std::path::Path>) -> anyhow::Result<Self> {
        let err = match stderr {
            Some(p) => Stdio::from(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)
                    .with_context(|| format!("opening {}", p.display()))?,
            ),
            None => Stdio::null(),
        };
        let mut child = Command::new(&argv[0])
            .args(&argv[1..])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting {:?}", argv.join(" ")))?;
        let stdout = child.stdout.take().ok_or_else(|| anyhow!("no stdout"))?;
        let (tx, lines) = std::sync::mpsc::channel();
        // Drains stdout for the process's whole life so it never blocks on a full pipe.
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Self { child, lines })
    }

    /// The first stdout line starting with `prefix`, without it.
    fn wait_line(&mut self, prefix: &str, timeout: Duration) -> anyhow::Result<String> {
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    if let Some(rest) = l.strip_prefix(prefix) {
                        return Ok(rest.trim().to_string());
                    }
                }
                Err(_) => {
                    let status = self.child.try_wait().ok().flatten();
                    bail!("no {prefix:?} line within {timeout:?} (exit status: {status:?})");
                }
            }
        }
    }

    fn exited(&mut self) -> Option<String> {
        match self.child.try_wait() {
            Ok(Some(s)) => Some(s.to_string()),
            Ok(None) => None,
            Err(e) => Some(format!("unknown: {e}")),
        }
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

fn substitute(argv: &[String], pairs: &[(&str, &str)]) -> Vec<String> {
    argv.iter().map(|a| pairs.iter().fold(a.clone(), |s, (k, v)| s.replace(k, v))).collect()
}

/// The value of the series `name` (exact, labels included) in a Prometheus text body.
pub fn metric_value(body: &str, name: &str) -> Option<f64> {
    body.lines().find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
}

const ACT_OK: &str = "ata_requests_total{code=\"OK\",method=\"Act\"}";

async fn act_ok(url: &MetricsUrl) -> Option<f64> {
    let body = crate::scrape(url).await.ok()?;
    Some(metric_value(&body, ACT_OK).unwrap_or(0.0))
}

/// Runs the kill/restart cycles under load; see the module docs for what is checked.
pub async fn fault_run(cfg: FaultRunConfig) -> anyhow::Result<FaultReport> {
    cfg.validate()?;
    let t0 = Instant::now();
    let backend_addr: SocketAddr = {
        let l = std::net::TcpListener::bind("127.0.0.1:0")?;
        l.local_addr()?
    };
    let addr_text = backend_addr.to_string();
    let backend_argv = substitute(&cfg.backend_cmd, &[("{addr}", &addr_text)]);
    let start_backend = || -> anyhow::Result<Proc> {
        let mut p = Proc::spawn(&backend_argv, None)?;
        p.wait_line("listening on", Duration::from_secs(30))?;
        Ok(p)
    };
    let mut backend = start_backend()?;
    let serve_argv = substitute(&cfg.serve_cmd, &[("{backend}", &addr_text)]);
    let mut serve = Proc::spawn(&serve_argv, cfg.serve_log.as_deref())?;
    let target: SocketAddr = serve
        .wait_line("listening on", Duration::from_secs(60))?
        .parse()
        .context("the middleware's `listening on` address")?;
    let metrics = parse_metrics_url(&serve.wait_line("metrics on", Duration::from_secs(10))?)?;

    // Wait for the middleware to describe the backend.
    let ready = Instant::now();
    while crate::probe_describe(target).await.is_err() {
        if ready.elapsed() > Duration::from_secs(30) {
            bail!("the middleware at {target} did not become ready in 30 s");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    let mut load = LoadConfig::new(target, Duration::from_secs(crate::MAX_DURATION_S as u64));
    load.episodes = cfg.episodes;
    load.episode_steps = 0;
    load.deadline = Some(cfg.deadline);
    load.frame = cfg.frame;
    load.metrics = Some(metrics.clone());
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let load_task = tokio::spawn(crate::run(load, async {
        let _ = stop_rx.await;
    }));

    let mut failures = Vec::new();
    let mut resumed = 0u32;
    let mut not_resumed = Vec::new();
    let mut crashes = 0u32;
    let mut middleware_exit = None;
    let mut done = 0u32;
    tokio::time::sleep(cfg.up).await;
    for cycle in 1..=cfg.restarts {
        backend.kill();
        tokio::time::sleep(cfg.down).await;
        let before = act_ok(&metrics).await.unwrap_or(0.0);
        backend = start_backend().with_context(|| format!("restart {cycle}"))?;
        let since = Instant::now();
        let mut back = false;
        while since.elapsed() < cfg.resume_timeout {
            if act_ok(&metrics).await.is_some_and(|n| n > before) {
                back = true;
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        if back {
            resumed += 1;
        } else {
            not_resumed.push(cycle);
        }
        if let Some(status) = serve.exited() {
            crashes += 1;
            middleware_exit = Some(status);
            failures.push(format!("the middleware exited during cycle {cycle}"));
            break;
        }
        done = cycle;
        tokio::time::sleep(cfg.up).await;
    }
    let _ = stop_tx.send(());
    let report = load_task.await.map_err(|e| anyhow!("load task: {e}"))??;
    if let Some(status) = serve.exited() {
        if middleware_exit.is_none() {
            crashes += 1;
            failures.push("the middleware exited during the run".into());
        }
        middleware_exit = Some(status);
    }
    serve.kill();
    backend.kill();

    let act = report.codes.get("act").cloned().unwrap_or_default();
    let count = |c: &str| act.get(c).copied().unwrap_or(0);
    let (ok, unavailable, deadline_exceeded) =
        (count("OK"), count("UNAVAILABLE"), count("DEADLINE_EXCEEDED"));
    let answered: u64 = act.values().sum();
    let other = answered - ok - unavailable - deadline_exceeded;
    let max_latency_ms = report.service_time.max_us as f64 / 1000.0;
    let limit = cfg.deadline + cfg.slack;
    if other > 0 {
        failures.push(format!(
            "{other} Act answers were neither OK, UNAVAILABLE nor DEADLINE_EXCEEDED: {:?}",
            report.sample_errors
        ));
    }
    if report.act_cancelled > 0 {
        failures.push(format!("{} Act calls were never answered", report.act_cancelled));
    }
    if !not_resumed.is_empty() {
        failures.push(format!("the episodes did not resume after cycles {not_resumed:?}"));
    }
    if max_latency_ms > limit.as_secs_f64() * 1000.0 {
        failures.push(format!("an answer took {max_latency_ms:.1} ms, over {limit:?}"));
    }
    if report.episodes_started != cfg.episodes as u64 {
        failures.push(format!(
            "{} episodes were opened for {} slots: some had to be reopened",
            report.episodes_started, cfg.episodes
        ));
    }
    if done < cfg.restarts && crashes == 0 {
        failures.push(format!("only {done} of {} cycles ran", cfg.restarts));
    }
    Ok(FaultReport {
        restarts: done,
        middleware_crashes: crashes,
        middleware_exit,
        resumed,
        not_resumed,
        sent: answered + report.act_cancelled,
        ok,
        unavailable,
        deadline_exceeded,
        other,
        unanswered: report.act_cancelled,
        deadline_ms: cfg.deadline.as_millis() as u64,
        max_latency_ms,
        episodes_started: report.episodes_started,
        episode_slots: cfg.episodes,
        elapsed_s: t0.elapsed().as_secs_f64(),
        passed: failures.is_empty(),
        failures,
        load: report,
    })
}

impl std::fmt::Display for FaultReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "ata fault run: {} backend kill/restart cycles in {:.1} s",
            self.restarts, self.elapsed_s
        )?;
        writeln!(f, "  middleware crashes   {}", self.middleware_crashes)?;
        writeln!(
            f,
            "  episodes resumed     after {} of {} restarts ({} episode slots, {} episodes opened)",
            self.resumed, self.restarts, self.episode_slots, self.episodes_started
        )?;
        writeln!(f, "  Act sent             {}", self.sent)?;
        writeln!(f, "    OK                 {}", self.ok)?;
        writeln!(f, "    UNAVAILABLE        {}", self.unavailable)?;
        writeln!(f, "    DEADLINE_EXCEEDED  {}", self.deadline_exceeded)?;
        writeln!(f, "    other              {}", self.other)?;
        writeln!(f, "    unanswered         {}", self.unanswered)?;
        writeln!(
            f,
            "  slowest answer       {:.1} ms (deadline {} ms)",
            self.max_latency_ms, self.deadline_ms
        )?;
        writeln!(
            f,
            "  p50 / p99            {:.2} / {:.2} ms",
            self.load.service_time.p50_us as f64 / 1e3,
            self.load.service_time.p99_us as f64 / 1e3
        )?;
        if self.passed {
            writeln!(f, "  PASS")
        } else {
            for e in &self.failures {
                writeln!(f, "  FAIL: {e}")?;
            }
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn substitution_and_metric_parsing() {
        let argv = vec!["ata".to_string(), "--backend".into(), "grpc://{backend}".into()];
        assert_eq!(substitute(&argv, &[("{backend}", "127.0.0.1:5")])[2], "grpc://127.0.0.1:5");
        let body = "# HELP x\nata_requests_total{code=\"OK\",method=\"Act\"} 42\nother 1\n";
        assert_eq!(metric_value(body, ACT_OK), Some(42.0));
        assert_eq!(metric_value(body, "missing"), None);
    }

    #[test]
    fn bounds_are_checked() {
        let mut c = FaultRunConfig::new(vec!["a".into()], vec!["b".into()]);
        assert!(c.validate().is_ok());
        c.restarts = MAX_RESTARTS + 1;
        assert!(c.validate().unwrap_err().to_string().contains("--restarts"));
        let empty = FaultRunConfig::new(Vec::new(), vec!["b".into()]);
        assert!(empty.validate().is_err());
    }
}
