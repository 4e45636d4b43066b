use std::fmt;

use crate::{AttentionGrid, GuidanceError};

/// Which map the attention mask is computed from.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum AttentionMap {
    /// The probe's grid itself: the paper's mask, `sigmoid(z-score)` of the attention.
    #[default]
    Raw,
    /// Gaussians of `sigma` patches on the grid's `count` highest peaks (the highest cell,
    /// then the highest cell not next to a chosen one, and so on; ties go to the first in
    /// row-major order), combined by their maximum: keeps the few regions the policy attends
    /// to most and greys the rest, where a diffuse raw map keeps much of the frame.
    Peaks {
        /// Peaks kept at most, 1..=[`AttentionMap::MAX_PEAKS`].
        count: usize,
        /// Standard deviation in patches, finite and > 0.
        sigma: f64,
        /// A peak after the first is kept only if its value is at least this share of the
        /// first's, in [0, 1]: a confident map keeps one region, a map torn between
        /// look-alike objects keeps each of them (0: always `count` peaks).
        min_ratio: f64,
    },
}

impl AttentionMap {
    /// Default width of [`AttentionMap::Peaks`], in patches.
    pub const DEFAULT_PEAK_SIGMA: f64 = 1.0;
    /// Most peaks [`AttentionMap::Peaks`] may keep.
    pub const MAX_PEAKS: usize = 16;
    const FORMS: &str =
        "`raw`, `peak`, `peak:SIGMA`, `peaks:K`, `peaks:K:SIGMA` or `peaks:K:SIGMA:MIN_RATIO`";

    /// `raw`; `peak` (one peak, σ = 1 patch) or `peak:SIGMA`; `peaks:K` (K peaks, σ = 1),
    /// `peaks:K:SIGMA` or `peaks:K:SIGMA:MIN_RATIO` (later peaks kept only at that share of the
    /// first's value or above).
    pub fn parse(text: &str) -> Result<Self, GuidanceError> {
        let bad = |why: String| GuidanceError::new("attention_map", why);
        let text = text.trim();
        let (count, sigma, ratio) = match text {
            "raw" | "" => return Ok(Self::Raw),
            "peak" => ("1", None, None),
            other => {
                if let Some(sigma) = other.strip_prefix("peak:") {
                    ("1", Some(sigma), None)
                } else if let Some(rest) = other.strip_prefix("peaks:") {
                    match rest.split_once(':') {
                        Some((count, rest)) => match rest.split_once(':') {
                            Some((sigma, ratio)) => (count, Some(sigma), Some(ratio)),
                            None => (count, Some(rest), None),
                        },
                        None => (rest, None, None),
                    }
                } else {
                    return Err(bad(format!("must be {}, got {other:?}", Self::FORMS)));
                }
            }
        };
        let count = count
            .parse::<usize>()
            .map_err(|e| bad(format!("peak count in {text:?}: {e}")))
            .and_then(|k| {
                if (1..=Self::MAX_PEAKS).contains(&k) {
                    Ok(k)
                } else {
                    Err(bad(format!("peak count must be 1..={}, got {k}", Self::MAX_PEAKS)))
                }
            })?;
        let sigma = match sigma {
            None => Self::DEFAULT_PEAK_SIGMA,
            Some(s) => s.parse::<f64>().map_err(|e| bad(format!("peak width in {text:?}: {e}")))?,
        };
        if !(sigma.is_finite() && sigma > 0.0) {
            return Err(bad(format!("peak width must be finite and > 0 patches, got {sigma}")));
        }
        let min_ratio = match ratio {
            None => 0.0,
            Some(r) => r.parse::<f64>().map_err(|e| bad(format!("peak ratio in {text:?}: {e}")))?,
        };
        if !(0.0..=1.0).contains(&min_ratio) {
            return Err(bad(format!("peak ratio must be in [0, 1], got {min_ratio}")));
        }
        Ok(Self::Peaks { count, sigma, min_ratio })
    }

    /// The map the mask is built from: `grid` itself, or the Gaussians on its peaks.
    pub fn apply(&self, grid: AttentionGrid) -> AttentionGrid {
        let Self::Peaks { count, sigma, min_ratio } = *self else {
            return grid;
        };
        let (rows, cols) = (grid.rows(), grid.cols());
        let mut peaks = peak_cells(grid.values(), cols, count);
        if let Some(&(r0, c0)) = peaks.first() {
            let floor = min_ratio * grid.values()[r0 * cols + c0];
            peaks.retain(|&(r, c)| grid.values()[r * cols + c] >= floor);
        }
        let scale = -0.5 / (sigma * sigma);
        let values = (0..rows * cols)
            .map(|i| {
                let (r, c) = ((i / cols) as f64, (i % cols) as f64);
                peaks
                    .iter()
                    .map(|&(r0, c0)| {
                        let (dr, dc) = (r - r0 as f64, c - c0 as f64);
                        (scale * (dr * dr + dc * dc)).exp()
                    })
                    .fold(0.0, f64::max)
            })
            .collect();
        // Unreachable for a valid grid and sigma (finite values, same size); the raw map is
        // the safe answer.
        AttentionGrid::new(rows, cols, values).unwrap_or(grid)
    }
}

