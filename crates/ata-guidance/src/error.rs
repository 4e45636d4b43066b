use std::fmt;

/// Malformed input to a guidance function. `field` names the offending input the way a caller
/// would spell it (`attention`, `camera.fx`, `eef.quaternion_xyzw`, ...).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct GuidanceError {
    /// The input that is wrong.
    pub field: String,
    /// What is wrong with it, including the limit it broke.
    pub reason: String,
}

impl GuidanceError {
    /// Builds an error for `field` with a human-readable `reason`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self { field: field.into(), reason: reason.into() }
    }

    /// Returns the same error with `prefix.` put in front of the field name.
    #[must_use]
    pub fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

/// Why a guidance strategy did not produce a mask for a well-formed input. The frame then passes
/// unchanged; this is an expected outcome, not an error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NotApplicable {
    /// The attention grid has (numerically) zero spread, so the z-score is undefined.
    ConstantAttention {
        /// Population standard deviation of the head-averaged grid.
        std: f64,
    },
    /// The end-effector point is on or behind the camera's image plane.
    BehindCamera {
        /// Which projected point: `"base"` or `"tip"`.
        point: &'static str,
        /// Its depth in the camera frame, metres.
        z: f64,
    },
    /// The tool axis projects to (almost) a single pixel: it points along the viewing ray.
    DegenerateDirection {
        /// Length of the projected direction, pixels.
        length_px: f64,
    },
}

impl fmt::Display for NotApplicable {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::ConstantAttention { std } => {
                write!(
                    f,
                    "attention grid is constant (std {std:.3e} < 1e-12): no attention guidance"
                )
            }
            Self::BehindCamera { point, z } => write!(
                f,
                "end-effector {point} point is not in front of the camera (camera z = {z:.4} m <= 0): no action guidance"
            ),
            Self::DegenerateDirection { length_px } => write!(
                f,
                "tool axis projects to {length_px:.3e} px (< 1e-6 px): no action guidance"
            ),
        }
    }
}

impl NotApplicable {
    /// A stable machine-readable code for metrics and wire reports.
    pub fn code(&self) -> &'static str {
        match self {
            Self::ConstantAttention { .. } => "constant_attention",
            Self::BehindCamera { .. } => "behind_camera",
            Self::DegenerateDirection { .. } => "degenerate_direction",
        }
    }
}

pub(crate) fn require_finite(field: &str, value: f64) -> Result<f64, GuidanceError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(GuidanceError::new(field, format!("must be finite, got {value}")))
    }
}
