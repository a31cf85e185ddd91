//! Image input and output: decoding, Pillow-compatible resizing, colour maps.

use std::path::Path;

use anyhow::{bail, Context, Result};
use burn::tensor::{Device, Tensor, TensorData};
use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;

/// Decodes an image file as 8-bit RGB, naming the file on failure.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    if !path.is_file() {
        bail!("{}: image not found", path.display());
    }
    let img = image::ImageReader::open(path)
        .with_context(|| format!("{}: cannot open", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("{}: cannot read", path.display()))?
        .decode()
        .with_context(|| format!("{}: not a readable image", path.display()))?;
    Ok(img.to_rgb8())
}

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

/// An RGB image as a (1,3,H,W) tensor in [0, 1].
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

/// The q-th percentile (0..100) with linear interpolation, as numpy computes it.
pub fn percentile(values: &[f32], q: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    let pos = q / 100.0 * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    let t = (pos - lo as f64) as f32;
    v[lo] + (v[hi] - v[lo]) * t
}

/// Colour-maps a (H, W) field row-major with `gradient`, `vmin..vmax` to its ends (clamped).
pub fn colorize(
    values: &[f32],
    width: u32,
    height: u32,
    vmin: f32,
    vmax: f32,
    gradient: colorous::Gradient,
) -> RgbImage {
    let span = if vmax > vmin { vmax - vmin } else { 1.0 };
    RgbImage::from_fn(width, height, |x, y| {
        let v = values[(y * width + x) as usize];
        let t = ((v - vmin) / span).clamp(0.0, 1.0);
        // 256 discrete levels, like matplotlib's colormaps.
        let level = ((t * 256.0) as usize).min(255);
        let c = gradient.eval_rational(level, 256);
        image::Rgb([c.r, c.g, c.b])
    })
}

/// Colour-maps a disparity map with magma, from its minimum to its 95th percentile, as the
/// published demo shows it.
pub fn colorize_disparity(values: &[f32], width: u32, height: u32) -> RgbImage {
    let vmin = values.iter().copied().fold(f32::INFINITY, f32::min);
    let vmax = percentile(values, 95.0);
    colorize(values, width, height, vmin, vmax, colorous::MAGMA)
}

/// Saves an image (colour, 8- or 16-bit grey) atomically; the format follows the extension.
pub fn save_image<P>(img: &image::ImageBuffer<P, Vec<P::Subpixel>>, path: &Path) -> Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let format = image::ImageFormat::from_path(path)
        .with_context(|| format!("{}: unknown image format", path.display()))?;
    crate::util::atomic_write_with(path, |tmp| {
        img.save_with_format(tmp, format).map_err(Into::into)
    })
}
