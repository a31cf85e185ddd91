//! Camera geometry: back-projection, projection, axis-angle rotations and pose matrices.
//!
//! Poses are 4x4 matrices that map points of the current camera into another camera. Intrinsics
//! are 4x4 too (K padded with an identity row and column), as the published code keeps them.

use crate::error::ParseError;
use std::path::Path;

use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::IntrinsicsProblem;

/// A depth interval: the network's output range, or the cost volume's learned plane range.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DepthRange {
    /// The nearest depth.
    pub min: f64,
    /// The farthest depth.
    pub max: f64,
}

impl DepthRange {
    /// The range every published network maps its sigmoid output to.
    pub const OUTPUT: DepthRange = DepthRange {
        min: 0.1,
        max: 100.0,
    };

    /// The cost volume's range before training has learned one (the published trackers' start).
    pub const INITIAL_BINS: DepthRange = DepthRange {
        min: 0.1,
        max: 10.0,
    };

    /// Checks that the range is positive, finite and increasing, saying why not.
    pub fn check(&self) -> Result<(), ParseError> {
        let DepthRange { min, max } = *self;
        if min.is_finite() && max.is_finite() && min > 0.0 && min < max {
            Ok(())
        } else {
            Err(format!("must be finite with 0 < min < max (got {min}..{max})").into())
        }
    }

    /// Converts a sigmoid output to (scaled disparity, depth) in this range.
    ///
    /// # Shapes
    /// - `disp`: any; both outputs have its shape.
    pub fn disp_to_depth<const D: usize>(&self, disp: Tensor<D>) -> (Tensor<D>, Tensor<D>) {
        let (min_disp, max_disp) = (1.0 / self.max, 1.0 / self.min);
        let scaled = disp.mul_scalar(max_disp - min_disp).add_scalar(min_disp);
        let depth = scaled.clone().recip();
        (scaled, depth)
    }

    /// The sigmoid output whose depth ([`Self::disp_to_depth`]) is `depth`, clamped to the
    /// range.
    ///
    /// # Shapes
    /// - `depth`: any; the output has its shape.
    pub fn depth_to_disp<const D: usize>(&self, depth: Tensor<D>) -> Tensor<D> {
        let (min_disp, max_disp) = (1.0 / self.max, 1.0 / self.min);
        depth
            .recip()
            .sub_scalar(min_disp)
            .div_scalar(max_disp - min_disp)
            .clamp(0.0, 1.0)
    }
}

/// Rotation matrices from axis-angle vectors: Rodrigues' formula.
///
/// # Shapes
/// - `vec`: `[batch, 3]`
/// - output: `[batch, 4, 4]`
pub(crate) fn rot_from_axisangle(vec: Tensor<2>) -> Tensor<3> {
    let angle = vec.clone().powi_scalar(2).sum_dim(1).sqrt(); // (B,1)
    let axis = vec.div(angle.clone().add_scalar(1e-7));
    let (ca, sa) = (angle.clone().cos(), angle.sin());
    let c = ca.clone().neg().add_scalar(1.0);
    let comp = |i: usize| axis.clone().narrow(1, i, 1);
    let (x, y, z) = (comp(0), comp(1), comp(2));
    let (xs, ys, zs) = (
        x.clone() * sa.clone(),
        y.clone() * sa.clone(),
        z.clone() * sa,
    );
    let (xc, yc, zc) = (x.clone() * c.clone(), y.clone() * c.clone(), z.clone() * c);
    let (xyc, yzc, zxc) = (
        x.clone() * yc.clone(),
        y.clone() * zc.clone(),
        z.clone() * xc.clone(),
    );
    let zero = x.zeros_like();
    let one = zero.ones_like();
    let entries = vec![
        x * xc + ca.clone(),
        xyc.clone() - zs.clone(),
        zxc.clone() + ys.clone(),
        zero.clone(),
        xyc + zs,
        y * yc + ca.clone(),
        yzc.clone() - xs.clone(),
        zero.clone(),
        zxc - ys,
        yzc + xs,
        z * zc + ca,
        zero.clone(),
        zero.clone(),
        zero.clone(),
        zero,
        one,
    ];
    let batch = entries[0].dims()[0];
    Tensor::cat(entries, 1).reshape([batch, 4, 4])
}

