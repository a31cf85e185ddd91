//! `manydepth`: depth from images and video, training, evaluation, export and benchmarks.

mod bench;
mod evaluate;
mod export;
mod infer;
mod npy;
mod pointcloud;
mod refine;
mod train;
mod video;
mod weights;

use manydepth_cli::{guard, memory, progress, values, DeviceArgs};

use anyhow::Result;
use clap::{Parser, Subcommand};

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
    Infer(infer::InferArgs),
    /// Predict depth for every frame of a sequence: a folder of frames, a glob or a video file.
    Video(video::VideoArgs),
    /// Write the ground truth of a benchmark split as one compressed file, for `eval`.
    ExportGt(evaluate::ExportGtArgs),
    /// Evaluate a model on a benchmark split and print the standard metrics.
    Eval(evaluate::EvalArgs),
    /// Write a model's network as an ONNX graph (cost volume included) for onnxruntime,
    /// TensorRT, OpenVINO or CoreML.
    ExportOnnx(export::ExportOnnxArgs),
    /// Train ManyDepth from monocular video (every option of the published trainer).
    Train(train::TrainArgs),
    /// Print timings.
    Bench(bench::BenchArgs),
    /// The authors' pretrained models by name: list them, fetch them, show where they are.
    Weights(weights::WeightsArgs),
}

fn main() -> std::process::ExitCode {
    manydepth_cli::main_of(Cli::try_parse, run)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Infer(args) => infer::run(&args),
        Command::Video(args) => video::run(&args),
        Command::ExportGt(args) => evaluate::export(&args),
        Command::Eval(args) => evaluate::run(&args),
        Command::ExportOnnx(args) => export::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Weights(args) => weights::run(&args),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;
    use manydepth_testkit::cli::{value, value_options};
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(manydepth_testkit::mutation::cases(300)))]

        /// Any value of any option is parsed or refused with a message, never a panic; training
        /// options built from an accepted one are validated without a panic either.
        #[test]
        fn any_value_of_any_option_is_parsed_or_refused(pick in any::<prop::sample::Index>(), v in value()) {
            let options = value_options(Cli::command());
            prop_assert!(options.len() > 50, "{} options found", options.len());
            let (args, option) = &options[pick.index(options.len())];
            let mut argv = vec!["manydepth".to_string()];
            argv.extend(args.iter().cloned());
            argv.push(format!("{option}={v}"));
            if let Ok(cli) = Cli::try_parse_from(&argv) {
                if let Command::Train(train) = cli.command {
                    let _ = train.flags.options();
                }
            }
        }
    }
}
