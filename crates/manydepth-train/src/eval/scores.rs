//! The scores of an evaluation as its frames come: each frame's metrics, the moving and static
//! pixels apart, the median-scaling ratios and the diagnostics, summed up into the report.

use burn::tensor::Tensor;
use manydepth::to_vec;

use super::depth::FrameMaps;
use super::metrics::{evaluate_frame, ratio_summary, DepthMetrics, Protocol, Scaling};
use super::{Diagnostics, EvalReport, EvalRequest, RegionMetrics, MIN_REGION_PIXELS};
use crate::data::dataset::FrameSource;
use crate::error::Result;
use crate::transform::{invert_rigid, mul};

/// Per-frame results as they accumulate.
#[derive(Default)]
pub(super) struct Scores {
    pub(super) frames: Vec<DepthMetrics>,
    /// Moving-object and static pixels.
    pub(super) regions: [Vec<DepthMetrics>; 2],
    pub(super) ratios: Vec<f64>,
    /// Each frame's mean disparity of its top and bottom thirds.
    pub(super) thirds: Vec<[f64; 2]>,
    /// (predicted, true) translation lengths of the frames with a true pose.
    pub(super) translations: Vec<[f64; 2]>,
}

impl Scores {
    /// The frame's disparity thirds and, where both the estimated and the true pose of its
    /// lookup frame are known, their translation lengths.
    pub(super) fn add_diagnostics(
        &mut self,
        frames: &dyn FrameSource,
        i: usize,
        disp: &Tensor<4>,
        translation: Option<[f64; 3]>,
    ) -> Result<()> {
        let [_, _, h, w] = disp.dims();
        let values = to_vec(disp.clone());
        let third = (h / 3).max(1);
        let mean = |rows: std::ops::Range<usize>| {
            let n = (rows.len() * w).max(1) as f64;
            values[rows.start * w..rows.end * w]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>()
                / n
        };
        self.thirds.push([mean(0..third), mean(h - third..h)]);
        let Some(predicted) = translation else {
            return Ok(());
        };
        if let (Some(current), Some(lookup)) = (frames.pose(i, 0)?, frames.pose(i, -1)?) {
            let m = mul(&invert_rigid(&lookup), &current);
            let length = |t: [f64; 3]| t.iter().map(|v| v * v).sum::<f64>().sqrt();
            let truth = length([m[0][3], m[1][3], m[2][3]]);
            self.translations.push([length(predicted), truth]);
        }
        Ok(())
    }

    fn diagnostics(&self) -> Option<Diagnostics> {
        let n = self.thirds.len();
        if n == 0 {
            return None;
        }
        let mean = |k: usize| self.thirds.iter().map(|t| t[k]).sum::<f64>() / n as f64;
        let moved: Vec<&[f64; 2]> = self.translations.iter().filter(|t| t[1] > 1e-6).collect();
        let translation_ratio = (!moved.is_empty())
            .then(|| moved.iter().map(|t| t[0] / t[1]).sum::<f64>() / moved.len() as f64);
        Some(Diagnostics {
            disparity_top_third: mean(0),
            disparity_bottom_third: mean(1),
            translation_correlation: pearson(&self.translations),
            translation_ratio,
            pose_pairs: self.translations.len(),
        })
    }

    /// The frame's moving-object and static pixels scored apart, at the frame's own scale
    /// (regions with fewer than [`MIN_REGION_PIXELS`] ground-truth pixels are left out).
    pub(super) fn add_regions(
        &mut self,
        frame: &FrameMaps,
        mask: &[bool],
        protocol: Protocol,
        scale: f64,
    ) {
        let fixed = Scaling {
            median: false,
            factor: scale,
        };
        let (w, h) = frame.size;
        for (moving, acc) in [true, false].into_iter().zip(self.regions.iter_mut()) {
            let region: Vec<f32> = (frame.gt.iter().zip(mask))
                .map(|(&g, &m)| if m == moving { g } else { 0.0 })
                .collect();
            let valid = region.iter().filter(|&&g| g > 0.0).count();
            if valid >= MIN_REGION_PIXELS {
                acc.extend(
                    evaluate_frame(&region, frame.depth, w, h, protocol, fixed).map(|r| r.metrics),
                );
            }
        }
    }

    pub(super) fn report(self, req: &EvalRequest) -> EvalReport {
        let summary = (!self.ratios.is_empty()).then(|| ratio_summary(&self.ratios));
        EvalReport {
            split: req.split,
            ttr_steps: req.ttr_steps,
            mode: req.mode,
            eval_teacher: req.eval_teacher,
            frames: self.frames.len(),
            median_scaling: req.scaling.median,
            scale_factor: req.scaling.factor,
            ratio_median: summary.map(|s| s.0),
            ratio_std: summary.map(|s| s.1),
            metrics: Some(DepthMetrics::mean(&self.frames)),
            moving: region_metrics(&self.regions[0], req.moving_masks),
            static_pixels: region_metrics(&self.regions[1], req.moving_masks),
            trajectory_error: None,
            diagnostics: self.diagnostics(),
        }
    }
}

/// Pearson's correlation of pairs (none for fewer than 3, or without spread).
fn pearson(pairs: &[[f64; 2]]) -> Option<f64> {
    let n = pairs.len();
    if n < 3 {
        return None;
    }
    let mean = |k: usize| pairs.iter().map(|p| p[k]).sum::<f64>() / n as f64;
    let (mx, my) = (mean(0), mean(1));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for p in pairs {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

fn region_metrics(frames: &[DepthMetrics], wanted: bool) -> Option<RegionMetrics> {
    (wanted && !frames.is_empty()).then(|| RegionMetrics {
        frames: frames.len(),
        metrics: DepthMetrics::mean(frames),
    })
}
