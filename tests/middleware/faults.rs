//! Faults: a probe that errors, hangs or answers a malformed grid (wrong size, NaN, a missing
//! camera) under fail-open and fail-closed, counted in `/metrics`; a predict that hangs, in
//! process and behind gRPC, answered DEADLINE_EXCEEDED within the caller's deadline (which
//! reaches the remote backend as its own `grpc-timeout`) without losing the episode's step or
//! taking the middleware down.
#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention,
    PredictRequest,
};
use ata_backend_mock::MockBackend;
use ata_tests::*;
use tonic::Code;
use tonic_health::pb::health_check_response::ServingStatus;

/// What the wrapped mock does wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    None,
    /// The grid has one row too many.
    WrongSize,
    /// One value is NaN.
    Nan,
    /// The probe answers for no camera.
    MissingCamera,
    /// The probe never answers.
    HangAttention,
    /// Predict never answers.
    HangPredict,
}

/// The mock policy with injectable faults.
struct Faulty {
    inner: Arc<MockBackend>,
    fault: Mutex<Fault>,
}

impl Faulty {
    fn new() -> Arc<Self> {
        Arc::new(Self { inner: mock(), fault: Mutex::new(Fault::None) })
    }

    fn set(&self, f: Fault) {
        *self.fault.lock().unwrap() = f;
    }

    fn get(&self) -> Fault {
        *self.fault.lock().unwrap()
    }
}

#[async_trait::async_trait]
impl Backend for Faulty {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        self.inner.info().await
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        if self.get() == Fault::HangPredict {
            std::future::pending::<()>().await;
        }
        self.inner.predict(request).await
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        let fault = self.get();
        if fault == Fault::HangAttention {
            std::future::pending::<()>().await;
        }
        let mut grids = self.inner.attention(request).await?;
        match fault {
            Fault::WrongSize => {
                for g in &mut grids {
                    g.grid_rows += 1;
                    g.values.extend(std::iter::repeat_n(0.5, g.grid_cols as usize));
                }
            }
            Fault::Nan => grids[0].values[3] = f32::NAN,
            Fault::MissingCamera => grids.clear(),
            _ => {}
        }
        Ok(grids)
    }
}

fn guided(step: u64, fail_mode: pb::FailMode) -> pb::ActRequest {
    pb::ActRequest {
        observation: Some(observation(step as u8)),
        step: Some(step),
        overrides: Some(pb::GuidanceOverrides {
            attention_freq: Some("1".into()),
            fail_mode: fail_mode as i32,
            probe_budget_ms: Some(150),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn metric(text: &str, name: &str) -> u64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse::<f64>().ok()))
        .map_or(0, |v| v as u64)
}

#[tokio::test]
async fn malformed_or_hanging_probe_fails_open_or_closed_and_is_counted() {
    let backend = Faulty::new();
    let mut h = start(test_config(), backend.clone()).await;
    let cases = [
        (Fault::WrongSize, "bad_attention", Code::Internal, "announced"),
        (Fault::Nan, "bad_attention", Code::Internal, "NaN"),
        (Fault::MissingCamera, "bad_attention", Code::Internal, "no attention returned"),
        (Fault::HangAttention, "probe_timeout", Code::DeadlineExceeded, "budget of 150 ms"),
    ];
    let mut step = 0;
    for (fault, reason, closed_code, closed_text) in cases {
        backend.set(fault);
        // Open: the raw frame reaches the policy, the report says why, the call succeeds.
        let reply = h.client.act(guided(step, pb::FailMode::Open)).await.unwrap().into_inner();
        let s = &reply.guidance.unwrap().strategies[0];
        assert_eq!(
            (s.outcome, s.reason_code.as_str()),
            (pb::Outcome::FailedOpen as i32, reason),
            "{fault:?}: {}",
            s.reason
        );
        let got = backend.inner.control().received().pop().unwrap();
        let raw = decode(&observation(step as u8));
        assert_eq!(got.observation.cameras[0].image, raw.cameras[0].image, "{fault:?}");
        assert_eq!(got.context.step, step);
        step += 1;
        // Closed: the call fails with the class of the fault and says what it was.
        let e = h.client.act(guided(step, pb::FailMode::Closed)).await.unwrap_err();
        assert_eq!(e.code(), closed_code, "{fault:?}: {}", e.message());
        assert!(e.message().contains(closed_text), "{fault:?}: {}", e.message());
        assert!(e.message().contains("fail_mode = closed"), "{}", e.message());
        step += 1;
    }
    backend.set(Fault::None);
    let reply = h.client.act(guided(step, pb::FailMode::Closed)).await.unwrap().into_inner();
    assert_eq!(reply.guidance.unwrap().strategies[0].outcome, pb::Outcome::Applied as i32);

    let m = http_get(h.server.metrics_addr.unwrap(), "/metrics").await;
    assert_eq!(metric(&m, "ata_fail_open_total{reason=\"bad_attention\"}"), 3, "{m}");
    assert_eq!(metric(&m, "ata_fail_open_total{reason=\"probe_timeout\"}"), 1, "{m}");
    assert_eq!(metric(&m, "ata_requests_total{code=\"INTERNAL\",method=\"Act\"}"), 3, "{m}");
    assert_eq!(metric(&m, "ata_requests_total{code=\"DEADLINE_EXCEEDED\",method=\"Act\"}"), 1);
    assert_eq!(metric(&m, "ata_requests_total{code=\"OK\",method=\"Act\"}"), 5, "{m}");
    h.server.stop().await.unwrap();
}

fn with_deadline<T>(message: T, deadline: Duration) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    r.set_timeout(deadline);
    r
}