/// Translation matrices from translation vectors.
///
/// # Shapes
/// - `t`: `[batch, 3]`
/// - output: `[batch, 4, 4]`
pub(crate) fn translation_matrix(t: Tensor<2>) -> Tensor<3> {
    let comp = |i: usize| t.clone().narrow(1, i, 1);
    let zero = comp(0).zeros_like();
    let one = zero.ones_like();
    let (o, z) = (|| one.clone(), || zero.clone());
    let entries = vec![
        o(),
        z(),
        z(),
        comp(0),
        z(),
        o(),
        z(),
        comp(1),
        z(),
        z(),
        o(),
        comp(2),
        z(),
        z(),
        z(),
        o(),
    ];
    let batch = zero.dims()[0];
    Tensor::cat(entries, 1).reshape([batch, 4, 4])
}

/// The 4x4 transform from the pose network's axis-angle and translation: T·R, or with
/// `invert` the inverse rigid transform R^T·T(-t).
///
/// # Shapes
/// - `axisangle`, `translation`: `[batch, 3]`
/// - output: `[batch, 4, 4]`
pub(crate) fn transformation_from_parameters(
    axisangle: Tensor<2>,
    translation: Tensor<2>,
    invert: bool,
) -> Tensor<3> {
    let r = rot_from_axisangle(axisangle);
    if invert {
        r.swap_dims(1, 2)
            .matmul(translation_matrix(translation.neg()))
    } else {
        translation_matrix(translation).matmul(r)
    }
}

/// The transforms from the current frame into each earlier frame, from the one into the frame
/// before it (`to_previous`) and each earlier frame's own link into the frame before that:
/// T(0 -> -k) = T(-(k-1) -> -k) · T(0 -> -(k-1)). Stops where `links` ends.
///
/// # Shapes
/// - `to_previous`, each link, each output: `[batch, 4, 4]`
pub fn chain_poses(
    to_previous: Tensor<3>,
    links: impl IntoIterator<Item = Tensor<3>>,
) -> Vec<Tensor<3>> {
    let mut chained = vec![to_previous];
    for link in links {
        let last = chained.last().expect("starts with one").clone();
        chained.push(link.matmul(last));
    }
    chained
}

/// Homogeneous camera points of pixel centres at the given depths.
///
/// # Shapes
/// - `depth`: `[batch, 1, height, width]`
/// - `inv_k`: `[batch, 4, 4]`
/// - output: `[batch, 4, height * width]`
pub fn backproject(depth: Tensor<4>, inv_k: Tensor<3>) -> Tensor<3> {
    let [batch, _, height, width] = depth.dims();
    let device = depth.device();
    let pix = pixel_grid(batch, height, width, &device);
    let rays = inv_k.narrow(1, 0, 3).narrow(2, 0, 3).matmul(pix); // (B,3,HW)
    let cam = depth.reshape([batch, 1, height * width]) * rays;
    Tensor::cat(
        vec![cam, Tensor::ones([batch, 1, height * width], &device)],
        1,
    )
}

/// Projects camera points by K·T into normalised sampling coordinates in [-1, 1]
/// (corner-aligned), as `grid_sample(align_corners=True)` reads them.
///
/// # Shapes
/// - `points`: `[batch, 4, height * width]`
/// - `k`, `t`: `[batch, 4, 4]`
/// - output: `[batch, height, width, 2]`
pub fn project(
    points: Tensor<3>,
    k: Tensor<3>,
    t: Tensor<3>,
    height: usize,
    width: usize,
) -> Tensor<4> {
    let [batch, _, _] = points.dims();
    let p = k.matmul(t).narrow(1, 0, 3);
    let cam = p.matmul(points); // (B,3,N)
    let z = cam.clone().narrow(1, 2, 1).add_scalar(1e-7);
    let xy = cam.narrow(1, 0, 2).div(z); // (B,2,N)
    let xy = xy.reshape([batch, 2, height, width]).permute([0, 2, 3, 1]);
    let scale = Tensor::<1>::from_data(
        TensorData::new(
            vec![1.0 / (width - 1) as f32, 1.0 / (height - 1) as f32],
            [2],
        ),
        &xy.device(),
    )
    .reshape([1, 1, 1, 2]);
    (xy * scale).sub_scalar(0.5).mul_scalar(2.0)
}

