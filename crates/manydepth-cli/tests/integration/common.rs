//! What the modules' tests share: running the program, a small training run, waiting on a child
//! process.

use std::path::Path;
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
