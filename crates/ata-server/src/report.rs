//! What one step did: each scheduled strategy's outcome per camera, and the stage timings.

use std::time::Duration;

use ata_backend_core::ActionChunk;
use ata_guidance::StepPlan;
pub use ata_guidance::Strategy;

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
    /// Its name on the wire and in metrics.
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
    /// Machine-readable reason; empty when the strategy applied.
    pub reason_code: &'static str,
    /// Human-readable reason; empty when the strategy applied.
    pub reason: String,
}

impl StrategyReport {
    /// `strategy` changed `camera`'s frame.
    pub fn applied(strategy: Strategy, camera: &str) -> Self {
        Self {
            strategy,
            camera: camera.to_string(),
            outcome: Outcome::Applied,
            reason_code: "",
            reason: String::new(),
        }
    }

    /// The input does not admit `strategy` on `camera`, for the reason `code`.
    pub fn not_applicable(
        strategy: Strategy,
        camera: &str,
        code: &'static str,
        reason: String,
    ) -> Self {
        Self {
            strategy,
            camera: camera.to_string(),
            outcome: Outcome::NotApplicable,
            reason_code: code,
            reason,
        }
    }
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

impl Timings {
    /// Adds `o` stage by stage.
    pub fn add(&mut self, o: &Timings) {
        self.decode += o.decode;
        self.probe += o.probe;
        self.mask += o.mask;
        self.predict += o.predict;
        self.total += o.total;
    }

    /// Each stage truncated to whole microseconds, as the wire reports it; sums of these
    /// equal the sums of the reported per-call figures.
    pub fn whole_micros(&self) -> Timings {
        let us = |d: Duration| Duration::from_micros(whole_micros(d));
        Timings {
            decode: us(self.decode),
            probe: us(self.probe),
            mask: us(self.mask),
            predict: us(self.predict),
            total: us(self.total),
        }
    }
}

/// `d` in whole microseconds (truncated), as every transport reports durations.
pub fn whole_micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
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
    /// One entry per scheduled strategy and guided camera, in the order applied.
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
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    /// The backend's actions.
    pub actions: ActionChunk,
    /// What guidance did.
    pub report: StepReport,
}
