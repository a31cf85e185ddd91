//! `manydepth export-gt` and `manydepth eval`.

use std::path::PathBuf;

use anyhow::{bail, Result};
use manydepth::Mode;
use manydepth_io::output::{self, Output};
use manydepth_train::eval::metrics::Scaling;
use manydepth_train::eval::{export_gt, run_eval, split_file, EvalRequest, EvalSplit};

use crate::progress::Bar;
use crate::values::{count, number, one_of};
use crate::DeviceArgs;

/// A benchmark split's data and split file.
#[derive(Debug, Clone, clap::Args)]
pub struct SplitArgs {
    /// The data set's folder (KITTI raw, KITTI odometry or Cityscapes).
    #[arg(long)]
    pub data_path: PathBuf,
    /// The benchmark.
    #[arg(long, default_value_t = EvalSplit::Eigen, value_parser = one_of::<EvalSplit>())]
    pub split: EvalSplit,
    /// The split files' folder (the published `splits/`).
    #[arg(long, default_value = "splits")]
    pub splits_dir: PathBuf,
    /// A split file to use instead of the split's file under `--splits-dir`.
    #[arg(long)]
    pub split_file: Option<PathBuf>,
}

impl SplitArgs {
    fn lines_file(&self) -> PathBuf {
        split_file(&self.splits_dir, self.split, self.split_file.as_deref())
    }

    /// The split file and the data folder exist.
    fn check(&self) -> Result<PathBuf> {
        let lines = self.lines_file();
        if !lines.is_file() {
            bail!("{}: split file not found", lines.display());
        }
        if !self.data_path.is_dir() {
            bail!("{}: data path not found", self.data_path.display());
        }
        Ok(lines)
    }
}

/// What `manydepth export-gt` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportGtArgs {
    #[command(flatten)]
    data: SplitArgs,
    /// Output (default `<splits-dir>/<split>/gt_depths.npz`).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Writes the split's ground truth.
pub fn export(args: &ExportGtArgs) -> Result<()> {
    let lines = args.data.check()?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| lines.with_file_name("gt_depths.npz"));
    output::check(
        &[
            ("--split-file", &lines),
            ("--data-path", &args.data.data_path),
        ],
        &[Output::file("--out", &out)],
    )?;
    let n = export_gt(
        &args.data.data_path,
        args.data.split,
        &lines,
        &out,
        &mut Bar::default(),
    )?;
    println!("wrote {n} ground-truth maps to {}", out.display());
    Ok(())
}

/// What `manydepth eval` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Model folder, or the name of one of the authors' models (`manydepth weights list`),
    /// fetched on first use.
    #[arg(long)]
    model: PathBuf,
    #[command(flatten)]
    data: SplitArgs,
    /// Ground truth written by `export-gt` (default `<splits-dir>/<split>/gt_depths.npz`).
    #[arg(long)]
    gt: Option<PathBuf>,
    /// multi, mono or static.
    #[arg(long, default_value_t = Mode::Multi, value_parser = one_of::<Mode>())]
    mode: Mode,
    /// Predict frames that start a sequence in mono mode (the published code matches them
    /// against a black image).
    #[arg(long)]
    mono_at_start: bool,
    /// Evaluate the single-frame teacher (mono_encoder/mono_depth).
    #[arg(long)]
    eval_teacher: bool,
    /// A stereo-trained model: no median scaling, depth x 5.4.
    #[arg(long, conflicts_with_all = ["disable_median_scaling", "pred_depth_scale_factor"])]
    eval_stereo: bool,
    /// No per-image median scaling.
    #[arg(long)]
    disable_median_scaling: bool,
    /// Multiply predicted depths by this (finite, positive).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = number(0.0, 1e6, true))]
    pred_depth_scale_factor: f64,
    /// Write the predicted disparities (network resolution) to this .npz.
    #[arg(long)]
    save_pred_disps: Option<PathBuf>,
    /// Write abs-rel error maps (blue 0 to red 0.2) into this folder.
    #[arg(long)]
    save_error_maps: Option<PathBuf>,
    /// How many frames get an error map.
    #[arg(long, default_value_t = 20, allow_negative_numbers = true, value_parser = count(0, 100_000))]
    error_maps: usize,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Test-time refinement: self-supervised steps on each frame and its neighbours before
    /// predicting it (the paper's +TTR uses 50); weights are restored per sequence.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = count(0, 1000))]
    ttr_steps: usize,
    /// Also report moving-object and static pixels apart (masks written by `synth`).
    #[arg(long)]
    moving_masks: bool,
    /// KITTI layouts: the lookup frame is this many frames before (as the model was trained
    /// with `train --frame-stride`); Cityscapes' is two frames back, as published.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = count(1, 100))]
    frame_stride: usize,
    #[command(flatten)]
    device: DeviceArgs,
}

impl EvalArgs {
    /// The request, checked: inputs exist, numbers are in range, outputs can be written.
    fn request(&self) -> Result<EvalRequest> {
        let lines_file = self.data.check()?;
        let odometry = matches!(self.data.split, EvalSplit::Odom9 | EvalSplit::Odom10);
        let gt = self
            .gt
            .clone()
            .unwrap_or_else(|| lines_file.with_file_name("gt_depths.npz"));
        if !odometry && !gt.is_file() {
            bail!(
                "{}: ground truth not found (run `manydepth export-gt` first)",
                gt.display()
            );
        }
        let scaling = Scaling {
            median: !(self.eval_stereo || self.disable_median_scaling),
            factor: if self.eval_stereo {
                5.4
            } else {
                self.pred_depth_scale_factor
            },
        };
        scaling.validate()?;
        let model = crate::weights::model_folder(&self.model)?;
        let inputs = [
            ("--split-file", lines_file.as_path()),
            ("--gt", gt.as_path()),
            ("--data-path", self.data.data_path.as_path()),
            ("--model", model.as_path()),
        ];
        let maps: Vec<PathBuf> = match &self.save_error_maps {
            Some(dir) => {
                let frames = std::fs::read_to_string(&lines_file)
                    .map(|t| t.lines().filter(|l| !l.trim().is_empty()).count())
                    .unwrap_or(0);
                (0..self.error_maps.min(frames))
                    .map(|i| dir.join(format!("{i:04}.png")))
                    .collect()
            }
            None => vec![],
        };
        let mut outputs: Vec<Output> = vec![];
        outputs.extend(self.json.as_deref().map(|p| Output::file("--json", p)));
        outputs.extend(
            self.save_pred_disps
                .as_deref()
                .map(|p| Output::file("--save-pred-disps", p)),
        );
        outputs.extend(maps.iter().map(|p| Output::file("--save-error-maps", p)));
        output::check(&inputs, &outputs)?;
        Ok(EvalRequest {
            model,
            data_path: self.data.data_path.clone(),
            split: self.data.split,
            lines_file,
            gt,
            mode: self.mode,
            mono_at_start: self.mono_at_start,
            eval_teacher: self.eval_teacher,
            scaling,
            save_pred_disps: self.save_pred_disps.clone(),
            save_error_maps: self.save_error_maps.clone(),
            error_maps: self.error_maps,
            json: self.json.clone(),
            ttr_steps: self.ttr_steps,
            moving_masks: self.moving_masks,
            frame_stride: self.frame_stride,
            true_poses: None,
        })
    }
}

/// Evaluates and prints the published table.
pub fn run(args: &EvalArgs) -> Result<()> {
    let request = args.request()?;
    let device = args.device.open()?;
    println!("{}", run_eval(&request, &device, &mut Bar::default())?);
    Ok(())
}
