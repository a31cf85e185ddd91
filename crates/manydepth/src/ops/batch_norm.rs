//! BatchNorm with batch statistics as one op.
//!
//! burn composes it from a transposed copy of the input for the mean, another for the variance
//! and the normalisation's elementwise passes, and backwards from as many again; in a training
//! step it runs after every convolution of four ResNets. On flex this op reads each channel's
//! planes twice (the statistics, accumulated in f64, then the output), and its backward pass
//! twice (the two sums of the standard formula, then the input's gradient), channels spread over
//! the threads. Other backends use burn's.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::backend_extension;
use burn::backend::tensor::FloatTensor;
use burn::tensor::module::BatchNormTrainOutput;
use burn::tensor::Tensor;

/// Backends with a fused [`batch_norm_train`].
#[backend_extension(Autodiff, Flex: cfg(feature = "flex"))]
pub(crate) trait BatchNormBackend: burn::backend::Backend {
    /// See [`batch_norm_train`]: the output, the batch mean and the biased batch variance.
    fn batch_norm_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);

    /// The gradients with respect to `x`, `gamma` and `beta`, given the output's `grad` and the
    /// statistics the forward pass returned.
    fn batch_norm_fused_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// `gamma * (x - mean) / sqrt(variance + epsilon) + beta` with the batch's mean and biased
/// variance per channel, which are returned detached.
///
/// # Shapes
/// - `x`: `[batch, channels, height, width]`
/// - `gamma`, `beta`: `[channels]`
/// - output: as `x`; mean and variance `[channels]`
pub(crate) fn batch_norm_train(
    x: Tensor<4>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
) -> BatchNormTrainOutput<4> {
    #[cfg(feature = "flex")]
    {
        use burn::backend::Dispatch;
        if crate::device::is_flex(&x.device()) {
            let (output, mean, variance) = <Dispatch as BatchNormBackend>::batch_norm_fused(
                x.into_dispatch(),
                gamma.into_dispatch(),
                beta.into_dispatch(),
                epsilon,
            );
            return BatchNormTrainOutput {
                output: Tensor::from_dispatch(output),
                mean: Tensor::from_dispatch(mean),
                variance: Tensor::from_dispatch(variance),
            };
        }
    }
    burn::tensor::module::batch_norm_train(x, gamma, beta, epsilon)
}

#[derive(Debug)]
struct BatchNormTrainBackward;

