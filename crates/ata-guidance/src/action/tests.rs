//! Unit tests of the action cone: projection, the mask, `NotApplicable` cases and parameter
//! checks; and the fused action path against an exact f64 evaluation of the paper's formula, over
//! many cone geometries (base inside and outside the frame, every direction, α on both sides of
//! 180°, narrow cones that need the Newton step) and frame widths that are not multiples of the
//! SIMD block.

use super::*;
use crate::{CameraPose, ImageTransform, Intrinsics, Orientation};
use proptest::prelude::*;

/// A camera 1 m above the origin looking straight down (OpenCV axes: x right, y down in the
/// image means world +x right, world −y down... here world→camera flips y and z).
fn overhead(transform: ImageTransform) -> PinholeCamera {
    #[rustfmt::skip]
    let m = [
        1.0, 0.0, 0.0, 0.0,
        0.0, -1.0, 0.0, 0.0,
        0.0, 0.0, -1.0, 1.0,
        0.0, 0.0, 0.0, 1.0,
    ];
    PinholeCamera {
        intrinsics: Intrinsics::new(100.0, 100.0, 32.0, 24.0).unwrap(),
        pose: CameraPose::from_row_major(&m).unwrap(),
        transform,
    }
}

fn pose_pointing(axis_angle: [f64; 3]) -> EefPose {
    EefPose { position: [0.0, 0.0, 0.5], orientation: Orientation::AxisAngle(axis_angle) }
}

/// Tool +z rotated to world +x: rotate +90° about y.
fn pointing_plus_x() -> EefPose {
    pose_pointing([0.0, std::f64::consts::FRAC_PI_2, 0.0])
}

#[test]
fn cone_points_along_projected_axis() {
    let cam = overhead(ImageTransform::None);
    let cone = ActionCone::along_z(0.1).unwrap();
    let proj = project_cone(&pointing_plus_x(), &cone, &cam, 64, 48).unwrap().unwrap();
    assert!((proj.base.0 - 32.0).abs() < 1e-9 && (proj.base.1 - 24.0).abs() < 1e-9);
    assert!(proj.direction.0 > 19.0 && proj.direction.1.abs() < 1e-9);
    let m = action_mask(&pointing_plus_x(), &cone, &cam, 64, 48).unwrap();
    let m = m.mask().unwrap();
    assert_eq!(m.at(24, 32), 1.0, "base pixel");
    assert!((m.at(24, 60) - 1.0).abs() < 1e-6, "straight ahead");
    assert_eq!(m.at(24, 5), 0.0, "behind");
}

