use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

use crate::GuidanceError;
use crate::error::require_finite;

/// Largest deviation from orthonormality accepted in a rotation (`|RᵀR − I|∞`).
pub(crate) const ROTATION_TOLERANCE: f64 = 1e-3;

/// Pinhole intrinsics in pixels, at the resolution of the image they describe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x (columns), pixels.
    pub fx: f64,
    /// Focal length along y (rows), pixels.
    pub fy: f64,
    /// Principal point, column coordinate.
    pub cx: f64,
    /// Principal point, row coordinate.
    pub cy: f64,
}

impl Intrinsics {
    /// Validated intrinsics: all finite, `fx > 0`, `fy > 0`.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, GuidanceError> {
        for (name, v) in [("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)] {
            require_finite(name, v)?;
        }
        for (name, v) in [("fx", fx), ("fy", fy)] {
            if v <= 0.0 {
                return Err(GuidanceError::new(name, format!("must be > 0, got {v}")));
            }
        }
        Ok(Self { fx, fy, cx, cy })
    }

    /// Intrinsics from a vertical field of view (robosuite / MuJoCo convention):
    /// `f = 0.5 · H / tan(fovy / 2)`, principal point at the image centre, which in ata's pixel
    /// coordinates (pixel `(r, c)` at `(u, v) = (c, r)`) is `((W − 1) / 2, (H − 1) / 2)`;
    /// robosuite's `get_camera_intrinsic_matrix` reports `W / 2`, half a pixel off.
    pub fn from_fovy(fovy_deg: f64, width: u32, height: u32) -> Result<Self, GuidanceError> {
        if !(fovy_deg > 0.0 && fovy_deg < 180.0) {
            return Err(GuidanceError::new(
                "fovy",
                format!("must be in (0, 180) degrees, got {fovy_deg}"),
            ));
        }
        let f = 0.5 * f64::from(height) / (fovy_deg.to_radians() / 2.0).tan();
        Self::new(f, f, (f64::from(width) - 1.0) / 2.0, (f64::from(height) - 1.0) / 2.0)
    }
}

/// How the frame the model sees relates to the frame the camera rendered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(
    feature = "serde",
    derive(serde::Serialize, serde::Deserialize),
    serde(rename_all = "snake_case")
)]
pub enum ImageTransform {
    /// The model sees the rendered frame as is.
    #[default]
    None,
    /// Mirrored left-right: `u → W − 1 − u`.
    FlipH,
    /// Mirrored top-bottom: `v → H − 1 − v`.
    FlipV,
    /// Rotated 180° (LIBERO's `img[::-1, ::-1]`): both flips.
    Rot180,
}

impl ImageTransform {
    /// Parses `none`, `flip_h`, `flip_v` or `rot180`.
    pub fn parse(name: &str) -> Result<Self, GuidanceError> {
        match name {
            "none" => Ok(Self::None),
            "flip_h" => Ok(Self::FlipH),
            "flip_v" => Ok(Self::FlipV),
            "rot180" => Ok(Self::Rot180),
            other => Err(GuidanceError::new(
                "image_transform",
                format!("must be one of none, flip_h, flip_v, rot180, got {other:?}"),
            )),
        }
    }

    /// Maps rendered pixel coordinates to model pixel coordinates in a `width x height` frame.
    pub fn apply(self, u: f64, v: f64, width: u32, height: u32) -> (f64, f64) {
        let (w1, h1) = (f64::from(width) - 1.0, f64::from(height) - 1.0);
        match self {
            Self::None => (u, v),
            Self::FlipH => (w1 - u, v),
            Self::FlipV => (u, h1 - v),
            Self::Rot180 => (w1 - u, h1 - v),
        }
    }
}

/// A rigid camera-to-world transform with the camera in OpenCV axes (x right, y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose(Isometry3<f64>);

