//! The experiment's options and the recipe every run of a folder is trained with.

use std::path::PathBuf;

use anyhow::{bail, Result};
use manydepth::model::ResnetDepth;
use manydepth_cli::memory;
use manydepth_cli::values::WeightsInit;
use manydepth_cli::values::{count, number, number32, one_of};
use manydepth_cli::DeviceArgs;
use manydepth_train::step::{ConsistencyQuantity, PoseSource, StepConfig, Supervision};
use manydepth_train::trainer::checkpoint::last_checkpoint;
use manydepth_train::trainer::options::{
    DataOptions, Dataset, EncoderInit, ModelOptions, RunOptions, Schedule, Split,
};
use manydepth_train::TrainOptions;

use super::Variant;
use crate::synth::SynthOptions;

/// `manydepth-lab experiment`'s options.
#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentOptions {
    /// Folder for the data, the runs and the results.
    #[arg(long, default_value = "synth_experiment")]
    pub out: PathBuf,
    /// Sequences rendered.
    #[arg(long, default_value_t = 12, allow_negative_numbers = true, value_parser = count(4, 10_000))]
    pub sequences: usize,
    /// Frames per sequence.
    #[arg(long, default_value_t = 150, allow_negative_numbers = true, value_parser = count(3, 100_000))]
    pub frames: usize,
    /// Rendered frame width (the ground truth's).
    #[arg(long, default_value_t = 384, allow_negative_numbers = true, value_parser = count(8, 4096))]
    pub render_width: usize,
    /// Rendered frame height.
    #[arg(long, default_value_t = 128, allow_negative_numbers = true, value_parser = count(8, 4096))]
    pub render_height: usize,
    /// Network input width.
    #[arg(long, default_value_t = 192, allow_negative_numbers = true, value_parser = count(64, 4096))]
    pub width: usize,
    /// Network input height.
    #[arg(long, default_value_t = 64, allow_negative_numbers = true, value_parser = count(64, 4096))]
    pub height: usize,
    /// Samples per step.
    #[arg(long, default_value_t = 4, allow_negative_numbers = true, value_parser = count(1, 1024))]
    pub batch_size: usize,
    /// Training steps per model.
    #[arg(long, default_value_t = 600, allow_negative_numbers = true, value_parser = count(1, 1_000_000))]
    pub steps: usize,
    /// Evaluate every this many steps (0: only at the end).
    #[arg(long, default_value_t = 100, allow_negative_numbers = true, value_parser = count(0, 1_000_000))]
    pub eval_every: usize,
    /// Adam's learning rate.
    #[arg(long, default_value_t = 1e-4, allow_negative_numbers = true, value_parser = number(0.0, 1.0, false))]
    pub learning_rate: f64,
    /// Step at which the teacher and pose network freeze (default: 3/4 of --steps, as the
    /// published 15 of 20 epochs).
    #[arg(long, allow_negative_numbers = true, value_parser = count(0, 1_000_000_000))]
    pub freeze_teacher_step: Option<usize>,
    /// Seed of the synthetic data.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The camera's speed in the rendered data, relative to 0.5-1.5 m per frame
    /// (`synth --speed-scale`).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = number32(0.0, 10.0, true))]
    pub speed_scale: f32,
    /// Moving cars per 100 m of street in the rendered data (`synth --moving-cars`; 0: a static
    /// world).
    #[arg(long, default_value_t = 4.0, allow_negative_numbers = true, value_parser = number32(0.0, 100.0, false))]
    pub moving_cars: f32,
    /// Stops (camera still, traffic moving) per 100 frames in the rendered data (`synth --stops`).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = number32(0.0, 50.0, false))]
    pub stops: f32,
    /// The supervising frames and the lookup frame are this many frames apart (-N, 0, +N), in
    /// training and in the evaluation's lookup frame.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = count(1, 100))]
    pub frame_stride: usize,
    /// Training seeds (initial weights, sampling order, augmentation): every figure is a mean
    /// over them.
    #[arg(long, value_delimiter = ',', default_values_t = [0, 1, 2])]
    pub seeds: Vec<u64>,
    /// Which models to train in this invocation (the others are reported if already trained).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Variant::Manydepth, Variant::NoMotionMasking])]
    pub variants: Vec<Variant>,
    /// Held-out sequences rendered for testing (every --test-stride-th frame of each is
    /// scored: 30 frames per sequence of 150).
    #[arg(long, default_value_t = 2, allow_negative_numbers = true, value_parser = count(1, 1000))]
    pub test_sequences: usize,
    /// The controls' factor on true metres (gt-pose's translations, gt-depth's depths), so
    /// that the motion fits the untrained networks' depths of about 0.2 units.
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true, value_parser = number(0.0, 1000.0, true))]
    pub gt_pose_scale: f64,
    /// Warm-up: the learning rate grows linearly from a tenth at step 1 to the full rate at
    /// step N (`train --lr-warmup-steps`).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 1_000_000_000))]
    pub lr_warmup_steps: Option<usize>,
    /// Clip the joint gradient norm of all trained parameters (`train --clip-grad-norm`).
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e12, true))]
    pub clip_grad_norm: Option<f64>,
    /// The first N steps train the pose network alone (`train --pose-warmup-steps`).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 1_000_000_000))]
    pub pose_warmup_steps: Option<usize>,
    /// The pose network learns at N times the learning rate (`train --pose-lr-scale`).
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e6, true))]
    pub pose_lr_scale: Option<f64>,
    /// The pose network's translations times this (`train --pose-translation-scale`).
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e6, true))]
    pub pose_translation_scale: Option<f64>,
    /// Every loss at its scale's own resolution (`train --v1-multiscale`): the coarse scales
    /// see motions of many pixels at full resolution as a few.
    #[arg(long)]
    pub v1_multiscale: bool,
    /// What the student's consistency loss compares with the teacher's
    /// (`train --consistency-on`).
    #[arg(long, default_value_t = StepConfig::default().consistency_on, value_parser = one_of::<ConsistencyQuantity>())]
    pub consistency_on: ConsistencyQuantity,
    /// Keep training runs that go off track (their headline abs_rel more than
    /// --off-track-margin above the untrained networks', or the top third predicted nearer
    /// than the bottom) instead of stopping them there; a run an earlier invocation stopped
    /// goes on from its checkpoint.
    #[arg(long)]
    pub keep_off_track: bool,
    /// How far above the untrained abs_rel a scored step may be before its run is stopped.
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true, value_parser = number(0.0, 100.0, true))]
    pub off_track_margin: f64,
    /// torchvision's ImageNet ResNet-18 checkpoint (`resnet18-f37072fd.pth`): both encoders
    /// start from it, as in the paper (`train --weights-init pretrained`); from scratch without.
    #[arg(long)]
    pub imagenet_weights: Option<PathBuf>,
    /// `published_synth.py` logs (`seedN.log`) of the published code on the same data, for
    /// the curves and the plot.
    #[arg(long)]
    pub published_logs: Option<PathBuf>,
    /// Stop after the data, its ground truth and the untrained models (to train the variants
    /// in separate processes afterwards).
    #[arg(long)]
    pub prepare_only: bool,
    #[command(flatten)]
    pub device: DeviceArgs,
}

