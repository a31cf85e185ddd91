//! The adaptive cost volume: plane-sweep matching of layer-1 features without gradients.
//!
//! For each depth plane the current frame's pixel centres are back-projected, moved into each
//! lookup frame by its pose, projected and sampled bilinearly (zero padding, corner-aligned), and
//! the channel-mean L1 distance to the current features is accumulated. This is computed in one
//! pass per plane: the 96 warped feature maps the published code materialises never exist.

use rayon::prelude::*;

use super::wide;

/// Shapes of one cost-volume call, batch first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct CostVolumeDims {
    /// Items in the batch.
    pub batch: usize,
    /// Lookup frames per item.
    pub frames: usize,
    /// Feature channels.
    pub channels: usize,
    /// Feature-map height.
    pub height: usize,
    /// Feature-map width.
    pub width: usize,
    /// Depth planes.
    pub planes: usize,
}

/// Host inputs, all row-major f32: `current` (B,C,H,W), `lookup` (B,N,C,H,W), `poses` (B,N,4,4),
/// `k` and `inv_k` (B,4,4), `depth_bins` (D).
pub(crate) struct CostVolumeInputs<'a> {
    /// The current frame's features.
    pub current: &'a [f32],
    /// The lookup frames' features.
    pub lookup: &'a [f32],
    /// Current-to-lookup transforms.
    pub poses: &'a [f32],
    /// Intrinsics at the feature resolution.
    pub k: &'a [f32],
    /// Their inverse.
    pub inv_k: &'a [f32],
    /// Plane depths.
    pub depth_bins: &'a [f32],
}

/// The volume (B,D,H,W), with missing entries replaced by the pixel's maximum over planes, and
/// the missing mask (B,D,H,W) as 0/1.
pub(crate) struct CostVolumeOutputs {
    /// Mean feature distance per plane and pixel.
    pub volume: Vec<f32>,
    /// 1 where no lookup frame matched.
    pub missing: Vec<f32>,
}

/// Pixels this close to the border are never matched (the published edge mask).
pub(crate) const BORDER: usize = 2;

/// Computes the cost volume on the CPU, parallel over depth planes.
pub(crate) fn cost_volume_cpu(
    dims: CostVolumeDims,
    inputs: &CostVolumeInputs,
) -> CostVolumeOutputs {
    let CostVolumeDims {
        batch,
        frames,
        channels,
        height,
        width,
        planes,
    } = dims;
    let plane = height * width;
    let fmap = channels * plane;
    assert_eq!(inputs.current.len(), batch * fmap, "current features");
    assert_eq!(
        inputs.lookup.len(),
        batch * frames * fmap,
        "lookup features"
    );
    assert_eq!(inputs.poses.len(), batch * frames * 16, "poses");
    assert_eq!(inputs.k.len(), batch * 16, "K");
    assert_eq!(inputs.inv_k.len(), batch * 16, "invK");
    assert_eq!(inputs.depth_bins.len(), planes, "depth bins");

    let mut volume = vec![0f32; batch * planes * plane];
    let mut missing = vec![0f32; batch * planes * plane];
    for b in 0..batch {
        let current = to_channels_last(&inputs.current[b * fmap..(b + 1) * fmap], channels, plane);
        let rays = pixel_rays(&inputs.inv_k[b * 16..(b + 1) * 16], height, width);
        let vol = &mut volume[b * planes * plane..(b + 1) * planes * plane];
        let mut counts = vec![0u16; planes * plane];
        for n in 0..frames {
            let pose = &inputs.poses[(b * frames + n) * 16..(b * frames + n + 1) * 16];
            // An all-zero pose marks a frame without a usable lookup image (mono mode, start of
            // sequence, the zero-cost-volume augmentation); the published test is `sum == 0`.
            if pose.iter().sum::<f32>() == 0.0 {
                continue;
            }
            let offset = (b * frames + n) * fmap;
            let lookup = to_channels_last(&inputs.lookup[offset..offset + fmap], channels, plane);
            let proj = projection(&inputs.k[b * 16..(b + 1) * 16], pose);
            let frame = Frame {
                current: &current,
                lookup: &lookup,
                rays: &rays,
                proj,
                channels,
                height,
                width,
            };
            vol.par_chunks_mut(plane)
                .zip(counts.par_chunks_mut(plane))
                .zip(inputs.depth_bins.par_iter())
                .for_each(|((costs, counts), &depth)| frame.accumulate(depth, costs, counts));
        }
        let miss = &mut missing[b * planes * plane..(b + 1) * planes * plane];
        wide(
            #[inline(always)]
            || finish(vol, &counts, miss, planes, plane),
        );
    }
    CostVolumeOutputs { volume, missing }
}

