//! Turning [`RobotState`] into the model's `state` vector (`ata.state_layout`).

use ata_backend_core::{BackendError, Orientation, RobotState};
use nalgebra::UnitQuaternion;

/// One item of `ata.state_layout`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StateItem {
    /// `eef_pos`: end-effector position x, y, z (3).
    EefPos,
    /// `eef_axis_angle`: rotation vector, angle in `[0, π]` (3); robosuite's `quat2axisangle`.
    EefAxisAngle,
    /// `eef_quat_xyzw`: unit quaternion x, y, z, w (4).
    EefQuatXyzw,
    /// `eef_quat_wxyz`: unit quaternion w, x, y, z (4).
    EefQuatWxyz,
    /// `gripper` or `gripper:N`: the gripper vector (N values, if given).
    Gripper(Option<usize>),
    /// `joints` or `joints:N`: joint positions.
    Joints(Option<usize>),
    /// `extra:NAME` or `extra:NAME:N`: the free vector `state.extra[NAME]`.
    Extra(String, Option<usize>),
}

impl StateItem {
    /// Values it contributes, when fixed.
    pub fn count(&self) -> Option<usize> {
        match self {
            Self::EefPos | Self::EefAxisAngle => Some(3),
            Self::EefQuatXyzw | Self::EefQuatWxyz => Some(4),
            Self::Gripper(n) | Self::Joints(n) | Self::Extra(_, n) => *n,
        }
    }
}

/// The parsed `ata.state_layout`: items concatenated in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StateLayout {
    /// The items.
    pub items: Vec<StateItem>,
    text: String,
}

fn count(text: &str, item: &str) -> Result<usize, String> {
    text.parse::<usize>()
        .ok()
        .filter(|n| *n > 0)
        .ok_or_else(|| format!("item {item:?}: the count must be a positive integer, got {text:?}"))
}

impl StateLayout {
    /// Parses a comma-separated list of items (see [`StateItem`]).
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut items = Vec::new();
        for raw in text.split(',') {
            let item = raw.trim();
            let mut parts = item.split(':');
            let head = parts.next().unwrap_or_default();
            let rest: Vec<&str> = parts.collect();
            let parsed = match (head, rest.as_slice()) {
                ("eef_pos", []) => StateItem::EefPos,
                ("eef_axis_angle", []) => StateItem::EefAxisAngle,
                ("eef_quat_xyzw", []) => StateItem::EefQuatXyzw,
                ("eef_quat_wxyz", []) => StateItem::EefQuatWxyz,
                ("gripper", []) => StateItem::Gripper(None),
                ("gripper", [n]) => StateItem::Gripper(Some(count(n, item)?)),
                ("joints", []) => StateItem::Joints(None),
                ("joints", [n]) => StateItem::Joints(Some(count(n, item)?)),
                ("extra", [name]) if !name.is_empty() => StateItem::Extra(name.to_string(), None),
                ("extra", [name, n]) if !name.is_empty() => {
                    StateItem::Extra(name.to_string(), Some(count(n, item)?))
                }
                _ => {
                    return Err(format!(
                        "unknown item {item:?}; items are eef_pos, eef_axis_angle, \
                         eef_quat_xyzw, eef_quat_wxyz, gripper[:N], joints[:N], extra:NAME[:N]"
                    ));
                }
            };
            items.push(parsed);
        }
        Ok(Self { items, text: text.trim().to_string() })
    }

    /// Total length, when every item's length is fixed.
    pub fn fixed_len(&self) -> Option<usize> {
        self.items.iter().map(StateItem::count).sum()
    }

    /// The state vector for `state`. Fails (naming the field) when the layout needs something
    /// the observation lacks, a vector has the wrong length, or a value is not finite.
    pub fn encode(&self, state: &RobotState) -> Result<Vec<f32>, BackendError> {
        let invalid = |field: String, reason: String| BackendError::InvalidInput { field, reason };
        let mut out = Vec::with_capacity(self.fixed_len().unwrap_or(16));
        for item in &self.items {
            match item {
                StateItem::EefPos
                | StateItem::EefAxisAngle
                | StateItem::EefQuatXyzw
                | StateItem::EefQuatWxyz => {
                    let Some(eef) = &state.eef else {
                        return Err(invalid(
                            "state.eef".into(),
                            format!(
                                "missing: the model's state layout ({:?}) needs the \
                                 end-effector pose",
                                self.text
                            ),
                        ));
                    };
                    let field = || format!("state.eef.{}", eef.orientation.field());
                    match item {
                        StateItem::EefPos => {
                            let p = eef.point().map_err(|e| {
                                invalid("state.eef.position".into(), e.reason.clone())
                            })?;
                            out.extend(p.coords.iter().map(|v| *v as f32));
                        }
                        StateItem::EefAxisAngle => {
                            let q = quaternion_xyzw(&eef.orientation)
                                .map_err(|reason| invalid(field(), reason))?;
                            out.extend(axis_angle(q).iter().map(|v| *v as f32));
                        }
                        _ => {
                            let q = quaternion_xyzw(&eef.orientation)
                                .map_err(|reason| invalid(field(), reason))?;
                            if *item == StateItem::EefQuatXyzw {
                                out.extend(q.iter().map(|v| *v as f32));
                            } else {
                                out.extend([q[3], q[0], q[1], q[2]].iter().map(|v| *v as f32));
                            }
                        }
                    }
                }
                StateItem::Gripper(n) => push(&mut out, "state.gripper", &state.gripper, *n)?,
                StateItem::Joints(n) => {
                    push(&mut out, "state.joint_positions", &state.joint_positions, *n)?
                }
                StateItem::Extra(name, n) => {
                    let field = format!("state.extra[{name:?}]");
                    let Some(v) = state.extra.get(name) else {
                        return Err(invalid(
                            field,
                            format!("missing: the model's state layout ({:?}) needs it", self.text),
                        ));
                    };
                    push(&mut out, &field, v, *n)?;
                }
            }
        }
        Ok(out)
    }
}

