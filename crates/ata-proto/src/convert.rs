//! Conversions between the `ata.v1` wire types and the backend-core domain types, with the
//! validation of everything a client sends (errors name the field path and the limit).

use std::collections::BTreeMap;
use std::io::Cursor;

use crate::v1 as pb;
use ata_backend_core::{
    ActionChunk, BackendInfo, CallContext, CameraAttention, CameraInput, CameraSpec, EefPose,
    GuidanceError, ImageTransform, Observation, Orientation, PinholeCamera, RgbImage, RobotState,
    TokenLayout, clip,
};
use ata_guidance::{CameraPose, Intrinsics};
use bytes::Bytes;
use image::{DynamicImage, ImageDecoder};

/// Limits applied while decoding observations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Largest `width * height` accepted per frame.
    pub max_pixels: u64,
    /// Most camera frames accepted per observation.
    pub max_cameras: usize,
}

impl Default for DecodeLimits {
    /// 16.7 Mpx (4096 × 4096), 8 cameras.
    fn default() -> Self {
        Self { max_pixels: 4096 * 4096, max_cameras: DEFAULT_MAX_CAMERAS }
    }
}

/// Default most camera frames per observation.
pub const DEFAULT_MAX_CAMERAS: usize = 8;

type Result<T> = std::result::Result<T, GuidanceError>;

fn err(field: impl Into<String>, reason: impl Into<String>) -> GuidanceError {
    GuidanceError::new(field, reason)
}

/// Decodes and validates a wire observation. Error fields are relative to the observation
/// (`cameras[0].image.data`, `state.eef.position`, ...).
pub fn observation_from_proto(obs: pb::Observation, limits: &DecodeLimits) -> Result<Observation> {
    if obs.cameras.is_empty() {
        return Err(err("cameras", "at least one camera frame is required"));
    }
    if obs.cameras.len() > limits.max_cameras {
        return Err(err(
            "cameras",
            format!(
                "{} camera frames exceed the limit of {} per observation",
                obs.cameras.len(),
                limits.max_cameras
            ),
        ));
    }
    let mut cameras: Vec<CameraInput> = Vec::with_capacity(obs.cameras.len());
    for (i, frame) in obs.cameras.into_iter().enumerate() {
        let at = format!("cameras[{i}]");
        let camera = camera_from_proto(frame, limits).map_err(|e| e.within(&at))?;
        if cameras.iter().any(|c| c.name == camera.name) {
            return Err(err(
                format!("{at}.name"),
                format!("camera {} appears more than once", clip(&camera.name)),
            ));
        }
        cameras.push(camera);
    }
    let state = match obs.state {
        Some(s) => state_from_proto(s).map_err(|e| e.within("state"))?,
        None => RobotState::default(),
    };
    Ok(Observation { cameras, instruction: obs.instruction, state })
}

fn camera_from_proto(frame: pb::CameraFrame, limits: &DecodeLimits) -> Result<CameraInput> {
    if frame.name.is_empty() {
        return Err(err("name", "is required"));
    }
    let image = frame.image.ok_or_else(|| err("image", "is required"))?;
    let image = image_from_proto(image, limits).map_err(|e| e.within("image"))?;
    let camera = match frame.params {
        Some(p) => Some(params_from_proto(p).map_err(|e| e.within("params"))?),
        None => None,
    };
    Ok(CameraInput { name: frame.name, image, camera })
}

fn check_pixels(width: u32, height: u32, limits: &DecodeLimits) -> Result<()> {
    let pixels = u64::from(width) * u64::from(height);
    if pixels > limits.max_pixels {
        return Err(err(
            "size",
            format!(
                "{width}x{height} = {pixels} pixels exceeds the limit of {} pixels",
                limits.max_pixels
            ),
        ));
    }
    Ok(())
}

