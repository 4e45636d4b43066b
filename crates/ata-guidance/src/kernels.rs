//! Per-row inner loops, compiled for each [`KernelPath`] (AVX-512, AVX2, baseline) and called
//! through the path the caller holds, so one portable binary uses AVX2/AVX-512 where the CPU has
//! them and the tests run every path the CPU can execute.

use multiversion::multiversion;

use crate::KernelPath;

/// Defines `pub(crate) fn $name(path: KernelPath, args)`: portable code compiled once per path
/// (the AVX-512 and AVX2 builds as `multiversion` clones, so calling them needs no `unsafe`),
/// which the compiler vectorises for each. The caller only passes paths the CPU supports.
macro_rules! per_path {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        pub(crate) fn $name(path: KernelPath, $($arg: $ty),*) {
            #[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma"))]
            fn avx512($($arg: $ty),*) $body
            #[multiversion(targets("x86_64+avx2+fma"))]
            fn avx2($($arg: $ty),*) $body
            fn baseline($($arg: $ty),*) $body
            match path {
                KernelPath::Avx512 => avx512($($arg),*),
                KernelPath::Avx2 => avx2($($arg),*),
                KernelPath::Baseline => baseline($($arg),*),
            }
        }
    };
}

/// Defines `pub(crate) fn $name(path: KernelPath, args) -> $ret` for kernels with explicit
/// SIMD: `avx512` and `avx2` are the expressions run in those clones, `baseline` the portable
/// one (also each clone's fallback, never reached when the caller holds a supported path).
macro_rules! explicit_simd {
    (
        $(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) -> $ret:ty {
            avx512: $avx512:expr, avx2: $avx2:expr, baseline: $baseline:expr $(,)?
        }
    ) => {
        $(#[$doc])*
        #[allow(clippy::too_many_arguments)]
        pub(crate) fn $name(path: KernelPath, $($arg: $ty),*) -> $ret {
            #[multiversion(targets("x86_64+avx512f+avx512bw+avx512vl+avx2+fma"))]
            fn avx512($($arg: $ty),*) -> $ret {
                multiversion::target::match_target! {
                    "x86_64+avx512f+avx512bw" => $avx512,
                    _ => $baseline,
                }
            }
            #[multiversion(targets("x86_64+avx2+fma"))]
            fn avx2($($arg: $ty),*) -> $ret {
                multiversion::target::match_target! {
                    "x86_64+avx2+fma" => $avx2,
                    _ => $baseline,
                }
            }
            match path {
                KernelPath::Avx512 => avx512($($arg),*),
                KernelPath::Avx2 => avx2($($arg),*),
                KernelPath::Baseline => $baseline,
            }
        }
    };
}

// Blending runs in 16-bit fixed point, 32 lanes per AVX-512 register: weights are Q15
// (`m · 32767`), and `bg + m · (o − bg)` is formed as `bg + (((o − bg) << 7) · w) >> 16`, which
// leaves the result in units of 1/64 before the final rounding. The deviation from exact
// float blending stays below 0.03 of a level, so results are the exactly rounded value except
// within 0.03 of a tie, and never more than 1 away. The fused guidance rows (`cone_blend`,
// `lerp_blend`) use `mulhrs` (`vpmulhrsw`) on Q15 weights instead: one rounding multiply.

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

per_path! {
    /// Q15 weights of a mask row.
    fn to_q15(out: &mut [u16], mask: &[f32]) {
        for (o, &m) in out.iter_mut().zip(mask) {
            *o = q15(m);
        }
    }
}

per_path! {
    /// `out[3i..3i+3] = w[i]`: spreads per-pixel weights over the three channels.
    fn spread3(out: &mut [u16], weights: &[u16]) {
        for (o, &w) in out.chunks_exact_mut(3).zip(weights) {
            o[0] = w;
            o[1] = w;
            o[2] = w;
        }
    }
}

per_path! {
    /// `o' = bg + w · (o − bg)` per channel, Q15 weights already spread per channel.
    fn blend_channels(channels: &mut [u8], weights: &[u16], bg: &[i16]) {
        let n = channels.len().min(weights.len()).min(bg.len());
        let (channels, weights, bg) = (&mut channels[..n], &weights[..n], &bg[..n]);
        for i in 0..n {
            channels[i] = blend_q15_channel(channels[i], weights[i], bg[i]);
        }
    }
}

per_path! {
    /// One row of the horizontal bilinear pass: `out[c] = row[i0[c]] + t[c] · (row[i1[c]] −
    /// row[i0[c]])`, indices clamped into the row so the gathers need no bounds checks.
    fn gather_lerp(out: &mut [f32], row: &[f32], i0: &[u32], i1: &[u32], t: &[f32]) {
        let Some(last) = row.len().checked_sub(1) else { return };
        let n = out.len().min(i0.len()).min(i1.len()).min(t.len());
        let (out, i0, i1, t) = (&mut out[..n], &i0[..n], &i1[..n], &t[..n]);
        for c in 0..n {
            let a = row[(i0[c] as usize).min(last)];
            let b = row[(i1[c] as usize).min(last)];
            out[c] = a + t[c] * (b - a);
        }
    }
}

per_path! {
    /// `out = a + t · (b − a)`.
    fn lerp_row(out: &mut [f32], a: &[f32], b: &[f32], t: f32) {
        let n = out.len().min(a.len()).min(b.len());
        let (out, a, b) = (&mut out[..n], &a[..n], &b[..n]);
        for i in 0..n {
            out[i] = a[i] + t * (b[i] - a[i]);
        }
    }
}

/// `e^x` in f32 to about 2 ulp (Cephes' `expf`: `2^n · p(r)` with `r = x − n · ln 2` and a
/// degree-6 polynomial), branch-free so that loops over it vectorise; `x` is clamped to
/// `[−87, 88]` (the result then under- or overflows gracefully to ~0 or ~1.6e38).
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

per_path! {
    /// `out = 1 / (1 + e^−z)` per element.
    fn sigmoid(out: &mut [f32], z: &[f32]) {
        for (o, &x) in out.iter_mut().zip(z) {
            *o = 1.0 / (1.0 + exp_f32(-x));
        }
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

per_path! {
    /// One row of the soft cone: `dxs[c]` is column `c` minus the base column, `dy` this row minus
    /// the base row, `direction` the unit `(du, dv)`. Offsets within `base_radius_sq` get 1.
    fn cone_row(
        out: &mut [f32],
        dxs: &[f32],
        dy: f32,
        direction: (f32, f32),
        half_cos: f32,
        inv_span: f32,
        base_radius_sq: f32,
    ) {
        let (du, dv) = direction;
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
}

/// Pixels per block of the fused cone kernel (32 weights, 96 channels).
pub(crate) const PIXELS_PER_BLOCK: usize = 32;

/// `mulhrs`: `round(a · b / 2¹⁵)` (halves up), exactly as `vpmulhrsw`.
#[inline(always)]
fn mulhrs(a: i16, b: i16) -> i16 {
    ((i32::from(a) * i32::from(b) + 0x4000) >> 15) as i16
}

/// `bg + round((o − bg) · w / 2¹⁵)`, `w` Q15 in `0..=32767`: the fused paths' blend.
#[inline(always)]
fn blend_hrs(o: u8, w: i16, bg: i16) -> u8 {
    (bg + mulhrs(i16::from(o) - bg, w)) as u8
}

/// Runs `block` over the pixels of `dxs` (`dst` and `src` three channels each; all trimmed to
/// the shortest) one [`PIXELS_PER_BLOCK`] block at a time: `block` gets 96 channels and 32
/// offsets, the last, partial block through zero-padded copies.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
#[inline(always)]
pub(crate) fn pixel_blocks(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    block: impl FnMut(&mut [u8], &[u8], &[f32]),
) {
    pixel_runs::<PIXELS_PER_BLOCK>(dst, src, dxs, block);
}

/// As [`pixel_blocks`], `run` getting up to `RUN` pixels (a multiple of [`PIXELS_PER_BLOCK`])
/// at a time, always whole blocks: the last, partial block alone through zero-padded copies.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
#[inline(always)]
pub(crate) fn pixel_runs<const RUN: usize>(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    mut run: impl FnMut(&mut [u8], &[u8], &[f32]),
) {
    const { assert!(RUN > 0 && RUN.is_multiple_of(PIXELS_PER_BLOCK)) };
    let n = dxs.len().min(src.len() / 3).min(dst.len() / 3);
    let whole = n / PIXELS_PER_BLOCK * PIXELS_PER_BLOCK;
    let (src, dst, dxs) = (&src[..3 * n], &mut dst[..3 * n], &dxs[..n]);
    for ((d, s), dx) in dst[..3 * whole]
        .chunks_mut(3 * RUN)
        .zip(src[..3 * whole].chunks(3 * RUN))
        .zip(dxs[..whole].chunks(RUN))
    {
        run(d, s, dx);
    }
    let rest = n - whole;
    if rest > 0 {
        let (mut d, mut s) = ([0u8; 3 * PIXELS_PER_BLOCK], [0u8; 3 * PIXELS_PER_BLOCK]);
        let mut dx = [0f32; PIXELS_PER_BLOCK];
        s[..3 * rest].copy_from_slice(&src[3 * whole..]);
        dx[..rest].copy_from_slice(&dxs[whole..]);
        run(&mut d, &s, &dx);
        dst[3 * whole..].copy_from_slice(&d[..3 * rest]);
    }
}

/// The cone's per-pixel weight in Q15 as an affine map of `ψ`: `w = clamp(ψ · scale + offset,
/// 0, one)` rounded, with `scale = 2¹⁵ / (1 − cos(α/2))`, `offset = −cos(α/2) · scale`; `(du,
/// dv)` is the unit direction. The base pixel itself (`M = 1`) is left to the caller:
/// [`cone_blend`] may give it any weight.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConeWeights {
    pub(crate) du: f32,
    pub(crate) dv: f32,
    pub(crate) scale: f32,
    pub(crate) offset: f32,
    pub(crate) one: f32,
    /// Narrow cones, where `scale` magnifies the error of `ψ`: the AVX-512 kernel refines its
    /// 14-bit reciprocal square root by a Newton step and clamps before converting.
    pub(crate) narrow: bool,
}

impl ConeWeights {
    /// Weights for a cone with half-angle cosine `half_cos` along the unit `(du, dv)`.
    pub(crate) fn new(du: f32, dv: f32, half_cos: f64) -> Self {
        let scale = 32768.0 / (1.0 - half_cos);
        // Without the Newton step ψ is off by ≤ 2⁻¹⁴, i.e. ≤ scale · 2⁻¹⁴ Q15 units: keep that
        // ≤ 0.025 of a level at |o − bg| = 255 (and far from i32 overflow).
        let narrow = scale * 2f64.powi(-14) * 255.0 / 32768.0 > 0.025;
        Self {
            du,
            dv,
            scale: scale as f32,
            offset: (-half_cos * scale) as f32,
            one: 32767.0,
            narrow,
        }
    }
}

/// Background colour over 96 channels (three 32-lane registers), starting at a red channel.
pub(crate) fn background_96(bg: [u8; 3]) -> [[i16; 32]; 3] {
    let mut out = [[0i16; 32]; 3];
    for (i, v) in out.iter_mut().flatten().enumerate() {
        *v = i16::from(bg[i % 3]);
    }
    out
}

#[cfg(test)]
explicit_simd! {
    /// Fused cone + blend over the pixels of `dxs` (column minus base column; `dy` row minus
    /// base row): `dst = bg + w · (src − bg)` with the cone weight `w` of each pixel. `src` and
    /// `dst` hold `3 · dxs.len()` interleaved channels; `bg` is [`background_96`].
    fn cone_blend(
        dst: &mut [u8],
        src: &[u8],
        dxs: &[f32],
        dy: f32,
        p: &ConeWeights,
        bg: &[[i16; 32]; 3],
    ) -> () {
        avx512: crate::simd512::cone_blend(dst, src, dxs, dy, p, bg),
        avx2: crate::simd256::cone_blend(dst, src, dxs, dy, p, bg, &mut [0; _]),
        baseline: cone_blend_portable(dst, src, dxs, dy, p, bg),
    }
}

/// What the fused action rows need from the cone (see `action::ConeRows`): per row the
/// columns that can lie inside it, blended with the cone weight, and the rest filled with `bg`.
pub(crate) struct ConeFrame<'a> {
    /// Column minus base column, per column.
    pub(crate) dxs: &'a [f32],
    pub(crate) base_row: f64,
    /// From row `first_row` on, per row `(a, b)`: columns `[a, b)` are the inner span.
    pub(crate) spans: &'a [(u32, u32)],
    pub(crate) first_row: usize,
    /// The inner span is the cone (α ≤ 180°), else it is where `M = 0` for sure.
    pub(crate) inner_is_cone: bool,
    pub(crate) weights: &'a ConeWeights,
    pub(crate) bg96: &'a [[i16; 32]; 3],
    /// The background over one row of channels.
    pub(crate) bg_row: &'a [u8],
}

impl ConeFrame<'_> {
    /// Each row of `dst` (from `src`): `blend(d, s, dxs, dy)` on the columns that can lie in the
    /// cone, `bg` elsewhere.
    #[inline(always)]
    fn rows(
        &self,
        src: &[u8],
        dst: &mut [u8],
        mut blend: impl FnMut(&mut [u8], &[u8], &[f32], f32),
    ) {
        let (w, n3) = (self.dxs.len(), self.bg_row.len());
        if n3 == 0 {
            return;
        }
        let rows = dst.chunks_exact_mut(n3).zip(src.chunks_exact(n3));
        for (i, ((d, s), &(a, b))) in rows.zip(self.spans).enumerate() {
            let dy = ((self.first_row + i) as f64 - self.base_row) as f32;
            let (a, b) = ((a as usize).min(w), (b as usize).min(w));
            let mut cone = |lo: usize, hi: usize| {
                if lo < hi {
                    let (dd, ss) = (&mut d[3 * lo..3 * hi], &s[3 * lo..3 * hi]);
                    blend(dd, ss, &self.dxs[lo..hi], dy);
                }
            };
            // Spans are widened to whole blocks where the row has room: pixels outside a span
            // get weight 0 from the kernel as well, so the widened parts still come out `bg`
            // and the partial block, which costs a whole one plus copies, mostly goes.
            let whole = |len: usize| (len.div_ceil(PIXELS_PER_BLOCK) * PIXELS_PER_BLOCK).min(w);
            if self.inner_is_cone {
                let lo = a.min(w - whole(b.saturating_sub(a)));
                let hi = (lo + whole(b.saturating_sub(a))).max(b).min(w);
                cone(lo, hi);
                d[..3 * lo].copy_from_slice(&self.bg_row[..3 * lo]);
                d[3 * hi..].copy_from_slice(&self.bg_row[3 * hi..]);
            } else {
                let left = whole(a);
                let right = (w - whole(w - b)).max(left);
                cone(0, left);
                cone(right, w);
                d[3 * left..3 * right].copy_from_slice(&self.bg_row[3 * left..3 * right]);
            }
        }
    }
}

explicit_simd! {
    /// The fused action rows of `frame` (see [`ConeFrame`]), one call for the whole frame so
    /// that the dispatch costs nothing per row: `dst` = `src` blended with each pixel's cone
    /// weight. The base pixel itself is left to the caller.
    fn cone_blend_rows(frame: &ConeFrame<'_>, src: &[u8], dst: &mut [u8]) -> () {
        avx512: frame.rows(src, dst, |d, s, dxs, dy| {
            crate::simd512::cone_blend(d, s, dxs, dy, frame.weights, frame.bg96)
        }),
        avx2: {
            let mut scratch: crate::simd256::ConeScratch = [0; _];
            frame.rows(src, dst, |d, s, dxs, dy| {
                crate::simd256::cone_blend(d, s, dxs, dy, frame.weights, frame.bg96, &mut scratch)
            })
        },
        baseline: frame.rows(src, dst, |d, s, dxs, dy| {
            cone_blend_portable(d, s, dxs, dy, frame.weights, frame.bg96)
        }),
    }
}

/// [`cone_blend`] without explicit SIMD: the weights from [`inv_sqrt`], or for narrow cones
/// from the exact `1 / √x`.
#[inline(always)]
fn cone_blend_portable(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    dy: f32,
    p: &ConeWeights,
    bg: &[[i16; 32]; 3],
) {
    const MAGIC: f32 = 12_582_912.0;
    let (dy2, dy_dv) = (dy * dy, dy * p.dv);
    let bg = [bg[0][0], bg[0][1], bg[0][2]];
    for ((d, s), &dx) in dst.chunks_exact_mut(3).zip(src.chunks_exact(3)).zip(dxs) {
        let n2 = dx * dx + dy2;
        // Narrow cones magnify ψ's error by `scale`: there the exact reciprocal square root.
        let r = if p.narrow { 1.0 / n2.sqrt() } else { inv_sqrt(n2) };
        let psi = (dx * p.du + dy_dv) * r;
        // NaN at the base pixel: `clamp` keeps it, and the magic rounding maps it to some weight.
        let w = (psi * p.scale + p.offset).clamp(0.0, p.one);
        let w = ((w + MAGIC).to_bits() & 0xFFFF) as i16;
        for k in 0..3 {
            d[k] = blend_hrs(s[k], w, bg[k]);
        }
    }
}

/// The order of the channel slots of the fused attention rows' per-channel arrays. Natural,
/// or per whole block of 32 (AVX2) or 64 (AVX-512) channels the order in which `vpunpcklbw` /
/// `vpunpckhbw` widen them: first the low and then the high 8 bytes of each 16-byte lane; the
/// channels after the last whole block in natural order. Pixels then need no cross-lane shuffle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SlotOrder {
    Natural,
    Unpack32,
    Unpack64,
}

