//! What one step computes and how: the published trainer's loss options, and the two controls
//! (true poses, true depth) that replace a part of the self-supervision.

use burn::tensor::Tensor;

use crate::data::batch::{TruthNeeds, SCALES};
use crate::error::{factor_above_zero, Error, Result};
use manydepth::geometry::DepthRange;
use manydepth::model::DepthBinning;

/// What one step computes and how: the published trainer's loss options.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepConfig {
    /// Loss scales, each in 0..4 (the published 0, 1, 2, 3).
    pub scales: Vec<usize>,
    /// Frames the loss reconstructs the current one from, after 0 (the published -1, 1).
    pub source_ids: Vec<i32>,
    /// Previous (negative) and, with the future frame, next frames in the cost volume.
    pub lookup_ids: Vec<i32>,
    /// The range the sigmoid disparity maps to for the losses.
    pub depth: DepthRange,
    /// Cost-volume planes.
    pub num_depth_bins: usize,
    /// How they are spaced.
    pub binning: DepthBinning,
    /// Weight of the edge-aware smoothness at scale 0 (halved per scale).
    pub disparity_smoothness: f64,
    /// Losses at each scale's own resolution (Monodepth v1) instead of upsampled.
    pub v1_multiscale: bool,
    /// Average the reprojection over sources instead of the minimum.
    pub avg_reprojection: bool,
    /// The teacher's automasking of static pixels.
    pub automasking: bool,
    /// SSIM in the photometric error (else L1 alone).
    pub ssim: bool,
    /// The consistency mask that distrusts the cost volume where the teacher disagrees.
    pub motion_masking: bool,
    /// Mask out augmented samples from the student's reprojection loss.
    pub matching_augmentation: bool,
    /// What the student's consistency loss compares with the teacher's (depth, as published).
    #[serde(default)]
    pub consistency_on: ConsistencyQuantity,
    /// Where the poses come from (the pose network, as published).
    #[serde(default)]
    pub poses: PoseSource,
    /// The pose network's translations are multiplied by this wherever the step uses them (1,
    /// as published, whose decoder ends in x0.01). Its output is linear in its last
    /// convolution, so the models written keep the published decoder, the factor folded in
    /// ([`PoseDecoder::with_translation_scaled`](manydepth::model::PoseDecoder::with_translation_scaled)).
    #[serde(default = "unscaled")]
    pub pose_translation_scale: f64,
    /// What the networks learn from (photometric reprojection, as published).
    #[serde(default)]
    pub supervision: Supervision,
}

/// `pose_translation_scale`'s default, for configurations written before it existed.
fn unscaled() -> f64 {
    1.0
}

/// The quantity in which the student's consistency loss takes the L1 gap to the teacher.
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::VariantNames,
)]
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
pub enum ConsistencyQuantity {
    /// Depth (as published). Through the sigmoid, a pixel's gradient grows with the square of
    /// its depth, so far pixels (the sky, with the cost volume's range reaching 100) dominate.
    #[default]
    Depth,
    /// Disparity, one over depth: every pixel's gradient through the sigmoid is of one size,
    /// as the photometric loss's is.
    Disparity,
}

impl ConsistencyQuantity {
    /// `depth` as this quantity.
    pub fn of(self, depth: Tensor<4>) -> Tensor<4> {
        match self {
            ConsistencyQuantity::Depth => depth,
            ConsistencyQuantity::Disparity => depth.recip(),
        }
    }
}

/// Where a step's poses come from.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseSource {
    /// The pose network, trained by the teacher's loss (as published).
    #[default]
    Network,
    /// A control: the data set's true poses, with their translations multiplied by
    /// `translation_scale`, for the reprojection and the cost volume alike; the pose network
    /// is not run. The untrained networks predict depths of about 0.2 units, so metric
    /// translations of metres would move every pixel out of the frame; evaluation scales each
    /// prediction to the ground truth's median, so the scale costs nothing there.
    GroundTruth {
        /// The factor on the true translations.
        translation_scale: f64,
    },
}

/// What a step's networks learn from.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Supervision {
    /// Photometric reprojection from the neighbouring frames (as published).
    #[default]
    Photometric,
    /// A control: the teacher alone, by the true depth (the scale-invariant log loss on every
    /// loss scale, upsampled to the input as the photometric losses are): what the single-frame
    /// network can learn at the same budget. The student and the pose network are not run.
    GroundTruthDepth,
    /// A control: the pose network alone, by the photometric loss (automasked, as the
    /// teacher's) through the true depth times `depth_scale` in place of a network's (where the
    /// ground truth has none, the sky among it, the far end of the output range): whether the
    /// pose network can learn the motion when the depth is right. The depth networks are not
    /// run.
    PoseByTrueDepth {
        /// The factor on the true depths (metres), so that the translations to learn are of
        /// the size the untrained pose network starts near.
        depth_scale: f64,
    },
}

