//! `manydepth experiment`: the proof that training learns depth, on `synth` data with ground
//! truth. Generates the data, trains ManyDepth (and the ablation without motion masking) from
//! several seeds, evaluates every `--eval-every` steps in every mode, and writes `results.md`,
//! `results.json` and a plot of the learning curves (beside the published code's, given its
//! logs). Every stage is skipped when its output exists, so an interrupted run picks up where it
//! stopped (training resumes from its last checkpoint, mid-epoch included).

mod plot;
mod published;
mod reference;
mod report;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use manydepth::{Device, Mode};
use manydepth_io::output::atomic_write;
use manydepth_train::eval::metrics::Scaling;
use manydepth_train::eval::{export_gt, run_eval, EvalReport, EvalRequest, EvalSplit};
use manydepth_train::step::{PoseSource, StepConfig, Supervision};
use manydepth_train::trainer::checkpoint::{last_checkpoint, save_folder_atomically, TrainState};
use manydepth_train::trainer::initial_models;
use manydepth_train::trainer::options::{
    DataOptions, Dataset, EncoderInit, ModelOptions, RunOptions, Schedule, Split,
};
use manydepth_train::{run_train, TrainOptions};

use crate::synth::{run_synth, SynthManifest, SynthOptions};
use manydepth::model::resnet::ResnetDepth;
use manydepth_cli::memory;
use manydepth_cli::progress::Bar;
use manydepth_cli::values::WeightsInit;
use manydepth_cli::values::{count, number, number32};
use manydepth_cli::DeviceArgs;
use published::PublishedRun;
use reference::ReferenceLines;
use report::{findings, markdown, summarise, Finding, Summary};

/// The trained models of the experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// ManyDepth as published.
    Manydepth,
    /// The same, trained with --disable-motion-masking (no consistency mask).
    NoMotionMasking,
    /// A control: ManyDepth with the true poses (translations scaled by --gt-pose-scale) in
    /// place of the pose network, for the reprojection and the cost volume. It tells "depth
    /// cannot be learnt from this photometric signal" from "the pose network does not
    /// bootstrap".
    GtPose,
    /// A control: the teacher's network trained on the true depth (scale-invariant log loss)
    /// at the same size, batch, rate and steps: the ceiling of that budget.
    Supervised,
}

impl Variant {
    /// Every variant, in report order.
    pub const ALL: [Variant; 4] = [
        Variant::Manydepth,
        Variant::NoMotionMasking,
        Variant::GtPose,
        Variant::Supervised,
    ];

    /// The name in file names and tables.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Manydepth => "manydepth",
            Variant::NoMotionMasking => "no_motion_masking",
            Variant::GtPose => "gt_pose",
            Variant::Supervised => "supervised",
        }
    }

    /// What is scored of it: every mode and the teacher, or the teacher alone where only the
    /// teacher trains.
    pub fn scored(self) -> &'static [Scored] {
        match self {
            Variant::Supervised => &[Scored::Teacher],
            _ => &Scored::ALL,
        }
    }

    /// The score its learning is judged by.
    pub fn headline(self) -> Scored {
        self.scored()[0]
    }
}

/// What a score is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Scored {
    /// The multi-frame network in a mode.
    Network(Mode),
    /// The single-frame teacher.
    Teacher,
}

impl Scored {
    /// Every kind of score, in table order.
    pub const ALL: [Scored; 4] = [
        Scored::Network(Mode::Multi),
        Scored::Network(Mode::Mono),
        Scored::Network(Mode::Static),
        Scored::Teacher,
    ];

    /// The name in tables and file names.
    pub fn name(self) -> &'static str {
        match self {
            Scored::Network(mode) => mode.name(),
            Scored::Teacher => "teacher",
        }
    }
}

