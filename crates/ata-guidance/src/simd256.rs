//! Explicit AVX2 + FMA row kernels for the fused guidance paths, the counterpart of `simd512`
//! for CPUs without AVX-512 (AMD Zen 1–3, Intel client cores). They are only called from the
//! AVX2 clones of the dispatchers in `kernels`, so every call site has these target features (no
//! `unsafe`: loads and stores go through `bytemuck`, the intrinsics are register-only).
//!
//! The fused rows widen bytes with `vpunpck{l,h}bw` and narrow them with `vpackuswb`, which undo
//! each other per 128-bit lane, so their per-channel arrays are in the unpack order of
//! `kernels::SlotOrder::Unpack32` (other orders take the portable code). Per-pixel weights reach the three channels of their pixel
//! through in-lane byte shuffles (`vpshufb`), AVX2 having no `vpermw`.

use std::arch::x86_64::{
    __m256, __m256i, _mm256_add_epi16, _mm256_add_ps, _mm256_blendv_ps, _mm256_castsi256_ps,
    _mm256_castsi256_si128, _mm256_cmpgt_epi32, _mm256_cvtps_epi32, _mm256_fmadd_ps,
    _mm256_fnmadd_ps, _mm256_max_epi16, _mm256_min_ps, _mm256_mul_ps, _mm256_mulhrs_epi16,
    _mm256_packs_epi32, _mm256_packus_epi16, _mm256_permute2x128_si256, _mm256_permute4x64_epi64,
    _mm256_permutevar8x32_ps, _mm256_rsqrt_ps, _mm256_set1_epi16, _mm256_set1_epi32,
    _mm256_set1_ps, _mm256_setzero_si256, _mm256_shuffle_epi8, _mm256_sub_epi16, _mm256_sub_ps,
    _mm256_unpackhi_epi8, _mm256_unpacklo_epi8,
};

use crate::kernels::ConeWeights;

#[inline]
#[target_feature(enable = "avx2,fma")]
fn load_ps(s: &[f32]) -> __m256 {
    bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..8]))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn load_i32(s: &[i32]) -> __m256i {
    bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..8]))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn load_epi16(s: &[i16]) -> __m256i {
    bytemuck::pod_read_unaligned(bytemuck::cast_slice(&s[..16]))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn store_epi16(d: &mut [i16], v: __m256i) {
    bytemuck::cast_slice_mut::<i16, u8>(&mut d[..16]).copy_from_slice(bytemuck::bytes_of(&v));
}

/// `vpshufb` tables spreading per-pixel 16-bit weights over the channels of 32 pixels: for
/// each 32-channel group `g` and each half (`vpunpcklbw`: channels `32g + 16L + e`,
/// `vpunpckhbw`: `32g + 16L + 8 + e` in lane `L`, element `e`), the bytes of pixel `c / 3`
/// within the source register's lane, whose first pixel is `bases[2g + half][L]`.
const fn spread_tables(bases: [[i32; 2]; 6]) -> [[i8; 32]; 6] {
    let mut t = [[0i8; 32]; 6];
    let mut k = 0;
    while k < 6 {
        let (g, part) = (k / 2, k % 2);
        let mut lane = 0;
        while lane < 2 {
            let mut e = 0;
            while e < 8 {
                let channel = (32 * g + 16 * lane + 8 * part + e) as i32;
                let at = channel / 3 - bases[k][lane];
                assert!(at >= 0 && at < 8);
                t[k][16 * lane + 2 * e] = (2 * at) as i8;
                t[k][16 * lane + 2 * e + 1] = (2 * at + 1) as i8;
                e += 1;
            }
            lane += 1;
        }
        k += 1;
    }
    t
}

/// [`spread_tables`] for the registers of [`cone_sources`]: lane 0 of the first 16 weights
/// broadcast, those weights, their lane 1 with lane 0 of the next 16 twice, the next 16 and
/// their lane 1 broadcast.
const CONE_SPREAD: [[i8; 32]; 6] =
    spread_tables([[0, 0], [0, 8], [8, 16], [8, 16], [16, 24], [24, 24]]);

/// The first pixel, within the block, of the 16 weights each [`LOADED_SPREAD`] table reads: every
/// source one unaligned load, no cross-lane shuffle (the loads at −3 and 19 reach 3 pixels past
/// the block, whose weights the tables never read).
const LOADED_AT: [isize; 6] = [-3, 0, 8, 8, 16, 19];

/// [`spread_tables`] for the loads at [`LOADED_AT`] (lane 1 of each starts 8 pixels later).
const LOADED_SPREAD: [[i8; 32]; 6] = {
    let mut bases = [[0i32; 2]; 6];
    let mut k = 0;
    while k < 6 {
        bases[k] = [LOADED_AT[k] as i32, LOADED_AT[k] as i32 + 8];
        k += 1;
    }
    spread_tables(bases)
};

#[inline]
#[target_feature(enable = "avx2,fma")]
fn tables(t: &[[i8; 32]; 6]) -> [__m256i; 6] {
    t.map(|t| bytemuck::pod_read_unaligned(bytemuck::cast_slice(&t)))
}

/// Broadcast constants of the cone kernel.
struct ConeConsts {
    /// `du · scale / 2`.
    du_half: __m256,
    offset: __m256,
    half: __m256,
    three_halves: __m256,
    three: __m256,
}

/// Cone weights of 8 pixels in i32 lanes: `round(ψ · scale + offset)`; `dy_dv_half` is
/// `dy · dv · scale / 2`. `rsqrt`'s 12-bit estimate takes one Newton step (relative
/// error ≈ 3e-7), narrow cones a second one. The weight is at most `32768` plus rounding (the
/// pack saturates it to 32767); a conversion that overflows gives `i32::MIN`, only for very
/// negative weights, which like all negative ones the caller clamps to 0 after the pack. NaN
/// (the base pixel) also converts to `i32::MIN`; the caller patches that pixel.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn cone_q15<const NARROW: bool>(
    dx: __m256,
    dy2: __m256,
    dy_dv_half: __m256,
    c: &ConeConsts,
) -> __m256i {
    let n2 = _mm256_fmadd_ps(dx, dx, dy2);
    let dot_half = _mm256_fmadd_ps(dx, c.du_half, dy_dv_half);
    let mut r = _mm256_rsqrt_ps(n2);
    if NARROW {
        let t = _mm256_mul_ps(_mm256_mul_ps(n2, r), r);
        r = _mm256_mul_ps(r, _mm256_fnmadd_ps(t, c.half, c.three_halves));
    }
    // The (last) Newton step folded into the weight: dot · r · (1.5 − 0.5 · n2 · r²) =
    // dot_half · r · (3 − n2 · r · r).
    let h = _mm256_fnmadd_ps(_mm256_mul_ps(n2, r), r, c.three);
    _mm256_cvtps_epi32(_mm256_fmadd_ps(_mm256_mul_ps(dot_half, r), h, c.offset))
}

