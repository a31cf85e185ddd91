//! `.npy` files of predictions, as the published demo writes them.

use std::path::Path;

use anyhow::{Context, Result};
use manydepth::io::atomic_write_with;
use manydepth::viz::to_vec;
use manydepth::Tensor;
use ndarray::{ArrayD, IxDyn};

/// Reads a float32 `.npy` file.
pub fn read_npy(path: &Path) -> Result<ArrayD<f32>> {
    ndarray_npy::read_npy(path).with_context(|| format!("reading {}", path.display()))
}

/// Writes a tensor as a float32 `.npy` file, atomically.
pub fn write_npy<const D: usize>(path: &Path, tensor: Tensor<D>) -> Result<()> {
    let shape = tensor.dims().to_vec();
    let array = ArrayD::from_shape_vec(IxDyn(&shape), to_vec(tensor))?;
    atomic_write_with(path, |tmp| -> Result<()> {
        ndarray_npy::write_npy(tmp, &array).with_context(|| format!("writing {}", path.display()))
    })
}