/// What every run of an experiment folder is trained with. A folder keeps the recipe it was
/// started with (`recipe.json`): runs of two recipes would be averaged together.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recipe {
    /// Network input width.
    pub width: usize,
    /// Network input height.
    pub height: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// Step at which the teacher and pose network freeze.
    pub freeze_step: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// How the encoders start.
    pub encoder_init: WeightsInit,
    /// The supervising and lookup frames are this many frames apart.
    #[serde(default = "one")]
    pub frame_stride: usize,
    /// The warm-up's length in steps, where there is one.
    #[serde(default)]
    pub lr_warmup_steps: Option<usize>,
    /// The joint gradient norm clipped to, where clipped.
    #[serde(default)]
    pub clip_grad_norm: Option<f64>,
    /// Losses at each scale's own resolution.
    #[serde(default)]
    pub v1_multiscale: bool,
    /// The pose network's steps alone at the start, where there are any.
    #[serde(default)]
    pub pose_warmup_steps: Option<usize>,
    /// The pose network's learning rate as a multiple of the rate, where it differs.
    #[serde(default)]
    pub pose_lr_scale: Option<f64>,
    /// The factor on the pose network's translations, where there is one.
    #[serde(default)]
    pub pose_translation_scale: Option<f64>,
    /// The controls' factor on true metres (gt-pose's translations, gt-depth's depths).
    #[serde(default = "tenth")]
    pub gt_pose_scale: f64,
    /// What the student's consistency loss compares with the teacher's.
    #[serde(default)]
    pub consistency_on: ConsistencyQuantity,
}

