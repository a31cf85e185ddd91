//! ManyDepth (Watson et al., CVPR 2021): self-supervised multi-frame monocular depth, in Rust.
//!
//! The networks live in [`model`], the cost volume kernel in [`ops`], camera maths in
//! [`geometry`], model folders in [`checkpoint`] and single-pair prediction in [`infer`].

pub mod bench;
pub mod checkpoint;
pub mod data;
pub mod eval;
pub mod experiment;
pub mod geometry;
pub mod image_io;
pub mod infer;
pub mod loss;
pub mod model;
pub mod ops;
pub mod pointcloud;
pub mod stream;
pub mod synth;
pub mod train;
pub mod util;
pub mod video;

/// The device for the backend this binary was built for: flex (CPU) unless a GPU feature and
/// `MANYDEPTH_DEVICE` say otherwise.
pub fn default_device() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}
