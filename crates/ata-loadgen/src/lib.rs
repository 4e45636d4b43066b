//! Load generator for the ata middleware (`AtaService`), loopback targets only.
//!
//! [`Args`] are the command-line options, [`LoadConfig::from_args`] validates them and
//! [`run`] drives the load and returns a [`Report`] (printed with `Display` or as JSON).
//! [`faultrun`] kills and restarts a backend process under that load (`ata-fault-run`).

pub mod faultrun;

mod config;
mod report;

pub use config::*;
pub use report::*;

use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use ata_proto::v1 as pb;
use bytes::Bytes;
use hdrhistogram::Histogram;
use pb::ata_service_client::AtaServiceClient;
use tokio::sync::watch;
use tonic::transport::{Channel, Endpoint};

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
