//! `video --ttr-steps`: the paper's test-time refinement on a user's own footage. Each frame is
//! predicted by networks refined on it and its neighbours; the refinement carries on through
//! the sequence, as it does within a benchmark sequence.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Result;
use manydepth::{Device, Intrinsics, Mode, PastFrame, Prediction, Tensor};
use manydepth_train::data::dataset::{FrameSource, VideoFolderSource};
use manydepth_train::eval::ttr::Refiner;

use crate::video::{FramePredictor, VideoArgs};

/// The learning rate of the refinement, as in evaluation.
const LEARNING_RATE: f64 = 1e-4;

/// Predicts each frame with networks refined on it first.
pub struct Refined {
    refiner: Refiner,
    frames: Arc<dyn FrameSource>,
    intrinsics: Intrinsics,
    stride: usize,
    mode: Option<Mode>,
    /// The last `stride` frames at the network's size, newest last.
    history: VecDeque<Tensor<4>>,
}

impl Refined {
    /// Refinement of `steps` per frame over the sequence `frames`.
    pub fn new(
        req: &VideoArgs,
        frames: &[PathBuf],
        intrinsics: Intrinsics,
        steps: usize,
        device: &Device,
    ) -> Result<Self> {
        let source = VideoFolderSource {
            frames: frames.to_vec(),
            stride: req.stride,
            intrinsics,
            // Sample i is frame i: the refinement uses whichever neighbours exist.
            reach: 0,
        };
        Ok(Self {
            refiner: Refiner::new(&req.model, steps, LEARNING_RATE, device)?,
            frames: Arc::new(source),
            intrinsics,
            stride: req.stride,
            mode: req.mode,
            history: VecDeque::new(),
        })
    }
}

impl FramePredictor for Refined {
    fn next(&mut self, index: usize, frame: Tensor<4>) -> Result<Prediction> {
        let model = self.refiner.refine(&self.frames, index)?;
        let k = model.matching_intrinsics(&self.intrinsics, 1)?;
        // The refined encoder makes the kept features of earlier frames stale: the lookup frame
        // is encoded again.
        let past: Vec<PastFrame> = match self.history.len() == self.stride {
            true => vec![PastFrame::image(self.history[0].clone())],
            false => vec![],
        };
        let mode = match past.is_empty() {
            true => Mode::Mono,
            false => self.mode.unwrap_or(Mode::Multi),
        };
        let prediction = model.predict_frames(frame.clone(), &past, 1, &k, mode)?;
        self.history.push_back(frame);
        if self.history.len() > self.stride {
            self.history.pop_front();
        }
        Ok(prediction)
    }
}
