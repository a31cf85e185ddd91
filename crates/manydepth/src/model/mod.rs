//! The ManyDepth networks and the bundle that runs them together.

pub(crate) mod batch_norm;
pub(crate) mod depth_decoder;
pub(crate) mod matching_encoder;
mod pose;
pub(crate) mod resnet;

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::geometry::{transformation_from_parameters, DepthRange};
use depth_decoder::DepthDecoderConfig;
use matching_encoder::MatchingConfig;
use pose::PoseDecoderConfig;
use resnet::ResnetEncoderConfig;

pub use self::{
    depth_decoder::DepthDecoder,
    matching_encoder::{
        depth_bins, DepthBinning, Lookup, MatchingIntrinsics, MatchingOutput, ResnetEncoderMatching,
    },
    pose::{PoseDecoder, PoseOutput},
    resnet::{ResnetDepth, ResnetEncoder},
};

/// Everything that fixes the shapes of a ManyDepth model, stored beside its weights.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(from = "ModelConfigRecord", into = "ModelConfigRecord")]
pub struct ModelConfig {
    /// The ResNet of every encoder.
    pub resnet: ResnetDepth,
    /// Input height in pixels (a multiple of 32).
    pub height: usize,
    /// Input width in pixels (a multiple of 32).
    pub width: usize,
    /// Depth planes of the cost volume (96 in the published models).
    pub num_depth_bins: usize,
    /// How the planes are spaced.
    pub binning: DepthBinning,
    /// The cost volume's plane range, learned during training and fixed at test time.
    pub bins: DepthRange,
}

/// [`ModelConfig`] as it is written into `encoder.safetensors`, with the published names of the
/// bin range.
#[derive(serde::Serialize, serde::Deserialize)]
struct ModelConfigRecord {
    resnet: ResnetDepth,
    height: usize,
    width: usize,
    num_depth_bins: usize,
    binning: DepthBinning,
    min_depth_bin: f64,
    max_depth_bin: f64,
}

impl From<ModelConfigRecord> for ModelConfig {
    fn from(r: ModelConfigRecord) -> Self {
        ModelConfig {
            resnet: r.resnet,
            height: r.height,
            width: r.width,
            num_depth_bins: r.num_depth_bins,
            binning: r.binning,
            bins: DepthRange {
                min: r.min_depth_bin,
                max: r.max_depth_bin,
            },
        }
    }
}

impl From<ModelConfig> for ModelConfigRecord {
    fn from(c: ModelConfig) -> Self {
        ModelConfigRecord {
            resnet: c.resnet,
            height: c.height,
            width: c.width,
            num_depth_bins: c.num_depth_bins,
            binning: c.binning,
            min_depth_bin: c.bins.min,
            max_depth_bin: c.bins.max,
        }
    }
}

impl ModelConfig {
    /// The matching encoder's configuration.
    pub(crate) fn matching(&self) -> MatchingConfig {
        MatchingConfig {
            depth: self.resnet,
            num_depth_bins: self.num_depth_bins,
            binning: self.binning,
        }
    }

    /// The depth of every cost-volume plane, increasing.
    pub fn depth_bins(&self) -> Vec<f32> {
        matching_encoder::depth_bins(self.bins, self.num_depth_bins, self.binning)
    }

    /// Checks what the networks need: a size the five downsamplings and the decoder's reflection
    /// padding accept, and at least one depth plane in a positive, increasing range.
    pub fn validate(&self) -> crate::Result<()> {
        let invalid = |what, problem: String| Err(crate::Error::Invalid { what, problem });
        if !self.width.is_multiple_of(32)
            || !self.height.is_multiple_of(32)
            || self.width.min(self.height) < 64
        {
            return invalid(
                "width and height",
                format!(
                    "must be multiples of 32 and at least 64 (got {}x{})",
                    self.width, self.height
                ),
            );
        }
        if self.num_depth_bins == 0 {
            return invalid("depth bins", "there must be at least one".into());
        }
        self.bins.check().map_err(|problem| crate::Error::Invalid {
            what: "depth-bin range",
            problem: problem.to_string(),
        })
    }
}

/// A single-frame ResNet encoder: the teacher's (one image) or the pose network's (two).
pub(crate) fn mono_encoder(resnet: ResnetDepth, images: usize, device: &Device) -> ResnetEncoder {
    ResnetEncoderConfig {
        depth: resnet,
        num_input_images: images,
    }
    .init(device)
}

