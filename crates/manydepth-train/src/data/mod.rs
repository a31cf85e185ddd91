//! Data sets: split files, the folder layouts of KITTI raw, KITTI odometry and Cityscapes,
//! frame folders, decoding, pyramids, augmentation, training batches, and where a run's frames
//! come from.

pub mod augment;
pub mod batch;
pub mod cityscapes;
pub mod dataset;
pub mod kitti;
pub mod source;
mod truth;

use image::RgbImage;
pub use manydepth::image::load_rgb;
use manydepth::image::resize_lanczos;

/// The 4-scale pyramid of a frame at the network's `width` x `height`: each scale resized from
/// the one above with Lanczos, as the published loaders do.
pub fn pyramid(img: &RgbImage, width: u32, height: u32) -> Vec<RgbImage> {
    let mut levels = vec![resize_lanczos(img, width, height)];
    for s in 1..4 {
        let prev = &levels[s - 1];
        levels.push(resize_lanczos(
            prev,
            (width >> s).max(1),
            (height >> s).max(1),
        ));
    }
    levels
}