/// `manydepth experiment`'s options.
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
    /// The gt-pose control's factor on the true translations (metres), so that they fit the
    /// untrained networks' depths of about 0.2 units.
    #[arg(long, default_value_t = 0.1, allow_negative_numbers = true, value_parser = number(0.0, 1000.0, true))]
    pub gt_pose_scale: f64,
    /// Warm-up: the learning rate grows linearly from a tenth at step 1 to the full rate at
    /// step N (`train --lr-warmup-steps`).
    #[arg(long, allow_negative_numbers = true, value_parser = count(1, 1_000_000_000))]
    pub lr_warmup_steps: Option<usize>,
    /// Clip the joint gradient norm of all trained parameters (`train --clip-grad-norm`).
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e12, true))]
    pub clip_grad_norm: Option<f64>,
    /// Every loss at its scale's own resolution (`train --v1-multiscale`): the coarse scales
    /// see motions of many pixels at full resolution as a few.
    #[arg(long)]
    pub v1_multiscale: bool,
    /// Keep training runs that go off track (their headline abs_rel more than
    /// --off-track-margin above the untrained networks', or the top third predicted nearer
    /// than the bottom) instead of stopping them there.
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
    /// The gt-pose control's factor on the true translations.
    #[serde(default = "tenth")]
    pub gt_pose_scale: f64,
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
        Ok(())
    }
}

/// One evaluation of one model at one step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Score {
    /// What was scored.
    pub scored: Scored,
    /// The evaluation.
    pub report: EvalReport,
}

/// A model's evaluations at one step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CurvePoint {
    /// Training steps taken (0: the untrained networks).
    pub step: usize,
    /// Every kind of score.
    pub scores: Vec<Score>,
    /// The teacher's automasking at the last logged training step up to this one: the share
    /// of pixels whose reprojection it kept.
    pub automask_share: Option<f64>,
}

impl CurvePoint {
    /// One line for the log: the headline abs_rel and the diagnostics.
    pub fn summary(&self, variant: Variant) -> String {
        let headline = variant.headline();
        let Some(report) = self.get(headline) else {
            return "not scored".into();
        };
        let mut line = match report.metrics {
            Some(m) => format!(
                "{} abs_rel {:.3} (a1 {:.2})",
                headline.name(),
                m.abs_rel,
                m.a1
            ),
            None => format!("{} scored", headline.name()),
        };
        if let Some(d) = report.diagnostics {
            line.push_str(&format!(
                ", disparity top/bottom {:.3}/{:.3}",
                d.disparity_top_third, d.disparity_bottom_third
            ));
            if let (Some(r), Some(ratio)) = (d.translation_correlation, d.translation_ratio) {
                line.push_str(&format!(", translation r {r:.2} (length ratio {ratio:.3})"));
            }
        }
        if let Some(share) = self.automask_share {
            line.push_str(&format!(", automask share {share:.2}"));
        }
        line
    }

    /// The score of `scored`, where evaluated.
    pub fn get(&self, scored: Scored) -> Option<&EvalReport> {
        self.scores
            .iter()
            .find(|s| s.scored == scored)
            .map(|s| &s.report)
    }
}

/// One variant trained from one seed.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SeedRun {
    /// The variant.
    pub variant: Variant,
    /// The training seed.
    pub seed: u64,
    /// Steps trained.
    pub steps: usize,
    /// When the teacher and pose network froze.
    pub teacher_frozen_at: Option<usize>,
    /// Seconds of training recorded by this experiment (0 when unknown).
    pub seconds: f64,
    /// The learning curve.
    pub curve: Vec<CurvePoint>,
    /// Where the run was stopped for going off track, and why.
    pub off_track: Option<OffTrack>,
}

/// A run stopped early: at a scored step it was off track (see [`off_track`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OffTrack {
    /// The scored step.
    pub step: usize,
    /// What was wrong there.
    pub reason: String,
}

impl SeedRun {
    /// Its score of `scored` at `step`, where evaluated.
    pub fn score(&self, step: usize, scored: Scored) -> Option<&EvalReport> {
        self.curve.iter().find(|p| p.step == step)?.get(scored)
    }
}

