//! ATA guidance core: attention and action masks, the pinhole camera, blending and the schedule.
//!
//! Everything here is pure computation on in-memory values: no files, no sockets, no threads.
//! The paper's Algorithm 1 is [`Schedule::plan`] followed by [`attention_mask`] and/or
//! [`action_mask`] and [`blend`].

mod ablation;
mod action;
mod attention;
mod attention_map;
mod blend;
mod camera;
mod error;
mod frame;
mod kernel_path;
mod kernels;
mod pose;
mod schedule;
#[cfg(target_arch = "x86_64")]
mod simd256;
#[cfg(target_arch = "x86_64")]
mod simd512;

pub use ablation::{BLUR_KERNEL_SIZE, gaussian_blur_9x9, random_blur_fires};
pub use action::{
    ActionCone, ConeProjection, action_guide, action_guide_into, action_mask, project_cone,
};
pub use attention::{AttentionGrid, AttentionMasker, attention_mask};
pub use attention_map::AttentionMap;
pub use blend::{DEFAULT_BACKGROUND, blend, blend_into};
pub use camera::{CameraPose, ImageTransform, Intrinsics, PinholeCamera};
pub use error::{GuidanceError, NotApplicable};
pub use frame::{GuideOutcome, Mask, MaskOutcome, RgbFrame};
pub use kernel_path::KernelPath;
pub use pose::{EefPose, Orientation};
pub use schedule::{
    AttentionFrequency, BlurSchedule, PRESETS, Preset, Schedule, StepPlan, Strategy, preset,
};
