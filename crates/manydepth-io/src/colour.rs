//! Pictures: colour maps of disparity and error (matplotlib's maps, 256 levels), saved whole or
//! not at all.

use std::path::Path;

use image::RgbImage;

use crate::error::{Error, Result};
use crate::output::Transaction;

/// The colour maps offered.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColourMap {
    /// matplotlib's magma: the published demo's for disparity.
    Magma,
    /// Google's turbo (the error maps).
    Turbo,
}

impl ColourMap {
    fn gradient(self) -> colorous::Gradient {
        match self {
            ColourMap::Magma => colorous::MAGMA,
            ColourMap::Turbo => colorous::TURBO,
        }
    }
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

/// Colour-maps a (H, W) field row-major with `map`, `vmin..vmax` to its ends (clamped; NaN
/// maps to the low end).
pub fn colorize(
    values: &[f32],
    width: u32,
    height: u32,
    vmin: f32,
    vmax: f32,
    map: ColourMap,
) -> RgbImage {
    let gradient = map.gradient();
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
    colorize(values, width, height, vmin, vmax, ColourMap::Magma)
}

/// Saves an image (colour, 8- or 16-bit grey) whole or not at all; the format follows the
/// extension.
pub fn save_image<P>(img: &image::ImageBuffer<P, Vec<P::Subpixel>>, path: &Path) -> Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
{
    let mut transaction = Transaction::new();
    stage_image(&mut transaction, img, path)?;
    transaction.commit()
}

/// Writes an image as `path` in `transaction` (renamed into place when it commits); returns
/// the temporary name it has until then.
pub fn stage_image<P>(
    transaction: &mut Transaction,
    img: &image::ImageBuffer<P, Vec<P::Subpixel>>,
    path: &Path,
) -> Result<std::path::PathBuf>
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
    let tmp = transaction.stage(path)?;
    img.save_with_format(&tmp, format)
        .map_err(|e| fail(format!("cannot write: {e}")))?;
    Ok(tmp)
}
