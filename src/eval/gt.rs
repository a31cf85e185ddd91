//! Ground truth: Velodyne scans projected into the camera, the improved KITTI ground truth,
//! and the compressed file of maps that `eval` reads.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;

use anyhow::{bail, Context, Result};
use ndarray::Array2;
use ndarray_npy::{NpzReader, NpzWriter};

use crate::util::atomic_write_with;

/// A KITTI calibration file: `key: v1 v2 ...` per line; lines that are not numbers (the
/// calibration time) are skipped.
pub fn read_calib(path: &Path) -> Result<HashMap<String, Vec<f64>>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read calibration", path.display()))?;
    Ok(text
        .lines()
        .filter_map(|l| {
            let (k, v) = l.split_once(':')?;
            let values: Result<Vec<f64>, _> = v.split_whitespace().map(str::parse).collect();
            values
                .ok()
                .filter(|v| !v.is_empty())
                .map(|v| (k.trim().to_string(), v))
        })
        .collect())
}

fn entry<'a>(
    calib: &'a HashMap<String, Vec<f64>>,
    key: &str,
    len: usize,
    path: &Path,
) -> Result<&'a [f64]> {
    match calib.get(key) {
        Some(v) if v.len() == len => Ok(v),
        Some(v) => bail!(
            "{}: '{key}' has {} values, expected {len}",
            path.display(),
            v.len()
        ),
        None => bail!("{}: no '{key}'", path.display()),
    }
}

/// Projection from Velodyne points to rectified camera pixels: P_rect · R_rect · [R|T].
#[derive(Debug, Clone)]
pub struct VeloToImage {
    pub p: [[f64; 4]; 3],
    /// (height, width) of the rectified image.
    pub size: (usize, usize),
}

fn mat4_mul(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    std::array::from_fn(|r| std::array::from_fn(|c| (0..4).map(|i| a[r][i] * b[i][c]).sum()))
}

impl VeloToImage {
    /// From a date's `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt`, for camera 2 or 3.
    pub fn from_calib_dir(dir: &Path, camera: u8) -> Result<Self> {
        let cam_path = dir.join("calib_cam_to_cam.txt");
        let velo_path = dir.join("calib_velo_to_cam.txt");
        let cam = read_calib(&cam_path)?;
        let velo = read_calib(&velo_path)?;
        let r = entry(&velo, "R", 9, &velo_path)?;
        let t = entry(&velo, "T", 3, &velo_path)?;
        let mut velo2cam = [[0.0; 4]; 4];
        for i in 0..3 {
            velo2cam[i][..3].copy_from_slice(&r[i * 3..i * 3 + 3]);
            velo2cam[i][3] = t[i];
        }
        velo2cam[3][3] = 1.0;
        let rr = entry(&cam, "R_rect_00", 9, &cam_path)?;
        let mut rect = [[0.0; 4]; 4];
        for i in 0..3 {
            rect[i][..3].copy_from_slice(&rr[i * 3..i * 3 + 3]);
        }
        rect[3][3] = 1.0;
        let pr = entry(&cam, &format!("P_rect_0{camera}"), 12, &cam_path)?;
        let mut p_rect = [[0.0; 4]; 4];
        for i in 0..3 {
            p_rect[i].copy_from_slice(&pr[i * 4..i * 4 + 4]);
        }
        let s = entry(&cam, &format!("S_rect_0{camera}"), 2, &cam_path)?;
        let full = mat4_mul(&mat4_mul(&p_rect, &rect), &velo2cam);
        Ok(Self {
            p: [full[0], full[1], full[2]],
            size: (s[1] as usize, s[0] as usize),
        })
    }

