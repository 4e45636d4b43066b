//! Per-row inner loops, compiled for several x86-64 feature levels and picked at run time
//! (`multiversion`), so one portable binary still uses AVX2/AVX-512 where the CPU has them.

use multiversion::multiversion;

/// Rounds `v` in `[-0.5, 255.5)` to the nearest integer (ties to even, like `numpy.rint`)
/// without a float-to-int conversion, which keeps loops vectorised: adding 1.5 · 2²³ puts the
/// sum where f32 spacing is exactly 1, leaving the rounded value in the low mantissa bits. Callers blend with weights in `[0, 1]`, so `v` is a
/// convex combination of two bytes and always in range.
#[inline(always)]
fn round_to_u8(v: f32) -> u8 {
    const MAGIC: f32 = 12_582_912.0;
    ((v + MAGIC).to_bits() & 0xFF) as u8
}

/// `out[3i..3i+3] = m[i]`: spreads a mask row over the three channels.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn spread3(out: &mut [f32], mask: &[f32]) {
    for (o, &m) in out.chunks_exact_mut(3).zip(mask) {
        o[0] = m;
        o[1] = m;
        o[2] = m;
    }
}

/// `o' = bg + m · (o − bg)` per channel, with the weight `m` already spread per channel.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn blend_channels(channels: &mut [u8], weights: &[f32], bg: &[f32]) {
    let n = channels.len().min(weights.len()).min(bg.len());
    let (channels, weights, bg) = (&mut channels[..n], &weights[..n], &bg[..n]);
    for i in 0..n {
        channels[i] = round_to_u8(weights[i].mul_add(f32::from(channels[i]) - bg[i], bg[i]));
    }
}

/// [`blend_channels`] with the weights interpolated on the fly: `m = a + t · d` (`d = b − a`).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn blend_channels_lerp(channels: &mut [u8], a: &[f32], d: &[f32], t: f32, bg: &[f32]) {
    let n = channels.len().min(a.len()).min(d.len()).min(bg.len());
    let (channels, a, d, bg) = (&mut channels[..n], &a[..n], &d[..n], &bg[..n]);
    for i in 0..n {
        let m = t.mul_add(d[i], a[i]);
        channels[i] = round_to_u8(m.mul_add(f32::from(channels[i]) - bg[i], bg[i]));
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

/// `out = a − b`.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma", "x86_64+avx2+fma"))]
pub(crate) fn sub_rows(out: &mut [f32], a: &[f32], b: &[f32]) {
    for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
        *o = x - y;
    }
}

/// `1/√x` to ~1e-7 relative error from the classic bit-level estimate and three Newton steps:
/// no division or square root, so it vectorises at full width.
#[inline(always)]
fn inv_sqrt(x: f32) -> f32 {
    let mut y = f32::from_bits(0x5f37_59df - (x.to_bits() >> 1));
    let half = 0.5 * x;
    y *= 1.5 - half * y * y;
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
            assert!(rel < 1e-6, "{x}: {rel}");
        }
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(round_to_u8(0.49), 0);
        assert_eq!(round_to_u8(0.5), 0);
        assert_eq!(round_to_u8(1.5), 2);
        assert_eq!(round_to_u8(254.6), 255);
        assert_eq!(round_to_u8(255.4), 255);
        assert_eq!(round_to_u8(-0.4), 0);
    }
}
