//! Cityscapes: the raw test layout the published evaluation reads (`leftImg8bit`,
//! `leftImg8bit_sequence`, `camera`, `disparity`), with the ego car (bottom quarter) cropped.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use image::RgbImage;

use crate::geometry::Intrinsics;

pub const RAW_WIDTH: usize = 2048;
pub const RAW_HEIGHT: usize = 1024;

/// A Cityscapes root and split (`test` for the benchmark).
#[derive(Debug, Clone)]
pub struct Cityscapes {
    pub root: PathBuf,
    pub split: String,
}

/// `city frame_name` (e.g. `leverkusen leverkusen_000039_000019`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CityscapesLine {
    pub city: String,
    pub frame: String,
}

pub fn read_split(path: &Path) -> Result<Vec<CityscapesLine>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read split file", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(
            |(i, l)| match l.split_whitespace().collect::<Vec<_>>().as_slice() {
                [city, frame] => Ok(CityscapesLine {
                    city: city.to_string(),
                    frame: frame.to_string(),
                }),
                _ => bail!(
                    "{}:{}: expected 'city frame_name', got {l:?}",
                    path.display(),
                    i + 1
                ),
            },
        )
        .collect()
}

impl CityscapesLine {
    /// The frame `offset` frames away in its sequence (the published evaluation uses -2).
    pub fn offset(&self, offset: i64) -> Result<String> {
        let parts: Vec<&str> = self.frame.rsplitn(2, '_').collect();
        let [num, prefix] = parts.as_slice() else {
            bail!("frame name {:?} has no frame number", self.frame)
        };
        let n: i64 = num
            .parse()
            .with_context(|| format!("frame name {:?} has no frame number", self.frame))?;
        Ok(format!("{prefix}_{:06}", n + offset))
    }
}

impl Cityscapes {
    pub fn image(&self, line: &CityscapesLine) -> PathBuf {
        self.root
            .join("leftImg8bit")
            .join(&self.split)
            .join(&line.city)
            .join(format!("{}_leftImg8bit.png", line.frame))
    }

    pub fn sequence_image(&self, city: &str, frame: &str) -> PathBuf {
        self.root
            .join("leftImg8bit_sequence")
            .join(&self.split)
            .join(city)
            .join(format!("{frame}_leftImg8bit.png"))
    }

    pub fn camera(&self, line: &CityscapesLine) -> PathBuf {
        self.root
            .join("camera")
            .join(&self.split)
            .join(&line.city)
            .join(format!("{}_camera.json", line.frame))
    }

    pub fn disparity(&self, line: &CityscapesLine) -> PathBuf {
        self.root
            .join("disparity")
            .join(&self.split)
            .join(&line.city)
            .join(format!("{}_disparity.png", line.frame))
    }

    /// The camera of a frame: normalised intrinsics of the cropped image, and the baseline.
    pub fn read_camera(&self, line: &CityscapesLine) -> Result<(Intrinsics, f64, f64)> {
        let path = self.camera(line);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: cannot read camera", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: bad JSON", path.display()))?;
        let get = |a: &str, b: &str| {
            v[a][b]
                .as_f64()
                .with_context(|| format!("{}: no {a}.{b}", path.display()))
        };
        let (fx, fy, u0, v0) = (
            get("intrinsic", "fx")?,
            get("intrinsic", "fy")?,
            get("intrinsic", "u0")?,
            get("intrinsic", "v0")?,
        );
        let baseline = get("extrinsic", "baseline")?;
        let h = RAW_HEIGHT as f64 * 0.75;
        let k = Intrinsics {
            k: [
                [fx / RAW_WIDTH as f64, 0.0, u0 / RAW_WIDTH as f64],
                [0.0, fy / h, v0 / h],
                [0.0, 0.0, 1.0],
            ],
        };
        Ok((k, fx, baseline))
    }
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
        image::open(path).with_context(|| format!("{}: cannot read disparity", path.display()))?;
    let image::DynamicImage::ImageLuma16(img) = img else {
        bail!("{}: not a 16-bit disparity PNG", path.display())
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
