//! The cost volume in standard ONNX operators: the plane points projected by MatMul, one
//! GridSample over every plane, the published edge mask, and the missing and confidence masks.

use super::builder::{attr_int, attr_ints, attr_string, Builder, DataType, Volume};
use crate::ops::cost_volume::BORDER;

impl Builder {
    /// The matching cost volume of `current` against `lookup` (layer-1 features `[B, C, h, w]`)
    /// for the plane depths `bins`, as the crate's kernel computes it for one lookup frame.
    pub(super) fn cost_volume(
        &mut self,
        current: &str,
        lookup: &str,
        pose: &str,
        k: &str,
        bins: &[f32],
        size: (usize, usize),
    ) -> Volume {
        // K at the cost volume's resolution: row 0 times w, row 1 times h.
        let (h, w) = size;
        let mut scale = vec![1.0f32; 16];
        scale[..4].fill(w as f32);
        scale[4..8].fill(h as f32);
        let s = self.constant("k_scale", &[1, 4, 4], scale);
        let kq = self.binary("Mul", k, &s);
        let cam = self.plane_points(&kq, bins, size);
        let (u, v) = self.projected(&kq, pose, &cam, size);
        let valid = self.sampled_inside(&u, &v, bins.len(), size);
        let diff = self.matching_cost(current, lookup, &u, &v, bins.len(), size);
        self.finished(&diff, &valid, bins)
    }

    /// The points of every plane in the current camera, `[B, D, 3, h*w]`: the rays
    /// invK·[x, y, 1] of the pixel centres (K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]) times
    /// each plane's depth.
    fn plane_points(&mut self, kq: &str, bins: &[f32], (h, w): (usize, usize)) -> String {
        let hw = h * w;
        let flat = self.reshape(kq, &[0, 16]);
        let [fx, skew, cx, fy, cy] = [0, 1, 2, 5, 6].map(|i| self.slice(&flat, 1, i, i + 1));
        let xs: Vec<f32> = (0..hw).map(|i| (i % w) as f32).collect();
        let ys: Vec<f32> = (0..hw).map(|i| (i / w) as f32).collect();
        let px = self.constant("pixel_x", &[1, hw], xs);
        let py = self.constant("pixel_y", &[1, hw], ys);
        let dy = self.binary("Sub", &py, &cy);
        let ry = self.binary("Div", &dy, &fy);
        let dx = self.binary("Sub", &px, &cx);
        let sk = self.binary("Mul", &skew, &ry);
        let dx = self.binary("Sub", &dx, &sk);
        let rx = self.binary("Div", &dx, &fx);
        let zero_rows = self.with_scalar("Mul", &rx, 0.0);
        let rz = self.with_scalar("Add", &zero_rows, 1.0);
        let [rx, ry, rz] = [&rx, &ry, &rz].map(|r| self.unsqueeze(r, &[1]));
        let rays = self.concat(&[&rx, &ry, &rz], 1); // [B, 3, hw]
        let rays = self.unsqueeze(&rays, &[1]); // [B, 1, 3, hw]
        let depths = self.constant("depth_bins", &[1, bins.len(), 1, 1], bins.to_vec());
        self.binary("Mul", &rays, &depths)
    }

    /// The plane points projected into the lookup frame by the top three rows of K·T, in
    /// GridSample's normalised coordinates (u, v), each `[B, D, 1, h*w]`.
    fn projected(
        &mut self,
        kq: &str,
        pose: &str,
        cam: &str,
        (h, w): (usize, usize),
    ) -> (String, String) {
        let kt = self.binary("MatMul", kq, pose);
        let p3 = self.slice(&kt, 1, 0, 3);
        let rot = self.slice(&p3, 2, 0, 3);
        let rot = self.unsqueeze(&rot, &[1]);
        let shift = self.slice(&p3, 2, 3, 4);
        let shift = self.unsqueeze(&shift, &[1]);
        let projected = self.binary("MatMul", &rot, cam);
        let projected = self.binary("Add", &projected, &shift); // [B, D, 3, hw]
        let [pxc, pyc, pzc] = [0, 1, 2].map(|i| self.slice(&projected, 2, i, i + 1));
        let z = self.with_scalar("Add", &pzc, 1e-7);
        let mut normalised = |p: &str, size: usize| {
            let q = self.binary("Div", p, &z);
            let q = self.with_scalar("Div", &q, (size - 1) as f32);
            let q = self.with_scalar("Sub", &q, 0.5);
            self.with_scalar("Mul", &q, 2.0)
        };
        (normalised(&pxc, w), normalised(&pyc, h))
    }