/// Checks a wire observation against the limits and the backend's cameras before any image
/// is decoded: the frame count, every name known to the backend and unique, every required
/// camera present, and each frame's size (declared for RAW_RGB8, read from the PNG or JPEG
/// header otherwise) within `max_pixels` and equal to the size the backend expects. A frame
/// that would be refused after decoding is then refused without its decoding cost. Error
/// fields are relative to the observation.
pub fn precheck_observation(
    obs: &pb::Observation,
    info: &BackendInfo,
    limits: &DecodeLimits,
) -> Result<()> {
    if obs.cameras.len() > limits.max_cameras {
        return Err(err(
            "cameras",
            format!(
                "{} camera frames exceed the limit of {} per observation",
                obs.cameras.len(),
                limits.max_cameras
            ),
        ));
    }
    for (i, frame) in obs.cameras.iter().enumerate() {
        let at = format!("cameras[{i}]");
        if frame.name.is_empty() {
            return Err(err(format!("{at}.name"), "is required"));
        }
        if obs.cameras[..i].iter().any(|c| c.name == frame.name) {
            return Err(err(
                format!("{at}.name"),
                format!("camera {} appears more than once", clip(&frame.name)),
            ));
        }
        let Some(spec) = info.camera(&frame.name) else {
            let known: Vec<_> = info.cameras.iter().map(|c| c.name.as_str()).collect();
            return Err(err(
                format!("{at}.name"),
                format!(
                    "unknown camera {}; the backend has: {}",
                    clip(&frame.name),
                    known.join(", ")
                ),
            ));
        };
        let Some(image) = &frame.image else { continue };
        let Some((w, h)) = declared_size(image) else { continue };
        check_pixels(w, h, limits).map_err(|e| e.within(&format!("{at}.image")))?;
        if (spec.width != 0 && spec.width != w) || (spec.height != 0 && spec.height != h) {
            return Err(err(
                format!("{at}.image"),
                format!(
                    "frame is {w}x{h} but the backend expects {}x{} for camera {}",
                    spec.width,
                    spec.height,
                    clip(&frame.name)
                ),
            ));
        }
    }
    if let Some(missing) =
        info.cameras.iter().find(|c| c.required && !obs.cameras.iter().any(|f| f.name == c.name))
    {
        return Err(err(
            "cameras",
            format!("camera {} is required by the backend", clip(&missing.name)),
        ));
    }
    Ok(())
}

/// The size of a wire image without decoding it: RAW_RGB8's declared size, or the size in a
/// PNG or JPEG header (`None` when unknown or unreadable: the decoder reports that).
fn declared_size(image: &pb::Image) -> Option<(u32, u32)> {
    let (w, h) = match pb::ImageEncoding::try_from(image.encoding).ok()? {
        // A byte count that does not match is reported by the decode, on `data`.
        pb::ImageEncoding::RawRgb8
            if image.data.len() as u64 == u64::from(image.width) * u64::from(image.height) * 3 =>
        {
            (image.width, image.height)
        }
        pb::ImageEncoding::RawRgb8 => return None,
        pb::ImageEncoding::Png => {
            let d = header(|| image::codecs::png::PngDecoder::new(Cursor::new(&image.data[..])))?;
            d.dimensions()
        }
        pb::ImageEncoding::Jpeg => {
            let d = header(|| image::codecs::jpeg::JpegDecoder::new(Cursor::new(&image.data[..])))?;
            d.dimensions()
        }
        pb::ImageEncoding::Unspecified => return None,
    };
    (w > 0 && h > 0).then_some((w, h))
}

fn header<D>(open: impl FnOnce() -> image::ImageResult<D>) -> Option<D> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(open)).ok()?.ok()
}

/// Whether decoding this wire observation costs more than a copy (it holds PNG or JPEG
/// frames): such observations are decoded on a blocking thread, off the async workers.
pub fn needs_decoding(obs: &pb::Observation) -> bool {
    obs.cameras
        .iter()
        .any(|c| c.image.as_ref().is_some_and(|i| i.encoding != pb::ImageEncoding::RawRgb8 as i32))
}

/// Checks a decoded observation against the backend's cameras: every frame names a known
/// camera, has the size the backend expects, and every required camera is present. Error
/// fields are relative to the observation (`cameras[1].name`, `cameras[0].image`, `cameras`).
/// The middleware runs this right after [`observation_from_proto`].
pub fn check_observation(obs: &Observation, info: &BackendInfo) -> Result<()> {
    for (i, cam) in obs.cameras.iter().enumerate() {
        let Some(spec) = info.camera(&cam.name) else {
            let known: Vec<_> = info.cameras.iter().map(|c| c.name.as_str()).collect();
            return Err(err(
                format!("cameras[{i}].name"),
                format!(
                    "unknown camera {}; the backend has: {}",
                    clip(&cam.name),
                    known.join(", ")
                ),
            ));
        };
        let (w, h) = (cam.image.width(), cam.image.height());
        if (spec.width != 0 && spec.width != w) || (spec.height != 0 && spec.height != h) {
            return Err(err(
                format!("cameras[{i}].image"),
                format!(
                    "frame is {w}x{h} but the backend expects {}x{} for camera {}",
                    spec.width,
                    spec.height,
                    clip(&cam.name)
                ),
            ));
        }
    }
    if let Some(missing) = info.cameras.iter().find(|c| c.required && obs.camera(&c.name).is_none())
    {
        return Err(err(
            "cameras",
            format!("camera {} is required by the backend", clip(&missing.name)),
        ));
    }
    Ok(())
}

