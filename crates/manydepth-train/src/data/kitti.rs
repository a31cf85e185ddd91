//! KITTI raw and odometry layouts, their split files (`folder frame side`), and the KITTI file
//! formats of ground truth: poses (odometry rows) and 16-bit depth PNGs.

use manydepth::ParseError;
use std::path::{Path, PathBuf};

use crate::transform::Mat4;

use crate::error::{Error, IoContext, Result};

/// One line of a split file: `2011_09_26/2011_09_26_drive_0002_sync 69 l`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitLine {
    /// The drive folder (KITTI raw) or sequence number (odometry).
    pub folder: String,
    /// The frame index.
    pub frame: i64,
    /// 'l' (camera 2) or 'r' (camera 3).
    pub side: char,
    /// Its line in the split file, from 1 (for messages).
    pub line: usize,
}

impl SplitLine {
    /// The camera index of the side: 2 for left, 3 for right.
    pub fn camera(&self) -> u8 {
        if self.side == 'r' {
            3
        } else {
            2
        }
    }

    /// The same line `offset` frames away.
    pub fn offset(&self, offset: i64) -> SplitLine {
        SplitLine {
            frame: self.frame + offset,
            ..self.clone()
        }
    }

    /// The recording date of a KITTI raw folder (`2011_09_26`).
    pub fn date(&self) -> &str {
        self.folder.split('/').next().unwrap_or(&self.folder)
    }
}

/// Reads a split file; a malformed line is an error naming the file and line, and a file
/// without lines is an error too.
pub fn read_split(path: &Path) -> Result<Vec<SplitLine>> {
    let text = std::fs::read_to_string(path).at(path)?;
    parse_split(&text).map_err(|e| Error::file(path, e))
}

/// Parses split lines (`folder frame [side]`), numbering errors from line 1.
pub fn parse_split(text: &str) -> Result<Vec<SplitLine>, ParseError> {
    let lines: Vec<SplitLine> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let bad = || format!("line {}: expected 'folder frame side', got {l:?}", i + 1);
            let parts: Vec<&str> = l.split_whitespace().collect();
            let (folder, frame, side) = match parts.as_slice() {
                [folder, frame, side] => (*folder, *frame, *side),
                [folder, frame] => (*folder, *frame, "l"),
                _ => return Err(bad()),
            };
            let frame: i64 = frame.parse().map_err(|_| bad())?;
            let side = match side {
                "l" | "2" => 'l',
                "r" | "3" => 'r',
                _ => return Err(bad()),
            };
            Ok(SplitLine {
                folder: folder.to_string(),
                frame,
                side,
                line: i + 1,
            })
        })
        .collect::<Result<_, _>>()?;
    if lines.is_empty() {
        return Err("the split file has no lines".into());
    }
    Ok(lines)
}

/// A KITTI raw tree: `DATE/DATE_drive_XXXX_sync/image_0{2,3}/data/%010d.{png,jpg}`.
#[derive(Debug, Clone)]
pub struct KittiRaw {
    /// The folder holding the date folders.
    pub root: PathBuf,
}

impl KittiRaw {
    /// The colour frame of a line, `.png` or `.jpg` (whichever exists; `.png` if neither).
    pub fn image(&self, line: &SplitLine) -> PathBuf {
        let stem = self
            .root
            .join(&line.folder)
            .join(format!("image_0{}", line.camera()))
            .join("data")
            .join(format!("{:010}", line.frame));
        let jpg = stem.with_extension("jpg");
        if jpg.is_file() {
            jpg
        } else {
            stem.with_extension("png")
        }
    }

    /// The Velodyne scan of a line.
    pub fn velodyne(&self, line: &SplitLine) -> PathBuf {
        self.root
            .join(&line.folder)
            .join("velodyne_points/data")
            .join(format!("{:010}.bin", line.frame))
    }

    /// The improved (annotated) ground truth of the KITTI depth benchmark, placed in the raw tree.
    pub fn improved_gt(&self, line: &SplitLine) -> PathBuf {
        self.root
            .join(&line.folder)
            .join("proj_depth/groundtruth")
            .join(format!("image_0{}", line.camera()))
            .join(format!("{:010}.png", line.frame))
    }

    /// The folder with the calibration files of a line's date.
    pub fn calib_dir(&self, line: &SplitLine) -> PathBuf {
        self.root.join(line.date())
    }
}

/// A KITTI odometry tree: `sequences/%02d/image_{2,3}/%06d.{png,jpg}`.
#[derive(Debug, Clone)]
pub struct KittiOdometry {
    /// The folder holding `sequences/` and `poses/`.
    pub root: PathBuf,
}

