//! The depth splits' evaluation: every test frame predicted (the teacher, or the multi-frame
//! network in a mode, refined first with test-time refinement where asked), scored against its
//! ground truth, and the predictions and error maps written with the report.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::{Device, Tensor};
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::image::{resize_bilinear, resize_lanczos};
use manydepth::{to_vec, DepthRange, ManyDepth, Mode, PastFrame};
use manydepth_io::colour::{colorize, colorize_disparity, stage_image, ColourMap};
use manydepth_io::output::Transaction;
use ndarray::Array2;

use super::gt::read_gt;
use super::metrics::evaluate_frame;
use super::scores::Scores;
use super::{depth_map, ttr, EvalReport, EvalRequest, EvalSplit};
use crate::data::cityscapes::{self, Cityscapes};
use crate::data::dataset::{CityscapesTestSource, FrameSource, KittiRawSource};
use crate::data::kitti::{read_split, KittiRaw};
use crate::error::{Error, IoContext, Result};
use crate::progress::Progress;
use crate::transform::{invert_rigid, mul};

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

pub(super) fn run_depth_eval(
    req: &EvalRequest,
    device: &Device,
    outputs: &mut Transaction,
    progress: &mut dyn Progress,
) -> Result<EvalReport> {
    let frames = test_frames(req)?;
    let gts = read_gt(&req.gt)?;
    check_depth_inputs(req, frames.as_ref(), gts.len())?;
    let model = load_model(&req.model, load_options(req), device)?;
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
        if let Some(wr) = pred_writer.as_mut() {
            wr.add(i, scaled)?;
        }
        let gt_values: Vec<f32> = gt.iter().copied().collect();
        let pred_depth: Vec<f32> = pred_disp.iter().map(|d| 1.0 / d).collect();
        let frame = FrameMaps {
            gt: &gt_values,
            depth: &pred_depth,
            size: (gw, gh),
        };
        score_frame(req, frames.as_ref(), i, &frame, &rgb, outputs, &mut scores)?;
        progress.advance(1, "");
    }
    progress.finish();
    if let Some(wr) = pred_writer {
        wr.finish()?;
    }
    Ok(scores.report(req))
}

/// What `eval` loads: the teacher only where it is scored, the binning from the folder.
fn load_options(req: &EvalRequest) -> LoadOptions {
    let teacher = if req.eval_teacher {
        Need::Required
    } else {
        Need::Skip
    };
    LoadOptions {
        teacher,
        binning: None,
        ..LoadOptions::default()
    }
}

/// Scores test frame `i` into `scores`: the whole image, and its moving and static regions
/// and error map where asked for.
fn score_frame(
    req: &EvalRequest,
    frames: &dyn FrameSource,
    i: usize,
    frame: &FrameMaps,
    rgb: &image::RgbImage,
    outputs: &mut Transaction,
    scores: &mut Scores,
) -> Result<()> {
    let (gw, gh) = frame.size;
    let protocol = req.split.protocol();
    let Some(r) = evaluate_frame(frame.gt, frame.depth, gw, gh, protocol, req.scaling) else {
        return Err(Error::file(
            &req.gt,
            format!("ground truth {i} has no valid pixel"),
        ));
    };
    // The image's own scale, so that each region is judged as part of the whole.
    let scale = r.ratio.unwrap_or(1.0) * req.scaling.factor;
    if let (Some(dir), true) = (&req.save_error_maps, i < req.error_maps) {
        let path = dir.join(format!("{i:04}.png"));
        save_error_map(outputs, &path, rgb, frame, scale)?;
    }
    if req.moving_masks {
        let mask = moving_mask(frames, i, gw, gh)?;
        scores.add_regions(frame, &mask, protocol, scale);
    }
    scores.ratios.extend(r.ratio);
    scores.frames.push(r.metrics);
    Ok(())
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
pub(super) struct FrameMaps<'a> {
    pub(super) gt: &'a [f32],
    pub(super) depth: &'a [f32],
    pub(super) size: (usize, usize),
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
    let mut m = mul(&invert_rigid(&lookup), &current);
    for row in m.iter_mut().take(3) {
        row[3] *= scale;
    }
    Ok(manydepth::geometry::matrix_tensor(&m, 1, device))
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
