//! Online depth for a video: frames arrive one at a time and each costs one feature extraction,
//! one pose pass and one cost volume, because the lookup features of frame t are those frame
//! t - stride already computed.

use std::borrow::Borrow;
use std::collections::VecDeque;

use burn::tensor::Tensor;

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::model::matching_encoder::MatchingIntrinsics;
use crate::model::ManyDepth;
use crate::predict::{check_frame_size, check_pair_sizes, Mode, PastFrame, Prediction};

/// How a stream matches frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamOptions {
    /// Previous frames matched in the cost volume (the published models use 1).
    pub matching_frames: usize,
    /// The lookup frame of frame t is t - stride (skip frames of fast video to reach the
    /// ~10 fps motion KITTI-trained models expect).
    pub stride: usize,
}

impl StreamOptions {
    /// The most previous frames a cost volume matches: each one more costs a pass of the
    /// matching encoder's first layers and a cost volume.
    pub const MAX_MATCHING_FRAMES: usize = 8;
    /// The longest stride: at 10 fps KITTI's motion, a thousand frames is a different street.
    pub const MAX_STRIDE: usize = 1000;

    /// Checks both against their bounds, naming the one out of them.
    pub fn validate(&self) -> Result<()> {
        for (what, value, max) in [
            (
                "matching frames",
                self.matching_frames,
                Self::MAX_MATCHING_FRAMES,
            ),
            ("stride", self.stride, Self::MAX_STRIDE),
        ] {
            if !(1..=max).contains(&value) {
                return Err(Error::Invalid {
                    what,
                    problem: format!("from 1 to {max}, got {value}"),
                });
            }
        }
        Ok(())
    }
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            matching_frames: 1,
            stride: 1,
        }
    }
}

/// A stateful predictor over a sequence of frames of the network's size. It holds the model by
/// any handle: a reference (`DepthStream<&ManyDepth>`) or a shared one (`Arc<ManyDepth>`).
pub struct DepthStream<M: Borrow<ManyDepth>> {
    model: M,
    intrinsics: MatchingIntrinsics,
    options: StreamOptions,
    /// The last `stride * matching_frames` frames, newest last, each with its layer-1 features
    /// and the pose into its stride-predecessor (from its own prediction).
    history: VecDeque<PastFrame>,
    /// The size of the last image pushed with [`DepthStream::push_image`]: the next must match.
    last_size: Option<(u32, u32)>,
}

impl<M: Borrow<ManyDepth>> DepthStream<M> {
    /// A stream over frames of one camera with these intrinsics.
    pub fn new(model: M, intrinsics: &Intrinsics, options: StreamOptions) -> Result<Self> {
        options.validate()?;
        Ok(Self {
            intrinsics: model.borrow().matching_intrinsics(intrinsics, 1)?,
            model,
            options,
            history: VecDeque::new(),
            last_size: None,
        })
    }

    /// Forgets the past (a cut in the video): the next frame is predicted in mono mode.
    pub fn reset(&mut self) {
        self.history.clear();
        self.last_size = None;
    }

    /// The frames 1, 2, ... strides back that the stream has seen, newest first.
    fn past(&self) -> Vec<PastFrame> {
        let stride = self.options.stride;
        (1..=self.options.matching_frames)
            .map_while(|k| {
                let offset = k * stride;
                (offset <= self.history.len())
                    .then(|| self.history[self.history.len() - offset].clone())
            })
            .collect()
    }

    /// Predicts depth for the next frame, an image of any size (resized as the published demo
    /// does) and of the size of the frames before it; see [`Self::push`].
    pub fn push_image(
        &mut self,
        image: &image::RgbImage,
        mode: Option<Mode>,
    ) -> Result<Prediction> {
        check_frame_size(image.dimensions())?;
        if let (Some(previous), false) = (self.last_size, self.history.is_empty()) {
            check_pair_sizes(previous, image.dimensions())?;
        }
        let tensor = self.model.borrow().prepare(image);
        let prediction = self.push(tensor, mode)?;
        self.last_size = Some(image.dimensions());
        Ok(prediction)
    }

    /// Predicts depth for the next frame; `mode` overrides multi-frame matching for this frame
    /// (mono: ignore the past; static: match the frame against itself). The first frame, and
    /// the first after [`Self::reset`], are predicted in mono mode.
    ///
    /// # Shapes
    /// - `image`: `[1, 3, height, width]` in [0, 1], the network's size
    pub fn push(&mut self, image: Tensor<4>, mode: Option<Mode>) -> Result<Prediction> {
        let model = self.model.borrow();
        let config = model.config();
        let expected = [1, 3, config.height, config.width];
        if image.dims() != expected {
            return Err(Error::InputShape {
                what: "the frame",
                found: image.dims().to_vec(),
                expected: expected.to_vec(),
            });
        }
        let past = self.past();
        // Without a past frame there is nothing to match, in any mode.
        let mode = match past.is_empty() {
            true => Mode::Mono,
            false => mode.unwrap_or(Mode::Multi),
        };
        let mut prediction = model.predict_frames(
            image.clone(),
            &past,
            self.options.matching_frames,
            &self.intrinsics,
            mode,
        )?;
        // A frame predicted in mono mode still links the chain of poses for the frames after it.
        if let (None, Some(previous), Some(_)) = (&prediction.pose, past.first(), model.pose()) {
            prediction.pose = Some(model.pose_trace(previous.image.clone(), image.clone())?);
        }
        self.history.push_back(PastFrame {
            image,
            features: Some(prediction.matching.features[1].clone()),
            to_previous: prediction.pose.as_ref().map(|p| p.cam_t_cam.clone()),
            pose: None,
        });
        while self.history.len() > self.options.stride * self.options.matching_frames {
            self.history.pop_front();
        }
        Ok(prediction)
    }
}
