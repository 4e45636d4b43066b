//! A deterministic in-process mock policy for tests and benchmarks.
//!
//! - Actions are a pure function of what the policy receives ([`mock_actions`]): per-camera
//!   channel means and a 64-bit hash of the pixels, the instruction and the state, so a test can
//!   prove exactly which image reached the policy.
//! - Attention is a known pattern ([`MockBackend::attention_values`]): a Gaussian blob centred
//!   on a configurable patch of each camera's grid.
//! - [`MockControl`] injects latency, failures, an outage and a gate that holds calls in
//!   flight, and records what predict received.

mod control;

use std::sync::Arc;
use std::time::Duration;

use ata_backend_core::{
    ActionChunk, AttentionRequest, Backend, BackendError, BackendInfo, CameraAttention, CameraSpec,
    Observation, PredictRequest, TokenLayout,
};

pub use control::{MockControl, Received};

/// One mock camera: its input size, token grid and where its attention peaks.
#[derive(Debug, Clone, PartialEq)]
pub struct MockCamera {
    /// Camera name.
    pub name: String,
    /// Expected frame width (0 = any).
    pub width: u32,
    /// Expected frame height (0 = any).
    pub height: u32,
    /// Token grid rows.
    pub grid_rows: u32,
    /// Token grid columns.
    pub grid_cols: u32,
    /// Attention peak, in patch coordinates `(row, col)` (fractional allowed).
    pub peak: (f64, f64),
    /// Blob standard deviation, patches.
    pub sigma: f64,
}

/// The mock model's shape and behaviour.
#[derive(Debug, Clone, PartialEq)]
pub struct MockConfig {
    /// Model name reported by `info`.
    pub name: String,
    /// Cameras in model order; token offsets are assigned consecutively after one BOS token.
    pub cameras: Vec<MockCamera>,
    /// Values per action.
    pub action_dim: u32,
    /// Actions per chunk.
    pub action_horizon: u32,
    /// Decoder layers.
    pub num_layers: u32,
    /// Attention heads (per-head grids are scaled copies whose mean is the blob).
    pub heads: u32,
    /// Whether the attention probe is implemented.
    pub supports_attention: bool,
    /// Added latency of every predict call.
    pub predict_latency: Duration,
    /// Added latency of every attention call.
    pub attention_latency: Duration,
}

impl Default for MockConfig {
    /// Two 224×224 cameras (`agentview`, `wrist`) with OpenVLA's 16×16 grid, 7-dim actions,
    /// horizon 8, 32 layers, 8 heads, no latency.
    fn default() -> Self {
        let cam = |name: &str, peak| MockCamera {
            name: name.into(),
            width: 224,
            height: 224,
            grid_rows: 16,
            grid_cols: 16,
            peak,
            sigma: 2.0,
        };
        Self {
            name: "ata-mock".into(),
            cameras: vec![cam("agentview", (5.0, 10.0)), cam("wrist", (8.0, 4.0))],
            action_dim: 7,
            action_horizon: 8,
            num_layers: 32,
            heads: 8,
            supports_attention: true,
            predict_latency: Duration::ZERO,
            attention_latency: Duration::ZERO,
        }
    }
}

/// The mock policy. Clone-free sharing: wrap it in an `Arc`; [`MockBackend::control`] is shared
/// with tests.
pub struct MockBackend {
    config: MockConfig,
    info: BackendInfo,
    control: Arc<MockControl>,
}

impl MockBackend {
    /// A mock with `config` and a fresh control handle.
    pub fn new(config: MockConfig) -> Self {
        let mut offset = 1;
        let cameras = config
            .cameras
            .iter()
            .map(|c| {
                let spec = CameraSpec {
                    name: c.name.clone(),
                    width: c.width,
                    height: c.height,
                    tokens: TokenLayout {
                        grid_rows: c.grid_rows,
                        grid_cols: c.grid_cols,
                        token_offset: offset,
                    },
                    required: false,
                };
                offset += c.grid_rows * c.grid_cols;
                spec
            })
            .collect();
        let info = BackendInfo {
            name: config.name.clone(),
            version: env!("CARGO_PKG_VERSION").into(),
            num_layers: config.num_layers,
            cameras,
            action_dim: config.action_dim,
            action_horizon: config.action_horizon,
            supports_attention: config.supports_attention,
            supports_per_head: config.supports_attention,
        };
        Self { config, info, control: Arc::new(MockControl::default()) }
    }

    /// The failure-injection and recording handle.
    pub fn control(&self) -> Arc<MockControl> {
        Arc::clone(&self.control)
    }

    /// The configuration.
    pub fn config(&self) -> &MockConfig {
        &self.config
    }