/// Pixels per run of [`cone_blend`]: the Q15 weights of one run fill its scratch (512 bytes, in
/// L1) before the run is blended.
pub(crate) const CONE_RUN: usize = 256;

/// [`cone_blend`]'s scratch: the weights of a run from [`SCRATCH_PAD`] on, with room for
/// [`LOADED_AT`]'s reach on both sides.
pub(crate) type ConeScratch = [i16; CONE_RUN + 2 * SCRATCH_PAD];
const SCRATCH_PAD: usize = 8;

/// Fused cone + blend over whole pixels, as `simd512::cone_blend`: `dst = blend(src, cone
/// weight of dxs[i], bg)` with `dxs[i]` the column minus the base column and `dy` the row minus
/// the base row; `bg` is the background over 96 channels starting at a red channel. Slices are
/// trimmed to `min(dxs, src / 3, dst / 3)` pixels. Two passes per run of [`CONE_RUN`] pixels:
/// the weights into `scratch` in pixel order, then the blend, whose `vpshufb` sources are loads
/// from `scratch` (no cross-lane shuffle, and the two passes' dependency chains overlap).
#[target_feature(enable = "avx2,fma")]
pub(crate) fn cone_blend(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    dy: f32,
    p: &ConeWeights,
    bg: &[[i16; 32]; 3],
    scratch: &mut ConeScratch,
) {
    if p.narrow {
        cone_blend_impl::<true>(dst, src, dxs, dy, p, bg, scratch);
    } else {
        cone_blend_impl::<false>(dst, src, dxs, dy, p, bg, scratch);
    }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn cone_blend_impl<const NARROW: bool>(
    dst: &mut [u8],
    src: &[u8],
    dxs: &[f32],
    dy: f32,
    p: &ConeWeights,
    bg: &[[i16; 32]; 3],
    scratch: &mut ConeScratch,
) {
    let c = ConeConsts {
        du_half: _mm256_set1_ps(0.5 * p.du * p.scale),
        offset: _mm256_set1_ps(p.offset),
        half: _mm256_set1_ps(0.5),
        three_halves: _mm256_set1_ps(1.5),
        three: _mm256_set1_ps(3.0),
    };
    let dy2 = _mm256_set1_ps(dy * dy);
    let dy_dv_half = _mm256_set1_ps(0.5 * dy * (p.dv * p.scale));
    let zero = _mm256_setzero_si256();
    let tables = tables(&LOADED_SPREAD);
    // The background in the unpack order of each 32-channel group (bytes widened the same way).
    let bg_bytes: [u8; 96] = std::array::from_fn(|i| bg[i / 32][i % 32] as u8);
    let bgv: [[__m256i; 2]; 3] = std::array::from_fn(|g| {
        let x: __m256i = bytemuck::pod_read_unaligned(&bg_bytes[32 * g..32 * g + 32]);
        [_mm256_unpacklo_epi8(x, zero), _mm256_unpackhi_epi8(x, zero)]
    });
    let run = |d: &mut [u8], s: &[u8], dx: &[f32]| {
        let weights = &mut scratch[SCRATCH_PAD..SCRATCH_PAD + dx.len()];
        for (w, x) in weights.chunks_exact_mut(16).zip(dx.chunks_exact(16)) {
            let [lo, hi] =
                [0, 8].map(|h| cone_q15::<NARROW>(load_ps(&x[h..]), dy2, dy_dv_half, &c));
            // Saturating pack (> 32767 becomes 32767), back in pixel order, negatives to 0.
            let packed = _mm256_permute4x64_epi64::<0xD8>(_mm256_packs_epi32(lo, hi));
            store_epi16(w, _mm256_max_epi16(packed, zero));
        }
        for (k, (d, s)) in d.chunks_exact_mut(96).zip(s.chunks_exact(96)).enumerate() {
            let at = SCRATCH_PAD + 32 * k;
            let sources: [__m256i; 6] =
                LOADED_AT.map(|o| load_epi16(&scratch[at.wrapping_add_signed(o)..]));
            for g in 0..3 {
                let px: __m256i = bytemuck::pod_read_unaligned(&s[32 * g..32 * g + 32]);
                let halves = [_mm256_unpacklo_epi8(px, zero), _mm256_unpackhi_epi8(px, zero)];
                let y: [__m256i; 2] = std::array::from_fn(|part| {
                    let wk = _mm256_shuffle_epi8(sources[2 * g + part], tables[2 * g + part]);
                    let b = bgv[g][part];
                    _mm256_add_epi16(_mm256_mulhrs_epi16(_mm256_sub_epi16(halves[part], b), wk), b)
                });
                let out = _mm256_packus_epi16(y[0], y[1]);
                d[32 * g..32 * g + 32].copy_from_slice(bytemuck::bytes_of(&out));
            }
        }
    };
    crate::kernels::pixel_runs::<CONE_RUN>(dst, src, dxs, run);
}

/// `vpackuswb` of a register with itself leaves its bytes in lanes 0 and 1 (64-bit elements 0
/// and 2): gather them into the low 128 bits.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn store_order(packed: __m256i) -> __m256i {
    _mm256_permute4x64_epi64::<0x08>(packed)
}

