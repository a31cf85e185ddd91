//! The depth decoder: reflection-padded 3x3 convolutions with ELU, nearest 2x upsampling, skip
//! connections from the encoder, and a sigmoid disparity head at four scales.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

use super::resnet::bias_or_zeros;
use crate::ops::{conv, conv_elu, Border, ConvWindow};

/// A 3x3 convolution after one pixel of reflection padding (`Conv3x3`).
#[derive(Module, Debug)]
pub(crate) struct Conv3x3 {
    /// The unpadded 3x3 convolution.
    pub conv: Conv2d,
}

impl Conv3x3 {
    /// A fresh `c_in` to `c_out` convolution with bias.
    pub(crate) fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        Self {
            conv: Conv2dConfig::new([c_in, c_out], [3, 3]).init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, c_in, height, width]`
    /// - output: `[batch, c_out, height, width]`
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward_with(x, conv)
    }

    /// The convolution through `op` ([`conv`] or a fused variant of it).
    fn forward_with(
        &self,
        x: Tensor<4>,
        op: fn(Tensor<4>, Tensor<4>, Tensor<1>, ConvWindow) -> Tensor<4>,
    ) -> Tensor<4> {
        let bias = bias_or_zeros(&self.conv, &x.device());
        op(
            x,
            self.conv.weight.val(),
            bias,
            ConvWindow::same_3x3(Border::Reflect),
        )
    }
}

/// Conv3x3 followed by ELU (`ConvBlock`).
#[derive(Module, Debug)]
pub(crate) struct ConvBlock {
    /// The padded convolution.
    pub conv: Conv3x3,
}

impl ConvBlock {
    /// # Shapes
    /// - `x`: `[batch, c_in, height, width]`
    /// - output: `[batch, c_out, height, width]`
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.conv.forward_with(x, conv_elu)
    }
}

/// The published depth decoder.
#[derive(Module, Debug)]
pub struct DepthDecoder {
    /// (upconv i 0, upconv i 1) for i = 4..0, in that order: `decoder.0..9` officially.
    pub(crate) decoder: Vec<ConvBlock>,
    /// Disparity heads for scales 0..3: `decoder.10..13` officially.
    pub(crate) dispconv: Vec<Conv3x3>,
}

const DECODER_CHANNELS: [usize; 5] = [16, 32, 64, 128, 256];

/// The shapes of a [`DepthDecoder`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct DepthDecoderConfig {
    /// Channels of the encoder's five feature maps.
    pub encoder_channels: [usize; 5],
}

impl DepthDecoderConfig {
    /// A freshly initialised decoder.
    pub(crate) fn init(&self, device: &Device) -> DepthDecoder {
        let enc = self.encoder_channels;
        let mut decoder = Vec::with_capacity(10);
        for i in (0..5).rev() {
            let c_in = if i == 4 {
                enc[4]
            } else {
                DECODER_CHANNELS[i + 1]
            };
            let c_out = DECODER_CHANNELS[i];
            decoder.push(ConvBlock {
                conv: Conv3x3::new(c_in, c_out, device),
            });
            let skip = if i > 0 { enc[i - 1] } else { 0 };
            decoder.push(ConvBlock {
                conv: Conv3x3::new(c_out + skip, c_out, device),
            });
        }
        let dispconv = (0..4)
            .map(|s| Conv3x3::new(DECODER_CHANNELS[s], 1, device))
            .collect();
        DepthDecoder { decoder, dispconv }
    }
}

/// Nearest-neighbour 2x upsampling.
///
/// # Shapes
/// - `x`: `[batch, channels, h, w]`
/// - output: `[batch, channels, 2h, 2w]`
pub(crate) fn upsample2(x: Tensor<4>) -> Tensor<4> {
    let [_, _, h, w] = x.dims();
    interpolate(
        x,
        InterpolateOptions::new(InterpolateMode::Nearest)
            .with_align_corners(false)
            .with_output_size([2 * h, 2 * w]),
    )
}

impl DepthDecoder {
    /// Sigmoid disparities at scales 0..3 (full, 1/2, 1/4, 1/8 resolution).
    ///
    /// # Shapes
    /// - `features[i]`: `[batch, encoder_channels[i], H / 2^(i+1), W / 2^(i+1)]`
    /// - output `[s]`: `[batch, 1, H / 2^s, W / 2^s]`
    pub fn forward(&self, features: &[Tensor<4>]) -> [Tensor<4>; 4] {
        let mut x = features[4].clone();
        let mut disps: [Option<Tensor<4>>; 4] = Default::default();
        for (step, i) in (0..5).rev().enumerate() {
            x = upsample2(self.decoder[2 * step].forward(x));
            if i > 0 {
                x = Tensor::cat(vec![x, features[i - 1].clone()], 1);
            }
            x = self.decoder[2 * step + 1].forward(x);
            if i < 4 {
                disps[i] = Some(sigmoid(self.dispconv[i].forward(x.clone())));
            }
        }
        disps.map(|d| d.expect("every scale is decoded"))
    }
}

/// Official key names to this module's.
pub(crate) const DEPTH_KEYS: &[(&str, &str)] = &[
    ("^decoder.10.", "dispconv.0."),
    ("^decoder.11.", "dispconv.1."),
    ("^decoder.12.", "dispconv.2."),
    ("^decoder.13.", "dispconv.3."),
];
