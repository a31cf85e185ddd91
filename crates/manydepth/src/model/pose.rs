//! The pose decoder: squeeze, three convolutions, spatial mean, x0.01, axis-angle + translation.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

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

    /// The same decoder with every translation it predicts multiplied by `factor`, rotations
    /// unchanged: folded into the last convolution's translation rows (weights and bias), since
    /// the spatial mean and the x0.01 after it are linear. A trainer that scales the
    /// translations saves this, so that what it writes is the published decoder.
    pub fn with_translation_scaled(mut self, factor: f64) -> Self {
        if factor == 1.0 {
            return self;
        }
        let last = self.net.pop().expect("the decoder has four convolutions");
        let rows = last.weight.dims()[0];
        let device = last.weight.device();
        // Each predicted pose is six rows: axis-angle, then translation.
        let per_row: Vec<f32> = (0..rows)
            .map(|r| if r % 6 < 3 { 1.0 } else { factor as f32 })
            .collect();
        let per_row = Tensor::<1>::from_data(TensorData::new(per_row, [rows]), &device);
        let column = per_row.clone().reshape([rows, 1, 1, 1]);
        let weight = last.weight.map(|w| {
            let trained = w.is_require_grad();
            leaf(w * column, trained)
        });
        let bias = last.bias.map(|bias| {
            bias.map(|b| {
                let trained = b.is_require_grad();
                leaf(b * per_row, trained)
            })
        });
        self.net.push(Conv2d {
            weight,
            bias,
            ..last
        });
        self
    }
}

/// `scaled` as a parameter value of its own: trainable where the value it replaces was.
fn leaf<const D: usize>(scaled: Tensor<D>, trained: bool) -> Tensor<D> {
    let scaled = scaled.detach();
    if trained {
        scaled.require_grad()
    } else {
        scaled
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    #[test]
    fn a_translation_scale_folded_into_the_decoder_scales_its_translations_alone() {
        let device = crate::DeviceSpec::Cpu.open().expect("the CPU");
        let decoder = PoseDecoderConfig {
            encoder_channels: 8,
            frames: 2,
        }
        .init(&device);
        let features = Tensor::<4>::random([2, 8, 3, 5], Distribution::Normal(0.0, 1.0), &device);
        let plain = decoder.forward(features.clone());
        let scaled = decoder
            .clone()
            .with_translation_scaled(5.0)
            .forward(features.clone());
        let close = |a: Tensor<4>, b: Tensor<4>| {
            let gap: f32 = (a - b.clone()).abs().max().into_scalar();
            let size: f32 = b.abs().max().into_scalar();
            assert!(gap <= 1e-5 * size, "gap {gap} at size {size}");
        };
        close(scaled.axisangle, plain.axisangle.clone());
        close(
            scaled.translation,
            plain.translation.clone().mul_scalar(5.0),
        );
        let back = decoder
            .with_translation_scaled(5.0)
            .with_translation_scaled(0.2)
            .forward(features);
        close(back.translation, plain.translation);
    }

    #[test]
    fn a_folded_decoder_keeps_its_parameters_trainable_under_their_ids() {
        let device = crate::DeviceSpec::Cpu.open().expect("the CPU").autodiff();
        let decoder = PoseDecoderConfig {
            encoder_channels: 8,
            frames: 2,
        }
        .init(&device);
        let last = |d: &PoseDecoder| d.net.last().cloned().expect("four convolutions");
        let before = last(&decoder);
        let after = last(&decoder.with_translation_scaled(5.0));
        assert_eq!(after.weight.id, before.weight.id);
        assert!(after.weight.val().is_require_grad());
        let bias = after.bias.expect("the last convolution has a bias");
        assert_eq!(bias.id, before.bias.expect("a bias").id);
        assert!(bias.val().is_require_grad());
    }
}
