//! Every option of the published trainer, with its default. With the `clap` feature the same
//! struct is the `manydepth train` command line.

use std::path::PathBuf;

use manydepth::model::matching_encoder::DepthBinning;
use manydepth::model::resnet::ResnetDepth;
use manydepth::DepthRange;

use crate::error::{Error, Result};
use crate::step::StepConfig;

/// The published split folders under `--splits-dir`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// `eigen_zhou`: KITTI raw without static frames (the published default).
    EigenZhou,
    /// `eigen_full`.
    EigenFull,
    /// `odom`: KITTI odometry sequences.
    Odom,
    /// `benchmark`.
    Benchmark,
    /// `cityscapes_preprocessed`: triplets.
    CityscapesPreprocessed,
    /// `manydepth synth` data (`<splits-dir>/synth`).
    Synth,
}

impl Split {
    /// The split's folder under `--splits-dir`.
    pub fn folder(self) -> &'static str {
        match self {
            Split::EigenZhou => "eigen_zhou",
            Split::EigenFull => "eigen_full",
            Split::Odom => "odom",
            Split::Benchmark => "benchmark",
            Split::CityscapesPreprocessed => "cityscapes_preprocessed",
            Split::Synth => "synth",
        }
    }
}

/// The layout of the training data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum Dataset {
    /// KITTI raw, stereo-rectified colour frames (`kitti` in the published code).
    Kitti,
    /// KITTI odometry sequences.
    KittiOdom,
    /// Preprocessed Cityscapes triplets.
    CityscapesPreprocessed,
    /// A folder of video frames with one intrinsics JSON.
    VideoFolder,
}

/// How the encoders start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum WeightsInit {
    /// ImageNet ResNet weights (`--imagenet-weights`, torchvision's file).
    Pretrained,
    /// Random.
    Scratch,
}

/// A network of a model folder, as `--models-to-load` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "snake_case")]
pub enum Network {
    /// The student's matching encoder.
    Encoder,
    /// The student's depth decoder.
    Depth,
    /// The pose network's encoder.
    PoseEncoder,
    /// The pose decoder.
    Pose,
    /// The teacher's encoder.
    MonoEncoder,
    /// The teacher's decoder.
    MonoDepth,
}