fn push(out: &mut Vec<f32>, field: &str, v: &[f32], n: Option<usize>) -> Result<(), BackendError> {
    if let Some(n) = n
        && v.len() != n
    {
        return Err(BackendError::InvalidInput {
            field: field.into(),
            reason: format!("has {} values, the model's state layout needs {n}", v.len()),
        });
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(BackendError::InvalidInput {
            field: format!("{field}[{i}]"),
            reason: format!("must be finite, got {}", v[i]),
        });
    }
    out.extend_from_slice(v);
    Ok(())
}

/// robosuite's `quat2axisangle`: the rotation vector of a unit quaternion `[x, y, z, w]`,
/// angle in `[0, π]` (exact at π, where a rotation matrix's skew part vanishes).
fn axis_angle(q: [f64; 4]) -> [f64; 3] {
    let s = if q[3] < 0.0 { -1.0 } else { 1.0 };
    let w = (s * q[3]).clamp(-1.0, 1.0);
    let den = (1.0 - w * w).sqrt();
    if den < 1e-12 {
        return [0.0; 3];
    }
    let k = s * 2.0 * w.acos() / den;
    [q[0] * k, q[1] * k, q[2] * k]
}

/// A unit quaternion `[x, y, z, w]`. A quaternion given as such is normalised and otherwise
/// passed through (its sign as sent, as in the training data); other encodings are converted
/// with `w >= 0`.
fn quaternion_xyzw(o: &Orientation) -> Result<[f64; 4], String> {
    let passthrough = |x: f64, y: f64, z: f64, w: f64| {
        let n = (x * x + y * y + z * z + w * w).sqrt();
        if n.is_finite() && n > 1e-6 { Some([x / n, y / n, z / n, w / n]) } else { None }
    };
    let given = match *o {
        Orientation::QuaternionXyzw([x, y, z, w]) | Orientation::QuaternionWxyz([w, x, y, z]) => {
            passthrough(x, y, z, w)
        }
        _ => None,
    };
    if let Some(q) = given {
        return Ok(q);
    }
    let r = o.to_rotation().map_err(|e| e.reason)?;
    let q = UnitQuaternion::from_rotation_matrix(&r);
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    Ok([s * q.i, s * q.j, s * q.k, s * q.w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use ata_backend_core::EefPose;

    fn state() -> RobotState {
        RobotState {
            eef: Some(EefPose {
                position: [0.1, 0.2, 0.3],
                orientation: Orientation::AxisAngle([0.0, 0.0, std::f64::consts::FRAC_PI_2]),
            }),
            gripper: vec![0.01, 0.02],
            joint_positions: vec![1.0; 7],
            extra: [("obj".to_string(), vec![5.0, 6.0])].into(),
        }
    }

    #[test]
    fn parses_and_sizes() {
        let l = StateLayout::parse("eef_pos, eef_axis_angle, gripper:2").unwrap();
        assert_eq!(l.fixed_len(), Some(8));
        assert_eq!(StateLayout::parse("eef_pos,joints").unwrap().fixed_len(), None);
        let e = StateLayout::parse("eef_pos,grip").unwrap_err();
        assert!(e.contains("\"grip\"") && e.contains("gripper[:N]"), "{e}");
        assert!(StateLayout::parse("gripper:0").unwrap_err().contains("positive integer"));
        assert_eq!(
            StateLayout::parse("extra:obj:2").unwrap().items,
            vec![StateItem::Extra("obj".into(), Some(2))]
        );
    }

    #[test]
    fn encodes_every_item() {
        let l = StateLayout::parse(
            "eef_pos,eef_axis_angle,eef_quat_xyzw,eef_quat_wxyz,gripper:2,joints,extra:obj",
        )
        .unwrap();
        let v = l.encode(&state()).unwrap();
        assert_eq!(v.len(), 3 + 3 + 4 + 4 + 2 + 7 + 2);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let expect = [0.1, 0.2, 0.3, 0.0, 0.0, std::f32::consts::FRAC_PI_2, 0.0, 0.0, h, h];
        for (a, b) in v.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{v:?}");
        }
        assert!((v[10] - h).abs() < 1e-6 && (v[13] - h).abs() < 1e-6);
        assert_eq!(&v[v.len() - 2..], &[5.0, 6.0]);
    }

    #[test]
    fn quaternions_pass_through_with_their_sign() {
        let mut s = state();
        let eef = s.eef.as_mut().unwrap();
        eef.orientation = Orientation::QuaternionXyzw([0.0, 0.0, -2.0, 0.0]);
        let l = StateLayout::parse("eef_quat_wxyz,eef_axis_angle").unwrap();
        let v = l.encode(&s).unwrap();
        assert_eq!(&v[..4], &[0.0, 0.0, 0.0, -1.0]);
        assert!((v[6].abs() - std::f32::consts::PI).abs() < 1e-6);
    }

    #[test]
    fn errors_name_the_field() {
        let l = StateLayout::parse("eef_pos,gripper:3").unwrap();
        let e = l.encode(&state()).unwrap_err();
        assert_eq!(
            e,
            BackendError::InvalidInput {
                field: "state.gripper".into(),
                reason: "has 2 values, the model's state layout needs 3".into()
            }
        );
        let e = l.encode(&RobotState::default()).unwrap_err();
        assert!(matches!(e, BackendError::InvalidInput { ref field, .. } if field == "state.eef"));
        let mut s = state();
        s.gripper[1] = f32::NAN;
        let e = StateLayout::parse("gripper").unwrap().encode(&s).unwrap_err();
        assert!(
            matches!(e, BackendError::InvalidInput { ref field, .. } if field == "state.gripper[1]")
        );
        let e = StateLayout::parse("extra:nope").unwrap().encode(&s).unwrap_err();
        assert!(e.to_string().contains("state.extra[\"nope\"]"), "{e}");
    }
}
