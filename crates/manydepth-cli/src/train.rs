//! `manydepth train`: the published trainer's command line, turned into the library's typed
//! options (every default comes from them).

use std::path::PathBuf;

use anyhow::{bail, Result};
use manydepth::model::{DepthBinning, ResnetDepth};
use manydepth::{DepthRange, DeviceSpec};
use manydepth_train::step::{ConsistencyQuantity, StepConfig};
use manydepth_train::trainer::options::{
    DataOptions, Dataset, EncoderInit, LoadWeights, ModelOptions, Network, RunOptions, Schedule,
    Split,
};
use manydepth_train::{TrainOptions, Trainer};

use crate::memory;
use crate::progress::Bar;
use crate::values::{count, number, one_of, WeightsInit};

fn defaults() -> TrainOptions {
    TrainOptions::default()
}

/// Every option of the published trainer, with its default.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainFlags {
    /// Root of the training data.
    #[arg(long)]
    pub data_path: PathBuf,
    /// Where runs are written (a folder per --model-name).
    #[arg(long, default_value_os_t = defaults().run.log_dir)]
    pub log_dir: PathBuf,
    /// The run's folder under --log-dir.
    #[arg(long, default_value_t = defaults().run.model_name)]
    pub model_name: String,
    /// Which split's `train_files.txt` (and `val_files.txt`) to read.
    #[arg(long, default_value_t = defaults().data.split, value_parser = one_of::<Split>())]
    pub split: Split,
    /// The layout of --data-path.
    #[arg(long, default_value_t = defaults().data.dataset, value_parser = one_of::<Dataset>())]
    pub dataset: Dataset,
    /// ResNet depth: 18, 34, 50, 101 or 152.
    #[arg(long, default_value_t = defaults().model.resnet.layers(), value_parser = parse_layers)]
    pub num_layers: usize,
    /// How the cost volume's planes are spaced: linear or inverse.
    #[arg(long, default_value_t = defaults().step.binning, value_parser = one_of::<DepthBinning>())]
    pub depth_binning: DepthBinning,
    /// Cost-volume planes (1 to 1024).
    #[arg(long, default_value_t = defaults().step.num_depth_bins, allow_negative_numbers = true, value_parser = count(1, 1024))]
    pub num_depth_bins: usize,
    /// Input height (a multiple of 32, 64 to 4096).
    #[arg(long, default_value_t = defaults().model.height, allow_negative_numbers = true, value_parser = count(64, 4096))]
    pub height: usize,
    /// Input width (a multiple of 32, 64 to 4096).
    #[arg(long, default_value_t = defaults().model.width, allow_negative_numbers = true, value_parser = count(64, 4096))]
    pub width: usize,
    /// Weight of the edge-aware smoothness.
    #[arg(long, default_value_t = defaults().step.disparity_smoothness, allow_negative_numbers = true, value_parser = number(0.0, 1e6, false))]
    pub disparity_smoothness: f64,
    /// Loss scales.
    #[arg(long, num_args = 1.., value_delimiter = ',', default_values_t = defaults().step.scales, allow_negative_numbers = true, value_parser = count(0, 3))]
    pub scales: Vec<usize>,
    /// Nearest depth of the network's output.
    #[arg(long, default_value_t = defaults().step.depth.min, allow_negative_numbers = true, value_parser = number(0.0, 1000.0, true))]
    pub min_depth: f64,
    /// Farthest depth of the network's output.
    #[arg(long, default_value_t = defaults().step.depth.max, allow_negative_numbers = true, value_parser = number(0.0, 10000.0, true))]
    pub max_depth: f64,
    /// Frames the loss reconstructs the current frame from (0 first, each within -16..=16).
    #[arg(long, num_args = 1.., value_delimiter = ',', allow_negative_numbers = true,
        default_values_t = std::iter::once(0).chain(defaults().step.source_ids).collect::<Vec<i32>>(), value_parser = clap::value_parser!(i32).range(-16..=16))]
    pub frame_ids: Vec<i32>,
    /// Previous frames in the cost volume (1 to 8).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = count(1, manydepth::StreamOptions::MAX_MATCHING_FRAMES as u64))]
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
    /// What the student's consistency loss compares with the teacher's: depth (as published)
    /// or disparity (every pixel's gradient of one size, the far ones no longer dominating).
    #[arg(long, default_value_t = defaults().step.consistency_on, value_parser = one_of::<ConsistencyQuantity>())]
    pub consistency_on: ConsistencyQuantity,
    /// The pose network's translations times this, in the reprojection and the cost volume
    /// (not published: 1 by default). With the published x0.01 a network trained from scratch
    /// starts with translations far too short for the depths it can predict; the models
    /// written keep the published decoder, the factor folded into its last convolution.
    #[arg(long, default_value_t = defaults().step.pose_translation_scale, allow_negative_numbers = true, value_parser = number(0.0, 1e6, true))]
    pub pose_translation_scale: f64,
    /// Samples per step (split evenly over --devices; 1 to 1024).
    #[arg(long, default_value_t = defaults().schedule.batch_size, allow_negative_numbers = true, value_parser = count(1, 1024))]
    pub batch_size: usize,
    /// Adam's learning rate (0 to 1e6).
    #[arg(long, default_value_t = defaults().schedule.learning_rate, allow_negative_numbers = true, value_parser = number(0.0, 1e6, false))]
    pub learning_rate: f64,
    /// Epochs to train.
    #[arg(long, default_value_t = defaults().schedule.num_epochs, allow_negative_numbers = true, value_parser = count(1, 100_000))]
    pub num_epochs: usize,
    /// The learning rate drops tenfold every this many epochs.
    #[arg(long, default_value_t = defaults().schedule.scheduler_step_size, allow_negative_numbers = true, value_parser = count(1, 100_000))]
    pub scheduler_step_size: usize,
    /// Freeze the teacher and pose networks from the start.
    #[arg(long)]
    pub freeze_teacher_and_pose: bool,
    /// Freeze the teacher and pose networks at this epoch.
    #[arg(long, default_value_t = defaults().schedule.freeze_teacher_epoch, allow_negative_numbers = true, value_parser = count(0, 100_000))]
    pub freeze_teacher_epoch: usize,
    /// Freeze at this step instead of by epoch.
    #[arg(long, allow_negative_numbers = true, value_parser = count(0, 1_000_000_000))]
    pub freeze_teacher_step: Option<usize>,
    /// Seed of the initial weights, the sampling order and the augmentations.
    #[arg(long, default_value_t = defaults().schedule.seed)]
    pub seed: u64,
    /// Losses at every scale's own resolution (Monodepth v1).
    #[arg(long)]
    pub v1_multiscale: bool,
    /// Average the reprojection over sources instead of the minimum.
    #[arg(long)]
    pub avg_reprojection: bool,
    /// No automasking of static pixels in the teacher's loss.
    #[arg(long)]
    pub disable_automasking: bool,
    /// L1 alone as the photometric error.
    #[arg(long)]
    pub no_ssim: bool,
    /// How the encoders start (the published code's default is pretrained).
    #[arg(long, value_enum, default_value_t = WeightsInit::Scratch)]
    pub weights_init: WeightsInit,
    /// torchvision's ImageNet checkpoint for --weights-init pretrained (e.g. resnet18-f37072fd.pth).
    #[arg(long)]
    pub imagenet_weights: Option<PathBuf>,
    /// Start from this model folder (official .pth or ours).
    #[arg(long)]
    pub load_weights_folder: Option<PathBuf>,
    /// Networks taken from --load-weights-folder (default: encoder, depth, pose-encoder, pose).
    #[arg(long, num_args = 1.., value_delimiter = ',', value_parser = one_of::<Network>())]
    pub models_to_load: Option<Vec<Network>>,
    /// Take the teacher from this folder.
    #[arg(long)]
    pub mono_weights_folder: Option<PathBuf>,
    /// Log every this many batches in the first 2000 steps (then every 2000 steps).
    #[arg(long, default_value_t = defaults().run.log_frequency, allow_negative_numbers = true, value_parser = count(1, 1_000_000))]
    pub log_frequency: usize,
    /// Save a checkpoint every this many epochs (and at the end).
    #[arg(long, default_value_t = defaults().run.save_frequency, allow_negative_numbers = true, value_parser = count(1, 100_000))]
    pub save_frequency: usize,
    /// Keep only the newest N checkpoints (about 0.6 GB each at ResNet-18); all without.
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 10_000))]
    pub keep_checkpoints: Option<usize>,
    /// Continue the run from the last checkpoint in its folder (which must exist).
    #[arg(long)]
    pub resume: bool,
    /// Replace an earlier run in the run folder (a new run there is refused without it).
    #[arg(long, conflicts_with = "resume")]
    pub overwrite: bool,
    /// The split files' folder (the published `splits/`).
    #[arg(long, default_value_os_t = defaults().data.splits_dir)]
    pub splits_dir: PathBuf,
    /// Normalised intrinsics JSON (3x3) for --dataset video-folder.
    #[arg(long)]
    pub intrinsics: Option<PathBuf>,
    /// Neighbouring frames are this many frames apart: the supervising frames (-N, 0, +N) and
    /// the lookup frame (KITTI raw, KITTI odometry, video folders; samples without frames that
    /// far are left out).
    #[arg(long, default_value_t = defaults().data.frame_stride, allow_negative_numbers = true, value_parser = count(1, 100))]
    pub frame_stride: usize,
    /// Stop after this many steps (none: run every epoch).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 1_000_000_000))]
    pub max_steps: Option<usize>,
    /// Warm-up: the learning rate grows linearly from a tenth at step 1 to the full rate at
    /// step N (not published: off by default).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 1_000_000_000))]
    pub lr_warmup_steps: Option<usize>,
    /// Scale the gradients of all trained parameters together down to this L2 norm before
    /// each step where they exceed it (not published: off by default).
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e12, true))]
    pub clip_grad_norm: Option<f64>,
    /// Train the pose network alone for the first N steps, so that it learns the camera's
    /// motion before the depth networks learn their scale from it (not published: off by
    /// default).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 1_000_000_000))]
    pub pose_warmup_steps: Option<usize>,
    /// The pose network learns at N times the learning rate (not published: 1 by default).
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e6, true))]
    pub pose_lr_scale: Option<f64>,
}

