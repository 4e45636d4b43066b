use image::{ImageBuffer, Rgb};

use crate::RgbFrame;

/// Side of the ablation's Gaussian kernel.
pub const BLUR_KERNEL_SIZE: usize = 9;

/// OpenCV's default sigma for a k-tap kernel: `0.3 · ((k − 1) / 2 − 1) + 0.8` (1.7 for k = 9).
fn opencv_sigma(k: usize) -> f32 {
    0.3 * ((k as f32 - 1.0) * 0.5 - 1.0) + 0.8
}

fn gaussian_kernel(k: usize) -> Vec<f32> {
    let sigma = opencv_sigma(k);
    let half = (k / 2) as f32;
    let taps: Vec<f32> =
        (0..k).map(|i| (-(i as f32 - half).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f32 = taps.iter().sum();
    taps.into_iter().map(|t| t / sum).collect()
}

/// The paper's "Blur" control: a separable 9×9 Gaussian (σ = 1.7, as `cv2.GaussianBlur` with
/// ksize 9 and sigma 0), edges replicated.
pub fn gaussian_blur_9x9(frame: &RgbFrame) -> RgbFrame {
    let (w, h) = (frame.width(), frame.height());
    let buffer: ImageBuffer<Rgb<u8>, Vec<u8>> =
        ImageBuffer::from_raw(w, h, frame.as_bytes().to_vec())
            .unwrap_or_else(|| ImageBuffer::new(w, h));
    let blurred =
        imageproc::filter::separable_filter_equal(&buffer, &gaussian_kernel(BLUR_KERNEL_SIZE));
    RgbFrame::new(w, h, blurred.into_raw()).unwrap_or_else(|_| frame.clone())
}

/// Whether RandomBlur fires at `step`: a SplitMix64 hash of `(seed, step)` compared with
/// `probability`, so any replica computes the same answer.
pub fn random_blur_fires(seed: u64, step: u64, probability: f64) -> bool {
    let mut z = seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    ((z >> 11) as f64 / (1u64 << 53) as f64) < probability
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernel_matches_opencv() {
        let k = gaussian_kernel(9);
        assert!((opencv_sigma(9) - 1.7).abs() < 1e-6);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((k[4] - 0.2364).abs() < 1e-3, "{}", k[4]);
    }

    #[test]
    fn blur_keeps_flat_frames_and_smooths_edges() {
        let flat = RgbFrame::filled(12, 9, [40, 90, 200]).unwrap();
        assert_eq!(gaussian_blur_9x9(&flat), flat);
        let mut data = vec![0u8; 16 * 16 * 3];
        data[(8 * 16 + 8) * 3] = 255;
        let spike = RgbFrame::new(16, 16, data).unwrap();
        let out = gaussian_blur_9x9(&spike);
        assert!(out.pixel(8, 8)[0] < 100 && out.pixel(8, 9)[0] > 0);
    }
}
