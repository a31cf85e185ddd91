use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use manydepth::eval::metrics::Scaling;
use manydepth::eval::{export_gt, run_eval, split_file, EvalRequest, EvalSplit};
use manydepth::infer::{run_infer, InferRequest, Mode};
use manydepth::train::options::TrainOptions;
use manydepth::train::trainer::run_train;
use manydepth::video::{run_video, VideoRequest};

/// ManyDepth: self-supervised multi-frame monocular depth estimation.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Predict depth for one frame, using the frame before it when given.
    Infer(InferRequest),
    /// Predict depth for every frame of a sequence: a folder of frames, a glob or a video file.
    Video(VideoRequest),
    /// Write the ground truth of a KITTI split as one compressed file, for `eval`.
    ExportGt {
        #[command(flatten)]
        data: SplitArgs,
        /// Output (default `<splits-dir>/<split>/gt_depths.npz`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Evaluate a model on a KITTI benchmark split and print the standard metrics.
    Eval {
        #[arg(long)]
        model: PathBuf,
        #[command(flatten)]
        data: SplitArgs,
        /// Ground truth written by `export-gt` (default `<splits-dir>/<split>/gt_depths.npz`).
        #[arg(long)]
        gt: Option<PathBuf>,
        #[arg(long, value_enum, default_value_t = Mode::Multi)]
        mode: Mode,
        /// Predict frames that start a sequence in mono mode (the published code matches them
        /// against a black image).
        #[arg(long)]
        mono_at_start: bool,
        /// Evaluate the single-frame teacher (mono_encoder/mono_depth).
        #[arg(long)]
        eval_teacher: bool,
        /// A stereo-trained model: no median scaling, depth x 5.4.
        #[arg(long)]
        eval_stereo: bool,
        #[arg(long)]
        disable_median_scaling: bool,
        #[arg(long, default_value_t = 1.0)]
        pred_depth_scale_factor: f64,
        /// Write the predicted disparities (network resolution) to this .npz.
        #[arg(long)]
        save_pred_disps: Option<PathBuf>,
        /// Write abs-rel error maps (blue 0 to red 0.2) into this folder.
        #[arg(long)]
        save_error_maps: Option<PathBuf>,
        /// How many frames get an error map.
        #[arg(long, default_value_t = 20)]
        error_maps: usize,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Test-time refinement: self-supervised steps on each frame and its neighbours before
        /// predicting it (the paper's +TTR uses 50); weights are restored per sequence.
        #[arg(long, default_value_t = 0)]
        ttr_steps: usize,
        /// Also report moving-object and static pixels apart (masks written by `synth`).
        #[arg(long)]
        moving_masks: bool,
    },
    /// Train ManyDepth from monocular video (every option of the published trainer).
    Train {
        #[command(flatten)]
        options: Box<TrainOptions>,
    },
    /// Render synthetic driving sequences with ground truth, in the KITTI raw layout.
    Synth(manydepth::synth::SynthOptions),
    /// The proof on synthetic data: generate, train, evaluate trained vs untrained, every
    /// mode, with and without motion masking; writes results.md and results.json.
    Experiment(manydepth::experiment::ExperimentOptions),
    /// Print timings.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
}

/// A benchmark split's data and split file.
#[derive(clap::Args)]
struct SplitArgs {
    /// The data set's folder (KITTI raw, KITTI odometry or Cityscapes).
    #[arg(long)]
    data_path: PathBuf,
    #[arg(long, value_enum, default_value_t = EvalSplit::Eigen)]
    split: EvalSplit,
    /// The split files' folder (the published `splits/`).
    #[arg(long, default_value = "splits")]
    splits_dir: PathBuf,
    /// A split file to use instead of the split's file under `--splits-dir`.
    #[arg(long)]
    split_file: Option<PathBuf>,
}

impl SplitArgs {
    fn lines_file(&self) -> PathBuf {
        split_file(&self.splits_dir, self.split, self.split_file.as_deref())
    }
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Multi-frame inference at 640x192 and 1024x320, split into its parts.
    Infer {
        /// Timed repetitions per size (after one warm-up).
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Sizes as WIDTHxHEIGHT.
        #[arg(long, value_delimiter = ',', default_value = "640x192,1024x320")]
        sizes: Vec<String>,
    },
    /// Seconds per training step (forward and backward), random weights.
    Train {
        /// Timed steps per configuration (after one warm-up).
        #[arg(long, default_value_t = 2)]
        runs: usize,
        /// Configurations as BATCHxWIDTHxHEIGHT.
        #[arg(long, value_delimiter = ',', default_value = "4x320x96,12x640x192")]
        configs: Vec<String>,
    },
    /// Frames per second of `DepthStream` against pairwise prediction.
    Stream {
        /// Frames timed per size.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        #[arg(long, value_delimiter = ',', default_value = "640x192,1024x320")]
        sizes: Vec<String>,
    },
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| anyhow::anyhow!("size '{s}' is not WIDTHxHEIGHT"))?;
    let (w, h): (usize, usize) = (w.parse()?, h.parse()?);
    if w % 32 != 0 || h % 32 != 0 {
        anyhow::bail!("size '{s}': width and height must be multiples of 32");
    }
    Ok((w, h))
}