/// Everything `results.json` holds; its paths are relative to the experiment's folder.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExperimentResults {
    /// What was rendered.
    pub data: SynthManifest,
    /// What no network needs to learn, and whether the cost volume can see depth errors.
    pub reference: ReferenceLines,
    /// Test frames scored.
    pub test_frames: usize,
    /// What every run was trained with.
    pub recipe: Recipe,
    /// Training seeds.
    pub seeds: Vec<u64>,
    /// Every variant and seed, with its curve.
    pub runs: Vec<SeedRun>,
    /// The published code's curves on the same data, where their logs were given.
    pub published: Vec<PublishedRun>,
    /// Means and spreads over seeds, per variant, score and step.
    pub summary: Vec<Summary>,
    /// Which way each of the paper's claims went, with its uncertainty.
    pub findings: Vec<Finding>,
}

impl ExperimentOptions {
    fn data_dir(&self) -> PathBuf {
        self.out.join("data")
    }

    fn splits_dir(&self) -> PathBuf {
        self.data_dir().join("splits")
    }

    fn freeze_step(&self) -> usize {
        self.freeze_teacher_step.unwrap_or(self.steps * 3 / 4)
    }

    /// The steps at which every model is scored, the last being `--steps`.
    fn eval_steps(&self) -> Vec<usize> {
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

    fn synth_options(&self) -> SynthOptions {
        SynthOptions {
            out: self.data_dir(),
            sequences: self.sequences,
            frames: self.frames,
            width: self.render_width,
            height: self.render_height,
            seed: self.seed,
            moving_cars: 4.0,
            stops: 1.0,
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
    fn recipe(&self) -> Recipe {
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
            gt_pose_scale: self.gt_pose_scale,
        }
    }

    fn run_name(variant: Variant, seed: u64) -> String {
        format!("{}_seed{seed}", variant.name())
    }

    fn run_dir(&self, variant: Variant, seed: u64) -> PathBuf {
        self.out.join("runs").join(Self::run_name(variant, seed))
    }

    /// The trainer's options for `variant` from `seed`, stopping at `steps`.
    fn train_options(&self, variant: Variant, seed: u64, steps: usize) -> TrainOptions {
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
                poses: match variant {
                    Variant::GtPose => PoseSource::GroundTruth {
                        translation_scale: self.gt_pose_scale,
                    },
                    _ => PoseSource::Network,
                },
                supervision: match variant {
                    Variant::Supervised => Supervision::GroundTruthDepth,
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
    fn validate(&self) -> Result<()> {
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
            manydepth::checkpoint::load_imagenet(file, ResnetDepth::R18, &cpu)?;
        }
        let need = memory::training(self.width, self.height, 96, self.batch_size);
        memory::check_fits("a training step of this experiment", need)?;
        Ok(())
    }
}

/// `manydepth experiment`.
pub fn run(opts: &ExperimentOptions) -> Result<()> {
    opts.validate()?;
    let device = opts.device.open()?;
    if opts.prepare_only {
        let prepared = prepare(opts, &device)?;
        let r = &prepared.reference;
        println!(
            "prepared {}: test abs_rel of a constant depth {:.3}, of the training split's row \
             medians {:.3}; {}",
            opts.out.display(),
            r.constant.abs_rel,
            r.row_median.abs_rel,
            r.parallax
        );
        return Ok(());
    }
    run_experiment(opts, &device)?;
    print!("{}", std::fs::read_to_string(opts.out.join("results.md"))?);
    Ok(())
}

/// The data set, generated unless a complete one with the same options is there.
fn data(opts: &ExperimentOptions) -> Result<SynthManifest> {
    let wanted = opts.synth_options();
    let path = wanted.out.join("synth.json");
    if path.is_file() {
        let text = std::fs::read_to_string(&path)?;
        let have: SynthManifest = serde_json::from_str(&text)
            .with_context(|| format!("{}: unreadable", path.display()))?;
        let (a, b) = (&have.options, &wanted);
        if (
            a.sequences,
            a.frames,
            a.width,
            a.height,
            a.seed,
            a.speed_scale,
        ) != (
            b.sequences,
            b.frames,
            b.width,
            b.height,
            b.seed,
            b.speed_scale,
        ) {
            bail!(
                "{}: data generated with other options; remove {} or choose another --out",
                path.display(),
                wanted.out.display()
            );
        }
        return Ok(have);
    }
    eprintln!("generating the data set in {}", wanted.out.display());
    run_synth(&SynthOptions {
        overwrite: true,
        ..wanted
    })
}

/// Records the recipe of a new folder; refuses another recipe in a folder started with one.
fn keep_recipe(opts: &ExperimentOptions) -> Result<()> {
    let path = opts.out.join("recipe.json");
    let wanted = opts.recipe();
    if path.is_file() {
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: unreadable", path.display()))?;
        let have: Recipe = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a recipe", path.display()))?;
        if have != wanted {
            bail!(
                "{}: this folder's runs are trained with {have}, not {wanted}; choose another --out",
                path.display()
            );
        }
        return Ok(());
    }
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("{}: cannot create", opts.out.display()))?;
    atomic_write(&path, serde_json::to_string_pretty(&wanted)?.as_bytes())?;
    Ok(())
}

/// What training and evaluation need: the data set, its test split and ground truth.
pub struct Prepared {
    manifest: SynthManifest,
    lines_file: PathBuf,
    gt: PathBuf,
    reference: ReferenceLines,
}

/// Generates what is missing of the data, the ground truth and the untrained models.
pub fn prepare(opts: &ExperimentOptions, device: &Device) -> Result<Prepared> {
    keep_recipe(opts)?;
    let manifest = data(opts)?;
    let splits = opts.splits_dir();
    let lines_file = splits.join("synth/test_files.txt");
    let gt = splits.join("synth/gt_depths.npz");
    if !gt.is_file() {
        export_gt(
            &opts.data_dir(),
            EvalSplit::EigenBenchmark,
            &lines_file,
            &gt,
            &mut Bar::default(),
        )?;
    }
    for &seed in &opts.seeds {
        let dir = untrained_dir(opts, seed);
        if !dir.join("encoder.safetensors").is_file() {
            let options = opts.train_options(Variant::Manydepth, seed, opts.steps);
            let (models, bins) = initial_models(&options, &device.clone().autodiff())?;
            // The baseline that training is compared with, as a model folder.
            let model = models.to_model(options.model_config(bins));
            save_folder_atomically(&dir, |tmp| Ok(model.save(tmp)?))?;
        }
    }
    let reference = reference::measure(
        &opts.data_dir(),
        &splits.join("synth"),
        &gt,
        opts.frame_stride,
        opts.width,
        opts.height,
    )?;
    Ok(Prepared {
        manifest,
        lines_file,
        gt,
        reference,
    })
}

/// The networks a seed's training starts from (the same for every variant).
fn untrained_dir(opts: &ExperimentOptions, seed: u64) -> PathBuf {
    opts.out
        .join(format!("runs/untrained_seed{seed}/weights_0"))
}

/// Seconds this experiment has spent training a run, over all invocations.
fn timing_file(opts: &ExperimentOptions, variant: Variant, seed: u64) -> PathBuf {
    opts.run_dir(variant, seed).join("experiment_seconds.json")
}

fn seconds_so_far(opts: &ExperimentOptions, variant: Variant, seed: u64) -> f64 {
    std::fs::read_to_string(timing_file(opts, variant, seed))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(0.0)
}

/// The run's newest checkpoint and its state.
fn checkpoint_at(
    opts: &ExperimentOptions,
    variant: Variant,
    seed: u64,
) -> Result<Option<(PathBuf, TrainState)>> {
    let Some((_, dir)) = last_checkpoint(&opts.run_dir(variant, seed).join("models")) else {
        return Ok(None);
    };
    let state = TrainState::read(&dir)?;
    Ok(Some((dir, state)))
}

/// Trains a run on to `step` (resuming), returning its checkpoint there.
fn train_to(
    opts: &ExperimentOptions,
    variant: Variant,
    seed: u64,
    step: usize,
    device: &Device,
) -> Result<PathBuf> {
    if let Some((dir, state)) = checkpoint_at(opts, variant, seed)? {
        if state.step >= step {
            return Ok(dir);
        }
    }
    eprintln!("training {} (seed {seed}) to step {step}", variant.name());
    let before = seconds_so_far(opts, variant, seed);
    let start = Instant::now();
    let summary = run_train(
        &opts.train_options(variant, seed, step),
        std::slice::from_ref(device),
        &mut Bar::default(),
    )?;
    let seconds = before + start.elapsed().as_secs_f64();
    atomic_write(
        &timing_file(opts, variant, seed),
        seconds.to_string().as_bytes(),
    )?;
    summary
        .last_checkpoint
        .context("training wrote no checkpoint")
}

/// Copies a checkpoint's networks (not its resume state) to `best`, replacing what is there.
fn keep_best(checkpoint: &Path, best: &Path) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| manydepth_train::Error::Io { path, source }
    };
    save_folder_atomically(best, |tmp| {
        std::fs::create_dir_all(tmp).map_err(io(tmp))?;
        for entry in std::fs::read_dir(checkpoint).map_err(io(checkpoint))? {
            let path = entry.map_err(io(checkpoint))?.path();
            if path.is_file() {
                let to = tmp.join(path.file_name().unwrap_or_default());
                std::fs::copy(&path, &to).map_err(io(&to))?;
            }
        }
        Ok(())
    })?;
    Ok(())
}

