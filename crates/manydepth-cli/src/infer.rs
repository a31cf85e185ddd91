//! `manydepth infer`: depth for one frame and, when given, the frame before it.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use manydepth::image::load_rgb;
use manydepth::image::resize_bilinear;
use manydepth::io::check_writable;
use manydepth::viz::{colorize, colorize_disparity, save_image, to_vec};
use manydepth::{Intrinsics, ManyDepth, Mode};

use crate::npy::write_npy;
use crate::DeviceArgs;

/// What `manydepth infer` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct InferArgs {
    /// Model folder (the official .pth files, or one written by `manydepth train`).
    #[arg(long)]
    pub model: PathBuf,
    /// The frame to predict depth for.
    #[arg(long)]
    pub target: PathBuf,
    /// The previous frame.
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Normalised intrinsics: a 3x3 JSON array, as the published demo's.
    #[arg(long)]
    pub intrinsics: PathBuf,
    /// multi (needs --source), mono, or static (the target matched against itself); default
    /// multi with --source, mono without.
    #[arg(long)]
    pub mode: Option<Mode>,
    /// Output folder.
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    #[command(flatten)]
    pub device: DeviceArgs,
}

/// Checks everything, predicts, then writes `<name>_disp_<mode>.npy` (network resolution, as the
/// published demo), `<name>_depth_<mode>.npy`, and colour images of the disparity at the input's
/// size and of the cost-volume argmin.
pub fn run(args: &InferArgs) -> Result<()> {
    let mode = match (args.mode, &args.source) {
        (Some(Mode::Multi), None) => bail!("--mode multi needs --source, the previous frame"),
        (Some(mode), _) => mode,
        (None, Some(_)) => Mode::Multi,
        (None, None) => Mode::Mono,
    };
    let target_img = load_rgb(&args.target)?;
    let source_img = args.source.as_deref().map(load_rgb).transpose()?;
    let intrinsics = Intrinsics::from_json_file(&args.intrinsics)?;
    let name = args
        .target
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "frame".into());
    let out = |suffix: &str, ext: &str| args.out.join(format!("{name}_{suffix}_{mode}.{ext}"));
    let files = [
        out("disp", "npy"),
        out("depth", "npy"),
        out("disp", "png"),
        out("cost_argmin", "png"),
    ];
    for f in &files {
        check_writable(f)?;
    }
    let device = args.device.open()?;
    let model = ManyDepth::load(&args.model, &device)?;
    let pred = model
        .predict_mode(&target_img, source_img.as_ref(), &intrinsics, mode)
        .with_context(|| match &args.source {
            Some(s) => format!("{} and {}", s.display(), args.target.display()),
            None => args.target.display().to_string(),
        })?;

    let (ow, oh) = target_img.dimensions();
    let disp_full = to_vec(resize_bilinear(
        pred.disp[0].clone(),
        oh as usize,
        ow as usize,
    ));
    let lowest = pred.matching.lowest_cost.clone().unsqueeze_dim::<4>(1);
    let argmin_full = to_vec(resize_bilinear(lowest, oh as usize, ow as usize));
    let bins = model.config().depth_bins();
    let (lo, hi) = (1.0 / bins[bins.len() - 1], 1.0 / bins[0]);
    write_npy(&files[0], pred.disp[0].clone())?;
    write_npy(&files[1], pred.depth)?;
    save_image(&colorize_disparity(&disp_full, ow, oh), &files[2])?;
    save_image(
        &colorize(&argmin_full, ow, oh, lo, hi, colorous::MAGMA),
        &files[3],
    )?;
    for f in &files {
        println!("wrote {}", f.display());
    }
    Ok(())
}
