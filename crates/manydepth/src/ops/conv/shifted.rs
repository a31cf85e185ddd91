//! Stride-1 correlations without a patch matrix. With the input padded, an output pixel's
//! position counted along the padded rows (`y * padded_width + x`) reads tap `(ky, kx)` at that
//! position plus `ky * padded_width + kx`: for a run of positions, one tap's inputs are a
//! shifted window of each channel's plane. So a block of positions is the sum of one product per
//! tap: the window `[n, c_in]` (positions down, channels across, read in place) times that
//! tap's weights `[c_in, c_out]`. With the positions as the product's rows, the matrix kernel
//! reads the window straight from the planes, unpacked, and only the small weight matrix is
//! rearranged (once per call); the positions past the output's width are computed and dropped
//! when the block is copied out. Neither an im2col buffer (`c_in k^2` rows per block) nor the
//! matrix library's packing of it is made.

use rayon::prelude::*;

use super::epilogue::Epilogue;
use super::flex::{parallelism_for, product, with_scratch, Layout, Shared};

/// The block's positions for `c_out` output channels: a staged block of about 64 KB (256
/// positions at 64 channels and more, more positions for fewer channels, where each product
/// is small).
fn block_len(c_out: usize) -> usize {
    256 * (64 / c_out.max(1)).max(1)
}

/// [`super::flex`]'s correlation for stride-1 windows: `input` holds the padded images laid out
/// as `l`, `weight` is `[c_out, c_in, k, k]`; returns `[batch, c_out, out_height, out_width]`.
pub(super) fn correlate(input: &[f32], l: Layout, weight: &[f32], epilogue: Epilogue) -> Vec<f32> {
    debug_assert_eq!(l.stride, 1);
    let (k, width) = (l.kernel, l.width);
    let (oh, ow) = (l.out_height(), l.out_width());
    let taps = k * k;
    let c_in = l.channels;
    let c_out = weight.len() / (c_in * taps);
    // Positions per image along the padded rows, up to the last output pixel: the last tap
    // of the last one reads the plane's last element.
    let span = (oh - 1) * width + ow;
    assert!(input.len() >= l.batch * l.image(), "the padded images");
    let len = l.batch * c_out * oh * ow;
    let mut out = Vec::<f32>::with_capacity(len);
    let n_max = block_len(c_out).min(span);
    let blocks: Vec<(usize, usize)> = (0..l.batch)
        .flat_map(|image| (0..span).step_by(n_max).map(move |first| (image, first)))
        .collect();
    // The weights tap by tap, each `[c_out, c_in]` row-major: the product's right-hand side
    // `[c_in, c_out]` with unit row stride.
    let mut by_tap = vec![0f32; weight.len()];
    for (co_ci, taps_of) in weight.chunks_exact(taps).enumerate() {
        for (tap, &w) in taps_of.iter().enumerate() {
            by_tap[tap * c_out * c_in + co_ci] = w;
        }
    }
    let (dst, parallelism) = (Shared(out.as_mut_ptr()), parallelism_for(blocks.len()));
    blocks.par_iter().for_each(|&(image, first)| {
        let n = n_max.min(span - first);
        with_scratch(
            [c_out * n, 0],
            #[inline(always)]
            |[staged, _]| {
                let base = image * l.image() + first;
                for tap in 0..taps {
                    let shift = tap / k * width + tap % k;
                    // SAFETY: staged is [c_out, n], the product's [n, c_out] with unit row
                    // stride; the tap's weights are c_out rows of c_in; the window's last
                    // element, position first + n - 1 <= span - 1 of channel c_in - 1 shifted by
                    // at most (k - 1) * (width + 1), is its image's last element at most.
                    unsafe {
                        product(
                            (n, c_out, c_in),
                            (staged.as_mut_ptr(), 1, n),
                            tap > 0,
                            (input.as_ptr().add(base + shift), 1, l.plane()),
                            (by_tap.as_ptr().add(tap * c_out * c_in), 1, c_in),
                            parallelism,
                        );
                    }
                }
                // The block's positions row by row: the output's columns of each padded row (a
                // block may start or end among a row's dropped positions).
                let last = first + n - 1;
                for y in first / width..=last / width {
                    let x0 = first.saturating_sub(y * width);
                    let x1 = (last + 1 - y * width).min(ow);
                    if x0 >= x1 {
                        continue;
                    }
                    let valid = x1 - x0;
                    for channel in 0..c_out {
                        let at = ((image * c_out + channel) * oh + y) * ow + x0;
                        let from = &staged[channel * n + (y * width + x0 - first)..][..valid];
                        // SAFETY: the output's pixels x0..x1 of row y of this channel, which no
                        // other block writes; written through the pointer, as they are not
                        // initialised.
                        let values = unsafe {
                            let row = dst.at(at);
                            std::ptr::copy_nonoverlapping(from.as_ptr(), row, valid);
                            std::slice::from_raw_parts_mut(row, valid)
                        };
                        epilogue.apply(values, channel, at);
                    }
                }
            },
        )
    });
    // SAFETY: the blocks cover every position, so every output pixel of every channel.
    unsafe { out.set_len(len) };
    out
}
