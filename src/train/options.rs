//! Every option of the published trainer, with its default.

use std::path::PathBuf;

use clap::{Args, ValueEnum};

use crate::model::matching_encoder::DepthBinning;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    EigenZhou,
    EigenFull,
    Odom,
    Benchmark,
    CityscapesPreprocessed,
    /// `manydepth synth` data (`<splits-dir>/synth`).
    Synth,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Dataset {
    /// KITTI raw, stereo-rectified colour frames (`kitti` in the published code).
    Kitti,
    KittiOdom,
    CityscapesPreprocessed,
    /// A folder of video frames with one intrinsics JSON.
    VideoFolder,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WeightsInit {
    /// ImageNet ResNet weights (`--imagenet-weights`, torchvision's file).
    Pretrained,
    Scratch,
}

#[derive(Debug, Clone, Args, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    /// Root of the training data.
    #[arg(long)]
    pub data_path: Option<PathBuf>,
    /// Where runs are written (a folder per --model-name).
    #[arg(long, default_value = "runs")]
    pub log_dir: PathBuf,
    #[arg(long, default_value = "mdp")]
    pub model_name: String,
    #[arg(long, value_enum, default_value_t = Split::EigenZhou)]
    pub split: Split,
    #[arg(long, value_enum, default_value_t = Dataset::Kitti)]
    pub dataset: Dataset,
    /// KITTI frames are .png rather than .jpg.
    #[arg(long)]
    pub png: bool,
    /// ResNet depth: 18, 34, 50, 101 or 152.
    #[arg(long, default_value_t = 18, value_parser = parse_layers)]
    pub num_layers: usize,
    #[arg(long, value_enum, default_value_t = DepthBinning::Linear)]
    pub depth_binning: DepthBinning,
    #[arg(long, default_value_t = 96)]
    pub num_depth_bins: usize,
    #[arg(long, default_value_t = 192)]
    pub height: usize,
    #[arg(long, default_value_t = 640)]
    pub width: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub disparity_smoothness: f64,
    #[arg(long, num_args = 1.., value_delimiter = ',', default_values_t = vec![0, 1, 2, 3])]
    pub scales: Vec<usize>,
    #[arg(long, default_value_t = 0.1)]
    pub min_depth: f64,
    #[arg(long, default_value_t = 100.0)]
    pub max_depth: f64,
    /// Frames the loss reconstructs the current frame from (0 first).
    #[arg(long, num_args = 1.., value_delimiter = ',', allow_negative_numbers = true, default_values_t = vec![0, -1, 1])]
    pub frame_ids: Vec<i32>,
    /// Previous frames in the cost volume.
    #[arg(long, default_value_t = 1)]
    pub num_matching_frames: usize,
    /// Also match against the next frame (not online).
    #[arg(long)]
    pub use_future_frame: bool,
    /// No static-camera or zero-cost-volume augmentation.
    #[arg(long)]
    pub no_matching_augmentation: bool,
    /// No consistency mask: the reprojection loss everywhere.
    #[arg(long)]
    pub disable_motion_masking: bool,
    #[arg(long, default_value_t = 12)]
    pub batch_size: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub learning_rate: f64,
    #[arg(long, default_value_t = 20)]
    pub num_epochs: usize,
    #[arg(long, default_value_t = 15)]
    pub scheduler_step_size: usize,
    /// Freeze the teacher and pose networks from the start.
    #[arg(long)]
    pub freeze_teacher_and_pose: bool,
    #[arg(long, default_value_t = 15)]
    pub freeze_teacher_epoch: usize,
    /// Freeze at this step instead (-1: by epoch).
    #[arg(long, default_value_t = -1, allow_negative_numbers = true)]
    pub freeze_teacher_step: i64,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Losses at every scale's own resolution (Monodepth v1).
    #[arg(long)]
    pub v1_multiscale: bool,
    /// Average the reprojection over sources instead of the minimum.
    #[arg(long)]
    pub avg_reprojection: bool,
    #[arg(long)]
    pub disable_automasking: bool,
    #[arg(long)]
    pub no_ssim: bool,
    #[arg(long, value_enum, default_value_t = WeightsInit::Scratch)]
    pub weights_init: WeightsInit,
    /// torchvision's ImageNet checkpoint for --weights-init pretrained (e.g. resnet18-f37072fd.pth).
    #[arg(long)]
    pub imagenet_weights: Option<PathBuf>,
    /// Data-loading threads.
    #[arg(long, default_value_t = 4)]
    pub num_workers: usize,
    /// Start from this model folder (official .pth or ours).
    #[arg(long)]
    pub load_weights_folder: Option<PathBuf>,
    /// Networks taken from --load-weights-folder.
    #[arg(long, num_args = 1.., value_delimiter = ',', default_values_t = ["encoder".to_string(), "depth".to_string(), "pose_encoder".to_string(), "pose".to_string()],
          value_parser = ["encoder", "depth", "pose_encoder", "pose", "mono_encoder", "mono_depth"])]
    pub models_to_load: Vec<String>,
    /// Take the teacher from this folder.
    #[arg(long)]
    pub mono_weights_folder: Option<PathBuf>,
    #[arg(long, default_value_t = 250)]
    pub log_frequency: usize,
    #[arg(long, default_value_t = 1)]
    pub save_frequency: usize,
    /// Continue a run from the last checkpoint in its folder.
    #[arg(long)]
    pub resume: bool,
    /// The split files' folder (the published `splits/`).
    #[arg(long, default_value = "splits")]
    pub splits_dir: PathBuf,
    /// Normalised intrinsics JSON (3x3) for --dataset video-folder.
    #[arg(long)]
    pub intrinsics: Option<PathBuf>,
    /// For --dataset video-folder: neighbouring frames are this many frames apart.
    #[arg(long, default_value_t = 1)]
    pub frame_stride: usize,
    /// Stop after this many steps (0: run every epoch); for smoke runs.
    #[arg(long, default_value_t = 0)]
    pub max_steps: usize,
}

fn parse_layers(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n @ (18 | 34 | 50 | 101 | 152)) => Ok(n),
        _ => Err(format!("'{s}' is not one of 18, 34, 50, 101, 152")),
    }
}

impl TrainOptions {
    /// The frames the cost volume matches against, current first: [0, (1), -1, -2, ...].
    pub fn matching_ids(&self) -> Vec<i32> {
        let mut ids = vec![0];
        if self.use_future_frame {
            ids.push(1);
        }
        ids.extend((1..=self.num_matching_frames as i32).map(|i| -i));
        ids
    }

    /// Every frame a sample needs: the loss frames, then matching frames not among them.
    pub fn all_frame_ids(&self) -> Vec<i32> {
        let mut ids = self.frame_ids.clone();
        for id in self.matching_ids() {
            if !ids.contains(&id) {
                ids.push(id);
            }
        }
        ids
    }
}

impl Default for TrainOptions {
    /// The published defaults.
    fn default() -> Self {
        #[derive(clap::Parser)]
        struct Defaults {
            #[command(flatten)]
            options: TrainOptions,
        }
        <Defaults as clap::Parser>::parse_from(["manydepth"]).options
    }
}
