//! Training samples: the frames of a sample from any layout, pyramids, augmentation, and
//! batches assembled in parallel.

use manydepth::ParseError;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use burn::tensor::{Device, Tensor, TensorData};
use image::RgbImage;
use manydepth::geometry::matrix_tensor;
use manydepth::image::to_tensor;
use manydepth::Intrinsics;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;

use super::augment::ColorJitter;
use super::batch::{camera_pyramid, Batch, BatchTruth, FrameImages, TruthNeeds, SCALES};
use super::cityscapes::{crop_ego_car, Cityscapes, CityscapesLine};
use super::kitti::{read_depth_png, KittiOdometry, KittiRaw, SplitLine};
pub use super::truth::DepthMap;
use super::truth::{mirrored, PoseFiles};
use super::{load_rgb, pyramid};
use crate::error::{Error, IoContext, Result};
use crate::transform::{invert_rigid, mul, Mat4, IDENTITY};

/// Where the frames of samples come from: training batches, the frames evaluation predicts
/// and test-time refinement trains on. Offsets count the source's own frame spacing (the
/// stride, or Cityscapes' two sequence frames), and a frame is the image as the networks see it.
pub trait FrameSource: Send + Sync {
    /// The number of samples.
    fn len(&self) -> usize;

    /// Whether there is no sample.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The image of sample `i` at frame `offset` (None when the frame does not exist).
    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>>;

    /// Whether frame `offset` of sample `i` exists (without decoding it).
    fn has_frame(&self, i: usize, offset: i32) -> bool;

    /// The sample's normalised intrinsics.
    fn intrinsics(&self, i: usize) -> Result<Intrinsics>;

    /// Where frame `offset` of sample `i` is (or would be), for messages.
    fn describe(&self, i: usize, offset: i32) -> String;

    /// The sequence sample `i` belongs to (test-time refinement starts afresh at each).
    fn sequence(&self, i: usize) -> String;

    /// The line of the split file that names sample `i`, from 1, where it came from one.
    fn line(&self, i: usize) -> Option<usize> {
        let _ = i;
        None
    }

    /// The moving-object mask of sample `i`, where the data set has one (`synth` data).
    fn moving_mask(&self, i: usize) -> Option<PathBuf> {
        let _ = i;
        None
    }

    /// The camera's pose at frame `offset` of sample `i` (camera to the sequence's first
    /// camera, in metres), where the data set records one: `poses.txt` in a KITTI-layout
    /// sequence folder (`synth` data), `poses/NN.txt` of KITTI odometry.
    fn pose(&self, i: usize, offset: i32) -> Result<Option<Mat4>> {
        let _ = (i, offset);
        Ok(None)
    }

    /// The ground-truth depth of sample `i`'s current frame (metres, 0 where none), where the
    /// data set has it (the KITTI depth benchmark's maps in the raw tree, `synth` data).
    fn depth(&self, i: usize) -> Result<Option<DepthMap>> {
        let _ = i;
        Ok(None)
    }
}

fn load_if_present(path: &Path) -> Result<Option<RgbImage>> {
    if path.is_file() {
        Ok(Some(load_rgb(path)?))
    } else {
        Ok(None)
    }
}

/// KITTI raw, `folder frame side` lines (eigen_zhou, eigen_full, benchmark).
pub struct KittiRawSource {
    raw: KittiRaw,
    lines: Vec<SplitLine>,
    stride: usize,
    poses: PoseFiles,
}

impl KittiRawSource {
    /// The samples `lines` of the tree `raw`, neighbouring frames `stride` frames apart (1 as
    /// published).
    pub fn new(raw: KittiRaw, lines: Vec<SplitLine>, stride: usize) -> Self {
        KittiRawSource {
            raw,
            lines,
            stride,
            poses: PoseFiles::default(),
        }
    }

    fn path(&self, i: usize, offset: i32) -> PathBuf {
        self.raw
            .image(&self.lines[i].offset(offset as i64 * self.stride as i64))
    }
}

