//! `manydepth experiment`: the proof that training learns depth, on `synth` data with ground
//! truth. Generates the data, trains ManyDepth (and the ablation without motion masking),
//! evaluates the trained and untrained models in every mode, and writes `results.md` and
//! `results.json`. Every stage is skipped when its output exists, so an interrupted run picks
//! up where it stopped (training resumes from its last checkpoint).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use manydepth::io::atomic_write;
use manydepth::{Device, Mode};
use manydepth_train::eval::metrics::{DepthMetrics, Scaling};
use manydepth_train::eval::{export_gt, run_eval, EvalReport, EvalRequest, EvalSplit};
use manydepth_train::trainer::checkpoint::{last_checkpoint, save_untrained, TrainState};
use manydepth_train::trainer::options::{Dataset, Split};
use manydepth_train::trainer::{initial_models, model_config};
use manydepth_train::{run_train, TrainOptions};

use crate::progress::Bar;
use crate::synth::{run_synth, SynthManifest, SynthOptions};
use crate::DeviceArgs;

/// The trained models of the experiment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// ManyDepth as published.
    Manydepth,
    /// The same, trained with --disable-motion-masking (no consistency mask).
    NoMotionMasking,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Manydepth => "manydepth",
            Variant::NoMotionMasking => "no_motion_masking",
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentOptions {
    /// Folder for the data, the runs and the results.
    #[arg(long, default_value = "synth_experiment")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 12)]
    pub sequences: usize,
    #[arg(long, default_value_t = 150)]
    pub frames: usize,
    /// Rendered frame size (the ground truth's).
    #[arg(long, default_value_t = 384)]
    pub render_width: usize,
    #[arg(long, default_value_t = 128)]
    pub render_height: usize,
    /// Network input size.
    #[arg(long, default_value_t = 192)]
    pub width: usize,
    #[arg(long, default_value_t = 64)]
    pub height: usize,
    #[arg(long, default_value_t = 4)]
    pub batch_size: usize,
    /// Training steps per model.
    #[arg(long, default_value_t = 600)]
    pub steps: usize,
    #[arg(long, default_value_t = 1e-4)]
    pub learning_rate: f64,
    /// Step at which the teacher and pose network freeze (default: 3/4 of --steps, as the
    /// published 15 of 20 epochs).
    #[arg(long)]
    pub freeze_teacher_step: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Which models to train in this invocation (the others are evaluated if already trained).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [Variant::Manydepth, Variant::NoMotionMasking])]
    pub variants: Vec<Variant>,
    /// Stop after the data, its ground truth and the untrained model (to train the variants
    /// in separate processes afterwards).
    #[arg(long)]
    pub prepare_only: bool,
    #[command(flatten)]
    pub device: DeviceArgs,
}

/// What a row of the results scores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scored {
    /// The multi-frame network in a mode.
    Network(Mode),
    /// The single-frame teacher.
    Teacher,
}

impl Scored {
    const ALL: [Scored; 4] = [
        Scored::Network(Mode::Multi),
        Scored::Network(Mode::Mono),
        Scored::Network(Mode::Static),
        Scored::Teacher,
    ];

    fn name(self) -> &'static str {
        match self {
            Scored::Network(mode) => mode.name(),
            Scored::Teacher => "teacher",
        }
    }
}

