//! Parity with one training step of the published trainer (`../shared/reference/train`).

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Device, Tensor};
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::geometry::{invert4, matrix_tensor, DepthRange};
use manydepth_testkit::*;
use manydepth_train::data::batch::{Batch, BatchTruth, FrameImages};
use manydepth_train::step::{
    grad_norms, update_trackers, MatchingAugmentation, StepConfig, StepContext, StepOutputs,
    TrainModels,
};
use manydepth_train::transform::Mat4;

fn models(shared: &Path, device: &Device) -> TrainModels {
    let options = LoadOptions {
        teacher: Need::Required,
        binning: None,
        ..LoadOptions::default()
    };
    let m = load_model(&reference(shared, "weights"), options, device).unwrap();
    TrainModels::from_model(m).unwrap()
}

/// The reference step's cost-volume range before the step.
const TRACKERS: DepthRange = DepthRange {
    min: 0.6,
    max: 14.0,
};

fn batch(shared: &Path, device: &Device) -> Batch {
    let r = |n: &str| reference(shared, &format!("train/{n}.npy"));
    let frames = [-1, 0, 1]
        .into_iter()
        .map(|f| {
            let color: Vec<Tensor<4>> = (0..4)
                .map(|s| tensor(&r(&format!("color_{f}_{s}")), device))
                .collect();
            let color_aug = color[0].clone();
            (f, FrameImages { color, color_aug })
        })
        .collect();
    let mut k = vec![];
    let mut inv_k = vec![];
    for s in 0..4 {
        let (_, v) = npy(&r(&format!("K_{s}")));
        let mats: Vec<Mat4> = v
            .chunks(16)
            .map(|m| std::array::from_fn(|i| std::array::from_fn(|j| m[i * 4 + j] as f64)))
            .collect();
        let stack = |ms: Vec<Mat4>| {
            Tensor::cat(ms.iter().map(|m| matrix_tensor(m, 1, device)).collect(), 0)
        };
        inv_k.push(stack(mats.iter().map(|m| invert4(*m).unwrap()).collect()));
        k.push(stack(mats));
    }
    Batch {
        frames,
        k,
        inv_k,
        truth: BatchTruth::default(),
    }
}

/// One step's outputs, gradient norms, the models after it, the manifest and `../shared`.
struct Run {
    out: StepOutputs,
    norms: BTreeMap<String, f64>,
    models: TrainModels,
    manifest: serde_json::Value,
    shared: std::path::PathBuf,
}

fn run(augmentation: &[MatchingAugmentation]) -> Run {
    let shared = shared();
    let device = test_device().autodiff();
    let models = models(&shared, &device);
    let batch = batch(&shared, &device);
    let config = StepConfig::default();
    let ctx = StepContext {
        config: &config,
        trackers: TRACKERS,
        train_teacher_and_pose: true,
        augmentation,
        noise_seeds: &[7, 8],
    };
    let out = models.step(&batch, &ctx);
    let grads = models.backward(&out, 1.0);
    let norms = grad_norms(&models, &grads);
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(reference(&shared, "manifest.json")).unwrap(),
    )
    .unwrap();
    Run {
        out,
        norms,
        models,
        manifest,
        shared,
    }
}

fn scalar(t: &Tensor<1>) -> f64 {
    t.clone().into_scalar::<f32>() as f64
}

/// `mask_flipped`: the fraction of consistency-mask pixels that differ from the published one.
fn check_losses(out: &StepOutputs, expected: &serde_json::Value, mask_flipped: f64) {
    let mut ours = BTreeMap::new();
    for (s, l) in out.losses.scales.iter().enumerate() {
        ours.insert(format!("reproj_loss/{s}"), scalar(&l.reprojection));
        ours.insert(format!("consistency_loss/{s}"), scalar(&l.consistency));
        ours.insert(format!("loss/{s}"), scalar(&l.loss));
    }
    ours.insert("loss".into(), scalar(&out.losses.total));
    let mut bad = vec![];
    for (k, v) in expected.as_object().unwrap() {
        let want = v.as_f64().unwrap();
        let got = ours[k];
        let rel = (got - want).abs() / want.abs().max(1e-12);
        eprintln!("{k}: ours {got:.7} published {want:.7} (rel {rel:.1e})");
        // The consistency terms are deterministic but for mask pixels whose cost-volume depth
        // sits within float rounding of the threshold: each flipped one moves the masked mean
        // by about its share of the pixels. The others include the teacher's
        // reprojection, whose automasking breaks ties with N(0, 1e-5) noise: with these random
        // weights many pixels tie, and repeated runs of either implementation spread by up to
        // 2.3e-3 relative (measured here over seeds).
        let tol = if k.starts_with("consistency") {
            1e-5 + 4.0 * mask_flipped
        } else {
            3e-3
        };
        if rel >= tol {
            bad.push(k.clone());
        }
    }
    assert!(bad.is_empty(), "losses off: {bad:?}");
}

