//! Depth from one frame and, when there is one, the frame before it.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

use crate::geometry::{disp_to_depth, invert4, matrix_tensor, Intrinsics};
use crate::image_io::{
    colorize, colorize_disparity, load_rgb, resize_lanczos, save_image, to_tensor,
};
use crate::model::matching_encoder::{MatchingIntrinsics, MatchingOutput};
use crate::model::{pose_matrix, ManyDepth};
use crate::util::{to_vec, write_npy};

/// What the cost volume is built from.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The previous frame, with the estimated pose.
    Multi,
    /// No lookup frame: the cost volume is zero (single-frame depth).
    Mono,
    /// The current frame matched against itself (a static camera).
    Static,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Multi => "multi",
            Mode::Mono => "mono",
            Mode::Static => "static",
        }
    }
}

/// The pose network's outputs for (source, target).
pub struct PoseTrace {
    pub axisangle: Tensor<4>,
    pub translation: Tensor<4>,
    /// Maps target-frame points into the source frame (B,4,4).
    pub cam_t_cam: Tensor<3>,
}

pub struct Prediction {
    /// Sigmoid disparity at full, 1/2, 1/4 and 1/8 of the network resolution, (B,1,h,w).
    pub disp: [Tensor<4>; 4],
    /// Depth of `disp[0]` in [0.1, 100] (network units).
    pub depth: Tensor<4>,
    pub matching: MatchingOutput,
    pub pose: Option<PoseTrace>,
}

/// Loads the normalised-intrinsics JSON of the published demo: a 3x3 array of arrays.
pub fn load_intrinsics(path: &Path) -> Result<Intrinsics> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read intrinsics", path.display()))?;
    let k: [[f64; 3]; 3] = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: intrinsics must be a 3x3 JSON array of numbers",
            path.display()
        )
    })?;
    let intrinsics = Intrinsics { k };
    if k.iter().flatten().any(|v| !v.is_finite()) || invert4(intrinsics.scaled(1.0, 1.0)).is_none()
    {
        bail!(
            "{}: the intrinsics matrix is not invertible",
            path.display()
        );
    }
    Ok(intrinsics)
}

impl ManyDepth {
    /// K and its inverse at the cost volume's resolution (a quarter of the network's).
    pub fn matching_intrinsics(
        &self,
        intrinsics: &Intrinsics,
        batch: usize,
        device: &Device,
    ) -> Result<MatchingIntrinsics> {
        let k = intrinsics.scaled(
            (self.config.width / 4) as f64,
            (self.config.height / 4) as f64,
        );
        let inv = invert4(k).context("the intrinsics matrix is not invertible")?;
        Ok(MatchingIntrinsics {
            k: matrix_tensor(&k, batch, device),
            inv_k: matrix_tensor(&inv, batch, device),
        })
    }

    /// The pose network on (source, target): cam_T_cam maps target points into the source.
    pub fn pose_trace(&self, source: Tensor<4>, target: Tensor<4>) -> PoseTrace {
        let out = self.pose.forward(source, target);
        let cam_t_cam = pose_matrix(&out, true);
        PoseTrace {
            axisangle: out.axisangle,
            translation: out.translation,
            cam_t_cam,
        }
    }

    /// Predicts depth for `target` (B,3,H,W in [0,1], the network's size) using `source`, the
    /// frame before it, as `mode` says. Without a source only mono mode is possible.
    ///
    /// The pose network and the feature extraction are independent, so they run side by side
    /// (the CPU backend keeps about one core busy per graph).
    pub fn predict(
        &self,
        target: Tensor<4>,
        source: Option<Tensor<4>>,
        intrinsics: &MatchingIntrinsics,
        mode: Mode,
    ) -> Prediction {
        let source = source.filter(|_| mode != Mode::Mono);
        let (pose, ((f0, f1), source_f1)) = match &source {
            None => (None, (self.encoder.extract(target.clone()), None)),
            Some(src) => rayon::join(
                || Some(self.pose_trace(src.clone(), target.clone())),
                || {
                    let current = self.encoder.extract(target.clone());
                    let lookup = (mode == Mode::Multi).then(|| self.encoder.extract(src.clone()).1);
                    (current, lookup)
                },
            ),
        };
        // In static mode the lookup frame is the target itself, whose features are at hand.
        let lookup = pose.as_ref().map(|p| {
            let feats = source_f1.unwrap_or_else(|| f1.clone());
            (
                feats.unsqueeze_dim::<5>(1),
                p.cam_t_cam.clone().unsqueeze_dim::<4>(1),
            )
        });
        let bins = self.config.depth_bins();
        let matching = self
            .encoder
            .match_and_encode(f0, f1, lookup, intrinsics, &bins);
        let disp = self.depth.forward(&matching.features);
        let (_, depth) = disp_to_depth(disp[0].clone(), 0.1, 100.0);
        Prediction {
            disp,
            depth,
            matching,
            pose,
        }
    }
}

