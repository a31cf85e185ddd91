//! The streaming API and `manydepth video`.

use std::path::{Path, PathBuf};
use std::process::Command;

use burn::tensor::Tensor;
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::geometry::Intrinsics;
use manydepth::image::load_rgb;
use manydepth::image::{resize_lanczos, to_tensor};
use manydepth::Mode;
use manydepth::{DepthStream, StreamOptions};
use manydepth_testkit::*;

fn odometry_frames(shared: &Path) -> Vec<PathBuf> {
    (12..=14)
        .map(|i| {
            shared.join(format!(
                "data/samples/kitti_odometry_06/kitti06-{i}-color.png"
            ))
        })
        .collect()
}

fn max_diff(a: Tensor<4>, b: Tensor<4>) -> f32 {
    let (_, a) = values(a);
    let (_, b) = values(b);
    max_abs_gap(&a, &b)
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn streaming_equals_pairwise_inference_and_resets_to_mono() {
    let shared = shared();
    let device = test_device();
    let model = load_model(
        &reference(&shared, "weights"),
        LoadOptions {
            teacher: Need::Skip,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap();
    let frames: Vec<Tensor<4>> = odometry_frames(&shared)
        .iter()
        .map(|p| to_tensor(&resize_lanczos(&load_rgb(p).unwrap(), 640, 192), &device))
        .collect();
    let k = model.matching_intrinsics(&Intrinsics::KITTI, 1).unwrap();
    let mut stream =
        DepthStream::new(&model, &Intrinsics::KITTI, StreamOptions::default()).unwrap();

    let first = stream.push(frames[0].clone(), None).unwrap();
    let mono = model
        .predict_tensors(frames[0].clone(), None, &k, Mode::Mono)
        .unwrap();
    assert!(first.pose.is_none(), "the first frame has no lookup frame");
    assert!(max_diff(first.disp[0].clone(), mono.disp[0].clone()) < 1e-6);

    let second = stream.push(frames[1].clone(), None).unwrap();
    let pair = model
        .predict_tensors(frames[1].clone(), Some(frames[0].clone()), &k, Mode::Multi)
        .unwrap();
    let d = max_diff(second.disp[0].clone(), pair.disp[0].clone());
    assert!(d < 1e-6, "stream vs infer: {d}");
    assert!(
        max_diff(second.disp[0].clone(), mono.disp[0].clone()) > 1e-4,
        "the cost volume matters"
    );

    stream.reset();
    let after_reset = stream.push(frames[2].clone(), None).unwrap();
    let mono2 = model
        .predict_tensors(frames[2].clone(), None, &k, Mode::Mono)
        .unwrap();
    assert!(after_reset.pose.is_none());
    assert!(max_diff(after_reset.disp[0].clone(), mono2.disp[0].clone()) < 1e-6);

    // A per-frame override and two matching frames run too.
    let third = stream.push(frames[0].clone(), Some(Mode::Static)).unwrap();
    assert!(third.pose.is_some());
    let mut two = DepthStream::new(
        &model,
        &Intrinsics::KITTI,
        StreamOptions {
            matching_frames: 2,
            stride: 1,
        },
    )
    .unwrap();
    for f in &frames {
        two.push(f.clone(), None).unwrap();
    }
}

fn video(shared: &Path, input: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let seq = demo_pair(shared).intrinsics;
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .arg("video")
        .arg("--model")
        .arg(reference(shared, "weights"))
        .args(["--input", input])
        .arg("--intrinsics")
        .arg(seq)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .expect("run manydepth")
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn video_with_test_time_refinement_over_a_folder_of_frames() {
    let shared = shared();
    let input = shared.join("data/samples/kitti_odometry_06");
    let out = tempfile::tempdir().unwrap();
    let run = video(
        &shared,
        input.to_str().unwrap(),
        out.path(),
        &["--ttr-steps", "1"],
    );
    assert_success(&run);
    let plain = tempfile::tempdir().unwrap();
    assert_success(&video(&shared, input.to_str().unwrap(), plain.path(), &[]));
    // The first frame has no previous one: predicted as it is. The others by refined networks.
    let disp = |dir: &Path, i: usize| npy(&dir.join(format!("kitti06-{i}-color_disp.npy"))).1;
    assert_eq!(disp(out.path(), 12), disp(plain.path(), 12));
    for i in 13..=14 {
        let (a, b) = (disp(out.path(), i), disp(plain.path(), i));
        assert!(a.iter().all(|v| v.is_finite()));
        assert_ne!(a, b, "frame {i} refined");
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn video_over_a_folder_of_frames() {
    let shared = shared();
    let input = shared.join("data/samples/kitti_odometry_06");
    let out = tempfile::tempdir().unwrap();
    let gif = out.path().join("depth.gif");
    let run = video(
        &shared,
        input.to_str().unwrap(),
        out.path(),
        &[
            "--side-by-side",
            "--save-ply",
            "--metric-scale",
            "5.4",
            "--gif",
            gif.to_str().unwrap(),
        ],
    );
    assert_success(&run);
    for i in 12..=14 {
        for suffix in ["_disp.npy", "_depth.npy", "_disp.png", ".ply"] {
            let f = out.path().join(format!("kitti06-{i}-color{suffix}"));
            assert!(f.is_file(), "{}", f.display());
        }
    }
    let png = image::open(out.path().join("kitti06-13-color_disp.png")).unwrap();
    assert_eq!(
        (png.width(), png.height()),
        (1226, 370 * 2),
        "input above depth, at input size"
    );
    assert!(gif.is_file());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn bad_frames_stop_the_run_and_leave_nothing() {
    let shared = shared();
    let frames = odometry_frames(&shared);
    let tmp = tempfile::tempdir().unwrap();

    // A frame that is no image is found by the scan before any frame is predicted.
    let broken = tmp.path().join("broken");
    std::fs::create_dir(&broken).unwrap();
    std::fs::copy(&frames[0], broken.join("001.png")).unwrap();
    std::fs::write(broken.join("002.png"), b"garbage").unwrap();
    std::fs::copy(&frames[2], broken.join("003.png")).unwrap();
    let out = tmp.path().join("out1");
    let run = video(&shared, broken.to_str().unwrap(), &out, &[]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(err.contains("002.png"), "{err}");
    assert!(
        !out.join("001_disp.npy").exists(),
        "refused before any work"
    );

    // A frame whose header reads but whose pixels are cut off stops the run there, and the
    // outputs of the frames before it are not kept: they are committed all together or not.
    let bytes = std::fs::read(&frames[1]).unwrap();
    std::fs::write(broken.join("002.png"), &bytes[..bytes.len() / 2]).unwrap();
    let run = video(&shared, broken.to_str().unwrap(), &out, &[]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(err.contains("002.png"), "{err}");
    assert!(!out.exists(), "no partial output");

    // Mixed sizes: found by the scan, before any frame is predicted.
    let mixed = tmp.path().join("mixed");
    std::fs::create_dir(&mixed).unwrap();
    std::fs::copy(&frames[0], mixed.join("a1.png")).unwrap();
    let small = resize_lanczos(&load_rgb(&frames[1]).unwrap(), 320, 96);
    small.save(mixed.join("a2.png")).unwrap();
    let out = tmp.path().join("out2");
    let run = video(&shared, mixed.to_str().unwrap(), &out, &[]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(err.contains("a2.png") && err.contains("320x96"), "{err}");
    assert!(!out.join("a1_disp.npy").exists());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_video_file_without_ffmpeg_is_a_clear_error() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let clip = tmp.path().join("clip.mp4");
    std::fs::write(&clip, b"not really a video").unwrap();
    let seq = demo_pair(&shared).intrinsics;
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .env("MANYDEPTH_FFMPEG", tmp.path().join("no-such-ffmpeg"))
        .arg("video")
        .arg("--model")
        .arg(reference(&shared, "weights"))
        .arg("--input")
        .arg(&clip)
        .arg("--intrinsics")
        .arg(seq)
        .arg("--out")
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(
        err.contains("ffmpeg not found") && err.contains("apt-get install ffmpeg"),
        "{err}"
    );
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_bad_intrinsics_file_is_a_clear_error() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("k.json");
    std::fs::write(&bad, "{\"fx\": 1}").unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .arg("video")
        .arg("--model")
        .arg(reference(&shared, "weights"))
        .arg("--input")
        .arg(shared.join("data/samples/kitti_odometry_06"))
        .arg("--intrinsics")
        .arg(&bad)
        .arg("--out")
        .arg(tmp.path().join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(err.contains("k.json"), "{err}");
    assert!(!tmp.path().join("out").exists(), "nothing written");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn video_files_round_trip_through_ffmpeg_when_it_is_installed() {
    let shared = shared();
    if Command::new("ffmpeg").arg("-version").output().is_err() {
        eprintln!("skipping: no ffmpeg on this machine");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let clip = tmp.path().join("clip.mp4");
    let frames = shared.join("data/samples/kitti_odometry_06/kitti06-%02d-color.png");
    let made = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-start_number", "12", "-i"])
        .arg(frames)
        .args([
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-pix_fmt",
            "yuv420p",
        ])
        .arg(&clip)
        .status()
        .unwrap();
    assert!(made.success());
    let out = tmp.path().join("out");
    let encoded = tmp.path().join("depth.mp4");
    let run = video(
        &shared,
        clip.to_str().unwrap(),
        &out,
        &["--video", encoded.to_str().unwrap()],
    );
    assert_success(&run);
    assert!(out.join("000003_disp.png").is_file());
    assert!(encoded.is_file());
}