fn act(episode_id: &str, seed: u8) -> pb::ActRequest {
    pb::ActRequest {
        episode_id: episode_id.into(),
        observation: Some(observation(seed)),
        ..Default::default()
    }
}

/// Generous for a loaded 2-core CI machine; the point is "bounded", not "fast".
const SLACK: Duration = Duration::from_millis(250);

#[tokio::test]
async fn hanging_in_process_predict_answers_deadline_exceeded_and_keeps_the_step() {
    let backend = Faulty::new();
    let mut h = start(test_config(), backend.clone()).await;
    let id = h.client.start_episode(pb::StartEpisodeRequest::default()).await.unwrap();
    let id = id.into_inner().episode_id;
    let r = h.client.act(act(&id, 0)).await.unwrap().into_inner();
    assert_eq!(r.guidance.unwrap().step, 0);

    backend.set(Fault::HangPredict);
    let deadline = Duration::from_millis(400);
    let mut hung = h.client.clone();
    let hung_id = id.clone();
    let t0 = Instant::now();
    let call = tokio::spawn(async move {
        let e = hung.act(with_deadline(act(&hung_id, 1), deadline)).await.unwrap_err();
        (e, t0.elapsed())
    });
    // The middleware keeps serving while a call hangs.
    tokio::time::sleep(Duration::from_millis(50)).await;
    h.client.describe(pb::DescribeRequest {}).await.unwrap();
    assert_eq!(health(&h.channel, "").await, Some(ServingStatus::Serving));
    let (e, elapsed) = call.await.unwrap();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{}", e.message());
    assert!(e.message().contains("deadline of 400 ms"), "{}", e.message());
    assert!(elapsed < deadline + SLACK, "answered after {elapsed:?}");
    assert!(elapsed >= deadline - Duration::from_millis(20), "answered after {elapsed:?}");

    // The step was not consumed: the retry is step 1.
    backend.set(Fault::None);
    let r = h.client.act(with_deadline(act(&id, 1), deadline)).await.unwrap().into_inner();
    assert_eq!(r.guidance.unwrap().step, 1);
    let s = h.client.end_episode(pb::EndEpisodeRequest { episode_id: id }).await.unwrap();
    let s = s.into_inner().summary.unwrap();
    assert_eq!((s.steps, s.errors), (2, 1));
    h.server.stop().await.unwrap();
}

/// The mock as a remote policy, recording the deadline each Predict arrives with (what the
/// `grpc-timeout` it was sent leaves, as `BackendService` hands it to the backend).
struct DeadlineRecorder {
    inner: Arc<MockBackend>,
    seen: Mutex<Vec<Option<Duration>>>,
}

#[async_trait::async_trait]
impl Backend for DeadlineRecorder {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        self.inner.info().await
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        self.seen.lock().unwrap().push(ata_backend_grpc::deadline::remaining());
        self.inner.predict(request).await
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        self.inner.attention(request).await
    }
}