/// A depth decoder for the feature maps of `resnet`.
pub(crate) fn depth_decoder(resnet: ResnetDepth, device: &Device) -> DepthDecoder {
    DepthDecoderConfig {
        encoder_channels: resnet.channels(),
    }
    .init(device)
}

/// The pose network: a ResNet on two stacked frames and the pose decoder.
#[derive(burn::module::Module, Debug)]
pub struct PoseNet {
    /// The ResNet over the two frames stacked on channels.
    pub encoder: ResnetEncoder,
    /// The decoder of its last feature map.
    pub decoder: PoseDecoder,
}

impl PoseNet {
    /// A freshly initialised pose network.
    pub(crate) fn new(resnet: ResnetDepth, device: &Device) -> Self {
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
    ///
    /// # Shapes
    /// - `first`, `second`: `[batch, 3, height, width]`
    pub fn forward(&self, first: Tensor<4>, second: Tensor<4>) -> PoseOutput {
        let features = self.encoder.forward(Tensor::cat(vec![first, second], 1));
        self.decoder.forward(features[4].clone())
    }

    /// The same network with its translations multiplied by `factor`
    /// ([`PoseDecoder::with_translation_scaled`]).
    pub fn with_translation_scaled(self, factor: f64) -> Self {
        Self {
            decoder: self.decoder.with_translation_scaled(factor),
            ..self
        }
    }
}

/// cam_T_cam from the first predicted frame of a pose output (inverted for a frame before the
/// current one, as the published code does).
///
/// # Shapes
/// - output: `[batch, 4, 4]`
pub fn pose_matrix(out: &PoseOutput, invert: bool) -> Tensor<3> {
    let [b, _, _, _] = out.axisangle.dims();
    let first = |t: &Tensor<4>| t.clone().narrow(1, 0, 1).reshape([b, 3]);
    transformation_from_parameters(first(&out.axisangle), first(&out.translation), invert)
}

/// The single-frame teacher: a ResNet encoder and its depth decoder.
#[derive(burn::module::Module, Debug)]
pub struct MonoDepth {
    /// The ResNet.
    pub encoder: ResnetEncoder,
    /// Its depth decoder.
    pub decoder: DepthDecoder,
}

impl MonoDepth {
    /// A freshly initialised teacher.
    pub(crate) fn new(resnet: ResnetDepth, device: &Device) -> Self {
        Self {
            encoder: mono_encoder(resnet, 1, device),
            decoder: depth_decoder(resnet, device),
        }
    }

    /// Sigmoid disparities at 1, 1/2, 1/4 and 1/8 of the input resolution.
    ///
    /// # Shapes
    /// - `image`: `[batch, 3, height, width]` in [0, 1]
    /// - output `[s]`: `[batch, 1, height / 2^s, width / 2^s]`
    pub fn forward(&self, image: Tensor<4>) -> [Tensor<4>; 4] {
        self.decoder.forward(&self.encoder.forward(image))
    }
}

/// A complete ManyDepth model: the multi-frame depth network, the pose network and, when the
/// folder has it, the single-frame teacher. Its networks agree with its configuration; to
/// change them, take the model apart ([`Self::into_parts`]) and build it again.
#[derive(Debug)]
pub struct ManyDepth {
    pub(crate) config: ModelConfig,
    pub(crate) encoder: ResnetEncoderMatching,
    pub(crate) depth: DepthDecoder,
    pub(crate) pose: Option<PoseNet>,
    pub(crate) mono: Option<MonoDepth>,
    pub(crate) device: Device,
}

/// The networks of a [`ManyDepth`] model, taken apart.
#[derive(Debug)]
pub struct ModelParts {
    /// Shapes and the cost volume's depth range.
    pub config: ModelConfig,
    /// The matching encoder (feature extraction, cost volume, layers 2-4).
    pub encoder: ResnetEncoderMatching,
    /// The multi-frame depth decoder.
    pub depth: DepthDecoder,
    /// The pose network, where there is one (mono mode needs none).
    pub pose: Option<PoseNet>,
    /// The single-frame teacher, where there is one.
    pub mono: Option<MonoDepth>,
    /// Where the networks live.
    pub device: Device,
}

impl ManyDepth {
    /// A freshly initialised model (random weights), with or without the teacher.
    pub fn new(config: ModelConfig, with_mono: bool, device: &Device) -> Self {
        Self {
            config,
            encoder: config.matching().init(device),
            depth: depth_decoder(config.resnet, device),
            pose: Some(PoseNet::new(config.resnet, device)),
            mono: with_mono.then(|| MonoDepth::new(config.resnet, device)),
            device: device.clone(),
        }
    }

