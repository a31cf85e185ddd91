//! `manydepth train`.

use anyhow::Result;
use manydepth::DeviceSpec;
use manydepth_train::{run_train, TrainOptions};

use crate::progress::Bar;

/// The trainer's options and where it runs.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    #[command(flatten)]
    pub options: Box<TrainOptions>,
    /// Devices to split each batch over, e.g. `cuda:0,cuda:1` (gradients are summed on the
    /// first, which keeps the networks and the optimiser).
    #[arg(
        long,
        visible_alias = "device",
        env = "MANYDEPTH_DEVICE",
        value_delimiter = ',',
        default_value = "cpu"
    )]
    pub devices: Vec<DeviceSpec>,
}

/// Trains and prints where the run ended.
pub fn run(args: &TrainArgs) -> Result<()> {
    args.options.validate()?;
    let devices = args
        .devices
        .iter()
        .map(|d| d.open())
        .collect::<Result<Vec<_>, _>>()?;
    let summary = run_train(&args.options, &devices, &mut Bar::default())?;
    println!(
        "{} steps, last loss {}; checkpoint: {}",
        summary.steps,
        summary
            .final_loss
            .map_or("none (no step taken)".into(), |l| format!("{l:.5}")),
        summary
            .last_checkpoint
            .map_or("none".into(), |p| p.display().to_string())
    );
    Ok(())
}
