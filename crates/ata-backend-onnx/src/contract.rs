//! The ata ONNX contract: what a model's inputs, outputs and `metadata_props` must be, read
//! and checked once at load time (see the crate README for the full text).

mod inputs;
mod metadata;
mod outputs;

use std::collections::BTreeMap;

use crate::error::ContractError;
use crate::state::StateLayout;
use metadata::Meta;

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

impl Contract {
    /// Reads the contract from a model's metadata and checks its inputs and outputs against
    /// it. Errors name the input, output or metadata key and what was expected.
    ///
    /// The parts are read in a fixed order, and the first error found is the one reported: the
    /// metadata that describes the model as a whole (version, cameras, image layout and
    /// normalisation, sizes), the inputs (names, images, instruction, state), then the outputs
    /// (actions, attention). The `ata.*` keys nothing read become warnings.
    pub fn from_signature(
        metadata: &BTreeMap<String, String>,
        inputs: &[TensorInfo],
        outputs: &[TensorInfo],
    ) -> Result<Self, ContractError> {
        let mut meta = Meta::new(metadata);
        metadata::check_contract_version(&mut meta)?;
        let name = meta.get("ata.name").map(str::to_string);
        let version = meta.get("ata.version").map(str::to_string);
        let cameras = metadata::read_cameras(&mut meta)?;
        let image_layout = metadata::read_image_layout(&mut meta)?;
        let (image_mean, image_std) = metadata::read_image_normalization(&mut meta)?;
        let action_horizon = meta.required_number("ata.action_horizon", 1)?;
        let action_dim = meta.required_number("ata.action_dim", 1)?;
        let num_layers = meta.required_number("ata.num_layers", 1)?;

        inputs::check_input_names(inputs, &cameras)?;
        for cam in &cameras {
            inputs::check_image_input(inputs, cam, image_layout)?;
        }
        let instruction = inputs::read_instruction_input(&mut meta, inputs)?;
        let state = inputs::read_state_input(&mut meta, inputs)?;

        outputs::check_actions_output(outputs, action_horizon, action_dim)?;
        let (attention, mut warnings) =
            outputs::read_attention_output(&mut meta, outputs, num_layers, &cameras)?;
        warnings.extend(meta.unknown_key_warnings());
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
}

/// The input or output called `name`.
fn find_tensor<'a>(tensors: &'a [TensorInfo], name: &str) -> Option<&'a TensorInfo> {
    tensors.iter().find(|t| t.name == name)
}

/// The names of `tensors`, comma-separated (for "the model's inputs are: ...").
fn tensor_names(tensors: &[TensorInfo]) -> String {
    let have: Vec<&str> = tensors.iter().map(|t| t.name.as_str()).collect();
    have.join(", ")
}

/// Dimension `i` of `shape` must be `want` or dynamic.
fn dim_ok(shape: &[i64], i: usize, want: usize) -> bool {
    shape.get(i).is_some_and(|d| *d < 0 || *d as u64 == want as u64)
}

fn static_dim(shape: &[i64], i: usize) -> Option<usize> {
    shape.get(i).and_then(|d| usize::try_from(*d).ok())
}

/// `t`'s shape, once it is a tensor of one of `dtypes` with one of the ranks `rank`.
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

#[cfg(test)]
mod tests;