impl CameraPose {
    /// From a 4×4 row-major camera-to-world matrix. It must be rigid: last row `0 0 0 1`,
    /// an orthonormal rotation with determinant +1 (within 1e-3), all entries finite.
    pub fn from_row_major(m: &[f64; 16]) -> Result<Self, GuidanceError> {
        let field = "camera_to_world";
        if let Some(i) = m.iter().position(|v| !v.is_finite()) {
            return Err(GuidanceError::new(
                field,
                format!("entry [{}][{}] is {}", i / 4, i % 4, m[i]),
            ));
        }
        let mat = Matrix4::from_row_slice(m);
        let last = [mat[(3, 0)], mat[(3, 1)], mat[(3, 2)], mat[(3, 3)]];
        let expected = [0.0, 0.0, 0.0, 1.0];
        if last.iter().zip(expected).any(|(a, b)| (a - b).abs() > ROTATION_TOLERANCE) {
            return Err(GuidanceError::new(
                field,
                format!("not rigid: last row must be [0, 0, 0, 1], got {last:?}"),
            ));
        }
        let r: Matrix3<f64> = mat.fixed_view::<3, 3>(0, 0).into_owned();
        let rotation = checked_rotation(field, &r)?;
        let t = Translation3::new(mat[(0, 3)], mat[(1, 3)], mat[(2, 3)]);
        Ok(Self(Isometry3::from_parts(t, UnitQuaternion::from_rotation_matrix(&rotation))))
    }

    /// A camera at `eye` looking at `target`, with world `up` towards the top of the image.
    pub fn look_at(eye: [f64; 3], target: [f64; 3], up: [f64; 3]) -> Result<Self, GuidanceError> {
        let (eye, target, up) = (Vector3::from(eye), Vector3::from(target), Vector3::from(up));
        let forward = target - eye;
        let right = forward.cross(&up);
        if forward.norm() < 1e-12 || right.norm() < 1e-12 {
            return Err(GuidanceError::new(
                "look_at",
                "eye must differ from target and the view direction must not be parallel to up",
            ));
        }
        let z = forward.normalize();
        let x = right.normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Ok(Self(Isometry3::from_parts(
            Translation3::from(eye),
            UnitQuaternion::from_rotation_matrix(&r),
        )))
    }

    /// From a camera-to-world isometry.
    pub fn from_isometry(iso: Isometry3<f64>) -> Self {
        Self(iso)
    }

    /// The camera-to-world isometry.
    pub fn camera_to_world(&self) -> &Isometry3<f64> {
        &self.0
    }

    /// A world point expressed in camera coordinates.
    pub fn world_to_camera(&self, p: &Point3<f64>) -> Point3<f64> {
        self.0.inverse_transform_point(p)
    }
}

/// A calibrated pinhole camera producing the frames the model sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Intrinsics at the rendered frame's resolution.
    pub intrinsics: Intrinsics,
    /// Camera-to-world pose, OpenCV axes.
    pub pose: CameraPose,
    /// Rendered frame → model frame.
    pub transform: ImageTransform,
}

impl PinholeCamera {
    /// Projects a world point to model-frame pixel coordinates `(u, v)` (u = column, v = row),
    /// or returns its camera depth when it is not in front of the camera (`z <= 0`).
    pub fn project(&self, p: &Point3<f64>, width: u32, height: u32) -> Result<(f64, f64), f64> {
        let c = self.pose.world_to_camera(p);
        if c.z <= 0.0 {
            return Err(c.z);
        }
        let k = &self.intrinsics;
        let u = k.fx * c.x / c.z + k.cx;
        let v = k.fy * c.y / c.z + k.cy;
        Ok(self.transform.apply(u, v, width, height))
    }
}

/// Checks `r` is a proper rotation within [`ROTATION_TOLERANCE`] and re-orthonormalises it.
pub(crate) fn checked_rotation(
    field: &str,
    r: &Matrix3<f64>,
) -> Result<Rotation3<f64>, GuidanceError> {
    if r.iter().any(|v| !v.is_finite()) {
        return Err(GuidanceError::new(field, "rotation has non-finite entries"));
    }
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > ROTATION_TOLERANCE {
        return Err(GuidanceError::new(
            field,
            format!(
                "not rigid: rotation part is not orthonormal (|RᵀR − I| = {err:.2e} > {ROTATION_TOLERANCE:.0e})"
            ),
        ));
    }
    let det = r.determinant();
    if det <= 0.0 {
        return Err(GuidanceError::new(
            field,
            format!("not rigid: rotation has determinant {det:.4} (a reflection), must be +1"),
        ));
    }
    // Closed form (Shepperd's quaternion, renormalised): nalgebra's `Rotation3::from_matrix`
    // iterates without a bound and never finishes for some matrices near a half turn.
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    Ok(UnitQuaternion::new_normalize(q.into_inner()).to_rotation_matrix())
}

#[cfg(test)]
mod tests {
    use super::*;

    const LOOK_DOWN_Z: [f64; 16] = [1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.];

