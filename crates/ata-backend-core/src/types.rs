use std::collections::BTreeMap;

use ata_guidance::{AttentionGrid, EefPose, GuidanceError, PinholeCamera, RgbFrame};
use bytes::Bytes;

use crate::BackendError;
use crate::limits::{
    MAX_ACTION_VALUES, MAX_ATTENTION_VALUES, MAX_BACKEND_CAMERAS, MAX_CAMERA_SIDE, MAX_GRID_TOKENS,
    MAX_HEADS, MAX_LAYERS, MAX_NAME_BYTES, clip,
};

/// A decoded RGB8 image, row-major, top row first, interleaved, no padding. Cheap to clone:
/// the pixels are reference-counted.
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Bytes,
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RgbImage({}x{})", self.width, self.height)
    }
}

impl RgbImage {
    /// Wraps `data`: both sides > 0 and exactly `width * height * 3` bytes.
    pub fn new(width: u32, height: u32, data: impl Into<Bytes>) -> Result<Self, GuidanceError> {
        let data = data.into();
        if width == 0 || height == 0 {
            return Err(GuidanceError::new(
                "image",
                format!("size must be at least 1x1, got {width}x{height}"),
            ));
        }
        let expected = width as u64 * height as u64 * 3;
        if data.len() as u64 != expected {
            return Err(GuidanceError::new(
                "image.data",
                format!("expected {expected} bytes for {width}x{height} RGB8, got {}", data.len()),
            ));
        }
        Ok(Self { width, height, data })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The interleaved RGB bytes.
    pub fn data(&self) -> &Bytes {
        &self.data
    }

    /// A mutable copy for the guidance core (the invariants are the same, so this only fails
    /// if they were somehow broken).
    pub fn to_frame(&self) -> Result<RgbFrame, GuidanceError> {
        RgbFrame::new(self.width, self.height, self.data.to_vec())
    }

    /// Takes a guided frame back.
    pub fn from_frame(frame: RgbFrame) -> Self {
        let (width, height) = (frame.width(), frame.height());
        Self { width, height, data: Bytes::from(frame.into_bytes()) }
    }
}

/// One camera's frame with its optional calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInput {
    /// Camera name, one of [`BackendInfo::cameras`].
    pub name: String,
    /// The pixels.
    pub image: RgbImage,
    /// Intrinsics, pose (OpenCV axes, camera-to-world) and image transform, if sent.
    pub camera: Option<PinholeCamera>,
}

/// The robot's proprioceptive state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RobotState {
    /// End-effector pose, world frame.
    pub eef: Option<EefPose>,
    /// Gripper state.
    pub gripper: Vec<f32>,
    /// Joint positions.
    pub joint_positions: Vec<f32>,
    /// Free named vectors, passed through.
    pub extra: BTreeMap<String, Vec<f32>>,
}

/// Everything the policy sees at one step, decoded and validated.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Observation {
    /// Camera frames, names unique.
    pub cameras: Vec<CameraInput>,
    /// Task instruction.
    pub instruction: String,
    /// Robot state.
    pub state: RobotState,
}

impl Observation {
    /// The frame of camera `name`, if present.
    pub fn camera(&self, name: &str) -> Option<&CameraInput> {
        self.cameras.iter().find(|c| c.name == name)
    }

    /// The frame of camera `name`, mutable.
    pub fn camera_mut(&mut self, name: &str) -> Option<&mut CameraInput> {
        self.cameras.iter_mut().find(|c| c.name == name)
    }
}

/// Where one camera's image tokens sit in the model's sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenLayout {
    /// Patch grid rows.
    pub grid_rows: u32,
    /// Patch grid columns.
    pub grid_cols: u32,
    /// Sequence position of the camera's first image token (row-major patches follow).
    pub token_offset: u32,
}

/// One camera the model consumes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraSpec {
    /// Camera name.
    pub name: String,
    /// Expected input width, pixels (0 = any).
    pub width: u32,
    /// Expected input height, pixels (0 = any).
    pub height: u32,
    /// Image-token layout.
    pub tokens: TokenLayout,
    /// Whether every observation must carry this camera.
    pub required: bool,
}

/// What the model behind a backend expects and offers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackendInfo {
    /// Model name.
    pub name: String,
    /// Model / backend version.
    pub version: String,
    /// Decoder layers (probe layers are `0..num_layers`).
    pub num_layers: u32,
    /// Cameras in model order.
    pub cameras: Vec<CameraSpec>,
    /// Values per action.
    pub action_dim: u32,
    /// Actions per chunk.
    pub action_horizon: u32,
    /// Whether the attention probe is implemented.
    pub supports_attention: bool,
    /// Whether the probe can return per-head grids.
    pub supports_per_head: bool,
}

