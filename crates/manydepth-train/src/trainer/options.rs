//! The options of a training run, in the parts each phase of the trainer reads: the networks
//! ([`ModelOptions`]), what a step computes ([`StepConfig`]), the data ([`DataOptions`]), the
//! schedule ([`Schedule`]) and the run's folder ([`RunOptions`]). Each default is the published
//! trainer's and is written once, in the parts' `Default`; each rule once, in
//! [`TrainOptions::validate`] (or the model crate's for the networks' shapes). Errors name the
//! field (`schedule.batch_size`); a command line maps that to its flag.

use std::path::{Path, PathBuf};

use manydepth::model::ResnetDepth;
use manydepth::{DepthRange, ModelConfig};

pub use crate::data::source::{DataOptions, Dataset, Split};
use crate::error::{factor_above_zero, Change, Error, Result};
use crate::step::StepConfig;

pub use manydepth::checkpoint::Network;

/// Where the encoders' weights start.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderInit {
    /// Random (this project's default; the published code downloads ImageNet weights).
    Scratch,
    /// torchvision's ImageNet ResNet checkpoint (e.g. `resnet18-f37072fd.pth`).
    ImageNet(PathBuf),
}

/// Networks taken from an earlier model folder.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoadWeights {
    /// The folder (official `.pth` or ours).
    pub folder: PathBuf,
    /// Which of its networks.
    pub networks: Vec<Network>,
}

/// The networks: their shapes and where their weights start.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelOptions {
    /// The ResNet of every encoder.
    pub resnet: ResnetDepth,
    /// Input height (a multiple of 32, at least 64).
    pub height: usize,
    /// Input width (a multiple of 32, at least 64).
    pub width: usize,
    /// Where the encoders start.
    pub encoder_init: EncoderInit,
    /// Networks taken from an earlier model folder.
    pub load_weights: Option<LoadWeights>,
    /// The teacher taken from this model folder.
    pub mono_weights_folder: Option<PathBuf>,
}

impl Default for ModelOptions {
    /// The published defaults (encoders from scratch: see [`EncoderInit::Scratch`]).
    fn default() -> Self {
        ModelOptions {
            resnet: ResnetDepth::R18,
            height: 192,
            width: 640,
            encoder_init: EncoderInit::Scratch,
            load_weights: None,
            mono_weights_folder: None,
        }
    }
}

/// How long and how fast: the batch, the optimiser's schedule and the freeze.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Schedule {
    /// Samples per step (split evenly over the devices).
    pub batch_size: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Epochs to train.
    pub num_epochs: usize,
    /// The learning rate drops tenfold every this many epochs.
    pub scheduler_step_size: usize,
    /// The teacher and pose networks frozen from the start.
    pub freeze_teacher_and_pose: bool,
    /// The epoch at which they freeze.
    pub freeze_teacher_epoch: usize,
    /// The step at which they freeze instead of by epoch.
    pub freeze_teacher_step: Option<usize>,
    /// Stop after this many steps (none: run every epoch).
    pub max_steps: Option<usize>,
    /// Seed of the initial weights, the sampling order and the augmentations.
    pub seed: u64,
    /// The learning rate grows linearly from a tenth at step 1 to the full rate at this step
    /// (none: the full rate from the first step, as published).
    #[serde(default)]
    pub lr_warmup_steps: Option<usize>,
    /// Before each update the gradients of all trained parameters together are scaled down to
    /// this L2 norm where they exceed it (none: no clipping, as published).
    #[serde(default)]
    pub clip_grad_norm: Option<f64>,
    /// The first this many steps train the pose network alone (the depth networks' gradients
    /// are dropped): it learns the camera's motion against the untrained networks' near-uniform
    /// depth before the depth learns its scale from it (none: as published).
    #[serde(default)]
    pub pose_warmup_steps: Option<usize>,
    /// The pose network learns at this multiple of the learning rate (none: at the rate, as
    /// published). Adam moves each weight by about the rate whatever the gradient's size, and
    /// the pose decoder scales its output by 0.01: from scratch its translations take
    /// thousands of steps to reach the scene's scale.
    #[serde(default)]
    pub pose_lr_scale: Option<f64>,
}

impl Default for Schedule {
    /// The published defaults.
    fn default() -> Self {
        Schedule {
            batch_size: 12,
            learning_rate: 1e-4,
            num_epochs: 20,
            scheduler_step_size: 15,
            freeze_teacher_and_pose: false,
            freeze_teacher_epoch: 15,
            freeze_teacher_step: None,
            max_steps: None,
            seed: 0,
            lr_warmup_steps: None,
            clip_grad_norm: None,
            pose_warmup_steps: None,
            pose_lr_scale: None,
        }
    }
}