    /// Where a plane point counts, `[B, D, h, w]`: the published edge mask, the projection
    /// two pixels inside the lookup frame and the pixel two inside the current frame.
    fn sampled_inside(&mut self, u: &str, v: &str, d: usize, (h, w): (usize, usize)) -> String {
        let mut edge = |q: &str, extent: usize| {
            let e = self.with_scalar("Div", q, 2.0);
            let e = self.with_scalar("Add", &e, 0.5);
            let e = self.with_scalar("Mul", &e, (extent - 1) as f32);
            let lo = self.scalar(BORDER as f32);
            let hi = self.scalar((extent - BORDER) as f32);
            let above = self.binary("GreaterOrEqual", &e, &lo);
            let below = self.binary("LessOrEqual", &e, &hi);
            self.binary("And", &above, &below)
        };
        let inside_u = edge(u, w);
        let inside_v = edge(v, h);
        let inside = self.binary("And", &inside_u, &inside_v);
        let interior: Vec<f32> = (0..h * w)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let inner = (BORDER..w - BORDER).contains(&x) && (BORDER..h - BORDER).contains(&y);
                inner as u8 as f32
            })
            .collect();
        let interior = self.constant("interior", &[1, 1, 1, h * w], interior);
        let interior = self.with_scalar("Greater", &interior, 0.5);
        let valid = self.binary("And", &inside, &interior); // [B, D, 1, hw]
        self.reshape(&valid, &[0, d as i64, h as i64, w as i64])
    }

    /// The mean absolute feature difference of the lookup frame sampled at (u, v) and the
    /// current frame, `[B, D, h, w]`: one GridSample for every plane (the grid `[B, D*h, w, 2]`).
    fn matching_cost(
        &mut self,
        current: &str,
        lookup: &str,
        u: &str,
        v: &str,
        d: usize,
        (h, w): (usize, usize),
    ) -> String {
        let grid = self.concat(&[u, v], 2); // [B, D, 2, hw]
        let grid = self.node(
            "Transpose",
            &[&grid],
            vec![attr_ints("perm", &[0, 1, 3, 2])],
        );
        let grid = self.reshape(&grid, &[0, (d * h) as i64, w as i64, 2]);
        let mode = if self.opset >= 20 {
            "linear"
        } else {
            "bilinear"
        };
        let warped = self.node(
            "GridSample",
            &[lookup, &grid],
            vec![
                attr_string("mode", mode),
                attr_string("padding_mode", "zeros"),
                attr_int("align_corners", 1),
            ],
        ); // [B, C, D*h, w]
        let warped = self.reshape(&warped, &[0, 0, d as i64, h as i64, w as i64]);
        let current5 = self.unsqueeze(current, &[2]);
        let diff = self.binary("Sub", &warped, &current5);
        let diff = self.node("Abs", &[&diff], vec![]);
        self.reduce("ReduceMean", &diff, &[1], false)
    }

    /// The volume as the kernel finishes it: costs where the point counts, missing costs
    /// filled with the pixel's largest, zeroed where any plane is missing (the confidence
    /// mask), and the lowest-cost plane as disparity.
    fn finished(&mut self, diff: &str, valid: &str, bins: &[f32]) -> Volume {
        let zero = self.scalar(0.0);
        let positive = self.binary("Greater", diff, &zero);
        let hit = self.binary("And", valid, &positive);
        // The kernel's average over contributing frames: one frame, so diff / (1 + 1e-7).
        let averaged = self.with_scalar("Div", diff, 1.0f32 + 1e-7f32);
        let volume = self.node("Where", &[&hit, &averaged, &zero], vec![]);
        let missing = self.binary("Equal", &volume, &zero);
        let max = self.reduce("ReduceMax", &volume, &[1], true);
        let volume = self.node("Where", &[&missing, &max, &volume], vec![]);
        let float = || vec![attr_int("to", DataType::FLOAT as i64)];
        let missing = self.node("Cast", &[&missing], float());
        let count = self.reduce("ReduceSum", &missing, &[1], true);
        let confidence = self.binary("Equal", &count, &zero);
        let confidence = self.node("Cast", &[&confidence], float());
        let masked = self.binary("Mul", &volume, &confidence);
        // Zero costs count as 100, as in the kernel.
        let empty = self.binary("Equal", &volume, &zero);
        let hundred = self.scalar(100.0);
        let viz = self.node("Where", &[&empty, &hundred, &volume], vec![]);
        let argmin = self.node(
            "ArgMin",
            &[&viz],
            vec![attr_int("axis", 1), attr_int("keepdims", 1)],
        );
        let disparities: Vec<f32> = bins.iter().map(|b| 1.0 / b).collect();
        let table = self.constant("bin_disparity", &[bins.len()], disparities);
        let lowest_cost = self.node("Gather", &[&table, &argmin], vec![attr_int("axis", 0)]);
        Volume {
            masked,
            lowest_cost,
        }
    }
}