    /// The probe's answer for camera `name`: `heads × rows × cols` values (head-major,
    /// row-major), or `None` for an unknown camera. With `heads == 1` it is the normalised blob
    /// `exp(-d² / 2σ²) / Σ`; head `h` of `H` is the blob scaled by `1 + 0.1 (h − (H−1)/2)`,
    /// so the head mean is the blob.
    pub fn attention_values(&self, name: &str, heads: u32) -> Option<Vec<f32>> {
        let cam = self.config.cameras.iter().find(|c| c.name == name)?;
        let (rows, cols) = (cam.grid_rows as usize, cam.grid_cols as usize);
        let two_s2 = 2.0 * cam.sigma.max(1e-3).powi(2);
        let blob: Vec<f64> = (0..rows * cols)
            .map(|i| {
                let (r, c) = ((i / cols) as f64, (i % cols) as f64);
                let d2 = (r - cam.peak.0).powi(2) + (c - cam.peak.1).powi(2);
                (-d2 / two_s2).exp()
            })
            .collect();
        let sum: f64 = blob.iter().sum::<f64>().max(f64::MIN_POSITIVE);
        let heads = heads.max(1);
        let mid = f64::from(heads - 1) / 2.0;
        let mut out = Vec::with_capacity(rows * cols * heads as usize);
        for h in 0..heads {
            let scale = 1.0 + 0.1 * (f64::from(h) - mid);
            out.extend(blob.iter().map(|v| (v / sum * scale) as f32));
        }
        Some(out)
    }

    fn check_observation(&self, obs: &Observation) -> Result<(), BackendError> {
        for (i, cam) in obs.cameras.iter().enumerate() {
            let Some(spec) = self.info.camera(&cam.name) else {
                return Err(BackendError::InvalidInput {
                    field: format!("observation.cameras[{i}].name"),
                    reason: format!("unknown camera {:?}", cam.name),
                });
            };
            let (w, h) = (cam.image.width(), cam.image.height());
            if (spec.width != 0 && spec.width != w) || (spec.height != 0 && spec.height != h) {
                return Err(BackendError::InvalidInput {
                    field: format!("observation.cameras[{i}].image"),
                    reason: format!("{w}x{h} but the model expects {}x{}", spec.width, spec.height),
                });
            }
        }
        Ok(())
    }
}

impl Default for MockBackend {
    fn default() -> Self {
        Self::new(MockConfig::default())
    }
}

#[async_trait::async_trait]
impl Backend for MockBackend {
    async fn info(&self) -> Result<BackendInfo, BackendError> {
        self.control.check_down()?;
        Ok(self.info.clone())
    }

    async fn predict(&self, request: PredictRequest<'_>) -> Result<ActionChunk, BackendError> {
        let _in_flight = self.control.enter_predict().await?;
        sleep(self.config.predict_latency).await;
        self.check_observation(request.observation)?;
        self.control.record(request.context, request.observation);
        let values = mock_actions(
            request.observation,
            self.config.action_horizon as usize,
            self.config.action_dim as usize,
        );
        Ok(ActionChunk { horizon: self.config.action_horizon, dim: self.config.action_dim, values })
    }

    async fn attention(
        &self,
        request: AttentionRequest<'_>,
    ) -> Result<Vec<CameraAttention>, BackendError> {
        self.control.enter_attention()?;
        sleep(self.config.attention_latency + self.control.extra_attention_latency()).await;
        if !self.config.supports_attention {
            return Err(BackendError::Unsupported("attention".into()));
        }
        if request.layer >= self.config.num_layers {
            return Err(BackendError::InvalidInput {
                field: "layer".into(),
                reason: format!(
                    "layer {} out of range: the model has {} layers",
                    request.layer, self.config.num_layers
                ),
            });
        }
        self.check_observation(request.observation)?;
        let heads = if request.per_head { self.config.heads.max(1) } else { 1 };
        request
            .cameras
            .iter()
            .map(|name| {
                let cam = self.config.cameras.iter().find(|c| &c.name == name);
                let values = self.attention_values(name, heads);
                match (cam, values) {
                    (Some(cam), Some(values)) => Ok(CameraAttention {
                        camera: name.clone(),
                        heads,
                        grid_rows: cam.grid_rows,
                        grid_cols: cam.grid_cols,
                        values,
                    }),
                    _ => Err(BackendError::InvalidInput {
                        field: "cameras".into(),
                        reason: format!("unknown camera {name:?}"),
                    }),
                }
            })
            .collect()
    }
}

async fn sleep(d: Duration) {
    if !d.is_zero() {
        tokio::time::sleep(d).await;
    }
}

/// Features of one frame: mean R, G, B in `[0, 1]` and three 21-bit slices of a hash of the
/// bytes (exactly representable in `f32`, so any changed pixel changes the actions).
pub fn frame_features(data: &[u8]) -> [f32; 6] {
    let mut sums = [0u64; 3];
    for px in data.chunks_exact(3) {
        sums[0] += u64::from(px[0]);
        sums[1] += u64::from(px[1]);
        sums[2] += u64::from(px[2]);
    }
    let n = (data.len() / 3).max(1) as f64 * 255.0;
    let h = hash_bytes(data);
    let slice = |shift: u32| ((h >> shift) & 0x1F_FFFF) as f32 / (1u32 << 21) as f32;
    [
        (sums[0] as f64 / n) as f32,
        (sums[1] as f64 / n) as f32,
        (sums[2] as f64 / n) as f32,
        slice(0),
        slice(21),
        slice(42),
    ]
}

