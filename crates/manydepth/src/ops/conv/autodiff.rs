//! The op on autodiff tensors: the forward pass recorded with its backward (training only).

use burn::backend::autodiff::checkpoint::{base::Checkpointer, strategy::CheckpointStrategy};
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};

use super::*;

#[derive(Debug)]
struct ConvOpBackward;

impl<B: ConvBackend> Backward<B, 3> for ConvOpBackward {
    /// Input, weight, window, and the activation with the output it gave (its gradient
    /// comes from the output).
    type State = (
        NodeId,
        NodeId,
        ConvWindow,
        Activation,
        Option<FloatTensor<B>>,
    );

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight, node_bias] = ops.parents;
        let (x, weight, window, activation, output) = ops.state;
        let grad = grads.consume::<B>(&ops.node);
        let grad = match output {
            Some(output) => B::activation_backward(output, grad, activation),
            None => grad,
        };
        let x: FloatTensor<B> = checkpointer.retrieve_node_output(x);
        let weight: FloatTensor<B> = checkpointer.retrieve_node_output(weight);
        if let Some(node) = node_x {
            let grad_x = B::conv_x_backward(x.clone(), weight.clone(), grad.clone(), window);
            grads.register::<B>(node.id, grad_x);
        }
        if let Some(node) = node_weight {
            grads.register::<B>(
                node.id,
                B::conv_weight_backward(x, weight, grad.clone(), window),
            );
        }
        if let Some(node) = node_bias {
            grads.register::<B>(node.id, B::conv_bias_backward(grad));
        }
    }
}

impl<B: ConvBackend, C: CheckpointStrategy> ConvBackend for Autodiff<B, C> {
    fn conv(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        window: ConvWindow,
        activation: Activation,
    ) -> FloatTensor<Self> {
        let nodes = [x.node(), weight.node(), bias.node()];
        match ConvOpBackward
            .prepare::<C>(nodes)
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let (x_id, weight_id) = (prep.checkpoint(&x), prep.checkpoint(&weight));
                let out = B::conv(
                    x.into_primitive(),
                    weight.into_primitive(),
                    bias.into_primitive(),
                    window,
                    activation,
                );
                let output = (activation != Activation::Identity).then(|| out.clone());
                prep.finish((x_id, weight_id, window, activation, output), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
                window,
                activation,
            )),
        }
    }
}
