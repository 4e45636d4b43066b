//! Hostile clients and hostile backends (docs/security.md): the middleware runs as its own
//! process (`ata-test-serve`, or the binary in `ATA_HOSTILE_SERVE` to measure another build),
//! and each attack asserts the answer and that the process is still alive, and prints its
//! figure: the middleware's peak RSS growth over the attack (VmHWM after resetting it through
//! /proc/PID/clear_refs) and its CPU time (/proc/PID/stat). Time is never asserted.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention, CameraSpec,
    PredictRequest, TokenLayout,
};
use ata_tests::*;
use bytes::{Buf, BufMut, Bytes};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Code;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};

const TOKEN: &str = "hostile-test-token";

/// The middleware as a child process; SIGKILLed on drop.
struct Served {
    child: Child,
    addr: SocketAddr,
    metrics: Option<SocketAddr>,
    view: Option<SocketAddr>,
    _dir: tempfile::TempDir,
}

impl Served {
    /// `ata serve` with `args` (under `prlimit --nofile=N` when `nofile` is set), stderr into
    /// a file (its size is a figure of the descriptor-limit test).
    fn spawn(args: &[&str], nofile: Option<u32>) -> Self {
        let bin = std::env::var("ATA_HOSTILE_SERVE")
            .unwrap_or_else(|_| env!("CARGO_BIN_EXE_ata-test-serve").to_string());
        let dir = tempfile::tempdir().unwrap();
        let log = std::fs::File::create(dir.path().join("stderr")).unwrap();
        let mut cmd = match nofile {
            Some(n) => {
                let mut c = Command::new("prlimit");
                c.arg(format!("--nofile={n}:{n}")).arg("--").arg(&bin);
                c
            }
            None => Command::new(&bin),
        };
        let wants_metrics = args.contains(&"--metrics-listen");
        let wants_view = args.contains(&"--view-listen");
        cmd.args(["--listen", "127.0.0.1:0"]);
        if !wants_metrics {
            cmd.args(["--metrics-listen", "off"]);
        }
        let mut child = cmd
            .args(args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .unwrap();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let (mut addr, mut metrics, mut view) = (None, None, None);
        while addr.is_none()
            || (wants_metrics && metrics.is_none())
            || (wants_view && view.is_none())
        {
            let mut line = String::new();
            assert!(out.read_line(&mut line).unwrap() > 0, "ata serve exited before listening");
            let at = |prefix: &str| {
                line.trim().strip_prefix(prefix).map(|a| {
                    a.trim_start_matches("http://")
                        .split('/')
                        .next()
                        .unwrap()
                        .parse::<SocketAddr>()
                        .unwrap()
                })
            };
            addr = addr.or(at("listening on "));
            metrics = metrics.or(at("metrics on "));
            view = view.or(at("live view on "));
        }
        std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
        Self { child, addr: addr.unwrap(), metrics, view, _dir: dir }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// A `/proc/PID/status` value, KiB (0 once the process is gone).
    fn status_kib(&self, key: &str) -> u64 {
        let s = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap_or_default();
        let line = s.lines().find(|l| l.starts_with(key));
        line.and_then(|l| l.split_whitespace().nth(1)?.parse().ok()).unwrap_or(0)
    }

    /// Resets the peak RSS to the current RSS; returns the current RSS, KiB.
    fn reset_peak(&self) -> u64 {
        let _ = std::fs::write(format!("/proc/{}/clear_refs", self.pid()), "5");
        self.status_kib("VmRSS:")
    }

    /// CPU time (user + system) so far.
    fn cpu(&self) -> Duration {
        let s = std::fs::read_to_string(format!("/proc/{}/stat", self.pid())).unwrap_or_default();
        let fields: Vec<&str> =
            s.rsplit_once(") ").map_or("", |f| f.1).split_whitespace().collect();
        let tick = |i: usize| fields.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
        Duration::from_millis((tick(11) + tick(12)) * 10)
    }

    fn log_bytes(&self) -> u64 {
        std::fs::metadata(self._dir.path().join("stderr")).unwrap().len()
    }

    async fn client(&self) -> Client {
        AtaServiceClient::new(connect(self.addr).await)
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20)
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Runs `attack` against `s`; prints its figure (peak RSS growth MiB, CPU s, the answer's
/// code and whether the process survived) before anything is asserted, and returns the
/// answer and the peak.
async fn measured<T, F: std::future::Future<Output = Result<T, tonic::Status>>>(
    s: &mut Served,
    name: &str,
    attack: F,
) -> (Result<T, tonic::Status>, f64) {
    let before = s.reset_peak();
    let cpu = s.cpu();
    let answer = attack.await;
    let alive = s.alive();
    let peak = if alive {
        s.status_kib("VmHWM:").saturating_sub(before) as f64 / 1024.0
    } else {
        f64::NAN
    };
    let cpu = if alive { s.cpu().saturating_sub(cpu).as_secs_f64() } else { f64::NAN };
    let code = answer.as_ref().map_or_else(|e| format!("{:?}", e.code()), |_| "Ok".into());
    eprintln!(
        "FIGURE {name}: +{peak:.1} MiB peak RSS, {cpu:.2} s CPU, answer {code}, {}",
        if alive { "alive" } else { "PROCESS DIED" }
    );
    (answer, peak)
}

/// Sends pre-encoded request bytes (a message the client could not afford to build).
#[derive(Clone, Default)]
struct Raw;

impl Codec for Raw {
    type Encode = Bytes;
    type Decode = Bytes;
    type Encoder = Raw;
    type Decoder = Raw;
    fn encoder(&mut self) -> Raw {
        Raw
    }
    fn decoder(&mut self) -> Raw {
        Raw
    }
}

impl Encoder for Raw {
    type Item = Bytes;
    type Error = tonic::Status;
    fn encode(&mut self, item: Bytes, buf: &mut EncodeBuf<'_>) -> Result<(), tonic::Status> {
        buf.put(item);
        Ok(())
    }
}

impl Decoder for Raw {
    type Item = Bytes;
    type Error = tonic::Status;
    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<Bytes>, tonic::Status> {
        Ok(Some(buf.copy_to_bytes(buf.remaining())))
    }
}

async fn raw_act(addr: SocketAddr, body: Bytes) -> tonic::Status {
    let mut grpc =
        tonic::client::Grpc::new(connect(addr).await).max_encoding_message_size(64 << 20);
    grpc.ready().await.unwrap();
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/ata.v1.AtaService/Act");
    grpc.unary(tonic::Request::new(body), path, Raw).await.unwrap_err()
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A stateless `ActRequest` whose observation holds `n` empty camera frames.
fn empty_frames(n: usize) -> Bytes {
    let mut out = vec![0x18, 0x00]; // step = 0
    out.push(0x12); // observation
    varint(2 * n as u64, &mut out);
    for _ in 0..n {
        out.extend_from_slice(&[0x0a, 0x00]);
    }
    Bytes::from(out)
}

#[tokio::test]
async fn amplification_is_refused_before_it_costs_memory() {
    let mut s = Served::spawn(&["--backend", "mock", "--preset", "none"], None);
    let mut client = s.client().await;
    client.describe(pb::DescribeRequest {}).await.unwrap();
    // 2M empty `cameras` entries: 4 MiB on the wire.
    let body = empty_frames(2 << 20);
    let addr = s.addr;
    let (status, peak) = measured(&mut s, "2M empty cameras (4 MiB)", async {
        Err::<(), _>(raw_act(addr, body).await)
    })
    .await;
    let status = status.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("cameras: more than 256"), "{}", status.message());
    assert!(peak < 128.0, "+{peak} MiB for a 4 MiB request");

    // Eight frames with unknown names, each a 57 KiB PNG of 4096 x 4096 pixels.
    let png = Bytes::from_static(include_bytes!("fixtures/solid-4096.png"));
    let frame = |i: usize| pb::CameraFrame {
        name: format!("cam{i}"),
        image: Some(pb::Image {
            encoding: pb::ImageEncoding::Png as i32,
            data: png.clone(),
            ..Default::default()
        }),
        params: None,
    };
    let obs = pb::Observation { cameras: (0..8).map(frame).collect(), ..Default::default() };
    let act = pb::ActRequest { observation: Some(obs), step: Some(0), ..Default::default() };
    let (e, peak) = measured(&mut s, "8 unknown 4096² PNG frames", client.act(act.clone())).await;
    let e = e.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("unknown camera \"cam0\""), "{}", e.message());
    assert!(peak < 64.0, "+{peak} MiB");
    // The same frame under a known name whose declared size does not fit: refused from the
    // header, not decoded.
    let mut known = act.clone();
    let obs = known.observation.as_mut().unwrap();
    obs.cameras.truncate(1);
    obs.cameras[0].name = "agentview".into();
    let (e, peak) = measured(&mut s, "one 4096² PNG for a 224² camera", client.act(known)).await;
    let e = e.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("4096x4096 but the backend expects 224x224"), "{}", e.message());
    assert!(peak < 64.0, "+{peak} MiB");

    // Duplicated guided cameras in overrides: 1000 (past the wire limit) and 2.
    for n in [1000, 2] {
        let names = pb::CameraList { names: vec!["agentview".into(); n] };
        let overrides = pb::GuidanceOverrides { cameras: Some(names), ..Default::default() };
        let act = pb::ActRequest {
            observation: Some(observation(1)),
            step: Some(0),
            overrides: Some(overrides),
            ..Default::default()
        };
        let name = format!("overrides.cameras = [agentview] x {n}");
        let (e, peak) = measured(&mut s, &name, client.act(act)).await;
        let e = e.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains("cameras"), "{}", e.message());
        assert!(peak < 64.0, "+{peak} MiB");
    }
    // Still serving the honest.
    let ok =
        pb::ActRequest { observation: Some(observation(2)), step: Some(0), ..Default::default() };
    client.act(ok).await.unwrap();
    assert!(s.alive());
}

#[tokio::test]
async fn echoed_input_is_cut_and_bad_enums_and_images_are_refused() {
    let mut s = Served::spawn(&["--backend", "mock", "--preset", "none"], None);
    let mut client = s.client().await;
    let end = pb::EndEpisodeRequest { episode_id: "x".repeat(100_000) };
    let e = client.end_episode(end).await.unwrap_err();
    eprintln!("FIGURE 100 KB episode id: {:?}, {} bytes of message", e.code(), e.message().len());
    assert_eq!(e.code(), Code::NotFound, "{e:?}");
    assert!(e.message().len() < 1100, "{} bytes", e.message().len());
    let mut act =
        pb::ActRequest { observation: Some(observation(1)), step: Some(0), ..Default::default() };
    act.observation.as_mut().unwrap().cameras[0].name = "n".repeat(1 << 20);
    let e = client.act(act).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
    assert!(e.message().len() < 1100);
    let start = |o: pb::GuidanceOverrides| pb::StartEpisodeRequest { overrides: Some(o) };
    for (o, field) in [
        (pb::GuidanceOverrides { fail_mode: 99, ..Default::default() }, "fail_mode"),
        (
            pb::GuidanceOverrides { attention_freq: Some("0".into()), ..Default::default() },
            "attention_freq",
        ),
        (
            pb::GuidanceOverrides { preset: Some("p".repeat(1 << 20)), ..Default::default() },
            "preset",
        ),
    ] {
        let r = client.start_episode(start(o)).await;
        eprintln!("FIGURE overrides.{field}: {:?}", r.as_ref().map(|_| ()).map_err(|e| e.code()));
        let e = r.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().starts_with(&format!("overrides.{field}")), "{}", e.message());
        assert!(e.message().len() < 1100);
    }
    // A 16-bit PNG and a JPEG cut in half.
    let mut png16 = Vec::new();
    let img =
        image::ImageBuffer::<image::Rgb<u16>, _>::from_pixel(224, 224, image::Rgb([9u16, 9, 9]));
    image::DynamicImage::ImageRgb16(img)
        .write_to(&mut std::io::Cursor::new(&mut png16), image::ImageFormat::Png)
        .unwrap();
    let jpeg = encoded(W, W, pattern(W, W, 3), image::ImageFormat::Jpeg).data;
    let half = jpeg.slice(..jpeg.len() / 2);
    for (encoding, data, says) in [
        (pb::ImageEncoding::Png, Bytes::from(png16), "only 8-bit PNGs"),
        (pb::ImageEncoding::Jpeg, half, "EOI"),
    ] {
        let mut obs = observation(1);
        obs.cameras[0].image =
            Some(pb::Image { encoding: encoding as i32, data, ..Default::default() });
        let act = pb::ActRequest { observation: Some(obs), step: Some(0), ..Default::default() };
        let r = client.act(act).await;
        eprintln!("FIGURE {says}: {:?}", r.as_ref().map(|_| ()).map_err(|e| e.code()));
        let e = r.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains(says), "{}", e.message());
    }
    assert!(s.alive());
}

