//! `manydepth-lab`: synthetic data with ground truth, and the experiments on it.

use anyhow::Result;
use clap::{Parser, Subcommand};
use manydepth_lab::{experiment, synth};

/// The research harness of manydepth-rs: synthetic data and learning experiments.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render synthetic driving sequences with ground truth, in the KITTI raw layout.
    Synth(synth::SynthOptions),
    /// The proof on synthetic data: generate, train, evaluate trained vs untrained, every
    /// mode, with its controls; writes results.md and results.json.
    // Boxed: its options are several times the size of synth's.
    Experiment(Box<experiment::ExperimentOptions>),
}

fn main() -> std::process::ExitCode {
    manydepth_cli::main_of(Cli::try_parse, run)
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Synth(opts) => synth::run(&opts),
        Command::Experiment(opts) => experiment::run(&opts),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;
    use manydepth_testkit::cli::{value, value_options};
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(manydepth_testkit::mutation::cases(100)))]

        /// Any value of any option is parsed or refused with a message, never a panic.
        #[test]
        fn any_value_of_any_option_is_parsed_or_refused(pick in any::<prop::sample::Index>(), v in value()) {
            let options = value_options(Cli::command());
            prop_assert!(options.len() > 20, "{} options found", options.len());
            let (args, option) = &options[pick.index(options.len())];
            let mut argv = vec!["manydepth-lab".to_string()];
            argv.extend(args.iter().cloned());
            argv.push(format!("{option}={v}"));
            let _ = Cli::try_parse_from(&argv);
        }
    }
}
