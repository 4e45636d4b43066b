use nalgebra::Vector3;

use crate::KernelPath;
use crate::error::require_finite;
use crate::frame::check_size;
use crate::kernels;
use crate::{
    EefPose, GuidanceError, GuideOutcome, Mask, MaskOutcome, NotApplicable, PinholeCamera, RgbFrame,
};

/// Projected directions shorter than this many pixels are degenerate.
const MIN_DIRECTION_PX: f64 = 1e-6;
/// Pixels closer than 1e-6 px to the projected base are the base pixel itself (`M = 1`): the
/// angle is undefined there, and projection round-off must not turn it into 0.
const BASE_RADIUS_SQ: f32 = 1e-12;

/// The cone of the action-guided strategy: which tool axis points forward, how far ahead to look
/// and how wide the cone opens.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionCone {
    tool_axis: Vector3<f64>,
    z_depth: f64,
    alpha_deg: f64,
}

impl ActionCone {
    /// The paper's default opening angle, degrees.
    pub const DEFAULT_ALPHA_DEG: f64 = 150.0;

    /// A validated cone: `tool_axis` finite and non-zero (it is normalised), `z_depth > 0`
    /// metres, `alpha_deg` in `(0, 360]`.
    pub fn new(tool_axis: [f64; 3], z_depth: f64, alpha_deg: f64) -> Result<Self, GuidanceError> {
        for v in tool_axis {
            require_finite("tool_axis", v)?;
        }
        let axis = Vector3::from(tool_axis);
        let norm = axis.norm();
        if norm < 1e-9 {
            return Err(GuidanceError::new("tool_axis", "must be a non-zero vector"));
        }
        require_finite("z_depth", z_depth)?;
        if z_depth <= 0.0 {
            return Err(GuidanceError::new(
                "z_depth",
                format!("must be > 0 metres, got {z_depth}"),
            ));
        }
        require_finite("alpha_deg", alpha_deg)?;
        if !(alpha_deg > 0.0 && alpha_deg <= 360.0) {
            return Err(GuidanceError::new(
                "alpha_deg",
                format!("must be in (0, 360] degrees, got {alpha_deg}"),
            ));
        }
        Ok(Self { tool_axis: axis / norm, z_depth, alpha_deg })
    }

    /// A cone along the tool's +z axis with the paper's 150° opening.
    pub fn along_z(z_depth: f64) -> Result<Self, GuidanceError> {
        Self::new([0.0, 0.0, 1.0], z_depth, Self::DEFAULT_ALPHA_DEG)
    }

    /// Unit tool axis in the end-effector frame.
    pub fn tool_axis(&self) -> [f64; 3] {
        self.tool_axis.into()
    }

    /// Look-ahead length, metres.
    pub fn z_depth(&self) -> f64 {
        self.z_depth
    }

    /// Full opening angle, degrees.
    pub fn alpha_deg(&self) -> f64 {
        self.alpha_deg
    }
}

/// The cone on the image plane: base pixel `(u0, v0)` and direction `(du, dv)`, model frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConeProjection {
    /// Projected end-effector position `(u0, v0)`: column, row.
    pub base: (f64, f64),
    /// Projected tip minus base `(du, dv)`.
    pub direction: (f64, f64),
}

/// Projects the base `x` and tip `x + z_depth · R · axis` into the model frame.
pub fn project_cone(
    pose: &EefPose,
    cone: &ActionCone,
    camera: &PinholeCamera,
    width: u32,
    height: u32,
) -> Result<Result<ConeProjection, NotApplicable>, GuidanceError> {
    let base = pose.point().map_err(|e| e.within("eef"))?;
    let rotation = pose.orientation.to_rotation().map_err(|e| e.within("eef"))?;
    let tip = base + rotation * cone.tool_axis * cone.z_depth;
    let base_px = match camera.project(&base, width, height) {
        Ok(p) => p,
        Err(z) => return Ok(Err(NotApplicable::BehindCamera { point: "base", z })),
    };
    let tip_px = match camera.project(&tip, width, height) {
        Ok(p) => p,
        Err(z) => return Ok(Err(NotApplicable::BehindCamera { point: "tip", z })),
    };
    let direction = (tip_px.0 - base_px.0, tip_px.1 - base_px.1);
    let length_px = direction.0.hypot(direction.1);
    if length_px.is_nan() || length_px < MIN_DIRECTION_PX {
        return Ok(Err(NotApplicable::DegenerateDirection { length_px }));
    }
    Ok(Ok(ConeProjection { base: base_px, direction }))
}

