//! The networks as ONNX nodes: the ResNet encoders (BatchNormalization kept for the runtimes to
//! fold), the matching encoder's stem and stages, the depth decoder and the pose network.

use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::Tensor;

use super::builder::{attr_float, attr_int, attr_ints, attr_string, Builder, Dim};
use crate::geometry::DepthRange;
use crate::model::batch_norm::BatchNorm;
use crate::model::depth_decoder::{Conv3x3, DepthDecoder};
use crate::model::matching_encoder::ResnetEncoderMatching;
use crate::model::resnet::{Block, ResNet, Stage};
use crate::model::PoseNet;

impl Builder {
    pub(super) fn normalize(&mut self, image: &str) -> String {
        let x = self.with_scalar("Sub", image, 0.45);
        self.with_scalar("Div", &x, 0.225)
    }

    pub(super) fn conv(&mut self, x: &str, conv: &Conv2d, path: &str) -> String {
        self.conv_with(
            x,
            conv.weight.val(),
            conv.bias.as_ref().map(|b| b.val()),
            conv,
            path,
        )
    }

    /// `conv`'s options with these weights.
    pub(super) fn conv_with(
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

    pub(super) fn batch_norm(&mut self, x: &str, bn: &BatchNorm, path: &str) -> String {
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

    pub(super) fn conv_bn(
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

    pub(super) fn max_pool(&mut self, x: &str) -> String {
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

    pub(super) fn block(&mut self, x: &str, block: &Block, path: &str) -> String {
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

    pub(super) fn stage(&mut self, x: &str, stage: &Stage, path: &str) -> String {
        stage.iter().enumerate().fold(x.to_string(), |x, (i, b)| {
            self.block(&x, b, &format!("{path}.{i}"))
        })
    }

    /// A published `ResnetEncoder` on a normalised image: its five feature maps.
    pub(super) fn resnet(&mut self, x: &str, net: &ResNet, path: &str) -> [String; 5] {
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
    pub(super) fn matching_stem(
        &mut self,
        image: &str,
        enc: &ResnetEncoderMatching,
    ) -> (String, String) {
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
    pub(super) fn matching_stages(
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
    pub(super) fn conv3x3(&mut self, x: &str, c: &Conv3x3, path: &str) -> String {
        let pads = self.int64s(&[0, 0, 1, 1, 0, 0, 1, 1]);
        let padded = self.node("Pad", &[x, &pads], vec![attr_string("mode", "reflect")]);
        self.conv(&padded, &c.conv, path)
    }

    /// The depth decoder's full-resolution sigmoid disparity.
    pub(super) fn decoder(
        &mut self,
        features: &[String; 5],
        dec: &DepthDecoder,
        path: &str,
    ) -> String {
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
    pub(super) fn disparity_outputs(&mut self, disp: &str, h: usize, w: usize) {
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
    pub(super) fn pose(&mut self, source: &str, target: &str, net: &PoseNet) -> String {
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
    pub(super) fn inverse_transform(&mut self, axisangle: &str, translation: &str) -> String {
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
}
