//! Layer normalisation over the last axis with its scale and shift folded in, as one pass per row.
//!
//! Why: a ViT has two layer norms per layer (26 in ViT-B/32), each followed in the graph by a multiply and an add
//! for its learned scale and shift. tract runs the norm as a sum kernel, a subtract and an RMS-norm kernel per row,
//! dispatched through its pool, then the affine part as an op of its own: about 4 ms of a 2-thread ViT-B/32 pass on
//! the machine measured (`model bench --profile`) for 26 × 50 rows of 768 values. Here each row is three loops over
//! contiguous values with lane-wise sums (so the compiler vectorises them without reassociating a sum): the mean,
//! the variance about it, then `(x - mean) / sqrt(var + eps) * scale + shift`.
//!
//! [`substitute`] finds tract's `LayerNorm` over the last axis of an f32 tensor, and the `Mul` and `Add` of constants
//! along that axis after it when each is the only reader of the one before; anything else stays with tract.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::LayerNorm;

const LANES: usize = 16;

/// `(x - mean) / sqrt(var + eps) * scale + shift` over each row of the last axis.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNormAffine {
    eps: f32,
    scale: Option<Arc<Vec<f32>>>,
    shift: Option<Arc<Vec<f32>>>,
}

impl std::hash::Hash for LayerNormAffine {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        (self.eps.to_bits(), self.scale.as_ref().map(|s| s.len()), self.shift.as_ref().map(|s| s.len())).hash(state);
    }
}

impl Eq for LayerNormAffine {}

impl Op for LayerNormAffine {
    fn name(&self) -> StaticName {
        "LayerNormAffine".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("eps={} scale={} shift={}", self.eps, self.scale.is_some(), self.shift.is_some())])
    }

    op_as_typed_op!();
}

impl EvalOp for LayerNormAffine {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let dim = *input.shape().last().context("LayerNormAffine: a scalar")?;
        let mut x = input.into_tensor();
        if dim > 0 {
            let mut plain = x.try_as_plain_ram_mut()?;
            let data = plain.as_slice_mut::<f32>()?;
            ensure!(data.len() % dim == 0, "LayerNormAffine: {} values in rows of {dim}", data.len());
            for p in [&self.scale, &self.shift].into_iter().flatten() {
                ensure!(p.len() == dim, "LayerNormAffine: {} parameters for rows of {dim}", p.len());
            }
            let (scale, shift) = (self.scale.as_deref().map(Vec::as_slice), self.shift.as_deref().map(Vec::as_slice));
            for row in data.chunks_exact_mut(dim) {
                normalise(row, self.eps, scale, shift);
            }
        }
        Ok(tvec!(x.into_tvalue()))
    }
}

impl TypedOp for LayerNormAffine {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type(), "LayerNormAffine takes one f32 tensor");
        Ok(tvec!(inputs[0].without_value()))
    }

    as_op!();
}

/// One row in place.
fn normalise(row: &mut [f32], eps: f32, scale: Option<&[f32]>, shift: Option<&[f32]>) {
    let n = row.len();
    let mut sums = [0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (s, v) in sums.iter_mut().zip(c) {
            *s += v;
        }
    }
    let mean = (sums.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()) / n as f32;
    let mut squares = [0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (s, v) in squares.iter_mut().zip(c) {
            *s += (v - mean) * (v - mean);
        }
    }
    let rest: f32 = chunks.remainder().iter().map(|v| (v - mean) * (v - mean)).sum();
    let var = (squares.iter().sum::<f32>() + rest) / n as f32;
    let inv = 1.0 / (var + eps).sqrt();
    match (scale, shift) {
        (Some(s), Some(b)) => row.iter_mut().zip(s).zip(b).for_each(|((v, s), b)| *v = (*v - mean) * inv * s + b),
        (Some(s), None) => row.iter_mut().zip(s).for_each(|(v, s)| *v = (*v - mean) * inv * s),
        (None, Some(b)) => row.iter_mut().zip(b).for_each(|(v, b)| *v = (*v - mean) * inv + b),
        (None, None) => row.iter_mut().for_each(|v| *v = (*v - mean) * inv),
    }
}

/// The constant `node` (a binary op) takes beside `x`, as `dim` values along the last axis, if it is one.
fn per_feature(model: &TypedModel, node: &TypedNode, x: OutletId, dim: usize) -> TractResult<Option<Vec<f32>>> {
    let other = match node.inputs.as_slice() {
        [a, b] if *a == x => *b,
        [a, b] if *b == x => *a,
        _ => return Ok(None),
    };
    let Some(k) = model.outlet_fact(other)?.konst.clone() else { return Ok(None) };
    let only_last = k.shape().iter().rev().skip(1).all(|&d| d == 1);
    if k.datum_type() != f32::datum_type() || k.len() != dim || !only_last {
        return Ok(None);
    }
    if model.outlet_fact(node.id.into())?.shape != model.outlet_fact(x)?.shape {
        return Ok(None);
    }
    Ok(Some(k.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()))
}

