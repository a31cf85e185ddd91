//! Custom tensor operations as burn backend extensions, so that each backend runs its own kernel:
//! the cost volume (a flex kernel and a CubeCL kernel), the networks' convolutions (patch-block
//! products on flex, the weights' gradient by taps on CubeCL), and the photometric loss's SSIM and
//! bilinear warping, BatchNorm with batch statistics, the stem's max pool and the Adam update
//! (flex kernels; burn's own ops elsewhere). The backward passes and the kernels only training
//! uses are compiled with the `train` feature.

#[cfg(feature = "train")]
pub(crate) use batch_norm::batch_norm_train;
pub(crate) use conv::{conv, conv_affine, conv_elu, Activation, Border, ConvWindow};
pub(crate) use max_pool::max_pool_3x3_s2;

#[cfg(feature = "train")]
pub(crate) mod adam;
#[cfg(feature = "train")]
pub(crate) mod batch_norm;
pub(crate) mod conv;
pub(crate) mod cost_volume;
#[cfg(feature = "cubecl")]
mod cube;
#[cfg(all(test, feature = "train"))]
mod devices;
#[cfg(feature = "train")]
pub(crate) mod dssim;
#[cfg(feature = "train")]
pub(crate) mod grid_sample;
pub(crate) mod max_pool;

use burn::backend::tensor::FloatTensor;
#[cfg(feature = "flex")]
use burn::backend::Flex;
use burn::backend::{backend_extension, Dispatch};
use burn::tensor::Tensor;

/// Backends that can build the matching cost volume.
#[backend_extension(Flex: cfg(feature = "flex"), Cube: cfg(feature = "cubecl"))]
pub(crate) trait CostVolumeBackend: burn::backend::Backend {
    /// See [`cost_volume()`]; returns the volume and its missing mask.
    fn cost_volume(
        current: FloatTensor<Self>,
        lookup: FloatTensor<Self>,
        poses: FloatTensor<Self>,
        k: FloatTensor<Self>,
        inv_k: FloatTensor<Self>,
        depth_bins: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

#[cfg(feature = "flex")]
impl CostVolumeBackend for burn::backend::Flex {
    fn cost_volume(
        current: FloatTensor<Self>,
        lookup: FloatTensor<Self>,
        poses: FloatTensor<Self>,
        k: FloatTensor<Self>,
        inv_k: FloatTensor<Self>,
        depth_bins: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        use burn::tensor::TensorData;
        use cost_volume::{cost_volume_cpu, CostVolumeDims, CostVolumeInputs};

        // Flex tensors live in host memory: reading them is a copy, not a transfer.
        let host = |t: FloatTensor<Self>| t.into_data().convert::<f32>();
        let (current, lookup, poses, k, inv_k, depth_bins) = (
            host(current),
            host(lookup),
            host(poses),
            host(k),
            host(inv_k),
            host(depth_bins),
        );
        let [batch, frames, channels, height, width] = lookup.shape().dims::<5>();
        let planes = depth_bins.shape().num_elements();
        let dims = CostVolumeDims {
            batch,
            frames,
            channels,
            height,
            width,
            planes,
        };
        let slice = |d: &TensorData| d.as_slice::<f32>().expect("converted to f32").to_vec();
        let out = cost_volume_cpu(
            dims,
            &CostVolumeInputs {
                current: &slice(&current),
                lookup: &slice(&lookup),
                poses: &slice(&poses),
                k: &slice(&k),
                inv_k: &slice(&inv_k),
                depth_bins: &slice(&depth_bins),
            },
        );
        let shape = [batch, planes, height, width];
        (
            FloatTensor::<Self>::from_data(TensorData::new(out.volume, shape)),
            FloatTensor::<Self>::from_data(TensorData::new(out.missing, shape)),
        )
    }
}

/// The matching cost volume and its missing mask, without gradients, on the inputs' device.
///
/// `current` and `lookup` are layer-1 features, `poses` map current-frame points into each
/// lookup frame (an all-zero pose skips that frame), `k`/`inv_k` are the intrinsics at the
/// feature resolution and `depth_bins` the plane depths.
///
/// # Shapes
/// - `current`: `[batch, channels, h, w]`
/// - `lookup`: `[batch, frames, channels, h, w]`
/// - `poses`: `[batch, frames, 4, 4]`
/// - `k`, `inv_k`: `[batch, 4, 4]`
/// - `depth_bins`: `[planes]`
/// - output: `([batch, planes, h, w], [batch, planes, h, w])`
pub(crate) fn cost_volume(
    current: Tensor<4>,
    lookup: Tensor<5>,
    poses: Tensor<4>,
    k: Tensor<3>,
    inv_k: Tensor<3>,
    depth_bins: Tensor<1>,
) -> (Tensor<4>, Tensor<4>) {
    let autodiff = current.device().is_autodiff();
    let (volume, missing) = <Dispatch as CostVolumeBackend>::cost_volume(
        current.inner().into_dispatch(),
        lookup.inner().into_dispatch(),
        poses.inner().into_dispatch(),
        k.inner().into_dispatch(),
        inv_k.inner().into_dispatch(),
        depth_bins.inner().into_dispatch(),
    );
    let lift = |t: Tensor<4>| if autodiff { t.autodiff() } else { t };
    (
        lift(Tensor::from_dispatch(volume)),
        lift(Tensor::from_dispatch(missing)),
    )
}

/// A flex tensor's values as f32: its own storage where that is contiguous f32, a copy
/// otherwise.
#[cfg(feature = "flex")]
fn host_f32(t: &FloatTensor<Flex>) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(values) => std::borrow::Cow::Borrowed(values),
        None => std::borrow::Cow::Owned(
            t.clone()
                .into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .expect("converted to f32"),
        ),
    }
}

/// `kernel` compiled for the CPU's widest vectors (AVX-512, AVX2, else the baseline), chosen at
/// run time. The closure must be `#[inline(always)]`, and so must every function or closure
/// with a loop that it calls: only what is inlined into pulp's dispatch is compiled for those
/// vectors, and anything the inliner may leave out is built for the baseline (SSE2).
#[cfg(feature = "flex")]
#[inline(always)]
fn wide<R>(kernel: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(kernel)
}

/// The source index of index `p` of an axis of length `n` padded by one reflected element on
/// each side.
#[cfg(feature = "flex")]
#[inline(always)]
fn reflect_index(p: usize, n: usize) -> usize {
    match p {
        0 => 1,
        p if p == n + 1 => n - 2,
        p => p - 1,
    }
}

/// What the ops' tests share.
#[cfg(test)]
mod testing {
    /// `n` deterministic values in [-1, 1).
    pub(crate) fn seeded(n: usize, seed: u64) -> Vec<f32> {
        (0..n as u64)
            .map(|i| ((i * 2_654_435_761 + seed * 97) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    /// The largest absolute difference between two equally long slices.
    pub(crate) fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).fold(0f32, |m, (p, q)| m.max((p - q).abs()))
    }
}
