//! The self-supervised losses: photometric reprojection (SSIM + L1), automasking, edge-aware
//! smoothness, and the consistency mask that tells the student where to trust the cost volume.

use burn::tensor::{Int, Tensor};

/// Photometric error per pixel (B,1,H,W): 0.85 DSSIM + 0.15 L1, channel means; L1 alone
/// without SSIM.
pub fn reprojection_loss(pred: Tensor<4>, target: Tensor<4>, ssim: bool) -> Tensor<4> {
    let l1 = (target.clone() - pred.clone()).abs().mean_dim(1);
    if ssim {
        manydepth::train_ops::dssim(pred, target)
            .mean_dim(1)
            .mul_scalar(0.85)
            + l1.mul_scalar(0.15)
    } else {
        l1
    }
}

/// The minimum (or mean) over sources of per-source losses, each (B,1,H,W).
pub fn combine_sources(losses: Vec<Tensor<4>>, average: bool) -> Tensor<4> {
    let all = Tensor::cat(losses, 1);
    if average {
        all.mean_dim(1)
    } else {
        all.min_dim(1)
    }
}

/// Automasking: 1 where the reprojection beats the unwarped source (static pixels and pixels
/// moving with the camera lose).
pub fn automask(reprojection: Tensor<4>, identity: Tensor<4>) -> Tensor<4> {
    let idx: Tensor<4, Int> = Tensor::cat(vec![reprojection, identity], 1).argmin(1);
    idx.equal_elem(0).float()
}

/// Edge-aware smoothness of a (mean-normalised) disparity, weighted by image gradients.
pub fn smooth_loss(disp: Tensor<4>, img: Tensor<4>) -> Tensor<1> {
    let [_, _, h, w] = disp.dims();
    let dx = |t: Tensor<4>| (t.clone().narrow(3, 0, w - 1) - t.narrow(3, 1, w - 1)).abs();
    let dy = |t: Tensor<4>| (t.clone().narrow(2, 0, h - 1) - t.narrow(2, 1, h - 1)).abs();
    let img_x = dx(img.clone()).mean_dim(1);
    let img_y = dy(img).mean_dim(1);
    let gx = dx(disp.clone()) * img_x.neg().exp();
    let gy = dy(disp) * img_y.neg().exp();
    gx.mean() + gy.mean()
}

/// Disparity normalised by its per-image mean, as smoothness is computed on.
pub fn mean_normalised(disp: Tensor<4>) -> Tensor<4> {
    let mean = disp.clone().mean_dim(2).mean_dim(3);
    disp / mean.add_scalar(1e-7)
}

/// 1 where the cost volume's depth (1 / lowest-cost disparity) and the teacher's agree within a
/// factor of two, both (B,1,H,W): elsewhere the student is taught by the teacher.
pub fn matching_mask(mono_depth: Tensor<4>, lowest_cost: Tensor<4>) -> Tensor<4> {
    let cv_depth = lowest_cost.recip();
    let a = (cv_depth.clone() - mono_depth.clone()) / mono_depth.clone();
    let b = (mono_depth - cv_depth.clone()) / cv_depth;
    a.lower_elem(1.0).float() * b.lower_elem(1.0).float()
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn identical_images_have_zero_photometric_error() {
        let d = manydepth::DeviceSpec::Cpu.open().unwrap();
        let x = Tensor::<4>::random([1, 3, 8, 10], Distribution::Uniform(0.0, 1.0), &d);
        let e: f32 = reprojection_loss(x.clone(), x, true)
            .abs()
            .max()
            .into_scalar();
        assert!(e < 1e-6);
    }

    #[test]
    fn a_flat_disparity_is_smooth() {
        let d = manydepth::DeviceSpec::Cpu.open().unwrap();
        let img = Tensor::<4>::random([1, 3, 8, 10], Distribution::Uniform(0.0, 1.0), &d);
        let s: f32 = smooth_loss(Tensor::ones([1, 1, 8, 10], &d), img).into_scalar();
        assert_eq!(s, 0.0);
    }

    #[test]
    fn matching_mask_keeps_depths_within_a_factor_of_two() {
        let d = manydepth::DeviceSpec::Cpu.open().unwrap();
        let mono = Tensor::<4>::from_floats([[[[10.0, 10.0, 10.0]]]], &d);
        let lowest = Tensor::<4>::from_floats([[[[1.0 / 15.0, 1.0 / 25.0, 1.0 / 4.0]]]], &d);
        let m: Vec<f32> = matching_mask(mono, lowest)
            .into_data()
            .convert::<f32>()
            .try_to_vec()
            .unwrap();
        assert_eq!(m, vec![1.0, 0.0, 0.0]);
    }
}