/// Decodes one wire image (raw RGB8, JPEG or PNG) into RGB8. Error fields are relative to the
/// image (`width`, `data`, `encoding`).
pub fn image_from_proto(image: pb::Image, limits: &DecodeLimits) -> Result<RgbImage> {
    let encoding = pb::ImageEncoding::try_from(image.encoding).unwrap_or_default();
    let (w, h) = (image.width, image.height);
    match encoding {
        pb::ImageEncoding::Unspecified => Err(err(
            "encoding",
            format!(
                "must be IMAGE_ENCODING_RAW_RGB8, IMAGE_ENCODING_JPEG or IMAGE_ENCODING_PNG, got {}",
                image.encoding
            ),
        )),
        pb::ImageEncoding::RawRgb8 => {
            if w == 0 || h == 0 {
                return Err(err(
                    if w == 0 { "width" } else { "height" },
                    format!("must be > 0 for RAW_RGB8, got {w}x{h}"),
                ));
            }
            check_pixels(w, h, limits)?;
            let expected = u64::from(w) * u64::from(h) * 3;
            if image.data.len() as u64 != expected {
                return Err(err(
                    "data",
                    format!(
                        "expected {expected} bytes for {w}x{h} RAW_RGB8, got {}",
                        image.data.len()
                    ),
                ));
            }
            RgbImage::new(w, h, image.data).map_err(|e| err("data", e.reason))
        }
        pb::ImageEncoding::Jpeg | pb::ImageEncoding::Png => {
            let name = if encoding == pb::ImageEncoding::Jpeg { "JPEG" } else { "PNG" };
            let cursor = Cursor::new(&image.data[..]);
            let decoded = if encoding == pb::ImageEncoding::Jpeg {
                if !ends_with_eoi(&image.data) {
                    return Err(err(
                        "data",
                        "not a valid JPEG: it does not end with an EOI marker (FF D9): truncated?",
                    ));
                }
                let d = guarded(name, || image::codecs::jpeg::JpegDecoder::new(cursor))?;
                let (dw, dh) = d.dimensions();
                check_decoded(dw, dh, w, h, limits)?;
                guarded(name, || DynamicImage::from_decoder(d))?
            } else {
                let d = guarded(name, || image::codecs::png::PngDecoder::new(cursor))?;
                let color = d.color_type();
                if color.bytes_per_pixel() > color.channel_count() {
                    return Err(err(
                        "data",
                        format!("PNG with {color:?} pixels: only 8-bit PNGs are accepted"),
                    ));
                }
                let (dw, dh) = d.dimensions();
                check_decoded(dw, dh, w, h, limits)?;
                guarded(name, || DynamicImage::from_decoder(d))?
            };
            let rgb = decoded.into_rgb8();
            let (dw, dh) = rgb.dimensions();
            RgbImage::new(dw, dh, Bytes::from(rgb.into_raw())).map_err(|e| err("data", e.reason))
        }
    }
}

/// Runs a step of the `name` codec; its error, or a panic inside the codec crate (a codec bug
/// on malformed input, e.g. zune-jpeg's AVX2 IDCT), is INVALID_ARGUMENT on `data`.
fn guarded<T>(name: &str, step: impl FnOnce() -> image::ImageResult<T>) -> Result<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(step)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(err("data", format!("not a valid {name}: {e}"))),
        Err(_) => Err(err("data", format!("not a valid {name}: its decoder gave up on it"))),
    }
}

/// Whether a JPEG file ends with its End Of Image marker (trailing zero padding allowed): a
/// cut-off file is refused instead of decoded with its missing rows filled in.
fn ends_with_eoi(data: &[u8]) -> bool {
    let end = data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
    data[..end].ends_with(&[0xff, 0xd9])
}

