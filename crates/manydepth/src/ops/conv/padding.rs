//! The flex kernels' borders: the input padded once per call (zeros or one reflected pixel)
//! before the patch and shifted kernels slide over it, and the gradient of that padding.

use burn::backend::tensor::FloatTensor;
use burn::backend::{Flex, TensorMetadata};
use rayon::prelude::*;

use super::flex::Layout;
use super::{Border, ConvWindow};
use crate::ops::{host_f32, reflect_index};

/// `x` padded as `window` says, and its layout under a `kernel`-wide window.
pub(super) fn padded_input(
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

/// Every image of `x` (`[batch, channels, height, width]`) with `padding` pixels of
/// `border` on each side.
fn pad(x: &[f32], [batch, channels, h, w]: [usize; 4], padding: usize, border: Border) -> Vec<f32> {
    use std::mem::MaybeUninit;
    // Both make the writes below cover the whole buffer.
    assert_eq!(x.len(), batch * channels * h * w, "the images' values");
    assert!(
        border == Border::Zero || padding == 1,
        "a reflected border is one pixel"
    );
    let (hp, wp) = (h + 2 * padding, w + 2 * padding);
    let len = batch * channels * hp * wp;
    // Every element is written once below (a zeroed buffer cost a memset of the whole input:
    // 1.4% of a prediction).
    let mut padded = Vec::<f32>::with_capacity(len);
    let planes = x
        .par_chunks_exact(h * w)
        .zip(padded.spare_capacity_mut()[..len].par_chunks_exact_mut(hp * wp));
    planes.for_each(|(plane, out)| {
        let fill = |dst: &mut [MaybeUninit<f32>]| dst.iter_mut().for_each(|d| _ = d.write(0.0));
        for (py, dst) in out.chunks_exact_mut(wp).enumerate() {
            let y = match border {
                Border::Zero if py < padding || py >= h + padding => {
                    fill(dst);
                    continue;
                }
                Border::Zero => py - padding,
                Border::Reflect => reflect_index(py, h),
            };
            let row = &plane[y * w..(y + 1) * w];
            let (left, rest) = dst.split_at_mut(padding);
            let (middle, right) = rest.split_at_mut(w);
            middle
                .iter_mut()
                .zip(row)
                .for_each(|(d, v)| _ = d.write(*v));
            match border {
                Border::Zero => {
                    fill(left);
                    fill(right);
                }
                Border::Reflect => {
                    left[0].write(row[1]);
                    right[0].write(row[w - 2]);
                }
            }
        }
    });
    // SAFETY: every element of every plane was written above: `x` holds batch x channels planes
    // (asserted), and a reflected border is one row and column on each side (asserted).
    unsafe { padded.set_len(len) };
    padded
}

/// The gradient of [`pad`] by one reflected pixel: each padded plane's border added onto
/// the pixels it copied.
#[cfg_attr(not(feature = "train"), allow(dead_code))] // the backward pass: training only
pub(super) fn fold_reflection_f32(grad: &[f32], [batch, channels, h, w]: [usize; 4]) -> Vec<f32> {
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