/// Where the run is written, and how often.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunOptions {
    /// Where runs are written (a folder per model name).
    pub log_dir: PathBuf,
    /// The run's folder under `log_dir`.
    pub model_name: String,
    /// Log every this many batches in the first 2000 steps (then every 2000 steps).
    pub log_frequency: usize,
    /// Save a checkpoint every this many epochs (and at the end).
    pub save_frequency: usize,
    /// Keep only the newest N checkpoints (each holds the networks, a copy for resuming and
    /// Adam's moments: about 0.6 GB at ResNet-18); all of them without.
    pub keep_checkpoints: Option<usize>,
    /// Continue from the last checkpoint in the run's folder (which must exist).
    pub resume: bool,
    /// Replace an earlier run in the run's folder (without it, a new run there is refused).
    pub overwrite: bool,
}

impl Default for RunOptions {
    /// The published defaults.
    fn default() -> Self {
        RunOptions {
            log_dir: "runs".into(),
            model_name: "mdp".into(),
            log_frequency: 250,
            save_frequency: 1,
            keep_checkpoints: None,
            resume: false,
            overwrite: false,
        }
    }
}

/// The options of a training run (the published trainer's, with its defaults).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    /// The networks.
    pub model: ModelOptions,
    /// What each step computes: the losses and the cost volume's planes.
    pub step: StepConfig,
    /// The data.
    pub data: DataOptions,
    /// The schedule.
    pub schedule: Schedule,
    /// The run's folder.
    pub run: RunOptions,
}

impl TrainOptions {
    /// The model configuration the options describe, with the cost volume's range.
    pub fn model_config(&self, bins: DepthRange) -> ModelConfig {
        ModelConfig {
            resnet: self.model.resnet,
            height: self.model.height,
            width: self.model.width,
            num_depth_bins: self.step.num_depth_bins,
            binning: self.step.binning,
            bins,
        }
    }

    /// The offsets every sample must have: the current frame's and the loss's sources'.
    pub fn loss_ids(&self) -> Vec<i32> {
        std::iter::once(0)
            .chain(self.step.source_ids.iter().copied())
            .collect()
    }

    /// The frames furthest from the current one that a sample needs, counted in the data's
    /// frame spacing.
    pub fn reach(&self) -> usize {
        self.step
            .frame_ids()
            .iter()
            .map(|f| f.unsigned_abs() as usize)
            .max()
            .unwrap_or(1)
    }

    /// Checks every number and combination before any work, naming the field and the rule.
    pub fn validate(&self) -> Result<()> {
        self.step.validate()?;
        self.model_config(DepthRange::INITIAL_BINS)
            .validate()
            .map_err(|e| match e {
                manydepth::Error::Invalid { problem, .. } => {
                    Error::option("model.width/model.height", problem)
                }
                other => other.into(),
            })?;
        self.schedule.validate()?;
        self.run.validate()?;
        at_least_one("data.frame_stride", self.data.frame_stride)?;
        if self.data.dataset == Dataset::VideoFolder && self.data.intrinsics.is_none() {
            return Err(Error::option(
                "data.intrinsics",
                "a video folder needs the intrinsics JSON of its camera",
            ));
        }
        if let Some(load) = &self.model.load_weights {
            if load.networks.is_empty() {
                return Err(Error::option(
                    "model.load_weights",
                    "names no network to take from the folder",
                ));
            }
        }
        Ok(())
    }

    /// The options a resumed run may change: how long it runs and how it is logged and kept.
    /// Every other field decides what the run computes.
    pub const RESUMABLE: [&'static str; 3] = ["run.", "schedule.num_epochs", "schedule.max_steps"];

    /// Every field (by its name, `schedule.learning_rate`) whose value differs from the stored
    /// run's, with the stored and the given value, other than those a resumed run may change
    /// ([`TrainOptions::RESUMABLE`]).
    pub fn resume_conflicts(&self, stored: &TrainOptions) -> Vec<Change> {
        let given = serde_json::to_value(self).expect("options serialise");
        let stored = serde_json::to_value(stored).expect("options serialise");
        let mut changes = vec![];
        differences("", &stored, &given, &mut changes);
        changes.retain(|c| !Self::RESUMABLE.iter().any(|r| c.field.starts_with(r)));
        changes
    }
}

impl Schedule {
    /// Counts of at least one, a rate that is finite and not negative, factors above 0.
    fn validate(&self) -> Result<()> {
        at_least_one("schedule.batch_size", self.batch_size)?;
        at_least_one("schedule.num_epochs", self.num_epochs)?;
        at_least_one("schedule.scheduler_step_size", self.scheduler_step_size)?;
        let optional = [
            ("schedule.max_steps", self.max_steps),
            ("schedule.lr_warmup_steps", self.lr_warmup_steps),
            ("schedule.pose_warmup_steps", self.pose_warmup_steps),
        ];
        for (field, value) in optional {
            value.map_or(Ok(()), |v| at_least_one(field, v))?;
        }
        let factors = [
            ("schedule.pose_lr_scale", self.pose_lr_scale),
            ("schedule.clip_grad_norm", self.clip_grad_norm),
        ];
        for (field, value) in factors {
            value.map_or(Ok(()), |v| factor_above_zero(field, v))?;
        }
        let lr = self.learning_rate;
        if !(lr.is_finite() && lr >= 0.0) {
            return Err(Error::option(
                "schedule.learning_rate",
                format!("must be finite and not negative (got {lr})"),
            ));
        }
        Ok(())
    }
}

impl RunOptions {
    /// Frequencies of at least one, a plain folder name, resume or overwrite but not both.
    fn validate(&self) -> Result<()> {
        at_least_one("run.log_frequency", self.log_frequency)?;
        at_least_one("run.save_frequency", self.save_frequency)?;
        if self.keep_checkpoints == Some(0) {
            return Err(Error::option(
                "run.keep_checkpoints",
                "must be at least 1 (the newest checkpoint is what a resumed run continues from)",
            ));
        }
        let name = &self.model_name;
        if name.is_empty() || name.contains(['/', '\\']) || name == ".." || name == "." {
            return Err(Error::option(
                "run.model_name",
                format!("must be a plain folder name (got {name:?})"),
            ));
        }
        if self.resume && self.overwrite {
            return Err(Error::option(
                "run.overwrite",
                "with resume: a run is either continued or replaced",
            ));
        }
        Ok(())
    }
}

/// A count that must be at least 1.
fn at_least_one(field: &str, value: usize) -> Result<()> {
    match value {
        0 => Err(Error::option(field, "must be at least 1")),
        _ => Ok(()),
    }
}

/// Collects the leaf fields where two serialised option trees differ.
fn differences(at: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<Change>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let field = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                let (va, vb) = (
                    x.get(k).unwrap_or(&Value::Null),
                    y.get(k).unwrap_or(&Value::Null),
                );
                differences(&field, va, vb, out);
            }
        }
        // A folder or file written another way (relative, absolute, through a link) is the
        // same option.
        (Value::String(x), Value::String(y)) if same_existing_path(x, y) => {}
        _ if a != b => out.push(Change {
            field: at.to_string(),
            stored: a.to_string(),
            given: b.to_string(),
        }),
        _ => {}
    }
}

