//! Nothing destroyed, ever: every output follows one rule (never a device or FIFO, never on or
//! inside an input, never two on one path), outputs land whole or not at all, scratch space is
//! private, training survives Ctrl-C and SIGTERM and refuses a resume that changes what it
//! computes, and frames are decoded strictly. Each case asserts the exit code, the message's
//! option or file, and that every file that was there is byte-identical afterwards.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use manydepth_testkit::*;

use crate::common::{manydepth, s, train_command, wait_until};

/// A FIFO of our own, in `dir`.
fn fifo(dir: &Path, name: &str) -> PathBuf {
    let path = dir.join(name);
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: mkfifo creates a FIFO at a NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo");
    path
}

/// A character device of our own (the kernel's null device's numbers), where this process may
/// make one (root); none elsewhere.
fn device(dir: &Path, name: &str) -> Option<PathBuf> {
    let path = dir.join(name);
    let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
    // SAFETY: mknod creates a node at a NUL-terminated path.
    let made = unsafe { libc::mknod(c.as_ptr(), libc::S_IFCHR | 0o644, libc::makedev(1, 3)) };
    (made == 0).then_some(path)
}

fn is_special(path: &Path) -> bool {
    use std::os::unix::fs::FileTypeExt;
    let t = std::fs::symlink_metadata(path).unwrap().file_type();
    t.is_fifo() || t.is_char_device()
}

/// A KITTI-layout tree of the demo frames with a split and (fake) ground truth, for the
/// commands that read one.
struct Tree {
    data: PathBuf,
    split: PathBuf,
    gt: PathBuf,
    gt_png: PathBuf,
}

fn tree(root: &Path) -> Tree {
    let drive = root.join("data/2011_09_26/2011_09_26_drive_0001_sync");
    let images = drive.join("image_02/data");
    std::fs::create_dir_all(&images).unwrap();
    for f in [4, 5] {
        std::fs::copy(
            assets().join("test_sequence_target.jpg"),
            images.join(format!("{f:010}.jpg")),
        )
        .unwrap();
    }
    let gt_dir = drive.join("proj_depth/groundtruth/image_02");
    std::fs::create_dir_all(&gt_dir).unwrap();
    let gt_png = gt_dir.join("0000000005.png");
    image::ImageBuffer::<image::Luma<u16>, _>::from_pixel(8, 8, image::Luma([2560u16]))
        .save(&gt_png)
        .unwrap();
    let split = root.join("split.txt");
    std::fs::write(&split, "2011_09_26/2011_09_26_drive_0001_sync 5 l\n").unwrap();
    let gt = root.join("gt.npz");
    std::fs::write(&gt, b"not read: the outputs are refused first").unwrap();
    Tree {
        data: root.join("data"),
        split,
        gt,
        gt_png,
    }
}

