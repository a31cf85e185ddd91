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
pub mod options;
pub mod parallel;
pub mod tensorboard;

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use burn::module::{Module, Param};
use burn::optim::ModuleOptimizer;
use burn::tensor::{Device, Tensor};
use manydepth::checkpoint::{
    load_imagenet, load_network, network_path, read_config, NetworkFile, DEPTH, ENCODER,
    MONO_DEPTH, MONO_ENCODER, POSE, POSE_ENCODER,
};
use manydepth::geometry::DepthRange;
use manydepth::model::resnet::ResnetDepth;
use manydepth::paths::PathVisitor;
use manydepth::Intrinsics;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};

use crate::data::batch::Batch;
use crate::data::dataset::{
    CityscapesTriplets, FrameSource, KittiOdomSource, KittiRawSource, Loader, VideoFolderSource,
};
use crate::data::kitti::{read_split, KittiOdometry, KittiRaw, SplitLine};
use crate::error::{Error, IoContext, Result};
use crate::optim::Adam;
use crate::progress::Progress;
use crate::step::{update_trackers, MatchingAugmentation, StepContext, TrainModels};
use checkpoint::{last_checkpoint, prune_checkpoints, restore, save_checkpoint, TrainState};
use manydepth::frames::list_frames;
use options::{Dataset, EncoderInit, LoadWeights, Network, TrainOptions};
use parallel::{data_parallel_step, Replicas};
use tensorboard::EventWriter;

/// The training frames of the options' data set.
pub fn frame_source(opts: &TrainOptions) -> Result<Arc<dyn FrameSource>> {
    source_from(opts, "train_files.txt").map(|(source, _)| source)
}

/// The validation frames (`val_files.txt` of the split), where the data set has them.
pub fn validation_source(opts: &TrainOptions) -> Result<Option<Arc<dyn FrameSource>>> {
    let file = opts
        .data
        .splits_dir
        .join(opts.data.split.folder())
        .join("val_files.txt");
    if opts.data.dataset == Dataset::VideoFolder || !file.is_file() {
        return Ok(None);
    }
    source_from(opts, "val_files.txt").map(|(source, _)| Some(source))
}

/// The frames of a split file, and how many of its lines were left out because a frame
/// `frame_stride` away is outside their sequence. Every frame the loss needs of every sample
/// is checked to exist first: a missing one is an error naming the split file and its line,
/// not a failure hours into training.
fn source_from(opts: &TrainOptions, file: &str) -> Result<(Arc<dyn FrameSource>, usize)> {
    let split_file = opts
        .data
        .splits_dir
        .join(opts.data.split.folder())
        .join(file);
    let (source, left_out) = open_source(opts, &split_file)?;
    let loss_ids: Vec<i32> = std::iter::once(0)
        .chain(opts.step.source_ids.iter().copied())
        .collect();
    for i in 0..source.len() {
        if let Some(&f) = loss_ids.iter().find(|&&f| !source.has_frame(i, f)) {
            let at = source
                .line(i)
                .map_or(format!("sample {}", i + 1), |l| format!("line {l}"));
            return Err(Error::file(
                &split_file,
                format!("{at}: frame {f:+} not found ({})", source.describe(i, f)),
            ));
        }
    }
    Ok((source, left_out))
}

