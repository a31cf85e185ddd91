//! Test-time refinement (the paper's "+TTR"): before predicting a test frame, a few steps of
//! the self-supervised loss on it and its neighbours update the depth and pose encoders; the
//! weights are restored at the start of each sequence.

use std::collections::BTreeMap;

use anyhow::Result;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Device;

use crate::checkpoint::{load_model, Teacher};
use crate::data::kitti::{KittiRaw, SplitLine};
use crate::data::{pyramid, pyramid_tensors};
use crate::geometry::{invert4, matrix_tensor, Intrinsics};
use crate::image_io::load_rgb;
use crate::model::ManyDepth;
use crate::train::options::TrainOptions;
use crate::train::step::{
    Batch, FrameImages, MatchingAugmentation, StepContext, Trackers, TrainModels,
};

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
    /// Loads the model folder (with its teacher, which supervises the pose network) for training.
    pub fn new(model_dir: &std::path::Path, steps: usize, learning_rate: f64) -> Result<Self> {
        let device = Device::flex().autodiff();
        let m = load_model(model_dir, Teacher::Required, None, &device)?;
        let initial = TrainModels {
            encoder: m.encoder,
            depth: m.depth,
            pose: m.pose,
            mono: m.mono.expect("teacher required"),
        };
        let model = ManyDepth::new(m.config, false, &Device::flex());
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
        let (mut k, mut inv_k) = (vec![], vec![]);
        for s in 0..4 {
            let m =
                Intrinsics::KITTI.scaled((config.width >> s) as f64, (config.height >> s) as f64);
            k.push(matrix_tensor(&m, 1, &self.device));
            inv_k.push(matrix_tensor(
                &invert4(m).expect("KITTI K inverts"),
                1,
                &self.device,
            ));
        }
        let batch = Batch { frames, k, inv_k };
        let opts = TrainOptions {
            width: config.width,
            height: config.height,
            batch_size: 1,
            num_depth_bins: config.num_depth_bins,
            depth_binning: config.binning,
            frame_ids: ids.to_vec(),
            ..TrainOptions::default()
        };
        let augmentation = [MatchingAugmentation::None];
        let ctx = StepContext {
            options: &opts,
            trackers: Trackers {
                min_depth: config.min_depth_bin,
                max_depth: config.max_depth_bin,
            },
            train_teacher_and_pose: true,
            augmentation: &augmentation,
        };
        let mut encoder_optim = AdamConfig::new().init();
        let mut pose_optim = AdamConfig::new().init();
        for _ in 0..self.steps {
            let out = self.current.step(&batch, &ctx);
            let mut grads = out.losses.total.backward();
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