async fn http(addr: SocketAddr, path: &str, auth: Option<&str>) -> (u16, String) {
    let mut c = tokio::net::TcpStream::connect(addr).await.unwrap();
    let auth = auth.map(|a| format!("Authorization: {a}\r\n")).unwrap_or_default();
    let req = format!("GET {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n");
    c.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    c.read_to_string(&mut out).await.unwrap();
    let code = out.split_whitespace().nth(1).unwrap().parse().unwrap();
    (code, out)
}

#[tokio::test]
async fn with_auth_on_the_view_and_metrics_need_the_token_and_ids_are_not_episode_ids() {
    let dir = tempfile::tempdir().unwrap();
    let token = dir.path().join("token");
    std::fs::write(&token, TOKEN).unwrap();
    let args = [
        "--backend",
        "mock",
        "--preset",
        "none",
        "--auth-token-file",
        token.to_str().unwrap(),
        "--metrics-listen",
        "127.0.0.1:0",
        "--view-listen",
        "127.0.0.1:0",
    ];
    let mut s = Served::spawn(&args, None);
    let (metrics, view) = (s.metrics.unwrap(), s.view.unwrap());
    let bearer = format!("Bearer {TOKEN}");
    for (addr, path) in [(metrics, "/metrics"), (view, "/"), (view, "/api/episodes")] {
        assert_eq!(http(addr, path, None).await.0, 401, "{path}");
        assert_eq!(http(addr, path, Some("Bearer nope")).await.0, 401, "{path}");
        assert_eq!(http(addr, path, Some(&bearer)).await.0, 200, "{path}");
    }
    assert_eq!(http(metrics, "/healthz", None).await.0, 200);
    let mut client = s.client().await;
    let mut start = tonic::Request::new(pb::StartEpisodeRequest::default());
    start.metadata_mut().insert("authorization", bearer.parse().unwrap());
    let id = client.start_episode(start).await.unwrap().into_inner().episode_id;
    let mut act = tonic::Request::new(pb::ActRequest {
        episode_id: id.clone(),
        observation: Some(observation(1)),
        ..Default::default()
    });
    act.metadata_mut().insert("authorization", bearer.parse().unwrap());
    client.act(act).await.unwrap();
    let page = http(view, "/api/episodes", Some(&bearer)).await.1;
    assert!(!page.contains(&id), "the view shows the episode id");
    assert!(page.contains("\"id\":\""), "{page}");
    // Refused calls are counted.
    let e = client.describe(pb::DescribeRequest {}).await.unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated);
    let text = http(metrics, "/metrics", Some(&bearer)).await.1;
    assert!(
        text.lines().any(|l| l.starts_with("ata_requests_total")
            && l.contains("UNAUTHENTICATED")
            && l.contains("AtaService")),
        "{text}"
    );
    assert!(s.alive());
}

