use std::num::NonZeroU64;

use crate::GuidanceError;
use crate::ablation::random_blur_fires;

/// How often attention guidance fires (paper: `Freq`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionFrequency {
    /// Never (baseline, action-only).
    Never,
    /// Only at step 0 (the paper's `Freq = ∞`, "ATTN*").
    Once,
    /// At every step `i` with `i % n == 0`.
    Every(NonZeroU64),
}

impl AttentionFrequency {
    /// Parses `never`, `once` (or `inf`) or a positive integer.
    pub fn parse(text: &str) -> Result<Self, GuidanceError> {
        match text.trim() {
            "never" | "0" => Ok(Self::Never),
            "once" | "inf" | "infinity" | "∞" => Ok(Self::Once),
            n => {
                n.parse::<u64>().ok().and_then(NonZeroU64::new).map(Self::Every).ok_or_else(|| {
                    GuidanceError::new(
                        "attention_freq",
                        format!("must be `never`, `once` or a positive integer, got {n:?}"),
                    )
                })
            }
        }
    }

    /// Whether attention guidance fires at step `i`.
    pub fn fires(self, step: u64) -> bool {
        match self {
            Self::Never => false,
            Self::Once => step == 0,
            Self::Every(n) => step.is_multiple_of(n.get()),
        }
    }
}

/// The blur controls of the paper's ablation table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BlurSchedule {
    /// No blur.
    Never,
    /// 9×9 Gaussian blur on the first frame ("Blur").
    FirstFrame,
    /// 9×9 Gaussian blur on later frames, each with `probability`, decided by a hash of
    /// `(seed, step)` so replicas agree without shared state ("RandomBlur").
    Random {
        /// Chance that a step > 0 is blurred.
        probability: f64,
        /// Seed of the per-step decision.
        seed: u64,
    },
}

/// When each strategy fires during an episode (Algorithm 1's `Freq`, `i_act`, layer `L`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schedule {
    /// Attention-guided strategy frequency.
    pub attention: AttentionFrequency,
    /// Layer `L` whose attention is probed.
    pub layer: u32,
    /// Step `i_act` at which the action-guided strategy fires, if ever.
    pub action_step: Option<u64>,
    /// Blur ablation.
    pub blur: BlurSchedule,
}

/// A guidance strategy. [`Strategy::ALL`] is the order the strategies apply in on one step:
/// attention, then action (on the attention-guided frame), then blur.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Strategy {
    /// The attention-guided mask (the policy's own attention at the probed layer).
    Attention,
    /// The action-guided cone mask.
    Action,
    /// The 9×9 Gaussian blur ablation.
    Blur,
}

impl Strategy {
    /// Every strategy, in the order they apply.
    pub const ALL: [Strategy; 3] = [Strategy::Attention, Strategy::Action, Strategy::Blur];

    /// Its name on the wire, in metrics and logs (`attention`, `action`, `blur`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Attention => "attention",
            Self::Action => "action",
            Self::Blur => "blur",
        }
    }

    fn bit(self) -> u8 {
        1 << self as u8
    }
}

impl std::fmt::Display for Strategy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What to do at one step: the set of strategies that fire, applied in [`Strategy::ALL`]
/// order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StepPlan {
    fired: u8,
}

impl StepPlan {
    /// Nothing fires.
    pub const NONE: StepPlan = StepPlan { fired: 0 };

    /// This plan with `strategy` firing when `on`.
    #[must_use]
    pub fn with(self, strategy: Strategy, on: bool) -> Self {
        if on { Self { fired: self.fired | strategy.bit() } } else { self }
    }

    /// Whether `strategy` fires.
    pub fn fires(&self, strategy: Strategy) -> bool {
        self.fired & strategy.bit() != 0
    }

    /// The strategies that fire, in the order they apply.
    pub fn strategies(self) -> impl Iterator<Item = Strategy> {
        Strategy::ALL.into_iter().filter(move |s| self.fires(*s))
    }

    /// Whether the frame is changed at all.
    pub fn any(&self) -> bool {
        self.fired != 0
    }
}

impl Schedule {
    /// No guidance at all.
    pub const BASELINE: Schedule = Schedule {
        attention: AttentionFrequency::Never,
        layer: 0,
        action_step: None,
        blur: BlurSchedule::Never,
    };

    /// The plan for step `i` (policy calls counted from 0 within the episode).
    pub fn plan(&self, step: u64) -> StepPlan {
        let blur = match self.blur {
            BlurSchedule::Never => false,
            BlurSchedule::FirstFrame => step == 0,
            BlurSchedule::Random { probability, seed } => {
                step > 0 && random_blur_fires(seed, step, probability)
            }
        };
        StepPlan::NONE
            .with(Strategy::Attention, self.attention.fires(step))
            .with(Strategy::Action, self.action_step == Some(step))
            .with(Strategy::Blur, blur)
    }
}

/// A named best configuration from the paper's configuration table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Preset {
    /// Selector, e.g. `openvla-libero-spatial`.
    pub name: &'static str,
    /// What it was tuned for, for humans.
    pub description: &'static str,
    /// The schedule.
    pub schedule: Schedule,
}

