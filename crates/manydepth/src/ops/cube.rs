//! The cost volume as CubeCL kernels, for the GPU backends (CUDA, wgpu, Vulkan).
//!
//! The same computation as the flex kernel in [`super::cost_volume`], with the same floating
//! point order where it decides the masks: one thread per (item, plane, pixel) accumulates the
//! channel-mean L1 distance over the lookup frames, then one thread per (item, pixel) marks the
//! missing entries and fills them with the pixel's maximum over planes.

use burn::backend::Cube;
use burn::tensor::{DType, Shape};
use burn_cubecl::cubecl;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_dtype;
use burn_cubecl::tensor::CubeTensor;

use cubecl::prelude::*;
use cubecl::{calculate_cube_count_elemwise, CubeDim};

use super::cost_volume::BORDER;

/// Accumulates one (item, plane, pixel) of the volume over the lookup frames and writes the
/// mean over the frames that matched (0 where none did).
#[cube(launch)]
fn accumulate_kernel(
    current: &Tensor<f32>,
    lookup: &Tensor<f32>,
    poses: &Tensor<f32>,
    k: &Tensor<f32>,
    inv_k: &Tensor<f32>,
    bins: &Tensor<f32>,
    volume: &mut Tensor<f32>,
) {
    let planes = volume.shape(1);
    let h = volume.shape(2);
    let w = volume.shape(3);
    let pos = ABSOLUTE_POS;
    if pos >= volume.shape(0) * planes * h * w {
        terminate!();
    }
    let x = pos % w;
    let y = (pos / w) % h;
    let d = (pos / (w * h)) % planes;
    let b = pos / (w * h * planes);
    let frames = lookup.shape(1);
    let channels = current.shape(1);
    let plane = h * w;
    let border = BORDER;

    let mut cost = 0.0f32;
    let mut count = 0.0f32;
    if h > 2 * border
        && w > 2 * border
        && x >= border
        && x < w - border
        && y >= border
        && y < h - border
    {
        let kb = b * 16;
        let xf = f32::cast_from(x);
        let yf = f32::cast_from(y);
        let depth = bins[d];
        // invK·[x, y, 1], then scaled by the plane's depth, as the flex kernel does.
        let r0 = inv_k[kb] * xf + inv_k[kb + 1] * yf + inv_k[kb + 2];
        let r1 = inv_k[kb + 4] * xf + inv_k[kb + 5] * yf + inv_k[kb + 6];
        let r2 = inv_k[kb + 8] * xf + inv_k[kb + 9] * yf + inv_k[kb + 10];
        let cam0 = depth * r0;
        let cam1 = depth * r1;
        let cam2 = depth * r2;
        let wm1 = f32::cast_from(w - 1);
        let hm1 = f32::cast_from(h - 1);
        let lo = f32::cast_from(border);
        let x_hi = f32::cast_from(w - border);
        let y_hi = f32::cast_from(h - border);
        for n in 0..frames {
            let pb = (b * frames + n) * 16;
            let mut pose_sum = 0.0f32;
            for i in 0..16usize {
                pose_sum += poses[pb + i];
            }
            // An all-zero pose marks a frame without a usable lookup image.
            if pose_sum != 0.0 {
                let row0 = projected_row(k, poses, kb, pb, 0, cam0, cam1, cam2);
                let row1 = projected_row(k, poses, kb, pb, 1, cam0, cam1, cam2);
                let z = projected_row(k, poses, kb, pb, 2, cam0, cam1, cam2) + 1e-7;
                let u = (row0 / z / wm1 - 0.5) * 2.0;
                let v = (row1 / z / hm1 - 0.5) * 2.0;
                let xe = (u / 2.0 + 0.5) * wm1;
                let ye = (v / 2.0 + 0.5) * hm1;
                if xe >= lo && xe <= x_hi && ye >= lo && ye <= y_hi {
                    let ix = (u + 1.0) / 2.0 * wm1;
                    let iy = (v + 1.0) / 2.0 * hm1;
                    let lookup_base = (b * frames + n) * channels * plane;
                    let current_base = b * channels * plane + y * w + x;
                    let diff =
                        sampled_difference(current, lookup, ix, iy, lookup_base, current_base, w);
                    if diff > 0.0 {
                        cost += diff;
                        count += 1.0;
                    }
                }
            }
        }
    }
    volume[pos] = cost / (count + 1e-7);
}

