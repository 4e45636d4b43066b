//! Shared helpers for the middleware integration tests: servers on loopback sockets, test
//! observations, and the expected guided frames computed with the guidance core.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use ata_backend_core::{Backend, Observation, RgbImage};
use ata_backend_grpc::DecodeLimits;
use ata_backend_mock::{MockBackend, MockConfig, mock_actions};
use ata_guidance::{
    ActionCone, AttentionGrid, AttentionMap, DEFAULT_BACKGROUND, MaskOutcome, action_mask,
    attention_mask, blend,
};
use ata_proto::convert::observation_from_proto;
use ata_server::{Config, RunningServer};
use bytes::Bytes;
use tonic::transport::{Channel, Endpoint};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

pub use ata_proto::v1 as pb;
pub use pb::ata_service_client::AtaServiceClient;

/// The controller-side client.
pub type Client = AtaServiceClient<Channel>;

/// Model input size of the default mock cameras.
pub const W: u32 = 224;

/// A middleware on a loopback port with a client connected to it.
pub struct Harness {
    pub server: RunningServer,
    pub client: Client,
    pub channel: Channel,
}

/// Loopback ports chosen by the OS, fast health checks, no default guidance.
pub fn test_config() -> Config {
    let mut c = Config {
        listen: "127.0.0.1:0".parse().unwrap(),
        metrics_listen: "127.0.0.1:0".into(),
        health_interval_ms: 50,
        ..Config::default()
    };
    c.guidance.preset = "none".into();
    c
}

/// A recording in-process mock with the default config.
pub fn mock() -> Arc<MockBackend> {
    mock_with(MockConfig::default())
}

/// A recording in-process mock.
pub fn mock_with(config: MockConfig) -> Arc<MockBackend> {
    let m = Arc::new(MockBackend::new(config));
    m.control().set_recording(true);
    m
}

/// A channel to `addr`.
pub async fn connect(addr: SocketAddr) -> Channel {
    Endpoint::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap()
}

/// Starts the middleware with `backend` and connects a client.
pub async fn start(config: Config, backend: Arc<dyn Backend>) -> Harness {
    let server = ata_server::start(config, backend).await.unwrap();
    let channel = connect(server.addr).await;
    let client = AtaServiceClient::new(channel.clone())
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    Harness { server, client, channel }
}

/// A deterministic, non-uniform RGB pattern.
pub fn pattern(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let mut v = Vec::with_capacity((w * h * 3) as usize);
    for r in 0..h {
        for c in 0..w {
            v.push((r * 7 + c * 3 + u32::from(seed)) as u8);
            v.push((r * 5 + u32::from(seed) * 3) as u8);
            v.push((c * 11 + r) as u8);
        }
    }
    v
}

/// A raw RGB8 wire image.
pub fn raw(w: u32, h: u32, data: Vec<u8>) -> pb::Image {
    pb::Image {
        encoding: pb::ImageEncoding::RawRgb8 as i32,
        width: w,
        height: h,
        data: Bytes::from(data),
    }
}

/// An encoded wire image (`format` = PNG or JPEG).
pub fn encoded(w: u32, h: u32, data: Vec<u8>, format: image::ImageFormat) -> pb::Image {
    let img = image::RgbImage::from_raw(w, h, data).unwrap();
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(&mut std::io::Cursor::new(&mut out), format)
        .unwrap();
    let encoding = match format {
        image::ImageFormat::Png => pb::ImageEncoding::Png,
        _ => pb::ImageEncoding::Jpeg,
    };
    pb::Image { encoding: encoding as i32, width: 0, height: 0, data: Bytes::from(out) }
}

/// A camera 1 m above the origin looking straight down (OpenCV axes: camera x = world x,
/// camera y = world −y, forward = world −z), f = 200 px, principal point at the centre.
pub fn overhead_params(transform: pb::ImageTransform) -> pb::CameraParams {
    pb::CameraParams {
        intrinsics: Some(pb::Intrinsics { fx: 200.0, fy: 200.0, cx: 112.0, cy: 112.0 }),
        camera_to_world: vec![
            1.0, 0.0, 0.0, 0.0, //
            0.0, -1.0, 0.0, 0.0, //
            0.0, 0.0, -1.0, 1.0, //
            0.0, 0.0, 0.0, 1.0,
        ],
        image_transform: transform as i32,
    }
}

