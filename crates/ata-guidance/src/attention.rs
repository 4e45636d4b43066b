use ndarray::ArrayViewD;

use crate::blend::background_row;
use crate::frame::check_size;
use crate::kernels;
use crate::{GuidanceError, GuideOutcome, Mask, MaskOutcome, NotApplicable, RgbFrame};

/// Below this population standard deviation a grid counts as constant.
const MIN_STD: f64 = 1e-12;

/// A head-averaged attention grid `rows x cols` (row-major patch order) from the last query token
/// to one camera's image tokens.
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionGrid {
    rows: usize,
    cols: usize,
    values: Vec<f64>,
}

impl AttentionGrid {
    /// A `rows x cols` grid; every value must be finite.
    pub fn new(rows: usize, cols: usize, values: Vec<f64>) -> Result<Self, GuidanceError> {
        if rows == 0 || cols == 0 {
            return Err(GuidanceError::new(
                "attention",
                format!("grid must be at least 1x1, got {rows}x{cols}"),
            ));
        }
        if values.len() != rows * cols {
            return Err(GuidanceError::new(
                "attention",
                format!(
                    "expected {} values for a {rows}x{cols} grid, got {}",
                    rows * cols,
                    values.len()
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(GuidanceError::new(
                "attention",
                format!("entry {} (row {}, col {}) is {}", i, i / cols, i % cols, values[i]),
            ));
        }
        Ok(Self { rows, cols, values })
    }

    /// Per-head grids `heads x rows x cols`, row-major, averaged over heads.
    pub fn from_heads<T: Copy + Into<f64>>(
        heads: usize,
        rows: usize,
        cols: usize,
        values: &[T],
    ) -> Result<Self, GuidanceError> {
        let cells = rows * cols;
        if heads == 0 || values.len() != heads * cells {
            return Err(GuidanceError::new(
                "attention",
                format!(
                    "expected {} values for {heads} heads x {rows}x{cols}, got {}",
                    heads * cells,
                    values.len()
                ),
            ));
        }
        if let Some(i) = values.iter().position(|v| !(*v).into().is_finite()) {
            let (h, cell) = (i / cells.max(1), i % cells.max(1));
            return Err(GuidanceError::new(
                "attention",
                format!(
                    "entry (head {h}, row {}, col {}) is {}",
                    cell / cols.max(1),
                    cell % cols.max(1),
                    values[i].into()
                ),
            ));
        }
        let mut mean = vec![0.0f64; cells];
        for head in values.chunks_exact(cells.max(1)) {
            for (m, v) in mean.iter_mut().zip(head) {
                *m += (*v).into();
            }
        }
        let scale = 1.0 / heads as f64;
        mean.iter_mut().for_each(|m| *m *= scale);
        Self::new(rows, cols, mean)
    }

    /// From an array of shape `(rows, cols)` or `(heads, rows, cols)`.
    pub fn from_array<T: Copy + Into<f64>>(
        array: ArrayViewD<'_, T>,
    ) -> Result<Self, GuidanceError> {
        let contiguous: Vec<T> = array.iter().copied().collect();
        match *array.shape() {
            [rows, cols] => Self::from_heads(1, rows, cols, &contiguous),
            [heads, rows, cols] => Self::from_heads(heads, rows, cols, &contiguous),
            ref other => Err(GuidanceError::new(
                "attention",
                format!("shape must be (gh, gw) or (heads, gh, gw), got {other:?}"),
            )),
        }
    }

    /// Grid rows (patch rows).
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Grid columns (patch columns).
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Row-major values.
    pub fn values(&self) -> &[f64] {
        &self.values
    }

    /// `sigmoid((x - mean) / std)` per cell, with the population standard deviation, or why not
    /// when the grid is constant.
    pub fn normalized(&self) -> Result<Vec<f32>, NotApplicable> {
        let n = self.values.len() as f64;
        let mean = self.values.iter().sum::<f64>() / n;
        let var = self.values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        let std = var.sqrt();
        if std < MIN_STD {
            return Err(NotApplicable::ConstantAttention { std });
        }
        let inv_std = 1.0 / std;
        Ok(self.values.iter().map(|v| sigmoid(((v - mean) * inv_std) as f32)).collect())
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Source taps of one output coordinate: `(i0, i1, weight of i1)`.
type Tap = (usize, usize, f32);

/// Bilinear taps with half-pixel centres, as `torch.nn.functional.interpolate(mode="bilinear",
/// align_corners=False)`: `x = max((d + 0.5) · src / dst − 0.5, 0)`, edges clamped.
fn bilinear_taps(src: usize, dst: usize) -> Vec<Tap> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|d| {
            let x = ((d as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (x.floor() as usize).min(src - 1);
            let i1 = (i0 + 1).min(src - 1);
            (i0, i1, (x - i0 as f64) as f32)
        })
        .collect()
}

/// Reusable attention-mask builder: keeps the interpolation taps and scratch rows between calls
/// (a controller sends the same sizes every step).
#[derive(Default)]
pub struct AttentionMasker {
    /// (grid rows, grid cols, width, height) the taps were computed for.
    key: (usize, usize, u32, u32),
    /// Horizontal taps as separate arrays (first source column, second, weight) for the
    /// vectorised gather.
    col_taps: (Vec<u32>, Vec<u32>, Vec<f32>),
    row_taps: Vec<Tap>,
    /// The grid interpolated along rows: `grid rows x width`.
    rows: Vec<f32>,
    /// `rows` once per channel in Q14, and twice the difference to the next grid row.
    rows3: Vec<u16>,
    diffs3: Vec<i16>,
}

impl AttentionMasker {
    /// A builder with empty scratch buffers.
    pub fn new() -> Self {
        Self::default()
    }

    /// The attention mask for a `width x height` frame (see [`attention_mask`]).
    pub fn mask(
        &mut self,
        grid: &AttentionGrid,
        width: u32,
        height: u32,
    ) -> Result<MaskOutcome, GuidanceError> {
        check_size(width, height)?;
        let cells = match grid.normalized() {
            Ok(cells) => cells,
            Err(reason) => return Ok(MaskOutcome::NotApplicable(reason)),
        };
        self.horizontal_pass(grid, &cells, width, height);
        let w = width as usize;
        let mut out = vec![0.0f32; w * height as usize];
        for (m, &(y0, y1, t)) in out.chunks_exact_mut(w).zip(&self.row_taps) {
            kernels::lerp_row(m, &self.rows[y0 * w..][..w], &self.rows[y1 * w..][..w], t);
        }
        Ok(MaskOutcome::Applied(Mask::from_trusted(width, height, out)))
    }

    /// Attention guidance in one pass, the fast path: blends `frame` row by row as the mask is
    /// interpolated (16-bit fixed point, Q14 weights), without materialising the f32 mask.
    /// Within one level per channel of [`Self::mask`] followed by [`crate::blend`].
    pub fn guide(
        &mut self,
        grid: &AttentionGrid,
        frame: &mut RgbFrame,
        bg: [u8; 3],
    ) -> Result<GuideOutcome, GuidanceError> {
        let (width, height) = (frame.width(), frame.height());
        let cells = match grid.normalized() {
            Ok(cells) => cells,
            Err(reason) => return Ok(GuideOutcome::NotApplicable(reason)),
        };
        self.horizontal_pass(grid, &cells, width, height);
        // Each interpolated grid row once per channel in Q14 and twice its difference to the
        // next row: an output row is then one fused lerp-and-blend pass with no spreading.
        let (w, n3, last) = (width as usize, width as usize * 3, grid.rows - 1);
        let mut q = vec![0u16; w];
        self.rows3.resize(grid.rows * n3, 0);
        for (row, row3) in self.rows.chunks_exact(w).zip(self.rows3.chunks_exact_mut(n3)) {
            kernels::to_q14(&mut q, row);
            kernels::spread3(row3, &q);
        }
        self.diffs3.resize(self.rows3.len(), 0);
        for (g, d) in self.diffs3.chunks_exact_mut(n3).enumerate() {
            let next = (g + 1).min(last);
            kernels::double_diff(d, &self.rows3[next * n3..][..n3], &self.rows3[g * n3..][..n3]);
        }
        let bg_row = background_row(width as usize, bg);
        let pixel_rows = frame.as_bytes_mut().chunks_exact_mut(n3);
        for (px, &(y0, _, t)) in pixel_rows.zip(&self.row_taps) {
            let t15 = (t * 32768.0).min(32767.0) as i16;
            let (a, d2) = (&self.rows3[y0 * n3..][..n3], &self.diffs3[y0 * n3..][..n3]);
            kernels::blend_channels_lerp_q14(px, a, d2, t15, &bg_row);
        }
        Ok(GuideOutcome::Applied)
    }

    /// Interpolates the normalised grid along rows into `self.rows` (`grid.rows x width`).
    fn horizontal_pass(&mut self, grid: &AttentionGrid, cells: &[f32], width: u32, height: u32) {
        let w = width as usize;
        let key = (grid.rows, grid.cols, width, height);
        if self.key != key {
            let taps = bilinear_taps(grid.cols, w);
            self.col_taps = (
                taps.iter().map(|&(x0, _, _)| x0 as u32).collect(),
                taps.iter().map(|&(_, x1, _)| x1 as u32).collect(),
                taps.iter().map(|&(_, _, t)| t).collect(),
            );
            self.row_taps = bilinear_taps(grid.rows, height as usize);
            self.key = key;
        }
        self.rows.resize(grid.rows * w, 0.0);
        let (i0, i1, t) = &self.col_taps;
        for (grid_row, row) in cells.chunks_exact(grid.cols).zip(self.rows.chunks_exact_mut(w)) {
            kernels::gather_lerp(row, grid_row, i0, i1, t);
        }
    }
}

/// The attention-guided mask (paper Eq. M_attn): z-score the grid with the population standard
/// deviation, sigmoid, then bilinear upsampling to `width x height` with half-pixel centres.
///
/// A constant grid gives [`MaskOutcome::NotApplicable`].
pub fn attention_mask(
    grid: &AttentionGrid,
    width: u32,
    height: u32,
) -> Result<MaskOutcome, GuidanceError> {
    AttentionMasker::new().mask(grid, width, height)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Direct transcription of torch's bilinear `align_corners=False` sampling.
    fn torch_bilinear(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f32> {
        let coord = |d: usize, s: usize, n: usize| {
            let x = ((d as f64 + 0.5) * s as f64 / n as f64 - 0.5).max(0.0);
            let i0 = (x.floor() as usize).min(s - 1);
            let i1 = (i0 + 1).min(s - 1);
            (i0, i1, x - i0 as f64)
        };
        let mut out = Vec::with_capacity(dw * dh);
        for r in 0..dh {
            let (y0, y1, ly) = coord(r, sh, dh);
            for c in 0..dw {
                let (x0, x1, lx) = coord(c, sw, dw);
                let at = |y: usize, x: usize| src[y * sw + x] as f64;
                let top = at(y0, x0) * (1.0 - lx) + at(y0, x1) * lx;
                let bot = at(y1, x0) * (1.0 - lx) + at(y1, x1) * lx;
                out.push((top * (1.0 - ly) + bot * ly) as f32);
            }
        }
        out
    }

    fn grid(rows: usize, cols: usize, seed: u64) -> AttentionGrid {
        let mut s = seed;
        let values = (0..rows * cols)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect();
        AttentionGrid::new(rows, cols, values).unwrap()
    }

    #[test]
    fn upsampling_matches_torch_bilinear() {
        for (rows, cols, w, h) in
            [(16, 16, 224, 224), (8, 8, 640, 480), (16, 16, 7, 5), (3, 5, 31, 17)]
        {
            let g = grid(rows, cols, 7);
            let cells = g.normalized().unwrap();
            let expected = torch_bilinear(&cells, cols, rows, w, h);
            let mask = attention_mask(&g, w as u32, h as u32).unwrap();
            let mask = mask.mask().unwrap();
            let worst = mask
                .values()
                .iter()
                .zip(&expected)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-5, "{rows}x{cols} -> {w}x{h}: max diff {worst}");
        }
    }

    #[test]
    fn fused_guide_is_within_one_level_of_mask_then_blend() {
        for (rows, cols, w, h) in [(16, 16, 224, 224), (8, 8, 64, 48), (7, 9, 37, 23)] {
            let g = grid(rows, cols, 11);
            let data: Vec<u8> = (0..w * h * 3).map(|i| (i * 13 % 256) as u8).collect();
            let mut fused = RgbFrame::new(w, h, data.clone()).unwrap();
            let mut masker = AttentionMasker::new();
            assert_eq!(
                masker.guide(&g, &mut fused, [128, 100, 90]).unwrap(),
                GuideOutcome::Applied
            );
            let mut separate = RgbFrame::new(w, h, data).unwrap();
            let mask = masker.mask(&g, w, h).unwrap();
            crate::blend(&mut separate, mask.mask().unwrap(), [128, 100, 90]).unwrap();
            let worst =
                fused.as_bytes().iter().zip(separate.as_bytes()).map(|(a, b)| a.abs_diff(*b)).max();
            assert!(worst <= Some(1), "{rows}x{cols} -> {w}x{h}: {worst:?}");
        }
    }

    #[test]
    fn constant_grid_is_not_applicable() {
        let g = AttentionGrid::new(4, 4, vec![0.25; 16]).unwrap();
        let out = attention_mask(&g, 10, 10).unwrap();
        assert!(matches!(out, MaskOutcome::NotApplicable(NotApplicable::ConstantAttention { .. })));
    }

    #[test]
    fn non_finite_entry_names_the_grid() {
        let mut v = vec![0.1; 6];
        v[4] = f64::NAN;
        let err = AttentionGrid::new(2, 3, v).unwrap_err();
        assert_eq!(err.field, "attention");
        assert!(err.reason.contains("row 1, col 1"), "{}", err.reason);
        let err =
            AttentionGrid::from_heads(2, 1, 2, &[0.1f32, 0.2, f32::INFINITY, 0.3]).unwrap_err();
        assert!(err.reason.contains("head 1"), "{}", err.reason);
    }

    #[test]
    fn heads_are_averaged() {
        let g = AttentionGrid::from_heads(2, 1, 2, &[1.0f32, 3.0, 3.0, 5.0]).unwrap();
        assert_eq!(g.values(), &[2.0, 4.0]);
    }

    #[test]
    fn rejects_bad_shapes() {
        let a = ndarray::ArrayD::<f32>::zeros(ndarray::IxDyn(&[2, 2, 2, 2]));
        assert!(AttentionGrid::from_array(a.view()).is_err());
        assert!(AttentionGrid::new(0, 3, vec![]).is_err());
        assert!(AttentionGrid::new(2, 3, vec![0.0; 5]).is_err());
    }

    proptest! {
        #[test]
        fn mask_is_in_unit_interval(values in prop::collection::vec(-1e3f64..1e3, 12), w in 1u32..40, h in 1u32..40) {
            let g = AttentionGrid::new(3, 4, values).unwrap();
            if let MaskOutcome::Applied(m) = attention_mask(&g, w, h).unwrap() {
                prop_assert!(m.values().iter().all(|v| (0.0..=1.0).contains(v)));
            }
        }

        #[test]
        fn zscore_is_invariant_to_scale_and_shift(values in prop::collection::vec(0.0f64..1.0, 16), scale in 1e-3f64..1e3, shift in -10.0f64..10.0) {
            let a = AttentionGrid::new(4, 4, values.clone()).unwrap();
            let b = AttentionGrid::new(4, 4, values.iter().map(|v| v * scale + shift).collect()).unwrap();
            match (a.normalized(), b.normalized()) {
                (Ok(x), Ok(y)) => {
                    for (p, q) in x.iter().zip(&y) {
                        prop_assert!((p - q).abs() < 1e-4, "{p} vs {q}");
                    }
                }
                (Err(_), _) | (_, Err(_)) => {}
            }
        }
    }
}