const fn paper(layer: u32, freq: u64, action_step: u64) -> Schedule {
    let attention = match NonZeroU64::new(freq) {
        Some(n) => AttentionFrequency::Every(n),
        None => AttentionFrequency::Once,
    };
    Schedule { attention, layer, action_step: Some(action_step), blur: BlurSchedule::Never }
}

/// The paper's best configurations (Freq `0` here encodes `∞`, i.e. once at t = 0).
pub const PRESETS: &[Preset] = &[
    Preset {
        name: "openvla-libero-spatial",
        description: "OpenVLA, LIBERO-Spatial: L=20, Freq=100, i_act=50",
        schedule: paper(20, 100, 50),
    },
    Preset {
        name: "openvla-libero-goal",
        description: "OpenVLA, LIBERO-Goal: L=5, Freq=100, i_act=80",
        schedule: paper(5, 100, 80),
    },
    Preset {
        name: "openvla-libero-object",
        description: "OpenVLA, LIBERO-Object: L=20, Freq=100, i_act=60",
        schedule: paper(20, 100, 60),
    },
    Preset {
        name: "openvla-libero-10",
        description: "OpenVLA, LIBERO-10 (Long): L=20, Freq=50, i_act=170",
        schedule: paper(20, 50, 170),
    },
    Preset {
        name: "pi0fast-libero-spatial",
        description: "pi0-FAST, LIBERO-Spatial: L=16, Freq=inf, i_act=10",
        schedule: paper(16, 0, 10),
    },
    Preset {
        name: "pi0fast-libero-goal",
        description: "pi0-FAST, LIBERO-Goal: L=12, Freq=inf, i_act=7",
        schedule: paper(12, 0, 7),
    },
    Preset {
        name: "pi0fast-libero-object",
        description: "pi0-FAST, LIBERO-Object: L=12, Freq=inf, i_act=5",
        schedule: paper(12, 0, 5),
    },
    Preset {
        name: "pi0fast-libero-10",
        description: "pi0-FAST, LIBERO-10 (Long): L=12, Freq=inf, i_act=2",
        schedule: paper(12, 0, 2),
    },
    Preset {
        name: "hybridvla-rlbench",
        description: "HybridVLA, RLBench: L=5, Freq=inf, i_act=3",
        schedule: paper(5, 0, 3),
    },
];

/// Looks a preset up by name; `openvla-libero-long` and `pi0fast-libero-long` alias `-10`.
pub fn preset(name: &str) -> Result<&'static Preset, GuidanceError> {
    let canonical = name.replace("-long", "-10").replace("pi0-fast", "pi0fast");
    PRESETS.iter().find(|p| p.name == canonical).ok_or_else(|| {
        let names: Vec<_> = PRESETS.iter().map(|p| p.name).collect();
        GuidanceError::new(
            "preset",
            format!("unknown preset {name:?}; known: {}", names.join(", ")),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn algorithm_1_schedule() {
        let s = preset("openvla-libero-spatial").unwrap().schedule;
        let attention: Vec<u64> =
            (0..301).filter(|&i| s.plan(i).fires(Strategy::Attention)).collect();
        assert_eq!(attention, vec![0, 100, 200, 300]);
        let action: Vec<u64> = (0..301).filter(|&i| s.plan(i).fires(Strategy::Action)).collect();
        assert_eq!(action, vec![50]);
        let once = preset("pi0fast-libero-long").unwrap().schedule;
        assert_eq!((0..50).filter(|&i| once.plan(i).fires(Strategy::Attention)).count(), 1);
        assert!(once.plan(2).fires(Strategy::Action) && !once.plan(3).fires(Strategy::Action));
        assert!(!Schedule::BASELINE.plan(0).any());
    }

    #[test]
    fn parses_frequencies() {
        assert_eq!(AttentionFrequency::parse("once").unwrap(), AttentionFrequency::Once);
        assert_eq!(AttentionFrequency::parse("never").unwrap(), AttentionFrequency::Never);
        assert!(AttentionFrequency::parse("20").unwrap().fires(40));
        assert_eq!(AttentionFrequency::parse("-3").unwrap_err().field, "attention_freq");
        assert!(preset("nope").unwrap_err().reason.contains("openvla-libero-goal"));
    }

    #[test]
    fn blur_ablations() {
        let blur = Schedule { blur: BlurSchedule::FirstFrame, ..Schedule::BASELINE };
        assert!(blur.plan(0).fires(Strategy::Blur) && !blur.plan(1).fires(Strategy::Blur));
        let random = Schedule {
            blur: BlurSchedule::Random { probability: 0.25, seed: 7 },
            ..Schedule::BASELINE
        };
        let fired: Vec<u64> = (0..400).filter(|&i| random.plan(i).fires(Strategy::Blur)).collect();
        assert!(!fired.contains(&0));
        assert!((60..140).contains(&fired.len()), "{}", fired.len());
        let again: Vec<u64> = (0..400).filter(|&i| random.plan(i).fires(Strategy::Blur)).collect();
        assert_eq!(fired, again, "deterministic for a seed");
    }
}