/// The networks `--load-weights-folder` gives by default, as published.
pub const DEFAULT_MODELS_TO_LOAD: [Network; 4] = [
    Network::Encoder,
    Network::Depth,
    Network::PoseEncoder,
    Network::Pose,
];

fn parse_layers(s: &str) -> Result<usize, String> {
    match s.parse::<usize>().ok().and_then(ResnetDepth::from_layers) {
        Some(r) => Ok(r.layers()),
        None => Err(format!("'{s}' is not one of 18, 34, 50, 101, 152")),
    }
}

impl TrainFlags {
    /// The library's options, after the rules only the command line can break (flags that
    /// need or exclude each other).
    pub fn options(&self) -> Result<TrainOptions> {
        let options = TrainOptions {
            model: ModelOptions {
                resnet: ResnetDepth::from_layers(self.num_layers).expect("checked by the parser"),
                height: self.height,
                width: self.width,
                encoder_init: self.encoder_init()?,
                load_weights: self.load_weights()?,
                mono_weights_folder: self.mono_weights_folder.clone(),
            },
            step: self.step_config()?,
            data: DataOptions {
                data_path: self.data_path.clone(),
                dataset: self.dataset,
                split: self.split,
                splits_dir: self.splits_dir.clone(),
                intrinsics: self.intrinsics.clone(),
                frame_stride: self.frame_stride,
            },
            schedule: Schedule {
                batch_size: self.batch_size,
                learning_rate: self.learning_rate,
                num_epochs: self.num_epochs,
                scheduler_step_size: self.scheduler_step_size,
                freeze_teacher_and_pose: self.freeze_teacher_and_pose,
                freeze_teacher_epoch: self.freeze_teacher_epoch,
                freeze_teacher_step: self.freeze_teacher_step,
                max_steps: self.max_steps,
                seed: self.seed,
                lr_warmup_steps: self.lr_warmup_steps,
                clip_grad_norm: self.clip_grad_norm,
                pose_warmup_steps: self.pose_warmup_steps,
                pose_lr_scale: self.pose_lr_scale,
            },
            run: RunOptions {
                log_dir: self.log_dir.clone(),
                model_name: self.model_name.clone(),
                log_frequency: self.log_frequency,
                save_frequency: self.save_frequency,
                keep_checkpoints: self.keep_checkpoints,
                resume: self.resume,
                overwrite: self.overwrite,
            },
        };
        options.validate()?;
        Ok(options)
    }

