//! 2D convolution as one op with its own backward pass, for two reasons.
//!
//! Speed on flex: burn's convolution there builds the whole patch matrix of a layer (k^2 copies
//! of its input) before one product, and its weight gradient is a convolution with the output's
//! size as kernel. Here the output is cut into blocks of 256 pixels (whole images together
//! where a plane is smaller); each block's patches are gathered into a buffer that stays in
//! cache and multiplied by the weights at once, the blocks spread over the threads. The
//! weights' gradient is the same per block (output gradient times patches, summed). The
//! input's gradient of a stride-1 window is a correlation too: of the
//! output's gradient, zero-padded, with the kernel flipped and its channels swapped; a reflected
//! border's gradient is then folded back onto the pixels it copied. Strided windows take burn's
//! input gradient.
//!
//! An activation that follows a convolution directly (the depth decoder's ELU) is part of the
//! op: on flex it is applied to each block of output while that block is in cache, and its
//! gradient is taken from the output, so no separate tensors are made for it.
//!
//! Correctness on the CubeCL backends: burn 0.22.1's weight gradient there is wrong once the
//! output plane exceeds about 20 000 pixels (30% off at 96x320, exact at 64x320, on wgpu), which
//! the depth decoder's last layers and the stems reach at 320x96 and 640x192. There the weights'
//! gradient is one batched product per kernel tap of the output's gradient with the input
//! window that tap reads; burn's convolution gives the output and the input's gradient.

use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Dispatch, TensorMetadata};
use burn::tensor::ops::{ConvOptions, PadMode};
use burn::tensor::{Shape, Slice, Tensor};

/// What lies beyond the image's edge for [`conv`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Border {
    /// Zeros (`padding=p` in PyTorch).
    Zero,
    /// The image mirrored without repeating the edge pixel (`ReflectionPad2d(1)`); one pixel
    /// wide only.
    Reflect,
}

/// How [`conv`] walks its input: a square kernel's stride and the border added on every side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ConvWindow {
    /// The step between output pixels, in input pixels, along both axes.
    pub stride: usize,
    /// Pixels of `border` added on each side of the input.
    pub padding: usize,
    /// What those pixels hold.
    pub border: Border,
}

impl ConvWindow {
    /// The window of a 3x3 convolution that keeps the size: stride 1, one pixel of `border`.
    pub(crate) fn same_3x3(border: Border) -> Self {
        Self {
            stride: 1,
            padding: 1,
            border,
        }
    }
}

/// What [`conv_elu`] and [`conv`] apply to the convolution's result.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Activation {
    /// The result as it is.
    Identity,
    /// ELU with alpha 1: `x` above zero, `exp(x) - 1` otherwise.
    Elu,
}

impl Activation {
    fn apply(self, v: f32) -> f32 {
        match self {
            Self::Identity => v,
            Self::Elu if v > 0.0 => v,
            Self::Elu => v.exp_m1(),
        }
    }

    /// The derivative at the input whose activation is `output`.
    fn slope(self, output: f32) -> f32 {
        match self {
            Self::Identity => 1.0,
            Self::Elu if output > 0.0 => 1.0,
            // exp(x) = ELU(x) + 1 below zero.
            Self::Elu => output + 1.0,
        }
    }
}

/// Backends that run [`conv`].
#[backend_extension(Autodiff: cfg(feature = "train"), Flex: cfg(feature = "flex"), Cube: cfg(feature = "cubecl"))]
pub trait ConvBackend: burn::backend::Backend {
    /// See [`conv`].
    fn conv(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        window: ConvWindow,
        activation: Activation,
    ) -> FloatTensor<Self> {
        composed_activation::<Self>(
            composed_forward::<Self>(x, weight, bias, window),
            activation,
        )
    }