impl SlotOrder {
    /// The order the fused rows of `path` take.
    pub(crate) fn of(path: KernelPath) -> Self {
        match path {
            KernelPath::Avx512 => SlotOrder::Unpack64,
            KernelPath::Avx2 => SlotOrder::Unpack32,
            KernelPath::Baseline => SlotOrder::Natural,
        }
    }

    /// Channels per block (0: natural order).
    pub(crate) fn block(self) -> usize {
        match self {
            SlotOrder::Natural => 0,
            SlotOrder::Unpack32 => 32,
            SlotOrder::Unpack64 => 64,
        }
    }

    /// The channel (index into a row of `n` interleaved channels) held by slot `j`.
    pub(crate) fn channel(self, j: usize, n: usize) -> usize {
        let block = self.block();
        if block == 0 || j >= n / block * block {
            return j;
        }
        let (b, q) = (j / block, j % block);
        let (half, m) = (q / (block / 2), q % (block / 2));
        block * b + 16 * (m / 8) + 8 * half + m % 8
    }
}

/// Runs `$body` once per output row of [`lerp_blend_rows`], with `$d` / `$s` the row's
/// destination and source channels, `$a` / `$dd` its grid row's weights and differences and `$t`
/// its vertical weight in Q15.
macro_rules! for_each_row {
    ($dst:ident, $src:ident, $rows3:ident, $diffs3:ident, $taps:ident, $bg:ident,
     |$d:ident, $s:ident, $a:ident, $dd:ident, $t:ident| $body:block) => {{
        let n3 = $bg.len();
        if n3 > 0 {
            let rows = $dst.chunks_exact_mut(n3).zip($src.chunks_exact(n3));
            for (($d, $s), &(y0, _, t)) in rows.zip($taps) {
                let $t = (t * 32768.0).min(32767.0) as i16;
                let ($a, $dd) = (&$rows3[y0 * n3..][..n3], &$diffs3[y0 * n3..][..n3]);
                $body
            }
        }
    }};
}