/// Row `r` of K·T applied to the camera point: ((K·T)[r] · [cam, 1]), K at `kb` and T at `pb`
/// (row-major 4x4).
#[cube]
#[allow(clippy::too_many_arguments)]
fn projected_row(
    k: &Tensor<f32>,
    poses: &Tensor<f32>,
    kb: usize,
    pb: usize,
    r: usize,
    cam0: f32,
    cam1: f32,
    cam2: f32,
) -> f32 {
    let mut p = Array::<f32>::new(4usize);
    for c in 0..4usize {
        let mut v = 0.0f32;
        for i in 0..4usize {
            v += k[kb + r * 4 + i] * poses[pb + i * 4 + c];
        }
        p[c] = v;
    }
    p[0] * cam0 + p[1] * cam1 + p[2] * cam2 + p[3]
}

/// The channel-mean L1 distance between the current frame's pixel (`current_base`, channel 0)
/// and the lookup frame (`lookup_base`, `w` wide) sampled bilinearly at `(ix, iy)`; inside the
/// edge mask all four corners are in bounds.
#[cube]
fn sampled_difference(
    current: &Tensor<f32>,
    lookup: &Tensor<f32>,
    ix: f32,
    iy: f32,
    lookup_base: usize,
    current_base: usize,
    w: usize,
) -> f32 {
    let channels = current.shape(1);
    let plane = current.shape(2) * w;
    let x0f = ix.floor();
    let y0f = iy.floor();
    let fx = ix - x0f;
    let fy = iy - y0f;
    let wnw = (1.0 - fx) * (1.0 - fy);
    let wne = fx * (1.0 - fy);
    let wsw = (1.0 - fx) * fy;
    let wse = fx * fy;
    let corner = usize::cast_from(y0f) * w + usize::cast_from(x0f);
    let mut sum = 0.0f32;
    for ch in 0..channels {
        let base = lookup_base + ch * plane + corner;
        let warped = lookup[base] * wnw
            + lookup[base + 1] * wne
            + lookup[base + w] * wsw
            + lookup[base + w + 1] * wse;
        sum += f32::abs(warped - current[current_base + ch * plane]);
    }
    sum / f32::cast_from(channels)
}

/// Marks the entries no frame matched and fills them with the pixel's maximum over planes.
#[cube(launch)]
fn finish_kernel(volume: &mut Tensor<f32>, missing: &mut Tensor<f32>) {
    let planes = volume.shape(1);
    let plane = volume.shape(2) * volume.shape(3);
    let pos = ABSOLUTE_POS;
    if pos >= volume.shape(0) * plane {
        terminate!();
    }
    let b = pos / plane;
    let i = pos % plane;
    let base = b * planes * plane + i;
    let mut max = f32::min_value();
    for d in 0..planes {
        max = f32::max(max, volume[base + d * plane]);
    }
    for d in 0..planes {
        let at = base + d * plane;
        if volume[at] == 0.0 {
            missing[at] = 1.0;
            volume[at] = max;
        } else {
            missing[at] = 0.0;
        }
    }
}

/// The volume and its missing mask, `[batch, planes, h, w]` each, from f32 inputs laid out
/// as the flex kernel takes them.
impl super::CostVolumeBackend for Cube {
    fn cost_volume(
        current: CubeTensor,
        lookup: CubeTensor,
        poses: CubeTensor,
        k: CubeTensor,
        inv_k: CubeTensor,
        depth_bins: CubeTensor,
    ) -> (CubeTensor, CubeTensor) {
        let [batch, _, h, w] = current.meta.shape().dims();
        let planes = depth_bins.meta.shape().num_elements();
        let (client, device) = (current.client.clone(), current.device.clone());
        let shape = Shape::new([batch, planes, h, w]);
        let volume = empty_device_dtype(client.clone(), device.clone(), shape.clone(), DType::F32);
        let missing = empty_device_dtype(client.clone(), device, shape.clone(), DType::F32);

        let n = shape.num_elements();
        let dim = CubeDim::new(&client, n);
        let count = calculate_cube_count_elemwise(&client, n, dim);
        accumulate_kernel::launch(
            &client,
            count,
            dim,
            into_contiguous(current).into_tensor_arg(),
            into_contiguous(lookup).into_tensor_arg(),
            into_contiguous(poses).into_tensor_arg(),
            into_contiguous(k).into_tensor_arg(),
            into_contiguous(inv_k).into_tensor_arg(),
            into_contiguous(depth_bins).into_tensor_arg(),
            volume.clone().into_tensor_arg(),
        );
        let n = batch * h * w;
        let dim = CubeDim::new(&client, n);
        let count = calculate_cube_count_elemwise(&client, n, dim);
        finish_kernel::launch(
            &client,
            count,
            dim,
            volume.clone().into_tensor_arg(),
            missing.clone().into_tensor_arg(),
        );
        (volume, missing)
    }
}
