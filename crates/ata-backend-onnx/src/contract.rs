//! The ata ONNX contract: what a model's inputs, outputs and `metadata_props` must be, read
//! and checked once at load time (see the crate README for the full text).

use std::collections::{BTreeMap, BTreeSet};

use crate::error::ContractError;
use crate::state::StateLayout;

/// Prefix of a camera's image input: camera `agentview` is fed to `image_agentview`.
pub const IMAGE_INPUT_PREFIX: &str = "image_";
/// The instruction input (token ids or an embedding).
pub const INSTRUCTION_INPUT: &str = "instruction";
/// The proprioceptive state input.
pub const STATE_INPUT: &str = "state";
/// The action chunk output.
pub const ACTIONS_OUTPUT: &str = "actions";
/// The optional attention output (last query token's row, per exported layer and head).
pub const ATTENTION_OUTPUT: &str = "attention";
/// The contract version this crate implements (`ata.contract`).
pub const CONTRACT_VERSION: &str = "1";

/// Element type of a model input or output, as far as the contract cares.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ElementType {
    /// `float32`.
    Float32,
    /// `int64`.
    Int64,
    /// `int32`.
    Int32,
    /// Anything else (named as ONNX Runtime prints it).
    Other(String),
}

impl std::fmt::Display for ElementType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Float32 => f.write_str("float32"),
            Self::Int64 => f.write_str("int64"),
            Self::Int32 => f.write_str("int32"),
            Self::Other(s) => f.write_str(s),
        }
    }
}

/// One model input or output: name, element type and shape (`-1` = dynamic dimension;
/// `shape == None`: not a tensor).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorInfo {
    /// Name.
    pub name: String,
    /// Element type.
    pub dtype: ElementType,
    /// Dimensions, `-1` where dynamic; `None` for sequences and maps.
    pub shape: Option<Vec<i64>>,
}

impl TensorInfo {
    fn describe(&self) -> String {
        match &self.shape {
            Some(s) => {
                let dims: Vec<String> =
                    s.iter().map(|d| if *d < 0 { "?".into() } else { d.to_string() }).collect();
                format!("{} [{}]", self.dtype, dims.join(", "))
            }
            None => format!("{} (not a tensor)", self.dtype),
        }
    }
}

/// Memory layout of the image inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageLayout {
    /// `[batch, 3, height, width]` (PyTorch).
    Nchw,
    /// `[batch, height, width, 3]` (TensorFlow / JAX).
    Nhwc,
}

/// One camera the model consumes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CameraContract {
    /// Camera name (`ata.cameras`).
    pub name: String,
    /// Its input name (`image_<name>`).
    pub input: String,
    /// Input width, pixels.
    pub width: u32,
    /// Input height, pixels.
    pub height: u32,
    /// Patch grid rows.
    pub grid_rows: u32,
    /// Patch grid columns.
    pub grid_cols: u32,
    /// Sequence position of the first image token.
    pub token_offset: u32,
}

impl CameraContract {
    /// One past the last image token.
    pub fn token_end(&self) -> u64 {
        u64::from(self.token_offset) + u64::from(self.grid_rows) * u64::from(self.grid_cols)
    }
}

/// How the instruction string is turned into the `instruction` input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InstructionEncoding {
    /// `ata.instruction = bytes`: UTF-8 bytes + 1, right-padded with 0 to `tokens` ids;
    /// longer instructions are rejected.
    Bytes {
        /// Sequence length.
        tokens: usize,
        /// `int64` or `int32` ids.
        int32: bool,
    },
    /// `ata.instruction = embedding:<key>`: the float vector `state.extra[<key>]` sent by the
    /// client (e.g. a sentence embedding), `dim` values.
    Embedding {
        /// The `state.extra` key.
        key: String,
        /// Values expected (`None`: whatever the input's dynamic dimension takes).
        dim: Option<usize>,
    },
}

