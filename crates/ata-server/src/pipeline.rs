//! The guidance pipeline of one step: decode → plan → probe → masks → blend → predict.

use std::sync::Arc;
use std::time::{Duration, Instant};

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CallContext,
    CameraAttention, Observation, PredictRequest, RgbImage,
};
use ata_backend_grpc::DecodeLimits;
use ata_backend_grpc::convert::{
    check_observation, needs_decoding, observation_from_proto, precheck_observation,
};
use ata_guidance::{
    AttentionMasker, Mask, MaskOutcome, RgbFrame, StepPlan, action_mask, blend, gaussian_blur_9x9,
};
use ata_proto::v1 as pb;

use crate::error::ServeError;
use crate::guidance::{FailMode, Guidance};
use crate::live_view::{CameraCapture, LiveView};
use crate::metrics::Metrics;

/// A guidance strategy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Strategy {
    /// Attention-guided mask.
    Attention,
    /// Action-guided cone mask.
    Action,
    /// Blur ablation.
    Blur,
}

impl Strategy {
    /// Metrics label.
    pub fn label(self) -> &'static str {
        match self {
            Self::Attention => "attention",
            Self::Action => "action",
            Self::Blur => "blur",
        }
    }
}

/// What became of a scheduled strategy on one camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The frame was changed.
    Applied,
    /// The input does not admit the strategy.
    NotApplicable,
    /// The probe failed and the fail mode is open.
    FailedOpen,
}

impl Outcome {
    /// Metrics label.
    pub fn label(self) -> &'static str {
        match self {
            Self::Applied => "applied",
            Self::NotApplicable => "not_applicable",
            Self::FailedOpen => "failed_open",
        }
    }
}

/// One scheduled strategy on one guided camera.
#[derive(Debug, Clone, PartialEq)]
pub struct StrategyReport {
    /// Which strategy.
    pub strategy: Strategy,
    /// Which camera.
    pub camera: String,
    /// What happened.
    pub outcome: Outcome,
    /// Machine-readable reason (empty when applied).
    pub reason_code: &'static str,
    /// Human-readable reason.
    pub reason: String,
}

/// Per-stage wall time.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Decode and validation.
    pub decode: Duration,
    /// Attention probe.
    pub probe: Duration,
    /// Masks and blending.
    pub mask: Duration,
    /// Backend predict.
    pub predict: Duration,
    /// Whole call.
    pub total: Duration,
}

fn us(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

impl Timings {
    /// Adds `o` stage by stage.
    pub fn add(&mut self, o: &Timings) {
        self.decode += o.decode;
        self.probe += o.probe;
        self.mask += o.mask;
        self.predict += o.predict;
        self.total += o.total;
    }

    /// The wire form, microseconds.
    pub fn to_proto(&self) -> pb::StageTimings {
        pb::StageTimings {
            decode_us: us(self.decode),
            probe_us: us(self.probe),
            mask_us: us(self.mask),
            predict_us: us(self.predict),
            total_us: us(self.total),
        }
    }
}

/// What guidance did on one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReport {
    /// Step index used for scheduling.
    pub step: u64,
    /// What the schedule asked for.
    pub plan: StepPlan,
    /// Probed layer.
    pub layer: u32,
    /// One entry per scheduled strategy and guided camera.
    pub strategies: Vec<StrategyReport>,
    /// Stage timings.
    pub timings: Timings,
}

impl StepReport {
    /// Whether any strategy changed any frame.
    pub fn any_applied(&self) -> bool {
        self.strategies.iter().any(|s| s.outcome == Outcome::Applied)
    }

    /// Whether `strategy` changed at least one frame.
    pub fn applied(&self, strategy: Strategy) -> bool {
        self.strategies.iter().any(|s| s.strategy == strategy && s.outcome == Outcome::Applied)
    }

    /// Outcomes that failed open.
    pub fn fail_open_count(&self) -> u64 {
        self.strategies.iter().filter(|s| s.outcome == Outcome::FailedOpen).count() as u64
    }

    /// The wire form.
    pub fn to_proto(&self) -> pb::GuidanceReport {
        let strategies = self
            .strategies
            .iter()
            .map(|s| pb::StrategyReport {
                strategy: match s.strategy {
                    Strategy::Attention => pb::Strategy::Attention,
                    Strategy::Action => pb::Strategy::Action,
                    Strategy::Blur => pb::Strategy::Blur,
                } as i32,
                camera: s.camera.clone(),
                outcome: match s.outcome {
                    Outcome::Applied => pb::Outcome::Applied,
                    Outcome::NotApplicable => pb::Outcome::NotApplicable,
                    Outcome::FailedOpen => pb::Outcome::FailedOpen,
                } as i32,
                reason_code: s.reason_code.to_string(),
                reason: s.reason.clone(),
            })
            .collect();
        pb::GuidanceReport {
            step: self.step,
            attention_scheduled: self.plan.attention,
            action_scheduled: self.plan.action,
            blur_scheduled: self.plan.blur,
            layer: self.layer,
            strategies,
            timings: Some(self.timings.to_proto()),
        }
    }
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    /// The backend's actions.
    pub actions: ActionChunk,
    /// What guidance did.
    pub report: StepReport,
}

