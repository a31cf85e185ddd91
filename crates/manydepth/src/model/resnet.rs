//! ResNet backbones named like torchvision's, so official state dicts load key for key.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::PaddingConfig2d;

use super::batch_norm::BatchNorm;
use crate::ops::{self, Activation, Border, ConvWindow};
use burn::tensor::{Device, Tensor};

/// Which ResNet: the depth of the network selects the block type and counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ResnetDepth {
    /// ResNet-18 (basic blocks), the published models' choice.
    R18,
    /// ResNet-34 (basic blocks).
    R34,
    /// ResNet-50 (bottlenecks).
    R50,
    /// ResNet-101 (bottlenecks).
    R101,
    /// ResNet-152 (bottlenecks).
    R152,
}

impl ResnetDepth {
    /// The ResNet with this many layers, if there is one.
    pub fn from_layers(layers: usize) -> Option<Self> {
        Some(match layers {
            18 => Self::R18,
            34 => Self::R34,
            50 => Self::R50,
            101 => Self::R101,
            152 => Self::R152,
            _ => return None,
        })
    }

    /// The number of layers (18, 34, 50, 101, 152).
    pub fn layers(self) -> usize {
        match self {
            Self::R18 => 18,
            Self::R34 => 34,
            Self::R50 => 50,
            Self::R101 => 101,
            Self::R152 => 152,
        }
    }

    fn blocks(self) -> [usize; 4] {
        match self {
            Self::R18 => [2, 2, 2, 2],
            Self::R34 | Self::R50 => [3, 4, 6, 3],
            Self::R101 => [3, 4, 23, 3],
            Self::R152 => [3, 8, 36, 3],
        }
    }

    fn bottleneck(self) -> bool {
        matches!(self, Self::R50 | Self::R101 | Self::R152)
    }

    /// Channels of the five feature maps [stem, layer1..layer4].
    pub(crate) fn channels(self) -> [usize; 5] {
        let e = if self.bottleneck() { 4 } else { 1 };
        [64, 64 * e, 128 * e, 256 * e, 512 * e]
    }
}

pub(crate) fn conv(
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    bias: bool,
    device: &Device,
) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2))
        .with_bias(bias)
        .init(device)
}

/// Runs `conv` through [`ops::conv`](crate::ops::conv) (the direct kernel on flex for the 3x3
/// stride-1 convolutions that are most of a ResNet's arithmetic; a correct weight gradient on
/// the CubeCL backends), or through burn's module where its options are not a square kernel
/// with symmetric zero padding.
///
/// # Shapes
/// - `x`: `[batch, c_in, h, w]`
/// - output: `[batch, c_out, h', w']` as the convolution's options give
pub(crate) fn forward_conv(layer: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(window) = plain_window(layer) else {
        return layer.forward(x);
    };
    let bias = bias_or_zeros(layer, &x.device());
    ops::conv(x, layer.weight.val(), bias, window)
}

/// The window of `layer` where [`ops::conv`] runs it: a square kernel, one stride, symmetric
/// zero padding, no dilation or groups.
fn plain_window(layer: &Conv2d) -> Option<ConvWindow> {
    let [k, kw] = layer.kernel_size;
    let [stride, stride_w] = layer.stride;
    let padding = match layer.padding {
        PaddingConfig2d::Explicit(top, left, bottom, right)
            if [left, bottom, right] == [top; 3] =>
        {
            Some(top)
        }
        PaddingConfig2d::Valid => Some(0),
        _ => None,
    };
    let plain = k == kw && stride == stride_w && layer.dilation == [1, 1] && layer.groups == 1;
    let (true, Some(padding)) = (plain, padding) else {
        return None;
    };
    Some(ConvWindow {
        stride,
        padding,
        border: Border::Zero,
    })
}

