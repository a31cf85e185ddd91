//! A whole training step on the device `MANYDEPTH_DEVICE` names (e.g. `wgpu`, which Mesa's
//! lavapipe runs on a CPU) against the same step on flex: the GPU path of every training op
//! (the cost volume, grid sampling, SSIM, the networks and their backward passes) at a size that
//! lavapipe runs in seconds. Without such a device the comparison is flex against itself.

use burn::module::Module;
use manydepth_testkit::test_device;
use manydepth_train::step::{
    grad_norms, MatchingAugmentation, StepConfig, StepContext, StepOutputs, TrainModels,
};

use crate::parity_train::relative_errors;
use crate::synthetic::{batch, config, BATCH};

fn total(out: &StepOutputs) -> f64 {
    out.losses.total.clone().into_scalar::<f32>() as f64
}

#[test]
fn a_training_step_on_the_device_matches_the_cpu() {
    let cpu = manydepth::DeviceSpec::Cpu.open().unwrap().autodiff();
    let device = test_device().autodiff();
    cpu.seed(5);
    let on_cpu = TrainModels::new(config(), &cpu);
    let on_device = on_cpu.clone().fork(&device);
    // Automasking breaks ties with random noise drawn on each device: off, so that both steps
    // see the same inputs.
    let step = StepConfig {
        automasking: false,
        num_depth_bins: config().num_depth_bins,
        ..StepConfig::default()
    };
    let augmentation = [MatchingAugmentation::None; BATCH];
    let seeds: Vec<u64> = (0..BATCH as u64).collect();
    let ctx = StepContext {
        config: &step,
        trackers: config().bins,
        train_teacher_and_pose: true,
        augmentation: &augmentation,
        noise_seeds: &seeds,
    };
    let run = |models: &TrainModels, device| {
        let out = models.step(&batch(device), &ctx);
        let norms = grad_norms(models, &models.backward(&out, 1.0));
        (total(&out), norms)
    };
    let (cpu_loss, cpu_norms) = run(&on_cpu, &cpu);
    let (loss, norms) = run(&on_device, &device);
    let loss_err = (loss - cpu_loss).abs() / cpu_loss.abs();
    eprintln!("{device:?}: loss {loss:.7} vs {cpu_loss:.7} on the CPU (relative {loss_err:.1e})");
    assert!(loss_err < 1e-4, "loss {loss} vs {cpu_loss}");
    assert_eq!(
        norms.len(),
        cpu_norms.len(),
        "the same parameters have gradients"
    );
    assert!(norms.len() > 100, "{} gradients", norms.len());
    let errs = relative_errors(&norms, cpu_norms.iter().map(|(k, want)| (k, *want)));
    let median = errs[errs.len() / 2].0;
    eprintln!(
        "gradient norms: median relative difference {median:.1e}, largest {:?}",
        &errs[..3]
    );
    // Summation order differs between the kernels; bias gradients, sums over every pixel with
    // heavy cancellation, move most (as in the parity tests' tolerances).
    assert!(median < 1e-3, "median relative difference {median:e}");
    assert!(
        errs[0].0 < 2.5e-2,
        "{}: relative difference {:e}",
        errs[0].1,
        errs[0].0
    );
}
