//! The ONNX graph being built: named values, initializers, nodes and the graph's inputs and
//! outputs, written with onnx-protobuf.

use burn::tensor::Tensor;
use onnx_protobuf::attribute_proto::AttributeType;
pub(super) use onnx_protobuf::tensor_proto::DataType;
use onnx_protobuf::tensor_shape_proto::{dimension, Dimension};
use onnx_protobuf::{
    type_proto, AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};

use super::{OnnxExport, OnnxNetwork};
use crate::predict::to_vec;

/// A graph dimension.
#[derive(Debug, Clone)]
pub(super) enum Dim {
    Fixed(usize),
    Named(&'static str),
}

/// The cost volume's outputs in the graph.
pub(super) struct Volume {
    /// The confidence-masked volume `[B, D, h, w]`.
    pub(super) masked: String,
    /// The lowest-cost plane's disparity `[B, 1, h, w]`.
    pub(super) lowest_cost: String,
}

/// Builds one graph: nodes in order, weights as initialisers, names unique.
pub(super) struct Builder {
    pub(super) opset: i64,
    pub(super) batch: Dim,
    pub(super) nodes: Vec<NodeProto>,
    pub(super) initializers: Vec<TensorProto>,
    pub(super) inputs: Vec<ValueInfoProto>,
    pub(super) outputs: Vec<ValueInfoProto>,
    pub(super) next: usize,
}

pub(super) fn attr_int(name: &str, value: i64) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INT.into(),
        i: value,
        ..Default::default()
    }
}

pub(super) fn attr_ints(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::INTS.into(),
        ints: values.to_vec(),
        ..Default::default()
    }
}

pub(super) fn attr_float(name: &str, value: f32) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::FLOAT.into(),
        f: value,
        ..Default::default()
    }
}

pub(super) fn attr_string(name: &str, value: &str) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        type_: AttributeType::STRING.into(),
        s: value.as_bytes().to_vec(),
        ..Default::default()
    }
}

pub(super) fn value_info(name: &str, dims: Vec<Dim>) -> ValueInfoProto {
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
    pub(super) fn new(export: &OnnxExport) -> Self {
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

    pub(super) fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    pub(super) fn input(&mut self, name: &str, dims: Vec<Dim>) -> String {
        self.inputs.push(value_info(name, dims));
        name.to_string()
    }

    pub(super) fn image_input(&mut self, name: &str, h: usize, w: usize) -> String {
        let dims = vec![
            self.batch.clone(),
            Dim::Fixed(3),
            Dim::Fixed(h),
            Dim::Fixed(w),
        ];
        self.input(name, dims)
    }

    /// Names `value` as a graph output.
    pub(super) fn output(&mut self, name: &str, value: &str, dims: Vec<Dim>) {
        self.node_named("Identity", &[value], vec![], name);
        self.outputs.push(value_info(name, dims));
    }

    /// A float initialiser.
    pub(super) fn tensor(&mut self, name: &str, dims: &[usize], values: Vec<f32>) -> String {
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
    pub(super) fn param<const D: usize>(&mut self, name: &str, t: Tensor<D>) -> String {
        if !self.initializers.iter().any(|i| i.name == name) {
            let dims = t.dims();
            self.tensor(name, &dims, to_vec(t));
        }
        name.to_string()
    }

    /// A constant under a fresh name.
    pub(super) fn constant(&mut self, hint: &str, dims: &[usize], values: Vec<f32>) -> String {
        let name = self.fresh(hint);
        self.tensor(&name, dims, values)
    }

    pub(super) fn scalar(&mut self, value: f32) -> String {
        self.constant("c", &[], vec![value])
    }

    pub(super) fn int64s(&mut self, values: &[i64]) -> String {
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

    pub(super) fn node_named(
        &mut self,
        op: &str,
        inputs: &[&str],
        attrs: Vec<AttributeProto>,
        out: &str,
    ) {
        self.nodes.push(NodeProto {
            op_type: op.into(),
            name: out.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.into()],
            attribute: attrs,
            ..Default::default()
        });
    }

    pub(super) fn node(&mut self, op: &str, inputs: &[&str], attrs: Vec<AttributeProto>) -> String {
        let out = self.fresh(&op.to_ascii_lowercase());
        self.node_named(op, inputs, attrs, &out);
        out
    }

    pub(super) fn binary(&mut self, op: &str, a: &str, b: &str) -> String {
        self.node(op, &[a, b], vec![])
    }

    pub(super) fn with_scalar(&mut self, op: &str, a: &str, value: f32) -> String {
        let c = self.scalar(value);
        self.binary(op, a, &c)
    }

    pub(super) fn concat(&mut self, parts: &[&str], axis: i64) -> String {
        self.node("Concat", parts, vec![attr_int("axis", axis)])
    }

    pub(super) fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.int64s(shape);
        self.node("Reshape", &[x, &s], vec![])
    }

    pub(super) fn unsqueeze(&mut self, x: &str, axes: &[i64]) -> String {
        let a = self.int64s(axes);
        self.node("Unsqueeze", &[x, &a], vec![])
    }

    /// `x[..., start..end, ...]` along `axis`.
    pub(super) fn slice(&mut self, x: &str, axis: i64, start: i64, end: i64) -> String {
        let (s, e, a) = (
            self.int64s(&[start]),
            self.int64s(&[end]),
            self.int64s(&[axis]),
        );
        self.node("Slice", &[x, &s, &e, &a], vec![])
    }

    /// A reduction over `axes`: an input from the opset that made it one (ReduceSum 13, the
    /// others 18), an attribute before.
    pub(super) fn reduce(&mut self, op: &str, x: &str, axes: &[i64], keepdims: bool) -> String {
        let keep = attr_int("keepdims", keepdims as i64);
        let axes_are_input = self.opset >= if op == "ReduceSum" { 13 } else { 18 };
        if axes_are_input {
            let a = self.int64s(axes);
            self.node(op, &[x, &a], vec![keep])
        } else {
            self.node(op, &[x], vec![keep, attr_ints("axes", axes)])
        }
    }

    pub(super) fn finish(self, network: OnnxNetwork) -> ModelProto {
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
