//! The one rule every command's outputs follow, checked before any work ([`check`]): an output
//! is a regular file (or a folder, where a folder is meant) or a path that does not exist yet;
//! never a device, FIFO or socket; never a path that an input of the command is, contains or
//! lies inside (compared by canonical path and by file identity, so that links and other
//! spellings are caught); never two outputs of one command on one path.
//!
//! Outputs are then written through a [`Transaction`]: under temporary names beside their
//! destinations, renamed into place together only when all are complete, so that a failure
//! (a full disk, a name too long, an interrupt) leaves what was there before and nothing else.
//! An interrupted process removes what it staged with [`remove_staged`] (the programs call it
//! from their Ctrl-C handler).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::error::{Error, Result};

/// What an output is meant to be.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A file.
    File,
    /// A folder the command writes files into (each file an output of its own).
    Folder,
    /// A folder the command may empty or replace (a training run's, with `--overwrite`): it
    /// must hold no input either.
    Replaced,
}

/// One output of a command, with the option that names it.
#[derive(Debug, Clone, Copy)]
pub struct Output<'a> {
    /// The option (`--out`), or what the output is where no option names it.
    pub option: &'a str,
    /// The path.
    pub path: &'a Path,
    /// File or folder.
    pub kind: Kind,
}

impl<'a> Output<'a> {
    /// A file output.
    pub fn file(option: &'a str, path: &'a Path) -> Self {
        Output {
            option,
            path,
            kind: Kind::File,
        }
    }

    /// A folder the command writes files into.
    pub fn folder(option: &'a str, path: &'a Path) -> Self {
        Output {
            option,
            path,
            kind: Kind::Folder,
        }
    }

    /// A folder the command may empty or replace.
    pub fn replaced(option: &'a str, path: &'a Path) -> Self {
        Output {
            option,
            path,
            kind: Kind::Replaced,
        }
    }
}

/// The path as the file system resolves it; for one that does not exist yet, its nearest
/// existing ancestor resolved, joined with the rest.
pub fn resolved(path: &Path) -> PathBuf {
    if let Ok(p) = path.canonicalize() {
        return p;
    }
    let absolute = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().unwrap_or_default().join(path)
    };
    let mut rest = vec![];
    let mut here = absolute.as_path();
    loop {
        if let Ok(p) = here.canonicalize() {
            let mut out = p;
            for part in rest.iter().rev() {
                out.push(part);
            }
            return out;
        }
        match (here.parent(), here.file_name()) {
            (Some(parent), Some(name)) => {
                rest.push(name.to_os_string());
                here = parent;
            }
            _ => return absolute,
        }
    }
}

/// A file's device and inode: two paths with one identity are one file.
type FileId = (u64, u64);

/// The identity of an existing path (none elsewhere, or off Unix).
fn identity(path: &Path) -> Option<FileId> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()))
    }
    #[cfg(not(unix))]
    {
        let _ = path;
        None
    }
}

/// What an existing path is, in words, where it is not a regular file or folder.
fn special(meta: &std::fs::Metadata) -> Option<&'static str> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = meta.file_type();
        if t.is_block_device() || t.is_char_device() {
            return Some("a device");
        }
        if t.is_fifo() {
            return Some("a FIFO");
        }
        if t.is_socket() {
            return Some("a socket");
        }
    }
    let _ = meta;
    None
}

/// Checks every output of a command against the rule (see the module doc), before any work:
/// `inputs` are the command's inputs by option, files and folders alike.
pub fn check(inputs: &[(&str, &Path)], outputs: &[Output]) -> Result<()> {
    let refuse = |o: &Output, problem: String| Error::Output {
        option: o.option.to_string(),
        path: o.path.to_path_buf(),
        problem,
    };
    let inputs: Vec<(&str, PathBuf, Option<FileId>)> = inputs
        .iter()
        .map(|(option, p)| (*option, resolved(p), identity(p)))
        .collect();
    let mut seen: Vec<(PathBuf, &str)> = vec![];
    for o in outputs {
        check_location(o).map_err(|problem| refuse(o, problem))?;
        let out = resolved(o.path);
        let id = identity(o.path);
        for (option, input, input_id) in &inputs {
            let same = out == *input || (id.is_some() && id == *input_id);
            let problem = if same {
                format!("is the {option} input; the command would write over it")
            } else if out.starts_with(input) {
                format!(
                    "lies inside the {option} input {}; outputs never go into an input",
                    input.display()
                )
            } else if o.kind == Kind::Replaced && input.starts_with(&out) {
                format!(
                    "holds the {option} input {}; the command would write over it",
                    input.display()
                )
            } else {
                continue;
            };
            return Err(refuse(o, format!("{problem} (choose another output)")));
        }
        if let Some((_, other)) = seen.iter().find(|(p, _)| *p == out) {
            return Err(refuse(
                o,
                format!("is also the {other} output: two outputs of one command on one path"),
            ));
        }
        seen.push((out, o.option));
    }
    Ok(())
}

