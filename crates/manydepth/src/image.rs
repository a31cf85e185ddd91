//! Images in and out of the networks: strict decoding of image files, Pillow-compatible
//! Lanczos resizing, conversion to tensors, and bilinear resizing of predicted maps.

use crate::error::ParseError;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
use fast_image_resize::images::Image;
use fast_image_resize::{FilterType, PixelType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;
use std::path::Path;

/// Decodes an image file as 8-bit RGB. The whole file must decode: a truncated or corrupt image
/// is an error naming the file, never a partly grey frame.
pub fn load_rgb(path: &Path) -> crate::Result<RgbImage> {
    let fail = |problem: String| crate::Error::Image {
        path: path.to_path_buf(),
        problem,
    };
    if path.is_dir() {
        return Err(fail("is a folder, not an image".into()));
    }
    if !path.is_file() {
        return Err(fail("image not found".into()));
    }
    let bytes = std::fs::read(path).map_err(|e| fail(format!("cannot read: {e}")))?;
    decode_rgb(&bytes).map_err(|e| fail(e.0))
}

/// Decodes an image held in memory: PNG, JPEG (strictly: a stream error is an error), BMP,
/// TIFF, WebP or PNM.
pub(crate) fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, ParseError> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot read: {e}"))?;
    let format = reader
        .format()
        .ok_or("not an image (unrecognised format)")?;
    let img = if format == image::ImageFormat::Jpeg {
        check_jpeg_complete(bytes)?;
        decode_jpeg_strictly(bytes)?
    } else {
        reader
            .decode()
            .map_err(|e| format!("not a readable image: {e}"))?
            .to_rgb8()
    };
    if img.width() == 0 || img.height() == 0 {
        return Err("the image is empty (0 pixels)".into());
    }
    Ok(img)
}

/// A JPEG decoded in zune-jpeg's strict mode, which refuses corrupt entropy-coded data (as
/// Pillow does) where its default fills the rest with grey.
fn decode_jpeg_strictly(bytes: &[u8]) -> Result<RgbImage, ParseError> {
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder =
        zune_jpeg::JpegDecoder::new_with_options(std::io::Cursor::new(bytes), options);
    let pixels = decoder
        .decode()
        .map_err(|e| format!("corrupt JPEG: {e:?}"))?;
    let info = decoder.info().ok_or("corrupt JPEG: no frame header")?;
    let (w, h) = (info.width as u32, info.height as u32);
    // A grey JPEG may come out with one channel: spread it over three.
    let pixels = if pixels.len() == (w * h) as usize {
        pixels.iter().flat_map(|&v| [v, v, v]).collect()
    } else {
        pixels
    };
    RgbImage::from_raw(w, h, pixels)
        .ok_or_else(|| "corrupt JPEG: the pixels do not fill the frame".into())
}

/// JPEG decoders fill a cut-off scan with grey and report success, so a truncated file is
/// recognised by its missing end-of-image marker after the last start-of-scan (both markers
/// cannot occur inside entropy-coded data, where 0xFF is always escaped).
fn check_jpeg_complete(bytes: &[u8]) -> Result<(), ParseError> {
    let last_scan = bytes.windows(2).rposition(|w| w == [0xff, 0xda]);
    let ends = last_scan.is_some_and(|p| bytes[p..].windows(2).any(|w| w == [0xff, 0xd9]));
    if ends {
        Ok(())
    } else {
        Err("truncated JPEG (no end-of-image marker after its last scan)".into())
    }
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
/// On flex this is burn's interpolation. The CubeCL backends of burn 0.22.1 have no backward
/// pass for it, so there it is the same weights as two matrix products (rows, then columns),
/// which every backend differentiates.
///
/// # Shapes
/// - input: `[batch, channels, h, w]`
/// - output: `[batch, channels, height, width]`
pub fn resize_bilinear(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    #[cfg(feature = "flex")]
    if crate::device::is_flex(&x.device()) {
        return interpolate(
            x,
            InterpolateOptions::new(InterpolateMode::Bilinear)
                .with_align_corners(false)
                .with_output_size([height, width]),
        );
    }
    resize_by_matrices(x, height, width)
}

/// [`resize_bilinear`] as products with the interpolation weights.
fn resize_by_matrices(x: Tensor<4>, height: usize, width: usize) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let device = x.device();
    let (along_w, along_h) = (
        interpolation_matrix(w, width, &device),
        interpolation_matrix(h, height, &device),
    );
    // Rows first (B*C*h, W), then the columns as a batched product from the left (B*C, H, W):
    // no transposed views, whose reshape burn 0.22.1's CubeCL elementwise kernels read wrongly
    // (found by the training-step parity on wgpu).
    let rows = x.reshape([b * c * h, w]).matmul(along_w);
    let along_h = along_h.transpose().unsqueeze::<3>().repeat_dim(0, b * c);
    along_h
        .matmul(rows.reshape([b * c, h, width]))
        .reshape([b, c, height, width])
}

/// The (input, output) weights of half-pixel linear interpolation along one axis.
fn interpolation_matrix(input: usize, output: usize, device: &Device) -> Tensor<2> {
    let mut weights = vec![0f32; input * output];
    let scale = input as f64 / output as f64;
    for o in 0..output {
        let src = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let frac = (src - i0 as f64) as f32;
        weights[i0 * output + o] += 1.0 - frac;
        weights[i1 * output + o] += frac;
    }
    Tensor::from_data(TensorData::new(weights, [input, output]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_resize_equals_interpolation() {
        let device = crate::DeviceSpec::Cpu.open().unwrap();
        let values: Vec<f32> = (0..2 * 3 * 5 * 7).map(|i| ((i * 37) % 11) as f32).collect();
        let x = Tensor::<4>::from_data(TensorData::new(values, [2, 3, 5, 7]), &device);
        for (height, width) in [(10, 14), (20, 28), (5, 7), (8, 3)] {
            let want = resize_bilinear(x.clone(), height, width);
            let got = resize_by_matrices(x.clone(), height, width);
            let diff: f32 = (want - got).abs().max().into_scalar();
            assert!(diff < 1e-5, "{height}x{width}: differs by {diff}");
        }
    }
}

#[cfg(test)]
mod decoding_tests {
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
        assert!(err.0.contains("truncated"), "{err}");
        assert!(decode_rgb(b"not an image").is_err());
        assert!(decode_rgb(&[]).is_err());
    }
}