fn open_source(opts: &TrainOptions, split_file: &Path) -> Result<(Arc<dyn FrameSource>, usize)> {
    let data = opts.data.data_path.clone();
    if !data.exists() {
        return Err(Error::file(&data, "data path not found"));
    }
    let stride = opts.data.frame_stride;
    // The published splits promise the adjacent frames; with a longer stride the lines near a
    // sequence's ends have no neighbour that far, and are left out.
    let reachable = |lines: Vec<SplitLine>, exists: &dyn Fn(&SplitLine) -> bool| {
        let total = lines.len();
        let kept: Vec<SplitLine> = if stride == 1 {
            lines
        } else {
            lines
                .into_iter()
                .filter(|line| {
                    std::iter::once(&0)
                        .chain(&opts.step.source_ids)
                        .all(|&f| exists(&line.offset(f as i64 * stride as i64)))
                })
                .collect()
        };
        let left_out = total - kept.len();
        (kept, left_out)
    };
    Ok(match opts.data.dataset {
        Dataset::Kitti => {
            let raw = KittiRaw { root: data };
            let (lines, left_out) = reachable(read_split(split_file)?, &|l| raw.image(l).is_file());
            (
                Arc::new(KittiRawSource { raw, lines, stride }) as Arc<dyn FrameSource>,
                left_out,
            )
        }
        Dataset::KittiOdom => {
            let odom = KittiOdometry { root: data };
            let (lines, left_out) = reachable(read_split(split_file)?, &|l| {
                odom.image(l).is_ok_and(|p| p.is_file())
            });
            (
                Arc::new(KittiOdomSource {
                    odom,
                    lines,
                    stride,
                }),
                left_out,
            )
        }
        Dataset::CityscapesPreprocessed => {
            if stride != 1 {
                return Err(Error::option(
                    "data.frame_stride",
                    "preprocessed Cityscapes triplets hold adjacent frames only",
                ));
            }
            (
                Arc::new(CityscapesTriplets {
                    root: data,
                    lines: crate::data::cityscapes::read_split(split_file)?,
                }),
                0,
            )
        }
        Dataset::VideoFolder => {
            let k = opts.data.intrinsics.as_deref().ok_or_else(|| {
                Error::option(
                    "data.intrinsics",
                    "a video folder needs the intrinsics JSON of its camera",
                )
            })?;
            let input = data
                .to_str()
                .ok_or_else(|| Error::file(&data, "not a UTF-8 path"))?;
            let reach = opts.reach();
            let source = VideoFolderSource {
                frames: list_frames(input)?,
                stride,
                intrinsics: Intrinsics::from_json_file(k)?,
                reach,
            };
            if source.is_empty() {
                return Err(Error::file(
                    &data,
                    format!(
                        "too few frames for offsets up to {reach} at stride {}",
                        source.stride
                    ),
                ));
            }
            (Arc::new(source), 0)
        }
    })
}

/// The networks a run starts from: fresh (following `--seed`), ImageNet-initialised, and with
/// the networks `--models-to-load` names from `--load-weights-folder` and the teacher of
/// `--mono-weights-folder`. Returns them with the cost volume's range to start from.
pub fn initial_models(opts: &TrainOptions, device: &Device) -> Result<(TrainModels, DepthRange)> {
    device.seed(opts.schedule.seed);
    let config = opts.model_config(DepthRange::INITIAL_BINS);
    let mut models = TrainModels::new(config, device);
    if let EncoderInit::ImageNet(file) = &opts.model.encoder_init {
        init_from_imagenet(&mut models, file, config.resnet, device)?;
    }
    let mut bins = DepthRange::INITIAL_BINS;
    // Only the networks asked for are read: a folder may hold just those.
    let file = |dir: &Path, net: NetworkFile| {
        network_path(dir, net).ok_or_else(|| {
            Error::file(
                dir,
                format!(
                    "no {0}.safetensors or {0}.pth, which is to be loaded",
                    net.stem
                ),
            )
        })
    };
    if let Some(LoadWeights { folder, networks }) = &opts.model.load_weights {
        let m = &mut models;
        for &network in networks {
            match network {
                Network::Encoder => {
                    bins = read_config(folder, Some(opts.step.binning))?.bins;
                    m.encoder = load_network(m.encoder.clone(), &file(folder, ENCODER)?, ENCODER)?;
                }
                Network::Depth => {
                    m.depth = load_network(m.depth.clone(), &file(folder, DEPTH)?, DEPTH)?;
                }
                Network::PoseEncoder => {
                    let f = file(folder, POSE_ENCODER)?;
                    m.pose.encoder = load_network(m.pose.encoder.clone(), &f, POSE_ENCODER)?;
                }
                Network::Pose => {
                    let f = file(folder, POSE)?;
                    m.pose.decoder = load_network(m.pose.decoder.clone(), &f, POSE)?;
                }
                Network::MonoEncoder => {
                    let f = file(folder, MONO_ENCODER)?;
                    m.mono.encoder = load_network(m.mono.encoder.clone(), &f, MONO_ENCODER)?;
                }
                Network::MonoDepth => {
                    let f = file(folder, MONO_DEPTH)?;
                    m.mono.decoder = load_network(m.mono.decoder.clone(), &f, MONO_DEPTH)?;
                }
            }
        }
    }
    if let Some(dir) = &opts.model.mono_weights_folder {
        let m = &mut models.mono;
        m.encoder = load_network(m.encoder.clone(), &file(dir, MONO_ENCODER)?, MONO_ENCODER)?;
        m.decoder = load_network(m.decoder.clone(), &file(dir, MONO_DEPTH)?, MONO_DEPTH)?;
    }
    Ok((models, bins))
}