/// One evaluation row.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub model: String,
    pub mode: String,
    pub report: EvalReport,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainingRecord {
    pub variant: Variant,
    pub steps: usize,
    /// When the teacher and pose network froze (from the checkpoint: a run resumed with a
    /// larger --steps keeps the freeze of its first budget).
    pub teacher_frozen_at: Option<usize>,
    /// Wall-clock seconds of training recorded by this experiment (0 when unknown).
    pub seconds: f64,
    pub checkpoint: PathBuf,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ExperimentResults {
    /// The experiment's folder; paths below are inside it.
    pub out: PathBuf,
    pub data: SynthManifest,
    pub test_frames: usize,
    pub network_size: [usize; 2],
    pub batch_size: usize,
    pub learning_rate: f64,
    pub training: Vec<TrainingRecord>,
    pub rows: Vec<Row>,
    pub findings: Vec<String>,
}

impl ExperimentOptions {
    fn data_dir(&self) -> PathBuf {
        self.out.join("data")
    }

    fn splits_dir(&self) -> PathBuf {
        self.data_dir().join("splits")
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
            val_sequences: 1,
            test_sequences: 2,
            test_stride: 5,
            supersample: 2,
            max_gt_depth: 80.0,
            overwrite: false,
        }
    }

    fn train_options(&self, variant: Variant) -> TrainOptions {
        let run_models = self.out.join("runs").join(variant.name()).join("models");
        TrainOptions {
            data_path: Some(self.data_dir()),
            log_dir: self.out.join("runs"),
            model_name: variant.name().into(),
            split: Split::Synth,
            dataset: Dataset::Kitti,
            height: self.height,
            width: self.width,
            batch_size: self.batch_size,
            learning_rate: self.learning_rate,
            num_epochs: usize::MAX / 2,
            freeze_teacher_step: Some(self.freeze_teacher_step.unwrap_or(self.steps * 3 / 4)),
            seed: Some(self.seed),
            disable_motion_masking: variant == Variant::NoMotionMasking,
            log_frequency: 25,
            resume: last_checkpoint(&run_models).is_some(),
            splits_dir: self.splits_dir(),
            max_steps: Some(self.steps),
            ..TrainOptions::default()
        }
    }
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
        if (a.sequences, a.frames, a.width, a.height, a.seed)
            != (b.sequences, b.frames, b.width, b.height, b.seed)
        {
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

fn run_dir(opts: &ExperimentOptions, variant: Variant) -> PathBuf {
    opts.out.join("runs").join(variant.name())
}

/// Seconds this experiment has spent training a variant, over all invocations.
fn timing_file(opts: &ExperimentOptions, variant: Variant) -> PathBuf {
    run_dir(opts, variant).join("experiment_seconds.json")
}

/// A variant already trained to the step budget (by this or another invocation).
fn finished(opts: &ExperimentOptions, variant: Variant) -> Result<Option<TrainingRecord>> {
    let Some((_, dir)) = last_checkpoint(&run_dir(opts, variant).join("models")) else {
        return Ok(None);
    };
    let state = TrainState::read(&dir)?;
    if state.step < opts.steps {
        return Ok(None);
    }
    let seconds = std::fs::read_to_string(timing_file(opts, variant))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(0.0);
    Ok(Some(TrainingRecord {
        variant,
        steps: state.step,
        teacher_frozen_at: state.teacher_frozen_at,
        seconds,
        checkpoint: dir,
    }))
}

/// Trains one variant to the step budget (resuming), returning its final checkpoint.
fn train(opts: &ExperimentOptions, variant: Variant, device: &Device) -> Result<TrainingRecord> {
    if let Some(done) = finished(opts, variant)? {
        return Ok(done);
    }
    eprintln!("training {} for {} steps", variant.name(), opts.steps);
    let timing = timing_file(opts, variant);
    let before: f64 = std::fs::read_to_string(&timing)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(0.0);
    let start = Instant::now();
    let summary = run_train(
        &opts.train_options(variant),
        std::slice::from_ref(device),
        &mut Bar::default(),
    )?;
    let seconds = before + start.elapsed().as_secs_f64();
    atomic_write(&timing, seconds.to_string().as_bytes())?;
    let checkpoint = summary
        .last_checkpoint
        .context("training wrote no checkpoint")?;
    Ok(TrainingRecord {
        variant,
        steps: summary.steps,
        teacher_frozen_at: TrainState::read(&checkpoint)?.teacher_frozen_at,
        seconds,
        checkpoint,
    })
}

/// Plain-language comparisons: which way each of the paper's claims went here.
fn findings(rows: &[Row]) -> Vec<String> {
    let find = |model: &str, mode: &str| rows.iter().find(|r| r.model == model && r.mode == mode);
    let abs_rel = |r: &Row| r.report.metrics.map(|m| m.abs_rel);
    let mut out = vec![];
    let mut compare =
        |what: &str, a: Option<&Row>, b: Option<&Row>, pick: &dyn Fn(&Row) -> Option<f64>| {
            if let (Some(a), Some(b)) = (a, b) {
                if let (Some(x), Some(y)) = (pick(a), pick(b)) {
                    let verdict = if x < y { "yes" } else { "no" };
                    out.push(format!(
                        "{what}: {verdict} ({} {} {x:.4} vs {} {} {y:.4})",
                        a.model, a.mode, b.model, b.mode
                    ));
                }
            }
        };
    compare(
        "Training helps (abs_rel, trained vs untrained, multi-frame)",
        find("manydepth", "multi"),
        find("untrained", "multi"),
        &abs_rel,
    );
    compare(
        "Multi-frame beats its single-frame teacher (abs_rel)",
        find("manydepth", "multi"),
        find("manydepth", "teacher"),
        &abs_rel,
    );
    compare(
        "Multi-frame beats its own mono mode, zero cost volume (abs_rel)",
        find("manydepth", "multi"),
        find("manydepth", "mono"),
        &abs_rel,
    );
    compare(
        "Multi-frame beats static mode, (I_t, I_t) (abs_rel)",
        find("manydepth", "multi"),
        find("manydepth", "static"),
        &abs_rel,
    );
    compare(
        "Motion masking lowers the error on moving objects (moving-pixel abs_rel, multi)",
        find("manydepth", "multi"),
        find("no_motion_masking", "multi"),
        &|r: &Row| r.report.moving.map(|m| m.metrics.abs_rel),
    );
    compare(
        "Motion masking lowers the error overall (abs_rel, multi)",
        find("manydepth", "multi"),
        find("no_motion_masking", "multi"),
        &abs_rel,
    );
    for model in ["manydepth", "no_motion_masking"] {
        if let Some(r) = find(model, "multi") {
            if let (Some(m), Some(s)) = (r.report.moving, r.report.static_pixels) {
                out.push(format!(
                    "{model} multi: moving-object pixels abs_rel {:.3} vs static pixels {:.3} ({} / {} frames)",
                    m.metrics.abs_rel, s.metrics.abs_rel, m.frames, s.frames
                ));
            }
        }
    }
    out
}

fn cell(m: Option<DepthMetrics>, f: fn(&DepthMetrics) -> f64) -> String {
    m.map_or("-".into(), |m| format!("{:.3}", f(&m)))
}

fn markdown(results: &ExperimentResults) -> String {
    let d = &results.data.options;
    let mut s = format!(
        "# ManyDepth on synthetic driving sequences\n\n\
         Data: `manydepth synth`, {} sequences of {} frames rendered at {}x{} (seed {}), {} \
         test frames from {} held-out sequences; eigen_benchmark protocol (every pixel with \
         ground truth, depth capped to [0.001, 80] m, per-image median scaling).\n\
         Networks at {}x{}, batch {}, ResNet-18 from scratch, Adam {:e}.\n\n",
        d.sequences,
        d.frames,
        d.width,
        d.height,
        d.seed,
        results.test_frames,
        d.test_sequences,
        results.network_size[0],
        results.network_size[1],
        results.batch_size,
        results.learning_rate,
    );
    for t in &results.training {
        let frozen = t.teacher_frozen_at.map_or("never frozen".into(), |s| {
            format!("teacher and pose frozen at step {s}")
        });
        s.push_str(&format!(
            "- `{}`: {} steps, {frozen} ({:.0} min of training here), checkpoint `{}`\n",
            t.variant.name(),
            t.steps,
            t.seconds / 60.0,
            t.checkpoint
                .strip_prefix(&results.out)
                .unwrap_or(&t.checkpoint)
                .display()
        ));
    }
    s.push_str(
        "\n| model | mode | abs_rel | sq_rel | rmse | rmse_log | a1 | a2 | a3 | moving abs_rel | moving a1 | static abs_rel | static a1 |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in &results.rows {
        let m = r.report.metrics;
        let mv = r.report.moving.map(|x| x.metrics);
        let st = r.report.static_pixels.map(|x| x.metrics);
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.model,
            r.mode,
            cell(m, |m| m.abs_rel),
            cell(m, |m| m.sq_rel),
            cell(m, |m| m.rmse),
            cell(m, |m| m.rmse_log),
            cell(m, |m| m.a1),
            cell(m, |m| m.a2),
            cell(m, |m| m.a3),
            cell(mv, |m| m.abs_rel),
            cell(mv, |m| m.a1),
            cell(st, |m| m.abs_rel),
            cell(st, |m| m.a1),
        ));
    }
    s.push_str(
        "\nModes: multi = current and previous frame; mono = the multi-frame network with its \
         cost volume zeroed (start of a sequence); static = the current frame as every input \
         (a camera standing still); teacher = the single-frame network trained alongside.\n\n\
         ## Findings\n\n",
    );
    for f in &results.findings {
        s.push_str(&format!("- {f}\n"));
    }
    s
}