enum ProbeFailure {
    Timeout(Duration),
    Backend(BackendError),
    Unsupported,
    BadGrid(String),
}

/// Runs steps against one backend.
pub struct Pipeline {
    backend: Arc<dyn Backend>,
    limits: DecodeLimits,
    metrics: Arc<Metrics>,
    view: Option<Arc<LiveView>>,
    /// Image decodes running at once (one per CPU).
    decoders: Arc<tokio::sync::Semaphore>,
}

struct Guided {
    index: usize,
    name: String,
    frame: Option<RgbFrame>,
    /// The masks applied, kept for the live view (`None` when it is off).
    masks: Option<Vec<(Strategy, Mask)>>,
}

impl Pipeline {
    /// A pipeline over `backend`.
    pub fn new(backend: Arc<dyn Backend>, limits: DecodeLimits, metrics: Arc<Metrics>) -> Self {
        let cpus = std::thread::available_parallelism().map_or(1, usize::from);
        let decoders = Arc::new(tokio::sync::Semaphore::new(cpus));
        Self { backend, limits, metrics, view: None, decoders }
    }

    /// Keeps each episode's latest frames and masks in `view` (the live view).
    pub fn with_live_view(mut self, view: Option<Arc<LiveView>>) -> Self {
        self.view = view;
        self
    }

    /// The live view store, when on.
    pub fn live_view(&self) -> Option<&Arc<LiveView>> {
        self.view.as_ref()
    }

    /// The backend.
    pub fn backend(&self) -> &Arc<dyn Backend> {
        &self.backend
    }

    /// Decodes and validates an observation against the backend's cameras. Names, counts
    /// and declared sizes are checked before any image is decoded; PNG and JPEG frames are
    /// decoded on a blocking thread (at most one decode per CPU at once), never on the async
    /// workers that serve other calls.
    pub async fn decode(
        &self,
        info: &BackendInfo,
        observation: pb::Observation,
    ) -> Result<Observation, ServeError> {
        let invalid = |e| ServeError::from_field(e, "observation");
        precheck_observation(&observation, info, &self.limits).map_err(invalid)?;
        let obs = if needs_decoding(&observation) {
            let _permit = self
                .decoders
                .acquire()
                .await
                .map_err(|_| ServeError::Unavailable("the server is shutting down".into()))?;
            let limits = self.limits;
            tokio::task::spawn_blocking(move || observation_from_proto(observation, &limits))
                .await
                .map_err(|e| ServeError::Internal(format!("image decoding: {e}")))?
        } else {
            observation_from_proto(observation, &self.limits)
        };
        let obs = obs.map_err(invalid)?;
        check_observation(&obs, info).map_err(invalid)?;
        Ok(obs)
    }