fn check_decoded(dw: u32, dh: u32, w: u32, h: u32, limits: &DecodeLimits) -> Result<()> {
    if dw == 0 || dh == 0 {
        return Err(err("data", format!("decoded image is empty ({dw}x{dh})")));
    }
    check_pixels(dw, dh, limits)?;
    if (w != 0 && w != dw) || (h != 0 && h != dh) {
        return Err(err("width", format!("declared {w}x{h} but the file is {dw}x{dh}")));
    }
    Ok(())
}

fn params_from_proto(p: pb::CameraParams) -> Result<PinholeCamera> {
    let k = p.intrinsics.ok_or_else(|| err("intrinsics", "is required"))?;
    let intrinsics = Intrinsics::new(k.fx, k.fy, k.cx, k.cy).map_err(|e| e.within("intrinsics"))?;
    let m: [f64; 16] = p.camera_to_world.as_slice().try_into().map_err(|_| {
        err(
            "camera_to_world",
            format!("expected 16 values (4x4 row-major), got {}", p.camera_to_world.len()),
        )
    })?;
    let pose = CameraPose::from_row_major(&m)?;
    let transform = match pb::ImageTransform::try_from(p.image_transform) {
        Ok(pb::ImageTransform::None) => ImageTransform::None,
        Ok(pb::ImageTransform::FlipH) => ImageTransform::FlipH,
        Ok(pb::ImageTransform::FlipV) => ImageTransform::FlipV,
        Ok(pb::ImageTransform::Rot180) => ImageTransform::Rot180,
        Err(_) => {
            return Err(err(
                "image_transform",
                format!("unknown value {}: must be 0..=3", p.image_transform),
            ));
        }
    };
    Ok(PinholeCamera { intrinsics, pose, transform })
}

fn finite_vec(field: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(err(format!("{field}[{i}]"), format!("must be finite, got {}", v[i]))),
        None => Ok(()),
    }
}

fn state_from_proto(s: pb::RobotState) -> Result<RobotState> {
    let eef = match s.eef {
        Some(e) => Some(eef_from_proto(e).map_err(|e| e.within("eef"))?),
        None => None,
    };
    finite_vec("gripper", &s.gripper)?;
    finite_vec("joint_positions", &s.joint_positions)?;
    let mut extra = BTreeMap::new();
    for (k, v) in s.extra {
        finite_vec(&format!("extra[{}]", clip(&k)), &v.values)?;
        extra.insert(k, v.values);
    }
    Ok(RobotState { eef, gripper: s.gripper, joint_positions: s.joint_positions, extra })
}

fn eef_from_proto(e: pb::EefPose) -> Result<EefPose> {
    use pb::eef_pose::Orientation as O;
    let p = e.position.ok_or_else(|| err("position", "is required"))?;
    let (orientation, name) = match e.orientation {
        Some(O::Quaternion(q)) => (Orientation::QuaternionXyzw([q.x, q.y, q.z, q.w]), "quaternion"),
        Some(O::AxisAngle(v)) => (Orientation::AxisAngle([v.x, v.y, v.z]), "axis_angle"),
        Some(O::Rotation(r)) => {
            let m: [f64; 9] = r.row_major.as_slice().try_into().map_err(|_| {
                err(
                    "rotation.row_major",
                    format!("expected 9 values (3x3 row-major), got {}", r.row_major.len()),
                )
            })?;
            let rows = [[m[0], m[1], m[2]], [m[3], m[4], m[5]], [m[6], m[7], m[8]]];
            (Orientation::Matrix(rows), "rotation")
        }
        None => {
            return Err(err(
                "orientation",
                "is required: set one of quaternion, axis_angle, rotation",
            ));
        }
    };
    let pose = EefPose { position: [p.x, p.y, p.z], orientation };
    pose.point().map_err(|e| err("position", e.reason))?;
    orientation.to_rotation().map_err(|e| err(name, e.reason))?;
    Ok(pose)
}

/// Encodes an observation for a backend: frames as RAW_RGB8 (the pixel buffer is shared, not
/// copied).
pub fn observation_to_proto(obs: &Observation) -> pb::Observation {
    pb::Observation {
        cameras: obs.cameras.iter().map(camera_to_proto).collect(),
        instruction: obs.instruction.clone(),
        state: Some(state_to_proto(&obs.state)),
    }
}

