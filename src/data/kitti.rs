//! KITTI raw and odometry layouts and their split files (`folder frame side`).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// One line of a split file: `2011_09_26/2011_09_26_drive_0002_sync 69 l`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitLine {
    pub folder: String,
    pub frame: i64,
    /// 'l' (camera 2) or 'r' (camera 3).
    pub side: char,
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

/// Reads a split file; a malformed line is an error naming the file and line.
pub fn read_split(path: &Path) -> Result<Vec<SplitLine>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read split file", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let parts: Vec<&str> = l.split_whitespace().collect();
            let bad = || {
                format!(
                    "{}:{}: expected 'folder frame side', got {l:?}",
                    path.display(),
                    i + 1
                )
            };
            let (folder, frame, side) = match parts.as_slice() {
                [folder, frame, side] => (*folder, *frame, *side),
                [folder, frame] => (*folder, *frame, "l"),
                _ => bail!(bad()),
            };
            let frame: i64 = frame.parse().with_context(bad)?;
            let side = match side {
                "l" | "2" => 'l',
                "r" | "3" => 'r',
                _ => bail!(bad()),
            };
            Ok(SplitLine {
                folder: folder.to_string(),
                frame,
                side,
            })
        })
        .collect()
}

/// A KITTI raw tree: `DATE/DATE_drive_XXXX_sync/image_0{2,3}/data/%010d.{png,jpg}`.
#[derive(Debug, Clone)]
pub struct KittiRaw {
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

    pub fn calib_dir(&self, line: &SplitLine) -> PathBuf {
        self.root.join(line.date())
    }
}

/// A KITTI odometry tree: `sequences/%02d/image_{2,3}/%06d.{png,jpg}`.
#[derive(Debug, Clone)]
pub struct KittiOdometry {
    pub root: PathBuf,
}

impl KittiOdometry {
    pub fn image(&self, line: &SplitLine) -> Result<PathBuf> {
        let seq: u32 = line
            .folder
            .parse()
            .with_context(|| format!("odometry sequence {:?} is not a number", line.folder))?;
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

#[cfg(test)]
mod tests {
    use super::*;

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
        let err = format!("{:#}", read_split(&bad).unwrap_err());
        assert!(err.contains("bad.txt:2"), "{err}");
    }
}
