//! Test helpers shared by the manydepth crates: finding `../shared` (the published code's
//! reference outputs and the sample data), reading reference arrays, comparing them.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use ndarray::ArrayD;

/// The reference data: `MANYDEPTH_SHARED`, else `../shared` beside the workspace root.
///
/// Tests that read it carry `#[cfg_attr(without_shared_data, ignore = "needs the reference
/// data ...")]`: the crate's build script sets that cfg where the data is missing, so that the
/// test runner reports them as ignored, with the reason. Called without the data (under `CI=true`,
/// or with `--include-ignored`), this panics naming the folder.
pub fn shared() -> PathBuf {
    let dir = shared_dir();
    assert!(
        dir.join("reference").is_dir(),
        "{} is missing: this test needs the reference data (set MANYDEPTH_SHARED, or make one \
         with scripts/make_reference.sh)",
        dir.display()
    );
    dir
}

/// The reference data where it is present, for the property tests that start from its files
/// where they can and from small stand-ins elsewhere (under `CI=true`, where it must be there,
/// its absence panics).
pub fn shared_if_present() -> Option<PathBuf> {
    let dir = shared_dir();
    if dir.join("reference").is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "{} is missing: CI must provide the reference data",
            dir.display()
        );
    }
    None
}

fn shared_dir() -> PathBuf {
    match std::env::var_os("MANYDEPTH_SHARED") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared"),
    }
}

/// The demo pair shipped with the repository (`assets/`).
pub fn assets() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets")
}

/// A file or folder of `shared/reference`.
pub fn reference(shared: &Path, name: &str) -> PathBuf {
    shared.join("reference").join(name)
}

/// The published demo pair (`assets/`), with the reference weights of `shared`.
pub struct DemoPair {
    /// The reference model folder.
    pub weights: PathBuf,
    /// The current frame.
    pub target: PathBuf,
    /// The previous frame.
    pub source: PathBuf,
    /// Its intrinsics JSON.
    pub intrinsics: PathBuf,
}

/// The demo pair's files, with the reference weights under `shared`.
pub fn demo_pair(shared: &Path) -> DemoPair {
    let seq = assets();
    DemoPair {
        weights: reference(shared, "weights"),
        target: seq.join("test_sequence_target.jpg"),
        source: seq.join("test_sequence_source.jpg"),
        intrinsics: seq.join("test_sequence_intrinsics.json"),
    }
}

/// The reference's two input frames (the published code's decoding and resizing of the demo
/// pair: `infer/target.npy`, `infer/source.npy`) as lossless PNGs in `dir`, under the demo
/// pair's names: a command given these computes from the same pixels as the published code,
/// whatever the JPEG decoders' rounding, so its outputs meet the parity tolerances for any
/// reference weights. Returns the pair with the reference weights.
pub fn reference_frames(shared: &Path, dir: &Path) -> DemoPair {
    let png = |name: &str| {
        let (shape, v) = npy(&reference(shared, &format!("infer/{name}.npy")));
        let [1, 3, h, w] = shape[..] else {
            panic!("infer/{name}.npy: shape {shape:?}, want [1, 3, h, w]");
        };
        // ToTensor of 8-bit pixels: each value is k / 255 exactly.
        let image = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let at = |c: usize| (v[(c * h + y as usize) * w + x as usize] * 255.0).round() as u8;
            image::Rgb([at(0), at(1), at(2)])
        });
        let path = dir.join(format!("test_sequence_{name}.png"));
        image.save(&path).unwrap();
        path
    };
    DemoPair {
        target: png("target"),
        source: png("source"),
        ..demo_pair(shared)
    }
}