/// Runs a benchmark at each WIDTHxHEIGHT and prints its report.
fn per_size(sizes: &[String], bench: impl Fn(usize, usize) -> String) -> Result<()> {
    println!("threads: {}", rayon::current_num_threads());
    for size in sizes {
        let (w, h) = parse_size(size)?;
        println!("{}", bench(w, h));
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    let device = manydepth::default_device();
    match cli.command {
        Command::Infer(req) => {
            for file in run_infer(&req, &device)? {
                println!("wrote {}", file.display());
            }
        }
        Command::Video(req) => {
            let summary = run_video(&req, &device)?;
            println!(
                "{} frames in {:.1} s ({:.2} frames/s); {} files in {}",
                summary.frames,
                summary.seconds,
                summary.frames as f64 / summary.seconds.max(1e-9),
                summary.files.len(),
                req.out.display()
            );
        }
        Command::Bench {
            what: BenchWhat::Infer { runs, sizes },
        } => per_size(&sizes, |w, h| {
            manydepth::bench::bench_infer(w, h, runs.max(1), &device).to_string()
        })?,
        Command::Train { options } => {
            let summary = run_train(&options)?;
            println!(
                "{} steps, last loss {:.5}; checkpoint: {}",
                summary.steps,
                summary.final_loss,
                summary
                    .last_checkpoint
                    .map_or("none".into(), |p| p.display().to_string())
            );
        }
        Command::Synth(opts) => {
            let start = std::time::Instant::now();
            let manifest = manydepth::synth::run_synth(&opts)?;
            let frames: usize = manifest.sequences.iter().map(|s| s.frames).sum();
            println!(
                "wrote {frames} frames in {} sequences to {} in {:.1} s (splits: {})",
                manifest.sequences.len(),
                opts.out.display(),
                start.elapsed().as_secs_f64(),
                opts.out.join("splits/synth").display()
            );
        }
        Command::Experiment(opts) if opts.prepare_only => {
            manydepth::experiment::prepare(&opts)?;
            println!("prepared {}", opts.out.display());
        }
        Command::Experiment(opts) => {
            manydepth::experiment::run_experiment(&opts, &device)?;
            print!("{}", std::fs::read_to_string(opts.out.join("results.md"))?);
        }
        Command::ExportGt { data, out } => {
            let lines = data.lines_file();
            let out = out.unwrap_or_else(|| lines.with_file_name("gt_depths.npz"));
            let n = export_gt(&data.data_path, data.split, &lines, &out)?;
            println!("wrote {n} ground-truth maps to {}", out.display());
        }
        Command::Eval {
            model,
            data,
            gt,
            mode,
            mono_at_start,
            eval_teacher,
            eval_stereo,
            disable_median_scaling,
            pred_depth_scale_factor,
            save_pred_disps,
            save_error_maps,
            error_maps,
            json,
            ttr_steps,
            moving_masks,
        } => {
            let lines_file = data.lines_file();
            let gt = gt.unwrap_or_else(|| lines_file.with_file_name("gt_depths.npz"));
            let scaling = Scaling {
                median: !(eval_stereo || disable_median_scaling),
                factor: if eval_stereo {
                    5.4
                } else {
                    pred_depth_scale_factor
                },
            };
            let req = EvalRequest {
                model,
                data_path: data.data_path,
                split: data.split,
                lines_file,
                gt,
                mode,
                mono_at_start,
                eval_teacher,
                scaling,
                save_pred_disps,
                save_error_maps,
                error_maps,
                json,
                ttr_steps,
                moving_masks,
            };
            println!("{}", run_eval(&req, &device)?);
        }
        Command::Bench {
            what: BenchWhat::Train { runs, configs },
        } => {
            println!("threads: {}", rayon::current_num_threads());
            for config in configs {
                let (batch, size) = config
                    .split_once('x')
                    .ok_or_else(|| anyhow::anyhow!("'{config}' is not BATCHxWIDTHxHEIGHT"))?;
                let (w, h) = parse_size(size)?;
                let batch: usize = batch.parse()?;
                println!(
                    "{}",
                    manydepth::bench::bench_train(w, h, batch, runs.max(1))
                );
            }
        }
        Command::Bench {
            what: BenchWhat::Stream { frames, sizes },
        } => per_size(&sizes, |w, h| {
            manydepth::bench::bench_stream(w, h, frames.max(1), &device).to_string()
        })?,
    }
    Ok(())
}
