//! Pictures: colour maps of disparity and error, saved atomically, and tensors read back for
//! them.

use std::path::Path;

use burn::tensor::Tensor;
use image::RgbImage;

use crate::error::{Error, Result};
use crate::io::atomic_write_with;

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

/// Colour-maps a (H, W) field row-major with `gradient`, `vmin..vmax` to its ends (clamped;
/// NaN maps to the low end).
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
    let fail = |problem: String| Error::Image {
        path: path.to_path_buf(),
        problem,
    };
    let format = image::ImageFormat::from_path(path)
        .map_err(|_| fail("unknown image format (use .png)".into()))?;
    atomic_write_with(path, |tmp| {
        img.save_with_format(tmp, format)
            .map_err(|e| fail(format!("cannot write: {e}")))
    })
}

/// A tensor's values as a flat f32 vector (read back from its device).
pub fn to_vec<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("converted to f32")
}
