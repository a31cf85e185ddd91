//! Odometry evaluation: absolute trajectory error on 5-frame snippets, scale aligned, as the
//! published pose evaluation computes it.

/// 4x4 matrix product.
fn mul(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| (0..4).map(|i| a[r][i] * b[i][c]).sum()))
}

/// The camera positions along chained relative transforms, starting at the origin.
pub fn dump_xyz(steps: &[[[f64; 4]; 4]]) -> Vec<[f64; 3]> {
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

/// Inverse of a rigid 4x4 transform.
pub fn invert_rigid(m: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    crate::geometry::invert4(*m).expect("rigid transforms invert")
}

/// Mean and std of the ATE over every 5-frame snippet, from predicted relative poses (frame i to
/// i+1, as the pose network gives them for cat[I_i, I_i+1]) and ground-truth global poses.
pub fn trajectory_error(pred: &[[[f64; 4]; 4]], gt_global: &[[[f64; 4]; 4]]) -> (f64, f64) {
    let gt_local: Vec<[[f64; 4]; 4]> = gt_global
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

/// KITTI odometry poses: one 3x4 row-major matrix per line.
pub fn read_poses(path: &std::path::Path) -> anyhow::Result<Vec<[[f64; 4]; 4]>> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read poses", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let v: Vec<f64> = l
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .with_context(|| format!("{}:{}: not numbers", path.display(), i + 1))?;
            anyhow::ensure!(
                v.len() == 12,
                "{}:{}: expected 12 numbers, got {}",
                path.display(),
                i + 1,
                v.len()
            );
            let mut m = [[0.0; 4]; 4];
            for r in 0..3 {
                m[r].copy_from_slice(&v[r * 4..r * 4 + 4]);
            }
            m[3][3] = 1.0;
            Ok(m)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn translation(x: f64) -> [[f64; 4]; 4] {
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
