//! The step's poses: the pose network's (for the loss, with gradients while it trains; for the
//! cost volume, without) or, in the gt-pose control, the data set's true ones.

use std::collections::BTreeMap;

use burn::tensor::{Tensor, TensorData};
use manydepth::geometry::chain_poses;
use manydepth::model::{pose_matrix, PoseOutput};

use super::{PoseSource, StepConfig, StepContext, TrainModels};
use crate::data::batch::Batch;

impl TrainModels {
    /// The poses of the loss's source frames, in temporal order: cat[I-1, I0] inverted,
    /// cat[I0, I1]; without gradients once the pose network is frozen.
    pub(super) fn loss_poses(&self, batch: &Batch, ctx: &StepContext) -> BTreeMap<i32, Tensor<3>> {
        if let PoseSource::GroundTruth { translation_scale } = ctx.config.poses {
            return true_poses(batch, &ctx.config.source_ids, translation_scale);
        }
        let aug = |f: i32| batch.frames[&f].color_aug.clone();
        ctx.config
            .source_ids
            .iter()
            .map(|&f| {
                let out = if f < 0 {
                    self.pose_output(aug(f), aug(0), ctx.config)
                } else {
                    self.pose_output(aug(0), aug(f), ctx.config)
                };
                let pose = pose_matrix(&out, f < 0);
                let pose = if ctx.train_teacher_and_pose {
                    pose
                } else {
                    pose.detach()
                };
                (f, pose)
            })
            .collect()
    }

    /// The pose network's output for `cat[first, second]`, its translations times the step's
    /// `pose_translation_scale`.
    fn pose_output(&self, first: Tensor<4>, second: Tensor<4>, opts: &StepConfig) -> PoseOutput {
        let out = self.pose.forward(first, second);
        if opts.pose_translation_scale == 1.0 {
            return out;
        }
        PoseOutput {
            translation: out.translation.mul_scalar(opts.pose_translation_scale),
            ..out
        }
    }

    /// The poses the cost volume matches with, without gradients, chained 0 -> -1 -> -2; zero
    /// where the lookup image is black (a missing frame).
    pub(super) fn matching_poses(
        &self,
        batch: &Batch,
        opts: &StepConfig,
    ) -> BTreeMap<i32, Tensor<3>> {
        let aug = |f: i32| batch.frames[&f].color_aug.clone();
        let poses = match opts.poses {
            PoseSource::GroundTruth { translation_scale } => {
                true_poses(batch, &opts.lookup_ids, translation_scale)
            }
            PoseSource::Network => self.network_matching_poses(batch, opts),
        };
        poses
            .into_iter()
            .map(|(f, pose)| {
                let present = aug(f)
                    .sum_dim(3)
                    .sum_dim(2)
                    .sum_dim(1)
                    .not_equal_elem(0.0)
                    .float(); // (B,1,1,1)
                let [b, _, _, _] = present.dims();
                (f, (pose * present.reshape([b, 1, 1])).detach())
            })
            .collect()
    }

    /// The pose network's poses for the cost volume, chained 0 -> -1 -> -2.
    pub(super) fn network_matching_poses(
        &self,
        batch: &Batch,
        opts: &StepConfig,
    ) -> BTreeMap<i32, Tensor<3>> {
        let aug = |f: i32| batch.frames[&f].color_aug.clone();
        // The pose network runs in the order of `lookup_ids` (the future frame first): each
        // pass updates its BatchNorm running statistics.
        let mut poses: BTreeMap<i32, Tensor<3>> = opts
            .lookup_ids
            .iter()
            .filter(|&&f| f > 0)
            .map(|&f| {
                (
                    f,
                    pose_matrix(&self.pose_output(aug(f - 1), aug(f), opts), false),
                )
            })
            .collect();
        let past: Vec<i32> = opts.lookup_ids.iter().copied().filter(|&f| f < 0).collect();
        // Each past frame's link maps the frame after it into it.
        let link = |f: i32| pose_matrix(&self.pose_output(aug(f), aug(f + 1), opts), true);
        if let Some(&first) = past.first() {
            let chained = chain_poses(link(first), past[1..].iter().map(|&f| link(f)));
            poses.extend(past.iter().copied().zip(chained));
        }
        poses
    }
}

/// The true poses of `frames` from the batch's ground truth, translations scaled.
fn true_poses(batch: &Batch, frames: &[i32], translation_scale: f64) -> BTreeMap<i32, Tensor<3>> {
    frames
        .iter()
        .map(|&f| {
            let pose = batch.truth.poses.get(&f).cloned().expect(
                "the loader reads the true poses for this control (StepConfig::truth_needs)",
            );
            // Scale the last column's first three rows: rotation and the bottom row stay.
            let device = pose.device();
            let mut factor = [[1.0f32; 4]; 4];
            for row in factor.iter_mut().take(3) {
                row[3] = translation_scale as f32;
            }
            let flat: Vec<f32> = factor.iter().flatten().copied().collect();
            let factor = Tensor::<3>::from_data(TensorData::new(flat, [1, 4, 4]), &device);
            (f, pose * factor)
        })
        .collect()
}
