//! A small model configuration and a synthetic batch for it, shared by the tests that compare
//! steps with each other rather than with the published outputs.

use burn::tensor::{Device, Tensor, TensorData};
use manydepth::geometry::DepthRange;
use manydepth::model::{DepthBinning, ResnetDepth};
use manydepth::{Intrinsics, ModelConfig};
use manydepth_train::data::batch::{camera_pyramid, Batch, BatchTruth, FrameImages, SCALES};

/// Samples in [`batch`].
pub const BATCH: usize = 4;
/// Image height and width.
pub const SIZE: usize = 64;

/// ResNet-18 networks at [`SIZE`]x[`SIZE`] with 8 depth planes.
pub fn config() -> ModelConfig {
    ModelConfig {
        resnet: ResnetDepth::R18,
        height: SIZE,
        width: SIZE,
        num_depth_bins: 8,
        binning: DepthBinning::Linear,
        bins: DepthRange {
            min: 1.0,
            max: 20.0,
        },
    }
}

/// Smooth random images (a deterministic hash of the position), frames -1, 0, +1.
pub fn batch(device: &Device) -> Batch {
    let image = |frame: i32, s: usize| {
        let (h, w) = (SIZE >> s, SIZE >> s);
        let data: Vec<f32> = (0..BATCH * 3 * h * w)
            .map(|i| {
                let (x, y) = ((i % w) as f32, ((i / w) % h) as f32);
                let b = (i / (3 * h * w)) as f32;
                let c = ((i / (h * w)) % 3) as f32;
                0.5 + 0.4 * ((x + frame as f32 * 1.5) * 0.3 + y * 0.17 + b + c).sin()
            })
            .collect();
        Tensor::<4>::from_data(TensorData::new(data, [BATCH, 3, h, w]), device)
    };
    let frames = [-1, 0, 1]
        .into_iter()
        .map(|f| {
            let color: Vec<Tensor<4>> = (0..SCALES).map(|s| image(f, s)).collect();
            let color_aug = color[0].clone();
            (f, FrameImages { color, color_aug })
        })
        .collect();
    let (k, inv_k) = camera_pyramid(&[Intrinsics::KITTI; BATCH], SIZE, SIZE, device).unwrap();
    Batch {
        frames,
        k,
        inv_k,
        truth: BatchTruth::default(),
    }
}
