//! The run's folder: locked while a run writes it, and never an input of the run.

use std::fs::File;
use std::io::Write;
use std::path::Path;

use super::options::{EncoderInit, TrainOptions};
use crate::error::{Error, IoContext, Result};

/// Takes the run folder for this process: an advisory lock on `.lock` (released when the
/// process ends, however it ends), holding its process id for the message another run gets.
pub(super) fn lock_run(run_dir: &Path) -> Result<File> {
    std::fs::create_dir_all(run_dir).at(run_dir)?;
    let path = run_dir.join(".lock");
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .at(&path)?;
    match file.try_lock() {
        Ok(()) => {
            file.set_len(0).at(&path)?;
            write!(file, "{}", std::process::id()).at(&path)?;
            Ok(file)
        }
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::RunInUse {
            path: run_dir.to_path_buf(),
            pid: std::fs::read_to_string(&path).unwrap_or_else(|_| "unknown".into()),
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(Error::Io { path, source: e }),
    }
}

/// The run folder (which `overwrite` empties) may not be, hold or lie inside any input.
pub(super) fn check_run_folder(options: &TrainOptions, run_dir: &Path) -> Result<()> {
    use manydepth_io::output::{check, Output};
    let mut inputs: Vec<(&str, &Path)> = vec![
        ("data.data_path", &options.data.data_path),
        ("data.splits_dir", &options.data.splits_dir),
    ];
    inputs.extend(
        options
            .data
            .intrinsics
            .as_deref()
            .map(|p| ("data.intrinsics", p)),
    );
    if let Some(load) = &options.model.load_weights {
        inputs.push(("model.load_weights", &load.folder));
    }
    if let Some(dir) = &options.model.mono_weights_folder {
        inputs.push(("model.mono_weights_folder", dir));
    }
    if let EncoderInit::ImageNet(file) = &options.model.encoder_init {
        inputs.push(("model.encoder_init", file));
    }
    let run = Output::replaced("the run folder (run.log_dir/run.model_name)", run_dir);
    Ok(check(&inputs, &[run])?)
}