/// A backend whose description and attention replies are chosen by the test.
struct Hostile {
    grid: u32,
    heads: u32,
}

#[async_trait::async_trait]
impl Backend for Hostile {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        let spec = CameraSpec {
            name: "agentview".into(),
            width: 0,
            height: 0,
            tokens: TokenLayout { grid_rows: self.grid, grid_cols: self.grid, token_offset: 1 },
            required: true,
        };
        Ok(BackendInfo {
            name: "hostile".into(),
            version: "1".into(),
            num_layers: 4,
            cameras: vec![spec],
            action_dim: 7,
            action_horizon: 1,
            supports_attention: true,
            supports_per_head: false,
        })
    }

    async fn predict(&self, _: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        Ok(ActionChunk { horizon: 1, dim: 7, values: vec![0.0; 7] })
    }

    async fn attention(
        &self,
        _: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        let a = CameraAttention {
            camera: "agentview".into(),
            heads: self.heads,
            grid_rows: self.grid,
            grid_cols: self.grid,
            values: Vec::new(),
        };
        Ok(vec![a])
    }
}

async fn hostile_backend(grid: u32, heads: u32) -> (SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let backend: Arc<dyn Backend> = Arc::new(Hostile { grid, heads });
    tokio::spawn(ata_backend_grpc::serve_backend(listener, backend, Default::default(), async {
        let _ = rx.await;
    }));
    (addr, tx)
}