/// Pixel centres [x, y, 1] (B,3,H*W), row-major, built on the device (no upload per call).
fn pixel_grid(batch: usize, height: usize, width: usize, device: &Device) -> Tensor<3> {
    let xs = Tensor::<1, Int>::arange(0..width as i64, device)
        .float()
        .reshape([1, width])
        .repeat_dim(0, height)
        .reshape([1, height * width]);
    let ys = Tensor::<1, Int>::arange(0..height as i64, device)
        .float()
        .reshape([height, 1])
        .repeat_dim(1, width)
        .reshape([1, height * width]);
    Tensor::cat(vec![xs.clone(), ys, xs.ones_like()], 0)
        .unsqueeze_dim::<3>(0)
        .repeat_dim(0, batch)
}

/// A pinhole camera in pixels of a depth map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pinhole {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

impl Pinhole {
    /// The camera point of pixel (x, y) at `depth` (x right, y down, z forward).
    pub fn backproject(&self, x: usize, y: usize, depth: f64) -> [f64; 3] {
        [
            (x as f64 - self.cx) / self.fx * depth,
            (y as f64 - self.cy) / self.fy * depth,
            depth,
        ]
    }
}

/// The camera points of the pixels of a row-major depth map `width` wide whose depth lies in
/// (0, `max_depth`], each with its pixel (x, y).
pub fn point_cloud(
    depth: &[f32],
    width: usize,
    camera: &Pinhole,
    max_depth: f64,
) -> Vec<((usize, usize), [f32; 3])> {
    depth
        .iter()
        .enumerate()
        .filter(|(_, &d)| d as f64 > 0.0 && d as f64 <= max_depth)
        .map(|(i, &d)| {
            let (x, y) = (i % width, i / width);
            ((x, y), camera.backproject(x, y, d as f64).map(|v| v as f32))
        })
        .collect()
}

/// Camera intrinsics on the host: a 3x3 matrix normalised by image size (row 0 divided by the
/// width, row 1 by the height), as the published demo's JSON holds it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// The normalised 3x3 matrix.
    pub k: [[f64; 3]; 3],
}

impl Intrinsics {
    /// The fixed normalised KITTI intrinsics used by the published loaders.
    pub const KITTI: Intrinsics = Intrinsics {
        k: [[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]],
    };

    /// The largest normalised focal length accepted: a field of view of about 3 degrees (a
    /// focal length of 20 image widths); anything larger is taken for pixels.
    pub const MAX_FOCAL: f64 = 20.0;

    /// Checks that the matrix describes a camera: finite, a pinhole camera's shape, normalised
    /// by the image size (the published JSON's convention) and invertible.
    pub fn new(k: [[f64; 3]; 3]) -> Result<Self, IntrinsicsProblem> {
        Self::checked(k, None)
    }

    /// [`Self::new`] for the frames of `image_size` (width, height), whose errors then say what
    /// the matrix would be if its values were pixels of that image.
    pub fn for_image(k: [[f64; 3]; 3], image_size: (u32, u32)) -> Result<Self, IntrinsicsProblem> {
        Self::checked(k, Some(image_size))
    }

