//! The model's inputs: every camera's image, optionally the instruction and the state, nothing
//! else; each checked against the metadata that describes it.

use super::metadata::Meta;
use super::{
    CameraContract, ElementType, INSTRUCTION_INPUT, ImageLayout, InstructionEncoding, STATE_INPUT,
    TensorInfo, batch_ok, dim_ok, find_tensor, static_dim, tensor, tensor_names,
};
use crate::error::ContractError;
use crate::state::StateLayout;

/// Every input is one the contract knows: a camera's image, the instruction or the state.
pub(super) fn check_input_names(
    inputs: &[TensorInfo],
    cameras: &[CameraContract],
) -> Result<(), ContractError> {
    let mut expected: Vec<String> = cameras.iter().map(|c| c.input.clone()).collect();
    expected.push(INSTRUCTION_INPUT.into());
    expected.push(STATE_INPUT.into());
    let names: Vec<&str> = cameras.iter().map(|c| c.name.as_str()).collect();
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
    Ok(())
}

/// Camera `cam`'s image input is present, `float32`, batch 1 and `cam`'s size in `layout`.
pub(super) fn check_image_input(
    inputs: &[TensorInfo],
    cam: &CameraContract,
    layout: ImageLayout,
) -> Result<(), ContractError> {
    let Some(t) = find_tensor(inputs, &cam.input) else {
        return Err(ContractError::new(
            format!("input {}", cam.input),
            format!(
                "missing: camera {:?} (metadata ata.cameras) needs it; the model's inputs are: {}",
                cam.name,
                tensor_names(inputs)
            ),
        ));
    };
    let (w, h) = (cam.width as usize, cam.height as usize);
    let want = match layout {
        ImageLayout::Nchw => format!("float32 [1, 3, {h}, {w}]"),
        ImageLayout::Nhwc => format!("float32 [1, {h}, {w}, 3]"),
    };
    let shape = tensor(t, "input", &[ElementType::Float32], &[4], &want)?;
    batch_ok(t, shape, "input", &want)?;
    let ok = match layout {
        ImageLayout::Nchw => dim_ok(shape, 1, 3) && dim_ok(shape, 2, h) && dim_ok(shape, 3, w),
        ImageLayout::Nhwc => dim_ok(shape, 1, h) && dim_ok(shape, 2, w) && dim_ok(shape, 3, 3),
    };
    if !ok {
        return Err(ContractError::new(
            format!("input {}", t.name),
            format!(
                "shape must be {want} (metadata: camera {:?} is {w}x{h}, layout {}), got {}",
                cam.name,
                if layout == ImageLayout::Nchw { "nchw" } else { "nhwc" },
                t.describe()
            ),
        ));
    }
    Ok(())
}

/// The `instruction` input and `ata.instruction`: both or neither.
pub(super) fn read_instruction_input(
    meta: &mut Meta<'_>,
    inputs: &[TensorInfo],
) -> Result<Option<InstructionEncoding>, ContractError> {
    let instruction_meta = meta.get("ata.instruction");
    match (find_tensor(inputs, INSTRUCTION_INPUT), instruction_meta) {
        (None, None) => Ok(None),
        (None, Some(_)) => Err(ContractError::new(
            "metadata ata.instruction",
            format!("is set but the model has no input {INSTRUCTION_INPUT:?}"),
        )),
        (Some(_), None) => Err(ContractError::new(
            "metadata ata.instruction",
            format!(
                "missing: the model has an input {INSTRUCTION_INPUT:?}; set it to \
                 \"bytes\" or \"embedding:<state.extra key>\""
            ),
        )),
        (Some(t), Some(kind)) => instruction_encoding(meta, t, kind).map(Some),
    }
}

/// The encoding `ata.instruction = kind` names, checked against the input `t`.
fn instruction_encoding(
    meta: &mut Meta<'_>,
    t: &TensorInfo,
    kind: &str,
) -> Result<InstructionEncoding, ContractError> {
    let tokens_meta = meta.number("ata.instruction_tokens", 1)?;
    if kind == "bytes" {
        return bytes_instruction(t, tokens_meta);
    }
    if let Some(key) = kind.strip_prefix("embedding:") {
        return embedding_instruction(t, key.trim());
    }
    Err(ContractError::new(
        "metadata ata.instruction",
        format!("must be \"bytes\" or \"embedding:<state.extra key>\", got {kind:?}"),
    ))
}

/// `ata.instruction = bytes`: integer ids, the length from the input's static dimension or
/// `ata.instruction_tokens` (which must agree when both are given).
fn bytes_instruction(
    t: &TensorInfo,
    tokens_meta: Option<u32>,
) -> Result<InstructionEncoding, ContractError> {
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
    Ok(InstructionEncoding::Bytes { tokens, int32: t.dtype == ElementType::Int32 })
}

/// `ata.instruction = embedding:<key>`: a float vector from `state.extra[<key>]`.
fn embedding_instruction(t: &TensorInfo, key: &str) -> Result<InstructionEncoding, ContractError> {
    if key.is_empty() {
        return Err(ContractError::new("metadata ata.instruction", "embedding: needs a key"));
    }
    let want = "float32 [1, dim]";
    let shape = tensor(t, "input", &[ElementType::Float32], &[2], want)?;
    batch_ok(t, shape, "input", want)?;
    Ok(InstructionEncoding::Embedding { key: key.to_string(), dim: static_dim(shape, 1) })
}

/// The `state` input and `ata.state_layout`: both or neither.
pub(super) fn read_state_input(
    meta: &mut Meta<'_>,
    inputs: &[TensorInfo],
) -> Result<Option<(StateLayout, Option<usize>)>, ContractError> {
    match (find_tensor(inputs, STATE_INPUT), meta.get("ata.state_layout")) {
        (None, None) => Ok(None),
        (None, Some(_)) => Err(ContractError::new(
            "metadata ata.state_layout",
            format!("is set but the model has no input {STATE_INPUT:?}"),
        )),
        (Some(_), None) => Err(ContractError::new(
            "metadata ata.state_layout",
            format!("missing: the model has an input {STATE_INPUT:?}"),
        )),
        (Some(t), Some(text)) => state_input(t, text).map(Some),
    }
}

/// The layout `ata.state_layout = text` names and the input `t`'s static size, which must
/// match a fixed-size layout.
fn state_input(t: &TensorInfo, text: &str) -> Result<(StateLayout, Option<usize>), ContractError> {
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
            format!("has {d} values but metadata ata.state_layout = {text:?} makes {n}"),
        ));
    }
    Ok((layout, dim))
}
