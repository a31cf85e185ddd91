//! `manydepth train` end to end at a tiny size: checkpoints that load, and resuming.

use std::path::Path;
use std::process::Command;

use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth_testkit::*;

fn train(shared: &Path, runs: &Path, k: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args([
            "train",
            "--dataset",
            "video-folder",
            "--width",
            "96",
            "--height",
            "64",
            "--batch-size",
            "1",
        ])
        .arg("--data-path")
        .arg(shared.join("data/samples/kitti_odometry_06"))
        .arg("--intrinsics")
        .arg(k)
        .arg("--log-dir")
        .arg(runs)
        .args(["--model-name", "smoke", "--log-frequency", "1"])
        .args(extra)
        .output()
        .expect("run manydepth")
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn trains_checkpoints_and_resumes() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let k = demo_pair(&shared).intrinsics;
    let runs = tmp.path().join("runs");
    let run = train(&shared, &runs, &k, &["--num-epochs", "1"]);
    assert_success(&run);
    let models = runs.join("smoke/models");
    let model = load_model(
        &models.join("weights_0"),
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &test_device(),
    )
    .unwrap();
    assert_eq!((model.config().width, model.config().height), (96, 64));
    assert!(std::fs::read_to_string(runs.join("smoke/log.jsonl"))
        .unwrap()
        .contains("\"loss\""));

    let run = train(&shared, &runs, &k, &["--num-epochs", "2", "--resume"]);
    assert_success(&run);
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(models.join("weights_1/train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["epoch"], 1);
    assert_eq!(state["step"], 2, "resumed after the first epoch's step");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn bad_training_setups_are_clear_errors() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let k = demo_pair(&shared).intrinsics;
    let run = train(&shared, tmp.path(), &k, &["--weights-init", "pretrained"]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("--imagenet-weights"));
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args(["train", "--data-path", "/no/such/kitti", "--log-dir"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("/no/such/kitti"));
}

/// A safetensors file's tensors by name (the header's order is not stable).
fn tensors(path: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let bytes = std::fs::read(path).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    header
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| *k != "__metadata__")
        .map(|(k, v)| {
            let o = v["data_offsets"].as_array().unwrap();
            let (a, b) = (
                o[0].as_u64().unwrap() as usize,
                o[1].as_u64().unwrap() as usize,
            );
            (k.clone(), data[a..b].to_vec())
        })
        .collect()
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_resumed_run_continues_exactly() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let k = demo_pair(&shared).intrinsics;
    let (straight, stopped) = (tmp.path().join("straight"), tmp.path().join("stopped"));
    let run = train(
        &shared,
        &straight,
        &k,
        &["--num-epochs", "2", "--seed", "3"],
    );
    assert_success(&run);
    // The same run killed after its first checkpoint, then resumed.
    let run = train(&shared, &stopped, &k, &["--num-epochs", "1", "--seed", "3"]);
    assert_success(&run);
    let run = train(
        &shared,
        &stopped,
        &k,
        &["--num-epochs", "2", "--seed", "3", "--resume"],
    );
    assert_success(&run);
    for net in [
        "encoder",
        "depth",
        "pose_encoder",
        "pose",
        "mono_encoder",
        "mono_depth",
    ] {
        let file = format!("smoke/models/weights_1/{net}.safetensors");
        let (a, b) = (
            tensors(&straight.join(&file)),
            tensors(&stopped.join(&file)),
        );
        assert_eq!(a.len(), b.len());
        for (name, bytes) in &a {
            assert!(
                b[name] == *bytes,
                "{net}.{name}: the resumed run differs from the uninterrupted one"
            );
        }
    }
}

/// `root/kitti`: a KITTI raw drive whose frames 0.. are the given odometry sample frames, and
/// `root/splits/eigen_zhou` with those train (and val) lines.
fn kitti_tree(shared: &Path, root: &Path, frames: &[u32], train: &[u32], val: Option<&[u32]>) {
    let drive = "2011_09_26/2011_09_26_drive_0001_sync";
    let images = root.join("kitti").join(drive).join("image_02/data");
    std::fs::create_dir_all(&images).unwrap();
    for (i, f) in frames.iter().enumerate() {
        let src = shared.join(format!(
            "data/samples/kitti_odometry_06/kitti06-{f}-color.png"
        ));
        std::fs::copy(src, images.join(format!("{i:010}.png"))).unwrap();
    }
    let splits = root.join("splits/eigen_zhou");
    std::fs::create_dir_all(&splits).unwrap();
    let lines = |ids: &[u32]| {
        ids.iter()
            .map(|i| format!("{drive} {i} l\n"))
            .collect::<String>()
    };
    std::fs::write(splits.join("train_files.txt"), lines(train)).unwrap();
    if let Some(val) = val {
        std::fs::write(splits.join("val_files.txt"), lines(val)).unwrap();
    }
}

/// `manydepth train` on a `kitti_tree` at 96x64 with `extra` options.
fn train_kitti(root: &Path, runs: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args(["train", "--width", "96", "--height", "64", "--seed", "5"])
        .args(["--model-name", "kitti", "--log-frequency", "1"])
        .arg("--data-path")
        .arg(root.join("kitti"))
        .arg("--splits-dir")
        .arg(root.join("splits"))
        .arg("--log-dir")
        .arg(runs)
        .args(extra)
        .output()
        .unwrap()
}

/// The networks of two runs' `weights_1` are identical, tensor for tensor.
fn assert_same_weights(a: &Path, b: &Path, what: &str) {
    for net in [
        "encoder",
        "depth",
        "pose_encoder",
        "pose",
        "mono_encoder",
        "mono_depth",
    ] {
        let file = format!("kitti/models/weights_1/{net}.safetensors");
        let (x, y) = (tensors(&a.join(&file)), tensors(&b.join(&file)));
        assert_eq!(x.len(), y.len());
        for (name, bytes) in &x {
            assert!(y[name] == *bytes, "{what}: {net}.{name} differs");
        }
    }
}

/// A run stopped mid-epoch by --max-steps resumes where it stopped, and a batch split over two
/// devices trains as resumably; the uninterrupted runs are the references.
#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn resumes_exactly_mid_epoch_and_on_two_devices() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    // Four training samples: two steps of two per epoch.
    kitti_tree(
        &shared,
        tmp.path(),
        &[12, 13, 14, 13, 12, 13],
        &[1, 2, 3, 4],
        None,
    );
    let runs = |name: &str| tmp.path().join(name);
    let two_epochs = ["--num-epochs", "2", "--batch-size", "2"];
    assert_success(&train_kitti(tmp.path(), &runs("straight"), &two_epochs));
    let stopped = runs("stopped");
    let first = [&two_epochs[..], &["--max-steps", "1"]].concat();
    assert_success(&train_kitti(tmp.path(), &stopped, &first));
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(stopped.join("kitti/models/weights_0/train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        (state["step"].as_u64(), state["epoch_done"].as_bool()),
        (Some(1), Some(false))
    );
    let rest = [&two_epochs[..], &["--resume"]].concat();
    assert_success(&train_kitti(tmp.path(), &stopped, &rest));
    assert_same_weights(&runs("straight"), &stopped, "resumed mid-epoch");

    let devices = ["--devices", "cpu,cpu"];
    let two = runs("two_devices");
    assert_success(&train_kitti(
        tmp.path(),
        &two,
        &[&two_epochs[..], &devices].concat(),
    ));
    let two_stopped = runs("two_devices_stopped");
    assert_success(&train_kitti(
        tmp.path(),
        &two_stopped,
        &[&first[..], &devices].concat(),
    ));
    assert_success(&train_kitti(
        tmp.path(),
        &two_stopped,
        &[&rest[..], &devices].concat(),
    ));
    assert_same_weights(&two, &two_stopped, "two devices, resumed");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn kitti_training_logs_validation_and_tensorboard() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    kitti_tree(&shared, tmp.path(), &[12, 13, 14, 13], &[1, 2], Some(&[2]));
    let runs = tmp.path().join("runs");
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args([
            "train",
            "--width",
            "96",
            "--height",
            "64",
            "--batch-size",
            "1",
            "--num-epochs",
            "1",
        ])
        .args([
            "--max-steps",
            "1",
            "--log-frequency",
            "1",
            "--model-name",
            "kitti",
        ])
        .arg("--data-path")
        .arg(tmp.path().join("kitti"))
        .arg("--splits-dir")
        .arg(tmp.path().join("splits"))
        .arg("--log-dir")
        .arg(&runs)
        .output()
        .unwrap();
    assert_success(&run);
    let log = std::fs::read_to_string(runs.join("kitti/log.jsonl")).unwrap();
    assert!(
        log.contains("\"val/loss\"") && log.contains("\"reproj_loss/3\""),
        "{log}"
    );
    for dir in ["train", "val"] {
        let events = std::fs::read_dir(runs.join("kitti").join(dir))
            .unwrap()
            .count();
        assert_eq!(events, 1, "one TensorBoard event file in {dir}");
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn imagenet_weights_initialise_every_encoder() {
    use burn::store::{BurnToPyTorchAdapter, ModuleSnapshot, SafetensorsStore};
    use manydepth::checkpoint::{load_imagenet, Need};
    use manydepth::model::ResnetDepth;
    use manydepth::ManyDepth;
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let device = test_device();
    // A file in torchvision's layout (conv1.weight, bn1.weight, layer1.0.downsample.0.weight...):
    // an encoder's ResNet saved without its `encoder.` prefix.
    let file = tmp.path().join("resnet18.safetensors");
    let source = ManyDepth::new(model_config(64, 64), true, &device)
        .into_parts()
        .mono
        .unwrap()
        .encoder;
    let mut store = SafetensorsStore::from_file(&file)
        .with_to_adapter(BurnToPyTorchAdapter)
        .with_key_remapping(r"^encoder\.", "")
        .with_key_remapping(r"\.downsample\.conv\.", ".downsample.0.")
        .with_key_remapping(r"\.downsample\.bn\.", ".downsample.1.");
    source.save_into(&mut store).unwrap();
    let imagenet = load_imagenet(&file, ResnetDepth::R18, 1, &device).unwrap();
    assert_eq!(
        tensor_at(&imagenet, "encoder.layer2.0.downsample.conv.weight"),
        tensor_at(&source, "encoder.layer2.0.downsample.conv.weight"),
        "the file is in torchvision's layout"
    );
    let k = demo_pair(&shared).intrinsics;
    let runs = tmp.path().join("runs");
    let f = file.to_str().unwrap();
    // Learning rate 0: the checkpoint holds the initial weights.
    let run = train(
        &shared,
        &runs,
        &k,
        &[
            "--num-epochs",
            "1",
            "--weights-init",
            "pretrained",
            "--imagenet-weights",
            f,
            "--learning-rate",
            "0",
        ],
    );
    assert_success(&run);
    let m = load_model(
        &runs.join("smoke/models/weights_0"),
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap();
    let w = tensor_at(&imagenet, "encoder.conv1.weight");
    let teacher = &m.teacher().unwrap().encoder;
    assert_eq!(
        tensor_at(teacher, "encoder.conv1.weight"),
        w,
        "teacher conv1"
    );
    assert_eq!(
        tensor_at(m.encoder(), "layer0.conv.weight"),
        w,
        "matching encoder stem"
    );
    // The pose encoder's conv1 over two stacked frames: [64, 6, 7, 7], each frame's RGB
    // kernels ImageNet's halved.
    let pose = tensor_at(&m.pose().unwrap().encoder, "encoder.conv1.weight");
    let halved: Vec<f32> = w.iter().map(|x| x / 2.0).collect();
    for (o, kernels) in pose.chunks(6 * 49).enumerate() {
        let rgb = &halved[o * 3 * 49..(o + 1) * 3 * 49];
        assert_eq!(&kernels[..3 * 49], rgb, "pose conv1, first frame");
        assert_eq!(&kernels[3 * 49..], rgb, "pose conv1, second frame");
    }
    assert_eq!(
        tensor_at(m.encoder(), "layer4.1.conv2.weight"),
        tensor_at(&imagenet, "encoder.layer4.1.conv2.weight"),
        "matching encoder layer4"
    );
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_missing_training_frame_is_named() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    kitti_tree(&shared, tmp.path(), &[12, 12], &[1], None);
    let run = Command::new(env!("CARGO_BIN_EXE_manydepth"))
        .args([
            "train",
            "--width",
            "96",
            "--height",
            "64",
            "--batch-size",
            "1",
        ])
        .arg("--data-path")
        .arg(tmp.path().join("kitti"))
        .arg("--splits-dir")
        .arg(tmp.path().join("splits"))
        .arg("--log-dir")
        .arg(tmp.path().join("runs"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success());
    assert!(err.contains("0000000002.png"), "{err}");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn the_teacher_and_pose_network_freeze_on_schedule() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let k = demo_pair(&shared).intrinsics;
    let runs = tmp.path().join("runs");
    let run = train(
        &shared,
        &runs,
        &k,
        &["--num-epochs", "2", "--freeze-teacher-epoch", "1"],
    );
    assert_success(&run);
    let models = runs.join("smoke/models");
    let state: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(models.join("weights_1/train_state.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(state["teacher_frozen"], true);
    assert_eq!(state["lr_base_epoch"], 1);
    // The frozen networks run as the published trainer runs them after the freeze (training
    // mode under no_grad): their weights stay, their BatchNorm statistics keep moving.
    let split = |net: &str, epoch: usize| {
        let all = tensors(&models.join(format!("weights_{epoch}/{net}.safetensors")));
        all.into_iter()
            .partition::<std::collections::BTreeMap<_, _>, _>(|(k, _)| !k.contains("running_"))
    };
    for net in ["mono_encoder", "mono_depth", "pose_encoder", "pose"] {
        let ((wa, sa), (wb, sb)) = (split(net, 0), split(net, 1));
        assert!(wa == wb, "{net}'s weights changed after the freeze");
        if net.ends_with("encoder") {
            assert!(
                sa != sb,
                "{net}'s BatchNorm statistics stopped after the freeze"
            );
        }
    }
    let a = tensors(&models.join("weights_0/depth.safetensors"));
    let b = tensors(&models.join("weights_1/depth.safetensors"));
    assert!(a != b, "the student still trains");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn a_diverging_run_stops_and_keeps_its_last_checkpoint() {
    let shared = shared();
    let tmp = tempfile::tempdir().unwrap();
    let k = demo_pair(&shared).intrinsics;
    let runs = tmp.path().join("runs");
    // The largest learning rate accepted blows the weights up within a few steps.
    let run = train(
        &shared,
        &runs,
        &k,
        &["--num-epochs", "3", "--learning-rate", "1e6"],
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "the run should stop");
    assert!(
        err.contains("became") && err.contains("at step") && err.contains("nothing was saved"),
        "{err}"
    );
    let last = runs.join("smoke/models/weights_0");
    assert!(err.contains("weights_0"), "{err}");
    load_model(
        &last,
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &test_device(),
    )
    .expect("the last checkpoint is intact");
}
