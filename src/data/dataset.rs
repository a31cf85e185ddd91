//! Training samples: the frames of a sample from any layout, pyramids, augmentation, and
//! batches assembled in parallel.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::tensor::{Device, Tensor};
use image::RgbImage;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use super::augment::ColorJitter;
use super::cityscapes::CityscapesLine;
use super::kitti::{KittiOdometry, KittiRaw, SplitLine};
use super::pyramid;
use crate::geometry::{invert4, matrix_tensor, Intrinsics};
use crate::image_io::{load_rgb, to_tensor};
use crate::train::step::{Batch, FrameImages};

/// Where the frames of training samples come from.
pub trait FrameSource: Send + Sync {
    fn len(&self) -> usize;

    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The image of sample `i` at frame `offset` (None when the frame does not exist).
    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>>;

    /// The sample's normalised intrinsics.
    fn intrinsics(&self, i: usize) -> Result<Intrinsics>;

    /// Where frame `offset` of sample `i` is (or would be), for messages.
    fn describe(&self, i: usize, offset: i32) -> String;
}

fn load_if_present(path: &Path) -> Result<Option<RgbImage>> {
    if path.is_file() {
        load_rgb(path).map(Some)
    } else {
        Ok(None)
    }
}

/// KITTI raw, `folder frame side` lines (eigen_zhou, eigen_full, benchmark).
pub struct KittiRawSource {
    pub raw: KittiRaw,
    pub lines: Vec<SplitLine>,
}

impl FrameSource for KittiRawSource {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        load_if_present(&self.raw.image(&self.lines[i].offset(offset as i64)))
    }

    fn intrinsics(&self, _: usize) -> Result<Intrinsics> {
        Ok(Intrinsics::KITTI)
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        self.raw
            .image(&self.lines[i].offset(offset as i64))
            .display()
            .to_string()
    }
}

/// KITTI odometry, `sequence frame side` lines (splits/odom).
pub struct KittiOdomSource {
    pub odom: KittiOdometry,
    pub lines: Vec<SplitLine>,
}

impl FrameSource for KittiOdomSource {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        load_if_present(&self.odom.image(&self.lines[i].offset(offset as i64))?)
    }

    fn intrinsics(&self, _: usize) -> Result<Intrinsics> {
        Ok(Intrinsics::KITTI)
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        match self.odom.image(&self.lines[i].offset(offset as i64)) {
            Ok(p) => p.display().to_string(),
            Err(e) => e.to_string(),
        }
    }
}

/// Preprocessed Cityscapes triplets: `{city}/{frame}.jpg` holds frames -1, 0, 1 side by side,
/// `{city}/{frame}_cam.txt` the camera (fx, 0, u0, 0, fy, v0, ...) of a 1024x384 frame.
pub struct CityscapesTriplets {
    pub root: PathBuf,
    pub lines: Vec<CityscapesLine>,
}

impl FrameSource for CityscapesTriplets {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        if !(-1..=1).contains(&offset) {
            return Ok(None);
        }
        let line = &self.lines[i];
        let path = self
            .root
            .join(&line.city)
            .join(format!("{}.jpg", line.frame));
        let img = load_rgb(&path)?;
        let w = img.width() / 3;
        Ok(Some(
            image::imageops::crop_imm(&img, (offset + 1) as u32 * w, 0, w, img.height()).to_image(),
        ))
    }

    fn intrinsics(&self, i: usize) -> Result<Intrinsics> {
        let line = &self.lines[i];
        let path = self
            .root
            .join(&line.city)
            .join(format!("{}_cam.txt", line.frame));
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: cannot read camera", path.display()))?;
        let v: Vec<f64> = text
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|s| !s.is_empty())
            .map(str::parse)
            .collect::<Result<_, _>>()
            .with_context(|| format!("{}: not numbers", path.display()))?;
        if v.len() < 6 {
            bail!("{}: expected fx, 0, u0, 0, fy, v0, ...", path.display());
        }
        let (w, h) = (1024.0, 384.0);
        Ok(Intrinsics {
            k: [
                [v[0] / w, 0.0, v[2] / w],
                [0.0, v[4] / h, v[5] / h],
                [0.0, 0.0, 1.0],
            ],
        })
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        let line = &self.lines[i];
        let file = self
            .root
            .join(&line.city)
            .join(format!("{}.jpg", line.frame));
        format!("frame {offset:+} of {}", file.display())
    }
}

/// A user's video: a folder of frames (sorted naturally) with one intrinsics JSON, every
/// `stride`-th frame a neighbour (10 fps is what KITTI-trained models expect).
pub struct VideoFolderSource {
    pub frames: Vec<PathBuf>,
    pub stride: usize,
    pub intrinsics: Intrinsics,
    /// The furthest offset a sample needs on either side, in frames of the sampling stride.
    pub reach: usize,
}