/// The action-guided mask (paper Eq. M_act) for a `width x height` model frame: per pixel
/// `ψ = cos∠((u − u0, v − v0), (du, dv))`, `M = max((ψ − cos(α/2)) / (1 − cos(α/2)), 0)`,
/// and `M = 1` at the base pixel itself (within 1e-6 px). Pixel (row r, column c) sits at `(u, v) = (c, r)`.
pub fn action_mask(
    pose: &EefPose,
    cone: &ActionCone,
    camera: &PinholeCamera,
    width: u32,
    height: u32,
) -> Result<MaskOutcome, GuidanceError> {
    check_size(width, height)?;
    let projection = match project_cone(pose, cone, camera, width, height)? {
        Ok(p) => p,
        Err(reason) => return Ok(MaskOutcome::NotApplicable(reason)),
    };
    let path = KernelPath::current();
    Ok(MaskOutcome::Applied(cone_mask(path, &projection, cone.alpha_deg, width, height)))
}

/// Action guidance in one pass, the fast path: blends `frame` row by row as the cone is
/// rasterised, without materialising the f32 mask. Only the columns of each row that can lie
/// inside the cone are computed; the rest is set to `bg`. Within one level per channel of
/// [`action_mask`] followed by [`crate::blend`] (both are within 0.5 + 0.03 of the exact blend).
pub fn action_guide(
    pose: &EefPose,
    cone: &ActionCone,
    camera: &PinholeCamera,
    frame: &mut RgbFrame,
    bg: [u8; 3],
) -> Result<GuideOutcome, GuidanceError> {
    let (width, height) = (frame.width(), frame.height());
    let projection = match project_cone(pose, cone, camera, width, height)? {
        Ok(p) => p,
        Err(reason) => return Ok(GuideOutcome::NotApplicable(reason)),
    };
    let rows = ConeRows::new(KernelPath::current(), &projection, cone.alpha_deg, width, height, bg);
    let chunk = width as usize * 3 * crate::frame::IN_PLACE_ROWS;
    let mut scratch = Vec::with_capacity(chunk);
    for (i, px) in frame.as_bytes_mut().chunks_mut(chunk).enumerate() {
        scratch.clear();
        scratch.extend_from_slice(px);
        rows.guide_rows(i * crate::frame::IN_PLACE_ROWS, &scratch, px);
    }
    Ok(GuideOutcome::Applied)
}

/// Like [`action_guide`], but leaves `frame` untouched and writes the guided frame into `out`
/// (resized to the frame's byte length; a copy of `frame` when guidance does not apply). Reusing
/// `out` across calls avoids both the allocation and the separate copy.
pub fn action_guide_into(
    pose: &EefPose,
    cone: &ActionCone,
    camera: &PinholeCamera,
    frame: &RgbFrame,
    bg: [u8; 3],
    out: &mut Vec<u8>,
) -> Result<GuideOutcome, GuidanceError> {
    let (width, height) = (frame.width(), frame.height());
    let projection = match project_cone(pose, cone, camera, width, height)? {
        Ok(p) => p,
        Err(reason) => {
            out.clear();
            out.extend_from_slice(frame.as_bytes());
            return Ok(GuideOutcome::NotApplicable(reason));
        }
    };
    out.resize(frame.as_bytes().len(), 0);
    let rows = ConeRows::new(KernelPath::current(), &projection, cone.alpha_deg, width, height, bg);
    rows.guide_rows(0, frame.as_bytes(), out);
    Ok(GuideOutcome::Applied)
}

