//! The training program: data, the epoch loop with the published schedule (Adam 1e-4,
//! StepLR(15, 0.1), freezing of teacher, pose and trackers with a fresh optimiser), logging,
//! and checkpoints that `infer` loads and `--resume` continues from exactly.
//!
//! A [`Trainer`] is built in one phase that checks everything and writes nothing
//! ([`Trainer::new`]), then [`Trainer::run`] goes through the epochs; each step is
//! `Trainer::train_step`, the freeze is [`Trainer::freeze_teacher`], logging and
//! checkpointing have their own methods. With several devices each step's batch is split
//! between them, their gradients are summed on the first device by burn's gradient
//! accumulator, and one optimiser updates the one copy of the networks there.

pub mod checkpoint;
mod folder;
mod init;
pub mod options;
pub mod parallel;
pub mod tensorboard;

pub use init::initial_models;

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use burn::module::{Module, Param};
use burn::optim::ModuleOptimizer;
use burn::tensor::{Device, Tensor};
use manydepth::paths::PathVisitor;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};

use crate::data::batch::Batch;
use crate::data::dataset::{FrameSource, Loader};
use crate::data::source::{split_source, validation_source};
use crate::error::{Error, IoContext, Result};
use crate::optim::Adam;
use crate::progress::Progress;
use crate::step::{update_trackers, MatchingAugmentation, StepContext, TrainModels};
use checkpoint::{last_checkpoint, prune_checkpoints, restore, save_checkpoint, TrainState};
use folder::{check_run_folder, lock_run};
use options::TrainOptions;
use parallel::{data_parallel_step, Replicas};
use tensorboard::EventWriter;

/// How a run ended.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps taken, over every invocation of the run.
    pub steps: usize,
    /// The newest checkpoint.
    pub last_checkpoint: Option<PathBuf>,
    /// The last step's loss (none when this invocation took no step).
    pub final_loss: Option<f64>,
}

/// Per-sample random draws of one step, derived from the seed and the step alone so that a
/// resumed run, or one on more devices, draws what an uninterrupted single-device run would.
fn sample_draws(opts: &TrainOptions, step: usize) -> (Vec<MatchingAugmentation>, Vec<u64>) {
    let seed = opts.schedule.seed;
    let batch_seed = batch_seed(seed, step);
    let mut rng = StdRng::seed_from_u64(batch_seed ^ 0x5bd1_e995);
    let augmented = opts.step.matching_augmentation;
    let augmentation = (0..opts.schedule.batch_size)
        .map(|_| match (augmented, rng.random::<f32>()) {
            (false, _) => MatchingAugmentation::None,
            (true, r) if r < 0.25 => MatchingAugmentation::StaticCamera,
            (true, r) if r < 0.5 => MatchingAugmentation::ZeroCostVolume,
            _ => MatchingAugmentation::None,
        })
        .collect();
    let noise = (0..opts.schedule.batch_size as u64)
        .map(|j| {
            seed ^ (step as u64).wrapping_mul(0x2545_f491) ^ j.wrapping_mul(0x9e37_79b9_7f4a_7c15)
        })
        .collect();
    (augmentation, noise)
}

/// The seed of step `step`'s colour jitter and flips.
fn batch_seed(seed: u64, step: usize) -> u64 {
    seed.wrapping_add((step as u64).wrapping_mul(7919))
}

/// The log files of a run: TensorBoard events for training and validation, and `log.jsonl`.
struct Logs {
    train: EventWriter,
    val: EventWriter,
    jsonl: File,
    jsonl_path: PathBuf,
}

impl Logs {
    fn open(run_dir: &Path) -> Result<Self> {
        let jsonl_path = run_dir.join("log.jsonl");
        let jsonl = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&jsonl_path)
            .at(&jsonl_path)?;
        Ok(Logs {
            train: EventWriter::create(&run_dir.join("train"))?,
            val: EventWriter::create(&run_dir.join("val"))?,
            jsonl,
            jsonl_path,
        })
    }
}

/// What one step produced, read back from the devices.
struct StepResult {
    loss: f64,
    /// The per-term losses, where asked for (log steps).
    scalars: Option<Vec<(String, f64)>>,
}

const IN_PLACE: &str = "the networks are in place between steps";