/// The file of one score.
fn score_file(opts: &ExperimentOptions, name: &str, step: usize, scored: Scored) -> PathBuf {
    opts.out
        .join("eval")
        .join(format!("{name}_step{step}_{}.json", scored.name()))
}

/// The scores `scored` of a model at one step, where an earlier invocation wrote them all.
fn cached(
    opts: &ExperimentOptions,
    name: &str,
    step: usize,
    scored: &[Scored],
) -> Option<CurvePoint> {
    let scores = scored
        .iter()
        .map(|&scored| {
            let text = std::fs::read_to_string(score_file(opts, name, step, scored)).ok()?;
            let report = serde_json::from_str(&text).ok()?;
            Some(Score { scored, report })
        })
        .collect::<Option<Vec<_>>>()?;
    Some(CurvePoint {
        step,
        scores,
        automask_share: None,
    })
}

/// The scores `scored` of a model folder at one step, each kept in `eval/` for later
/// invocations. `true_poses`: the gt-pose control's cost volume from the true poses, scaled.
#[allow(clippy::too_many_arguments)]
fn score(
    opts: &ExperimentOptions,
    prepared: &Prepared,
    name: &str,
    model: &Path,
    step: usize,
    scored: &[Scored],
    true_poses: Option<f64>,
    device: &Device,
) -> Result<CurvePoint> {
    let mut scores = vec![];
    for &scored in scored {
        let req = EvalRequest {
            model: model.to_path_buf(),
            data_path: opts.data_dir(),
            split: EvalSplit::EigenBenchmark,
            lines_file: prepared.lines_file.clone(),
            gt: prepared.gt.clone(),
            mode: match scored {
                Scored::Network(mode) => mode,
                Scored::Teacher => Mode::Multi,
            },
            mono_at_start: false,
            eval_teacher: scored == Scored::Teacher,
            scaling: Scaling {
                median: true,
                factor: 1.0,
            },
            save_pred_disps: None,
            save_error_maps: (step == opts.steps && scored == Scored::Network(Mode::Multi))
                .then(|| opts.out.join("error_maps").join(name)),
            error_maps: 6,
            json: Some(score_file(opts, name, step, scored)),
            ttr_steps: 0,
            moving_masks: true,
            frame_stride: opts.frame_stride,
            true_poses,
        };
        let report = run_eval(&req, device, &mut Bar::default())?;
        scores.push(Score { scored, report });
    }
    Ok(CurvePoint {
        step,
        scores,
        automask_share: None,
    })
}