impl BackendInfo {
    /// The spec of camera `name`.
    pub fn camera(&self, name: &str) -> Option<&CameraSpec> {
        self.cameras.iter().find(|c| c.name == name)
    }

    /// Checks a description is usable and within the documented caps ([`crate::limits`]):
    /// 1 to [`MAX_BACKEND_CAMERAS`] cameras with unique short names, token grids non-empty,
    /// at most [`MAX_GRID_TOKENS`] tokens and no larger than a declared image size, a
    /// non-zero action shape of at most [`MAX_ACTION_VALUES`] values. All arithmetic is
    /// checked, so a hostile `Info` is refused here instead of sizing an allocation later.
    pub fn validate(&self) -> Result<(), BackendError> {
        let bad = |m: String| Err(BackendError::Internal(format!("backend info: {m}")));
        for (what, v) in [("name", &self.name), ("version", &self.version)] {
            if v.len() > MAX_NAME_BYTES {
                return bad(format!("{what} is {} bytes, the limit is {MAX_NAME_BYTES}", v.len()));
            }
        }
        if self.cameras.is_empty() {
            return bad("lists no cameras".into());
        }
        if self.cameras.len() > MAX_BACKEND_CAMERAS {
            return bad(format!(
                "lists {} cameras, the limit is {MAX_BACKEND_CAMERAS}",
                self.cameras.len()
            ));
        }
        if self.num_layers > MAX_LAYERS {
            return bad(format!(
                "num_layers {} exceeds the limit of {MAX_LAYERS}",
                self.num_layers
            ));
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if c.name.is_empty() {
                return bad(format!("cameras[{i}].name is empty"));
            }
            if c.name.len() > MAX_NAME_BYTES {
                return bad(format!(
                    "cameras[{i}].name is {} bytes, the limit is {MAX_NAME_BYTES}",
                    c.name.len()
                ));
            }
            if self.cameras[..i].iter().any(|o| o.name == c.name) {
                return bad(format!("camera {} is listed twice", clip(&c.name)));
            }
            let (rows, cols) = (c.tokens.grid_rows, c.tokens.grid_cols);
            if rows == 0 || cols == 0 {
                return bad(format!(
                    "camera {} has an empty token grid {rows}x{cols}",
                    clip(&c.name)
                ));
            }
            if c.width > MAX_CAMERA_SIDE || c.height > MAX_CAMERA_SIDE {
                return bad(format!(
                    "camera {} declares {}x{} pixels, the limit is {MAX_CAMERA_SIDE} per side",
                    clip(&c.name),
                    c.width,
                    c.height
                ));
            }
            let tokens = u64::from(rows) * u64::from(cols);
            if tokens > MAX_GRID_TOKENS {
                return bad(format!(
                    "camera {} has a {rows}x{cols} token grid = {tokens} tokens, the limit is \
                     {MAX_GRID_TOKENS}",
                    clip(&c.name)
                ));
            }
            if (c.height != 0 && rows > c.height) || (c.width != 0 && cols > c.width) {
                return bad(format!(
                    "camera {} has a {rows}x{cols} token grid for a {}x{} image (more patches \
                     than pixels)",
                    clip(&c.name),
                    c.width,
                    c.height
                ));
            }
            if u64::from(c.tokens.token_offset) + tokens > u64::from(u32::MAX) {
                return bad(format!(
                    "camera {} token_offset {} + {tokens} tokens overflows",
                    clip(&c.name),
                    c.tokens.token_offset
                ));
            }
        }
        if self.action_dim == 0 || self.action_horizon == 0 {
            return bad(format!(
                "action shape must be non-zero, got horizon {} x dim {}",
                self.action_horizon, self.action_dim
            ));
        }
        let values = u64::from(self.action_horizon) * u64::from(self.action_dim);
        if values > MAX_ACTION_VALUES {
            return bad(format!(
                "action shape horizon {} x dim {} = {values} values exceeds the limit of \
                 {MAX_ACTION_VALUES}",
                self.action_horizon, self.action_dim
            ));
        }
        Ok(())
    }
}

/// An action chunk: `horizon` actions of `dim` values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// Number of actions.
    pub horizon: u32,
    /// Values per action.
    pub dim: u32,
    /// `horizon * dim` values; `values[t * dim + d]`.
    pub values: Vec<f32>,
}