    /// Runs one step: decode, plan, probe, mask, blend, predict.
    pub async fn run(
        &self,
        info: &BackendInfo,
        guidance: &Guidance,
        context: CallContext,
        observation: pb::Observation,
    ) -> Result<StepOutput, ServeError> {
        let start = Instant::now();
        let mut timings = Timings::default();
        let mut obs = self.decode(info, observation).await?;
        timings.decode = start.elapsed();
        self.metrics.stage_decode.observe(timings.decode.as_secs_f64());

        let step = context.step;
        let plan = guidance.schedule.plan(step);
        // Live view: keep this step's frames and masks only when it will copy them.
        let keep = self.view.as_ref().is_some_and(|v| v.wants(&context.episode_id, &plan));
        let mut reports = Vec::new();
        let mut guided: Vec<Guided> = Vec::new();
        for name in &guidance.cameras {
            match obs.cameras.iter().position(|c| &c.name == name) {
                Some(index) => guided.push(Guided {
                    index,
                    name: name.clone(),
                    frame: None,
                    masks: keep.then(Vec::new),
                }),
                None => {
                    for (on, s) in [
                        (plan.attention, Strategy::Attention),
                        (plan.action, Strategy::Action),
                        (plan.blur, Strategy::Blur),
                    ] {
                        if on {
                            reports.push(not_applicable(
                                s,
                                name,
                                "camera_not_in_observation",
                                format!("guided camera {name:?} is not in this observation"),
                            ));
                        }
                    }
                }
            }
        }

        if plan.attention && !guided.is_empty() {
            self.attention_stage(
                info,
                guidance,
                &context,
                &obs,
                &mut guided,
                &mut reports,
                &mut timings,
            )
            .await?;
        }
        let mask_start = Instant::now();
        if plan.action {
            for g in &mut guided {
                let cam = &obs.cameras[g.index];
                let report = match (&cam.camera, &obs.state.eef) {
                    (None, _) => not_applicable(
                        Strategy::Action,
                        &g.name,
                        "no_camera_params",
                        "the frame carries no camera params (intrinsics, pose)".into(),
                    ),
                    (_, None) => not_applicable(
                        Strategy::Action,
                        &g.name,
                        "no_eef_pose",
                        "the observation carries no end-effector pose (state.eef)".into(),
                    ),
                    (Some(camera), Some(eef)) => {
                        let (w, h) = (cam.image.width(), cam.image.height());
                        let outcome = action_mask(eef, &guidance.cone, camera, w, h)
                            .map_err(|e| ServeError::Internal(format!("action mask: {e}")))?;
                        apply(Strategy::Action, g, &cam.image, outcome, guidance.background)?
                    }
                };
                reports.push(report);
            }
        }
        if plan.blur {
            for g in &mut guided {
                let frame = match g.frame.take() {
                    Some(f) => f,
                    None => obs.cameras[g.index].image.to_frame().map_err(internal)?,
                };
                g.frame = Some(gaussian_blur_9x9(&frame));
                reports.push(applied(Strategy::Blur, &g.name));
            }
        }
        let mut captures = Vec::new();
        for g in guided {
            // Live view only: reference-counted handles, no pixel copies.
            let received = g.masks.is_some().then(|| obs.cameras[g.index].image.clone());
            let changed = g.frame.is_some();
            if let Some(frame) = g.frame {
                obs.cameras[g.index].image = RgbImage::from_frame(frame);
            }
            if let (Some(frame), Some(masks)) = (received, g.masks) {
                let seen = changed.then(|| obs.cameras[g.index].image.clone());
                captures.push(CameraCapture { camera: g.name, frame, seen, masks });
            }
        }
        timings.mask += mask_start.elapsed();
        self.metrics.stage_mask.observe(timings.mask.as_secs_f64());

        let predict_start = Instant::now();
        let actions =
            self.backend.predict(PredictRequest { observation: &obs, context: &context }).await?;
        actions.check(info)?;
        timings.predict = predict_start.elapsed();
        self.metrics.stage_predict.observe(timings.predict.as_secs_f64());
        timings.total = start.elapsed();
        self.metrics.stage_total.observe(timings.total.as_secs_f64());

        let report =
            StepReport { step, plan, layer: guidance.schedule.layer, strategies: reports, timings };
        self.metrics.record_report(&report);
        if let Some(view) = &self.view {
            view.record(&context.episode_id, &report, captures);
        }
        Ok(StepOutput { actions, report })
    }

    #[allow(clippy::too_many_arguments)]
    async fn attention_stage(
        &self,
        info: &BackendInfo,
        guidance: &Guidance,
        context: &CallContext,
        obs: &Observation,
        guided: &mut [Guided],
        reports: &mut Vec<StrategyReport>,
        timings: &mut Timings,
    ) -> Result<(), ServeError> {
        let probe_start = Instant::now();
        let cameras: Vec<String> = guided.iter().map(|g| g.name.clone()).collect();
        let result = if !info.supports_attention {
            Err(ProbeFailure::Unsupported)
        } else {
            let request = AttentionRequest {
                observation: obs,
                layer: guidance.schedule.layer,
                cameras: &cameras,
                per_head: guidance.per_head && info.supports_per_head,
                context,
            };
            match tokio::time::timeout(guidance.probe_budget, self.backend.attention(request)).await
            {
                Err(_) => Err(ProbeFailure::Timeout(guidance.probe_budget)),
                Ok(Err(BackendError::Unsupported(_))) => Err(ProbeFailure::Unsupported),
                Ok(Err(e)) => Err(ProbeFailure::Backend(e)),
                Ok(Ok(grids)) => Ok(grids),
            }
        };
        timings.probe = probe_start.elapsed();
        self.metrics.stage_probe.observe(timings.probe.as_secs_f64());
        let mask_start = Instant::now();
        let outcome = match result {
            Ok(grids) => self.attention_masks(info, guidance, obs, &grids, guided, reports),
            Err(f) => Err(f),
        };
        timings.mask += mask_start.elapsed();
        match outcome {
            Ok(()) => Ok(()),
            Err(failure) => self.fail(guidance, context.step, failure, guided, reports),
        }
    }