explicit_simd! {
    /// Attention guidance's fused rows, Q15: output row `r` (of `bg.len()` channels) takes grid
    /// row `y0` of `taps[r] = (y0, _, t)`: per channel `w = a + round(d · t / 2¹⁵)` (`a` that
    /// grid row's weights in `rows3`, `d` its difference to the next one in `diffs3`), then
    /// `dst = bg + round((src − bg) · w / 2¹⁵)`. `rows3`, `diffs3` and `bg` have one entry per
    /// channel slot in `order`. Every path gives the same bytes in every order. One call covers
    /// the whole frame, so the dispatch costs nothing per row.
    fn lerp_blend_rows(
        dst: &mut [u8],
        src: &[u8],
        rows3: &[i16],
        diffs3: &[i16],
        taps: &[(usize, usize, f32)],
        bg: &[i16],
        order: SlotOrder,
    ) -> () {
        avx512: for_each_row!(dst, src, rows3, diffs3, taps, bg, |d, s, a, dd, t| {
            let mut done = 0;
            if order == SlotOrder::Unpack64 {
                done = crate::simd512::lerp_blend_unpacked(d, s, a, dd, t, bg);
            }
            if order != SlotOrder::Unpack32 {
                let (ss, aa, ddd, b) = (&s[done..], &a[done..], &dd[done..], &bg[done..]);
                done += crate::simd512::lerp_blend(&mut d[done..], ss, aa, ddd, t, b);
            }
            lerp_blend_rest(d, s, a, dd, t, bg, order, done);
        }),
        avx2: for_each_row!(dst, src, rows3, diffs3, taps, bg, |d, s, a, dd, t| {
            let done = match order {
                SlotOrder::Unpack32 => crate::simd256::lerp_blend_unpacked(d, s, a, dd, t, bg),
                SlotOrder::Natural | SlotOrder::Unpack64 => 0,
            };
            lerp_blend_rest(d, s, a, dd, t, bg, order, done);
        }),
        baseline: for_each_row!(dst, src, rows3, diffs3, taps, bg, |d, s, a, dd, t| {
            lerp_blend_rest(d, s, a, dd, t, bg, order, 0);
        }),
    }
}