/// The gripper 0.3 m above the table, its tool +z axis turned to world +x (in view).
pub fn eef_pose() -> pb::EefPose {
    pb::EefPose {
        position: Some(pb::Vec3 { x: 0.05, y: 0.02, z: 0.3 }),
        orientation: Some(pb::eef_pose::Orientation::AxisAngle(pb::Vec3 {
            x: 0.0,
            y: std::f64::consts::FRAC_PI_2,
            z: 0.0,
        })),
    }
}

/// Two cameras (`agentview` with params, `wrist` without), an instruction and the EEF pose;
/// pixels depend on `seed`.
pub fn observation(seed: u8) -> pb::Observation {
    pb::Observation {
        cameras: vec![
            pb::CameraFrame {
                name: "agentview".into(),
                image: Some(raw(W, W, pattern(W, W, seed))),
                params: Some(overhead_params(pb::ImageTransform::Rot180)),
            },
            pb::CameraFrame {
                name: "wrist".into(),
                image: Some(raw(W, W, pattern(W, W, seed.wrapping_add(100)))),
                params: None,
            },
        ],
        instruction: "put the red block on the plate".into(),
        state: Some(pb::RobotState {
            eef: Some(eef_pose()),
            gripper: vec![0.04, -0.04],
            ..Default::default()
        }),
    }
}

/// The observation as the middleware decodes it.
pub fn decode(obs: &pb::Observation) -> Observation {
    observation_from_proto(obs.clone(), &DecodeLimits::default()).unwrap()
}

/// The frame the backend must receive for `camera` after the given strategies, computed with
/// the guidance core directly (attention from the mock's known pattern, then the action cone).
pub fn expected_frame(
    mock: &MockBackend,
    obs: &Observation,
    camera: &str,
    attention: bool,
    action: Option<&ActionCone>,
) -> RgbImage {
    expected_frame_with(mock, obs, camera, attention.then_some(AttentionMap::Raw), action)
}

/// [`expected_frame`] with the attention mask built from `attention`'s map of the grid.
pub fn expected_frame_with(
    mock: &MockBackend,
    obs: &Observation,
    camera: &str,
    attention: Option<AttentionMap>,
    action: Option<&ActionCone>,
) -> RgbImage {
    let cam = obs.camera(camera).unwrap();
    let (w, h) = (cam.image.width(), cam.image.height());
    let mut frame = cam.image.to_frame().unwrap();
    if let Some(map) = attention {
        let spec = mock.config().cameras.iter().find(|c| c.name == camera).unwrap();
        let values = mock.attention_values(camera, 1).unwrap();
        let grid =
            AttentionGrid::from_heads(1, spec.grid_rows as usize, spec.grid_cols as usize, &values)
                .unwrap();
        match attention_mask(&map.apply(grid), w, h).unwrap() {
            MaskOutcome::Applied(m) => blend(&mut frame, &m, DEFAULT_BACKGROUND).unwrap(),
            MaskOutcome::NotApplicable(n) => panic!("attention not applicable: {n}"),
        }
    }
    if let Some(cone) = action {
        let eef = obs.state.eef.as_ref().unwrap();
        match action_mask(eef, cone, cam.camera.as_ref().unwrap(), w, h).unwrap() {
            MaskOutcome::Applied(m) => blend(&mut frame, &m, DEFAULT_BACKGROUND).unwrap(),
            MaskOutcome::NotApplicable(n) => panic!("action not applicable: {n}"),
        }
    }
    RgbImage::from_frame(frame)
}

/// `obs` with `camera`'s frame replaced.
pub fn with_frame(obs: &Observation, camera: &str, image: RgbImage) -> Observation {
    let mut o = obs.clone();
    o.camera_mut(camera).unwrap().image = image;
    o
}

/// What the default mock answers for `obs`.
pub fn expected_actions(obs: &Observation) -> Vec<f32> {
    mock_actions(obs, 8, 7)
}

/// The paper's default cone (150°, 0.1 m, tool +z).
pub fn default_cone() -> ActionCone {
    ActionCone::along_z(0.1).unwrap()
}