/// The trainer's networks outside an update (a function, so that a caller can borrow other
/// fields of the trainer beside them).
fn in_place(models: &Option<TrainModels>) -> &TrainModels {
    models.as_ref().expect(IN_PLACE)
}

/// A training run: the networks, the optimiser, the data and the run's state.
pub struct Trainer {
    options: TrainOptions,
    /// Autodiff devices; the networks and the optimiser live on the first.
    devices: Vec<Device>,
    /// The networks; taken out only while the optimiser updates them, so that it holds the
    /// only handle on each parameter and updates it in place rather than copying it.
    models: Option<TrainModels>,
    /// The networks' copies on the other devices.
    replicas: Replicas,
    optim: ModuleOptimizer,
    state: TrainState,
    loader: Arc<Loader>,
    validation: Option<Loader>,
    run_dir: PathBuf,
    last_checkpoint: Option<PathBuf>,
    /// Lines of the split left out for want of frames `frame_stride` away.
    left_out: usize,
    /// Set from outside to stop after the step under way.
    stop: Option<Arc<AtomicBool>>,
}

/// Batches of `source` for the frames `options`' step reads: the loss's frames, which must
/// exist, and the frames only matched against.
fn loader_of(options: &TrainOptions, source: Arc<dyn FrameSource>, augment: bool) -> Loader {
    let frame_ids = options.step.frame_ids();
    let loss_ids: Vec<i32> = frame_ids[..=options.step.source_ids.len()].to_vec();
    let matching_only_ids = frame_ids[loss_ids.len()..].to_vec();
    Loader {
        source,
        width: options.model.width,
        height: options.model.height,
        loss_ids,
        matching_only_ids,
        augment,
        truth: options.step.truth_needs(),
    }
}

/// The checkpoint a resumed run continues from and its state, after checking that the run's
/// stored options agree with `options` where a change would make it another run.
fn resume_point(
    options: &TrainOptions,
    models_dir: &Path,
) -> Result<Option<(PathBuf, TrainState)>> {
    if !options.run.resume {
        return Ok(None);
    }
    let Some((_, dir)) = last_checkpoint(models_dir) else {
        return Err(Error::option(
            "run.resume",
            format!("no checkpoint to resume in {}", models_dir.display()),
        ));
    };
    let state = TrainState::read(&dir)?;
    let changes = state
        .options
        .as_ref()
        .map(|s| options.resume_conflicts(s))
        .unwrap_or_default();
    if !changes.is_empty() {
        return Err(Error::ResumeChanged {
            state: dir.join(checkpoint::STATE_FILE),
            changes,
        });
    }
    Ok(Some((dir, state.continued())))
}

impl Trainer {
    /// Checks the options, the data and (when resuming) the checkpoint, and builds the
    /// networks on `devices` (each step's batch is split between them). Nothing is written.
    pub fn new(options: TrainOptions, devices: &[Device]) -> Result<Self> {
        options.validate()?;
        let batch = options.schedule.batch_size;
        if devices.is_empty() {
            return Err(Error::option("devices", "at least one device"));
        }
        if !batch.is_multiple_of(devices.len()) {
            return Err(Error::option(
                "schedule.batch_size",
                format!(
                    "{batch} does not split evenly over {} devices",
                    devices.len()
                ),
            ));
        }
        let devices: Vec<Device> = devices.iter().map(|d| d.clone().autodiff()).collect();
        let run_dir = options.run.log_dir.join(&options.run.model_name);
        check_run_folder(&options, &run_dir)?;
        let resume = resume_point(&options, &run_dir.join("models"))?;
        let earlier = last_checkpoint(&run_dir.join("models")).is_some()
            || run_dir.join("log.jsonl").is_file();
        if resume.is_none() && earlier && !options.run.overwrite {
            return Err(Error::option(
                "run.overwrite",
                format!(
                    "{} holds an earlier run (checkpoints or a log): resume it, or replace it \
                     with the overwrite option, or choose another model name",
                    run_dir.display()
                ),
            ));
        }

        let (loss_ids, reach) = (options.loss_ids(), options.reach());
        let (source, left_out) = split_source(&options.data, &loss_ids, reach, "train_files.txt")?;
        if source.len() < batch {
            return Err(Error::option(
                "schedule.batch_size",
                format!(
                    "{} training samples, fewer than one batch of {batch}",
                    source.len()
                ),
            ));
        }
        let loader = Arc::new(loader_of(&options, source, true));
        let validation = validation_source(&options.data, &loss_ids, reach)?
            .map(|v| loader_of(&options, v, false));

        let (models, bins) = initial_models(&options, &devices[0])?;
        let (models, optim, state, last_checkpoint) = match resume {
            Some((dir, state)) => {
                let (models, optim) = restore(models, Adam::init(), &dir)?;
                (models, optim, state, Some(dir))
            }
            None => {
                let mut state = TrainState::fresh(&options);
                state.trackers = bins;
                (models, Adam::init(), state, None)
            }
        };
        let models = match state.teacher_frozen {
            true => models.freeze_teacher_and_pose(),
            false => models,
        };
        let shape = options.model_config(bins);
        let replicas = Replicas::new(|d| TrainModels::new(shape, d), &devices[1..]);
        Ok(Trainer {
            options,
            devices,
            models: Some(models),
            replicas,
            optim,
            state,
            loader,
            validation,
            run_dir,
            last_checkpoint,
            left_out,
            stop: None,
        })
    }