impl KittiOdometry {
    /// The colour frame of a line, `.png` or `.jpg` (whichever exists; `.png` if neither).
    pub fn image(&self, line: &SplitLine) -> Result<PathBuf> {
        let seq: u32 = line.folder.parse().map_err(|_| {
            Error::file(
                &self.root,
                format!("odometry sequence {:?} is not a number", line.folder),
            )
        })?;
        let stem = self
            .root
            .join(format!("sequences/{seq:02}/image_{}", line.camera()))
            .join(format!("{:06}", line.frame));
        let jpg = stem.with_extension("jpg");
        Ok(if jpg.is_file() {
            jpg
        } else {
            stem.with_extension("png")
        })
    }
}

/// KITTI odometry poses: one 3x4 row-major matrix per line.
pub fn read_poses(path: &Path) -> Result<Vec<Mat4>> {
    let text = std::fs::read_to_string(path).at(path)?;
    parse_poses(&text).map_err(|e| Error::file(path, e))
}

/// How far a pose's rotation may be from orthonormal (`|R Rᵀ - I|`, elementwise): camera poses
/// are rigid, so their inverses are taken as such ([`crate::transform::invert_rigid`]); KITTI's
/// are orthonormal to about 1e-6.
const ROTATION_TOLERANCE: f64 = 1e-3;

/// Parses pose lines (12 finite numbers each, a rotation and a translation), numbering errors
/// from line 1.
pub fn parse_poses(text: &str) -> Result<Vec<Mat4>, ParseError> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let v: Vec<f64> = l
                .split_whitespace()
                .map(str::parse)
                .collect::<Result<_, _>>()
                .map_err(|_| format!("line {}: not numbers", i + 1))?;
            if v.len() != 12 || v.iter().any(|x| !x.is_finite()) {
                return Err(ParseError(format!(
                    "line {}: expected 12 finite numbers, got {}",
                    i + 1,
                    v.len()
                )));
            }
            let mut m = [[0.0; 4]; 4];
            for r in 0..3 {
                m[r].copy_from_slice(&v[r * 4..r * 4 + 4]);
            }
            m[3][3] = 1.0;
            let orthonormal = (0..3).all(|a| {
                (0..3).all(|b| {
                    let dot: f64 = (0..3).map(|c| m[a][c] * m[b][c]).sum();
                    let identity = if a == b { 1.0 } else { 0.0 };
                    (dot - identity).abs() <= ROTATION_TOLERANCE
                })
            });
            if !orthonormal {
                return Err(ParseError(format!(
                    "line {}: the first three columns are not a rotation (a camera pose is \
                     rigid: their rows must be orthonormal within {ROTATION_TOLERANCE})",
                    i + 1
                )));
            }
            Ok(m)
        })
        .collect()
}

/// A 16-bit depth PNG (metres x 256, 0 = none) as (height, width, metres).
pub fn read_depth_png(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let bytes = std::fs::read(path).at(path)?;
    parse_depth_png(&bytes).map_err(|e| Error::file(path, e))
}

/// Decodes a 16-bit depth PNG held in memory.
pub fn parse_depth_png(bytes: &[u8]) -> Result<(usize, usize, Vec<f32>), ParseError> {
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| format!("cannot read depth PNG: {e}"))?;
    let image::DynamicImage::ImageLuma16(img) = img else {
        return Err("not a 16-bit grayscale depth PNG".into());
    };
    let (w, h) = img.dimensions();
    Ok((
        h as usize,
        w as usize,
        img.pixels().map(|p| p[0] as f32 / 256.0).collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_must_be_rigid() {
        let (s, c) = 0.2f64.sin_cos();
        let turn = format!("{c} {} 0 1.5 {s} {c} 0 0 0 0 1 -2\n", -s);
        assert_eq!(parse_poses(&turn).unwrap()[0][1][0], s);
        let scaled = "2 0 0 0 0 2 0 0 0 0 2 0\n1 0 0 0 0 1 0 0 0 0 1 0\n";
        let err = parse_poses(scaled).unwrap_err().to_string();
        assert!(err.contains("line 1") && err.contains("rotation"), "{err}");
        assert!(parse_poses("0 0 0 0 0 0 0 0 0 0 0 0").is_err());
    }

    #[test]
    fn split_lines_parse_and_bad_lines_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("good.txt");
        std::fs::write(
            &good,
            "2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n9 12 r\n",
        )
        .unwrap();
        let lines = read_split(&good).unwrap();
        assert_eq!(lines[0].frame, 69);
        assert_eq!(lines[0].date(), "2011_09_26");
        assert_eq!(lines[1].camera(), 3);
        let raw = KittiRaw {
            root: "/kitti".into(),
        };
        assert_eq!(
            raw.image(&lines[0]),
            Path::new("/kitti/2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png")
        );
        let bad = dir.path().join("bad.txt");
        std::fs::write(&bad, "a 1 l\nb x l\n").unwrap();
        let err = read_split(&bad).unwrap_err().to_string();
        assert!(err.contains("bad.txt: line 2"), "{err}");
        let empty = dir.path().join("empty.txt");
        std::fs::write(&empty, "\n\n").unwrap();
        assert!(read_split(&empty)
            .unwrap_err()
            .to_string()
            .contains("no lines"));
    }
}
