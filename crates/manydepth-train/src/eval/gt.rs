//! Ground truth: Velodyne scans projected into the camera, the improved KITTI ground truth,
//! and the compressed file of maps that `eval` reads.

use manydepth::ParseError;
use std::collections::HashMap;
use std::fs::File;
use std::path::Path;

use crate::transform::mul;
use manydepth_io::output::atomic_write_with;
use ndarray::Array2;
use ndarray_npy::{NpzReader, NpzWriter};

use crate::error::{Error, IoContext, Result};

/// A KITTI calibration file: `key: v1 v2 ...` per line.
pub fn read_calib(path: &Path) -> Result<HashMap<String, Vec<f64>>> {
    let text = std::fs::read_to_string(path).at(path)?;
    Ok(parse_calib(&text))
}

/// Parses calibration lines; lines that are not numbers (the calibration time) are skipped,
/// as are non-finite values' lines.
pub fn parse_calib(text: &str) -> HashMap<String, Vec<f64>> {
    text.lines()
        .filter_map(|l| {
            let (k, v) = l.split_once(':')?;
            let values: Result<Vec<f64>, _> = v.split_whitespace().map(str::parse).collect();
            values
                .ok()
                .filter(|v| !v.is_empty() && v.iter().all(|x| x.is_finite()))
                .map(|v| (k.trim().to_string(), v))
        })
        .collect()
}

fn entry<'a>(
    calib: &'a HashMap<String, Vec<f64>>,
    key: &str,
    len: usize,
    path: &Path,
) -> Result<&'a [f64]> {
    match calib.get(key) {
        Some(v) if v.len() == len => Ok(v),
        Some(v) => Err(Error::file(
            path,
            format!("'{key}' has {} values, expected {len}", v.len()),
        )),
        None => Err(Error::file(path, format!("no '{key}'"))),
    }
}

/// Projection from Velodyne points to rectified camera pixels: P_rect · R_rect · [R|T].
#[derive(Debug, Clone)]
pub struct VeloToImage {
    /// The top three rows of the projection.
    pub p: [[f64; 4]; 3],
    /// (height, width) of the rectified image.
    pub size: (usize, usize),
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
        if !s.iter().all(|&v| (1.0..=100_000.0).contains(&v)) {
            return Err(Error::file(
                &cam_path,
                format!("S_rect_0{camera} is not an image size: {s:?}"),
            ));
        }
        let full = mul(&mul(&p_rect, &rect), &velo2cam);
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
            if !(z.is_finite() && z != 0.0) {
                continue;
            }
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
    let bytes = std::fs::read(path).at(path)?;
    parse_velodyne(&bytes).map_err(|e| Error::file(path, e))
}

/// Parses Velodyne records; non-finite points are dropped.
pub fn parse_velodyne(bytes: &[u8]) -> Result<Vec<[f32; 3]>, ParseError> {
    if !bytes.len().is_multiple_of(16) {
        return Err(format!(
            "not a Velodyne scan ({} bytes is not a multiple of 16)",
            bytes.len()
        )
        .into());
    }
    let float = |b: &[u8]| f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    Ok(bytes
        .chunks_exact(16)
        .map(|c| [float(&c[0..4]), float(&c[4..8]), float(&c[8..12])])
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect())
}

/// Writes ground-truth maps as one compressed `.npz`, arrays `0000`, `0001`, ... in order.
pub fn write_gt(path: &Path, maps: &[Array2<f32>]) -> Result<()> {
    let failed = |e: String| Error::file(path, format!("cannot write: {e}"));
    atomic_write_with(path, |tmp| {
        let mut npz = NpzWriter::new_compressed(File::create(tmp).at(tmp)?);
        for (i, m) in maps.iter().enumerate() {
            npz.add_array(format!("{i:04}"), m)
                .map_err(|e| failed(e.to_string()))?;
        }
        npz.finish().map_err(|e| failed(e.to_string()))?;
        Ok(())
    })
}

/// Reads the maps `write_gt` wrote, in order.
pub fn read_gt(path: &Path) -> Result<Vec<Array2<f32>>> {
    let file = File::open(path).map_err(|e| {
        Error::file(
            path,
            format!("cannot open ground truth (run `manydepth export-gt` first): {e}"),
        )
    })?;
    parse_gt(file).map_err(|e| Error::file(path, e))
}

/// Reads ground-truth maps from an `.npz`: float32 2-D arrays in name order, finite, not
/// negative (0 = no ground truth), at least one.
pub fn parse_gt<R: std::io::Read + std::io::Seek>(
    reader: R,
) -> Result<Vec<Array2<f32>>, ParseError> {
    let mut npz = NpzReader::new(reader).map_err(|e| format!("not an .npz file: {e}"))?;
    let mut names = npz.names().map_err(|e| format!("unreadable: {e}"))?;
    names.sort();
    let maps: Vec<Array2<f32>> = names
        .iter()
        .map(|n| {
            npz.by_name(n)
                .map_err(|e| format!("array '{n}' is not a float32 2-D map: {e}"))
        })
        .collect::<Result<_, _>>()?;
    if maps.is_empty() {
        return Err("no ground-truth maps".into());
    }
    if let Some((i, _)) = maps
        .iter()
        .enumerate()
        .find(|(_, m)| m.iter().any(|v| !v.is_finite() || *v < 0.0))
    {
        return Err(format!("map {i} has negative or non-finite depths").into());
    }
    Ok(maps)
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