/// Why a scored step is off track, where it is: the variant's headline abs_rel above the
/// untrained networks' by more than `margin`, or the image's top third predicted far nearer
/// than its bottom (the collapse of the unstable recipes: a street's top is far).
pub fn off_track(
    variant: Variant,
    untrained: &CurvePoint,
    point: &CurvePoint,
    margin: f64,
) -> Option<String> {
    let headline = variant.headline();
    let now = point.get(headline)?;
    let before = untrained.get(headline)?.metrics?.abs_rel;
    let after = now.metrics?.abs_rel;
    if after > before + margin {
        return Some(format!(
            "{} abs_rel {after:.3}, more than {margin} above the untrained networks' {before:.3}",
            headline.name()
        ));
    }
    let d = now.diagnostics?;
    (d.disparity_top_third > 1.5 * d.disparity_bottom_third).then(|| {
        format!(
            "the top third predicted nearer than the bottom (mean disparity {:.3} against {:.3})",
            d.disparity_top_third, d.disparity_bottom_third
        )
    })
}

fn off_track_file(opts: &ExperimentOptions, variant: Variant, seed: u64) -> PathBuf {
    opts.run_dir(variant, seed).join("off_track.json")
}

/// The teacher's automask share at the last training step logged up to `step` (the run's
/// `log.jsonl`; none where nothing was logged).
fn automask_share(
    opts: &ExperimentOptions,
    variant: Variant,
    seed: u64,
    step: usize,
) -> Option<f64> {
    let text = std::fs::read_to_string(opts.run_dir(variant, seed).join("log.jsonl")).ok()?;
    text.lines()
        .filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok())
        .filter(|v| v["step"].as_u64().is_some_and(|s| s as usize <= step))
        .filter_map(|v| v["automask_share"].as_f64())
        .last()
}

