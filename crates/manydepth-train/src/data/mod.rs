//! Data sets: split files, the folder layouts of KITTI raw, KITTI odometry and Cityscapes,
//! frame folders, decoding, pyramids, augmentation, and training batches.

pub mod augment;
pub mod batch;
pub mod cityscapes;
pub mod dataset;
pub mod frames;
pub mod kitti;

use std::path::Path;

use burn::tensor::{Device, Tensor};
use image::RgbImage;
use manydepth::image::{resize_lanczos, to_tensor};

use crate::error::{Error, Result};

/// Decodes an image file as 8-bit RGB. The whole file must decode: a truncated or corrupt image
/// is an error naming the file, never a partly grey frame.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    if !path.is_file() {
        return Err(Error::file(path, "image not found"));
    }
    let bytes = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
    decode_rgb(&bytes).map_err(|e| Error::file(path, e))
}

/// Decodes an image held in memory (any format the `image` crate reads here: PNG, JPEG).
pub fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, String> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read: {e}"))?;
    let format = reader
        .format()
        .ok_or("not an image (unrecognised format)")?;
    if format == image::ImageFormat::Jpeg {
        check_jpeg_complete(bytes)?;
    }
    let img = reader
        .decode()
        .map_err(|e| format!("not a readable image: {e}"))?;
    if img.width() == 0 || img.height() == 0 {
        return Err("the image is empty (0 pixels)".into());
    }
    Ok(img.to_rgb8())
}

/// JPEG decoders fill a cut-off scan with grey and report success, so a truncated file is
/// recognised by its missing end-of-image marker after the last start-of-scan (both markers
/// cannot occur inside entropy-coded data, where 0xFF is always escaped).
fn check_jpeg_complete(bytes: &[u8]) -> Result<(), String> {
    let last_scan = bytes.windows(2).rposition(|w| w == [0xff, 0xda]);
    let ends = last_scan.is_some_and(|p| bytes[p..].windows(2).any(|w| w == [0xff, 0xd9]));
    if ends {
        Ok(())
    } else {
        Err("truncated JPEG (no end-of-image marker after its last scan)".into())
    }
}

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

/// A pyramid as tensors.
///
/// # Shapes
/// - output `[s]`: `[1, 3, height / 2^s, width / 2^s]`
pub fn pyramid_tensors(levels: &[RgbImage], device: &Device) -> Vec<Tensor<4>> {
    levels.iter().map(|l| to_tensor(l, device)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg() -> Vec<u8> {
        let img = RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 3, y as u8 * 5, 90]));
        let mut bytes = vec![];
        image::DynamicImage::ImageRgb8(img)
            .write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Jpeg,
            )
            .unwrap();
        bytes
    }

    #[test]
    fn whole_jpegs_decode_and_truncated_ones_are_refused() {
        let bytes = jpeg();
        assert_eq!(decode_rgb(&bytes).unwrap().dimensions(), (64, 48));
        let err = decode_rgb(&bytes[..bytes.len() / 2]).unwrap_err();
        assert!(err.contains("truncated"), "{err}");
        assert!(decode_rgb(b"not an image").is_err());
        assert!(decode_rgb(&[]).is_err());
    }
}
