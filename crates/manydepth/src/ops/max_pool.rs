//! The ResNet stem's 3x3, stride-2 max pool (one pixel of padding) as one op.
//!
//! burn's flex max pool records the index of every maximum even when no gradient is wanted and
//! goes through its 3D kernel. Here the forward pass only takes maxima, and the backward pass
//! finds each window's maximum again from the input (the first in scan order, as PyTorch's).
//! Other backends use burn's.

use burn::backend::backend_extension;
use burn::backend::tensor::FloatTensor;
use burn::nn::pool::MaxPool2dConfig;
use burn::nn::PaddingConfig2d;
use burn::tensor::Tensor;

/// Window size, stride and padding of the pool.
const KERNEL: usize = 3;
const STRIDE: usize = 2;
const PADDING: usize = 1;

/// Backends with a fused [`max_pool_3x3_s2`].
#[backend_extension(Autodiff: cfg(feature = "train"), Flex: cfg(feature = "flex"))]
pub(crate) trait MaxPoolBackend: burn::backend::Backend {
    /// See [`max_pool_3x3_s2`].
    fn max_pool_3x3_s2(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The gradient with respect to `x`, given the output's `grad`.
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
    fn max_pool_3x3_s2_backward(x: FloatTensor<Self>, grad: FloatTensor<Self>)
        -> FloatTensor<Self>;
}

/// Output size of the pool along an axis of `n` pixels.
fn pooled(n: usize) -> usize {
    (n + 2 * PADDING - KERNEL) / STRIDE + 1
}

/// torchvision's max pool before layer1: 3x3 windows, stride 2, one pixel of padding that never
/// wins.
///
/// # Shapes
/// - `x`: `[batch, channels, height, width]`
/// - output: `[batch, channels, (height - 1) / 2 + 1, (width - 1) / 2 + 1]`
pub(crate) fn max_pool_3x3_s2(x: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    {
        use burn::backend::Dispatch;
        if crate::device::is_flex(&x.device()) {
            return Tensor::from_dispatch(<Dispatch as MaxPoolBackend>::max_pool_3x3_s2(
                x.into_dispatch(),
            ));
        }
    }
    MaxPool2dConfig::new([KERNEL, KERNEL])
        .with_strides([STRIDE, STRIDE])
        .with_padding(PaddingConfig2d::Explicit(
            PADDING, PADDING, PADDING, PADDING,
        ))
        .init()
        .forward(x)
}

/// The op on autodiff tensors: the forward pass recorded with its backward (training only).
#[cfg(feature = "train")]
mod autodiff {
    use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
    use burn::backend::autodiff::{Autodiff, NodeId};

    use super::*;

    #[derive(Debug)]
    struct MaxPoolBackward;

    impl<B: MaxPoolBackend> Backward<B, 1> for MaxPoolBackward {
        type State = NodeId;

        fn backward(
            self,
            ops: Ops<Self::State, 1>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let [node] = ops.parents;
            let grad = grads.consume::<B>(&ops.node);
            let x: FloatTensor<B> = checkpointer.retrieve_node_output(ops.state);
            if let Some(node) = node {
                grads.register::<B>(node.id, B::max_pool_3x3_s2_backward(x, grad));
            }
        }
    }

    impl<B: MaxPoolBackend, C: CheckpointStrategy> MaxPoolBackend for Autodiff<B, C> {
        fn max_pool_3x3_s2(x: FloatTensor<Self>) -> FloatTensor<Self> {
            match MaxPoolBackward
                .prepare::<C>([x.node()])
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(mut prep) => {
                    let state = prep.checkpoint(&x);
                    prep.finish(state, B::max_pool_3x3_s2(x.into_primitive()))
                }
                OpsKind::UnTracked(prep) => prep.finish(B::max_pool_3x3_s2(x.into_primitive())),
            }
        }

