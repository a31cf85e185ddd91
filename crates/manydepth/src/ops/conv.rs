//! 2D convolution as one op with its own backward pass, for two reasons.
//!
//! Speed on flex: the 3x3, stride-1, size-keeping convolutions (ResNet's with a zero border, the
//! depth decoder's with a reflected one) composed from burn's ops are an im2col convolution (a
//! nine-fold copy of the input, and for the weights' gradient a convolution with the output's
//! size as kernel), which for these shapes costs as much as the arithmetic. On flex they are
//! nine matrix products instead, each reading the padded planes at a fixed offset: with the
//! output laid out at the padded width, tap (ky, kx) of every output pixel is the padded input
//! `ky * (W + 2) + kx` elements further on, so no patch matrix is built. The two extra columns
//! per row are computed and dropped. The backward pass is the same nine products transposed; a
//! reflected border's gradient is folded back onto the pixels it copied, a zero border's dropped.
//! Other shapes use burn's convolution.
//!
//! Correctness on the CubeCL backends: burn 0.22.1's weight gradient there is wrong once the
//! output plane exceeds about 20 000 pixels (30% off at 96x320, exact at 64x320, on wgpu), which
//! the depth decoder's last layers and the stems reach at 320x96 and 640x192. There the weights'
//! gradient is one batched product per kernel tap of the output's gradient with the input
//! window that tap reads; burn's convolution gives the output and the input's gradient.

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Dispatch, TensorMetadata};
use burn::tensor::ops::{ConvOptions, PadMode};
use burn::tensor::{Shape, Slice, Tensor};

/// What lies beyond the image's edge for [`conv`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Border {
    /// Zeros (`padding=p` in PyTorch).
    Zero,
    /// The image mirrored without repeating the edge pixel (`ReflectionPad2d(1)`); one pixel
    /// wide only.
    Reflect,
}

/// How [`conv`] walks its input: a square kernel's stride and the border added on every side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvWindow {
    /// The step between output pixels, in input pixels, along both axes.
    pub stride: usize,
    /// Pixels of `border` added on each side of the input.
    pub padding: usize,
    /// What those pixels hold.
    pub border: Border,
}

impl ConvWindow {
    /// The window of a 3x3 convolution that keeps the size: stride 1, one pixel of `border`.
    pub fn same_3x3(border: Border) -> Self {
        Self {
            stride: 1,
            padding: 1,
            border,
        }
    }
}

/// Backends that run [`conv`].
#[backend_extension(Autodiff, Flex: cfg(feature = "flex"), Cube: cfg(feature = "cubecl"))]
pub trait ConvBackend: burn::backend::Backend {
    /// See [`conv`].
    fn conv(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        window: ConvWindow,
    ) -> FloatTensor<Self> {
        composed_forward::<Self>(x, weight, bias, window)
    }

    /// The gradient of [`conv`] with respect to `x`, given the output's gradient `grad`.
    fn conv_x_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        window: ConvWindow,
    ) -> FloatTensor<Self> {
        composed_x_backward::<Self>(x, weight, grad, window)
    }

    /// The gradient of [`conv`] with respect to `weight`, given the output's gradient `grad`.
    fn conv_weight_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        window: ConvWindow,
    ) -> FloatTensor<Self> {
        weight_grad_by_taps::<Self>(x, weight, grad, window)
    }

    /// The gradient of [`conv`] with respect to `bias`, given the output's gradient `grad`.
    fn conv_bias_backward(grad: FloatTensor<Self>) -> FloatTensor<Self> {
        let channels = grad.shape()[1];
        Self::float_reshape(
            Self::float_sum_dim(Self::float_sum_dim(Self::float_sum_dim(grad, 0), 2), 3),
            Shape::new([channels]),
        )
    }
}

/// `conv2d(pad(x), weight) + bias` with a square kernel, groups 1 and no dilation.
///
/// # Shapes
/// - `x`: `[batch, c_in, height, width]`, height and width at least 2 for [`Border::Reflect`]
/// - `weight`: `[c_out, c_in, k, k]`
/// - `bias`: `[c_out]`
/// - output: `[batch, c_out, (height + 2 padding - k) / stride + 1, (width + ...) / stride + 1]`
///
/// # Panics
/// On a [`Border::Reflect`] window whose padding is not 1.
pub fn conv(x: Tensor<4>, weight: Tensor<4>, bias: Tensor<1>, window: ConvWindow) -> Tensor<4> {
    assert!(
        window.border == Border::Zero || window.padding == 1,
        "a reflected border is one pixel wide"
    );
    Tensor::from_dispatch(<Dispatch as ConvBackend>::conv(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        window,
    ))
}

