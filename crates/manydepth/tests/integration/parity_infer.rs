//! Parity with the published code's inference (`../shared/reference/infer`).

use burn::tensor::{Device, Tensor};
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::geometry::Intrinsics;
use manydepth::image::load_rgb;
use manydepth::model::{ManyDepth, MatchingIntrinsics};
use manydepth::Mode;
use manydepth_testkit::*;

struct Setup {
    shared: std::path::PathBuf,
    device: Device,
    model: ManyDepth,
    target: Tensor<4>,
    source: Tensor<4>,
    k: MatchingIntrinsics,
}

fn setup() -> Setup {
    let shared = shared();
    let device = test_device();
    let model = load_model(
        &reference(&shared, "weights"),
        LoadOptions {
            teacher: Need::Required,
            binning: None,
            ..LoadOptions::default()
        },
        &device,
    )
    .unwrap();
    let r = |n: &str| reference(&shared, &format!("infer/{n}.npy"));
    let target = tensor(&r("target"), &device);
    let source = tensor(&r("source"), &device);
    let k = MatchingIntrinsics {
        k: tensor(&r("K_quarter"), &device),
        inv_k: tensor(&r("invK_quarter"), &device),
    };
    Setup {
        shared,
        device,
        model,
        target,
        source,
        k,
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn config_and_intrinsics_match_the_checkpoint() {
    let s = setup();
    let c = *s.model.config();
    assert_eq!((c.width, c.height, c.num_depth_bins), (640, 192, 96));
    assert_eq!((c.bins.min, c.bins.max), (0.75, 23.5));
    let r = |n: &str| reference(&s.shared, &format!("infer/{n}.npy"));
    assert_abs(
        "depth_bins",
        Tensor::<1>::from_floats(c.depth_bins().as_slice(), &s.device),
        &r("depth_bins"),
        1e-6,
    );
    let ours = s.model.matching_intrinsics(&Intrinsics::KITTI, 1).unwrap();
    assert_abs("K_quarter", ours.k, &r("K_quarter"), 1e-5);
    assert_abs("invK_quarter", ours.inv_k, &r("invK_quarter"), 1e-6);
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn pose_network_matches() {
    let s = setup();
    let r = |n: &str| reference(&s.shared, &format!("infer/{n}.npy"));
    let feats = s
        .model
        .pose()
        .unwrap()
        .encoder
        .forward(Tensor::cat(vec![s.source.clone(), s.target.clone()], 1));
    assert_rel_max(
        "pose_encoder_features4",
        feats[4].clone(),
        &r("pose_encoder_features4"),
        1e-4,
    );
    let trace = s
        .model
        .pose_trace(s.source.clone(), s.target.clone())
        .unwrap();
    assert_abs("axisangle", trace.axisangle, &r("axisangle"), 1e-6);
    assert_abs("translation", trace.translation, &r("translation"), 1e-6);
    assert_abs("cam_T_cam", trace.cam_t_cam, &r("cam_T_cam"), 1e-5);
}

fn check_mode(mode: Mode) {
    let s = setup();
    let dir = format!("infer/{mode}");
    let r = |n: &str| reference(&s.shared, &format!("{dir}/{n}.npy"));
    let pred = s
        .model
        .predict_tensors(s.target.clone(), Some(s.source.clone()), &s.k, mode)
        .unwrap();
    let m = &pred.matching;
    if mode != Mode::Mono {
        assert_rel_max(
            "cost_volume",
            m.cost_volume.clone(),
            &r("cost_volume"),
            1e-4,
        );
    }
    // Masks may differ only where a cost lies within float rounding of zero.
    let miss = equal_fraction("missing_mask", m.missing.clone(), &r("missing_mask"));
    assert!(miss > 1.0 - 1e-5, "missing_mask: {miss} equal");
    let conf = equal_fraction(
        "confidence_mask",
        m.confidence.clone(),
        &r("confidence_mask"),
    );
    assert!(conf > 1.0 - 1e-4, "confidence_mask: {conf} equal");
    eprintln!("{mode}: masks equal {miss} / {conf}");
    let lowest = equal_fraction("lowest_cost", m.lowest_cost.clone(), &r("lowest_cost"));
    eprintln!("{mode}: lowest_cost equal on {lowest}");
    assert!(lowest >= 0.995, "lowest_cost: only {lowest} equal");
    let first = if mode == Mode::Multi { 0 } else { 2 };
    for i in first..5 {
        assert_rel_max(
            &format!("features{i}"),
            m.features[i].clone(),
            &r(&format!("features{i}")),
            1e-4,
        );
    }
    for (i, d) in pred.disp.iter().enumerate() {
        assert_abs(
            &format!("disp{i}"),
            d.clone(),
            &r(&format!("disp{i}")),
            1e-4,
        );
    }
    // Depth is 1/disp scaled to [0.1, 100]: 1e-4 on disp is up to ~1e-3 relative on depth.
    let (_, want) = npy(&r("depth0"));
    let (_, got) = values(pred.depth);
    let worst = got
        .iter()
        .zip(&want)
        .map(|(g, w)| ((g - w) / w).abs())
        .fold(0.0, f32::max);
    assert!(worst < 1e-3, "depth0: relative diff {worst:e}");
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn multi_mode_matches() {
    check_mode(Mode::Multi);
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn mono_mode_matches() {
    check_mode(Mode::Mono);
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn static_mode_matches() {
    check_mode(Mode::Static);
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn teacher_loads_and_runs() {
    let s = setup();
    let mono = s
        .model
        .teacher()
        .expect("mono_encoder.pth and mono_depth.pth load");
    let disp = mono.forward(s.target.clone());
    assert_eq!(disp[0].dims(), [1, 1, 192, 640]);
}

/// The demo JPEGs through this crate's decoder and resize against the published code's (Pillow):
/// the JPEG decoders round the inverse DCT and the chroma upsampling differently, so the frames
/// agree to two levels, a fiftieth of one on average, not bit for bit. Given the same pixels,
/// the command line meets the parity tolerances (`cli_infer`); how much a level moves the depth
/// depends on the weights.
#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn the_demo_jpegs_decode_and_resize_within_levels_of_the_published_inputs() {
    let s = setup();
    for name in ["target", "source"] {
        let jpeg = assets().join(format!("test_sequence_{name}.jpg"));
        let (_, got) = values(s.model.prepare(&load_rgb(&jpeg).unwrap()));
        let (_, want) = npy(&reference(&s.shared, &format!("infer/{name}.npy")));
        assert_eq!(got.len(), want.len());
        let levels: Vec<f32> = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs() * 255.0)
            .collect();
        let max = levels.iter().copied().fold(0.0, f32::max);
        let mean = levels.iter().sum::<f32>() / levels.len() as f32;
        eprintln!("{name}: {max} levels at most, {mean} on average");
        // Measured: 2 levels at most, 0.02 on average (2026-12-21).
        assert!(max <= 2.5 && mean <= 0.05, "{name}: {max} / {mean}");
    }
}