/// What an output path is, or where it would be made: a regular file or folder as meant, or
/// nothing yet in a folder that can be written.
fn check_location(o: &Output) -> std::result::Result<(), String> {
    if let Ok(meta) = std::fs::metadata(o.path) {
        if let Some(what) = special(&meta) {
            return Err(format!(
                "is {what}, not a regular file: it is left as it is"
            ));
        }
        return match (o.kind, meta.is_dir()) {
            (Kind::File, true) => Err("is a folder, where a file is written".into()),
            (Kind::Folder | Kind::Replaced, false) => {
                Err("is a file, where a folder is written".into())
            }
            // An existing folder output must take new files.
            (Kind::Folder | Kind::Replaced, true) => {
                probe(o.path).map_err(|e| format!("cannot be written: {e}"))
            }
            (Kind::File, false) => {
                let dir = o.path.parent().filter(|d| !d.as_os_str().is_empty());
                probe(dir.unwrap_or(Path::new(".")))
                    .map_err(|e| format!("its folder cannot be written: {e}"))
            }
        };
    }
    if std::fs::symlink_metadata(o.path).is_ok() {
        return Err("is a broken link: it is left as it is".into());
    }
    let mut dir = o.path.parent().filter(|d| !d.as_os_str().is_empty());
    while let Some(d) = dir {
        if d.exists() {
            break;
        }
        dir = d.parent().filter(|p| !p.as_os_str().is_empty());
    }
    let dir = dir.unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(format!("{} is not a folder", dir.display()));
    }
    names_fit(o.path).map_err(|e| e.to_string())?;
    probe(dir).map_err(|e| format!("{} cannot be written: {e}", dir.display()))
}

/// Refuses a path that does not exist yet where one of its new names is longer than its file
/// system takes: found before any work, not when the finished output is renamed into place.
fn names_fit(path: &Path) -> std::io::Result<()> {
    let mut new_names = vec![];
    let mut here = Some(path);
    while let Some(p) = here.filter(|p| !p.as_os_str().is_empty() && !p.exists()) {
        new_names.extend(p.file_name());
        here = p.parent();
    }
    let existing = here.filter(|p| !p.as_os_str().is_empty());
    let limit = name_max(existing.unwrap_or(Path::new(".")));
    match new_names.iter().find(|n| n.len() > limit) {
        Some(name) => Err(std::io::Error::new(
            std::io::ErrorKind::InvalidFilename,
            format!(
                "the name {:?} is {} bytes, longer than the {limit} its file system takes",
                name,
                name.len()
            ),
        )),
        None => Ok(()),
    }
}

/// The longest file name the file system holding `dir` takes (255 where it cannot say).
fn name_max(dir: &Path) -> usize {
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        if let Ok(path) = std::ffi::CString::new(dir.as_os_str().as_bytes()) {
            // SAFETY: pathconf reads a NUL-terminated path and returns a number or -1.
            let max = unsafe { libc::pathconf(path.as_ptr(), libc::_PC_NAME_MAX) };
            if max > 0 {
                return max as usize;
            }
        }
    }
    let _ = dir;
    255
}

/// Creates and removes a file in the folder `dir`.
fn probe(dir: &Path) -> std::io::Result<()> {
    let probe = dir.join(format!(".manydepth-probe-{}", std::process::id()));
    std::fs::File::create(&probe)?;
    std::fs::remove_file(&probe)
}

