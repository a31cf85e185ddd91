//! What the modules' tests share: running the program, the state of a folder, a small training
//! run, waiting on a child process.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs `manydepth` with `args` to its end.
pub(crate) fn manydepth(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args(args)
        .output()
        .expect("run manydepth")
}

pub(crate) fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file under `dir` with its bytes (FIFOs and devices by their kind), to show that what
/// was there is byte-identical afterwards.
pub(crate) fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut all = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let (p, t) = (e.path(), e.file_type().unwrap());
            if t.is_dir() {
                stack.push(p);
            } else if t.is_file() {
                all.push((p.clone(), std::fs::read(&p).unwrap()));
            } else {
                all.push((p, b"special".to_vec()));
            }
        }
    }
    all.sort();
    all
}

/// `manydepth train` on a folder of frames at 96x64, logging under `runs`; the caller adds the
/// schedule.
pub(crate) fn train_command(data: &Path, intrinsics: &Path, runs: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_manydepth"));
    command.args(["train", "--dataset", "video-folder", "--data-path", s(data)]);
    command.args([
        "--intrinsics",
        s(intrinsics),
        "--width",
        "96",
        "--height",
        "64",
    ]);
    command.args(["--log-dir", s(runs)]);
    command
}

/// Waits until `ready` holds, or `seconds` have passed (the test's own checks then fail).
pub(crate) fn wait_until(seconds: u64, ready: impl Fn() -> bool) {
    let started = std::time::Instant::now();
    while !ready() && started.elapsed().as_secs() < seconds {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}
