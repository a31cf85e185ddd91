//! The training program: data, the epoch loop with the published schedule (Adam 1e-4,
//! StepLR(15, 0.1), freezing of teacher, pose and trackers with a fresh optimiser), logging
//! and checkpoints that `infer` loads and `--resume` continues from.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::{BurnpackStore, ModuleSnapshot};
use burn::tensor::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};

use super::options::{Dataset, Split, TrainOptions, WeightsInit};
use super::step::{MatchingAugmentation, StepContext, Trackers, TrainModels};
use super::tensorboard::EventWriter;
use crate::checkpoint::{load_imagenet, load_model, save_model, Teacher};
use crate::data::dataset::{
    CityscapesTriplets, FrameSource, KittiOdomSource, KittiRawSource, Loader, VideoFolderSource,
};
use crate::data::kitti::{read_split, KittiOdometry, KittiRaw};
use crate::model::resnet::ResnetDepth;
use crate::model::{ManyDepth, ModelConfig};

/// What a run remembers between checkpoints.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    pub epoch: usize,
    pub step: usize,
    pub trackers: Trackers,
    pub teacher_frozen: bool,
    /// The step at which the teacher and pose network were frozen.
    #[serde(default)]
    pub teacher_frozen_at: Option<usize>,
    /// The epoch the learning-rate schedule counts from (the freeze restarts it).
    #[serde(default)]
    pub lr_base_epoch: usize,
    pub options: TrainOptions,
}

fn split_dir(split: Split) -> &'static str {
    match split {
        Split::EigenZhou => "eigen_zhou",
        Split::EigenFull => "eigen_full",
        Split::Odom => "odom",
        Split::Benchmark => "benchmark",
        Split::CityscapesPreprocessed => "cityscapes_preprocessed",
        Split::Synth => "synth",
    }
}

/// The training frames of the options' data set.
pub fn frame_source(opts: &TrainOptions) -> Result<Box<dyn FrameSource>> {
    source_from(opts, "train_files.txt")
}

/// The validation frames (`val_files.txt` of the split), where the data set has them.
pub fn validation_source(opts: &TrainOptions) -> Result<Option<Box<dyn FrameSource>>> {
    let file = opts
        .splits_dir
        .join(split_dir(opts.split))
        .join("val_files.txt");
    if opts.dataset == Dataset::VideoFolder || !file.is_file() {
        return Ok(None);
    }
    source_from(opts, "val_files.txt").map(Some)
}

fn source_from(opts: &TrainOptions, file: &str) -> Result<Box<dyn FrameSource>> {
    let data = opts.data_path.clone().context("--data-path is required")?;
    if !data.exists() {
        bail!("{}: data path not found", data.display());
    }
    let split_file = opts.splits_dir.join(split_dir(opts.split)).join(file);
    Ok(match opts.dataset {
        Dataset::Kitti => Box::new(KittiRawSource {
            raw: KittiRaw { root: data },
            lines: read_split(&split_file)?,
        }),
        Dataset::KittiOdom => Box::new(KittiOdomSource {
            odom: KittiOdometry { root: data },
            lines: read_split(&split_file)?,
        }),
        Dataset::CityscapesPreprocessed => Box::new(CityscapesTriplets {
            root: data,
            lines: crate::data::cityscapes::read_split(&split_file)?,
        }),
        Dataset::VideoFolder => {
            let k = opts
                .intrinsics
                .as_deref()
                .context("--dataset video-folder needs --intrinsics JSON")?;
            let frames = crate::video::list_frames(
                data.to_str().context("non-UTF-8 data path")?,
                &std::env::temp_dir(),
            )?;
            let reach = opts
                .all_frame_ids()
                .iter()
                .map(|f| f.unsigned_abs() as usize)
                .max()
                .unwrap_or(1);
            let source = VideoFolderSource {
                frames,
                stride: opts.frame_stride.max(1),
                intrinsics: crate::infer::load_intrinsics(k)?,
                reach,
            };
            if source.is_empty() {
                bail!(
                    "{}: too few frames for offsets up to {reach} at stride {}",
                    data.display(),
                    source.stride
                );
            }
            Box::new(source)
        }
    })
}

fn model_config(opts: &TrainOptions, trackers: Trackers) -> Result<ModelConfig> {
    Ok(ModelConfig {
        resnet: ResnetDepth::from_layers(opts.num_layers).context("unsupported --num-layers")?,
        height: opts.height,
        width: opts.width,
        num_depth_bins: opts.num_depth_bins,
        binning: opts.depth_binning,
        min_depth_bin: trackers.min_depth,
        max_depth_bin: trackers.max_depth,
    })
}

