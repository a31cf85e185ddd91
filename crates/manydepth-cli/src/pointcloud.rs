//! Coloured point clouds from depth maps, and metric scale from the camera's height.

use image::RgbImage;

use manydepth::geometry::{point_cloud, Pinhole};

/// The pixels with depth in (0, max_depth] as a binary PLY (x, y, z, red, green, blue) that
/// MeshLab and CloudCompare open, and their count. `colors` has the depth map's size.
pub fn ply_bytes(
    depth: &[f32],
    width: usize,
    camera: &Pinhole,
    colors: &RgbImage,
    max_depth: f64,
) -> (Vec<u8>, usize) {
    let points = point_cloud(depth, width, camera, max_depth);
    let count = points.len();
    let mut body = Vec::with_capacity(count * 15);
    for ((x, y), point) in points {
        for v in point {
            body.extend_from_slice(&v.to_le_bytes());
        }
        body.extend_from_slice(&colors.get_pixel(x as u32, y as u32).0);
    }
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment manydepth-rs\nelement vertex {count}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    .into_bytes();
    out.extend_from_slice(&body);
    (out, count)
}

/// The factor that makes the ground below the camera lie `camera_height` under it.
///
/// Fits a plane robustly (RANSAC, then least squares on its inliers) to the points of the lower
/// third of the image, keeps it only if it is roughly horizontal (its normal within ~25 degrees
/// of the camera's y axis), and compares its distance from the camera centre with the height.
pub fn ground_plane_scale(
    depth: &[f32],
    width: usize,
    camera: &Pinhole,
    camera_height: f64,
) -> Option<f64> {
    let height = depth.len() / width;
    let points: Vec<[f64; 3]> = (height * 2 / 3..height)
        .flat_map(|y| (width / 6..width * 5 / 6).map(move |x| (x, y)))
        .filter_map(|(x, y)| {
            let d = depth[y * width + x] as f64;
            (d.is_finite() && d > 0.0).then(|| camera.backproject(x, y, d))
        })
        .collect();
    if points.len() < 30 {
        return None;
    }
    let median_z = {
        let mut z: Vec<f64> = points.iter().map(|p| p[2]).collect();
        z.sort_by(f64::total_cmp);
        z[z.len() / 2]
    };
    let tol = 0.02 * median_z;
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut next = |n: usize| {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng % n as u64) as usize
    };
    let mut best: Option<([f64; 3], f64, usize)> = None;
    for _ in 0..200 {
        let (a, b, c) = (
            points[next(points.len())],
            points[next(points.len())],
            points[next(points.len())],
        );
        let Some((n, d)) = plane_through(a, b, c) else {
            continue;
        };
        if n[1].abs() < 0.9 {
            continue;
        }
        let inliers = points
            .iter()
            .filter(|p| (dot(n, **p) + d).abs() < tol)
            .count();
        if best.is_none_or(|(_, _, k)| inliers > k) {
            best = Some((n, d, inliers));
        }
    }
    let (n, d, _) = best?;
    let inliers: Vec<[f64; 3]> = points
        .iter()
        .copied()
        .filter(|p| (dot(n, *p) + d).abs() < tol)
        .collect();
    let (n, d) = fit_plane(&inliers).unwrap_or((n, d));
    let distance = d.abs();
    (n[1].abs() >= 0.9 && distance > 1e-9).then(|| camera_height / distance)
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// The unit normal n and offset d of the plane n·p + d = 0 through three points.
fn plane_through(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> Option<([f64; 3], f64)> {
    let n = cross(sub(b, a), sub(c, a));
    let len = dot(n, n).sqrt();
    (len > 1e-12).then(|| {
        let n = n.map(|v| v / len);
        (n, -dot(n, a))
    })
}

/// Least-squares plane y = a·x + b·z + c through the points, as (unit normal, offset).
fn fit_plane(points: &[[f64; 3]]) -> Option<([f64; 3], f64)> {
    // Normal equations of [x z 1]·[a b c]^T = y.
    let mut m = [[0.0; 3]; 3];
    let mut r = [0.0; 3];
    for p in points {
        let row = [p[0], p[2], 1.0];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += row[i] * row[j];
            }
            r[i] += row[i] * p[1];
        }
    }
    let det = |m: &[[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let dm = det(&m);
    if dm.abs() < 1e-12 {
        return None;
    }
    // Cramer's rule.
    let solve = |k: usize| {
        let mut mk = m;
        for i in 0..3 {
            mk[i][k] = r[i];
        }
        det(&mk) / dm
    };
    let (a, b, c) = (solve(0), solve(1), solve(2));
    // a·x - y + b·z + c = 0
    let n = [a, -1.0, b];
    let len = dot(n, n).sqrt();
    Some((n.map(|v| v / len), c / len))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The depth map of a flat road `h` below a KITTI-like camera (sky: no depth).
    fn road(h: f64, width: usize, height: usize, camera: &Pinhole) -> Vec<f32> {
        (0..width * height)
            .map(|i| {
                let y = (i / width) as f64;
                let ray_y = (y - camera.cy) / camera.fy;
                if ray_y > 1e-3 {
                    (h / ray_y) as f32
                } else {
                    0.0
                }
            })
            .collect()
    }

    #[test]
    fn camera_height_recovers_the_scale_of_a_road() {
        let camera = Pinhole {
            fx: 371.2,
            fy: 368.6,
            cx: 320.0,
            cy: 96.0,
        };
        let (w, h) = (640, 192);
        // The network sees the road 1.65 / 3 below: the true scale is 3.
        let depth = road(1.65 / 3.0, w, h, &camera);
        let scale = ground_plane_scale(&depth, w, &camera, 1.65).expect("a road is found");
        assert!((scale - 3.0).abs() < 1e-3, "scale {scale}");
    }

    #[test]
    fn ply_has_a_header_and_one_record_per_point() {
        let camera = Pinhole {
            fx: 2.0,
            fy: 2.0,
            cx: 1.0,
            cy: 1.0,
        };
        let colors = RgbImage::new(2, 2);
        let (bytes, n) = ply_bytes(&[1.0, 2.0, 0.0, 200.0], 2, &camera, &colors, 80.0);
        assert_eq!(n, 2);
        let header_end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        assert!(String::from_utf8_lossy(&bytes[..header_end]).contains("element vertex 2"));
        assert_eq!(bytes.len() - header_end, 2 * 15);
    }
}