/// `layer`, then `bn`, then `residual` added, then ReLU where `relu` says: off an autodiff
/// device (inference) one op with the BatchNorm folded into the convolution's output
/// ([`ops::conv_affine`]); on one, the modules in turn, as training needs them.
///
/// # Shapes
/// - `x`: `[batch, c_in, h, w]`
/// - `residual`, output: `[batch, c_out, h', w']` as the convolution's options give
pub(crate) fn conv_bn(
    layer: &Conv2d,
    bn: &BatchNorm,
    x: Tensor<4>,
    residual: Option<Tensor<4>>,
    relu: bool,
) -> Tensor<4> {
    let device = x.device();
    if let (false, Some(window)) = (device.is_autodiff(), plain_window(layer)) {
        let activation = if relu {
            Activation::Relu
        } else {
            Activation::Identity
        };
        let folded = bn.folded(&device);
        return ops::conv_affine(x, layer.weight.val(), folded, residual, window, activation);
    }
    let out = bn.forward(forward_conv(layer, x));
    let out = match residual {
        Some(residual) => out + residual,
        None => out,
    };
    if relu {
        burn::tensor::activation::relu(out)
    } else {
        out
    }
}

/// The convolution's bias, or zeros where it has none.
pub(crate) fn bias_or_zeros(conv: &Conv2d, device: &Device) -> Tensor<1> {
    match &conv.bias {
        Some(bias) => bias.val(),
        None => Tensor::zeros([conv.weight.dims()[0]], device),
    }
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    BatchNorm::new(c, device)
}

/// torchvision's `downsample` Sequential(conv1x1, bn): remapped from `.0`/`.1` at load.
#[derive(Module, Debug)]
pub(crate) struct Downsample {
    /// The strided 1x1 convolution.
    pub conv: Conv2d,
    /// Its BatchNorm.
    pub bn: BatchNorm,
}

/// A residual block: basic (two 3x3) for ResNet-18/34, bottleneck (1x1, 3x3, 1x1) beyond.
#[derive(Module, Debug)]
pub(crate) struct Block {
    /// First convolution (3x3, or 1x1 in a bottleneck).
    pub conv1: Conv2d,
    /// Its BatchNorm.
    pub bn1: BatchNorm,
    /// Second convolution (3x3).
    pub conv2: Conv2d,
    /// Its BatchNorm.
    pub bn2: BatchNorm,
    /// The bottleneck's expanding 1x1 convolution.
    pub conv3: Option<Conv2d>,
    /// Its BatchNorm.
    pub bn3: Option<BatchNorm>,
    /// The shortcut's projection where the shape changes.
    pub(crate) downsample: Option<Downsample>,
}

impl Block {
    fn new(c_in: usize, planes: usize, stride: usize, bottleneck: bool, device: &Device) -> Self {
        let c_out = if bottleneck { planes * 4 } else { planes };
        let downsample = (stride != 1 || c_in != c_out).then(|| Downsample {
            conv: conv(c_in, c_out, 1, stride, false, device),
            bn: bn(c_out, device),
        });
        if bottleneck {
            // torchvision v1.5: the stride sits on the 3x3 convolution.
            Self {
                conv1: conv(c_in, planes, 1, 1, false, device),
                bn1: bn(planes, device),
                conv2: conv(planes, planes, 3, stride, false, device),
                bn2: bn(planes, device),
                conv3: Some(conv(planes, c_out, 1, 1, false, device)),
                bn3: Some(bn(c_out, device)),
                downsample,
            }
        } else {
            Self {
                conv1: conv(c_in, planes, 3, stride, false, device),
                bn1: bn(planes, device),
                conv2: conv(planes, planes, 3, 1, false, device),
                bn2: bn(planes, device),
                conv3: None,
                bn3: None,
                downsample,
            }
        }
    }

    /// # Shapes
    /// - `x`: `[batch, c_in, h, w]`
    /// - output: `[batch, c_out, h / stride, w / stride]`
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => conv_bn(&d.conv, &d.bn, x.clone(), None, false),
            None => x.clone(),
        };
        let out = conv_bn(&self.conv1, &self.bn1, x, None, true);
        match (&self.conv3, &self.bn3) {
            (Some(conv3), Some(bn3)) => {
                let out = conv_bn(&self.conv2, &self.bn2, out, None, true);
                conv_bn(conv3, bn3, out, Some(identity), true)
            }
            _ => conv_bn(&self.conv2, &self.bn2, out, Some(identity), true),
        }
    }
}

/// A stage of residual blocks (`layerN` in torchvision).
pub(crate) type Stage = Vec<Block>;

