//! The standard depth metrics, computed as the published evaluator computes them.

use serde::{Deserialize, Serialize};

/// Depths are capped to [`MIN_DEPTH`, `MAX_DEPTH`], and ground truth outside it is ignored.
pub const MIN_DEPTH: f32 = 1e-3;
/// The far end of the evaluated range, in metres.
pub const MAX_DEPTH: f32 = 80.0;

/// The seven standard depth metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DepthMetrics {
    /// Mean |pred - gt| / gt.
    pub abs_rel: f64,
    /// Mean (pred - gt)² / gt.
    pub sq_rel: f64,
    /// Root mean squared error, metres.
    pub rmse: f64,
    /// Root mean squared log error.
    pub rmse_log: f64,
    /// Share of pixels with max(pred/gt, gt/pred) < 1.25.
    pub a1: f64,
    /// ... < 1.25².
    pub a2: f64,
    /// ... < 1.25³.
    pub a3: f64,
}

impl DepthMetrics {
    /// The metrics' names, in [`Self::values`] order.
    pub const NAMES: [&'static str; 7] =
        ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"];

    /// The metrics in the published table's order.
    pub fn values(&self) -> [f64; 7] {
        [
            self.abs_rel,
            self.sq_rel,
            self.rmse,
            self.rmse_log,
            self.a1,
            self.a2,
            self.a3,
        ]
    }

    /// The mean of per-image metrics.
    pub fn mean(all: &[DepthMetrics]) -> DepthMetrics {
        let n = all.len().max(1) as f64;
        let sum = |f: fn(&DepthMetrics) -> f64| all.iter().map(f).sum::<f64>() / n;
        DepthMetrics {
            abs_rel: sum(|m| m.abs_rel),
            sq_rel: sum(|m| m.sq_rel),
            rmse: sum(|m| m.rmse),
            rmse_log: sum(|m| m.rmse_log),
            a1: sum(|m| m.a1),
            a2: sum(|m| m.a2),
            a3: sum(|m| m.a3),
        }
    }
}

/// Metrics between matching ground-truth and predicted depths (both positive).
pub fn compute_errors(gt: &[f32], pred: &[f32]) -> DepthMetrics {
    let n = gt.len().max(1) as f64;
    let mut m = DepthMetrics::default();
    let (mut se, mut sle) = (0.0, 0.0);
    for (&g, &p) in gt.iter().zip(pred) {
        let (g, p) = (g as f64, p as f64);
        let thresh = (g / p).max(p / g);
        m.a1 += (thresh < 1.25) as u8 as f64;
        m.a2 += (thresh < 1.25f64.powi(2)) as u8 as f64;
        m.a3 += (thresh < 1.25f64.powi(3)) as u8 as f64;
        se += (g - p).powi(2);
        sle += (g.ln() - p.ln()).powi(2);
        m.abs_rel += (g - p).abs() / g;
        m.sq_rel += (g - p).powi(2) / g;
    }
    DepthMetrics {
        abs_rel: m.abs_rel / n,
        sq_rel: m.sq_rel / n,
        rmse: (se / n).sqrt(),
        rmse_log: (sle / n).sqrt(),
        a1: m.a1 / n,
        a2: m.a2 / n,
        a3: m.a3 / n,
    }
}

/// Which pixels count, by split.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// Ground truth in (1e-3, 80) inside the Garg/Eigen crop.
    Eigen,
    /// Every pixel with ground truth (> 0): the improved KITTI ground truth.
    Benchmark,
    /// The bottom quarter removed, then the centre crop [256:, 192:1856], ground truth in range.
    Cityscapes,
}

/// The Garg/Eigen crop (rows y0..y1, columns x0..x1) of an image of `h` x `w`.
pub fn garg_crop(h: usize, w: usize) -> (usize, usize, usize, usize) {
    let f = |v: f64, size: usize| (v * size as f64) as usize;
    (
        f(0.40810811, h),
        f(0.99189189, h),
        f(0.03594771, w),
        f(0.96405229, w),
    )
}

/// How predictions are scaled before the metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaling {
    /// Scale each image by median(gt) / median(pred) (monocular models).
    pub median: bool,
    /// A fixed factor first (5.4 for stereo-trained models).
    pub factor: f64,
}

impl Scaling {
    /// Checks the factor.
    pub fn validate(&self) -> crate::Result<()> {
        if !(self.factor.is_finite() && self.factor > 0.0) {
            return Err(crate::Error::option(
                "scaling.factor",
                format!("must be finite and positive (got {})", self.factor),
            ));
        }
        Ok(())
    }
}

/// One image's evaluation: the metrics and the median ratio (if median scaling).
#[derive(Debug, Clone, Copy)]
pub struct FrameResult {
    /// The frame's metrics.
    pub metrics: DepthMetrics,
    /// Its median-scaling ratio.
    pub ratio: Option<f64>,
}