/// Up to `count` (row, col) cells of `values` (row-major, `cols` wide), highest first, none
/// of them next to (8-neighbourhood) an earlier one.
fn peak_cells(values: &[f64], cols: usize, count: usize) -> Vec<(usize, usize)> {
    let mut peaks: Vec<(usize, usize)> = Vec::with_capacity(count);
    while peaks.len() < count {
        let free = |i: &usize| !peaks.iter().any(|&p| touches((i / cols, i % cols), p));
        let best = (0..values.len()).filter(free).fold(None, |best: Option<usize>, i| match best {
            Some(b) if values[b] >= values[i] => Some(b),
            _ => Some(i),
        });
        let Some(i) = best else { break };
        peaks.push((i / cols, i % cols));
    }
    peaks
}

/// Whether cells `a` and `b` are the same or next to each other (8-neighbourhood).
fn touches(a: (usize, usize), b: (usize, usize)) -> bool {
    a.0.abs_diff(b.0) <= 1 && a.1.abs_diff(b.1) <= 1
}

impl fmt::Display for AttentionMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Raw => f.write_str("raw"),
            Self::Peaks { count, sigma, min_ratio } if min_ratio > 0.0 => {
                write!(f, "peaks:{count}:{sigma}:{min_ratio}")
            }
            Self::Peaks { count: 1, sigma, .. } if sigma == Self::DEFAULT_PEAK_SIGMA => {
                f.write_str("peak")
            }
            Self::Peaks { count: 1, sigma, .. } => write!(f, "peak:{sigma}"),
            Self::Peaks { count, sigma, .. } if sigma == Self::DEFAULT_PEAK_SIGMA => {
                write!(f, "peaks:{count}")
            }
            Self::Peaks { count, sigma, .. } => write!(f, "peaks:{count}:{sigma}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn peaks(count: usize, sigma: f64) -> AttentionMap {
        AttentionMap::Peaks { count, sigma, min_ratio: 0.0 }
    }

    #[test]
    fn parses_and_prints_round_trip() {
        assert_eq!(AttentionMap::parse("raw").unwrap(), AttentionMap::Raw);
        assert_eq!(AttentionMap::parse("peak").unwrap(), peaks(1, 1.0));
        assert_eq!(AttentionMap::parse(" peak:1.5 ").unwrap(), peaks(1, 1.5));
        assert_eq!(AttentionMap::parse("peaks:3").unwrap(), peaks(3, 1.0));
        assert_eq!(AttentionMap::parse("peaks:2:0.75").unwrap(), peaks(2, 0.75));
        let gated = AttentionMap::Peaks { count: 2, sigma: 1.0, min_ratio: 0.25 };
        assert_eq!(AttentionMap::parse("peaks:2:1:0.25").unwrap(), gated);
        assert_eq!(AttentionMap::parse("peaks:2:1:0").unwrap(), peaks(2, 1.0));
        for m in
            [AttentionMap::Raw, peaks(1, 1.0), peaks(1, 2.5), peaks(3, 1.0), peaks(4, 0.5), gated]
        {
            assert_eq!(AttentionMap::parse(&m.to_string()).unwrap(), m);
        }
        assert_eq!(peaks(1, 1.0).to_string(), "peak");
        assert_eq!(peaks(3, 1.0).to_string(), "peaks:3");
        for bad in [
            "gauss",
            "peak:",
            "peak:0",
            "peak:-1",
            "peak:nan",
            "peak:inf",
            "peaks:",
            "peaks:0",
            "peaks:17",
            "peaks:x",
            "peaks:2:",
            "peaks:2:0",
            "peaks:-1:1",
            "peaks:2:1:",
            "peaks:2:1:1.5",
            "peaks:2:1:-0.1",
            "peaks:2:1:nan",
            "peaks:2:1:0.5:1",
        ] {
            let e = AttentionMap::parse(bad).unwrap_err().to_string();
            assert!(e.contains("attention_map"), "{bad}: {e}");
        }
        let e = AttentionMap::parse("peaks:17").unwrap_err().to_string();
        assert!(e.contains("1..=16"), "{e}");
    }

    #[test]
    fn peak_is_a_gaussian_on_the_first_maximum() {
        let mut values = vec![0.1; 12];
        values[6] = 0.5; // row 1, col 2 of a 3x4 grid
        values[9] = 0.5; // a later tie loses
        let grid = AttentionGrid::new(3, 4, values).unwrap();
        let map = peaks(1, 2.0).apply(grid.clone());
        assert_eq!((map.rows(), map.cols()), (3, 4));
        assert_eq!(map.values()[6], 1.0);
        let want = (-0.5f64 * (1.0 + 4.0) / 4.0).exp(); // row 0, col 0: dr 1, dc 2
        assert!((map.values()[0] - want).abs() < 1e-12);
        assert_eq!(AttentionMap::Raw.apply(grid.clone()), grid);
    }

    #[test]
    fn peaks_skip_the_neighbours_of_chosen_ones_and_combine_by_maximum() {
        // 5x5: the highest cell (1,1), its neighbour (1,2) next, then (3,4), then (4,0).
        let mut values = vec![0.0; 25];
        values[6] = 0.9;
        values[7] = 0.8;
        values[19] = 0.7;
        values[20] = 0.6;
        let grid = AttentionGrid::new(5, 5, values.clone()).unwrap();
        assert_eq!(peak_cells(&values, 5, 3), vec![(1, 1), (3, 4), (4, 0)]);
        let map = peaks(2, 1.0).apply(grid.clone());
        assert_eq!(map.values()[6], 1.0);
        assert_eq!(map.values()[19], 1.0);
        assert!(map.values()[20] < 0.01, "the third peak is not kept: {}", map.values()[20]);
        // (2,2) is 1 row and 1 col from (1,1), 1 row and 2 cols from (3,4): the nearer wins.
        assert!((map.values()[12] - (-1.0f64).exp()).abs() < 1e-12);
        // A flat grid has as many peaks as fit; asking for more keeps what there is.
        let flat = vec![1.0; 9];
        assert_eq!(peak_cells(&flat, 3, 16), vec![(0, 0), (0, 2), (2, 0), (2, 2)]);
        assert_eq!(
            peaks(1, 1.0).apply(grid.clone()),
            AttentionMap::parse("peak").unwrap().apply(grid)
        );
    }

    #[test]
    fn a_later_peak_is_kept_only_at_its_share_of_the_first() {
        // 1x7: peaks at 0 (0.8), 3 (0.3) and 6 (0.1).
        let grid = AttentionGrid::new(1, 7, vec![0.8, 0.0, 0.0, 0.3, 0.0, 0.0, 0.1]).unwrap();
        let kept = |min_ratio: f64| {
            let map = AttentionMap::Peaks { count: 3, sigma: 0.5, min_ratio }.apply(grid.clone());
            [0, 3, 6].map(|i| map.values()[i] == 1.0)
        };
        assert_eq!(kept(0.0), [true, true, true]);
        assert_eq!(kept(0.125), [true, true, true]); // 0.1 >= 0.125 * 0.8
        assert_eq!(kept(0.3), [true, true, false]);
        assert_eq!(kept(0.5), [true, false, false]);
        assert_eq!(kept(1.0), [true, false, false]);
    }

    proptest! {
        /// On any grid: at most `count` peaks, none next to another, each the highest cell
        /// not next to an earlier one; the map is 1 on each peak and within [0, 1] elsewhere.
        #[test]
        fn peaks_are_separated_maxima(
            rows in 1usize..9,
            cols in 1usize..9,
            count in 1usize..=AttentionMap::MAX_PEAKS,
            sigma in 0.25f64..4.0,
            seed in any::<u64>(),
        ) {
            let mut x = seed | 1;
            let values: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x % 7) as f64 // few levels: ties are common
                })
                .collect();
            let peaks = peak_cells(&values, cols, count);
            prop_assert!(!peaks.is_empty() && peaks.len() <= count);
            let cell = |j: usize| (j / cols, j % cols);
            for (i, &(r, c)) in peaks.iter().enumerate() {
                for &p in &peaks[..i] {
                    prop_assert!(!touches((r, c), p), "{peaks:?}");
                }
                let free = |j: usize| !peaks[..i].iter().any(|&p| touches(cell(j), p));
                let best = (0..values.len()).filter(|&j| free(j)).map(|j| values[j]).fold(f64::MIN, f64::max);
                prop_assert_eq!(values[r * cols + c], best);
            }
            if peaks.len() < count {
                // Fewer only when every cell is next to a chosen peak.
                prop_assert!((0..values.len()).all(|j| peaks.iter().any(|&p| touches(cell(j), p))));
            }
            let grid = AttentionGrid::new(rows, cols, values).unwrap();
            let map = AttentionMap::Peaks { count, sigma, min_ratio: 0.0 }.apply(grid);
            for &(r, c) in &peaks {
                prop_assert_eq!(map.values()[r * cols + c], 1.0);
            }
            prop_assert!(map.values().iter().all(|&v| (0.0..=1.0).contains(&v)));
        }
    }
}
