//! The ManyDepth networks and the bundle that runs them together.

pub mod batch_norm;
pub mod depth_decoder;
pub mod matching_encoder;
pub mod pose;
pub mod resnet;

use burn::tensor::{Device, Tensor};

use crate::geometry::transformation_from_parameters;
use depth_decoder::{DepthDecoder, DepthDecoderConfig};
use matching_encoder::{DepthBinning, MatchingConfig, ResnetEncoderMatching};
use pose::{PoseDecoder, PoseDecoderConfig, PoseOutput};
use resnet::{ResnetDepth, ResnetEncoder, ResnetEncoderConfig};

/// Everything that fixes the shapes of a ManyDepth model, stored beside its weights.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelConfig {
    pub resnet: ResnetDepth,
    pub height: usize,
    pub width: usize,
    pub num_depth_bins: usize,
    pub binning: DepthBinning,
    /// The adaptive cost volume's range, learned during training and fixed at test time.
    pub min_depth_bin: f64,
    pub max_depth_bin: f64,
}

impl ModelConfig {
    pub fn matching(&self) -> MatchingConfig {
        MatchingConfig {
            depth: self.resnet,
            num_depth_bins: self.num_depth_bins,
            binning: self.binning,
        }
    }

    pub fn depth_bins(&self) -> Vec<f32> {
        matching_encoder::depth_bins(
            self.min_depth_bin,
            self.max_depth_bin,
            self.num_depth_bins,
            self.binning,
        )
    }
}

/// The single-frame networks: the teacher (depth) during training, or the pose network.
pub fn mono_encoder(resnet: ResnetDepth, images: usize, device: &Device) -> ResnetEncoder {
    ResnetEncoderConfig {
        depth: resnet,
        num_input_images: images,
    }
    .init(device)
}

pub fn depth_decoder(resnet: ResnetDepth, device: &Device) -> DepthDecoder {
    DepthDecoderConfig {
        encoder_channels: resnet.channels(),
    }
    .init(device)
}

/// The pose network: a ResNet on two stacked frames and the pose decoder.
#[derive(burn::module::Module, Debug)]
pub struct PoseNet {
    pub encoder: ResnetEncoder,
    pub decoder: PoseDecoder,
}

impl PoseNet {
    pub fn new(resnet: ResnetDepth, device: &Device) -> Self {
        Self {
            encoder: mono_encoder(resnet, 2, device),
            decoder: PoseDecoderConfig {
                encoder_channels: resnet.channels()[4],
                frames: 2,
            }
            .init(device),
        }
    }

    /// Raw outputs for `cat[first, second]` (channels), the published ordering convention.
    pub fn forward(&self, first: Tensor<4>, second: Tensor<4>) -> PoseOutput {
        let features = self.encoder.forward(Tensor::cat(vec![first, second], 1));
        self.decoder.forward(features[4].clone())
    }

    /// The 4x4 transform (B,4,4) from the pair, using the first predicted frame.
    pub fn transform(&self, first: Tensor<4>, second: Tensor<4>, invert: bool) -> Tensor<3> {
        let out = self.forward(first, second);
        pose_matrix(&out, invert)
    }
}

/// cam_T_cam from the first predicted frame of a pose output.
pub fn pose_matrix(out: &PoseOutput, invert: bool) -> Tensor<3> {
    let [b, _, _, _] = out.axisangle.dims();
    let first = |t: &Tensor<4>| t.clone().narrow(1, 0, 1).reshape([b, 3]);
    transformation_from_parameters(first(&out.axisangle), first(&out.translation), invert)
}

/// The single-frame teacher: a ResNet encoder and its depth decoder.
#[derive(burn::module::Module, Debug)]
pub struct MonoDepth {
    pub encoder: ResnetEncoder,
    pub decoder: DepthDecoder,
}

impl MonoDepth {
    pub fn new(resnet: ResnetDepth, device: &Device) -> Self {
        Self {
            encoder: mono_encoder(resnet, 1, device),
            decoder: depth_decoder(resnet, device),
        }
    }

    pub fn forward(&self, image: Tensor<4>) -> [Tensor<4>; 4] {
        self.decoder.forward(&self.encoder.forward(image))
    }
}

/// A complete ManyDepth model: the multi-frame depth network, the pose network and, when the
/// folder has it, the single-frame teacher.
#[derive(Debug)]
pub struct ManyDepth {
    pub config: ModelConfig,
    pub encoder: ResnetEncoderMatching,
    pub depth: DepthDecoder,
    pub pose: PoseNet,
    pub mono: Option<MonoDepth>,
}

impl ManyDepth {
    /// A freshly initialised model (random weights), with or without the teacher.
    pub fn new(config: ModelConfig, with_mono: bool, device: &Device) -> Self {
        Self {
            config,
            encoder: config.matching().init(device),
            depth: depth_decoder(config.resnet, device),
            pose: PoseNet::new(config.resnet, device),
            mono: with_mono.then(|| MonoDepth::new(config.resnet, device)),
        }
    }
}
