//! `manydepth export-gt` and `manydepth eval`: the standard depth benchmarks.

pub mod gt;
pub mod metrics;
pub mod pose;
pub mod ttr;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::{Device, Tensor};
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::geometry::{invert4, mat4_mul};
use manydepth::image::{resize_bilinear, resize_lanczos};
use manydepth::{DepthRange, ManyDepth, Mode, PastFrame};
use ndarray::Array2;

use crate::data::cityscapes::{self, Cityscapes};
use crate::data::dataset::{CityscapesTestSource, FrameSource, KittiRawSource};
use crate::data::kitti::read_depth_png;
use crate::data::kitti::{read_split, KittiOdometry, KittiRaw, SplitLine};
use crate::data::load_rgb;
use crate::error::{Error, IoContext, Result};
use crate::progress::Progress;
use gt::{read_gt, read_velodyne, write_gt, VeloToImage};
use manydepth::to_vec;
use manydepth_io::colour::{colorize, colorize_disparity, stage_image, ColourMap};
use manydepth_io::output::Transaction;
use metrics::{evaluate_frame, format_table, ratio_summary, DepthMetrics, Protocol, Scaling};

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

/// The frames of a depth split's request: each test frame, its neighbours (the lookup frame
/// and, for test-time refinement, the next) and its camera, as training reads frames.
fn test_frames(req: &EvalRequest) -> Result<Arc<dyn FrameSource>> {
    if req.frame_stride == 0 {
        return Err(Error::option("frame_stride", "must be at least 1"));
    }
    Ok(if req.split == EvalSplit::Cityscapes {
        if req.frame_stride != 1 {
            return Err(Error::option(
                "frame_stride",
                "Cityscapes' lookup frame is two frames back, as published",
            ));
        }
        Arc::new(CityscapesTestSource {
            cs: Cityscapes {
                root: req.data_path.clone(),
                split: "test".into(),
            },
            lines: cityscapes::read_split(&req.lines_file)?,
        })
    } else {
        let raw = KittiRaw {
            root: req.data_path.clone(),
        };
        Arc::new(KittiRawSource::new(
            raw,
            read_split(&req.lines_file)?,
            req.frame_stride,
        ))
    })
}

/// The moving-object mask of a frame (`synth`'s `moving_mask/` beside `image_0X/`), which must
/// be `w` x `h` like its ground truth.
fn moving_mask(frames: &dyn FrameSource, i: usize, w: usize, h: usize) -> Result<Vec<bool>> {
    let Some(path) = frames.moving_mask(i) else {
        return Err(Error::option(
            "moving_masks",
            "moving-object masks exist for KITTI-layout data (manydepth synth) only",
        ));
    };
    let mask = image::open(&path)
        .map_err(|e| Error::file(&path, format!("cannot read moving-object mask: {e}")))?
        .to_luma8();
    if mask.dimensions() != (w as u32, h as u32) {
        return Err(Error::file(
            &path,
            format!(
                "mask is {}x{}, its ground truth {w}x{h}",
                mask.width(),
                mask.height()
            ),
        ));
    }
    Ok(mask.pixels().map(|p| p[0] > 127).collect())
}

/// A frame that must exist.
fn required_frame(frames: &dyn FrameSource, i: usize, offset: i32) -> Result<image::RgbImage> {
    frames.frame(i, offset)?.ok_or_else(|| {
        Error::file(
            frames.describe(i, offset),
            format!("frame {offset:+} of test sample {i} not found"),
        )
    })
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
        EvalSplit::Odom9 => run_pose_eval(req, 9, device, progress),
        EvalSplit::Odom10 => run_pose_eval(req, 10, device, progress),
        _ => run_depth_eval(req, device, &mut outputs, progress),
    }?;
    if let Some(path) = &req.json {
        let json = serde_json::to_string_pretty(&report).expect("a report serialises");
        outputs.write(path, json.as_bytes())?;
    }
    outputs.commit()?;
    Ok(report)
}