    /// The gradient before `activation`, given its `output` and the gradient there.
    fn activation_backward(
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        activation: Activation,
    ) -> FloatTensor<Self> {
        composed_activation_backward::<Self>(output, grad, activation)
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
pub(crate) fn conv(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    window: ConvWindow,
) -> Tensor<4> {
    activated(x, weight, bias, window, Activation::Identity)
}

/// `elu(conv(x, weight, bias, window))` as one op; see [`conv`].
///
/// # Shapes
/// As [`conv`].
pub(crate) fn conv_elu(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    window: ConvWindow,
) -> Tensor<4> {
    activated(x, weight, bias, window, Activation::Elu)
}

fn activated(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    window: ConvWindow,
    activation: Activation,
) -> Tensor<4> {
    assert!(
        window.border == Border::Zero || window.padding == 1,
        "a reflected border is one pixel wide"
    );
    Tensor::from_dispatch(<Dispatch as ConvBackend>::conv(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        window,
        activation,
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

fn composed_activation<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    activation: Activation,
) -> FloatTensor<B> {
    match activation {
        Activation::Identity => x,
        // max(x, 0) + exp(min(x, 0)) - 1
        Activation::Elu => B::float_add(
            B::float_clamp_min(x.clone(), 0.0.into()),
            B::float_sub_scalar(B::float_exp(B::float_clamp_max(x, 0.0.into())), 1.0.into()),
        ),
    }
}

fn composed_activation_backward<B: burn::backend::Backend>(
    output: FloatTensor<B>,
    grad: FloatTensor<B>,
    activation: Activation,
) -> FloatTensor<B> {
    match activation {
        Activation::Identity => grad,
        Activation::Elu => {
            let slope = B::float_add_scalar(B::float_clamp_max(output, 0.0.into()), 1.0.into());
            B::float_mul(grad, slope)
        }
    }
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

/// The op on autodiff tensors: the forward pass recorded with its backward (training only).
#[cfg(feature = "train")]
mod autodiff {
    use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
    use burn::backend::autodiff::grads::Gradients;
    use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
    use burn::backend::autodiff::{Autodiff, NodeId};

    use super::*;

    #[derive(Debug)]
    struct ConvOpBackward;

    impl<B: ConvBackend> Backward<B, 3> for ConvOpBackward {
        /// Input, weight, window, and the activation with the output it gave (its gradient
        /// comes from the output).
        type State = (
            NodeId,
            NodeId,
            ConvWindow,
            Activation,
            Option<FloatTensor<B>>,
        );

        fn backward(
            self,
            ops: Ops<Self::State, 3>,
            grads: &mut Gradients,
            checkpointer: &mut Checkpointer,
        ) {
            let [node_x, node_weight, node_bias] = ops.parents;
            let (x, weight, window, activation, output) = ops.state;
            let grad = grads.consume::<B>(&ops.node);
            let grad = match output {
                Some(output) => B::activation_backward(output, grad, activation),
                None => grad,
            };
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
            activation: Activation,
        ) -> FloatTensor<Self> {
            let nodes = [x.node(), weight.node(), bias.node()];
            match ConvOpBackward
                .prepare::<C>(nodes)
                .compute_bound()
                .stateful()
            {
                OpsKind::Tracked(mut prep) => {
                    let (x_id, weight_id) = (prep.checkpoint(&x), prep.checkpoint(&weight));
                    let out = B::conv(
                        x.into_primitive(),
                        weight.into_primitive(),
                        bias.into_primitive(),
                        window,
                        activation,
                    );
                    let output = (activation != Activation::Identity).then(|| out.clone());
                    prep.finish((x_id, weight_id, window, activation, output), out)
                }
                OpsKind::UnTracked(prep) => prep.finish(B::conv(
                    x.into_primitive(),
                    weight.into_primitive(),
                    bias.into_primitive(),
                    window,
                    activation,
                )),
            }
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

    use super::{composed_x_backward, Activation, Border, ConvBackend, ConvWindow};
    use crate::ops::{host_f32, reflect_index};

    /// Output pixels per matrix product. A block's patches (`c_in k^2` rows of this many values)
    /// stay in a core's cache, and a 2-core machine gets several blocks per image even at the
    /// coarsest scales; measured against 128, 512 and 1024 on the networks' shapes.
    const BLOCK: usize = 256;

    /// The images of a batch with their border in place, and the window a kernel slides over
    /// them.
    #[derive(Debug, Clone, Copy)]
    struct Layout {
        batch: usize,
        channels: usize,
        /// Padded height and width.
        height: usize,
        width: usize,
        kernel: usize,
        stride: usize,
    }

    impl Layout {
        fn plane(&self) -> usize {
            self.height * self.width
        }
        fn image(&self) -> usize {
            self.channels * self.plane()
        }
        fn out_height(&self) -> usize {
            (self.height - self.kernel) / self.stride + 1
        }
        fn out_width(&self) -> usize {
            (self.width - self.kernel) / self.stride + 1
        }
        fn out_plane(&self) -> usize {
            self.out_height() * self.out_width()
        }
        /// Rows of the patch matrix: one per (input channel, kernel row, kernel column), the
        /// order of a `[c_out, c_in, k, k]` weight's columns.
        fn patch_rows(&self) -> usize {
            self.channels * self.kernel * self.kernel
        }
        /// Every block of output pixels: parts of one image where its plane holds at least
        /// [`BLOCK`] pixels, otherwise whole images together, so that a deep layer's large
        /// weight matrix is packed for one product rather than once per image.
        fn blocks(&self) -> Vec<Block> {
            let plane = self.out_plane();
            if plane == 0 {
                return Vec::new();
            }
            if plane < BLOCK {
                let per = BLOCK / plane;
                return (0..self.batch)
                    .step_by(per)
                    .map(|image| Block {
                        image,
                        images: per.min(self.batch - image),
                        first: 0,
                        pixels: plane,
                    })
                    .collect();
            }
            (0..self.batch)
                .flat_map(|image| {
                    (0..plane).step_by(BLOCK).map(move |first| Block {
                        image,
                        images: 1,
                        first,
                        pixels: BLOCK.min(plane - first),
                    })
                })
                .collect()
        }

        /// The patches of `block` from the whole padded `input` (`[patch_rows, block.columns()]`):
        /// row (ci, ky, kx) holds the input value each of its pixels weighs by that tap.
        fn patches(&self, input: &[f32], block: Block, patch: &mut [f32]) {
            let (ow, s, k) = (self.out_width(), self.stride, self.kernel);
            let (first, n, columns) = (block.first, block.pixels, block.columns());
            // Runs of output pixels along one output row: (row, first column, length, offset).
            let mut runs = Vec::new();
            let mut p = first;
            while p < first + n {
                let (y, x) = (p / ow, p % ow);
                let len = (ow - x).min(first + n - p);
                runs.push((y, x, len, p - first));
                p += len;
            }
            for (row, dst) in patch[..self.patch_rows() * columns]
                .chunks_exact_mut(columns)
                .enumerate()
            {
                let (ci, ky, kx) = (row / (k * k), row / k % k, row % k);
                for (j, dst) in dst.chunks_exact_mut(n).enumerate() {
                    let image = &input[(block.image + j) * self.image()..][..self.image()];
                    let src = &image[ci * self.plane()..][..self.plane()];
                    for &(y, x, len, at) in &runs {
                        let start = (s * y + ky) * self.width + s * x + kx;
                        if s == 1 {
                            dst[at..at + len].copy_from_slice(&src[start..start + len]);
                        } else {
                            for (d, v) in dst[at..at + len]
                                .iter_mut()
                                .zip(src[start..].iter().step_by(s))
                            {
                                *d = *v;
                            }
                        }
                    }
                }
            }
        }
    }

    /// Output pixels `first..first + pixels` of each of `images` consecutive images from
    /// `image`: the columns of one product.
    #[derive(Debug, Clone, Copy)]
    struct Block {
        image: usize,
        images: usize,
        first: usize,
        pixels: usize,
    }

    impl Block {
        fn columns(&self) -> usize {
            self.images * self.pixels
        }

        /// The most columns of any of `blocks`: the size their shared buffers need.
        fn widest(blocks: &[Block]) -> usize {
            blocks.iter().map(Block::columns).max().unwrap_or(0)
        }
    }

    /// Threads for one block's product: all of them when there are too few `blocks` to keep
    /// the threads busy, none otherwise.
    fn parallelism(blocks: &[Block]) -> Parallelism {
        if blocks.len() < 2 * rayon::current_num_threads() {
            Parallelism::Rayon(0)
        } else {
            Parallelism::None
        }
    }

    /// A pointer that blocks writing disjoint parts of one buffer share across threads.
    #[derive(Clone, Copy)]
    struct Shared(*mut f32);

    impl Shared {
        /// The element `offset` places on (a method, so that closures capture the whole
        /// wrapper rather than its pointer).
        ///
        /// # Safety
        /// As [`pointer::add`].
        unsafe fn at(self, offset: usize) -> *mut f32 {
            self.0.add(offset)
        }
    }
    // SAFETY: every user writes only the elements of its own block.
    unsafe impl Send for Shared {}
    unsafe impl Sync for Shared {}

    /// `dst[m x n] = (read_dst ? dst : 0) + lhs[m x k] * rhs[k x n]`, each given as (pointer,
    /// row stride, column stride) in elements.
    ///
    /// # Safety
    /// Every addressed element must lie inside its buffer, and `dst` must not overlap the
    /// inputs.
    unsafe fn product(
        (m, n, k): (usize, usize, usize),
        dst: (*mut f32, usize, usize),
        read_dst: bool,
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
            read_dst,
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

    /// The correlation of every image of `input` (laid out as `l`) with `weight` (`[c_out,
    /// patch_rows]`), plus `bias`, through `activation`: `[batch, c_out, out_height,
    /// out_width]`.
    fn correlate(
        input: &[f32],
        l: Layout,
        weight: &[f32],
        bias: Option<&[f32]>,
        activation: Activation,
    ) -> Vec<f32> {
        let (rows, plane) = (l.patch_rows(), l.out_plane());
        let c_out = weight.len() / rows;
        let len = l.batch * c_out * plane;
        // Every element is written once by its block's product (or copy) below, so the
        // buffer is not zeroed first.
        let mut out = Vec::<f32>::with_capacity(len);
        let blocks = l.blocks();
        let (dst, parallelism) = (Shared(out.as_mut_ptr()), parallelism(&blocks));
        let widest = Block::widest(&blocks);
        let staged = if blocks.iter().any(|b| b.images > 1) {
            c_out * widest
        } else {
            0
        };
        let buffers = || (vec![0f32; rows * widest], vec![0f32; staged]);
        blocks
            .par_iter()
            .for_each_init(buffers, |(patch, staged), &block| {
                let (n, columns) = (block.pixels, block.columns());
                l.patches(input, block, patch);
                let at =
                    |image: usize, channel: usize| (image * c_out + channel) * plane + block.first;
                // One image's block is written in place; whole images together go through
                // `staged` (`[c_out, columns]`), then to each image's rows.
                let (target, stride) = match block.images {
                    // SAFETY: the block's first pixel of its image's first channel is inside
                    // `out`.
                    1 => (unsafe { dst.at(at(block.image, 0)) }, plane),
                    _ => (staged.as_mut_ptr(), columns),
                };
                // SAFETY: an in-place block writes columns first..first + n of its image's c_out
                // rows, which no other block writes; `staged` holds c_out x columns values; the
                // weight is [c_out, rows] and the patch [rows, columns].
                unsafe {
                    product(
                        (c_out, columns, rows),
                        (target, stride, 1),
                        false,
                        (weight.as_ptr(), rows, 1),
                        (patch.as_ptr(), columns, 1),
                        parallelism,
                    );
                }
                for j in 0..block.images {
                    for channel in 0..c_out {
                        // SAFETY: the block's first pixel of one of its output rows lies
                        // inside `out`.
                        let row = unsafe { dst.at(at(block.image + j, channel)) };
                        if block.images > 1 {
                            let from = &staged[channel * columns + j * n..][..n];
                            // SAFETY: this block's pixels of that row, which no other block
                            // writes; written through the pointer, as they are not initialised.
                            unsafe { std::ptr::copy_nonoverlapping(from.as_ptr(), row, n) };
                        }
                        // SAFETY: the same pixels, now written by the product or the copy.
                        let values = unsafe { std::slice::from_raw_parts_mut(row, n) };
                        if bias.is_some() || activation != Activation::Identity {
                            let b = bias.map_or(0.0, |bias| bias[channel]);
                            values
                                .iter_mut()
                                .for_each(|v| *v = activation.apply(*v + b));
                        }
                    }
                }
            });
        // SAFETY: the blocks cover every output pixel of every image and channel.
        unsafe { out.set_len(len) };
        out
    }

    /// Partial sums of the weights' gradient: enough to spread over the threads, and a number
    /// fixed by the shapes alone, so that the sum's rounding never depends on the scheduling
    /// (a resumed training run must repeat the uninterrupted one bit for bit).
    const PARTIAL_SUMS: usize = 8;

    /// The weights' gradient, `[c_out, patch_rows]`: for every block the output's gradient
    /// there times the block's patches, summed.
    fn weight_gradient(input: &[f32], l: Layout, grad: &[f32], c_out: usize) -> Vec<f32> {
        let (rows, plane, blocks) = (l.patch_rows(), l.out_plane(), l.blocks());
        let parallelism = parallelism(&blocks);
        let per_sum = blocks.len().div_ceil(PARTIAL_SUMS).max(1);
        let partial = |group: &[Block]| {
            // The group's first product writes every element, the others add to them.
            let mut sum = Vec::<f32>::with_capacity(c_out * rows);
            let mut patch = vec![0f32; rows * Block::widest(group)];
            let mut gathered = Vec::new();
            for (i, &block) in group.iter().enumerate() {
                let (n, columns) = (block.pixels, block.columns());
                l.patches(input, block, &mut patch);
                let at = |image: usize| image * c_out * plane + block.first;
                // The gradient of whole images together, gathered as `[c_out, columns]`.
                let (lhs, stride) = if block.images == 1 {
                    (grad[at(block.image)..].as_ptr(), plane)
                } else {
                    gathered.resize(c_out * columns, 0.0);
                    for (channel, row) in gathered.chunks_exact_mut(columns).enumerate() {
                        for (j, dst) in row.chunks_exact_mut(n).enumerate() {
                            dst.copy_from_slice(
                                &grad[at(block.image + j) + channel * plane..][..n],
                            );
                        }
                    }
                    (gathered.as_ptr(), columns)
                };
                // SAFETY: `sum` has room for [c_out, rows], the gradient is [c_out, columns]
                // with row stride `stride`, the patch [rows, columns] read transposed.
                unsafe {
                    product(
                        (c_out, rows, columns),
                        (sum.as_mut_ptr(), rows, 1),
                        i > 0,
                        (lhs, stride, 1),
                        (patch.as_ptr(), 1, columns),
                        parallelism,
                    );
                }
            }
            // SAFETY: the group's first product wrote all c_out x rows elements.
            unsafe { sum.set_len(c_out * rows) };
            sum
        };
        let partials: Vec<Vec<f32>> = blocks.par_chunks(per_sum).map(partial).collect();
        let mut partials = partials.into_iter();
        let mut sum = partials.next().unwrap_or_else(|| vec![0f32; c_out * rows]);
        for part in partials {
            sum.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
        }
        sum
    }

    /// Every image of `x` (`[batch, channels, height, width]`) with `padding` pixels of
    /// `border` on each side.
    fn pad(
        x: &[f32],
        [batch, channels, h, w]: [usize; 4],
        padding: usize,
        border: Border,
    ) -> Vec<f32> {
        let (hp, wp) = (h + 2 * padding, w + 2 * padding);
        let mut padded = vec![0f32; batch * channels * hp * wp];
        let planes = x
            .par_chunks_exact(h * w)
            .zip(padded.par_chunks_exact_mut(hp * wp));
        planes.for_each(|(plane, out)| {
            for py in 0..hp {
                let dst = &mut out[py * wp..(py + 1) * wp];
                let y = match border {
                    Border::Zero if py < padding || py >= h + padding => continue,
                    Border::Zero => py - padding,
                    Border::Reflect => reflect_index(py, h),
                };
                let row = &plane[y * w..(y + 1) * w];
                dst[padding..padding + w].copy_from_slice(row);
                if border == Border::Reflect {
                    dst[0] = row[1];
                    dst[w + 1] = row[w - 2];
                }
            }
        });
        padded
    }

    /// The gradient of [`pad`] by one reflected pixel: each padded plane's border added onto
    /// the pixels it copied.
    fn fold_reflection_f32(grad: &[f32], [batch, channels, h, w]: [usize; 4]) -> Vec<f32> {
        let (hp, wp) = (h + 2, w + 2);
        let mut folded = vec![0f32; batch * channels * h * w];
        let planes = folded
            .par_chunks_exact_mut(h * w)
            .zip(grad.par_chunks_exact(hp * wp));
        planes.for_each(|(dst, src)| {
            // Rows 1..=h first (each the first to reach its row), then rows 0 and h + 1.
            let rows = (1..=h).chain([0, h + 1]);
            for py in rows {
                let (y, row) = (reflect_index(py, h), &src[py * wp..(py + 1) * wp]);
                let out = &mut dst[y * w..(y + 1) * w];
                if (1..=h).contains(&py) {
                    out.copy_from_slice(&row[1..=w]);
                } else {
                    out.iter_mut().zip(&row[1..=w]).for_each(|(o, v)| *o += v);
                }
                out[1] += row[0];
                out[w - 2] += row[w + 1];
            }
        });
        folded
    }

    /// Whether the patch kernels apply: f32 data, and sizes a reflected border can mirror.
    fn direct(x: &FloatTensor<Flex>, other: &FloatTensor<Flex>, window: ConvWindow) -> bool {
        let [_, _, h, w] = x.shape().dims::<4>();
        x.dtype() == DType::F32
            && other.dtype() == DType::F32
            && (window.border == Border::Zero || (h >= 2 && w >= 2))
    }

    fn tensor(values: Vec<f32>, shape: [usize; 4]) -> FloatTensor<Flex> {
        FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
    }

    /// `x` padded as `window` says, and its layout under a `kernel`-wide window.
    fn padded_input(
        x: &FloatTensor<Flex>,
        kernel: usize,
        window: ConvWindow,
    ) -> (Vec<f32>, Layout) {
        let dims = x.shape().dims::<4>();
        let p = window.padding;
        let layout = Layout {
            batch: dims[0],
            channels: dims[1],
            height: dims[2] + 2 * p,
            width: dims[3] + 2 * p,
            kernel,
            stride: window.stride,
        };
        (pad(&host_f32(x), dims, p, window.border), layout)
    }

    impl ConvBackend for Flex {
        fn conv(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            bias: FloatTensor<Self>,
            window: ConvWindow,
            activation: Activation,
        ) -> FloatTensor<Self> {
            if !direct(&x, &weight, window) || bias.dtype() != DType::F32 {
                let out = super::composed_forward::<Self>(x, weight, bias, window);
                return super::composed_activation::<Self>(out, activation);
            }
            let [c_out, _, k, _] = weight.shape().dims::<4>();
            let (input, l) = padded_input(&x, k, window);
            let (weight, bias) = (host_f32(&weight), host_f32(&bias));
            let out = correlate(&input, l, &weight, Some(&bias), activation);
            tensor(out, [l.batch, c_out, l.out_height(), l.out_width()])
        }

        /// For stride 1, the gradient of the padded input is the output's gradient, padded by
        /// `k - 1` zeros, correlated with the kernel flipped and its channels swapped.
        fn conv_x_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            window: ConvWindow,
        ) -> FloatTensor<Self> {
            let [c_out, c_in, k, _] = weight.shape().dims::<4>();
            let flippable = window.stride == 1 && window.padding < k;
            if !flippable || !direct(&x, &grad, window) || weight.dtype() != DType::F32 {
                return composed_x_backward::<Self>(x, weight, grad, window);
            }
            let [batch, _, h, w] = x.shape().dims::<4>();
            let weight = host_f32(&weight);
            let taps = k * k;
            let mut flipped = vec![0f32; weight.len()];
            for (co, kernels) in weight.chunks_exact(c_in * taps).enumerate() {
                for (ci, kernel) in kernels.chunks_exact(taps).enumerate() {
                    let dst = &mut flipped[(ci * c_out + co) * taps..][..taps];
                    dst.iter_mut()
                        .zip(kernel.iter().rev())
                        .for_each(|(d, v)| *d = *v);
                }
            }
            // Zero borders only need the input's own pixels: a `padding`-wide band less.
            let p = window.padding;
            let band = match window.border {
                Border::Zero => p,
                Border::Reflect => 0,
            };
            let grad_window = ConvWindow {
                stride: 1,
                padding: k - 1 - band,
                border: Border::Zero,
            };
            let (grad, l) = padded_input(&grad, k, grad_window);
            let grad_padded = correlate(&grad, l, &flipped, None, Activation::Identity);
            if window.border == Border::Zero {
                return tensor(grad_padded, [batch, c_in, h, w]);
            }
            let grad_x = fold_reflection_f32(&grad_padded, [batch, c_in, h, w]);
            tensor(grad_x, [batch, c_in, h, w])
        }

        fn conv_weight_backward(
            x: FloatTensor<Self>,
            weight: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            window: ConvWindow,
        ) -> FloatTensor<Self> {
            let [c_out, c_in, k, _] = weight.shape().dims::<4>();
            if !direct(&x, &grad, window) {
                return super::weight_grad_by_taps::<Self>(x, weight, grad, window);
            }
            let (input, l) = padded_input(&x, k, window);
            let sum = weight_gradient(&input, l, &host_f32(&grad), c_out);
            tensor(sum, [c_out, c_in, k, k])
        }

        fn activation_backward(
            output: FloatTensor<Self>,
            grad: FloatTensor<Self>,
            activation: Activation,
        ) -> FloatTensor<Self> {
            if output.dtype() != DType::F32 || grad.dtype() != DType::F32 {
                return super::composed_activation_backward::<Self>(output, grad, activation);
            }
            let shape = grad.shape();
            let (output, grad) = (host_f32(&output), host_f32(&grad));
            let mut values = vec![0f32; grad.len()];
            values
                .par_chunks_mut(1 << 14)
                .zip(output.par_chunks(1 << 14).zip(grad.par_chunks(1 << 14)))
                .for_each(|(dst, (y, g))| {
                    for ((d, y), g) in dst.iter_mut().zip(y).zip(g) {
                        *d = g * activation.slope(*y);
                    }
                });
            FloatTensor::<Flex>::from_data(TensorData::new(values, shape))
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
    use crate::ops::testing::{max_abs_diff, seeded as values};
    use crate::DeviceSpec;

    /// Deterministic values in [-1, 1).
    fn seeded(shape: [usize; 4], seed: u64, device: &burn::tensor::Device) -> Tensor<4> {
        let values = values(shape.iter().product(), seed);
        Tensor::<1>::from_floats(values.as_slice(), device).reshape(shape)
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
        assert_eq!(got.len(), want.len(), "{what}");
        let diff = max_abs_diff(got, want);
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
            zero(1, 1, 0),
        ];
        // Planes under one block (whole images per product, the last group short) and over
        // several blocks.
        let shapes = [
            [1, 5, 4, 6, 7],
            [3, 2, 1, 2, 9],
            [4, 16, 8, 5, 3],
            [5, 3, 2, 10, 10],
            [2, 2, 3, 20, 30],
        ];
        for (window, k) in cases {
            for dims in shapes {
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

    #[test]
    fn the_fused_elu_matches_conv_then_elu() {
        let window = ConvWindow::same_3x3(Border::Reflect);
        for dims in [[1, 5, 4, 6, 7], [2, 16, 3, 9, 5]] {
            let fused = run(|x, w, b| conv_elu(x, w, b, window), dims, 3);
            let reference = run(
                |x, w, b| burn::tensor::activation::elu(composed(window)(x, w, b), 1.0),
                dims,
                3,
            );
            for (name, (a, b)) in ["output", "d x", "d weight", "d bias"]
                .iter()
                .zip(fused.iter().zip(&reference))
            {
                assert_close(a, b, &format!("{name} {dims:?}"));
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
