//! Property tests of every parser that reads a user's file: random text, and random edits of the
//! real files in `../shared`, must give a value or an error, never a panic. The number of cases
//! per parser is `MANYDEPTH_FUZZ_CASES` (default below).

use std::io::Cursor;
use std::sync::OnceLock;

use manydepth_testkit::mutation::{apply, cases, edits};
use manydepth_testkit::shared_if_present;
use manydepth_train::data::cityscapes;
use manydepth_train::data::dataset::parse_triplet_camera;
use manydepth_train::data::kitti;
use manydepth_train::data::kitti::{parse_depth_png, parse_poses};
use manydepth_train::eval::gt::{parse_calib, parse_gt, parse_velodyne, write_gt};
use proptest::prelude::*;

const CASES: u32 = 300;

/// A file of `../shared`, or a small stand-in where `../shared` is absent (the mutations still
/// run; `shared_if_present()` fails under CI=true).
fn seed(relative: &str, stand_in: &[u8]) -> Vec<u8> {
    match shared_if_present() {
        Some(dir) => std::fs::read(dir.join(relative)).unwrap(),
        None => stand_in.to_vec(),
    }
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

fn calib_seed() -> &'static [u8] {
    static SEED: OnceLock<Vec<u8>> = OnceLock::new();
    SEED.get_or_init(|| {
        seed(
            "data/samples/kitti_raw_calib/calib_cam_to_cam.txt",
            b"calib_time: x\nS_rect_02: 1242 375\nP_rect_02: 1 0 0 0 0 1 0 0 0 0 1 0\n",
        )
    })
}

fn split_seed() -> &'static [u8] {
    static SEED: OnceLock<Vec<u8>> = OnceLock::new();
    SEED.get_or_init(|| {
        seed(
            "data/splits/eigen_benchmark/test_files.txt",
            b"2011_09_26/2011_09_26_drive_0002_sync 69 l\n",
        )
    })
}

fn depth_png_seed() -> &'static [u8] {
    static SEED: OnceLock<Vec<u8>> = OnceLock::new();
    SEED.get_or_init(|| {
        if let Some(dir) = shared_if_present() {
            return std::fs::read(dir.join("data/samples/kitti_depth_gt/depth/0000000005.png"))
                .unwrap();
        }
        let mut bytes = vec![];
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(40, 12, |x, y| {
            image::Luma([(x * 300 + y * 7) as u16])
        });
        image::DynamicImage::ImageLuma16(img)
            .write_to(&mut Cursor::new(&mut bytes), image::ImageFormat::Png)
            .unwrap();
        bytes
    })
}

fn npz_seed() -> &'static [u8] {
    static SEED: OnceLock<Vec<u8>> = OnceLock::new();
    SEED.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gt.npz");
        let maps = vec![ndarray::Array2::<f32>::from_elem((4, 6), 3.5); 2];
        write_gt(&path, &maps).unwrap();
        std::fs::read(path).unwrap()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases(CASES)))]

    #[test]
    fn calibration_text(e in edits(12)) {
        let calib = parse_calib(&text(&apply(calib_seed(), &e)));
        prop_assert!(calib.values().flatten().all(|v| v.is_finite()));
    }

    #[test]
    fn split_lines(e in edits(12), noise in ".{0,200}") {
        let _ = kitti::parse_split(&text(&apply(split_seed(), &e)));
        let _ = kitti::parse_split(&noise);
        let _ = cityscapes::parse_split(&noise);
        let _ = cityscapes::parse_split(&text(&apply(b"ulm ulm_000019_000005\n", &e)));
    }

    #[test]
    fn cityscapes_names_and_cameras(name in ".{0,40}", e in edits(8)) {
        let line = cityscapes::CityscapesLine { city: "ulm".into(), frame: name };
        let _ = line.offset(-2);
        let camera = br#"{"intrinsic": {"fx": 2262.5, "fy": 2265.3, "u0": 1096.9, "v0": 513.1},
                         "extrinsic": {"baseline": 0.209}}"#;
        let _ = cityscapes::parse_camera(&text(&apply(camera, &e)));
        let _ = parse_triplet_camera(&text(&apply(b"1104.8,0,535.9,0,1102.7,149.8,0,0,1", &e)));
    }

    #[test]
    fn odometry_poses(e in edits(12)) {
        let seed = b"1 0 0 0 0 1 0 0 0 0 1 0\n0.99 0.01 0 0.1 -0.01 0.99 0 0 0 0 1 0.8\n";
        if let Ok(poses) = parse_poses(&text(&apply(seed, &e))) {
            prop_assert!(poses.iter().flatten().flatten().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn velodyne_scans(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
        if let Ok(points) = parse_velodyne(&bytes) {
            prop_assert!(points.iter().flatten().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn depth_pngs(e in edits(6)) {
        let _ = parse_depth_png(&apply(depth_png_seed(), &e));
    }

    #[test]
    fn ground_truth_npz(e in edits(6)) {
        if let Ok(maps) = parse_gt(Cursor::new(apply(npz_seed(), &e))) {
            prop_assert!(!maps.is_empty());
            prop_assert!(maps.iter().flatten().all(|v| v.is_finite() && *v >= 0.0));
        }
    }
}

/// The real sample files parse (so the mutations start from valid input).
#[test]
fn the_seeds_parse() {
    assert!(kitti::parse_split(&text(split_seed())).is_ok());
    assert!(parse_depth_png(depth_png_seed()).is_ok());
    assert_eq!(parse_gt(Cursor::new(npz_seed())).unwrap().len(), 2);
    if shared_if_present().is_some() {
        assert!(parse_calib(&text(calib_seed())).contains_key("P_rect_02"));
    }
}
