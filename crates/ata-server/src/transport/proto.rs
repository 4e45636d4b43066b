//! The controller-facing messages of `ata.v1` to and from the server's domain types (the
//! backend-facing ones and observations convert in `ata_proto::convert`).

use ata_backend_core::GuidanceError;
use ata_proto::v1 as pb;

use crate::app::Description;
use crate::error::ServeError;
use crate::report::{Outcome, StepOutput, StepReport, Strategy, Timings, whole_micros};
use crate::session::Summary;
use crate::settings::{FailMode, Guidance, Overrides, freq_text};

/// A strategy's wire enum.
pub fn strategy_to_proto(s: Strategy) -> pb::Strategy {
    match s {
        Strategy::Attention => pb::Strategy::Attention,
        Strategy::Action => pb::Strategy::Action,
        Strategy::Blur => pb::Strategy::Blur,
    }
}

fn outcome_to_proto(o: Outcome) -> pb::Outcome {
    match o {
        Outcome::Applied => pb::Outcome::Applied,
        Outcome::NotApplicable => pb::Outcome::NotApplicable,
        Outcome::FailedOpen => pb::Outcome::FailedOpen,
    }
}

/// Stage timings, whole microseconds.
pub fn timings_to_proto(t: &Timings) -> pb::StageTimings {
    pb::StageTimings {
        decode_us: whole_micros(t.decode),
        probe_us: whole_micros(t.probe),
        mask_us: whole_micros(t.mask),
        predict_us: whole_micros(t.predict),
        total_us: whole_micros(t.total),
    }
}

/// What guidance did on one step.
pub fn report_to_proto(r: &StepReport) -> pb::GuidanceReport {
    let strategies = r
        .strategies
        .iter()
        .map(|s| pb::StrategyReport {
            strategy: strategy_to_proto(s.strategy) as i32,
            camera: s.camera.clone(),
            outcome: outcome_to_proto(s.outcome) as i32,
            reason_code: s.reason_code.to_string(),
            reason: s.reason.clone(),
        })
        .collect();
    pb::GuidanceReport {
        step: r.step,
        attention_scheduled: r.plan.fires(Strategy::Attention),
        action_scheduled: r.plan.fires(Strategy::Action),
        blur_scheduled: r.plan.fires(Strategy::Blur),
        scheduled: r.plan.strategies().map(|s| strategy_to_proto(s) as i32).collect(),
        layer: r.layer,
        strategies,
        timings: Some(timings_to_proto(&r.timings)),
    }
}

/// The reply to one `Act`.
pub fn act_to_proto(output: &StepOutput, episode_id: &str) -> pb::ActResponse {
    pb::ActResponse {
        actions: Some(ata_proto::convert::actions_to_proto(&output.actions)),
        guidance: Some(report_to_proto(&output.report)),
        episode_id: episode_id.to_string(),
    }
}

/// An episode's totals.
pub fn summary_to_proto(s: &Summary, episode_id: &str) -> pb::EpisodeSummary {
    pb::EpisodeSummary {
        episode_id: episode_id.to_string(),
        steps: s.steps,
        guided_steps: s.guided_steps,
        attention_steps: s.steps_with(Strategy::Attention),
        action_steps: s.steps_with(Strategy::Action),
        strategy_steps: s
            .applied_steps
            .iter()
            .map(|(&strategy, &steps)| pb::StrategySteps {
                strategy: strategy_to_proto(strategy) as i32,
                steps,
            })
            .collect(),
        fail_open: s.fail_open,
        total_timings: Some(timings_to_proto(&s.timings)),
        errors: s.errors,
    }
}