    /// A sparse depth map (h*w, row-major, 0 = none) of Velodyne points (x, y, z), keeping the
    /// nearest return per pixel. Depth is the Velodyne x (forward) distance, as the published
    /// export uses; pixel coordinates are rounded half to even, then shifted by one, as numpy does.
    pub fn depth_map(&self, points: &[[f32; 3]]) -> Vec<f32> {
        let (h, w) = self.size;
        let mut depth = vec![0f32; h * w];
        for pt in points.iter().filter(|p| p[0] >= 0.0) {
            let v = [pt[0] as f64, pt[1] as f64, pt[2] as f64, 1.0];
            let row = |r: usize| (0..4).map(|i| self.p[r][i] * v[i]).sum::<f64>();
            let z = row(2);
            let x = (row(0) / z).round_ties_even() - 1.0;
            let y = (row(1) / z).round_ties_even() - 1.0;
            if x < 0.0 || y < 0.0 || x >= w as f64 || y >= h as f64 {
                continue;
            }
            let d = &mut depth[y as usize * w + x as usize];
            let value = pt[0].max(0.0);
            if *d == 0.0 || value < *d {
                *d = value;
            }
        }
        depth
    }
}

/// A Velodyne scan: float32 (x, y, z, reflectance) records.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("{}: cannot read Velodyne scan", path.display()))?;
    if bytes.len() % 16 != 0 {
        bail!(
            "{}: not a Velodyne scan ({} bytes is not a multiple of 16)",
            path.display(),
            bytes.len()
        );
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            std::array::from_fn(|i| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap()))
        })
        .collect())
}

/// A 16-bit depth PNG (metres x 256, 0 = none) as (height, width, metres).
pub fn read_depth_png(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let img =
        image::open(path).with_context(|| format!("{}: cannot read depth PNG", path.display()))?;
    let img = match img {
        image::DynamicImage::ImageLuma16(i) => i,
        _ => bail!("{}: not a 16-bit grayscale depth PNG", path.display()),
    };
    let (w, h) = img.dimensions();
    Ok((
        h as usize,
        w as usize,
        img.pixels().map(|p| p[0] as f32 / 256.0).collect(),
    ))
}

/// Writes ground-truth maps as one compressed `.npz`, arrays `0000`, `0001`, ... in order.
pub fn write_gt(path: &Path, maps: &[Array2<f32>]) -> Result<()> {
    atomic_write_with(path, |tmp| {
        let mut npz = NpzWriter::new_compressed(File::create(tmp)?);
        for (i, m) in maps.iter().enumerate() {
            npz.add_array(format!("{i:04}"), m)?;
        }
        npz.finish()?;
        Ok(())
    })
}

/// Reads the maps `write_gt` wrote, in order.
pub fn read_gt(path: &Path) -> Result<Vec<Array2<f32>>> {
    let file = File::open(path).with_context(|| {
        format!(
            "{}: cannot open ground truth (run `manydepth export-gt` first)",
            path.display()
        )
    })?;
    let mut npz =
        NpzReader::new(file).with_context(|| format!("{}: not an .npz file", path.display()))?;
    let mut names = npz
        .names()
        .with_context(|| format!("{}: unreadable", path.display()))?;
    names.sort();
    names
        .iter()
        .map(|n| {
            npz.by_name(n).with_context(|| {
                format!("{}: array '{n}' is not a float32 2-D map", path.display())
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_map_keeps_the_nearest_return_per_pixel() {
        // An identity-like projection: pixel = (y/x*100 + 50, z/x*100 + 50) + 1.
        let proj = VeloToImage {
            p: [
                [51.0, 100.0, 0.0, 0.0],
                [51.0, 0.0, 100.0, 0.0],
                [1.0, 0.0, 0.0, 0.0],
            ],
            size: (100, 100),
        };
        let points = [
            [10.0, 0.0, 0.0],
            [5.0, 0.0, 0.0],
            [8.0, 2.0, 0.0],
            [-3.0, 0.0, 0.0],
        ];
        let d = proj.depth_map(&points);
        assert_eq!(
            d[50 * 100 + 50],
            5.0,
            "the nearer of two returns on one pixel"
        );
        assert_eq!(d[50 * 100 + 75], 8.0);
        assert_eq!(
            d.iter().filter(|&&v| v > 0.0).count(),
            2,
            "points behind are dropped"
        );
    }
}