impl FrameSource for KittiRawSource {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        load_if_present(&self.path(i, offset))
    }

    fn has_frame(&self, i: usize, offset: i32) -> bool {
        self.path(i, offset).is_file()
    }

    fn intrinsics(&self, _: usize) -> Result<Intrinsics> {
        Ok(Intrinsics::KITTI)
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        self.path(i, offset).display().to_string()
    }

    fn sequence(&self, i: usize) -> String {
        self.lines[i].folder.clone()
    }

    fn line(&self, i: usize) -> Option<usize> {
        Some(self.lines[i].line)
    }

    fn moving_mask(&self, i: usize) -> Option<PathBuf> {
        let line = &self.lines[i];
        Some(
            self.raw
                .root
                .join(&line.folder)
                .join(format!("moving_mask/image_0{}", line.camera()))
                .join(format!("{:010}.png", line.frame)),
        )
    }

    fn pose(&self, i: usize, offset: i32) -> Result<Option<Mat4>> {
        let line = &self.lines[i];
        let file = self.raw.root.join(&line.folder).join("poses.txt");
        let frame = line.frame + offset as i64 * self.stride as i64;
        self.poses.pose(file, frame)
    }

    fn depth(&self, i: usize) -> Result<Option<DepthMap>> {
        let path = self.raw.improved_gt(&self.lines[i]);
        if !path.is_file() {
            return Ok(None);
        }
        let (height, width, metres) = read_depth_png(&path)?;
        Ok(Some(DepthMap {
            width,
            height,
            metres,
        }))
    }
}

/// KITTI odometry, `sequence frame side` lines (splits/odom).
pub struct KittiOdomSource {
    odom: KittiOdometry,
    lines: Vec<SplitLine>,
    stride: usize,
    poses: PoseFiles,
}

impl KittiOdomSource {
    /// The samples `lines` of the tree `odom`, neighbouring frames `stride` frames apart (1 as
    /// published).
    pub fn new(odom: KittiOdometry, lines: Vec<SplitLine>, stride: usize) -> Self {
        KittiOdomSource {
            odom,
            lines,
            stride,
            poses: PoseFiles::default(),
        }
    }

    fn path(&self, i: usize, offset: i32) -> Result<PathBuf> {
        self.odom
            .image(&self.lines[i].offset(offset as i64 * self.stride as i64))
    }
}

impl FrameSource for KittiOdomSource {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        load_if_present(&self.path(i, offset)?)
    }

    fn has_frame(&self, i: usize, offset: i32) -> bool {
        self.path(i, offset).is_ok_and(|p| p.is_file())
    }

    fn intrinsics(&self, _: usize) -> Result<Intrinsics> {
        Ok(Intrinsics::KITTI)
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        match self.path(i, offset) {
            Ok(p) => p.display().to_string(),
            Err(e) => e.to_string(),
        }
    }

    fn sequence(&self, i: usize) -> String {
        self.lines[i].folder.clone()
    }

    fn line(&self, i: usize) -> Option<usize> {
        Some(self.lines[i].line)
    }

    fn pose(&self, i: usize, offset: i32) -> Result<Option<Mat4>> {
        let line = &self.lines[i];
        let Ok(seq) = line.folder.parse::<u32>() else {
            return Ok(None);
        };
        let file = self.odom.root.join(format!("poses/{seq:02}.txt"));
        let frame = line.frame + offset as i64 * self.stride as i64;
        self.poses.pose(file, frame)
    }
}

/// Preprocessed Cityscapes triplets: `{city}/{frame}.jpg` holds frames -1, 0, 1 side by side,
/// `{city}/{frame}_cam.txt` the camera (fx, 0, u0, 0, fy, v0, ...) of a 1024x384 frame.
pub struct CityscapesTriplets {
    /// The preprocessed folder.
    pub root: PathBuf,
    /// The samples.
    pub lines: Vec<CityscapesLine>,
}

impl FrameSource for CityscapesTriplets {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        if !self.has_frame(i, offset) {
            return Ok(None);
        }
        let img = load_rgb(&self.triplet(i))?;
        let w = img.width() / 3;
        Ok(Some(
            image::imageops::crop_imm(&img, (offset + 1) as u32 * w, 0, w, img.height()).to_image(),
        ))
    }

    fn has_frame(&self, i: usize, offset: i32) -> bool {
        (-1..=1).contains(&offset) && self.triplet(i).is_file()
    }

    fn sequence(&self, i: usize) -> String {
        let line = &self.lines[i];
        format!("{}/{}", line.city, line.sequence())
    }

    fn intrinsics(&self, i: usize) -> Result<Intrinsics> {
        let line = &self.lines[i];
        let path = self
            .root
            .join(&line.city)
            .join(format!("{}_cam.txt", line.frame));
        let text = std::fs::read_to_string(&path).at(&path)?;
        parse_triplet_camera(&text).map_err(|e| Error::file(&path, e))
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        format!("frame {offset:+} of {}", self.triplet(i).display())
    }
}

impl CityscapesTriplets {
    fn triplet(&self, i: usize) -> PathBuf {
        let line = &self.lines[i];
        self.root
            .join(&line.city)
            .join(format!("{}.jpg", line.frame))
    }
}