/// Paths this process has staged and not yet renamed into place, for [`remove_staged`].
static STAGED: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn staged() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    STAGED.lock().unwrap_or_else(|e| e.into_inner())
}

/// Removes every file and folder this process staged and did not commit: what an interrupt
/// handler calls before the process exits, so that an interrupted command leaves nothing.
pub fn remove_staged() {
    for path in staged().drain(..) {
        if path.is_dir() {
            let _ = std::fs::remove_dir_all(&path);
        } else {
            let _ = std::fs::remove_file(&path);
        }
    }
}

/// Registers scratch space of this process (a temporary folder) for [`remove_staged`].
pub fn register_scratch(path: &Path) {
    staged().push(path.to_path_buf());
}

/// Forgets a path [`register_scratch`] registered (the caller removed it).
pub fn forget_scratch(path: &Path) {
    staged().retain(|p| p != path);
}

/// A sibling temporary path for `path`, unique to this process.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // Short enough to fit wherever the destination's name fits, within the usual 255 bytes.
    let mut name = name;
    while name.len() > 200 {
        name.pop();
    }
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Outputs written together: each under a temporary name beside its destination, all renamed
/// into place by [`Transaction::commit`]; dropped without it, what was staged is removed, and so
/// are the folders it created.
#[derive(Debug, Default)]
pub struct Transaction {
    /// (temporary, destination).
    files: Vec<(PathBuf, PathBuf)>,
    /// The destinations as the file system resolves them: none may be staged twice.
    destinations: std::collections::HashSet<PathBuf>,
    /// Folders made for the destinations, outermost first.
    made: Vec<PathBuf>,
}

impl Transaction {
    /// An empty transaction.
    pub fn new() -> Self {
        Self::default()
    }

    /// The temporary path to write `destination`'s contents to; its folder is made. A name
    /// its file system cannot hold is refused here, before anything is written.
    pub fn stage(&mut self, destination: &Path) -> Result<PathBuf> {
        names_fit(destination).map_err(|e| Error::io(destination, e))?;
        if !self.destinations.insert(resolved(destination)) {
            return Err(Error::Output {
                option: "an output".into(),
                path: destination.to_path_buf(),
                problem: "is written twice: two outputs of one command on one path".into(),
            });
        }
        if let Some(dir) = destination.parent().filter(|d| !d.as_os_str().is_empty()) {
            self.make_folder(dir)?;
        }
        let tmp = temp_path(destination);
        staged().push(tmp.clone());
        self.files.push((tmp.clone(), destination.to_path_buf()));
        Ok(tmp)
    }

    /// Writes `bytes` as `destination`'s contents.
    pub fn write(&mut self, destination: &Path, bytes: &[u8]) -> Result<()> {
        let tmp = self.stage(destination)?;
        std::fs::write(&tmp, bytes).map_err(|e| Error::io(destination, e))
    }

    /// Makes `dir` and the folders above it that are missing, remembering them.
    fn make_folder(&mut self, dir: &Path) -> Result<()> {
        let mut missing = vec![];
        let mut here = Some(dir);
        while let Some(d) = here.filter(|d| !d.as_os_str().is_empty() && !d.exists()) {
            missing.push(d.to_path_buf());
            here = d.parent();
        }
        for d in missing.into_iter().rev() {
            std::fs::create_dir(&d).map_err(|e| Error::io(&d, e))?;
            staged().push(d.clone());
            self.made.push(d);
        }
        Ok(())
    }

    /// Renames every staged file into place, replacing what was there. Where a rename fails,
    /// the files not yet renamed are removed when the transaction drops.
    pub fn commit(mut self) -> Result<()> {
        let mut placed = 0;
        let failure = self.files.iter().find_map(|(tmp, destination)| {
            match std::fs::rename(tmp, destination) {
                Ok(()) => {
                    placed += 1;
                    None
                }
                Err(e) => Some(Error::io(destination, e)),
            }
        });
        let placed: Vec<_> = self.files.drain(..placed).collect();
        let mut registry = staged();
        registry.retain(|p| !placed.iter().any(|(tmp, _)| tmp == p));
        match failure {
            Some(error) => Err(error),
            None => {
                registry.retain(|p| !self.made.contains(p));
                self.made.clear();
                Ok(())
            }
        }
    }
}

