//! The flex kernels: each block of output pixels' patches gathered into a buffer in cache and
//! multiplied by the weights, the activation applied to the block; the weights' and the input's
//! gradients by the same blocks.

use burn::backend::tensor::FloatTensor;
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::{DType, TensorData};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use super::epilogue::Epilogue;
use super::padding::{fold_reflection_f32, padded_input};
use super::{composed_x_backward, Activation, Border, ConvBackend, ConvWindow};
use crate::ops::{host_f32, wide};

/// Output pixels per matrix product. A block's patches (`c_in k^2` rows of this many values)
/// stay in a core's cache, and a 2-core machine gets several blocks per image even at the
/// coarsest scales; measured against 128, 512 and 1024 on the networks' shapes.
const BLOCK: usize = 256;

/// The smallest output plane that [`correlate`] computes without patches: the encoders' first
/// stage and the depth decoder's three finest scales at 640x192 (7,680 pixels and more), not
/// layers 2-4 (1,920 and fewer).
const SHIFTED_PLANE: usize = 4096;

/// The images of a batch with their border in place, and the window a kernel slides over
/// them.
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout {
    pub batch: usize,
    pub channels: usize,
    /// Padded height and width.
    pub height: usize,
    pub width: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl Layout {
    pub(super) fn plane(&self) -> usize {
        self.height * self.width
    }
    pub(super) fn image(&self) -> usize {
        self.channels * self.plane()
    }
    pub(super) fn out_height(&self) -> usize {
        (self.height - self.kernel) / self.stride + 1
    }
    pub(super) fn out_width(&self) -> usize {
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
    #[inline(always)]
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
                    } else if s == 2 {
                        every_other(&mut dst[at..at + len], &src[start..]);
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

/// `dst[i] = src[2 i]`. Written over pairs, which the compiler turns into vector loads and
/// shuffles: an iterator stepping by 2 compiles to one scalar load and store per value, which
/// took 4% of a 640x192 prediction in the stride-2 layers' patches.
#[inline(always)]
fn every_other(dst: &mut [f32], src: &[f32]) {
    let Some(last) = dst.len().checked_sub(1) else {
        return;
    };
    // The last value alone: its pair's second element may lie past the end of `src`.
    for (d, pair) in dst[..last].iter_mut().zip(src.chunks_exact(2)) {
        *d = pair[0];
    }
    dst[last] = src[2 * last];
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
pub(super) fn parallelism_for(blocks: usize) -> Parallelism {
    if blocks < 2 * rayon::current_num_threads() {
        Parallelism::Rayon(0)
    } else {
        Parallelism::None
    }
}

/// A pointer that blocks writing disjoint parts of one buffer share across threads.
#[derive(Clone, Copy)]
pub(super) struct Shared(pub *mut f32);

impl Shared {
    /// The element `offset` places on (a method, so that closures capture the whole
    /// wrapper rather than its pointer).
    ///
    /// # Safety
    /// As [`pointer::add`].
    pub(super) unsafe fn at(self, offset: usize) -> *mut f32 {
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
pub(super) unsafe fn product(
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

thread_local! {
    /// Each thread's patch and staging buffers, kept from block to block and call to call
    /// rather than allocated (and zeroed) for every piece of work.
    static SCRATCH: std::cell::Cell<[Vec<f32>; 2]> = std::cell::Cell::default();
}

/// `f` on this thread's two scratch buffers at `lens` elements (contents unspecified), run
/// compiled for the CPU's widest vectors: `f` must be an `#[inline(always)]` closure (see
/// [`wide`]). A block that the product's own threads start on this thread
/// meanwhile finds the buffers taken and makes its own.
#[inline(always)]
pub(super) fn with_scratch<R>(lens: [usize; 2], f: impl FnOnce([&mut [f32]; 2]) -> R) -> R {
    let mut buffers = SCRATCH.take();
    for (buffer, &len) in buffers.iter_mut().zip(&lens) {
        if buffer.len() < len {
            buffer.resize(len, 0.0);
        }
    }
    let [a, b] = &mut buffers;
    let result = wide(
        #[inline(always)]
        || f([&mut a[..lens[0]], &mut b[..lens[1]]]),
    );
    SCRATCH.set(buffers);
    result
}

/// The correlation of every image of `input` (laid out as `l`) with `weight` (`[c_out,
/// patch_rows]`), through `epilogue`: `[batch, c_out, out_height, out_width]`.
fn correlate(input: &[f32], l: Layout, weight: &[f32], epilogue: Epilogue) -> Vec<f32> {
    // Large planes at stride 1 need no patches (`shifted`). Strided windows, and the deep
    // layers' small planes, gather them: there the packed patches that the product reads
    // beat its reading hundreds of channel planes in place (measured at 640x192: layers 2-4
    // took 6 ms longer unpacked).
    if l.stride == 1 && l.out_plane() >= SHIFTED_PLANE {
        return super::shifted::correlate(input, l, weight, epilogue);
    }
    let (rows, plane) = (l.patch_rows(), l.out_plane());
    let c_out = weight.len() / rows;
    let len = l.batch * c_out * plane;
    // Every element is written once by its block's product (or copy) below, so the
    // buffer is not zeroed first.
    let mut out = Vec::<f32>::with_capacity(len);
    let blocks = l.blocks();
    let (dst, parallelism) = (Shared(out.as_mut_ptr()), parallelism_for(blocks.len()));
    let widest = Block::widest(&blocks);
    let staged = if blocks.iter().any(|b| b.images > 1) {
        c_out * widest
    } else {
        0
    };
    blocks.par_iter().for_each(|&block| {
        with_scratch(
            [rows * widest, staged],
            #[inline(always)]
            |[patch, staged]| {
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
                        epilogue.apply(values, channel, at(block.image + j, channel));
                    }
                }
            },
        )
    });
    // SAFETY: the blocks cover every output pixel of every image and channel.
    unsafe { out.set_len(len) };
    out
}

/// Partial sums of the weights' gradient: enough to spread over the threads, and a number
/// fixed by the shapes alone, so that the sum's rounding never depends on the scheduling
/// (a resumed training run must repeat the uninterrupted one bit for bit).
#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
const PARTIAL_SUMS: usize = 8;

/// The weights' gradient, `[c_out, patch_rows]`: for every block the output's gradient
/// there times the block's patches, summed.
#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
fn weight_gradient(input: &[f32], l: Layout, grad: &[f32], c_out: usize) -> Vec<f32> {
    let (rows, plane, blocks) = (l.patch_rows(), l.out_plane(), l.blocks());
    let parallelism = parallelism_for(blocks.len());
    let per_sum = blocks.len().div_ceil(PARTIAL_SUMS).max(1);
    let partial = |group: &[Block]| {
        // The group's first product writes every element, the others add to them.
        let mut sum = Vec::<f32>::with_capacity(c_out * rows);
        let mut patch = vec![0f32; rows * Block::widest(group)];
        let mut gathered = Vec::new();
        for (i, &block) in group.iter().enumerate() {
            let (n, columns) = (block.pixels, block.columns());
            wide(
                #[inline(always)]
                || l.patches(input, block, &mut patch),
            );
            let at = |image: usize| image * c_out * plane + block.first;
            // The gradient of whole images together, gathered as `[c_out, columns]`.
            let (lhs, stride) = if block.images == 1 {
                (grad[at(block.image)..].as_ptr(), plane)
            } else {
                gathered.resize(c_out * columns, 0.0);
                for (channel, row) in gathered.chunks_exact_mut(columns).enumerate() {
                    for (j, dst) in row.chunks_exact_mut(n).enumerate() {
                        dst.copy_from_slice(&grad[at(block.image + j) + channel * plane..][..n]);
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

/// [`ConvBackend::conv_affine`] and its residual variant on flex.
fn affine(
    x: FloatTensor<Flex>,
    weight: FloatTensor<Flex>,
    [scale, shift]: [FloatTensor<Flex>; 2],
    residual: Option<FloatTensor<Flex>>,
    window: ConvWindow,
    activation: Activation,
) -> FloatTensor<Flex> {
    let all_f32 = [&scale, &shift]
        .into_iter()
        .chain(residual.as_ref())
        .all(|t| t.dtype() == DType::F32);
    if !direct(&x, &weight, window) || !all_f32 {
        return super::composed_affine::<Flex>(
            x,
            weight,
            [scale, shift],
            residual,
            window,
            activation,
        );
    }
    let (scale, shift) = (host_f32(&scale), host_f32(&shift));
    let residual = residual.as_ref().map(host_f32);
    let epilogue = Epilogue {
        scale: Some(&scale),
        shift: Some(&shift),
        residual: residual.as_deref(),
        activation,
    };
    correlated(&x, &weight, window, epilogue)
}

/// The forward correlation of `x` with `weight` (`[c_out, c_in, k, k]`) through `epilogue`,
/// for [`direct`] inputs.
fn correlated(
    x: &FloatTensor<Flex>,
    weight: &FloatTensor<Flex>,
    window: ConvWindow,
    epilogue: Epilogue,
) -> FloatTensor<Flex> {
    let [c_out, _, k, _] = weight.shape().dims::<4>();
    let (input, l) = padded_input(x, k, window);
    let out = correlate(&input, l, &host_f32(weight), epilogue);
    tensor(out, [l.batch, c_out, l.out_height(), l.out_width()])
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
        let bias = host_f32(&bias);
        let epilogue = Epilogue {
            shift: Some(&bias),
            activation,
            ..Epilogue::NONE
        };
        correlated(&x, &weight, window, epilogue)
    }

    fn conv_affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        window: ConvWindow,
        activation: Activation,
    ) -> FloatTensor<Self> {
        affine(x, weight, [scale, shift], None, window, activation)
    }

    fn conv_affine_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        window: ConvWindow,
        activation: Activation,
    ) -> FloatTensor<Self> {
        affine(
            x,
            weight,
            [scale, shift],
            Some(residual),
            window,
            activation,
        )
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
        let grad_padded = correlate(&grad, l, &flipped, Epilogue::NONE);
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
                wide(
                    #[inline(always)]
                    || {
                        for ((d, y), g) in dst.iter_mut().zip(y).zip(g) {
                            *d = g * activation.slope(*y);
                        }
                    },
                )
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
