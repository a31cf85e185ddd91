//! Self-supervised training.

pub mod options;
pub mod step;
pub mod tensorboard;
pub mod trainer;

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Gradients, Tensor};

use crate::checkpoint::{
    official_name, NetworkFile, DEPTH, ENCODER, MONO_DEPTH, MONO_ENCODER, POSE, POSE_ENCODER,
};
use step::TrainModels;

/// Collects the L2 norm of each parameter's gradient under its official name.
struct GradNorms<'a> {
    grads: &'a Gradients,
    net: NetworkFile,
    path: Vec<String>,
    out: BTreeMap<String, f64>,
}

impl ModuleVisitor for GradNorms<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(grad) = param.val().grad(self.grads) {
            let norm: f32 = grad.powi_scalar(2).sum().sqrt().into_scalar();
            let name = format!(
                "{}.{}",
                self.net.stem,
                official_name(&self.path.join("."), self.net)
            );
            self.out.insert(name, norm as f64);
        }
    }
}

/// The gradient norm of every trained parameter, keyed `network.official.key` (e.g.
/// `mono_encoder.encoder.conv1.weight`), as the published trainer's parameters are named.
pub fn grad_norms(models: &TrainModels, grads: &Gradients) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    let mut visit = |module: &dyn Fn(&mut GradNorms), net: NetworkFile| {
        let mut v = GradNorms {
            grads,
            net,
            path: vec![],
            out: BTreeMap::new(),
        };
        module(&mut v);
        out.extend(v.out);
    };
    visit(&|v| models.encoder.visit(v), ENCODER);
    visit(&|v| models.depth.visit(v), DEPTH);
    visit(&|v| models.pose.encoder.visit(v), POSE_ENCODER);
    visit(&|v| models.pose.decoder.visit(v), POSE);
    visit(&|v| models.mono.encoder.visit(v), MONO_ENCODER);
    visit(&|v| models.mono.decoder.visit(v), MONO_DEPTH);
    out
}
