//! Test-time refinement (the paper's "+TTR"): before predicting a test frame, a few steps of
//! the self-supervised loss on it and its neighbours update the depth and pose encoders; the
//! weights are restored at the start of each sequence.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Device;
use manydepth::checkpoint::{load_model, LoadOptions, Teacher};
use manydepth::{Intrinsics, ManyDepth};

use crate::data::batch::{camera_pyramid, Batch, FrameImages};
use crate::data::kitti::{KittiRaw, SplitLine};
use crate::data::{load_rgb, pyramid, pyramid_tensors};
use crate::error::{Error, Result};
use crate::optim::Adam;
use crate::step::{MatchingAugmentation, StepConfig, StepContext, TrainModels};

/// Refines a model on each test frame before it is predicted.
pub struct Refiner {
    initial: TrainModels,
    current: TrainModels,
    sequence: Option<String>,
    steps: usize,
    learning_rate: f64,
    model: ManyDepth,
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
        let plain = device.clone().without_autodiff();
        let device = device.clone().autodiff();
        let options = LoadOptions {
            teacher: Teacher::Required,
            binning: None,
        };
        let m = load_model(model_dir, options, &device)?;
        let config = m.config;
        let initial = TrainModels::from_model(m).ok_or_else(|| {
            Error::file(
                model_dir,
                "test-time refinement needs the teacher (mono_encoder, mono_depth)",
            )
        })?;
        let model = ManyDepth::new(config, false, &plain);
        Ok(Self {
            current: initial.clone(),
            initial,
            sequence: None,
            steps,
            learning_rate,
            model,
            device,
        })
    }

    /// Refines on `line` (with its previous and, when present, next frame) and returns the model
    /// to predict it with. Frames without a previous frame are predicted unrefined.
    pub fn refine(&mut self, raw: &KittiRaw, line: &SplitLine) -> Result<&ManyDepth> {
        if self.sequence.as_deref() != Some(line.folder.as_str()) {
            self.current = self.initial.clone();
            self.sequence = Some(line.folder.clone());
        }
        let prev = line.offset(-1);
        if raw.image(&prev).is_file() {
            let next = line.offset(1);
            let mut ids = vec![0, -1];
            if raw.image(&next).is_file() {
                ids.push(1);
            }
            self.steps_on(raw, line, &ids)?;
        }
        let c = &self.current;
        self.model.encoder = c.encoder.valid();
        self.model.depth = c.depth.valid();
        self.model.pose = c.pose.valid();
        Ok(&self.model)
    }

    fn steps_on(&mut self, raw: &KittiRaw, line: &SplitLine, ids: &[i32]) -> Result<()> {
        let config = self.model.config;
        let (w, h) = (config.width as u32, config.height as u32);
        let mut frames = BTreeMap::new();
        for &f in ids {
            let levels = pyramid(&load_rgb(&raw.image(&line.offset(f as i64)))?, w, h);
            let color = pyramid_tensors(&levels, &self.device);
            let color_aug = color[0].clone();
            frames.insert(f, FrameImages { color, color_aug });
        }
        let (k, inv_k) = camera_pyramid(
            &[Intrinsics::KITTI],
            config.width,
            config.height,
            &self.device,
        )?;
        let batch = Batch { frames, k, inv_k };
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