    /// Where a resumed run continues: its step and the checkpoint it was read from (none for a
    /// new run).
    pub fn resumed_from(&self) -> Option<(usize, &Path)> {
        self.last_checkpoint
            .as_deref()
            .map(|dir| (self.state.step, dir))
    }

    /// Stops the run after the step under way when `flag` is set (by a Ctrl-C handler, say):
    /// it saves a checkpoint there and returns [`Error::Interrupted`].
    pub fn stop_when(mut self, flag: Arc<AtomicBool>) -> Self {
        self.stop = Some(flag);
        self
    }

    /// Runs the remaining epochs (or steps), reporting each epoch's progress. A run that fails
    /// before its first checkpoint leaves no run folder behind it, where it made the folder.
    pub fn run(mut self, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let created = !self.run_dir.exists();
        let lock = match lock_run(&self.run_dir) {
            Ok(lock) => lock,
            Err(e) => {
                if created {
                    let _ = std::fs::remove_dir_all(&self.run_dir);
                }
                return Err(e);
            }
        };
        let result = self
            .prepare_folder(progress)
            .and_then(|()| self.check_disk())
            .and_then(|()| self.run_epochs(progress));
        drop(lock);
        // Only a run that failed before anything worth keeping goes: never one with a
        // checkpoint (an interrupted first epoch saves one to resume from).
        let kept = self.last_checkpoint.is_some() || last_checkpoint(&self.models_dir()).is_some();
        if result.is_err() && created && !kept {
            let _ = std::fs::remove_dir_all(&self.run_dir);
        }
        result
    }

    /// Refuses a run whose next checkpoint would not fit on its disk (checked before the first
    /// step, not found at the first save): the networks twice (for inference and for resuming)
    /// and Adam's two moments, 4 bytes a parameter each.
    fn check_disk(&self) -> Result<()> {
        let parameters = self.models().num_params() as u64;
        let bytes = parameters * 4 * 4 + (1 << 20);
        manydepth_io::resources::check_disk("a checkpoint of this run", &self.models_dir(), bytes)?;
        Ok(())
    }

    /// The run folder made ready: an earlier run's files removed where asked to, a checkpoint
    /// that a killed save left half written removed (and said so).
    fn prepare_folder(&self, progress: &mut dyn Progress) -> Result<()> {
        if self.options.run.overwrite && !self.options.run.resume {
            for name in ["models", "train", "val"] {
                let dir = self.run_dir.join(name);
                if dir.exists() {
                    std::fs::remove_dir_all(&dir).at(&dir)?;
                }
            }
            let log = self.run_dir.join("log.jsonl");
            if log.exists() {
                std::fs::remove_file(&log).at(&log)?;
            }
        }
        std::fs::create_dir_all(self.models_dir()).at(&self.models_dir())?;
        for partial in checkpoint::partial_checkpoints(&self.models_dir()) {
            std::fs::remove_dir_all(&partial).at(&partial)?;
            progress.note(&format!(
                "removed {}, a checkpoint whose saving was killed",
                partial.display()
            ));
        }
        if self.left_out > 0 {
            progress.note(&format!(
                "{} training samples; {} lines of the split left out: a frame {} away lies \
                 outside their sequence",
                self.loader.source.len(),
                self.left_out,
                self.options.data.frame_stride
            ));
        }
        Ok(())
    }