/// Row-by-row fused cone + blend: per row, the column spans that may be inside the cone
/// ([`ConeSpans`]) are blended with the cone weight, the others filled with `bg`.
struct ConeRows {
    raster: ConeRaster,
    /// Per row `(a, b)`: columns `[a, b)` are the inner span (see [`ConeSpans`]).
    spans: Vec<(u32, u32)>,
    inner_is_cone: bool,
    /// The pixel within [`BASE_RADIUS_SQ`] of the base, `(row, column)`, if there is one.
    base_pixel: Option<(usize, usize)>,
    weights: kernels::ConeWeights,
    bg96: [[i16; 32]; 3],
    bg_row: Vec<u8>,
}

impl ConeRows {
    fn new(
        path: KernelPath,
        p: &ConeProjection,
        alpha_deg: f64,
        width: u32,
        height: u32,
        bg: [u8; 3],
    ) -> Self {
        let raster = ConeRaster::new(path, p, alpha_deg, width);
        let half_cos = (alpha_deg.to_radians() / 2.0).cos();
        let (du, dv) = raster.direction;
        let cone_spans = ConeSpans::new(p, alpha_deg, width);
        let mut spans = vec![(0, 0); height as usize];
        cone_spans.rows(path, &mut spans);
        let (c, r) = (p.base.0.round(), p.base.1.round());
        let base_pixel = (c >= 0.0 && r >= 0.0 && c < f64::from(width) && r < f64::from(height))
            .then(|| {
                let (dx, dy) = ((c - p.base.0) as f32, (r - p.base.1) as f32);
                (dx * dx + dy * dy <= BASE_RADIUS_SQ).then_some((r as usize, c as usize))
            })
            .flatten();
        Self {
            spans,
            inner_is_cone: cone_spans.inner_is_cone,
            base_pixel,
            weights: kernels::ConeWeights::new(du, dv, half_cos),
            raster,
            bg96: kernels::background_96(bg),
            bg_row: bg.repeat(width as usize),
        }
    }

    /// `dst` = the rows of `src` from row `first` on, guided; both hold whole rows of
    /// interleaved channels.
    fn guide_rows(&self, first: usize, src: &[u8], dst: &mut [u8]) {
        let frame = kernels::ConeFrame {
            dxs: &self.raster.dxs,
            base_row: self.raster.base_row,
            spans: self.spans.get(first..).unwrap_or_default(),
            first_row: first,
            inner_is_cone: self.inner_is_cone,
            weights: &self.weights,
            bg96: &self.bg96,
            bg_row: &self.bg_row,
        };
        kernels::cone_blend_rows(self.raster.path, &frame, src, dst);
        let n3 = self.bg_row.len();
        if let Some((br, bc)) = self.base_pixel
            && br >= first
            && (br - first + 1) * n3 <= dst.len().min(src.len())
        {
            // M = 1: the pixel itself.
            let at = (br - first) * n3 + 3 * bc;
            dst[at..at + 3].copy_from_slice(&src[at..at + 3]);
        }
    }
}

/// Which columns of a row can have `M > 0`, from the cone's two boundary rays: for
/// `α ≤ 180°` the cone is the wedge `|∠(p, d)| ≤ α/2`, the intersection of two half-planes
/// through the base, so on each row a column interval `[a, b)` (widened by [`SPAN_MARGIN_PX`]);
/// for `α > 180°` the zero set is the mirrored wedge of half-angle `180° − α/2` around `−d`,
/// and `[a, b)` is where `M = 0` for sure (narrowed by the margin).
struct ConeSpans {
    /// Half-plane constraints `k · dx + c · dy ≥ t` on the offset `(dx, dy)` from the base.
    planes: [(f64, f64, f64); 2],
    base: (f64, f64),
    width: usize,
    inner_is_cone: bool,
}

