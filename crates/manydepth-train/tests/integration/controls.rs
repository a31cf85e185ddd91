//! The controls' steps: what each trains.

use burn::tensor::{Tensor, TensorData};
use manydepth_testkit::test_device;
use manydepth_train::step::{
    grad_norms, MatchingAugmentation, StepConfig, StepContext, Supervision, TrainModels,
};
use manydepth_train::trainer::parallel::data_parallel_step;

use crate::synthetic::{batch, config, BATCH, SIZE};

#[test]
fn the_true_depth_control_trains_the_pose_network_alone() {
    let device = test_device().autodiff();
    device.seed(3);
    let models = TrainModels::new(config(), &device);
    let mut data = batch(&device);
    // A ground plane's depth below the horizon, none (the sky) above it.
    let depth: Vec<f32> = (0..BATCH * SIZE * SIZE)
        .map(|i| match (i / SIZE) % SIZE {
            y if y > SIZE / 2 => 40.0 / (y - SIZE / 2) as f32,
            _ => 0.0,
        })
        .collect();
    data.truth.depth = Some(Tensor::from_data(
        TensorData::new(depth, [BATCH, 1, SIZE, SIZE]),
        &device,
    ));
    let step = StepConfig {
        num_depth_bins: config().num_depth_bins,
        supervision: Supervision::PoseByTrueDepth { depth_scale: 0.05 },
        ..StepConfig::default()
    };
    assert!(step.truth_needs().depth, "the loader must read the depth");
    let augmentation = [MatchingAugmentation::None; BATCH];
    let seeds: Vec<u64> = (0..BATCH as u64).collect();
    let ctx = StepContext {
        config: &step,
        trackers: config().bins,
        train_teacher_and_pose: true,
        augmentation: &augmentation,
        noise_seeds: &seeds,
    };
    let out = models.step(&data, &ctx);
    let loss = out.losses.total.clone().into_scalar::<f32>();
    assert!(loss.is_finite() && loss > 0.0, "loss {loss}");
    let norms = grad_norms(&models, &models.backward(&out, 1.0));
    assert!(!norms.is_empty());
    for (name, norm) in &norms {
        assert!(
            name.starts_with("pose_encoder.") || name.starts_with("pose."),
            "{name} has a gradient"
        );
        assert!(norm.is_finite(), "{name}: {norm}");
    }
    assert!(
        norms.values().any(|&n| n > 0.0),
        "the pose network learns something"
    );
    // No teacher depth: the cost volume's range is left where it is (it once went to zeros).
    let out = data_parallel_step(&[&models], vec![data], &[ctx], false);
    assert!(out.bin_targets.is_none());
}

#[test]
fn the_frozen_teacher_and_pose_network_record_no_graph() {
    // A pass recorded for autodiff but never differentiated keeps its activations: frozen
    // networks whose passes were recorded grew a run's memory step by step until it was killed.
    let device = test_device().autodiff();
    let data = batch(&device);
    let (current, previous) = (
        data.frames[&0].color_aug.clone(),
        data.frames[&-1].color_aug.clone(),
    );
    // Whether each output of both networks' passes is part of a recorded graph.
    let tracked = |models: &TrainModels| {
        let disp = models.mono.forward(current.clone());
        let pose = models.pose.forward(previous.clone(), current.clone());
        let mut outputs = disp.to_vec();
        outputs.extend([pose.axisangle, pose.translation]);
        outputs.iter().map(Tensor::is_tracked).collect::<Vec<_>>()
    };
    let models = TrainModels::new(config(), &device);
    assert_eq!(tracked(&models), [true; 6], "before the freeze");
    let models = models.freeze_teacher_and_pose();
    assert_eq!(tracked(&models), [false; 6], "after the freeze");
}