    /// `--weights-init` with `--imagenet-weights`, which it needs or excludes.
    fn encoder_init(&self) -> Result<EncoderInit> {
        Ok(match (self.weights_init, &self.imagenet_weights) {
            (WeightsInit::Pretrained, Some(file)) => EncoderInit::ImageNet(file.clone()),
            (WeightsInit::Pretrained, None) => bail!(
                "--weights-init pretrained: needs --imagenet-weights FILE, torchvision's ImageNet \
                 checkpoint (resnet18-f37072fd.pth for ResNet-18, from download.pytorch.org/models); \
                 or use --weights-init scratch"
            ),
            (WeightsInit::Scratch, Some(_)) => bail!(
                "--imagenet-weights: given with --weights-init scratch, where it would be ignored \
                 (add --weights-init pretrained to start from it)"
            ),
            (WeightsInit::Scratch, None) => EncoderInit::Scratch,
        })
    }

    /// `--load-weights-folder` with `--models-to-load`, which needs it.
    fn load_weights(&self) -> Result<Option<LoadWeights>> {
        Ok(match (&self.load_weights_folder, &self.models_to_load) {
            (Some(folder), networks) => Some(LoadWeights {
                folder: folder.clone(),
                networks: networks
                    .clone()
                    .unwrap_or_else(|| DEFAULT_MODELS_TO_LOAD.to_vec()),
            }),
            (None, Some(_)) => bail!(
                "--models-to-load: names networks of --load-weights-folder, which is not given"
            ),
            (None, None) => None,
        })
    }

