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
//! gradient is taken from the output, so no separate tensors are made for it. At inference a
//! ResNet convolution's BatchNorm (folded into a scale and shift per channel), its residual and
//! its ReLU are applied the same way ([`conv_affine`]).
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
    /// # Panics
    /// On a [`Border::Reflect`] window whose padding is not 1 (the only one the ops run).
    fn assert_runnable(&self) {
        assert!(
            self.border == Border::Zero || self.padding == 1,
            "a reflected border is one pixel wide"
        );
    }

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
    /// ReLU: `x` above zero, zero otherwise.
    Relu,
}

impl Activation {
    /// The derivative at the input whose activation is `output`.
    #[inline(always)]
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
    fn slope(self, output: f32) -> f32 {
        match self {
            Self::Identity => 1.0,
            Self::Elu if output > 0.0 => 1.0,
            // exp(x) = ELU(x) + 1 below zero.
            Self::Elu => output + 1.0,
            Self::Relu if output > 0.0 => 1.0,
            Self::Relu => 0.0,
        }
    }
}

/// Backends that run [`conv`].
#[backend_extension(Autodiff: cfg(feature = "train"), Flex: cfg(feature = "flex"), Cube: cfg(feature = "cubecl"))]
pub(crate) trait ConvBackend: burn::backend::Backend {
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

    /// See [`conv_affine`] (without a residual).
    fn conv_affine(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        window: ConvWindow,
        activation: Activation,
    ) -> FloatTensor<Self> {
        composed_affine::<Self>(x, weight, [scale, shift], None, window, activation)
    }

    /// See [`conv_affine`] (with a residual; the extension macro takes no optional tensor).
    fn conv_affine_residual(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        scale: FloatTensor<Self>,
        shift: FloatTensor<Self>,
        residual: FloatTensor<Self>,
        window: ConvWindow,
        activation: Activation,
    ) -> FloatTensor<Self> {
        composed_affine::<Self>(
            x,
            weight,
            [scale, shift],
            Some(residual),
            window,
            activation,
        )
    }

    /// The gradient before `activation`, given its `output` and the gradient there.
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
    fn activation_backward(
        output: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        activation: Activation,
    ) -> FloatTensor<Self> {
        composed_activation_backward::<Self>(output, grad, activation)
    }

    /// The gradient of [`conv`] with respect to `x`, given the output's gradient `grad`.
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
    fn conv_x_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        window: ConvWindow,
    ) -> FloatTensor<Self> {
        composed_x_backward::<Self>(x, weight, grad, window)
    }

    /// The gradient of [`conv`] with respect to `weight`, given the output's gradient `grad`.
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
    fn conv_weight_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        window: ConvWindow,
    ) -> FloatTensor<Self> {
        weight_grad_by_taps::<Self>(x, weight, grad, window)
    }

    /// The gradient of [`conv`] with respect to `bias`, given the output's gradient `grad`.
    #[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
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

/// `activation(conv(x, weight) * scale + shift + residual)`, `scale` and `shift` per output
/// channel: a convolution, the BatchNorm after it (its running statistics folded into `scale`
/// and `shift`), a residual connection and the activation as one op, the output written once.
/// For inference: on an autodiff device it is composed of burn's ops.
///
/// # Shapes
/// - `x`, `weight`: as [`conv`]
/// - `scale`, `shift`: `[c_out]`
/// - `residual`, output: as [`conv`]'s output
pub(crate) fn conv_affine(
    x: Tensor<4>,
    weight: Tensor<4>,
    [scale, shift]: [Tensor<1>; 2],
    residual: Option<Tensor<4>>,
    window: ConvWindow,
    activation: Activation,
) -> Tensor<4> {
    window.assert_runnable();
    let (x, weight) = (x.into_dispatch(), weight.into_dispatch());
    let (scale, shift) = (scale.into_dispatch(), shift.into_dispatch());
    Tensor::from_dispatch(match residual {
        Some(residual) => <Dispatch as ConvBackend>::conv_affine_residual(
            x,
            weight,
            scale,
            shift,
            residual.into_dispatch(),
            window,
            activation,
        ),
        None => <Dispatch as ConvBackend>::conv_affine(x, weight, scale, shift, window, activation),
    })
}

fn activated(
    x: Tensor<4>,
    weight: Tensor<4>,
    bias: Tensor<1>,
    window: ConvWindow,
    activation: Activation,
) -> Tensor<4> {
    window.assert_runnable();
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

fn composed_affine<B: burn::backend::Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    [scale, shift]: [FloatTensor<B>; 2],
    residual: Option<FloatTensor<B>>,
    window: ConvWindow,
    activation: Activation,
) -> FloatTensor<B> {
    let per_channel = |t: FloatTensor<B>| {
        let c = t.shape()[0];
        B::float_reshape(t, Shape::new([1, c, 1, 1]))
    };
    let out = B::conv2d(conv_input::<B>(x, window), weight, None, options(window));
    let out = B::float_add(B::float_mul(out, per_channel(scale)), per_channel(shift));
    let out = match residual {
        Some(residual) => B::float_add(out, residual),
        None => out,
    };
    composed_activation::<B>(out, activation)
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
        Activation::Relu => B::relu(x),
    }
}

#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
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
        Activation::Relu => B::relu_backward(output, grad),
    }
}

#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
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
#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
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
#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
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
mod autodiff;

#[cfg(feature = "cubecl")]
impl ConvBackend for burn::backend::Cube {}

#[cfg(feature = "flex")]
mod epilogue;
#[cfg(feature = "flex")]
mod flex;
#[cfg(feature = "flex")]
mod padding;
#[cfg(feature = "flex")]
mod shifted;

#[cfg(test)]
mod tests;