/// The options of a training run (the published trainer's, same names and defaults).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct TrainOptions {
    /// Root of the training data.
    #[cfg_attr(feature = "clap", arg(long))]
    pub data_path: Option<PathBuf>,
    /// Where runs are written (a folder per --model-name).
    #[cfg_attr(feature = "clap", arg(long, default_value = "runs"))]
    pub log_dir: PathBuf,
    /// The run's folder under --log-dir.
    #[cfg_attr(feature = "clap", arg(long, default_value = "mdp"))]
    pub model_name: String,
    /// Which split's `train_files.txt` (and `val_files.txt`) to read.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = Split::EigenZhou))]
    pub split: Split,
    /// The layout of --data-path.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = Dataset::Kitti))]
    pub dataset: Dataset,
    /// ResNet depth: 18, 34, 50, 101 or 152.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 18, value_parser = parse_layers))]
    pub num_layers: usize,
    /// How the cost volume's planes are spaced: linear or inverse.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = DepthBinning::Linear))]
    pub depth_binning: DepthBinning,
    /// Cost-volume planes.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 96))]
    pub num_depth_bins: usize,
    /// Input height (a multiple of 32, at least 64).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 192))]
    pub height: usize,
    /// Input width (a multiple of 32, at least 64).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 640))]
    pub width: usize,
    /// Weight of the edge-aware smoothness.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1e-3))]
    pub disparity_smoothness: f64,
    /// Loss scales.
    #[cfg_attr(feature = "clap", arg(long, num_args = 1.., value_delimiter = ',', default_values_t = vec![0, 1, 2, 3]))]
    pub scales: Vec<usize>,
    /// Nearest depth of the network's output.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 0.1))]
    pub min_depth: f64,
    /// Farthest depth of the network's output.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 100.0))]
    pub max_depth: f64,
    /// Frames the loss reconstructs the current frame from (0 first).
    #[cfg_attr(feature = "clap", arg(long, num_args = 1.., value_delimiter = ',', allow_negative_numbers = true, default_values_t = vec![0, -1, 1]))]
    pub frame_ids: Vec<i32>,
    /// Previous frames in the cost volume.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1))]
    pub num_matching_frames: usize,
    /// Also match against the next frame (not online).
    #[cfg_attr(feature = "clap", arg(long))]
    pub use_future_frame: bool,
    /// No static-camera or zero-cost-volume augmentation.
    #[cfg_attr(feature = "clap", arg(long))]
    pub no_matching_augmentation: bool,
    /// No consistency mask: the reprojection loss everywhere.
    #[cfg_attr(feature = "clap", arg(long))]
    pub disable_motion_masking: bool,
    /// Samples per step (split evenly over --devices).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 12))]
    pub batch_size: usize,
    /// Adam's learning rate.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1e-4))]
    pub learning_rate: f64,
    /// Epochs to train.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 20))]
    pub num_epochs: usize,
    /// The learning rate drops tenfold every this many epochs.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 15))]
    pub scheduler_step_size: usize,
    /// Freeze the teacher and pose networks from the start.
    #[cfg_attr(feature = "clap", arg(long))]
    pub freeze_teacher_and_pose: bool,
    /// Freeze the teacher and pose networks at this epoch.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 15))]
    pub freeze_teacher_epoch: usize,
    /// Freeze at this step instead of by epoch.
    #[cfg_attr(feature = "clap", arg(long))]
    pub freeze_teacher_step: Option<usize>,
    /// Seed of the initial weights, the sampling order and the augmentations (default 0).
    #[cfg_attr(feature = "clap", arg(long))]
    pub seed: Option<u64>,
    /// Losses at every scale's own resolution (Monodepth v1).
    #[cfg_attr(feature = "clap", arg(long))]
    pub v1_multiscale: bool,
    /// Average the reprojection over sources instead of the minimum.
    #[cfg_attr(feature = "clap", arg(long))]
    pub avg_reprojection: bool,
    /// No automasking of static pixels in the teacher's loss.
    #[cfg_attr(feature = "clap", arg(long))]
    pub disable_automasking: bool,
    /// L1 alone as the photometric error.
    #[cfg_attr(feature = "clap", arg(long))]
    pub no_ssim: bool,
    /// How the encoders start.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value_t = WeightsInit::Scratch))]
    pub weights_init: WeightsInit,
    /// torchvision's ImageNet checkpoint for --weights-init pretrained (e.g. resnet18-f37072fd.pth).
    #[cfg_attr(feature = "clap", arg(long))]
    pub imagenet_weights: Option<PathBuf>,
    /// Start from this model folder (official .pth or ours).
    #[cfg_attr(feature = "clap", arg(long))]
    pub load_weights_folder: Option<PathBuf>,
    /// Networks taken from --load-weights-folder.
    #[cfg_attr(feature = "clap", arg(long, value_enum, num_args = 1.., value_delimiter = ',',
        default_values_t = [Network::Encoder, Network::Depth, Network::PoseEncoder, Network::Pose]))]
    pub models_to_load: Vec<Network>,
    /// Take the teacher from this folder.
    #[cfg_attr(feature = "clap", arg(long))]
    pub mono_weights_folder: Option<PathBuf>,
    /// Log every this many batches in the first 2000 steps (then every 2000 steps).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 250))]
    pub log_frequency: usize,
    /// Save a checkpoint every this many epochs (and at the end).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1))]
    pub save_frequency: usize,
    /// Keep only the newest N checkpoints (each holds the networks, a copy for resuming and
    /// Adam's moments: about 0.6 GB at ResNet-18); all of them without.
    #[cfg_attr(feature = "clap", arg(long))]
    pub keep_checkpoints: Option<usize>,
    /// Continue the run from the last checkpoint in its folder (which must exist).
    #[cfg_attr(feature = "clap", arg(long))]
    pub resume: bool,
    /// The split files' folder (the published `splits/`).
    #[cfg_attr(feature = "clap", arg(long, default_value = "splits"))]
    pub splits_dir: PathBuf,
    /// Normalised intrinsics JSON (3x3) for --dataset video-folder.
    #[cfg_attr(feature = "clap", arg(long))]
    pub intrinsics: Option<PathBuf>,
    /// Neighbouring frames are this many frames apart: the supervising frames (-N, 0, +N) and
    /// the lookup frame (KITTI raw, KITTI odometry, video folders; samples without frames that
    /// far are left out).
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1))]
    pub frame_stride: usize,
    /// Stop after this many steps (none: run every epoch).
    #[cfg_attr(feature = "clap", arg(long))]
    pub max_steps: Option<usize>,
}

