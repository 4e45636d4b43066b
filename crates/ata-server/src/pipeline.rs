//! The guidance pipeline of one step: decode → plan → probe → masks → blend → predict.

use std::sync::Arc;
use std::time::{Duration, Instant};

use ata_backend_core::{
    AttentionRequest, Backend, BackendError, BackendInfo, CallContext, CameraAttention,
    Observation, PredictRequest, RgbImage,
};
use ata_guidance::{
    AttentionMasker, Mask, MaskOutcome, RgbFrame, StepPlan, action_mask, blend, gaussian_blur_9x9,
};

use crate::error::ServeError;
use crate::live_view::{CameraCapture, LiveView};
use crate::metrics::Metrics;
use crate::report::{Outcome, StepOutput, StepReport, Strategy, StrategyReport, Timings};
use crate::settings::{FailMode, Guidance};

/// An observation as a transport received it, decoded and validated when the step runs,
/// against the backend's description (names, counts and declared sizes before any pixel).
#[async_trait::async_trait]
pub trait ObservationSource: Send {
    /// The decoded observation, checked against `info`; errors name the field.
    async fn decode(self, info: &BackendInfo) -> Result<Observation, ServeError>;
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
    metrics: Arc<Metrics>,
    view: Option<Arc<LiveView>>,
}

/// One guided camera's state through a step.
struct Guided {
    index: usize,
    name: String,
    frame: Option<RgbFrame>,
    /// The masks applied, kept for the live view (`None` when it is off).
    masks: Option<Vec<(Strategy, Mask)>>,
}

/// The working state of one step.
struct Step<'a> {
    info: &'a BackendInfo,
    guidance: &'a Guidance,
    context: &'a CallContext,
    obs: Observation,
    guided: Vec<Guided>,
    reports: Vec<StrategyReport>,
    timings: Timings,
}