impl<B: BatchNormBackend> Backward<B, 3> for BatchNormTrainBackward {
    /// Input, gamma, mean, variance, epsilon.
    type State = (NodeId, NodeId, FloatTensor<B>, FloatTensor<B>, f64);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let (x, gamma, mean, variance, epsilon) = ops.state;
        let x: FloatTensor<B> = checkpointer.retrieve_node_output(x);
        let gamma: FloatTensor<B> = checkpointer.retrieve_node_output(gamma);
        let (grad_x, grad_gamma, grad_beta) =
            B::batch_norm_fused_backward(x, gamma, mean, variance, epsilon, grad);
        for (node, grad) in ops.parents.into_iter().zip([grad_x, grad_gamma, grad_beta]) {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: BatchNormBackend, C: CheckpointStrategy> BatchNormBackend for Autodiff<B, C> {
    fn batch_norm_fused(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let nodes = [x.node(), gamma.node(), beta.node()];
        match BatchNormTrainBackward
            .prepare::<C>(nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let (x_id, gamma_id) = (prep.checkpoint(&x), prep.checkpoint(&gamma));
                let (out, mean, variance) = B::batch_norm_fused(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                let state = (x_id, gamma_id, mean.clone(), variance.clone(), epsilon);
                let out = prep.finish(state, out);
                (
                    out,
                    FloatTensor::<Self>::new(mean),
                    FloatTensor::<Self>::new(variance),
                )
            }
            OpsKind::UnTracked(prep) => {
                let (out, mean, variance) = B::batch_norm_fused(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                );
                (
                    prep.finish(out),
                    FloatTensor::<Self>::new(mean),
                    FloatTensor::<Self>::new(variance),
                )
            }
        }
    }

    /// The gradients as constants: there is no second derivative.
    fn batch_norm_fused_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let (grad_x, grad_gamma, grad_beta) = B::batch_norm_fused_backward(
            x.into_primitive(),
            gamma.into_primitive(),
            mean.into_primitive(),
            variance.into_primitive(),
            epsilon,
            grad.into_primitive(),
        );
        (
            FloatTensor::<Self>::new(grad_x),
            FloatTensor::<Self>::new(grad_gamma),
            FloatTensor::<Self>::new(grad_beta),
        )
    }
}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, TensorMetadata};
    use burn::tensor::TensorData;
    use rayon::prelude::*;

    use super::BatchNormBackend;
    use crate::ops::{host_f32, wide};

    /// Every plane of `values` (`[batch, channels, plane]`) grouped by channel.
    fn by_channel(values: &mut [f32], channels: usize, plane: usize) -> Vec<Vec<&mut [f32]>> {
        let mut groups: Vec<Vec<&mut [f32]>> = (0..channels).map(|_| Vec::new()).collect();
        for (i, p) in values.chunks_exact_mut(plane).enumerate() {
            groups[i % channels].push(p);
        }
        groups
    }

    /// The planes of channel `c` of `values` (`[batch, channels, plane]`).
    fn planes(
        values: &[f32],
        c: usize,
        channels: usize,
        plane: usize,
    ) -> impl Iterator<Item = &[f32]> {
        values.chunks_exact(plane).skip(c).step_by(channels)
    }

    fn vector(values: Vec<f32>) -> FloatTensor<Flex> {
        let n = values.len();
        FloatTensor::<Flex>::from_data(TensorData::new(values, [n]))
    }

    impl BatchNormBackend for Flex {
        fn batch_norm_fused(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            beta: FloatTensor<Self>,
            epsilon: f64,
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
            let shape = x.shape();
            let [batch, channels, h, w] = shape.dims::<4>();
            let (plane, n) = (h * w, (batch * h * w) as f64);
            let (x, gamma, beta) = (host_f32(&x), host_f32(&gamma), host_f32(&beta));
            let mut out = vec![0f32; x.len()];
            let statistics: Vec<(f32, f32)> = by_channel(&mut out, channels, plane)
                .into_par_iter()
                .enumerate()
                .map(|(c, outputs)| {
                    wide(
                        #[inline(always)]
                        || {
                            let sum: f64 = planes(&x, c, channels, plane)
                                .map(|p| p.iter().map(|&v| v as f64).sum::<f64>())
                                .sum();
                            let mean = sum / n;
                            let squares: f64 = planes(&x, c, channels, plane)
                                .map(|p| p.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>())
                                .sum();
                            let variance = squares / n;
                            let scale = gamma[c] as f64 / (variance + epsilon).sqrt();
                            let (scale, shift) =
                                (scale as f32, (beta[c] as f64 - mean * scale) as f32);
                            for (dst, src) in
                                outputs.into_iter().zip(planes(&x, c, channels, plane))
                            {
                                dst.iter_mut()
                                    .zip(src)
                                    .for_each(|(d, v)| *d = v * scale + shift);
                            }
                            (mean as f32, variance as f32)
                        },
                    )
                })
                .collect();
            let (mean, variance) = statistics.into_iter().unzip();
            (
                FloatTensor::<Flex>::from_data(TensorData::new(out, shape)),
                vector(mean),
                vector(variance),
            )
        }

        fn batch_norm_fused_backward(
            x: FloatTensor<Self>,
            gamma: FloatTensor<Self>,
            mean: FloatTensor<Self>,
            variance: FloatTensor<Self>,
            epsilon: f64,
            grad: FloatTensor<Self>,
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
            let shape = x.shape();
            let [batch, channels, h, w] = shape.dims::<4>();
            let (plane, n) = (h * w, (batch * h * w) as f64);
            let (x, gamma, grad) = (host_f32(&x), host_f32(&gamma), host_f32(&grad));
            let (mean, variance) = (host_f32(&mean), host_f32(&variance));
            let mut grad_x = vec![0f32; x.len()];
            let sums: Vec<(f32, f32)> = by_channel(&mut grad_x, channels, plane)
                .into_par_iter()
                .enumerate()
                .map(|(c, outputs)| {
                    wide(
                        #[inline(always)]
                        || {
                            let (m, inv_std) =
                                (mean[c] as f64, 1.0 / (variance[c] as f64 + epsilon).sqrt());
                            // d beta = sum(dy), d gamma = sum(dy * x_hat).
                            let (mut sum_dy, mut sum_dy_xhat) = (0f64, 0f64);
                            for (xs, gs) in planes(&x, c, channels, plane)
                                .zip(planes(&grad, c, channels, plane))
                            {
                                for (&v, &g) in xs.iter().zip(gs) {
                                    sum_dy += g as f64;
                                    sum_dy_xhat += g as f64 * (v as f64 - m) * inv_std;
                                }
                            }
                            // dx = gamma inv_std (dy - mean(dy) - x_hat mean(dy x_hat))
                            let k = (gamma[c] as f64 * inv_std) as f32;
                            let (mean_dy, mean_dy_xhat) =
                                ((sum_dy / n) as f32, (sum_dy_xhat / n) as f32);
                            let (m, inv_std) = (m as f32, inv_std as f32);
                            let inputs = planes(&x, c, channels, plane)
                                .zip(planes(&grad, c, channels, plane));
                            for (dst, (xs, gs)) in outputs.into_iter().zip(inputs) {
                                for ((d, &v), &g) in dst.iter_mut().zip(xs).zip(gs) {
                                    let x_hat = (v - m) * inv_std;
                                    *d = k * (g - mean_dy - x_hat * mean_dy_xhat);
                                }
                            }
                            (sum_dy_xhat as f32, sum_dy as f32)
                        },
                    )
                })
                .collect();
            let (grad_gamma, grad_beta) = sums.into_iter().unzip();
            (
                FloatTensor::<Flex>::from_data(TensorData::new(grad_x, shape)),
                vector(grad_gamma),
                vector(grad_beta),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Tensor;

    use super::*;
    use crate::ops::testing::max_abs_diff;
    use crate::DeviceSpec;

    #[test]
    fn matches_burns_batch_norm_forward_and_backward() {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let shape = [3, 4, 5, 6];
        let n = shape.iter().product::<usize>();
        let values: Vec<f32> = (0..n)
            .map(|i| ((i as u64 * 2_654_435_761) % 1000) as f32 / 250.0 - 1.5)
            .collect();
        let run = |fused: bool| {
            let x = Tensor::<1>::from_floats(values.as_slice(), &device)
                .reshape(shape)
                .require_grad();
            let gamma = Tensor::<1>::from_floats([0.5, 1.0, 1.5, -2.0], &device).require_grad();
            let beta = Tensor::<1>::from_floats([0.1, -0.2, 0.3, 0.0], &device).require_grad();
            let result = if fused {
                batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5)
            } else {
                burn::tensor::module::batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5)
            };
            let weighting = Tensor::<1>::from_floats(values.as_slice(), &device)
                .reshape(shape)
                .cos();
            let grads = (result.output.clone() * weighting).sum().backward();
            let flat = |t: Tensor<1>| t.into_data().try_to_vec::<f32>().unwrap();
            [
                flat(result.output.reshape([n])),
                flat(result.mean),
                flat(result.variance),
                flat(x.grad(&grads).unwrap().reshape([n])),
                flat(gamma.grad(&grads).unwrap()),
                flat(beta.grad(&grads).unwrap()),
            ]
        };
        let (fused, reference) = (run(true), run(false));
        for (name, (a, b)) in ["output", "mean", "variance", "d x", "d gamma", "d beta"]
            .iter()
            .zip(fused.iter().zip(&reference))
        {
            let diff = max_abs_diff(a, b);
            assert!(diff < 1e-4, "{name}: differs by {diff}");
        }
    }
}