/// A fast non-cryptographic 64-bit hash (8 bytes at a time, multiply-xorshift mixing).
pub fn hash_bytes(data: &[u8]) -> u64 {
    const K: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut h = 0x243F_6A88_85A3_08D3u64 ^ data.len() as u64;
    let mut words = data.chunks_exact(8);
    for w in words.by_ref() {
        let mut b = [0u8; 8];
        b.copy_from_slice(w);
        h = (h ^ u64::from_le_bytes(b)).wrapping_mul(K).rotate_left(29);
    }
    for &b in words.remainder() {
        h = (h ^ u64::from(b)).wrapping_mul(K).rotate_left(29);
    }
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^ (h >> 29)
}

/// One 224×224 `agentview` frame of uniform `fill` with `instruction`: the observation the
/// backend crates' tests send through their transports.
pub fn uniform_observation(fill: u8, instruction: &str) -> Observation {
    let image = ata_backend_core::RgbImage::new(224, 224, vec![fill; 224 * 224 * 3])
        .expect("224 x 224 x 3 bytes is a valid frame");
    Observation {
        cameras: vec![ata_backend_core::CameraInput {
            name: "agentview".into(),
            image,
            camera: None,
        }],
        instruction: instruction.into(),
        ..Default::default()
    }
}

/// The mock policy: `horizon × dim` values cycling through the features of every camera (in
/// observation order), a hash of the instruction and the end-effector position and gripper.
pub fn mock_actions(obs: &Observation, horizon: usize, dim: usize) -> Vec<f32> {
    let mut features: Vec<f32> = Vec::with_capacity(6 * obs.cameras.len() + 5);
    for cam in &obs.cameras {
        features.extend(frame_features(cam.image.data()));
    }
    let ih = hash_bytes(obs.instruction.as_bytes());
    features.push((ih & 0x1F_FFFF) as f32 / (1u32 << 21) as f32);
    if let Some(eef) = &obs.state.eef {
        features.extend(eef.position.iter().map(|v| *v as f32));
    }
    features.push(obs.state.gripper.iter().sum());
    (0..horizon * dim).map(|i| features[i % features.len()]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ata_backend_core::CallContext;

    fn obs(fill: u8) -> Observation {
        uniform_observation(fill, "pick")
    }

    #[tokio::test]
    async fn actions_depend_on_pixels() {
        let m = MockBackend::default();
        let ctx = CallContext::default();
        let a = m.predict(PredictRequest { observation: &obs(10), context: &ctx }).await.unwrap();
        let b = m.predict(PredictRequest { observation: &obs(10), context: &ctx }).await.unwrap();
        let c = m.predict(PredictRequest { observation: &obs(11), context: &ctx }).await.unwrap();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.values.len(), 56);
        assert!((a.values[0] - 10.0 / 255.0).abs() < 1e-6);
        assert_eq!(m.control().received().len(), 0, "recording is off by default");
    }

    #[tokio::test]
    async fn attention_is_a_blob_at_the_peak() {
        let m = MockBackend::default();
        let ctx = CallContext::default();
        let cams = vec!["agentview".to_string()];
        let o = obs(0);
        let req = AttentionRequest {
            observation: &o,
            layer: 3,
            cameras: &cams,
            per_head: true,
            context: &ctx,
        };
        let out = m.attention(req).await.unwrap();
        let a = &out[0];
        assert_eq!((a.heads, a.grid_rows, a.grid_cols), (8, 16, 16));
        let grid = a.grid(&m.info().await.unwrap().cameras[0].tokens).unwrap();
        let argmax = grid
            .values()
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.total_cmp(y.1))
            .map(|(i, _)| i)
            .unwrap();
        assert_eq!(argmax, 5 * 16 + 10);
        let bad = AttentionRequest { layer: 32, ..req };
        assert!(matches!(m.attention(bad).await, Err(BackendError::InvalidInput { .. })));
    }

    #[tokio::test]
    async fn failures_are_injected() {
        let m = MockBackend::default();
        let ctl = m.control();
        let ctx = CallContext::default();
        ctl.fail_next_predict(1, BackendError::Internal("boom".into()));
        let o = obs(0);
        assert!(m.predict(PredictRequest { observation: &o, context: &ctx }).await.is_err());
        assert!(m.predict(PredictRequest { observation: &o, context: &ctx }).await.is_ok());
        ctl.set_down(true);
        assert!(matches!(m.info().await, Err(BackendError::Unavailable(_))));
        ctl.set_down(false);
        ctl.set_recording(true);
        m.predict(PredictRequest { observation: &o, context: &ctx }).await.unwrap();
        assert_eq!(ctl.received()[0].observation, o);
        assert_eq!(ctl.predict_calls(), 3);
    }
}