/// The channels of one row of [`lerp_blend_rows`] from `done` on: natural order there once the whole blocks of
/// `order` are done, else all of them in slot order.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lerp_blend_rest(
    dst: &mut [u8],
    src: &[u8],
    a: &[i16],
    d: &[i16],
    t: i16,
    bg: &[i16],
    order: SlotOrder,
    done: usize,
) {
    let n = dst.len().min(src.len()).min(a.len()).min(d.len()).min(bg.len());
    let (dst, src, a, d, bg) = (&mut dst[..n], &src[..n], &a[..n], &d[..n], &bg[..n]);
    let block = order.block();
    if block > 0 && done < n / block * block {
        for j in 0..n {
            let c = order.channel(j, n);
            dst[c] = blend_hrs(src[c], a[j] + mulhrs(d[j], t), bg[j]);
        }
        return;
    }
    for i in done..n {
        dst[i] = blend_hrs(src[i], a[i] + mulhrs(d[i], t), bg[i]);
    }
}

explicit_simd! {
    /// Per-pixel weights spread over the channel slots of a row: `out[j] = px[slot_pixel[j]]`.
    /// `first` / `idx` describe the whole 64-slot blocks for the AVX-512 path (see
    /// `simd512::spread_blocks`; empty to skip it); the AVX2 path spreads natural and
    /// [`SlotOrder::Unpack32`] rows itself. `px` has 32 entries of padding.
    fn spread_slots(
        out: &mut [i16],
        px: &[i16],
        slot_pixel: &[u32],
        first: &[u32],
        idx: &[i16],
        order: SlotOrder,
    ) -> () {
        avx512: {
            let _ = order;
            let done = crate::simd512::spread_blocks(out, px, first, idx);
            spread_slots_rest(out, px, slot_pixel, done)
        },
        avx2: {
            let _ = (first, idx);
            let done = match order {
                SlotOrder::Unpack32 => crate::simd256::spread_unpacked(out, px),
                SlotOrder::Natural | SlotOrder::Unpack64 => 0,
            };
            spread_slots_rest(out, px, slot_pixel, done)
        },
        baseline: {
            let _ = (first, idx, order);
            spread_slots_rest(out, px, slot_pixel, 0)
        },
    }
}

