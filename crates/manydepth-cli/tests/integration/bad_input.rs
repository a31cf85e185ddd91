//! Bad input, as a hostile new user gives it: every case is refused before any work, with a
//! message naming the option or file, a non-zero exit that is not a panic, and nothing written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use manydepth::checkpoint::{load_model, LoadOptions, Teacher};
use manydepth::ManyDepth;
use manydepth_testkit::*;

fn manydepth(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args(args)
        .output()
        .expect("run manydepth")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Fails unless the run failed cleanly (exit 1, not a panic's 101) saying `needle`.
#[track_caller]
fn assert_refused(run: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "not a clean failure: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains(needle),
        "the message should name {needle:?}: {err}"
    );
}

/// Every file under `dir`, recursively.
fn files(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return vec![];
    };
    entries
        .flatten()
        .flat_map(|e| {
            let p = e.path();
            if p.is_dir() {
                files(&p)
            } else {
                vec![p]
            }
        })
        .collect()
}

/// The demo pair, and the odometry frames to train on.
struct Samples {
    demo: DemoPair,
    frames: PathBuf,
}

fn samples(shared: &Path) -> Samples {
    Samples {
        demo: demo_pair(shared),
        frames: shared.join("data/samples/kitti_odometry_06"),
    }
}

/// A tiny training run on the sample frames, with `extra` options.
fn train(sm: &Samples, log_dir: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "train",
        "--dataset",
        "video-folder",
        "--data-path",
        s(&sm.frames),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--width",
        "96",
        "--height",
        "64",
        "--log-dir",
        s(log_dir),
    ];
    for (option, value) in [("--batch-size", "1"), ("--num-epochs", "1")] {
        if !extra.contains(&option) {
            args.extend([option, value]);
        }
    }
    args.extend_from_slice(extra);
    manydepth(&args)
}

#[test]
fn bad_training_options_are_refused_and_leave_no_run_folder() {
    let Some(shared) = shared() else { return };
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
fn non_finite_weights_are_refused_naming_the_tensor() {
    let Some(shared) = shared() else { return };
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let device = test_device();
    let options = LoadOptions {
        teacher: Teacher::Skip,
        binning: None,
        ..LoadOptions::default()
    };
    let mut parts = load_model(&sm.demo.weights, options, &device)
        .unwrap()
        .into_parts();
    parts.depth.dispconv[0].conv.weight = parts.depth.dispconv[0]
        .conv
        .weight
        .clone()
        .map(|w| w.mul_scalar(f32::NAN));
    let model = ManyDepth::from_parts(parts);
    let nan_model = tmp.path().join("nan_model");
    model.save(&nan_model).unwrap();
    let out = tmp.path().join("out");
    let run = manydepth(&[
        "infer",
        "--model",
        s(&nan_model),
        "--target",
        s(&sm.demo.target),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&out),
    ]);
    assert_refused(&run, "decoder.10.conv.weight");
    assert_refused(&run, "non-finite");
    assert!(!out.exists());
}

#[test]
fn a_truncated_jpeg_is_refused() {
    let Some(shared) = shared() else { return };
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let cut = tmp.path().join("t.jpg");
    let bytes = std::fs::read(&sm.demo.target).unwrap();
    std::fs::write(&cut, &bytes[..20000]).unwrap();
    let out = tmp.path().join("out");
    let run = manydepth(&[
        "infer",
        "--model",
        s(&sm.demo.weights),
        "--target",
        s(&cut),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&out),
    ]);
    assert_refused(&run, "t.jpg");
    assert_refused(&run, "truncated");
    assert!(!out.exists());
}

#[test]
fn modes_are_never_silently_replaced() {
    let Some(shared) = shared() else { return };
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let infer = |mode: &str, out: &Path| {
        manydepth(&[
            "infer",
            "--model",
            s(&sm.demo.weights),
            "--target",
            s(&sm.demo.target),
            "--intrinsics",
            s(&sm.demo.intrinsics),
            "--mode",
            mode,
            "--out",
            s(out),
        ])
    };
    let out = tmp.path().join("multi");
    assert_refused(&infer("multi", &out), "--source");
    assert!(!out.exists());
    let out = tmp.path().join("static");
    assert_success(&infer("static", &out));
    assert!(out.join("test_sequence_target_disp_static.npy").is_file());
    assert!(!out.join("test_sequence_target_disp_mono.npy").exists());
}

#[test]
fn output_locations_are_checked_before_the_work() {
    let Some(shared) = shared() else { return };
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let blocker = tmp.path().join("a_file");
    std::fs::write(&blocker, b"not a folder").unwrap();
    let below = blocker.join("out");
    let run = manydepth(&[
        "infer",
        "--model",
        s(&sm.demo.weights),
        "--target",
        s(&sm.demo.target),
        "--source",
        s(&sm.demo.source),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&below),
    ]);
    assert_refused(&run, "a_file");
    let video_out = tmp.path().join("video");
    let run = manydepth(&[
        "video",
        "--model",
        s(&sm.demo.weights),
        "--input",
        s(&sm.frames),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&video_out),
        "--gif",
        s(&blocker.join("d.gif")),
    ]);
    assert_refused(&run, "a_file");
    assert!(!video_out.exists(), "no frame was predicted");
    let run = manydepth(&[
        "video",
        "--model",
        s(&sm.demo.weights),
        "--input",
        s(&sm.frames),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&video_out),
        "--fps",
        "0",
    ]);
    assert_refused(&run, "--fps");
    assert!(!video_out.exists());
    assert_eq!(files(tmp.path()), vec![blocker]);
}

#[test]
fn empty_and_meaningless_evaluations_are_refused() {
    let Some(shared) = shared() else { return };
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty.txt");
    std::fs::write(&empty, "\n").unwrap();
    let gt = tmp.path().join("gt.npz");
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        s(tmp.path()),
        "--split",
        "eigen-benchmark",
        "--split-file",
        s(&empty),
        "--out",
        s(&gt),
    ]);
    assert_refused(&run, "empty.txt");
    assert_refused(&run, "no lines");
    assert!(!gt.exists());
    // A scale factor of NaN, and a JSON report that could not be written, are refused before
    // the model is even loaded.
    let lines = tmp.path().join("lines.txt");
    std::fs::write(&lines, "2011_09_26/2011_09_26_drive_0001_sync 5 l\n").unwrap();
    std::fs::write(&gt, b"placeholder").unwrap();
    let eval = |extra: &[&str]| {
        let mut args = vec![
            "eval",
            "--model",
            s(&sm.demo.weights),
            "--data-path",
            s(tmp.path()),
            "--split",
            "eigen-benchmark",
            "--split-file",
            s(&lines),
            "--gt",
            s(&gt),
        ];
        args.extend_from_slice(extra);
        manydepth(&args)
    };
    assert_refused(
        &eval(&["--pred-depth-scale-factor", "nan"]),
        "--pred-depth-scale-factor",
    );
    let json = gt.join("report.json");
    assert_refused(&eval(&["--json", s(&json)]), "gt.npz");
}

#[test]
fn bad_synth_options_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("synth");
    for (option, value) in [("--supersample", "0"), ("--test-stride", "0")] {
        let run = manydepth(&["synth", "--out", s(&out), option, value]);
        assert_refused(&run, option);
        assert!(!out.exists());
    }
}