/// Perpendicular margin, pixels, kept between a span boundary and the cone's edge, so that
/// pixels filled with `bg` are strictly outside the cone despite rounding.
const SPAN_MARGIN_PX: f64 = 1.0;

impl ConeSpans {
    fn new(p: &ConeProjection, alpha_deg: f64, width: u32) -> Self {
        let half = alpha_deg.to_radians() / 2.0;
        let dn = p.direction.0.hypot(p.direction.1);
        let (ux, uy) = (p.direction.0 / dn, p.direction.1 / dn);
        let inner_is_cone = half <= std::f64::consts::FRAC_PI_2;
        // The wedge of half-angle `phi` around `(ax, ay)`: cross(e−, p) ≥ 0 and cross(p, e+) ≥ 0
        // with e± the axis rotated by ±phi; cross(a, b) = a.x · b.y − a.y · b.x.
        let (ax, ay, phi, t) = if inner_is_cone {
            (ux, uy, half, -SPAN_MARGIN_PX)
        } else {
            (-ux, -uy, std::f64::consts::PI - half, SPAN_MARGIN_PX)
        };
        let rot =
            |s: f64| (ax * phi.cos() - ay * s * phi.sin(), ax * s * phi.sin() + ay * phi.cos());
        let (em, ep) = (rot(-1.0), rot(1.0));
        Self {
            // cross(e−, p) = e−.x · dy − e−.y · dx; cross(p, e+) = dx · e+.y − dy · e+.x.
            planes: [(-em.1, em.0, t), (ep.1, -ep.0, t)],
            base: p.base,
            width: width as usize,
            inner_is_cone,
        }
    }

    /// Per row `r` of `out`, `(a, b)`: columns `[a, b)` are the inner span.
    fn rows(&self, path: KernelPath, out: &mut [(u32, u32)]) {
        kernels::span_rows(path, out, &self.planes, self.base, self.width as f64);
    }
}

/// Rasterises the soft cone. Offsets from the base are computed in f64, the per-pixel work in
/// f32 so it vectorises.
struct ConeRaster {
    path: KernelPath,
    dxs: Vec<f32>,
    base_row: f64,
    direction: (f32, f32),
    half_cos: f32,
    inv_span: f32,
}

impl ConeRaster {
    fn new(path: KernelPath, p: &ConeProjection, alpha_deg: f64, width: u32) -> Self {
        let half_cos = (alpha_deg.to_radians() / 2.0).cos();
        let dn = p.direction.0.hypot(p.direction.1);
        Self {
            path,
            dxs: (0..width).map(|c| (f64::from(c) - p.base.0) as f32).collect(),
            base_row: p.base.1,
            direction: ((p.direction.0 / dn) as f32, (p.direction.1 / dn) as f32),
            half_cos: half_cos as f32,
            // α = 360° makes 1 − cos(α/2) = 2; α → 0 is excluded by ActionCone::new.
            inv_span: (1.0 / (1.0 - half_cos)) as f32,
        }
    }

    fn fill_row(&self, row: usize, out: &mut [f32]) {
        let dy = (row as f64 - self.base_row) as f32;
        kernels::cone_row(
            self.path,
            out,
            &self.dxs,
            dy,
            self.direction,
            self.half_cos,
            self.inv_span,
            BASE_RADIUS_SQ,
        );
    }
}

fn cone_mask(
    path: KernelPath,
    p: &ConeProjection,
    alpha_deg: f64,
    width: u32,
    height: u32,
) -> Mask {
    let raster = ConeRaster::new(path, p, alpha_deg, width);
    let w = width as usize;
    let mut values = vec![0.0f32; w * height as usize];
    for (r, row) in values.chunks_exact_mut(w).enumerate() {
        raster.fill_row(r, row);
    }
    Mask::from_trusted(width, height, values)
}

#[cfg(test)]
mod tests;
