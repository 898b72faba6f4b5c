//! The graph surgery every substituted operator uses: putting one node in place of a pattern, finding the sole
//! reader of an output, and folding a QuickGELU into the matmul before it ([`quick_gelu`]). It knows no operator:
//! the operators (`ops/`) call it, and a matmul operator opts into the QuickGELU fold through [`ActivatedMatmul`].

pub(crate) mod quick_gelu;

pub(crate) use quick_gelu::{fuse_quick_gelus, ActivatedMatmul};
use tract_onnx::prelude::*;

/// Rewires `model` so that what read `last`'s output reads `op` of `inputs` instead, `op` named `name`; the nodes
/// it replaces are left for tract's pruning. The one graph rewrite of every operator the agent substitutes.
pub(crate) fn substitute_node(
    model: &mut TypedModel,
    inputs: &[OutletId],
    last: usize,
    name: String,
    op: impl Into<Box<dyn TypedOp>>,
) -> TractResult<()> {
    let mut patch = TypedModelPatch::default();
    let wired: TVec<OutletId> = inputs.iter().map(|i| patch.tap_model(model, *i)).collect::<TractResult<_>>()?;
    let y = patch.wire_node(name, op, &wired)?[0];
    patch.shunt_outside(model, OutletId::new(last, 0), y)?;
    patch.apply(model)
}

/// The only node reading `outlet`, if there is one and `outlet` is not a model output.
pub(crate) fn sole_reader(model: &TypedModel, outlet: OutletId) -> TractResult<Option<usize>> {
    let readers = &model.node(outlet.node).outputs[outlet.slot].successors;
    Ok(match readers.as_slice() {
        [only] if !model.output_outlets()?.contains(&outlet) => Some(only.node),
        _ => None,
    })
}