    fn run_epochs(&mut self, progress: &mut dyn Progress) -> Result<TrainSummary> {
        let mut final_loss = None;
        if self.steps_done() {
            progress.note(&format!(
                "the run is at step {} already, at or beyond its step limit: nothing to train",
                self.state.step
            ));
            return Ok(TrainSummary {
                steps: self.state.step,
                last_checkpoint: self.last_checkpoint.clone(),
                final_loss,
            });
        }
        let mut logs = Logs::open(&self.run_dir)?;
        for epoch in self.state.epoch..self.options.schedule.num_epochs {
            if epoch != self.state.epoch {
                self.state.epoch = epoch;
                self.state.epoch_start_step = self.state.step;
            }
            let by_epoch = self.options.schedule.freeze_teacher_step.is_none()
                && epoch >= self.options.schedule.freeze_teacher_epoch;
            if by_epoch && !self.state.teacher_frozen {
                self.freeze_teacher();
            }
            if let Some(loss) = self.run_epoch(&mut logs, progress)? {
                final_loss = Some(loss);
            }
            let done = self.steps_done();
            // A run stopped by max_steps or interrupted may end mid-epoch: its checkpoint
            // resumes there.
            self.state.epoch_done = self.state.step - self.state.epoch_start_step
                == self.loader.source.len() / self.options.schedule.batch_size;
            if self.stopped() {
                let checkpoint = self.save_checkpoint()?;
                self.last_checkpoint = Some(checkpoint.clone());
                return Err(Error::Interrupted {
                    step: self.state.step,
                    checkpoint,
                });
            }
            let last = epoch + 1 == self.options.schedule.num_epochs || done;
            if (epoch + 1) % self.options.run.save_frequency == 0 || last {
                self.last_checkpoint = Some(self.save_checkpoint()?);
                if let Some(keep) = self.options.run.keep_checkpoints {
                    prune_checkpoints(&self.models_dir(), keep)?;
                }
            }
            if done {
                break;
            }
        }
        Ok(TrainSummary {
            steps: self.state.step,
            last_checkpoint: self.last_checkpoint.clone(),
            final_loss,
        })
    }

    fn stopped(&self) -> bool {
        self.stop.as_ref().is_some_and(|f| f.load(Ordering::SeqCst))
    }

    fn models(&self) -> &TrainModels {
        in_place(&self.models)
    }

    fn models_dir(&self) -> PathBuf {
        self.run_dir.join("models")
    }

    fn steps_done(&self) -> bool {
        self.options
            .schedule
            .max_steps
            .is_some_and(|m| self.state.step >= m)
    }

    /// The learning rate of the step about to be taken: StepLR from the schedule's origin,
    /// times the warm-up's ramp from a tenth at step 1 to 1 at `lr_warmup_steps`.
    fn learning_rate(&self) -> f64 {
        let schedule = &self.options.schedule;
        let epochs = self.state.epoch - self.state.lr_base_epoch;
        let step_lr = 0.1f64.powi((epochs / schedule.scheduler_step_size) as i32);
        let warmup = schedule.lr_warmup_steps.map_or(1.0, |n| {
            let done = self.state.step as f64 / (n.max(2) - 1) as f64;
            0.1 + 0.9 * done.min(1.0)
        });
        schedule.learning_rate * step_lr * warmup
    }

    /// The published freeze: teacher, pose network and bins fixed from now on, and a fresh Adam
    /// for the student whose learning-rate schedule starts again. The frozen networks keep
    /// running in training mode (batch statistics) as the published trainer's do.
    pub fn freeze_teacher(&mut self) {
        self.state.teacher_frozen = true;
        self.state.teacher_frozen_at = Some(self.state.step);
        self.state.lr_base_epoch = self.state.epoch;
        self.models = self.models.take().map(TrainModels::freeze_teacher_and_pose);
        self.optim = Adam::init();
    }

