//! `manydepth export-onnx`: a model folder's network as an ONNX graph.

use std::path::PathBuf;

use anyhow::{bail, Result};
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::onnx::{OnnxExport, OnnxNetwork, OPSETS};
use manydepth::DeviceSpec;
use manydepth_io::output::{self, atomic_write, Output};

/// What `manydepth export-onnx` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportOnnxArgs {
    /// Model folder (the official .pth files, or one written by `manydepth train`), or the
    /// name of one of the authors' models (`manydepth weights list`), fetched on first use.
    #[arg(long)]
    pub model: PathBuf,
    /// Where to write the graph.
    #[arg(long)]
    pub out: PathBuf,
    /// multi (target, source and K in; disparity, depth, pose and lowest_cost out), mono (the
    /// same network with its cost volume zeroed, target in) or teacher (the single-frame
    /// network).
    #[arg(long, default_value_t = OnnxNetwork::Multi, value_parser = crate::values::one_of::<OnnxNetwork>())]
    pub network: OnnxNetwork,
    /// ONNX operator set, 16 to 20 (GridSample needs 16; TensorRT 8.5+ runs 16-19).
    #[arg(long, default_value_t = OnnxExport::default().opset)]
    pub opset: i64,
    /// A symbolic batch dimension instead of 1.
    #[arg(long)]
    pub dynamic_batch: bool,
}

/// Checks the request, loads the networks on the CPU, writes the graph.
pub fn run(args: &ExportOnnxArgs) -> Result<()> {
    if !OPSETS.contains(&args.opset) {
        bail!(
            "--opset: must be from {} to {} (got {})",
            OPSETS.start(),
            OPSETS.end(),
            args.opset
        );
    }
    let model_dir = crate::weights::model_folder(&args.model)?;
    output::check(
        &[("--model", model_dir.as_path())],
        &[Output::file("--out", &args.out)],
    )?;
    let teacher = match args.network {
        OnnxNetwork::Teacher => Need::Required,
        _ => Need::Skip,
    };
    // Only the multi-frame graph has the pose network in it.
    let pose = match args.network {
        OnnxNetwork::Multi => Need::Required,
        _ => Need::Skip,
    };
    let options = LoadOptions {
        teacher,
        pose,
        binning: None,
    };
    let model = load_model(&model_dir, options, &DeviceSpec::Cpu.open()?)?;
    let export = OnnxExport {
        network: args.network,
        opset: args.opset,
        dynamic_batch: args.dynamic_batch,
    };
    let bytes = model.to_onnx(&export)?;
    atomic_write(&args.out, &bytes)?;
    println!(
        "wrote the {} network ({}x{}, opset {}) to {} ({:.1} MB)",
        args.network,
        model.config().width,
        model.config().height,
        args.opset,
        args.out.display(),
        bytes.len() as f64 / 1e6
    );
    Ok(())
}