impl ActionChunk {
    /// Checks the chunk has the shape `info` announces and only finite values.
    pub fn check(&self, info: &BackendInfo) -> Result<(), BackendError> {
        if (self.horizon, self.dim) != (info.action_horizon, info.action_dim) {
            return Err(BackendError::Internal(format!(
                "action chunk is {}x{} but the backend announced horizon {} x dim {}",
                self.horizon, self.dim, info.action_horizon, info.action_dim
            )));
        }
        let expected = u64::from(self.horizon) * u64::from(self.dim);
        if self.values.len() as u64 != expected {
            return Err(BackendError::Internal(format!(
                "action chunk has {} values, expected {expected}",
                self.values.len()
            )));
        }
        if let Some(i) = self.values.iter().position(|v| !v.is_finite()) {
            return Err(BackendError::Internal(format!(
                "action chunk value {i} is {}",
                self.values[i]
            )));
        }
        Ok(())
    }
}

/// Which step a call belongs to.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CallContext {
    /// Episode id; empty in stateless mode.
    pub episode_id: String,
    /// Step index within the episode.
    pub step: u64,
}

/// Input of [`crate::Backend::predict`].
#[derive(Debug, Clone, Copy)]
pub struct PredictRequest<'a> {
    /// The guided observation.
    pub observation: &'a Observation,
    /// Which step.
    pub context: &'a CallContext,
}

/// Input of [`crate::Backend::attention`].
#[derive(Debug, Clone, Copy)]
pub struct AttentionRequest<'a> {
    /// The unguided observation.
    pub observation: &'a Observation,
    /// Decoder layer, 0-based.
    pub layer: u32,
    /// Cameras whose grids are wanted.
    pub cameras: &'a [String],
    /// Ask for per-head grids instead of the head average.
    pub per_head: bool,
    /// Which step.
    pub context: &'a CallContext,
}

/// The last query token's attention over one camera's image tokens.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraAttention {
    /// Camera name.
    pub camera: String,
    /// Head grids in `values` (0 is read as 1).
    pub heads: u32,
    /// Grid rows.
    pub grid_rows: u32,
    /// Grid columns.
    pub grid_cols: u32,
    /// `heads * rows * cols` values, head-major then row-major.
    pub values: Vec<f32>,
}

