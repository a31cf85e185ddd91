//! ONNX export of the whole network, the cost volume included, in standard operators, so that
//! onnxruntime, TensorRT, OpenVINO or CoreML run it.
//!
//! One graph per [`OnnxNetwork`]. The `multi` graph holds the pose network, the matching
//! encoder with the cost volume and the depth decoder:
//!
//! | name | shape | what |
//! | --- | --- | --- |
//! | input `target` | `[B, 3, H, W]` | the current frame in [0, 1], the network's size |
//! | input `source` | `[B, 3, H, W]` | the frame before it |
//! | input `K` | `[B, 4, 4]` | the published intrinsics normalised by width and height, in a 4x4 identity |
//! | output `disparity` | `[B, 1, H, W]` | the sigmoid disparity (the published `disp0`) |
//! | output `depth` | `[B, 1, H, W]` | its depth in [0.1, 100] |
//! | output `pose` | `[B, 4, 4]` | cam_T_cam: current-frame points into the source camera |
//! | output `lowest_cost` | `[B, 1, H/4, W/4]` | the disparity of each pixel's lowest-cost plane |
//!
//! `mono` takes `target` alone (the same network with its cost volume zeroed, as at the start of
//! a sequence) and `teacher` is the single-frame network; both give `disparity` and `depth`.
//!
//! The cost volume: rays of the quarter-resolution pixel centres (K scaled by the graph, its
//! inverse written out for an upper-triangular K, as every pinhole camera's is) scaled to the 96
//! plane depths, moved into the source camera by `pose`, projected with MatMul and normalised
//! to [-1, 1] as the published projector does; one GridSample (bilinear, zero padding,
//! align_corners) warps the source's layer-1 features for every plane at once; the cost is the
//! channel-mean absolute difference (Sub, Abs, ReduceMean), kept where the projection lies two
//! pixels inside the lookup frame and the pixel two inside the current one, as the published
//! edge mask does; empty entries are missing and take the pixel's largest cost, and pixels with
//! any missing plane have no confidence. The learned depth-bin range is fixed in the graph.
//!
//! BatchNorm stays BatchNormalization: the graph then holds the checkpoint's own statistics and
//! the published formula, and every runtime fuses it into the convolution before it as it
//! loads the model. Reflection padding is Pad(mode=reflect), nearest upsampling Resize.

use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::Tensor;
use onnx_protobuf::attribute_proto::AttributeType;
use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{dimension, Dimension};
use onnx_protobuf::{
    type_proto, AttributeProto, GraphProto, Message, ModelProto, NodeProto, OperatorSetIdProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

use crate::error::{Error, Result};
use crate::geometry::DepthRange;
use crate::model::batch_norm::BatchNorm;
use crate::model::depth_decoder::{Conv3x3, DepthDecoder};
use crate::model::matching_encoder::ResnetEncoderMatching;
use crate::model::resnet::{Block, ResNet, Stage};
use crate::model::{ManyDepth, PoseNet};
use crate::ops::cost_volume::BORDER;
use crate::predict::to_vec;

/// Which network a graph holds.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    strum::EnumString,
    strum::Display,
    strum::IntoStaticStr,
    strum::VariantNames,
)]
#[strum(serialize_all = "lowercase")]
pub enum OnnxNetwork {
    /// The multi-frame network with the pose network and the cost volume.
    Multi,
    /// The multi-frame network with its cost volume zeroed (one frame in).
    Mono,
    /// The single-frame teacher.
    Teacher,
}

impl OnnxNetwork {
    /// Every network, in the order `--help` lists them.
    pub const ALL: [OnnxNetwork; 3] = [OnnxNetwork::Multi, OnnxNetwork::Mono, OnnxNetwork::Teacher];

    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        self.into()
    }
}

/// What to export.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OnnxExport {
    /// The network.
    pub network: OnnxNetwork,
    /// The ONNX operator set, 16 (GridSample's first) to 20.
    pub opset: i64,
    /// A symbolic batch dimension (`batch`) instead of 1.
    pub dynamic_batch: bool,
}

impl Default for OnnxExport {
    fn default() -> Self {
        Self {
            network: OnnxNetwork::Multi,
            opset: 17,
            dynamic_batch: false,
        }
    }
}

/// The operator sets the graphs are written for.
pub const OPSETS: std::ops::RangeInclusive<i64> = 16..=20;

