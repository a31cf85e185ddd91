//! Odometry evaluation: absolute trajectory error on 5-frame snippets, scale aligned, as the
//! published pose evaluation computes it.

use burn::tensor::{Device, Tensor};
use manydepth::checkpoint::{load_model, LoadOptions};
use manydepth::{to_vec, Mode};

use super::{EvalReport, EvalRequest};
use crate::data::kitti::{read_split, KittiOdometry, SplitLine};
use crate::data::load_rgb;
use crate::error::{Error, Result};
use crate::progress::Progress;
use crate::transform::{invert_rigid, mul, Mat4};

/// The camera positions along chained relative transforms, starting at the origin.
pub fn dump_xyz(steps: &[Mat4]) -> Vec<[f64; 3]> {
    let mut cam_to_world = [[0.0; 4]; 4];
    for (i, row) in cam_to_world.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    let mut xyz = vec![[0.0; 3]];
    for s in steps {
        cam_to_world = mul(&cam_to_world, s);
        xyz.push([cam_to_world[0][3], cam_to_world[1][3], cam_to_world[2][3]]);
    }
    xyz
}

/// ATE of one snippet: first positions aligned, then the least-squares scale.
pub fn compute_ate(gt: &[[f64; 3]], pred: &[[f64; 3]]) -> f64 {
    let offset: Vec<f64> = (0..3).map(|i| gt[0][i] - pred[0][i]).collect();
    let p: Vec<[f64; 3]> = pred
        .iter()
        .map(|q| [q[0] + offset[0], q[1] + offset[1], q[2] + offset[2]])
        .collect();
    let num: f64 = gt
        .iter()
        .zip(&p)
        .map(|(g, q)| g[0] * q[0] + g[1] * q[1] + g[2] * q[2])
        .sum();
    let den: f64 = p
        .iter()
        .map(|q| q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
        .sum();
    let scale = if den > 0.0 { num / den } else { 0.0 };
    let err: f64 = gt
        .iter()
        .zip(&p)
        .map(|(g, q)| (0..3).map(|i| (q[i] * scale - g[i]).powi(2)).sum::<f64>())
        .sum();
    err.sqrt() / gt.len() as f64
}

/// Mean and std of the ATE over every 5-frame snippet, from predicted relative poses (frame i to
/// i+1, as the pose network gives them for cat[I_i, I_i+1]) and ground-truth global poses.
pub fn trajectory_error(pred: &[Mat4], gt_global: &[Mat4]) -> (f64, f64) {
    let gt_local: Vec<Mat4> = gt_global
        .windows(2)
        .map(|w| invert_rigid(&mul(&invert_rigid(&w[0]), &w[1])))
        .collect();
    let track = 5;
    let ates: Vec<f64> = (0..gt_global.len().saturating_sub(1))
        .map(|i| {
            let end = (i + track - 1).min(pred.len());
            let gend = (i + track - 1).min(gt_local.len());
            compute_ate(&dump_xyz(&gt_local[i..gend]), &dump_xyz(&pred[i..end]))
        })
        .collect();
    let n = ates.len().max(1) as f64;
    let mean = ates.iter().sum::<f64>() / n;
    let std = (ates.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n).sqrt();
    (mean, std)
}

/// The odometry evaluation: the pose network on consecutive frames (cat[I_i, I_i+1]) against
/// `poses/NN.txt`, as ATE over 5-frame snippets.
pub(super) fn run_pose_eval(
    req: &EvalRequest,
    sequence: u32,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<EvalReport> {
    let lines = read_split(&req.lines_file)?;
    let odom = KittiOdometry {
        root: req.data_path.clone(),
    };
    let poses_path = req.data_path.join(format!("poses/{sequence:02}.txt"));
    let gt = crate::data::kitti::read_poses(&poses_path)?;
    let first = lines[0].frame.max(0) as usize;
    let last = first + lines.len();
    if gt.len() <= last {
        return Err(Error::file(
            &poses_path,
            format!(
                "{} poses, the split needs frames {first}..={last}",
                gt.len()
            ),
        ));
    }
    let model = load_model(&req.model, LoadOptions::default(), device)?;
    let load = |line: &SplitLine| -> Result<Tensor<4>> {
        let path = odom.image(line)?;
        Ok(model.prepare(&load_rgb(&path)?))
    };
    progress.start("pairs", lines.len() as u64);
    let mut pred = Vec::with_capacity(lines.len());
    for line in &lines {
        let pose = model.pose().ok_or_else(|| {
            Error::file(
                &req.model,
                "the odometry splits score the pose network, which is not there",
            )
        })?;
        let out = pose.forward(load(line)?, load(&line.offset(1))?);
        let m = to_vec(manydepth::model::pose_matrix(&out, false));
        pred.push(std::array::from_fn(|r| {
            std::array::from_fn(|c| m[r * 4 + c] as f64)
        }));
        progress.advance(1, "");
    }
    progress.finish();
    let (mean, std) = trajectory_error(&pred, &gt[first..=last]);
    let report = EvalReport {
        split: req.split,
        ttr_steps: 0,
        mode: Mode::Multi,
        eval_teacher: false,
        frames: pred.len(),
        median_scaling: false,
        scale_factor: 1.0,
        ratio_median: None,
        ratio_std: None,
        metrics: None,
        moving: None,
        static_pixels: None,
        trajectory_error: Some(TrajectoryError { mean, std }),
        diagnostics: None,
    };
    Ok(report)
}

/// Absolute trajectory error over 5-frame snippets.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryError {
    /// The mean.
    pub mean: f64,
    /// The standard deviation.
    pub std: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn translation(x: f64) -> Mat4 {
        [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, x],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    #[test]
    fn a_scaled_copy_of_the_trajectory_has_no_error() {
        let gt: Vec<_> = (0..10).map(|i| translation(i as f64)).collect();
        // Relative poses a third of the true motion: scale alignment removes it.
        let pred: Vec<_> = (0..9)
            .map(|_| invert_rigid(&translation(1.0 / 3.0)))
            .collect();
        let (mean, _) = trajectory_error(&pred, &gt);
        assert!(mean < 1e-9, "{mean}");
        let wrong: Vec<_> = (0..9)
            .map(|i| invert_rigid(&translation(if i % 2 == 0 { 1.0 } else { 0.0 })))
            .collect();
        assert!(trajectory_error(&wrong, &gt).0 > 1e-3);
    }
}