    /// What a step computes: the frames (`--frame-ids` from the current one, the lookup frames
    /// from `--num-matching-frames` and `--use-future-frame`) and the losses' switches.
    fn step_config(&self) -> Result<StepConfig> {
        if self.frame_ids.first() != Some(&0) {
            bail!(
                "--frame-ids: must start with 0, the current frame (got {:?})",
                self.frame_ids
            );
        }
        let mut lookup_ids = vec![];
        if self.use_future_frame {
            lookup_ids.push(1);
        }
        lookup_ids.extend((1..=self.num_matching_frames as i32).map(|i| -i));
        Ok(StepConfig {
            scales: self.scales.clone(),
            source_ids: self.frame_ids[1..].to_vec(),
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
            consistency_on: self.consistency_on,
            pose_translation_scale: self.pose_translation_scale,
            ..StepConfig::default()
        })
    }
}

/// The trainer's options and where it runs.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub flags: Box<TrainFlags>,
    /// Devices to split each batch over, e.g. `cuda:0,cuda:1` (gradients are summed on the
    /// first, which keeps the networks and the optimiser); without it, MANYDEPTH_DEVICE, else
    /// cpu.
    #[arg(long, visible_alias = "device", value_delimiter = ',')]
    pub devices: Option<Vec<DeviceSpec>>,
}

/// Trains and prints where the run ended.
pub fn run(args: &TrainArgs) -> Result<()> {
    let options = args.flags.options()?;
    let need = memory::training(
        options.model.width,
        options.model.height,
        options.step.num_depth_bins,
        options.schedule.batch_size,
    );
    memory::check_fits("a training step at these sizes", need)?;
    let specs = match (&args.devices, manydepth_cli::devices_from_env()?) {
        (Some(specs), _) => specs.clone(),
        (None, Some(specs)) => specs,
        (None, None) => vec![DeviceSpec::Cpu],
    };
    let devices = specs
        .iter()
        .map(|d| d.open())
        .collect::<Result<Vec<_>, _>>()?;
    // Ctrl-C or SIGTERM ends the run after the step under way, with a checkpoint there; a
    // second one ends it at once.
    let trainer = Trainer::new(options, &devices)?.stop_when(manydepth_cli::interrupt::stop_flag());
    if let Some((step, checkpoint)) = trainer.resumed_from() {
        eprintln!("resuming after step {step} from {}", checkpoint.display());
    }
    let summary = trainer.run(&mut Bar::default())?;
    println!(
        "{} steps, last loss {}; checkpoint: {}",
        summary.steps,
        summary
            .final_loss
            .map_or("none (no step taken)".into(), |l| format!("{l:.5}")),
        summary
            .last_checkpoint
            .map_or("none".into(), |p| p.display().to_string())
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        flags: TrainFlags,
    }

    fn parse(args: &[&str]) -> Result<TrainOptions> {
        let all = ["manydepth", "--data-path", "data"].iter().chain(args);
        <Cli as clap::Parser>::try_parse_from(all)?.flags.options()
    }

    #[test]
    fn the_command_line_defaults_are_the_published_ones() {
        let parsed = parse(&[]).unwrap();
        assert_eq!(parsed, TrainOptions::default());
    }

    #[test]
    fn flags_that_would_be_ignored_are_refused() {
        let err = parse(&["--imagenet-weights", "x.pth"])
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--imagenet-weights"), "{err}");
        let err = parse(&["--models-to-load", "encoder"])
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--models-to-load"), "{err}");
        let err = parse(&["--weights-init", "pretrained"])
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("--weights-init pretrained"), "{err}");
        let err = parse(&["--frame-ids=-1,0,1"]).unwrap_err().to_string();
        assert!(err.starts_with("--frame-ids"), "{err}");
    }
}
