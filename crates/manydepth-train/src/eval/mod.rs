//! `manydepth export-gt` and `manydepth eval`: the standard depth benchmarks.

mod depth;
pub mod gt;
pub mod metrics;
pub mod pose;
mod scores;
pub mod ttr;

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use manydepth::Mode;
use manydepth_io::output::Transaction;
use ndarray::Array2;

use crate::data::cityscapes::{self, Cityscapes};
use crate::data::kitti::{read_depth_png, read_split, KittiRaw};
use crate::error::{Error, Result};
use crate::progress::Progress;
use gt::{read_velodyne, write_gt, VeloToImage};
use metrics::{format_table, DepthMetrics, Protocol, Scaling};
pub use pose::TrajectoryError;

/// The benchmark splits.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::VariantNames,
)]
#[serde(rename_all = "snake_case")]
#[strum(serialize_all = "kebab-case")]
pub enum EvalSplit {
    /// The 697 Eigen test frames against projected Velodyne scans.
    Eigen,
    /// The 652 of them with the improved (annotated) KITTI ground truth.
    EigenBenchmark,
    /// Pose: trajectory error on KITTI odometry sequence 09.
    #[strum(serialize = "odom_9")]
    #[serde(rename = "odom_9")]
    Odom9,
    /// Pose: trajectory error on KITTI odometry sequence 10.
    #[strum(serialize = "odom_10")]
    #[serde(rename = "odom_10")]
    Odom10,
    /// The 1525 Cityscapes test frames, ground truth from their disparity.
    Cityscapes,
}

impl EvalSplit {
    fn protocol(self) -> Protocol {
        match self {
            EvalSplit::Eigen => Protocol::Eigen,
            EvalSplit::Cityscapes => Protocol::Cityscapes,
            _ => Protocol::Benchmark,
        }
    }
}

/// Where a split's files are: `--split-file` or the published place under `<splits-dir>`.
pub fn split_file(splits_dir: &Path, split: EvalSplit, file: Option<&Path>) -> PathBuf {
    file.map(Path::to_path_buf).unwrap_or_else(|| match split {
        EvalSplit::Eigen => splits_dir.join("eigen/test_files.txt"),
        EvalSplit::EigenBenchmark => splits_dir.join("eigen_benchmark/test_files.txt"),
        EvalSplit::Odom9 => splits_dir.join("odom/test_files_09.txt"),
        EvalSplit::Odom10 => splits_dir.join("odom/test_files_10.txt"),
        EvalSplit::Cityscapes => splits_dir.join("cityscapes/test_files.txt"),
    })
}

/// Writes the ground truth of every line of the split: projected Velodyne points (eigen) or the
/// improved ground-truth PNGs (eigen_benchmark). Nothing is written unless every frame's ground
/// truth was read.
pub fn export_gt(
    data_path: &Path,
    split: EvalSplit,
    lines_file: &Path,
    out: &Path,
    progress: &mut dyn Progress,
) -> Result<usize> {
    if matches!(split, EvalSplit::Odom9 | EvalSplit::Odom10) {
        return Err(Error::option(
            "split",
            "the odometry splits are scored against poses/NN.txt, which eval reads directly",
        ));
    }
    if !data_path.is_dir() {
        return Err(Error::file(data_path, "data path not found"));
    }
    if split == EvalSplit::Cityscapes {
        return export_cityscapes_gt(data_path, lines_file, out, progress);
    }
    let lines = read_split(lines_file)?;
    let raw = KittiRaw {
        root: data_path.to_path_buf(),
    };
    progress.start("frames", lines.len() as u64);
    let mut projections: std::collections::HashMap<PathBuf, VeloToImage> = Default::default();
    let mut maps = Vec::with_capacity(lines.len());
    for line in &lines {
        let (h, w, depth) = match split {
            EvalSplit::Eigen => {
                let dir = raw.calib_dir(line);
                if !projections.contains_key(&dir) {
                    projections.insert(dir.clone(), VeloToImage::from_calib_dir(&dir, 2)?);
                }
                let proj = &projections[&dir];
                let points = read_velodyne(&raw.velodyne(line))?;
                (proj.size.0, proj.size.1, proj.depth_map(&points))
            }
            _ => read_depth_png(&raw.improved_gt(line))?,
        };
        maps.push(depth_map(h, w, depth, line)?);
        progress.advance(1, "");
    }
    progress.finish();
    write_gt(out, &maps)?;
    Ok(maps.len())
}

fn depth_map(
    h: usize,
    w: usize,
    depth: Vec<f32>,
    what: &impl std::fmt::Debug,
) -> Result<Array2<f32>> {
    Array2::from_shape_vec((h, w), depth)
        .map_err(|e| Error::option("ground truth", format!("{what:?}: {e}")))
}

/// Cityscapes ground truth from the disparity maps, without the ego car's bottom quarter.
fn export_cityscapes_gt(
    data_path: &Path,
    lines_file: &Path,
    out: &Path,
    progress: &mut dyn Progress,
) -> Result<usize> {
    let cs = Cityscapes {
        root: data_path.to_path_buf(),
        split: "test".into(),
    };
    let lines = cityscapes::read_split(lines_file)?;
    progress.start("frames", lines.len() as u64);
    let mut maps = Vec::with_capacity(lines.len());
    for line in &lines {
        let (_, fx, baseline) = cs.read_camera(line)?;
        let (h, w, depth) = cityscapes::depth_from_disparity(&cs.disparity(line), fx, baseline)?;
        let rows = (h as f64 * 0.75).round() as usize;
        maps.push(depth_map(rows, w, depth[..rows * w].to_vec(), line)?);
        progress.advance(1, "");
    }
    progress.finish();
    write_gt(out, &maps)?;
    Ok(maps.len())
}

