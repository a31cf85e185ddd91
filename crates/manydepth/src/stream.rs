//! Online depth for a video: frames arrive one at a time and each costs one feature extraction,
//! one pose pass and one cost volume, because the lookup features of frame t are those frame
//! t - stride already computed.

use std::collections::VecDeque;

use burn::tensor::Tensor;

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::model::matching_encoder::MatchingIntrinsics;
use crate::model::ManyDepth;
use crate::predict::{Mode, Prediction};

/// How a stream matches frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamOptions {
    /// Previous frames matched in the cost volume (the published models use 1).
    pub matching_frames: usize,
    /// The lookup frame of frame t is t - stride (skip frames of fast video to reach the
    /// ~10 fps motion KITTI-trained models expect).
    pub stride: usize,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            matching_frames: 1,
            stride: 1,
        }
    }
}

/// What is kept of a frame for the frames after it.
struct Remembered {
    image: Tensor<4>,
    /// Layer-1 features, the cost volume's lookup input.
    f1: Tensor<4>,
    /// Maps this frame's points into its stride-predecessor's camera (None: it had none).
    to_previous: Option<Tensor<3>>,
}

/// A stateful predictor over a sequence of frames of the network's size.
pub struct DepthStream<'m> {
    model: &'m ManyDepth,
    intrinsics: MatchingIntrinsics,
    bins: Vec<f32>,
    options: StreamOptions,
    /// The last `stride * matching_frames` frames, newest last.
    history: VecDeque<Remembered>,
}

impl<'m> DepthStream<'m> {
    /// A stream over frames of one camera with these intrinsics.
    pub fn new(
        model: &'m ManyDepth,
        intrinsics: &Intrinsics,
        options: StreamOptions,
    ) -> Result<Self> {
        let at_least_one = |what, v: usize| match v {
            0 => Err(Error::Invalid {
                what,
                problem: "must be at least 1".into(),
            }),
            _ => Ok(()),
        };
        at_least_one("matching frames", options.matching_frames)?;
        at_least_one("stride", options.stride)?;
        Ok(Self {
            model,
            intrinsics: model.matching_intrinsics(intrinsics, 1)?,
            bins: model.config.depth_bins(),
            options,
            history: VecDeque::new(),
        })
    }

    /// Forgets the past (a cut in the video): the next frame is predicted in mono mode.
    pub fn reset(&mut self) {
        self.history.clear();
    }

    /// The frame `k` strides back (k >= 1), if the stream has seen it.
    fn back(&self, k: usize) -> Option<&Remembered> {
        let offset = k * self.options.stride;
        (offset <= self.history.len()).then(|| &self.history[self.history.len() - offset])
    }

    /// Predicts depth for the next frame, an image of any size (resized as the published demo
    /// does); see [`Self::push`].
    pub fn push_image(
        &mut self,
        image: &image::RgbImage,
        mode: Option<Mode>,
    ) -> Result<Prediction> {
        let tensor = self.model.prepare(image);
        self.push(tensor, mode)
    }

    /// Predicts depth for the next frame; `mode` overrides multi-frame matching for this frame
    /// (mono: ignore the past; static: match the frame against itself). The first frame, and
    /// the first after [`Self::reset`], are predicted in mono mode.
    ///
    /// # Shapes
    /// - `image`: `[1, 3, height, width]` in [0, 1], the network's size
    pub fn push(&mut self, image: Tensor<4>, mode: Option<Mode>) -> Result<Prediction> {
        let model = self.model;
        let expected = [1, 3, model.config.height, model.config.width];
        if image.dims() != expected {
            return Err(Error::InputShape {
                what: "the frame",
                found: image.dims().to_vec(),
                expected: expected.to_vec(),
            });
        }
        let mode = mode.unwrap_or(Mode::Multi);
        let previous = self.back(1).map(|p| p.image.clone());
        let ((f0, f1), pose) = rayon::join(
            || model.encoder.extract(image.clone()),
            || previous.map(|p| model.pose_trace(p, image.clone())),
        );
        let to_previous = pose.as_ref().map(|p| p.cam_t_cam.clone());

        let lookup = match (mode, &to_previous) {
            (Mode::Mono, _) | (_, None) => None,
            (Mode::Static, Some(t)) => Some((
                f1.clone().unsqueeze_dim::<5>(1),
                t.clone().unsqueeze_dim::<4>(1),
            )),
            (Mode::Multi, Some(t)) => {
                // Chain poses back through the history: T(0 -> -k) = T(-(k-1) -> -k) · T(0 -> -(k-1)).
                let mut feats = vec![];
                let mut poses = vec![];
                let mut pose = t.clone();
                for k in 1..=self.options.matching_frames {
                    let Some(frame) = self.back(k) else { break };
                    if k > 1 {
                        let Some(step) = &self.back(k - 1).and_then(|f| f.to_previous.clone())
                        else {
                            break;
                        };
                        pose = step.clone().matmul(pose);
                    }
                    feats.push(frame.f1.clone().unsqueeze_dim::<5>(1));
                    poses.push(pose.clone().unsqueeze_dim::<4>(1));
                }
                Some((Tensor::cat(feats, 1), Tensor::cat(poses, 1)))
            }
        };
        let matching =
            model
                .encoder
                .match_and_encode(f0, f1.clone(), lookup, &self.intrinsics, &self.bins);
        let used = match (mode, &to_previous) {
            (_, None) => Mode::Mono,
            (m, Some(_)) => m,
        };
        let prediction = model.decode(used, matching, pose);
        self.history.push_back(Remembered {
            image,
            f1,
            to_previous,
        });
        while self.history.len() > self.options.stride * self.options.matching_frames {
            self.history.pop_front();
        }
        Ok(prediction)
    }
}