/// The convolution burn runs on the input [`conv_input`] gives: zeros are padded by the
/// convolution itself, a reflection beforehand.
fn options(window: ConvWindow) -> ConvOptions<2> {
    let padding = match window.border {
        Border::Zero => window.padding,
        Border::Reflect => 0,
    };
    ConvOptions::new([window.stride; 2], [padding; 2], [1, 1], 1)
}

/// `x` with its border added.
fn padded<B: burn::backend::Backend>(x: FloatTensor<B>, window: ConvWindow) -> FloatTensor<B> {
    let p = window.padding;
    let sides = [(0, 0), (0, 0), (p, p), (p, p)];
    let mode = match window.border {
        Border::Zero => PadMode::Constant(0.0),
        Border::Reflect => PadMode::Reflect,
    };
    B::float_pad(x, &sides, mode)
}

/// The input burn's convolution with [`options`] is given.
fn conv_input<B: burn::backend::Backend>(x: FloatTensor<B>, window: ConvWindow) -> FloatTensor<B> {
    match window.border {
        Border::Zero => x,
        Border::Reflect => padded::<B>(x, window),
    }
}

fn composed_forward<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    bias: FloatTensor<B>,
    window: ConvWindow,
) -> FloatTensor<B> {
    B::conv2d(
        conv_input::<B>(x, window),
        weight,
        Some(bias),
        options(window),
    )
}

fn composed_x_backward<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    grad: FloatTensor<B>,
    window: ConvWindow,
) -> FloatTensor<B> {
    let input = conv_input::<B>(x, window);
    let grad_input = B::conv2d_x_backward(input, weight, grad, options(window));
    match window.border {
        Border::Zero => grad_input,
        Border::Reflect => fold_reflection::<B>(fold_reflection::<B>(grad_input, 2), 3),
    }
}

/// burn's weight gradient.
fn weight_grad_of_burn<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    grad: FloatTensor<B>,
    window: ConvWindow,
) -> FloatTensor<B> {
    let input = conv_input::<B>(x, window);
    B::conv2d_weight_backward(input, weight, grad, options(window))
}

/// The weight gradient as one batched product per kernel tap: tap (ky, kx) of every output
/// pixel reads the padded input at `stride * (y, x) + (ky, kx)`, so its gradient is the output's
/// gradient times that strided window, summed over the batch.
fn weight_grad_by_taps<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    grad: FloatTensor<B>,
    window: ConvWindow,
) -> FloatTensor<B> {
    let [c_out, c_in, k, _] = weight.shape().dims::<4>();
    let [batch, _, out_h, out_w] = grad.shape().dims::<4>();
    let input = padded::<B>(x, window);
    let grad = B::float_reshape(grad, Shape::new([batch, c_out, out_h * out_w]));
    let s = window.stride;
    let along = |offset: usize, size: usize| {
        let start = offset as isize;
        Slice::new(
            start,
            Some(start + ((size - 1) * s + 1) as isize),
            s as isize,
        )
    };
    let taps = (0..k * k)
        .map(|tap| {
            let (ky, kx) = (tap / k, tap % k);
            let read = [
                Slice::from(0..batch),
                Slice::from(0..c_in),
                along(ky, out_h),
                along(kx, out_w),
            ];
            let read = B::float_slice(input.clone(), &read);
            let read = B::float_reshape(read, Shape::new([batch, c_in, out_h * out_w]));
            let product = B::float_matmul(grad.clone(), B::float_swap_dims(read, 1, 2));
            B::float_reshape(B::float_sum_dim(product, 0), Shape::new([c_out, c_in, 1]))
        })
        .collect();
    B::float_reshape(B::float_cat(taps, 2), Shape::new([c_out, c_in, k, k]))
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
struct ConvOpBackward;

impl<B: ConvBackend> Backward<B, 3> for ConvOpBackward {
    type State = (NodeId, NodeId, ConvWindow);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, weight, window) = ops.state;
        let x: FloatTensor<B> = checkpointer.retrieve_node_output(x);
        let weight: FloatTensor<B> = checkpointer.retrieve_node_output(weight);
        if let Some(node) = node_x {
            let grad_x = B::conv_x_backward(x.clone(), weight.clone(), grad.clone(), window);
            grads.register::<B>(node.id, grad_x);
        }
        if let Some(node) = node_weight {
            grads.register::<B>(
                node.id,
                B::conv_weight_backward(x, weight, grad.clone(), window),
            );
        }
        if let Some(node) = node_bias {
            grads.register::<B>(node.id, B::conv_bias_backward(grad));
        }
    }
}

