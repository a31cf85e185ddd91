use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use manydepth::infer::{run_infer, InferRequest, Mode};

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
    Infer {
        /// Model folder (the official .pth files, or one written by `manydepth train`).
        #[arg(long)]
        model: PathBuf,
        /// The frame to predict depth for.
        #[arg(long)]
        target: PathBuf,
        /// The previous frame (without it, mono mode).
        #[arg(long)]
        source: Option<PathBuf>,
        /// Normalised intrinsics: a 3x3 JSON array, as the published demo's.
        #[arg(long)]
        intrinsics: PathBuf,
        #[arg(long, value_enum, default_value_t = Mode::Multi)]
        mode: Mode,
        /// Output folder.
        #[arg(long, default_value = ".")]
        out: PathBuf,
    },
    /// Print timings.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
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
        Command::Infer {
            model,
            target,
            source,
            intrinsics,
            mode,
            out,
        } => {
            let req = InferRequest {
                model,
                target,
                source,
                intrinsics,
                mode,
                out,
            };
            for file in run_infer(&req, &device)? {
                println!("wrote {}", file.display());
            }
        }
        Command::Bench {
            what: BenchWhat::Infer { runs, sizes },
        } => {
            println!("threads: {}", rayon::current_num_threads());
            for size in sizes {
                let (w, h) = parse_size(&size)?;
                println!(
                    "{}",
                    manydepth::bench::bench_infer(w, h, runs.max(1), &device)
                );
            }
        }
    }
    Ok(())
}