/// Each parameter's gradient norm in `got` against `want`: `(relative difference, name, got,
/// want)`, the largest difference first (relative to at least 1e-6).
pub(crate) fn relative_errors<'a>(
    got: &BTreeMap<String, f64>,
    want: impl IntoIterator<Item = (&'a String, f64)>,
) -> Vec<(f64, String, f64, f64)> {
    let mut errs: Vec<(f64, String, f64, f64)> = want
        .into_iter()
        .map(|(k, want)| {
            let got = *got.get(k).unwrap_or_else(|| panic!("no gradient for {k}"));
            (
                (got - want).abs() / want.abs().max(1e-6),
                k.clone(),
                got,
                want,
            )
        })
        .collect();
    errs.sort_by(|a, b| b.0.total_cmp(&a.0));
    errs
}

/// Each gradient norm against the published one, relative to it, or for a bias, where the
/// reference records it (`bias_grad_magnitudes`, from `scripts/make_reference.py`), relative to
/// the larger of it and the norm of the summed magnitudes the bias gradient is a sum of: where
/// that sum cancels (a factor of 51 on a seed-7 oracle's `depth.decoder.13.conv.bias`), the
/// rounding of the summands, in either implementation, is what its own relative error measures.
fn check_grads(norms: &BTreeMap<String, f64>, m: &serde_json::Value) {
    let expected = m["grad_norms"].as_object().unwrap();
    let magnitude = |k: &str| m["bias_grad_magnitudes"][k].as_f64();
    let errs = relative_errors(
        norms,
        expected.iter().map(|(k, v)| (k, v.as_f64().unwrap())),
    );
    for (e, k, g, w) in errs.iter().take(12) {
        eprintln!("grad {k}: {g:.6e} vs {w:.6e} (rel {e:.1e})");
    }
    let median = errs[errs.len() / 2].0;
    let over = errs.iter().filter(|e| e.0 > 1e-3).count();
    eprintln!(
        "grad norms: median relative error {median:.1e}, {over} of {} above 1e-3",
        errs.len()
    );
    assert_eq!(
        norms.len(),
        expected.len(),
        "the same parameters have gradients"
    );
    // Most norms agree to a few 1e-4 (median 6.0e-4 against the shared reference with an
    // earlier convolution kernel, 3.2e-4 against a seed-7 one). A few small bias gradients (sums
    // over every pixel that cancel) differ by up to 2e-2 relative to their own norm; the shared
    // reference has no magnitudes to scale them by. On a seed-7 oracle, relative to their own
    // norms, two differ by 4e-2 (depth.decoder.13, whose sum cancels 51-fold) and 1.3e-1
    // (mono_depth.decoder.10, 2,100-fold), while the published code's own float32 step is 1%
    // and 3.5% off its float64 one there. Our step is deterministic (the batch in the other
    // order gives the same bits, `bias_gradients_depend_on_summation_order`). The teacher's and
    // pose network's also carry the automasking noise, which our generator draws differently
    // from torch.randn: another draw moves them by up to ~4e-2 (that test), the published
    // code's by 1e-1 (seed 7).
    assert!(median < 1e-3, "median relative error {median:e}");
    for (err, k, got, want) in &errs {
        let err = match magnitude(k) {
            Some(scale) => (got - want).abs() / scale.max(want.abs()).max(1e-6),
            None => *err,
        };
        let noisy = k.starts_with("mono_") || k.starts_with("pose");
        let tol = if noisy { 6e-2 } else { 2.5e-2 };
        assert!(
            err < tol,
            "{k}: grad norm {got} vs {want}, relative error {err:e} (to its scale)"
        );
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn training_step_matches() {
    let Run {
        out,
        norms,
        models,
        manifest,
        shared,
    } = run(&[MatchingAugmentation::None; 2]);
    let m = &manifest["train"];
    let r = |n: &str| reference(&shared, &format!("train/{n}.npy"));
    let student = out.student.as_ref().expect("the student trains");
    assert_abs(
        "cam_T_cam_-1",
        student.cam_t_cam[&-1].clone(),
        &r("cam_T_cam_-1"),
        1e-5,
    );
    assert_abs(
        "cam_T_cam_1",
        student.cam_t_cam[&1].clone(),
        &r("cam_T_cam_1"),
        1e-5,
    );
    assert_abs(
        "relative_pose_-1",
        student.relative_poses[&-1].clone(),
        &r("relative_pose_-1"),
        1e-5,
    );
    for i in 0..4 {
        assert_abs(
            &format!("mono_disp{i}"),
            out.mono_disp[i].clone(),
            &r(&format!("mono_disp{i}")),
            1e-4,
        );
        assert_abs(
            &format!("disp{i}"),
            student.disp[i].clone(),
            &r(&format!("disp{i}")),
            1e-4,
        );
    }
    let lowest = equal_fraction(
        "lowest_cost",
        student.lowest_cost.clone(),
        &r("lowest_cost"),
    );
    let cmask = equal_fraction(
        "consistency_mask",
        student.consistency_mask.clone(),
        &r("consistency_mask"),
    );
    eprintln!("lowest_cost equal on {lowest}, consistency mask on {cmask}");
    assert!(lowest >= 0.995 && cmask >= 0.995);
    check_losses(&out, &m["losses"], 1.0 - cmask);
    let (_, targets) = values(out.bin_targets.clone().expect("the teacher trains"));
    let t = update_trackers(TRACKERS, [targets[0] as f64, targets[1] as f64]);
    eprintln!("trackers {t:?}");
    assert!((t.min - m["min_depth_tracker_after"].as_f64().unwrap()).abs() < 1e-5);
    assert!((t.max - m["max_depth_tracker_after"].as_f64().unwrap()).abs() < 1e-3);
    check_grads(&norms, m);
    for name in ["running_mean", "running_var"] {
        let got = tensor_at(&models.mono.encoder, &format!("encoder.bn1.{name}"));
        let want = m[format!("mono_encoder.encoder.bn1.{name}[:4]")]
            .as_array()
            .unwrap();
        for (g, w) in got.iter().zip(want) {
            let w = w.as_f64().unwrap() as f32;
            assert!(
                (g - w).abs() < 1e-4 * w.abs().max(1.0),
                "{name}: {g} vs {w}"
            );
        }
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn augmented_training_step_matches() {
    let aug = [
        MatchingAugmentation::StaticCamera,
        MatchingAugmentation::ZeroCostVolume,
    ];
    let Run {
        out,
        norms,
        manifest,
        shared,
        ..
    } = run(&aug);
    let m = &manifest["train_augmented"];
    let r = |n: &str| reference(&shared, &format!("train/{n}.npy"));
    let student = out.student.as_ref().expect("the student trains");
    assert_abs(
        "augmented_disp0",
        student.disp[0].clone(),
        &r("augmented_disp0"),
        1e-4,
    );
    let lowest = equal_fraction(
        "lowest_cost",
        student.lowest_cost.clone(),
        &r("augmented_lowest_cost"),
    );
    let cmask = equal_fraction(
        "consistency_mask",
        student.consistency_mask.clone(),
        &r("augmented_consistency_mask"),
    );
    eprintln!("augmented: lowest_cost equal on {lowest}, consistency mask on {cmask}");
    assert!(lowest >= 0.995 && cmask >= 0.995);
    check_losses(&out, &m["losses"], 1.0 - cmask);
    check_grads(&norms, m);
}

/// The measurement behind the gradient tolerances: the same step on the same two samples in the
/// other batch order (the same gradient mathematically: it gives the same bits, the step is
/// deterministic) and with other automasking tie-break noise (our generator draws it
/// differently from the published code's torch.randn: it moves the teacher's small biases by up
/// to 4e-2). `cargo test --test integration -- --ignored summation_order`.
#[test]
#[ignore = "a measurement behind the tolerances, not a check"]
fn bias_gradients_depend_on_summation_order() {
    let shared = shared();
    let device = test_device().autodiff();
    let config = StepConfig::default();
    let swap4 = |t: Tensor<4>| Tensor::cat(vec![t.clone().narrow(0, 1, 1), t.narrow(0, 0, 1)], 0);
    let swap3 = |t: Tensor<3>| Tensor::cat(vec![t.clone().narrow(0, 1, 1), t.narrow(0, 0, 1)], 0);
    let mut norms = vec![];
    for (reversed, seeds) in [(false, [7, 8]), (true, [8, 7]), (false, [1, 2])] {
        let models = models(&shared, &device);
        let mut b = batch(&shared, &device);
        if reversed {
            for f in b.frames.values_mut() {
                f.color = f.color.iter().cloned().map(swap4).collect();
                f.color_aug = swap4(f.color_aug.clone());
            }
            b.k = b.k.into_iter().map(swap3).collect();
            b.inv_k = b.inv_k.into_iter().map(swap3).collect();
        }
        let ctx = StepContext {
            config: &config,
            trackers: TRACKERS,
            train_teacher_and_pose: true,
            augmentation: &[MatchingAugmentation::None; 2],
            noise_seeds: &seeds,
        };
        let out = models.step(&b, &ctx);
        norms.push(grad_norms(&models, &models.backward(&out, 1.0)));
    }
    for k in [
        "depth.decoder.12.conv.bias",
        "depth.decoder.12.conv.weight",
        "depth.decoder.10.conv.bias",
        "depth.decoder.13.conv.bias",
        "mono_depth.decoder.10.conv.bias",
    ] {
        let rel = |i: usize| (norms[0][k] - norms[i][k]).abs() / norms[0][k];
        eprintln!(
            "{k}: {:.6e}; in the other order {:.6e} (rel {:.1e}); other noise {:.6e} (rel {:.1e})",
            norms[0][k],
            norms[1][k],
            rel(1),
            norms[2][k],
            rel(2)
        );
    }
}
