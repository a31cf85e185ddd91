//! The exported ONNX graphs run in tract (pure Rust) on the published demo inputs and give what
//! the model gives: disparity within 1e-4 of its maximum in every network, the pose within 1e-5.

use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::onnx::{OnnxExport, OnnxNetwork};
use manydepth::{Intrinsics, Mode};
use manydepth_testkit::*;
use strum::IntoEnumIterator;
use tract_onnx::prelude::{Framework, InferenceModelExt, IntoRunnable, TValue};

/// Runs a serialised graph on `(shape, values)` inputs; its outputs in graph order.
fn run_graph(bytes: &[u8], inputs: &[(Vec<usize>, Vec<f32>)]) -> Vec<Vec<f32>> {
    let plan = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let inputs = inputs
        .iter()
        .map(|(shape, values)| {
            TValue::from(tract_onnx::prelude::Tensor::from_shape(shape, values).unwrap())
        })
        .collect();
    plan.run(inputs)
        .unwrap()
        .iter()
        .map(|t| {
            t.to_plain_array_view::<f32>()
                .unwrap()
                .iter()
                .copied()
                .collect()
        })
        .collect()
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0.0, |m, (x, y)| m.max((x - y).abs()))
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn exported_graphs_give_the_models_depth_and_pose() {
    let shared = shared();
    let device = test_device();
    let options = LoadOptions {
        teacher: Need::Required,
        binning: None,
        ..LoadOptions::default()
    };
    let model = load_model(&reference(&shared, "weights"), options, &device).unwrap();
    let demo = demo_pair(&shared);
    let intrinsics = Intrinsics::from_json_file(&demo.intrinsics).unwrap();
    let target_file = reference(&shared, "infer/target.npy");
    let source_file = reference(&shared, "infer/source.npy");
    let (target, source) = (npy(&target_file), npy(&source_file));
    let mut k = vec![0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            k[r * 4 + c] = match (r < 3, c < 3) {
                (true, true) => intrinsics.k[r][c] as f32,
                _ => (r == c) as u8 as f32,
            };
        }
    }
    let kq = model.matching_intrinsics(&intrinsics, 1).unwrap();
    let ours = |mode: Mode| {
        let source = (mode != Mode::Mono).then(|| tensor(&source_file, &device));
        model
            .predict_tensors(tensor(&target_file, &device), source, &kq, mode)
            .unwrap()
    };
    for network in OnnxNetwork::iter() {
        let export = OnnxExport {
            network,
            ..OnnxExport::default()
        };
        let bytes = model.to_onnx(&export).unwrap();
        let (disp, pose) = match network {
            OnnxNetwork::Multi => {
                // Outputs: pose, lowest_cost, disparity, depth.
                let out = run_graph(
                    &bytes,
                    &[target.clone(), source.clone(), (vec![1, 4, 4], k.clone())],
                );
                (out[2].clone(), Some(out[0].clone()))
            }
            OnnxNetwork::Mono | OnnxNetwork::Teacher => {
                let out = run_graph(&bytes, std::slice::from_ref(&target));
                (out[0].clone(), None)
            }
        };
        let want = match network {
            OnnxNetwork::Multi => values(ours(Mode::Multi).disp[0].clone()).1,
            OnnxNetwork::Mono => values(ours(Mode::Mono).disp[0].clone()).1,
            OnnxNetwork::Teacher => {
                let t = model
                    .teacher()
                    .unwrap()
                    .forward(tensor(&target_file, &device));
                values(t[0].clone()).1
            }
        };
        let peak = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let diff = max_abs(&disp, &want);
        assert!(
            diff <= 1e-4 * peak,
            "{network}: disparity {diff} (max {peak})"
        );
        if let Some(pose) = pose {
            let want = values(ours(Mode::Multi).pose.unwrap().cam_t_cam).1;
            let diff = max_abs(&pose, &want);
            assert!(diff <= 1e-5, "{network}: pose {diff}");
        }
    }
}

#[test]
#[cfg_attr(
    without_shared_data,
    ignore = "needs the reference data: ../shared or MANYDEPTH_SHARED"
)]
fn bad_export_options_are_refused() {
    let shared = shared();
    let device = test_device();
    let options = LoadOptions {
        teacher: Need::Skip,
        binning: None,
        ..LoadOptions::default()
    };
    let model = load_model(&reference(&shared, "weights"), options, &device).unwrap();
    let err = model
        .to_onnx(&OnnxExport {
            opset: 13,
            ..OnnxExport::default()
        })
        .unwrap_err();
    assert!(err.to_string().contains("opset"), "{err}");
    let err = model
        .to_onnx(&OnnxExport {
            network: OnnxNetwork::Teacher,
            ..OnnxExport::default()
        })
        .unwrap_err();
    assert!(err.to_string().contains("teacher"), "{err}");
}
