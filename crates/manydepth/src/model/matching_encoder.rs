//! `ResnetEncoderMatching`: a ResNet whose layer-1 features of the current frame are matched
//! against those of the lookup frames in an adaptive cost volume before layers 2-4.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::batch_norm::BatchNorm;
use super::resnet::{
    conv, conv_bn, forward_conv, normalize, run_stage, stages, stem, ResnetDepth, ResnetEncoder,
    Stage,
};
use crate::geometry::DepthRange;
use crate::ops::cost_volume;

/// How the depth planes are spaced between the minimum and maximum depth.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::VariantNames,
)]
#[serde(rename_all = "lowercase")]
#[strum(serialize_all = "lowercase")]
pub enum DepthBinning {
    /// Evenly in depth (the published default).
    Linear,
    /// Evenly in disparity.
    Inverse,
}

/// The depth of each cost-volume plane, increasing.
pub fn depth_bins(range: DepthRange, count: usize, binning: DepthBinning) -> Vec<f32> {
    let DepthRange { min, max } = range;
    let lin = |a: f64, b: f64, i: usize| {
        if count == 1 {
            a
        } else {
            a + (b - a) * i as f64 / (count - 1) as f64
        }
    };
    match binning {
        DepthBinning::Linear => (0..count).map(|i| lin(min, max, i) as f32).collect(),
        // Uniform in disparity: 1 / linspace(1/max, 1/min), reversed so that depth increases.
        DepthBinning::Inverse => (0..count)
            .rev()
            .map(|i| (1.0 / lin(1.0 / max, 1.0 / min, i)) as f32)
            .collect(),
    }
}

/// The stem as the published code names it: `layer0.0` conv, `layer0.1` bn (remapped at load).
#[derive(Module, Debug)]
pub(crate) struct Layer0 {
    /// The 7x7 stride-2 convolution.
    pub conv: Conv2d,
    /// Its BatchNorm.
    pub bn: BatchNorm,
}

/// The multi-frame encoder: a ResNet whose layer-1 features pass through the cost volume.
#[derive(Module, Debug)]
pub struct ResnetEncoderMatching {
    /// The stem.
    pub(crate) layer0: Layer0,
    /// `layer1.1.*` in the official files (`layer1.0` is the max pool).
    pub(crate) layer1: Stage,
    /// ResNet stage 2 (after the cost volume).
    pub(crate) layer2: Stage,
    /// ResNet stage 3.
    pub(crate) layer3: Stage,
    /// ResNet stage 4.
    pub(crate) layer4: Stage,
    /// Reduces [layer1 features, cost volume] back to layer-1 channels (`reduce_conv.0`).
    pub(crate) reduce_conv: Conv2d,
}

/// The shapes of a [`ResnetEncoderMatching`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct MatchingConfig {
    /// The ResNet.
    pub depth: ResnetDepth,
    /// Cost-volume planes (input channels of `reduce_conv` beyond the features).
    pub num_depth_bins: usize,
    /// How the planes are spaced.
    pub binning: DepthBinning,
}

impl MatchingConfig {
    /// A freshly initialised encoder.
    pub(crate) fn init(&self, device: &Device) -> ResnetEncoderMatching {
        let (conv0, bn0) = stem(3, device);
        let [layer1, layer2, layer3, layer4] = stages(self.depth, device);
        let c1 = self.depth.channels()[1];
        ResnetEncoderMatching {
            layer0: Layer0 {
                conv: conv0,
                bn: bn0,
            },
            layer1,
            layer2,
            layer3,
            layer4,
            reduce_conv: conv(c1 + self.num_depth_bins, c1, 3, 1, true, device),
        }
    }
}

/// The frames matched against the current one: their layer-1 features (see
/// [`ResnetEncoderMatching::lookup`] for images) and where current-frame points land in them.
#[derive(Debug, Clone)]
pub struct Lookup {
    /// Layer-1 features of each lookup frame, `[batch, frames, C1, h, w]`.
    pub features: Tensor<5>,
    /// The transforms that map current-frame points into each lookup frame,
    /// `[batch, frames, 4, 4]`; all zeros skips that frame.
    pub poses: Tensor<4>,
}

impl Lookup {
    /// Lookup frames from one feature map and one pose per frame.
    ///
    /// # Shapes
    /// - each feature map: `[batch, C1, h, w]`; each pose: `[batch, 4, 4]`
    pub fn new(features: Vec<Tensor<4>>, poses: Vec<Tensor<3>>) -> Self {
        Self {
            features: Tensor::stack(features, 1),
            poses: Tensor::stack(poses, 1),
        }
    }
}

