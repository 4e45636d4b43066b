//! Per-row inner loops, compiled for several x86-64 feature levels and picked at run time
//! (`multiversion`), so one portable binary still uses AVX2/AVX-512 where the CPU has them.

use multiversion::multiversion;

// Blending runs in 16-bit fixed point, 32 lanes per AVX-512 register: weights are Q15
// (`m · 32767`), and `bg + m · (o − bg)` is formed as `bg + (((o − bg) << 7) · w) >> 16`, which
// leaves the result in units of 1/64 before the final rounding. The deviation from exact
// float blending stays below 0.03 of a level, so results are the exactly rounded value except
// within 0.03 of a tie, and never more than 1 away. The fused attention row
// (`blend_channels_lerp_q14`) uses Q14 weights and 1/32 units: below 0.06 of a level.

/// Largest Q15 weight (`m = 1`).
const Q15_ONE: f32 = 32767.0;

/// Q15 weight (`0..=32767`) of `m` in `[0, 1]`, rounded to nearest without a float-to-int conversion (which
/// would keep the loop scalar): adding 1.5 · 2²³ puts the sum where f32 spacing is exactly 1, so
/// the rounded value sits in the low mantissa bits.
#[inline(always)]
fn q15(m: f32) -> u16 {
    const MAGIC: f32 = 12_582_912.0;
    ((m * Q15_ONE + MAGIC).to_bits() & 0xFFFF) as u16
}

/// `bg + w · (o − bg)` for one channel, `w` in Q15.
#[inline(always)]
fn blend_q15_channel(o: u8, w: u16, bg: i16) -> u8 {
    let x = (i16::from(o) - bg) << 7;
    let y = ((i32::from(x) * i32::from(w as i16)) >> 16) as i16;
    (bg + ((y + 32) >> 6)) as u8
}

/// Q15 weights of a mask row.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn to_q15(out: &mut [u16], mask: &[f32]) {
    for (o, &m) in out.iter_mut().zip(mask) {
        *o = q15(m);
    }
}

/// `out[3i..3i+3] = w[i]`: spreads per-pixel weights over the three channels.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn spread3(out: &mut [u16], weights: &[u16]) {
    for (o, &w) in out.chunks_exact_mut(3).zip(weights) {
        o[0] = w;
        o[1] = w;
        o[2] = w;
    }
}

/// `o' = bg + w · (o − bg)` per channel, Q15 weights already spread per channel.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn blend_channels(channels: &mut [u8], weights: &[u16], bg: &[i16]) {
    let n = channels.len().min(weights.len()).min(bg.len());
    let (channels, weights, bg) = (&mut channels[..n], &weights[..n], &bg[..n]);
    for i in 0..n {
        channels[i] = blend_q15_channel(channels[i], weights[i], bg[i]);
    }
}

/// Attention guidance's fused row: per channel, the weight `w = a + t · d` (Q14 `a`, `d2 = 2 ·
/// (next row − a)`, Q15 `t`, one high multiply) and the blend `bg + w · (o − bg)` (a second high
/// multiply, the result in units of 1/32). Deviates from exact float blending by < 0.06 of a
/// level, so it is the exactly rounded value except within 0.06 of a tie, never more than 1 off.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn blend_channels_lerp_q14(
    channels: &mut [u8],
    a: &[u16],
    d2: &[i16],
    t: i16,
    bg: &[i16],
) {
    let n = channels.len().min(a.len()).min(d2.len()).min(bg.len());
    let (channels, a, d2, bg) = (&mut channels[..n], &a[..n], &d2[..n], &bg[..n]);
    for i in 0..n {
        let w = a[i] as i16 + ((i32::from(d2[i]) * i32::from(t)) >> 16) as i16;
        let x = (i16::from(channels[i]) - bg[i]) << 7;
        let y = ((i32::from(x) * i32::from(w)) >> 16) as i16;
        channels[i] = (bg[i] + ((y + 16) >> 5)) as u8;
    }
}

/// One row of the horizontal bilinear pass: `out[c] = row[i0[c]] + t[c] · (row[i1[c]] −
/// row[i0[c]])`, indices clamped into the row so the gathers need no bounds checks.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn gather_lerp(out: &mut [f32], row: &[f32], i0: &[u32], i1: &[u32], t: &[f32]) {
    let Some(last) = row.len().checked_sub(1) else { return };
    let n = out.len().min(i0.len()).min(i1.len()).min(t.len());
    let (out, i0, i1, t) = (&mut out[..n], &i0[..n], &i1[..n], &t[..n]);
    for c in 0..n {
        let a = row[(i0[c] as usize).min(last)];
        let b = row[(i1[c] as usize).min(last)];
        out[c] = a + t[c] * (b - a);
    }
}

