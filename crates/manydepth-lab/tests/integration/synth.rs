//! The synthetic data is a function of its options: the same seed gives the same bytes (what
//! lets a run's data be rendered again on another machine instead of copied), another seed other
//! worlds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Renders a tiny data set with `seed` into `data` under `parent` (one relative name for every
/// render: the options recorded in `synth.json` include it), and gives that folder.
fn render(parent: &Path, seed: &str) -> PathBuf {
    std::fs::create_dir(parent).unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth-lab"))
        .current_dir(parent)
        .args(["synth", "--out", "data", "--seed", seed])
        .args([
            "--sequences",
            "2",
            "--val-sequences",
            "0",
            "--test-sequences",
            "1",
        ])
        .args(["--frames", "4", "--width", "64", "--height", "32"])
        .output()
        .expect("run manydepth-lab synth");
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    parent.join("data")
}

/// Every file under `root` by its relative path, with its bytes.
fn files(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut found = BTreeMap::new();
    let mut folders = vec![root.to_path_buf()];
    while let Some(folder) = folders.pop() {
        for entry in std::fs::read_dir(folder).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                folders.push(path);
            } else {
                let bytes = std::fs::read(&path).unwrap();
                found.insert(path.strip_prefix(root).unwrap().to_path_buf(), bytes);
            }
        }
    }
    found
}

#[test]
fn the_same_seed_renders_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let [a, b, c] = [("a", "3"), ("b", "3"), ("c", "4")]
        .map(|(name, seed)| files(&render(&tmp.path().join(name), seed)));
    assert!(
        a.len() > 4,
        "frames, depths and split files: {:?}",
        a.keys()
    );
    assert!(a == b, "two renders with seed 3 differ");
    assert_eq!(a.keys().collect::<Vec<_>>(), c.keys().collect::<Vec<_>>());
    assert!(a != c, "seeds 3 and 4 rendered the same data");
}