#[inline(always)]
fn spread_slots_rest(out: &mut [i16], px: &[i16], slot_pixel: &[u32], done: usize) {
    let n = out.len().min(slot_pixel.len());
    for j in done..n {
        out[j] = px[slot_pixel[j] as usize];
    }
}

explicit_simd! {
    /// One grid row interpolated at every pixel, in Q15 (`round(m · 2¹⁵)`, at most 32767):
    /// `out[j] = q15(row[i0[j]] + t[j] · (row[i1[j]] − row[i0[j]]))`; indices must be in the
    /// row.
    fn lerp_q15_row(out: &mut [i16], row: &[f32], i0: &[i32], i1: &[i32], t: &[f32]) -> () {
        avx512: {
            let n = out.len().min(i0.len()).min(i1.len()).min(t.len());
            let (o, a, b, w) = (&mut out[..n], &i0[..n], &i1[..n], &t[..n]);
            let done = crate::simd512::lerp_q15_row16(o, row, a, b, w);
            lerp_q15_rest(out, row, i0, i1, t, done)
        },
        avx2: {
            let n = out.len().min(i0.len()).min(i1.len()).min(t.len());
            let (o, a, b, w) = (&mut out[..n], &i0[..n], &i1[..n], &t[..n]);
            let done = crate::simd256::lerp_q15_row16(o, row, a, b, w);
            lerp_q15_rest(out, row, i0, i1, t, done)
        },
        baseline: lerp_q15_rest(out, row, i0, i1, t, 0),
    }
}

