//! The library's errors: each names the file or the input and what is wrong with it.

use std::path::PathBuf;

use crate::predict::Mode;

/// What went wrong; every variant that concerns a file carries its path.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A model folder or one of its network files is unusable.
    #[error("{}: {problem}", path.display())]
    Checkpoint {
        /// The folder or the network file.
        path: PathBuf,
        /// What is wrong with it.
        problem: CheckpointProblem,
    },
    /// An image file cannot be read, decoded or written.
    #[error("{}: {problem}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// A camera description is unusable.
    #[error("{}: {problem}", path.as_ref().map_or("intrinsics".into(), |p| p.display().to_string()))]
    Intrinsics {
        /// The file it came from, when it came from one.
        path: Option<PathBuf>,
        /// What is wrong with it.
        problem: IntrinsicsProblem,
    },
    /// An input tensor or image does not have the shape the model needs.
    #[error("{what} has shape {found:?}, the model needs {expected:?}")]
    InputShape {
        /// Which input.
        what: &'static str,
        /// Its shape.
        found: Vec<usize>,
        /// The shape the model was built for.
        expected: Vec<usize>,
    },
    /// Two frames of a pair are too different in size to come from one camera.
    #[error("frame sizes differ: {}x{} and {}x{} (more than 5%)", previous.0, previous.1, target.0, target.1)]
    FrameSizes {
        /// The lookup frame's width and height.
        previous: (u32, u32),
        /// The current frame's width and height.
        target: (u32, u32),
    },
    /// Multi-frame prediction was asked for without a previous frame.
    #[error("{0} mode needs the previous frame")]
    NeedsSource(Mode),
    /// A device name could not be understood or opened.
    #[error(transparent)]
    Device(#[from] DeviceError),
    /// A model name that is not one of the authors' models (and no folder of that name).
    #[error("'{name}' is neither a model folder nor a known model name (known: {known})")]
    UnknownModel {
        /// The name given.
        name: String,
        /// The known names.
        known: String,
    },
    /// A published model could not be fetched.
    #[error(
        "cannot fetch {url}: {problem}; offline or refused, download it by hand and unzip its \
         networks (encoder.pth, depth.pth, ...) into {}", folder.display()
    )]
    Fetch {
        /// The archive's address.
        url: String,
        /// The folder it unpacks into.
        folder: PathBuf,
        /// What went wrong.
        problem: String,
    },
    /// A published model's folder in the cache does not load.
    #[error(
        "the cached model {name} is unusable ({source}); fetch it again with `manydepth weights \
         fetch {name} --force`"
    )]
    CachedModel {
        /// The model's name.
        name: &'static str,
        /// Why it does not load.
        source: Box<Error>,
    },
    /// A file could not be written whole.
    #[error(transparent)]
    Output(#[from] manydepth_io::Error),
    /// A value is outside the range the model accepts.
    #[error("{what}: {problem}")]
    Invalid {
        /// The value (an option or a parameter).
        what: &'static str,
        /// The rule it breaks.
        problem: String,
    },
}

/// Why a model folder or network file cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointProblem {
    /// The folder does not exist.
    #[error("model folder not found")]
    FolderNotFound,
    /// A network of the model has no file in the folder.
    #[error("missing {stem}.pth (or {stem}.safetensors)")]
    MissingNetwork {
        /// The file name without its extension (`encoder`, `depth`, ...).
        stem: &'static str,
    },
    /// The file is not a readable checkpoint of its kind.
    #[error("not a readable {format} file: {detail}")]
    Unreadable {
        /// `PyTorch checkpoint` or `safetensors`.
        format: &'static str,
        /// The reader's message.
        detail: String,
    },
    /// A tensor the network needs is absent.
    #[error("missing tensor '{name}' ({count} missing in all)")]
    MissingTensor {
        /// The tensor's official name.
        name: String,
        /// How many tensors are missing.
        count: usize,
    },
    /// A tensor has another shape than the network's.
    #[error("tensor '{name}' has shape {found:?}, expected {expected:?}")]
    WrongShape {
        /// The tensor's official name.
        name: String,
        /// Its shape in the file.
        found: Vec<usize>,
        /// The network's.
        expected: Vec<usize>,
    },
    /// A tensor holds NaN or infinite values (a diverged training run).
    #[error("tensor '{name}' has non-finite values")]
    NonFinite {
        /// The tensor's official name.
        name: String,
    },
    /// The encoder's metadata (resolution, depth-bin range, architecture) is absent or wrong.
    #[error("{0}")]
    Metadata(String),
    /// `.pth` files need the `pytorch` cargo feature.
    #[error("reading .pth files needs the `pytorch` cargo feature of manydepth")]
    PytorchDisabled,
}

/// Why a camera description cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IntrinsicsProblem {
    /// The file is not a 3x3 JSON array of numbers.
    #[error("intrinsics must be a 3x3 JSON array of numbers ({0})")]
    Parse(String),
    /// A value is NaN or infinite.
    #[error("the intrinsics matrix has non-finite values")]
    NonFinite,
    /// The matrix is singular.
    #[error("the intrinsics matrix is not invertible")]
    Singular,
    /// The matrix is not a pinhole camera's `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`.
    #[error(
        "not a camera matrix: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with the last row \
         [0, 0, 1] and zeros below the diagonal, got {0:?}"
    )]
    NotACamera([[f64; 3]; 3]),
    /// The values are in pixels, or otherwise outside what normalised intrinsics can be.
    #[error(
        "{problem}: the intrinsics must be normalised by the image size, row 0 divided by the \
         width and row 1 by the height (KITTI: [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]), \
         so that 0 < fx, fy <= {max_focal} and the principal point lies in the image \
         (0 <= cx, cy <= 1){hint}"
    )]
    NotNormalised {
        /// What is out of range.
        problem: String,
        /// The largest normalised focal length accepted.
        max_focal: f64,
        /// What dividing by the image size would give, where it is known.
        hint: String,
    },
}

/// Why a device cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DeviceError {
    /// The name is not one of the known devices.
    #[error("unknown device '{0}' (expected cpu, cuda, cuda:N, wgpu, wgpu:N or vulkan)")]
    Unknown(String),
    /// The device's backend was not compiled into this build.
    #[error("device '{device}' needs the `{feature}` cargo feature, which this build does not have (rebuild with --features {feature})")]
    NotCompiled {
        /// The device asked for.
        device: String,
        /// The cargo feature that compiles its backend in.
        feature: &'static str,
    },
    /// The device exists in this build but could not be started.
    #[error("device '{device}' cannot be opened: {reason}")]
    Unavailable {
        /// The device asked for.
        device: String,
        /// What the backend said.
        reason: String,
    },
}

/// What is wrong with the contents of a value or file being parsed (the caller names the
/// file: [`Error::Image`], `Error::file` of the training crate, ...).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ParseError(pub String);

impl From<String> for ParseError {
    fn from(problem: String) -> Self {
        ParseError(problem)
    }
}

impl From<&str> for ParseError {
    fn from(problem: &str) -> Self {
        ParseError(problem.to_string())
    }
}

impl From<ParseError> for String {
    fn from(e: ParseError) -> Self {
        e.0
    }
}

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }

    /// A problem with the model folder or network file `path`.
    pub(crate) fn checkpoint(path: impl Into<PathBuf>, problem: CheckpointProblem) -> Self {
        Error::Checkpoint {
            path: path.into(),
            problem,
        }
    }
}
