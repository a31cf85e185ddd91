//! `export-gt` and `eval` on a tiny KITTI tree built from the samples, and the metrics.

use std::path::{Path, PathBuf};

use manydepth_testkit::*;
use manydepth_train::data::kitti::read_depth_png;
use manydepth_train::eval::gt::{read_calib, read_gt, VeloToImage};
use manydepth_train::eval::metrics::{evaluate_frame, garg_crop, Protocol, Scaling};

use crate::common::manydepth;

const DRIVE: &str = "2011_09_26/2011_09_26_drive_0001_sync";
const FRAMES: [u32; 3] = [5, 50, 100];

/// Velodyne points in front of the camera, deterministic.
fn scan(seed: u32) -> Vec<[f32; 4]> {
    let mut s = seed.wrapping_mul(2654435761).max(1);
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        s as f32 / u32::MAX as f32
    };
    (0..4000)
        .map(|_| {
            [
                2.0 + 60.0 * next(),
                -20.0 + 40.0 * next(),
                -1.7 + 2.5 * next(),
                0.5,
            ]
        })
        .collect()
}

fn write_scan(path: &Path, points: &[[f32; 4]]) {
    let bytes: Vec<u8> = points
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(path, bytes).unwrap();
}

/// A KITTI raw tree with the three sample frames (and a previous frame for the first), their
/// improved ground truth, generated scans and the sample calibration.
fn kitti_tree(shared: &Path, root: &Path) -> PathBuf {
    let samples = shared.join("data/samples");
    let drive = root.join(DRIVE);
    for d in [
        "image_02/data",
        "proj_depth/groundtruth/image_02",
        "velodyne_points/data",
    ] {
        std::fs::create_dir_all(drive.join(d)).unwrap();
    }
    for f in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt"] {
        std::fs::copy(
            samples.join("kitti_raw_calib").join(f),
            root.join("2011_09_26").join(f),
        )
        .unwrap();
    }
    for f in FRAMES {
        let name = format!("{f:010}.png");
        std::fs::copy(
            samples.join("kitti_depth_gt/rgb").join(&name),
            drive.join("image_02/data").join(&name),
        )
        .unwrap();
        std::fs::copy(
            samples.join("kitti_depth_gt/depth").join(&name),
            drive.join("proj_depth/groundtruth/image_02").join(&name),
        )
        .unwrap();
        write_scan(
            &drive.join(format!("velodyne_points/data/{f:010}.bin")),
            &scan(f),
        );
    }
    // Frame 49 precedes 50: it is matched; 5 and 100 start their "sequences" (black image).
    std::fs::copy(
        samples.join("kitti_depth_gt/rgb/0000000005.png"),
        drive.join("image_02/data/0000000049.png"),
    )
    .unwrap();
    let split = root.join("test_files.txt");
    let lines: String = FRAMES.iter().map(|f| format!("{DRIVE} {f} l\n")).collect();
    std::fs::write(&split, lines).unwrap();
    split
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn velodyne_points_land_where_the_calibration_projects_them() {
    let shared = shared();
    let dir = shared.join("data/samples/kitti_raw_calib");
    let proj = VeloToImage::from_calib_dir(&dir, 2).unwrap();
    assert_eq!(proj.size, (375, 1242));
    // The projection written out by hand from the calibration entries.
    let cam = read_calib(&dir.join("calib_cam_to_cam.txt")).unwrap();
    let velo = read_calib(&dir.join("calib_velo_to_cam.txt")).unwrap();
    let (p, r0, rv, tv) = (&cam["P_rect_02"], &cam["R_rect_00"], &velo["R"], &velo["T"]);
    let points = scan(1);
    let xyz: Vec<[f32; 3]> = points.iter().map(|p| [p[0], p[1], p[2]]).collect();
    let depth = proj.depth_map(&xyz);
    let mut hits = 0;
    for q in &points {
        let q = [q[0] as f64, q[1] as f64, q[2] as f64];
        let cam_pt: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| rv[i * 3 + j] * q[j]).sum::<f64>() + tv[i])
            .collect();
        let rect: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| r0[i * 3 + j] * cam_pt[j]).sum())
            .collect();
        let img: Vec<f64> = (0..3)
            .map(|i| (0..3).map(|j| p[i * 4 + j] * rect[j]).sum::<f64>() + p[i * 4 + 3])
            .collect();
        let (u, v) = (
            (img[0] / img[2]).round_ties_even() - 1.0,
            (img[1] / img[2]).round_ties_even() - 1.0,
        );
        if u < 0.0 || v < 0.0 || u >= 1242.0 || v >= 375.0 {
            continue;
        }
        let d = depth[v as usize * 1242 + u as usize];
        assert!(
            d > 0.0 && d <= q[0] as f32 + 1e-4,
            "pixel ({u}, {v}) holds the nearest return"
        );
        hits += (d == q[0] as f32) as usize;
    }
    assert!(hits > 500, "{hits} points found at their pixels");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn metrics_on_the_sample_ground_truth() {
    let shared = shared();
    for f in FRAMES {
        let (h, w, gt) =
            read_depth_png(&shared.join(format!("data/samples/kitti_depth_gt/depth/{f:010}.png")))
                .unwrap();
        assert_eq!((h, w), (375, 1242));
        // A prediction 20% too far everywhere.
        let pred: Vec<f32> = gt
            .iter()
            .map(|g| if *g > 0.0 { g * 1.2 } else { 7.0 })
            .collect();
        let (y0, y1, x0, x1) = garg_crop(h, w);
        let (mut n, mut abs_rel, mut a1) = (0.0, 0.0, 0.0);
        for y in y0..y1 {
            for x in x0..x1 {
                let g = gt[y * w + x] as f64;
                if g > 1e-3 && g < 80.0 {
                    let p = (pred[y * w + x] as f64).clamp(1e-3, 80.0);
                    n += 1.0;
                    abs_rel += (g - p).abs() / g;
                    a1 += ((g / p).max(p / g) < 1.25) as u8 as f64;
                }
            }
        }
        let plain = Scaling {
            median: false,
            factor: 1.0,
        };
        let r = evaluate_frame(&gt, &pred, w, h, Protocol::Eigen, plain).unwrap();
        assert!((r.metrics.abs_rel - abs_rel / n).abs() < 1e-9, "frame {f}");
        assert!((r.metrics.a1 - a1 / n).abs() < 1e-12);
        // Median scaling undoes the 20%.
        let median = Scaling {
            median: true,
            factor: 1.0,
        };
        let r = evaluate_frame(&gt, &pred, w, h, Protocol::Eigen, median).unwrap();
        assert!(
            (r.ratio.unwrap() - 1.0 / 1.2).abs() < 1e-4 && r.metrics.abs_rel < 1e-5,
            "frame {f}"
        );
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn export_gt_then_eval_on_a_tiny_split() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("kitti");
    let split = kitti_tree(&shared, &root);
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let gt = tmp.path().join("gt_benchmark.npz");
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        &s(&root),
        "--split",
        "eigen-benchmark",
        "--split-file",
        &s(&split),
        "--out",
        &s(&gt),
    ]);
    assert_success(&run);
    let maps = read_gt(&gt).unwrap();
    assert_eq!(maps.len(), 3);
    assert_eq!(maps[0].dim(), (375, 1242));

    let velo_gt = tmp.path().join("gt_eigen.npz");
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        &s(&root),
        "--split",
        "eigen",
        "--split-file",
        &s(&split),
        "--out",
        &s(&velo_gt),
    ]);
    assert_success(&run);
    assert!(
        read_gt(&velo_gt).unwrap()[0]
            .iter()
            .filter(|&&d| d > 0.0)
            .count()
            > 500
    );

    let json = tmp.path().join("report.json");
    let maps_dir = tmp.path().join("maps");
    let preds = tmp.path().join("preds.npz");
    let weights = reference(&shared, "weights");
    let run = manydepth(&[
        "eval",
        "--model",
        &s(&weights),
        "--data-path",
        &s(&root),
        "--split",
        "eigen-benchmark",
        "--split-file",
        &s(&split),
        "--gt",
        &s(&gt),
        "--json",
        &s(&json),
        "--save-error-maps",
        &s(&maps_dir),
        "--save-pred-disps",
        &s(&preds),
    ]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert_success(&run);
    assert!(
        stdout.contains("abs_rel") && stdout.contains("Scaling ratios"),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["frames"], 3);
    assert!(report["metrics"]["abs_rel"].as_f64().unwrap() > 0.0);
    assert!(maps_dir.join("0000.png").is_file() && preds.is_file());

    // Test-time refinement runs (one step, on the frame that has a previous frame).
    let run = manydepth(&[
        "eval",
        "--model",
        &s(&weights),
        "--data-path",
        &s(&root),
        "--split",
        "eigen-benchmark",
        "--split-file",
        &s(&split),
        "--gt",
        &s(&gt),
        "--ttr-steps",
        "1",
        "--mono-at-start",
    ]);
    assert_success(&run);

    // The teacher variant runs too.
    let run = manydepth(&[
        "eval",
        "--model",
        &s(&weights),
        "--data-path",
        &s(&root),
        "--split",
        "eigen",
        "--split-file",
        &s(&split),
        "--gt",
        &s(&velo_gt),
        "--eval-teacher",
    ]);
    assert_success(&run);

    // Errors: a split naming a missing frame, ground truth of another size, a wrong data path.
    let eval_benchmark = |split: &Path, gt: &Path| {
        manydepth(&[
            "eval",
            "--model",
            &s(&weights),
            "--data-path",
            &s(&root),
            "--split",
            "eigen-benchmark",
            "--split-file",
            &s(split),
            "--gt",
            &s(gt),
        ])
    };
    let bad_split = tmp.path().join("bad_split.txt");
    std::fs::write(
        &bad_split,
        format!("{DRIVE} 5 l\n{DRIVE} 77 l\n{DRIVE} 100 l\n"),
    )
    .unwrap();
    let run = eval_benchmark(&bad_split, &gt);
    assert!(!run.status.success());
    assert!(
        String::from_utf8_lossy(&run.stderr).contains("0000000077.png"),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    let small = tmp.path().join("small.npz");
    manydepth_train::eval::gt::write_gt(&small, &vec![ndarray::Array2::<f32>::ones((10, 10)); 3])
        .unwrap();
    let run = eval_benchmark(&split, &small);
    assert!(!run.status.success());
    assert!(
        String::from_utf8_lossy(&run.stderr).contains("is 10x10"),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );

    let run = manydepth(&[
        "export-gt",
        "--data-path",
        "/nonexistent",
        "--split",
        "eigen-benchmark",
        "--split-file",
        &s(&split),
        "--out",
        &s(&tmp.path().join("x.npz")),
    ]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("/nonexistent"));
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn odometry_trajectory_error_end_to_end() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("odom");
    let images = root.join("sequences/09/image_2");
    std::fs::create_dir_all(&images).unwrap();
    std::fs::create_dir_all(root.join("poses")).unwrap();
    let mut poses = String::new();
    for i in 0..4 {
        let src = shared.join(format!(
            "data/samples/kitti_odometry_06/kitti06-{}-color.png",
            12 + i.min(2)
        ));
        std::fs::copy(src, images.join(format!("{i:06}.png"))).unwrap();
        poses += &format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", i as f64 * 0.9);
    }
    std::fs::write(root.join("poses/09.txt"), poses).unwrap();
    let split = tmp.path().join("test_files_09.txt");
    std::fs::write(&split, "9 0 l\n9 1 l\n9 2 l\n").unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let json = tmp.path().join("pose.json");
    let run = manydepth(&[
        "eval",
        "--model",
        &s(&reference(&shared, "weights")),
        "--data-path",
        &s(&root),
        "--split",
        "odom_9",
        "--split-file",
        &s(&split),
        "--json",
        &s(&json),
    ]);
    assert_success(&run);
    assert!(String::from_utf8_lossy(&run.stdout).contains("Trajectory error"));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!(report["trajectory_error"]["mean"]
        .as_f64()
        .unwrap()
        .is_finite());
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn cityscapes_export_and_eval_end_to_end() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("cityscapes");
    let dirs = [
        "leftImg8bit/test/aachen",
        "leftImg8bit_sequence/test/aachen",
        "camera/test/aachen",
        "disparity/test/aachen",
    ];
    for d in dirs {
        std::fs::create_dir_all(root.join(d)).unwrap();
    }
    let rgb = image::open(shared.join("data/samples/kitti_depth_gt/rgb/0000000050.png"))
        .unwrap()
        .to_rgb8();
    let big = image::imageops::resize(&rgb, 2048, 1024, image::imageops::FilterType::Triangle);
    big.save(root.join("leftImg8bit/test/aachen/aachen_000001_000019_leftImg8bit.png"))
        .unwrap();
    big.save(root.join("leftImg8bit_sequence/test/aachen/aachen_000001_000017_leftImg8bit.png"))
        .unwrap();
    let camera = r#"{"extrinsic": {"baseline": 0.209313}, "intrinsic": {"fx": 2262.52, "fy": 2265.30, "u0": 1096.98, "v0": 513.137}}"#;
    std::fs::write(
        root.join("camera/test/aachen/aachen_000001_000019_camera.json"),
        camera,
    )
    .unwrap();
    let disparity = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(2048, 1024, |_, y| {
        image::Luma([if y > 300 { 2000 + y as u16 * 10 } else { 0 }])
    });
    disparity
        .save(root.join("disparity/test/aachen/aachen_000001_000019_disparity.png"))
        .unwrap();
    let split = tmp.path().join("test_files.txt");
    std::fs::write(&split, "aachen aachen_000001_000019\n").unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let gt = tmp.path().join("gt.npz");
    let run = manydepth(&[
        "export-gt",
        "--data-path",
        &s(&root),
        "--split",
        "cityscapes",
        "--split-file",
        &s(&split),
        "--out",
        &s(&gt),
    ]);
    assert_success(&run);
    let maps = read_gt(&gt).unwrap();
    assert_eq!(maps[0].dim(), (768, 2048), "the ego car's quarter removed");
    // disparity p = 2000 + 10 y at row 400: depth = baseline * fx * 256 / (p - 1).
    let want = 0.209313 * 2262.52 * 256.0 / (6000.0 - 1.0);
    assert!((maps[0][[400, 1000]] as f64 - want).abs() < 1e-3);
    let run = manydepth(&[
        "eval",
        "--model",
        &s(&reference(&shared, "weights")),
        "--data-path",
        &s(&root),
        "--split",
        "cityscapes",
        "--split-file",
        &s(&split),
        "--gt",
        &s(&gt),
    ]);
    assert_success(&run);
    assert!(String::from_utf8_lossy(&run.stdout).contains("abs_rel"));
    // Test-time refinement reads Cityscapes through the same frames: the frame two back and
    // the target (no frame two ahead here), one step.
    let refined = tmp.path().join("refined.json");
    let run = manydepth(&[
        "eval",
        "--model",
        &s(&reference(&shared, "weights")),
        "--data-path",
        &s(&root),
        "--split",
        "cityscapes",
        "--split-file",
        &s(&split),
        "--gt",
        &s(&gt),
        "--ttr-steps",
        "1",
        "--json",
        &s(&refined),
    ]);
    assert_success(&run);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&refined).unwrap()).unwrap();
    assert_eq!(report["ttr_steps"], 1);
    assert!(report["metrics"]["abs_rel"].as_f64().unwrap().is_finite());
}
