//! The module's exceptions: one class per kind of library error, all subclasses of
//! `ManyDepthError`, and of the standard base a caller catches for that kind: `ValueError` for
//! bad values and shapes, `OSError` for files. pyo3 gives an exception class one base, so these
//! are made with Python's `type()` when the module loads.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use pyo3::exceptions::{PyException, PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyTuple, PyType};

/// A kind of error, by its class.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Anything else.
    ManyDepth,
    /// A model folder or network file (an `OSError`).
    Checkpoint,
    /// An image file (an `OSError`).
    Image,
    /// Intrinsics that describe no camera (a `ValueError`).
    Intrinsics,
    /// An input of a shape the model cannot take (a `ValueError`).
    InputShape,
    /// A device that cannot be used.
    Device,
    /// A value outside its range (a `ValueError`).
    InvalidValue,
    /// A file or folder that cannot be read or written (an `OSError`).
    File,
}

/// Name, standard base and doc of each class after the base class.
const CLASSES: [(Kind, &str, Base, &str); 7] = [
    (
        Kind::Checkpoint,
        "CheckpointError",
        Base::OsError,
        "A model folder or one of its network files is missing, unreadable or of the wrong \
         shape, or a named model cannot be fetched.",
    ),
    (
        Kind::Image,
        "ImageError",
        Base::OsError,
        "An image file cannot be read or decoded.",
    ),
    (
        Kind::Intrinsics,
        "IntrinsicsError",
        Base::ValueError,
        "The intrinsics do not describe a camera (not finite, singular, or not normalised).",
    ),
    (
        Kind::InputShape,
        "InputShapeError",
        Base::ValueError,
        "An input has a shape the model cannot take, or two frames of a pair differ in size.",
    ),
    (
        Kind::Device,
        "DeviceError",
        Base::None,
        "A device name is not understood, its backend is not compiled in, or it cannot be \
         opened.",
    ),
    (
        Kind::InvalidValue,
        "InvalidValueError",
        Base::ValueError,
        "A value is outside the range the model accepts.",
    ),
    (
        Kind::File,
        "FileError",
        Base::OsError,
        "A file or folder cannot be read or written.",
    ),
];

#[derive(Debug, Clone, Copy)]
enum Base {
    None,
    ValueError,
    OsError,
}

/// The classes, made once.
static TYPES: PyOnceLock<Vec<(Kind, Py<PyType>)>> = PyOnceLock::new();

fn types(py: Python<'_>) -> PyResult<&Vec<(Kind, Py<PyType>)>> {
    TYPES.get_or_try_init(py, || {
        let make = |name: &str, bases: Vec<Bound<'_, PyType>>, doc: &str| -> PyResult<Py<PyType>> {
            let namespace = PyDict::new(py);
            namespace.set_item("__doc__", doc)?;
            namespace.set_item("__module__", "manydepth_rs")?;
            let class =
                py.get_type::<PyType>()
                    .call1((name, PyTuple::new(py, bases)?, namespace))?;
            Ok(class.cast_into::<PyType>()?.unbind())
        };
        let base = make(
            "ManyDepthError",
            vec![py.get_type::<PyException>()],
            "Base class of every manydepth_rs error. `path` is the file concerned (or None), \
             `problem` what is wrong.",
        )?;
        let mut all = vec![(Kind::ManyDepth, base.clone_ref(py))];
        for (kind, name, standard, doc) in CLASSES {
            let mut bases = vec![base.bind(py).clone()];
            match standard {
                Base::ValueError => bases.push(py.get_type::<PyValueError>()),
                Base::OsError => bases.push(py.get_type::<PyOSError>()),
                Base::None => {}
            }
            all.push((kind, make(name, bases, doc)?));
        }
        Ok(all)
    })
}

/// Adds every class to the module.
pub fn register(module: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = module.py();
    for (kind, class) in types(py)? {
        let name = match kind {
            Kind::ManyDepth => "ManyDepthError",
            _ => CLASSES
                .iter()
                .find(|c| c.0 == *kind)
                .map(|c| c.1)
                .unwrap_or("ManyDepthError"),
        };
        module.add(name, class.bind(py))?;
    }
    Ok(())
}

/// An exception of `kind` with its message, `path` and `problem`.
pub fn raise(
    py: Python<'_>,
    kind: Kind,
    message: String,
    path: Option<PathBuf>,
    problem: String,
) -> PyErr {
    let class = match types(py) {
        Ok(all) => all
            .iter()
            .find(|(k, _)| *k == kind)
            .map(|(_, class)| class.bind(py).clone()),
        Err(e) => return e,
    };
    let Some(class) = class else {
        return PyException::new_err(message);
    };
    let err = PyErr::from_type(class, message);
    let value = err.value(py);
    // Setting attributes on a fresh exception instance cannot fail.
    let _ = value.setattr("path", path.map(|p| p.display().to_string()));
    let _ = value.setattr("problem", problem);
    err
}

/// An [`Kind::InputShape`] error (also a `ValueError`) saying `message`.
pub fn input_shape(message: String) -> PyErr {
    Python::attach(|py| raise(py, Kind::InputShape, message.clone(), None, message))
}

/// An [`Kind::InvalidValue`] error (also a `ValueError`) saying `message`.
pub fn invalid_value(message: String) -> PyErr {
    Python::attach(|py| raise(py, Kind::InvalidValue, message.clone(), None, message))
}

/// An [`Kind::Intrinsics`] error (also a `ValueError`) saying `message`.
pub fn intrinsics(message: String) -> PyErr {
    Python::attach(|py| raise(py, Kind::Intrinsics, message.clone(), None, message))
}

/// The Python exception of a library error, with its `path` and `problem`.
pub fn py_error(py: Python<'_>, error: manydepth::Error) -> PyErr {
    use manydepth::Error as E;
    let message = error.to_string();
    let (kind, path, problem) = match &error {
        E::Checkpoint { path, problem } => {
            (Kind::Checkpoint, Some(path.clone()), problem.to_string())
        }
        E::CachedModel { source, .. } => (Kind::Checkpoint, None, source.to_string()),
        E::Fetch {
            folder, problem, ..
        } => (Kind::Checkpoint, Some(folder.clone()), problem.clone()),
        E::UnknownModel { .. } => (Kind::InvalidValue, None, message.clone()),
        E::Image { path, problem } => (Kind::Image, Some(path.clone()), problem.clone()),
        E::Intrinsics { path, problem } => (Kind::Intrinsics, path.clone(), problem.to_string()),
        E::InputShape { .. } | E::FrameSizes { .. } | E::NeedsSource(_) => {
            (Kind::InputShape, None, message.clone())
        }
        E::Device(_) => (Kind::Device, None, message.clone()),
        E::Invalid { problem, .. } => (Kind::InvalidValue, None, problem.clone()),
        E::Io { path, source } => (Kind::File, Some(path.clone()), source.to_string()),
        _ => (Kind::ManyDepth, None, message.clone()),
    };
    raise(py, kind, message, path, problem)
}

/// Runs `work` without the interpreter's lock; a library error becomes its exception and a
/// panic (a bug) a ManyDepthError, never a PanicException.
pub fn without_gil<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> manydepth::Result<T> + Send,
) -> PyResult<T> {
    match py.detach(|| catch_unwind(AssertUnwindSafe(work))) {
        Ok(Ok(value)) => Ok(value),
        Ok(Err(error)) => Err(py_error(py, error)),
        Err(panic) => {
            let what = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown".into());
            let message = format!("internal error (please report it): {what}");
            Err(raise(py, Kind::ManyDepth, message.clone(), None, message))
        }
    }
}