/// A float32 or uint8 `.npy` file as (shape, f32 values).
pub fn npy(path: &Path) -> (Vec<usize>, Vec<f32>) {
    if let Ok(a) = ndarray_npy::read_npy::<_, ArrayD<f32>>(path) {
        return (a.shape().to_vec(), a.iter().copied().collect());
    }
    let a: ArrayD<u8> =
        ndarray_npy::read_npy(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    (a.shape().to_vec(), a.iter().map(|&v| v as f32).collect())
}

/// The largest absolute difference between two `.npy` files of one shape.
pub fn npy_max_abs_diff(got: &Path, want: &Path) -> f32 {
    let ((gs, g), (ws, w)) = (npy(got), npy(want));
    assert_eq!(
        gs,
        ws,
        "{} against {}: shape",
        got.display(),
        want.display()
    );
    max_abs_gap(&g, &w)
}

/// The largest absolute difference between two equally long lists of values.
pub fn max_abs_gap(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "as many values on both sides");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A `.npy` file as a tensor.
pub fn tensor<const D: usize>(path: &Path, device: &Device) -> Tensor<D> {
    let (shape, data) = npy(path);
    Tensor::from_data(TensorData::new(data, shape), device)
}

/// A tensor's shape and values.
pub fn values<const D: usize>(t: Tensor<D>) -> (Vec<usize>, Vec<f32>) {
    let shape = t.dims().to_vec();
    (
        shape,
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap(),
    )
}

/// The published networks' configuration (ResNet-18, 96 linear planes over the initial range)
/// at `width` x `height`.
pub fn model_config(width: usize, height: usize) -> manydepth::ModelConfig {
    manydepth::ModelConfig {
        resnet: manydepth::model::ResnetDepth::R18,
        height,
        width,
        num_depth_bins: 96,
        binning: manydepth::model::DepthBinning::Linear,
        bins: manydepth::DepthRange::INITIAL_BINS,
    }
}

/// The values of the tensor at `path` in `module` (`encoder.bn1.running_mean`, the dotted
/// names of [`manydepth::paths`]); panics if there is none.
pub fn tensor_at<M: burn::module::Module>(module: &M, path: &str) -> Vec<f32> {
    struct Find<'a>(&'a str, Option<Vec<f32>>);
    impl manydepth::paths::PathVisitor for Find<'_> {
        fn float<const D: usize>(&mut self, path: &str, param: &burn::module::Param<Tensor<D>>) {
            if path == self.0 {
                self.1 = Some(values(param.val()).1);
            }
        }
    }
    manydepth::paths::visit(module, Find(path, None))
        .1
        .unwrap_or_else(|| panic!("no tensor {path}"))
}

/// `module` with every value of the tensor at `path` multiplied by `factor`.
pub fn scale_tensor_at<M: burn::module::Module>(module: M, path: &str, factor: f32) -> M {
    struct Scale<'a>(&'a str, f32);
    impl manydepth::paths::PathMapper for Scale<'_> {
        fn float<const D: usize>(
            &mut self,
            path: &str,
            param: burn::module::Param<Tensor<D>>,
        ) -> burn::module::Param<Tensor<D>> {
            match path == self.0 {
                true => param.map(|t| t.mul_scalar(self.1)),
                false => param,
            }
        }
    }
    manydepth::paths::map(module, Scale(path, factor))
}

/// Our values, the reference's, after checking shapes agree.
fn against<const D: usize>(name: &str, got: Tensor<D>, want: &Path) -> (Vec<f32>, Vec<f32>) {
    let (gs, g) = values(got);
    let (ws, w) = npy(want);
    assert_eq!(gs, ws, "{name}: shape");
    (g, w)
}

/// Largest absolute difference, after checking shapes agree.
pub fn max_abs_diff<const D: usize>(name: &str, got: Tensor<D>, want: &Path) -> f32 {
    let (g, w) = against(name, got, want);
    max_abs_gap(&g, &w)
}

/// Fails unless every value is within `tol` of the reference.
pub fn assert_abs<const D: usize>(name: &str, got: Tensor<D>, want: &Path, tol: f32) {
    let d = max_abs_diff(name, got, want);
    eprintln!("{name}: max abs diff {d:e}");
    assert!(d <= tol, "{name}: max abs diff {d:e} > {tol:e}");
}

/// Max abs difference relative to the reference tensor's largest magnitude.
pub fn assert_rel_max<const D: usize>(name: &str, got: Tensor<D>, want: &Path, tol: f32) {
    let (g, w) = against(name, got, want);
    let scale = w.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    let diffs: Vec<f32> = g.iter().zip(&w).map(|(a, b)| (a - b).abs()).collect();
    let d = diffs.iter().copied().fold(0.0, f32::max);
    eprintln!("{name}: max abs diff {d:e} ({:e} of max)", d / scale);
    // Where it fails: how many entries, and the first, to tell a shifted border from noise
    // (a NaN counts as over).
    let over: Vec<usize> = (0..diffs.len())
        .filter(|&i| diffs[i].is_nan() || diffs[i] > tol * scale)
        .collect();
    assert!(
        over.is_empty(),
        "{name}: max abs diff {d:e} is {:e} of max {scale:e}; {} of {} entries over the \
         tolerance, the first at flat index {} (got {}, want {})",
        d / scale,
        over.len(),
        diffs.len(),
        over[0],
        g[over[0]],
        w[over[0]]
    );
}

/// Fraction of entries that are exactly equal.
pub fn equal_fraction<const D: usize>(name: &str, got: Tensor<D>, want: &Path) -> f64 {
    let (g, w) = against(name, got, want);
    g.iter().zip(&w).filter(|(a, b)| a == b).count() as f64 / g.len() as f64
}

/// The device tests run on: `MANYDEPTH_DEVICE` (e.g. `wgpu`), else the CPU.
pub fn test_device() -> Device {
    let name = std::env::var("MANYDEPTH_DEVICE").unwrap_or_else(|_| "cpu".into());
    let spec: manydepth::DeviceSpec = name
        .parse()
        .unwrap_or_else(|e| panic!("MANYDEPTH_DEVICE: {e}"));
    spec.open()
        .unwrap_or_else(|e| panic!("MANYDEPTH_DEVICE: {e}"))
}