#[cfg(feature = "clap")]
fn parse_layers(s: &str) -> Result<usize, String> {
    match s.parse::<usize>().ok().and_then(ResnetDepth::from_layers) {
        Some(r) => Ok(r.layers()),
        None => Err(format!("'{s}' is not one of 18, 34, 50, 101, 152")),
    }
}

impl Default for TrainOptions {
    /// The published defaults.
    fn default() -> Self {
        TrainOptions {
            data_path: None,
            log_dir: "runs".into(),
            model_name: "mdp".into(),
            split: Split::EigenZhou,
            dataset: Dataset::Kitti,
            num_layers: 18,
            depth_binning: DepthBinning::Linear,
            num_depth_bins: 96,
            height: 192,
            width: 640,
            disparity_smoothness: 1e-3,
            scales: vec![0, 1, 2, 3],
            min_depth: 0.1,
            max_depth: 100.0,
            frame_ids: vec![0, -1, 1],
            num_matching_frames: 1,
            use_future_frame: false,
            no_matching_augmentation: false,
            disable_motion_masking: false,
            batch_size: 12,
            learning_rate: 1e-4,
            num_epochs: 20,
            scheduler_step_size: 15,
            freeze_teacher_and_pose: false,
            freeze_teacher_epoch: 15,
            freeze_teacher_step: None,
            seed: None,
            v1_multiscale: false,
            avg_reprojection: false,
            disable_automasking: false,
            no_ssim: false,
            weights_init: WeightsInit::Scratch,
            imagenet_weights: None,
            load_weights_folder: None,
            models_to_load: vec![
                Network::Encoder,
                Network::Depth,
                Network::PoseEncoder,
                Network::Pose,
            ],
            mono_weights_folder: None,
            log_frequency: 250,
            save_frequency: 1,
            keep_checkpoints: None,
            resume: false,
            splits_dir: "splits".into(),
            intrinsics: None,
            frame_stride: 1,
            max_steps: None,
        }
    }
}

impl TrainOptions {
    /// The step's configuration.
    pub fn step_config(&self) -> StepConfig {
        let mut lookup_ids = vec![];
        if self.use_future_frame {
            lookup_ids.push(1);
        }
        lookup_ids.extend((1..=self.num_matching_frames as i32).map(|i| -i));
        StepConfig {
            scales: self.scales.clone(),
            source_ids: self.frame_ids.iter().skip(1).copied().collect(),
            lookup_ids,
            depth: DepthRange {
                min: self.min_depth,
                max: self.max_depth,
            },
            num_depth_bins: self.num_depth_bins,
            binning: self.depth_binning,
            disparity_smoothness: self.disparity_smoothness,
            v1_multiscale: self.v1_multiscale,
            avg_reprojection: self.avg_reprojection,
            automasking: !self.disable_automasking,
            ssim: !self.no_ssim,
            motion_masking: !self.disable_motion_masking,
            matching_augmentation: !self.no_matching_augmentation,
        }
    }

    /// The ResNet the options name.
    pub fn resnet(&self) -> Result<ResnetDepth> {
        ResnetDepth::from_layers(self.num_layers).ok_or_else(|| {
            Error::option(
                "--num-layers",
                format!("{} is not one of 18, 34, 50, 101, 152", self.num_layers),
            )
        })
    }

