//! Feeds frames through a `DepthStream` one at a time and prints each frame's depth, using only
//! the crate's public API.
//!
//! cargo run --release -p manydepth --example stream -- [MODEL_DIR] [FRAME ...]
//! (defaults: the reference weights and the three KITTI odometry sample frames in ../shared)

use std::path::PathBuf;
use std::time::Instant;

use manydepth::{DepthStream, DeviceSpec, Intrinsics, ManyDepth, StreamOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let shared = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared");
    let mut args = std::env::args().skip(1);
    let model_dir = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(|| shared.join("reference/weights"));
    let mut frames: Vec<PathBuf> = args.map(PathBuf::from).collect();
    if frames.is_empty() {
        frames = (12..=14)
            .map(|i| {
                shared.join(format!(
                    "data/samples/kitti_odometry_06/kitti06-{i}-color.png"
                ))
            })
            .collect();
    }

    let device = DeviceSpec::Cpu.open()?;
    let model = ManyDepth::load(&model_dir, &device)?;
    let mut stream = DepthStream::new(&model, &Intrinsics::KITTI, StreamOptions::default())?;
    for path in &frames {
        let image = image::open(path)?.to_rgb8();
        let start = Instant::now();
        let prediction = stream.push_image(&image, None)?;
        let depth: f32 = prediction.depth.clone().mean().into_scalar();
        println!(
            "{}: {} mode, mean depth {depth:.3} (network units), {:.0} ms",
            path.display(),
            prediction.mode,
            start.elapsed().as_secs_f64() * 1e3
        );
    }
    Ok(())
}