/// Evaluates a predicted depth map already resized to the ground truth's `w` x `h`.
/// Returns `None` when no pixel has valid ground truth.
pub fn evaluate_frame(
    gt: &[f32],
    pred_depth: &[f32],
    w: usize,
    h: usize,
    protocol: Protocol,
    scaling: Scaling,
) -> Option<FrameResult> {
    let (mut g, mut p) = (vec![], vec![]);
    let (y0, y1, x0, x1) = match protocol {
        Protocol::Eigen => garg_crop(h, w),
        Protocol::Benchmark => (0, h, 0, w),
        Protocol::Cityscapes => (256.min(h), h, 192.min(w), 1856.min(w)),
    };
    for y in y0..y1 {
        for x in x0..x1 {
            let (gv, pv) = (gt[y * w + x], pred_depth[y * w + x]);
            let valid = match protocol {
                Protocol::Benchmark => gv > 0.0,
                _ => gv > MIN_DEPTH && gv < MAX_DEPTH,
            };
            if valid {
                g.push(gv);
                p.push(pv * scaling.factor as f32);
            }
        }
    }
    if g.is_empty() {
        return None;
    }
    let ratio = scaling.median.then(|| median(&g) / median(&p));
    if let Some(r) = ratio {
        p.iter_mut().for_each(|v| *v *= r as f32);
    }
    p.iter_mut()
        .for_each(|v| *v = v.clamp(MIN_DEPTH, MAX_DEPTH));
    Some(FrameResult {
        metrics: compute_errors(&g, &p),
        ratio,
    })
}

/// numpy's median (the mean of the two middle values for an even count).
pub fn median(v: &[f32]) -> f64 {
    let mut s: Vec<f32> = v.to_vec();
    s.sort_by(f32::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2] as f64
    } else {
        (s[n / 2 - 1] as f64 + s[n / 2] as f64) / 2.0
    }
}

/// The published summary line of median ratios: their median and the std of ratio / median.
pub fn ratio_summary(ratios: &[f64]) -> (f64, f64) {
    let r: Vec<f32> = ratios.iter().map(|&v| v as f32).collect();
    let med = median(&r);
    let n = ratios.len().max(1) as f64;
    let scaled: Vec<f64> = ratios.iter().map(|r| r / med).collect();
    let mean = scaled.iter().sum::<f64>() / n;
    let std = (scaled.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    (med, std)
}

/// The published table: a header row and one row of values, LaTeX-style.
pub fn format_table(m: &DepthMetrics) -> String {
    let header: String = DepthMetrics::NAMES
        .iter()
        .map(|n| format!("{n:>8} | "))
        .collect();
    let values: String = m.values().iter().map(|v| format!("&{v:8.3}  ")).collect();
    format!("\n  {header}\n{values}\\\\")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perfect_predictions_score_perfectly() {
        let gt = [5.0, 10.0, 20.0];
        let m = compute_errors(&gt, &gt);
        assert_eq!((m.abs_rel, m.rmse, m.a1, m.a3), (0.0, 0.0, 1.0, 1.0));
    }

    #[test]
    fn metrics_by_hand() {
        // gt 10, pred 12.5: abs_rel 0.25, sq_rel 0.625, rmse 2.5, thresh 1.25 (not < 1.25).
        let m = compute_errors(&[10.0, 10.0], &[12.5, 10.0]);
        assert!((m.abs_rel - 0.125).abs() < 1e-9);
        assert!((m.sq_rel - 0.3125).abs() < 1e-9);
        assert!((m.rmse - (6.25f64 / 2.0).sqrt()).abs() < 1e-9);
        assert!((m.a1 - 0.5).abs() < 1e-9 && (m.a2 - 1.0).abs() < 1e-9);
        let want_log = ((10f64.ln() - 12.5f64.ln()).powi(2) / 2.0).sqrt();
        assert!((m.rmse_log - want_log).abs() < 1e-9);
    }

    #[test]
    fn garg_crop_of_kitti() {
        assert_eq!(garg_crop(375, 1242), (153, 371, 44, 1197));
    }

    #[test]
    fn median_scaling_removes_a_global_scale() {
        let (w, h) = (4, 1);
        let gt = [2.0, 4.0, 6.0, 8.0];
        let pred: Vec<f32> = gt.iter().map(|g| g / 3.0).collect();
        let r = evaluate_frame(
            &gt,
            &pred,
            w,
            h,
            Protocol::Benchmark,
            Scaling {
                median: true,
                factor: 1.0,
            },
        )
        .unwrap();
        assert!((r.ratio.unwrap() - 3.0).abs() < 1e-6);
        assert!(r.metrics.abs_rel < 1e-6);
        assert_eq!(ratio_summary(&[2.0, 2.0, 2.0]), (2.0, 0.0));
    }
}