/// The Cityscapes test frames as the published evaluation reads them: the frame from
/// `leftImg8bit`, its neighbours two sequence frames apart from `leftImg8bit_sequence`, each
/// without the ego car (the bottom quarter).
pub struct CityscapesTestSource {
    /// The raw layout.
    pub cs: Cityscapes,
    /// The test frames.
    pub lines: Vec<CityscapesLine>,
}

impl CityscapesTestSource {
    /// Neighbouring frames are this many sequence frames apart, as published.
    pub const SPACING: i64 = 2;

    fn path(&self, i: usize, offset: i32) -> Result<PathBuf> {
        let line = &self.lines[i];
        if offset == 0 {
            return Ok(self.cs.image(line));
        }
        let name = line
            .offset(offset as i64 * Self::SPACING)
            .map_err(|e| Error::file(self.cs.image(line), e))?;
        Ok(self.cs.sequence_image(&line.city, &name))
    }
}

impl FrameSource for CityscapesTestSource {
    fn len(&self) -> usize {
        self.lines.len()
    }

    fn frame(&self, i: usize, offset: i32) -> Result<Option<RgbImage>> {
        Ok(load_if_present(&self.path(i, offset)?)?.map(|img| crop_ego_car(&img)))
    }

    fn has_frame(&self, i: usize, offset: i32) -> bool {
        self.path(i, offset).is_ok_and(|p| p.is_file())
    }

    fn intrinsics(&self, i: usize) -> Result<Intrinsics> {
        Ok(self.cs.read_camera(&self.lines[i])?.0)
    }

    fn describe(&self, i: usize, offset: i32) -> String {
        match self.path(i, offset) {
            Ok(p) => p.display().to_string(),
            Err(e) => e.to_string(),
        }
    }

    fn sequence(&self, i: usize) -> String {
        let line = &self.lines[i];
        format!("{}/{}", line.city, line.sequence())
    }
}

/// A user's video: a folder of frames (sorted naturally) with one intrinsics JSON, every
/// `stride`-th frame a neighbour (10 fps is what KITTI-trained models expect).
pub struct VideoFolderSource {
    /// The frames in order.
    pub frames: Vec<PathBuf>,
    /// Neighbouring frames are this many frames apart.
    pub stride: usize,
    /// The camera.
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
            Some(p) => Ok(Some(load_rgb(p)?)),
            None => Ok(None),
        }
    }

    fn has_frame(&self, i: usize, offset: i32) -> bool {
        let idx = self.centre(i) as i64 + offset as i64 * self.stride as i64;
        usize::try_from(idx).is_ok_and(|j| j < self.frames.len())
    }

    fn intrinsics(&self, _: usize) -> Result<Intrinsics> {
        Ok(self.intrinsics)
    }

    fn sequence(&self, _: usize) -> String {
        String::new()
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
    /// Where the frames come from.
    pub source: Arc<dyn FrameSource>,
    /// Network input width.
    pub width: usize,
    /// Network input height.
    pub height: usize,
    /// Frames the loss uses (must exist).
    pub loss_ids: Vec<i32>,
    /// Frames only matched against (black when missing).
    pub matching_only_ids: Vec<i32>,
    /// Colour jitter and flips (p = 0.5 each).
    pub augment: bool,
    /// The ground truth the batches carry.
    pub truth: TruthNeeds,
}