impl Drop for Transaction {
    fn drop(&mut self) {
        let mut registry = staged();
        for (tmp, _) in self.files.drain(..) {
            let _ = std::fs::remove_file(&tmp);
            registry.retain(|p| *p != tmp);
        }
        for d in self.made.drain(..).rev() {
            let _ = std::fs::remove_dir(&d);
            registry.retain(|p| *p != d);
        }
    }
}

/// Writes one file whole or not at all: `write` fills a temporary sibling, renamed into place.
pub fn atomic_write_with<E: From<Error>>(
    path: &Path,
    write: impl FnOnce(&Path) -> std::result::Result<(), E>,
) -> std::result::Result<(), E> {
    let mut transaction = Transaction::new();
    let tmp = transaction.stage(path)?;
    write(&tmp)?;
    transaction.commit()?;
    Ok(())
}

/// Writes `bytes` to `path` whole or not at all.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    atomic_write_with(path, |tmp| {
        std::fs::write(tmp, bytes).map_err(|e| Error::io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outputs_over_inputs_devices_and_each_other_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        std::fs::create_dir(&data).unwrap();
        let split = data.join("split.txt");
        std::fs::write(&split, "a 1 l\n").unwrap();
        let inputs = [("--data-path", data.as_path())];
        let err = |outputs: &[Output]| check(&inputs, outputs).unwrap_err().to_string();
        let spelled = dir.path().join("data/../data/split.txt");
        assert!(err(&[Output::file("--out", &spelled)]).contains("lies inside the --data-path"));
        assert!(err(&[Output::replaced("--log-dir", dir.path())]).contains("holds the --data-path"));
        check(&inputs, &[Output::folder("--out", dir.path())]).unwrap();
        let out = dir.path().join("out.json");
        assert!(
            err(&[Output::file("--json", &out), Output::file("--save", &out)])
                .contains("also the --json output")
        );
        assert!(err(&[Output::file("--out", dir.path())]).contains("is a folder"));
        check(&inputs, &[Output::file("--out", &out)]).unwrap();
        #[cfg(unix)]
        {
            let link = dir.path().join("link");
            std::fs::hard_link(&split, &link).unwrap();
            assert!(check(
                &[("--split-file", split.as_path())],
                &[Output::file("--out", &link)]
            )
            .unwrap_err()
            .to_string()
            .contains("is the --split-file input"));
            assert!(err(&[Output::file("--out", Path::new("/dev/null"))]).contains("a device"));
        }
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1 + usize::from(cfg!(unix)),
            "nothing left behind but the data and the link"
        );
    }

    #[test]
    fn a_transaction_lands_whole_or_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("x/a.txt"), dir.path().join("x/b.txt"));
        {
            let mut t = Transaction::new();
            t.write(&a, b"a").unwrap();
            t.write(&b, b"b").unwrap();
        }
        assert!(!dir.path().join("x").exists(), "dropped: nothing left");
        let mut t = Transaction::new();
        t.write(&a, b"a").unwrap();
        t.write(&b, b"b").unwrap();
        t.commit().unwrap();
        assert_eq!(std::fs::read(&b).unwrap(), b"b");
        assert_eq!(std::fs::read_dir(dir.path().join("x")).unwrap().count(), 2);
        assert!(!staged().iter().any(|p| p.starts_with(dir.path())));
    }

    #[test]
    fn a_name_too_long_is_refused_before_anything_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let long = dir.path().join("x").join("n".repeat(300));
        let err = check(&[], &[Output::file("--out", &long)]).unwrap_err();
        assert!(err.to_string().contains("300 bytes"), "{err}");
        {
            let mut t = Transaction::new();
            t.write(&dir.path().join("x/a.txt"), b"a").unwrap();
            let err = t.write(&long, b"b").unwrap_err();
            assert!(err.to_string().contains("longer than"), "{err}");
            let err = t.write(&dir.path().join("x/../x/a.txt"), b"c").unwrap_err();
            assert!(err.to_string().contains("written twice"), "{err}");
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