#[test]
fn fused_guide_is_within_one_level_of_mask_then_blend() {
    let cam = overhead(ImageTransform::Rot180);
    let cone = ActionCone::along_z(0.1).unwrap();
    let data: Vec<u8> = (0..64 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect();
    let mut fused = RgbFrame::new(64, 48, data.clone()).unwrap();
    assert_eq!(
        action_guide(&pointing_plus_x(), &cone, &cam, &mut fused, [128; 3]).unwrap(),
        GuideOutcome::Applied
    );
    let mut separate = RgbFrame::new(64, 48, data).unwrap();
    let mask = action_mask(&pointing_plus_x(), &cone, &cam, 64, 48).unwrap();
    crate::blend(&mut separate, mask.mask().unwrap(), [128; 3]).unwrap();
    let worst = fused.as_bytes().iter().zip(separate.as_bytes()).map(|(a, b)| a.abs_diff(*b)).max();
    assert!(worst <= Some(1), "{worst:?}");
}

#[test]
fn rot180_mirrors_the_cone() {
    let cone = ActionCone::along_z(0.1).unwrap();
    let plain = action_mask(&pointing_plus_x(), &cone, &overhead(ImageTransform::None), 64, 48)
        .unwrap()
        .into_mask_or_ones(64, 48);
    let rotated = action_mask(&pointing_plus_x(), &cone, &overhead(ImageTransform::Rot180), 64, 48)
        .unwrap()
        .into_mask_or_ones(64, 48);
    for r in 0..48 {
        for c in 0..64 {
            let d = (plain.at(r, c) - rotated.at(47 - r, 63 - c)).abs();
            assert!(d < 1e-5, "({r},{c}): {d}");
        }
    }
}

#[test]
fn not_applicable_cases() {
    let cone = ActionCone::along_z(0.1).unwrap();
    let cam = overhead(ImageTransform::None);
    let behind =
        EefPose { position: [0.0, 0.0, 2.0], orientation: Orientation::AxisAngle([0.0; 3]) };
    let out = action_mask(&behind, &cone, &cam, 64, 48).unwrap();
    assert!(matches!(
        out,
        MaskOutcome::NotApplicable(NotApplicable::BehindCamera { point: "base", .. })
    ));
    // Tool +z points straight up at the camera: projects to a single pixel.
    let along_ray = pose_pointing([0.0; 3]);
    let out = action_mask(&along_ray, &cone, &cam, 64, 48).unwrap();
    assert!(matches!(out, MaskOutcome::NotApplicable(NotApplicable::DegenerateDirection { .. })));
    let long = ActionCone::along_z(1.0).unwrap();
    let out = action_mask(&along_ray, &long, &cam, 64, 48).unwrap();
    assert!(matches!(
        out,
        MaskOutcome::NotApplicable(NotApplicable::BehindCamera { point: "tip", .. })
    ));
}

#[test]
fn cone_parameters_are_validated() {
    assert_eq!(ActionCone::new([0.0; 3], 0.1, 150.0).unwrap_err().field, "tool_axis");
    assert_eq!(ActionCone::new([0.0, 0.0, 1.0], 0.0, 150.0).unwrap_err().field, "z_depth");
    assert_eq!(ActionCone::new([0.0, 0.0, 1.0], 0.1, 0.0).unwrap_err().field, "alpha_deg");
    assert_eq!(ActionCone::new([0.0, 0.0, 1.0], 0.1, 400.0).unwrap_err().field, "alpha_deg");
    let bad =
        EefPose { position: [f64::NAN, 0.0, 0.0], orientation: Orientation::AxisAngle([0.0; 3]) };
    let cam = overhead(ImageTransform::None);
    let e = action_mask(&bad, &ActionCone::along_z(0.1).unwrap(), &cam, 8, 8).unwrap_err();
    assert_eq!(e.field, "eef.position");
}

proptest! {
    #[test]
    fn cone_is_symmetric_about_direction(octant in 0u32..8, alpha in 10.0f64..360.0) {
        // Directions at multiples of 45° mirror integer pixel offsets onto integer offsets.
        let angle = f64::from(octant) * std::f64::consts::FRAC_PI_4;
        let direction = (angle.cos() * 20.0, angle.sin() * 20.0);
        let p = ConeProjection { base: (32.0, 24.0), direction };
        let m = cone_mask(KernelPath::current(), &p, alpha, 64, 48);
        let (ux, uy) = (angle.cos(), angle.sin());
        for r in 0..48i32 {
            for c in 0..64i32 {
                let (dx, dy) = (f64::from(c - 32), f64::from(r - 24));
                let dot = dx * ux + dy * uy;
                let (mx, my) = ((2.0 * dot * ux - dx).round() as i32 + 32, (2.0 * dot * uy - dy).round() as i32 + 24);
                if (0..64).contains(&mx) && (0..48).contains(&my) {
                    let (a, b) = (m.at(r as u32, c as u32), m.at(my as u32, mx as u32));
                    prop_assert!((a - b).abs() < 1e-5, "({r},{c}) {a} vs ({my},{mx}) {b}");
                }
            }
        }
        prop_assert!(m.values().iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn wider_alpha_never_shrinks_the_cone(a in 10.0f64..350.0, extra in 1.0f64..10.0) {
        let cam = overhead(ImageTransform::None);
        let narrow = action_mask(&pointing_plus_x(), &ActionCone::new([0.0, 0.0, 1.0], 0.1, a).unwrap(), &cam, 32, 24).unwrap().into_mask_or_ones(32, 24);
        let wide = action_mask(&pointing_plus_x(), &ActionCone::new([0.0, 0.0, 1.0], 0.1, (a + extra).min(360.0)).unwrap(), &cam, 32, 24).unwrap().into_mask_or_ones(32, 24);
        for (n, w) in narrow.values().iter().zip(wide.values()) {
            prop_assert!(w + 1e-6 >= *n);
        }
    }
}

/// `bg + M · (o − bg)` in f64, with `M` from the definition.
fn exact_guided(
    p: &ConeProjection,
    alpha_deg: f64,
    w: u32,
    h: u32,
    src: &[u8],
    bg: [u8; 3],
) -> Vec<f64> {
    let half_cos = (alpha_deg.to_radians() / 2.0).cos();
    let dn = p.direction.0.hypot(p.direction.1);
    let mut out = Vec::with_capacity(src.len());
    for r in 0..h {
        for c in 0..w {
            let (dx, dy) = (f64::from(c) - p.base.0, f64::from(r) - p.base.1);
            let n = dx.hypot(dy);
            let m = if n * n <= f64::from(BASE_RADIUS_SQ) {
                1.0
            } else {
                let psi = (dx * p.direction.0 + dy * p.direction.1) / (n * dn);
                ((psi - half_cos) / (1.0 - half_cos)).max(0.0)
            };
            for k in 0..3 {
                let o = f64::from(src[((r * w + c) * 3) as usize + k]);
                out.push(f64::from(bg[k]) + m * (o - f64::from(bg[k])));
            }
        }
    }
    out
}

fn guided(
    path: KernelPath,
    p: &ConeProjection,
    alpha_deg: f64,
    frame: &RgbFrame,
    bg: [u8; 3],
) -> Vec<u8> {
    let rows = ConeRows::new(path, p, alpha_deg, frame.width(), frame.height(), bg);
    let mut out = vec![0u8; frame.as_bytes().len()];
    rows.guide_rows(0, frame.as_bytes(), &mut out);
    // Row by row (as the in-place path runs) gives the same bytes.
    let n3 = frame.width() as usize * 3;
    let mut by_row = vec![0u8; out.len()];
    for (r, (d, s)) in
        by_row.chunks_exact_mut(n3).zip(frame.as_bytes().chunks_exact(n3)).enumerate()
    {
        rows.guide_rows(r, s, d);
    }
    assert!(by_row == out, "{path}: row by row differs from the whole frame");
    out
}

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[test]
fn fused_cone_is_the_rounded_exact_blend() {
    let mut rng = Lcg(3);
    let alphas =
        [10.0, 30.0, 60.0, 90.0, 120.0, 150.0, 179.0, 180.0, 181.0, 200.0, 270.0, 359.0, 360.0];
    let mut filled_somewhere = false;
    let mut worst = 0f64;
    for case in 0..400 {
        // Every tenth frame wider than the AVX2 kernel's 256-pixel run, so rows take several.
        let w = 1 + (rng.next() * if case % 10 == 3 { 700.0 } else { 90.0 }) as u32;
        let h = 1 + (rng.next() * 40.0) as u32;
        let alpha = alphas[case % alphas.len()];
        // Mostly inside, sometimes well outside the frame; integer bases hit the base pixel.
        let mut base = (rng.next() * 1.6 - 0.3) * f64::from(w);
        let mut base_row = (rng.next() * 1.6 - 0.3) * f64::from(h);
        if case % 5 == 0 {
            (base, base_row) = (base.round(), base_row.round());
        }
        let angle = if case % 7 == 0 {
            f64::from((case / 7) as u32 % 8) * std::f64::consts::FRAC_PI_4
        } else {
            rng.next() * std::f64::consts::TAU
        };
        let len = 0.5 + rng.next() * 50.0;
        let p = ConeProjection {
            base: (base, base_row),
            direction: (len * angle.cos(), len * angle.sin()),
        };
        let bg = [(rng.next() * 256.0) as u8, 128, (rng.next() * 256.0) as u8];
        let data: Vec<u8> = (0..w * h * 3).map(|_| (rng.next() * 256.0) as u8).collect();
        let frame = RgbFrame::new(w, h, data).unwrap();
        let exact = exact_guided(&p, alpha, w, h, frame.as_bytes(), bg);
        for path in KernelPath::supported() {
            let got = guided(path, &p, alpha, &frame, bg);
            for (i, (&g, &e)) in got.iter().zip(&exact).enumerate() {
                let err = (f64::from(g) - e).abs();
                worst = worst.max((err - 0.5).max(0.0));
                assert!(
                    err <= 0.5 + 0.03,
                    "{path}: case {case} {w}x{h} alpha {alpha} {p:?} channel {i}: {g} vs exact {e}"
                );
            }
        }
        let spans = ConeSpans::new(&p, alpha, w);
        let mut rows = vec![(0, 0); h as usize];
        spans.rows(KernelPath::Baseline, &mut rows);
        filled_somewhere |=
            rows.iter().any(|&(a, b)| if spans.inner_is_cone { a > 0 || b < w } else { a < b });
    }
    assert!(filled_somewhere, "the spans never skipped a column: the test would not cover them");
    eprintln!(
        "paths {:?}: worst excess over a rounding 0.5: {worst:.4}",
        KernelPath::supported().collect::<Vec<_>>()
    );
}

#[test]
fn in_place_and_into_agree_and_not_applicable_copies() {
    let cam = PinholeCamera {
        intrinsics: crate::Intrinsics::new(100.0, 100.0, 40.0, 30.0).unwrap(),
        pose: crate::CameraPose::look_at([1.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
            .unwrap(),
        transform: crate::ImageTransform::Rot180,
    };
    let pose = EefPose {
        position: [0.1, 0.05, 0.1],
        orientation: crate::Orientation::QuaternionXyzw([1.0, 0.0, 0.0, 0.0]),
    };
    let cone = ActionCone::along_z(0.15).unwrap();
    let data: Vec<u8> = (0..80 * 60 * 3).map(|i| (i * 13 % 251) as u8).collect();
    let src = RgbFrame::new(80, 60, data.clone()).unwrap();
    let mut in_place = src.clone();
    assert_eq!(
        action_guide(&pose, &cone, &cam, &mut in_place, [128; 3]).unwrap(),
        GuideOutcome::Applied
    );
    let mut out = vec![7u8; 3];
    assert_eq!(
        action_guide_into(&pose, &cone, &cam, &src, [128; 3], &mut out).unwrap(),
        GuideOutcome::Applied
    );
    assert_eq!(in_place.as_bytes(), &out[..]);
    assert_eq!(src.as_bytes(), &data[..], "the source frame is untouched");
    assert_ne!(in_place.as_bytes(), &data[..]);
    let behind = EefPose { position: [3.0, 0.0, 1.0], orientation: pose.orientation };
    let outcome = action_guide_into(&behind, &cone, &cam, &src, [128; 3], &mut out).unwrap();
    assert!(matches!(outcome, GuideOutcome::NotApplicable(_)));
    assert_eq!(&out[..], &data[..]);
}
