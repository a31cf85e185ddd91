//! The 3x3, stride-1, size-keeping convolution as one op, with a zero border (ResNet's
//! convolutions) or a reflected one (the depth decoder's).
//!
//! Composed from burn's ops on flex this is an im2col convolution (a nine-fold copy of the
//! input, and for the weights' gradient a convolution with the output's size as kernel), which
//! for these shapes costs as much as the arithmetic. On flex it is nine matrix products
//! instead, each reading the padded planes at a fixed offset: with the output laid out at the
//! padded width, tap (ky, kx) of every output pixel is the padded input `ky * (W + 2) + kx`
//! elements further on, so no patch matrix is built. The two extra columns per row are computed
//! and dropped. The backward pass is the same nine products transposed; a reflected border's
//! gradient is folded back onto the pixels it copied, a zero border's dropped. Other backends
//! use burn's convolution.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Dispatch, TensorMetadata};
use burn::tensor::ops::{ConvOptions, PadMode};
use burn::tensor::{Shape, Slice, Tensor};

/// What lies beyond the image's edge for [`conv3x3`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Border {
    /// Zeros (`padding=1` in PyTorch).
    Zero,
    /// The image mirrored without repeating the edge pixel (`ReflectionPad2d(1)`).
    Reflect,
}

/// Backends that run [`conv3x3`].
#[backend_extension(Autodiff, Flex: cfg(feature = "flex"), Cube: cfg(feature = "cubecl"))]
pub trait Conv3x3Backend: burn::backend::Backend {
    /// See [`conv3x3`].
    fn conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        border: Border,
    ) -> FloatTensor<Self> {
        composed_forward::<Self>(x, weight, bias, border)
    }

    /// The gradients of [`conv3x3`] with respect to `x`, `weight` and `bias`, given the
    /// output's gradient `grad`.
    fn conv3x3_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        border: Border,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        composed_backward::<Self>(x, weight, grad, border)
    }
}

/// `conv2d(pad(x, 1), weight) + bias`: a 3x3 convolution that keeps the size.
///
/// # Shapes
/// - `x`: `[batch, c_in, height, width]`, height and width at least 2
/// - `weight`: `[c_out, c_in, 3, 3]`
/// - `bias`: `[c_out]`
/// - output: `[batch, c_out, height, width]`
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>, bias: Tensor<1>, border: Border) -> Tensor<4> {
    Tensor::from_dispatch(<Dispatch as Conv3x3Backend>::conv3x3(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        border,
    ))
}

const PAD: [(usize, usize); 4] = [(0, 0), (0, 0), (1, 1), (1, 1)];

/// The convolution burn runs on `x` padded as `border` says: reflection is padded first,
/// zeros by the convolution itself.
fn options(border: Border) -> ConvOptions<2> {
    let padding = match border {
        Border::Zero => 1,
        Border::Reflect => 0,
    };
    ConvOptions::new([1, 1], [padding, padding], [1, 1], 1)
}

fn padded_input<B: burn::backend::Backend>(x: FloatTensor<B>, border: Border) -> FloatTensor<B> {
    match border {
        Border::Zero => x,
        Border::Reflect => B::float_pad(x, &PAD, PadMode::Reflect),
    }
}

fn composed_forward<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: FloatTensor<B>,
    border: Border,
) -> FloatTensor<B> {
    B::conv2d(
        padded_input::<B>(x, border),
        weight,
        Some(bias),
        options(border),
    )
}

fn composed_backward<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    grad: FloatTensor<B>,
    border: Border,
) -> (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>) {
    let input = padded_input::<B>(x, border);
    let grad_input =
        B::conv2d_x_backward(input.clone(), weight.clone(), grad.clone(), options(border));
    let grad_weight = B::conv2d_weight_backward(input, weight, grad.clone(), options(border));
    let channels = grad.shape()[1];
    let grad_bias = B::float_reshape(
        B::float_sum_dim(B::float_sum_dim(B::float_sum_dim(grad, 0), 2), 3),
        Shape::new([channels]),
    );
    let grad_x = match border {
        Border::Zero => grad_input,
        Border::Reflect => fold_reflection::<B>(fold_reflection::<B>(grad_input, 2), 3),
    };
    (grad_x, grad_weight, grad_bias)
}

