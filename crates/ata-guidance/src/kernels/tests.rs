//! Unit tests of the kernels: the fixed-point blends against the exact ones, every cone kernel this
//! CPU runs against the portable one, the unpack slot order, and the approximations (exp, sigmoid,
//! inverse square root).

use super::*;

/// The fused paths' `mulhrs` blend with Q15 weights `round(m · 2¹⁵)` (at most 32767):
/// within 0.01 of a level of the exact blend, and the identity at `m = 1`.
#[test]
fn mulhrs_blend_is_nearly_exact() {
    for o in 0..=255u8 {
        for bg in [0i16, 1, 77, 128, 200, 255] {
            for k in 0..=400 {
                let m = f64::from(k) / 400.0;
                let w = (m * 32768.0).round().min(32767.0) as i16;
                let exact = f64::from(bg) + m * (f64::from(o) - f64::from(bg));
                let got = f64::from(blend_hrs(o, w, bg));
                assert!((got - exact).abs() <= 0.5 + 0.01, "o={o} bg={bg} m={m}: {got}");
            }
            assert_eq!(blend_hrs(o, 32767, bg), o);
        }
    }
}

/// Every cone kernel this CPU runs and the portable one agree within one level, over odd
/// lengths (partial blocks, several AVX2 runs), wide and narrow cones.
#[test]
fn cone_kernels_agree() {
    let mut s = 5u64;
    let mut next = || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    for case in 0..60 {
        let n = 1 + (next() * if case % 4 == 0 { 700.0 } else { 150.0 }) as usize;
        let angle = next() * std::f64::consts::TAU;
        let half_cos = [0.95, 0.7, 0.26, 0.0, -0.5, -1.0][case % 6];
        let p = ConeWeights::new(angle.cos() as f32, angle.sin() as f32, half_cos);
        let x0 = (next() * 2.0 - 1.0) * 100.0;
        let dxs: Vec<f32> = (0..n).map(|c| (c as f64 - x0 + 0.37) as f32).collect();
        let dy = ((next() * 2.0 - 1.0) * 80.0) as f32;
        let src: Vec<u8> = (0..3 * n).map(|_| (next() * 256.0) as u8).collect();
        let bg = background_96([128, 3, 250]);
        let mut b = vec![0u8; 3 * n];
        cone_blend_portable(&mut b, &src, &dxs, dy, &p, &bg);
        for path in KernelPath::supported() {
            let mut a = vec![0u8; 3 * n];
            cone_blend(path, &mut a, &src, &dxs, dy, &p, &bg);
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                assert!(x.abs_diff(*y) <= 1, "{path}: case {case} n {n} channel {i}: {x} vs {y}");
            }
        }
    }
}

#[test]
fn unpack_order_is_a_permutation() {
    for order in [SlotOrder::Natural, SlotOrder::Unpack32, SlotOrder::Unpack64] {
        for n in [1, 31, 32, 33, 63, 64, 65, 96, 192, 672, 700] {
            let mut seen: Vec<usize> = (0..n).map(|j| order.channel(j, n)).collect();
            seen.sort_unstable();
            assert_eq!(seen, (0..n).collect::<Vec<_>>(), "{order:?} {n}");
        }
    }
    assert_eq!(SlotOrder::Unpack64.channel(8, 64), 16);
    assert_eq!(SlotOrder::Unpack64.channel(32, 64), 8);
    assert_eq!(SlotOrder::Unpack32.channel(8, 32), 16);
    assert_eq!(SlotOrder::Unpack32.channel(16, 32), 8);
}

#[test]
fn exp_and_sigmoid_are_accurate() {
    // The clamp range [−87, 88]; outside it the result saturates on purpose.
    for i in -1740..=1760 {
        let x = i as f32 * 0.05;
        let rel = (f64::from(exp_f32(x)) / f64::from(x).exp() - 1.0).abs();
        assert!(rel < 5e-7, "exp({x}): {rel}");
    }
    let z: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.25).collect();
    for path in KernelPath::supported() {
        let mut s = vec![0.0; z.len()];
        sigmoid(path, &mut s, &z);
        for (&x, &y) in z.iter().zip(&s) {
            let exact = 1.0 / (1.0 + (-f64::from(x)).exp());
            let ok = (f64::from(y) - exact).abs() < 1e-7 && (0.0..=1.0).contains(&y);
            assert!(ok, "{path}: {x}: {y}");
        }
    }
}

#[test]
fn inv_sqrt_is_accurate() {
    for x in [1e-10f32, 1e-6, 0.25, 1.0, 2.0, 3.7, 1e3, 1e6, 5e7] {
        let rel = (inv_sqrt(x) * x.sqrt() - 1.0).abs();
        assert!(rel < 5e-6, "{x}: {rel}");
    }
}

/// Exhaustive over bytes and a fine grid of weights: within 1 of the exactly rounded
/// blend, and exact whenever the true value is not within 0.03 of a tie.
#[test]
fn fixed_point_blend_is_nearly_exact() {
    for o in 0..=255u8 {
        for bg in [0i16, 1, 77, 128, 200, 255] {
            for k in 0..=400 {
                let m = k as f32 / 400.0;
                let exact = f64::from(bg) + f64::from(m) * (f64::from(o) - f64::from(bg));
                let got = f64::from(blend_q15_channel(o, q15(m), bg));
                assert!((got - exact).abs() <= 0.5 + 0.03, "o={o} bg={bg} m={m}: {got} vs {exact}");
            }
        }
    }
    assert_eq!(blend_q15_channel(200, q15(1.0), 128), 200);
}
