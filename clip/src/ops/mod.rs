//! The engine's tract operators, each with the substitution that puts it into a decluttered graph and the SIMD
//! kernels it runs: the f32 GEMM ([`dense`]), the int8 GEMM ([`dense_i8`]) and the fused int8 steps around it
//! ([`int8_ops`]), the attention cores ([`attention`]), layer norms ([`layer_norm`]) and the row softmax
//! ([`row_softmax`]). They build on `rewrite/` and `kernels/`, never on the loader.

pub(crate) mod attention;
pub(crate) mod dense;
pub mod dense_i8;
pub(crate) mod int8_ops;
pub(crate) mod layer_norm;
pub(crate) mod row_softmax;

use std::collections::HashMap;
use tract_onnx::prelude::*;

/// The packed weights of a plan's matmuls, by node name, for the plans of other batch sizes to share
/// ([`share_weights`]).
#[derive(Default)]
pub(crate) struct PackedByName {
    f32s: HashMap<String, dense::DenseF32>,
    i8s: HashMap<String, dense_i8::DenseI8>,
}

impl PackedByName {
    /// The matmuls of `model` (their operators hold the packed weights by reference: no copy).
    pub(crate) fn of(model: &TypedModel) -> Self {
        let mut found = Self::default();
        for node in model.nodes() {
            if let Some(op) = node.op_as::<dense::DenseF32>() {
                found.f32s.insert(node.name.clone(), op.clone());
            } else if let Some(op) = node.op_as::<dense_i8::DenseI8>() {
                found.i8s.insert(node.name.clone(), op.clone());
            }
        }
        found
    }
}

/// Points the matmuls of `model` at the packed weights of the same-named matmuls of `reference` where the two are
/// equal; returns how many. Why: each batch size is a plan of its own, built from the file again, and would
/// otherwise hold its own packed copy of every weight (350 MB for ViT-B/32 in f32); shared, a further plan costs
/// its activations only. Equality is checked value for value, so a plan whose graph came out different keeps its
/// own weights and stays right.
pub(crate) fn share_weights(model: &mut TypedModel, reference: &PackedByName) -> usize {
    let mut shared = 0;
    for node in model.nodes_mut() {
        let replacement: Option<Box<dyn TypedOp>> = if let Some(op) = node.op_as::<dense::DenseF32>() {
            reference.f32s.get(&node.name).and_then(|r| op.sharing(r)).map(|o| Box::new(o) as _)
        } else if let Some(op) = node.op_as::<dense_i8::DenseI8>() {
            reference.i8s.get(&node.name).and_then(|r| op.sharing(r)).map(|o| Box::new(o) as _)
        } else {
            None
        };
        if let Some(op) = replacement {
            node.op = op;
            shared += 1;
        }
    }
    shared
}

/// Tells each int8 matmul of `model`, a plan for `batch` images, where the images are among its rows, from the
/// same-named matmul of the plan for one image in `reference` (so each image is quantized with its own scale, as
/// alone); returns how many. An error naming the first matmul whose shapes do not show the batch axis.
pub(crate) fn assign_images(model: &mut TypedModel, reference: &PackedByName, batch: usize) -> Result<usize, String> {
    let mut assigned = 0;
    for node in model.nodes_mut() {
        let Some(op) = node.op_as::<dense_i8::DenseI8>() else { continue };
        let with = reference.i8s.get(&node.name).and_then(|one| op.for_batch(one, batch));
        let Some(with) = with else { return Err(format!("int8 matmul {}: no batch axis of {batch}", node.name)) };
        node.op = Box::new(with);
        assigned += 1;
    }
    Ok(assigned)
}

/// Where each matmul of `model` keeps its packed weights (an address per matmul; equal addresses, one copy).
pub(crate) fn packed_weight_addresses(model: &TypedModel) -> Vec<usize> {
    model
        .nodes()
        .iter()
        .filter_map(|n| {
            n.op_as::<dense::DenseF32>()
                .map(dense::DenseF32::weights_address)
                .or_else(|| n.op_as::<dense_i8::DenseI8>().map(dense_i8::DenseI8::weights_address))
        })
        .collect()
}