impl CameraAttention {
    /// The head-averaged grid, checked against the camera's announced layout: at most
    /// [`MAX_HEADS`] heads and exactly `heads × rows × cols` values (checked arithmetic, at
    /// most [`MAX_ATTENTION_VALUES`]) before anything is averaged.
    pub fn grid(&self, layout: &TokenLayout) -> Result<AttentionGrid, GuidanceError> {
        if (self.grid_rows, self.grid_cols) != (layout.grid_rows, layout.grid_cols) {
            return Err(GuidanceError::new(
                "attention",
                format!(
                    "camera {}: grid is {}x{} but the backend announced {}x{}",
                    clip(&self.camera),
                    self.grid_rows,
                    self.grid_cols,
                    layout.grid_rows,
                    layout.grid_cols
                ),
            ));
        }
        let heads = self.heads.max(1);
        if heads > MAX_HEADS {
            return Err(GuidanceError::new(
                "attention",
                format!(
                    "camera {}: {heads} heads exceed the limit of {MAX_HEADS}",
                    clip(&self.camera)
                ),
            ));
        }
        let expected = u64::from(heads)
            .checked_mul(u64::from(self.grid_rows))
            .and_then(|v| v.checked_mul(u64::from(self.grid_cols)))
            .filter(|&v| v <= MAX_ATTENTION_VALUES);
        if expected != Some(self.values.len() as u64) {
            return Err(GuidanceError::new(
                "attention",
                format!(
                    "camera {}: {} values for {heads} heads x {}x{} (at most \
                     {MAX_ATTENTION_VALUES} values)",
                    clip(&self.camera),
                    self.values.len(),
                    self.grid_rows,
                    self.grid_cols
                ),
            ));
        }
        AttentionGrid::from_heads(
            heads as usize,
            self.grid_rows as usize,
            self.grid_cols as usize,
            &self.values,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info() -> BackendInfo {
        BackendInfo {
            name: "m".into(),
            version: "1".into(),
            num_layers: 4,
            cameras: vec![CameraSpec {
                name: "a".into(),
                width: 4,
                height: 4,
                tokens: TokenLayout { grid_rows: 2, grid_cols: 2, token_offset: 1 },
                required: true,
            }],
            action_dim: 2,
            action_horizon: 3,
            supports_attention: true,
            supports_per_head: false,
        }
    }

    #[test]
    fn image_checks_byte_count() {
        assert!(RgbImage::new(2, 2, vec![0u8; 12]).is_ok());
        let e = RgbImage::new(2, 2, vec![0u8; 11]).unwrap_err();
        assert_eq!(e.field, "image.data");
        assert!(e.reason.contains("expected 12 bytes"), "{e}");
        assert!(RgbImage::new(0, 2, vec![]).is_err());
        let img = RgbImage::new(1, 1, vec![1, 2, 3]).unwrap();
        assert_eq!(RgbImage::from_frame(img.to_frame().unwrap()), img);
    }

    #[test]
    fn info_and_chunks_are_checked() {
        let mut i = info();
        assert!(i.validate().is_ok());
        let ok = ActionChunk { horizon: 3, dim: 2, values: vec![0.0; 6] };
        assert!(ok.check(&i).is_ok());
        let nan = ActionChunk { values: vec![f32::NAN; 6], ..ok.clone() };
        assert!(nan.check(&i).is_err());
        let short = ActionChunk { values: vec![0.0; 5], ..ok };
        assert!(short.check(&i).is_err());
        i.cameras.push(i.cameras[0].clone());
        assert!(i.validate().is_err());
    }

    #[test]
    fn attention_grid_must_match_layout() {
        let layout = info().cameras[0].tokens;
        let a = CameraAttention {
            camera: "a".into(),
            heads: 2,
            grid_rows: 2,
            grid_cols: 2,
            values: vec![1.0, 2.0, 3.0, 4.0, 3.0, 4.0, 5.0, 6.0],
        };
        assert_eq!(a.grid(&layout).unwrap().values(), &[2.0, 3.0, 4.0, 5.0]);
        let wrong = CameraAttention { grid_rows: 1, grid_cols: 4, ..a };
        assert!(wrong.grid(&layout).unwrap_err().reason.contains("announced 2x2"));
    }

    #[test]
    fn hostile_info_is_refused() {
        let huge = |rows: u32, cols: u32| {
            let mut i = info();
            i.cameras[0].width = 0;
            i.cameras[0].height = 0;
            i.cameras[0].tokens.grid_rows = rows;
            i.cameras[0].tokens.grid_cols = cols;
            i.validate().unwrap_err().to_string()
        };
        assert!(huge(1 << 24, 1 << 24).contains("limit is 65536"), "{}", huge(1 << 24, 1 << 24));
        assert!(huge(u32::MAX, u32::MAX).contains("tokens"));
        let mut i = info();
        i.cameras[0].tokens.grid_rows = 8;
        assert!(i.validate().unwrap_err().to_string().contains("more patches than pixels"));
        let mut i = info();
        (i.action_horizon, i.action_dim) = (u32::MAX, u32::MAX);
        assert!(i.validate().unwrap_err().to_string().contains("exceeds the limit"));
        let mut i = info();
        i.cameras[0].tokens.token_offset = u32::MAX;
        assert!(i.validate().unwrap_err().to_string().contains("overflows"));
        let mut i = info();
        i.cameras[0].name = "x".repeat(10_000);
        let e = i.validate().unwrap_err().to_string();
        assert!(e.len() < 200, "{e}");
    }

    #[test]
    fn attention_sizes_that_wrap_are_refused() {
        // 2^24 heads x 2^20 x 2^20 wraps to 0 in 64-bit usize arithmetic.
        let layout = TokenLayout { grid_rows: 1 << 20, grid_cols: 1 << 20, token_offset: 0 };
        let a = CameraAttention {
            camera: "a".into(),
            heads: 1 << 24,
            grid_rows: 1 << 20,
            grid_cols: 1 << 20,
            values: Vec::new(),
        };
        assert!(a.grid(&layout).unwrap_err().reason.contains("limit of 1024"));
        let a = CameraAttention { heads: 4, ..a };
        assert!(a.grid(&layout).unwrap_err().reason.contains("0 values for 4 heads"));
        let layout = TokenLayout { grid_rows: 1 << 31, grid_cols: 1 << 31, token_offset: 0 };
        let a = CameraAttention { grid_rows: 1 << 31, grid_cols: 1 << 31, ..a };
        assert!(a.grid(&layout).is_err());
    }
}