/// One sample's frames: (plain pyramid, augmented full-resolution image) by offset.
struct Sample {
    frames: BTreeMap<i32, (Vec<RgbImage>, RgbImage)>,
    k: Intrinsics,
    /// By offset (not 0), where asked for: the current camera's points in that frame's camera.
    poses: BTreeMap<i32, Mat4>,
    /// Where asked for, at the network's size.
    depth: Option<DepthMap>,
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
                None => {
                    return Err(Error::file(
                        self.source.describe(i, f),
                        format!("frame {f:+} of training sample {i} not found"),
                    ))
                }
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
        let poses = match self.truth.poses {
            true => self.true_poses(i, flip)?,
            false => BTreeMap::new(),
        };
        let depth = match self.truth.depth {
            true => Some(self.true_depth(i, flip)?),
            false => None,
        };
        Ok(Sample {
            frames,
            k: self.source.intrinsics(i)?,
            poses,
            depth,
        })
    }

    /// The current camera's points in each other frame's camera: inverse(P_f) P_0 of the
    /// camera-to-world poses, mirrored (F T F, F = diag(-1, 1, 1, 1)) for a flipped sample.
    /// A frame only matched against may be missing (its image is black, its pose unused).
    fn true_poses(&self, i: usize, flip: bool) -> Result<BTreeMap<i32, Mat4>> {
        let missing = |f: i32| {
            Error::file(
                self.source.describe(i, f),
                format!("no ground-truth pose for frame {f:+} of sample {i} (poses.txt)"),
            )
        };
        let current = self.source.pose(i, 0)?.ok_or_else(|| missing(0))?;
        let mut poses = BTreeMap::new();
        for &f in self.loss_ids.iter().chain(&self.matching_only_ids) {
            if f == 0 {
                continue;
            }
            let pose = match self.source.pose(i, f)? {
                Some(other) => mul(&invert_rigid(&other), &current),
                None if self.matching_only_ids.contains(&f) => IDENTITY,
                None => return Err(missing(f)),
            };
            poses.insert(f, if flip { mirrored(&pose) } else { pose });
        }
        Ok(poses)
    }

    fn true_depth(&self, i: usize, flip: bool) -> Result<DepthMap> {
        let depth = self.source.depth(i)?.ok_or_else(|| {
            Error::file(
                self.source.describe(i, 0),
                format!("no ground-truth depth for sample {i}"),
            )
        })?;
        let depth = depth.resized(self.width, self.height);
        Ok(if flip { depth.flipped() } else { depth })
    }

    /// The batch of samples `indices`, decoded in parallel; `seed` fixes the augmentation.
    pub fn batch(&self, indices: &[usize], seed: u64, device: &Device) -> Result<Batch> {
        let samples = self.samples(indices, seed)?;
        self.assemble(&samples, device)
    }

    /// The batch of samples `indices` split into one equal part per device, each on its
    /// device; the samples are those [`Self::batch`] would make.
    pub fn shards(&self, indices: &[usize], seed: u64, devices: &[Device]) -> Result<Vec<Batch>> {
        let samples = self.samples(indices, seed)?;
        let per_device = samples.len() / devices.len().max(1);
        samples
            .chunks(per_device.max(1))
            .zip(devices)
            .map(|(part, device)| self.assemble(part, device))
            .collect()
    }

    fn samples(&self, indices: &[usize], seed: u64) -> Result<Vec<Sample>> {
        if indices.is_empty() {
            return Err(Error::option("batch", "a batch needs at least one sample"));
        }
        indices
            .par_iter()
            .enumerate()
            .map(|(j, &i)| self.sample(i, seed.wrapping_mul(1_000_003).wrapping_add(j as u64)))
            .collect()
    }

    fn assemble(&self, samples: &[Sample], device: &Device) -> Result<Batch> {
        let Some(first) = samples.first() else {
            return Err(Error::option("batch", "a batch needs at least one sample"));
        };
        let ids: Vec<i32> = first.frames.keys().copied().collect();
        let mut frames = BTreeMap::new();
        for f in ids {
            let color = (0..SCALES)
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
        let cameras: Vec<Intrinsics> = samples.iter().map(|x| x.k).collect();
        let (k, inv_k) = camera_pyramid(&cameras, self.width, self.height, device)?;
        let poses = first
            .poses
            .keys()
            .map(|&f| {
                let each = samples
                    .iter()
                    .map(|x| matrix_tensor(&x.poses[&f], 1, device))
                    .collect();
                (f, Tensor::cat(each, 0))
            })
            .collect();
        let depth = first.depth.is_some().then(|| {
            let each = samples
                .iter()
                .filter_map(|x| x.depth.as_ref())
                .map(|d| {
                    let data = TensorData::new(d.metres.clone(), [1, 1, d.height, d.width]);
                    Tensor::<4>::from_data(data, device)
                })
                .collect();
            Tensor::cat(each, 0)
        });
        Ok(Batch {
            frames,
            k,
            inv_k,
            truth: BatchTruth { poses, depth },
        })
    }
}

/// The camera of a preprocessed Cityscapes triplet (`fx, 0, u0, 0, fy, v0, ...` of a 1024x384
/// frame), normalised.
pub fn parse_triplet_camera(text: &str) -> Result<Intrinsics, ParseError> {
    let v: Vec<f64> = text
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| "not numbers".to_string())?;
    if v.len() < 6 {
        return Err("expected fx, 0, u0, 0, fy, v0, ...".into());
    }
    let (w, h) = (1024.0, 384.0);
    Intrinsics::new([
        [v[0] / w, 0.0, v[2] / w],
        [0.0, v[4] / h, v[5] / h],
        [0.0, 0.0, 1.0],
    ])
    .map_err(|e| e.to_string().into())
}
