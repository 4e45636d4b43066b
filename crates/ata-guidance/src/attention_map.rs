use std::fmt;

use crate::{AttentionGrid, GuidanceError};

/// Which map the attention mask is computed from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum AttentionMap {
    /// The probe's grid itself: the paper's mask, `sigmoid(z-score)` of the attention.
    #[default]
    Raw,
    /// A Gaussian of `sigma` patches centred on the grid's peak cell (the first maximum in
    /// row-major order): keeps the one region the policy attends to most and greys the rest,
    /// where a diffuse raw map keeps much of the frame.
    Peak {
        /// Standard deviation in patches, finite and > 0.
        sigma: f64,
    },
}

impl AttentionMap {
    /// Default width of [`AttentionMap::Peak`], in patches.
    pub const DEFAULT_PEAK_SIGMA: f64 = 1.0;

    /// `raw`, `peak` (σ = 1 patch) or `peak:SIGMA`.
    pub fn parse(text: &str) -> Result<Self, GuidanceError> {
        let bad = |why: String| GuidanceError::new("attention_map", why);
        match text.trim() {
            "raw" | "" => Ok(Self::Raw),
            "peak" => Ok(Self::Peak { sigma: Self::DEFAULT_PEAK_SIGMA }),
            other => {
                let sigma = other
                    .strip_prefix("peak:")
                    .ok_or_else(|| {
                        bad(format!("must be `raw`, `peak` or `peak:SIGMA`, got {other:?}"))
                    })?
                    .parse::<f64>()
                    .map_err(|e| bad(format!("peak width in {other:?}: {e}")))?;
                if !(sigma.is_finite() && sigma > 0.0) {
                    return Err(bad(format!(
                        "peak width must be finite and > 0 patches, got {sigma}"
                    )));
                }
                Ok(Self::Peak { sigma })
            }
        }
    }

    /// The map the mask is built from: `grid` itself, or the Gaussian on its peak.
    pub fn apply(&self, grid: AttentionGrid) -> AttentionGrid {
        let Self::Peak { sigma } = *self else {
            return grid;
        };
        let (rows, cols) = (grid.rows(), grid.cols());
        let mut peak = 0;
        for (i, &v) in grid.values().iter().enumerate() {
            if v > grid.values()[peak] {
                peak = i;
            }
        }
        let (r0, c0) = ((peak / cols) as f64, (peak % cols) as f64);
        let scale = -0.5 / (sigma * sigma);
        let values = (0..rows * cols)
            .map(|i| {
                let (dr, dc) = ((i / cols) as f64 - r0, (i % cols) as f64 - c0);
                (scale * (dr * dr + dc * dc)).exp()
            })
            .collect();
        // Unreachable for a valid grid and sigma (finite values, same size); the raw map is
        // the safe answer.
        AttentionGrid::new(rows, cols, values).unwrap_or(grid)
    }
}

impl fmt::Display for AttentionMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Raw => f.write_str("raw"),
            Self::Peak { sigma } if *sigma == Self::DEFAULT_PEAK_SIGMA => f.write_str("peak"),
            Self::Peak { sigma } => write!(f, "peak:{sigma}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_round_trip() {
        assert_eq!(AttentionMap::parse("raw").unwrap(), AttentionMap::Raw);
        assert_eq!(AttentionMap::parse("peak").unwrap(), AttentionMap::Peak { sigma: 1.0 });
        assert_eq!(AttentionMap::parse(" peak:1.5 ").unwrap(), AttentionMap::Peak { sigma: 1.5 });
        for m in [
            AttentionMap::Raw,
            AttentionMap::Peak { sigma: 1.0 },
            AttentionMap::Peak { sigma: 2.5 },
        ] {
            assert_eq!(AttentionMap::parse(&m.to_string()).unwrap(), m);
        }
        for bad in ["gauss", "peak:", "peak:0", "peak:-1", "peak:nan", "peak:inf"] {
            let e = AttentionMap::parse(bad).unwrap_err().to_string();
            assert!(e.contains("attention_map"), "{bad}: {e}");
        }
    }

    #[test]
    fn peak_is_a_gaussian_on_the_first_maximum() {
        let mut values = vec![0.1; 12];
        values[6] = 0.5; // row 1, col 2 of a 3x4 grid
        values[9] = 0.5; // a later tie loses
        let grid = AttentionGrid::new(3, 4, values).unwrap();
        let map = AttentionMap::Peak { sigma: 2.0 }.apply(grid.clone());
        assert_eq!((map.rows(), map.cols()), (3, 4));
        assert_eq!(map.values()[6], 1.0);
        let want = (-0.5f64 * (1.0 + 4.0) / 4.0).exp(); // row 0, col 0: dr 1, dc 2
        assert!((map.values()[0] - want).abs() < 1e-12);
        assert_eq!(AttentionMap::Raw.apply(grid.clone()), grid);
    }
}
