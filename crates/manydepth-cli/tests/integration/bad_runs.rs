//! Bad training requests: refused before any work with the option named, no run folder left
//! behind, runs that cannot collide, a busy folder refused, an interrupted run resumed.

use manydepth_testkit::*;

use crate::bad_input::{files, samples, train};
use crate::common::{train_command, wait_until};

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn bad_training_options_are_refused_and_leave_no_run_folder() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 8] = [
        (&["--learning-rate", "nan"], "--learning-rate"),
        (&["--batch-size", "0"], "--batch-size"),
        (&["--num-depth-bins", "0"], "--num-depth-bins"),
        (&["--frame-ids", "0"], "--frame-ids"),
        (&["--scales", "9"], "--scales"),
        (&["--num-epochs", "0"], "--num-epochs"),
        (&["--resume"], "--resume"),
        (&["--min-depth", "50", "--max-depth", "1"], "--min-depth"),
    ];
    for (extra, needle) in cases {
        let run = train(&sm, tmp.path(), extra);
        assert_refused(&run, needle);
        assert!(
            files(tmp.path()).is_empty(),
            "{extra:?} wrote {:?}",
            files(tmp.path())
        );
        assert!(
            !tmp.path().join("mdp").exists(),
            "{extra:?} left a run folder"
        );
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn runs_cannot_collide_or_silently_change() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    assert_success(&train(&sm, &runs, &["--model-name", "a"]));
    // A new run into that folder needs --overwrite.
    assert_refused(&train(&sm, &runs, &["--model-name", "a"]), "--overwrite");
    assert_success(&train(&sm, &runs, &["--model-name", "a", "--overwrite"]));
    // A resume that changes the networks names the option.
    let run = train(
        &sm,
        &runs,
        &[
            "--model-name",
            "a",
            "--resume",
            "--num-layers",
            "34",
            "--num-epochs",
            "2",
        ],
    );
    assert_refused(&run, "--num-layers");
    assert!(
        String::from_utf8_lossy(&run.stderr).len() < 1000,
        "one line, not the tensor list"
    );
    // A half-written checkpoint of a killed save is removed on the next start, which says so.
    let partial = runs.join("a/models/.weights_1.partial4242");
    std::fs::create_dir_all(&partial).unwrap();
    let run = train(
        &sm,
        &runs,
        &["--model-name", "a", "--resume", "--num-epochs", "2"],
    );
    assert_success(&run);
    assert!(!partial.exists());
    assert!(String::from_utf8_lossy(&run.stderr).contains("whose saving was killed"));
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_second_run_into_a_busy_folder_is_refused() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let mut first = train_command(&sm.frames, &sm.demo.intrinsics, &runs)
        .args(["--batch-size", "1", "--num-epochs", "100000"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let lock = runs.join("mdp/.lock");
    wait_until(120, || lock.is_file());
    let run = train(&sm, &runs, &["--overwrite"]);
    first.kill().unwrap();
    first.wait().unwrap();
    assert_refused(&run, "another training run");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn an_interrupted_run_saves_a_checkpoint_and_resumes() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let runs = tmp.path().join("runs");
    let child = train_command(&sm.frames, &sm.demo.intrinsics, &runs)
        .args(["--batch-size", "1", "--num-epochs", "100000"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the first step's log line, then interrupt.
    let log = runs.join("mdp/log.jsonl");
    wait_until(300, || {
        std::fs::read_to_string(&log).is_ok_and(|t| !t.is_empty())
    });
    // SAFETY: kill only sends a signal to the child's process id.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("interrupted after step"), "{err}");
    let state = runs.join("mdp/models");
    let (_, checkpoint) = std::fs::read_dir(&state)
        .unwrap()
        .flatten()
        .map(|e| (e.file_name(), e.path()))
        .find(|(n, _)| n.to_string_lossy().starts_with("weights_"))
        .expect("a checkpoint after the interrupted step");
    assert!(checkpoint.join("train_state.json").is_file());
    let resumed = train(
        &sm,
        &runs,
        &["--resume", "--max-steps", "3", "--num-epochs", "100000"],
    );
    assert_success(&resumed);
}