/// Channels summed side by side in the matching cost.
const LANES: usize = 16;

/// One lookup frame's matching context.
struct Frame<'a> {
    current: &'a [f32],
    lookup: &'a [f32],
    rays: &'a [[f32; 3]],
    /// The top three rows of K·T.
    proj: [[f32; 4]; 3],
    channels: usize,
    height: usize,
    width: usize,
}

impl Frame<'_> {
    /// Adds this frame's matching cost at one depth to a plane of costs, the loop compiled for
    /// the CPU's widest vectors.
    fn accumulate(&self, depth: f32, costs: &mut [f32], counts: &mut [u16]) {
        let (h, w) = (self.height, self.width);
        if h <= 2 * BORDER || w <= 2 * BORDER {
            return;
        }
        wide(
            #[inline(always)]
            || {
                for y in BORDER..h - BORDER {
                    for x in BORDER..w - BORDER {
                        let i = y * w + x;
                        if let Some(diff) = self.cost(depth, x, y) {
                            costs[i] += diff;
                            counts[i] += 1;
                        }
                    }
                }
            },
        )
    }

    /// The channel-mean distance between the current features at pixel (x, y) and the lookup
    /// features where that pixel lands at `depth`; none outside the edge mask or where the
    /// distance is zero.
    #[inline(always)]
    fn cost(&self, depth: f32, x: usize, y: usize) -> Option<f32> {
        let (h, w, c) = (self.height, self.width, self.channels);
        let (wm1, hm1) = ((w - 1) as f32, (h - 1) as f32);
        let p = &self.proj;
        let i = y * w + x;
        let r = self.rays[i];
        let cam = [depth * r[0], depth * r[1], depth * r[2]];
        let row = |k: usize| p[k][0] * cam[0] + p[k][1] * cam[1] + p[k][2] * cam[2] + p[k][3];
        let z = row(2) + 1e-7;
        // Normalised to [-1, 1] exactly as the published projector does, then mapped back the
        // way grid_sample and the edge mask do, so that the masks agree bit for bit.
        let u = (row(0) / z / wm1 - 0.5) * 2.0;
        let v = (row(1) / z / hm1 - 0.5) * 2.0;
        let xe = (u / 2.0 + 0.5) * wm1;
        let ye = (v / 2.0 + 0.5) * hm1;
        let lo = BORDER as f32;
        if !(xe >= lo && xe <= (w - BORDER) as f32 && ye >= lo && ye <= (h - BORDER) as f32) {
            return None;
        }
        let ix = (u + 1.0) / 2.0 * wm1;
        let iy = (v + 1.0) / 2.0 * hm1;
        // Positive inside the edge mask, so truncation is the floor (and no call to libm).
        let (x0, y0) = (ix as usize, iy as usize);
        let (fx, fy) = (ix - x0 as f32, iy - y0 as f32);
        let (wnw, wne) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy));
        let (wsw, wse) = ((1.0 - fx) * fy, fx * fy);
        // Inside the edge mask all four corners are in bounds (x0 + 1 <= w - 1).
        let base = (y0 * w + x0) * c;
        let nw = &self.lookup[base..base + c];
        let ne = &self.lookup[base + c..base + 2 * c];
        let sw = &self.lookup[base + w * c..base + w * c + c];
        let se = &self.lookup[base + w * c + c..base + w * c + 2 * c];
        let cur = &self.current[i * c..(i + 1) * c];
        let warped = |ch: usize| nw[ch] * wnw + ne[ch] * wne + sw[ch] * wsw + se[ch] * wse;
        // Sixteen running sums rather than one, so that the sum vectorises.
        let mut lanes = [0f32; LANES];
        for start in (0..c - c % LANES).step_by(LANES) {
            let at = |s: &[f32]| -> [f32; LANES] {
                s[start..start + LANES].try_into().expect("LANES values")
            };
            let (nw, ne, sw, se, cur) = (at(nw), at(ne), at(sw), at(se), at(cur));
            for l in 0..LANES {
                let warped = nw[l] * wnw + ne[l] * wne + sw[l] * wsw + se[l] * wse;
                lanes[l] += (warped - cur[l]).abs();
            }
        }
        let rest = (c - c % LANES..c).map(|ch| (warped(ch) - cur[ch]).abs());
        let diff = (lanes.iter().sum::<f32>() + rest.sum::<f32>()) / c as f32;
        (diff > 0.0).then_some(diff)
    }
}

