//! The GPU path against the CPU one: the CubeCL cost-volume kernel against the flex kernel and
//! the convolution op with its gradients against flex's, on the device `MANYDEPTH_DEVICE` names
//! (e.g. `wgpu`, which Mesa's lavapipe runs on a CPU). Without such a device the comparison is
//! flex against itself.

use burn::tensor::{Device, Tensor, TensorData};
use manydepth_testkit::{test_device, values};

use super::{conv, cost_volume, Border, ConvWindow};
use crate::geometry::{invert4, matrix_tensor};
use crate::Intrinsics;

/// Deterministic pseudo-random values in [0, 1).
fn noise(n: usize, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2_654_435_761).max(1);
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            s as f32 / u32::MAX as f32
        })
        .collect()
}

/// The cost volume of random features with a real pose and a zero one, on `device`.
fn volume(device: &Device) -> (Vec<f32>, Vec<f32>) {
    let (b, n, c, h, w, d) = (2, 2, 16, 24, 40, 12);
    let current = Tensor::<4>::from_data(
        TensorData::new(noise(b * c * h * w, 1), [b, c, h, w]),
        device,
    );
    let lookup = Tensor::<5>::from_data(
        TensorData::new(noise(b * n * c * h * w, 2), [b, n, c, h, w]),
        device,
    );
    // Frame 0: a forward motion with a small turn; frame 1 of item 1: no pose (skipped).
    let mut poses: Vec<f32> = vec![];
    for item in 0..b {
        for frame in 0..n {
            let mut m = [[0.0f32; 4]; 4];
            if !(item == 1 && frame == 1) {
                let (s, co) = (0.02f32 * (frame + 1) as f32).sin_cos();
                m = [
                    [co, 0.0, s, 0.05],
                    [0.0, 1.0, 0.0, -0.02],
                    [-s, 0.0, co, -0.4 * (frame + 1) as f32],
                    [0.0, 0.0, 0.0, 1.0],
                ];
            }
            poses.extend(m.iter().flatten());
        }
    }
    let poses = Tensor::<4>::from_data(TensorData::new(poses, [b, n, 4, 4]), device);
    let k = Intrinsics::KITTI.scaled(w as f64, h as f64);
    let inv = invert4(k).unwrap();
    let bins: Vec<f32> = (0..d).map(|i| 1.0 + 2.0 * i as f32).collect();
    let (volume, missing) = cost_volume(
        current,
        lookup,
        poses,
        matrix_tensor(&k, b, device),
        matrix_tensor(&inv, b, device),
        Tensor::<1>::from_floats(bins.as_slice(), device),
    );
    (values(volume).1, values(missing).1)
}

#[test]
fn the_device_kernel_matches_the_cpu_kernel() {
    let device = test_device();
    let (cpu_volume, cpu_missing) = volume(&crate::DeviceSpec::Cpu.open().unwrap());
    let (volume, missing) = volume(&device);
    let scale = cpu_volume.iter().fold(0f32, |m, v| m.max(v.abs()));
    let diff = cpu_volume
        .iter()
        .zip(&volume)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    let same_mask = cpu_missing
        .iter()
        .zip(&missing)
        .filter(|(a, b)| a == b)
        .count() as f64
        / cpu_missing.len() as f64;
    eprintln!("{device:?}: volume max diff {diff:e} of max {scale:e}; masks equal on {same_mask}");
    assert!(cpu_missing.contains(&0.0) && cpu_missing.contains(&1.0));
    // A projection that lands within float rounding of the edge mask may flip one entry.
    assert!(same_mask > 0.999, "masks equal on {same_mask}");
    assert!(diff <= 1e-4 * scale, "volume differs by {diff:e}");
}

/// A convolution (`window`, a `k`x`k` kernel) and its gradients, from fixed inputs, on `device`.
fn convolution(device: &Device, window: ConvWindow, k: usize, size: [usize; 5]) -> Vec<Vec<f32>> {
    let device = device.clone().autodiff();
    let [b, c_in, c_out, h, w] = size;
    let input = |n: usize, seed: u32, shape: [usize; 4]| {
        Tensor::<4>::from_data(TensorData::new(noise(n, seed), shape), &device).require_grad()
    };
    let x = input(b * c_in * h * w, 3, [b, c_in, h, w]);
    let weight = input(c_out * c_in * k * k, 4, [c_out, c_in, k, k]);
    let bias = Tensor::<1>::from_floats(noise(c_out, 5).as_slice(), &device).require_grad();
    let out = conv(x.clone(), weight.clone(), bias.clone(), window);
    let weighting = input(out.shape().num_elements(), 6, out.dims());
    let grads = (out.clone() * weighting).sum().backward();
    vec![
        values(out).1,
        values(x.grad(&grads).unwrap()).1,
        values(weight.grad(&grads).unwrap()).1,
        bias.grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap(),
    ]
}

/// burn 0.22.1's CubeCL weight gradient is wrong for output planes above about 20 000 pixels
/// (the op computes its own there): the sizes cover those planes.
#[test]
fn the_convolution_and_its_gradients_match_the_cpu() {
    let device = test_device();
    let cpu_device = crate::DeviceSpec::Cpu.open().unwrap();
    let same = ConvWindow::same_3x3;
    let stem = ConvWindow {
        stride: 2,
        padding: 3,
        border: Border::Zero,
    };
    for (window, k, size) in [
        (same(Border::Zero), 3, [2, 8, 4, 12, 20]),
        (same(Border::Reflect), 3, [2, 8, 4, 12, 20]),
        // The depth decoder's last two layers at the training step's parity size (320x96).
        (same(Border::Reflect), 3, [2, 16, 16, 96, 320]),
        (same(Border::Reflect), 3, [2, 16, 1, 96, 320]),
        // A ResNet stem at 640x192.
        (stem, 7, [1, 3, 8, 192, 640]),
    ] {
        let cpu = convolution(&cpu_device, window, k, size);
        for (name, (want, got)) in ["output", "d x", "d weight", "d bias"]
            .iter()
            .zip(cpu.iter().zip(&convolution(&device, window, k, size)))
        {
            let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = want
                .iter()
                .zip(got)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            eprintln!("{device:?} {window:?} {size:?} {name}: max diff {diff:e} of max {scale:e}");
            assert!(
                diff <= 1e-5 * scale,
                "{window:?} {size:?} {name} differs by {diff:e}"
            );
        }
    }
}
