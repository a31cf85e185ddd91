//! Atomic file output: a reader, or a run killed half-way, never sees a half-written file.

use std::path::{Path, PathBuf};

use crate::error::Error;

/// A sibling temporary path for `path`, unique to this process.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Writes a file by letting `write` fill a temporary sibling, then renaming it into place.
/// The parent folder is created; the temporary file is removed when `write` fails.
pub fn atomic_write_with<E: From<Error>>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let tmp = temp_path(path);
    let result = write(&tmp)
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e).into()));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Writes `bytes` to `path` atomically.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> crate::Result<()> {
    atomic_write_with(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| Error::io(path, e))
    })
}

/// Checks, before any work, that `path` can be written: its nearest existing ancestor is a
/// folder in which a file can be created (a probe file is created and removed), and `path`
/// itself is not a folder. Nothing is left behind.
pub fn check_writable(path: &Path) -> crate::Result<()> {
    let not_writable = |why: String| crate::Error::Invalid {
        what: "output location",
        problem: format!("{}: {why}", path.display()),
    };
    if path.is_dir() {
        return Err(not_writable("is a folder".into()));
    }
    let mut dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    while !dir.exists() {
        dir = match dir.parent().filter(|d| !d.as_os_str().is_empty()) {
            Some(parent) => parent,
            None => Path::new("."),
        };
    }
    if !dir.is_dir() {
        return Err(not_writable(format!("{} is not a folder", dir.display())));
    }
    check_folder_writable(dir).map_err(|e| not_writable(e.to_string()))
}

/// Checks that a file can be created in the existing folder `dir`.
pub fn check_folder_writable(dir: &Path) -> std::io::Result<()> {
    let probe = temp_path(&dir.join("write-probe"));
    std::fs::File::create(&probe)?;
    std::fs::remove_file(&probe)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writable_locations_are_probed_without_a_trace() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("a/b/out.json");
        check_writable(&target).unwrap();
        assert!(!dir.path().join("a").exists(), "nothing created");
        assert!(
            check_writable(dir.path()).is_err(),
            "a folder is not a file"
        );
        let file = dir.path().join("file");
        std::fs::write(&file, b"x").unwrap();
        assert!(check_writable(&file.join("below")).is_err());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
