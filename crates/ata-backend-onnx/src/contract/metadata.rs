//! The `metadata_props` keys that describe the model as a whole: the contract version, the
//! cameras and their image tokens, the image layout and normalisation.

use std::collections::{BTreeMap, BTreeSet};

use super::{CONTRACT_VERSION, CameraContract, IMAGE_INPUT_PREFIX, ImageLayout};
use crate::error::ContractError;

/// `metadata_props`, remembering which keys were read: the `ata.*` keys never read are
/// reported as unknown.
pub(super) struct Meta<'a> {
    map: &'a BTreeMap<String, String>,
    used: BTreeSet<String>,
}

impl<'a> Meta<'a> {
    pub(super) fn new(map: &'a BTreeMap<String, String>) -> Self {
        Self { map, used: BTreeSet::new() }
    }

    pub(super) fn get(&mut self, key: &str) -> Option<&'a str> {
        self.used.insert(key.to_string());
        self.map.get(key).map(|s| s.trim())
    }

    fn required(&mut self, key: &str) -> Result<&'a str, ContractError> {
        self.get(key).ok_or_else(|| {
            ContractError::new(format!("metadata {key}"), "missing (see the ata ONNX contract)")
        })
    }

    pub(super) fn number(&mut self, key: &str, min: u32) -> Result<Option<u32>, ContractError> {
        let Some(text) = self.get(key) else { return Ok(None) };
        match text.parse::<u32>() {
            Ok(v) if v >= min => Ok(Some(v)),
            _ => Err(ContractError::new(
                format!("metadata {key}"),
                format!("must be an integer >= {min}, got {text:?}"),
            )),
        }
    }

    pub(super) fn required_number(&mut self, key: &str, min: u32) -> Result<u32, ContractError> {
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

    /// One warning per `ata.*` key that nothing read (a typo, or a key of a later contract).
    pub(super) fn unknown_key_warnings(&self) -> Vec<String> {
        self.map
            .keys()
            .filter(|key| key.starts_with("ata.") && !self.used.contains(*key))
            .map(|key| format!("metadata {key} is not part of the contract (typo?)"))
            .collect()
    }
}

/// `ata.contract` must be present and name the version this build reads.
pub(super) fn check_contract_version(meta: &mut Meta<'_>) -> Result<(), ContractError> {
    match meta.get("ata.contract") {
        Some(CONTRACT_VERSION) => Ok(()),
        Some(other) => Err(ContractError::new(
            "metadata ata.contract",
            format!("version {other:?} is not supported (this build reads {CONTRACT_VERSION:?})"),
        )),
        None => Err(ContractError::new(
            "metadata ata.contract",
            format!(
                "missing: the model does not declare the ata ONNX contract (set \
                 metadata_props ata.contract = {CONTRACT_VERSION:?} and the other ata.* keys)"
            ),
        )),
    }
}

/// The cameras of `ata.cameras`, in model order, each with its size, patch grid and token
/// offset; no two cameras' image tokens may overlap.
pub(super) fn read_cameras(meta: &mut Meta<'_>) -> Result<Vec<CameraContract>, ContractError> {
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
        cameras.push(read_camera(meta, cam)?);
    }
    check_image_tokens_disjoint(&cameras)?;
    Ok(cameras)
}

fn valid_camera_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
}

/// Camera `cam`'s `ata.camera.<cam>.*` keys (size and grid falling back to `ata.*`).
fn read_camera(meta: &mut Meta<'_>, cam: &str) -> Result<CameraContract, ContractError> {
    Ok(CameraContract {
        name: cam.to_string(),
        input: format!("{IMAGE_INPUT_PREFIX}{cam}"),
        width: meta.camera_number(cam, "image_width", 1)?,
        height: meta.camera_number(cam, "image_height", 1)?,
        grid_rows: meta.camera_number(cam, "grid_rows", 1)?,
        grid_cols: meta.camera_number(cam, "grid_cols", 1)?,
        token_offset: meta.required_number(&format!("ata.camera.{cam}.token_offset"), 0)?,
    })
}

/// No two cameras' image token ranges overlap (the later camera is the one named).
fn check_image_tokens_disjoint(cameras: &[CameraContract]) -> Result<(), ContractError> {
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
    Ok(())
}

/// `ata.image_layout`: `nchw` (the default) or `nhwc`.
pub(super) fn read_image_layout(meta: &mut Meta<'_>) -> Result<ImageLayout, ContractError> {
    match meta.get("ata.image_layout").unwrap_or("nchw") {
        "nchw" => Ok(ImageLayout::Nchw),
        "nhwc" => Ok(ImageLayout::Nhwc),
        other => Err(ContractError::new(
            "metadata ata.image_layout",
            format!("must be \"nchw\" or \"nhwc\", got {other:?}"),
        )),
    }
}

/// `ata.image_mean` (default 0) and `ata.image_std` (default 1, every value > 0).
pub(super) fn read_image_normalization(
    meta: &mut Meta<'_>,
) -> Result<([f32; 3], [f32; 3]), ContractError> {
    let image_mean = meta.triple("ata.image_mean", 0.0)?;
    let image_std = meta.triple("ata.image_std", 1.0)?;
    if image_std.iter().any(|s| *s <= 0.0) {
        return Err(ContractError::new("metadata ata.image_std", "every value must be > 0"));
    }
    Ok((image_mean, image_std))
}