fn eval(t: &Tree, model: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "eval",
        "--model",
        s(model),
        "--data-path",
        s(&t.data),
        "--split",
        "eigen-benchmark",
        "--split-file",
        s(&t.split),
        "--gt",
        s(&t.gt),
    ];
    args.extend_from_slice(extra);
    manydepth(&args)
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn devices_and_fifos_given_as_outputs_are_left_untouched() {
    let weights = reference(&shared(), "weights");
    let tmp = tempfile::tempdir().unwrap();
    let t = tree(tmp.path());
    let mut specials = vec![fifo(tmp.path(), "fifo")];
    specials.extend(device(tmp.path(), "null"));
    let a = assets();
    let demo = |n: &str| a.join(format!("test_sequence_{n}"));
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for f in ["0.jpg", "1.jpg"] {
        std::fs::copy(demo("target.jpg"), frames.join(f)).unwrap();
    }
    let intrinsics = a.join("test_sequence_intrinsics.json");
    let video_out = tmp.path().join("video");
    let before = snapshot(tmp.path());
    for special in &specials {
        let runs: [(Vec<&str>, &str); 5] = [
            (
                vec![
                    "export-gt",
                    "--data-path",
                    s(&t.data),
                    "--split",
                    "eigen-benchmark",
                    "--split-file",
                    s(&t.split),
                    "--out",
                    s(special),
                ],
                "--out",
            ),
            (
                vec!["export-onnx", "--model", s(&weights), "--out", s(special)],
                "--out",
            ),
            (
                vec![
                    "video",
                    "--model",
                    s(&weights),
                    "--input",
                    s(&frames),
                    "--intrinsics",
                    s(&intrinsics),
                    "--out",
                    s(&video_out),
                    "--gif",
                    s(special),
                ],
                "--gif",
            ),
            (vec!["eval"], "--json"),
            (vec!["eval"], "--save-pred-disps"),
        ];
        for (args, option) in runs {
            let run = match args[0] {
                "eval" => eval(&t, &weights, &[option, s(special)]),
                _ => manydepth(&args),
            };
            assert_refused(&run, option);
            assert!(
                is_special(special),
                "{option}: {} is still what it was",
                special.display()
            );
        }
    }
    assert_eq!(snapshot(tmp.path()), before, "every file as it was");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn outputs_never_land_on_or_inside_an_input() {
    let weights = reference(&shared(), "weights");
    let tmp = tempfile::tempdir().unwrap();
    let t = tree(tmp.path());
    let a = assets();
    let before = snapshot(tmp.path());
    // export-gt onto a ground-truth PNG inside the data.
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        s(&t.data),
        "--split",
        "eigen-benchmark",
        "--split-file",
        s(&t.split),
        "--out",
        s(&t.gt_png),
    ]);
    assert_refused(&run, "--data-path");
    // eval onto a network file of the model, and two outputs onto one path.
    assert_refused(
        &eval(&t, &weights, &["--json", s(&weights.join("encoder.pth"))]),
        "--model",
    );
    let report = tmp.path().join("report");
    assert_refused(
        &eval(
            &t,
            &weights,
            &["--json", s(&report), "--save-pred-disps", s(&report)],
        ),
        "two outputs",
    );
    // Error maps into the data's frames.
    let frames = t
        .data
        .join("2011_09_26/2011_09_26_drive_0001_sync/image_02/data");
    assert_refused(
        &eval(&t, &weights, &["--save-error-maps", s(&frames)]),
        "--data-path",
    );
    // export-onnx over a network of its own model.
    let run = manydepth(&[
        "export-onnx",
        "--model",
        s(&weights),
        "--out",
        s(&weights.join("encoder.pth")),
    ]);
    assert_refused(&run, "--model");
    // video --gif onto one of its frames.
    let frames_dir = tmp.path().join("frames");
    std::fs::create_dir(&frames_dir).unwrap();
    for f in ["0.jpg", "1.jpg"] {
        std::fs::copy(a.join("test_sequence_target.jpg"), frames_dir.join(f)).unwrap();
    }
    let before_video = snapshot(tmp.path());
    let run = manydepth(&[
        "video",
        "--model",
        s(&weights),
        "--input",
        s(&frames_dir),
        "--intrinsics",
        s(&a.join("test_sequence_intrinsics.json")),
        "--out",
        s(&tmp.path().join("video")),
        "--gif",
        s(&frames_dir.join("0.jpg")),
    ]);
    assert_refused(&run, "--gif");
    // A training run folder that is the data folder, even with --overwrite.
    let run = manydepth(&[
        "train",
        "--dataset",
        "video-folder",
        "--data-path",
        s(&frames_dir),
        "--intrinsics",
        s(&a.join("test_sequence_intrinsics.json")),
        "--log-dir",
        s(tmp.path()),
        "--model-name",
        "frames",
        "--overwrite",
    ]);
    assert_refused(&run, "data_path");
    assert_eq!(snapshot(tmp.path()), before_video, "every file as it was");
    assert_eq!(before.len() + 2, before_video.len());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn names_too_long_and_outputs_onto_each_other_are_refused_before_any_work() {
    let weights = reference(&shared(), "weights");
    let tmp = tempfile::tempdir().unwrap();
    let a = assets();
    let intrinsics = a.join("test_sequence_intrinsics.json");
    // A target whose outputs' names (stem + `_disp_mono.npy`) are longer than 255 bytes.
    let target = tmp.path().join(format!("{}.jpg", "t".repeat(245)));
    std::fs::copy(a.join("test_sequence_target.jpg"), &target).unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for f in ["0.jpg", "1.jpg"] {
        std::fs::copy(a.join("test_sequence_target.jpg"), frames.join(f)).unwrap();
    }
    let before = snapshot(tmp.path());
    let out = tmp.path().join("out");
    let run = manydepth(&[
        "infer",
        "--model",
        s(&weights),
        "--target",
        s(&target),
        "--intrinsics",
        s(&intrinsics),
        "--out",
        s(&out),
    ]);
    assert_refused(&run, "longer than");
    let long = tmp.path().join(format!("{}.onnx", "c".repeat(253)));
    let run = manydepth(&["export-onnx", "--model", s(&weights), "--out", s(&long)]);
    assert_refused(&run, "--out");
    // video's GIF onto a file the video writes for one of its frames.
    let video = tmp.path().join("video");
    for (gif, extra) in [("1_disp.npy", None), ("0.ply", Some("--save-ply"))] {
        let mut args = vec![
            "video",
            "--model",
            s(&weights),
            "--input",
            s(&frames),
            "--intrinsics",
            s(&intrinsics),
            "--out",
            s(&video),
        ];
        args.extend(extra);
        let gif = video.join(gif);
        args.extend(["--gif", s(&gif)]);
        assert_refused(&manydepth(&args), "--gif");
    }
    assert_eq!(
        snapshot(tmp.path()),
        before,
        "nothing written, nothing changed"
    );
    assert!(!out.exists() && !video.exists());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_failed_write_leaves_nothing_and_scratch_is_private() {
    use std::os::unix::process::CommandExt;
    let weights = reference(&shared(), "weights");
    let tmp = tempfile::tempdir().unwrap();
    let a = assets();
    let out = tmp.path().join("out");
    // Files may grow to 100 kB only (a full disk, for this process): the disparity array is
    // 480 kB, so the second output fails after the first was written.
    let mut command = Command::new(env!("CARGO_BIN_EXE_manydepth"));
    command.args([
        "infer",
        "--model",
        s(&weights),
        "--target",
        s(&a.join("test_sequence_target.jpg")),
        "--source",
        s(&a.join("test_sequence_source.jpg")),
        "--intrinsics",
        s(&a.join("test_sequence_intrinsics.json")),
        "--out",
        s(&out),
    ]);
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        command.pre_exec(|| {
            let limit = libc::rlimit {
                rlim_cur: 100_000,
                rlim_max: 100_000,
            };
            libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            libc::setrlimit(libc::RLIMIT_FSIZE, &limit);
            Ok(())
        });
    }
    let run = command.output().unwrap();
    assert!(!run.status.success());
    assert!(
        snapshot(tmp.path()).is_empty(),
        "{:?}",
        snapshot(tmp.path())
    );
    // A video over a folder leaves the user's `.frames` and `.encode` as they are.
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for f in ["0.jpg", "1.jpg"] {
        std::fs::copy(a.join("test_sequence_target.jpg"), frames.join(f)).unwrap();
    }
    let video = tmp.path().join("video");
    for scratch in [".frames", ".encode"] {
        std::fs::create_dir_all(video.join(scratch)).unwrap();
        std::fs::write(video.join(scratch).join("keep.txt"), "mine").unwrap();
    }
    let run = manydepth(&[
        "video",
        "--model",
        s(&weights),
        "--input",
        s(&frames),
        "--intrinsics",
        s(&a.join("test_sequence_intrinsics.json")),
        "--out",
        s(&video),
    ]);
    assert_success(&run);
    for scratch in [".frames", ".encode"] {
        assert_eq!(
            std::fs::read(video.join(scratch).join("keep.txt")).unwrap(),
            b"mine"
        );
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn frames_are_listed_and_decoded_strictly() {
    let weights = reference(&shared(), "weights");
    let tmp = tempfile::tempdir().unwrap();
    let a = assets();
    let k = a.join("test_sequence_intrinsics.json");
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let target = image::open(a.join("test_sequence_target.jpg")).unwrap();
    target.save(frames.join("0.bmp")).unwrap();
    target.save(frames.join("1.bmp")).unwrap();
    // A macOS resource fork beside the frames is not a frame.
    std::fs::write(frames.join("._0.bmp"), b"\x00\x05\x16\x07").unwrap();
    // An intrinsics file with a UTF-8 byte-order mark.
    let bom = tmp.path().join("k.json");
    let mut text = vec![0xef, 0xbb, 0xbf];
    text.extend(std::fs::read(&k).unwrap());
    std::fs::write(&bom, text).unwrap();
    let video = |out: &Path| {
        manydepth(&[
            "video",
            "--model",
            s(&weights),
            "--input",
            s(&frames),
            "--intrinsics",
            s(&bom),
            "--out",
            s(out),
        ])
    };
    assert_success(&video(&tmp.path().join("out")));
    // Two frames of one name.
    std::fs::copy(a.join("test_sequence_target.jpg"), frames.join("1.jpg")).unwrap();
    let run = video(&tmp.path().join("out2"));
    assert_refused(&run, "1.jpg");
    assert!(!tmp.path().join("out2").exists());
    // A JPEG corrupt in mid-stream (a marker where the scan's data should be: Pillow refuses
    // it as a broken data stream).
    let mut jpeg = std::fs::read(a.join("test_sequence_target.jpg")).unwrap();
    let middle = jpeg.len() / 2;
    jpeg.splice(middle..middle, [0xff, 0xff, 0xff]);
    let corrupt = tmp.path().join("corrupt.jpg");
    std::fs::write(&corrupt, &jpeg).unwrap();
    let run = manydepth(&[
        "infer",
        "--model",
        s(&weights),
        "--target",
        s(&corrupt),
        "--intrinsics",
        s(&k),
        "--out",
        s(&tmp.path().join("out3")),
    ]);
    assert_refused(&run, "corrupt.jpg");
}

/// A tiny training run on the demo pair's frames, one sample per step, with `extra` options.
fn train(data: &Path, runs: &Path, extra: &[&str]) -> Output {
    let k = assets().join("test_sequence_intrinsics.json");
    train_command(data, &k, runs)
        .args(["--batch-size", "1"])
        .args(extra)
        .output()
        .expect("run manydepth")
}

fn step_of(runs: &Path) -> u64 {
    let models = runs.join("mdp/models");
    let state = std::fs::read_dir(&models)
        .unwrap()
        .flatten()
        .map(|e| e.path().join("train_state.json"))
        .find(|p| p.is_file())
        .expect("a checkpoint");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(state).unwrap()).unwrap();
    json["step"].as_u64().unwrap()
}

#[test]
fn a_resume_refuses_every_change_of_what_the_run_computes_and_stops_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("frames");
    std::fs::create_dir(&data).unwrap();
    for (i, n) in ["source", "target", "source", "target"].iter().enumerate() {
        let from = assets().join(format!("test_sequence_{n}.jpg"));
        std::fs::copy(from, data.join(format!("{i}.jpg"))).unwrap();
    }
    let runs = tmp.path().join("runs");
    assert_success(&train(
        &data,
        &runs,
        &["--max-steps", "2", "--num-epochs", "10"],
    ));
    assert_eq!(step_of(&runs), 2);
    for (option, value) in [
        ("--no-ssim", None),
        ("--disable-motion-masking", None),
        ("--avg-reprojection", None),
        ("--disable-automasking", None),
        ("--learning-rate", Some("3e-5")),
        ("--disparity-smoothness", Some("0.01")),
        ("--freeze-teacher-step", Some("7")),
        ("--scheduler-step-size", Some("3")),
    ] {
        let mut extra = vec!["--resume", "--max-steps", "4", "--num-epochs", "10", option];
        extra.extend(value);
        let run = train(&data, &runs, &extra);
        assert_refused(&run, option);
        assert_eq!(step_of(&runs), 2, "{option}: nothing trained");
    }
    // A step limit below the run's step trains nothing; above it, exactly up to it.
    let run = train(
        &data,
        &runs,
        &["--resume", "--max-steps", "1", "--num-epochs", "10"],
    );
    assert_success(&run);
    assert!(String::from_utf8_lossy(&run.stderr).contains("nothing to train"));
    assert_eq!(step_of(&runs), 2);
    assert_success(&train(
        &data,
        &runs,
        &["--resume", "--max-steps", "3", "--num-epochs", "10"],
    ));
    assert_eq!(step_of(&runs), 3);
    // The same data folder written another way is the same run; the resume says where from.
    let spelled = tmp.path().join("runs/../frames");
    let run = train(
        &spelled,
        &runs,
        &["--resume", "--max-steps", "4", "--num-epochs", "10"],
    );
    assert_success(&run);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("resuming after step 3 from"), "{err}");
    assert_eq!(step_of(&runs), 4);
}

