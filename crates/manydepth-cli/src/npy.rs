//! `.npy` files of predictions, as the published demo writes them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use manydepth::to_vec;
use manydepth::Tensor;
use manydepth_io::output::Transaction;
use ndarray::{ArrayD, IxDyn};

/// Reads a float32 `.npy` file.
pub fn read_npy(path: &Path) -> Result<ArrayD<f32>> {
    ndarray_npy::read_npy(path).with_context(|| format!("reading {}", path.display()))
}

/// Writes a tensor as the float32 `.npy` file `path` in `transaction`; returns the temporary
/// name it has until the transaction commits.
pub fn stage_npy<const D: usize>(
    transaction: &mut Transaction,
    path: &Path,
    tensor: Tensor<D>,
) -> Result<PathBuf> {
    let shape = tensor.dims().to_vec();
    let array = ArrayD::from_shape_vec(IxDyn(&shape), to_vec(tensor))?;
    let tmp = transaction.stage(path)?;
    ndarray_npy::write_npy(&tmp, &array).with_context(|| format!("writing {}", path.display()))?;
    Ok(tmp)
}
