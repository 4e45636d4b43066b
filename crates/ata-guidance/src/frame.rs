use crate::{GuidanceError, NotApplicable};

/// An 8-bit RGB image, row-major, channels interleaved (`RGBRGB...`), no row padding.
#[derive(Clone, PartialEq, Eq)]
pub struct RgbFrame {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl std::fmt::Debug for RgbFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RgbFrame({}x{})", self.width, self.height)
    }
}

impl RgbFrame {
    /// Wraps `data`; it must hold exactly `width * height * 3` bytes and both sides must be > 0.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self, GuidanceError> {
        check_size(width, height)?;
        let expected = width as usize * height as usize * 3;
        if data.len() != expected {
            return Err(GuidanceError::new(
                "data",
                format!("expected {expected} bytes for {width}x{height} RGB8, got {}", data.len()),
            ));
        }
        Ok(Self { width, height, data })
    }

    /// A frame filled with one colour.
    pub fn filled(width: u32, height: u32, rgb: [u8; 3]) -> Result<Self, GuidanceError> {
        check_size(width, height)?;
        let data = rgb.iter().copied().cycle().take(width as usize * height as usize * 3).collect();
        Ok(Self { width, height, data })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The interleaved RGB bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }

    /// The interleaved RGB bytes, mutable.
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    /// Gives the buffer back.
    pub fn into_bytes(self) -> Vec<u8> {
        self.data
    }

    /// The pixel at `(row, col)`.
    pub fn pixel(&self, row: u32, col: u32) -> [u8; 3] {
        let i = (row as usize * self.width as usize + col as usize) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
}

/// A per-pixel weight in `[0, 1]`, row-major `height x width`. 1 keeps the pixel, 0 replaces it
/// with the background.
#[derive(Clone, PartialEq)]
pub struct Mask {
    width: u32,
    height: u32,
    values: Vec<f32>,
}

impl std::fmt::Debug for Mask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Mask({}x{})", self.width, self.height)
    }
}

impl Mask {
    /// Wraps `values`; every value must be finite and in `[0, 1]`.
    pub fn new(width: u32, height: u32, values: Vec<f32>) -> Result<Self, GuidanceError> {
        check_size(width, height)?;
        let expected = width as usize * height as usize;
        if values.len() != expected {
            return Err(GuidanceError::new(
                "mask",
                format!("expected {expected} values for {width}x{height}, got {}", values.len()),
            ));
        }
        if let Some(i) = values.iter().position(|v| !(0.0..=1.0).contains(v)) {
            return Err(GuidanceError::new(
                "mask",
                format!("value {} at index {i} is outside [0, 1]", values[i]),
            ));
        }
        Ok(Self { width, height, values })
    }

    /// Built by this crate's own mask functions, which guarantee the invariants.
    pub(crate) fn from_trusted(width: u32, height: u32, values: Vec<f32>) -> Self {
        debug_assert_eq!(values.len(), width as usize * height as usize);
        Self { width, height, values }
    }

    /// The identity mask (every pixel kept).
    pub fn ones(width: u32, height: u32) -> Self {
        Self { width, height, values: vec![1.0; width as usize * height as usize] }
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Row-major values.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// Rows of `width` values, top to bottom.
    pub fn rows(&self) -> std::slice::ChunksExact<'_, f32> {
        self.values.chunks_exact(self.width as usize)
    }

    /// The value at `(row, col)`.
    pub fn at(&self, row: u32, col: u32) -> f32 {
        self.values[row as usize * self.width as usize + col as usize]
    }
}

/// What a mask function produced: a mask, or the reason guidance does not apply to this input.
#[derive(Debug, Clone, PartialEq)]
pub enum MaskOutcome {
    /// Guidance applies: blend with this mask.
    Applied(Mask),
    /// Guidance does not apply; the frame must pass unchanged.
    NotApplicable(NotApplicable),
}

impl MaskOutcome {
    /// The mask, if one was produced.
    pub fn mask(&self) -> Option<&Mask> {
        match self {
            Self::Applied(m) => Some(m),
            Self::NotApplicable(_) => None,
        }
    }

    /// The mask that was applied, or the identity when guidance did not apply.
    pub fn into_mask_or_ones(self, width: u32, height: u32) -> Mask {
        match self {
            Self::Applied(m) => m,
            Self::NotApplicable(_) => Mask::ones(width, height),
        }
    }
}

/// What a fused guidance call did to the frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GuideOutcome {
    /// The frame was blended with the mask.
    Applied,
    /// Guidance does not apply; the frame is unchanged.
    NotApplicable(NotApplicable),
}

/// Rows the in-place guidance paths copy to a scratch buffer at a time (then guide from it
/// into the frame): enough to amortise the per-call work, small enough to stay in L1/L2.
pub(crate) const IN_PLACE_ROWS: usize = 16;

pub(crate) fn check_size(width: u32, height: u32) -> Result<(), GuidanceError> {
    if width == 0 || height == 0 {
        return Err(GuidanceError::new(
            "image",
            format!("size must be at least 1x1, got {width}x{height}"),
        ));
    }
    Ok(())
}
