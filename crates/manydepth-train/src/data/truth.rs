//! Ground truth beside the frames, for the controls that train with it: depth maps, poses read
//! once per sequence file, and how a horizontal flip mirrors a relative pose.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use crate::transform::Mat4;

use super::kitti::read_poses;
use crate::error::Result;

/// A relative pose as seen in the mirrored images: x negated in both cameras.
pub(super) fn mirrored(pose: &Mat4) -> Mat4 {
    let sign = [-1.0, 1.0, 1.0, 1.0];
    let mut out = *pose;
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v *= sign[r] * sign[c];
        }
    }
    out
}

/// A depth map: metres, 0 where there is no ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major, `width * height` values.
    pub metres: Vec<f32>,
}

impl DepthMap {
    /// The map at `width` x `height`, each pixel taking the value nearest to its centre
    /// (ground truth is not interpolated across depth edges).
    pub fn resized(&self, width: usize, height: usize) -> DepthMap {
        let pick = |i: usize, from: usize, to: usize| ((i * 2 + 1) * from / (2 * to)).min(from - 1);
        let mut metres = Vec::with_capacity(width * height);
        for y in 0..height {
            let row = pick(y, self.height, height) * self.width;
            metres.extend((0..width).map(|x| self.metres[row + pick(x, self.width, width)]));
        }
        DepthMap {
            width,
            height,
            metres,
        }
    }

    /// The map mirrored left to right.
    pub fn flipped(&self) -> DepthMap {
        let metres = self
            .metres
            .chunks_exact(self.width)
            .flat_map(|row| row.iter().rev().copied())
            .collect();
        DepthMap {
            metres,
            ..self.clone()
        }
    }
}

/// The poses of each sequence file, read once.
#[derive(Debug, Default)]
pub(super) struct PoseFiles {
    read: Mutex<HashMap<PathBuf, Arc<Vec<Mat4>>>>,
}

impl PoseFiles {
    /// Entry `frame` of `file` (none beyond its end or for a missing file).
    pub(super) fn pose(&self, file: PathBuf, frame: i64) -> Result<Option<Mat4>> {
        let poses = {
            let mut read = self.read.lock().unwrap_or_else(|e| e.into_inner());
            match read.get(&file) {
                Some(poses) => poses.clone(),
                None if !file.is_file() => return Ok(None),
                None => {
                    let poses = Arc::new(read_poses(&file)?);
                    read.insert(file, poses.clone());
                    poses
                }
            }
        };
        Ok(usize::try_from(frame)
            .ok()
            .and_then(|f| poses.get(f).copied()))
    }
}
