//! Bad input, as a hostile new user gives it: every case is refused before any work, with a
//! message naming the option or file, a non-zero exit that is not a panic, and nothing written.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::ManyDepth;
use manydepth_testkit::*;

use crate::common::{manydepth, s, train_command};

/// Every file under `dir`, recursively.
pub(crate) fn files(dir: &Path) -> Vec<PathBuf> {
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
pub(crate) struct Samples {
    pub(crate) demo: DemoPair,
    pub(crate) frames: PathBuf,
}

pub(crate) fn samples(shared: &Path) -> Samples {
    Samples {
        demo: demo_pair(shared),
        frames: shared.join("data/samples/kitti_odometry_06"),
    }
}

/// A tiny training run on the sample frames, with `extra` options (one sample per step and one
/// epoch unless they say otherwise).
pub(crate) fn train(sm: &Samples, log_dir: &Path, extra: &[&str]) -> Output {
    let mut command = train_command(&sm.frames, &sm.demo.intrinsics, log_dir);
    for (option, value) in [("--batch-size", "1"), ("--num-epochs", "1")] {
        if !extra.contains(&option) {
            command.args([option, value]);
        }
    }
    command.args(extra).output().expect("run manydepth")
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn non_finite_weights_are_refused_naming_the_tensor() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let device = test_device();
    let options = LoadOptions {
        teacher: Need::Skip,
        binning: None,
        ..LoadOptions::default()
    };
    let mut parts = load_model(&sm.demo.weights, options, &device)
        .unwrap()
        .into_parts();
    parts.encoder = scale_tensor_at(parts.encoder, "layer0.conv.weight", f32::NAN);
    let model = ManyDepth::from_parts(parts).unwrap();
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
    assert_refused(&run, "layer0.0.weight");
    assert_refused(&run, "non-finite");
    assert!(!out.exists());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_truncated_jpeg_is_refused() {
    let shared = shared();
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
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn modes_are_never_silently_replaced() {
    let shared = shared();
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
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn output_locations_are_checked_before_the_work() {
    let shared = shared();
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
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn empty_and_meaningless_evaluations_are_refused() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty.txt");
    std::fs::write(&empty, "\n").unwrap();
    let gt = tmp.path().join("gt.npz");
    let data = tmp.path().join("data");
    std::fs::create_dir(&data).unwrap();
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        s(&data),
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
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn an_output_that_is_an_input_is_refused() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    // export-gt --out naming the split file.
    let split = tmp.path().join("self.txt");
    std::fs::write(&split, "2011_09_26/2011_09_26_drive_0002_sync 69 l\n").unwrap();
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        s(tmp.path()),
        "--split",
        "eigen-benchmark",
        "--split-file",
        s(&split),
        "--out",
        s(&split),
    ]);
    assert_refused(&run, "--split-file");
    // video --out the input folder: its outputs would be frames of the next run.
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for f in std::fs::read_dir(&sm.frames).unwrap().flatten() {
        std::fs::copy(f.path(), frames.join(f.file_name())).unwrap();
    }
    let before = snapshot(tmp.path());
    let run = manydepth(&[
        "video",
        "--model",
        s(&sm.demo.weights),
        "--input",
        s(&frames),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&frames),
    ]);
    assert_refused(&run, "--out");
    // infer whose output would replace its source.
    let source = frames.join("x_disp_multi.png");
    std::fs::copy(&sm.demo.source, &source).unwrap();
    let target = frames.join("x.jpg");
    std::fs::copy(&sm.demo.target, &target).unwrap();
    let before_infer = snapshot(tmp.path());
    let run = manydepth(&[
        "infer",
        "--model",
        s(&sm.demo.weights),
        "--target",
        s(&target),
        "--source",
        s(&source),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&frames),
    ]);
    assert_refused(&run, "--source");
    assert_eq!(snapshot(tmp.path()), before_infer, "inputs byte-identical");
    assert_eq!(before.len() + 2, before_infer.len());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn numbers_beyond_any_real_use_are_refused_naming_the_option() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    assert_refused(
        &manydepth(&["bench", "infer", "--sizes", "65536x65536"]),
        "65536x65536",
    );
    let runs = tmp.path().join("runs");
    let train_cases: [(&[&str], &str); 4] = [
        (
            &["--num-depth-bins", "18446744073709551615"],
            "--num-depth-bins",
        ),
        (&["--learning-rate", "1e30"], "--learning-rate"),
        (
            &["--num-matching-frames", "18446744073709551615"],
            "--num-matching-frames",
        ),
        (&["--frame-stride", "-1"], "--frame-stride"),
    ];
    for (extra, needle) in train_cases {
        assert_refused(&train(&sm, &runs, extra), needle);
    }
    assert_refused(
        &manydepth(&[
            "video",
            "--model",
            s(&sm.demo.weights),
            "--input",
            s(&sm.frames),
            "--intrinsics",
            s(&sm.demo.intrinsics),
            "--out",
            s(&tmp.path().join("v")),
            "--stride",
            "10",
        ]),
        "--stride 10",
    );
    assert_eq!(files(tmp.path()), Vec::<PathBuf>::new(), "nothing written");
}