/// Runs the blocks of a stage in order.
pub(crate) fn run_stage(stage: &Stage, x: Tensor<4>) -> Tensor<4> {
    stage.iter().fold(x, |x, block| block.forward(x))
}

/// The four stages of a ResNet, built with their input channels.
pub(crate) fn stages(depth: ResnetDepth, device: &Device) -> [Stage; 4] {
    let bottleneck = depth.bottleneck();
    let expansion = if bottleneck { 4 } else { 1 };
    let mut c_in = 64;
    let mut stage = |i: usize| {
        let planes = 64 << i;
        let stride = if i == 0 { 1 } else { 2 };
        (0..depth.blocks()[i])
            .map(|b| {
                let block = Block::new(
                    c_in,
                    planes,
                    if b == 0 { stride } else { 1 },
                    bottleneck,
                    device,
                );
                c_in = planes * expansion;
                block
            })
            .collect()
    };
    [stage(0), stage(1), stage(2), stage(3)]
}

/// The 7x7 stride-2 stem: conv1, bn1 (ReLU applied by the caller's forward).
pub(crate) fn stem(input_channels: usize, device: &Device) -> (Conv2d, BatchNorm) {
    (
        conv(input_channels, 64, 7, 2, false, device),
        bn(64, device),
    )
}

/// torchvision's ResNet without its classifier.
#[derive(Module, Debug)]
pub(crate) struct ResNet {
    /// The 7x7 stride-2 stem convolution.
    pub conv1: Conv2d,
    /// Its BatchNorm.
    pub bn1: BatchNorm,
    /// Stage 1 (after the max pool).
    pub layer1: Stage,
    /// Stage 2.
    pub layer2: Stage,
    /// Stage 3.
    pub layer3: Stage,
    /// Stage 4.
    pub layer4: Stage,
}

/// The published `ResnetEncoder`: a ResNet under `encoder.`, fed `num_input_images` stacked
/// RGB images, returning five feature maps.
#[derive(Module, Debug)]
pub struct ResnetEncoder {
    /// The ResNet.
    pub(crate) encoder: ResNet,
}

/// The shapes of a [`ResnetEncoder`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct ResnetEncoderConfig {
    /// The ResNet.
    pub depth: ResnetDepth,
    /// RGB images stacked on channels (1 for depth, 2 for pose).
    pub num_input_images: usize,
}

impl ResnetEncoderConfig {
    /// A freshly initialised encoder.
    pub(crate) fn init(&self, device: &Device) -> ResnetEncoder {
        let (conv1, bn1) = stem(3 * self.num_input_images, device);
        let [layer1, layer2, layer3, layer4] = stages(self.depth, device);
        ResnetEncoder {
            encoder: ResNet {
                conv1,
                bn1,
                layer1,
                layer2,
                layer3,
                layer4,
            },
        }
    }
}

/// The input normalisation of every published encoder: (x - 0.45) / 0.225.
pub(crate) fn normalize(image: Tensor<4>) -> Tensor<4> {
    image.sub_scalar(0.45).div_scalar(0.225)
}

impl ResnetEncoder {
    /// Five feature maps at 1/2, 1/4, 1/8, 1/16, 1/32 of the input (an image in [0, 1]).
    ///
    /// # Shapes
    /// - `image`: `[batch, 3 * num_input_images, height, width]`
    /// - output `[i]`: `[batch, channels()[i], height / 2^(i+1), width / 2^(i+1)]`
    pub fn forward(&self, image: Tensor<4>) -> Vec<Tensor<4>> {
        let net = &self.encoder;
        let f0 = conv_bn(&net.conv1, &net.bn1, normalize(image), None, true);
        let f1 = run_stage(&net.layer1, ops::max_pool_3x3_s2(f0.clone()));
        let f2 = run_stage(&net.layer2, f1.clone());
        let f3 = run_stage(&net.layer3, f2.clone());
        let f4 = run_stage(&net.layer4, f3.clone());
        vec![f0, f1, f2, f3, f4]
    }
}

/// Key rewrites from torchvision's names to this module's (the inverse applies when saving).
pub(crate) const RESNET_KEYS: &[(&str, &str)] = &[
    (".downsample.0.", ".downsample.conv."),
    (".downsample.1.", ".downsample.bn."),
];
