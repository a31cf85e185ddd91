//! Custom tensor operations, as burn backend extensions so that each backend can have its kernel.

pub mod cost_volume;

use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Dispatch, DispatchDevice};
use burn::tensor::{Tensor, TensorData};

use cost_volume::{cost_volume_cpu, CostVolumeDims, CostVolumeInputs};

/// Backends that can build the matching cost volume.
#[backend_extension(Flex: cfg(feature = "flex"))]
pub trait CostVolumeBackend: burn::backend::Backend {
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
        let host = |t: FloatTensor<Self>| t.into_data().convert::<f32>();
        let (volume, missing) = host_cost_volume(
            host(current),
            host(lookup),
            host(poses),
            host(k),
            host(inv_k),
            host(depth_bins),
        );
        (
            FloatTensor::<Self>::from_data(volume),
            FloatTensor::<Self>::from_data(missing),
        )
    }
}

/// Runs the CPU kernel on host data and returns (volume, missing) as (B,D,H,W) data.
fn host_cost_volume(
    current: TensorData,
    lookup: TensorData,
    poses: TensorData,
    k: TensorData,
    inv_k: TensorData,
    depth_bins: TensorData,
) -> (TensorData, TensorData) {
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
    let slice = |d: &TensorData| d.as_slice::<f32>().expect("f32 data").to_vec();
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
        TensorData::new(out.volume, shape),
        TensorData::new(out.missing, shape),
    )
}

/// The matching cost volume and its missing mask, without gradients.
///
/// `current` and `lookup` are layer-1 features, `poses` map current-frame points into each
/// lookup frame (an all-zero pose skips that frame), `k`/`inv_k` are the intrinsics at the
/// feature resolution and `depth_bins` the plane depths. Backends without their own kernel
/// compute it on the host.
///
/// # Shapes
/// - `current`: `[batch, channels, h, w]`
/// - `lookup`: `[batch, frames, channels, h, w]`
/// - `poses`: `[batch, frames, 4, 4]`
/// - `k`, `inv_k`: `[batch, 4, 4]`
/// - `depth_bins`: `[planes]`
/// - output: `([batch, planes, h, w], [batch, planes, h, w])`
pub fn cost_volume(
    current: Tensor<4>,
    lookup: Tensor<5>,
    poses: Tensor<4>,
    k: Tensor<3>,
    inv_k: Tensor<3>,
    depth_bins: Tensor<1>,
) -> (Tensor<4>, Tensor<4>) {
    let device = current.device();
    let autodiff = device.is_autodiff();
    let lift = |t: Tensor<4>| if autodiff { t.autodiff() } else { t };
    let plain = device.clone().without_autodiff();
    #[cfg(feature = "flex")]
    if matches!(plain.as_dispatch(), DispatchDevice::Flex(_)) {
        let (volume, missing) = <Dispatch as CostVolumeBackend>::cost_volume(
            current.inner().into_dispatch(),
            lookup.inner().into_dispatch(),
            poses.inner().into_dispatch(),
            k.inner().into_dispatch(),
            inv_k.inner().into_dispatch(),
            depth_bins.inner().into_dispatch(),
        );
        return (
            lift(Tensor::from_dispatch(volume)),
            lift(Tensor::from_dispatch(missing)),
        );
    }
    let (volume, missing) = host_cost_volume(
        current.into_data().convert::<f32>(),
        lookup.into_data().convert::<f32>(),
        poses.into_data().convert::<f32>(),
        k.into_data().convert::<f32>(),
        inv_k.into_data().convert::<f32>(),
        depth_bins.into_data().convert::<f32>(),
    );
    (
        Tensor::from_data(volume, &device),
        Tensor::from_data(missing, &device),
    )
}