/// Averages over contributing frames, marks missing entries and fills them with the pixel max.
#[inline(always)]
fn finish(vol: &mut [f32], counts: &[u16], missing: &mut [f32], planes: usize, plane: usize) {
    for (v, &n) in vol.iter_mut().zip(counts) {
        *v /= n as f32 + 1e-7;
    }
    // Plane by plane, so that every pass reads contiguous memory.
    let mut max = vec![f32::MIN; plane];
    for costs in vol.chunks_exact(plane) {
        max.iter_mut().zip(costs).for_each(|(m, &v)| *m = m.max(v));
    }
    for (costs, missing) in vol
        .chunks_exact_mut(plane)
        .zip(missing.chunks_exact_mut(plane))
    {
        for ((v, miss), &m) in costs.iter_mut().zip(missing).zip(&max) {
            if *v == 0.0 {
                *miss = 1.0;
                *v = m;
            }
        }
    }
    debug_assert_eq!(vol.len(), planes * plane);
}

/// (C, H*W) to (H*W, C), so that the channels of one sample position are contiguous.
fn to_channels_last(src: &[f32], channels: usize, plane: usize) -> Vec<f32> {
    let mut out = vec![0f32; src.len()];
    for c in 0..channels {
        for (i, &v) in src[c * plane..(c + 1) * plane].iter().enumerate() {
            out[i * channels + c] = v;
        }
    }
    out
}

/// invK·[x, y, 1] for every pixel centre (row-major), the rays that depth scales.
fn pixel_rays(inv_k: &[f32], height: usize, width: usize) -> Vec<[f32; 3]> {
    let m = |r: usize, c: usize| inv_k[r * 4 + c];
    let mut rays = Vec::with_capacity(height * width);
    for y in 0..height {
        for x in 0..width {
            let (xf, yf) = (x as f32, y as f32);
            rays.push([0, 1, 2].map(|r| m(r, 0) * xf + m(r, 1) * yf + m(r, 2)));
        }
    }
    rays
}

/// The first three rows of K·T (both 4x4, row-major).
fn projection(k: &[f32], t: &[f32]) -> [[f32; 4]; 3] {
    let mut p = [[0f32; 4]; 3];
    for (r, row) in p.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|i| k[r * 4 + i] * t[i * 4 + c]).sum();
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity() -> Vec<f32> {
        let mut m = vec![0f32; 16];
        for i in 0..4 {
            m[i * 5] = 1.0;
        }
        m
    }

    #[test]
    fn zero_pose_frames_are_skipped_and_all_missing() {
        let dims = CostVolumeDims {
            batch: 1,
            frames: 1,
            channels: 2,
            height: 8,
            width: 8,
            planes: 3,
        };
        let feats = vec![1f32; 2 * 64];
        let out = cost_volume_cpu(
            dims,
            &CostVolumeInputs {
                current: &feats,
                lookup: &feats,
                poses: &[0f32; 16],
                k: &identity(),
                inv_k: &identity(),
                depth_bins: &[1.0, 2.0, 3.0],
            },
        );
        assert!(out.volume.iter().all(|&v| v == 0.0));
        assert!(out.missing.iter().all(|&m| m == 1.0));
    }

    #[test]
    fn identity_pose_matches_in_place() {
        // With T = I every plane samples the lookup features at the pixel itself, so the cost is
        // |lookup - current| inside the border and missing outside it. (On the border rows the
        // projection's +1e-7 in z lands a hair short of the pixel, as in the published code, so
        // only the strict inside and outside are checked.)
        let (h, w) = (8, 10);
        let dims = CostVolumeDims {
            batch: 1,
            frames: 1,
            channels: 1,
            height: h,
            width: w,
            planes: 2,
        };
        let current = vec![0.25f32; h * w];
        let lookup: Vec<f32> = (0..h * w).map(|i| i as f32).collect();
        let mut k = identity();
        k[0] = 4.0;
        k[5] = 4.0;
        let mut inv_k = identity();
        inv_k[0] = 0.25;
        inv_k[5] = 0.25;
        let out = cost_volume_cpu(
            dims,
            &CostVolumeInputs {
                current: &current,
                lookup: &lookup,
                poses: &identity(),
                k: &k,
                inv_k: &inv_k,
                depth_bins: &[1.0, 5.0],
            },
        );
        for d in 0..2 {
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let inside = (3..h - 2).contains(&y) && (3..w - 2).contains(&x);
                    let outside = !(2..h - 2).contains(&y) || !(2..w - 2).contains(&x);
                    let v = out.volume[d * h * w + i];
                    if inside {
                        assert!((v - (i as f32 - 0.25)).abs() < 1e-3, "{d} {y} {x}: {v}");
                        assert_eq!(out.missing[d * h * w + i], 0.0);
                    } else if outside {
                        assert_eq!(out.missing[d * h * w + i], 1.0);
                    }
                }
            }
        }
    }
}
