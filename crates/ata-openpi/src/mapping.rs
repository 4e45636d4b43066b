//! From an openpi observation dict to an `ata.v1.Observation`, by configuration.
//!
//! openpi observations are free-form dicts whose keys depend on the robot (see openpi's
//! `examples/{libero,droid,aloha_sim,aloha_real}`); they carry no camera calibration. The
//! `[openpi]` configuration names which key is which ata camera, how the state vectors are laid
//! out, which key holds the prompt, and the calibration of each camera.

use std::collections::BTreeMap;

use ata_proto::v1 as pb;
use bytes::Bytes;
use rmpv::ValueRef;
use serde::{Deserialize, Serialize};

use crate::codec::{self, ArrayValue, CodecError, Dtype, NdArray};

/// The `[openpi]` section of the server configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpenpiConfig {
    /// Websocket listen address (`host:port`); `off` or empty disables the openpi server.
    pub listen: String,
    /// Key set of one of openpi's examples: `libero`, `droid`, `aloha`, or `none`.
    pub preset: String,
    /// Key of the task instruction (default: the preset's, `prompt`).
    pub prompt_key: Option<String>,
    /// Camera keys; an entry replaces the preset's entry with the same key.
    pub cameras: Vec<CameraKey>,
    /// State keys; an entry replaces the preset's entry with the same key.
    pub state: Vec<StateKey>,
    /// Calibration per ata camera name (needed by the action-guided strategy).
    pub camera_params: BTreeMap<String, CameraParamsConfig>,
}

impl Default for OpenpiConfig {
    fn default() -> Self {
        Self {
            listen: "off".into(),
            preset: "libero".into(),
            prompt_key: None,
            cameras: Vec::new(),
            state: Vec::new(),
            camera_params: BTreeMap::new(),
        }
    }
}

/// One image key: which ata camera it is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraKey {
    /// The observation key, e.g. `observation/image`; `/` also walks nested dicts
    /// (`images/cam_high` is `obs["images"]["cam_high"]`).
    pub key: String,
    /// The ata camera name (one of the backend's cameras; others are ignored).
    pub camera: String,
    /// A missing key is not an error.
    #[serde(default)]
    pub optional: bool,
}

/// One state key and its layout.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateKey {
    /// The observation key, e.g. `observation/state`.
    pub key: String,
    /// Comma list, in order: `eef_pos` (3), `eef_axis_angle` (3), `eef_quat_xyzw` /
    /// `eef_quat_wxyz` (4), `gripper:N`, `joints:N`, `extra:NAME:N`, `skip:N`.
    pub layout: String,
    /// A missing key is not an error.
    #[serde(default)]
    pub optional: bool,
}

/// A camera's calibration (openpi observations carry none).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraParamsConfig {
    /// Focal length along x, pixels, at the frame's resolution.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point, column, pixels.
    pub cx: f64,
    /// Principal point, row, pixels.
    pub cy: f64,
    /// 16 values: the camera-to-world 4x4, row-major, OpenCV camera axes.
    pub camera_to_world: Vec<f64>,
    /// `none`, `flip_h`, `flip_v` or `rot180` (LIBERO's `img[::-1, ::-1]`).
    #[serde(default = "none_transform")]
    pub image_transform: String,
}

fn none_transform() -> String {
    "none".into()
}

fn cam(key: &str, camera: &str, optional: bool) -> CameraKey {
    CameraKey { key: key.into(), camera: camera.into(), optional }
}

fn state(key: &str, layout: &str) -> StateKey {
    StateKey { key: key.into(), layout: layout.into(), optional: false }
}