fn camera_to_proto(c: &CameraInput) -> pb::CameraFrame {
    pb::CameraFrame {
        name: c.name.clone(),
        image: Some(pb::Image {
            encoding: pb::ImageEncoding::RawRgb8 as i32,
            width: c.image.width(),
            height: c.image.height(),
            data: c.image.data().clone(),
        }),
        params: c.camera.as_ref().map(params_to_proto),
    }
}

/// Encodes camera parameters (camera-to-world row-major, OpenCV axes).
pub fn params_to_proto(cam: &PinholeCamera) -> pb::CameraParams {
    let k = &cam.intrinsics;
    let m = cam.pose.camera_to_world().to_homogeneous();
    let mut row_major = Vec::with_capacity(16);
    for r in 0..4 {
        for c in 0..4 {
            row_major.push(m[(r, c)]);
        }
    }
    let transform = match cam.transform {
        ImageTransform::None => pb::ImageTransform::None,
        ImageTransform::FlipH => pb::ImageTransform::FlipH,
        ImageTransform::FlipV => pb::ImageTransform::FlipV,
        ImageTransform::Rot180 => pb::ImageTransform::Rot180,
    };
    pb::CameraParams {
        intrinsics: Some(pb::Intrinsics { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy }),
        camera_to_world: row_major,
        image_transform: transform as i32,
    }
}

fn state_to_proto(s: &RobotState) -> pb::RobotState {
    pb::RobotState {
        eef: s.eef.as_ref().map(eef_to_proto),
        gripper: s.gripper.clone(),
        joint_positions: s.joint_positions.clone(),
        extra: s
            .extra
            .iter()
            .map(|(k, v)| (k.clone(), pb::FloatVector { values: v.clone() }))
            .collect(),
    }
}

/// Encodes an end-effector pose.
pub fn eef_to_proto(e: &EefPose) -> pb::EefPose {
    use pb::eef_pose::Orientation as O;
    let [x, y, z] = e.position;
    let orientation = match e.orientation {
        Orientation::QuaternionXyzw([x, y, z, w]) | Orientation::QuaternionWxyz([w, x, y, z]) => {
            O::Quaternion(pb::Quaternion { x, y, z, w })
        }
        Orientation::AxisAngle([x, y, z]) => O::AxisAngle(pb::Vec3 { x, y, z }),
        Orientation::Matrix(rows) => O::Rotation(pb::RotationMatrix { row_major: rows.concat() }),
    };
    pb::EefPose { position: Some(pb::Vec3 { x, y, z }), orientation: Some(orientation) }
}

/// Encodes a backend description.
pub fn info_to_proto(info: &BackendInfo) -> pb::BackendInfo {
    pb::BackendInfo {
        name: info.name.clone(),
        version: info.version.clone(),
        num_layers: info.num_layers,
        cameras: info
            .cameras
            .iter()
            .map(|c| pb::CameraSpec {
                name: c.name.clone(),
                width: c.width,
                height: c.height,
                tokens: Some(pb::TokenLayout {
                    grid_rows: c.tokens.grid_rows,
                    grid_cols: c.tokens.grid_cols,
                    token_offset: c.tokens.token_offset,
                }),
                required: c.required,
            })
            .collect(),
        action_dim: info.action_dim,
        action_horizon: info.action_horizon,
        supports_attention: info.supports_attention,
        supports_per_head: info.supports_per_head,
    }
}

/// Decodes a backend description (a camera without a token layout gets an empty grid, which
/// [`BackendInfo::validate`] rejects).
pub fn info_from_proto(info: pb::BackendInfo) -> BackendInfo {
    BackendInfo {
        name: info.name,
        version: info.version,
        num_layers: info.num_layers,
        cameras: info
            .cameras
            .into_iter()
            .map(|c| {
                let t = c.tokens.unwrap_or_default();
                CameraSpec {
                    name: c.name,
                    width: c.width,
                    height: c.height,
                    tokens: TokenLayout {
                        grid_rows: t.grid_rows,
                        grid_cols: t.grid_cols,
                        token_offset: t.token_offset,
                    },
                    required: c.required,
                }
            })
            .collect(),
        action_dim: info.action_dim,
        action_horizon: info.action_horizon,
        supports_attention: info.supports_attention,
        supports_per_head: info.supports_per_head,
    }
}

/// Encodes an action chunk.
pub fn actions_to_proto(a: &ActionChunk) -> pb::ActionChunk {
    pb::ActionChunk { horizon: a.horizon, dim: a.dim, values: a.values.clone() }
}

