//! The fused action path against an exact f64 evaluation of the paper's formula, over many
//! cone geometries (base inside and outside the frame, every direction, α on both sides of
//! 180°, narrow cones that need the Newton step) and frame widths that are not multiples of the
//! SIMD block.

use super::*;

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
        let w = 1 + (rng.next() * 90.0) as u32;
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
