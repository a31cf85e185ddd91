//! BatchNorm2d with PyTorch's running statistics.
//!
//! burn's BatchNorm folds the biased batch variance into `running_var`; PyTorch folds the
//! unbiased one (n / (n - 1) larger), which the published checkpoints and the reference
//! training step carry. Named `BatchNorm`, so burn-store maps PyTorch's `weight`/`bias` onto
//! `gamma`/`beta` as for its own.

use burn::module::{Flag, Module, Param, RunningState};
use burn::tensor::module::batch_norm;
use burn::tensor::{Device, Tensor};

/// BatchNorm2d over channels, with PyTorch's running-statistics update.
#[derive(Module, Debug)]
pub(crate) struct BatchNorm {
    /// Scale per channel (`weight` officially).
    pub gamma: Param<Tensor<1>>,
    /// Shift per channel (`bias` officially).
    pub beta: Param<Tensor<1>>,
    /// Off: use the running statistics even on an autodiff device (a frozen network).
    pub training: Param<Flag>,
    /// Running mean per channel.
    pub running_mean: RunningState<Tensor<1>>,
    /// Running (unbiased) variance per channel.
    pub running_var: RunningState<Tensor<1>>,
    /// Weight of a batch's statistics in the running ones (PyTorch's 0.1).
    pub momentum: f64,
    /// Added to the variance before the square root.
    pub epsilon: f64,
}

impl BatchNorm {
    /// Unit scale, zero shift, running statistics 0 and 1.
    pub(crate) fn new(channels: usize, device: &Device) -> Self {
        Self {
            gamma: Param::from_tensor(Tensor::ones([channels], device)),
            beta: Param::from_tensor(Tensor::zeros([channels], device)),
            training: Param::from_bool(true),
            running_mean: RunningState::new(Tensor::zeros([channels], device)),
            running_var: RunningState::new(Tensor::ones([channels], device)),
            momentum: 0.1,
            epsilon: 1e-5,
        }
    }

    /// Batch statistics (and a running-statistics update) on an autodiff device in training
    /// mode; the running statistics otherwise.
    ///
    /// # Shapes
    /// - `input`, output: `[batch, channels, height, width]`
    pub(crate) fn forward(&self, input: Tensor<4>) -> Tensor<4> {
        let device = input.device();
        #[cfg(feature = "train")]
        if device.is_autodiff() && self.training.val().is_enabled() {
            return self.forward_train(input);
        }
        batch_norm(
            input,
            self.gamma.val(),
            self.beta.val(),
            self.running_mean.value().to_device(&device),
            self.running_var.value().to_device(&device),
            self.epsilon,
        )
    }

    /// The running statistics as one scale and shift per channel, what [`Self::forward`]
    /// computes off training: `gamma / sqrt(var + epsilon)` and `beta - mean * scale`.
    ///
    /// # Shapes
    /// - output: two `[channels]`
    pub(crate) fn folded(&self, device: &Device) -> [Tensor<1>; 2] {
        let var = self.running_var.value().to_device(device);
        let mean = self.running_mean.value().to_device(device);
        let scale = self.gamma.val() / var.add_scalar(self.epsilon).sqrt();
        let shift = self.beta.val() - mean * scale.clone();
        [scale, shift]
    }

    /// Batch statistics, and the running statistics updated with them.
    #[cfg(feature = "train")]
    fn forward_train(&self, input: Tensor<4>) -> Tensor<4> {
        let device = input.device();
        let [b, _, h, w] = input.dims();
        let n = (b * h * w) as f64;
        let result =
            crate::ops::batch_norm_train(input, self.gamma.val(), self.beta.val(), self.epsilon);
        let m = self.momentum;
        let unbiased = result.variance.detach().mul_scalar(n / (n - 1.0).max(1.0));
        let mean = self
            .running_mean
            .value_sync()
            .to_device(&device)
            .mul_scalar(1.0 - m);
        let var = self
            .running_var
            .value_sync()
            .to_device(&device)
            .mul_scalar(1.0 - m);
        self.running_mean
            .update(mean.add(result.mean.detach().mul_scalar(m)).detach());
        self.running_var
            .update(var.add(unbiased.mul_scalar(m)).detach());
        // burn keeps each thread's update aside until that thread reads the state again (and
        // averages the threads' pending updates). A training step runs the networks on pool
        // threads, a different one each step, so fold the update in now: one network's forward
        // passes never run on two threads at once.
        self.running_mean.value_sync();
        self.running_var.value_sync();
        result.output
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DeviceSpec;

    #[test]
    fn running_statistics_keep_every_update_whichever_thread_made_it() {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let bn = BatchNorm::new(1, &device);
        for v in [1.0, 2.0] {
            let x = Tensor::<4>::full([2, 1, 2, 2], v, &device);
            std::thread::scope(|s| s.spawn(|| bn.forward(x)).join().unwrap());
        }
        let mean: Vec<f32> = bn.running_mean.value().into_data().try_to_vec().unwrap();
        // PyTorch's update, twice: 0 -> 0.1 * 1 -> 0.9 * 0.1 + 0.1 * 2.
        assert!((mean[0] - 0.29).abs() < 1e-6, "{mean:?}");
    }
}
