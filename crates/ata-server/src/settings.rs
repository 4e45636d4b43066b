//! Guidance settings in force: the server default, per-episode and per-request overrides,
//! resolved and checked against the backend.

use std::time::Duration;

use ata_backend_core::{BackendInfo, GuidanceError, clip};
use ata_guidance::{ActionCone, AttentionFrequency, AttentionMap, BlurSchedule, Schedule, preset};
use serde::{Deserialize, Serialize};

/// What to do when the attention probe fails or runs past its budget.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum FailMode {
    /// Forward the unguided frame, report it, count it.
    #[default]
    Open,
    /// Fail the call.
    Closed,
}

/// Optional changes to guidance, from the config file, `StartEpisode` or a stateless `Act`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// Preset name (or `none`), applied first.
    pub preset: Option<String>,
    /// `never`, `once` or a positive integer.
    pub attention_freq: Option<String>,
    /// Probed layer.
    pub layer: Option<u32>,
    /// `i_act`; negative disables.
    pub action_step: Option<i64>,
    /// Guided cameras.
    pub cameras: Option<Vec<String>>,
    /// Fail mode.
    pub fail_mode: Option<FailMode>,
    /// Probe budget, ms.
    pub probe_budget_ms: Option<u32>,
    /// Cone opening, degrees.
    pub alpha_deg: Option<f64>,
    /// Cone length, metres.
    pub z_depth: Option<f64>,
    /// Blur ablation.
    pub blur: Option<String>,
    /// Blend background.
    pub background: Option<[u8; 3]>,
}

/// Guidance in force for an episode or call, validated against the backend.
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    /// Preset it started from (`none` when none).
    pub preset: String,
    /// When each strategy fires.
    pub schedule: Schedule,
    /// Guided cameras (all known to the backend).
    pub cameras: Vec<String>,
    /// Probe failure policy.
    pub fail_mode: FailMode,
    /// Probe time budget.
    pub probe_budget: Duration,
    /// The action cone.
    pub cone: ActionCone,
    /// Blend background.
    pub background: [u8; 3],
    /// Ask the backend for per-head grids.
    pub per_head: bool,
    /// The map the attention mask is built from.
    pub attention_map: AttentionMap,
    blur_text: String,
}

/// Server-only guidance settings (not overridable per episode).
#[derive(Debug, Clone, PartialEq)]
pub struct Fixed {
    /// Tool axis of the cone in the end-effector frame.
    pub tool_axis: [f64; 3],
    /// Blend background.
    pub background: [u8; 3],
    /// Ask for per-head grids.
    pub per_head: bool,
    /// The map the attention mask is built from.
    pub attention_map: AttentionMap,
}

/// `guidance.attention_map` as its text form (`raw`, `peak`, `peak:1.5`, `peaks:3`).
pub(crate) mod attention_map_text {
    use ata_guidance::AttentionMap;
    use serde::{Deserialize, Deserializer, Serializer};

    pub(crate) fn serialize<S: Serializer>(map: &AttentionMap, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(map)
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<AttentionMap, D::Error> {
        AttentionMap::parse(&String::deserialize(d)?).map_err(serde::de::Error::custom)
    }
}

fn parse_blur(text: &str) -> Result<BlurSchedule, GuidanceError> {
    let bad = || {
        GuidanceError::new(
            "blur",
            format!("must be `never`, `first` or `random:P:SEED` with P in [0, 1], got {text:?}"),
        )
    };
    match text.trim() {
        "never" | "" => Ok(BlurSchedule::Never),
        "first" => Ok(BlurSchedule::FirstFrame),
        other => {
            let mut parts = other.split(':');
            match (parts.next(), parts.next(), parts.next(), parts.next()) {
                (Some("random"), Some(p), Some(seed), None) => {
                    let probability: f64 = p.parse().map_err(|_| bad())?;
                    let seed: u64 = seed.parse().map_err(|_| bad())?;
                    if !(0.0..=1.0).contains(&probability) {
                        return Err(bad());
                    }
                    Ok(BlurSchedule::Random { probability, seed })
                }
                _ => Err(bad()),
            }
        }
    }
}

/// The list of presets from the guidance core's error, without the name it echoes.
fn preset_names(reason: &str) -> &str {
    reason.rfind("; ").map_or("see GuidanceOverrides.preset", |i| &reason[i + 2..])
}

/// `never`, `once` or the period, as the protocol writes an attention frequency.
pub fn freq_text(f: AttentionFrequency) -> String {
    match f {
        AttentionFrequency::Never => "never".into(),
        AttentionFrequency::Once => "once".into(),
        AttentionFrequency::Every(n) => n.to_string(),
    }
}

impl Guidance {
    /// No guidance, the cone along +z with the paper's 150° and 0.1 m, the first backend camera.
    pub fn baseline(fixed: &Fixed, info: &BackendInfo) -> Result<Self, GuidanceError> {
        Ok(Self {
            preset: "none".into(),
            schedule: Schedule::BASELINE,
            cameras: info.cameras.first().map(|c| vec![c.name.clone()]).unwrap_or_default(),
            fail_mode: FailMode::Open,
            probe_budget: Duration::from_millis(1000),
            cone: ActionCone::new(fixed.tool_axis, 0.1, ActionCone::DEFAULT_ALPHA_DEG)
                .map_err(|e| e.within("guidance"))?,
            background: fixed.background,
            per_head: fixed.per_head,
            attention_map: fixed.attention_map,
            blur_text: "never".into(),
        })
    }