        /// The gradient as a constant: there is no second derivative.
        fn max_pool_3x3_s2_backward(
            x: FloatTensor<Self>,
            grad: FloatTensor<Self>,
        ) -> FloatTensor<Self> {
            FloatTensor::<Self>::new(B::max_pool_3x3_s2_backward(
                x.into_primitive(),
                grad.into_primitive(),
            ))
        }
    }
}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, TensorMetadata};
    use burn::tensor::TensorData;
    use rayon::prelude::*;

    use super::{pooled, MaxPoolBackend, KERNEL, PADDING, STRIDE};
    use crate::ops::{host_f32, wide};

    /// The input range a window covers along an axis of `n` pixels, for output index `o`.
    #[inline(always)]
    fn window(o: usize, n: usize) -> std::ops::Range<usize> {
        let start = (o * STRIDE).saturating_sub(PADDING);
        start..(o * STRIDE + KERNEL - PADDING).min(n)
    }

    /// The larger of `m` and `v`, NaN if `v` is (as the scan in `argmax` takes it).
    #[inline(always)]
    fn larger(m: f32, v: f32) -> f32 {
        if v > m || v.is_nan() {
            v
        } else {
            m
        }
    }

    /// The plane index of the first maximum of output pixel (oy, ox)'s window.
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
    fn argmax(plane: &[f32], w: usize, h: usize, oy: usize, ox: usize) -> usize {
        let mut best = (f32::NEG_INFINITY, usize::MAX);
        for y in window(oy, h) {
            for x in window(ox, w) {
                let v = plane[y * w + x];
                if v > best.0 || best.1 == usize::MAX || v.is_nan() {
                    best = (v, y * w + x);
                }
            }
        }
        best.1
    }

    impl MaxPoolBackend for Flex {
        fn max_pool_3x3_s2(x: FloatTensor<Self>) -> FloatTensor<Self> {
            let [b, c, h, w] = x.shape().dims::<4>();
            let (oh, ow) = (pooled(h), pooled(w));
            let x = host_f32(&x);
            let mut out = vec![0f32; b * c * oh * ow];
            // Each output row: the maximum down each input column of its window's rows, then
            // across each window's columns.
            out.par_chunks_mut(oh * ow)
                .zip(x.par_chunks(h * w))
                .for_each_init(
                    || vec![0f32; w],
                    |columns, (out, plane)| {
                        wide(
                            #[inline(always)]
                            || {
                                for (oy, row) in out.chunks_exact_mut(ow).enumerate() {
                                    let mut rows = window(oy, h).map(|y| &plane[y * w..][..w]);
                                    columns
                                        .copy_from_slice(rows.next().expect("a window has rows"));
                                    for input in rows {
                                        columns
                                            .iter_mut()
                                            .zip(input)
                                            .for_each(|(m, &v)| *m = larger(*m, v));
                                    }
                                    for (ox, o) in row.iter_mut().enumerate() {
                                        let mut across = columns[window(ox, w)].iter();
                                        let first = *across.next().expect("a window has columns");
                                        *o = across.fold(first, |m, &v| larger(m, v));
                                    }
                                }
                            },
                        )
                    },
                );
            FloatTensor::<Flex>::from_data(TensorData::new(out, [b, c, oh, ow]))
        }

        fn max_pool_3x3_s2_backward(
            x: FloatTensor<Self>,
            grad: FloatTensor<Self>,
        ) -> FloatTensor<Self> {
            let shape = x.shape();
            let [_, _, h, w] = shape.dims::<4>();
            let (oh, ow) = (pooled(h), pooled(w));
            let (x, grad) = (host_f32(&x), host_f32(&grad));
            let mut out = vec![0f32; x.len()];
            out.par_chunks_mut(h * w)
                .zip(x.par_chunks(h * w).zip(grad.par_chunks(oh * ow)))
                .for_each(|(out, (plane, grad))| {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            out[argmax(plane, w, h, oy, ox)] += grad[oy * ow + ox];
                        }
                    }
                });
            FloatTensor::<Flex>::from_data(TensorData::new(out, shape))
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::pool::MaxPool2dConfig;
    use burn::nn::PaddingConfig2d;
    use burn::tensor::Tensor;

    use super::*;
    use crate::DeviceSpec;

    #[test]
    fn matches_burns_max_pool_forward_and_backward() {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let burns = MaxPool2dConfig::new([3, 3])
            .with_strides([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init();
        for shape in [[2, 3, 7, 9], [1, 2, 6, 4], [1, 1, 1, 2]] {
            let n = shape.iter().product::<usize>();
            // Distinct values, so that every window has one maximum.
            let values: Vec<f32> = (0..n)
                .map(|i| ((i as u64 * 2_654_435_761) % 100_003) as f32 / 1000.0 - 50.0)
                .collect();
            let run = |fused: bool| {
                let x = Tensor::<1>::from_floats(values.as_slice(), &device)
                    .reshape(shape)
                    .require_grad();
                let out = if fused {
                    max_pool_3x3_s2(x.clone())
                } else {
                    burns.forward(x.clone())
                };
                let weighting = out.clone().cos().detach();
                let grads = (out.clone() * weighting).sum().backward();
                let flat = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
                [flat(out), flat(x.grad(&grads).unwrap())]
            };
            assert_eq!(run(true), run(false), "{shape:?}");
        }
    }
}