#[tokio::test]
async fn no_backend_reply_crashes_the_middleware() {
    // 2^24 x 2^24 tokens declared, and attention whose 2^16 heads x rows x cols wraps to 0.
    for (grid, heads, case) in
        [(1u32 << 24, 1u32 << 16, "2^24 grid, wrapping heads"), (16, u32::MAX, "u32::MAX heads")]
    {
        let (backend, _stop) = hostile_backend(grid, heads).await;
        let target = format!("grpc://{backend}");
        let args =
            ["--backend", &target, "--preset", "none", "--attention-freq", "1", "--layer", "0"];
        let mut s = Served::spawn(&args, None);
        let mut client = s.client().await;
        let mut obs = observation(1);
        obs.cameras.truncate(1);
        let act = pb::ActRequest { observation: Some(obs), step: Some(0), ..Default::default() };
        let (answer, _) = measured(&mut s, &format!("hostile backend: {case}"), async {
            for _ in 0..50 {
                match client.act(act.clone()).await {
                    Err(e) if e.code() == Code::Unavailable && !e.message().contains("limit") => {
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                    r => return r.map(|r| r.into_inner()),
                }
            }
            Err(tonic::Status::unavailable("never described"))
        })
        .await;
        match answer {
            Err(e) => {
                assert_eq!(e.code(), Code::Unavailable, "{e:?}");
                assert!(e.message().contains("limit is 65536"), "{}", e.message());
            }
            Ok(r) => {
                let s = &r.guidance.unwrap().strategies[0];
                assert_eq!(s.reason_code, "bad_attention", "{s:?}");
            }
        }
        assert!(s.alive(), "{case}: the middleware died");
    }
}

#[tokio::test]
async fn at_the_descriptor_limit_accepting_backs_off_and_service_resumes() {
    let s = Served::spawn(&["--backend", "mock", "--preset", "none"], Some(64));
    let mut client = s.client().await;
    client.describe(pb::DescribeRequest {}).await.unwrap();
    // Hold more connections than descriptors are left (none sends the HTTP/2 preface).
    let mut held = Vec::new();
    for _ in 0..100 {
        held.push(std::net::TcpStream::connect(s.addr).unwrap());
    }
    let (log, cpu, wall) = (s.log_bytes(), s.cpu(), Instant::now());
    std::thread::sleep(Duration::from_secs(2));
    let share = (s.cpu() - cpu).as_secs_f64() / wall.elapsed().as_secs_f64();
    let logged = s.log_bytes() - log;
    eprintln!(
        "FIGURE at the descriptor limit: {:.0} % of a core, {logged} bytes of log in 2 s",
        share * 100.0
    );
    assert!(share < 0.25, "{share}");
    assert!(logged < 4096, "{logged} bytes logged");
    drop(held);
    // Service resumes by itself.
    let mut fresh = s.client().await;
    let mut ok = false;
    for _ in 0..100 {
        if fresh.describe(pb::DescribeRequest {}).await.is_ok() {
            ok = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert!(ok, "no service after the connections closed");
    let mut buf = [0u8; 1];
    let mut silent = std::net::TcpStream::connect(s.addr).unwrap();
    silent.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let closed_after = Instant::now();
    // The server's SETTINGS frame comes first; then nothing until it closes the connection.
    while matches!(silent.read(&mut buf), Ok(n) if n > 0) {}
    eprintln!(
        "FIGURE silent gRPC connection closed after {:.1} s",
        closed_after.elapsed().as_secs_f64()
    );
}