/// What training and evaluation need: the data set, its test split and ground truth, and the
/// untrained model.
pub struct Prepared {
    pub manifest: SynthManifest,
    pub lines_file: PathBuf,
    pub gt: PathBuf,
    pub untrained: PathBuf,
}

/// Generates what is missing of the data, the ground truth and the untrained model.
pub fn prepare(opts: &ExperimentOptions, device: &Device) -> Result<Prepared> {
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
    let untrained = opts.out.join("runs/untrained/weights_0");
    if !untrained.join("encoder.safetensors").is_file() {
        let options = opts.train_options(Variant::Manydepth);
        let (models, bins) = initial_models(&options, &device.clone().autodiff())?;
        save_untrained(&models, model_config(&options, bins)?, &untrained)?;
    }
    Ok(Prepared {
        manifest,
        lines_file,
        gt,
        untrained,
    })
}

/// `manydepth experiment`.
pub fn run(opts: &ExperimentOptions) -> Result<()> {
    opts.validate()?;
    let device = opts.device.open()?;
    if opts.prepare_only {
        prepare(opts, &device)?;
        println!("prepared {}", opts.out.display());
        return Ok(());
    }
    run_experiment(opts, &device)?;
    print!("{}", std::fs::read_to_string(opts.out.join("results.md"))?);
    Ok(())
}

