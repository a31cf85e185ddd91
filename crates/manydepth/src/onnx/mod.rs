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

mod builder;
mod cost_volume;
mod networks;

use crate::error::{Error, Result};
use crate::model::{ManyDepth, PoseNet};
use builder::{Builder, Dim};
use onnx_protobuf::Message;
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
    strum::EnumIter,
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
    /// Its name on the command line.
    pub(crate) fn name(self) -> &'static str {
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
