//! 4x4 transforms on the host, row-major, in f64: camera poses (ground truth, odometry) and
//! calibration chains. The network's own maths is in tensors (`manydepth::geometry`).

/// A 4x4 matrix, row-major.
pub type Mat4 = [[f64; 4]; 4];

/// The transform that leaves points where they are.
pub const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// The product `a · b`.
pub fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    std::array::from_fn(|r| std::array::from_fn(|c| (0..4).map(|i| a[r][i] * b[i][c]).sum()))
}

/// Inverse of a rigid transform (a rotation and a translation): [Rᵀ | -Rᵀt].
pub fn invert_rigid(m: &Mat4) -> Mat4 {
    let mut inv = [[0.0; 4]; 4];
    for r in 0..3 {
        for c in 0..3 {
            inv[r][c] = m[c][r];
        }
        inv[r][3] = -(0..3).map(|i| m[i][r] * m[i][3]).sum::<f64>();
    }
    inv[3][3] = 1.0;
    inv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rigid_transform_times_its_inverse_is_the_identity() {
        let (s, c) = 0.3f64.sin_cos();
        let m = [
            [c, -s, 0.0, 1.5],
            [s, c, 0.0, -2.0],
            [0.0, 0.0, 1.0, 0.25],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let p = mul(&m, &invert_rigid(&m));
        for (r, row) in p.iter().enumerate() {
            for (k, v) in row.iter().enumerate() {
                assert!((v - IDENTITY[r][k]).abs() < 1e-12, "{p:?}");
            }
        }
        assert_eq!(mul(&IDENTITY, &m), m);
    }
}