/// Q14 weights (`0..=16383`) of mask values in `[0, 1]`.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn to_q14(out: &mut [u16], mask: &[f32]) {
    const MAGIC: f32 = 12_582_912.0;
    for (o, &m) in out.iter_mut().zip(mask) {
        *o = ((m * 16383.0 + MAGIC).to_bits() & 0xFFFF) as u16;
    }
}

/// `out = 2 · (next − cur)` for Q14 rows (fits in i16).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn double_diff(out: &mut [i16], next: &[u16], cur: &[u16]) {
    for ((o, &n), &c) in out.iter_mut().zip(next).zip(cur) {
        *o = 2 * (n as i16 - c as i16);
    }
}

/// `out = a + t · (b − a)`.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn lerp_row(out: &mut [f32], a: &[f32], b: &[f32], t: f32) {
    let n = out.len().min(a.len()).min(b.len());
    let (out, a, b) = (&mut out[..n], &a[..n], &b[..n]);
    for i in 0..n {
        out[i] = a[i] + t * (b[i] - a[i]);
    }
}

/// `1/√x` to 5e-6 relative error (so cone masks stay within 1e-5) from the classic bit-level
/// estimate and two Newton steps: no division or square root, so it vectorises at full width.
#[inline(always)]
fn inv_sqrt(x: f32) -> f32 {
    let mut y = f32::from_bits(0x5f37_59df - (x.to_bits() >> 1));
    let half = 0.5 * x;
    y *= 1.5 - half * y * y;
    y *= 1.5 - half * y * y;
    y
}

/// One row of the soft cone: `dxs[c]` is column `c` minus the base column, `dy` this row minus
/// the base row, `(du, dv)` the unit direction. Offsets within `base_radius_sq` get 1.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn cone_row(
    out: &mut [f32],
    dxs: &[f32],
    dy: f32,
    (du, dv): (f32, f32),
    half_cos: f32,
    inv_span: f32,
    base_radius_sq: f32,
) {
    let n = out.len().min(dxs.len());
    let (out, dxs) = (&mut out[..n], &dxs[..n]);
    let (dy2, dy_dv) = (dy * dy, dy * dv);
    for i in 0..n {
        let dx = dxs[i];
        let n2 = dx * dx + dy2;
        let psi = (dx * du + dy_dv) * inv_sqrt(n2);
        let soft = ((psi - half_cos) * inv_span).clamp(0.0, 1.0);
        out[i] = if n2 > base_radius_sq { soft } else { 1.0 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
                    assert!(
                        (got - exact).abs() <= 0.5 + 0.03,
                        "o={o} bg={bg} m={m}: {got} vs {exact}"
                    );
                }
            }
        }
        assert_eq!(blend_q15_channel(200, q15(1.0), 128), 200);
    }

    /// The fused Q14 row: the interpolated weight and the blend together stay within 0.06 of a
    /// level of exact float arithmetic.
    #[test]
    fn fused_q14_lerp_blend_is_nearly_exact() {
        let (ma, mb) = (0.137f32, 0.912f32);
        let q14 = |m: f32| (m * 16383.0).round() as u16;
        let (a, b) = (q14(ma), q14(mb));
        let d2 = 2 * (b as i16 - a as i16);
        for k in 0..=64 {
            let t = k as f32 / 64.0;
            let t15 = (t * 32768.0).min(32767.0) as i16;
            for bg in [0i16, 128, 255] {
                let mut px: Vec<u8> = (0..=255).collect();
                let n = px.len();
                blend_channels_lerp_q14(&mut px, &vec![a; n], &vec![d2; n], t15, &vec![bg; n]);
                for (o, &got) in px.iter().enumerate() {
                    let m = f64::from(ma) + f64::from(t) * f64::from(mb - ma);
                    let exact = f64::from(bg) + m * (o as f64 - f64::from(bg));
                    assert!((f64::from(got) - exact).abs() <= 0.5 + 0.06, "o={o} t={t} bg={bg}");
                }
            }
        }
        assert_eq!(blend_q15_channel(3, q15(0.0), 128), 128);
    }
}