/// Intrinsics at the matching (1/4) resolution.
#[derive(Debug, Clone)]
pub struct MatchingIntrinsics {
    /// K, `[batch, 4, 4]`.
    pub k: Tensor<3>,
    /// K's inverse, `[batch, 4, 4]`.
    pub inv_k: Tensor<3>,
}

/// What the matching encoder produces, with the cost volume's by-products.
#[derive(Debug, Clone)]
pub struct MatchingOutput {
    /// The five feature maps for the decoder, at 1/2 ... 1/32 of the input.
    pub features: Vec<Tensor<4>>,
    /// Disparity (1/depth) of each pixel's lowest-cost plane, `[batch, h, w]` at 1/4 size.
    pub lowest_cost: Tensor<3>,
    /// 1 where every plane had a match, `[batch, h, w]`.
    pub confidence: Tensor<3>,
    /// The volume before confidence masking, missing entries set to the pixel max,
    /// `[batch, planes, h, w]`.
    pub cost_volume: Tensor<4>,
    /// 1 where a plane had no match, `[batch, planes, h, w]`.
    pub missing: Tensor<4>,
}

impl ResnetEncoderMatching {
    /// This encoder with the stem and the four stages of `backbone`, a one-image encoder of the
    /// same ResNet (ImageNet's, say, from [`crate::checkpoint::load_imagenet`]), as the
    /// published code initialises it; the cost volume's `reduce_conv` is kept. An error for an
    /// encoder of stacked images or of another ResNet.
    pub fn with_backbone(self, backbone: ResnetEncoder) -> crate::Result<Self> {
        let net = backbone.encoder;
        let blocks = |stages: [&Stage; 4]| stages.map(Vec::len);
        let fits = net.conv1.weight.lazy_shape()[1] == 3
            && blocks([&net.layer1, &net.layer2, &net.layer3, &net.layer4])
                == blocks([&self.layer1, &self.layer2, &self.layer3, &self.layer4]);
        if !fits {
            return Err(crate::Error::Invalid {
                what: "backbone",
                problem: "the matching encoder takes a one-image encoder of its own ResNet".into(),
            });
        }
        Ok(Self {
            layer0: Layer0 {
                conv: net.conv1,
                bn: net.bn1,
            },
            layer1: net.layer1,
            layer2: net.layer2,
            layer3: net.layer3,
            layer4: net.layer4,
            reduce_conv: self.reduce_conv,
        })
    }

    /// The stem and layer 1 of one batch of images in [0, 1].
    ///
    /// # Shapes
    /// - `image`: `[batch, 3, height, width]`
    /// - output: `([batch, 64, height / 2, width / 2], [batch, C1, height / 4, width / 4])`
    pub fn extract(&self, image: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
        let f0 = conv_bn(
            &self.layer0.conv,
            &self.layer0.bn,
            normalize(image),
            None,
            true,
        );
        let f1 = run_stage(&self.layer1, crate::ops::max_pool_3x3_s2(f0.clone()));
        (f0, f1)
    }

    /// The lookup frames of `images` (features without gradient) and `poses`.
    ///
    /// # Shapes
    /// - `images`: `[batch, frames, 3, height, width]` in [0, 1]
    /// - `poses`: `[batch, frames, 4, 4]`
    pub fn lookup(&self, images: Tensor<5>, poses: Tensor<4>) -> Lookup {
        let [b, n, c, h, w] = images.dims();
        // The lookup features need no gradient; in training mode they still pass through
        // BatchNorm with batch statistics, as the published code's no_grad block does.
        let (_, feats) = self.extract(images.reshape([b * n, c, h, w]));
        let [_, fc, fh, fw] = feats.dims();
        Lookup {
            features: feats.detach().reshape([b, n, fc, fh, fw]),
            poses,
        }
    }

    /// The cost volume and missing mask from the current layer-1 features and, when there are
    /// lookup frames, theirs.
    ///
    /// # Shapes
    /// - `f1`: `[batch, C1, h, w]`
    /// - output: `([batch, planes, h, w], [batch, planes, h, w])`
    pub fn cost_volume(
        &self,
        f1: &Tensor<4>,
        lookup: Option<Lookup>,
        intrinsics: &MatchingIntrinsics,
        bins: &[f32],
    ) -> (Tensor<4>, Tensor<4>) {
        let device = f1.device();
        let [b, _, h, w] = f1.dims();
        let d = bins.len();
        match lookup {
            Some(Lookup { features, poses }) => cost_volume(
                f1.clone(),
                features,
                poses,
                intrinsics.k.clone(),
                intrinsics.inv_k.clone(),
                Tensor::from_data(TensorData::new(bins.to_vec(), [d]), &device),
            ),
            None => (
                Tensor::zeros([b, d, h, w], &device),
                Tensor::ones([b, d, h, w], &device),
            ),
        }
    }

