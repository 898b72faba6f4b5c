//! QuickGELU (`y · sigmoid(α y)`, three nodes after the MLP's first matmul) folded into the matmul before it.

use super::substitute_node;
use crate::kernels::activation::Activation;
use tract_onnx::prelude::*;

/// A matmul operator of the agent's, which can apply an activation to each value it writes.
pub(crate) trait ActivatedMatmul: TypedOp + Clone {
    fn activation(&self) -> Activation;
    fn then(&self, activation: Activation) -> Self;
}

/// Folds `Mul(y, Sigmoid(Mul(y, α)))` after a matmul of type `T` into it (the three nodes read nothing else and
/// nothing else reads them but the last).
pub(crate) fn fuse_quick_gelus<T: ActivatedMatmul>(model: &mut TypedModel) -> TractResult<usize> {
    let denses: Vec<usize> = model.nodes().iter().filter(|n| n.op_is::<T>()).map(|n| n.id).collect();
    let mut fused = 0;
    for id in denses {
        let Some((alpha, last)) = quick_gelu_after(model, id)? else { continue };
        let node = model.node(id);
        let Some(op) = node.op_as::<T>() else { continue };
        if op.activation() != Activation::None {
            continue;
        }
        let op = op.then(Activation::QuickGelu { alpha_bits: alpha.to_bits() });
        let (input, name) = (node.inputs[0], format!("{}.quick_gelu", node.name));
        substitute_node(model, &[input], last, name, op)?;
        fused += 1;
    }
    Ok(fused)
}

/// `(α, the last Mul)` if the output of node `id` goes only into a QuickGELU.
fn quick_gelu_after(model: &TypedModel, id: usize) -> TractResult<Option<(f32, usize)>> {
    let y = OutletId::new(id, 0);
    let outputs = model.output_outlets()?;
    let readers = &model.node(id).outputs[0].successors;
    if readers.len() != 2 || outputs.contains(&y) {
        return Ok(None);
    }
    let fact = model.outlet_fact(y)?;
    let alike = |node: usize| -> TractResult<bool> {
        let f = model.outlet_fact(OutletId::new(node, 0))?;
        Ok(f.shape == fact.shape && f.datum_type == f32::datum_type() && !outputs.iter().any(|o| o.node == node))
    };
    for (scale, last) in [(readers[0].node, readers[1].node), (readers[1].node, readers[0].node)] {
        let (scale, last) = (model.node(scale), model.node(last));
        if scale.op().name() != "Mul" || last.op().name() != "Mul" || scale.inputs.len() != 2 || last.inputs.len() != 2
        {
            continue;
        }
        let Some(alpha) = scalar_beside(model, scale, y)? else { continue };
        let [sigmoid] = scale.outputs[0].successors.as_slice() else { continue };
        let sigmoid = model.node(sigmoid.node);
        let to_last = matches!(sigmoid.outputs[0].successors.as_slice(), [only] if only.node == last.id);
        if sigmoid.op().name() != "Sigmoid"
            || !to_last
            || !last.inputs.contains(&y)
            || !last.inputs.contains(&OutletId::new(sigmoid.id, 0))
        {
            continue;
        }
        if alike(scale.id)? && alike(sigmoid.id)? && alike(last.id)? {
            return Ok(Some((alpha, last.id)));
        }
    }
    Ok(None)
}

/// The f32 scalar constant that `node` (a binary op) takes beside `x`.
fn scalar_beside(model: &TypedModel, node: &TypedNode, x: OutletId) -> TractResult<Option<f32>> {
    let other = match (node.inputs[0] == x, node.inputs[1] == x) {
        (true, false) => node.inputs[1],
        (false, true) => node.inputs[0],
        _ => return Ok(None),
    };
    let Some(k) = &model.outlet_fact(other)?.konst else { return Ok(None) };
    if k.datum_type() != f32::datum_type() || k.len() != 1 {
        return Ok(None);
    }
    Ok(k.try_as_plain_ram()?.as_slice::<f32>()?.first().copied())
}