impl ManyDepth {
    /// The network `export` names as a serialised ONNX model, weights as initialisers.
    pub fn to_onnx(&self, export: &OnnxExport) -> Result<Vec<u8>> {
        if !OPSETS.contains(&export.opset) {
            return Err(Error::Invalid {
                what: "opset",
                problem: format!(
                    "must be from {} to {} (GridSample needs 16), got {}",
                    OPSETS.start(),
                    OPSETS.end(),
                    export.opset
                ),
            });
        }
        let mut g = Builder::new(export);
        match export.network {
            OnnxNetwork::Multi => {
                let pose = self.pose.as_ref().ok_or_else(|| Error::Invalid {
                    what: "network",
                    problem: "the multi-frame graph needs the pose network (pose_encoder, pose)"
                        .into(),
                })?;
                self.multi_graph(&mut g, pose)
            }
            OnnxNetwork::Mono => self.mono_graph(&mut g),
            OnnxNetwork::Teacher => {
                let teacher = self.mono.as_ref().ok_or_else(|| Error::Invalid {
                    what: "network",
                    problem: "the model folder has no teacher (mono_encoder, mono_depth)".into(),
                })?;
                let target = g.image_input("target", self.config.height, self.config.width);
                let x = g.normalize(&target);
                let features = g.resnet(&x, &teacher.encoder.encoder, "mono_encoder");
                let disp = g.decoder(&features, &teacher.decoder, "mono_depth");
                g.disparity_outputs(&disp, self.config.height, self.config.width);
            }
        }
        g.finish(export.network)
            .write_to_bytes()
            .map_err(|e| Error::Invalid {
                what: "onnx",
                problem: format!("cannot serialise the model: {e}"),
            })
    }

    fn multi_graph(&self, g: &mut Builder, pose_net: &PoseNet) {
        let (h, w) = (self.config.height, self.config.width);
        let target = g.image_input("target", h, w);
        let source = g.image_input("source", h, w);
        let k = g.input("K", vec![g.batch.clone(), Dim::Fixed(4), Dim::Fixed(4)]);
        let pose = g.pose(&source, &target, pose_net);
        g.output(
            "pose",
            &pose,
            vec![g.batch.clone(), Dim::Fixed(4), Dim::Fixed(4)],
        );
        let enc = &self.encoder;
        let (f0, f1) = g.matching_stem(&target, enc);
        let (_, f1_source) = g.matching_stem(&source, enc);
        let bins = self.config.depth_bins();
        let volume = g.cost_volume(&f1, &f1_source, &pose, &k, &bins, (h / 4, w / 4));
        g.output(
            "lowest_cost",
            &volume.lowest_cost,
            vec![
                g.batch.clone(),
                Dim::Fixed(1),
                Dim::Fixed(h / 4),
                Dim::Fixed(w / 4),
            ],
        );
        let reduced = g.concat(&[&f1, &volume.masked], 1);
        let reduced = g.conv(&reduced, &enc.reduce_conv, "encoder.reduce_conv.0");
        let reduced = g.node("Relu", &[&reduced], vec![]);
        let features = g.matching_stages(f0, f1, &reduced, enc);
        let disp = g.decoder(&features, &self.depth, "depth");
        g.disparity_outputs(&disp, h, w);
    }

    fn mono_graph(&self, g: &mut Builder) {
        let (h, w) = (self.config.height, self.config.width);
        let target = g.image_input("target", h, w);
        let enc = &self.encoder;
        let (f0, f1) = g.matching_stem(&target, enc);
        // A zero cost volume contributes nothing to reduce_conv: only its feature channels act.
        let c1 = self.config.resnet.channels()[1];
        let weight = enc.reduce_conv.weight.val().narrow(1, 0, c1);
        let reduced = g.conv_with(
            &f1,
            weight,
            enc.reduce_conv.bias.as_ref().map(|b| b.val()),
            &enc.reduce_conv,
            "encoder.reduce_conv.0",
        );
        let reduced = g.node("Relu", &[&reduced], vec![]);
        let features = g.matching_stages(f0, f1, &reduced, enc);
        let disp = g.decoder(&features, &self.depth, "depth");
        g.disparity_outputs(&disp, h, w);
    }
}

/// A graph dimension.
#[derive(Debug, Clone)]
enum Dim {
    Fixed(usize),
    Named(&'static str),
}

/// The cost volume's outputs in the graph.
struct Volume {
    /// The confidence-masked volume `[B, D, h, w]`.
    masked: String,
    /// The lowest-cost plane's disparity `[B, 1, h, w]`.
    lowest_cost: String,
}

/// Builds one graph: nodes in order, weights as initialisers, names unique.
struct Builder {
    opset: i64,
    batch: Dim,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    next: usize,
}

fn attr_int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INT.into(),
        i: value,
        ..Default::default()
    }
}