    /// Builds the cost volume from precomputed lookup features and finishes encoding: the
    /// streaming path reuses the previous frame's layer-1 features this way.
    pub fn match_and_encode(
        &self,
        f0: Tensor<4>,
        f1: Tensor<4>,
        lookup: Option<Lookup>,
        intrinsics: &MatchingIntrinsics,
        bins: &[f32],
    ) -> MatchingOutput {
        let (volume, missing) = self.cost_volume(&f1, lookup, intrinsics, bins);
        self.encode_matched(f0, f1, volume, missing, bins)
    }

    /// Layers 2-4 on the layer-1 features reduced together with the confidence-masked volume.
    ///
    /// # Shapes
    /// - `f0`, `f1`: the outputs of [`Self::extract`]
    /// - `volume`, `missing`: `[batch, planes, h, w]`
    pub fn encode_matched(
        &self,
        f0: Tensor<4>,
        f1: Tensor<4>,
        volume: Tensor<4>,
        missing: Tensor<4>,
        bins: &[f32],
    ) -> MatchingOutput {
        let device = f1.device();
        let [b, _, h, w] = f1.dims();
        let confidence = missing
            .clone()
            .sum_dim(1)
            .equal_elem(0.0)
            .float()
            .squeeze_dim::<3>(1);

        // Zero costs count as 100 so that fully missing pixels fall back to the first plane.
        let viz = volume
            .clone()
            .mask_fill(volume.clone().equal_elem(0.0), 100.0);
        let argmin: Tensor<3, Int> = viz.argmin(1).squeeze_dim::<3>(1);
        let disparities: Vec<f32> = bins.iter().map(|d| 1.0 / d).collect();
        let lowest_cost =
            Tensor::<1>::from_data(TensorData::new(disparities, [bins.len()]), &device)
                .select(0, argmin.reshape([b * h * w]))
                .reshape([b, h, w]);

        let masked = volume.clone() * confidence.clone().unsqueeze_dim::<4>(1);
        let post = relu(forward_conv(
            &self.reduce_conv,
            Tensor::cat(vec![f1.clone(), masked], 1),
        ));
        let f2 = run_stage(&self.layer2, post);
        let f3 = run_stage(&self.layer3, f2.clone());
        let f4 = run_stage(&self.layer4, f3.clone());
        MatchingOutput {
            features: vec![f0, f1, f2, f3, f4],
            lowest_cost,
            confidence,
            cost_volume: volume,
            missing,
        }
    }
}

/// Official key names to this module's.
pub(crate) const MATCHING_KEYS: &[(&str, &str)] = &[
    (r"^layer0.0.", "layer0.conv."),
    (r"^layer0.1.", "layer0.bn."),
    (r"^layer1.1.", "layer1."),
    (r"^reduce_conv.0.", "reduce_conv."),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_backbone_must_be_one_image_of_the_same_resnet() {
        use crate::model::mono_encoder;
        let device = crate::DeviceSpec::Cpu.open().unwrap();
        let config = |depth| MatchingConfig {
            depth,
            num_depth_bins: 8,
            binning: DepthBinning::Linear,
        };
        let encoder = || config(ResnetDepth::R18).init(&device);
        assert!(encoder()
            .with_backbone(mono_encoder(ResnetDepth::R18, 1, &device))
            .is_ok());
        for other in [
            mono_encoder(ResnetDepth::R18, 2, &device),
            mono_encoder(ResnetDepth::R34, 1, &device),
        ] {
            let err = encoder().with_backbone(other).unwrap_err().to_string();
            assert!(err.contains("one-image encoder"), "{err}");
        }
    }

    #[test]
    fn bins_span_the_range_in_increasing_depth() {
        for binning in [DepthBinning::Linear, DepthBinning::Inverse] {
            let range = DepthRange {
                min: 0.75,
                max: 23.5,
            };
            let b = depth_bins(range, 96, binning);
            assert_eq!(b.len(), 96);
            assert!(
                (b[0] - 0.75).abs() < 1e-6 && (b[95] - 23.5).abs() < 1e-4,
                "{binning:?}"
            );
            assert!(b.windows(2).all(|w| w[1] > w[0]), "{binning:?}");
        }
        // Inverse binning is uniform in disparity.
        let range = DepthRange {
            min: 1.0,
            max: 10.0,
        };
        let b = depth_bins(range, 4, DepthBinning::Inverse);
        let disp: Vec<f32> = b.iter().map(|d| 1.0 / d).collect();
        let step = disp[0] - disp[1];
        assert!(disp.windows(2).all(|w| ((w[0] - w[1]) - step).abs() < 1e-6));
    }
}
