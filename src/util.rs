//! Small helpers shared by the programs: atomic file output and `.npy` files.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use burn::tensor::Tensor;
use ndarray::{ArrayD, IxDyn};

/// A sibling temporary path for `path`, unique to this process.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Writes a file by letting `write` fill a temporary sibling, then renaming it into place, so
/// that a reader (or a killed run) never sees a half-written file.
pub fn atomic_write_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let tmp = temp_path(path);
    let result = write(&tmp).and_then(|()| {
        std::fs::rename(&tmp, path).with_context(|| format!("moving {} into place", path.display()))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.with_context(|| format!("writing {}", path.display()))
}

pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    atomic_write_with(path, |tmp| std::fs::write(tmp, bytes).map_err(Into::into))
}

/// Reads a float32 `.npy` file.
pub fn read_npy(path: &Path) -> Result<ArrayD<f32>> {
    ndarray_npy::read_npy(path).with_context(|| format!("reading {}", path.display()))
}

/// Writes a tensor as a float32 `.npy` file, atomically.
pub fn write_npy<const D: usize>(path: &Path, tensor: Tensor<D>) -> Result<()> {
    let shape = tensor.dims().to_vec();
    let data = tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let array = ArrayD::from_shape_vec(IxDyn(&shape), data)?;
    atomic_write_with(path, |tmp| {
        ndarray_npy::write_npy(tmp, &array).map_err(Into::into)
    })
}

/// A tensor's values as a flat f32 vector.
pub fn to_vec<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 data")
}