/// The attention output's layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttentionContract {
    /// Decoder layers exported, in output order (`ata.attention_layers`; default all).
    pub layers: Vec<u32>,
    /// Heads, when the output's dimension is static.
    pub heads: Option<usize>,
    /// Key sequence length, when static.
    pub seq_len: Option<usize>,
}

/// A model's contract, validated against its signature.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// `ata.name`.
    pub name: Option<String>,
    /// `ata.version`.
    pub version: Option<String>,
    /// Cameras in model order.
    pub cameras: Vec<CameraContract>,
    /// Image memory layout (`ata.image_layout`).
    pub image_layout: ImageLayout,
    /// Per-channel mean subtracted after scaling to `[0, 1]` (`ata.image_mean`).
    pub image_mean: [f32; 3],
    /// Per-channel divisor applied after the mean (`ata.image_std`).
    pub image_std: [f32; 3],
    /// The instruction input, if the model has one.
    pub instruction: Option<InstructionEncoding>,
    /// The state input's layout and static size, if the model has one.
    pub state: Option<(StateLayout, Option<usize>)>,
    /// Actions per chunk.
    pub action_horizon: u32,
    /// Values per action.
    pub action_dim: u32,
    /// Decoder layers.
    pub num_layers: u32,
    /// The attention output, if the model has one.
    pub attention: Option<AttentionContract>,
    /// Non-fatal findings (unknown `ata.*` keys, unused metadata), logged at load.
    pub warnings: Vec<String>,
}

struct Meta<'a> {
    map: &'a BTreeMap<String, String>,
    used: BTreeSet<String>,
}

impl<'a> Meta<'a> {
    fn get(&mut self, key: &str) -> Option<&'a str> {
        self.used.insert(key.to_string());
        self.map.get(key).map(|s| s.trim())
    }

    fn required(&mut self, key: &str) -> Result<&'a str, ContractError> {
        self.get(key).ok_or_else(|| {
            ContractError::new(format!("metadata {key}"), "missing (see the ata ONNX contract)")
        })
    }

    fn number(&mut self, key: &str, min: u32) -> Result<Option<u32>, ContractError> {
        let Some(text) = self.get(key) else { return Ok(None) };
        match text.parse::<u32>() {
            Ok(v) if v >= min => Ok(Some(v)),
            _ => Err(ContractError::new(
                format!("metadata {key}"),
                format!("must be an integer >= {min}, got {text:?}"),
            )),
        }
    }

    fn required_number(&mut self, key: &str, min: u32) -> Result<u32, ContractError> {
        self.required(key)?;
        self.number(key, min)?.ok_or_else(|| ContractError::new(key, "missing"))
    }

    /// `ata.camera.<cam>.<key>`, else `ata.<key>`.
    fn camera_number(&mut self, cam: &str, key: &str, min: u32) -> Result<u32, ContractError> {
        let specific = format!("ata.camera.{cam}.{key}");
        if let Some(v) = self.number(&specific, min)? {
            return Ok(v);
        }
        let global = format!("ata.{key}");
        self.number(&global, min)?.ok_or_else(|| {
            ContractError::new(
                format!("metadata {specific}"),
                format!("missing (nor is {global} set)"),
            )
        })
    }

    fn triple(&mut self, key: &str, default: f32) -> Result<[f32; 3], ContractError> {
        let Some(text) = self.get(key) else { return Ok([default; 3]) };
        let bad = || {
            ContractError::new(
                format!("metadata {key}"),
                format!("must be 3 comma-separated finite numbers (R,G,B), got {text:?}"),
            )
        };
        let v: Vec<f32> = text
            .split(',')
            .map(|s| s.trim().parse::<f32>())
            .collect::<Result<_, _>>()
            .map_err(|_| bad())?;
        match v.as_slice() {
            [r, g, b] if v.iter().all(|x| x.is_finite()) => Ok([*r, *g, *b]),
            _ => Err(bad()),
        }
    }
}

fn valid_camera_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
}

