//! Test-time refinement (the paper's "+TTR"): before predicting a frame, a few steps of the
//! self-supervised loss on it and its neighbours update the depth and pose encoders; the
//! weights are restored at the start of each sequence. Frames come from any [`FrameSource`],
//! so every benchmark split and a user's own video can be refined.

use std::sync::Arc;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Device;
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::{ManyDepth, ModelConfig, ModelParts};

use crate::data::batch::TruthNeeds;
use crate::data::dataset::{FrameSource, Loader};
use crate::error::{Error, Result};
use crate::optim::Adam;
use crate::step::{MatchingAugmentation, StepConfig, StepContext, TrainModels};

/// Refines a model on each frame before it is predicted.
pub struct Refiner {
    initial: TrainModels,
    current: TrainModels,
    config: ModelConfig,
    sequence: Option<String>,
    steps: usize,
    learning_rate: f64,
    /// The refined networks without autodiff, as the last frame left them.
    model: Option<ManyDepth>,
    device: Device,
}

impl Refiner {
    /// Loads the model folder (with its teacher, which supervises the pose network) for
    /// training on `device`.
    pub fn new(
        model_dir: &std::path::Path,
        steps: usize,
        learning_rate: f64,
        device: &Device,
    ) -> Result<Self> {
        let device = device.clone().autodiff();
        let options = LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        };
        let m = load_model(model_dir, options, &device)?;
        let config = *m.config();
        let initial = TrainModels::from_model(m).ok_or_else(|| {
            Error::file(
                model_dir,
                "test-time refinement needs the teacher (mono_encoder, mono_depth)",
            )
        })?;
        Ok(Self {
            current: initial.clone(),
            initial,
            config,
            sequence: None,
            steps,
            learning_rate,
            model: None,
            device,
        })
    }

    /// Refines on sample `i` of `frames` (with its previous and, when present, next frame)
    /// and returns the model to predict it with; the first sample of a sequence starts from
    /// the loaded weights again. A sample without a previous frame is predicted with the
    /// weights as they are.
    pub fn refine(&mut self, frames: &Arc<dyn FrameSource>, i: usize) -> Result<&ManyDepth> {
        let sequence = frames.sequence(i);
        if self.sequence.as_ref() != Some(&sequence) {
            self.current = self.initial.clone();
            self.sequence = Some(sequence);
            self.model = None;
        }
        if frames.has_frame(i, -1) {
            let mut ids = vec![0, -1];
            if frames.has_frame(i, 1) {
                ids.push(1);
            }
            self.steps_on(frames, i, &ids)?;
            self.model = None;
        }
        let model = match self.model.take() {
            Some(model) => model,
            None => {
                let c = &self.current;
                let encoder = c.encoder.valid();
                let device = encoder.devices().into_iter().next().unwrap_or_default();
                ManyDepth::from_parts(ModelParts {
                    config: self.config,
                    encoder,
                    depth: c.depth.valid(),
                    pose: Some(c.pose.valid()),
                    mono: None,
                    device,
                })?
            }
        };
        Ok(self.model.insert(model))
    }

    fn steps_on(&mut self, frames: &Arc<dyn FrameSource>, i: usize, ids: &[i32]) -> Result<()> {
        let config = self.config;
        let loader = Loader {
            source: frames.clone(),
            width: config.width,
            height: config.height,
            loss_ids: ids.to_vec(),
            matching_only_ids: vec![],
            augment: false,
            truth: TruthNeeds::default(),
        };
        let batch = loader.batch(&[i], 0, &self.device)?;
        let step_config = StepConfig {
            source_ids: ids[1..].to_vec(),
            num_depth_bins: config.num_depth_bins,
            binning: config.binning,
            ..StepConfig::default()
        };
        let augmentation = [MatchingAugmentation::None];
        let mut encoder_optim = Adam::init();
        let mut pose_optim = Adam::init();
        for step in 0..self.steps as u64 {
            let ctx = StepContext {
                config: &step_config,
                trackers: config.bins,
                train_teacher_and_pose: true,
                augmentation: &augmentation,
                noise_seeds: &[step],
            };
            let out = self.current.step(&batch, &ctx);
            let mut grads = self.current.backward(&out, 1.0);
            let enc_grads = GradientsParams::from_module(&mut grads, &self.current.encoder);
            let pose_grads = GradientsParams::from_module(&mut grads, &self.current.pose.encoder);
            let c = &mut self.current;
            c.encoder = encoder_optim.step(self.learning_rate, c.encoder.clone(), enc_grads);
            c.pose.encoder =
                pose_optim.step(self.learning_rate, c.pose.encoder.clone(), pose_grads);
        }
        Ok(())
    }
}