/// Fresh, fine-tuned (`--load-weights-folder`, `--mono-weights-folder`) or resumed networks.
fn initial_models(
    opts: &TrainOptions,
    resume: Option<&Path>,
    device: &Device,
) -> Result<(TrainModels, Trackers)> {
    let config = model_config(opts, Trackers::default())?;
    let pretrained = match opts.weights_init {
        WeightsInit::Scratch => None,
        WeightsInit::Pretrained => Some(opts.imagenet_weights.as_deref().context(
            "--weights-init pretrained needs --imagenet-weights FILE: torchvision's ImageNet checkpoint \
             (resnet18-f37072fd.pth for ResNet-18, from download.pytorch.org/models); or use --weights-init scratch",
        )?),
    };
    let fresh = ManyDepth::new(config, true, device);
    let mut models = TrainModels {
        encoder: fresh.encoder,
        depth: fresh.depth,
        pose: fresh.pose,
        mono: fresh.mono.expect("teacher built"),
    };
    if let Some(file) = pretrained {
        init_from_imagenet(&mut models, file, config.resnet, device)?;
    }
    let mut trackers = Trackers::default();
    let from = resume
        .map(Path::to_path_buf)
        .or_else(|| opts.load_weights_folder.clone());
    if let Some(dir) = from {
        let m = load_model(&dir, Teacher::IfPresent, Some(opts.depth_binning), device)?;
        // A resumed run takes everything; fine-tuning takes what --models-to-load names.
        let wanted = |name: &str| resume.is_some() || opts.models_to_load.iter().any(|n| n == name);
        if wanted("encoder") {
            models.encoder = m.encoder;
        }
        if wanted("depth") {
            models.depth = m.depth;
        }
        if wanted("pose_encoder") {
            models.pose.encoder = m.pose.encoder;
        }
        if wanted("pose") {
            models.pose.decoder = m.pose.decoder;
        }
        if let Some(mono) = m.mono {
            if wanted("mono_encoder") {
                models.mono.encoder = mono.encoder;
            }
            if wanted("mono_depth") {
                models.mono.decoder = mono.decoder;
            }
        }
        trackers = Trackers {
            min_depth: m.config.min_depth_bin,
            max_depth: m.config.max_depth_bin,
        };
    }
    if let Some(dir) = &opts.mono_weights_folder {
        let m = load_model(dir, Teacher::Required, Some(opts.depth_binning), device)?;
        models.mono = m.mono.expect("teacher required");
    }
    Ok((models, trackers))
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

/// The newest complete `weights_N` folder of a run, if any.
pub fn last_checkpoint(models_dir: &Path) -> Option<(usize, PathBuf)> {
    std::fs::read_dir(models_dir)
        .ok()?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n: usize = e
                .file_name()
                .to_str()?
                .strip_prefix("weights_")?
                .parse()
                .ok()?;
            e.path()
                .join("train_state.json")
                .is_file()
                .then(|| (n, e.path()))
        })
        .max_by_key(|(n, _)| *n)
}

/// Files under `weights_N/resume/` that make `--resume` exact: the networks with their
/// parameter ids (burnpack) and the optimiser's moments, keyed by those ids.
const RESUME_MODELS: &str = "resume/train_models.bpk";
const RESUME_OPTIMIZER: &str = "resume/optimizer.bpk";

/// The trained networks as the model `infer` and `eval` use.
fn inference_model(models: &TrainModels, config: ModelConfig) -> ManyDepth {
    ManyDepth {
        config,
        encoder: models.encoder.valid(),
        depth: models.depth.valid(),
        pose: models.pose.valid(),
        mono: Some(models.mono.valid()),
    }
}

