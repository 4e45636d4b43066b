//! Explicit AVX-512 (F + BW) row kernels for the two fused guidance paths. They are only ever
//! called from the multiversioned dispatchers in `kernels`, inside the clone compiled for
//! AVX-512, so every call site already has these target features (no `unsafe` anywhere: loads
//! and stores go through `bytemuck`, the intrinsics used are the safe, register-only ones).
//!
//! Both kernels blend in 16-bit fixed point with Q15 weights and `vpmulhrsw`:
//! `o' = bg + round((o − bg) · w / 2¹⁵)`, which is the exactly rounded blend except within
//! `255 · δw / 2¹⁵` of a tie, where `δw` is the weight's own error in Q15 units.

use std::arch::x86_64::{
    __m256i, __m512, __m512i, _mm512_add_epi16, _mm512_add_ps, _mm512_cvtepi16_epi8,
    _mm512_cvtepi32_epi16, _mm512_cvtepu8_epi16, _mm512_cvtps_epi32, _mm512_fmadd_ps,
    _mm512_fnmadd_ps, _mm512_max_epi16, _mm512_max_ps, _mm512_min_ps, _mm512_mul_ps,
    _mm512_mulhrs_epi16, _mm512_packs_epi32, _mm512_packus_epi16, _mm512_permutexvar_epi16,
    _mm512_permutexvar_ps, _mm512_rsqrt14_ps, _mm512_set1_epi16, _mm512_set1_ps, _mm512_setzero_ps,
    _mm512_setzero_si512, _mm512_sub_epi16, _mm512_sub_ps, _mm512_unpackhi_epi8,
    _mm512_unpacklo_epi8,
};

use crate::kernels::ConeWeights;

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load_ps(s: &[f32]) -> __m512 {
    bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..16]))
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load_epi16(s: &[i16]) -> __m512i {
    bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..32]))
}

/// 32 bytes, zero-extended to 32 × i16.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn load_u8x32(s: &[u8]) -> __m512i {
    let v: __m256i = bytemuck::pod_read_unaligned(&s[..32]);
    _mm512_cvtepu8_epi16(v)
}

/// The low byte of each of 32 × i16 lanes (values already in 0..=255).
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn store_u8x32(d: &mut [u8], v: __m512i) {
    let bytes: __m256i = _mm512_cvtepi16_epi8(v);
    d[..32].copy_from_slice(bytemuck::bytes_of(&bytes));
}

/// i16 lane of pixel `p` (0..32) after `_mm512_packs_epi32(first 16, last 16)`, which
/// interleaves its inputs per 128-bit lane.
const fn packed_lane(p: usize) -> usize {
    let (half, q) = (p / 16, p % 16);
    (q / 4) * 8 + half * 4 + q % 4
}

/// `vpermw` indices spreading 32 packed pixel weights over the 96 interleaved RGB channels of
/// those pixels, one table per 32-channel register.
const SPREAD: [[i16; 32]; 3] = {
    let mut t = [[0i16; 32]; 3];
    let mut k = 0;
    while k < 3 {
        let mut j = 0;
        while j < 32 {
            t[k][j] = packed_lane((32 * k + j) / 3) as i16;
            j += 1;
        }
        k += 1;
    }
    t
};

/// Cone weights of 16 pixels in i32 lanes: `round(ψ · scale + offset)`, with `scale` folded
/// into the dot product. `NARROW` (large `scale`) refines the reciprocal square root by a Newton
/// step and clamps in f32 so the conversion cannot overflow; otherwise the caller's saturating
/// pack and `max(0)` do the clamping. The base pixel (`0 · ∞`) comes out as 0 or garbage and is
/// patched by the caller.
#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn cone_q15<const NARROW: bool>(dx: __m512, dy2: __m512, dy_dv: __m512, c: &ConeConsts) -> __m512i {
    let n2 = _mm512_fmadd_ps(dx, dx, dy2);
    let dot = _mm512_fmadd_ps(dx, c.du, dy_dv);
    let mut r = _mm512_rsqrt14_ps(n2);
    if NARROW {
        let t = _mm512_mul_ps(_mm512_mul_ps(n2, r), r);
        r = _mm512_mul_ps(r, _mm512_fnmadd_ps(t, c.half, c.three_halves));
    }
    let w = _mm512_fmadd_ps(dot, r, c.offset);
    if NARROW {
        // `max` returns its second operand for NaN.
        return _mm512_cvtps_epi32(_mm512_min_ps(_mm512_max_ps(w, _mm512_setzero_ps()), c.one));
    }
    _mm512_cvtps_epi32(w)
}

