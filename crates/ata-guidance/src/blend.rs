use crate::{GuidanceError, KernelPath, Mask, RgbFrame, kernels};

/// The paper's neutral gray background.
pub const DEFAULT_BACKGROUND: [u8; 3] = [128, 128, 128];

/// In place: `o' = o · M + (1 − M) · bg` per channel, rounded to nearest and clamped to
/// 0..=255. The arithmetic is 16-bit fixed point with the mask in Q15: the result is the exactly
/// rounded value except within 0.03 of a tie, and never more than 1 away.
pub fn blend(frame: &mut RgbFrame, mask: &Mask, bg: [u8; 3]) -> Result<(), GuidanceError> {
    check_same_size(frame, mask)?;
    let mut rows = RowBlender::new(KernelPath::current(), frame.width() as usize, bg);
    let row_bytes = frame.width() as usize * 3;
    for (px, m) in frame.as_bytes_mut().chunks_exact_mut(row_bytes).zip(mask.rows()) {
        rows.blend_row(px, m);
    }
    Ok(())
}

/// Like [`blend`], writing into `out` (resized as needed) and leaving `frame` untouched.
pub fn blend_into(
    frame: &RgbFrame,
    mask: &Mask,
    bg: [u8; 3],
    out: &mut Vec<u8>,
) -> Result<(), GuidanceError> {
    out.clear();
    out.extend_from_slice(frame.as_bytes());
    let mut copy = RgbFrame::new(frame.width(), frame.height(), std::mem::take(out))?;
    blend(&mut copy, mask, bg)?;
    *out = copy.into_bytes();
    Ok(())
}

/// Scratch for blending one row at a time from f32 mask rows.
pub(crate) struct RowBlender {
    path: KernelPath,
    bg: Vec<i16>,
    weights: Vec<u16>,
    weights3: Vec<u16>,
}

impl RowBlender {
    pub(crate) fn new(path: KernelPath, width: usize, bg: [u8; 3]) -> Self {
        Self {
            path,
            bg: background_row(width, bg),
            weights: vec![0; width],
            weights3: vec![0; width * 3],
        }
    }

    /// Blends one row of interleaved pixels with its mask row.
    pub(crate) fn blend_row(&mut self, pixels: &mut [u8], mask: &[f32]) {
        kernels::to_q15(self.path, &mut self.weights, mask);
        kernels::spread3(self.path, &mut self.weights3, &self.weights);
        kernels::blend_channels(self.path, pixels, &self.weights3, &self.bg);
    }
}

/// The background colour repeated over one row of interleaved channels.
pub(crate) fn background_row(width: usize, bg: [u8; 3]) -> Vec<i16> {
    (0..width * 3).map(|i| i16::from(bg[i % 3])).collect()
}

fn check_same_size(frame: &RgbFrame, mask: &Mask) -> Result<(), GuidanceError> {
    if (frame.width(), frame.height()) != (mask.width(), mask.height()) {
        return Err(GuidanceError::new(
            "mask",
            format!(
                "mask is {}x{} but the image is {}x{}",
                mask.width(),
                mask.height(),
                frame.width(),
                frame.height()
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn identity_mask_keeps_frame(w in 1u32..20, h in 1u32..20, seed in any::<u8>()) {
            let data: Vec<u8> = (0..w * h * 3).map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed)).collect();
            let mut f = RgbFrame::new(w, h, data.clone()).unwrap();
            blend(&mut f, &Mask::ones(w, h), [1, 2, 3]).unwrap();
            prop_assert_eq!(f.as_bytes(), &data[..]);
        }

        #[test]
        fn matches_formula(o in any::<u8>(), m in 0.0f32..=1.0, bg in any::<u8>()) {
            let mut f = RgbFrame::new(1, 1, vec![o; 3]).unwrap();
            blend(&mut f, &Mask::new(1, 1, vec![m]).unwrap(), [bg; 3]).unwrap();
            let exact = f64::from(o) * f64::from(m) + (1.0 - f64::from(m)) * f64::from(bg);
            prop_assert!((f64::from(f.as_bytes()[0]) - exact).abs() <= 0.5 + 0.03);
        }
    }

    #[test]
    fn zero_mask_gives_background_and_sizes_must_match() {
        let mut f = RgbFrame::filled(3, 2, [200, 10, 50]).unwrap();
        blend(&mut f, &Mask::new(3, 2, vec![0.0; 6]).unwrap(), DEFAULT_BACKGROUND).unwrap();
        assert!(f.as_bytes().iter().all(|&v| v == 128));
        let e = blend(&mut f, &Mask::ones(2, 3), DEFAULT_BACKGROUND).unwrap_err();
        assert!(e.reason.contains("2x3"));
        let mut out = Vec::new();
        let src = RgbFrame::filled(2, 2, [0, 255, 100]).unwrap();
        blend_into(&src, &Mask::new(2, 2, vec![0.5; 4]).unwrap(), [100, 100, 100], &mut out)
            .unwrap();
        assert_eq!(&out[..3], &[50, 178, 100]);
    }
}