impl Default for StepConfig {
    /// The published defaults.
    fn default() -> Self {
        StepConfig {
            scales: vec![0, 1, 2, 3],
            source_ids: vec![-1, 1],
            lookup_ids: vec![-1],
            depth: DepthRange::OUTPUT,
            num_depth_bins: 96,
            binning: DepthBinning::Linear,
            disparity_smoothness: 1e-3,
            v1_multiscale: false,
            avg_reprojection: false,
            automasking: true,
            ssim: true,
            motion_masking: true,
            matching_augmentation: true,
            consistency_on: ConsistencyQuantity::Depth,
            poses: PoseSource::Network,
            pose_translation_scale: 1.0,
            supervision: Supervision::Photometric,
        }
    }
}

impl StepConfig {
    /// Every frame a sample needs, current first: the loss sources, then lookup frames not
    /// among them.
    pub fn frame_ids(&self) -> Vec<i32> {
        let mut ids = vec![0];
        for &id in self.source_ids.iter().chain(&self.lookup_ids) {
            if !ids.contains(&id) {
                ids.push(id);
            }
        }
        ids
    }

    /// Checks what the step's indexing relies on, naming the field and the rule.
    pub fn validate(&self) -> Result<()> {
        if self.scales.is_empty() || self.scales.iter().any(|&s| s >= SCALES) {
            return Err(Error::option(
                "step.scales",
                format!(
                    "each scale must be in 0..{SCALES}, and one at least (got {:?})",
                    self.scales
                ),
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        if let Some(dup) = self.scales.iter().find(|s| !seen.insert(**s)) {
            return Err(Error::option("step.scales", format!("{dup} appears twice")));
        }
        let mut seen = std::collections::BTreeSet::new();
        if self.source_ids.is_empty()
            || self.source_ids.contains(&0)
            || !self.source_ids.iter().all(|f| seen.insert(*f))
        {
            return Err(Error::option(
                "step.source_ids",
                format!(
                    "the frames the current one is reconstructed from: at least one, none of \
                     them 0 (the current frame), each once (got {:?})",
                    self.source_ids
                ),
            ));
        }
        if self.lookup_ids.is_empty() || self.lookup_ids.contains(&0) {
            return Err(Error::option(
                "step.lookup_ids",
                "at least one lookup frame, not the current one",
            ));
        }
        self.depth
            .check()
            .map_err(|problem| Error::option("step.depth", problem))?;
        if self.num_depth_bins == 0 {
            return Err(Error::option("step.num_depth_bins", "must be at least 1"));
        }
        if !(self.disparity_smoothness.is_finite() && self.disparity_smoothness >= 0.0) {
            return Err(Error::option(
                "step.disparity_smoothness",
                "must be finite and not negative",
            ));
        }
        if let Supervision::PoseByTrueDepth { depth_scale } = self.supervision {
            if !(depth_scale.is_finite() && depth_scale > 0.0) {
                return Err(Error::option(
                    "step.supervision",
                    format!("the true depths' scale must be above 0 (got {depth_scale})"),
                ));
            }
        }
        factor_above_zero("step.pose_translation_scale", self.pose_translation_scale)?;
        if let PoseSource::GroundTruth { translation_scale } = self.poses {
            if !(translation_scale.is_finite() && translation_scale > 0.0) {
                return Err(Error::option(
                    "step.poses",
                    format!(
                        "the true translations' scale must be above 0 (got {translation_scale})"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The ground truth a batch must carry for this step.
    pub fn truth_needs(&self) -> TruthNeeds {
        TruthNeeds {
            poses: matches!(self.poses, PoseSource::GroundTruth { .. }),
            depth: matches!(
                self.supervision,
                Supervision::GroundTruthDepth | Supervision::PoseByTrueDepth { .. }
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use manydepth::to_vec;

    #[test]
    fn the_consistency_quantity_is_depth_or_its_inverse() {
        let device = manydepth::DeviceSpec::Cpu.open().unwrap();
        let depth = Tensor::<4>::from_floats([[[[0.5f32, 4.0]]]], &device);
        assert_eq!(
            to_vec(ConsistencyQuantity::Depth.of(depth.clone())),
            [0.5, 4.0]
        );
        assert_eq!(
            to_vec(ConsistencyQuantity::Disparity.of(depth)),
            [2.0, 0.25]
        );
        assert_eq!("disparity".parse(), Ok(ConsistencyQuantity::Disparity));
        assert_eq!(
            StepConfig::default().consistency_on,
            ConsistencyQuantity::Depth
        );
    }
}