    /// A copy with `o` applied (preset first) and checked against `info`. Error fields are
    /// the override names (`layer`, `cameras`, ...).
    pub fn with(&self, o: &Overrides, info: &BackendInfo) -> Result<Self, GuidanceError> {
        let mut g = self.clone();
        if let Some(name) = &o.preset {
            if name == "none" {
                g.schedule = Schedule::BASELINE;
            } else {
                g.schedule = preset(name)
                    .map_err(|e| {
                        GuidanceError::new(
                            "preset",
                            format!("unknown preset {}; {}", clip(name), preset_names(&e.reason)),
                        )
                    })?
                    .schedule;
            }
            g.preset = name.clone();
        }
        if let Some(f) = &o.attention_freq {
            // `0` would parse as `never`; the protocol documents a positive integer.
            if f.trim() == "0" {
                return Err(GuidanceError::new(
                    "attention_freq",
                    "must be `never`, `once` or a positive integer, got \"0\" (use `never`)",
                ));
            }
            g.schedule.attention = AttentionFrequency::parse(f).map_err(|_| {
                GuidanceError::new(
                    "attention_freq",
                    format!("must be `never`, `once` or a positive integer, got {}", clip(f)),
                )
            })?;
        }
        if let Some(layer) = o.layer {
            g.schedule.layer = layer;
        }
        if let Some(step) = o.action_step {
            g.schedule.action_step = u64::try_from(step).ok();
        }
        if let Some(cams) = &o.cameras {
            g.cameras = cams.clone();
        }
        if let Some(m) = o.fail_mode {
            g.fail_mode = m;
        }
        if let Some(ms) = o.probe_budget_ms {
            if ms == 0 {
                return Err(GuidanceError::new("probe_budget_ms", "must be > 0"));
            }
            g.probe_budget = Duration::from_millis(u64::from(ms));
        }
        if o.alpha_deg.is_some() || o.z_depth.is_some() {
            g.cone = ActionCone::new(
                g.cone.tool_axis(),
                o.z_depth.unwrap_or(g.cone.z_depth()),
                o.alpha_deg.unwrap_or(g.cone.alpha_deg()),
            )?;
        }
        if let Some(bg) = o.background {
            g.background = bg;
        }
        if let Some(b) = &o.blur {
            g.schedule.blur = parse_blur(b)?;
            g.blur_text = b.trim().to_string();
        }
        g.check(info)?;
        Ok(g)
    }

    fn check(&self, info: &BackendInfo) -> Result<(), GuidanceError> {
        if self.schedule.attention != AttentionFrequency::Never
            && info.num_layers > 0
            && self.schedule.layer >= info.num_layers
        {
            return Err(GuidanceError::new(
                "layer",
                format!(
                    "layer {} out of range: the backend has {} layers (0..{})",
                    self.schedule.layer,
                    info.num_layers,
                    info.num_layers - 1
                ),
            ));
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if self.cameras[..i].contains(c) {
                return Err(GuidanceError::new(
                    format!("cameras[{i}]"),
                    format!("camera {} is listed more than once", clip(c)),
                ));
            }
            if info.camera(c).is_none() {
                let known: Vec<_> = info.cameras.iter().map(|c| c.name.as_str()).collect();
                return Err(GuidanceError::new(
                    format!("cameras[{i}]"),
                    format!("unknown camera {}; the backend has: {}", clip(c), known.join(", ")),
                ));
            }
        }
        Ok(())
    }