impl<B: ConvBackend, C: CheckpointStrategy> ConvBackend for Autodiff<B, C> {
    fn conv(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        window: ConvWindow,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        match ConvOpBackward
            .prepare::<C>(nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let state = (prep.checkpoint(&x), prep.checkpoint(&weight), window);
                let out = B::conv(
                    x.into_primitive(),
                    weight.into_primitive(),
                    bias.into_primitive(),
                    window,
                );
                prep.finish(state, out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
                window,
            )),
        }
    }
}

#[cfg(feature = "cubecl")]
impl ConvBackend for burn::backend::Cube {}

#[cfg(feature = "flex")]
mod flex {
    use burn::backend::tensor::FloatTensor;
    use burn::backend::{Flex, TensorMetadata};
    use burn::tensor::{DType, TensorData};
    use gemm::{gemm, Parallelism};
    use rayon::prelude::*;

    use super::{
        composed_forward, composed_x_backward, weight_grad_of_burn, Border, ConvBackend, ConvWindow,
    };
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

    /// Which gradient [`backward_image`] computes.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    enum Part {
        Input,
        Weight,
    }

    /// One image's gradient with respect to its input or its share of the weights' gradient.
    fn backward_image(
        image: &[f32],
        weight: &[f32],
        grad: &[f32],
        d: &Dims,
        border: Border,
        part: Part,
    ) -> Vec<f32> {
        let (h, w, wp) = (d.height, d.width, d.padded_width());
        let (wide_plane, columns, padded_plane) = (d.wide_plane(), d.columns(), d.padded_plane());
        // The output gradient at the padded width, zero in the extra columns.
        let mut wide = vec![0f32; d.c_out * wide_plane];
        for (dst, src) in wide.chunks_exact_mut(wp).zip(grad.chunks_exact(w)) {
            dst[..w].copy_from_slice(src);
        }
        let parallelism = inner_parallelism(d);
        if part == Part::Weight {
            let padded = pad(image, d, border);
            let mut grad_weight = vec![0f32; weight.len()];
            for k in 0..9 {
                // SAFETY: as in `forward_image`, every product stays inside `wide`, `padded`
                // and the weights.
                // dW_k[co, ci] += sum_j wide[co, j] * padded[ci, offset + j]
                unsafe {
                    accumulate(
                        (d.c_out, d.c_in, columns),
                        (grad_weight.as_mut_ptr().add(k), d.c_in * 9, 9),
                        (wide.as_ptr(), wide_plane, 1),
                        (padded.as_ptr().add(d.tap_offset(k)), 1, padded_plane),
                        parallelism,
                    );
                }
            }
            return grad_weight;
        }
        let mut grad_padded = vec![0f32; d.c_in * padded_plane];
        for k in 0..9 {
            // SAFETY: as above, with `grad_padded` the padded input's extent.
            // dpadded[ci, offset + j] += sum_co W_k[co, ci] * wide[co, j]
            unsafe {
                accumulate(
                    (d.c_in, columns, d.c_out),
                    (
                        grad_padded.as_mut_ptr().add(d.tap_offset(k)),
                        padded_plane,
                        1,
                    ),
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
        grad_x
    }

    /// Whether the fast path applies: a size-keeping 3x3 window, f32 data and reflectable
    /// sizes.
    fn direct(x: &FloatTensor<Flex>, weight: &FloatTensor<Flex>, window: ConvWindow) -> bool {
        let [_, _, h, w] = x.shape().dims::<4>();
        let [_, _, kh, kw] = weight.shape().dims::<4>();
        window == ConvWindow::same_3x3(window.border)
            && (kh, kw) == (3, 3)
            && x.dtype() == DType::F32
            && weight.dtype() == DType::F32
            && h >= 2
            && w >= 2
    }

    /// Every image's [`backward_image`] of `part`, in batch order.
    fn backward_images(
        x: FloatTensor<Flex>,
        weight: FloatTensor<Flex>,
        grad: FloatTensor<Flex>,
        border: Border,
        part: Part,
    ) -> (Dims, Vec<Vec<f32>>) {
        let d = Dims::of(&x, &weight);
        let (x, weight, grad) = (host_f32(&x), host_f32(&weight), host_f32(&grad));
        let (image_len, grad_len) = (d.c_in * d.height * d.width, d.c_out * d.height * d.width);
        let parts = x
            .par_chunks_exact(image_len)
            .zip(grad.par_chunks_exact(grad_len))
            .map(|(image, grad)| backward_image(image, &weight, grad, &d, border, part))
            .collect();
        (d, parts)
    }

    impl ConvBackend for Flex {
        fn conv(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            window: ConvWindow,
        ) -> FloatTensor<Self> {
            if !direct(&x, &weight, window) || bias.dtype() != DType::F32 {
                return composed_forward::<Self>(x, weight, bias, window);
            }
            let d = Dims::of(&x, &weight);
            let (x, weight, bias) = (host_f32(&x), host_f32(&weight), host_f32(&bias));
            let image_len = d.c_in * d.height * d.width;
            let out: Vec<f32> = x
                .par_chunks_exact(image_len)
                .flat_map_iter(|image| forward_image(image, &weight, &bias, &d, window.border))
                .collect();
            tensor(out, [d.batch, d.c_out, d.height, d.width])
        }

        fn conv_x_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            window: ConvWindow,
        ) -> FloatTensor<Self> {
            if !direct(&x, &weight, window) || grad.dtype() != DType::F32 {
                return composed_x_backward::<Self>(x, weight, grad, window);
            }
            let (d, parts) = backward_images(x, weight, grad, window.border, Part::Input);
            tensor(parts.concat(), [d.batch, d.c_in, d.height, d.width])
        }

        fn conv_weight_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            window: ConvWindow,
        ) -> FloatTensor<Self> {
            if !direct(&x, &weight, window) || grad.dtype() != DType::F32 {
                return weight_grad_of_burn::<Self>(x, weight, grad, window);
            }
            let (d, parts) = backward_images(x, weight, grad, window.border, Part::Weight);
            let mut sum = vec![0f32; d.c_out * d.c_in * 9];
            for part in parts {
                sum.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
            }
            tensor(sum, [d.c_out, d.c_in, 3, 3])
        }

        fn conv_bias_backward(grad: FloatTensor<Self>) -> FloatTensor<Self> {
            let [batch, channels, h, w] = grad.shape().dims::<4>();
            let grad = host_f32(&grad);
            // Whole-plane sums cancel heavily: accumulate them in f64.
            let mut sums = vec![0f64; channels];
            for (i, plane) in grad.chunks_exact(h * w).enumerate() {
                sums[i % channels] += plane.iter().map(|&v| v as f64).sum::<f64>();
            }
            debug_assert_eq!(grad.len(), batch * channels * h * w);
            let sums = sums.into_iter().map(|v| v as f32).collect::<Vec<_>>();
            FloatTensor::<Flex>::from_data(TensorData::new(sums, [channels]))
        }
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::module::conv2d;
    use burn::tensor::Tensor;

    use super::*;
    use crate::DeviceSpec;

    /// Deterministic values in [-1, 1).
    fn seeded(shape: [usize; 4], seed: u64, device: &burn::tensor::Device) -> Tensor<4> {
        let n = shape.iter().product::<usize>();
        let values: Vec<f32> = (0..n)
            .map(|i| ((i as u64 * 2_654_435_761 + seed * 97) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        Tensor::<1>::from_floats(values.as_slice(), device).reshape(shape)
    }

    fn flat<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// Output and (x, weight, bias) gradients of `conv` for a fixed random output weighting.
    fn run(
        conv: impl Fn(Tensor<4>, Tensor<4>, Tensor<1>) -> Tensor<4>,
        [b, c_in, c_out, h, w]: [usize; 5],
        k: usize,
    ) -> [Vec<f32>; 4] {
        let device = DeviceSpec::Cpu.open().unwrap().autodiff();
        let x = seeded([b, c_in, h, w], 1, &device).require_grad();
        let weight = seeded([c_out, c_in, k, k], 2, &device).require_grad();
        let bias = seeded([1, 1, 1, c_out], 3, &device)
            .reshape([c_out])
            .require_grad();
        let out = conv(x.clone(), weight.clone(), bias.clone());
        let weighting = seeded(out.dims(), 4, &device);
        let grads = (out.clone() * weighting).sum().backward();
        [
            flat(out),
            flat(x.grad(&grads).unwrap()),
            flat(weight.grad(&grads).unwrap()),
            flat(bias.grad(&grads).unwrap()),
        ]
    }

    /// burn's convolution of `x` padded as `window` says.
    fn composed(window: ConvWindow) -> impl Fn(Tensor<4>, Tensor<4>, Tensor<1>) -> Tensor<4> {
        move |x, weight, bias| {
            let p = window.padding;
            let x = match window.border {
                Border::Zero => x.pad((p, p, p, p), PadMode::Constant(0.0)),
                Border::Reflect => x.pad((p, p, p, p), PadMode::Reflect),
            };
            let stride = [window.stride; 2];
            conv2d(
                x,
                weight,
                Some(bias),
                ConvOptions::new(stride, [0, 0], [1, 1], 1),
            )
        }
    }

    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        let scale = want.iter().fold(1f32, |m, v| m.max(v.abs()));
        let diff = got
            .iter()
            .zip(want)
            .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        assert_eq!(got.len(), want.len(), "{what}");
        assert!(diff <= 1e-5 * scale, "{what}: differs by {diff}");
    }

    #[test]
    fn matches_pad_then_conv_forward_and_backward() {
        let same = |border| (ConvWindow::same_3x3(border), 3);
        let zero = |k, stride, padding| {
            let window = ConvWindow {
                stride,
                padding,
                border: Border::Zero,
            };
            (window, k)
        };
        let cases = [
            same(Border::Zero),
            same(Border::Reflect),
            zero(7, 2, 3),
            zero(3, 2, 1),
            zero(1, 2, 0),
        ];
        for (window, k) in cases {
            for dims in [[1, 5, 4, 6, 7], [3, 2, 1, 2, 9], [4, 16, 8, 5, 3]] {
                let fast = run(|x, w, b| conv(x, w, b, window), dims, k);
                let reference = run(composed(window), dims, k);
                for (name, (a, b)) in ["output", "d x", "d weight", "d bias"]
                    .iter()
                    .zip(fast.iter().zip(&reference))
                {
                    assert_close(a, b, &format!("{name} {window:?} {k} {dims:?}"));
                }
            }
        }
    }

    /// The CubeCL backends' weight gradient, run on flex against burn's.
    #[test]
    fn the_weight_gradient_by_taps_matches_burns() {
        let device = DeviceSpec::Cpu.open().unwrap();
        for (k, stride, padding, border) in [
            (3, 1, 1, Border::Zero),
            (3, 1, 1, Border::Reflect),
            (7, 2, 3, Border::Zero),
            (3, 2, 1, Border::Zero),
            (1, 2, 0, Border::Zero),
        ] {
            let window = ConvWindow {
                stride,
                padding,
                border,
            };
            let x = seeded([2, 5, 11, 14], 1, &device);
            let weight = seeded([4, 5, k, k], 2, &device);
            let out = conv(
                x.clone(),
                weight.clone(),
                Tensor::zeros([4], &device),
                window,
            );
            let grad = seeded(out.dims(), 4, &device).into_dispatch();
            let (x, weight) = (x.into_dispatch(), weight.into_dispatch());
            let by_taps =
                weight_grad_by_taps::<Dispatch>(x.clone(), weight.clone(), grad.clone(), window);
            let burns = weight_grad_of_burn::<Dispatch>(x, weight, grad, window);
            assert_close(
                &flat(Tensor::<4>::from_dispatch(by_taps)),
                &flat(Tensor::<4>::from_dispatch(burns)),
                &format!("{window:?} {k}"),
            );
        }
    }
}