/// A variant from a seed: trained to each evaluation step in turn and scored there (or read
/// back where scored before), until the last step or until it goes off track. Without
/// `train`, only what is already scored is reported.
fn seed_run(
    opts: &ExperimentOptions,
    prepared: &Prepared,
    variant: Variant,
    seed: u64,
    train: bool,
    device: &Device,
) -> Result<Option<SeedRun>> {
    let untrained = format!("untrained_seed{seed}");
    let mut start = match cached(opts, &untrained, 0, &Scored::ALL) {
        Some(point) => point,
        None => score(
            opts,
            prepared,
            &untrained,
            &untrained_dir(opts, seed),
            0,
            &Scored::ALL,
            None,
            device,
        )?,
    };
    start
        .scores
        .retain(|s| variant.scored().contains(&s.scored));
    let name = ExperimentOptions::run_name(variant, seed);
    let stopped_file = off_track_file(opts, variant, seed);
    let mut stopped: Option<OffTrack> = std::fs::read_to_string(&stopped_file)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok());
    let mut curve = vec![start];
    for step in opts.eval_steps() {
        if stopped.as_ref().is_some_and(|s| step > s.step) {
            break;
        }
        let point = match cached(opts, &name, step, variant.scored()) {
            Some(point) => point,
            None if !train => return Ok(None),
            None => {
                let dir = train_to(opts, variant, seed, step, device)?;
                let state = TrainState::read(&dir)?;
                if state.step != step {
                    bail!(
                        "{}: at step {}, where the experiment scores step {step} (remove the \
                         run to redo it)",
                        dir.display(),
                        state.step
                    );
                }
                let true_poses = (variant == Variant::GtPose).then_some(opts.gt_pose_scale);
                let point = score(
                    opts,
                    prepared,
                    &name,
                    &dir,
                    step,
                    variant.scored(),
                    true_poses,
                    device,
                )?;
                let headline = |p: &CurvePoint| {
                    p.get(variant.headline())
                        .and_then(|r| r.metrics)
                        .map_or(f64::INFINITY, |m| m.abs_rel)
                };
                if curve[1..].iter().all(|p| headline(&point) < headline(p)) {
                    keep_best(&dir, &opts.run_dir(variant, seed).join("best"))?;
                }
                if let (false, Some(reason)) = (
                    opts.keep_off_track,
                    off_track(variant, &curve[0], &point, opts.off_track_margin),
                ) {
                    eprintln!(
                        "{name}: off track at step {step} ({reason}): stopped, not trained further"
                    );
                    let record = OffTrack { step, reason };
                    atomic_write(&stopped_file, serde_json::to_string(&record)?.as_bytes())?;
                    stopped = Some(record);
                }
                point
            }
        };
        let point = CurvePoint {
            automask_share: automask_share(opts, variant, seed, step),
            ..point
        };
        if train {
            eprintln!("{name} step {step}: {}", point.summary(variant));
        }
        curve.push(point);
    }
    let state = checkpoint_at(opts, variant, seed)?.map(|(_, s)| s);
    Ok(Some(SeedRun {
        variant,
        seed,
        steps: curve.last().map_or(0, |p| p.step),
        teacher_frozen_at: state.and_then(|s| s.teacher_frozen_at),
        seconds: seconds_so_far(opts, variant, seed),
        curve,
        off_track: stopped,
    }))
}

