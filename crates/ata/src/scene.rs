//! The `SCENE.json` format of `ata mask action`: camera, end-effector pose and cone.

use ata_guidance::{
    ActionCone, CameraPose, EefPose, GuidanceError, ImageTransform, Intrinsics, Orientation,
    PinholeCamera,
};
use serde::Deserialize;

/// A parsed, validated scene.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The camera that rendered the frame.
    pub camera: PinholeCamera,
    /// End-effector pose, world frame.
    pub eef: EefPose,
    /// Cone parameters.
    pub cone: ActionCone,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    camera: CameraFile,
    eef: EefFile,
    #[serde(default = "default_tool_axis")]
    tool_axis: [f64; 3],
    z_depth: f64,
    #[serde(default = "default_alpha")]
    alpha_deg: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CameraFile {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    camera_to_world: Matrix4File,
    #[serde(default)]
    image_transform: Option<String>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Matrix4File {
    Rows([[f64; 4]; 4]),
    Flat([f64; 16]),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EefFile {
    position: [f64; 3],
    quaternion_xyzw: Option<[f64; 4]>,
    quaternion_wxyz: Option<[f64; 4]>,
    axis_angle: Option<[f64; 3]>,
    rotation: Option<[[f64; 3]; 3]>,
}

fn default_tool_axis() -> [f64; 3] {
    [0.0, 0.0, 1.0]
}

fn default_alpha() -> f64 {
    ActionCone::DEFAULT_ALPHA_DEG
}

impl Scene {
    /// Parses and validates a scene document; errors name the field (`camera.fx`, ...).
    pub fn from_json(text: &str) -> Result<Self, GuidanceError> {
        let de = &mut serde_json::Deserializer::from_str(text);
        let file: SceneFile = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            // The root is `.`; an unknown empty key at the root gives an empty path (found by
            // fuzzing): both are reported as `scene`.
            let field = if path == "." || path.is_empty() { "scene".to_owned() } else { path };
            GuidanceError::new(field, e.into_inner().to_string())
        })?;
        let c = &file.camera;
        let intrinsics = Intrinsics::new(c.fx, c.fy, c.cx, c.cy).map_err(|e| e.within("camera"))?;
        let matrix = match c.camera_to_world {
            Matrix4File::Flat(m) => m,
            Matrix4File::Rows(rows) => {
                let mut m = [0.0; 16];
                for (i, v) in rows.iter().flatten().enumerate() {
                    m[i] = *v;
                }
                m
            }
        };
        let pose = CameraPose::from_row_major(&matrix).map_err(|e| e.within("camera"))?;
        let transform = match &c.image_transform {
            None => ImageTransform::None,
            Some(name) => ImageTransform::parse(name).map_err(|e| e.within("camera"))?,
        };
        let e = &file.eef;
        let given: Vec<Orientation> = [
            e.quaternion_xyzw.map(Orientation::QuaternionXyzw),
            e.quaternion_wxyz.map(Orientation::QuaternionWxyz),
            e.axis_angle.map(Orientation::AxisAngle),
            e.rotation.map(Orientation::Matrix),
        ]
        .into_iter()
        .flatten()
        .collect();
        let orientation = match given.as_slice() {
            [one] => *one,
            [] => {
                return Err(GuidanceError::new(
                    "eef",
                    "needs exactly one of quaternion_xyzw, quaternion_wxyz, axis_angle, rotation; got none",
                ));
            }
            many => {
                let names: Vec<_> = many.iter().map(Orientation::field).collect();
                return Err(GuidanceError::new(
                    "eef",
                    format!("needs exactly one orientation encoding, got {}", names.join(" and ")),
                ));
            }
        };
        // Validate the orientation now so its error names the scene field.
        orientation.to_rotation().map_err(|e| e.within("eef"))?;
        let eef = EefPose { position: e.position, orientation };
        eef.point().map_err(|e| e.within("eef"))?;
        let cone = ActionCone::new(file.tool_axis, file.z_depth, file.alpha_deg)?;
        Ok(Self { camera: PinholeCamera { intrinsics, pose, transform }, eef, cone })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"{"camera": {"fx": 100, "fy": 100, "cx": 32, "cy": 24,
        "camera_to_world": [[1,0,0,0],[0,-1,0,0],[0,0,-1,1],[0,0,0,1]], "image_transform": "rot180"},
        "eef": {"position": [0, 0, 0.5], "axis_angle": [0, 1.5707963, 0]}, "z_depth": 0.1}"#;

    #[test]
    fn parses_defaults() {
        let s = Scene::from_json(GOOD).unwrap();
        assert_eq!(s.cone.alpha_deg(), 150.0);
        assert_eq!(s.cone.tool_axis(), [0.0, 0.0, 1.0]);
        assert_eq!(s.camera.transform, ImageTransform::Rot180);
    }

    #[test]
    fn errors_name_fields() {
        let missing = GOOD.replace("\"fx\": 100, ", "");
        assert_eq!(Scene::from_json(&missing).unwrap_err().field, "camera");
        let zero = GOOD.replace("\"fx\": 100", "\"fx\": 0");
        assert_eq!(Scene::from_json(&zero).unwrap_err().field, "camera.fx");
        let two = GOOD.replace("\"axis_angle\"", "\"quaternion_xyzw\": [0,0,0,1], \"axis_angle\"");
        let e = Scene::from_json(&two).unwrap_err();
        assert!(e.reason.contains("quaternion_xyzw and axis_angle"), "{e}");
        let typo = GOOD.replace("\"z_depth\"", "\"zdepth\"");
        assert!(Scene::from_json(&typo).unwrap_err().to_string().contains("zdepth"));
        let scaled = GOOD.replace("[[1,0,0,0]", "[[2,0,0,0]");
        assert_eq!(Scene::from_json(&scaled).unwrap_err().field, "camera.camera_to_world");
        let transform = GOOD.replace("rot180", "rot90");
        assert_eq!(Scene::from_json(&transform).unwrap_err().field, "camera.image_transform");
        let wrong_len = GOOD.replace("[0, 0, 0.5]", "[0, 0]");
        assert_eq!(Scene::from_json(&wrong_len).unwrap_err().field, "eef.position");
    }

    #[test]
    fn an_empty_unknown_key_still_names_a_field() {
        // Regression (fuzz/artifacts/scene): `{"": 1}` gave an error with an empty field.
        let e = Scene::from_json(r#"{"": 1}"#).unwrap_err();
        assert_eq!(e.field, "scene");
        assert!(e.reason.contains("unknown field"), "{e}");
        let e = Scene::from_json(r#"{""rotation""fx": 539.0}"#).unwrap_err();
        assert!(!e.field.is_empty(), "{e}");
    }
}