/// Serves `mock` as `ata.v1.PolicyBackend` on a loopback port.
async fn recording_backend(
    mock: Arc<MockBackend>,
) -> (SocketAddr, Arc<DeadlineRecorder>, tokio::sync::oneshot::Sender<()>) {
    let listener = ata_backend_grpc::net::bind("127.0.0.1:0".parse().unwrap()).unwrap();
    let addr = listener.local_addr().unwrap();
    let recorder = Arc::new(DeadlineRecorder { inner: mock, seen: Mutex::new(Vec::new()) });
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(ata_backend_grpc::serve_backend(
        listener,
        recorder.clone(),
        ata_backend_grpc::DecodeLimits::default(),
        async {
            let _ = stop_rx.await;
        },
    ));
    (addr, recorder, stop_tx)
}

#[tokio::test]
async fn remote_hanging_backend_gets_the_callers_deadline() {
    let mock = mock();
    let (addr, seen, stop) = recording_backend(mock.clone()).await;
    let mut config = test_config();
    config.backend = format!("grpc://{addr}");
    // The backend's own per-call timeout is far longer than the caller's deadline.
    config.backend_timeout_ms = 20_000;
    config.backend_retries = 3;
    let remote = ata_server::backend_from_config(&config).unwrap();
    let mut h = start(config, remote).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    let id = h.client.start_episode(pb::StartEpisodeRequest::default()).await.unwrap();
    let id = id.into_inner().episode_id;

    // Without a caller deadline, the backend's own timeout is sent.
    h.client.act(act(&id, 0)).await.unwrap();
    let first = seen.seen.lock().unwrap().pop().flatten().unwrap();
    assert!(first > Duration::from_secs(19) && first <= Duration::from_secs(20), "{first:?}");

    let ctl = mock.control();
    ctl.hold();
    let deadline = Duration::from_millis(500);
    let t0 = Instant::now();
    let e = h.client.act(with_deadline(act(&id, 1), deadline)).await.unwrap_err();
    let elapsed = t0.elapsed();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{}", e.message());
    assert!(elapsed < deadline + SLACK, "answered after {elapsed:?}");
    let sent = seen.seen.lock().unwrap().clone();
    assert_eq!(sent.len(), 1, "one attempt, no retry past the deadline: {sent:?}");
    let given = sent[0].unwrap();
    assert!(given <= deadline, "the backend was given {given:?}");
    assert!(given >= deadline - Duration::from_millis(150), "the backend was given {given:?}");
    // The backend gave up on it too (its in-flight count drops while the gate stays closed).
    let t1 = Instant::now();
    while ctl.in_flight() > 0 {
        assert!(t1.elapsed() < Duration::from_secs(5), "the backend still holds the call");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(health(&h.channel, "").await, Some(ServingStatus::Serving));
    ctl.release();

    // The episode resumes at the step that timed out.
    let r = h.client.act(with_deadline(act(&id, 1), deadline)).await.unwrap().into_inner();
    assert_eq!(r.guidance.unwrap().step, 1);
    let s = h.client.end_episode(pb::EndEpisodeRequest { episode_id: id }).await.unwrap();
    let s = s.into_inner().summary.unwrap();
    assert_eq!((s.steps, s.errors), (2, 1));
    h.server.stop().await.unwrap();
    let _ = stop.send(());
}

#[tokio::test]
async fn backend_gone_is_answered_within_the_deadline_despite_retries() {
    let (addr, _seen, stop) = recording_backend(mock()).await;
    let mut config = test_config();
    config.backend = format!("grpc://{addr}");
    // Retries alone would take minutes (1,000 attempts, backoff up to 200 ms).
    config.backend_retries = 1_000;
    let remote = ata_server::backend_from_config(&config).unwrap();
    let mut h = start(config, remote).await;
    wait_health(&h.channel, "", ServingStatus::Serving).await;
    let _ = stop.send(());
    let deadline = Duration::from_millis(400);
    for step in 0..3 {
        let t0 = Instant::now();
        let r = pb::ActRequest { step: Some(step), ..act("", 0) };
        let e = h.client.act(with_deadline(r, deadline)).await.unwrap_err();
        assert!(
            matches!(e.code(), Code::Unavailable | Code::DeadlineExceeded),
            "{:?}: {}",
            e.code(),
            e.message()
        );
        assert!(t0.elapsed() < deadline + SLACK, "answered after {:?}", t0.elapsed());
    }
    h.server.stop().await.unwrap();
}