    fn attention_masks(
        &self,
        info: &BackendInfo,
        guidance: &Guidance,
        obs: &Observation,
        grids: &[CameraAttention],
        guided: &mut [Guided],
        reports: &mut Vec<StrategyReport>,
    ) -> Result<(), ProbeFailure> {
        // Check every grid before touching any frame, so a bad answer fails as a whole.
        let mut parsed = Vec::with_capacity(guided.len());
        for g in guided.iter() {
            let layout = info
                .camera(&g.name)
                .map(|c| c.tokens)
                .ok_or_else(|| ProbeFailure::BadGrid(format!("camera {:?} unknown", g.name)))?;
            let entry = grids.iter().find(|a| a.camera == g.name).ok_or_else(|| {
                ProbeFailure::BadGrid(format!("no attention returned for camera {:?}", g.name))
            })?;
            let grid = entry.grid(&layout).map_err(|e| ProbeFailure::BadGrid(e.to_string()))?;
            parsed.push(guidance.attention_map.apply(grid));
        }
        let mut masker = AttentionMasker::new();
        for (g, grid) in guided.iter_mut().zip(parsed) {
            let image = &obs.cameras[g.index].image;
            let outcome = masker
                .mask(&grid, image.width(), image.height())
                .map_err(|e| ProbeFailure::BadGrid(e.to_string()))?;
            let report = apply(Strategy::Attention, g, image, outcome, guidance.background)
                .map_err(|e| ProbeFailure::BadGrid(e.to_string()))?;
            reports.push(report);
        }
        Ok(())
    }

    fn fail(
        &self,
        guidance: &Guidance,
        step: u64,
        failure: ProbeFailure,
        guided: &[Guided],
        reports: &mut Vec<StrategyReport>,
    ) -> Result<(), ServeError> {
        let (code, reason) = match &failure {
            ProbeFailure::Timeout(b) => (
                "probe_timeout",
                format!("attention probe ran past its budget of {} ms", b.as_millis()),
            ),
            ProbeFailure::Backend(BackendError::Unavailable(m)) => {
                ("probe_unavailable", format!("attention probe failed: backend unavailable: {m}"))
            }
            ProbeFailure::Backend(e) => ("probe_error", format!("attention probe failed: {e}")),
            ProbeFailure::Unsupported => {
                ("attention_unsupported", "the backend does not support attention".to_string())
            }
            ProbeFailure::BadGrid(m) => ("bad_attention", format!("malformed attention: {m}")),
        };
        match guidance.fail_mode {
            FailMode::Open => {
                tracing::warn!(step, code, %reason, "attention guidance failed open");
                for g in guided {
                    self.metrics.fail_open.with_label_values(&[code]).inc();
                    reports.push(StrategyReport {
                        strategy: Strategy::Attention,
                        camera: g.name.clone(),
                        outcome: Outcome::FailedOpen,
                        reason_code: code,
                        reason: reason.clone(),
                    });
                }
                Ok(())
            }
            FailMode::Closed => {
                let reason = format!("{reason} at step {step} (fail_mode = closed)");
                Err(match failure {
                    ProbeFailure::Timeout(_) => ServeError::DeadlineExceeded(reason),
                    ProbeFailure::Backend(e) => ServeError::Backend(e),
                    ProbeFailure::Unsupported => ServeError::FailedPrecondition(reason),
                    ProbeFailure::BadGrid(_) => ServeError::Internal(reason),
                })
            }
        }
    }
}

fn internal(e: ata_backend_core::GuidanceError) -> ServeError {
    ServeError::Internal(e.to_string())
}

fn applied(strategy: Strategy, camera: &str) -> StrategyReport {
    StrategyReport {
        strategy,
        camera: camera.to_string(),
        outcome: Outcome::Applied,
        reason_code: "",
        reason: String::new(),
    }
}

fn not_applicable(
    strategy: Strategy,
    camera: &str,
    code: &'static str,
    reason: String,
) -> StrategyReport {
    StrategyReport {
        strategy,
        camera: camera.to_string(),
        outcome: Outcome::NotApplicable,
        reason_code: code,
        reason,
    }
}

/// Blends `outcome` into the camera's working frame (created from `image` on first use).
fn apply(
    strategy: Strategy,
    g: &mut Guided,
    image: &RgbImage,
    outcome: MaskOutcome,
    background: [u8; 3],
) -> Result<StrategyReport, ServeError> {
    match outcome {
        MaskOutcome::Applied(mask) => {
            let mut frame = match g.frame.take() {
                Some(f) => f,
                None => image.to_frame().map_err(internal)?,
            };
            blend(&mut frame, &mask, background).map_err(internal)?;
            g.frame = Some(frame);
            if let Some(kept) = &mut g.masks {
                kept.push((strategy, mask));
            }
            Ok(applied(strategy, &g.name))
        }
        MaskOutcome::NotApplicable(why) => {
            Ok(not_applicable(strategy, &g.name, why.code(), why.to_string()))
        }
    }
}
