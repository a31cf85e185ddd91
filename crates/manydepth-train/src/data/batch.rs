//! A training batch: the frames of each sample at every loss scale, and the cameras.

use std::collections::BTreeMap;

use burn::tensor::{Device, Tensor};
use manydepth::geometry::{invert4, matrix_tensor};
use manydepth::Intrinsics;

use crate::error::{Error, Result};

/// Scales of the loss pyramid (full, 1/2, 1/4, 1/8).
pub const SCALES: usize = 4;

/// One frame of a batch: the plain pyramid (for the losses) and the colour-augmented full-scale
/// image (for the networks).
#[derive(Debug, Clone)]
pub struct FrameImages {
    /// `[batch, 3, height / 2^s, width / 2^s]` for s = 0..3, in [0, 1].
    pub color: Vec<Tensor<4>>,
    /// `[batch, 3, height, width]`, in [0, 1].
    pub color_aug: Tensor<4>,
}

/// The frames of a batch by offset, with the cameras at each scale.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Keyed by frame offset (0 is the current frame).
    pub frames: BTreeMap<i32, FrameImages>,
    /// Intrinsics `[batch, 4, 4]` for each scale.
    pub k: Vec<Tensor<3>>,
    /// Their inverses.
    pub inv_k: Vec<Tensor<3>>,
    /// Ground truth, for the controls that train with it (empty otherwise).
    pub truth: BatchTruth,
}

/// What a batch carries of the ground truth.
#[derive(Debug, Clone, Default)]
pub struct BatchTruth {
    /// The true relative poses by frame offset (the current camera's points in that frame's
    /// camera, as the pose network's `cam_T_cam`), in metres, mirrored with flipped samples,
    /// `[batch, 4, 4]`.
    pub poses: BTreeMap<i32, Tensor<3>>,
    /// The current frame's true depth at the network's size, mirrored with flipped samples,
    /// `[batch, 1, height, width]`, 0 where there is none.
    pub depth: Option<Tensor<4>>,
}

/// Which ground truth a loader reads into its batches.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TruthNeeds {
    /// The relative poses of every frame of a sample.
    pub poses: bool,
    /// The current frame's depth.
    pub depth: bool,
}

/// Each sample's K and K⁻¹ at every scale of a `width` x `height` network input, stacked over
/// the batch: `(k[s], inv_k[s])`, each `[batch, 4, 4]`.
pub fn camera_pyramid(
    cameras: &[Intrinsics],
    width: usize,
    height: usize,
    device: &Device,
) -> Result<(Vec<Tensor<3>>, Vec<Tensor<3>>)> {
    let (mut k, mut inv_k) = (vec![], vec![]);
    for s in 0..SCALES {
        let (mut ks, mut invs) = (vec![], vec![]);
        for camera in cameras {
            let m = camera.scaled((width >> s) as f64, (height >> s) as f64);
            let inv = invert4(m)
                .ok_or_else(|| Error::option("intrinsics", "the matrix is not invertible"))?;
            ks.push(matrix_tensor(&m, 1, device));
            invs.push(matrix_tensor(&inv, 1, device));
        }
        k.push(Tensor::cat(ks, 0));
        inv_k.push(Tensor::cat(invs, 0));
    }
    Ok((k, inv_k))
}
