//! Image preparation for the networks: Pillow-compatible Lanczos resizing, conversion to
//! tensors, and bilinear resizing of predicted maps.

use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;

/// Resizes with the Lanczos (a = 3) convolution of Pillow's `Image.LANCZOS`, pixel for pixel.
///
/// Pillow resamples horizontally first and rounds to 8 bits between the passes; for 8-bit images
/// fast_image_resize does the vertical pass first, which moves ~20% of pixels by up to 4 levels.
/// Two one-axis resizes restore Pillow's order.
pub fn resize_lanczos(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    let wide = resize_axis(img, width, img.height());
    resize_axis(&wide, width, height)
}

fn resize_axis(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    if img.width() == width && img.height() == height {
        return img.clone();
    }
    let src = Image::from_vec_u8(
        img.width(),
        img.height(),
        img.as_raw().clone(),
        PixelType::U8x3,
    )
    .expect("RGB buffer matches its size");
    let mut dst = Image::new(width, height, PixelType::U8x3);
    Resizer::new()
        .resize(
            &src,
            &mut dst,
            &ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Lanczos3)),
        )
        .expect("same pixel type");
    RgbImage::from_raw(width, height, dst.into_vec()).expect("resized buffer matches its size")
}

/// An RGB image as a tensor in [0, 1].
///
/// # Shapes
/// - output: `[1, 3, height, width]`
pub fn to_tensor(img: &RgbImage, device: &Device) -> Tensor<4> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * w * h];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * w * h + i] = px[c] as f32 / 255.0;
        }
    }
    Tensor::from_data(TensorData::new(data, [1, 3, h, w]), device)
}

/// Bilinear (half-pixel) resize of a map, as `F.interpolate(align_corners=False)`.
///
/// # Shapes
/// - input: `[batch, channels, h, w]`
/// - output: `[batch, channels, height, width]`
pub fn resize_bilinear(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size([height, width]),
    )
}