impl VideoFolderSource {
    fn centre(&self, i: usize) -> usize {
        i + self.reach * self.stride
    }
}

impl FrameSource for VideoFolderSource {
    fn len(&self) -> usize {
        self.frames
            .len()
            .saturating_sub(2 * self.reach * self.stride)
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        let idx = self.centre(i) as i64 + offset as i64 * self.stride as i64;
        match usize::try_from(idx).ok().and_then(|j| self.frames.get(j)) {
            Some(p) => load_rgb(p).map(Some),
            None => Ok(None),
        }
    }

    fn intrinsics(&self, _: usize) -> Result<Intrinsics> {
        Ok(self.intrinsics)
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        let idx = self.centre(i) as i64 + offset as i64 * self.stride as i64;
        match usize::try_from(idx).ok().and_then(|j| self.frames.get(j)) {
            Some(p) => p.display().to_string(),
            None => format!(
                "frame {idx} of the video folder (it has {})",
                self.frames.len()
            ),
        }
    }
}

/// Turns a frame source into batches at the network's size.
pub struct Loader {
    pub source: Box<dyn FrameSource>,
    pub width: usize,
    pub height: usize,
    /// Frames the loss uses (must exist) and frames only matched against (black when missing).
    pub loss_ids: Vec<i32>,
    pub matching_only_ids: Vec<i32>,
    /// Colour jitter and flips (p = 0.5 each).
    pub augment: bool,
}

/// One sample's frames: (plain pyramid, augmented full-resolution image) by offset.
struct Sample {
    frames: BTreeMap<i32, (Vec<RgbImage>, RgbImage)>,
    k: Intrinsics,
}

impl Loader {
    fn sample(&self, i: usize, seed: u64) -> Result<Sample> {
        let mut rng = StdRng::seed_from_u64(seed);
        let jitter =
            (self.augment && rng.random::<f32>() > 0.5).then(|| ColorJitter::sample(&mut rng));
        let flip = self.augment && rng.random::<f32>() > 0.5;
        let (w, h) = (self.width as u32, self.height as u32);
        let mut frames = BTreeMap::new();
        let mut size = None;
        for &f in self.loss_ids.iter().chain(&self.matching_only_ids) {
            let img = match self.source.frame(i, f)? {
                Some(img) => img,
                None if self.matching_only_ids.contains(&f) => {
                    RgbImage::new(size.map_or(w, |s: (u32, u32)| s.0), size.map_or(h, |s| s.1))
                }
                None => bail!(
                    "{}: frame {f:+} of training sample {i} not found",
                    self.source.describe(i, f)
                ),
            };
            size.get_or_insert(img.dimensions());
            let img = if flip {
                image::imageops::flip_horizontal(&img)
            } else {
                img
            };
            let levels = pyramid(&img, w, h);
            let aug = jitter.map_or_else(|| levels[0].clone(), |j| j.apply(&levels[0]));
            frames.insert(f, (levels, aug));
        }
        Ok(Sample {
            frames,
            k: self.source.intrinsics(i)?,
        })
    }

    /// The batch of samples `indices`, decoded in parallel; `seed` fixes the augmentation.
    pub fn batch(&self, indices: &[usize], seed: u64, device: &Device) -> Result<Batch> {
        let samples: Vec<Sample> = indices
            .par_iter()
            .enumerate()
            .map(|(j, &i)| self.sample(i, seed.wrapping_mul(1_000_003).wrapping_add(j as u64)))
            .collect::<Result<_>>()?;
        let ids: Vec<i32> = samples[0].frames.keys().copied().collect();
        let mut frames = BTreeMap::new();
        for f in ids {
            let color = (0..4)
                .map(|s| {
                    let levels: Vec<Tensor<4>> = samples
                        .iter()
                        .map(|x| to_tensor(&x.frames[&f].0[s], device))
                        .collect();
                    Tensor::cat(levels, 0)
                })
                .collect();
            let augs: Vec<Tensor<4>> = samples
                .iter()
                .map(|x| to_tensor(&x.frames[&f].1, device))
                .collect();
            frames.insert(
                f,
                FrameImages {
                    color,
                    color_aug: Tensor::cat(augs, 0),
                },
            );
        }
        let (mut k, mut inv_k) = (vec![], vec![]);
        for s in 0..4 {
            let (mut ks, mut invs) = (vec![], vec![]);
            for x in &samples {
                let m =
                    x.k.scaled((self.width >> s) as f64, (self.height >> s) as f64);
                let inv = invert4(m).context("the intrinsics are not invertible")?;
                ks.push(matrix_tensor(&m, 1, device));
                invs.push(matrix_tensor(&inv, 1, device));
            }
            k.push(Tensor::cat(ks, 0));
            inv_k.push(Tensor::cat(invs, 0));
        }
        Ok(Batch { frames, k, inv_k })
    }
}
