use nalgebra::{Matrix3, Point3, Quaternion, Rotation3, UnitQuaternion, Vector3};

use crate::GuidanceError;
use crate::camera::checked_rotation;
use crate::error::require_finite;

/// Quaternions shorter than this cannot be normalised into a rotation.
const MIN_QUATERNION_NORM: f64 = 1e-6;

/// An end-effector orientation with its encoding always explicit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Orientation {
    /// Quaternion `[x, y, z, w]` (robosuite, ROS, scipy).
    QuaternionXyzw([f64; 4]),
    /// Quaternion `[w, x, y, z]` (MuJoCo, Eigen's constructor).
    QuaternionWxyz([f64; 4]),
    /// Rotation vector: axis times angle in radians.
    AxisAngle([f64; 3]),
    /// Rotation matrix, rows first.
    Matrix([[f64; 3]; 3]),
}

impl Orientation {
    /// The field name this encoding has on the wire and in scene files.
    pub fn field(&self) -> &'static str {
        match self {
            Self::QuaternionXyzw(_) => "quaternion_xyzw",
            Self::QuaternionWxyz(_) => "quaternion_wxyz",
            Self::AxisAngle(_) => "axis_angle",
            Self::Matrix(_) => "rotation",
        }
    }

    /// The rotation it encodes. Quaternions are normalised (they must not be near zero);
    /// matrices must be orthonormal with determinant +1 within 1e-3.
    pub fn to_rotation(&self) -> Result<Rotation3<f64>, GuidanceError> {
        let field = self.field();
        let quaternion = |w: f64, x: f64, y: f64, z: f64| {
            for v in [w, x, y, z] {
                require_finite(field, v)?;
            }
            let q = Quaternion::new(w, x, y, z);
            let norm = q.norm();
            if norm < MIN_QUATERNION_NORM {
                return Err(GuidanceError::new(
                    field,
                    format!("norm {norm:.3e} is below {MIN_QUATERNION_NORM:.0e}: not a rotation"),
                ));
            }
            Ok(UnitQuaternion::from_quaternion(q).to_rotation_matrix())
        };
        match *self {
            Self::QuaternionXyzw([x, y, z, w]) | Self::QuaternionWxyz([w, x, y, z]) => {
                quaternion(w, x, y, z)
            }
            Self::AxisAngle(v) => {
                for c in v {
                    require_finite(field, c)?;
                }
                Ok(Rotation3::new(Vector3::from(v)))
            }
            Self::Matrix(rows) => {
                let m = Matrix3::from_row_slice(&rows.concat());
                checked_rotation(field, &m)
            }
        }
    }
}

/// End-effector pose in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EefPose {
    /// Tool centre point, metres, world frame.
    pub position: [f64; 3],
    /// Orientation of the tool frame in the world frame.
    pub orientation: Orientation,
}

impl EefPose {
    /// The position as a point, after checking it is finite.
    pub fn point(&self) -> Result<Point3<f64>, GuidanceError> {
        for v in self.position {
            require_finite("position", v)?;
        }
        Ok(Point3::from(self.position))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Rotation3<f64>, b: &Rotation3<f64>) -> bool {
        (a.matrix() - b.matrix()).abs().max() < 1e-12
    }

    #[test]
    fn encodings_agree() {
        let axis_angle = [0.3, -0.5, 0.8];
        let r = Orientation::AxisAngle(axis_angle).to_rotation().unwrap();
        let q = UnitQuaternion::from_rotation_matrix(&r);
        let (w, x, y, z) = (q.w, q.i, q.j, q.k);
        let xyzw = Orientation::QuaternionXyzw([x, y, z, w]).to_rotation().unwrap();
        let wxyz = Orientation::QuaternionWxyz([w, x, y, z]).to_rotation().unwrap();
        let m = r.matrix();
        let rows = [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ];
        let mat = Orientation::Matrix(rows).to_rotation().unwrap();
        assert!(close(&r, &xyzw) && close(&r, &wxyz) && close(&r, &mat));
    }

    #[test]
    fn quaternions_are_normalised_and_zero_rejected() {
        let a = Orientation::QuaternionWxyz([2.0, 0.0, 0.0, 0.0]).to_rotation().unwrap();
        assert!(close(&a, &Rotation3::identity()));
        let e = Orientation::QuaternionXyzw([0.0; 4]).to_rotation().unwrap_err();
        assert_eq!(e.field, "quaternion_xyzw");
        let e = Orientation::AxisAngle([0.0, f64::NAN, 0.0]).to_rotation().unwrap_err();
        assert_eq!(e.field, "axis_angle");
    }

    #[test]
    fn non_rotation_matrices_are_rejected() {
        let e = Orientation::Matrix([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 2.0]])
            .to_rotation()
            .unwrap_err();
        assert_eq!(e.field, "rotation");
    }
}
