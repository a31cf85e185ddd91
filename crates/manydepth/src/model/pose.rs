//! The pose decoder: squeeze, three convolutions, spatial mean, x0.01, axis-angle + translation.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

use super::resnet::conv;

/// The published pose decoder.
#[derive(Module, Debug)]
pub struct PoseDecoder {
    /// squeeze (1x1), pose_0 (3x3), pose_1 (3x3), pose_2 (1x1): `net.0..3` officially.
    pub net: Vec<Conv2d>,
    /// Relative poses predicted per input pair.
    pub frames: usize,
}

/// The shapes of a [`PoseDecoder`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct PoseDecoderConfig {
    /// Channels of the pose encoder's last feature map.
    pub encoder_channels: usize,
    /// Relative poses predicted per input pair (the published model predicts 2, uses the first).
    pub frames: usize,
}

impl PoseDecoderConfig {
    /// A freshly initialised decoder.
    pub(crate) fn init(&self, device: &Device) -> PoseDecoder {
        PoseDecoder {
            net: vec![
                conv(self.encoder_channels, 256, 1, 1, true, device),
                conv(256, 256, 3, 1, true, device),
                conv(256, 256, 3, 1, true, device),
                conv(256, 6 * self.frames, 1, 1, true, device),
            ],
            frames: self.frames,
        }
    }
}

/// The pose decoder's outputs.
pub struct PoseOutput {
    /// Axis-angle rotations, `[batch, frames, 1, 3]`.
    pub axisangle: Tensor<4>,
    /// Translations, `[batch, frames, 1, 3]`.
    pub translation: Tensor<4>,
}

impl PoseDecoder {
    /// # Shapes
    /// - `last_features`: `[batch, encoder_channels, h, w]`
    pub(crate) fn forward(&self, last_features: Tensor<4>) -> PoseOutput {
        let mut x = last_features;
        for (i, conv) in self.net.iter().enumerate() {
            x = conv.forward(x);
            if i + 1 < self.net.len() {
                x = relu(x);
            }
        }
        let [b, _, _, _] = x.dims();
        let out = x
            .mean_dim(3)
            .mean_dim(2)
            .mul_scalar(0.01)
            .reshape([b, self.frames, 1, 6]);
        PoseOutput {
            axisangle: out.clone().narrow(3, 0, 3),
            translation: out.narrow(3, 3, 3),
        }
    }
}
