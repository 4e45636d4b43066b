use ndarray::ArrayViewD;

use crate::frame::check_size;
use crate::kernels::{self, SlotOrder};
use crate::{GuidanceError, GuideOutcome, KernelPath, Mask, MaskOutcome, NotApplicable, RgbFrame};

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
        self.normalized_on(KernelPath::current())
    }

    fn normalized_on(&self, path: KernelPath) -> Result<Vec<f32>, NotApplicable> {
        let n = self.values.len() as f64;
        let mean = sum8(self.values.iter().copied()) / n;
        let var = sum8(self.values.iter().map(|v| (v - mean) * (v - mean))) / n;
        let std = var.sqrt();
        if std < MIN_STD {
            return Err(NotApplicable::ConstantAttention { std });
        }
        let inv_std = 1.0 / std;
        let z: Vec<f32> = self.values.iter().map(|v| ((v - mean) * inv_std) as f32).collect();
        let mut out = vec![0.0; z.len()];
        kernels::sigmoid(path, &mut out, &z);
        Ok(out)
    }
}

/// A sum with eight independent accumulators (eight times the throughput of one chain).
fn sum8(values: impl Iterator<Item = f64>) -> f64 {
    let mut acc = [0.0f64; 8];
    for (i, v) in values.enumerate() {
        acc[i % 8] += v;
    }
    acc.iter().sum()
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

/// The fused rows' channel slots: per slot the pixel whose weight it holds (natural order, or
/// an unpack order of [`SlotOrder`]), the same for whole 64-slot blocks (AVX-512) as
/// a first pixel and offsets, and the per-pixel column taps with a padded scratch row.
#[derive(Default)]
struct SlotMap {
    pixel: Vec<u32>,
    first: Vec<u32>,
    idx: Vec<i16>,
    taps: (Vec<i32>, Vec<i32>, Vec<f32>),
    px: Vec<i16>,
}

impl SlotMap {
    fn new(width: usize, order: SlotOrder, col_taps: &(Vec<u32>, Vec<u32>, Vec<f32>)) -> Self {
        let n3 = width * 3;
        let pixel: Vec<u32> = (0..n3).map(|j| (order.channel(j, n3) / 3) as u32).collect();
        let (mut first, mut idx) = (Vec::new(), Vec::new());
        if order == SlotOrder::Unpack64 {
            for block in pixel.chunks_exact(64) {
                let p0 = block.iter().copied().min().unwrap_or(0);
                first.push(p0);
                idx.extend(block.iter().map(|&p| (p - p0) as i16));
            }
        }
        let (i0, i1, t) = col_taps;
        Self {
            pixel,
            first,
            idx,
            taps: (
                i0.iter().map(|&x| x as i32).collect(),
                i1.iter().map(|&x| x as i32).collect(),
                t.clone(),
            ),
            px: vec![0; width + 32],
        }
    }
}

impl Default for AttentionMasker {
    fn default() -> Self {
        Self::new()
    }
}

/// Reusable attention-mask builder: keeps the interpolation taps and scratch rows between calls
/// (a controller sends the same sizes every step).
pub struct AttentionMasker {
    /// (grid rows, grid cols, width, height) the taps were computed for.
    key: (usize, usize, u32, u32),
    /// Horizontal taps as separate arrays (first source column, second, weight) for the
    /// vectorised gather.
    col_taps: (Vec<u32>, Vec<u32>, Vec<f32>),
    row_taps: Vec<Tap>,
    /// The grid interpolated along rows: `grid rows x width`.
    rows: Vec<f32>,
    /// `rows` once per channel in Q15, and the difference to the next grid row.
    rows3: Vec<i16>,
    diffs3: Vec<i16>,
    /// The background over one row of channels, for `bg_key = (bg, width)`.
    bg_row: Vec<i16>,
    bg_key: ([u8; 3], u32),
    /// One pixel row, for the in-place path.
    scratch: Vec<u8>,
    /// Where each channel slot of the fused rows takes its weight from.
    slots: SlotMap,
    /// The kernels this masker runs on.
    path: KernelPath,
    /// The order of the fused rows' channel slots.
    order: SlotOrder,
}

impl AttentionMasker {
    /// A builder with empty scratch buffers, on the kernels of [`KernelPath::current`].
    pub fn new() -> Self {
        Self::on(KernelPath::current())
    }

    /// A builder on the kernels of `path`, if this CPU can run them.
    pub fn with_kernel_path(path: KernelPath) -> Result<Self, GuidanceError> {
        Ok(Self::on(path.require_supported()?))
    }

    /// The kernels this builder runs on.
    pub fn kernel_path(&self) -> KernelPath {
        self.path
    }

    fn on(path: KernelPath) -> Self {
        Self {
            key: (0, 0, 0, 0),
            col_taps: Default::default(),
            row_taps: Vec::new(),
            rows: Vec::new(),
            rows3: Vec::new(),
            diffs3: Vec::new(),
            bg_row: Vec::new(),
            bg_key: ([0; 3], 0),
            scratch: Vec::new(),
            slots: SlotMap::default(),
            path,
            order: SlotOrder::of(path),
        }
    }

    /// The attention mask for a `width x height` frame (see [`attention_mask`]).
    pub fn mask(
        &mut self,
        grid: &AttentionGrid,
        width: u32,
        height: u32,
    ) -> Result<MaskOutcome, GuidanceError> {
        check_size(width, height)?;
        let cells = match grid.normalized_on(self.path) {
            Ok(cells) => cells,
            Err(reason) => return Ok(MaskOutcome::NotApplicable(reason)),
        };
        self.horizontal_pass(grid, &cells, width, height);
        let w = width as usize;
        let mut out = vec![0.0f32; w * height as usize];
        for (m, &(y0, y1, t)) in out.chunks_exact_mut(w).zip(&self.row_taps) {
            kernels::lerp_row(
                self.path,
                m,
                &self.rows[y0 * w..][..w],
                &self.rows[y1 * w..][..w],
                t,
            );
        }
        Ok(MaskOutcome::Applied(Mask::from_trusted(width, height, out)))
    }

    /// Attention guidance in one pass, the fast path: blends `frame` row by row as the mask is
    /// interpolated (16-bit fixed point, Q15 weights), without materialising the f32 mask.
    /// Within one level per channel of [`Self::mask`] followed by [`crate::blend`] (both are
    /// within 0.5 + 0.03 of the exact blend).
    pub fn guide(
        &mut self,
        grid: &AttentionGrid,
        frame: &mut RgbFrame,
        bg: [u8; 3],
    ) -> Result<GuideOutcome, GuidanceError> {
        if let Err(reason) = self.prepare(grid, frame.width(), frame.height(), bg) {
            return Ok(GuideOutcome::NotApplicable(reason));
        }
        let n3 = frame.width() as usize * 3;
        let mut scratch = std::mem::take(&mut self.scratch);
        for (i, px) in frame.as_bytes_mut().chunks_mut(n3 * crate::frame::IN_PLACE_ROWS).enumerate()
        {
            scratch.clear();
            scratch.extend_from_slice(px);
            self.guide_rows(i * crate::frame::IN_PLACE_ROWS, &scratch, px);
        }
        self.scratch = scratch;
        Ok(GuideOutcome::Applied)
    }

    /// Like [`Self::guide`], but leaves `frame` untouched and writes the guided frame into `out`
    /// (resized to the frame's byte length; a copy of `frame` when guidance does not apply).
    /// Reusing `out` across calls avoids both the allocation and the separate copy.
    pub fn guide_into(
        &mut self,
        grid: &AttentionGrid,
        frame: &RgbFrame,
        bg: [u8; 3],
        out: &mut Vec<u8>,
    ) -> Result<GuideOutcome, GuidanceError> {
        if let Err(reason) = self.prepare(grid, frame.width(), frame.height(), bg) {
            out.clear();
            out.extend_from_slice(frame.as_bytes());
            return Ok(GuideOutcome::NotApplicable(reason));
        }
        out.resize(frame.as_bytes().len(), 0);
        self.guide_rows(0, frame.as_bytes(), out);
        Ok(GuideOutcome::Applied)
    }

    /// Normalises and interpolates the grid along rows, then stores each interpolated grid row
    /// once per channel in Q15 with its difference to the next row: an output row is then one
    /// fused lerp-and-blend pass with no spreading.
    fn prepare(
        &mut self,
        grid: &AttentionGrid,
        width: u32,
        height: u32,
        bg: [u8; 3],
    ) -> Result<(), NotApplicable> {
        let cells = grid.normalized_on(self.path)?;
        let n3 = width as usize * 3;
        let key = (grid.rows, grid.cols, width, height);
        if self.key != key || self.slots.pixel.len() != n3 {
            self.set_taps(grid, width, height);
            self.slots = SlotMap::new(width as usize, self.order, &self.col_taps);
        }
        self.rows3.resize(grid.rows * n3, 0);
        let m = &mut self.slots;
        let (i0, i1, t) = &m.taps;
        for (row, row3) in cells.chunks_exact(grid.cols).zip(self.rows3.chunks_exact_mut(n3)) {
            kernels::lerp_q15_row(self.path, &mut m.px[..width as usize], row, i0, i1, t);
            kernels::spread_slots(self.path, row3, &m.px, &m.pixel, &m.first, &m.idx, self.order);
        }
        let last = grid.rows - 1;
        self.diffs3.resize(self.rows3.len(), 0);
        for (g, d) in self.diffs3.chunks_exact_mut(n3).enumerate() {
            let next = (g + 1).min(last);
            kernels::diff_i16(
                self.path,
                d,
                &self.rows3[next * n3..][..n3],
                &self.rows3[g * n3..][..n3],
            );
        }
        if self.bg_key != (bg, width) || self.bg_row.len() != n3 {
            self.bg_row =
                (0..n3).map(|j| self.order.channel(j, n3)).map(|c| i16::from(bg[c % 3])).collect();
            self.bg_key = (bg, width);
        }
        Ok(())
    }

    /// `dst` = the pixel rows of `src` from row `first` on blended with their interpolated
    /// mask rows.
    fn guide_rows(&self, first: usize, src: &[u8], dst: &mut [u8]) {
        let taps = &self.row_taps[first.min(self.row_taps.len())..];
        let (rows3, diffs3, bg) = (&self.rows3, &self.diffs3, &self.bg_row);
        kernels::lerp_blend_rows(self.path, dst, src, rows3, diffs3, taps, bg, self.order);
    }

    /// Interpolates the normalised grid along rows into `self.rows` (`grid.rows x width`).
    fn horizontal_pass(&mut self, grid: &AttentionGrid, cells: &[f32], width: u32, height: u32) {
        let w = width as usize;
        if self.key != (grid.rows, grid.cols, width, height) {
            self.set_taps(grid, width, height);
        }
        self.rows.resize(grid.rows * w, 0.0);
        let (i0, i1, t) = &self.col_taps;
        for (grid_row, row) in cells.chunks_exact(grid.cols).zip(self.rows.chunks_exact_mut(w)) {
            kernels::gather_lerp(self.path, row, grid_row, i0, i1, t);
        }
    }

    /// The bilinear taps for this grid and frame size (the slot map is then stale).
    fn set_taps(&mut self, grid: &AttentionGrid, width: u32, height: u32) {
        let taps = bilinear_taps(grid.cols, width as usize);
        self.col_taps = (
            taps.iter().map(|&(x0, _, _)| x0 as u32).collect(),
            taps.iter().map(|&(_, x1, _)| x1 as u32).collect(),
            taps.iter().map(|&(_, _, t)| t).collect(),
        );
        self.row_taps = bilinear_taps(grid.rows, height as usize);
        self.slots = SlotMap::default();
        self.key = (grid.rows, grid.cols, width, height);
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
            for path in KernelPath::supported() {
                let cells = g.normalized_on(path).unwrap();
                let expected = torch_bilinear(&cells, cols, rows, w, h);
                let mut masker = AttentionMasker::with_kernel_path(path).unwrap();
                let mask = masker.mask(&g, w as u32, h as u32).unwrap();
                let mask = mask.mask().unwrap();
                let worst = mask
                    .values()
                    .iter()
                    .zip(&expected)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                assert!(worst < 1e-5, "{path}: {rows}x{cols} -> {w}x{h}: max diff {worst}");
            }
        }
    }

    #[test]
    fn fused_guide_is_within_one_level_of_mask_then_blend() {
        for (rows, cols, w, h) in [(16, 16, 224, 224), (8, 8, 64, 48), (7, 9, 37, 23)] {
            let g = grid(rows, cols, 11);
            let data: Vec<u8> = (0..w * h * 3).map(|i| (i * 13 % 256) as u8).collect();
            for path in KernelPath::supported() {
                let mut fused = RgbFrame::new(w, h, data.clone()).unwrap();
                let mut masker = AttentionMasker::with_kernel_path(path).unwrap();
                assert_eq!(
                    masker.guide(&g, &mut fused, [128, 100, 90]).unwrap(),
                    GuideOutcome::Applied
                );
                let mut separate = RgbFrame::new(w, h, data.clone()).unwrap();
                let mask = masker.mask(&g, w, h).unwrap();
                crate::blend(&mut separate, mask.mask().unwrap(), [128, 100, 90]).unwrap();
                let worst = fused
                    .as_bytes()
                    .iter()
                    .zip(separate.as_bytes())
                    .map(|(a, b)| a.abs_diff(*b))
                    .max();
                assert!(worst <= Some(1), "{path}: {rows}x{cols} -> {w}x{h}: {worst:?}");
            }
        }
    }

    /// The fused path is the rounded exact blend of the exact (f64) bilinear mask, and every
    /// layout / kernel choice and both entry points give the same bytes.
    #[test]
    fn fused_guide_is_the_rounded_exact_blend() {
        for (rows, cols, w, h, seed) in [
            (16, 16, 224, 224, 1),
            (16, 16, 31, 9, 2),
            (8, 8, 64, 48, 3),
            (7, 9, 37, 23, 4),
            (24, 24, 50, 40, 5),
            (1, 1, 3, 2, 6),
            (2, 3, 1, 1, 7),
        ] {
            let g = if rows * cols == 1 {
                AttentionGrid::new(1, 2, vec![0.0, 1.0]).unwrap()
            } else {
                grid(rows, cols, seed)
            };
            let cells = g.normalized().unwrap();
            let exact_mask = torch_bilinear(&cells, g.cols(), g.rows(), w, h);
            let bg = [128, 37, 250];
            let data: Vec<u8> = (0..w * h * 3).map(|i| (i * 29 % 256) as u8).collect();
            let src = RgbFrame::new(w as u32, h as u32, data.clone()).unwrap();
            let mut first: Option<(KernelPath, Vec<u8>)> = None;
            for path in KernelPath::supported() {
                let mut masker = AttentionMasker::with_kernel_path(path).unwrap();
                let mut out = Vec::new();
                let outcome = masker.guide_into(&g, &src, bg, &mut out).unwrap();
                assert_eq!(outcome, GuideOutcome::Applied);
                for (i, &got) in out.iter().enumerate() {
                    let m = f64::from(exact_mask[i / 3]);
                    let (o, b) = (f64::from(data[i]), f64::from(bg[i % 3]));
                    let exact = b + m * (o - b);
                    assert!(
                        (f64::from(got) - exact).abs() <= 0.5 + 0.03,
                        "{path}: {rows}x{cols} -> {w}x{h} channel {i}: {got} vs {exact}"
                    );
                }
                let mut in_place = src.clone();
                masker.guide(&g, &mut in_place, bg).unwrap();
                assert!(in_place.as_bytes() == &out[..], "{path}: in place");
                for order in [SlotOrder::Natural, SlotOrder::Unpack32, SlotOrder::Unpack64] {
                    let mut other = AttentionMasker { order, ..AttentionMasker::on(path) };
                    let mut out2 = Vec::new();
                    other.guide_into(&g, &src, bg, &mut out2).unwrap();
                    assert!(
                        out2 == out,
                        "{path} {order:?}: {rows}x{cols} -> {w}x{h}: orders disagree"
                    );
                }
                match &first {
                    None => first = Some((path, out)),
                    Some((p0, out0)) => assert!(
                        out0 == &out,
                        "{path} and {p0} disagree on {rows}x{cols} -> {w}x{h}"
                    ),
                }
            }
        }
        let flat = AttentionGrid::new(2, 2, vec![0.5; 4]).unwrap();
        let src = RgbFrame::filled(5, 4, [9, 8, 7]).unwrap();
        let mut out = vec![1, 2, 3];
        let outcome = AttentionMasker::new().guide_into(&flat, &src, [128; 3], &mut out).unwrap();
        assert!(matches!(outcome, GuideOutcome::NotApplicable(_)));
        assert_eq!(&out[..], src.as_bytes());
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
