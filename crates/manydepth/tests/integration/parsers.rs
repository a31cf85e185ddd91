//! Property tests of the parsers of a user's files here: the intrinsics JSON, colour images,
//! safetensors headers and files, and official `.pth` checkpoints. Random text and random edits of real
//! files must give a value or an error, never a panic. Cases per parser: `MANYDEPTH_FUZZ_CASES`.

use std::sync::OnceLock;

use manydepth::checkpoint::{load_network, read_config, Network};
use manydepth::image::load_rgb;
use manydepth::{Intrinsics, ManyDepth};
use manydepth_testkit::mutation::{apply, cases, edits};
use manydepth_testkit::{model_config, reference, shared_if_present, test_device};
use proptest::prelude::*;

/// The pose decoder's checkpoint: the published `pose.pth` (5 MB), or none without `../shared`.
fn pth_seed() -> Option<&'static [u8]> {
    static SEED: OnceLock<Option<Vec<u8>>> = OnceLock::new();
    SEED.get_or_init(|| {
        shared_if_present()
            .map(|s| std::fs::read(reference(&s, "weights").join("pose.pth")).unwrap())
    })
    .as_deref()
}

/// A small model's encoder and pose decoder saved by this crate as safetensors.
fn saved_seeds() -> &'static (Vec<u8>, Vec<u8>) {
    static SEEDS: OnceLock<(Vec<u8>, Vec<u8>)> = OnceLock::new();
    SEEDS.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let config = manydepth::ModelConfig {
            resnet: manydepth::model::ResnetDepth::R18,
            height: 64,
            width: 64,
            num_depth_bins: 4,
            binning: manydepth::model::DepthBinning::Linear,
            bins: manydepth::DepthRange { min: 1.0, max: 9.0 },
        };
        ManyDepth::new(config, false, &test_device())
            .save(dir.path())
            .unwrap();
        let read = |name: &str| std::fs::read(dir.path().join(name)).unwrap();
        (read("encoder.safetensors"), read("pose.safetensors"))
    })
}

/// The header (length and JSON, the model's configuration in its metadata) of the encoder.
fn header_seed() -> &'static [u8] {
    let bytes = &saved_seeds().0;
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    &bytes[..8 + len]
}

/// Writes `bytes` to a fresh folder as `name` and gives the folder.
fn written(name: &str, bytes: &[u8]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(name), bytes).unwrap();
    dir
}

/// A small JPEG frame.
fn jpeg_seed() -> &'static [u8] {
    static SEED: OnceLock<Vec<u8>> = OnceLock::new();
    SEED.get_or_init(|| {
        let img = image::RgbImage::from_fn(48, 32, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut bytes = vec![];
        image::DynamicImage::ImageRgb8(img)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Jpeg,
            )
            .unwrap();
        bytes
    })
}

/// Loads mutated checkpoint bytes as the pose decoder, from a file with `extension`.
fn load_pose(bytes: &[u8], extension: &str) {
    let name = format!("pose.{extension}");
    let dir = written(&name, bytes);
    let fresh = ManyDepth::new(model_config(64, 64), false, &test_device())
        .into_parts()
        .pose
        .expect("a fresh model has its pose network")
        .decoder;
    // Any outcome but a panic.
    let _ = load_network(fresh, &dir.path().join(name), Network::Pose);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(cases(300)))]

    #[test]
    fn intrinsics_json(noise in ".{0,80}", e in edits(8)) {
        let _ = Intrinsics::from_json(&noise);
        let seed = b"[[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]";
        let edited = String::from_utf8_lossy(&apply(seed, &e)).into_owned();
        if let Ok(k) = Intrinsics::from_json(&edited) {
            prop_assert!(k.k.iter().flatten().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn safetensors_headers(e in edits(8)) {
        let dir = written("encoder.safetensors", &apply(header_seed(), &e));
        let _ = read_config(dir.path(), None);
    }

    /// Any matrix, extremes of f64 included, is a camera or refused; an accepted one is a
    /// normalised pinhole camera.
    #[test]
    fn intrinsics_matrices(values in prop::array::uniform9(prop_oneof![
        Just(f64::NAN), Just(f64::INFINITY), Just(f64::MIN), Just(f64::MAX), Just(0.0), Just(1.0),
        Just(-1.0), -2.0..2.0f64, any::<f64>(),
    ])) {
        let k = [[values[0], values[1], values[2]], [values[3], values[4], values[5]],
                 [values[6], values[7], values[8]]];
        if let Ok(i) = Intrinsics::new(k) {
            prop_assert!(i.k[0][0] > 0.0 && i.k[0][0] <= Intrinsics::MAX_FOCAL);
            prop_assert!(i.k[1][1] > 0.0 && (0.0..=1.0).contains(&i.k[0][2]));
            prop_assert_eq!(i.k[2], [0.0, 0.0, 1.0]);
        }
        let _ = Intrinsics::for_image(k, (1242, 375));
    }

    #[test]
    fn colour_images(e in edits(6)) {
        let dir = written("frame.jpg", &apply(jpeg_seed(), &e));
        let _ = load_rgb(&dir.path().join("frame.jpg"));
    }
}

#[test]
fn the_seeds_parse() {
    assert!(load_rgb(&written("frame.jpg", jpeg_seed()).path().join("frame.jpg")).is_ok());
    let config = read_config(written("encoder.safetensors", header_seed()).path(), None);
    assert_eq!(config.unwrap().num_depth_bins, 4);
}

proptest! {
    // Each case writes and parses a whole checkpoint file: fewer of them.
    #![proptest_config(ProptestConfig::with_cases(cases(300) / 10 + 1))]

    #[test]
    fn safetensors_files(e in edits(4)) {
        load_pose(&apply(&saved_seeds().1, &e), "safetensors");
    }

    /// Edits in the zip's first entries (the pickled state dict) or in its central directory
    /// at the end, where the structure is; the rest is tensor data.
    #[test]
    fn pth_files(e in edits(4), at_end in any::<bool>()) {
        if let Some(seed) = pth_seed() {
            let split = if at_end { seed.len() - 4096 } else { 4096 };
            let (head, tail) = seed.split_at(split);
            let bytes = if at_end {
                [head, &apply(tail, &e)].concat()
            } else {
                [&apply(head, &e)[..], tail].concat()
            };
            load_pose(&bytes, "pth");
        }
    }
}