impl Pipeline {
    /// A pipeline over `backend`.
    pub fn new(backend: Arc<dyn Backend>, metrics: Arc<Metrics>) -> Self {
        Self { backend, metrics, view: None }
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

    /// Runs one step: decode, plan, then each scheduled strategy in order, then predict.
    pub async fn run(
        &self,
        info: &BackendInfo,
        guidance: &Guidance,
        context: CallContext,
        observation: impl ObservationSource,
    ) -> Result<StepOutput, ServeError> {
        let start = Instant::now();
        let obs = observation.decode(info).await?;
        let decode = start.elapsed();
        self.metrics.stage_decode.observe(decode.as_secs_f64());

        let plan = guidance.schedule.plan(context.step);
        // Live view: keep this step's frames and masks only when it will copy them.
        let keep = self.view.as_ref().is_some_and(|v| v.wants(&context.episode_id, &plan));
        let mut step = Step {
            info,
            guidance,
            context: &context,
            obs,
            guided: Vec::new(),
            reports: Vec::new(),
            timings: Timings { decode, ..Timings::default() },
        };
        step.find_guided_cameras(plan, keep);
        for strategy in plan.strategies() {
            if step.guided.is_empty() {
                break;
            }
            match strategy {
                Strategy::Attention => self.attention_stage(&mut step).await?,
                Strategy::Action => step.timed_mask(Step::action_stage)?,
                Strategy::Blur => step.timed_mask(Step::blur_stage)?,
            }
        }
        let mask_start = Instant::now();
        let captures = step.finish_frames();
        step.timings.mask += mask_start.elapsed();
        self.metrics.stage_mask.observe(step.timings.mask.as_secs_f64());

        let Step { obs, reports, mut timings, .. } = step;
        let predict_start = Instant::now();
        let actions =
            self.backend.predict(PredictRequest { observation: &obs, context: &context }).await?;
        actions.check(info)?;
        timings.predict = predict_start.elapsed();
        self.metrics.stage_predict.observe(timings.predict.as_secs_f64());
        timings.total = start.elapsed();
        self.metrics.stage_total.observe(timings.total.as_secs_f64());

        let report = StepReport {
            step: context.step,
            plan,
            layer: guidance.schedule.layer,
            strategies: reports,
            timings,
        };
        self.metrics.record_report(&report);
        if let Some(view) = &self.view {
            view.record(&context.episode_id, &obs.instruction, &report, captures);
        }
        Ok(StepOutput { actions, report })
    }

    /// Probes the backend's attention for every guided camera and applies the masks; a
    /// failed probe fails open or closed as configured.
    async fn attention_stage(&self, step: &mut Step<'_>) -> Result<(), ServeError> {
        let Step { info, guidance, context, .. } = *step;
        let (obs, guided, reports, timings) =
            (&step.obs, &mut step.guided, &mut step.reports, &mut step.timings);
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

impl Step<'_> {
    /// Which of the guided cameras this observation has; each scheduled strategy is
    /// reported not applicable on the ones it lacks.
    fn find_guided_cameras(&mut self, plan: StepPlan, keep: bool) {
        for name in &self.guidance.cameras {
            match self.obs.cameras.iter().position(|c| &c.name == name) {
                Some(index) => self.guided.push(Guided {
                    index,
                    name: name.clone(),
                    frame: None,
                    masks: keep.then(Vec::new),
                }),
                None => {
                    for s in plan.strategies() {
                        self.reports.push(StrategyReport::not_applicable(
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

    /// Runs `stage`, adding its time to the mask stage.
    fn timed_mask(
        &mut self,
        stage: fn(&mut Self) -> Result<(), ServeError>,
    ) -> Result<(), ServeError> {
        let start = Instant::now();
        let result = stage(self);
        self.timings.mask += start.elapsed();
        result
    }

    /// The action cone on every guided camera that has camera params, with the eef pose.
    fn action_stage(&mut self) -> Result<(), ServeError> {
        for g in &mut self.guided {
            let cam = &self.obs.cameras[g.index];
            let report = match (&cam.camera, &self.obs.state.eef) {
                (None, _) => StrategyReport::not_applicable(
                    Strategy::Action,
                    &g.name,
                    "no_camera_params",
                    "the frame carries no camera params (intrinsics, pose)".into(),
                ),
                (_, None) => StrategyReport::not_applicable(
                    Strategy::Action,
                    &g.name,
                    "no_eef_pose",
                    "the observation carries no end-effector pose (state.eef)".into(),
                ),
                (Some(camera), Some(eef)) => {
                    let (w, h) = (cam.image.width(), cam.image.height());
                    let outcome = action_mask(eef, &self.guidance.cone, camera, w, h)
                        .map_err(|e| ServeError::Internal(format!("action mask: {e}")))?;
                    apply(Strategy::Action, g, &cam.image, outcome, self.guidance.background)?
                }
            };
            self.reports.push(report);
        }
        Ok(())
    }

    /// The blur ablation on every guided camera.
    fn blur_stage(&mut self) -> Result<(), ServeError> {
        for g in &mut self.guided {
            let frame = match g.frame.take() {
                Some(f) => f,
                None => self.obs.cameras[g.index].image.to_frame().map_err(internal)?,
            };
            g.frame = Some(gaussian_blur_9x9(&frame));
            self.reports.push(StrategyReport::applied(Strategy::Blur, &g.name));
        }
        Ok(())
    }

    /// Puts each guided frame back into the observation; returns the live view's captures.
    fn finish_frames(&mut self) -> Vec<CameraCapture> {
        let mut captures = Vec::new();
        for g in std::mem::take(&mut self.guided) {
            // Live view only: reference-counted handles, no pixel copies.
            let received = g.masks.is_some().then(|| self.obs.cameras[g.index].image.clone());
            let changed = g.frame.is_some();
            if let Some(frame) = g.frame {
                self.obs.cameras[g.index].image = RgbImage::from_frame(frame);
            }
            if let (Some(frame), Some(masks)) = (received, g.masks) {
                let seen = changed.then(|| self.obs.cameras[g.index].image.clone());
                captures.push(CameraCapture { camera: g.name, frame, seen, masks });
            }
        }
        captures
    }
}

fn internal(e: ata_backend_core::GuidanceError) -> ServeError {
    ServeError::Internal(e.to_string())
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
            Ok(StrategyReport::applied(strategy, &g.name))
        }
        MaskOutcome::NotApplicable(why) => {
            Ok(StrategyReport::not_applicable(strategy, &g.name, why.code(), why.to_string()))
        }
    }
}