fn run_depth_eval(
    req: &EvalRequest,
    device: &Device,
    outputs: &mut Transaction,
    progress: &mut dyn Progress,
) -> Result<EvalReport> {
    let frames = test_frames(req)?;
    let gts = read_gt(&req.gt)?;
    check_depth_inputs(req, frames.as_ref(), gts.len())?;
    let teacher = if req.eval_teacher {
        Need::Required
    } else {
        Need::Skip
    };
    let options = LoadOptions {
        teacher,
        binning: None,
        ..LoadOptions::default()
    };
    let model = load_model(&req.model, options, device)?;
    let mut pred_writer = match &req.save_pred_disps {
        Some(p) => Some(PredWriter::new(&outputs.stage(p)?)?),
        None => None,
    };
    let mut refiner = match req.ttr_steps {
        0 => None,
        steps => Some(ttr::Refiner::new(&req.model, steps, 1e-4, device)?),
    };
    progress.start("frames", frames.len() as u64);
    let mut scores = Scores::default();
    for (i, gt) in gts.iter().enumerate() {
        let rgb = required_frame(frames.as_ref(), i, 0)?;
        check_frame_size(req, frames.as_ref(), i, gt, &rgb)?;
        let (scaled, translation) =
            predict_disparity(req, &model, refiner.as_mut(), &frames, i, &rgb)?;
        scores.add_diagnostics(frames.as_ref(), i, &scaled, translation)?;
        let (gh, gw) = gt.dim();
        let pred_disp = to_vec(resize_bilinear(scaled.clone(), gh, gw));
        if pred_disp.iter().any(|d| !d.is_finite()) {
            return Err(Error::file(
                &req.model,
                format!("the prediction for frame {i} is not finite: the weights overflow"),
            ));
        }
        let pred_depth: Vec<f32> = pred_disp.iter().map(|d| 1.0 / d).collect();
        let gt_values: Vec<f32> = gt.iter().copied().collect();
        if let Some(wr) = pred_writer.as_mut() {
            wr.add(i, scaled)?;
        }
        let protocol = req.split.protocol();
        let Some(r) = evaluate_frame(&gt_values, &pred_depth, gw, gh, protocol, req.scaling) else {
            return Err(Error::file(
                &req.gt,
                format!("ground truth {i} has no valid pixel"),
            ));
        };
        // The image's own scale, so that each region is judged as part of the whole.
        let scale = r.ratio.unwrap_or(1.0) * req.scaling.factor;
        let frame = FrameMaps {
            gt: &gt_values,
            depth: &pred_depth,
            size: (gw, gh),
        };
        if let (Some(dir), true) = (&req.save_error_maps, i < req.error_maps) {
            let path = dir.join(format!("{i:04}.png"));
            save_error_map(outputs, &path, &rgb, &frame, scale)?;
        }
        if req.moving_masks {
            let mask = moving_mask(frames.as_ref(), i, gw, gh)?;
            scores.add_regions(&frame, &mask, protocol, scale);
        }
        scores.ratios.extend(r.ratio);
        scores.frames.push(r.metrics);
        progress.advance(1, "");
    }
    progress.finish();
    if let Some(wr) = pred_writer {
        wr.finish()?;
    }
    Ok(scores.report(req))
}

/// A test frame's ground truth and its frame must have one size.
fn check_frame_size(
    req: &EvalRequest,
    frames: &dyn FrameSource,
    i: usize,
    gt: &Array2<f32>,
    rgb: &image::RgbImage,
) -> Result<()> {
    if gt.dim() == (rgb.height() as usize, rgb.width() as usize) {
        return Ok(());
    }
    Err(Error::file(
        &req.gt,
        format!(
            "ground truth {i} is {}x{}, but its frame {} is {}x{}",
            gt.dim().1,
            gt.dim().0,
            frames.describe(i, 0),
            rgb.width(),
            rgb.height()
        ),
    ))
}

/// One frame's ground truth and predicted depth at the ground truth's size (width, height).
struct FrameMaps<'a> {
    gt: &'a [f32],
    depth: &'a [f32],
    size: (usize, usize),
}

/// The split's frames exist and match the ground truth in number.
fn check_depth_inputs(req: &EvalRequest, frames: &dyn FrameSource, gts: usize) -> Result<()> {
    if gts != frames.len() {
        return Err(Error::file(
            &req.gt,
            format!(
                "{gts} ground-truth maps for {} frames in {}",
                frames.len(),
                req.lines_file.display()
            ),
        ));
    }
    for i in 0..frames.len() {
        if !frames.has_frame(i, 0) {
            return Err(Error::file(
                frames.describe(i, 0),
                format!("frame {i} of {} not found", req.lines_file.display()),
            ));
        }
    }
    Ok(())
}