/// Dimension `i` of `shape` must be `want` or dynamic.
fn dim_ok(shape: &[i64], i: usize, want: usize) -> bool {
    shape.get(i).is_some_and(|d| *d < 0 || *d as u64 == want as u64)
}

fn static_dim(shape: &[i64], i: usize) -> Option<usize> {
    shape.get(i).and_then(|d| usize::try_from(*d).ok())
}

fn tensor<'a>(
    t: &'a TensorInfo,
    kind: &str,
    dtypes: &[ElementType],
    rank: &[usize],
    expected: &str,
) -> Result<&'a [i64], ContractError> {
    let field = format!("{kind} {}", t.name);
    let Some(shape) = &t.shape else {
        return Err(ContractError::new(
            field,
            format!("must be a tensor {expected}, got {}", t.describe()),
        ));
    };
    if !dtypes.contains(&t.dtype) || !rank.contains(&shape.len()) {
        return Err(ContractError::new(field, format!("must be {expected}, got {}", t.describe())));
    }
    Ok(shape)
}

fn batch_ok(
    t: &TensorInfo,
    shape: &[i64],
    kind: &str,
    expected: &str,
) -> Result<(), ContractError> {
    if dim_ok(shape, 0, 1) {
        Ok(())
    } else {
        Err(ContractError::new(
            format!("{kind} {}", t.name),
            format!(
                "batch dimension must be 1 or dynamic: expected {expected}, got {}",
                t.describe()
            ),
        ))
    }
}

