//! Model folders: safetensors round trips under the official names, and clear load errors.

use std::collections::BTreeSet;
use std::path::Path;

use burn::tensor::Tensor;
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::geometry::Intrinsics;
use manydepth::model::{DepthBinning, ManyDepth, ModelConfig, ResnetDepth};
use manydepth::Mode;
use manydepth_testkit::*;

/// Tensor names in a safetensors file.
fn safetensors_keys(path: &Path) -> BTreeSet<String> {
    let bytes = std::fs::read(path).unwrap();
    let len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + len]).unwrap();
    header
        .as_object()
        .unwrap()
        .keys()
        .filter(|k| *k != "__metadata__")
        .cloned()
        .collect()
}

/// Tensor names in an official .pth file, less those the model has no place for.
fn pth_keys(path: &Path) -> BTreeSet<String> {
    let reader = burn::store::pytorch_reader::PytorchReader::new(path).unwrap();
    reader
        .keys()
        .into_iter()
        .filter(|k| {
            !k.starts_with("backprojector.")
                && !k.starts_with("prematching_conv.")
                && !k.contains("num_batches_tracked")
                && !k.starts_with("encoder.fc.")
        })
        .collect()
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn saved_folder_uses_official_names_and_predicts_the_same() {
    let shared = shared();
    let device = test_device();
    let weights = reference(&shared, "weights");
    let model = load_model(
        &weights,
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    for stem in [
        "encoder",
        "depth",
        "pose_encoder",
        "pose",
        "mono_encoder",
        "mono_depth",
    ] {
        let ours = safetensors_keys(&dir.path().join(format!("{stem}.safetensors")));
        let theirs = pth_keys(&weights.join(format!("{stem}.pth")));
        assert_eq!(ours, theirs, "{stem}: key names");
    }
    let again = load_model(
        dir.path(),
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap();
    assert_eq!(again.config(), model.config());

    let r = |n: &str| reference(&shared, &format!("infer/{n}.npy"));
    let target: Tensor<4> = tensor(&r("target"), &device);
    let source: Tensor<4> = tensor(&r("source"), &device);
    let k = model.matching_intrinsics(&Intrinsics::KITTI, 1).unwrap();
    let a = model
        .predict_tensors(target.clone(), Some(source.clone()), &k, Mode::Multi)
        .unwrap();
    let b = again
        .predict_tensors(target, Some(source), &k, Mode::Multi)
        .unwrap();
    let (_, a) = values(a.disp[0].clone());
    let (_, b) = values(b.disp[0].clone());
    assert_eq!(a, b, "the reloaded model predicts identically");
}

/// A 96x64 model of `resnet` with 16 inverse-spaced planes.
fn small_config(resnet: ResnetDepth) -> ModelConfig {
    ModelConfig {
        resnet,
        height: 64,
        width: 96,
        num_depth_bins: 16,
        binning: DepthBinning::Inverse,
        bins: manydepth::DepthRange {
            min: 0.5,
            max: 30.0,
        },
    }
}

#[test]
fn resnet50_models_round_trip() {
    let device = test_device();
    let config = small_config(ResnetDepth::R50);
    let model = ManyDepth::new(config, true, &device);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let again = load_model(
        dir.path(),
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap();
    assert_eq!(*again.config(), config);
    let image = Tensor::<4>::ones([1, 3, 64, 96], &device).mul_scalar(0.5);
    let k = model.matching_intrinsics(&Intrinsics::KITTI, 1).unwrap();
    let a = model
        .predict_tensors(image.clone(), Some(image.clone()), &k, Mode::Static)
        .unwrap();
    let b = again
        .predict_tensors(image.clone(), Some(image), &k, Mode::Static)
        .unwrap();
    assert_eq!(a.matching.features[4].dims(), [1, 2048, 2, 3]);
    assert_eq!(values(a.disp[0].clone()).1, values(b.disp[0].clone()).1);
}

#[test]
fn from_parts_refuses_networks_the_config_does_not_build() {
    let device = test_device();
    let config = small_config(ResnetDepth::R18);
    let parts = || ManyDepth::new(config, true, &device).into_parts();
    assert!(ManyDepth::from_parts(parts()).is_ok());

    let mut planes = parts();
    planes.config.num_depth_bins = 32;
    let err = ManyDepth::from_parts(planes).unwrap_err().to_string();
    assert!(
        err.contains("encoder") && err.contains("reduce_conv.weight") && err.contains("shape"),
        "{err}"
    );

    let mut resnet = parts();
    resnet.config.resnet = ResnetDepth::R34;
    let err = ManyDepth::from_parts(resnet).unwrap_err().to_string();
    assert!(err.contains("encoder") && err.contains("missing"), "{err}");

    let mut size = parts();
    size.config.width = 100;
    let err = ManyDepth::from_parts(size).unwrap_err().to_string();
    assert!(err.contains("multiples of 32"), "{err}");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn broken_files_name_the_file() {
    let shared = shared();
    let device = test_device();
    let weights = reference(&shared, "weights");
    let tmp = tempfile::tempdir().unwrap();
    for f in ["encoder.pth", "depth.pth", "pose_encoder.pth", "pose.pth"] {
        std::fs::copy(weights.join(f), tmp.path().join(f)).unwrap();
    }
    // The teacher is required but absent.
    let err = load_model(
        tmp.path(),
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("mono_encoder.pth"), "{err:#}");

    // A non-checkpoint encoder.
    std::fs::write(tmp.path().join("encoder.pth"), b"hello").unwrap();
    let err = load_model(
        tmp.path(),
        LoadOptions {
            teacher: Need::Skip,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap_err();
    assert!(format!("{err:#}").contains("encoder.pth"), "{err:#}");

    // A pose encoder with the depth encoder's tensors: shapes and names disagree.
    std::fs::copy(weights.join("encoder.pth"), tmp.path().join("encoder.pth")).unwrap();
    std::fs::copy(
        weights.join("mono_encoder.pth"),
        tmp.path().join("pose_encoder.pth"),
    )
    .unwrap();
    let err = load_model(
        tmp.path(),
        LoadOptions {
            teacher: Need::Skip,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("pose_encoder.pth") && msg.contains("encoder.conv1.weight"),
        "{msg}"
    );
}
