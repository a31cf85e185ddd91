//! Training and evaluation errors: each names the file, option or step it concerns.

use std::path::{Path, PathBuf};

/// What went wrong in training or evaluation.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A model folder, camera or input the model crate refused.
    #[error(transparent)]
    Model(#[from] manydepth::Error),
    /// An output that breaks the output rule, or one that could not be written whole; frames
    /// that cannot be listed; memory or disk that is not there.
    #[error(transparent)]
    Output(#[from] manydepth_io::Error),
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A data file (image, split, calibration, ground truth, poses) is missing or malformed.
    #[error("{}: {problem}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// An option is out of range or contradicts another one.
    #[error("{option}: {problem}")]
    Option {
        /// The option, as the command line spells it.
        option: String,
        /// The rule it breaks.
        problem: String,
    },
    /// Training was interrupted (Ctrl-C); it stopped after a step and saved a checkpoint there.
    #[error("interrupted after step {step}; saved {} (continue with --resume)", checkpoint.display())]
    Interrupted {
        /// The last step taken.
        step: usize,
        /// The checkpoint written at that step.
        checkpoint: PathBuf,
    },
    /// A resumed run was given options that change what it computes.
    #[error("a resumed run keeps what it computes, and these differ from the run being resumed ({}): {}; \
             resume without them, or start a new run (another model name)",
            state.display(),
            changes.iter().map(|c| format!("{} {} (was {})", c.field, c.given, c.stored)).collect::<Vec<_>>().join(", "))]
    ResumeChanged {
        /// The stored run's state file.
        state: PathBuf,
        /// Each field that differs.
        changes: Vec<Change>,
    },
    /// Another process is training into the same run folder.
    #[error("{}: another training run (process {pid}) is writing this run folder; wait for it, or choose another model name", path.display())]
    RunInUse {
        /// The run folder.
        path: PathBuf,
        /// The process holding it (as it wrote itself in the lock file).
        pid: String,
    },
    /// Training produced a non-finite loss or non-finite weights.
    #[error("{what} became {loss} at step {step} (epoch {epoch}); nothing was saved after it, the last good checkpoint is {}",
            last_checkpoint.as_ref().map_or("none".into(), |p| p.display().to_string()))]
    Diverged {
        /// What: the loss, or a parameter by its module path.
        what: String,
        /// The loss value (NaN for a parameter).
        loss: f64,
        /// The step that produced it.
        step: usize,
        /// Its epoch.
        epoch: usize,
        /// The newest checkpoint written before it.
        last_checkpoint: Option<PathBuf>,
    },
}

/// A field whose value differs between a stored run and the options given.
#[derive(Debug, Clone, PartialEq)]
pub struct Change {
    /// The field, `schedule.learning_rate`.
    pub field: String,
    /// Its value in the stored run.
    pub stored: String,
    /// The value given.
    pub given: String,
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A problem with the data file `path`.
    pub fn file(path: impl AsRef<Path>, problem: impl Into<String>) -> Self {
        Error::File {
            path: path.as_ref().to_path_buf(),
            problem: problem.into(),
        }
    }

    /// An option that breaks a rule.
    pub fn option(option: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::Option {
            option: option.into(),
            problem: problem.into(),
        }
    }
}

/// The rule for a factor option: finite and above 0.
pub(crate) fn factor_above_zero(field: &str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(Error::option(
            field,
            format!("must be finite and above 0 (got {value})"),
        ))
    }
}

/// Attaches the path to an I/O error.
pub(crate) trait IoContext<T> {
    /// The error as [`Error::Io`] on `path`.
    fn at(self, path: &Path) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: &Path) -> Result<T> {
        self.map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}