impl Contract {
    /// Reads the contract from a model's metadata and checks its inputs and outputs against
    /// it. Errors name the input, output or metadata key and what was expected.
    pub fn from_signature(
        metadata: &BTreeMap<String, String>,
        inputs: &[TensorInfo],
        outputs: &[TensorInfo],
    ) -> Result<Self, ContractError> {
        let mut meta = Meta { map: metadata, used: BTreeSet::new() };
        match meta.get("ata.contract") {
            Some(CONTRACT_VERSION) => {}
            Some(other) => {
                return Err(ContractError::new(
                    "metadata ata.contract",
                    format!(
                        "version {other:?} is not supported (this build reads {CONTRACT_VERSION:?})"
                    ),
                ));
            }
            None => {
                return Err(ContractError::new(
                    "metadata ata.contract",
                    format!(
                        "missing: the model does not declare the ata ONNX contract (set \
                         metadata_props ata.contract = {CONTRACT_VERSION:?} and the other ata.* keys)"
                    ),
                ));
            }
        }
        let name = meta.get("ata.name").map(str::to_string);
        let version = meta.get("ata.version").map(str::to_string);

        let names: Vec<&str> = meta.required("ata.cameras")?.split(',').map(str::trim).collect();
        let mut cameras: Vec<CameraContract> = Vec::new();
        for cam in &names {
            if !valid_camera_name(cam) {
                return Err(ContractError::new(
                    "metadata ata.cameras",
                    format!("camera name {cam:?} must be non-empty ASCII letters, digits, _ - ."),
                ));
            }
            if cameras.iter().any(|c| c.name == *cam) {
                return Err(ContractError::new(
                    "metadata ata.cameras",
                    format!("{cam:?} is listed twice"),
                ));
            }
            cameras.push(CameraContract {
                name: cam.to_string(),
                input: format!("{IMAGE_INPUT_PREFIX}{cam}"),
                width: meta.camera_number(cam, "image_width", 1)?,
                height: meta.camera_number(cam, "image_height", 1)?,
                grid_rows: meta.camera_number(cam, "grid_rows", 1)?,
                grid_cols: meta.camera_number(cam, "grid_cols", 1)?,
                token_offset: meta.required_number(&format!("ata.camera.{cam}.token_offset"), 0)?,
            });
        }
        for (i, a) in cameras.iter().enumerate() {
            for b in &cameras[..i] {
                if u64::from(a.token_offset) < b.token_end()
                    && u64::from(b.token_offset) < a.token_end()
                {
                    return Err(ContractError::new(
                        format!("metadata ata.camera.{}.token_offset", a.name),
                        format!(
                            "image tokens {}..{} overlap camera {:?}'s {}..{}",
                            a.token_offset,
                            a.token_end(),
                            b.name,
                            b.token_offset,
                            b.token_end()
                        ),
                    ));
                }
            }
        }
        let image_layout = match meta.get("ata.image_layout").unwrap_or("nchw") {
            "nchw" => ImageLayout::Nchw,
            "nhwc" => ImageLayout::Nhwc,
            other => {
                return Err(ContractError::new(
                    "metadata ata.image_layout",
                    format!("must be \"nchw\" or \"nhwc\", got {other:?}"),
                ));
            }
        };
        let image_mean = meta.triple("ata.image_mean", 0.0)?;
        let image_std = meta.triple("ata.image_std", 1.0)?;
        if image_std.iter().any(|s| *s <= 0.0) {
            return Err(ContractError::new("metadata ata.image_std", "every value must be > 0"));
        }
        let action_horizon = meta.required_number("ata.action_horizon", 1)?;
        let action_dim = meta.required_number("ata.action_dim", 1)?;
        let num_layers = meta.required_number("ata.num_layers", 1)?;

        // Inputs: every camera's image, optionally instruction and state, nothing else.
        let mut expected: Vec<String> = cameras.iter().map(|c| c.input.clone()).collect();
        expected.push(INSTRUCTION_INPUT.into());
        expected.push(STATE_INPUT.into());
        for t in inputs {
            if !expected.contains(&t.name) {
                return Err(ContractError::new(
                    format!("input {}", t.name),
                    format!(
                        "is not part of the contract; the inputs may be: {} (cameras from \
                         metadata ata.cameras = {:?})",
                        expected.join(", "),
                        names.join(",")
                    ),
                ));
            }
        }
        let find = |n: &str| inputs.iter().find(|t| t.name == n);
        for cam in &cameras {
            let Some(t) = find(&cam.input) else {
                let have: Vec<&str> = inputs.iter().map(|t| t.name.as_str()).collect();
                return Err(ContractError::new(
                    format!("input {}", cam.input),
                    format!(
                        "missing: camera {:?} (metadata ata.cameras) needs it; the model's \
                         inputs are: {}",
                        cam.name,
                        have.join(", ")
                    ),
                ));
            };
            let (w, h) = (cam.width as usize, cam.height as usize);
            let want = match image_layout {
                ImageLayout::Nchw => format!("float32 [1, 3, {h}, {w}]"),
                ImageLayout::Nhwc => format!("float32 [1, {h}, {w}, 3]"),
            };
            let shape = tensor(t, "input", &[ElementType::Float32], &[4], &want)?;
            batch_ok(t, shape, "input", &want)?;
            let ok = match image_layout {
                ImageLayout::Nchw => {
                    dim_ok(shape, 1, 3) && dim_ok(shape, 2, h) && dim_ok(shape, 3, w)
                }
                ImageLayout::Nhwc => {
                    dim_ok(shape, 1, h) && dim_ok(shape, 2, w) && dim_ok(shape, 3, 3)
                }
            };
            if !ok {
                return Err(ContractError::new(
                    format!("input {}", t.name),
                    format!(
                        "shape must be {want} (metadata: camera {:?} is {w}x{h}, layout {}), got {}",
                        cam.name,
                        if image_layout == ImageLayout::Nchw { "nchw" } else { "nhwc" },
                        t.describe()
                    ),
                ));
            }
        }

        let instruction_meta = meta.get("ata.instruction");
        let instruction = match (find(INSTRUCTION_INPUT), instruction_meta) {
            (None, None) => None,
            (None, Some(_)) => {
                return Err(ContractError::new(
                    "metadata ata.instruction",
                    format!("is set but the model has no input {INSTRUCTION_INPUT:?}"),
                ));
            }
            (Some(_), None) => {
                return Err(ContractError::new(
                    "metadata ata.instruction",
                    format!(
                        "missing: the model has an input {INSTRUCTION_INPUT:?}; set it to \
                         \"bytes\" or \"embedding:<state.extra key>\""
                    ),
                ));
            }
            (Some(t), Some(kind)) => Some(Self::instruction(&mut meta, t, kind)?),
        };

        let state = match (find(STATE_INPUT), meta.get("ata.state_layout")) {
            (None, None) => None,
            (None, Some(_)) => {
                return Err(ContractError::new(
                    "metadata ata.state_layout",
                    format!("is set but the model has no input {STATE_INPUT:?}"),
                ));
            }
            (Some(_), None) => {
                return Err(ContractError::new(
                    "metadata ata.state_layout",
                    format!("missing: the model has an input {STATE_INPUT:?}"),
                ));
            }
            (Some(t), Some(text)) => {
                let layout = StateLayout::parse(text)
                    .map_err(|reason| ContractError::new("metadata ata.state_layout", reason))?;
                let want = match layout.fixed_len() {
                    Some(n) => format!("float32 [1, {n}]"),
                    None => "float32 [1, n]".to_string(),
                };
                let shape = tensor(t, "input", &[ElementType::Float32], &[2], &want)?;
                batch_ok(t, shape, "input", &want)?;
                let dim = static_dim(shape, 1);
                if let (Some(d), Some(n)) = (dim, layout.fixed_len())
                    && d != n
                {
                    return Err(ContractError::new(
                        format!("input {STATE_INPUT}"),
                        format!(
                            "has {d} values but metadata ata.state_layout = {text:?} makes {n}"
                        ),
                    ));
                }
                Some((layout, dim))
            }
        };

        let Some(actions) = outputs.iter().find(|t| t.name == ACTIONS_OUTPUT) else {
            let have: Vec<&str> = outputs.iter().map(|t| t.name.as_str()).collect();
            return Err(ContractError::new(
                format!("output {ACTIONS_OUTPUT}"),
                format!("missing; the model's outputs are: {}", have.join(", ")),
            ));
        };
        let (ah, ad) = (action_horizon as usize, action_dim as usize);
        let want = format!("float32 [1, {ah}, {ad}] or [{ah}, {ad}]");
        let shape = tensor(actions, "output", &[ElementType::Float32], &[2, 3], &want)?;
        let lead = shape.len() - 2;
        if (lead == 1 && !dim_ok(shape, 0, 1))
            || !dim_ok(shape, lead, ah)
            || !dim_ok(shape, lead + 1, ad)
        {
            return Err(ContractError::new(
                format!("output {ACTIONS_OUTPUT}"),
                format!(
                    "shape must be {want} (metadata ata.action_horizon = {ah}, ata.action_dim = \
                     {ad}), got {}",
                    actions.describe()
                ),
            ));
        }

        let layers_meta = meta.get("ata.attention_layers");
        let mut warnings = Vec::new();
        let attention = match outputs.iter().find(|t| t.name == ATTENTION_OUTPUT) {
            None => {
                if layers_meta.is_some() {
                    warnings.push(format!(
                        "metadata ata.attention_layers is set but the model has no output \
                         {ATTENTION_OUTPUT:?}: the attention probe is unsupported"
                    ));
                }
                None
            }
            Some(t) => Some(Self::attention(t, layers_meta, num_layers, &cameras)?),
        };

        for key in metadata.keys() {
            if key.starts_with("ata.") && !meta.used.contains(key) {
                warnings.push(format!("metadata {key} is not part of the contract (typo?)"));
            }
        }
        Ok(Self {
            name,
            version,
            cameras,
            image_layout,
            image_mean,
            image_std,
            instruction,
            state,
            action_horizon,
            action_dim,
            num_layers,
            attention,
            warnings,
        })
    }