/// The only node reading `outlet` (not a model output), if that node is the op `name`.
fn sole_reader_named(model: &TypedModel, outlet: OutletId, name: &str) -> TractResult<Option<usize>> {
    Ok(crate::rewrite::sole_reader(model, outlet)?.filter(|&n| model.node(n).op().name() == name))
}

/// Puts a [`LayerNormAffine`] in place of every last-axis f32 `LayerNorm` (and its scale and shift) in a decluttered
/// model; returns how many.
pub fn substitute(model: &mut TypedModel) -> TractResult<usize> {
    let mut done = 0;
    for id in model.eval_order()? {
        let Some(node) = model.nodes().get(id) else { continue };
        let Some(ln) = node.op_as::<LayerNorm>() else { continue };
        let fact = model.outlet_fact(node.inputs[0])?;
        let Some(dim) = fact.shape.last().and_then(|d| d.to_usize().ok()) else { continue };
        if fact.datum_type != f32::datum_type() || node.inputs.len() != 1 || ln.axis + 1 != fact.rank() {
            continue;
        }
        let Ok(eps) = ln.eps.cast_to_scalar::<f32>() else { continue };
        let mut last = id;
        let mut op = LayerNormAffine { eps, scale: None, shift: None };
        if let Some(mul) = sole_reader_named(model, OutletId::new(last, 0), "Mul")? {
            if let Some(scale) = per_feature(model, model.node(mul), OutletId::new(last, 0), dim)? {
                op.scale = Some(Arc::new(scale));
                last = mul;
            }
        }
        if let Some(add) = sole_reader_named(model, OutletId::new(last, 0), "Add")? {
            if let Some(shift) = per_feature(model, model.node(add), OutletId::new(last, 0), dim)? {
                op.shift = Some(Arc::new(shift));
                last = add;
            }
        }
        let name = format!("{}.layer_norm", model.node(last).name);
        crate::rewrite::substitute_node(model, &[node.inputs[0]], last, name, op)?;
        done += 1;
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_match_the_formula_in_f64() {
        for dim in [1usize, 15, 16, 17, 64, 768, 1000] {
            let x: Vec<f32> = (0..dim).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.13 + 3.0).collect();
            let scale: Vec<f32> = (0..dim).map(|i| 0.5 + i as f32 * 0.01).collect();
            let shift: Vec<f32> = (0..dim).map(|i| i as f32 * -0.02).collect();
            let mean = x.iter().map(|&v| v as f64).sum::<f64>() / dim as f64;
            let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / dim as f64;
            for (s, b) in
                [(None, None), (Some(&scale[..]), Some(&shift[..])), (Some(&scale[..]), None), (None, Some(&shift[..]))]
            {
                let mut row = x.clone();
                normalise(&mut row, 1e-5, s, b);
                for (i, (&got, &v)) in row.iter().zip(&x).enumerate() {
                    let mut want = (v as f64 - mean) / (var + 1e-5).sqrt();
                    want = want * s.map_or(1.0, |s| s[i] as f64) + b.map_or(0.0, |b| b[i] as f64);
                    assert!((got as f64 - want).abs() < 2e-5 * (1.0 + want.abs()), "dim {dim} [{i}]: {got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn the_op_agrees_with_tracts_layer_norm() {
        let (rows, dim) = (7usize, 70usize);
        let x: Vec<f32> = (0..rows * dim).map(|i| ((i * 53 % 89) as f32 - 44.0) * 0.2).collect();
        let t = Tensor::from_shape(&[1, rows, dim], &x).expect("tensor");
        let tracts = LayerNorm { axis: 2, eps: Arc::new(tensor0(1e-5f32)) };
        let ctx = EvalContext::out_of_plan();
        let theirs = tracts.eval(&ctx, tvec!(t.clone().into_tvalue())).expect("tract").remove(0).into_tensor();
        let ours = LayerNormAffine { eps: 1e-5, scale: None, shift: None };
        let ours = ours.eval(&ctx, tvec!(t.into_tvalue())).expect("ours").remove(0).into_tensor();
        let (a, b) =
            (ours.to_plain_array_view::<f32>().expect("f32"), theirs.to_plain_array_view::<f32>().expect("f32"));
        for (a, b) in a.iter().zip(b) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
    }
}