/// The camera and state keys of one of openpi's example clients.
pub fn preset(name: &str) -> Result<(Vec<CameraKey>, Vec<StateKey>), String> {
    Ok(match name {
        // examples/libero/main.py: agentview and wrist frames (224x224, rotated 180 degrees),
        // state = eef position, eef axis-angle, two gripper joints.
        "libero" => (
            vec![
                cam("observation/image", "agentview", false),
                cam("observation/wrist_image", "wrist", true),
            ],
            vec![state("observation/state", "eef_pos,eef_axis_angle,gripper:2")],
        ),
        // examples/droid/main.py: exterior and wrist frames, 7 joints, 1 gripper value.
        "droid" => (
            vec![
                cam("observation/exterior_image_1_left", "exterior", false),
                cam("observation/wrist_image_left", "wrist", true),
            ],
            vec![
                state("observation/joint_position", "joints:7"),
                state("observation/gripper_position", "gripper:1"),
            ],
        ),
        // examples/aloha_sim and aloha_real: images/<cam> in CHW order, 14-dim state.
        "aloha" => (
            vec![
                cam("images/cam_high", "cam_high", false),
                cam("images/cam_low", "cam_low", true),
                cam("images/cam_left_wrist", "cam_left_wrist", true),
                cam("images/cam_right_wrist", "cam_right_wrist", true),
            ],
            vec![state("state", "joints:14")],
        ),
        "none" => (Vec::new(), Vec::new()),
        other => {
            return Err(format!(
                "openpi.preset: unknown preset {other:?}; use libero, droid, aloha or none"
            ));
        }
    })
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Part {
    EefPos,
    EefAxisAngle,
    EefQuatXyzw,
    EefQuatWxyz,
    Gripper(usize),
    Joints(usize),
    Extra(String, usize),
    Skip(usize),
}

impl Part {
    fn len(&self) -> usize {
        match self {
            Self::EefPos | Self::EefAxisAngle => 3,
            Self::EefQuatXyzw | Self::EefQuatWxyz => 4,
            Self::Gripper(n) | Self::Joints(n) | Self::Extra(_, n) | Self::Skip(n) => *n,
        }
    }
}

fn parse_layout(field: &str, layout: &str) -> Result<Vec<Part>, String> {
    let count = |p: &str, n: &str| {
        n.parse::<usize>()
            .ok()
            .filter(|&n| n > 0 && n <= 4096)
            .ok_or_else(|| format!("{field}: {p:?} needs a count in 1..=4096"))
    };
    let mut parts = Vec::new();
    let (mut eef_pos, mut eef_rot) = (false, false);
    for p in layout.split(',').map(str::trim) {
        let fields: Vec<&str> = p.split(':').collect();
        let part = match fields.as_slice() {
            ["eef_pos"] => Part::EefPos,
            ["eef_axis_angle"] => Part::EefAxisAngle,
            ["eef_quat_xyzw"] => Part::EefQuatXyzw,
            ["eef_quat_wxyz"] => Part::EefQuatWxyz,
            ["gripper", n] => Part::Gripper(count(p, n)?),
            ["joints", n] => Part::Joints(count(p, n)?),
            ["skip", n] => Part::Skip(count(p, n)?),
            ["extra", name, n] if !name.is_empty() => {
                Part::Extra((*name).to_string(), count(p, n)?)
            }
            _ => {
                return Err(format!(
                    "{field}: unknown part {p:?}; use eef_pos, eef_axis_angle, eef_quat_xyzw, \
                     eef_quat_wxyz, gripper:N, joints:N, extra:NAME:N, skip:N"
                ));
            }
        };
        match part {
            Part::EefPos if eef_pos => return Err(format!("{field}: eef_pos given twice")),
            Part::EefPos => eef_pos = true,
            Part::EefAxisAngle | Part::EefQuatXyzw | Part::EefQuatWxyz if eef_rot => {
                return Err(format!("{field}: the eef orientation is given twice"));
            }
            Part::EefAxisAngle | Part::EefQuatXyzw | Part::EefQuatWxyz => eef_rot = true,
            _ => {}
        }
        parts.push(part);
    }
    if eef_pos != eef_rot {
        return Err(format!("{field}: the eef pose needs both eef_pos and an orientation"));
    }
    Ok(parts)
}

fn transform(field: &str, name: &str) -> Result<pb::ImageTransform, String> {
    Ok(match name {
        "none" => pb::ImageTransform::None,
        "flip_h" => pb::ImageTransform::FlipH,
        "flip_v" => pb::ImageTransform::FlipV,
        "rot180" => pb::ImageTransform::Rot180,
        other => {
            return Err(format!("{field}: {other:?} is not one of none, flip_h, flip_v, rot180"));
        }
    })
}

struct StateEntry {
    key: String,
    layout: String,
    parts: Vec<Part>,
    optional: bool,
}

/// A validated `[openpi]` mapping.
pub struct Mapper {
    cameras: Vec<CameraKey>,
    states: Vec<StateEntry>,
    prompt_key: String,
    params: BTreeMap<String, pb::CameraParams>,
}

impl std::fmt::Debug for Mapper {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Mapper")
            .field("cameras", &self.cameras)
            .field("prompt_key", &self.prompt_key)
            .finish_non_exhaustive()
    }
}

