//! Depth from one frame and, when there is one, the frame before it.

use burn::tensor::Tensor;
use image::RgbImage;

use crate::error::{Error, IntrinsicsProblem, Result};
use crate::geometry::{chain_poses, invert4, matrix_tensor, DepthRange, Intrinsics};
use crate::image::{resize_lanczos, to_tensor};
use crate::model::matching_encoder::{Lookup, MatchingIntrinsics, MatchingOutput};
use crate::model::{pose_matrix, ManyDepth};

/// What the cost volume is built from.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::IntoStaticStr,
    strum::VariantNames,
)]
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
pub enum Mode {
    /// The previous frame, with the estimated pose.
    Multi,
    /// No lookup frame: the cost volume is zero (single-frame depth).
    Mono,
    /// The current frame matched against itself (a static camera).
    Static,
}

/// A frame before the current one, as [`ManyDepth::predict_frames`] takes it.
#[derive(Debug, Clone)]
pub struct PastFrame {
    /// The image at the network's size, `[batch, 3, height, width]` in [0, 1].
    pub image: Tensor<4>,
    /// Its layer-1 features where already computed (a stream keeps them from the frame's own
    /// prediction), `[batch, C1, height / 4, width / 4]`.
    pub features: Option<Tensor<4>>,
    /// Maps its points into the frame before it (its own prediction's pose), where known: the
    /// link that chains the poses of several matching frames, `[batch, 4, 4]`.
    pub to_previous: Option<Tensor<3>>,
    /// Where the camera's motion is known (odometry, ground truth): the transform of the
    /// current frame's points into this frame's camera, used instead of the pose network's
    /// estimate, `[batch, 4, 4]`.
    pub pose: Option<Tensor<3>>,
}

impl PastFrame {
    /// A past frame known only by its image.
    pub fn image(image: Tensor<4>) -> Self {
        Self {
            image,
            features: None,
            to_previous: None,
            pose: None,
        }
    }
}

/// The pose network's outputs for (source, target).
#[derive(Debug, Clone)]
pub struct PoseTrace {
    /// Axis-angle rotations, `[batch, 2, 1, 3]` (the first is used).
    pub axisangle: Tensor<4>,
    /// Translations, `[batch, 2, 1, 3]`.
    pub translation: Tensor<4>,
    /// Maps target-frame points into the source frame, `[batch, 4, 4]`.
    pub cam_t_cam: Tensor<3>,
}

/// One prediction and what led to it.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// The mode the cost volume was built in.
    pub mode: Mode,
    /// Sigmoid disparity at full, 1/2, 1/4 and 1/8 of the network resolution,
    /// `[batch, 1, h, w]` each.
    pub disp: [Tensor<4>; 4],
    /// Depth of `disp[0]` in [0.1, 100] (network units: scale for metres),
    /// `[batch, 1, height, width]`.
    pub depth: Tensor<4>,
    /// The encoder's features and the cost volume.
    pub matching: MatchingOutput,
    /// The pose network's outputs, where it ran.
    pub pose: Option<PoseTrace>,
}

impl Prediction {
    /// Whether some sample's disparity is the same everywhere (within a millionth of its
    /// value): what a collapsed or broken network predicts, which no real scene gives.
    pub fn is_constant(&self) -> bool {
        let d = self.disp[0].clone();
        let [b, _, _, _] = d.dims();
        let flat = d.reshape([b as i32, -1]);
        let spread = flat.clone().max_dim(1) - flat.clone().min_dim(1);
        let scale = flat.abs().max_dim(1).add_scalar(1e-12);
        let relative = to_vec(spread / scale);
        relative.iter().any(|&r| r < 1e-6)
    }
}

impl ManyDepth {
    /// K and its inverse at the cost volume's resolution (a quarter of the network's).
    ///
    /// # Shapes
    /// - output: `[batch, 4, 4]` each
    pub fn matching_intrinsics(
        &self,
        intrinsics: &Intrinsics,
        batch: usize,
    ) -> Result<MatchingIntrinsics> {
        let k = intrinsics.scaled(
            (self.config.width / 4) as f64,
            (self.config.height / 4) as f64,
        );
        let inv = invert4(k).ok_or(Error::Intrinsics {
            path: None,
            problem: IntrinsicsProblem::Singular,
        })?;
        Ok(MatchingIntrinsics {
            k: matrix_tensor(&k, batch, &self.device),
            inv_k: matrix_tensor(&inv, batch, &self.device),
        })
    }

