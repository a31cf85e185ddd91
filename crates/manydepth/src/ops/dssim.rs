//! The photometric loss's structural dissimilarity as one op.
//!
//! `(1 - SSIM) / 2` on 3x3 windows of reflection-padded images, clamped to [0, 1], per channel
//! (the published loss). Composed from burn's ops it is two pads, five average pools and about
//! twenty full-size elementwise tensors, each recorded for the backward pass. On flex this op
//! takes the five window moments as separable 3x3 box sums and the result from them in one
//! pass, and its backward pass recomputes them: the gradient reaches each input pixel from the
//! windows that contain it as `A + 2 x B_x + y C` (and the same with x and y swapped), where
//! `A`, `B`, `C` are the derivatives with respect to the windows' mean, mean square and mean
//! product, summed over those windows (box sums again). Other backends use the composed form.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::backend_extension;
use burn::backend::tensor::FloatTensor;
use burn::nn::pool::AvgPool2dConfig;
use burn::tensor::ops::PadMode;
use burn::tensor::Tensor;

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// Backends with a fused [`dssim`].
#[backend_extension(Autodiff, Flex: cfg(feature = "flex"))]
pub(crate) trait DssimBackend: burn::backend::Backend {
    /// See [`dssim`].
    fn dssim(x: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The gradients of [`dssim`] with respect to `x` and `y`, given the output's `grad`.
    fn dssim_backward(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// The structural dissimilarity `(1 - SSIM) / 2` of two images on 3x3 windows with reflection
/// padding, clamped to [0, 1], per channel.
///
/// # Shapes
/// - `x`, `y`: `[batch, channels, height, width]`, height and width at least 2
/// - output: `[batch, channels, height, width]`
pub fn dssim(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    {
        use burn::backend::Dispatch;
        let [_, _, h, w] = x.dims();
        if crate::device::is_flex(&x.device()) && h >= 2 && w >= 2 {
            return Tensor::from_dispatch(<Dispatch as DssimBackend>::dssim(
                x.into_dispatch(),
                y.into_dispatch(),
            ));
        }
    }
    composed(x, y)
}

fn composed(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    let pool = AvgPool2dConfig::new([3, 3]).with_strides([1, 1]).init();
    let x = x.pad((1, 1, 1, 1), PadMode::Reflect);
    let y = y.pad((1, 1, 1, 1), PadMode::Reflect);
    let mu_x = pool.forward(x.clone());
    let mu_y = pool.forward(y.clone());
    let sigma_x = pool.forward(x.clone() * x.clone()) - mu_x.clone() * mu_x.clone();
    let sigma_y = pool.forward(y.clone() * y.clone()) - mu_y.clone() * mu_y.clone();
    let sigma_xy = pool.forward(x * y) - mu_x.clone() * mu_y.clone();
    let n = (mu_x.clone() * mu_y.clone()).mul_scalar(2.0).add_scalar(C1)
        * sigma_xy.mul_scalar(2.0).add_scalar(C2);
    let d = (mu_x.clone() * mu_x + mu_y.clone() * mu_y).add_scalar(C1)
        * (sigma_x + sigma_y).add_scalar(C2);
    (n / d)
        .neg()
        .add_scalar(1.0)
        .div_scalar(2.0)
        .clamp(0.0, 1.0)
}

#[derive(Debug)]
struct DssimBackward;

impl<B: DssimBackend> Backward<B, 2> for DssimBackward {
    type State = (NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_y] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, y) = ops.state;
        let x: FloatTensor<B> = checkpointer.retrieve_node_output(x);
        let y: FloatTensor<B> = checkpointer.retrieve_node_output(y);
        let (grad_x, grad_y) = B::dssim_backward(x, y, grad);
        for (node, grad) in [(node_x, grad_x), (node_y, grad_y)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: DssimBackend, C: CheckpointStrategy> DssimBackend for Autodiff<B, C> {
    fn dssim(x: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
        match DssimBackward
            .prepare::<C>([x.node(), y.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&x), prep.checkpoint(&y));
                let out = B::dssim(x.into_primitive(), y.into_primitive());
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::dssim(x.into_primitive(), y.into_primitive()))
            }
        }
    }

    /// The gradients as constants: there is no second derivative.
    fn dssim_backward(
        x: FloatTensor<Self>,
        y: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let (grad_x, grad_y) = B::dssim_backward(
            x.into_primitive(),
            y.into_primitive(),
            grad.into_primitive(),
        );
        (
            FloatTensor::<Self>::new(grad_x),
            FloatTensor::<Self>::new(grad_y),
        )
    }
}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, TensorMetadata};
    use burn::tensor::TensorData;
    use rayon::prelude::*;

    use super::{DssimBackend, C1, C2};
    use crate::ops::{host_f32, reflect_index, wide};

    // Each plane's work runs in `wide`, and every function it calls is `#[inline(always)]`:
    // one left to the inliner would be built for the baseline vectors.

    /// One plane padded by one reflected pixel, as f64 for the moment sums.
    #[inline(always)]
    fn reflect_pad(plane: &[f32], h: usize, w: usize) -> Vec<f64> {
        let wp = w + 2;
        let mut out = Vec::with_capacity((h + 2) * wp);
        for py in 0..h + 2 {
            let row = &plane[reflect_index(py, h) * w..][..w];
            out.push(row[1] as f64);
            out.extend(row.iter().map(|&v| v as f64));
            out.push(row[w - 2] as f64);
        }
        out
    }

    /// The sums over every 3x3 window of a `height x width` plane: `(height - 2) x (width -
    /// 2)`, as a pass along the rows and one down the columns, so that each value is read a
    /// few times rather than nine.
    #[inline(always)]
    fn box_sums(plane: &[f64], height: usize, width: usize) -> Vec<f64> {
        let w = width - 2;
        let mut across = Vec::with_capacity(height * w);
        for row in plane.chunks_exact(width) {
            across.extend(row.windows(3).map(|three| three[0] + three[1] + three[2]));
        }
        let mut sums = Vec::with_capacity((height - 2) * w);
        for rows in across.windows(3 * w).step_by(w) {
            let (top, rest) = rows.split_at(w);
            let (middle, bottom) = rest.split_at(w);
            sums.extend(
                top.iter()
                    .zip(middle)
                    .zip(bottom)
                    .map(|((a, b), c)| a + b + c),
            );
        }
        sums
    }

    /// The elementwise product of two planes.
    #[inline(always)]
    fn times(a: &[f64], b: &[f64]) -> Vec<f64> {
        a.iter().zip(b).map(|(a, b)| a * b).collect()
    }

    /// The window moments and the pieces of SSIM at one pixel.
    struct Window {
        mx: f64,
        my: f64,
        /// The SSIM numerator's factors and the denominator's.
        n1: f64,
        n2: f64,
        d1: f64,
        d2: f64,
    }

    impl Window {
        /// From the window's sums of x, y, x², y² and xy.
        #[inline(always)]
        fn new([sx, sy, sxx, syy, sxy]: [f64; 5]) -> Self {
            const NINTH: f64 = 1.0 / 9.0;
            let (mx, my) = (sx * NINTH, sy * NINTH);
            let (vx, vy, cxy) = (
                sxx * NINTH - mx * mx,
                syy * NINTH - my * my,
                sxy * NINTH - mx * my,
            );
            Self {
                mx,
                my,
                n1: 2.0 * mx * my + C1,
                n2: 2.0 * cxy + C2,
                d1: mx * mx + my * my + C1,
                d2: vx + vy + C2,
            }
        }

        #[inline(always)]
        fn ssim(&self) -> f64 {
            self.n1 * self.n2 / (self.d1 * self.d2)
        }
    }

    /// The padded planes of one channel and the window sums of their moments.
    struct Moments {
        xp: Vec<f64>,
        yp: Vec<f64>,
        /// Per output pixel, the window sums of x, y, x², y² and xy.
        sums: [Vec<f64>; 5],
    }

    impl Moments {
        #[inline(always)]
        fn new(x: &[f32], y: &[f32], h: usize, w: usize) -> Self {
            let (xp, yp) = (reflect_pad(x, h, w), reflect_pad(y, h, w));
            let sums = [
                box_sums(&xp, h + 2, w + 2),
                box_sums(&yp, h + 2, w + 2),
                box_sums(&times(&xp, &xp), h + 2, w + 2),
                box_sums(&times(&yp, &yp), h + 2, w + 2),
                box_sums(&times(&xp, &yp), h + 2, w + 2),
            ];
            Self { xp, yp, sums }
        }

        /// The window sums along output row `row` of a plane `w` wide.
        #[inline(always)]
        fn row(&self, row: usize, w: usize) -> [&[f64]; 5] {
            self.sums.each_ref().map(|s| &s[row * w..][..w])
        }
    }

    /// The window at column `col` of a row of [`Moments::row`].
    #[inline(always)]
    fn window(sums: &[&[f64]; 5], col: usize) -> Window {
        Window::new(sums.map(|s| s[col]))
    }

    /// (1 - SSIM) / 2 before clamping.
    #[inline(always)]
    fn unclamped(ssim: f64) -> f64 {
        (1.0 - ssim) / 2.0
    }

    #[inline(always)]
    fn forward_plane(x: &[f32], y: &[f32], h: usize, w: usize) -> Vec<f32> {
        let moments = Moments::new(x, y, h, w);
        let mut out = vec![0f32; h * w];
        // Row by row, so that the pixel loop runs over slices of one length and vectorises.
        for (row, dst) in out.chunks_exact_mut(w).enumerate() {
            let sums = moments.row(row, w);
            for (col, d) in dst.iter_mut().enumerate() {
                *d = unclamped(window(&sums, col).ssim()).clamp(0.0, 1.0) as f32;
            }
        }
        out
    }

    #[inline(always)]
    fn backward_plane(
        x: &[f32],
        y: &[f32],
        grad: &[f32],
        h: usize,
        w: usize,
    ) -> (Vec<f32>, Vec<f32>) {
        let (wp, moments) = (w + 2, Moments::new(x, y, h, w));
        // Per output pixel, the loss's derivatives with respect to its window's mean of x and
        // of y, mean square (the same for x and y) and mean product, divided by the 9 pixels;
        // each plane bordered by two zeros, for the sums below.
        let (wz, mut coef) = (w + 4, [(); 4].map(|_| vec![0f64; (h + 4) * (w + 4)]));
        for (row, grad) in grad.chunks_exact(w).enumerate() {
            let sums = moments.row(row, w);
            let mut planes = coef.each_mut().map(|p| &mut p[(row + 2) * wz + 2..][..w]);
            for (col, &grad) in grad.iter().enumerate() {
                let win = window(&sums, col);
                let s = win.ssim();
                let v = unclamped(s);
                // d out / d SSIM: -1/2 inside the clamp (its bounds included, as burn's clamp).
                let g = if (0.0..=1.0).contains(&v) {
                    -0.5 * grad as f64
                } else {
                    0.0
                };
                let d = win.d1 * win.d2;
                let (dn, dd) = (win.n2 - win.n1, win.d2 - win.d1);
                let c = [
                    2.0 * (win.my * dn - win.mx * s * dd) / d,
                    2.0 * (win.mx * dn - win.my * s * dd) / d,
                    -s * win.d1 / d,
                    2.0 * win.n1 / d,
                ];
                for (plane, c) in planes.iter_mut().zip(c) {
                    plane[col] = g * c / 9.0;
                }
            }
        }
        // Each padded pixel collects the coefficients of the (up to 9) windows containing it:
        // the 3x3 sums of the zero-bordered planes.
        let [a_x, a_y, square, product] = coef.map(|plane| box_sums(&plane, h + 4, w + 4));
        // Each image's gradient from its own mean's coefficients, its values and the other's.
        let (xp, yp) = (&moments.xp, &moments.yp);
        let [gx, gy] = [(&a_x, xp, yp), (&a_y, yp, xp)].map(
            #[inline(always)]
            |(mean, own, other)| {
                let padded: Vec<f64> = (0..(h + 2) * wp)
                    .map(|i| mean[i] + 2.0 * own[i] * square[i] + other[i] * product[i])
                    .collect();
                fold(&padded, h, w)
            },
        );
        (gx, gy)
    }

    /// The gradient of [`reflect_pad`]: the padded plane's interior, with its border added
    /// onto the pixels it reflected.
    #[inline(always)]
    fn fold(gp: &[f64], h: usize, w: usize) -> Vec<f32> {
        let wp = w + 2;
        let mut g = vec![0f64; h * w];
        for py in 0..h + 2 {
            let (src, dst) = (
                &gp[py * wp..][..wp],
                &mut g[reflect_index(py, h) * w..][..w],
            );
            dst.iter_mut().zip(&src[1..=w]).for_each(|(d, v)| *d += v);
            dst[1] += src[0];
            dst[w - 2] += src[w + 1];
        }
        g.into_iter().map(|v| v as f32).collect()
    }

    impl DssimBackend for Flex {
        fn dssim(x: FloatTensor<Self>, y: FloatTensor<Self>) -> FloatTensor<Self> {
            let shape = x.shape();
            let [_, _, h, w] = shape.dims::<4>();
            let (x, y) = (host_f32(&x), host_f32(&y));
            let out: Vec<f32> = x
                .par_chunks_exact(h * w)
                .zip(y.par_chunks_exact(h * w))
                .flat_map_iter(|(x, y)| {
                    wide(
                        #[inline(always)]
                        || forward_plane(x, y, h, w),
                    )
                })
                .collect();
            FloatTensor::<Flex>::from_data(TensorData::new(out, shape))
        }

        fn dssim_backward(
            x: FloatTensor<Self>,
            y: FloatTensor<Self>,
            grad: FloatTensor<Self>,
        ) -> (FloatTensor<Self>, FloatTensor<Self>) {
            let shape = x.shape();
            let [_, _, h, w] = shape.dims::<4>();
            let (x, y, grad) = (host_f32(&x), host_f32(&y), host_f32(&grad));
            let parts: Vec<_> = x
                .par_chunks_exact(h * w)
                .zip(y.par_chunks_exact(h * w))
                .zip(grad.par_chunks_exact(h * w))
                .map(|((x, y), g)| {
                    wide(
                        #[inline(always)]
                        || backward_plane(x, y, g, h, w),
                    )
                })
                .collect();
            let (mut gx, mut gy) = (Vec::with_capacity(x.len()), Vec::with_capacity(x.len()));
            for (a, b) in parts {
                gx.extend_from_slice(&a);
                gy.extend_from_slice(&b);
            }
            (
                FloatTensor::<Flex>::from_data(TensorData::new(gx, shape.clone())),
                FloatTensor::<Flex>::from_data(TensorData::new(gy, shape)),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Tensor;

    use super::*;
    use crate::DeviceSpec;

    /// The output and the gradients of a fixed weighting of it, from images in [0, 1].
    fn run(op: impl Fn(Tensor<4>, Tensor<4>) -> Tensor<4>, dims: [usize; 4]) -> [Vec<f32>; 3] {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let n: usize = dims.iter().product();
        let values = |seed: u64| -> Vec<f32> {
            (0..n as u64)
                .map(|i| ((i * 2_654_435_761 + seed * 7919) % 1000) as f32 / 1000.0)
                .collect()
        };
        let image = |v: Vec<f32>| Tensor::<1>::from_floats(v.as_slice(), &device).reshape(dims);
        // y near x, so that SSIM is high on some windows and the clamp stays inactive there.
        let near: Vec<f32> = values(1)
            .iter()
            .zip(values(2))
            .map(|(a, b)| 0.7 * a + 0.3 * b)
            .collect();
        let x = image(values(1)).require_grad();
        let y = image(near).require_grad();
        let out = op(x.clone(), y.clone());
        let grads = (out.clone() * image(values(3))).sum().backward();
        let flat = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        [
            flat(out),
            flat(x.grad(&grads).unwrap()),
            flat(y.grad(&grads).unwrap()),
        ]
    }

    #[test]
    fn fused_matches_composed_forward_and_backward() {
        for dims in [[2, 3, 6, 7], [1, 1, 2, 9], [1, 2, 12, 5]] {
            let fused = run(dssim, dims);
            let reference = run(composed, dims);
            for (name, (a, b)) in ["output", "d x", "d y"]
                .iter()
                .zip(fused.iter().zip(&reference))
            {
                let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
                let diff = crate::ops::testing::max_abs_diff(a, b);
                assert!(diff <= 1e-4 * scale, "{name} {dims:?}: differs by {diff}");
            }
        }
    }
}