fn merge<T: Clone>(preset: Vec<T>, extra: &[T], key: impl Fn(&T) -> &str) -> Vec<T> {
    let mut out: Vec<T> =
        preset.into_iter().filter(|p| !extra.iter().any(|e| key(e) == key(p))).collect();
    out.extend(extra.iter().cloned());
    out
}

impl Mapper {
    /// Checks `config` (errors name the `openpi.` key).
    pub fn new(config: &OpenpiConfig) -> Result<Self, String> {
        let (pc, ps) = preset(&config.preset)?;
        let cameras = merge(pc, &config.cameras, |c| c.key.as_str());
        let states = merge(ps, &config.state, |s| s.key.as_str());
        for (i, c) in config.cameras.iter().enumerate() {
            if c.key.is_empty() || c.camera.is_empty() {
                return Err(format!("openpi.cameras[{i}]: key and camera must not be empty"));
            }
        }
        let mut seen = std::collections::HashSet::new();
        for c in &cameras {
            if !seen.insert(c.camera.as_str()) {
                return Err(format!(
                    "openpi.cameras: camera {:?} is mapped from two keys",
                    c.camera
                ));
            }
        }
        let states = states
            .into_iter()
            .enumerate()
            .map(|(i, s)| {
                let parts = parse_layout(&format!("openpi.state[{i}].layout"), &s.layout)?;
                Ok(StateEntry { key: s.key, layout: s.layout, parts, optional: s.optional })
            })
            .collect::<Result<Vec<_>, String>>()?;
        let mut params = BTreeMap::new();
        for (name, p) in &config.camera_params {
            let field = format!("openpi.camera_params.{name}");
            if !(p.fx.is_finite() && p.fx > 0.0 && p.fy.is_finite() && p.fy > 0.0) {
                return Err(format!("{field}: fx and fy must be finite and > 0"));
            }
            if !(p.cx.is_finite() && p.cy.is_finite()) {
                return Err(format!("{field}: cx and cy must be finite"));
            }
            if p.camera_to_world.len() != 16 || !p.camera_to_world.iter().all(|v| v.is_finite()) {
                return Err(format!(
                    "{field}.camera_to_world: needs 16 finite values (4x4 row-major), got {}",
                    p.camera_to_world.len()
                ));
            }
            let t = transform(&format!("{field}.image_transform"), &p.image_transform)?;
            params.insert(
                name.clone(),
                pb::CameraParams {
                    intrinsics: Some(pb::Intrinsics { fx: p.fx, fy: p.fy, cx: p.cx, cy: p.cy }),
                    camera_to_world: p.camera_to_world.clone(),
                    image_transform: t as i32,
                },
            );
        }
        Ok(Self {
            cameras,
            states,
            prompt_key: config.prompt_key.clone().unwrap_or_else(|| "prompt".into()),
            params,
        })
    }

    /// The camera mapping in effect (preset merged with the configuration).
    pub fn cameras(&self) -> &[CameraKey] {
        &self.cameras
    }

    /// `(key, layout)` of each state key in effect.
    pub fn states(&self) -> Vec<(String, String)> {
        self.states.iter().map(|s| (s.key.clone(), s.layout.clone())).collect()
    }

    /// The prompt key.
    pub fn prompt_key(&self) -> &str {
        &self.prompt_key
    }

