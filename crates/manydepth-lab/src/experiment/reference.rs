//! The lines every trained network is read against: what no network achieves (a constant
//! depth), what knowing only the street's layout achieves (each image row's median depth over
//! the training split), and whether the recipe's cost volume can see a depth error at all.

use std::path::Path;

use anyhow::Result;
use manydepth_train::data::kitti::read_depth_png;
use manydepth_train::data::kitti::{read_split, KittiRaw};
use manydepth_train::eval::gt::read_gt;
use manydepth_train::eval::metrics::{evaluate_frame, DepthMetrics, Protocol, Scaling};

use crate::synth::parallax::{self, Parallax};

/// The reference lines of an experiment's test split.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct ReferenceLines {
    /// One depth everywhere (with median scaling: each image's median ground truth).
    pub constant: DepthMetrics,
    /// Each row's median ground-truth depth over the training split, no network.
    pub row_median: DepthMetrics,
    /// How far a 15% depth error moves a pixel on the recipe's cost-volume grid.
    pub parallax: Parallax,
}

/// The reference lines for a `synth` data set in `data` (splits in `splits`), its test ground
/// truth `gt`, and a network of `width` x `height` matching `stride` frames back.
pub fn measure(
    data: &Path,
    splits: &Path,
    gt: &Path,
    stride: usize,
    width: usize,
    height: usize,
) -> Result<ReferenceLines> {
    let test_lines = read_split(&splits.join("test_files.txt"))?;
    let tests = read_gt(gt)?;
    let (h, w) = tests.first().map_or((0, 0), |g| g.dim());
    let rows = row_medians(data, &splits.join("train_files.txt"), h, w)?;
    let score = |prediction: &dyn Fn(usize) -> f32| {
        let depth: Vec<f32> = (0..h * w).map(|i| prediction(i / w)).collect();
        let frames: Vec<DepthMetrics> = tests
            .iter()
            .filter_map(|g| {
                let values: Vec<f32> = g.iter().copied().collect();
                let scaling = Scaling {
                    median: true,
                    factor: 1.0,
                };
                evaluate_frame(&values, &depth, w, h, Protocol::Benchmark, scaling)
            })
            .map(|r| r.metrics)
            .collect();
        DepthMetrics::mean(&frames)
    };
    Ok(ReferenceLines {
        constant: score(&|_| 1.0),
        row_median: score(&|row| rows[row]),
        parallax: parallax::measure(data, &test_lines, stride, width, height)?,
    })
}

/// The median ground-truth depth of each of `h` rows over the frames of a split; a row without
/// any gets the median over all rows. The PNGs hold depth in steps of 1/256 m, so a histogram of
/// those steps per row gives the exact median without holding every value.
fn row_medians(data: &Path, split: &Path, h: usize, w: usize) -> Result<Vec<f32>> {
    const LEVELS: usize = u16::MAX as usize + 1;
    let raw = KittiRaw {
        root: data.to_path_buf(),
    };
    let mut rows = vec![vec![0u64; LEVELS]; h];
    for line in read_split(split)? {
        let path = raw.improved_gt(&line);
        let (gh, gw, depth) = read_depth_png(&path)?;
        if (gh, gw) != (h, w) {
            anyhow::bail!(
                "{}: {gw}x{gh}, the test ground truth is {w}x{h}",
                path.display()
            );
        }
        for (row, values) in rows.iter_mut().zip(depth.chunks(w)) {
            for &d in values.iter().filter(|&&d| d > 0.0) {
                row[((d * 256.0).round() as usize).min(LEVELS - 1)] += 1;
            }
        }
    }
    let all: Vec<u64> = (0..LEVELS)
        .map(|l| rows.iter().map(|r| r[l]).sum())
        .collect();
    let fallback = histogram_median(&all).unwrap_or(1.0);
    Ok(rows
        .iter()
        .map(|r| histogram_median(r).unwrap_or(fallback))
        .collect())
}

/// numpy's median of the values a histogram of 1/256 m steps counts (the mean of the two middle
/// values for an even count); none when it counts nothing.
fn histogram_median(counts: &[u64]) -> Option<f32> {
    let n: u64 = counts.iter().sum();
    if n == 0 {
        return None;
    }
    let at_rank = |rank: u64| {
        let mut seen = 0;
        counts
            .iter()
            .position(|&c| {
                seen += c;
                seen > rank
            })
            .unwrap_or(0) as f32
            / 256.0
    };
    Some((at_rank((n - 1) / 2) + at_rank(n / 2)) / 2.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_medians_are_numpys() {
        let mut counts = vec![0u64; 1024];
        assert_eq!(histogram_median(&counts), None);
        counts[256] = 1;
        assert_eq!(histogram_median(&counts), Some(1.0));
        counts[512] = 1;
        assert_eq!(histogram_median(&counts), Some(1.5));
        counts[1000] = 1;
        assert_eq!(histogram_median(&counts), Some(2.0));
    }
}
