//! `manydepth-lab experiment`: the proof that training learns depth, on `synth` data with ground
//! truth. Generates the data, trains ManyDepth (and the ablation without motion masking) from
//! several seeds, evaluates every `--eval-every` steps in every mode, and writes `results.md`,
//! `results.json` and a plot of the learning curves (beside the published code's, given its
//! logs). Every stage is skipped when its output exists, so an interrupted run picks up where it
//! stopped (training resumes from its last checkpoint, mid-epoch included).

mod markdown;
mod options;
mod plot;
mod published;
mod reference;
mod report;
mod runs;

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use manydepth::{Device, Mode};
use manydepth_io::output::atomic_write;
use manydepth_train::eval::{export_gt, EvalReport, EvalSplit};
use manydepth_train::trainer::checkpoint::save_folder_atomically;
use manydepth_train::trainer::initial_models;

use crate::synth::{run_synth, SynthManifest, SynthOptions};
use manydepth_cli::progress::Bar;
use markdown::markdown;
pub use options::{ExperimentOptions, Recipe};
use published::PublishedRun;
use reference::ReferenceLines;
use report::{findings, summarise, Finding, Summary};
use runs::{untrained_dir, Runner};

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
    /// A control: the pose network alone, trained photometrically through the true depth
    /// (depths scaled by --gt-pose-scale) in place of a network's. Its translation's
    /// correlation with the truth tells whether the pose network can learn this motion when
    /// the depth is right (the depth networks stay untrained).
    GtDepth,
}

impl Variant {
    /// Every variant, in report order.
    pub const ALL: [Variant; 5] = [
        Variant::Manydepth,
        Variant::NoMotionMasking,
        Variant::GtPose,
        Variant::Supervised,
        Variant::GtDepth,
    ];

    /// The name in file names and tables.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Manydepth => "manydepth",
            Variant::NoMotionMasking => "no_motion_masking",
            Variant::GtPose => "gt_pose",
            Variant::Supervised => "supervised",
            Variant::GtDepth => "gt_depth",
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
            Scored::Network(mode) => mode.into(),
            Scored::Teacher => "teacher",
        }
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

/// `manydepth-lab experiment`.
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
            a.moving_cars,
            a.stops,
        ) != (
            b.sequences,
            b.frames,
            b.width,
            b.height,
            b.seed,
            b.speed_scale,
            b.moving_cars,
            b.stops,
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
            let model = models.to_model(
                options.model_config(bins),
                options.step.pose_translation_scale,
            )?;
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
    let runner = Runner {
        opts,
        prepared: &prepared,
        device,
    };
    let mut runs = vec![];
    for variant in Variant::ALL {
        for &seed in &opts.seeds {
            let train = opts.variants.contains(&variant);
            runs.extend(runner.seed_run(variant, seed, train)?);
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