/// Decodes an action chunk (shape checked later against the backend info).
pub fn actions_from_proto(a: pb::ActionChunk) -> ActionChunk {
    ActionChunk { horizon: a.horizon, dim: a.dim, values: a.values }
}

/// Encodes a call context.
pub fn context_to_proto(c: &CallContext) -> pb::CallContext {
    pb::CallContext { episode_id: c.episode_id.clone(), step: c.step }
}

/// Encodes a `Predict` call's request (what every remote transport sends).
pub fn predict_request_to_proto(r: &ata_backend_core::PredictRequest<'_>) -> pb::PredictRequest {
    pb::PredictRequest {
        observation: Some(observation_to_proto(r.observation)),
        context: Some(context_to_proto(r.context)),
    }
}

/// Encodes an `Attention` call's request.
pub fn attention_request_to_proto(
    r: &ata_backend_core::AttentionRequest<'_>,
) -> pb::AttentionRequest {
    pb::AttentionRequest {
        observation: Some(observation_to_proto(r.observation)),
        layer: r.layer,
        cameras: r.cameras.to_vec(),
        per_head: r.per_head,
        context: Some(context_to_proto(r.context)),
    }
}

/// Decodes a `Predict` reply; one without `actions` is the backend's error.
pub fn predict_response_from_proto(
    r: pb::PredictResponse,
) -> std::result::Result<ActionChunk, ata_backend_core::BackendError> {
    r.actions.map(actions_from_proto).ok_or_else(|| {
        ata_backend_core::BackendError::Internal("Predict answered without `actions`".into())
    })
}

/// Decodes a call context.
pub fn context_from_proto(c: Option<pb::CallContext>) -> CallContext {
    let c = c.unwrap_or_default();
    CallContext { episode_id: c.episode_id, step: c.step }
}

/// Encodes one camera's attention.
pub fn attention_to_proto(a: &CameraAttention) -> pb::CameraAttention {
    pb::CameraAttention {
        camera: a.camera.clone(),
        heads: a.heads,
        grid_rows: a.grid_rows,
        grid_cols: a.grid_cols,
        values: a.values.clone(),
    }
}