    /// The pose network on (source, target): cam_T_cam maps target points into the source.
    /// An error for a model loaded without its pose network.
    ///
    /// # Shapes
    /// - `source`, `target`: `[batch, 3, height, width]` in [0, 1]
    pub fn pose_trace(&self, source: Tensor<4>, target: Tensor<4>) -> Result<PoseTrace> {
        let pose = self.pose.as_ref().ok_or(Error::Invalid {
            what: "pose network",
            problem: "the model was loaded without it (pose_encoder, pose): only mono mode works"
                .into(),
        })?;
        let out = pose.forward(source, target);
        let cam_t_cam = pose_matrix(&out, true);
        Ok(PoseTrace {
            axisangle: out.axisangle,
            translation: out.translation,
            cam_t_cam,
        })
    }

    /// Depth for `target` (any size; resized as the published demo does), from `source`, the
    /// frame before it, in multi-frame mode, or in mono mode without one.
    pub fn predict(
        &self,
        target: &RgbImage,
        source: Option<&RgbImage>,
        intrinsics: &Intrinsics,
    ) -> Result<Prediction> {
        let mode = if source.is_some() {
            Mode::Multi
        } else {
            Mode::Mono
        };
        self.predict_mode(target, source, intrinsics, mode)
    }

    /// [`Self::predict`] in a given mode. Multi-frame mode needs `source`; static mode
    /// without one takes the target as every input, as the published static evaluation does.
    pub fn predict_mode(
        &self,
        target: &RgbImage,
        source: Option<&RgbImage>,
        intrinsics: &Intrinsics,
        mode: Mode,
    ) -> Result<Prediction> {
        check_frame_size(target.dimensions())?;
        if let Some(src) = source {
            check_frame_size(src.dimensions())?;
            check_pair_sizes(src.dimensions(), target.dimensions())?;
        }
        let prep = |img: &RgbImage| self.prepare(img);
        let target = prep(target);
        let source = source.map(prep);
        let k = self.matching_intrinsics(intrinsics, 1)?;
        self.predict_tensors(target, source, &k, mode)
    }

    /// An image resized to the network's input (Pillow's Lanczos) as a tensor on the model's
    /// device.
    ///
    /// # Shapes
    /// - output: `[1, 3, height, width]`
    pub fn prepare(&self, image: &RgbImage) -> Tensor<4> {
        let (w, h) = (self.config.width as u32, self.config.height as u32);
        to_tensor(&resize_lanczos(image, w, h), &self.device)
    }

    /// Predicts depth for `target` using `source`, the frame before it, as `mode` says:
    /// [`Self::predict_frames`] with at most one past frame.
    ///
    /// # Shapes
    /// - `target`, `source`: `[batch, 3, height, width]` in [0, 1], the network's size
    /// - `intrinsics`: `[batch, 4, 4]` at a quarter of it
    pub fn predict_tensors(
        &self,
        target: Tensor<4>,
        source: Option<Tensor<4>>,
        intrinsics: &MatchingIntrinsics,
        mode: Mode,
    ) -> Result<Prediction> {
        if mode == Mode::Multi && source.is_none() {
            return Err(Error::NeedsSource(mode));
        }
        let past: Vec<PastFrame> = source.into_iter().map(PastFrame::image).collect();
        self.predict_frames(target, &past, 1, intrinsics, mode)
    }