/// Runs the whole experiment (or what is left of it).
pub fn run_experiment(opts: &ExperimentOptions, device: &Device) -> Result<ExperimentResults> {
    // Read first: a mismatched recipe is an error before hours of training, not after.
    let published = match &opts.published_logs {
        Some(dir) => published::read_logs(dir, &opts.recipe())?,
        None => vec![],
    };
    let prepared = prepare(opts, device)?;
    // A checkpoint holds the networks twice (for inference and for resuming) and Adam's two
    // moments; each run keeps its newest and a copy of its best networks.
    let networks: u64 = std::fs::read_dir(untrained_dir(opts, opts.seeds[0]))
        .map(|entries| {
            entries
                .filter_map(|e| e.ok()?.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0);
    let trained = opts.variants.len() * opts.seeds.len();
    eprintln!(
        "disk: about {:.1} GB for the {trained} runs' checkpoints ({:.2} GB each)",
        (5 * networks * trained as u64) as f64 / 1e9,
        (5 * networks) as f64 / 1e9
    );
    let mut runs = vec![];
    for variant in Variant::ALL {
        for &seed in &opts.seeds {
            let train = opts.variants.contains(&variant);
            runs.extend(seed_run(opts, &prepared, variant, seed, train, device)?);
        }
    }
    let summary = summarise(&runs);
    let mut data = prepared.manifest;
    data.options.out = "data".into();
    let results = ExperimentResults {
        reference: prepared.reference,
        test_frames: runs
            .first()
            .and_then(|r| r.curve.first())
            .and_then(|p| p.scores.first())
            .map_or(0, |s| s.report.frames),
        data,
        recipe: opts.recipe(),
        seeds: opts.seeds.clone(),
        findings: findings(&runs, opts.steps, opts.freeze_step()),
        runs,
        published,
        summary,
    };
    atomic_write(
        &opts.out.join("results.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )?;
    let plots = plot::learning_curves(&results, &opts.out.join("curves"))?;
    atomic_write(
        &opts.out.join("results.md"),
        markdown(&results, &plots).as_bytes(),
    )?;
    Ok(results)
}