    /// A model from its networks (trained elsewhere, or edited). Fails where the configuration
    /// is invalid, where a network's tensors do not have the shapes the configuration gives
    /// them (another ResNet, another number of depth planes), or where a network lives on
    /// another device than `parts.device`.
    pub fn from_parts(parts: ModelParts) -> crate::Result<Self> {
        let ModelParts {
            config,
            encoder,
            depth,
            pose,
            mono,
            device,
        } = parts;
        config.validate()?;
        // The networks the configuration builds; their parameters are initialised lazily, so
        // only their shapes are computed.
        let fresh = Self::new(config, mono.is_some(), &device);
        fits("encoder", &encoder, &fresh.encoder, &device)?;
        fits("depth", &depth, &fresh.depth, &device)?;
        if let (Some(part), Some(fresh)) = (&pose, &fresh.pose) {
            fits("pose", part, fresh, &device)?;
        }
        if let (Some(part), Some(fresh)) = (&mono, &fresh.mono) {
            fits("teacher", part, fresh, &device)?;
        }
        Ok(Self {
            config,
            encoder,
            depth,
            pose,
            mono,
            device,
        })
    }

    /// The model's networks.
    pub fn into_parts(self) -> ModelParts {
        ModelParts {
            config: self.config,
            encoder: self.encoder,
            depth: self.depth,
            pose: self.pose,
            mono: self.mono,
            device: self.device,
        }
    }

    /// Shapes and the cost volume's depth range.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The matching encoder (feature extraction, cost volume, layers 2-4).
    pub fn encoder(&self) -> &ResnetEncoderMatching {
        &self.encoder
    }

    /// The multi-frame depth decoder.
    pub fn depth(&self) -> &DepthDecoder {
        &self.depth
    }

    /// The pose network, where the model folder has it.
    pub fn pose(&self) -> Option<&PoseNet> {
        self.pose.as_ref()
    }

    /// The single-frame teacher, where the model folder has it.
    pub fn teacher(&self) -> Option<&MonoDepth> {
        self.mono.as_ref()
    }

    /// Where the networks live.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

/// Checks that `part` has the tensors of `fresh` (the network its configuration builds), each
/// of the same shape, and lives on `device`.
fn fits<M: Module>(
    network: &'static str,
    part: &M,
    fresh: &M,
    device: &Device,
) -> crate::Result<()> {
    let invalid = |problem| {
        Err(crate::Error::Invalid {
            what: network,
            problem,
        })
    };
    if part.devices().iter().any(|d| d != device) {
        return invalid(format!(
            "its tensors are not on {device:?}, the model's device"
        ));
    }
    let (have, want) = (shapes(part), shapes(fresh));
    if let Some((path, shape)) = want
        .iter()
        .find(|&(path, shape)| have.get(path) != Some(shape))
    {
        return invalid(match have.get(path.as_str()) {
            Some(found) => {
                format!("{path} has shape {found:?}, where the configuration gives {shape:?}")
            }
            None => format!("{path} is missing"),
        });
    }
    if let Some(path) = have.keys().find(|path| !want.contains_key(*path)) {
        return invalid(format!("{path} has no place in the configured network"));
    }
    Ok(())
}

/// Every tensor's path and shape, without initialising lazy parameters.
fn shapes<M: Module>(module: &M) -> std::collections::BTreeMap<String, Vec<usize>> {
    struct Shapes(std::collections::BTreeMap<String, Vec<usize>>);
    impl crate::paths::PathVisitor for Shapes {
        fn float<const D: usize>(&mut self, path: &str, param: &burn::module::Param<Tensor<D>>) {
            self.0.insert(
                path.to_string(),
                param.lazy_shape().iter().copied().collect(),
            );
        }
    }
    crate::paths::visit(module, Shapes(Default::default())).0
}
