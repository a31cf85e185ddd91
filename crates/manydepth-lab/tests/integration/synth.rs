//! The synthetic data is a function of its options: the same seed gives the same bytes (what
//! lets a run's data be rendered again on another machine instead of copied), another seed other
//! worlds.

use std::path::{Path, PathBuf};
use std::process::Command;

use manydepth_testkit::{assert_success, snapshot};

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
    assert_success(&run);
    parent.join("data")
}

#[test]
fn the_same_seed_renders_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let [a, b, c] = [("a", "3"), ("b", "3"), ("c", "4")]
        .map(|(name, seed)| snapshot(&render(&tmp.path().join(name), seed)));
    let paths = |s: &[(PathBuf, Vec<u8>)]| s.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
    assert!(
        a.len() > 4,
        "frames, depths and split files: {:?}",
        paths(&a)
    );
    assert!(a == b, "two renders with seed 3 differ");
    assert_eq!(paths(&a), paths(&c));
    assert!(a != c, "seeds 3 and 4 rendered the same data");
}