fn attr_ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INTS.into(),
        ints: values.to_vec(),
        ..Default::default()
    }
}

fn attr_float(name: &str, value: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::FLOAT.into(),
        f: value,
        ..Default::default()
    }
}

fn attr_string(name: &str, value: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::STRING.into(),
        s: value.as_bytes().to_vec(),
        ..Default::default()
    }
}

fn value_info(name: &str, dims: Vec<Dim>) -> ValueInfoProto {
    let dim = dims
        .into_iter()
        .map(|d| Dimension {
            value: Some(match d {
                Dim::Fixed(n) => dimension::Value::DimValue(n as i64),
                Dim::Named(s) => dimension::Value::DimParam(s.into()),
            }),
            ..Default::default()
        })
        .collect();
    let tensor = type_proto::Tensor {
        elem_type: DataType::FLOAT as i32,
        shape: Some(TensorShapeProto {
            dim,
            ..Default::default()
        })
        .into(),
        ..Default::default()
    };
    ValueInfoProto {
        name: name.into(),
        type_: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(tensor)),
            ..Default::default()
        })
        .into(),
        ..Default::default()
    }
}

impl Builder {
    fn new(export: &OnnxExport) -> Self {
        Self {
            opset: export.opset,
            batch: match export.dynamic_batch {
                true => Dim::Named("batch"),
                false => Dim::Fixed(1),
            },
            nodes: vec![],
            initializers: vec![],
            inputs: vec![],
            outputs: vec![],
            next: 0,
        }
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    fn input(&mut self, name: &str, dims: Vec<Dim>) -> String {
        self.inputs.push(value_info(name, dims));
        name.to_string()
    }

    fn image_input(&mut self, name: &str, h: usize, w: usize) -> String {
        let dims = vec![
            self.batch.clone(),
            Dim::Fixed(3),
            Dim::Fixed(h),
            Dim::Fixed(w),
        ];
        self.input(name, dims)
    }

    /// Names `value` as a graph output.
    fn output(&mut self, name: &str, value: &str, dims: Vec<Dim>) {
        self.node_named("Identity", &[value], vec![], name);
        self.outputs.push(value_info(name, dims));
    }

    /// A float initialiser.
    fn tensor(&mut self, name: &str, dims: &[usize], values: Vec<f32>) -> String {
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            name: name.into(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::FLOAT as i32,
            raw_data: raw,
            ..Default::default()
        });
        name.to_string()
    }

    /// A parameter's values under its module path, written once however often it is used.
    fn param<const D: usize>(&mut self, name: &str, t: Tensor<D>) -> String {
        if !self.initializers.iter().any(|i| i.name == name) {
            let dims = t.dims();
            self.tensor(name, &dims, to_vec(t));
        }
        name.to_string()
    }

    /// A constant under a fresh name.
    fn constant(&mut self, hint: &str, dims: &[usize], values: Vec<f32>) -> String {
        let name = self.fresh(hint);
        self.tensor(&name, dims, values)
    }

    fn scalar(&mut self, value: f32) -> String {
        self.constant("c", &[], vec![value])
    }