/// The scaled disparity of frame `i` at network resolution, `[1, 1, h, w]`: the teacher's, or
/// the multi-frame network's in the request's mode (refined first with test-time refinement);
/// with the translation of the pose the cost volume used, where one was estimated.
fn predict_disparity(
    req: &EvalRequest,
    model: &ManyDepth,
    refiner: Option<&mut ttr::Refiner>,
    frames: &Arc<dyn FrameSource>,
    i: usize,
    rgb: &image::RgbImage,
) -> Result<(Tensor<4>, Option<[f64; 3]>)> {
    let target = model.prepare(rgb);
    let mut translation = None;
    let disp = if let (true, Some(teacher)) = (req.eval_teacher, model.teacher()) {
        teacher.forward(target)[0].clone()
    } else {
        let k = model.matching_intrinsics(&frames.intrinsics(i)?, 1)?;
        // Without a previous frame the published evaluation matches against a black image.
        let (source, mode) = match (frames.frame(i, -1)?, req.mono_at_start) {
            // A static camera, as published: every input frame is the current one.
            _ if req.mode == Mode::Static => (Some(target.clone()), Mode::Static),
            (Some(prev), _) => (Some(model.prepare(&prev)), req.mode),
            (None, true) => (None, Mode::Mono),
            (None, false) => (Some(target.zeros_like()), req.mode),
        };
        let active = match refiner {
            Some(r) => r.refine(frames, i)?,
            None => model,
        };
        let prediction = match (req.true_poses, source, mode) {
            (Some(scale), Some(source), Mode::Multi) => {
                let pose = true_pose(frames.as_ref(), i, scale, &target.device())?;
                let past = PastFrame {
                    pose: Some(pose),
                    ..PastFrame::image(source)
                };
                active.predict_frames(target, &[past], 1, &k, mode)?
            }
            (_, source, _) => active.predict_tensors(target, source, &k, mode)?,
        };
        if let (Some(pose), Mode::Multi) = (&prediction.pose, mode) {
            let m = to_vec(pose.cam_t_cam.clone());
            translation = Some([m[3] as f64, m[7] as f64, m[11] as f64]);
        }
        prediction.disp[0].clone()
    };
    Ok((DepthRange::OUTPUT.disp_to_depth(disp).0, translation))
}

/// The true transform of frame `i`'s points into its lookup frame's camera, translation scaled,
/// `[1, 4, 4]`; all zeros (no cost volume, as for any missing lookup frame) where the lookup
/// frame does not exist.
fn true_pose(frames: &dyn FrameSource, i: usize, scale: f64, device: &Device) -> Result<Tensor<3>> {
    if !frames.has_frame(i, -1) {
        return Ok(Tensor::zeros([1, 4, 4], device));
    }
    let missing = || {
        Error::file(
            frames.describe(i, 0),
            "no true pose for this test frame or its lookup frame (poses.txt)",
        )
    };
    let current = frames.pose(i, 0)?.ok_or_else(missing)?;
    let lookup = frames.pose(i, -1)?.ok_or_else(missing)?;
    let mut m = mat4_mul(&invert4(lookup).ok_or_else(missing)?, &current);
    for row in m.iter_mut().take(3) {
        row[3] *= scale;
    }
    Ok(manydepth::geometry::matrix_tensor(&m, 1, device))
}

/// Per-frame results as they accumulate.
#[derive(Default)]
struct Scores {
    frames: Vec<DepthMetrics>,
    /// Moving-object and static pixels.
    regions: [Vec<DepthMetrics>; 2],
    ratios: Vec<f64>,
    /// Each frame's mean disparity of its top and bottom thirds.
    thirds: Vec<[f64; 2]>,
    /// (predicted, true) translation lengths of the frames with a true pose.
    translations: Vec<[f64; 2]>,
}

impl Scores {
    /// The frame's disparity thirds and, where both the estimated and the true pose of its
    /// lookup frame are known, their translation lengths.
    fn add_diagnostics(
        &mut self,
        frames: &dyn FrameSource,
        i: usize,
        disp: &Tensor<4>,
        translation: Option<[f64; 3]>,
    ) -> Result<()> {
        let [_, _, h, w] = disp.dims();
        let values = to_vec(disp.clone());
        let third = (h / 3).max(1);
        let mean = |rows: std::ops::Range<usize>| {
            let n = (rows.len() * w).max(1) as f64;
            values[rows.start * w..rows.end * w]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>()
                / n
        };
        self.thirds.push([mean(0..third), mean(h - third..h)]);
        let Some(predicted) = translation else {
            return Ok(());
        };
        if let (Some(current), Some(lookup)) = (frames.pose(i, 0)?, frames.pose(i, -1)?) {
            let relative = invert4(lookup).map(|inv| mat4_mul(&inv, &current));
            if let Some(m) = relative {
                let length = |t: [f64; 3]| t.iter().map(|v| v * v).sum::<f64>().sqrt();
                let truth = length([m[0][3], m[1][3], m[2][3]]);
                self.translations.push([length(predicted), truth]);
            }
        }
        Ok(())
    }

