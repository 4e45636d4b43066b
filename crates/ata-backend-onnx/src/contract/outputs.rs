//! The model's outputs: the action chunk, and the optional attention with its layers.

use super::metadata::Meta;
use super::{
    ACTIONS_OUTPUT, ATTENTION_OUTPUT, AttentionContract, CameraContract, ElementType, TensorInfo,
    dim_ok, find_tensor, static_dim, tensor, tensor_names,
};
use crate::error::ContractError;

/// The `actions` output is present and `float32 [1, horizon, dim]` or `[horizon, dim]`.
pub(super) fn check_actions_output(
    outputs: &[TensorInfo],
    action_horizon: u32,
    action_dim: u32,
) -> Result<(), ContractError> {
    let Some(actions) = find_tensor(outputs, ACTIONS_OUTPUT) else {
        return Err(ContractError::new(
            format!("output {ACTIONS_OUTPUT}"),
            format!("missing; the model's outputs are: {}", tensor_names(outputs)),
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
    Ok(())
}

/// The optional `attention` output and `ata.attention_layers`. Without the output, the
/// metadata is only a warning (the attention probe is then unsupported).
pub(super) fn read_attention_output(
    meta: &mut Meta<'_>,
    outputs: &[TensorInfo],
    num_layers: u32,
    cameras: &[CameraContract],
) -> Result<(Option<AttentionContract>, Vec<String>), ContractError> {
    let layers_meta = meta.get("ata.attention_layers");
    let Some(t) = find_tensor(outputs, ATTENTION_OUTPUT) else {
        let mut warnings = Vec::new();
        if layers_meta.is_some() {
            warnings.push(format!(
                "metadata ata.attention_layers is set but the model has no output \
                 {ATTENTION_OUTPUT:?}: the attention probe is unsupported"
            ));
        }
        return Ok((None, warnings));
    };
    let layers = attention_layers(layers_meta, num_layers)?;
    let attention = attention_contract(t, layers, cameras)?;
    Ok((Some(attention), Vec::new()))
}

/// The layers `ata.attention_layers` lists (each below `num_layers`, once), else all of them.
fn attention_layers(layers_meta: Option<&str>, num_layers: u32) -> Result<Vec<u32>, ContractError> {
    let Some(text) = layers_meta else { return Ok((0..num_layers).collect()) };
    let mut layers = Vec::new();
    for part in text.split(',') {
        let l = part.trim().parse::<u32>().ok().filter(|l| *l < num_layers).ok_or_else(|| {
            ContractError::new(
                "metadata ata.attention_layers",
                format!("{part:?} is not a layer index below ata.num_layers = {num_layers}"),
            )
        })?;
        if layers.contains(&l) {
            return Err(ContractError::new(
                "metadata ata.attention_layers",
                format!("layer {l} is listed twice"),
            ));
        }
        layers.push(l);
    }
    Ok(layers)
}

/// The attention output `t` is `float32 [1, layers, heads, sequence]`, and a static sequence
/// holds every camera's image tokens.
fn attention_contract(
    t: &TensorInfo,
    layers: Vec<u32>,
    cameras: &[CameraContract],
) -> Result<AttentionContract, ContractError> {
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
        check_image_tokens_within(cameras, s)?;
    }
    Ok(AttentionContract { layers, heads: static_dim(shape, 2), seq_len })
}

/// Every camera's image tokens lie within the attention output's sequence of `seq_len`.
fn check_image_tokens_within(
    cameras: &[CameraContract],
    seq_len: usize,
) -> Result<(), ContractError> {
    for c in cameras {
        if c.token_end() > seq_len as u64 {
            return Err(ContractError::new(
                format!("metadata ata.camera.{}.token_offset", c.name),
                format!(
                    "camera {:?}'s image tokens {}..{} run past output {ATTENTION_OUTPUT}'s \
                     sequence of {seq_len}",
                    c.name,
                    c.token_offset,
                    c.token_end()
                ),
            ));
        }
    }
    Ok(())
}