    /// Checks every number and combination before any work, naming the option and the rule.
    pub fn validate(&self) -> Result<()> {
        let fail = |option: &str, problem: String| Err(Error::option(option, problem));
        self.resnet()?;
        if self.frame_ids.first() != Some(&0) {
            return fail(
                "--frame-ids",
                format!(
                    "must start with 0, the current frame (got {:?})",
                    self.frame_ids
                ),
            );
        }
        let mut seen = std::collections::BTreeSet::new();
        if let Some(dup) = self.frame_ids.iter().find(|f| !seen.insert(**f)) {
            return fail("--frame-ids", format!("{dup} appears twice"));
        }
        self.step_config().validate()?;
        if !self.width.is_multiple_of(32)
            || !self.height.is_multiple_of(32)
            || self.width.min(self.height) < 64
        {
            return fail(
                "--width/--height",
                format!(
                    "must be multiples of 32, at least 64 (got {}x{})",
                    self.width, self.height
                ),
            );
        }
        let positive = [
            ("--batch-size", self.batch_size),
            ("--num-epochs", self.num_epochs),
            ("--scheduler-step-size", self.scheduler_step_size),
            ("--log-frequency", self.log_frequency),
            ("--save-frequency", self.save_frequency),
            ("--frame-stride", self.frame_stride),
        ];
        for (option, value) in positive {
            if value == 0 {
                return fail(option, "must be at least 1".into());
            }
        }
        if self.max_steps == Some(0) {
            return fail("--max-steps", "must be at least 1".into());
        }
        if self.keep_checkpoints == Some(0) {
            return fail(
                "--keep-checkpoints",
                "must be at least 1 (the newest checkpoint is what --resume continues from)".into(),
            );
        }
        if !(self.learning_rate.is_finite() && self.learning_rate >= 0.0) {
            return fail(
                "--learning-rate",
                format!(
                    "must be finite and not negative (got {})",
                    self.learning_rate
                ),
            );
        }
        if self.model_name.is_empty()
            || self.model_name.contains(['/', '\\'])
            || self.model_name == ".."
        {
            return fail(
                "--model-name",
                format!("must be a plain folder name (got {:?})", self.model_name),
            );
        }
        if self.weights_init == WeightsInit::Pretrained && self.imagenet_weights.is_none() {
            return fail(
                "--weights-init pretrained",
                "needs --imagenet-weights FILE: torchvision's ImageNet checkpoint \
                 (resnet18-f37072fd.pth for ResNet-18, from download.pytorch.org/models); \
                 or use --weights-init scratch"
                    .into(),
            );
        }
        if self.dataset == Dataset::VideoFolder && self.intrinsics.is_none() {
            return fail(
                "--dataset video-folder",
                "needs --intrinsics JSON (the camera of the frames)".into(),
            );
        }
        if self.data_path.is_none() {
            return fail("--data-path", "is required".into());
        }
        Ok(())
    }
}

#[cfg(all(test, feature = "clap"))]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_defaults_are_the_published_ones() {
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            options: TrainOptions,
        }
        let parsed = <Cli as clap::Parser>::parse_from(["manydepth"]).options;
        assert_eq!(parsed, TrainOptions::default());
    }
}

#[cfg(test)]
mod validation_tests {
    use super::*;

    fn valid() -> TrainOptions {
        TrainOptions {
            data_path: Some("data".into()),
            ..TrainOptions::default()
        }
    }

    #[test]
    fn bad_numbers_are_refused_naming_the_option() {
        assert!(valid().validate().is_ok());
        let cases: Vec<(TrainOptions, &str)> = vec![
            (
                TrainOptions {
                    batch_size: 0,
                    ..valid()
                },
                "--batch-size",
            ),
            (
                TrainOptions {
                    num_depth_bins: 0,
                    ..valid()
                },
                "--num-depth-bins",
            ),
            (
                TrainOptions {
                    frame_ids: vec![0],
                    ..valid()
                },
                "--frame-ids",
            ),
            (
                TrainOptions {
                    frame_ids: vec![-1, 0],
                    ..valid()
                },
                "--frame-ids",
            ),
            (
                TrainOptions {
                    scales: vec![9],
                    ..valid()
                },
                "--scales",
            ),
            (
                TrainOptions {
                    learning_rate: f64::NAN,
                    ..valid()
                },
                "--learning-rate",
            ),
            (
                TrainOptions {
                    num_epochs: 0,
                    ..valid()
                },
                "--num-epochs",
            ),
            (
                TrainOptions {
                    min_depth: 10.0,
                    max_depth: 1.0,
                    ..valid()
                },
                "--min-depth",
            ),
            (
                TrainOptions {
                    width: 100,
                    ..valid()
                },
                "--width",
            ),
            (
                TrainOptions {
                    num_matching_frames: 0,
                    ..valid()
                },
                "--num-matching-frames",
            ),
            (
                TrainOptions {
                    data_path: None,
                    ..valid()
                },
                "--data-path",
            ),
        ];
        for (options, option) in cases {
            let err = options.validate().unwrap_err().to_string();
            assert!(err.starts_with(option), "{option}: {err}");
        }
    }
}
