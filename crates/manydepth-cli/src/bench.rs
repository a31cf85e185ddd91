//! Benchmarks that print timings (never asserted in tests).

use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};
use manydepth::model::{DepthBinning, Lookup, ResnetDepth};
use manydepth::{DepthRange, DepthStream, Intrinsics, ManyDepth, Mode, ModelConfig};
use manydepth_train::data::batch::{camera_pyramid, Batch, BatchTruth, FrameImages, SCALES};
use manydepth_train::step::{MatchingAugmentation, StepConfig, StepContext, TrainModels};

use crate::values::count;
use crate::{memory, DeviceArgs};

/// What `manydepth bench` times.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
    #[command(flatten)]
    device: DeviceArgs,
}

#[derive(Debug, Clone, clap::Subcommand)]
enum BenchWhat {
    /// Multi-frame inference at 640x192 and 1024x320, split into its parts.
    Infer {
        /// Timed repetitions per size (after one warm-up; 1 to 1000).
        #[arg(long, default_value_t = 5, allow_negative_numbers = true, value_parser = count(1, 1000))]
        runs: usize,
        /// Sizes as WIDTHxHEIGHT (multiples of 32, 64 to 4096 each).
        #[arg(long, value_delimiter = ',', default_value = "640x192,1024x320")]
        sizes: Vec<String>,
    },
    /// Seconds per training step (forward, backward, Adam), random weights.
    Train {
        /// Timed steps per configuration (after one warm-up; 1 to 1000).
        #[arg(long, default_value_t = 2, allow_negative_numbers = true, value_parser = count(1, 1000))]
        runs: usize,
        /// Configurations as BATCHxWIDTHxHEIGHT (batch 1 to 1024).
        #[arg(long, value_delimiter = ',', default_value = "4x320x96,12x640x192")]
        configs: Vec<String>,
    },
    /// Frames per second of `DepthStream` against pairwise prediction.
    Stream {
        /// Frames timed per size (1 to 10 000).
        #[arg(long, default_value_t = 8, allow_negative_numbers = true, value_parser = count(1, 10_000))]
        frames: usize,
        /// Sizes as WIDTHxHEIGHT (multiples of 32, 64 to 4096 each).
        #[arg(long, value_delimiter = ',', default_value = "640x192,1024x320")]
        sizes: Vec<String>,
    },
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let parsed = s
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)));
    let Some((w, h)) = parsed else {
        bail!("size '{s}' is not WIDTHxHEIGHT");
    };
    if w % 32 != 0 || h % 32 != 0 || w.min(h) < 64 || w.max(h) > 4096 {
        bail!("size '{s}': width and height must be multiples of 32, from 64 to 4096");
    }
    Ok((w, h))
}

/// `manydepth bench ...`: every size parsed first, then the timings.
pub fn run(args: &BenchArgs) -> Result<()> {
    let device = args.device.open()?;
    println!(
        "device: {:?}, threads: {}",
        args.device.spec()?,
        rayon::current_num_threads()
    );
    match &args.what {
        BenchWhat::Infer { runs, sizes }
        | BenchWhat::Stream {
            frames: runs,
            sizes,
        } => {
            let sizes: Vec<_> = sizes.iter().map(|s| parse_size(s)).collect::<Result<_>>()?;
            for &(w, h) in &sizes {
                let bins = StepConfig::default().num_depth_bins;
                memory::check_fits(
                    &format!("inference at {w}x{h}"),
                    memory::inference(w, h, bins, 1),
                )?;
            }
            for (w, h) in sizes {
                match &args.what {
                    BenchWhat::Infer { .. } => println!("{}", bench_infer(w, h, *runs, &device)?),
                    _ => println!("{}", bench_stream(w, h, *runs, &device)?),
                }
            }
        }
        BenchWhat::Train { runs, configs } => {
            let configs: Vec<(usize, (usize, usize))> = configs
                .iter()
                .map(|c| {
                    let (batch, size) = c
                        .split_once('x')
                        .ok_or_else(|| anyhow::anyhow!("'{c}' is not BATCHxWIDTHxHEIGHT"))?;
                    let batch: usize = batch
                        .parse()
                        .ok()
                        .filter(|b| (1..=1024).contains(b))
                        .ok_or_else(|| {
                            anyhow::anyhow!("'{c}': the batch must be from 1 to 1024")
                        })?;
                    Ok((batch, parse_size(size)?))
                })
                .collect::<Result<_>>()?;
            for &(batch, (w, h)) in &configs {
                let bins = StepConfig::default().num_depth_bins;
                let need = memory::training(w, h, bins, batch);
                memory::check_fits(&format!("a training step of {batch}x{w}x{h}"), need)?;
            }
            for (batch, (w, h)) in configs {
                println!("{}", bench_train(w, h, batch, *runs, &device)?);
            }
        }
    }
    Ok(())
}