    fn instruction(
        meta: &mut Meta<'_>,
        t: &TensorInfo,
        kind: &str,
    ) -> Result<InstructionEncoding, ContractError> {
        let tokens_meta = meta.number("ata.instruction_tokens", 1)?;
        if kind == "bytes" {
            let want = "int64 (or int32) [1, tokens]";
            let shape = tensor(t, "input", &[ElementType::Int64, ElementType::Int32], &[2], want)?;
            batch_ok(t, shape, "input", want)?;
            let tokens = match (static_dim(shape, 1), tokens_meta) {
                (Some(d), Some(m)) if d != m as usize => {
                    return Err(ContractError::new(
                        format!("input {INSTRUCTION_INPUT}"),
                        format!("has {d} tokens but metadata ata.instruction_tokens = {m}"),
                    ));
                }
                (Some(d), _) if d > 0 => d,
                (_, Some(m)) => m as usize,
                _ => {
                    return Err(ContractError::new(
                        "metadata ata.instruction_tokens",
                        format!(
                            "missing: input {INSTRUCTION_INPUT}'s token dimension is dynamic, so \
                             the metadata must give the length"
                        ),
                    ));
                }
            };
            return Ok(InstructionEncoding::Bytes { tokens, int32: t.dtype == ElementType::Int32 });
        }
        if let Some(key) = kind.strip_prefix("embedding:") {
            let key = key.trim();
            if key.is_empty() {
                return Err(ContractError::new(
                    "metadata ata.instruction",
                    "embedding: needs a key",
                ));
            }
            let want = "float32 [1, dim]";
            let shape = tensor(t, "input", &[ElementType::Float32], &[2], want)?;
            batch_ok(t, shape, "input", want)?;
            return Ok(InstructionEncoding::Embedding {
                key: key.to_string(),
                dim: static_dim(shape, 1),
            });
        }
        Err(ContractError::new(
            "metadata ata.instruction",
            format!("must be \"bytes\" or \"embedding:<state.extra key>\", got {kind:?}"),
        ))
    }