    /// Maps one observation. Cameras the backend does not have (`backend_cameras`) are left
    /// out. Errors name the observation key.
    pub fn map(
        &self,
        obs: &ValueRef<'_>,
        backend_cameras: &[String],
    ) -> Result<pb::Observation, CodecError> {
        let ValueRef::Map(root) = obs else {
            return Err(CodecError {
                field: "observation".into(),
                message: format!("must be a dict, got {}", codec::kind(obs)),
            });
        };
        let missing = |key: &str, what: String| CodecError {
            field: key.to_string(),
            message: format!(
                "missing from the observation ({what}); the observation has keys: {}",
                keys(root)
            ),
        };
        let mut out = pb::Observation::default();
        for c in &self.cameras {
            if !backend_cameras.iter().any(|b| b == &c.camera) {
                continue;
            }
            match lookup(root, &c.key) {
                Some(v) => {
                    let array = codec::decode_array(&c.key, v)?;
                    let image = to_image(&c.key, &array)?;
                    out.cameras.push(pb::CameraFrame {
                        name: c.camera.clone(),
                        image: Some(image),
                        params: self.params.get(&c.camera).cloned(),
                    });
                }
                None if c.optional => {}
                None => return Err(missing(&c.key, format!("the frame of camera {:?}", c.camera))),
            }
        }
        let mut robot = pb::RobotState::default();
        for s in &self.states {
            match lookup(root, &s.key) {
                Some(v) => {
                    let array = codec::decode_array(&s.key, v)?;
                    fill_state(&s.key, &s.layout, &s.parts, &array, &mut robot)?;
                }
                None if s.optional => {}
                None => {
                    return Err(missing(
                        &s.key,
                        format!("a state vector laid out as {:?}", s.layout),
                    ));
                }
            }
        }
        out.state = Some(robot);
        match lookup(root, &self.prompt_key) {
            None | Some(ValueRef::Nil) => {}
            Some(ValueRef::String(s)) => {
                out.instruction = s
                    .as_str()
                    .ok_or_else(|| CodecError {
                        field: self.prompt_key.clone(),
                        message: "is not valid UTF-8".into(),
                    })?
                    .to_string();
            }
            Some(ValueRef::Binary(b)) => {
                out.instruction = String::from_utf8(b.to_vec()).map_err(|_| CodecError {
                    field: self.prompt_key.clone(),
                    message: "is not valid UTF-8".into(),
                })?;
            }
            Some(other) => {
                return Err(CodecError {
                    field: self.prompt_key.clone(),
                    message: format!("must be a string, got {}", codec::kind(other)),
                });
            }
        }
        Ok(out)
    }
}

fn keys(root: &[(ValueRef<'_>, ValueRef<'_>)]) -> String {
    let mut names = Vec::new();
    for (k, v) in root {
        let Some(k) = codec::key_str(k) else { continue };
        match v {
            ValueRef::Map(inner) if !codec::is_numpy(v) => {
                for (ik, _) in inner {
                    if let Some(ik) = codec::key_str(ik) {
                        names.push(format!("{k}/{ik}"));
                    }
                }
            }
            _ => names.push(k.to_string()),
        }
    }
    if names.is_empty() { "none".into() } else { names.join(", ") }
}

/// `root[path]`, or with `/` walking nested dicts (`a/b` is `root["a"]["b"]`).
fn lookup<'v, 'a>(
    root: &'v [(ValueRef<'a>, ValueRef<'a>)],
    path: &str,
) -> Option<&'v ValueRef<'a>> {
    if let Some(v) = codec::map_get(root, path) {
        return Some(v);
    }
    for (i, _) in path.match_indices('/') {
        if let Some(v @ ValueRef::Map(inner)) = codec::map_get(root, &path[..i])
            && !codec::is_numpy(v)
            && let Some(found) = lookup(inner, &path[i + 1..])
        {
            return Some(found);
        }
    }
    None
}

