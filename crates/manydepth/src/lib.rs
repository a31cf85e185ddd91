//! ManyDepth (Watson et al., CVPR 2021): self-supervised multi-frame monocular depth, on burn.
//!
//! The model predicts dense depth for a video frame from the frame itself and, when there is
//! one, the frame before it: their features are matched in an adaptive cost volume of depth
//! planes. It loads the authors' checkpoints (`encoder.pth`, `depth.pth`, `pose_encoder.pth`,
//! `pose.pth`) and gives their depth.
//!
//! ```no_run
//! use manydepth::{DeviceSpec, Intrinsics, ManyDepth};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let device = DeviceSpec::Cpu.open()?;
//! let model = ManyDepth::load("KITTI_MR_640_192", &device)?;
//! let k = Intrinsics::from_json_file("intrinsics.json".as_ref())?;
//! # let (previous, current) = (image::RgbImage::new(640, 192), image::RgbImage::new(640, 192));
//! let prediction = model.predict(&current, Some(&previous), &k)?;
//! println!("depth map {:?}", prediction.depth.dims());
//! # Ok(())
//! # }
//! ```
//!
//! For a video, [`DepthStream`] keeps what the next frame needs, so that each frame costs one
//! feature extraction, one pose pass and one cost volume.
//!
//! The networks live in [`model`] (their kernels, the cost volume's among them, are the crate's
//! own), camera maths in [`geometry`], model folders in [`checkpoint`], the authors' models by
//! name in [`weights`]. Backends are cargo features (`flex`, the default CPU
//! backend; `cuda`, `wgpu`, `vulkan`) and [`DeviceSpec`] picks one at run time.
#![warn(missing_docs)]

pub mod checkpoint;
mod device;
mod error;
pub mod geometry;
pub mod image;
pub mod model;
#[cfg(feature = "onnx")]
pub mod onnx;
mod ops;
pub mod paths;
mod predict;
mod stream;
pub mod weights;

pub use burn::tensor::{Device, Tensor};
pub use checkpoint::{LoadOptions, Need};
pub use device::DeviceSpec;
pub use error::{CheckpointProblem, DeviceError, Error, IntrinsicsProblem, ParseError, Result};
pub use geometry::{DepthRange, Intrinsics};
pub use model::{ManyDepth, ModelConfig, ModelParts};
pub use predict::{
    check_frame_size, check_pair_sizes, inference_memory, to_vec, Mode, PastFrame, PoseTrace,
    Prediction,
};
pub use stream::{DepthStream, StreamOptions};

/// The kernels training needs beside the networks' (the Adam update, the photometric loss's
/// SSIM and bilinear warping): for the training crate, behind the `train` feature.
#[cfg(feature = "train")]
pub mod train_ops {
    pub use crate::ops::adam::{adam_step, has_adam_step, AdamStep};
    pub use crate::ops::{dssim::dssim, grid_sample::grid_sample_border};
}