    fn int64s(&mut self, values: &[i64]) -> String {
        let name = self.fresh("i");
        let raw = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            name: name.clone(),
            dims: vec![values.len() as i64],
            data_type: DataType::INT64 as i32,
            raw_data: raw,
            ..Default::default()
        });
        name
    }

    fn node_named(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>, out: &str) {
        self.nodes.push(NodeProto {
            op_type: op.into(),
            name: out.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            attribute: attrs,
            ..Default::default()
        });
    }

    fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_ascii_lowercase());
        self.node_named(op, inputs, attrs, &out);
        out
    }

    fn binary(&mut self, op: &str, a: &str, b: &str) -> String {
        self.node(op, &[a, b], vec![])
    }

    fn with_scalar(&mut self, op: &str, a: &str, value: f32) -> String {
        let c = self.scalar(value);
        self.binary(op, a, &c)
    }

    fn concat(&mut self, parts: &[&str], axis: i64) -> String {
        self.node("Concat", parts, vec![attr_int("axis", axis)])
    }

    fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.int64s(shape);
        self.node("Reshape", &[x, &s], vec![])
    }

    fn unsqueeze(&mut self, x: &str, axes: &[i64]) -> String {
        let a = self.int64s(axes);
        self.node("Unsqueeze", &[x, &a], vec![])
    }

    /// `x[..., start..end, ...]` along `axis`.
    fn slice(&mut self, x: &str, axis: i64, start: i64, end: i64) -> String {
        let (s, e, a) = (
            self.int64s(&[start]),
            self.int64s(&[end]),
            self.int64s(&[axis]),
        );
        self.node("Slice", &[x, &s, &e, &a], vec![])
    }

    /// A reduction over `axes`: an input from the opset that made it one (ReduceSum 13, the
    /// others 18), an attribute before.
    fn reduce(&mut self, op: &str, x: &str, axes: &[i64], keepdims: bool) -> String {
        let keep = attr_int("keepdims", keepdims as i64);
        let axes_are_input = self.opset >= if op == "ReduceSum" { 13 } else { 18 };
        if axes_are_input {
            let a = self.int64s(axes);
            self.node(op, &[x, &a], vec![keep])
        } else {
            self.node(op, &[x], vec![keep, attr_ints("axes", axes)])
        }
    }

    fn normalize(&mut self, image: &str) -> String {
        let x = self.with_scalar("Sub", image, 0.45);
        self.with_scalar("Div", &x, 0.225)
    }

    fn conv(&mut self, x: &str, conv: &Conv2d, path: &str) -> String {
        self.conv_with(
            x,
            conv.weight.val(),
            conv.bias.as_ref().map(|b| b.val()),
            conv,
            path,
        )
    }

    /// `conv`'s options with these weights.
    fn conv_with(
        &mut self,
        x: &str,
        weight: Tensor<4>,
        bias: Option<Tensor<1>>,
        conv: &Conv2d,
        path: &str,
    ) -> String {
        let w = self.param(&format!("{path}.weight"), weight);
        let b = bias.map(|b| self.param(&format!("{path}.bias"), b));
        let [kh, kw] = conv.kernel_size;
        let pads = match conv.padding {
            PaddingConfig2d::Explicit(top, left, bottom, right) => [top, left, bottom, right],
            _ => [0; 4],
        };
        let attrs = vec![
            attr_ints("kernel_shape", &[kh as i64, kw as i64]),
            attr_ints("strides", &conv.stride.map(|s| s as i64)),
            attr_ints("pads", &pads.map(|p| p as i64)),
            attr_ints("dilations", &conv.dilation.map(|d| d as i64)),
            attr_int("group", conv.groups as i64),
        ];
        let inputs: Vec<&str> = [Some(x), Some(w.as_str()), b.as_deref()]
            .into_iter()
            .flatten()
            .collect();
        self.node("Conv", &inputs, attrs)
    }

    fn batch_norm(&mut self, x: &str, bn: &BatchNorm, path: &str) -> String {
        let scale = self.param(&format!("{path}.weight"), bn.gamma.val());
        let bias = self.param(&format!("{path}.bias"), bn.beta.val());
        let mean = self.param(&format!("{path}.running_mean"), bn.running_mean.value());
        let var = self.param(&format!("{path}.running_var"), bn.running_var.value());
        self.node(
            "BatchNormalization",
            &[x, &scale, &bias, &mean, &var],
            vec![attr_float("epsilon", bn.epsilon as f32)],
        )
    }

    fn conv_bn(
        &mut self,
        x: &str,
        conv: &Conv2d,
        bn: &BatchNorm,
        path: &str,
        names: (&str, &str),
    ) -> String {
        let y = self.conv(x, conv, &format!("{path}.{}", names.0));
        self.batch_norm(&y, bn, &format!("{path}.{}", names.1))
    }

    fn max_pool(&mut self, x: &str) -> String {
        self.node(
            "MaxPool",
            &[x],
            vec![
                attr_ints("kernel_shape", &[3, 3]),
                attr_ints("strides", &[2, 2]),
                attr_ints("pads", &[1, 1, 1, 1]),
            ],
        )
    }

    fn block(&mut self, x: &str, block: &Block, path: &str) -> String {
        let identity = match &block.downsample {
            Some(d) => self.conv_bn(x, &d.conv, &d.bn, path, ("downsample.0", "downsample.1")),
            None => x.to_string(),
        };
        let out = self.conv_bn(x, &block.conv1, &block.bn1, path, ("conv1", "bn1"));
        let out = self.node("Relu", &[&out], vec![]);
        let mut out = self.conv_bn(&out, &block.conv2, &block.bn2, path, ("conv2", "bn2"));
        if let (Some(conv3), Some(bn3)) = (&block.conv3, &block.bn3) {
            let relu = self.node("Relu", &[&out], vec![]);
            out = self.conv_bn(&relu, conv3, bn3, path, ("conv3", "bn3"));
        }
        let sum = self.binary("Add", &out, &identity);
        self.node("Relu", &[&sum], vec![])
    }

    fn stage(&mut self, x: &str, stage: &Stage, path: &str) -> String {
        stage.iter().enumerate().fold(x.to_string(), |x, (i, b)| {
            self.block(&x, b, &format!("{path}.{i}"))
        })
    }

    /// A published `ResnetEncoder` on a normalised image: its five feature maps.
    fn resnet(&mut self, x: &str, net: &ResNet, path: &str) -> [String; 5] {
        let p = format!("{path}.encoder");
        let f0 = self.conv_bn(x, &net.conv1, &net.bn1, &p, ("conv1", "bn1"));
        let f0 = self.node("Relu", &[&f0], vec![]);
        let pooled = self.max_pool(&f0);
        let f1 = self.stage(&pooled, &net.layer1, &format!("{p}.layer1"));
        let f2 = self.stage(&f1, &net.layer2, &format!("{p}.layer2"));
        let f3 = self.stage(&f2, &net.layer3, &format!("{p}.layer3"));
        let f4 = self.stage(&f3, &net.layer4, &format!("{p}.layer4"));
        [f0, f1, f2, f3, f4]
    }

    /// The matching encoder's stem and layer 1 of an image; for a second frame the same
    /// initialisers.
    fn matching_stem(&mut self, image: &str, enc: &ResnetEncoderMatching) -> (String, String) {
        let x = self.normalize(image);
        let f0 = self.conv_bn(
            &x,
            &enc.layer0.conv,
            &enc.layer0.bn,
            "encoder.layer0",
            ("0", "1"),
        );
        let f0 = self.node("Relu", &[&f0], vec![]);
        let pooled = self.max_pool(&f0);
        let f1 = self.stage(&pooled, &enc.layer1, "encoder.layer1.1");
        (f0, f1)
    }

    /// Layers 2-4 after the cost volume: the five feature maps for the decoder.
    fn matching_stages(
        &mut self,
        f0: String,
        f1: String,
        reduced: &str,
        enc: &ResnetEncoderMatching,
    ) -> [String; 5] {
        let f2 = self.stage(reduced, &enc.layer2, "encoder.layer2");
        let f3 = self.stage(&f2, &enc.layer3, "encoder.layer3");
        let f4 = self.stage(&f3, &enc.layer4, "encoder.layer4");
        [f0, f1, f2, f3, f4]
    }

    /// Conv3x3 after one pixel of reflection padding.
    fn conv3x3(&mut self, x: &str, c: &Conv3x3, path: &str) -> String {
        let pads = self.int64s(&[0, 0, 1, 1, 0, 0, 1, 1]);
        let padded = self.node("Pad", &[x, &pads], vec![attr_string("mode", "reflect")]);
        self.conv(&padded, &c.conv, path)
    }

    /// The depth decoder's full-resolution sigmoid disparity.
    fn decoder(&mut self, features: &[String; 5], dec: &DepthDecoder, path: &str) -> String {
        let mut x = features[4].clone();
        for (step, i) in (0..5).rev().enumerate() {
            let y = self.conv3x3(
                &x,
                &dec.decoder[2 * step].conv,
                &format!("{path}.decoder.{}.conv.conv", 2 * step),
            );
            let y = self.node("Elu", &[&y], vec![attr_float("alpha", 1.0)]);
            let scales = self.constant("up_scales", &[4], vec![1.0, 1.0, 2.0, 2.0]);
            // Asymmetric coordinates with floor: output pixel i reads input i / 2, PyTorch's
            // nearest upsampling.
            let up = self.node(
                "Resize",
                &[&y, "", &scales],
                vec![
                    attr_string("mode", "nearest"),
                    attr_string("coordinate_transformation_mode", "asymmetric"),
                    attr_string("nearest_mode", "floor"),
                ],
            );
            x = match i {
                0 => up,
                _ => self.concat(&[&up, &features[i - 1]], 1),
            };
            let y = self.conv3x3(
                &x,
                &dec.decoder[2 * step + 1].conv,
                &format!("{path}.decoder.{}.conv.conv", 2 * step + 1),
            );
            x = self.node("Elu", &[&y], vec![attr_float("alpha", 1.0)]);
        }
        let d = self.conv3x3(&x, &dec.dispconv[0], &format!("{path}.decoder.10.conv"));
        self.node("Sigmoid", &[&d], vec![])
    }

    /// `disparity` and the `depth` of it.
    fn disparity_outputs(&mut self, disp: &str, h: usize, w: usize) {
        let DepthRange { min, max } = DepthRange::OUTPUT;
        let (min_disp, max_disp) = ((1.0 / max) as f32, (1.0 / min) as f32);
        let scaled = self.with_scalar("Mul", disp, max_disp - min_disp);
        let scaled = self.with_scalar("Add", &scaled, min_disp);
        let depth = self.node("Reciprocal", &[&scaled], vec![]);
        let dims = || vec![Dim::Fixed(1), Dim::Fixed(h), Dim::Fixed(w)];
        let mut d = vec![self.batch.clone()];
        d.extend(dims());
        self.output("disparity", disp, d.clone());
        self.output("depth", &depth, d);
    }

    /// The pose network on (source, target): cam_T_cam of the first predicted frame, inverted
    /// as the published code does for a frame before the current one.
    fn pose(&mut self, source: &str, target: &str, net: &PoseNet) -> String {
        let pair = self.concat(&[source, target], 1);
        let x = self.normalize(&pair);
        let features = self.resnet(&x, &net.encoder.encoder, "pose_encoder");
        let mut x = features[4].clone();
        let names = ["squeeze", "pose_0", "pose_1", "pose_2"];
        for (i, conv) in net.decoder.net.iter().enumerate() {
            x = self.conv(&x, conv, &format!("pose.convs.{}", names[i]));
            if i + 1 < net.decoder.net.len() {
                x = self.node("Relu", &[&x], vec![]);
            }
        }
        let mean = self.reduce("ReduceMean", &x, &[3], true);
        let mean = self.reduce("ReduceMean", &mean, &[2], true);
        let out = self.with_scalar("Mul", &mean, 0.01);
        let out = self.reshape(&out, &[0, -1]);
        let axisangle = self.slice(&out, 1, 0, 3);
        let translation = self.slice(&out, 1, 3, 6);
        self.inverse_transform(&axisangle, &translation)
    }

    /// R^T and -R^T t in a 4x4 transform, R from the axis-angle by Rodrigues' formula.
    fn inverse_transform(&mut self, axisangle: &str, translation: &str) -> String {
        let squared = self.binary("Mul", axisangle, axisangle);
        let sum = self.reduce("ReduceSum", &squared, &[1], true);
        let angle = self.node("Sqrt", &[&sum], vec![]);
        let eps = self.with_scalar("Add", &angle, 1e-7);
        let axis = self.binary("Div", axisangle, &eps);
        let ca = self.node("Cos", &[&angle], vec![]);
        let sa = self.node("Sin", &[&angle], vec![]);
        let one = self.scalar(1.0);
        let c = self.binary("Sub", &one, &ca);
        let [x, y, z] = [0, 1, 2].map(|i| self.slice(&axis, 1, i, i + 1));
        let [xs, ys, zs] = [&x, &y, &z].map(|v| self.binary("Mul", v, &sa));
        let [xc, yc, zc] = [&x, &y, &z].map(|v| self.binary("Mul", v, &c));
        let xyc = self.binary("Mul", &x, &yc);
        let yzc = self.binary("Mul", &y, &zc);
        let zxc = self.binary("Mul", &z, &xc);
        let diag = |g: &mut Builder, v: &str, vc: &str| {
            let p = g.binary("Mul", v, vc);
            g.binary("Add", &p, &ca)
        };
        let r00 = diag(self, &x, &xc);
        let r01 = self.binary("Sub", &xyc, &zs);
        let r02 = self.binary("Add", &zxc, &ys);
        let r10 = self.binary("Add", &xyc, &zs);
        let r11 = diag(self, &y, &yc);
        let r12 = self.binary("Sub", &yzc, &xs);
        let r20 = self.binary("Sub", &zxc, &ys);
        let r21 = self.binary("Add", &yzc, &xs);
        let r22 = diag(self, &z, &zc);
        let r = self.concat(&[&r00, &r01, &r02, &r10, &r11, &r12, &r20, &r21, &r22], 1);
        let r = self.reshape(&r, &[0, 3, 3]);
        let rt = self.node("Transpose", &[&r], vec![attr_ints("perm", &[0, 2, 1])]);
        let minus_t = self.node("Neg", &[translation], vec![]);
        let minus_t = self.reshape(&minus_t, &[0, 3, 1]);
        let column = self.binary("MatMul", &rt, &minus_t);
        let top = self.concat(&[&rt, &column], 2);
        // The bottom row [0, 0, 0, 1] in every batch item, without shape arithmetic.
        let first_row = self.slice(&top, 1, 0, 1);
        let zeros = self.with_scalar("Mul", &first_row, 0.0);
        let last = self.constant("bottom", &[1, 1, 4], vec![0.0, 0.0, 0.0, 1.0]);
        let bottom = self.binary("Add", &zeros, &last);
        self.concat(&[&top, &bottom], 1)
    }

    /// The matching cost volume of `current` against `lookup` (layer-1 features `[B, C, h, w]`)
    /// for the plane depths `bins`, as the crate's kernel computes it for one lookup frame.
    fn cost_volume(
        &mut self,
        current: &str,
        lookup: &str,
        pose: &str,
        k: &str,
        bins: &[f32],
        (h, w): (usize, usize),
    ) -> Volume {
        let d = bins.len();
        let hw = h * w;
        // K at the cost volume's resolution: row 0 times w, row 1 times h.
        let mut scale = vec![1.0f32; 16];
        scale[..4].fill(w as f32);
        scale[4..8].fill(h as f32);
        let s = self.constant("k_scale", &[1, 4, 4], scale);
        let kq = self.binary("Mul", k, &s);
        // The rays invK·[x, y, 1] of the pixel centres, K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
        let flat = self.reshape(&kq, &[0, 16]);
        let [fx, skew, cx, fy, cy] = [0, 1, 2, 5, 6].map(|i| self.slice(&flat, 1, i, i + 1));
        let xs: Vec<f32> = (0..hw).map(|i| (i % w) as f32).collect();
        let ys: Vec<f32> = (0..hw).map(|i| (i / w) as f32).collect();
        let px = self.constant("pixel_x", &[1, hw], xs);
        let py = self.constant("pixel_y", &[1, hw], ys);
        let dy = self.binary("Sub", &py, &cy);
        let ry = self.binary("Div", &dy, &fy);
        let dx = self.binary("Sub", &px, &cx);
        let sk = self.binary("Mul", &skew, &ry);
        let dx = self.binary("Sub", &dx, &sk);
        let rx = self.binary("Div", &dx, &fx);
        let zero_rows = self.with_scalar("Mul", &rx, 0.0);
        let rz = self.with_scalar("Add", &zero_rows, 1.0);
        let [rx, ry, rz] = [&rx, &ry, &rz].map(|r| self.unsqueeze(r, &[1]));
        let rays = self.concat(&[&rx, &ry, &rz], 1); // [B, 3, hw]
        let rays = self.unsqueeze(&rays, &[1]); // [B, 1, 3, hw]
        let depths = self.constant("depth_bins", &[1, d, 1, 1], bins.to_vec());
        let cam = self.binary("Mul", &rays, &depths); // [B, D, 3, hw]
                                                      // Projection by the top three rows of K·T.
        let kt = self.binary("MatMul", &kq, pose);
        let p3 = self.slice(&kt, 1, 0, 3);
        let rot = self.slice(&p3, 2, 0, 3);
        let rot = self.unsqueeze(&rot, &[1]);
        let shift = self.slice(&p3, 2, 3, 4);
        let shift = self.unsqueeze(&shift, &[1]);
        let projected = self.binary("MatMul", &rot, &cam);
        let projected = self.binary("Add", &projected, &shift); // [B, D, 3, hw]
        let [pxc, pyc, pzc] = [0, 1, 2].map(|i| self.slice(&projected, 2, i, i + 1));
        let z = self.with_scalar("Add", &pzc, 1e-7);
        let (wm1, hm1) = ((w - 1) as f32, (h - 1) as f32);
        let normalised = |g: &mut Builder, p: &str, size: f32| {
            let q = g.binary("Div", p, &z);
            let q = g.with_scalar("Div", &q, size);
            let q = g.with_scalar("Sub", &q, 0.5);
            g.with_scalar("Mul", &q, 2.0)
        };
        let u = normalised(self, &pxc, wm1);
        let v = normalised(self, &pyc, hm1);
        // The published edge mask: the projection two pixels inside the lookup frame...
        let edge = |g: &mut Builder, q: &str, size: f32, extent: usize| {
            let e = g.with_scalar("Div", q, 2.0);
            let e = g.with_scalar("Add", &e, 0.5);
            let e = g.with_scalar("Mul", &e, size);
            let lo = g.scalar(BORDER as f32);
            let hi = g.scalar((extent - BORDER) as f32);
            let above = g.binary("GreaterOrEqual", &e, &lo);
            let below = g.binary("LessOrEqual", &e, &hi);
            g.binary("And", &above, &below)
        };
        let inside_u = edge(self, &u, wm1, w);
        let inside_v = edge(self, &v, hm1, h);
        let inside = self.binary("And", &inside_u, &inside_v);
        // ... and the pixel two inside the current frame.
        let interior: Vec<f32> = (0..hw)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                let inner = (BORDER..w - BORDER).contains(&x) && (BORDER..h - BORDER).contains(&y);
                inner as u8 as f32
            })
            .collect();
        let interior = self.constant("interior", &[1, 1, 1, hw], interior);
        let interior = self.with_scalar("Greater", &interior, 0.5);
        let valid = self.binary("And", &inside, &interior); // [B, D, 1, hw]
        let valid = self.reshape(&valid, &[0, d as i64, h as i64, w as i64]);
        // One GridSample for every plane: the grid [B, D*h, w, 2].
        let grid = self.concat(&[&u, &v], 2); // [B, D, 2, hw]
        let grid = self.node(
            "Transpose",
            &[&grid],
            vec![attr_ints("perm", &[0, 1, 3, 2])],
        );
        let grid = self.reshape(&grid, &[0, (d * h) as i64, w as i64, 2]);
        let mode = if self.opset >= 20 {
            "linear"
        } else {
            "bilinear"
        };
        let warped = self.node(
            "GridSample",
            &[lookup, &grid],
            vec![
                attr_string("mode", mode),
                attr_string("padding_mode", "zeros"),
                attr_int("align_corners", 1),
            ],
        ); // [B, C, D*h, w]
        let warped = self.reshape(&warped, &[0, 0, d as i64, h as i64, w as i64]);
        let current5 = self.unsqueeze(current, &[2]);
        let diff = self.binary("Sub", &warped, &current5);
        let diff = self.node("Abs", &[&diff], vec![]);
        let diff = self.reduce("ReduceMean", &diff, &[1], false); // [B, D, h, w]
        let zero = self.scalar(0.0);
        let positive = self.binary("Greater", &diff, &zero);
        let hit = self.binary("And", &valid, &positive);
        // The kernel's average over contributing frames: one frame, so diff / (1 + 1e-7).
        let averaged = self.with_scalar("Div", &diff, 1.0f32 + 1e-7f32);
        let volume = self.node("Where", &[&hit, &averaged, &zero], vec![]);
        let missing = self.binary("Equal", &volume, &zero);
        let max = self.reduce("ReduceMax", &volume, &[1], true);
        let volume = self.node("Where", &[&missing, &max, &volume], vec![]);
        let missing = self.node(
            "Cast",
            &[&missing],
            vec![attr_int("to", DataType::FLOAT as i64)],
        );
        let count = self.reduce("ReduceSum", &missing, &[1], true);
        let confidence = self.binary("Equal", &count, &zero);
        let confidence = self.node(
            "Cast",
            &[&confidence],
            vec![attr_int("to", DataType::FLOAT as i64)],
        );
        let masked = self.binary("Mul", &volume, &confidence);
        // The lowest-cost plane as disparity; zero costs count as 100, as in the kernel.
        let empty = self.binary("Equal", &volume, &zero);
        let hundred = self.scalar(100.0);
        let viz = self.node("Where", &[&empty, &hundred, &volume], vec![]);
        let argmin = self.node(
            "ArgMin",
            &[&viz],
            vec![attr_int("axis", 1), attr_int("keepdims", 1)],
        );
        let disparities: Vec<f32> = bins.iter().map(|b| 1.0 / b).collect();
        let table = self.constant("bin_disparity", &[d], disparities);
        let lowest_cost = self.node("Gather", &[&table, &argmin], vec![attr_int("axis", 0)]);
        Volume {
            masked,
            lowest_cost,
        }
    }

    fn finish(self, network: OnnxNetwork) -> ModelProto {
        let graph = GraphProto {
            name: format!("manydepth_{}", network.name()),
            node: self.nodes,
            initializer: self.initializers,
            input: self.inputs,
            output: self.outputs,
            doc_string: match network {
                OnnxNetwork::Multi => "ManyDepth, multi-frame: target and source frames (B,3,H,W) in [0,1] and K (B,4,4) normalised by width and height give disparity, depth (B,1,H,W), pose (B,4,4) and lowest_cost (B,1,H/4,W/4)",
                OnnxNetwork::Mono => "ManyDepth with its cost volume zeroed: target (B,3,H,W) in [0,1] gives disparity and depth (B,1,H,W)",
                OnnxNetwork::Teacher => "The single-frame teacher: target (B,3,H,W) in [0,1] gives disparity and depth (B,1,H,W)",
            }
            .into(),
            ..Default::default()
        };
        ModelProto {
            // The IR version of the ONNX release that introduced the opset.
            ir_version: if self.opset <= 17 { 8 } else { 9 },
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: self.opset,
                ..Default::default()
            }],
            producer_name: "manydepth-rs".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(graph).into(),
            ..Default::default()
        }
    }
}