/// Min and median of repeated timings.
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    pub min: Duration,
    pub median: Duration,
}

impl Timing {
    fn from(mut samples: Vec<Duration>) -> Self {
        samples.sort();
        Timing {
            min: samples[0],
            median: samples[samples.len() / 2],
        }
    }
}

impl std::fmt::Display for Timing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        write!(f, "{:8.1} {:8.1}", ms(self.min), ms(self.median))
    }
}

/// The parts of one multi-frame prediction, timed separately.
pub struct InferTimings {
    pub width: usize,
    pub height: usize,
    pub pose: Timing,
    pub features_and_cost_volume: Timing,
    pub cost_volume: Timing,
    pub rest_of_encoder: Timing,
    pub decoder: Timing,
    /// `predict` in multi mode, where the pose network runs beside the feature extraction.
    pub total: Timing,
    pub mono_total: Timing,
}

fn timed<T>(device: &Device, f: impl FnOnce() -> T) -> Result<(T, Duration)> {
    let start = Instant::now();
    let out = f();
    device.sync()?;
    Ok((out, start.elapsed()))
}

/// The published model's shape (ResNet-18, 96 linear bins) at a benchmark size.
fn bench_config(width: usize, height: usize) -> ModelConfig {
    ModelConfig {
        resnet: ResnetDepth::R18,
        height,
        width,
        num_depth_bins: StepConfig::default().num_depth_bins,
        binning: DepthBinning::Linear,
        bins: DepthRange {
            min: 0.75,
            max: 23.5,
        },
    }
}

/// Times multi-frame inference (batch 1) at `width` x `height` with random weights: `runs`
/// repetitions after one warm-up.
pub fn bench_infer(
    width: usize,
    height: usize,
    runs: usize,
    device: &Device,
) -> Result<InferTimings> {
    let config = bench_config(width, height);
    let model = ManyDepth::new(config, false, device);
    let image = || {
        Tensor::<4>::random(
            [1, 3, height, width],
            Distribution::Uniform(0.0, 1.0),
            device,
        )
    };
    let (target, source) = (image(), image());
    let k = model.matching_intrinsics(&Intrinsics::KITTI, 1)?;
    let bins = config.depth_bins();
    let mut parts: [Vec<Duration>; 7] = Default::default();
    for run in 0..=runs {
        let (pose, t_pose) = timed(device, || model.pose_trace(source.clone(), target.clone()))?;
        let pose = pose?;
        let ((f0, f1, src1), t_feat) = timed(device, || {
            let (f0, f1) = model.encoder().extract(target.clone());
            let (_, src1) = model.encoder().extract(source.clone());
            (f0, f1, src1)
        })?;
        let lookup = Lookup::new(vec![src1], vec![pose.cam_t_cam]);
        let ((volume, missing), t_cv) = timed(device, || {
            model.encoder().cost_volume(&f1, Some(lookup), &k, &bins)
        })?;
        let (matching, t_rest) = timed(device, || {
            model
                .encoder()
                .encode_matched(f0, f1, volume, missing, &bins)
        })?;
        let (_, t_dec) = timed(device, || model.depth().forward(&matching.features))?;
        let (_, total) = timed(device, || {
            model.predict_tensors(target.clone(), Some(source.clone()), &k, Mode::Multi)
        })?;
        let (_, t_mono) = timed(device, || {
            model.predict_tensors(target.clone(), None, &k, Mode::Mono)
        })?;
        if run > 0 {
            for (v, t) in
                parts
                    .iter_mut()
                    .zip([t_pose, t_feat + t_cv, t_cv, t_rest, t_dec, total, t_mono])
            {
                v.push(t);
            }
        }
    }
    let [pose, feat, cv, rest, dec, total, mono] = parts.map(Timing::from);
    Ok(InferTimings {
        width,
        height,
        pose,
        features_and_cost_volume: feat,
        cost_volume: cv,
        rest_of_encoder: rest,
        decoder: dec,
        total,
        mono_total: mono,
    })
}