/// Broadcast constants of the cone kernel.
struct ConeConsts {
    /// `du · scale`.
    du: __m512,
    offset: __m512,
    one: __m512,
    half: __m512,
    three_halves: __m512,
}

/// Fused cone + blend over whole pixels: `dst = blend(src, cone weight of dxs[i], bg)` where
/// `dxs[i]` is column minus base column and `dy` the row minus base row. `bg` is the background
/// over 96 channels (3 × 32 lanes), starting at a red channel. Slices are trimmed to
/// `min(dxs, src / 3, dst / 3)` pixels.
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) fn cone_blend(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    dy: f32,
    p: &ConeWeights,
    bg: &[[i16; 32]; 3],
) {
    if p.narrow {
        cone_blend_impl::<true>(dst, src, dxs, dy, p, bg);
    } else {
        cone_blend_impl::<false>(dst, src, dxs, dy, p, bg);
    }
}

#[inline]
#[target_feature(enable = "avx512f,avx512bw")]
fn cone_blend_impl<const NARROW: bool>(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    dy: f32,
    p: &ConeWeights,
    bg: &[[i16; 32]; 3],
) {
    let c = ConeConsts {
        du: _mm512_set1_ps(p.du * p.scale),
        offset: _mm512_set1_ps(p.offset),
        one: _mm512_set1_ps(p.one),
        half: _mm512_set1_ps(0.5),
        three_halves: _mm512_set1_ps(1.5),
    };
    let (dy2, dy_dv) = (_mm512_set1_ps(dy * dy), _mm512_set1_ps(dy * (p.dv * p.scale)));
    let zero = _mm512_setzero_si512();
    let spread = [load_epi16(&SPREAD[0]), load_epi16(&SPREAD[1]), load_epi16(&SPREAD[2])];
    let bgv = [load_epi16(&bg[0]), load_epi16(&bg[1]), load_epi16(&bg[2])];
    let block = |d: &mut [u8], s: &[u8], dx: &[f32]| {
        let w0 = cone_q15::<NARROW>(load_ps(&dx[..16]), dy2, dy_dv, &c);
        let w1 = cone_q15::<NARROW>(load_ps(&dx[16..32]), dy2, dy_dv, &c);
        // Saturating pack: > 32767 becomes 32767; then negative weights become 0.
        let w = _mm512_max_epi16(_mm512_packs_epi32(w0, w1), zero);
        for k in 0..3 {
            let wk = _mm512_permutexvar_epi16(spread[k], w);
            let x = _mm512_sub_epi16(load_u8x32(&s[32 * k..]), bgv[k]);
            let y = _mm512_add_epi16(_mm512_mulhrs_epi16(x, wk), bgv[k]);
            store_u8x32(&mut d[32 * k..], y);
        }
    };
    crate::kernels::pixel_blocks(dst, src, dxs, block);
}

/// Attention guidance's fused row: weight `w = a + round(d · t / 2¹⁵)` per channel (`a` the
/// Q15 weights of the grid row above, `d` the difference to the row below, `t` Q15), then the
/// blend `dst = bg + round((src − bg) · w / 2¹⁵)`. Whole 32-channel blocks only; returns how
/// many channels were done (the caller finishes the rest).
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) fn lerp_blend(
    dst: &mut [u8],
    src: &[u8],
    a: &[i16],
    d: &[i16],
    t: i16,
    bg: &[i16],
) -> usize {
    let n = dst.len().min(src.len()).min(a.len()).min(d.len()).min(bg.len()) / 32 * 32;
    let tv = _mm512_set1_epi16(t);
    for ((((o, s), a), d), b) in dst[..n]
        .chunks_exact_mut(32)
        .zip(src[..n].chunks_exact(32))
        .zip(a[..n].chunks_exact(32))
        .zip(d[..n].chunks_exact(32))
        .zip(bg[..n].chunks_exact(32))
    {
        let w = _mm512_add_epi16(load_epi16(a), _mm512_mulhrs_epi16(load_epi16(d), tv));
        let bgv = load_epi16(b);
        let x = _mm512_sub_epi16(load_u8x32(s), bgv);
        store_u8x32(o, _mm512_add_epi16(_mm512_mulhrs_epi16(x, w), bgv));
    }
    n
}

