//! The arguments Python passes, checked and converted: frames (paths or arrays), intrinsics,
//! modes and output sizes, and the memory a frame will cost, refused before it is allocated.

use std::path::PathBuf;

use image::RgbImage;
use manydepth::check_frame_size;
use manydepth::image::load_rgb;
use manydepth::{Intrinsics, Mode};
use numpy::{PyArrayDescrMethods, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyString;

use crate::errors::{self, py_error};

/// A frame as Python gives it: a file to decode, or pixels already copied out of an array.
pub enum Frame {
    File(PathBuf),
    Pixels(RgbImage),
}

impl Frame {
    /// A path (`str` or `os.PathLike`) or an `HxWx3` `uint8` array; `what` names the argument.
    pub fn extract(obj: &Bound<'_, PyAny>, what: &str) -> PyResult<Frame> {
        if obj.is_instance_of::<PyString>() || obj.hasattr("__fspath__")? {
            return Ok(Frame::File(obj.extract()?));
        }
        let Ok(array) = obj.cast::<numpy::PyUntypedArray>() else {
            return Err(PyTypeError::new_err(format!(
                "{what}: expected an HxWx3 uint8 numpy array or an image path, got {}",
                obj.get_type().name()?
            )));
        };
        let shape = array.shape().to_vec();
        if !array.dtype().is_equiv_to(&numpy::dtype::<u8>(obj.py())) {
            return Err(PyTypeError::new_err(format!(
                "{what}: expected a uint8 array of shape (H, W, 3), got {} of shape {shape:?}",
                array.dtype()
            )));
        }
        let [h, w, c] = shape[..] else {
            return Err(errors::input_shape(format!(
                "{what}: expected shape (H, W, 3), got {shape:?}"
            )));
        };
        let pixels = obj.extract::<numpy::PyReadonlyArray3<'_, u8>>()?;
        if c != 3 || h == 0 || w == 0 {
            return Err(errors::input_shape(format!(
                "{what}: expected shape (H, W, 3) with H, W >= 1, got {shape:?}"
            )));
        }
        let (Ok(h32), Ok(w32)) = (u32::try_from(h), u32::try_from(w)) else {
            return Err(errors::input_shape(format!("{what}: too large, {shape:?}")));
        };
        check_frame_size((w32, h32)).map_err(|e| py_error(obj.py(), e))?;
        // The copy and the prediction's work, refused before either is allocated.
        pixels_fit(what, w, h, FRAME_BYTES_PER_PIXEL)?;
        // The one copy in: from numpy's buffer into the image, in the array's logical order
        // whatever its strides (a Fortran-ordered or transposed view is read as it indexes).
        let values: Vec<u8> = match (pixels.is_c_contiguous(), pixels.as_slice()) {
            (true, Ok(contiguous)) => contiguous.to_vec(),
            _ => pixels.as_array().iter().copied().collect(),
        };
        let image = RgbImage::from_raw(w32, h32, values).expect("H x W x 3 values");
        Ok(Frame::Pixels(image))
    }

    /// The image, decoding a file.
    pub fn image(self) -> manydepth::Result<RgbImage> {
        match self {
            Frame::File(path) => load_rgb(&path),
            Frame::Pixels(image) => Ok(image),
        }
    }
}

/// Bytes a frame costs per pixel beyond the model: its pixels, decoded and as a tensor, and the
/// resize to the network's input.
const FRAME_BYTES_PER_PIXEL: u64 = 3 + 3 * 4 + 3 * 4;

/// [`memory_for`] `per_pixel` bytes for each pixel of `what`, `width` x `height` (any size: a
/// zero-stride view may claim more pixels than memory has bytes).
pub fn pixels_fit(what: &str, width: usize, height: usize, per_pixel: u64) -> PyResult<()> {
    let bytes = (width as u64)
        .saturating_mul(height as u64)
        .saturating_mul(per_pixel);
    memory_for(&format!("{what} of {width}x{height}"), bytes)
}

/// Raises MemoryError, before allocating, where `bytes` exceed what the process may use.
pub fn memory_for(what: &str, bytes: u64) -> PyResult<()> {
    manydepth_io::resources::check_memory(what, bytes)
        .map_err(|e| pyo3::exceptions::PyMemoryError::new_err(e.to_string()))
}

/// Refuses what is not a real number: booleans (which Python counts as integers), complex
/// numbers, strings, numpy arrays of another kind than float or integer.
fn real_numbers(obj: &Bound<'_, PyAny>) -> PyResult<()> {
    let refuse = |what: String| {
        Err(PyTypeError::new_err(format!(
            "intrinsics: expected real numbers, got {what}"
        )))
    };
    if let Ok(array) = obj.cast::<numpy::PyUntypedArray>() {
        let kind = array.dtype().kind();
        return match kind {
            b'f' | b'i' | b'u' => Ok(()),
            _ => refuse(format!("an array of dtype {}", array.dtype())),
        };
    }
    if obj.is_instance_of::<pyo3::types::PyBool>() || obj.is_instance_of::<PyString>() {
        return refuse(obj.get_type().name()?.to_string());
    }
    if obj.is_instance_of::<pyo3::types::PyFloat>() || obj.is_instance_of::<pyo3::types::PyInt>() {
        return Ok(());
    }
    if let Ok(items) = obj.try_iter() {
        for item in items {
            real_numbers(&item?)?;
        }
        return Ok(());
    }
    // numpy scalars: float64, int32, ... (their dtype says what they are).
    match obj.getattr("dtype").and_then(|d| d.getattr("kind")) {
        Ok(kind) if matches!(kind.extract::<String>()?.as_str(), "f" | "i" | "u") => Ok(()),
        _ => refuse(obj.get_type().name()?.to_string()),
    }
}

/// The published 3x3 intrinsics normalised by the image size, as a numpy array or nested lists.
pub fn intrinsics_arg(py: Python<'_>, obj: &Bound<'_, PyAny>) -> PyResult<Intrinsics> {
    if obj.is_instance_of::<PyString>() {
        return Err(PyTypeError::new_err(
            "intrinsics: expected a 3x3 matrix (numpy array or nested lists), got a string",
        ));
    }
    real_numbers(obj)?;
    let k: [[f64; 3]; 3] = obj.extract().map_err(|_| {
        errors::intrinsics(
            "intrinsics: expected a 3x3 matrix of numbers (numpy array or nested lists), \
             normalised by the image width (row 0) and height (row 1)"
                .into(),
        )
    })?;
    Intrinsics::new(k).map_err(|problem| {
        py_error(
            py,
            manydepth::Error::Intrinsics {
                path: None,
                problem,
            },
        )
    })
}

/// A mode by its name.
pub fn mode_arg(mode: &str) -> PyResult<Mode> {
    mode.parse::<Mode>().map_err(|_| {
        errors::invalid_value(format!("mode: '{mode}' is not one of multi, mono, static"))
    })
}

/// An output size, (height, width), each from 1 to 16384.
pub fn resize_arg(resize_to: Option<(usize, usize)>) -> PyResult<Option<(usize, usize)>> {
    match resize_to {
        Some((h, w)) if h == 0 || w == 0 || h > 16384 || w > 16384 => Err(errors::invalid_value(
            format!("resize_to: (height, width) from 1 to 16384 each, got ({h}, {w})"),
        )),
        other => Ok(other),
    }
}