    /// The guidance in words, e.g. `preset openvla-libero-spatial: attention every 8 steps
    /// from layer 20, action at step 80; guided cameras agentview; attention map raw; probe
    /// fails open after 1000 ms`.
    pub fn describe(&self) -> String {
        let s = &self.schedule;
        let attention = match s.attention {
            AttentionFrequency::Never => "no attention".to_string(),
            AttentionFrequency::Once => format!("attention at step 0 from layer {}", s.layer),
            AttentionFrequency::Every(n) if n.get() == 1 => {
                format!("attention every step from layer {}", s.layer)
            }
            AttentionFrequency::Every(n) => {
                format!("attention every {n} steps from layer {}", s.layer)
            }
        };
        let action = match s.action_step {
            Some(i) => format!("action at step {i}"),
            None => "no action".to_string(),
        };
        let blur = match self.blur_text.as_str() {
            "never" | "" => String::new(),
            b => format!(", blur {b}"),
        };
        let fail = match self.fail_mode {
            FailMode::Open => "fails open",
            FailMode::Closed => "fails closed",
        };
        format!(
            "preset {}: {attention}, {action}{blur}; guided cameras {}; attention map {}; probe \
             {fail} after {} ms",
            self.preset,
            if self.cameras.is_empty() { "none".to_string() } else { self.cameras.join(", ") },
            self.attention_map,
            self.probe_budget.as_millis()
        )
    }

    /// The blur ablation as configured (`never`, `first`, `random:P:SEED`).
    pub fn blur_text(&self) -> &str {
        &self.blur_text
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ata_backend_mock::MockBackend;

    fn info() -> BackendInfo {
        futures_lite(MockBackend::default())
    }

    fn futures_lite(m: MockBackend) -> BackendInfo {
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        rt.block_on(ata_backend_core::Backend::info(&m)).unwrap()
    }

    fn fixed() -> Fixed {
        Fixed {
            tool_axis: [0.0, 0.0, 1.0],
            background: [128; 3],
            per_head: false,
            attention_map: AttentionMap::Raw,
        }
    }

    #[test]
    fn presets_and_overrides() {
        let info = info();
        let base = Guidance::baseline(&fixed(), &info).unwrap();
        assert_eq!(base.cameras, vec!["agentview"]);
        let o = Overrides { preset: Some("openvla-libero-goal".into()), ..Default::default() };
        let g = base.with(&o, &info).unwrap();
        assert_eq!((g.schedule.layer, g.schedule.action_step), (5, Some(80)));
        let o = Overrides {
            attention_freq: Some("once".into()),
            action_step: Some(-1),
            cameras: Some(vec!["wrist".into()]),
            blur: Some("random:0.5:3".into()),
            ..Default::default()
        };
        let g2 = g.with(&o, &info).unwrap();
        assert_eq!(g2.schedule.action_step, None);
        assert_eq!(freq_text(g2.schedule.attention), "once");
        assert_eq!(
            g2.describe(),
            "preset openvla-libero-goal: attention at step 0 from layer 5, no action, blur \
             random:0.5:3; guided cameras wrist; attention map raw; probe fails open after 1000 ms"
        );
        assert_eq!(g2.blur_text(), "random:0.5:3");
        let o = Overrides { background: Some([0, 10, 255]), ..Default::default() };
        assert_eq!(g2.with(&o, &info).unwrap().background, [0, 10, 255]);
    }

    #[test]
    fn bad_overrides_name_the_field() {
        let info = info();
        let base = Guidance::baseline(&fixed(), &info).unwrap();
        let field = |o: Overrides| base.with(&o, &info).unwrap_err().field;
        assert_eq!(field(Overrides { preset: Some("x".into()), ..Default::default() }), "preset");
        let o =
            Overrides { attention_freq: Some("1".into()), layer: Some(32), ..Default::default() };
        assert_eq!(field(o), "layer");
        let o = Overrides { cameras: Some(vec!["top".into()]), ..Default::default() };
        assert_eq!(field(o), "cameras[0]");
        assert_eq!(field(Overrides { z_depth: Some(-1.0), ..Default::default() }), "z_depth");
        assert_eq!(
            field(Overrides { blur: Some("sometimes".into()), ..Default::default() }),
            "blur"
        );
        assert_eq!(
            field(Overrides { probe_budget_ms: Some(0), ..Default::default() }),
            "probe_budget_ms"
        );
    }
}