    /// The inference core every caller goes through (one prediction, a stream, evaluation):
    /// depth for `target` matched, as `mode` says, against up to `matching_frames` of `past`
    /// (newest first).
    ///
    /// - Mono: no cost volume.
    /// - Static: `target` against itself, with the pose the network gives for `past[0]` and
    ///   `target` (or for `target` twice, without a past frame), as the published static
    ///   evaluation does.
    /// - Multi: `past[0]` with the estimated pose; further frames with their poses chained
    ///   through each frame's `to_previous`. Without a past frame it falls back to mono.
    ///
    /// The pose network and the feature extraction are independent, so they run side by side
    /// (the CPU backend keeps about one core busy per graph).
    ///
    /// # Shapes
    /// - `target`, each past image: `[batch, 3, height, width]` in [0, 1], the network's size
    /// - past features: `[batch, C1, height / 4, width / 4]`
    /// - `intrinsics`: `[batch, 4, 4]` at a quarter of the network's size
    pub fn predict_frames(
        &self,
        target: Tensor<4>,
        past: &[PastFrame],
        matching_frames: usize,
        intrinsics: &MatchingIntrinsics,
        mode: Mode,
    ) -> Result<Prediction> {
        let [b, _, _, _] = target.dims();
        let image_shape = vec![b, 3, self.config.height, self.config.width];
        check_shape("the target", target.dims().to_vec(), &image_shape)?;
        for frame in past {
            check_shape("a past frame", frame.image.dims().to_vec(), &image_shape)?;
        }
        check_shape("K", intrinsics.k.dims().to_vec(), &[b, 4, 4])?;
        check_shape("inverse K", intrinsics.inv_k.dims().to_vec(), &[b, 4, 4])?;
        let mode = match (mode, past.first()) {
            (Mode::Multi, None) => Mode::Mono,
            (m, _) => m,
        };
        let matched = &past[..past.len().min(matching_frames.max(1))];
        let known = past
            .first()
            .and_then(|f| f.pose.clone())
            .filter(|_| mode == Mode::Multi);
        let pose_source = match (mode, &known) {
            (Mode::Mono, _) | (_, Some(_)) => None,
            _ => Some(past.first().map_or(&target, |f| &f.image)),
        };
        let features = |frame: &PastFrame| {
            frame
                .features
                .clone()
                .unwrap_or_else(|| self.encoder.extract(frame.image.clone()).1)
        };
        let (pose, ((f0, f1), lookup_features)) = rayon::join(
            || pose_source.map(|src| self.pose_trace(src.clone(), target.clone())),
            || {
                let current = self.encoder.extract(target.clone());
                let lookup = match mode {
                    Mode::Multi => matched.iter().map(features).collect(),
                    _ => vec![],
                };
                (current, lookup)
            },
        );
        let pose = pose.transpose()?;
        let cam_t_cam = known.or_else(|| pose.as_ref().map(|p| p.cam_t_cam.clone()));
        let lookup = cam_t_cam.map(|p| match mode {
            // In static mode the lookup frame is the target itself, whose features are at hand.
            Mode::Static => Lookup::new(vec![f1.clone()], vec![p]),
            _ => {
                let steps = matched[..matched.len() - 1]
                    .iter()
                    .map_while(|f| f.to_previous.clone());
                Lookup::new(lookup_features, chain_poses(p, steps))
            }
        });
        let bins = self.config.depth_bins();
        let matching = self
            .encoder
            .match_and_encode(f0, f1, lookup, intrinsics, &bins);
        Ok(self.decode(mode, matching, pose))
    }

    /// The depth decoder on the encoder's output.
    pub(crate) fn decode(
        &self,
        mode: Mode,
        matching: MatchingOutput,
        pose: Option<PoseTrace>,
    ) -> Prediction {
        let disp = self.depth.forward(&matching.features);
        let (_, depth) = DepthRange::OUTPUT.disp_to_depth(disp[0].clone());
        Prediction {
            mode,
            disp,
            depth,
            matching,
            pose,
        }
    }
}

fn check_shape(what: &'static str, found: Vec<usize>, expected: &[usize]) -> Result<()> {
    if found != expected {
        return Err(Error::InputShape {
            what,
            found,
            expected: expected.to_vec(),
        });
    }
    Ok(())
}

/// Peak memory of a multi-frame prediction at `width` x `height` with `bins` planes and a batch
/// of `batch`: the activations (about 1.7 kB per input pixel, measured at 640x192) and the cost
/// volume with its masks, plus the networks (~0.2 GB).
pub fn inference_memory(width: usize, height: usize, bins: usize, batch: usize) -> u64 {
    let pixels = (width * height * batch) as u64;
    let volume = (width / 4 * (height / 4) * bins * batch) as u64 * 4 * 4;
    pixels * 1_700 + volume + 200_000_000
}

/// The smallest frame side depth is predicted from: below it a frame holds too little to
/// resize from (every front end applies this rule).
pub(crate) const MIN_FRAME_SIDE: u32 = 16;

/// Refuses a frame with a side under [`MIN_FRAME_SIDE`] pixels.
pub fn check_frame_size((width, height): (u32, u32)) -> Result<()> {
    if width.min(height) < MIN_FRAME_SIDE {
        return Err(Error::Invalid {
            what: "the frame",
            problem: format!(
                "{width}x{height} pixels, too small to predict depth from (at least \
                 {MIN_FRAME_SIDE}x{MIN_FRAME_SIDE})"
            ),
        });
    }
    Ok(())
}

/// Frames of one sequence share a camera, so their sizes should agree. Both are resized to the
/// network's size independently (as the published demo does), so a few pixels of difference
/// from cropping are accepted; anything more means the frames do not belong together.
pub fn check_pair_sizes(source: (u32, u32), target: (u32, u32)) -> Result<()> {
    let close = |a: u32, b: u32| (a as f64 - b as f64).abs() <= 0.05 * a.max(b) as f64;
    if !(close(source.0, target.0) && close(source.1, target.1)) {
        return Err(Error::FrameSizes {
            previous: source,
            target,
        });
    }
    Ok(())
}

/// A tensor's values as a flat f32 vector (read back from its device).
pub fn to_vec<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("converted to f32")
}