fn tenth() -> f64 {
    0.1
}

fn one() -> usize {
    1
}

impl Recipe {
    /// Where the encoders start, in words.
    pub fn encoders(&self) -> &'static str {
        match self.encoder_init {
            WeightsInit::Pretrained => "from ImageNet weights",
            WeightsInit::Scratch => "from scratch",
        }
    }
}

impl std::fmt::Display for Recipe {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}x{} batch {}, freeze at step {}, Adam {:e}, encoders {}, frame stride {}",
            self.width,
            self.height,
            self.batch_size,
            self.freeze_step,
            self.learning_rate,
            self.encoders(),
            self.frame_stride
        )?;
        if let Some(n) = self.lr_warmup_steps {
            write!(f, ", warm-up {n} steps")?;
        }
        if let Some(norm) = self.clip_grad_norm {
            write!(f, ", gradient norm clipped at {norm}")?;
        }
        if self.v1_multiscale {
            write!(f, ", losses at each scale's resolution (v1)")?;
        }
        if let Some(n) = self.pose_warmup_steps {
            write!(f, ", the pose network alone for {n} steps")?;
        }
        if let Some(scale) = self.pose_lr_scale {
            write!(f, ", the pose network at {scale}x the rate")?;
        }
        if let Some(scale) = self.pose_translation_scale {
            write!(f, ", pose translations x{scale}")?;
        }
        if self.consistency_on != ConsistencyQuantity::Depth {
            write!(f, ", consistency loss on {}", self.consistency_on)?;
        }
        Ok(())
    }
}

impl ExperimentOptions {
    pub(super) fn data_dir(&self) -> PathBuf {
        self.out.join("data")
    }

    pub(super) fn splits_dir(&self) -> PathBuf {
        self.data_dir().join("splits")
    }

    pub(super) fn freeze_step(&self) -> usize {
        self.freeze_teacher_step.unwrap_or(self.steps * 3 / 4)
    }

    /// The steps at which every model is scored, the last being `--steps`.
    pub(super) fn eval_steps(&self) -> Vec<usize> {
        let mut steps: Vec<usize> = match self.eval_every {
            0 => vec![],
            n => (1..)
                .map(|i| i * n)
                .take_while(|&s| s < self.steps)
                .collect(),
        };
        steps.push(self.steps);
        steps
    }

    pub(super) fn synth_options(&self) -> SynthOptions {
        SynthOptions {
            out: self.data_dir(),
            sequences: self.sequences,
            frames: self.frames,
            width: self.render_width,
            height: self.render_height,
            seed: self.seed,
            moving_cars: self.moving_cars,
            stops: self.stops,
            speed_scale: self.speed_scale,
            val_sequences: 1,
            test_sequences: self.test_sequences,
            test_stride: 5,
            supersample: 2,
            max_gt_depth: 80.0,
            overwrite: false,
        }
    }

    /// What the runs are trained with.
    pub(super) fn recipe(&self) -> Recipe {
        Recipe {
            width: self.width,
            height: self.height,
            batch_size: self.batch_size,
            freeze_step: self.freeze_step(),
            learning_rate: self.learning_rate,
            encoder_init: match self.imagenet_weights {
                Some(_) => WeightsInit::Pretrained,
                None => WeightsInit::Scratch,
            },
            frame_stride: self.frame_stride,
            lr_warmup_steps: self.lr_warmup_steps,
            clip_grad_norm: self.clip_grad_norm,
            v1_multiscale: self.v1_multiscale,
            pose_warmup_steps: self.pose_warmup_steps,
            pose_lr_scale: self.pose_lr_scale,
            pose_translation_scale: self.pose_translation_scale,
            gt_pose_scale: self.gt_pose_scale,
            consistency_on: self.consistency_on,
        }
    }

