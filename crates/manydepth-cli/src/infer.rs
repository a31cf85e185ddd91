//! `manydepth infer`: depth for one frame and, when given, the frame before it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::image::load_rgb;
use manydepth::image::resize_bilinear;
use manydepth::to_vec;
use manydepth::{Intrinsics, ManyDepth, Mode, Prediction};
use manydepth_io::colour::{colorize, colorize_disparity, stage_image, ColourMap};
use manydepth_io::output::{self, Output, Transaction};

use crate::memory;
use crate::npy::stage_npy;
use crate::DeviceArgs;

/// What `manydepth infer` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct InferArgs {
    /// Model folder (the official .pth files, or one written by `manydepth train`), or the
    /// name of one of the authors' models (`manydepth weights list`), fetched on first use.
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
    #[arg(long, value_parser = crate::values::one_of::<Mode>())]
    pub mode: Option<Mode>,
    /// Output folder.
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
    #[command(flatten)]
    pub device: DeviceArgs,
}

/// Refuses a frame too small to hold anything (the library's rule), and warns about one much
/// smaller than the network's input or of a very different shape: the depth will be of the
/// stretched image.
pub fn check_size(path: &Path, (fw, fh): (u32, u32), width: usize, height: usize) -> Result<()> {
    manydepth::check_frame_size((fw, fh)).with_context(|| path.display().to_string())?;
    let (w, h) = (fw as f64, fh as f64);
    let aspect = (w / h) / (width as f64 / height as f64);
    if w < width as f64 / 2.0 || h < height as f64 / 2.0 {
        eprintln!(
            "warning: the frame is {w}x{h}, less than half the network's {width}x{height} in a \
             side: it is enlarged, and the depth is of the enlarged image"
        );
    }
    if !(0.5..=2.0).contains(&aspect) {
        eprintln!(
            "warning: the frame ({w}x{h}) is {aspect:.1} times as wide for its height as the \
             network's input ({width}x{height}): it is stretched to that shape"
        );
    }
    Ok(())
}

/// Warns where the model predicts the same disparity everywhere (a collapsed or broken
/// network: its depth says nothing).
pub fn warn_if_constant(prediction: &manydepth::Prediction, model: &Path) {
    if prediction.is_constant() {
        eprintln!(
            "warning: {}: the model predicts one disparity over the whole frame: a collapsed or \
             broken network, whose depth says nothing about the scene",
            model.display()
        );
    }
}

/// Refuses a prediction with NaN or infinite values (a model whose weights overflow).
pub fn finite(disparity: &manydepth::Tensor<4>, model: &Path) -> Result<()> {
    if !disparity.clone().is_finite().all().into_scalar::<bool>() {
        bail!(
            "{}: the model's prediction is not finite (NaN or infinite disparity): its weights \
             overflow, as those of a diverged training run do",
            model.display()
        );
    }
    Ok(())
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
        out("lowest_cost", "png"),
    ];
    let model_dir = crate::weights::model_folder(&args.model)?;
    let mut inputs = vec![("--target", args.target.as_path())];
    inputs.extend(args.source.as_deref().map(|s| ("--source", s)));
    inputs.push(("--intrinsics", args.intrinsics.as_path()));
    inputs.push(("--model", model_dir.as_path()));
    let outputs: Vec<Output> = files.iter().map(|f| Output::file("--out", f)).collect();
    output::check(&inputs, &outputs)?;
    if let Some(source) = &args.source {
        if output::resolved(source) == output::resolved(&args.target) {
            eprintln!(
                "warning: --source {} is the --target frame: without motion between them the \
                 cost volume matches the frame against itself, as --mode static does",
                source.display()
            );
        }
    }
    let target_img = load_rgb(&args.target)?;
    let source_img = args.source.as_deref().map(load_rgb).transpose()?;
    let intrinsics =
        Intrinsics::from_json_file_for_image(&args.intrinsics, target_img.dimensions())?;
    let device = args.device.open()?;
    // Mono mode needs no pose network: a folder without one still predicts.
    let pose = match mode {
        Mode::Mono => Need::IfPresent,
        _ => Need::Required,
    };
    let options = LoadOptions {
        pose,
        ..LoadOptions::default()
    };
    let model = load_model(&model_dir, options, &device)?;
    let (w, h) = (model.config().width, model.config().height);
    memory::check_fits(
        "this prediction",
        memory::inference(w, h, model.config().num_depth_bins, 1),
    )?;
    check_size(&args.target, target_img.dimensions(), w, h)?;
    let pred = model
        .predict_mode(&target_img, source_img.as_ref(), &intrinsics, mode)
        .with_context(|| match &args.source {
            Some(s) => format!("{} and {}", s.display(), args.target.display()),
            None => args.target.display().to_string(),
        })?;
    finite(&pred.disp[0], &model_dir)?;
    warn_if_constant(&pred, &model_dir);

    write_outputs(&files, &pred, &model, target_img.dimensions())?;
    for f in &files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

/// The four files of a prediction (`files`: disparity and depth arrays, the disparity and the
/// lowest-cost map as pictures at the input's size), all of them or none.
fn write_outputs(
    files: &[PathBuf; 4],
    pred: &Prediction,
    model: &ManyDepth,
    (ow, oh): (u32, u32),
) -> Result<()> {
    let disp_full = to_vec(resize_bilinear(
        pred.disp[0].clone(),
        oh as usize,
        ow as usize,
    ));
    let lowest = pred.matching.lowest_cost.clone().unsqueeze_dim::<4>(1);
    let argmin_full = to_vec(resize_bilinear(lowest, oh as usize, ow as usize));
    let bins = model.config().depth_bins();
    let (lo, hi) = (1.0 / bins[bins.len() - 1], 1.0 / bins[0]);
    let mut outputs = Transaction::new();
    stage_npy(&mut outputs, &files[0], pred.disp[0].clone())?;
    stage_npy(&mut outputs, &files[1], pred.depth.clone())?;
    stage_image(
        &mut outputs,
        &colorize_disparity(&disp_full, ow, oh),
        &files[2],
    )?;
    stage_image(
        &mut outputs,
        &colorize(&argmin_full, ow, oh, lo, hi, ColourMap::Magma),
        &files[3],
    )?;
    outputs.commit()?;
    Ok(())
}