    fn diagnostics(&self) -> Option<Diagnostics> {
        let n = self.thirds.len();
        if n == 0 {
            return None;
        }
        let mean = |k: usize| self.thirds.iter().map(|t| t[k]).sum::<f64>() / n as f64;
        let moved: Vec<&[f64; 2]> = self.translations.iter().filter(|t| t[1] > 1e-6).collect();
        let translation_ratio = (!moved.is_empty())
            .then(|| moved.iter().map(|t| t[0] / t[1]).sum::<f64>() / moved.len() as f64);
        Some(Diagnostics {
            disparity_top_third: mean(0),
            disparity_bottom_third: mean(1),
            translation_correlation: pearson(&self.translations),
            translation_ratio,
            pose_pairs: self.translations.len(),
        })
    }

    /// The frame's moving-object and static pixels scored apart, at the frame's own scale
    /// (regions with fewer than [`MIN_REGION_PIXELS`] ground-truth pixels are left out).
    fn add_regions(&mut self, frame: &FrameMaps, mask: &[bool], protocol: Protocol, scale: f64) {
        let fixed = Scaling {
            median: false,
            factor: scale,
        };
        let (w, h) = frame.size;
        for (moving, acc) in [true, false].into_iter().zip(self.regions.iter_mut()) {
            let region: Vec<f32> = (frame.gt.iter().zip(mask))
                .map(|(&g, &m)| if m == moving { g } else { 0.0 })
                .collect();
            let valid = region.iter().filter(|&&g| g > 0.0).count();
            if valid >= MIN_REGION_PIXELS {
                acc.extend(
                    evaluate_frame(&region, frame.depth, w, h, protocol, fixed).map(|r| r.metrics),
                );
            }
        }
    }

    fn report(self, req: &EvalRequest) -> EvalReport {
        let summary = (!self.ratios.is_empty()).then(|| ratio_summary(&self.ratios));
        EvalReport {
            split: req.split,
            ttr_steps: req.ttr_steps,
            mode: req.mode,
            eval_teacher: req.eval_teacher,
            frames: self.frames.len(),
            median_scaling: req.scaling.median,
            scale_factor: req.scaling.factor,
            ratio_median: summary.map(|s| s.0),
            ratio_std: summary.map(|s| s.1),
            metrics: Some(DepthMetrics::mean(&self.frames)),
            moving: region_metrics(&self.regions[0], req.moving_masks),
            static_pixels: region_metrics(&self.regions[1], req.moving_masks),
            trajectory_error: None,
            diagnostics: self.diagnostics(),
        }
    }
}