/// Whether `a` and `b` both name one existing file or folder.
fn same_existing_path(a: &str, b: &str) -> bool {
    match (Path::new(a).canonicalize(), Path::new(b).canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn valid() -> TrainOptions {
        TrainOptions::default()
    }

    #[test]
    fn bad_numbers_are_refused_naming_the_field() {
        assert!(valid().validate().is_ok());
        let mut cases: Vec<(TrainOptions, &str)> = vec![];
        let mut case = |field: &'static str, edit: &dyn Fn(&mut TrainOptions)| {
            let mut o = valid();
            edit(&mut o);
            cases.push((o, field));
        };
        case("schedule.batch_size", &|o| o.schedule.batch_size = 0);
        case("step.num_depth_bins", &|o| o.step.num_depth_bins = 0);
        case("step.source_ids", &|o| o.step.source_ids = vec![]);
        case("step.scales", &|o| o.step.scales = vec![9]);
        case("schedule.learning_rate", &|o| {
            o.schedule.learning_rate = f64::NAN
        });
        case("schedule.num_epochs", &|o| o.schedule.num_epochs = 0);
        case("step.depth", &|o| {
            o.step.depth = DepthRange {
                min: 10.0,
                max: 1.0,
            }
        });
        case("model.width", &|o| o.model.width = 100);
        case("step.lookup_ids", &|o| o.step.lookup_ids = vec![]);
        case("data.intrinsics", &|o| {
            o.data.dataset = Dataset::VideoFolder
        });
        case("run.keep_checkpoints", &|o| {
            o.run.keep_checkpoints = Some(0)
        });
        for (options, field) in cases {
            let err = options.validate().unwrap_err().to_string();
            assert!(err.starts_with(field), "{field}: {err}");
        }
    }

    #[test]
    fn a_resume_that_changes_what_the_run_computes_lists_every_change() {
        let stored = valid();
        let mut given = valid();
        given.schedule.num_epochs = 40;
        given.schedule.max_steps = Some(9);
        given.run.log_frequency = 7;
        assert!(given.resume_conflicts(&stored).is_empty());
        // The same data folder written another way.
        let mut relative = valid();
        relative.data.data_path = PathBuf::from(".");
        given.data.data_path = std::env::current_dir().unwrap();
        assert!(given.resume_conflicts(&relative).is_empty());
        given.data.data_path = stored.data.data_path.clone();
        given.schedule.learning_rate = 3e-5;
        given.step.ssim = false;
        given.model.resnet = ResnetDepth::R34;
        let fields: Vec<String> = given
            .resume_conflicts(&stored)
            .into_iter()
            .map(|c| format!("{} {} {}", c.field, c.stored, c.given))
            .collect();
        assert_eq!(
            fields,
            [
                "model.resnet \"R18\" \"R34\"",
                "schedule.learning_rate 0.0001 0.00003",
                "step.ssim true false"
            ]
        );
    }

    #[test]
    fn value_names_are_the_command_lines() {
        assert_eq!("eigen-zhou".parse::<Split>().unwrap(), Split::EigenZhou);
        assert_eq!(Dataset::KittiOdom.to_string(), "kitti-odom");
        assert_eq!(
            "mono-encoder".parse::<Network>().unwrap(),
            Network::MonoEncoder
        );
        assert!("nonsense".parse::<Dataset>().is_err());
    }
}