/// The health of `service` ("" = whole server); `None` when the call itself fails.
pub async fn health(channel: &Channel, service: &str) -> Option<ServingStatus> {
    let mut c = HealthClient::new(channel.clone());
    let r = c.check(HealthCheckRequest { service: service.into() }).await.ok()?;
    ServingStatus::try_from(r.into_inner().status).ok()
}

/// Polls until `service` reports `want` (no time assertion: it only has to happen; gives up
/// after ~20 s so a broken build fails instead of hanging).
pub async fn wait_health(channel: &Channel, service: &str, want: ServingStatus) {
    for _ in 0..2000 {
        if health(channel, service).await == Some(want) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("health of {service:?} never became {want:?}");
}

/// A free loopback port (bound, then released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A server running as a child process that printed `listening on WHERE` on its first stdout
/// line; SIGKILLed and reaped on drop.
pub struct ListeningProcess {
    child: Child,
    name: String,
    /// What followed `listening on ` (an address, or `unix://PATH`).
    pub at: String,
}

impl ListeningProcess {
    /// Starts `binary args...` (logging at `warn`) and waits for its `listening on` line.
    pub fn spawn(name: &str, binary: &str, args: &[String]) -> Self {
        let mut child = Command::new(binary)
            .args(args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name} ({binary}): {e}"));
        let mut stdout = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        let at = line
            .trim()
            .strip_prefix("listening on ")
            .unwrap_or_else(|| panic!("{name} said {line:?}"))
            .to_string();
        // Keep draining what it prints next: a closed pipe would make its later writes fail.
        std::thread::spawn(move || std::io::copy(&mut stdout, &mut std::io::sink()));
        Self { child, name: name.to_string(), at }
    }

    /// SIGKILL and reap.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        eprintln!("killed {}", self.name);
    }

    /// The exit status if it has exited (see [`Child::try_wait`]).
    pub fn try_wait(&mut self) -> std::io::Result<Option<std::process::ExitStatus>> {
        self.child.try_wait()
    }
}

impl Drop for ListeningProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The standalone mock backend running as a child process on a TCP address.
pub struct MockProcess {
    process: ListeningProcess,
    pub addr: SocketAddr,
}

impl MockProcess {
    /// Starts `binary --listen addr` and waits for its `listening on` line.
    pub fn spawn(binary: &str, addr: SocketAddr) -> Self {
        let process =
            ListeningProcess::spawn("mock backend", binary, &["--listen".into(), addr.to_string()]);
        Self { process, addr }
    }

    /// SIGKILL and reap.
    pub fn kill(&mut self) {
        self.process.kill();
    }
}

/// The mock policy served as `ata.v1.PolicyBackend` over TLS on a loopback port until the
/// returned sender fires (or is dropped); the handle yields the server's result.
pub fn serve_mock_backend_tls(
    tls: tonic::transport::ServerTlsConfig,
) -> (
    SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
) {
    let backend = Arc::new(MockBackend::new(MockConfig::default()));
    let listener = ata_backend_grpc::net::bind("127.0.0.1:0".parse().unwrap()).unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let served = tokio::spawn(
        ata_backend_grpc::server_builder()
            .tls_config(tls)
            .unwrap()
            .add_service(ata_backend_grpc::policy_backend_server(backend, DecodeLimits::default()))
            .serve_with_incoming_shutdown(ata_backend_grpc::incoming(listener), async {
                let _ = stop_rx.await;
            }),
    );
    (addr, stop_tx, served)
}

/// Reads `http://addr/path` with a bare HTTP/1.1 GET.
pub async fn http_get(addr: SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

/// A self-signed certificate authority named `name`, generated for a test.
pub fn test_ca(name: &str) -> rcgen::CertifiedIssuer<'static, rcgen::KeyPair> {
    let mut params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    params.distinguished_name.push(rcgen::DnType::CommonName, name);
    rcgen::CertifiedIssuer::self_signed(params, rcgen::KeyPair::generate().unwrap()).unwrap()
}

/// A certificate for `names` signed by `issuer`: `(certificate PEM, private key PEM)`.
pub fn test_leaf(
    issuer: &rcgen::CertifiedIssuer<'static, rcgen::KeyPair>,
    names: &[&str],
) -> (String, String) {
    let key = rcgen::KeyPair::generate().unwrap();
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    let cert = rcgen::CertificateParams::new(names).unwrap().signed_by(&key, issuer).unwrap();
    (cert.pem(), key.serialize_pem())
}
