//! Depth for one frame from it and the frame before it, using only the crate's public API.
//!
//! cargo run --release -p manydepth --example predict -- MODEL_DIR PREVIOUS CURRENT INTRINSICS
//! (defaults: the reference weights and the published demo pair in ../shared)

use std::path::PathBuf;

use manydepth::{DeviceSpec, Intrinsics, ManyDepth};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let shared = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared");
    let demo = shared.join("data/samples/test_sequence");
    let args: Vec<PathBuf> = std::env::args().skip(1).map(PathBuf::from).collect();
    let [model_dir, previous, current, intrinsics] = match args.as_slice() {
        [m, p, c, k] => [m.clone(), p.clone(), c.clone(), k.clone()],
        _ => [
            shared.join("reference/weights"),
            demo.join("test_sequence_source.jpg"),
            demo.join("test_sequence_target.jpg"),
            demo.join("test_sequence_intrinsics.json"),
        ],
    };

    let device = DeviceSpec::Cpu.open()?;
    let model = ManyDepth::load(&model_dir, &device)?;
    let k = Intrinsics::from_json_file(&intrinsics)?;
    let previous = image::open(&previous)?.to_rgb8();
    let current = image::open(&current)?.to_rgb8();
    let prediction = model.predict(&current, Some(&previous), &k)?;
    let depth = prediction.depth.clone();
    println!(
        "{} mode: depth map {:?}, from {:.2} to {:.2} (network units)",
        prediction.mode,
        depth.dims(),
        depth.clone().min().into_scalar::<f32>(),
        depth.max().into_scalar::<f32>()
    );
    Ok(())
}