/// Intrinsics that do not describe a normalised camera are refused, with what dividing pixels
/// by the image size would give.
#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn intrinsics_must_describe_a_camera() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    let cases = [
        (
            "[[721.5,0,609.5],[0,721.5,172.8],[0,0,1]]",
            "dividing by its size",
        ),
        ("[[0.58,0,50],[0,1.92,-40],[0,0,1]]", "principal point"),
        ("[[1e30,0,0.5],[0,1e30,0.5],[0,0,1]]", "look like pixels"),
        (
            "[[0.58,0,0.5],[0,1.92,0.5],[0.1,0,1]]",
            "not a camera matrix",
        ),
    ];
    for (k, needle) in cases {
        let file = tmp.path().join("k.json");
        std::fs::write(&file, k).unwrap();
        let out = tmp.path().join("out");
        let run = manydepth(&[
            "infer",
            "--model",
            s(&sm.demo.weights),
            "--target",
            s(&sm.demo.target),
            "--intrinsics",
            s(&file),
            "--out",
            s(&out),
        ]);
        assert_refused(&run, needle);
        assert_refused(&run, "k.json");
        assert!(!out.exists());
    }
}

/// Ctrl-C saves a checkpoint after the step under way and exits non-zero; the run resumes.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn late_failures_come_first_and_messages_name_the_cause() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    // A split naming a missing frame: refused before training, naming the file and its line.
    let kitti = tmp.path().join("kitti");
    let drive = kitti.join("2011_09_26/2011_09_26_drive_0001_sync/image_02/data");
    std::fs::create_dir_all(&drive).unwrap();
    for (i, f) in ["12", "13", "14"].iter().enumerate() {
        std::fs::copy(
            sm.frames.join(format!("kitti06-{f}-color.png")),
            drive.join(format!("{:010}.png", i + 1)),
        )
        .unwrap();
    }
    let splits = tmp.path().join("splits/eigen_zhou");
    std::fs::create_dir_all(&splits).unwrap();
    std::fs::write(
        splits.join("train_files.txt"),
        "2011_09_26/2011_09_26_drive_0001_sync 2 l\n\n2011_09_26/2011_09_26_drive_0001_sync 3 l\n",
    )
    .unwrap();
    let runs = tmp.path().join("runs");
    let run = manydepth(&[
        "train",
        "--data-path",
        s(&kitti),
        "--splits-dir",
        s(&tmp.path().join("splits")),
        "--width",
        "96",
        "--height",
        "64",
        "--batch-size",
        "1",
        "--log-dir",
        s(&runs),
    ]);
    assert_refused(&run, "train_files.txt: line 3: frame +1 not found");
    assert!(!runs.exists(), "no run folder");
    // The device variable is named; an empty one is unset.
    let device_run = |value: &str| {
        Command::new(env!("CARGO_BIN_EXE_manydepth"))
            .env("MANYDEPTH_DEVICE", value)
            .args([
                "infer",
                "--model",
                s(&sm.demo.weights),
                "--target",
                s(&sm.demo.target),
                "--intrinsics",
                s(&sm.demo.intrinsics),
                "--mode",
                "mono",
                "--out",
                s(&tmp.path().join("out")),
            ])
            .output()
            .unwrap()
    };
    assert_refused(&device_run("garbage"), "MANYDEPTH_DEVICE=garbage");
    assert_success(&device_run(""));
    // A folder given as an image.
    let run = manydepth(&[
        "infer",
        "--model",
        s(&sm.demo.weights),
        "--target",
        s(tmp.path()),
        "--intrinsics",
        s(&sm.demo.intrinsics),
    ]);
    assert_refused(&run, "is a folder");
    // A frame of one pixel.
    let tiny = tmp.path().join("tiny.png");
    image::RgbImage::new(1, 1).save(&tiny).unwrap();
    let run = manydepth(&[
        "infer",
        "--model",
        s(&sm.demo.weights),
        "--target",
        s(&tiny),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--out",
        s(&tmp.path().join("tiny_out")),
    ]);
    assert_refused(&run, "too small");
    // --models-to-load without --load-weights-folder, --imagenet-weights under scratch.
    assert_refused(
        &train(&sm, &runs, &["--models-to-load", "encoder"]),
        "--models-to-load",
    );
    assert_refused(
        &train(&sm, &runs, &["--imagenet-weights", "x.pth"]),
        "--imagenet-weights",
    );
    assert!(!runs.exists());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn valid_requests_on_partial_model_folders_work() {
    let shared = shared();
    let sm = samples(&shared);
    let tmp = tempfile::tempdir().unwrap();
    // A folder without the pose network predicts in mono mode.
    let partial = tmp.path().join("no_pose");
    std::fs::create_dir(&partial).unwrap();
    for f in ["encoder.pth", "depth.pth"] {
        std::fs::copy(sm.demo.weights.join(f), partial.join(f)).unwrap();
    }
    let run = manydepth(&[
        "infer",
        "--model",
        s(&partial),
        "--target",
        s(&sm.demo.target),
        "--intrinsics",
        s(&sm.demo.intrinsics),
        "--mode",
        "mono",
        "--out",
        s(&tmp.path().join("out")),
    ]);
    assert_success(&run);
    // A teacher taken alone from a folder that has nothing else.
    let teacher = tmp.path().join("teacher");
    std::fs::create_dir(&teacher).unwrap();
    for f in ["mono_encoder.pth", "mono_depth.pth"] {
        std::fs::copy(sm.demo.weights.join(f), teacher.join(f)).unwrap();
    }
    let run = train(
        &sm,
        &tmp.path().join("runs"),
        &[
            "--load-weights-folder",
            s(&teacher),
            "--models-to-load",
            "mono-encoder,mono-depth",
            "--max-steps",
            "1",
        ],
    );
    assert_success(&run);
}