/// One grid row (at most 16 cells) interpolated at every pixel and converted to Q15, as
/// `simd512::lerp_q15_row16`: `out[j] = q15(row[i0[j]] + t[j] · (row[i1[j]] − row[i0[j]]))`,
/// the cells gathered by two `vpermps` and a blend per 8 pixels. Whole 8-pixel chunks only;
/// returns how many were done.
#[target_feature(enable = "avx2,fma")]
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
    let (lo, hi) = (load_ps(&cells[..8]), load_ps(&cells[8..]));
    let seven = _mm256_set1_epi32(7);
    let gather = |idx: __m256i| {
        let upper = _mm256_castsi256_ps(_mm256_cmpgt_epi32(idx, seven));
        _mm256_blendv_ps(
            _mm256_permutevar8x32_ps(lo, idx),
            _mm256_permutevar8x32_ps(hi, idx),
            upper,
        )
    };
    let (q_one, q_max) = (_mm256_set1_ps(32768.0), _mm256_set1_ps(32767.0));
    let n = out.len().min(i0.len()).min(i1.len()).min(t.len()) / 8 * 8;
    for (((o, i0), i1), t) in out[..n]
        .chunks_exact_mut(8)
        .zip(i0[..n].chunks_exact(8))
        .zip(i1[..n].chunks_exact(8))
        .zip(t[..n].chunks_exact(8))
    {
        let (v0, v1) = (gather(load_i32(i0)), gather(load_i32(i1)));
        let v = _mm256_add_ps(v0, _mm256_mul_ps(load_ps(t), _mm256_sub_ps(v1, v0)));
        let q = _mm256_cvtps_epi32(_mm256_min_ps(_mm256_mul_ps(v, q_one), q_max));
        let q16 = _mm256_castsi256_si128(store_order(_mm256_packs_epi32(q, q)));
        bytemuck::cast_slice_mut::<i16, u8>(o).copy_from_slice(bytemuck::bytes_of(&q16));
    }
    n
}

