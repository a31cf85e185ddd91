//! The crate's errors: each names the path and, for an output, the option that gave it.

use std::path::PathBuf;

/// What went wrong.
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
    /// An output breaks the output rule (see [`crate::output`]).
    #[error("{option} {}: {problem}", path.display())]
    Output {
        /// The option (or description) that names it.
        option: String,
        /// The output.
        path: PathBuf,
        /// The rule it breaks.
        problem: String,
    },
    /// The frames of a sequence cannot be listed.
    #[error("{}: {problem}", path.display())]
    Frames {
        /// The folder, file or pattern.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// An image cannot be written.
    #[error("{}: {problem}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
    /// A piece of work needs more memory or disk than there is.
    #[error("{what} needs about {:.2} GB of {resource}, more than the {:.2} GB {limit}", *need as f64 / 1e9, *have as f64 / 1e9)]
    Resources {
        /// The work.
        what: String,
        /// `memory` or `disk space`.
        resource: &'static str,
        /// Bytes it needs.
        need: u64,
        /// Bytes there are.
        have: u64,
        /// Which limit that is.
        limit: String,
    },
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
