//! One Adam update of a parameter as one pass over its values.
//!
//! burn's Adam runs about a dozen elementwise tensor ops per parameter (each moment's decay and
//! sum, the square, the root, the division, the scaling and the subtraction), each a pass over
//! memory; over the ~40M parameters of a training step that is a tenth of the step. Here the
//! flex kernel reads parameter, gradient and both moments once and writes the three results in
//! place where it holds the only reference. It evaluates the same expression in the same order
//! as burn's, so the values are identical. Other backends use burn's optimiser.

use burn::backend::backend_extension;
use burn::backend::tensor::FloatTensor;
use burn::tensor::Tensor;

/// The constants of one Adam step, in PyTorch's formulation with bias corrections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamStep {
    /// The learning rate.
    pub learning_rate: f32,
    /// Decay of the first moment (PyTorch's `betas[0]`).
    pub beta_1: f32,
    /// Decay of the second moment (PyTorch's `betas[1]`).
    pub beta_2: f32,
    /// Added to the bias-corrected root of the second moment.
    pub epsilon: f32,
    /// The number of this step, from 1.
    pub time: i32,
}

/// Backends with a fused [`adam_step`].
#[backend_extension(Flex: cfg(feature = "flex"))]
pub(crate) trait AdamBackend: burn::backend::Backend {
    /// See [`adam_step`].
    fn adam_step(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        step: AdamStep,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// Whether [`adam_step`] runs on `device`.
pub fn has_adam_step(device: &burn::tensor::Device) -> bool {
    #[cfg(feature = "flex")]
    {
        crate::device::is_flex(device)
    }
    #[cfg(not(feature = "flex"))]
    {
        let _ = device;
        false
    }
}

/// One Adam update: the moments decay towards the gradient and its square, and the parameter
/// moves by the learning rate times the bias-corrected first moment over the bias-corrected
/// root of the second plus `epsilon`. Returns the parameter and both moments. Only where
/// [`has_adam_step`] says so; the tensors are plain (no autodiff), as optimisers see them.
///
/// # Shapes
/// - `param`, `grad`, `moment_1`, `moment_2`: any, all the same
/// - output: three tensors of that shape
pub fn adam_step<const D: usize>(
    param: Tensor<D>,
    grad: Tensor<D>,
    moment_1: Tensor<D>,
    moment_2: Tensor<D>,
    step: AdamStep,
) -> (Tensor<D>, Tensor<D>, Tensor<D>) {
    assert!(
        has_adam_step(&param.device()),
        "adam_step: no fused kernel on {:?}",
        param.device()
    );
    let (param, moment_1, moment_2) = <burn::backend::Dispatch as AdamBackend>::adam_step(
        param.into_dispatch(),
        grad.into_dispatch(),
        moment_1.into_dispatch(),
        moment_2.into_dispatch(),
        step,
    );
    (
        Tensor::from_dispatch(param),
        Tensor::from_dispatch(moment_1),
        Tensor::from_dispatch(moment_2),
    )
}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::Flex;
    use rayon::prelude::*;

    use super::{AdamBackend, AdamStep};
    use crate::ops::{host_f32, wide};

    /// Elements per parallel task: large enough that scheduling costs nothing beside the
    /// memory traffic.
    const CHUNK: usize = 1 << 16;

    /// `t` as an f32 tensor whose storage is exactly its values, in order.
    fn dense(t: FloatTensor<Flex>) -> FloatTensor<Flex> {
        let n = t.layout().num_elements();
        let whole = t.dtype() == burn::tensor::DType::F32
            && t.layout().contiguous_offsets() == Some((0, n))
            && t.bytes().len() == n * std::mem::size_of::<f32>();
        if whole {
            t
        } else {
            FloatTensor::<Flex>::from_data(t.into_data().convert::<f32>())
        }
    }

    impl AdamBackend for Flex {
        fn adam_step(
            param: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            moment_1: FloatTensor<Self>,
            moment_2: FloatTensor<Self>,
            step: AdamStep,
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
            let AdamStep {
                learning_rate,
                beta_1,
                beta_2,
                epsilon,
                time,
            } = step;
            // The scalars exactly as burn's Adam forms them.
            let (keep_1, keep_2) = (1.0 - beta_1, 1.0 - beta_2);
            let correction_2 = (1.0 - beta_2.powi(time)).sqrt();
            let factor = correction_2 / (1.0 - beta_1.powi(time));
            let shift = epsilon * correction_2;

            let grad = host_f32(&grad);
            let (mut param, mut m1, mut m2) = (dense(param), dense(moment_1), dense(moment_2));
            // Copies only where another tensor still shares the storage.
            let (p, a, b) = (
                param.storage_mut::<f32>(),
                m1.storage_mut::<f32>(),
                m2.storage_mut::<f32>(),
            );
            assert!(
                p.len() == grad.len() && a.len() == p.len() && b.len() == p.len(),
                "adam_step: parameter, gradient and moments differ in size"
            );
            p.par_chunks_mut(CHUNK)
                .zip(a.par_chunks_mut(CHUNK))
                .zip(b.par_chunks_mut(CHUNK))
                .zip(grad.par_chunks(CHUNK))
                .for_each(|(((p, a), b), g)| {
                    wide(
                        #[inline(always)]
                        || {
                            for (((p, a), b), &g) in p.iter_mut().zip(a).zip(b).zip(g) {
                                *a = *a * beta_1 + g * keep_1;
                                *b = *b * beta_2 + g * g * keep_2;
                                let update = *a * factor / (b.sqrt() + shift);
                                *p -= update * learning_rate;
                            }
                        },
                    )
                });
            (param, m1, m2)
        }
    }
}