#[test]
fn training_that_its_address_space_cannot_hold_is_refused_up_front() {
    use std::os::unix::process::CommandExt;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("frames");
    std::fs::create_dir(&data).unwrap();
    for (i, n) in ["source", "target", "source"].iter().enumerate() {
        let from = assets().join(format!("test_sequence_{n}.jpg"));
        std::fs::copy(from, data.join(format!("{i}.jpg"))).unwrap();
    }
    let runs = tmp.path().join("runs");
    let k = assets().join("test_sequence_intrinsics.json");
    let mut command = train_command(&data, &k, &runs);
    command.args(["--batch-size", "1", "--max-steps", "1"]);
    // 800 MB of address space: a training step at 96x64 peaks near 0.9 GB.
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        command.pre_exec(|| {
            let limit = libc::rlimit {
                rlim_cur: 800 << 20,
                rlim_max: 800 << 20,
            };
            libc::setrlimit(libc::RLIMIT_AS, &limit);
            Ok(())
        });
    }
    let run = command.output().unwrap();
    assert_refused(&run, "RLIMIT_AS");
    assert!(!runs.exists(), "no run folder");
}

#[test]
fn sigterm_in_the_first_epoch_keeps_a_checkpoint_to_resume_from() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("frames");
    std::fs::create_dir(&data).unwrap();
    // Eight samples: the first epoch is eight steps long.
    for i in 0..10 {
        let n = if i % 2 == 0 { "source" } else { "target" };
        let from = assets().join(format!("test_sequence_{n}.jpg"));
        std::fs::copy(from, data.join(format!("{i}.jpg"))).unwrap();
    }
    let runs = tmp.path().join("runs");
    let k = assets().join("test_sequence_intrinsics.json");
    let child = train_command(&data, &k, &runs)
        .args(["--batch-size", "1", "--log-frequency", "1"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = runs.join("mdp/log.jsonl");
    wait_until(300, || {
        std::fs::read_to_string(&log).is_ok_and(|t| !t.is_empty())
    });
    // SAFETY: kill only sends a signal to the child's process id.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("interrupted after step"), "{err}");
    let stopped = step_of(&runs);
    assert!(
        (1..8).contains(&stopped),
        "stopped in the first epoch, at step {stopped}"
    );
    let limit = (stopped + 1).to_string();
    let resumed = train(&data, &runs, &["--resume", "--max-steps", &limit]);
    assert_success(&resumed);
    assert_eq!(
        step_of(&runs),
        stopped + 1,
        "continued from the interrupted step"
    );
}
