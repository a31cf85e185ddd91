//! Adam as the published code builds it: `torch.optim.Adam` with PyTorch's defaults (betas 0.9
//! and 0.999, epsilon 1e-8; burn's own default epsilon is 1e-5, which damps every parameter whose
//! gradients are that small). On flex each parameter is updated in one pass
//! ([`manydepth::train_ops::adam_step`]); elsewhere burn's Adam does it with the same constants. Both
//! keep burn's `AdamState`, so checkpoints are the same either way.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::optim::{
    AdamConfig, AdamState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::tensor::{Device, Tensor};

use crate::step::TrainModels;
use manydepth::train_ops::{adam_step, has_adam_step, AdamStep};

/// PyTorch's Adam decay of the first moment.
const BETA_1: f32 = 0.9;
/// PyTorch's Adam decay of the second moment.
const BETA_2: f32 = 0.999;
/// PyTorch's Adam epsilon.
const EPSILON: f32 = 1e-8;

/// Adam with PyTorch's defaults; see the module doc.
#[derive(Clone)]
pub struct Adam {
    /// burn's Adam with the same constants, for devices without the fused kernel.
    composed: burn::optim::Adam,
}

impl Adam {
    /// A fresh optimiser (no moments yet) for a whole module.
    pub fn init() -> ModuleOptimizer {
        ModuleOptimizer::from(Self::pytorch())
    }

    /// The optimiser for one parameter at a time.
    fn pytorch() -> Self {
        Self {
            composed: AdamConfig::new()
                .with_beta_1(BETA_1)
                .with_beta_2(BETA_2)
                .with_epsilon(EPSILON)
                .build(),
        }
    }
}

impl Optimizer for Adam {
    type State<const D: usize> = AdamState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        if !has_adam_step(&tensor.device()) {
            return self.composed.step(lr, tensor, grad, state);
        }
        // A first step decays zero moments, which leaves exactly the gradient's share.
        let (time, moment_1, moment_2) = match state {
            Some(state) => {
                let m = state.momentum;
                (m.time + 1, m.moment_1, m.moment_2)
            }
            None => (1, tensor.zeros_like(), tensor.zeros_like()),
        };
        let step = AdamStep {
            learning_rate: lr as f32,
            beta_1: BETA_1,
            beta_2: BETA_2,
            epsilon: EPSILON,
            time: time as i32,
        };
        let (tensor, moment_1, moment_2) = adam_step(tensor, grad, moment_1, moment_2, step);
        let momentum = AdaptiveMomentumState::new(time, moment_1, moment_2);
        (tensor, Some(AdamState::new(momentum)))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &Device) -> Self::State<D> {
        AdamState::new(state.momentum.to_device(device))
    }
}

/// The pose network's gradients apart from the others', to step each at its own rate.
pub fn split_pose(
    models: &TrainModels,
    grads: GradientsParams,
) -> (GradientsParams, GradientsParams) {
    /// Moves each visited parameter's gradient from `from` into `to`.
    struct Move {
        from: GradientsParams,
        to: GradientsParams,
    }
    impl ModuleVisitor for Move {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.from.remove::<D>(param.id) {
                self.to.register(param.id, g);
            }
        }
    }
    let mut split = Move {
        from: grads,
        to: GradientsParams::new(),
    };
    models.pose.visit(&mut split);
    (split.to, split.from)
}

/// The gradients scaled by `max_norm / norm` where their joint L2 norm over every trained
/// parameter exceeds `max_norm` (as `torch.nn.utils.clip_grad_norm_`).
pub fn clip_grad_norm(
    models: &TrainModels,
    grads: GradientsParams,
    max_norm: f64,
) -> GradientsParams {
    /// The squared norms, then the scaling, of each parameter's gradient.
    struct Clip {
        grads: GradientsParams,
        squares: Vec<Tensor<1>>,
        factor: Option<f64>,
    }
    impl ModuleVisitor for Clip {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            match self.factor {
                None => {
                    if let Some(g) = self.grads.get::<D>(param.id) {
                        self.squares.push(g.powi_scalar(2).sum());
                    }
                }
                Some(factor) => {
                    if let Some(g) = self.grads.remove::<D>(param.id) {
                        self.grads.register(param.id, g.mul_scalar(factor));
                    }
                }
            }
        }
    }
    let mut clip = Clip {
        grads,
        squares: vec![],
        factor: None,
    };
    models.visit(&mut clip);
    if clip.squares.is_empty() {
        return clip.grads;
    }
    let total: f32 = Tensor::cat(std::mem::take(&mut clip.squares), 0)
        .sum()
        .sqrt()
        .into_scalar();
    let norm = total as f64;
    if norm <= max_norm || !norm.is_finite() {
        return clip.grads;
    }
    clip.factor = Some(max_norm / (norm + 1e-6));
    models.visit(&mut clip);
    clip.grads
}

#[cfg(test)]
mod tests {
    use burn::tensor::Distribution;

    use super::*;

    /// PyTorch's first Adam step moves every parameter by about the learning rate, however
    /// small its gradient (burn's default epsilon of 1e-5 would move one with gradients of 1e-6
    /// by a tenth of it).
    #[test]
    fn a_first_step_moves_by_the_learning_rate_even_for_tiny_gradients() {
        let device = manydepth::DeviceSpec::Cpu.open().unwrap();
        let param = Tensor::<1>::zeros([4], &device);
        let grad = Tensor::<1>::from_floats([1e-6, -1e-6, 1e-3, -1.0], &device);
        let (moved, _) = Adam::pytorch().step(1e-4, param, grad, None);
        for (v, sign) in moved
            .into_data()
            .try_to_vec::<f32>()
            .unwrap()
            .iter()
            .zip([-1.0, 1.0, -1.0, 1.0])
        {
            assert!((v / 1e-4 - sign).abs() < 0.02, "moved by {v}");
        }
    }

    /// The fused update gives burn's Adam's values exactly, moments included, over steps where
    /// some gradients are far below epsilon and some far above.
    #[test]
    fn the_fused_update_equals_burns_adam() {
        let device = manydepth::DeviceSpec::Cpu.open().unwrap();
        let uniform = || Tensor::<2>::random([30, 100], Distribution::Uniform(-1.0, 1.0), &device);
        let fused = Adam::pytorch();
        assert!(has_adam_step(&device));
        let param = uniform();
        let (mut ours, mut theirs) = ((param.clone(), None), (param, None));
        for _ in 0..3 {
            let grad = uniform() * uniform().powi_scalar(6);
            ours = fused.step(1e-3, ours.0, grad.clone(), ours.1.take());
            theirs = fused.composed.step(1e-3, theirs.0, grad, theirs.1.take());
        }
        let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().unwrap();
        let (a, b) = (ours.1.unwrap().momentum, theirs.1.unwrap().momentum);
        assert_eq!(a.time, b.time);
        assert_eq!(values(a.moment_1), values(b.moment_1));
        assert_eq!(values(a.moment_2), values(b.moment_2));
        assert_eq!(values(ours.0), values(theirs.0));
    }
}