impl std::fmt::Display for InferTimings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "multi-frame inference, batch 1, {}x{} (ms: min median)",
            self.width, self.height
        )?;
        writeln!(f, "  pose network                  {}", self.pose)?;
        writeln!(
            f,
            "  features + cost volume        {}",
            self.features_and_cost_volume
        )?;
        writeln!(f, "    of which cost volume        {}", self.cost_volume)?;
        writeln!(
            f,
            "  rest of encoder               {}",
            self.rest_of_encoder
        )?;
        writeln!(f, "  depth decoder                 {}", self.decoder)?;
        writeln!(
            f,
            "  whole multi-frame step        {}  (pose net beside features)",
            self.total
        )?;
        write!(f, "  mono mode (no pose, no volume) {}", self.mono_total)
    }
}

/// Frames per second of the streaming path against pairwise `predict` calls.
pub struct StreamTimings {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    pub stream_fps: f64,
    pub pairwise_fps: f64,
}

/// Streams `frames` random frames (after one warm-up frame pair) and predicts the same
/// frames pairwise, as calling `infer` on each consecutive pair would.
pub fn bench_stream(
    width: usize,
    height: usize,
    frames: usize,
    device: &Device,
) -> Result<StreamTimings> {
    let config = bench_config(width, height);
    let model = ManyDepth::new(config, false, device);
    let images: Vec<Tensor<4>> = (0..frames + 2)
        .map(|_| {
            Tensor::random(
                [1, 3, height, width],
                Distribution::Uniform(0.0, 1.0),
                device,
            )
        })
        .collect();
    let mut stream = DepthStream::new(&model, &Intrinsics::KITTI, Default::default())?;
    stream.push(images[0].clone(), None)?;
    stream.push(images[1].clone(), None)?;
    let start = Instant::now();
    for img in &images[2..] {
        stream.push(img.clone(), None)?;
    }
    device.sync()?;
    let stream_s = start.elapsed().as_secs_f64();

    let k = model.matching_intrinsics(&Intrinsics::KITTI, 1)?;
    let start = Instant::now();
    for pair in images[1..].windows(2) {
        model.predict_tensors(pair[1].clone(), Some(pair[0].clone()), &k, Mode::Multi)?;
    }
    device.sync()?;
    let pairwise_s = start.elapsed().as_secs_f64();
    Ok(StreamTimings {
        width,
        height,
        frames,
        stream_fps: frames as f64 / stream_s,
        pairwise_fps: frames as f64 / pairwise_s,
    })
}

impl std::fmt::Display for StreamTimings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "streaming {}x{}, {} frames: {:.2} frames/s streamed, {:.2} frames/s pairwise ({:.0}% faster)",
            self.width,
            self.height,
            self.frames,
            self.stream_fps,
            self.pairwise_fps,
            (self.stream_fps / self.pairwise_fps - 1.0) * 100.0
        )
    }
}

