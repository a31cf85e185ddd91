//! `manydepth infer` as a user runs it, and its errors.

use std::path::Path;
use std::process::Command;

use manydepth_testkit::*;

fn infer(d: &DemoPair, out: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .arg("infer")
        .arg("--model")
        .arg(&d.weights)
        .arg("--target")
        .arg(&d.target)
        .arg("--source")
        .arg(&d.source)
        .arg("--intrinsics")
        .arg(&d.intrinsics)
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
fn demo_pair_matches_the_published_disparity() {
    let shared = shared();
    let frames = tempfile::tempdir().unwrap();
    let d = reference_frames(&shared, frames.path());
    let out = tempfile::tempdir().unwrap();
    let run = infer(&d, out.path(), &[]);
    assert_success(&run);
    let diff = npy_max_abs_diff(
        &out.path().join("test_sequence_target_disp_multi.npy"),
        &reference(&shared, "infer/multi/disp0.npy"),
    );
    eprintln!("infer vs published disp0: max abs diff {diff:e}");
    // The parity tests' tolerance: the same pixels as the published code's.
    assert!(diff < 1e-4, "max abs diff {diff}");
    for name in ["depth_multi.npy", "disp_multi.png", "lowest_cost_multi.png"] {
        assert!(
            out.path()
                .join(format!("test_sequence_target_{name}"))
                .is_file(),
            "{name}"
        );
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn without_source_it_runs_mono() {
    let shared = shared();
    let d = demo_pair(&shared);
    let out = tempfile::tempdir().unwrap();
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args(["infer", "--model"])
        .arg(&d.weights)
        .arg("--target")
        .arg(&d.target)
        .arg("--intrinsics")
        .arg(&d.intrinsics)
        .arg("--out")
        .arg(out.path())
        .output()
        .unwrap();
    assert_success(&run);
    assert!(out
        .path()
        .join("test_sequence_target_disp_mono.npy")
        .is_file());
}

/// Runs with one input replaced and checks: failure, the message names it, nothing written.
fn assert_fails(d: DemoPair, expect: &str) {
    let out = tempfile::tempdir().unwrap();
    let run = infer(&d, out.path(), &[]);
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "should fail");
    assert!(
        err.contains(expect),
        "message {err:?} should mention {expect:?}"
    );
    assert_eq!(
        std::fs::read_dir(out.path()).unwrap().count(),
        0,
        "no output on error"
    );
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn bad_inputs_are_clear_errors_without_output() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let junk = tmp.path().join("junk.jpg");
    std::fs::write(&junk, b"not an image").unwrap();
    assert_fails(
        DemoPair {
            source: junk.clone(),
            ..demo_pair(&shared)
        },
        "junk.jpg",
    );

    let missing = tmp.path().join("missing.png");
    assert_fails(
        DemoPair {
            target: missing,
            ..demo_pair(&shared)
        },
        "missing.png",
    );

    let bad_json = tmp.path().join("bad.json");
    std::fs::write(&bad_json, "[[1, 0], [0, 1]]").unwrap();
    assert_fails(
        DemoPair {
            intrinsics: bad_json,
            ..demo_pair(&shared)
        },
        "bad.json",
    );

    let singular = tmp.path().join("singular.json");
    std::fs::write(&singular, "[[0.58, 0, 0.5], [1.16, 0, 1.0], [0, 0, 1]]").unwrap();
    assert_fails(
        DemoPair {
            intrinsics: singular,
            ..demo_pair(&shared)
        },
        "not a camera matrix",
    );

    let small = tmp.path().join("small.png");
    image::RgbImage::new(64, 64).save(&small).unwrap();
    assert_fails(
        DemoPair {
            source: small,
            ..demo_pair(&shared)
        },
        "sizes differ",
    );

    let empty_model = tmp.path().join("model");
    std::fs::create_dir(&empty_model).unwrap();
    assert_fails(
        DemoPair {
            weights: empty_model,
            ..demo_pair(&shared)
        },
        "encoder.pth",
    );

    // A model folder whose depth decoder is some other file.
    let broken = tmp.path().join("broken");
    std::fs::create_dir(&broken).unwrap();
    let w = reference(&shared, "weights");
    for f in ["encoder.pth", "pose_encoder.pth", "pose.pth"] {
        std::fs::copy(w.join(f), broken.join(f)).unwrap();
    }
    std::fs::copy(w.join("pose.pth"), broken.join("depth.pth")).unwrap();
    assert_fails(
        DemoPair {
            weights: broken,
            ..demo_pair(&shared)
        },
        "depth.pth: missing tensor 'decoder.",
    );
}