    #[test]
    fn half_turns_are_accepted_at_once() {
        // A half turn about y, off by 4e-9 (a fuzz input): nalgebra's iterative
        // `Rotation3::from_matrix` never returned on it.
        let fuzzed =
            [-1., 0., 0., 0., 0., 1.000000003725063, 0., 0., 0., 0., -1., 0., 0., 0., 0., 1.];
        let flip_x = [1., 0., 0., 0., 0., -1., 0., 0., 0., 0., -1., 0., 0., 0., 0., 1.];
        // a half turn about (1, 1, 0)/√2, slightly off
        let diagonal = [0., 1., 0., 0., 1., 0., 0., 0., 0., 0., -1.0002, 0., 0., 0., 0., 1.];
        for m in [fuzzed, flip_x, diagonal] {
            let pose = CameraPose::from_row_major(&m).unwrap();
            let r = pose.camera_to_world().rotation.to_rotation_matrix();
            let want = Matrix4::from_row_slice(&m).fixed_view::<3, 3>(0, 0).into_owned();
            assert!((r.matrix() - want).abs().max() < 1e-3, "{m:?} -> {r}");
            assert!(
                (r.matrix().transpose() * r.matrix() - Matrix3::identity()).abs().max() < 1e-12
            );
        }
    }

    #[test]
    fn projects_with_pinhole_model() {
        let cam = PinholeCamera {
            intrinsics: Intrinsics::new(100.0, 120.0, 50.0, 40.0).unwrap(),
            pose: CameraPose::from_row_major(&LOOK_DOWN_Z).unwrap(),
            transform: ImageTransform::None,
        };
        let (u, v) = cam.project(&Point3::new(0.1, -0.2, 2.0), 100, 80).unwrap();
        assert!((u - 55.0).abs() < 1e-12 && (v - 28.0).abs() < 1e-12);
        assert_eq!(cam.project(&Point3::new(0.0, 0.0, -1.0), 100, 80), Err(-1.0));
    }

    #[test]
    fn look_at_uses_opencv_axes() {
        let pose = CameraPose::look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]).unwrap();
        let cam = PinholeCamera {
            intrinsics: Intrinsics::new(100.0, 100.0, 50.0, 50.0).unwrap(),
            pose,
            transform: ImageTransform::None,
        };
        // World +z (up) lands above the centre, world -y (right of the view) right of it.
        let (_, v) = cam.project(&Point3::new(1.0, 0.0, 0.1), 100, 100).unwrap();
        let (u, _) = cam.project(&Point3::new(1.0, -0.1, 0.0), 100, 100).unwrap();
        assert!(v < 50.0 && u > 50.0);
        assert!(CameraPose::look_at([0.0; 3], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]).is_err());
    }

    #[test]
    fn transforms_map_rendered_to_model_pixels() {
        assert_eq!(ImageTransform::Rot180.apply(0.0, 0.0, 10, 20), (9.0, 19.0));
        assert_eq!(ImageTransform::FlipH.apply(2.0, 3.0, 10, 20), (7.0, 3.0));
        assert_eq!(ImageTransform::FlipV.apply(2.0, 3.0, 10, 20), (2.0, 16.0));
        assert!(ImageTransform::parse("rot90").is_err());
    }

    #[test]
    fn rejects_non_rigid_poses() {
        let mut scaled = LOOK_DOWN_Z;
        scaled[0] = 2.0;
        let e = CameraPose::from_row_major(&scaled).unwrap_err();
        assert!(e.reason.contains("not rigid"), "{e}");
        let mut mirror = LOOK_DOWN_Z;
        mirror[0] = -1.0;
        assert!(CameraPose::from_row_major(&mirror).unwrap_err().reason.contains("determinant"));
        let mut projective = LOOK_DOWN_Z;
        projective[12] = 0.5;
        assert!(CameraPose::from_row_major(&projective).is_err());
        let mut nan = LOOK_DOWN_Z;
        nan[5] = f64::NAN;
        assert!(CameraPose::from_row_major(&nan).unwrap_err().reason.contains("[1][1]"));
    }

    #[test]
    fn intrinsics_are_validated() {
        assert_eq!(Intrinsics::new(0.0, 1.0, 0.0, 0.0).unwrap_err().field, "fx");
        assert_eq!(Intrinsics::new(1.0, -1.0, 0.0, 0.0).unwrap_err().field, "fy");
        assert_eq!(Intrinsics::new(1.0, 1.0, f64::NAN, 0.0).unwrap_err().field, "cx");
        let k = Intrinsics::from_fovy(90.0, 256, 256).unwrap();
        assert!((k.fx - 128.0).abs() < 1e-9 && k.cx == 127.5 && k.cy == 127.5);
    }
}