/// Bilinear (half-pixel) resize of a (B,C,h,w) map, as `F.interpolate(align_corners=False)`.
pub fn resize_bilinear(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size([height, width]),
    )
}

/// Frames of one sequence share a camera, so their sizes should agree. Both are resized to the
/// network's size independently (as the published demo does), so a few pixels of difference
/// from cropping are accepted; anything more means the frames do not belong together.
pub fn check_pair_sizes(source: (u32, u32), target: (u32, u32)) -> Result<()> {
    let close = |a: u32, b: u32| (a as f64 - b as f64).abs() <= 0.05 * a.max(b) as f64;
    if !(close(source.0, target.0) && close(source.1, target.1)) {
        bail!(
            "frame sizes differ: {}x{} and {}x{} (more than 5%)",
            source.0,
            source.1,
            target.0,
            target.1
        );
    }
    Ok(())
}

/// What `manydepth infer` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct InferRequest {
    /// Model folder (the official .pth files, or one written by `manydepth train`).
    #[arg(long)]
    pub model: PathBuf,
    /// The frame to predict depth for.
    #[arg(long)]
    pub target: PathBuf,
    /// The previous frame (without it, mono mode).
    #[arg(long)]
    pub source: Option<PathBuf>,
    /// Normalised intrinsics: a 3x3 JSON array, as the published demo's.
    #[arg(long)]
    pub intrinsics: PathBuf,
    #[arg(long, value_enum, default_value_t = Mode::Multi)]
    pub mode: Mode,
    /// Output folder.
    #[arg(long, default_value = ".")]
    pub out: PathBuf,
}

/// Runs one prediction and writes `<name>_disp_<mode>.npy` (network resolution, as the published
/// demo), `<name>_depth_<mode>.npy`, and colour images of the disparity at the input's size and
/// of the cost-volume argmin. Everything is checked before anything is written.
pub fn run_infer(req: &InferRequest, device: &Device) -> Result<Vec<PathBuf>> {
    let target_img = load_rgb(&req.target)?;
    let source_img = req.source.as_deref().map(load_rgb).transpose()?;
    if let (Some(src), Some(path)) = (&source_img, &req.source) {
        check_pair_sizes(src.dimensions(), target_img.dimensions())
            .with_context(|| format!("{} vs {}", path.display(), req.target.display()))?;
    }
    let intrinsics = load_intrinsics(&req.intrinsics)?;
    let model =
        crate::checkpoint::load_model(&req.model, crate::checkpoint::Teacher::Skip, None, device)?;
    let mode = if source_img.is_none() {
        Mode::Mono
    } else {
        req.mode
    };

    let (w, h) = (model.config.width as u32, model.config.height as u32);
    let prep = |img: &image::RgbImage| to_tensor(&resize_lanczos(img, w, h), device);
    let target = prep(&target_img);
    let source = source_img.as_ref().map(prep);
    let k = model.matching_intrinsics(&intrinsics, 1, device)?;
    let pred = model.predict(target, source, &k, mode);

    let (ow, oh) = target_img.dimensions();
    let name = req
        .target
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "frame".into());
    let out = |suffix: &str| req.out.join(format!("{name}_{suffix}_{}", mode.name()));
    let disp_full = to_vec(resize_bilinear(
        pred.disp[0].clone(),
        oh as usize,
        ow as usize,
    ));
    let lowest = pred.matching.lowest_cost.clone().unsqueeze_dim::<4>(1);
    let argmin_full = to_vec(resize_bilinear(lowest, oh as usize, ow as usize));
    let bins = model.config.depth_bins();
    let (lo, hi) = (1.0 / bins[bins.len() - 1], 1.0 / bins[0]);

    let files = vec![
        out("disp").with_extension("npy"),
        out("depth").with_extension("npy"),
        out("disp").with_extension("png"),
        out("cost_argmin").with_extension("png"),
    ];
    std::fs::create_dir_all(&req.out).with_context(|| format!("creating {}", req.out.display()))?;
    write_npy(&files[0], pred.disp[0].clone())?;
    write_npy(&files[1], pred.depth)?;
    save_image(&colorize_disparity(&disp_full, ow, oh), &files[2])?;
    save_image(
        &colorize(&argmin_full, ow, oh, lo, hi, colorous::MAGMA),
        &files[3],
    )?;
    Ok(files)
}