/// [`lerp_blend`] over whole 64-channel blocks stored in the unpack order of
/// [`crate::kernels::slot_channel`]: the pixels are widened with `vpunpck{l,h}bw` and narrowed
/// with `vpackuswb`, which undo each other, so the weights, differences and background come in
/// that order and the pixels need no cross-lane shuffles. Returns how many channels were done.
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) fn lerp_blend_unpacked(
    dst: &mut [u8],
    src: &[u8],
    a: &[i16],
    d: &[i16],
    t: i16,
    bg: &[i16],
) -> usize {
    let n = dst.len().min(src.len()).min(a.len()).min(d.len()).min(bg.len()) / 64 * 64;
    let (tv, zero) = (_mm512_set1_epi16(t), _mm512_setzero_si512());
    for ((((o, s), a), d), b) in dst[..n]
        .chunks_exact_mut(64)
        .zip(src[..n].chunks_exact(64))
        .zip(a[..n].chunks_exact(64))
        .zip(d[..n].chunks_exact(64))
        .zip(bg[..n].chunks_exact(64))
    {
        let px: __m512i = bytemuck::pod_read_unaligned(s);
        let half = |x: __m512i, k: usize| {
            let w = _mm512_add_epi16(
                load_epi16(&a[32 * k..]),
                _mm512_mulhrs_epi16(load_epi16(&d[32 * k..]), tv),
            );
            let bgv = load_epi16(&b[32 * k..]);
            _mm512_add_epi16(_mm512_mulhrs_epi16(_mm512_sub_epi16(x, bgv), w), bgv)
        };
        let lo = half(_mm512_unpacklo_epi8(px, zero), 0);
        let hi = half(_mm512_unpackhi_epi8(px, zero), 1);
        o.copy_from_slice(bytemuck::bytes_of(&_mm512_packus_epi16(lo, hi)));
    }
    n
}

/// One grid row (at most 16 cells) interpolated at every channel slot and converted to Q15:
/// `out[j] = q15(row[i0[j]] + t[j] · (row[i1[j]] − row[i0[j]]))`, the cells gathered with one
/// `vpermps` per 16 slots. Whole 16-slot chunks only; returns how many slots were done.
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) fn lerp_q15_row16(
    out: &mut [i16],
    row: &[f32],
    i0: &[i32],
    i1: &[i32],
    t: &[f32],
) -> usize {
    if row.is_empty() || row.len() > 16 {
        return 0;
    }
    let mut cells = [0f32; 16];
    cells[..row.len()].copy_from_slice(row);
    let cells = load_ps(&cells);
    let (q_one, q_max) = (_mm512_set1_ps(32768.0), _mm512_set1_ps(32767.0));
    let n = out.len().min(i0.len()).min(i1.len()).min(t.len()) / 16 * 16;
    for (((o, i0), i1), t) in out[..n]
        .chunks_exact_mut(16)
        .zip(i0[..n].chunks_exact(16))
        .zip(i1[..n].chunks_exact(16))
        .zip(t[..n].chunks_exact(16))
    {
        let idx0: __m512i = bytemuck::pod_read_unaligned(bytemuck::cast_slice(i0));
        let idx1: __m512i = bytemuck::pod_read_unaligned(bytemuck::cast_slice(i1));
        let v0 = _mm512_permutexvar_ps(idx0, cells);
        let v1 = _mm512_permutexvar_ps(idx1, cells);
        let v = _mm512_add_ps(v0, _mm512_mul_ps(load_ps(t), _mm512_sub_ps(v1, v0)));
        let q = _mm512_cvtps_epi32(_mm512_min_ps(_mm512_mul_ps(v, q_one), q_max));
        let q16: __m256i = _mm512_cvtepi32_epi16(q);
        bytemuck::cast_slice_mut::<i16, u8>(o).copy_from_slice(bytemuck::bytes_of(&q16));
    }
    n
}

/// Per-pixel Q15 weights spread over the channel slots of whole 64-slot blocks: block `b`
/// takes the 32 pixels from `first[b]` and permutes them by `idx[64b..64b + 64]` (one `vpermw`
/// per 32 slots). Stops at the first block that `out` or `px` cannot hold; returns how many
/// slots were done.
#[target_feature(enable = "avx512f,avx512bw")]
pub(crate) fn spread_blocks(out: &mut [i16], px: &[i16], first: &[u32], idx: &[i16]) -> usize {
    let mut done = 0;
    for (b, &p0) in first.iter().enumerate() {
        let p0 = p0 as usize;
        if out.len() < done + 64 || idx.len() < 64 * b + 64 || px.len() < p0 + 32 {
            break;
        }
        let window = load_epi16(&px[p0..]);
        for half in 0..2 {
            let at = 64 * b + 32 * half;
            let v = _mm512_permutexvar_epi16(load_epi16(&idx[at..]), window);
            bytemuck::cast_slice_mut::<i16, u8>(&mut out[at..at + 32])
                .copy_from_slice(bytemuck::bytes_of(&v));
        }
        done += 64;
    }
    done
}
