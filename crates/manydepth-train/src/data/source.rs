//! Where a run's frames come from: the data set's layout and split ([`DataOptions`]), opened as
//! a [`FrameSource`] whose every sample was checked to have its frames.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use manydepth::Intrinsics;
use manydepth_io::frames::list_frames;

use super::cityscapes;
use super::dataset::{
    CityscapesTriplets, FrameSource, KittiOdomSource, KittiRawSource, VideoFolderSource,
};
use super::kitti::{read_split, KittiOdometry, KittiRaw, SplitLine};
use crate::error::{Error, Result};

/// The published split folders under the splits folder.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::VariantNames,
)]
#[serde(rename_all = "snake_case")]
#[strum(serialize_all = "kebab-case")]
pub enum Split {
    /// `eigen_zhou`: KITTI raw without static frames (the published default).
    EigenZhou,
    /// `eigen_full`.
    EigenFull,
    /// `odom`: KITTI odometry sequences.
    Odom,
    /// `benchmark`.
    Benchmark,
    /// `cityscapes_preprocessed`: triplets.
    CityscapesPreprocessed,
    /// `manydepth synth` data (`<splits-dir>/synth`).
    Synth,
}

impl Split {
    /// The split's folder under the splits folder.
    pub fn folder(self) -> &'static str {
        match self {
            Split::EigenZhou => "eigen_zhou",
            Split::EigenFull => "eigen_full",
            Split::Odom => "odom",
            Split::Benchmark => "benchmark",
            Split::CityscapesPreprocessed => "cityscapes_preprocessed",
            Split::Synth => "synth",
        }
    }
}

/// The layout of the training data.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::VariantNames,
)]
#[serde(rename_all = "snake_case")]
#[strum(serialize_all = "kebab-case")]
pub enum Dataset {
    /// KITTI raw, stereo-rectified colour frames (`kitti` in the published code).
    Kitti,
    /// KITTI odometry sequences.
    KittiOdom,
    /// Preprocessed Cityscapes triplets.
    CityscapesPreprocessed,
    /// A folder of video frames with one intrinsics JSON.
    VideoFolder,
}

/// Where the frames come from.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DataOptions {
    /// Root of the training data.
    pub data_path: PathBuf,
    /// Its layout.
    pub dataset: Dataset,
    /// Which split's `train_files.txt` (and `val_files.txt`) to read.
    pub split: Split,
    /// The split files' folder (the published `splits/`).
    pub splits_dir: PathBuf,
    /// Normalised intrinsics JSON (3x3) of a video folder.
    pub intrinsics: Option<PathBuf>,
    /// Neighbouring frames are this many frames apart: the supervising frames and the lookup
    /// frame (KITTI raw, KITTI odometry, video folders).
    pub frame_stride: usize,
}

impl Default for DataOptions {
    /// The published defaults, with the data in `data`.
    fn default() -> Self {
        DataOptions {
            data_path: "data".into(),
            dataset: Dataset::Kitti,
            split: Split::EigenZhou,
            splits_dir: "splits".into(),
            intrinsics: None,
            frame_stride: 1,
        }
    }
}

/// The validation frames (`val_files.txt` of the split), where the data set has them; see
/// [`split_source`].
pub fn validation_source(
    data: &DataOptions,
    loss_ids: &[i32],
    reach: usize,
) -> Result<Option<Arc<dyn FrameSource>>> {
    let file = data
        .splits_dir
        .join(data.split.folder())
        .join("val_files.txt");
    if data.dataset == Dataset::VideoFolder || !file.is_file() {
        return Ok(None);
    }
    split_source(data, loss_ids, reach, "val_files.txt").map(|(source, _)| Some(source))
}

