//! No command writes over a file it was given, or writes where it would later read its own
//! outputs as inputs: every output is compared with every input by canonical path before any
//! work starts.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

/// The path as the filesystem resolves it; for a file that does not exist yet, its resolved
/// folder joined with its name.
pub fn resolved(path: &Path) -> PathBuf {
    if let Ok(p) = path.canonicalize() {
        return p;
    }
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    match (resolved_dir(&parent), path.file_name()) {
        (dir, Some(name)) => dir.join(name),
        (dir, None) => dir,
    }
}

fn resolved_dir(dir: &Path) -> PathBuf {
    dir.canonicalize().unwrap_or_else(|_| match dir.parent() {
        Some(parent) if parent != dir && !parent.as_os_str().is_empty() => {
            resolved_dir(parent).join(dir.file_name().unwrap_or_default())
        }
        _ => std::env::current_dir().unwrap_or_default().join(dir),
    })
}

/// Refuses an output that is one of the inputs (`(option, path)` pairs name them in the
/// message), before anything is read or written.
pub fn outputs_apart(inputs: &[(&str, &Path)], outputs: &[(&str, &Path)]) -> Result<()> {
    for (out_option, output) in outputs {
        let out = resolved(output);
        for (in_option, input) in inputs {
            if resolved(input) == out {
                bail!(
                    "{out_option} {}: is the {in_option} input; the command would write over \
                     it (choose another output)",
                    output.display()
                );
            }
        }
    }
    Ok(())
}

/// Refuses an output folder that directly holds input frames: the next run over that folder
/// would read the outputs written beside them as frames. (A folder above the frames' own is
/// fine: its outputs are never listed with them.)
pub fn folder_apart(out_option: &str, out: &Path, frames: &[PathBuf]) -> Result<()> {
    let out = resolved(out);
    if let Some(frame) = frames
        .iter()
        .find(|f| resolved(f).parent() == Some(out.as_path()))
    {
        bail!(
            "{out_option} {}: holds the input frame {}; the outputs written there would be read \
             as frames by the next run (choose a folder outside the input)",
            out.display(),
            frame.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_that_is_an_input_is_refused_however_it_is_spelled() {
        let dir = tempfile::tempdir().unwrap();
        let split = dir.path().join("split.txt");
        std::fs::write(&split, "a 1 l\n").unwrap();
        let spelled = dir.path().join("sub/../split.txt");
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        let err = outputs_apart(&[("--split-file", &split)], &[("--out", &spelled)])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("--out") && err.contains("--split-file"),
            "{err}"
        );
        let other = dir.path().join("gt.npz");
        outputs_apart(&[("--split-file", &split)], &[("--out", &other)]).unwrap();
        let err = folder_apart("--out", dir.path(), &[split])
            .unwrap_err()
            .to_string();
        assert!(err.contains("holds the input frame"), "{err}");
    }
}