/// What `eval` is asked to do.
#[derive(Debug, Clone)]
pub struct EvalRequest {
    /// The model folder.
    pub model: PathBuf,
    /// The data set's folder.
    pub data_path: PathBuf,
    /// The benchmark.
    pub split: EvalSplit,
    /// Its split file.
    pub lines_file: PathBuf,
    /// Ground truth written by `export_gt` (not used by the odometry splits).
    pub gt: PathBuf,
    /// How the cost volume is built.
    pub mode: Mode,
    /// Predict frames without a previous frame in mono mode instead of against a black image.
    pub mono_at_start: bool,
    /// Score the single-frame teacher instead.
    pub eval_teacher: bool,
    /// Median scaling and a fixed factor.
    pub scaling: Scaling,
    /// Write the predicted disparities here (`.npz`).
    pub save_pred_disps: Option<PathBuf>,
    /// Write error maps into this folder.
    pub save_error_maps: Option<PathBuf>,
    /// How many frames get an error map.
    pub error_maps: usize,
    /// Write the report as JSON here.
    pub json: Option<PathBuf>,
    /// Test-time refinement steps per frame (0: none; the paper uses 50).
    pub ttr_steps: usize,
    /// Also score moving-object and static pixels apart, from the `moving_mask/` PNGs that
    /// `synth` writes beside each frame.
    pub moving_masks: bool,
    /// KITTI layouts: the lookup frame is this many frames before the current one.
    pub frame_stride: usize,
    /// The gt-pose control's evaluation: the cost volume matches with the data set's true
    /// poses, translations multiplied by this, instead of the pose network's (multi mode).
    pub true_poses: Option<f64>,
}

/// Metrics over one kind of pixel (on moving objects, or off them), averaged over the frames
/// with at least [`MIN_REGION_PIXELS`] such pixels with ground truth.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct RegionMetrics {
    /// Frames that had enough such pixels.
    pub frames: usize,
    /// Their mean metrics.
    pub metrics: DepthMetrics,
}

/// A region counts in a frame from this many ground-truth pixels.
pub const MIN_REGION_PIXELS: usize = 20;

/// The result of an evaluation.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    /// The benchmark.
    pub split: EvalSplit,
    /// Test-time refinement steps per frame.
    pub ttr_steps: usize,
    /// The mode predicted in.
    pub mode: Mode,
    /// Whether the teacher was scored.
    pub eval_teacher: bool,
    /// Frames scored.
    pub frames: usize,
    /// Whether each frame was median scaled.
    pub median_scaling: bool,
    /// The fixed factor.
    pub scale_factor: f64,
    /// Median of the median-scaling ratios.
    pub ratio_median: Option<f64>,
    /// Their spread relative to the median.
    pub ratio_std: Option<f64>,
    /// The depth metrics (depth splits).
    pub metrics: Option<DepthMetrics>,
    /// With `moving_masks`: pixels on moving objects.
    pub moving: Option<RegionMetrics>,
    /// With `moving_masks`: all other pixels.
    pub static_pixels: Option<RegionMetrics>,
    /// The odometry splits' trajectory error.
    pub trajectory_error: Option<TrajectoryError>,
    /// What the predictions look like beside their scores (depth splits).
    #[serde(default)]
    pub diagnostics: Option<Diagnostics>,
}

/// What a model's predictions look like beside their scores: where a run that goes astray
/// shows it first.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Diagnostics {
    /// The mean predicted disparity (network units) of the images' top third, over frames.
    /// A street's top (sky, facades) is far: a top nearer than the bottom is a collapse.
    pub disparity_top_third: f64,
    /// The same of the bottom third (the road just ahead: near).
    pub disparity_bottom_third: f64,
    /// Pearson's correlation of the pose network's translation length with the true one, over
    /// the test frames whose lookup frame has a true pose (multi mode, data with poses).
    pub translation_correlation: Option<f64>,
    /// The mean of predicted over true translation length over those frames (the scale the
    /// pose network works in).
    pub translation_ratio: Option<f64>,
    /// How many frames those two are over.
    pub pose_pairs: usize,
}

impl std::fmt::Display for EvalReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let (Some(m), Some(s)) = (self.ratio_median, self.ratio_std) {
            writeln!(f, " Scaling ratios | med: {m:0.3} | std: {s:0.3}")?;
        }
        if let Some(m) = &self.metrics {
            write!(f, "{}", format_table(m))?;
        }
        for (name, region) in [
            ("moving objects", &self.moving),
            ("static pixels", &self.static_pixels),
        ] {
            if let Some(r) = region {
                write!(
                    f,
                    "\n\n {name} ({} frames):{}",
                    r.frames,
                    format_table(&r.metrics)
                )?;
            }
        }
        if let Some(t) = &self.trajectory_error {
            write!(
                f,
                "\n   Trajectory error: {:0.3}, std: {:0.3}\n",
                t.mean, t.std
            )?;
        }
        Ok(())
    }
}

/// Scores a model on a split: depth metrics, or trajectory error for the odometry splits.
pub fn run_eval(
    req: &EvalRequest,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<EvalReport> {
    req.scaling.validate()?;
    // Every output of the evaluation lands together when it ends, or none does.
    let mut outputs = Transaction::new();
    let report = match req.split {
        EvalSplit::Odom9 => pose::run_pose_eval(req, 9, device, progress),
        EvalSplit::Odom10 => pose::run_pose_eval(req, 10, device, progress),
        _ => depth::run_depth_eval(req, device, &mut outputs, progress),
    }?;
    if let Some(path) = &req.json {
        let json = serde_json::to_string_pretty(&report).expect("a report serialises");
        outputs.write(path, json.as_bytes())?;
    }
    outputs.commit()?;
    Ok(report)
}