/// Decodes one camera's attention.
pub fn attention_from_proto(a: pb::CameraAttention) -> CameraAttention {
    CameraAttention {
        camera: a.camera,
        heads: a.heads,
        grid_rows: a.grid_rows,
        grid_cols: a.grid_cols,
        values: a.values,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_jpeg_that_crashes_its_decoder_is_invalid_argument() {
        // A fuzz input (encoding byte, width and height as u16 LE, then the file) on which
        // zune-jpeg 0.5.15's AVX2 IDCT panics.
        let input = include_bytes!("../../../fuzz/regressions/image/zune-jpeg-idct-panic");
        let image = pb::Image {
            encoding: pb::ImageEncoding::Jpeg as i32,
            width: 0,
            height: 0,
            data: Bytes::copy_from_slice(&input[5..]),
        };
        let limits = DecodeLimits { max_pixels: 256 * 256, max_cameras: 8 };
        let e = image_from_proto(image, &limits).unwrap_err();
        assert_eq!(e.field, "data");
        assert!(e.reason.starts_with("not a valid JPEG"), "{e}");
    }

    fn raw(w: u32, h: u32, n: usize) -> pb::Image {
        pb::Image {
            encoding: pb::ImageEncoding::RawRgb8 as i32,
            width: w,
            height: h,
            data: Bytes::from(vec![7u8; n]),
        }
    }

    fn frame(image: pb::Image) -> pb::Observation {
        pb::Observation {
            cameras: vec![pb::CameraFrame { name: "a".into(), image: Some(image), params: None }],
            ..Default::default()
        }
    }

    fn field_of(obs: pb::Observation) -> String {
        observation_from_proto(obs, &DecodeLimits { max_pixels: 100, max_cameras: 2 })
            .unwrap_err()
            .field
    }

    #[test]
    fn images_are_validated() {
        let ok = observation_from_proto(frame(raw(2, 3, 18)), &DecodeLimits::default()).unwrap();
        assert_eq!(ok.cameras[0].image.width(), 2);
        assert_eq!(field_of(frame(raw(2, 3, 17))), "cameras[0].image.data");
        assert_eq!(field_of(frame(raw(0, 3, 0))), "cameras[0].image.width");
        assert_eq!(field_of(frame(raw(20, 20, 1200))), "cameras[0].image.size");
        let mut bad = raw(2, 3, 18);
        bad.encoding = 0;
        assert_eq!(field_of(frame(bad.clone())), "cameras[0].image.encoding");
        bad.encoding = pb::ImageEncoding::Jpeg as i32;
        assert_eq!(field_of(frame(bad)), "cameras[0].image.data");
        assert_eq!(field_of(pb::Observation::default()), "cameras");
        let mut many = frame(raw(2, 3, 18));
        for name in ["b", "c"] {
            let mut f = many.cameras[0].clone();
            f.name = name.into();
            many.cameras.push(f);
        }
        assert_eq!(field_of(many), "cameras");
    }

    #[test]
    fn png_and_jpeg_decode() {
        let img =
            image::RgbImage::from_fn(5, 4, |x, y| image::Rgb([x as u8 * 40, y as u8 * 50, 9]));
        let mut png = Vec::new();
        DynamicImage::ImageRgb8(img.clone())
            .write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let p = pb::Image {
            encoding: pb::ImageEncoding::Png as i32,
            width: 0,
            height: 0,
            data: png.into(),
        };
        let out = image_from_proto(p.clone(), &DecodeLimits::default()).unwrap();
        assert_eq!(&out.data()[..], img.as_raw().as_slice());
        let wrong = pb::Image { width: 6, ..p };
        assert_eq!(image_from_proto(wrong, &DecodeLimits::default()).unwrap_err().field, "width");
        let mut jpg = Vec::new();
        DynamicImage::ImageRgb8(img)
            .write_to(&mut Cursor::new(&mut jpg), image::ImageFormat::Jpeg)
            .unwrap();
        let j = pb::Image {
            encoding: pb::ImageEncoding::Jpeg as i32,
            width: 5,
            height: 4,
            data: jpg.into(),
        };
        assert_eq!(image_from_proto(j, &DecodeLimits::default()).unwrap().width(), 5);
    }

    #[test]
    fn params_and_pose_are_validated() {
        let mut obs = frame(raw(2, 3, 18));
        let ident = vec![1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.];
        obs.cameras[0].params = Some(pb::CameraParams {
            intrinsics: Some(pb::Intrinsics { fx: 0.0, fy: 1.0, cx: 0.0, cy: 0.0 }),
            camera_to_world: ident.clone(),
            image_transform: 3,
        });
        assert_eq!(field_of(obs.clone()), "cameras[0].params.intrinsics.fx");
        obs.cameras[0].params.as_mut().unwrap().intrinsics.as_mut().unwrap().fx = 10.0;
        obs.cameras[0].params.as_mut().unwrap().camera_to_world.pop();
        assert_eq!(field_of(obs.clone()), "cameras[0].params.camera_to_world");
        obs.cameras[0].params.as_mut().unwrap().camera_to_world = ident;
        obs.state = Some(pb::RobotState {
            eef: Some(pb::EefPose {
                position: Some(pb::Vec3 { x: f64::NAN, y: 0.0, z: 0.0 }),
                orientation: Some(pb::eef_pose::Orientation::AxisAngle(pb::Vec3::default())),
            }),
            ..Default::default()
        });
        assert_eq!(field_of(obs.clone()), "state.eef.position");
        let eef = obs.state.as_mut().unwrap().eef.as_mut().unwrap();
        eef.position = Some(pb::Vec3::default());
        eef.orientation = Some(pb::eef_pose::Orientation::Quaternion(pb::Quaternion::default()));
        assert_eq!(field_of(obs.clone()), "state.eef.quaternion");
        let q = pb::Quaternion { w: 1.0, ..Default::default() };
        obs.state.as_mut().unwrap().eef.as_mut().unwrap().orientation =
            Some(pb::eef_pose::Orientation::Quaternion(q));
        let decoded = observation_from_proto(obs, &DecodeLimits::default()).unwrap();
        let back = observation_to_proto(&decoded);
        let again = observation_from_proto(back, &DecodeLimits::default()).unwrap();
        assert_eq!(again.cameras[0].image, decoded.cameras[0].image);
        assert_eq!(again.state, decoded.state);
        assert_eq!(again.cameras[0].camera.unwrap().transform, ImageTransform::Rot180);
    }
}
