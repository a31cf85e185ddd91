//! Every path of the op against burn's convolution, forward and backward.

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
    // Planes under one block (whole images per product, the last group short), over
    // several blocks, and (at stride 1) large enough to go without patches, with an output
    // channel count that is no multiple of the vector width.
    let shapes = [
        [1, 5, 4, 6, 7],
        [3, 2, 1, 2, 9],
        [4, 16, 8, 5, 3],
        [5, 3, 2, 10, 10],
        [2, 2, 3, 20, 30],
        [2, 3, 5, 64, 70],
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
    for dims in [[1, 5, 4, 6, 7], [2, 16, 3, 9, 5], [1, 4, 3, 66, 64]] {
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

/// The inference op (a folded BatchNorm, a residual, ReLU) against burn's ops one by one.
#[test]
fn the_affine_op_matches_conv_then_scale_shift_residual_and_activation() {
    let device = DeviceSpec::Cpu.open().unwrap();
    let zero = |stride, padding| ConvWindow {
        stride,
        padding,
        border: Border::Zero,
    };
    let cases = [(zero(1, 1), 3), (zero(2, 3), 7), (zero(2, 0), 1)];
    for (window, k) in cases {
        for [b, c_in, c_out, h, w] in [[1, 5, 4, 6, 7], [3, 16, 8, 20, 30], [2, 8, 5, 64, 66]] {
            let x = seeded([b, c_in, h, w], 1, &device);
            let weight = seeded([c_out, c_in, k, k], 2, &device);
            let per_channel = |seed| seeded([1, 1, 1, c_out], seed, &device).reshape([c_out]);
            let (scale, shift) = (per_channel(3), per_channel(4));
            let plain =
                composed(window)(x.clone(), weight.clone(), Tensor::zeros([c_out], &device));
            let residual = seeded(plain.dims(), 5, &device);
            let affine = plain * scale.clone().reshape([1, c_out, 1, 1])
                + shift.clone().reshape([1, c_out, 1, 1]);
            for (with_residual, activation) in [
                (false, Activation::Identity),
                (false, Activation::Relu),
                (true, Activation::Relu),
                (true, Activation::Elu),
            ] {
                let residual = with_residual.then(|| residual.clone());
                let want = match &residual {
                    Some(r) => affine.clone() + r.clone(),
                    None => affine.clone(),
                };
                let want = match activation {
                    Activation::Identity => want,
                    Activation::Relu => burn::tensor::activation::relu(want),
                    Activation::Elu => burn::tensor::activation::elu(want, 1.0),
                };
                let pair = [scale.clone(), shift.clone()];
                let got = conv_affine(
                    x.clone(),
                    weight.clone(),
                    pair,
                    residual,
                    window,
                    activation,
                );
                assert_close(
                    &flat(got),
                    &flat(want),
                    &format!("{window:?} {activation:?} residual {with_residual}"),
                );
            }
        }
    }
}