/// ImageNet weights in every encoder, as the published code builds them: the teacher's as they
/// are, the pose encoder's 6-channel conv1 from the RGB kernels repeated and halved, and the
/// matching encoder's stem and stages (its reduce_conv stays random). Each network loads its
/// own copy, so parameter ids (and optimiser states) stay distinct.
fn init_from_imagenet(
    models: &mut TrainModels,
    file: &Path,
    depth: ResnetDepth,
    device: &Device,
) -> Result<()> {
    models.mono.encoder = load_imagenet(file, depth, device)?;
    let mut pose = load_imagenet(file, depth, device)?;
    pose.encoder.conv1.weight = pose
        .encoder
        .conv1
        .weight
        .map(|w| Tensor::cat(vec![w.clone(), w], 1).div_scalar(2.0));
    models.pose.encoder = pose;
    let tv = load_imagenet(file, depth, device)?.encoder;
    let m = &mut models.encoder;
    m.layer0.conv = tv.conv1;
    m.layer0.bn = tv.bn1;
    m.layer1 = tv.layer1;
    m.layer2 = tv.layer2;
    m.layer3 = tv.layer3;
    m.layer4 = tv.layer4;
    Ok(())
}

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

/// Takes the run folder for this process: an advisory lock on `.lock` (released when the
/// process ends, however it ends), holding its process id for the message another run gets.
fn lock_run(run_dir: &Path) -> Result<File> {
    std::fs::create_dir_all(run_dir).at(run_dir)?;
    let path = run_dir.join(".lock");
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .at(&path)?;
    match file.try_lock() {
        Ok(()) => {
            file.set_len(0).at(&path)?;
            write!(file, "{}", std::process::id()).at(&path)?;
            Ok(file)
        }
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::RunInUse {
            path: run_dir.to_path_buf(),
            pid: std::fs::read_to_string(&path).unwrap_or_else(|_| "unknown".into()),
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(Error::Io { path, source: e }),
    }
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
    if let Some(field) = state
        .options
        .as_ref()
        .and_then(|s| options.resume_conflict(s))
    {
        return Err(Error::option(
            field,
            format!(
                "differs from the run being resumed ({}): a resumed run keeps its networks, \
                 data and batches; start a new run (another model name) to change it",
                dir.join(checkpoint::STATE_FILE).display()
            ),
        ));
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

        let (source, left_out) = source_from(&options, "train_files.txt")?;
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
        let validation = validation_source(&options)?.map(|v| loader_of(&options, v, false));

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
            .and_then(|()| self.run_epochs(progress));
        drop(lock);
        if result.is_err() && created && self.last_checkpoint.is_none() {
            let _ = std::fs::remove_dir_all(&self.run_dir);
        }
        result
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
        let mut logs = Logs::open(&self.run_dir)?;
        let mut final_loss = None;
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

    /// The learning rate of the current epoch: StepLR from the schedule's origin.
    fn learning_rate(&self) -> f64 {
        let epochs = self.state.epoch - self.state.lr_base_epoch;
        self.options.schedule.learning_rate
            * 0.1f64.powi((epochs / self.options.schedule.scheduler_step_size) as i32)
    }

    /// The published freeze: teacher, pose network and bins fixed from now on, and a fresh Adam
    /// for the student whose learning-rate schedule starts again. The frozen networks keep
    /// running in training mode (batch statistics) as the published trainer's do.
    pub fn freeze_teacher(&mut self) {
        self.state.teacher_frozen = true;
        self.state.teacher_frozen_at = Some(self.state.step);
        self.state.lr_base_epoch = self.state.epoch;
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
        let models = self.models.take().expect(IN_PLACE);
        self.models = Some(self.optim.step(lr, models, out.grads));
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

    /// Saves `weights_{epoch}`.
    /// Saves `weights_{epoch}`, with the options this invocation runs with.
    fn save_checkpoint(&mut self) -> Result<PathBuf> {
        let config = self.options.model_config(self.state.trackers);
        self.state.options = Some(self.options.clone());
        save_checkpoint(
            in_place(&self.models),
            config,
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