/// [`lerp_blend`] over whole 32-channel blocks stored in [`crate::kernels::SlotOrder::Unpack32`]
/// order: the pixels are widened with `vpunpck{l,h}bw` and narrowed with `vpackuswb`, which undo
/// each other per lane, so no cross-lane shuffle is needed. The background repeats every 96
/// channels: over whole 96-channel blocks it stays in registers. Returns how many channels were
/// done.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn lerp_blend_unpacked(
    dst: &mut [u8],
    src: &[u8],
    a: &[i16],
    d: &[i16],
    t: i16,
    bg: &[i16],
) -> usize {
    let n = dst.len().min(src.len()).min(a.len()).min(d.len()).min(bg.len());
    let (tv, zero) = (_mm256_set1_epi16(t), _mm256_setzero_si256());
    // One 32-channel group: `a`, `d` and `bgv` hold its two halves in slot order.
    let group = |o: &mut [u8], s: &[u8], a: &[i16], d: &[i16], bgv: [__m256i; 2]| {
        let px: __m256i = bytemuck::pod_read_unaligned(&s[..32]);
        let halves = [_mm256_unpacklo_epi8(px, zero), _mm256_unpackhi_epi8(px, zero)];
        let y: [__m256i; 2] = std::array::from_fn(|h| {
            let at = 16 * h;
            let w = _mm256_add_epi16(
                load_epi16(&a[at..]),
                _mm256_mulhrs_epi16(load_epi16(&d[at..]), tv),
            );
            let b = bgv[h];
            _mm256_add_epi16(_mm256_mulhrs_epi16(_mm256_sub_epi16(halves[h], b), w), b)
        });
        let out = _mm256_packus_epi16(y[0], y[1]);
        o[..32].copy_from_slice(bytemuck::bytes_of(&out));
    };
    let whole96 = n / 96 * 96;
    if whole96 > 0 {
        let bgv: [[__m256i; 2]; 3] =
            std::array::from_fn(|g| [load_epi16(&bg[32 * g..]), load_epi16(&bg[32 * g + 16..])]);
        for (((o, s), a), d) in dst[..whole96]
            .chunks_exact_mut(96)
            .zip(src[..whole96].chunks_exact(96))
            .zip(a[..whole96].chunks_exact(96))
            .zip(d[..whole96].chunks_exact(96))
        {
            for (g, b) in bgv.iter().enumerate() {
                let r = 32 * g..32 * g + 32;
                group(&mut o[r.clone()], &s[r.clone()], &a[r.clone()], &d[r], *b);
            }
        }
    }
    let whole32 = n / 32 * 32;
    for at in (whole96..whole32).step_by(32) {
        let r = at..at + 32;
        let bgv = [load_epi16(&bg[at..]), load_epi16(&bg[at + 16..])];
        group(&mut dst[r.clone()], &src[r.clone()], &a[r.clone()], &d[r], bgv);
    }
    whole32
}

/// Per-pixel Q15 weights spread over the channels of their pixels in
/// [`crate::kernels::SlotOrder::Unpack32`] order, 96 channel slots (32 pixels) at a time with the
/// cone kernel's tables. Whole 96-slot blocks only, while `px` holds the 32 pixels of the block;
/// returns how many slots were done.
#[target_feature(enable = "avx2,fma")]
pub(crate) fn spread_unpacked(out: &mut [i16], px: &[i16]) -> usize {
    let tables = tables(&CONE_SPREAD);
    let blocks = (out.len() / 96).min(px.len() / 32);
    for (o, p) in out.chunks_exact_mut(96).zip(px.chunks_exact(32)).take(blocks) {
        let (w0, w1) = (load_epi16(&p[..16]), load_epi16(&p[16..]));
        let sources = cone_sources(w0, w1);
        for (k, table) in tables.iter().enumerate() {
            store_epi16(&mut o[16 * k..], _mm256_shuffle_epi8(sources[k / 2][k % 2], *table));
        }
    }
    96 * blocks
}

/// The registers [`CONE_SPREAD`]'s tables read, per 32-channel group and half, from the weights
/// of 32 pixels in natural order (`w0`: pixels 0..16, `w1`: 16..32).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn cone_sources(w0: __m256i, w1: __m256i) -> [[__m256i; 2]; 3] {
    let x = _mm256_permute2x128_si256::<0x21>(w0, w1);
    [
        [_mm256_permute2x128_si256::<0x00>(w0, w0), w0],
        [x, x],
        [w1, _mm256_permute2x128_si256::<0x11>(w1, w1)],
    ]
}
