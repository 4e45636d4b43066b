use crate::{GuidanceError, Mask, RgbFrame, kernels};

/// The paper's neutral gray background.
pub const DEFAULT_BACKGROUND: [u8; 3] = [128, 128, 128];

/// In place: `o' = o · M + (1 − M) · bg` per channel, rounded to nearest (ties to even) and
/// clamped to 0..=255.
pub fn blend(frame: &mut RgbFrame, mask: &Mask, bg: [u8; 3]) -> Result<(), GuidanceError> {
    check_same_size(frame, mask)?;
    let width = frame.width() as usize;
    let bg_row = background_row(width, bg);
    let mut weights = vec![0.0f32; width * 3];
    for (px, m) in frame.as_bytes_mut().chunks_exact_mut(width * 3).zip(mask.rows()) {
        kernels::spread3(&mut weights, m);
        kernels::blend_channels(px, &weights, &bg_row);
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

/// The background colour repeated over one row of interleaved channels.
pub(crate) fn background_row(width: usize, bg: [u8; 3]) -> Vec<f32> {
    (0..width * 3).map(|i| f32::from(bg[i % 3])).collect()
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
            prop_assert!((f64::from(f.as_bytes()[0]) - exact).abs() <= 0.5 + 1e-3);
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