    fn checked(
        k: [[f64; 3]; 3],
        image_size: Option<(u32, u32)>,
    ) -> Result<Self, IntrinsicsProblem> {
        if k.iter().flatten().any(|v| !v.is_finite()) {
            return Err(IntrinsicsProblem::NonFinite);
        }
        if k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
            return Err(IntrinsicsProblem::NotACamera(k));
        }
        let (fx, fy, cx, cy) = (k[0][0], k[1][1], k[0][2], k[1][2]);
        let problem = if !(fx > 0.0 && fy > 0.0) {
            Some(format!(
                "the focal lengths fx = {fx}, fy = {fy} must be positive"
            ))
        } else if fx > Self::MAX_FOCAL || fy > Self::MAX_FOCAL {
            Some(format!("fx = {fx}, fy = {fy} look like pixels"))
        } else if !((0.0..=1.0).contains(&cx) && (0.0..=1.0).contains(&cy)) {
            Some(format!(
                "the principal point ({cx}, {cy}) lies outside the image"
            ))
        } else if k[0][1].abs() > fx {
            Some(format!("the skew {} is larger than fx = {fx}", k[0][1]))
        } else {
            None
        };
        if let Some(problem) = problem {
            let hint = match image_size {
                Some((w, h)) if fx > 1.0 && fy > 1.0 => {
                    let (w, h) = (w as f64, h as f64);
                    format!(
                        "; for this {w}x{h} image, dividing by its size gives [[{:.4}, {:.4}, \
                         {:.4}], [0, {:.4}, {:.4}], [0, 0, 1]]",
                        fx / w,
                        k[0][1] / w,
                        cx / w,
                        fy / h,
                        cy / h
                    )
                }
                _ => String::new(),
            };
            return Err(IntrinsicsProblem::NotNormalised {
                problem,
                max_focal: Self::MAX_FOCAL,
                hint,
            });
        }
        let intrinsics = Intrinsics { k };
        if invert4(intrinsics.scaled(1.0, 1.0)).is_none() {
            return Err(IntrinsicsProblem::Singular);
        }
        Ok(intrinsics)
    }

    /// The camera in pixels of an image `width` x `height`.
    pub fn pinhole(&self, width: usize, height: usize) -> Pinhole {
        let k = self.scaled(width as f64, height as f64);
        Pinhole {
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
        }
    }

    /// Parses the published demo's format: a 3x3 JSON array of arrays of numbers.
    pub fn from_json(text: &str) -> Result<Self, IntrinsicsProblem> {
        Self::new(Self::parse_json(text)?)
    }

    fn parse_json(text: &str) -> Result<[[f64; 3]; 3], IntrinsicsProblem> {
        // Editors on Windows start UTF-8 files with a byte-order mark.
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        serde_json::from_str(text).map_err(|e| IntrinsicsProblem::Parse(e.to_string()))
    }

    /// Reads [`Intrinsics::from_json`]'s format from a file.
    pub fn from_json_file(path: &Path) -> crate::Result<Self> {
        Self::read_file(path, None)
    }

    /// Reads the file for frames of `image_size` (width, height): see [`Self::for_image`].
    pub fn from_json_file_for_image(path: &Path, image_size: (u32, u32)) -> crate::Result<Self> {
        Self::read_file(path, Some(image_size))
    }

    fn read_file(path: &Path, image_size: Option<(u32, u32)>) -> crate::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| crate::Error::io(path, e))?;
        Self::parse_json(&text)
            .and_then(|k| Self::checked(k, image_size))
            .map_err(|problem| crate::Error::Intrinsics {
                path: Some(path.to_path_buf()),
                problem,
            })
    }

    /// The 4x4 K for an image of `width` x `height` pixels (rows 0 and 1 scaled).
    pub fn scaled(&self, width: f64, height: f64) -> [[f64; 4]; 4] {
        let mut m = [[0.0; 4]; 4];
        for (row, k) in m.iter_mut().zip(&self.k) {
            row[..3].copy_from_slice(k);
        }
        m[3][3] = 1.0;
        for v in &mut m[0] {
            *v *= width;
        }
        for v in &mut m[1] {
            *v *= height;
        }
        m
    }
}

