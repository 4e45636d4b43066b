//! Prometheus metrics, in the server's own registry (served by `transport::metrics_http`).

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts,
    Registry, TextEncoder,
};

use crate::error::ServeError;
use crate::report::StepReport;

/// Histogram buckets, seconds: 25 µs … 10 s.
const BUCKETS: &[f64] = &[
    25e-6, 50e-6, 100e-6, 250e-6, 500e-6, 1e-3, 2.5e-3, 5e-3, 10e-3, 25e-3, 50e-3, 100e-3, 250e-3,
    500e-3, 1.0, 2.5, 5.0, 10.0,
];

/// All middleware metrics, in their own registry.
pub struct Metrics {
    registry: Registry,
    /// `ata_requests_total{method, code}`.
    pub requests: IntCounterVec,
    /// `ata_stage_duration_seconds{stage="decode"}`.
    pub stage_decode: Histogram,
    /// `... {stage="probe"}`.
    pub stage_probe: Histogram,
    /// `... {stage="mask"}`.
    pub stage_mask: Histogram,
    /// `... {stage="predict"}`.
    pub stage_predict: Histogram,
    /// `... {stage="total"}`.
    pub stage_total: Histogram,
    /// `ata_steps_total`: successful steps.
    pub steps: IntCounter,
    /// `ata_guided_steps_total`: steps with at least one strategy applied.
    pub guided_steps: IntCounter,
    /// `ata_guidance_outcomes_total{strategy, outcome}`.
    pub outcomes: IntCounterVec,
    /// `ata_fail_open_total{reason}`.
    pub fail_open: IntCounterVec,
    /// `ata_episodes_open`.
    pub episodes_open: IntGauge,
    /// `ata_episodes_evicted_total`.
    pub episodes_evicted: IntCounter,
    /// `ata_backend_up` (1 while the backend answers Info).
    pub backend_up: IntGauge,
}

impl Metrics {
    /// Creates and registers every metric.
    pub fn new() -> Result<Self, prometheus::Error> {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new("ata_requests_total", "Controller calls by method and gRPC status code"),
            &["method", "code"],
        )?;
        let stages = HistogramVec::new(
            HistogramOpts::new("ata_stage_duration_seconds", "Wall time per pipeline stage")
                .buckets(BUCKETS.to_vec()),
            &["stage"],
        )?;
        let steps = IntCounter::new("ata_steps_total", "Steps answered with actions")?;
        let guided_steps = IntCounter::new(
            "ata_guided_steps_total",
            "Steps on which at least one guidance strategy changed a frame",
        )?;
        let outcomes = IntCounterVec::new(
            Opts::new("ata_guidance_outcomes_total", "Scheduled strategy outcomes per camera"),
            &["strategy", "outcome"],
        )?;
        let fail_open = IntCounterVec::new(
            Opts::new("ata_fail_open_total", "Attention guidance that failed open, by reason"),
            &["reason"],
        )?;
        let episodes_open = IntGauge::new("ata_episodes_open", "Open episodes")?;
        let episodes_evicted =
            IntCounter::new("ata_episodes_evicted_total", "Episodes closed by the idle TTL")?;
        let backend_up = IntGauge::new("ata_backend_up", "1 while the backend answers Info")?;
        // process_resident_memory_bytes, CPU seconds, open fds: what soak tests watch.
        #[cfg(target_os = "linux")]
        registry.register(Box::new(prometheus::process_collector::ProcessCollector::for_self()))?;
        registry.register(Box::new(requests.clone()))?;
        registry.register(Box::new(stages.clone()))?;
        registry.register(Box::new(steps.clone()))?;
        registry.register(Box::new(guided_steps.clone()))?;
        registry.register(Box::new(outcomes.clone()))?;
        registry.register(Box::new(fail_open.clone()))?;
        registry.register(Box::new(episodes_open.clone()))?;
        registry.register(Box::new(episodes_evicted.clone()))?;
        registry.register(Box::new(backend_up.clone()))?;
        Ok(Self {
            stage_decode: stages.with_label_values(&["decode"]),
            stage_probe: stages.with_label_values(&["probe"]),
            stage_mask: stages.with_label_values(&["mask"]),
            stage_predict: stages.with_label_values(&["predict"]),
            stage_total: stages.with_label_values(&["total"]),
            registry,
            requests,
            steps,
            guided_steps,
            outcomes,
            fail_open,
            episodes_open,
            episodes_evicted,
            backend_up,
        })
    }

    /// Counts one controller call.
    pub fn request(&self, method: &str, code: tonic::Code) {
        self.requests.with_label_values(&[method, crate::error::code_label(code)]).inc();
    }

    /// Counts one controller call by its result.
    pub fn count<T>(&self, method: &str, result: &Result<T, ServeError>) {
        self.request(method, result.as_ref().map_or_else(ServeError::code, |_| tonic::Code::Ok));
    }

    /// Counts a successful step's guidance.
    pub fn record_report(&self, report: &StepReport) {
        self.steps.inc();
        if report.any_applied() {
            self.guided_steps.inc();
        }
        for s in &report.strategies {
            self.outcomes.with_label_values(&[s.strategy.name(), s.outcome.label()]).inc();
        }
    }

    /// Adds a collector to the registry (e.g. a backend pool's per-endpoint metrics).
    pub fn register(
        &self,
        collector: Box<dyn prometheus::core::Collector>,
    ) -> Result<(), prometheus::Error> {
        self.registry.register(collector)
    }

    /// The text exposition format.
    pub fn render(&self) -> Vec<u8> {
        let mut out = Vec::new();
        if let Err(e) = TextEncoder::new().encode(&self.registry.gather(), &mut out) {
            tracing::warn!(error = %e, "encoding metrics failed");
        }
        out
    }
}
