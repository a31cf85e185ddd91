//! Cityscapes: the raw test layout the published evaluation reads (`leftImg8bit`,
//! `leftImg8bit_sequence`, `camera`, `disparity`), with the ego car (bottom quarter) cropped.

use manydepth::ParseError;
use std::path::{Path, PathBuf};

use image::RgbImage;
use manydepth::Intrinsics;

use crate::error::{Error, IoContext, Result};

/// Width of a raw Cityscapes frame.
pub const RAW_WIDTH: usize = 2048;
/// Height of a raw Cityscapes frame.
pub const RAW_HEIGHT: usize = 1024;

/// A Cityscapes root and split (`test` for the benchmark).
#[derive(Debug, Clone)]
pub struct Cityscapes {
    /// The folder holding `leftImg8bit/`, `camera/`, ...
    pub root: PathBuf,
    /// The split's folder name.
    pub split: String,
}

/// `city frame_name` (e.g. `leverkusen leverkusen_000039_000019`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CityscapesLine {
    /// The city folder.
    pub city: String,
    /// The frame's name, ending in its number.
    pub frame: String,
}

/// Reads a Cityscapes split file; an empty or malformed one is an error naming it.
pub fn read_split(path: &Path) -> Result<Vec<CityscapesLine>> {
    let text = std::fs::read_to_string(path).at(path)?;
    parse_split(&text).map_err(|e| Error::file(path, e))
}

/// Parses `city frame_name` lines, numbering errors from line 1.
pub fn parse_split(text: &str) -> Result<Vec<CityscapesLine>, ParseError> {
    let lines: Vec<CityscapesLine> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(
            |(i, l)| match l.split_whitespace().collect::<Vec<_>>().as_slice() {
                [city, frame] => Ok(CityscapesLine {
                    city: city.to_string(),
                    frame: frame.to_string(),
                }),
                _ => Err(format!(
                    "line {}: expected 'city frame_name', got {l:?}",
                    i + 1
                )),
            },
        )
        .collect::<Result<_, _>>()?;
    if lines.is_empty() {
        return Err("the split file has no lines".into());
    }
    Ok(lines)
}

impl CityscapesLine {
    /// The city and sequence number of the frame (`ulm_000019` of `ulm_000019_000005`).
    pub fn sequence(&self) -> &str {
        self.frame.rsplit_once('_').map_or(&self.frame, |(s, _)| s)
    }

    /// The frame `offset` frames away in its sequence (the published evaluation uses -2).
    pub fn offset(&self, offset: i64) -> Result<String, ParseError> {
        let no_number = || format!("frame name {:?} has no frame number", self.frame);
        let (prefix, num) = self.frame.rsplit_once('_').ok_or_else(no_number)?;
        let n: i64 = num.parse().map_err(|_| no_number())?;
        Ok(format!("{prefix}_{:06}", n + offset))
    }
}

impl Cityscapes {
    /// The colour frame of a line.
    pub fn image(&self, line: &CityscapesLine) -> PathBuf {
        self.root
            .join("leftImg8bit")
            .join(&self.split)
            .join(&line.city)
            .join(format!("{}_leftImg8bit.png", line.frame))
    }

    /// A frame of a line's sequence by name.
    pub fn sequence_image(&self, city: &str, frame: &str) -> PathBuf {
        self.root
            .join("leftImg8bit_sequence")
            .join(&self.split)
            .join(city)
            .join(format!("{frame}_leftImg8bit.png"))
    }

    /// The camera file of a line.
    pub fn camera(&self, line: &CityscapesLine) -> PathBuf {
        self.root
            .join("camera")
            .join(&self.split)
            .join(&line.city)
            .join(format!("{}_camera.json", line.frame))
    }

    /// The disparity map of a line.
    pub fn disparity(&self, line: &CityscapesLine) -> PathBuf {
        self.root
            .join("disparity")
            .join(&self.split)
            .join(&line.city)
            .join(format!("{}_disparity.png", line.frame))
    }

    /// The camera of a frame: normalised intrinsics of the cropped image, fx and the baseline.
    pub fn read_camera(&self, line: &CityscapesLine) -> Result<(Intrinsics, f64, f64)> {
        let path = self.camera(line);
        let text = std::fs::read_to_string(&path).at(&path)?;
        parse_camera(&text).map_err(|e| Error::file(&path, e))
    }
}

/// Parses a Cityscapes camera JSON (`intrinsic.fx/fy/u0/v0`, `extrinsic.baseline`): the
/// normalised intrinsics of the frame without its bottom quarter, fx and the baseline.
pub fn parse_camera(text: &str) -> Result<(Intrinsics, f64, f64), ParseError> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("bad JSON: {e}"))?;
    let get = |a: &str, b: &str| {
        v[a][b]
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("no number {a}.{b}"))
    };
    let (fx, fy, u0, v0) = (
        get("intrinsic", "fx")?,
        get("intrinsic", "fy")?,
        get("intrinsic", "u0")?,
        get("intrinsic", "v0")?,
    );
    let baseline = get("extrinsic", "baseline")?;
    if !(fx > 0.0 && baseline > 0.0) {
        return Err(format!("fx {fx} and baseline {baseline} must be positive").into());
    }
    let h = RAW_HEIGHT as f64 * 0.75;
    let k = Intrinsics::new([
        [fx / RAW_WIDTH as f64, 0.0, u0 / RAW_WIDTH as f64],
        [0.0, fy / h, v0 / h],
        [0.0, 0.0, 1.0],
    ])
    .map_err(|e| e.to_string())?;
    Ok((k, fx, baseline))
}

/// The top three quarters of a frame: the published code removes the ego car this way.
pub fn crop_ego_car(img: &RgbImage) -> RgbImage {
    let h = img.height() * 3 / 4;
    image::imageops::crop_imm(img, 0, 0, img.width(), h).to_image()
}

/// Depth (metres, 0 = none) from a Cityscapes disparity PNG: d = (p - 1) / 256 for p > 0,
/// depth = baseline · fx / d.
pub fn depth_from_disparity(
    path: &Path,
    fx: f64,
    baseline: f64,
) -> Result<(usize, usize, Vec<f32>)> {
    let img =
        image::open(path).map_err(|e| Error::file(path, format!("cannot read disparity: {e}")))?;
    let image::DynamicImage::ImageLuma16(img) = img else {
        return Err(Error::file(path, "not a 16-bit disparity PNG"));
    };
    let (w, h) = img.dimensions();
    let depth = img
        .pixels()
        .map(|p| {
            let d = (p[0] as f64 - 1.0) / 256.0;
            if p[0] > 0 && d > 0.0 {
                (baseline * fx / d) as f32
            } else {
                0.0
            }
        })
        .collect();
    Ok((h as usize, w as usize, depth))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn previous_frames_by_name() {
        let line = CityscapesLine {
            city: "ulm".into(),
            frame: "ulm_000019_000005".into(),
        };
        assert_eq!(line.offset(-2).unwrap(), "ulm_000019_000003");
    }
}