/// Seconds per training step at one size, random weights and images.
pub struct TrainTimings {
    pub width: usize,
    pub height: usize,
    pub batch: usize,
    pub step: Timing,
    /// The step's parts, in order: forward, backward, the Adam update.
    pub forward: Timing,
    pub backward: Timing,
    pub adam: Timing,
    /// The process's peak resident memory (VmHWM) after the runs, where the OS reports it.
    pub peak_memory_mib: Option<f64>,
}

/// Peak resident set size from /proc (Linux).
fn peak_memory_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// Times `runs` training steps (after one warm-up) as the published trainer takes them: the
/// teacher, pose and student forward passes, the backward pass and the Adam update.
pub fn bench_train(
    width: usize,
    height: usize,
    batch: usize,
    runs: usize,
    device: &Device,
) -> Result<TrainTimings> {
    let device = device.clone().autodiff();
    let config = StepConfig::default();
    let model_config = ModelConfig {
        width,
        height,
        ..bench_config(width, height)
    };
    let mut models = TrainModels::new(model_config, &device);
    let data = random_batch(&config, width, height, batch, &device)?;
    let augmentation = vec![MatchingAugmentation::None; batch];
    let noise: Vec<u64> = (0..batch as u64).collect();
    let ctx = StepContext {
        config: &config,
        trackers: DepthRange::INITIAL_BINS,
        train_teacher_and_pose: true,
        augmentation: &augmentation,
        noise_seeds: &noise,
    };
    let mut optim = manydepth_train::optim::Adam::init();
    let mut samples: [Vec<Duration>; 4] = Default::default();
    for run in 0..=runs {
        let (out, forward) = timed(&device, || models.step(&data, &ctx))?;
        let (grads, backward) = timed(&device, || {
            GradientsParams::from_grads(models.backward(&out, 1.0), &models)
        })?;
        let (updated, adam) = timed(&device, || optim.step(1e-4, models, grads))?;
        models = updated;
        if run > 0 {
            for (s, t) in
                samples
                    .iter_mut()
                    .zip([forward + backward + adam, forward, backward, adam])
            {
                s.push(t);
            }
        }
    }
    let [step, forward, backward, adam] = samples.map(Timing::from);
    Ok(TrainTimings {
        width,
        height,
        batch,
        step,
        forward,
        backward,
        adam,
        peak_memory_mib: peak_memory_mib(),
    })
}

/// A batch of uniform random frames (every frame the step reads, at every scale) seen by the
/// KITTI camera.
fn random_batch(
    config: &StepConfig,
    width: usize,
    height: usize,
    batch: usize,
    device: &Device,
) -> Result<Batch> {
    let pyramid = || -> Vec<Tensor<4>> {
        (0..SCALES)
            .map(|s| {
                Tensor::random(
                    [batch, 3, height >> s, width >> s],
                    Distribution::Uniform(0.0, 1.0),
                    device,
                )
            })
            .collect()
    };
    let frames = config
        .frame_ids()
        .into_iter()
        .map(|f| {
            let color = pyramid();
            let color_aug = color[0].clone();
            (f, FrameImages { color, color_aug })
        })
        .collect();
    let cameras = vec![Intrinsics::KITTI; batch];
    let (k, inv_k) = camera_pyramid(&cameras, width, height, device)?;
    Ok(Batch {
        frames,
        k,
        inv_k,
        truth: BatchTruth::default(),
    })
}

impl std::fmt::Display for TrainTimings {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = |d: Duration| d.as_secs_f64();
        write!(
            f,
            "training step (forward, backward, Adam), batch {}, {}x{}: min {:.2} s, median {:.2} s, peak memory {}\n  medians: forward {:.2} s, backward {:.2} s, Adam {:.2} s",
            self.batch,
            self.width,
            self.height,
            s(self.step.min),
            s(self.step.median),
            self.peak_memory_mib.map_or("unknown".into(), |m| format!("{m:.0} MiB")),
            s(self.forward.median),
            s(self.backward.median),
            s(self.adam.median),
        )
    }
}