/// An RGB frame from a `(H, W, 3)` or `(3, H, W)` array: uint8, or float in `[0, 1]` (scaled by
/// 255 and truncated, as openpi's `_parse_image` does).
fn to_image(field: &str, array: &ArrayValue<'_>) -> Result<pb::Image, CodecError> {
    let e = |m: String| CodecError { field: field.to_string(), message: m };
    let ArrayValue::Borrowed(a) = array else {
        return Err(e("an image must be a numpy array of shape (H, W, 3) or (3, H, W)".into()));
    };
    let (h, w, chw) = match *a.shape.as_slice() {
        [h, w, 3] => (h, w, false),
        [3, h, w] => (h, w, true),
        _ => {
            return Err(e(format!(
                "image of shape {} must be (H, W, 3) or (3, H, W) RGB",
                a.shape_str()
            )));
        }
    };
    if h == 0 || w == 0 || h > 16384 || w > 16384 {
        return Err(e(format!(
            "image of shape {} must be 1..=16384 pixels on each side",
            a.shape_str()
        )));
    }
    let n = h * w * 3;
    let rgb: Vec<u8> = match a.dtype {
        Dtype::U8 => a.data.to_vec(),
        d if d.is_float() => {
            let mut out = Vec::with_capacity(n);
            for i in 0..n {
                let v = a.get_f64(i);
                if !(0.0..=1.0).contains(&v) {
                    return Err(e(format!(
                        "{} image values must be in [0, 1] (or send uint8), found {v} at index {i}",
                        d.name()
                    )));
                }
                out.push((255.0 * v) as u8);
            }
            out
        }
        d => {
            return Err(e(format!(
                "image dtype {} is not supported: send uint8 (or float in [0, 1])",
                d.name()
            )));
        }
    };
    let data = if chw { chw_to_hwc(&rgb, h, w) } else { rgb };
    Ok(pb::Image {
        encoding: pb::ImageEncoding::RawRgb8 as i32,
        width: w as u32,
        height: h as u32,
        data: Bytes::from(data),
    })
}

fn chw_to_hwc(chw: &[u8], h: usize, w: usize) -> Vec<u8> {
    let plane = h * w;
    let mut out = vec![0u8; plane * 3];
    for (i, px) in out.chunks_exact_mut(3).enumerate() {
        px[0] = chw[i];
        px[1] = chw[plane + i];
        px[2] = chw[2 * plane + i];
    }
    out
}

