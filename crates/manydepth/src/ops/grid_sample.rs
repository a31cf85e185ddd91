//! Bilinear sampling with border padding as one op.
//!
//! The photometric loss warps every source frame into the current one at four scales for two
//! networks: sixteen samplings of full-size images per training step. Composed from burn's ops
//! each is four gathers of index tensors repeated over the channels, a dozen elementwise tensors
//! and, backwards, four scatters. On flex this op computes each output pixel's corners and
//! weights once and applies them to every channel; its backward pass recomputes them. Other
//! backends use the composed form.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::backend_extension;
use burn::backend::tensor::FloatTensor;
use burn::tensor::Tensor;

/// Backends with a fused [`grid_sample_border`].
#[backend_extension(Autodiff, Flex: cfg(feature = "flex"))]
pub(crate) trait GridSampleBackend: burn::backend::Backend {
    /// See [`grid_sample_border`].
    fn grid_sample(image: FloatTensor<Self>, grid: FloatTensor<Self>) -> FloatTensor<Self>;

    /// The gradient of [`grid_sample_border`] with respect to `image`, given the output's `grad`.
    fn grid_sample_image_backward(
        image: FloatTensor<Self>,
        grid: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;

    /// The gradient of [`grid_sample_border`] with respect to `grid`, given the output's `grad`.
    fn grid_sample_grid_backward(
        image: FloatTensor<Self>,
        grid: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

/// Bilinear sampling of `image` at `grid` in [-1, 1] (corner-aligned), with border padding:
/// `grid_sample(padding_mode="border", align_corners=True)`.
///
/// Its gradients are PyTorch's: to the image through the four corner weights, to the grid
/// through the weights, and zero where a coordinate was clamped to the border.
///
/// # Shapes
/// - `image`: `[batch, channels, height, width]`
/// - `grid`: `[batch, h, w, 2]`
/// - output: `[batch, channels, h, w]`
pub fn grid_sample_border(image: Tensor<4>, grid: Tensor<4>) -> Tensor<4> {
    #[cfg(feature = "flex")]
    {
        use burn::backend::Dispatch;
        if crate::device::is_flex(&image.device()) {
            return Tensor::from_dispatch(<Dispatch as GridSampleBackend>::grid_sample(
                image.into_dispatch(),
                grid.into_dispatch(),
            ));
        }
    }
    composed(image, grid)
}

/// The same sampling written with gathers.
fn composed(image: Tensor<4>, grid: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = image.dims();
    let [_, gh, gw, _] = grid.dims();
    let n = gh * gw;
    let coord = |i: usize, size: usize| {
        let g = grid.clone().narrow(3, i, 1).reshape([b, n]);
        g.add_scalar(1.0)
            .mul_scalar((size - 1) as f64 / 2.0)
            .clamp(0.0, (size - 1) as f64)
    };
    let (ix, iy) = (coord(0, w), coord(1, h));
    let (x0, y0) = (ix.clone().floor().detach(), iy.clone().floor().detach());
    let (fx, fy) = (ix - x0.clone(), iy - y0.clone());
    let x1 = x0.clone().add_scalar(1.0).clamp_max((w - 1) as f64);
    let y1 = y0.clone().add_scalar(1.0).clamp_max((h - 1) as f64);
    let flat = image.reshape([b, c, h * w]);
    let corner = |x: Tensor<2>, y: Tensor<2>| {
        let idx = (y.mul_scalar(w as f64) + x)
            .int()
            .unsqueeze_dim::<3>(1)
            .repeat_dim(1, c);
        flat.clone().gather(2, idx)
    };
    let weight = |t: Tensor<2>| t.unsqueeze_dim::<3>(1);
    let (gx, gy) = (
        fx.clone().neg().add_scalar(1.0),
        fy.clone().neg().add_scalar(1.0),
    );
    let out = corner(x0.clone(), y0.clone()) * weight(gx.clone() * gy.clone())
        + corner(x1.clone(), y0) * weight(fx.clone() * gy)
        + corner(x0, y1.clone()) * weight(gx * fy.clone())
        + corner(x1, y1) * weight(fx * fy);
    out.reshape([b, c, gh, gw])
}

#[derive(Debug)]
struct GridSampleBackward;

impl<B: GridSampleBackend> Backward<B, 2> for GridSampleBackward {
    type State = (NodeId, NodeId);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_image, node_grid] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (image, grid) = ops.state;
        let image: FloatTensor<B> = checkpointer.retrieve_node_output(image);
        let grid: FloatTensor<B> = checkpointer.retrieve_node_output(grid);
        if let Some(node) = node_image {
            let g = B::grid_sample_image_backward(image.clone(), grid.clone(), grad.clone());
            grads.register::<B>(node.id, g);
        }
        if let Some(node) = node_grid {
            grads.register::<B>(node.id, B::grid_sample_grid_backward(image, grid, grad));
        }
    }
}

impl<B: GridSampleBackend, C: CheckpointStrategy> GridSampleBackend for Autodiff<B, C> {
    fn grid_sample(image: FloatTensor<Self>, grid: FloatTensor<Self>) -> FloatTensor<Self> {
        match GridSampleBackward
            .prepare::<C>([image.node(), grid.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&image), prep.checkpoint(&grid));
                let out = B::grid_sample(image.into_primitive(), grid.into_primitive());
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::grid_sample(
                image.into_primitive(),
                grid.into_primitive(),
            )),
        }
    }

    /// The gradient as a constant: there is no second derivative.
    fn grid_sample_image_backward(
        image: FloatTensor<Self>,
        grid: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        FloatTensor::<Self>::new(B::grid_sample_image_backward(
            image.into_primitive(),
            grid.into_primitive(),
            grad.into_primitive(),
        ))
    }

    /// The gradient as a constant: there is no second derivative.
    fn grid_sample_grid_backward(
        image: FloatTensor<Self>,
        grid: FloatTensor<Self>,
        grad: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        FloatTensor::<Self>::new(B::grid_sample_grid_backward(
            image.into_primitive(),
            grid.into_primitive(),
            grad.into_primitive(),
        ))
    }
}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, TensorMetadata};
    use burn::tensor::TensorData;
    use rayon::prelude::*;

    use super::GridSampleBackend;
    use crate::ops::{host_f32, wide};

    /// Output pixels per parallel task.
    const CHUNK: usize = 4096;

    /// One output pixel's four source pixels and their weights, and the slopes of the clamped
    /// source coordinates with respect to the grid's (zero where clamped).
    #[derive(Debug, Clone, Copy)]
    struct Corners {
        /// Plane indices of (x0, y0), (x1, y0), (x0, y1), (x1, y1).
        index: [usize; 4],
        /// Weights of those corners.
        weight: [f32; 4],
        /// Fractional offsets of the source point from (x0, y0).
        fraction: [f32; 2],
        /// d(source x) / d(grid x), d(source y) / d(grid y).
        slope: [f32; 2],
    }

    impl Corners {
        /// Along an axis of `size` pixels, for grid coordinate `g`: the two source indices, the
        /// fraction between them and the slope.
        #[inline(always)]
        fn axis(g: f32, size: usize) -> (usize, usize, f32, f32) {
            let scale = (size - 1) as f32 / 2.0;
            let raw = (g + 1.0) * scale;
            let max = (size - 1) as f32;
            let clamped = raw.clamp(0.0, max);
            let slope = if (0.0..=max).contains(&raw) {
                scale
            } else {
                0.0
            };
            let low = clamped.floor();
            let high = (low + 1.0).min(max);
            (low as usize, high as usize, clamped - low, slope)
        }

        #[inline(always)]
        fn at(gx: f32, gy: f32, h: usize, w: usize) -> Self {
            let (x0, x1, fx, sx) = Self::axis(gx, w);
            let (y0, y1, fy, sy) = Self::axis(gy, h);
            Self {
                index: [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1],
                weight: [
                    (1.0 - fx) * (1.0 - fy),
                    fx * (1.0 - fy),
                    (1.0 - fx) * fy,
                    fx * fy,
                ],
                fraction: [fx, fy],
                slope: [sx, sy],
            }
        }

        #[inline(always)]
        fn sample(&self, plane: &[f32]) -> f32 {
            (0..4).map(|k| plane[self.index[k]] * self.weight[k]).sum()
        }
    }

    /// Image `[batch, channels, h, w]` and grid `[batch, gh, gw, 2]` sizes.
    fn dims(image: &FloatTensor<Flex>, grid: &FloatTensor<Flex>) -> ([usize; 4], usize) {
        let [_, gh, gw, _] = grid.shape().dims::<4>();
        (image.shape().dims::<4>(), gh * gw)
    }

    impl GridSampleBackend for Flex {
        fn grid_sample(image: FloatTensor<Self>, grid: FloatTensor<Self>) -> FloatTensor<Self> {
            let ([b, c, h, w], n) = dims(&image, &grid);
            let [_, gh, gw, _] = grid.shape().dims::<4>();
            let (image, grid) = (host_f32(&image), host_f32(&grid));
            let mut out = vec![0f32; b * c * n];
            // Tasks are chunks of one image's output pixels; each writes its chunk of every
            // channel plane, so the planes are split per image first.
            out.par_chunks_mut(c * n).enumerate().for_each(|(i, out)| {
                wide(
                    #[inline(always)]
                    || {
                        let (img, grid) =
                            (&image[i * c * h * w..][..c * h * w], &grid[i * 2 * n..]);
                        let planes: Vec<&[f32]> = img.chunks_exact(h * w).collect();
                        let mut rows: Vec<&mut [f32]> = out.chunks_exact_mut(n).collect();
                        for p in 0..n {
                            let corners = Corners::at(grid[2 * p], grid[2 * p + 1], h, w);
                            for (row, plane) in rows.iter_mut().zip(&planes) {
                                row[p] = corners.sample(plane);
                            }
                        }
                    },
                )
            });
            FloatTensor::<Flex>::from_data(TensorData::new(out, [b, c, gh, gw]))
        }

        fn grid_sample_image_backward(
            image: FloatTensor<Self>,
            grid: FloatTensor<Self>,
            grad: FloatTensor<Self>,
        ) -> FloatTensor<Self> {
            let ([b, c, h, w], n) = dims(&image, &grid);
            let (grid, grad) = (host_f32(&grid), host_f32(&grad));
            let mut out = vec![0f32; b * c * h * w];
            // One task per (image, channel) plane: the scatter stays inside it.
            out.par_chunks_mut(h * w)
                .enumerate()
                .for_each(|(plane, out)| {
                    wide(
                        #[inline(always)]
                        || {
                            let grid = &grid[plane / c * 2 * n..][..2 * n];
                            let grad = &grad[plane * n..][..n];
                            for (p, g) in grad.iter().enumerate() {
                                let corners = Corners::at(grid[2 * p], grid[2 * p + 1], h, w);
                                for k in 0..4 {
                                    out[corners.index[k]] += g * corners.weight[k];
                                }
                            }
                        },
                    )
                });
            FloatTensor::<Flex>::from_data(TensorData::new(out, [b, c, h, w]))
        }

        fn grid_sample_grid_backward(
            image: FloatTensor<Self>,
            grid: FloatTensor<Self>,
            grad: FloatTensor<Self>,
        ) -> FloatTensor<Self> {
            let ([_, c, h, w], n) = dims(&image, &grid);
            let shape = grid.shape();
            let (image, grid, grad) = (host_f32(&image), host_f32(&grid), host_f32(&grad));
            let mut out = vec![0f32; grid.len()];
            out.par_chunks_mut(2 * CHUNK)
                .enumerate()
                .for_each(|(chunk, out)| {
                    wide(
                        #[inline(always)]
                        || {
                            for (q, d) in out.chunks_exact_mut(2).enumerate() {
                                let pixel = chunk * CHUNK + q;
                                let (i, p) = (pixel / n, pixel % n);
                                let corners =
                                    Corners::at(grid[2 * pixel], grid[2 * pixel + 1], h, w);
                                let [fx, fy] = corners.fraction;
                                let (mut dx, mut dy) = (0f32, 0f32);
                                for ch in 0..c {
                                    let plane = &image[(i * c + ch) * h * w..][..h * w];
                                    let v = corners.index.map(|k| plane[k]);
                                    let g = grad[(i * c + ch) * n + p];
                                    dx += g * ((v[1] - v[0]) * (1.0 - fy) + (v[3] - v[2]) * fy);
                                    dy += g * ((v[2] - v[0]) * (1.0 - fx) + (v[3] - v[1]) * fx);
                                }
                                d[0] = dx * corners.slope[0];
                                d[1] = dy * corners.slope[1];
                            }
                        },
                    )
                });
            FloatTensor::<Flex>::from_data(TensorData::new(out, shape))
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::Tensor;

    use super::*;
    use crate::ops::testing::{max_abs_diff, seeded};
    use crate::DeviceSpec;

    /// Output and (image, grid) gradients for a fixed output weighting.
    fn run(sample: fn(Tensor<4>, Tensor<4>) -> Tensor<4>) -> [Vec<f32>; 3] {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let (b, c, h, w, gh, gw) = (2, 3, 5, 7, 4, 6);
        let values = |n: usize, seed: u64, scale: f32| -> Vec<f32> {
            seeded(n, seed).into_iter().map(|v| v * scale).collect()
        };
        let image = Tensor::<1>::from_floats(values(b * c * h * w, 1, 1.0).as_slice(), &device)
            .reshape([b, c, h, w])
            .require_grad();
        // Beyond [-1, 1] in places, so that clamped coordinates are covered.
        let grid = Tensor::<1>::from_floats(values(b * gh * gw * 2, 2, 1.2).as_slice(), &device)
            .reshape([b, gh, gw, 2])
            .require_grad();
        let out = sample(image.clone(), grid.clone());
        let weighting =
            Tensor::<1>::from_floats(values(b * c * gh * gw, 3, 1.0).as_slice(), &device)
                .reshape([b, c, gh, gw]);
        let grads = (out.clone() * weighting).sum().backward();
        let flat = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        [
            flat(out),
            flat(image.grad(&grads).unwrap()),
            flat(grid.grad(&grads).unwrap()),
        ]
    }

    #[test]
    fn matches_the_composed_sampling_forward_and_backward() {
        let (fused, reference) = (run(grid_sample_border), run(composed));
        for (name, (a, b)) in ["output", "d image", "d grid"]
            .iter()
            .zip(fused.iter().zip(&reference))
        {
            let diff = max_abs_diff(a, b);
            assert!(diff < 1e-5, "{name}: differs by {diff}");
        }
    }
}