/// The frames of a split file, and how many of its lines were left out because a frame
/// `frame_stride` away is outside their sequence. `loss_ids` are the offsets every sample must
/// have (0 and the loss's sources), `reach` the furthest offset a sample reads. Every frame the
/// loss needs of every sample is checked to exist first: a missing one is an error naming the
/// split file and its line, not a failure hours into training.
pub fn split_source(
    data: &DataOptions,
    loss_ids: &[i32],
    reach: usize,
    file: &str,
) -> Result<(Arc<dyn FrameSource>, usize)> {
    let split_file = data.splits_dir.join(data.split.folder()).join(file);
    let (source, left_out) = open_source(data, loss_ids, reach, &split_file)?;
    for i in 0..source.len() {
        if let Some(&f) = loss_ids.iter().find(|&&f| !source.has_frame(i, f)) {
            let at = source
                .line(i)
                .map_or(format!("sample {}", i + 1), |l| format!("line {l}"));
            return Err(Error::file(
                &split_file,
                format!("{at}: frame {f:+} not found ({})", source.describe(i, f)),
            ));
        }
    }
    Ok((source, left_out))
}

fn open_source(
    opts: &DataOptions,
    loss_ids: &[i32],
    reach: usize,
    split_file: &Path,
) -> Result<(Arc<dyn FrameSource>, usize)> {
    let data = opts.data_path.clone();
    if !data.exists() {
        return Err(Error::file(&data, "data path not found"));
    }
    let stride = opts.frame_stride;
    let reachable = |lines: Vec<SplitLine>, exists: &dyn Fn(&SplitLine) -> bool| {
        reachable_lines(lines, loss_ids, stride, exists)
    };
    Ok(match opts.dataset {
        Dataset::Kitti => {
            let raw = KittiRaw { root: data };
            let (lines, left_out) = reachable(read_split(split_file)?, &|l| raw.image(l).is_file());
            (
                Arc::new(KittiRawSource::new(raw, lines, stride)) as Arc<dyn FrameSource>,
                left_out,
            )
        }
        Dataset::KittiOdom => {
            let odom = KittiOdometry { root: data };
            let (lines, left_out) = reachable(read_split(split_file)?, &|l| {
                odom.image(l).is_ok_and(|p| p.is_file())
            });
            (
                Arc::new(KittiOdomSource::new(odom, lines, stride)),
                left_out,
            )
        }
        Dataset::CityscapesPreprocessed => {
            if stride != 1 {
                return Err(Error::option(
                    "data.frame_stride",
                    "preprocessed Cityscapes triplets hold adjacent frames only",
                ));
            }
            (
                Arc::new(CityscapesTriplets {
                    root: data,
                    lines: cityscapes::read_split(split_file)?,
                }),
                0,
            )
        }
        Dataset::VideoFolder => (Arc::new(video_folder(opts, reach)?), 0),
    })
}

/// The lines whose frames at every loss offset times `stride` exist, and how many were left
/// out: the published splits promise the adjacent frames; with a longer stride the lines near
/// a sequence's ends have no neighbour that far.
fn reachable_lines(
    lines: Vec<SplitLine>,
    loss_ids: &[i32],
    stride: usize,
    exists: &dyn Fn(&SplitLine) -> bool,
) -> (Vec<SplitLine>, usize) {
    let total = lines.len();
    let kept: Vec<SplitLine> = if stride == 1 {
        lines
    } else {
        lines
            .into_iter()
            .filter(|line| {
                loss_ids
                    .iter()
                    .all(|&f| exists(&line.offset(f as i64 * stride as i64)))
            })
            .collect()
    };
    let left_out = total - kept.len();
    (kept, left_out)
}

/// A folder of video frames, with the intrinsics JSON it needs, holding enough frames for
/// offsets up to `reach`.
fn video_folder(opts: &DataOptions, reach: usize) -> Result<VideoFolderSource> {
    let data = &opts.data_path;
    let k = opts.intrinsics.as_deref().ok_or_else(|| {
        Error::option(
            "data.intrinsics",
            "a video folder needs the intrinsics JSON of its camera",
        )
    })?;
    let input = data
        .to_str()
        .ok_or_else(|| Error::file(data, "not a UTF-8 path"))?;
    let source = VideoFolderSource {
        frames: list_frames(input)?,
        stride: opts.frame_stride,
        intrinsics: Intrinsics::from_json_file(k)?,
        reach,
    };
    if source.is_empty() {
        return Err(Error::file(
            data,
            format!(
                "too few frames for offsets up to {reach} at stride {}",
                source.stride
            ),
        ));
    }
    Ok(source)
}