    fn attention(
        t: &TensorInfo,
        layers_meta: Option<&str>,
        num_layers: u32,
        cameras: &[CameraContract],
    ) -> Result<AttentionContract, ContractError> {
        let layers: Vec<u32> = match layers_meta {
            None => (0..num_layers).collect(),
            Some(text) => {
                let mut v = Vec::new();
                for part in text.split(',') {
                    let l = part.trim().parse::<u32>().ok().filter(|l| *l < num_layers).ok_or_else(|| {
                        ContractError::new(
                            "metadata ata.attention_layers",
                            format!(
                                "{part:?} is not a layer index below ata.num_layers = {num_layers}"
                            ),
                        )
                    })?;
                    if v.contains(&l) {
                        return Err(ContractError::new(
                            "metadata ata.attention_layers",
                            format!("layer {l} is listed twice"),
                        ));
                    }
                    v.push(l);
                }
                v
            }
        };
        let want = format!("float32 [1, {}, heads, sequence]", layers.len());
        let shape = tensor(t, "output", &[ElementType::Float32], &[4], &want)?;
        if !dim_ok(shape, 0, 1) || !dim_ok(shape, 1, layers.len()) || shape[2] == 0 {
            return Err(ContractError::new(
                format!("output {ATTENTION_OUTPUT}"),
                format!(
                    "shape must be {want} ({} exported layers: metadata ata.attention_layers, \
                     default all ata.num_layers), got {}",
                    layers.len(),
                    t.describe()
                ),
            ));
        }
        let seq_len = static_dim(shape, 3);
        if let Some(s) = seq_len {
            for c in cameras {
                if c.token_end() > s as u64 {
                    return Err(ContractError::new(
                        format!("metadata ata.camera.{}.token_offset", c.name),
                        format!(
                            "camera {:?}'s image tokens {}..{} run past output {ATTENTION_OUTPUT}'s \
                             sequence of {s}",
                            c.name,
                            c.token_offset,
                            c.token_end()
                        ),
                    ));
                }
            }
        }
        Ok(AttentionContract { layers, heads: static_dim(shape, 2), seq_len })
    }
}

#[cfg(test)]
mod tests;