#[inline(always)]
fn lerp_q15_rest(out: &mut [i16], row: &[f32], i0: &[i32], i1: &[i32], t: &[f32], done: usize) {
    const MAGIC: f32 = 12_582_912.0;
    let n = out.len().min(i0.len()).min(i1.len()).min(t.len());
    let Some(last) = row.len().checked_sub(1) else { return };
    for j in done..n {
        let v0 = row[(i0[j] as usize).min(last)];
        let v1 = row[(i1[j] as usize).min(last)];
        let m = v0 + t[j] * (v1 - v0);
        out[j] = (((m * 32768.0).min(32767.0) + MAGIC).to_bits() & 0xFFFF) as i16;
    }
}

per_path! {
    /// The action path's column spans (`ConeSpans::rows`): for row `r` and `dy = r − v0`, each plane `k · dx + c · dy ≥ t` bounds
    /// `dx` from below (`k > 0`) or above (`k < 0`), or keeps / empties the whole row (`k = 0`).
    fn span_rows(out: &mut [(u32, u32)], planes: &[(f64, f64, f64); 2], base: (f64, f64), w: f64) {
        // Per plane, the bound on dx as `p + q · dy`, below (`k > 0`) or above (`k < 0`), or for
        // k = 0 the row test `q · dy ≥ p`; a plane of another kind takes the neutral ±∞ there
        // (`∓∞ + 0 · dy`), so the loop has neither division nor branch and vectorises.
        let neutral = |v: f64| (v, 0.0);
        let lower = planes.map(|(k, c, t)| if k > 0.0 { (t / k, -c / k) } else { neutral(f64::NEG_INFINITY) });
        let upper = planes.map(|(k, c, t)| if k < 0.0 { (t / k, -c / k) } else { neutral(f64::INFINITY) });
        let test = planes.map(|(k, c, t)| if k == 0.0 { (t, c) } else { neutral(f64::NEG_INFINITY) });
        for (r, span) in out.iter_mut().enumerate() {
            let dy = r as f64 - base.1;
            let lo = (lower[0].0 + lower[0].1 * dy).max(lower[1].0 + lower[1].1 * dy);
            let hi = (upper[0].0 + upper[0].1 * dy).min(upper[1].0 + upper[1].1 * dy);
            let keep = test[0].1 * dy >= test[0].0 && test[1].1 * dy >= test[1].0;
            // Columns c with lo ≤ c − u0 ≤ hi; NaN-free since the planes are finite.
            let a = (lo + base.0).ceil().clamp(0.0, w);
            let b = ((hi + base.0).floor() + 1.0).clamp(0.0, w);
            *span = if keep { (a as u32, b.max(a) as u32) } else { (w as u32, w as u32) };
        }
    }
}

per_path! {
    /// `out = next − cur`.
    fn diff_i16(out: &mut [i16], next: &[i16], cur: &[i16]) {
        for ((o, &n), &c) in out.iter_mut().zip(next).zip(cur) {
            *o = n - c;
        }
    }
}

#[cfg(test)]
mod tests;