    pub(super) fn run_name(variant: Variant, seed: u64) -> String {
        format!("{}_seed{seed}", variant.name())
    }

    pub(super) fn run_dir(&self, variant: Variant, seed: u64) -> PathBuf {
        self.out.join("runs").join(Self::run_name(variant, seed))
    }

    /// The trainer's options for `variant` from `seed`, stopping at `steps`.
    pub(super) fn train_options(&self, variant: Variant, seed: u64, steps: usize) -> TrainOptions {
        let models = self.run_dir(variant, seed).join("models");
        let defaults = TrainOptions::default();
        TrainOptions {
            model: ModelOptions {
                height: self.height,
                width: self.width,
                encoder_init: match &self.imagenet_weights {
                    Some(file) => EncoderInit::ImageNet(file.clone()),
                    None => EncoderInit::Scratch,
                },
                ..defaults.model
            },
            step: StepConfig {
                motion_masking: variant != Variant::NoMotionMasking,
                v1_multiscale: self.v1_multiscale,
                consistency_on: self.consistency_on,
                pose_translation_scale: self
                    .pose_translation_scale
                    .unwrap_or(defaults.step.pose_translation_scale),
                poses: match variant {
                    Variant::GtPose => PoseSource::GroundTruth {
                        translation_scale: self.gt_pose_scale,
                    },
                    _ => PoseSource::Network,
                },
                supervision: match variant {
                    Variant::Supervised => Supervision::GroundTruthDepth,
                    Variant::GtDepth => Supervision::PoseByTrueDepth {
                        depth_scale: self.gt_pose_scale,
                    },
                    _ => Supervision::Photometric,
                },
                ..defaults.step
            },
            data: DataOptions {
                data_path: self.data_dir(),
                dataset: Dataset::Kitti,
                split: Split::Synth,
                splits_dir: self.splits_dir(),
                intrinsics: None,
                frame_stride: self.frame_stride,
            },
            schedule: Schedule {
                batch_size: self.batch_size,
                learning_rate: self.learning_rate,
                num_epochs: usize::MAX / 2,
                freeze_teacher_step: Some(self.freeze_step()),
                max_steps: Some(steps),
                seed,
                lr_warmup_steps: self.lr_warmup_steps,
                clip_grad_norm: self.clip_grad_norm,
                pose_warmup_steps: self.pose_warmup_steps,
                pose_lr_scale: self.pose_lr_scale,
                ..defaults.schedule
            },
            run: RunOptions {
                log_dir: self.out.join("runs"),
                model_name: Self::run_name(variant, seed),
                log_frequency: 25,
                // The newest is what the next stage resumes from; the best is copied (networks
                // only).
                keep_checkpoints: Some(1),
                resume: last_checkpoint(&models).is_some(),
                ..defaults.run
            },
        }
    }

    /// The numbers in range and the data and training options valid, before anything runs.
    pub(super) fn validate(&self) -> Result<()> {
        if self.steps == 0 {
            bail!("--steps must be at least 1");
        }
        if self.seeds.is_empty() {
            bail!("--seeds: at least one");
        }
        self.synth_options().validate()?;
        self.train_options(Variant::Manydepth, self.seeds[0], self.steps)
            .validate()?;
        // The ImageNet file is read now, not after the data set has been rendered.
        if let Some(file) = &self.imagenet_weights {
            let cpu = manydepth::DeviceSpec::Cpu.open()?;
            manydepth::checkpoint::load_imagenet(file, ResnetDepth::R18, 1, &cpu)?;
        }
        let need = memory::training(self.width, self.height, 96, self.batch_size);
        memory::check_fits("a training step of this experiment", need)?;
        Ok(())
    }
}
