//! Data-parallel steps: a batch split over two devices (two flex devices here) gives the
//! single-device gradients of the whole batch where the loss separates over samples, and in
//! general the mean of the gradients of its parts.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use manydepth_testkit::test_device;
use manydepth_train::data::batch::{Batch, BatchTruth, FrameImages};
use manydepth_train::step::{MatchingAugmentation, StepConfig, StepContext, TrainModels};
use manydepth_train::trainer::parallel::{data_parallel_step, Replicas};

use crate::synthetic::{batch, config, BATCH};

/// Samples `start..start + len` of a batch.
fn part(b: &Batch, start: usize, len: usize) -> Batch {
    let cut4 = |t: &Tensor<4>| t.clone().narrow(0, start, len);
    let cut3 = |t: &Tensor<3>| t.clone().narrow(0, start, len);
    Batch {
        frames: b
            .frames
            .iter()
            .map(|(&f, images)| {
                let frame = FrameImages {
                    color: images.color.iter().map(cut4).collect(),
                    color_aug: cut4(&images.color_aug),
                };
                (f, frame)
            })
            .collect(),
        k: b.k.iter().map(cut3).collect(),
        inv_k: b.inv_k.iter().map(cut3).collect(),
        truth: BatchTruth::default(),
    }
}

/// Every parameter's gradient in `a` and `b`, compared: the largest difference relative to
/// the largest magnitude of the parameter's gradient, by parameter path.
fn compare(
    models: &TrainModels,
    a: &GradientsParams,
    b: &GradientsParams,
) -> BTreeMap<String, f32> {
    struct Compare<'a> {
        a: &'a GradientsParams,
        b: &'a GradientsParams,
        path: Vec<String>,
        out: BTreeMap<String, f32>,
    }
    impl ModuleVisitor for Compare<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let (Some(x), Some(y)) = (self.a.get::<D>(param.id), self.b.get::<D>(param.id)) else {
                assert!(
                    self.a.get::<D>(param.id).is_none() && self.b.get::<D>(param.id).is_none(),
                    "{}: a gradient on one side only",
                    self.path.join(".")
                );
                return;
            };
            let scale: f32 = x.clone().abs().max().into_scalar::<f32>().max(1e-12);
            let diff: f32 = (x - y).abs().max().into_scalar();
            self.out.insert(self.path.join("."), diff / scale);
        }
    }
    let mut v = Compare {
        a,
        b,
        path: vec![],
        out: BTreeMap::new(),
    };
    models.visit(&mut v);
    v.out
}

/// The gradients of the whole batch on one copy, and split in halves over two copies.
fn whole_and_split(
    models: &TrainModels,
    step: &StepConfig,
    device: &Device,
) -> [GradientsParams; 2] {
    let data = batch(device);
    let augmentation = [MatchingAugmentation::None; BATCH];
    let seeds: Vec<u64> = (0..BATCH as u64).collect();
    let ctx = |range: std::ops::Range<usize>| StepContext {
        config: step,
        trackers: config().bins,
        train_teacher_and_pose: true,
        augmentation: &augmentation[range.clone()],
        noise_seeds: &seeds[range],
    };
    let whole = data_parallel_step(&[models], vec![data.clone()], &[ctx(0..BATCH)], false);
    let mut replicas = Replicas::new(
        |d| TrainModels::new(config(), d),
        std::slice::from_ref(device),
    );
    let copies: Vec<&TrainModels> = std::iter::once(models)
        .chain(replicas.sync(models))
        .collect();
    let half = BATCH / 2;
    let split = data_parallel_step(
        &copies,
        vec![part(&data, 0, half), part(&data, half, half)],
        &[ctx(0..half), ctx(half..BATCH)],
        false,
    );
    [whole.grads, split.grads]
}

#[test]
fn split_gradients_equal_the_whole_batch_where_the_loss_separates() {
    let device = test_device().autodiff();
    device.seed(3);
    // BatchNorm on its running statistics and the per-pixel masks off: every term of the loss
    // is then a mean over samples, and the parts' mean is the whole batch's.
    let models = TrainModels::new(config(), &device)
        .freeze()
        .set_require_grad(true);
    let step = StepConfig {
        automasking: false,
        motion_masking: false,
        num_depth_bins: config().num_depth_bins,
        ..StepConfig::default()
    };
    let [whole, split] = whole_and_split(&models, &step, &device);
    let diffs = compare(&models, &whole, &split);
    assert!(diffs.len() > 100, "{} gradients compared", diffs.len());
    let (worst, err) = diffs.iter().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
    eprintln!("largest relative difference {err:e} ({worst})");
    assert!(*err < 1e-4, "{worst}: {err:e}");
}

#[test]
fn split_gradients_are_the_mean_of_the_parts_gradients() {
    let device = test_device().autodiff();
    device.seed(4);
    let models = TrainModels::new(config(), &device);
    let step = StepConfig {
        num_depth_bins: config().num_depth_bins,
        ..StepConfig::default()
    };
    let [_, split] = whole_and_split(&models, &step, &device);
    // Each half alone on one device, then averaged.
    let data = batch(&device);
    let augmentation = [MatchingAugmentation::None; BATCH];
    let seeds: Vec<u64> = (0..BATCH as u64).collect();
    let half = BATCH / 2;
    let mut parts = burn::optim::GradientsAccumulator::new();
    for start in [0, half] {
        let ctx = StepContext {
            config: &step,
            trackers: config().bins,
            train_teacher_and_pose: true,
            augmentation: &augmentation[start..start + half],
            noise_seeds: &seeds[start..start + half],
        };
        let out = models.step(&part(&data, start, half), &ctx);
        let grads = models.backward(&out, 0.5);
        parts.accumulate(&models, GradientsParams::from_grads(grads, &models));
    }
    let diffs = compare(&models, &parts.grads(), &split);
    let (worst, err) = diffs.iter().max_by(|a, b| a.1.total_cmp(b.1)).unwrap();
    eprintln!("largest relative difference {err:e} ({worst})");
    assert!(*err < 1e-4, "{worst}: {err:e}");
}