fn fill_state(
    key: &str,
    layout: &str,
    parts: &[Part],
    array: &ArrayValue<'_>,
    robot: &mut pb::RobotState,
) -> Result<(), CodecError> {
    let e = |m: String| CodecError { field: key.to_string(), message: m };
    if let ArrayValue::Borrowed(NdArray { dtype, .. }) = array
        && *dtype == Dtype::Bool
    {
        return Err(e("a state vector must be numeric, got bool".into()));
    }
    if array.shape().len() > 1 && array.shape().iter().filter(|&&d| d != 1).count() > 1 {
        return Err(e(format!(
            "a state vector must be 1-D, got shape {}",
            codec::shape_str(array.shape())
        )));
    }
    let values = array.to_f32();
    let need: usize = parts.iter().map(Part::len).sum();
    if values.len() != need {
        return Err(e(format!(
            "has {} values but the layout {layout:?} needs {need}",
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(e(format!("value at index {i} is not finite")));
    }
    let mut pos: Option<pb::Vec3> = None;
    let mut orientation = None;
    let mut rest = values.as_slice();
    for p in parts {
        let (head, tail) = rest.split_at(p.len());
        rest = tail;
        let d = |i: usize| f64::from(head[i]);
        match p {
            Part::EefPos => pos = Some(pb::Vec3 { x: d(0), y: d(1), z: d(2) }),
            Part::EefAxisAngle => {
                orientation = Some(pb::eef_pose::Orientation::AxisAngle(pb::Vec3 {
                    x: d(0),
                    y: d(1),
                    z: d(2),
                }));
            }
            Part::EefQuatXyzw => {
                orientation = Some(pb::eef_pose::Orientation::Quaternion(pb::Quaternion {
                    x: d(0),
                    y: d(1),
                    z: d(2),
                    w: d(3),
                }));
            }
            Part::EefQuatWxyz => {
                orientation = Some(pb::eef_pose::Orientation::Quaternion(pb::Quaternion {
                    w: d(0),
                    x: d(1),
                    y: d(2),
                    z: d(3),
                }));
            }
            Part::Gripper(_) => robot.gripper.extend_from_slice(head),
            Part::Joints(_) => robot.joint_positions.extend_from_slice(head),
            Part::Extra(name, _) => {
                robot.extra.entry(name.clone()).or_default().values.extend_from_slice(head);
            }
            Part::Skip(_) => {}
        }
    }
    if let (Some(position), Some(orientation)) = (pos, orientation) {
        robot.eef = Some(pb::EefPose { position: Some(position), orientation: Some(orientation) });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{encode, f32_array, str_map};
    use rmpv::Value;

    fn u8_array(shape: &[usize], data: Vec<u8>, dtype: &str) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    fn libero_obs(state_len: usize) -> Vec<u8> {
        let img: Vec<u8> = (0..4 * 2 * 3).map(|i| i as u8).collect();
        let state: Vec<f32> = (0..state_len).map(|i| i as f32).collect();
        encode(&str_map(vec![
            ("observation/image", u8_array(&[4, 2, 3], img.clone(), "|u1")),
            ("observation/wrist_image", u8_array(&[4, 2, 3], img, "|u1")),
            ("observation/state", f32_array(&[state_len], &state)),
            ("prompt", Value::from("pick up the bowl")),
        ]))
    }

    fn cams() -> Vec<String> {
        vec!["agentview".into()]
    }

    #[test]
    fn libero_preset_maps_frames_state_and_prompt() {
        let mut config = OpenpiConfig::default();
        config.camera_params.insert(
            "agentview".into(),
            CameraParamsConfig {
                fx: 100.0,
                fy: 100.0,
                cx: 1.0,
                cy: 2.0,
                camera_to_world: vec![
                    1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                ],
                image_transform: "rot180".into(),
            },
        );
        let m = Mapper::new(&config).unwrap();
        let bytes = libero_obs(8);
        let obs = m.map(&codec::decode(&bytes).unwrap(), &cams()).unwrap();
        assert_eq!(obs.cameras.len(), 1, "wrist is not a backend camera: left out");
        let frame = &obs.cameras[0];
        assert_eq!(frame.name, "agentview");
        let image = frame.image.as_ref().unwrap();
        assert_eq!((image.width, image.height, image.data.len()), (2, 4, 24));
        assert_eq!(image.data[5], 5);
        let params = frame.params.as_ref().unwrap();
        assert_eq!(params.image_transform, pb::ImageTransform::Rot180 as i32);
        assert_eq!(obs.instruction, "pick up the bowl");
        let state = obs.state.unwrap();
        let eef = state.eef.unwrap();
        assert_eq!(eef.position.unwrap(), pb::Vec3 { x: 0.0, y: 1.0, z: 2.0 });
        assert_eq!(
            eef.orientation,
            Some(pb::eef_pose::Orientation::AxisAngle(pb::Vec3 { x: 3.0, y: 4.0, z: 5.0 }))
        );
        assert_eq!(state.gripper, vec![6.0, 7.0]);
    }

    #[test]
    fn bad_observations_name_the_key() {
        let m = Mapper::new(&OpenpiConfig::default()).unwrap();
        let bytes = libero_obs(7);
        let e = m.map(&codec::decode(&bytes).unwrap(), &cams()).unwrap_err();
        assert_eq!(e.field, "observation/state");
        assert!(e.message.contains("has 7 values but the layout"), "{e}");

        let no_image = encode(&str_map(vec![("prompt", Value::from("x"))]));
        let e = m.map(&codec::decode(&no_image).unwrap(), &cams()).unwrap_err();
        assert_eq!(e.field, "observation/image");
        assert!(e.message.contains("missing from the observation"), "{e}");
        assert!(e.message.contains("has keys: prompt"), "{e}");

        let wrong_dtype =
            encode(&str_map(vec![("observation/image", u8_array(&[1, 1, 3], vec![0; 6], "<i2"))]));
        let e = m.map(&codec::decode(&wrong_dtype).unwrap(), &cams()).unwrap_err();
        assert!(
            e.to_string().starts_with("observation/image: image dtype int16 is not supported"),
            "{e}"
        );

        let wrong_shape =
            encode(&str_map(vec![("observation/image", u8_array(&[4, 4], vec![0; 16], "|u1"))]));
        let e = m.map(&codec::decode(&wrong_shape).unwrap(), &cams()).unwrap_err();
        assert!(e.message.contains("shape (4, 4) must be (H, W, 3)"), "{e}");

        let not_dict = encode(&Value::from(3));
        assert!(
            m.map(&codec::decode(&not_dict).unwrap(), &cams())
                .unwrap_err()
                .to_string()
                .contains("must be a dict")
        );
    }

    #[test]
    fn aloha_nested_chw_and_float_images() {
        let config = OpenpiConfig { preset: "aloha".into(), ..OpenpiConfig::default() };
        let m = Mapper::new(&config).unwrap();
        // CHW 3x1x2 float in [0, 1]: R plane, G plane, B plane.
        let vals = [1.0f32, 0.0, 0.5, 0.5, 0.0, 1.0];
        let obs = encode(&str_map(vec![
            ("images", str_map(vec![("cam_high", f32_array(&[3, 1, 2], &vals))])),
            ("state", f32_array(&[14], &[0.1; 14])),
        ]));
        let got = m.map(&codec::decode(&obs).unwrap(), &["cam_high".to_string()]).unwrap();
        let image = got.cameras[0].image.as_ref().unwrap();
        assert_eq!((image.width, image.height), (2, 1));
        assert_eq!(&image.data[..], &[255, 127, 0, 0, 127, 255]);
        assert_eq!(got.state.unwrap().joint_positions.len(), 14);
        let too_bright = encode(&str_map(vec![
            ("images", str_map(vec![("cam_high", f32_array(&[1, 1, 3], &[2.0, 0.0, 0.0]))])),
            ("state", f32_array(&[14], &[0.1; 14])),
        ]));
        let e = m.map(&codec::decode(&too_bright).unwrap(), &["cam_high".to_string()]).unwrap_err();
        assert!(e.message.contains("must be in [0, 1]"), "{e}");
    }

    #[test]
    fn config_is_checked() {
        let bad = |c: OpenpiConfig| Mapper::new(&c).unwrap_err();
        assert!(
            bad(OpenpiConfig { preset: "x".into(), ..Default::default() })
                .contains("openpi.preset")
        );
        let c = OpenpiConfig {
            state: vec![state("observation/state", "eef_pos,gripper:2")],
            ..Default::default()
        };
        assert!(bad(c).contains("needs both eef_pos and an orientation"));
        let c = OpenpiConfig { state: vec![state("s", "joints:0")], ..Default::default() };
        assert!(bad(c).contains("count in 1..=4096"));
        let c = OpenpiConfig { state: vec![state("s", "wheels:2")], ..Default::default() };
        assert!(bad(c).contains("unknown part \"wheels:2\""));
        let mut c = OpenpiConfig::default();
        c.camera_params.insert(
            "agentview".into(),
            CameraParamsConfig {
                fx: 1.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
                camera_to_world: vec![0.0; 3],
                image_transform: "none".into(),
            },
        );
        assert!(bad(c).contains("openpi.camera_params.agentview.camera_to_world: needs 16"));
        // A configured key replaces the preset's entry; TOML round trip.
        let text =
            "preset = \"libero\"\n[[cameras]]\nkey = \"observation/image\"\ncamera = \"front\"\n";
        let c: OpenpiConfig = toml::from_str(text).unwrap();
        let m = Mapper::new(&c).unwrap();
        assert_eq!(m.cameras().iter().filter(|k| k.key == "observation/image").count(), 1);
        assert!(m.cameras().iter().any(|k| k.camera == "front"));
        assert_eq!(toml::from_str::<OpenpiConfig>(&toml::to_string(&c).unwrap()).unwrap(), c);
        for p in ["libero", "droid", "aloha", "none"] {
            assert!(
                Mapper::new(&OpenpiConfig { preset: p.into(), ..Default::default() }).is_ok(),
                "{p}"
            );
        }
    }
}