/// The guidance in force, everything that decides the frame the policy sees.
pub fn guidance_to_proto(g: &Guidance) -> pb::GuidanceConfig {
    pb::GuidanceConfig {
        preset: g.preset.clone(),
        attention_freq: freq_text(g.schedule.attention),
        layer: g.schedule.layer,
        action_step: g.schedule.action_step.and_then(|s| i64::try_from(s).ok()).unwrap_or(-1),
        cameras: g.cameras.clone(),
        fail_mode: match g.fail_mode {
            FailMode::Open => pb::FailMode::Open as i32,
            FailMode::Closed => pb::FailMode::Closed as i32,
        },
        probe_budget_ms: u32::try_from(g.probe_budget.as_millis()).unwrap_or(u32::MAX),
        alpha_deg: g.cone.alpha_deg(),
        z_depth: g.cone.z_depth(),
        blur: g.blur_text().to_string(),
        background: g.background.iter().map(|&v| u32::from(v)).collect(),
        attention_map: g.attention_map.to_string(),
        tool_axis: g.cone.tool_axis().to_vec(),
        per_head: g.per_head,
    }
}

/// `Describe`'s reply.
pub fn description_to_proto(d: &Description) -> pb::DescribeResponse {
    pb::DescribeResponse {
        backend: Some(ata_proto::convert::info_to_proto(&d.info)),
        default_guidance: Some(guidance_to_proto(&d.guidance)),
        limits: Some(pb::Limits {
            max_pixels: d.limits.max_pixels,
            max_episodes: d.limits.max_episodes,
            episode_idle_ttl_s: d.limits.episode_idle_ttl_s,
            max_message_bytes: d.limits.max_message_bytes,
        }),
        server_version: env!("CARGO_PKG_VERSION").to_string(),
    }
}

fn background_from_proto(v: &[u32]) -> Result<Option<[u8; 3]>, GuidanceError> {
    match v {
        [] => Ok(None),
        [r, g, b] => {
            let channel = |i: usize, c: u32| {
                u8::try_from(c).map_err(|_| {
                    GuidanceError::new(format!("background[{i}]"), format!("{c} is above 255"))
                })
            };
            Ok(Some([channel(0, *r)?, channel(1, *g)?, channel(2, *b)?]))
        }
        _ => Err(GuidanceError::new(
            "background",
            format!("must be three values [r, g, b], got {}", v.len()),
        )),
    }
}

/// Overrides from the wire, when set (errors name `overrides.<field>`).
pub fn overrides_from_proto(
    o: Option<&pb::GuidanceOverrides>,
) -> Result<Option<Overrides>, ServeError> {
    o.map(Overrides::try_from).transpose().map_err(|e| ServeError::from_field(e, "overrides"))
}

impl TryFrom<&pb::GuidanceOverrides> for Overrides {
    type Error = GuidanceError;

    /// The wire overrides; an unknown `fail_mode` value is refused like an unknown encoding.
    fn try_from(o: &pb::GuidanceOverrides) -> Result<Self, GuidanceError> {
        let fail_mode = match pb::FailMode::try_from(o.fail_mode) {
            Ok(pb::FailMode::Open) => Some(FailMode::Open),
            Ok(pb::FailMode::Closed) => Some(FailMode::Closed),
            Ok(pb::FailMode::Unspecified) => None,
            Err(_) => {
                return Err(GuidanceError::new(
                    "fail_mode",
                    format!(
                        "unknown value {}: must be FAIL_MODE_UNSPECIFIED (0, keep the default), \
                         FAIL_MODE_OPEN (1) or FAIL_MODE_CLOSED (2)",
                        o.fail_mode
                    ),
                ));
            }
        };
        Ok(Self {
            preset: o.preset.clone(),
            attention_freq: o.attention_freq.clone(),
            layer: o.layer,
            action_step: o.action_step,
            cameras: o.cameras.as_ref().map(|c| c.names.clone()),
            fail_mode,
            probe_budget_ms: o.probe_budget_ms,
            alpha_deg: o.alpha_deg,
            z_depth: o.z_depth,
            blur: o.blur.clone(),
            background: background_from_proto(&o.background)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_background_is_three_bytes() {
        let o = |bg: Vec<u32>| {
            Overrides::try_from(&pb::GuidanceOverrides { background: bg, ..Default::default() })
        };
        assert_eq!(o(vec![]).unwrap().background, None);
        assert_eq!(o(vec![1, 2, 3]).unwrap().background, Some([1, 2, 3]));
        assert_eq!(o(vec![1, 2]).unwrap_err().field, "background");
        assert_eq!(o(vec![1, 256, 3]).unwrap_err().field, "background[1]");
    }
}