    /// One epoch (what is left of it, after a mid-epoch resume): batches decoded on another
    /// thread, two ahead, while the steps run.
    fn run_epoch(&mut self, logs: &mut Logs, progress: &mut dyn Progress) -> Result<Option<f64>> {
        let opts = &self.options;
        let n = self.loader.source.len();
        let seed = opts.schedule.seed;
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut StdRng::seed_from_u64(
            seed ^ (self.state.epoch as u64).wrapping_mul(0x9e37_79b9),
        ));
        let done = self.state.step - self.state.epoch_start_step;
        let chunks: Vec<Vec<usize>> = order
            .chunks_exact(opts.schedule.batch_size)
            .skip(done)
            .map(<[usize]>::to_vec)
            .collect();
        progress.start(
            &format!("epoch {}", self.state.epoch),
            ((done + chunks.len()) * opts.schedule.batch_size) as u64,
        );
        progress.advance((done * opts.schedule.batch_size) as u64, "");
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Vec<Batch>>>(2);
        let (producer, devices, step0) =
            (self.loader.clone(), self.devices.clone(), self.state.step);
        std::thread::spawn(move || {
            for (b, chunk) in chunks.iter().enumerate() {
                let shards = producer.shards(chunk, batch_seed(seed, step0 + b), &devices);
                // A closed channel means the epoch ended early: stop decoding.
                if tx.send(shards).is_err() {
                    break;
                }
            }
        });
        let mut last = None;
        for (b, shards) in (done..).zip(rx.iter()) {
            let start = Instant::now();
            // The published schedule: every log_frequency batches early on, then every 2000.
            let step = self.state.step + 1;
            let log_now = (b % self.options.run.log_frequency == 0 && step < 2000)
                || step.is_multiple_of(2000);
            let result = self.train_step(shards?, log_now)?;
            if let Some(scalars) = result.scalars {
                self.log(logs, scalars, start.elapsed().as_secs_f64())?;
            }
            progress.advance(
                self.options.schedule.batch_size as u64,
                &format!("loss {:.4}", result.loss),
            );
            last = Some(result.loss);
            if self.steps_done() || self.stopped() {
                break;
            }
        }
        progress.finish();
        Ok(last)
    }

    /// Forward, backward and the Adam update of one batch (split over the devices), then the
    /// trackers' update and the step-based freeze.
    fn train_step(&mut self, shards: Vec<Batch>, log_now: bool) -> Result<StepResult> {
        let (augmentation, noise) = sample_draws(&self.options, self.state.step);
        let per_device = self.options.schedule.batch_size / self.devices.len();
        let train_teacher = !self.state.teacher_frozen;
        let contexts: Vec<StepContext> = (0..self.devices.len())
            .map(|i| {
                let range = i * per_device..(i + 1) * per_device;
                StepContext {
                    config: &self.options.step,
                    trackers: self.state.trackers,
                    train_teacher_and_pose: train_teacher,
                    augmentation: &augmentation[range.clone()],
                    noise_seeds: &noise[range],
                }
            })
            .collect();
        let models = in_place(&self.models);
        let replicas = self.replicas.sync(models);
        let copies: Vec<&TrainModels> = std::iter::once(models).chain(replicas).collect();
        let out = data_parallel_step(&copies, shards, &contexts, log_now);
        let (loss, scalars) = (out.loss, out.scalars);
        if !loss.is_finite() {
            return Err(self.diverged("the loss".into(), loss));
        }
        let lr = self.learning_rate();
        let mut grads = out.grads;
        if self
            .options
            .schedule
            .pose_warmup_steps
            .is_some_and(|n| self.state.step < n)
        {
            // The depth networks' gradients dropped: the optimiser leaves them as they are.
            grads = crate::optim::split_pose(in_place(&self.models), grads).0;
        }
        if let Some(max_norm) = self.options.schedule.clip_grad_norm {
            grads = crate::optim::clip_grad_norm(in_place(&self.models), grads, max_norm);
        }
        let mut models = self.models.take().expect(IN_PLACE);
        if let Some(scale) = self.options.schedule.pose_lr_scale {
            let pose;
            (pose, grads) = crate::optim::split_pose(&models, grads);
            models = self.optim.step(lr * scale, models, pose);
        }
        self.models = Some(self.optim.step(lr, models, grads));
        if let Some(path) = non_finite_parameter(in_place(&self.models)) {
            return Err(self.diverged(format!("the parameter {path}"), f64::NAN));
        }
        if let Some(targets) = out.bin_targets {
            self.state.trackers = update_trackers(self.state.trackers, targets);
        }
        self.state.step += 1;
        if self
            .options
            .schedule
            .freeze_teacher_step
            .is_some_and(|s| !self.state.teacher_frozen && self.state.step >= s)
        {
            self.freeze_teacher();
        }
        Ok(StepResult { loss, scalars })
    }

    fn diverged(&self, what: String, loss: f64) -> Error {
        Error::Diverged {
            what,
            loss,
            step: self.state.step,
            epoch: self.state.epoch,
            last_checkpoint: self.last_checkpoint.clone(),
        }
    }

    /// One log line: the losses, trackers, learning rate and speed to `log.jsonl` and
    /// TensorBoard, with a validation batch where the split has one.
    fn log(
        &mut self,
        logs: &mut Logs,
        mut scalars: Vec<(String, f64)>,
        seconds: f64,
    ) -> Result<()> {
        scalars.push(("min_depth_tracker".into(), self.state.trackers.min));
        scalars.push(("max_depth_tracker".into(), self.state.trackers.max));
        scalars.push(("learning_rate".into(), self.learning_rate()));
        scalars.push((
            "examples_per_s".into(),
            self.options.schedule.batch_size as f64 / seconds.max(1e-9),
        ));
        let mut line: serde_json::Map<String, serde_json::Value> = scalars
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::json!(v)))
            .collect();
        line.insert("step".into(), self.state.step.into());
        line.insert("epoch".into(), self.state.epoch.into());
        logs.train.scalars(self.state.step, &scalars)?;
        if let Some(val) = self.validate()? {
            for (k, v) in &val {
                line.insert(format!("val/{k}"), serde_json::json!(v));
            }
            logs.val.scalars(self.state.step, &val)?;
        }
        writeln!(logs.jsonl, "{}", serde_json::Value::Object(line)).at(&logs.jsonl_path)
    }

    /// The losses of one validation batch, networks in evaluation mode and without gradients.
    fn validate(&self) -> Result<Option<Vec<(String, f64)>>> {
        let Some(loader) = &self.validation else {
            return Ok(None);
        };
        let n = loader.source.len();
        let indices: Vec<usize> = (0..self.options.schedule.batch_size.min(n))
            .map(|i| (self.state.step * self.options.schedule.batch_size + i) % n)
            .collect();
        let plain = self.devices[0].clone().without_autodiff();
        let batch = loader.batch(&indices, self.state.step as u64, &plain)?;
        let augmentation = vec![MatchingAugmentation::None; indices.len()];
        let noise: Vec<u64> = (0..indices.len() as u64).collect();
        let ctx = StepContext {
            config: &self.options.step,
            trackers: self.state.trackers,
            train_teacher_and_pose: true,
            augmentation: &augmentation,
            noise_seeds: &noise,
        };
        Ok(Some(
            self.models().valid().step(&batch, &ctx).losses.scalars(),
        ))
    }

    /// Saves `weights_{epoch}`, with the options this invocation runs with.
    fn save_checkpoint(&mut self) -> Result<PathBuf> {
        let config = self.options.model_config(self.state.trackers);
        self.state.options = Some(self.options.clone());
        save_checkpoint(
            in_place(&self.models),
            config,
            self.options.step.pose_translation_scale,
            &self.optim,
            &self.state,
            &self.models_dir(),
        )
    }
}

/// The first parameter (by module path) that is NaN or infinite after an update: one
/// reduction per tensor and one read, `p - p` being NaN exactly where `p` is not finite.
fn non_finite_parameter(models: &TrainModels) -> Option<String> {
    struct Sums(Vec<Tensor<1>>);
    impl PathVisitor for Sums {
        fn float<const D: usize>(&mut self, _: &str, param: &Param<Tensor<D>>) {
            let p = param.val().detach();
            self.0.push((p.clone() - p).sum());
        }
    }
    let sums = manydepth::paths::visit(models, Sums(vec![])).0;
    let total: f32 = Tensor::cat(sums, 0).sum().into_scalar();
    match total.is_finite() {
        true => None,
        false => manydepth::checkpoint::first_non_finite(models).or(Some("?".into())),
    }
}

/// Runs (or resumes) training as the options say, on `devices`.
pub fn run_train(
    options: &TrainOptions,
    devices: &[Device],
    progress: &mut dyn Progress,
) -> Result<TrainSummary> {
    Trainer::new(options.clone(), devices)?.run(progress)
}