/// Inverse of a 4x4 matrix by Gauss-Jordan elimination; `None` when it is singular.
pub fn invert4(m: [[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    let mut a = m;
    let mut inv = [[0.0; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..4 {
        let pivot = (col..4).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        inv.swap(col, pivot);
        let p = a[col][col];
        for c in 0..4 {
            a[col][c] /= p;
            inv[col][c] /= p;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                for c in 0..4 {
                    a[r][c] -= f * a[col][c];
                    inv[r][c] -= f * inv[col][c];
                }
            }
        }
    }
    inv.iter().flatten().all(|v| v.is_finite()).then_some(inv)
}

/// A batch of identical 4x4 matrices as a tensor.
///
/// # Shapes
/// - output: `[batch, 4, 4]`
pub fn matrix_tensor(m: &[[f64; 4]; 4], batch: usize, device: &Device) -> Tensor<3> {
    let data: Vec<f32> = m.iter().flatten().map(|&v| v as f32).collect();
    Tensor::<3>::from_data(TensorData::new(data, [1, 4, 4]), device).repeat_dim(0, batch)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev() -> Device {
        crate::DeviceSpec::Cpu.open().expect("the CPU")
    }

    fn vals<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn quarter_turn_about_z() {
        let v = Tensor::<2>::from_floats([[0.0, 0.0, std::f32::consts::FRAC_PI_2]], &dev());
        let r = vals(rot_from_axisangle(v));
        let want = [
            0., -1., 0., 0., 1., 0., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
        ];
        for (g, w) in r.iter().zip(want) {
            assert!((g - w).abs() < 1e-5, "{r:?}");
        }
    }

    #[test]
    fn inverted_transform_undoes_the_forward_one() {
        let a = Tensor::<2>::from_floats([[0.1, -0.2, 0.05]], &dev());
        let t = Tensor::<2>::from_floats([[0.3, 0.1, -1.2]], &dev());
        let fwd = transformation_from_parameters(a.clone(), t.clone(), false);
        let inv = transformation_from_parameters(a, t, true);
        let id = vals(fwd.matmul(inv));
        for (i, v) in id.iter().enumerate() {
            let want = if i % 5 == 0 { 1.0 } else { 0.0 };
            assert!((v - want).abs() < 1e-5, "{id:?}");
        }
    }

    #[test]
    fn backprojected_points_project_back_to_their_pixels() {
        let (h, w) = (6, 8);
        let k = Intrinsics::KITTI.scaled(w as f64, h as f64);
        let inv = invert4(k).unwrap();
        let depth = Tensor::<4>::full([1, 1, h, w], 7.5, &dev());
        let points = backproject(depth, matrix_tensor(&inv, 1, &dev()));
        let eye = matrix_tensor(
            &invert4([
                [1.0, 0., 0., 0.],
                [0., 1., 0., 0.],
                [0., 0., 1., 0.],
                [0., 0., 0., 1.],
            ])
            .unwrap(),
            1,
            &dev(),
        );
        let grid = vals(project(points, matrix_tensor(&k, 1, &dev()), eye, h, w));
        for y in 0..h {
            for x in 0..w {
                let i = 2 * (y * w + x);
                let gx = (grid[i] + 1.0) / 2.0 * (w - 1) as f32;
                let gy = (grid[i + 1] + 1.0) / 2.0 * (h - 1) as f32;
                assert!((gx - x as f32).abs() < 1e-4 && (gy - y as f32).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn disp_to_depth_spans_the_range() {
        let d = Tensor::<1>::from_floats([0.0, 1.0], &dev());
        let (_, depth) = DepthRange::OUTPUT.disp_to_depth(d);
        let v = vals(depth);
        assert!((v[0] - 100.0).abs() < 1e-3 && (v[1] - 0.1).abs() < 1e-6);
        let back = vals(
            DepthRange::OUTPUT
                .depth_to_disp(Tensor::<1>::from_floats([100.0, 0.1, 1.0, 1000.0], &dev())),
        );
        let (_, one) =
            DepthRange::OUTPUT.disp_to_depth(Tensor::<1>::from_floats([back[2]], &dev()));
        assert!(back[0].abs() < 1e-6 && (back[1] - 1.0).abs() < 1e-6 && back[3] == 0.0);
        assert!((vals(one)[0] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn intrinsics_files_are_checked() {
        assert_eq!(
            Intrinsics::from_json("[[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]").map(|i| i.k[0][2]),
            Ok(0.5)
        );
        assert!(matches!(
            Intrinsics::from_json("[[1, 0], [0, 1]]"),
            Err(IntrinsicsProblem::Parse(_))
        ));
        // A zero focal length (a singular matrix) is no camera.
        assert!(matches!(
            Intrinsics::from_json("[[0, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]"),
            Err(IntrinsicsProblem::NotNormalised { .. })
        ));
        assert_eq!(
            Intrinsics::new([[f64::NAN, 0., 0.5], [0., 1., 0.5], [0., 0., 1.]]),
            Err(IntrinsicsProblem::NonFinite)
        );
    }

    #[test]
    fn intrinsics_must_describe_a_normalised_camera() {
        let pixels = [[721.5, 0., 609.5], [0., 721.5, 172.8], [0., 0., 1.]];
        let err = Intrinsics::for_image(pixels, (1242, 375))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("look like pixels") && err.contains("[[0.5809"),
            "{err}"
        );
        let off = [[0.58, 0., 50.], [0., 1.92, -40.], [0., 0., 1.]];
        let err = Intrinsics::new(off).unwrap_err().to_string();
        assert!(err.contains("principal point"), "{err}");
        let huge = [[1e30, 0., 0.5], [0., 1e30, 0.5], [0., 0., 1.]];
        assert!(Intrinsics::new(huge).is_err());
        let projective = [[0.58, 0., 0.5], [0., 1.92, 0.5], [0.1, 0., 1.]];
        assert!(matches!(
            Intrinsics::new(projective),
            Err(IntrinsicsProblem::NotACamera(_))
        ));
        assert!(Intrinsics::new(Intrinsics::KITTI.k).is_ok());
    }

    #[test]
    fn singular_matrices_do_not_invert() {
        assert!(invert4([
            [1.0, 2., 0., 0.],
            [2., 4., 0., 0.],
            [0., 0., 1., 0.],
            [0., 0., 0., 1.]
        ])
        .is_none());
    }
}