/// Pearson's correlation of pairs (none for fewer than 3, or without spread).
fn pearson(pairs: &[[f64; 2]]) -> Option<f64> {
    let n = pairs.len();
    if n < 3 {
        return None;
    }
    let mean = |k: usize| pairs.iter().map(|p| p[k]).sum::<f64>() / n as f64;
    let (mx, my) = (mean(0), mean(1));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for p in pairs {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxy += dx * dy;
        sxx += dx * dx;
        syy += dy * dy;
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

fn region_metrics(frames: &[DepthMetrics], wanted: bool) -> Option<RegionMetrics> {
    (wanted && !frames.is_empty()).then(|| RegionMetrics {
        frames: frames.len(),
        metrics: DepthMetrics::mean(frames),
    })
}

/// The odometry evaluation: the pose network on consecutive frames (cat[I_i, I_i+1]) against
/// `poses/NN.txt`, as ATE over 5-frame snippets.
fn run_pose_eval(
    req: &EvalRequest,
    sequence: u32,
    device: &Device,
    progress: &mut dyn Progress,
) -> Result<EvalReport> {
    let lines = read_split(&req.lines_file)?;
    let odom = KittiOdometry {
        root: req.data_path.clone(),
    };
    let poses_path = req.data_path.join(format!("poses/{sequence:02}.txt"));
    let gt = crate::data::kitti::read_poses(&poses_path)?;
    let first = lines[0].frame.max(0) as usize;
    let last = first + lines.len();
    if gt.len() <= last {
        return Err(Error::file(
            &poses_path,
            format!(
                "{} poses, the split needs frames {first}..={last}",
                gt.len()
            ),
        ));
    }
    let model = load_model(&req.model, LoadOptions::default(), device)?;
    let load = |line: &SplitLine| -> Result<Tensor<4>> {
        let path = odom.image(line)?;
        Ok(model.prepare(&load_rgb(&path)?))
    };
    progress.start("pairs", lines.len() as u64);
    let mut pred = Vec::with_capacity(lines.len());
    for line in &lines {
        let pose = model.pose().ok_or_else(|| {
            Error::file(
                &req.model,
                "the odometry splits score the pose network, which is not there",
            )
        })?;
        let out = pose.forward(load(line)?, load(&line.offset(1))?);
        let m = to_vec(manydepth::model::pose_matrix(&out, false));
        pred.push(std::array::from_fn(|r| {
            std::array::from_fn(|c| m[r * 4 + c] as f64)
        }));
        progress.advance(1, "");
    }
    progress.finish();
    let (mean, std) = pose::trajectory_error(&pred, &gt[first..=last]);
    let report = EvalReport {
        split: req.split,
        ttr_steps: 0,
        mode: Mode::Multi,
        eval_teacher: false,
        frames: pred.len(),
        median_scaling: false,
        scale_factor: 1.0,
        ratio_median: None,
        ratio_std: None,
        metrics: None,
        moving: None,
        static_pixels: None,
        trajectory_error: Some(TrajectoryError { mean, std }),
        diagnostics: None,
    };
    Ok(report)
}

/// Absolute trajectory error over 5-frame snippets.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryError {
    /// The mean.
    pub mean: f64,
    /// The standard deviation.
    pub std: f64,
}

/// Streams predicted disparities (scaled, network resolution) into one compressed `.npz`,
/// under a temporary name that is removed unless the writer finishes.
/// The predicted disparities, written as they come into a file the evaluation's transaction
/// staged (so that a failure leaves none of it).
struct PredWriter {
    path: PathBuf,
    npz: ndarray_npy::NpzWriter<std::fs::File>,
}

impl PredWriter {
    fn new(staged: &Path) -> Result<Self> {
        let file = std::fs::File::create(staged).at(staged)?;
        Ok(Self {
            path: staged.to_path_buf(),
            npz: ndarray_npy::NpzWriter::new_compressed(file),
        })
    }

    fn add(&mut self, i: usize, disp: Tensor<4>) -> Result<()> {
        let [_, _, h, w] = disp.dims();
        let a = depth_map(h, w, to_vec(disp), &i)?;
        self.npz
            .add_array(format!("{i:04}"), &a)
            .map_err(|e| Error::file(&self.path, e.to_string()))
    }

    fn finish(self) -> Result<()> {
        self.npz
            .finish()
            .map(|_| ())
            .map_err(|e| Error::file(&self.path, e.to_string()))
    }
}

/// The paper's error map: abs-rel error at ground-truth pixels, blue (0) to red (0.2), under the
/// input and the predicted disparity.
fn save_error_map(
    outputs: &mut Transaction,
    path: &Path,
    rgb: &image::RgbImage,
    frame: &FrameMaps,
    scale: f64,
) -> Result<()> {
    let (w, h) = frame.size;
    let errors: Vec<f32> = frame
        .gt
        .iter()
        .zip(frame.depth)
        .map(|(&g, &d)| {
            if g > 0.0 {
                let pred = (d as f64 * scale).clamp(1e-3, 80.0);
                ((pred - g as f64).abs() / g as f64) as f32
            } else {
                f32::NAN
            }
        })
        .collect();
    let mut err_img = colorize(&errors, w as u32, h as u32, 0.0, 0.2, ColourMap::Turbo);
    for (px, e) in err_img.pixels_mut().zip(&errors) {
        if e.is_nan() {
            *px = image::Rgb([0, 0, 0]);
        }
    }
    let disp: Vec<f32> = frame.depth.iter().map(|d| 1.0 / d).collect();
    let disp_img = colorize_disparity(&disp, w as u32, h as u32);
    let rgb = resize_lanczos(rgb, w as u32, h as u32);
    let mut out = image::RgbImage::new(w as u32, 3 * h as u32);
    image::imageops::overlay(&mut out, &rgb, 0, 0);
    image::imageops::overlay(&mut out, &disp_img, 0, h as i64);
    image::imageops::overlay(&mut out, &err_img, 0, 2 * h as i64);
    stage_image(outputs, &out, path)?;
    Ok(())
}