/// The gradient of one-pixel reflection padding along `dim`: the padded border's gradient is
/// added onto the pixels it copied (index 1 and size - 2) and the border removed.
fn fold_reflection<B: burn::backend::Backend>(grad: FloatTensor<B>, dim: usize) -> FloatTensor<B> {
    let shape = grad.shape();
    let size = shape[dim] - 2;
    let along = |start: usize, end: usize| -> Vec<Slice> {
        (0..shape.num_dims())
            .map(|d| {
                if d == dim {
                    Slice::from(start..end)
                } else {
                    Slice::from(0..shape[d])
                }
            })
            .collect()
    };
    let inner = B::float_slice(grad.clone(), &along(1, size + 1));
    let first = B::float_slice(grad.clone(), &along(0, 1));
    let last = B::float_slice(grad, &along(size + 1, size + 2));
    let mut target = along(1, 2);
    let near_start = B::float_add(B::float_slice(inner.clone(), &target), first);
    let inner = B::float_slice_assign(inner, &target, near_start);
    target[dim] = Slice::from(size - 2..size - 1);
    let near_end = B::float_add(B::float_slice(inner.clone(), &target), last);
    B::float_slice_assign(inner, &target, near_end)
}

#[derive(Debug)]
struct Conv3x3Backward;

impl<B: Conv3x3Backend> Backward<B, 3> for Conv3x3Backward {
    type State = (NodeId, NodeId, Border);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, weight, border) = ops.state;
        let x: FloatTensor<B> = checkpointer.retrieve_node_output(x);
        let weight: FloatTensor<B> = checkpointer.retrieve_node_output(weight);
        let (grad_x, grad_weight, grad_bias) = B::conv3x3_backward(x, weight, grad, border);
        for (node, grad) in [
            (node_x, grad_x),
            (node_weight, grad_weight),
            (node_bias, grad_bias),
        ] {
            if let Some(node) = node {
                grads.register::<B>(node.id, grad);
            }
        }
    }
}

impl<B: Conv3x3Backend, C: CheckpointStrategy> Conv3x3Backend for Autodiff<B, C> {
    fn conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        border: Border,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        match Conv3x3Backward
            .prepare::<C>(nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&x), prep.checkpoint(&weight), border);
                let out = B::conv3x3(
                    x.into_primitive(),
                    weight.into_primitive(),
                    bias.into_primitive(),
                    border,
                );
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv3x3(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
                border,
            )),
        }
    }
}