/// Saves the networks a run with these options starts from as a model folder, written
/// atomically: the untrained baseline that training is compared with.
pub fn save_initial_model(opts: &TrainOptions, dir: &Path) -> Result<()> {
    let device = Device::flex().autodiff();
    device.seed(opts.seed.unwrap_or(0));
    let (models, trackers) = initial_models(opts, None, &device)?;
    let model = inference_model(&models, model_config(opts, trackers)?);
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.with_file_name(format!(".{name}.partial{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    save_model(&model, &tmp)?;
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(&tmp, dir).with_context(|| format!("moving {} into place", dir.display()))
}

/// Saves `weights_{epoch}` atomically: written under a temporary name, then renamed.
fn save_checkpoint(
    models: &TrainModels,
    optim: &ModuleOptimizer,
    state: &TrainState,
    models_dir: &Path,
) -> Result<PathBuf> {
    let model = inference_model(models, model_config(&state.options, state.trackers)?);
    let dir = models_dir.join(format!("weights_{}", state.epoch));
    let tmp = models_dir.join(format!(".weights_{}.partial", state.epoch));
    let _ = std::fs::remove_dir_all(&tmp);
    save_model(&model, &tmp)?;
    std::fs::create_dir_all(tmp.join("resume"))?;
    let mut store = BurnpackStore::from_file(tmp.join(RESUME_MODELS));
    models
        .save_into(&mut store)
        .map_err(|e| anyhow::anyhow!("saving the training state: {e}"))?;
    optim
        .save(tmp.join(RESUME_OPTIMIZER))
        .map_err(|e| anyhow::anyhow!("saving the optimiser state: {e:?}"))?;
    crate::util::atomic_write(
        &tmp.join("train_state.json"),
        serde_json::to_string_pretty(state)?.as_bytes(),
    )?;
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::rename(&tmp, &dir).with_context(|| format!("moving {} into place", dir.display()))?;
    Ok(dir)
}

/// Loss terms under the published names (`loss`, `loss/0`, `reproj_loss/0`, ...).
fn loss_scalars(losses: &super::step::Losses) -> Vec<(String, f64)> {
    let v = |t: &burn::tensor::Tensor<1>| t.clone().into_scalar::<f32>() as f64;
    let mut out = vec![("loss".to_string(), v(&losses.total))];
    for (s, l) in losses.scales.iter().enumerate() {
        out.push((format!("loss/{s}"), v(&l.loss)));
        out.push((format!("reproj_loss/{s}"), v(&l.reprojection)));
        out.push((format!("consistency_loss/{s}"), v(&l.consistency)));
    }
    out
}

/// The losses of one validation batch, networks in evaluation mode and without gradients.
fn validate(
    models: &TrainModels,
    loader: &Loader,
    state: &TrainState,
    opts: &TrainOptions,
    device: &Device,
) -> Result<Vec<(String, f64)>> {
    let n = loader.source.len();
    let indices: Vec<usize> = (0..opts.batch_size.min(n))
        .map(|i| (state.step * opts.batch_size + i) % n)
        .collect();
    let plain = device.clone().without_autodiff();
    let batch = loader.batch(&indices, state.step as u64, &plain)?;
    let augmentation = vec![MatchingAugmentation::None; indices.len()];
    let ctx = StepContext {
        options: opts,
        trackers: state.trackers,
        train_teacher_and_pose: true,
        augmentation: &augmentation,
    };
    Ok(loss_scalars(&models.valid().step(&batch, &ctx).losses))
}

pub struct TrainSummary {
    pub steps: usize,
    pub last_checkpoint: Option<PathBuf>,
    pub final_loss: f64,
}

/// Runs (or resumes) training as the options say.
pub fn run_train(opts: &TrainOptions) -> Result<TrainSummary> {
    let device = Device::flex().autodiff();
    // The deepest features are 1/32 of the input, and their reflection padding needs 2 pixels.
    if !opts.width.is_multiple_of(32)
        || !opts.height.is_multiple_of(32)
        || opts.width.min(opts.height) < 64
    {
        bail!(
            "--width and --height must be multiples of 32, at least 64 (got {}x{})",
            opts.width,
            opts.height
        );
    }
    let run_dir = opts.log_dir.join(&opts.model_name);
    let models_dir = run_dir.join("models");
    std::fs::create_dir_all(&models_dir)
        .with_context(|| format!("creating {}", models_dir.display()))?;
    let resume = if opts.resume {
        last_checkpoint(&models_dir)
    } else {
        None
    };
    let mut state = match &resume {
        Some((_, dir)) => {
            let text = std::fs::read_to_string(dir.join("train_state.json"))?;
            let mut s: TrainState = serde_json::from_str(&text)
                .with_context(|| format!("{}: bad train state", dir.display()))?;
            s.epoch += 1;
            s
        }
        None => TrainState {
            epoch: 0,
            step: 0,
            trackers: Trackers::default(),
            teacher_frozen: opts.freeze_teacher_and_pose,
            teacher_frozen_at: opts.freeze_teacher_and_pose.then_some(0),
            lr_base_epoch: 0,
            options: opts.clone(),
        },
    };
    let last_resumed = resume.as_ref().map(|(_, d)| d.clone());
    // Fresh weights follow the seed too (a resumed run loads its own).
    device.seed(opts.seed.unwrap_or(0));
    let (mut models, trackers) = initial_models(opts, last_resumed.as_deref(), &device)?;
    if resume.is_some() || opts.load_weights_folder.is_some() {
        state.trackers = trackers;
    }
    let source = frame_source(opts)?;
    let loss_ids = opts.frame_ids.clone();
    let matching_only_ids = opts
        .all_frame_ids()
        .into_iter()
        .filter(|f| !loss_ids.contains(f))
        .collect();
    let loader = std::sync::Arc::new(Loader {
        source,
        width: opts.width,
        height: opts.height,
        loss_ids,
        matching_only_ids,
        augment: true,
    });
    let n = loader.source.len();
    if n < opts.batch_size {
        bail!(
            "{} training samples, fewer than one batch of {}",
            n,
            opts.batch_size
        );
    }
    let seed = opts.seed.unwrap_or(0);
    let mut optim = AdamConfig::new().init();
    if let Some(dir) = &last_resumed {
        let mut store = BurnpackStore::from_file(dir.join(RESUME_MODELS));
        models
            .load_from(&mut store)
            .map_err(|e| anyhow::anyhow!("{}: unreadable training state: {e}", dir.display()))?;
        optim = optim.load(dir.join(RESUME_OPTIMIZER)).map_err(|e| {
            anyhow::anyhow!(
                "{}: unreadable optimiser state: {e:?}",
                dir.join(RESUME_OPTIMIZER).display()
            )
        })?;
    }
    if state.teacher_frozen {
        models.mono = models.mono.freeze();
        models.pose = models.pose.freeze();
    }
    let val_loader = validation_source(opts)?.map(|source| Loader {
        source,
        width: opts.width,
        height: opts.height,
        loss_ids: loader.loss_ids.clone(),
        matching_only_ids: loader.matching_only_ids.clone(),
        augment: false,
    });
    let mut tb_train = EventWriter::create(&run_dir.join("train"))?;
    let mut tb_val = EventWriter::create(&run_dir.join("val"))?;
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(run_dir.join("log.jsonl"))
        .with_context(|| format!("opening {}", run_dir.join("log.jsonl").display()))?;
    let steps_per_epoch = n / opts.batch_size;
    let mut last_checkpoint = resume.map(|(_, d)| d);
    let mut final_loss = f64::NAN;
    for epoch in state.epoch..opts.num_epochs {
        state.epoch = epoch;
        if !state.teacher_frozen
            && opts.freeze_teacher_step < 0
            && epoch >= opts.freeze_teacher_epoch
        {
            // The published schedule: teacher, pose network and bins fixed; a fresh Adam for
            // the student, whose learning-rate schedule starts again.
            state.teacher_frozen = true;
            state.teacher_frozen_at = Some(state.step);
            models.mono = models.mono.freeze();
            models.pose = models.pose.freeze();
            optim = AdamConfig::new().init();
            state.lr_base_epoch = epoch;
        }
        let lr = opts.learning_rate
            * 0.1f64.powi(((epoch - state.lr_base_epoch) / opts.scheduler_step_size.max(1)) as i32);
        let mut order: Vec<usize> = (0..n).collect();
        order.shuffle(&mut StdRng::seed_from_u64(
            seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9),
        ));
        // Counted in examples, so that the rate reads as examples/s.
        let bar = ProgressBar::new((steps_per_epoch * opts.batch_size) as u64).with_style(
            ProgressStyle::with_template(
                "epoch {msg} {bar:30} {pos}/{len} examples  {per_sec}  eta {eta}",
            )
            .expect("valid template"),
        );
        // Batches are decoded on another thread, two ahead, while the step runs.
        let step0 = state.step;
        let chunks: Vec<Vec<usize>> = order
            .chunks_exact(opts.batch_size)
            .map(<[usize]>::to_vec)
            .collect();
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<super::step::Batch>>(2);
        let (producer, producer_device) = (loader.clone(), device.clone());
        std::thread::spawn(move || {
            for (b, chunk) in chunks.iter().enumerate() {
                let batch_seed = seed.wrapping_add(((step0 + b) as u64).wrapping_mul(7919));
                // A closed channel means the epoch ended early: stop decoding.
                if tx
                    .send(producer.batch(chunk, batch_seed, &producer_device))
                    .is_err()
                {
                    break;
                }
            }
        });
        for (b, batch) in rx.iter().enumerate() {
            let start = Instant::now();
            let batch = batch?;
            let batch_seed = seed.wrapping_add((state.step as u64).wrapping_mul(7919));
            let mut rng = StdRng::seed_from_u64(batch_seed ^ 0x5bd1_e995);
            let augmentation: Vec<MatchingAugmentation> = (0..opts.batch_size)
                .map(
                    |_| match (opts.no_matching_augmentation, rng.random::<f32>()) {
                        (true, _) => MatchingAugmentation::None,
                        (false, r) if r < 0.25 => MatchingAugmentation::StaticCamera,
                        (false, r) if r < 0.5 => MatchingAugmentation::ZeroCostVolume,
                        _ => MatchingAugmentation::None,
                    },
                )
                .collect();
            // The automasking noise of each step depends on the step alone, so that a resumed
            // run draws what the uninterrupted one would have.
            device.seed(seed ^ (state.step as u64).wrapping_mul(0x2545_f491));
            let ctx = StepContext {
                options: opts,
                trackers: state.trackers,
                train_teacher_and_pose: !state.teacher_frozen,
                augmentation: &augmentation,
            };
            let out = models.step(&batch, &ctx);
            let loss: f64 = out.losses.total.clone().into_scalar::<f32>() as f64;
            if !loss.is_finite() {
                bail!(
                    "the loss became {loss} at step {} (epoch {epoch}); the last good checkpoint is {}",
                    state.step,
                    last_checkpoint.as_ref().map_or("none".into(), |p| p.display().to_string())
                );
            }
            let grads = GradientsParams::from_grads(out.losses.total.backward(), &models);
            models = optim.step(lr, models, grads);
            state.trackers = out.trackers;
            state.step += 1;
            final_loss = loss;
            if opts.freeze_teacher_step >= 0
                && !state.teacher_frozen
                && state.step as i64 >= opts.freeze_teacher_step
            {
                state.teacher_frozen = true;
                state.teacher_frozen_at = Some(state.step);
                state.teacher_frozen_at = Some(state.step);
                models.mono = models.mono.freeze();
                models.pose = models.pose.freeze();
                optim = AdamConfig::new().init();
                state.lr_base_epoch = epoch;
            }
            // The published schedule: every log_frequency batches early on, then every 2000 steps.
            let early = b % opts.log_frequency.max(1) == 0 && state.step < 2000;
            if early || state.step % 2000 == 0 {
                let mut scalars = loss_scalars(&out.losses);
                scalars.push(("min_depth_tracker".into(), state.trackers.min_depth));
                scalars.push(("max_depth_tracker".into(), state.trackers.max_depth));
                scalars.push(("learning_rate".into(), lr));
                scalars.push((
                    "examples_per_s".into(),
                    opts.batch_size as f64 / start.elapsed().as_secs_f64(),
                ));
                let mut line: serde_json::Map<String, serde_json::Value> = scalars
                    .iter()
                    .map(|(k, v)| (k.clone(), serde_json::json!(v)))
                    .collect();
                line.insert("step".into(), state.step.into());
                line.insert("epoch".into(), epoch.into());
                tb_train.scalars(state.step, &scalars)?;
                if let Some(val) = &val_loader {
                    let val_scalars = validate(&models, val, &state, opts, &device)?;
                    for (k, v) in &val_scalars {
                        line.insert(format!("val/{k}"), serde_json::json!(v));
                    }
                    tb_val.scalars(state.step, &val_scalars)?;
                }
                writeln!(log, "{}", serde_json::Value::Object(line))?;
            }
            bar.set_message(format!("{epoch} loss {loss:.4}"));
            bar.inc(opts.batch_size as u64);
            if opts.max_steps > 0 && state.step >= opts.max_steps {
                break;
            }
        }
        bar.finish_and_clear();
        let last_epoch =
            epoch + 1 == opts.num_epochs || (opts.max_steps > 0 && state.step >= opts.max_steps);
        if (epoch + 1) % opts.save_frequency.max(1) == 0 || last_epoch {
            last_checkpoint = Some(save_checkpoint(&models, &optim, &state, &models_dir)?);
        }
        if opts.max_steps > 0 && state.step >= opts.max_steps {
            break;
        }
    }
    Ok(TrainSummary {
        steps: state.step,
        last_checkpoint,
        final_loss,
    })
}
