//! Feeds a folder of frames through `DepthStream` one at a time and prints each frame's depth.
//!
//! cargo run --release --example stream -- [MODEL_DIR] [FRAMES_DIR]
//! (defaults: the reference weights and the KITTI odometry sample frames in ../shared)

use std::path::PathBuf;
use std::time::Instant;

use manydepth::checkpoint::{load_model, Teacher};
use manydepth::geometry::Intrinsics;
use manydepth::image_io::{load_rgb, resize_lanczos, to_tensor};
use manydepth::stream::{DepthStream, StreamOptions};
use manydepth::video::list_frames;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let model_dir = args
        .next()
        .map(PathBuf::from)
        .unwrap_or_else(|| "../shared/reference/weights".into());
    let frames_dir = args
        .next()
        .unwrap_or_else(|| "../shared/data/samples/kitti_odometry_06".into());

    let device = manydepth::default_device();
    let model = load_model(&model_dir, Teacher::Skip, None, &device)?;
    let (w, h) = (model.config.width as u32, model.config.height as u32);
    let mut stream = DepthStream::new(
        &model,
        &Intrinsics::KITTI,
        StreamOptions::default(),
        &device,
    )?;

    for path in list_frames(&frames_dir, &std::env::temp_dir().join("manydepth-example"))? {
        let frame = to_tensor(&resize_lanczos(&load_rgb(&path)?, w, h), &device);
        let start = Instant::now();
        let prediction = stream.push(frame, None);
        let depth: f32 = prediction.depth.clone().mean().into_scalar();
        let mode = if prediction.pose.is_some() {
            "multi"
        } else {
            "mono"
        };
        println!(
            "{}: {mode}, mean depth {depth:.3} (network units), {:.0} ms",
            path.display(),
            start.elapsed().as_secs_f64() * 1e3
        );
    }
    Ok(())
}
