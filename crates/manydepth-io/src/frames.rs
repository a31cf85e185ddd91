//! The frames of a sequence on disk: a folder (sorted naturally), a glob, or one image. Hidden
//! files (`.name`, among them the `._name` resource forks that macOS leaves on other file
//! systems) are not frames; two frames of one name with two extensions are refused, since
//! their outputs would have one name.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// File extensions read as frames (every format the image decoder reads).
pub const IMAGE_EXTENSIONS: &[&str] = &[
    "png", "jpg", "jpeg", "bmp", "ppm", "pgm", "pnm", "tif", "tiff", "webp",
];

/// Compares names the way people number frames: `frame2` before `frame10`.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut a, mut b) = (a, b);
    loop {
        let (Some(ca), Some(cb)) = (a.chars().next(), b.chars().next()) else {
            return a.len().cmp(&b.len());
        };
        let (da, db) = (ca.is_ascii_digit(), cb.is_ascii_digit());
        let split = |s: &str, digits: bool| {
            s.find(|c: char| c.is_ascii_digit() != digits)
                .unwrap_or(s.len())
        };
        let (ca, ra) = a.split_at(split(a, da));
        let (cb, rb) = b.split_at(split(b, db));
        let ord = if da && db {
            let (ta, tb) = (ca.trim_start_matches('0'), cb.trim_start_matches('0'));
            ta.len()
                .cmp(&tb.len())
                .then_with(|| ta.cmp(tb))
                .then_with(|| ca.len().cmp(&cb.len()))
        } else {
            ca.cmp(cb)
        };
        if ord != Ordering::Equal {
            return ord;
        }
        (a, b) = (ra, rb);
    }
}

/// Whether `path` ends in one of `list` (case-insensitive).
pub fn has_extension(path: &Path, list: &[&str]) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| list.contains(&e.to_ascii_lowercase().as_str()))
}

/// Whether a file is hidden (its name starts with a dot).
pub fn is_hidden(path: &Path) -> bool {
    path.file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.starts_with('.'))
}

/// The frames of `input`, in natural order: the images of a folder, the files a glob pattern
/// matches, or one image.
pub fn list_frames(input: &str) -> Result<Vec<PathBuf>> {
    let path = Path::new(input);
    let fail = |problem: String| Error::Frames {
        path: path.to_path_buf(),
        problem,
    };
    let is_frame = |p: &Path| p.is_file() && !is_hidden(p) && has_extension(p, IMAGE_EXTENSIONS);
    let mut frames: Vec<PathBuf> = if path.is_dir() {
        std::fs::read_dir(path)
            .map_err(|e| Error::io(path, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| is_frame(p))
            .collect()
    } else if path.is_file() {
        vec![path.to_path_buf()]
    } else if input.contains(['*', '?', '[']) {
        glob::glob(input)
            .map_err(|e| fail(format!("bad glob pattern: {e}")))?
            .filter_map(|p| p.ok())
            .filter(|p| p.is_file() && !is_hidden(p))
            .collect()
    } else {
        return Err(fail("no such folder, file or glob".into()));
    };
    if frames.is_empty() {
        return Err(fail("no frames found".into()));
    }
    frames.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
    let mut stems = std::collections::HashMap::new();
    for frame in &frames {
        if let Some(other) = stems.insert(frame.with_extension(""), frame) {
            return Err(fail(format!(
                "{} and {} are two frames of one name (their outputs would be one file): keep \
                 one",
                other.display(),
                frame.display()
            )));
        }
    }
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cmp::Ordering::*;

    #[test]
    fn hidden_files_are_not_frames_and_one_name_twice_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        for name in ["1.png", "2.png", "._1.png", ".hidden.jpg", "notes.txt"] {
            std::fs::write(dir.path().join(name), b"x").unwrap();
        }
        let frames = list_frames(dir.path().to_str().unwrap()).unwrap();
        assert_eq!(frames.len(), 2, "{frames:?}");
        std::fs::write(dir.path().join("2.jpg"), b"x").unwrap();
        let err = list_frames(dir.path().to_str().unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("2.jpg") && err.contains("2.png"), "{err}");
    }

    #[test]
    fn numbers_sort_by_value() {
        assert_eq!(natural_cmp("frame2.png", "frame10.png"), Less);
        assert_eq!(natural_cmp("a10b", "a9b"), Greater);
        assert_eq!(natural_cmp("0001.png", "0001.png"), Equal);
        assert_eq!(natural_cmp("img_01", "img_1"), Greater);
        assert_eq!(natural_cmp("", "a"), Less);
        let mut v = vec!["10.jpg", "9.jpg", "100.jpg", "1.jpg"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["1.jpg", "9.jpg", "10.jpg", "100.jpg"]);
    }
}