impl ExperimentOptions {
    /// The numbers in range and the data and training options valid, before anything runs.
    fn validate(&self) -> Result<()> {
        if self.steps == 0 {
            bail!("--steps must be at least 1");
        }
        self.synth_options().validate()?;
        self.train_options(Variant::Manydepth).validate()?;
        Ok(())
    }
}

/// Runs the whole experiment (or what is left of it).
pub fn run_experiment(opts: &ExperimentOptions, device: &Device) -> Result<ExperimentResults> {
    let Prepared {
        manifest,
        lines_file,
        gt,
        untrained,
    } = prepare(opts, device)?;
    let mut training = vec![];
    for &v in &opts.variants {
        training.push(train(opts, v, device)?);
    }
    // Models trained by another invocation are evaluated too.
    for v in [Variant::Manydepth, Variant::NoMotionMasking] {
        if !opts.variants.contains(&v) {
            training.extend(finished(opts, v)?);
        }
    }
    training.sort_by_key(|t| t.variant as u8);
    let multi = Scored::Network(Mode::Multi);
    let mut evals: Vec<(String, PathBuf, Scored)> = vec![("untrained".into(), untrained, multi)];
    for t in &training {
        for scored in Scored::ALL {
            evals.push((t.variant.name().into(), t.checkpoint.clone(), scored));
        }
    }
    let mut rows = vec![];
    for (model, dir, scored) in evals {
        let mode = scored.name();
        eprintln!("evaluating {model} ({mode})");
        let req = EvalRequest {
            model: dir,
            data_path: opts.data_dir(),
            split: EvalSplit::EigenBenchmark,
            lines_file: lines_file.clone(),
            gt: gt.clone(),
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
            save_error_maps: (scored == multi).then(|| opts.out.join("error_maps").join(&model)),
            error_maps: 6,
            json: Some(opts.out.join("eval").join(format!("{model}_{mode}.json"))),
            ttr_steps: 0,
            moving_masks: true,
        };
        rows.push(Row {
            model,
            mode: mode.into(),
            report: run_eval(&req, device, &mut Bar::default())?,
        });
    }
    let results = ExperimentResults {
        out: opts.out.clone(),
        test_frames: rows.first().map_or(0, |r| r.report.frames),
        data: manifest,
        network_size: [opts.width, opts.height],
        batch_size: opts.batch_size,
        learning_rate: opts.learning_rate,
        findings: findings(&rows),
        training,
        rows,
    };
    atomic_write(
        &opts.out.join("results.json"),
        serde_json::to_string_pretty(&results)?.as_bytes(),
    )?;
    atomic_write(&opts.out.join("results.md"), markdown(&results).as_bytes())?;
    Ok(results)
}
