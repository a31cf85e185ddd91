//! Whether the cost volume can see a depth error at all: static ground-truth pixels of each
//! frame projected into its lookup frame with the true pose, once at their true depth and once
//! at 1.15 times it, and the distance between the two on the cost volume's grid (a quarter of
//! the network's resolution). Where that distance is a tenth of a pixel, matching cannot tell a
//! 15% depth error from the right depth, however long a network trains.

use std::path::Path;

use anyhow::{bail, Context, Result};
use manydepth::Intrinsics;
use manydepth_train::data::kitti::{read_depth_png, read_poses, KittiRaw, SplitLine};
use manydepth_train::transform::{invert_rigid, mul, Mat4};

/// The depth error whose image separation is measured (the paper's gap between ManyDepth and a
/// single-frame network on KITTI is about 15% of abs_rel).
pub const DEPTH_ERROR: f64 = 1.15;

/// The separation of the true and the 15%-farther projections, over all static pixels with
/// ground truth, in cost-volume pixels.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Parallax {
    /// The median separation.
    pub median_px: f64,
    /// Its 90th percentile.
    pub p90_px: f64,
    /// The share of pixels separated by more than one cost-volume pixel.
    pub share_above_1px: f64,
    /// The lookup frame is this many frames before the current one.
    pub frame_stride: usize,
    /// The cost volume's grid (width, height): a quarter of the network's input.
    pub grid: (usize, usize),
    /// Pixels measured.
    pub pixels: usize,
    /// Frames measured: those whose camera moved since the lookup frame.
    pub frames: usize,
    /// Frames left out because the camera stood still (no parallax in any recipe).
    pub still_frames: usize,
}

impl std::fmt::Display for Parallax {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "a 15% depth error moves a static pixel by {:.2} px (median; 90th percentile {:.2}, \
             {:.1}% above 1 px) on the {}x{} cost-volume grid, lookup frame {} before ({} frames; \
             {} more with the camera standing still left out)",
            self.median_px,
            self.p90_px,
            100.0 * self.share_above_1px,
            self.grid.0,
            self.grid.1,
            self.frame_stride,
            self.frames,
            self.still_frames
        )
    }
}

/// The camera moves less than this between frames that count as standing still.
const STILL_M: f64 = 0.05;

/// The parallax of `lines` of a `synth` data set for a network of `width` x `height` whose
/// lookup frame is `stride` frames back. Frames without a frame `stride` before are skipped,
/// and frames where the camera stood still are counted apart: no recipe gives them parallax.
pub fn measure(
    data: &Path,
    lines: &[SplitLine],
    stride: usize,
    width: usize,
    height: usize,
) -> Result<Parallax> {
    let raw = KittiRaw {
        root: data.to_path_buf(),
    };
    let grid = (width / 4, height / 4);
    let cost_volume = Intrinsics::KITTI.scaled(grid.0 as f64, grid.1 as f64);
    let mut poses: std::collections::HashMap<&str, Vec<Mat4>> = Default::default();
    let mut separations = vec![];
    let (mut frames, mut still_frames) = (0, 0);
    for line in lines {
        let lookup = line.frame - stride as i64;
        if lookup < 0 {
            continue;
        }
        if !poses.contains_key(line.folder.as_str()) {
            let file = data.join(&line.folder).join("poses.txt");
            poses.insert(&line.folder, read_poses(&file)?);
        }
        let to_lookup = current_to_lookup(&poses[line.folder.as_str()], line.frame, lookup)
            .with_context(|| {
                data.join(&line.folder)
                    .join("poses.txt")
                    .display()
                    .to_string()
            })?;
        let moved = (0..3).map(|r| to_lookup[r][3].powi(2)).sum::<f64>().sqrt();
        if moved < STILL_M {
            still_frames += 1;
            continue;
        }
        frames += 1;
        let (h, w, depth) = read_depth_png(&raw.improved_gt(line))?;
        let mask_path = data
            .join(&line.folder)
            .join("moving_mask/image_02")
            .join(format!("{:010}.png", line.frame));
        let moving = image::open(&mask_path)
            .with_context(|| format!("{}: cannot read", mask_path.display()))?
            .to_luma8();
        let frame = Intrinsics::KITTI.scaled(w as f64, h as f64);
        for y in 0..h {
            for x in 0..w {
                let z = depth[y * w + x] as f64;
                if z <= 0.0 || moving.get_pixel(x as u32, y as u32)[0] > 127 {
                    continue;
                }
                let ray = [
                    (x as f64 - frame[0][2]) / frame[0][0],
                    (y as f64 - frame[1][2]) / frame[1][1],
                    1.0,
                ];
                separations.push(separation(&to_lookup, &cost_volume, ray, z));
            }
        }
    }
    if separations.is_empty() {
        bail!(
            "no static ground-truth pixel with a frame {stride} before it in {} frames",
            lines.len()
        );
    }
    separations.sort_by(f64::total_cmp);
    let quantile = |q: f64| separations[((separations.len() - 1) as f64 * q).round() as usize];
    let above = separations.iter().filter(|&&s| s > 1.0).count();
    Ok(Parallax {
        median_px: quantile(0.5),
        p90_px: quantile(0.9),
        share_above_1px: above as f64 / separations.len() as f64,
        frame_stride: stride,
        grid,
        pixels: separations.len(),
        frames,
        still_frames,
    })
}

/// How far apart (in pixels of the grid `cost_volume` projects onto) the point `ray * z` of the
/// current camera and the same point at [`DEPTH_ERROR`] times its depth land in the lookup
/// frame.
fn separation(to_lookup: &Mat4, cost_volume: &Mat4, ray: [f64; 3], z: f64) -> f64 {
    let project = |scale: f64| {
        let p: [f64; 3] = std::array::from_fn(|r| {
            (0..3)
                .map(|c| to_lookup[r][c] * ray[c] * z * scale)
                .sum::<f64>()
                + to_lookup[r][3]
        });
        let zc = p[2].max(1e-6);
        (
            cost_volume[0][0] * p[0] / zc + cost_volume[0][2],
            cost_volume[1][1] * p[1] / zc + cost_volume[1][2],
        )
    };
    let (a, b) = (project(1.0), project(DEPTH_ERROR));
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

/// The transform from camera `frame` to camera `lookup` of a sequence's camera-to-world poses:
/// inverse(lookup) * frame.
fn current_to_lookup(poses: &[Mat4], frame: i64, lookup: i64) -> Result<Mat4> {
    let (Some(current), Some(previous)) = (poses.get(frame as usize), poses.get(lookup as usize))
    else {
        bail!("no pose for frame {frame} or {lookup}");
    };
    Ok(mul(&invert_rigid(previous), current))
}