#[cfg(feature = "cubecl")]
impl Conv3x3Backend for burn::backend::Cube {}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, TensorMetadata};
    use burn::tensor::{DType, TensorData};
    use gemm::{gemm, Parallelism};
    use rayon::prelude::*;

    use super::{composed_backward, composed_forward, Border, Conv3x3Backend};
    use crate::ops::{host_f32, reflect_index};

    /// The sizes of one call; `padded_*` include the one-pixel border.
    #[derive(Debug, Clone, Copy)]
    struct Dims {
        batch: usize,
        c_in: usize,
        c_out: usize,
        height: usize,
        width: usize,
    }

    impl Dims {
        fn of(x: &FloatTensor<Flex>, weight: &FloatTensor<Flex>) -> Self {
            let [batch, c_in, height, width] = x.shape().dims::<4>();
            Self {
                batch,
                c_in,
                c_out: weight.shape()[0],
                height,
                width,
            }
        }
        fn padded_width(&self) -> usize {
            self.width + 2
        }
        fn padded_plane(&self) -> usize {
            (self.height + 2) * self.padded_width()
        }
        /// Output elements per channel at the padded width.
        fn wide_plane(&self) -> usize {
            self.height * self.padded_width()
        }
        /// Columns each product covers: the last row's two extra columns would read past the
        /// padded input, so they are left out.
        fn columns(&self) -> usize {
            self.wide_plane() - 2
        }
        /// Offset of tap `k` (row-major over the 3x3 kernel) into a padded plane.
        fn tap_offset(&self, k: usize) -> usize {
            (k / 3) * self.padded_width() + k % 3
        }
    }

    fn tensor(values: Vec<f32>, shape: [usize; 4]) -> FloatTensor<Flex> {
        FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
    }

    /// One image's planes padded by one pixel of `border`.
    fn pad(image: &[f32], d: &Dims, border: Border) -> Vec<f32> {
        let (h, w, wp) = (d.height, d.width, d.padded_width());
        let mut padded = vec![0f32; d.c_in * d.padded_plane()];
        for (plane, out) in image
            .chunks_exact(h * w)
            .zip(padded.chunks_exact_mut(d.padded_plane()))
        {
            match border {
                Border::Zero => {
                    for (y, row) in plane.chunks_exact(w).enumerate() {
                        let start = (y + 1) * wp + 1;
                        out[start..start + w].copy_from_slice(row);
                    }
                }
                Border::Reflect => {
                    for py in 0..h + 2 {
                        let y = reflect_index(py, h);
                        let row = &plane[y * w..(y + 1) * w];
                        let dst = &mut out[py * wp..(py + 1) * wp];
                        dst[1..=w].copy_from_slice(row);
                        dst[0] = row[1];
                        dst[w + 1] = row[w - 2];
                    }
                }
            }
        }
        padded
    }

    /// Threads for the products of one image: all of them when images are not spread over
    /// threads, none otherwise.
    fn inner_parallelism(d: &Dims) -> Parallelism {
        if d.batch < rayon::current_num_threads() {
            Parallelism::Rayon(0)
        } else {
            Parallelism::None
        }
    }

    /// `dst[m x n] += lhs[m x k] * rhs[k x n]`, each given as (pointer, row stride, column
    /// stride) in elements.
    ///
    /// # Safety
    /// Every addressed element must lie inside its buffer, and `dst` must not overlap the
    /// inputs.
    #[allow(clippy::too_many_arguments)]
    unsafe fn accumulate(
        (m, n, k): (usize, usize, usize),
        dst: (*mut f32, usize, usize),
        lhs: (*const f32, usize, usize),
        rhs: (*const f32, usize, usize),
        parallelism: Parallelism,
    ) {
        gemm(
            m,
            n,
            k,
            dst.0,
            dst.2 as isize,
            dst.1 as isize,
            true,
            lhs.0,
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0,
            rhs.2 as isize,
            rhs.1 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }

    fn forward_image(
        image: &[f32],
        weight: &[f32],
        bias: &[f32],
        d: &Dims,
        border: Border,
    ) -> Vec<f32> {
        let padded = pad(image, d, border);
        let (wide_plane, columns) = (d.wide_plane(), d.columns());
        let mut wide = vec![0f32; d.c_out * wide_plane];
        for (plane, b) in wide.chunks_exact_mut(wide_plane).zip(bias) {
            plane.fill(*b);
        }
        let parallelism = inner_parallelism(d);
        for k in 0..9 {
            let rhs = &padded[d.tap_offset(k)..];
            debug_assert!((d.c_in - 1) * d.padded_plane() + columns <= rhs.len());
            // SAFETY: rows of `wide` hold `wide_plane >= columns` elements; weight tap k of
            // (co, ci) is at co*c_in*9 + ci*9 + k < weight.len(); the last element read from
            // `rhs` is (c_in - 1) * padded_plane + columns - 1, inside it (asserted above).
            unsafe {
                accumulate(
                    (d.c_out, columns, d.c_in),
                    (wide.as_mut_ptr(), wide_plane, 1),
                    (weight.as_ptr().add(k), d.c_in * 9, 9),
                    (rhs.as_ptr(), d.padded_plane(), 1),
                    parallelism,
                );
            }
        }
        let (h, w, wp) = (d.height, d.width, d.padded_width());
        let mut out = Vec::with_capacity(d.c_out * h * w);
        for plane in wide.chunks_exact(wide_plane) {
            for row in plane.chunks_exact(wp) {
                out.extend_from_slice(&row[..w]);
            }
        }
        out
    }

    /// One image's gradients: (input, weight, bias).
    fn backward_image(
        image: &[f32],
        weight: &[f32],
        grad: &[f32],
        d: &Dims,
        border: Border,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let padded = pad(image, d, border);
        let (h, w, wp) = (d.height, d.width, d.padded_width());
        let (wide_plane, columns, padded_plane) = (d.wide_plane(), d.columns(), d.padded_plane());
        // The output gradient at the padded width, zero in the extra columns.
        let mut wide = vec![0f32; d.c_out * wide_plane];
        for (dst, src) in wide.chunks_exact_mut(wp).zip(grad.chunks_exact(w)) {
            dst[..w].copy_from_slice(src);
        }
        // Whole-plane sums cancel heavily: accumulate them in f64.
        let grad_bias = grad
            .chunks_exact(h * w)
            .map(|p| p.iter().map(|&v| v as f64).sum::<f64>() as f32)
            .collect();
        let mut grad_weight = vec![0f32; weight.len()];
        let mut grad_padded = vec![0f32; d.c_in * padded_plane];
        let parallelism = inner_parallelism(d);
        for k in 0..9 {
            let offset = d.tap_offset(k);
            // SAFETY: as in `forward_image`, every product stays inside `wide`, `padded`,
            // `grad_padded` (the same extent as `padded`) and the weights.
            unsafe {
                // dW_k[co, ci] += sum_j wide[co, j] * padded[ci, offset + j]
                accumulate(
                    (d.c_out, d.c_in, columns),
                    (grad_weight.as_mut_ptr().add(k), d.c_in * 9, 9),
                    (wide.as_ptr(), wide_plane, 1),
                    (padded.as_ptr().add(offset), 1, padded_plane),
                    parallelism,
                );
                // dpadded[ci, offset + j] += sum_co W_k[co, ci] * wide[co, j]
                accumulate(
                    (d.c_in, columns, d.c_out),
                    (grad_padded.as_mut_ptr().add(offset), padded_plane, 1),
                    (weight.as_ptr().add(k), 9, d.c_in * 9),
                    (wide.as_ptr(), wide_plane, 1),
                    parallelism,
                );
            }
        }
        let mut grad_x = vec![0f32; d.c_in * h * w];
        for (dst, src) in grad_x
            .chunks_exact_mut(h * w)
            .zip(grad_padded.chunks_exact(padded_plane))
        {
            match border {
                Border::Zero => {
                    for (y, row) in dst.chunks_exact_mut(w).enumerate() {
                        let start = (y + 1) * wp + 1;
                        row.copy_from_slice(&src[start..start + w]);
                    }
                }
                Border::Reflect => {
                    for py in 0..h + 2 {
                        let y = reflect_index(py, h);
                        for px in 0..wp {
                            dst[y * w + reflect_index(px, w)] += src[py * wp + px];
                        }
                    }
                }
            }
        }
        (grad_x, grad_weight, grad_bias)
    }

    /// Whether the fast path applies: f32 data and reflectable sizes.
    fn direct(x: &FloatTensor<Flex>, weight: &FloatTensor<Flex>) -> bool {
        let [_, _, h, w] = x.shape().dims::<4>();
        x.dtype() == DType::F32 && weight.dtype() == DType::F32 && h >= 2 && w >= 2
    }

    impl Conv3x3Backend for Flex {
        fn conv3x3(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            border: Border,
        ) -> FloatTensor<Self> {
            if !direct(&x, &weight) || bias.dtype() != DType::F32 {
                return composed_forward::<Self>(x, weight, bias, border);
            }
            let d = Dims::of(&x, &weight);
            let (x, weight, bias) = (host_f32(x), host_f32(weight), host_f32(bias));
            let image_len = d.c_in * d.height * d.width;
            let out: Vec<f32> = x
                .par_chunks_exact(image_len)
                .flat_map_iter(|image| forward_image(image, &weight, &bias, &d, border))
                .collect();
            tensor(out, [d.batch, d.c_out, d.height, d.width])
        }

        fn conv3x3_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            border: Border,
        ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
            if !direct(&x, &weight) || grad.dtype() != DType::F32 {
                return composed_backward::<Self>(x, weight, grad, border);
            }
            let d = Dims::of(&x, &weight);
            let (x, weight, grad) = (host_f32(x), host_f32(weight), host_f32(grad));
            let (image_len, grad_len) = (d.c_in * d.height * d.width, d.c_out * d.height * d.width);
            let parts: Vec<_> = x
                .par_chunks_exact(image_len)
                .zip(grad.par_chunks_exact(grad_len))
                .map(|(image, grad)| backward_image(image, &weight, grad, &d, border))
                .collect();
            let mut grad_x = Vec::with_capacity(x.len());
            let mut grad_weight = vec![0f32; weight.len()];
            let mut grad_bias = vec![0f32; d.c_out];
            for (gx, gw, gb) in parts {
                grad_x.extend_from_slice(&gx);
                grad_weight.iter_mut().zip(&gw).for_each(|(a, b)| *a += b);
                grad_bias.iter_mut().zip(&gb).for_each(|(a, b)| *a += b);
            }
            (
                tensor(grad_x, [d.batch, d.c_in, d.height, d.width]),
                tensor(grad_weight, [d.c_out, d.c_in, 3, 3]),
                FloatTensor::<Flex>::from_data(TensorData::new(grad_bias, [d.c_out])),
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::module::conv2d;
    use burn::tensor::Tensor;

    use super::*;
    use crate::DeviceSpec;

    /// Output and (x, weight, bias) gradients of `conv` for a fixed random output weighting.
    fn run(
        conv: impl Fn(Tensor<4>, Tensor<4>, Tensor<1>) -> Tensor<4>,
        [b, c_in, c_out, h, w]: [usize; 5],
    ) -> [Vec<f32>; 4] {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let seeded = |shape: Vec<usize>, seed: u64| {
            let n = shape.iter().product::<usize>();
            let values: Vec<f32> = (0..n)
                .map(|i| ((i as u64 * 2_654_435_761 + seed * 97) % 1000) as f32 / 500.0 - 1.0)
                .collect();
            Tensor::<1>::from_floats(values.as_slice(), &device)
        };
        let x = seeded(vec![b, c_in, h, w], 1)
            .reshape([b, c_in, h, w])
            .require_grad();
        let weight = seeded(vec![c_out, c_in, 3, 3], 2)
            .reshape([c_out, c_in, 3, 3])
            .require_grad();
        let bias = seeded(vec![c_out], 3).require_grad();
        let out = conv(x.clone(), weight.clone(), bias.clone());
        let weighting = seeded(vec![b, c_out, h, w], 4).reshape([b, c_out, h, w]);
        let grads = (out.clone() * weighting).sum().backward();
        let flat = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        [
            flat(out),
            flat(x.grad(&grads).unwrap()),
            flat(weight.grad(&grads).unwrap()),
            bias.grad(&grads)
                .unwrap()
                .into_data()
                .try_to_vec::<f32>()
                .unwrap(),
        ]
    }

    fn composed(border: Border) -> impl Fn(Tensor<4>, Tensor<4>, Tensor<1>) -> Tensor<4> {
        move |x, weight, bias| {
            let x = match border {
                Border::Zero => x.pad((1, 1, 1, 1), PadMode::Constant(0.0)),
                Border::Reflect => x.pad((1, 1, 1, 1), PadMode::Reflect),
            };
            conv2d(
                x,
                weight,
                Some(bias),
                ConvOptions::new([1, 1], [0, 0], [1, 1], 1),
            )
        }
    }

    #[test]
    fn matches_pad_then_conv_forward_and_backward() {
        for border in [Border::Zero, Border::Reflect] {
            for dims in [[1, 5, 4, 6, 7], [3, 2, 1, 2, 9], [4, 16, 8, 5, 3]] {
                let fast = run(|x, w, b| conv3x3(x, w, b, border), dims);
                let reference = run(composed(border), dims);
                for (name, (a, b)) in ["output", "d x", "d weight", "d bias"]
                    .iter()
                    .zip(fast.iter().zip(&reference))
                {
                    let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
                    let diff = a.iter().zip(b).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                    assert_eq!(a.len(), b.len(), "{name} {border:?} {dims:?}");
                    assert!(
                        diff <= 1e-5 * scale,
                        "{name} {border:?} {dims:?}: differs by {diff}"
                    );
                }
            }
        }
    }
}
