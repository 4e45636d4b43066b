//! Observation -> model input tensors, checked against the contract.

use ata_backend_core::{BackendError, CameraInput, Observation, RgbImage};

use crate::contract::{
    CameraContract, Contract, INSTRUCTION_INPUT, ImageLayout, InstructionEncoding, STATE_INPUT,
};

/// Values of one input tensor.
#[derive(Debug, Clone, PartialEq)]
pub enum FeedData {
    /// `float32` values.
    F32(Vec<f32>),
    /// `int64` values.
    I64(Vec<i64>),
    /// `int32` values.
    I32(Vec<i32>),
}

/// One input tensor, batch of one.
#[derive(Debug, Clone, PartialEq)]
pub struct Feed {
    /// Input name.
    pub name: String,
    /// Dimensions.
    pub shape: Vec<i64>,
    /// Values, row-major.
    pub data: FeedData,
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> BackendError {
    BackendError::InvalidInput { field: field.into(), reason: reason.into() }
}

impl Contract {
    /// The model's cameras' frames in model order, after checking the observation carries
    /// exactly the model's cameras at the model's sizes.
    pub fn cameras_of<'a>(
        &self,
        obs: &'a Observation,
    ) -> Result<Vec<&'a CameraInput>, BackendError> {
        let names = || self.cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ");
        for (i, cam) in obs.cameras.iter().enumerate() {
            if !self.cameras.iter().any(|c| c.name == cam.name) {
                return Err(invalid(
                    format!("observation.cameras[{i}].name"),
                    format!("unknown camera {:?}; the model takes {}", cam.name, names()),
                ));
            }
        }
        self.cameras
            .iter()
            .map(|spec| {
                let Some(i) = obs.cameras.iter().position(|c| c.name == spec.name) else {
                    return Err(invalid(
                        "observation.cameras",
                        format!("camera {:?} is missing; the model needs {}", spec.name, names()),
                    ));
                };
                let cam = &obs.cameras[i];
                let (w, h) = (cam.image.width(), cam.image.height());
                if (w, h) != (spec.width, spec.height) {
                    return Err(invalid(
                        format!("observation.cameras[{i}].image"),
                        format!(
                            "camera {:?} is {w}x{h} but the model expects {}x{}",
                            spec.name, spec.width, spec.height
                        ),
                    ));
                }
                Ok(cam)
            })
            .collect()
    }

    /// Every input tensor for `obs`: images scaled to `[0, 1]` then `(x - mean) / std` in the
    /// model's layout, instruction ids or embedding, state vector.
    pub fn encode(&self, obs: &Observation) -> Result<Vec<Feed>, BackendError> {
        let frames = self.cameras_of(obs)?;
        let lut = self.image_lut();
        let mut feeds: Vec<Feed> = self
            .cameras
            .iter()
            .zip(frames)
            .map(|(spec, cam)| self.image_feed(spec, &cam.image, &lut))
            .collect();
        if let Some(enc) = &self.instruction {
            let (dim, data) = match enc {
                InstructionEncoding::Bytes { tokens, int32 } => {
                    let bytes = obs.instruction.as_bytes();
                    if bytes.len() > *tokens {
                        return Err(invalid(
                            "instruction",
                            format!(
                                "is {} UTF-8 bytes; the model takes at most {tokens} \
                                 (ata.instruction_tokens)",
                                bytes.len()
                            ),
                        ));
                    }
                    let mut ids = vec![0i64; *tokens];
                    for (id, b) in ids.iter_mut().zip(bytes) {
                        *id = i64::from(*b) + 1;
                    }
                    let data = if *int32 {
                        FeedData::I32(ids.iter().map(|v| *v as i32).collect())
                    } else {
                        FeedData::I64(ids)
                    };
                    (*tokens, data)
                }
                InstructionEncoding::Embedding { key, dim } => {
                    let field = format!("state.extra[{key:?}]");
                    let Some(v) = obs.state.extra.get(key) else {
                        return Err(invalid(
                            field,
                            "missing: the model takes the instruction as this embedding \
                             (ata.instruction)",
                        ));
                    };
                    if let Some(d) = dim
                        && v.len() != *d
                    {
                        return Err(invalid(
                            field,
                            format!(
                                "has {} values; the model's instruction input takes {d}",
                                v.len()
                            ),
                        ));
                    }
                    if v.is_empty() || v.iter().any(|x| !x.is_finite()) {
                        return Err(invalid(field, "must be non-empty and finite"));
                    }
                    (v.len(), FeedData::F32(v.clone()))
                }
            };
            feeds.push(Feed { name: INSTRUCTION_INPUT.into(), shape: vec![1, dim as i64], data });
        }
        if let Some((layout, dim)) = &self.state {
            let v = layout.encode(&obs.state)?;
            if let Some(d) = dim
                && v.len() != *d
            {
                return Err(invalid(
                    "state",
                    format!(
                        "the state layout gives {} values but the model's input {STATE_INPUT} \
                         takes {d}",
                        v.len()
                    ),
                ));
            }
            feeds.push(Feed {
                name: STATE_INPUT.into(),
                shape: vec![1, v.len() as i64],
                data: FeedData::F32(v),
            });
        }
        Ok(feeds)
    }

    /// All-zero inputs of the right shapes (black images, empty instruction): the warm-up.
    pub(crate) fn zero_feeds(&self) -> Vec<Feed> {
        let mut feeds: Vec<Feed> = self
            .cameras
            .iter()
            .map(|c| {
                let (h, w) = (i64::from(c.height), i64::from(c.width));
                let shape = match self.image_layout {
                    ImageLayout::Nchw => vec![1, 3, h, w],
                    ImageLayout::Nhwc => vec![1, h, w, 3],
                };
                let n = (3 * h * w) as usize;
                Feed { name: c.input.clone(), shape, data: FeedData::F32(vec![0.0; n]) }
            })
            .collect();
        if let Some(enc) = &self.instruction {
            let (n, data) = match enc {
                InstructionEncoding::Bytes { tokens, int32: false } => {
                    (*tokens, FeedData::I64(vec![0; *tokens]))
                }
                InstructionEncoding::Bytes { tokens, int32: true } => {
                    (*tokens, FeedData::I32(vec![0; *tokens]))
                }
                InstructionEncoding::Embedding { dim, .. } => {
                    let d = dim.unwrap_or(1);
                    (d, FeedData::F32(vec![0.0; d]))
                }
            };
            feeds.push(Feed { name: INSTRUCTION_INPUT.into(), shape: vec![1, n as i64], data });
        }
        if let Some((layout, dim)) = &self.state {
            let n = dim.or(layout.fixed_len()).unwrap_or(1);
            feeds.push(Feed {
                name: STATE_INPUT.into(),
                shape: vec![1, n as i64],
                data: FeedData::F32(vec![0.0; n]),
            });
        }
        feeds
    }

    /// `lut[c][v] = (v / 255 - mean[c]) / std[c]`, in that order of f32 operations (the same
    /// as numpy's `(x.astype(float32) / 255 - mean) / std`).
    fn image_lut(&self) -> [[f32; 256]; 3] {
        let mut lut = [[0f32; 256]; 3];
        for (c, row) in lut.iter_mut().enumerate() {
            for (v, out) in row.iter_mut().enumerate() {
                *out = (v as f32 / 255.0 - self.image_mean[c]) / self.image_std[c];
            }
        }
        lut
    }

    fn image_feed(&self, spec: &CameraContract, image: &RgbImage, lut: &[[f32; 256]; 3]) -> Feed {
        let (h, w) = (spec.height as usize, spec.width as usize);
        let plane = h * w;
        let px = image.data();
        let mut out = vec![0f32; 3 * plane];
        let shape = match self.image_layout {
            ImageLayout::Nchw => {
                let (r, rest) = out.split_at_mut(plane);
                let (g, b) = rest.split_at_mut(plane);
                for (i, p) in px.chunks_exact(3).enumerate().take(plane) {
                    r[i] = lut[0][usize::from(p[0])];
                    g[i] = lut[1][usize::from(p[1])];
                    b[i] = lut[2][usize::from(p[2])];
                }
                vec![1, 3, h as i64, w as i64]
            }
            ImageLayout::Nhwc => {
                for (o, p) in out.chunks_exact_mut(3).zip(px.chunks_exact(3)) {
                    o[0] = lut[0][usize::from(p[0])];
                    o[1] = lut[1][usize::from(p[1])];
                    o[2] = lut[2][usize::from(p[2])];
                }
                vec![1, h as i64, w as i64, 3]
            }
        };
        Feed { name: spec.input.clone(), shape, data: FeedData::F32(out) }
    }
}