/// Fails the test with the command's stderr unless it exited successfully.
#[track_caller]
pub fn assert_success(run: &std::process::Output) {
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
}

/// Fails unless the run failed cleanly (exit 1, not a panic's 101) saying `needle`.
#[track_caller]
pub fn assert_refused(run: &std::process::Output, needle: &str) {
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "not a clean failure: {err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        err.contains(needle),
        "the message should name {needle:?}: {err}"
    );
}

/// Every file under `dir` by its path relative to `dir`, with its bytes (FIFOs and devices by
/// their kind), in path order: to show that what was there is byte-identical afterwards, or
/// that two folders hold the same files.
pub fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut all = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            let (p, t) = (e.path(), e.file_type().unwrap());
            let name = p.strip_prefix(dir).unwrap().to_path_buf();
            if t.is_dir() {
                stack.push(p);
            } else if t.is_file() {
                all.push((name, std::fs::read(&p).unwrap()));
            } else {
                all.push((name, b"special".to_vec()));
            }
        }
    }
    all.sort();
    all
}

/// Random edits of a seed file, for property tests of parsers: each edit replaces, inserts or
/// removes one byte at a position, and the result may be cut short.
pub mod mutation {
    use proptest::prelude::*;

    /// One edit: position (taken modulo the length), byte, and kind (0 replace, 1 insert,
    /// 2 remove).
    pub type Edit = (usize, u8, u8);

    /// Up to `max_edits` edits and a cut (a fraction of the length kept, 1.0 = all).
    pub fn edits(max_edits: usize) -> impl Strategy<Value = (Vec<Edit>, f64)> {
        (
            prop::collection::vec((any::<usize>(), any::<u8>(), 0u8..3), 0..=max_edits),
            prop_oneof![3 => Just(1.0), 1 => 0.0..1.0f64],
        )
    }

    /// `seed` with the edits applied.
    pub fn apply(seed: &[u8], (edits, keep): &(Vec<Edit>, f64)) -> Vec<u8> {
        let mut bytes = seed.to_vec();
        for &(at, byte, kind) in edits {
            let at = if bytes.is_empty() {
                0
            } else {
                at % bytes.len()
            };
            match kind {
                0 if !bytes.is_empty() => bytes[at] = byte,
                1 => bytes.insert(at, byte),
                _ if !bytes.is_empty() => {
                    bytes.remove(at);
                }
                _ => {}
            }
        }
        bytes.truncate((bytes.len() as f64 * keep).round() as usize);
        bytes
    }

    /// How many cases each property test runs: `MANYDEPTH_FUZZ_CASES`, else `default`.
    pub fn cases(default: u32) -> u32 {
        std::env::var("MANYDEPTH_FUZZ_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    }
}

/// Property tests of a program's command line: every option that takes a value, and values
/// no real use gives.
pub mod cli {
    use proptest::prelude::*;

    /// Every option of every command (and sub-command) of `cli` that takes a value, with the
    /// command's required options, so that the parser reaches the option under test: the
    /// arguments before it, and the option.
    pub fn value_options(mut cli: clap::Command) -> Vec<(Vec<String>, String)> {
        cli.build();
        let mut out = vec![];
        for sub in cli.get_subcommands() {
            let mut commands = vec![(vec![sub.get_name().to_string()], sub.clone())];
            commands.extend(sub.get_subcommands().map(|s| {
                (
                    vec![sub.get_name().to_string(), s.get_name().to_string()],
                    s.clone(),
                )
            }));
            for (path, cmd) in commands {
                let required: Vec<String> = cmd
                    .get_arguments()
                    .filter(|a| a.is_required_set())
                    .filter_map(|a| a.get_long().map(|l| format!("--{l}=x")))
                    .collect();
                for arg in cmd.get_arguments() {
                    let Some(long) = arg.get_long() else { continue };
                    if arg.get_action().takes_values() && !arg.is_required_set() {
                        let mut args = path.clone();
                        args.extend(required.iter().cloned());
                        out.push((args, format!("--{long}")));
                    }
                }
            }
        }
        out
    }

    /// Extremes of every numeric type, NaN, infinities, nothing, and short random strings.
    pub fn value() -> impl Strategy<Value = String> {
        prop_oneof![
            Just("18446744073709551615".to_string()),
            Just("-9223372036854775808".to_string()),
            Just("-1".to_string()),
            Just("0".to_string()),
            Just("nan".to_string()),
            Just("inf".to_string()),
            Just("-inf".to_string()),
            Just("1e308".to_string()),
            Just("".to_string()),
            any::<i64>().prop_map(|v| v.to_string()),
            any::<f64>().prop_map(|v| v.to_string()),
            "[a-z0-9,x.:-]{0,12}",
        ]
    }
}
