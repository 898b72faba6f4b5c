//! Fused operators for the int8 files `model quantize` writes, so that tract runs each quantization step in one pass.
//!
//! `model quantize` writes standard ONNX only (the file must load anywhere): per weight matmul a prologue of seven
//! nodes that quantizes the activation (`Abs`, `ReduceMax`, `Max`, `Div`, `Div`, `Round`, `Cast`) and an epilogue of
//! three that rescales the int32 product (`Cast`, `Mul`, `Mul`), which the exporter's bias `Add` follows. tract runs
//! every one of them as its own pass over the activations; on a ViT-B/32 that was about a quarter of the int8 forward
//! pass (`model bench --profile`). When the agent loads a file that carries `model quantize`'s mark, [`fuse`] replaces
//! each such group by one node of the agent's own domain (the epilogue taking the bias in), and [`register`] teaches
//! tract-onnx those two operators. They do the same arithmetic in the same order as the nodes they replace (true
//! division, round half to even, the scale product before the multiply), so the fused plan computes what the file says.
//! A group that does not have exactly the shape `model quantize` writes is left as it is.

use crate::kernels::int8::symmetric_quantize;
use crate::onnx::proto::{attr, default_domain, f32_values};
use std::collections::{HashMap, HashSet};
use tract_onnx::pb::{tensor_proto::DataType, GraphProto, ModelProto, NodeProto, TensorProto};
use tract_onnx::tract_hir::internal::*;

/// The ONNX domain of the fused nodes (never written to a file: they exist only between [`fuse`] and tract's parser).
pub const DOMAIN: &str = "ai.failrag";
const QUANTIZE: &str = "FailragSymmetricQuantizeI8";
const DEQUANTIZE: &str = "FailragDequantizeI32";
/// A whole group, quantize → `MatMulInteger` → rescale (+ bias), run by the agent's kernel (dense_i8.rs).
const DENSE: &str = "FailragDenseI8";

/// How many groups [`fuse`] replaced.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Fused {
    pub quantize: usize,
    pub dequantize: usize,
}

/// Adds the two fused operators to a tract-onnx parser.
pub fn register(onnx: &mut tract_onnx::Onnx) {
    onnx.op_register.insert(QUANTIZE, |_, node| {
        let eps = node.attribute.iter().find(|a| a.name == "eps").map(|a| a.f).unwrap_or(1e-12);
        Ok((expand(SymmetricQuantize { eps_bits: eps.to_bits() }), vec![]))
    });
    onnx.op_register.insert(DEQUANTIZE, |_, _| Ok((expand(DequantizeI32), vec![])));
    onnx.op_register.insert(DENSE, |_, node| {
        let eps = node.attribute.iter().find(|a| a.name == "eps").map(|a| a.f).unwrap_or(1e-12);
        Ok((expand(DenseI8Node { eps_bits: eps.to_bits() }), vec![]))
    });
}

/// After [`fuse`]: replaces each fused quantize → `MatMulInteger` → rescale whose weight is an int8 `k × n`
/// initializer by one node that the agent's int8 kernel runs (dense_i8.rs); a quantize node left with no reader goes
/// too. Returns how many matmuls it replaced.
pub fn fuse_dense(model: &mut ModelProto) -> usize {
    let Some(graph) = model.graph.as_mut() else { return 0 };
    let (replace, remove) = {
        let wiring = Wiring::new(graph);
        let nodes = graph.node.as_slice();
        let mut replace: HashMap<usize, NodeProto> = HashMap::new();
        let mut remove: HashSet<usize> = HashSet::new();
        // Per quantize node, how many reads of its outputs the replaced groups took away.
        let mut reads_gone: HashMap<usize, usize> = HashMap::new();
        for (i, rescale) in nodes.iter().enumerate() {
            let Some(group) = dense_group(&wiring, nodes, rescale) else { continue };
            let (matmul_i, quantize_i, node) = group;
            replace.insert(i, node);
            remove.insert(matmul_i);
            *reads_gone.entry(quantize_i).or_default() += 2;
        }
        for (q_i, gone) in reads_gone {
            let reads: usize =
                nodes[q_i].output.iter().map(|o| wiring.readers.get(o.as_str()).map_or(0, |r| r.0)).sum();
            if reads == gone {
                remove.insert(q_i);
            }
        }
        (replace, remove)
    };
    let replaced = replace.len();
    rebuild(graph, replace, &remove);
    replaced
}

/// The group a fused rescale node ends, if its product is a `MatMulInteger` of a fused quantize's output and an int8
/// `k × n` initializer: (the matmul's index, the quantize's index, the node for the whole group).
fn dense_group(wiring: &Wiring, nodes: &[NodeProto], rescale: &NodeProto) -> Option<(usize, usize, NodeProto)> {
    if rescale.op_type != DEQUANTIZE || rescale.domain != DOMAIN || !(3..=4).contains(&rescale.input.len()) {
        return None;
    }
    let (matmul_i, matmul) = wiring.sole(nodes, rescale.input.first()?, "MatMulInteger")?;
    let [xq, wq] = matmul.input.as_slice() else { return None };
    let quantize_i = *wiring.producer.get(xq.as_str())?;
    let quantize = &nodes[quantize_i];
    if quantize.op_type != QUANTIZE
        || quantize.domain != DOMAIN
        || quantize.output.first() != Some(xq)
        || quantize.output.get(1) != rescale.input.get(1)
    {
        return None;
    }
    let w = wiring.constants.get(wq.as_str())?;
    if w.data_type != DataType::Int8 as i32 || w.dims.len() != 2 || !w.external_data.is_empty() {
        return None;
    }
    let mut input = vec![quantize.input.first()?.clone(), wq.clone()];
    input.extend(rescale.input[2..].iter().cloned());
    let node = NodeProto {
        op_type: DENSE.into(),
        domain: DOMAIN.into(),
        name: format!("{}.dense_i8", rescale.output.first()?),
        input,
        output: rescale.output.clone(),
        attribute: quantize.attribute.clone(),
        ..Default::default()
    };
    Some((matmul_i, quantize_i, node))
}

/// The parsed form of a [`DENSE`] node: typed, it becomes a [`DenseI8`](crate::ops::dense_i8::DenseI8) holding the
/// packed weight (its inputs other than the activation must be constants).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
struct DenseI8Node {
    eps_bits: u32,
}

impl Expansion for DenseI8Node {
    fn name(&self) -> StaticName {
        DENSE.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        if inputs.len() != 3 && inputs.len() != 4 {
            bail!("{DENSE} takes 3 or 4 inputs, got {}", inputs.len());
        }
        check_output_arity(outputs, 1)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[1].datum_type, i8::datum_type())?;
        s.equals(&inputs[1].rank, 2)?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].rank, &outputs[0].rank)?;
        s.given_2(&inputs[0].shape, &inputs[1].shape, move |s, x, w| {
            let mut out = x.clone();
            if let (Some(last), Some(n)) = (out.last_mut(), w.get(1)) {
                *last = n.clone();
            }
            s.equals(&outputs[0].shape, out)
        })?;
        Ok(())
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        let konst = |i: usize| -> TractResult<Arc<Tensor>> {
            model.outlet_fact(inputs[i])?.konst.clone().with_context(|| format!("{DENSE}: input {i} is not a constant"))
        };
        let (wq, ws) = (konst(1)?, konst(2)?);
        let bias = if inputs.len() > 3 { Some(konst(3)?) } else { None };
        let shape = model.outlet_fact(inputs[0])?.shape.as_concrete().map(|s| s.to_vec());
        let shape = shape.with_context(|| format!("{DENSE}: the activation's shape is not concrete"))?;
        let eps = f32::from_bits(self.eps_bits);
        let op = crate::ops::dense_i8::DenseI8::new(&wq, &ws, bias.as_deref(), eps, &shape)?;
        model.wire_node(prefix, op, &[inputs[0]])
    }
}

/// The graph's nodes with the names they produce and read.
struct Wiring<'a> {
    producer: HashMap<&'a str, usize>,
    /// How many times a name is read, and the last node reading it (`usize::MAX` for a graph output).
    readers: HashMap<&'a str, (usize, usize)>,
    constants: HashMap<&'a str, &'a TensorProto>,
}

impl<'a> Wiring<'a> {
    fn new(graph: &'a GraphProto) -> Self {
        let mut producer = HashMap::new();
        let mut readers: HashMap<&str, (usize, usize)> = HashMap::new();
        let mut read = |name: &'a str, by: usize| {
            let r = readers.entry(name).or_default();
            *r = (r.0 + 1, by);
        };
        for (i, n) in graph.node.iter().enumerate() {
            for o in &n.output {
                producer.insert(o.as_str(), i);
            }
            for input in &n.input {
                read(input.as_str(), i);
            }
        }
        for o in &graph.output {
            read(o.name.as_str(), usize::MAX);
        }
        let constants = graph.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
        Wiring { producer, readers, constants }
    }

    /// The node that makes `name`, if it has this operator type and its output is read only once.
    fn sole(&self, nodes: &'a [NodeProto], name: &str, op: &str) -> Option<(usize, &'a NodeProto)> {
        let i = *self.producer.get(name)?;
        let n = &nodes[i];
        (n.op_type == op && default_domain(n) && self.read_once(name)).then_some((i, n))
    }

    fn read_once(&self, name: &str) -> bool {
        self.readers.get(name).is_some_and(|r| r.0 == 1)
    }

    /// The one node reading `name`, if it is read once, by a node of this operator type.
    fn sole_reader(&self, nodes: &'a [NodeProto], name: &str, op: &str) -> Option<(usize, &'a NodeProto)> {
        let &(count, i) = self.readers.get(name)?;
        let n = nodes.get(i)?;
        (count == 1 && n.op_type == op && default_domain(n)).then_some((i, n))
    }

    fn scalar(&self, name: &str) -> Option<f32> {
        match f32_values(self.constants.get(name)?)?.as_slice() {
            [v] => Some(*v),
            _ => None,
        }
    }
}

/// A group of nodes [`fuse`] replaces: the fused node, the position it takes (the group's last node, where all its
/// inputs exist) and the other positions it empties.
struct Group {
    node: NodeProto,
    at: usize,
    removed: Vec<usize>,
}

/// Replaces `model quantize`'s prologues and epilogues by fused nodes (see the module). Nodes keep their order.
pub fn fuse(model: &mut ModelProto) -> Fused {
    let mut fused = Fused::default();
    let Some(graph) = model.graph.as_mut() else { return fused };
    let (replace, remove) = {
        let wiring = Wiring::new(graph);
        let nodes = graph.node.as_slice();
        let mut replace: HashMap<usize, NodeProto> = HashMap::new();
        let mut remove: HashSet<usize> = HashSet::new();
        for i in 0..nodes.len() {
            let Some(group) = prologue(&wiring, nodes, i).or_else(|| epilogue(&wiring, nodes, i)) else { continue };
            // A node already taken by another group stays there.
            let free = |j: &usize| !remove.contains(j) && !replace.contains_key(j);
            if !free(&group.at) || !group.removed.iter().all(free) {
                continue;
            }
            if group.node.op_type == QUANTIZE {
                fused.quantize += 1;
            } else {
                fused.dequantize += 1;
            }
            remove.extend(group.removed);
            replace.insert(group.at, group.node);
        }
        (replace, remove)
    };
    rebuild(graph, replace, &remove);
    fused
}

/// The graph's nodes in their order, those at `remove` dropped and those at a key of `replace` replaced.
fn rebuild(graph: &mut GraphProto, mut replace: HashMap<usize, NodeProto>, remove: &HashSet<usize>) {
    graph.node = std::mem::take(&mut graph.node)
        .into_iter()
        .enumerate()
        .filter(|(i, _)| !remove.contains(i))
        .map(|(i, n)| replace.remove(&i).unwrap_or(n))
        .collect();
}

/// The prologue ending at node `i`: `x_q = Cast<i8>(Round(x / s))`, `s = Max(ReduceMax(Abs(x)), eps) / 127`.
fn prologue(wiring: &Wiring, nodes: &[NodeProto], i: usize) -> Option<Group> {
    let cast = &nodes[i];
    if cast.op_type != "Cast" || attr(cast, "to").map(|a| a.i) != Some(DataType::Int8 as i64) || cast.input.len() != 1 {
        return None;
    }
    let (round_i, round) = wiring.sole(nodes, &cast.input[0], "Round")?;
    let (div_i, div) = wiring.sole(nodes, round.input.first()?, "Div")?;
    let (x, s) = (div.input.first()?, div.input.get(1)?);
    // s is read here and by the epilogues: not `sole`.
    let scale_i = *wiring.producer.get(s.as_str())?;
    let scale = &nodes[scale_i];
    if scale.op_type != "Div" || wiring.scalar(scale.input.get(1)?) != Some(127.0) {
        return None;
    }
    let (max_i, max) = wiring.sole(nodes, scale.input.first()?, "Max")?;
    let eps = wiring.scalar(max.input.get(1)?)?;
    let (reduce_i, reduce) = wiring.sole(nodes, max.input.first()?, "ReduceMax")?;
    if attr(reduce, "keepdims").map(|a| a.i) != Some(0) || reduce.input.len() != 1 || attr(reduce, "axes").is_some() {
        return None;
    }
    let (abs_i, abs) = wiring.sole(nodes, reduce.input.first()?, "Abs")?;
    if abs.input.first() != Some(x) {
        return None;
    }
    let node = NodeProto {
        op_type: QUANTIZE.into(),
        domain: DOMAIN.into(),
        name: format!("{}.fused", cast.output.first()?),
        input: vec![x.clone()],
        output: vec![cast.output.first()?.clone(), s.clone()],
        attribute: vec![tract_onnx::pb::AttributeProto {
            name: "eps".into(),
            r#type: tract_onnx::pb::attribute_proto::AttributeType::Float as i32,
            f: eps,
            ..Default::default()
        }],
        ..Default::default()
    };
    Some(Group { node, at: i, removed: vec![round_i, div_i, scale_i, max_i, reduce_i, abs_i] })
}

/// The epilogue ending at node `i`: `y = Cast<f32>(acc) * (s * w_scale)`, and the bias the graph adds to y right
/// after, if any (then the group ends at that `Add`).
fn epilogue(wiring: &Wiring, nodes: &[NodeProto], i: usize) -> Option<Group> {
    let mul = &nodes[i];
    if mul.op_type != "Mul" || !default_domain(mul) || mul.input.len() != 2 {
        return None;
    }
    let (yf_i, yf) = wiring.sole(nodes, &mul.input[0], "Cast")?;
    if attr(yf, "to").map(|a| a.i) != Some(DataType::Float as i64) || yf.input.len() != 1 {
        return None;
    }
    let acc = yf.input.first()?;
    if nodes.get(*wiring.producer.get(acc.as_str())?)?.op_type != "MatMulInteger" {
        return None;
    }
    let (s_i, s) = wiring.sole(nodes, &mul.input[1], "Mul")?;
    let w_scale = wiring.constants.get(s.input.get(1)?.as_str())?;
    if w_scale.dims.len() != 1 || f32_values(w_scale).is_none() {
        return None;
    }
    let y = mul.output.first()?;
    let bias = wiring.sole_reader(nodes, y, "Add").and_then(|(add_i, add)| {
        let other = match add.input.as_slice() {
            [a, b] if a == y => b,
            [a, b] if b == y => a,
            _ => return None,
        };
        let b = wiring.constants.get(other.as_str())?;
        (b.dims == w_scale.dims && f32_values(b).is_some()).then_some((add_i, add, other))
    });
    let mut input = vec![acc.clone(), s.input.first()?.clone(), s.input.get(1)?.clone()];
    let mut group = Group { node: NodeProto::default(), at: i, removed: vec![yf_i, s_i] };
    let mut output = mul.output.clone();
    if let Some((add_i, add, b)) = bias {
        input.push(b.clone());
        group.removed.push(i);
        group.at = add_i;
        output = add.output.clone();
    }
    group.node = NodeProto {
        op_type: DEQUANTIZE.into(),
        domain: DOMAIN.into(),
        name: format!("{}.fused", output.first()?),
        input,
        output,
        ..Default::default()
    };
    Some(group)
}

/// `x ↦ (Cast<i8>(Round(x / s)), s)` with `s = max(max|x|, eps) / 127`: the prologue as one inference-time op.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
struct SymmetricQuantize {
    eps_bits: u32,
}

impl Expansion for SymmetricQuantize {
    fn name(&self) -> StaticName {
        QUANTIZE.into()
    }

    fn nboutputs(&self) -> TractResult<usize> {
        Ok(2)
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        check_input_arity(inputs, 1)?;
        check_output_arity(outputs, 2)?;
        s.equals(&inputs[0].datum_type, f32::datum_type())?;
        s.equals(&inputs[0].shape, &outputs[0].shape)?;
        s.equals(&outputs[0].datum_type, i8::datum_type())?;
        s.equals(&outputs[1].datum_type, f32::datum_type())?;
        s.equals(&outputs[1].rank, 0)?;
        Ok(())
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        model.wire_node(prefix, SymmetricQuantizeI8 { eps_bits: self.eps_bits }, &[inputs[0]])
    }
}

/// The typed op of [`SymmetricQuantize`].
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct SymmetricQuantizeI8 {
    eps_bits: u32,
}

impl Op for SymmetricQuantizeI8 {
    fn name(&self) -> StaticName {
        QUANTIZE.into()
    }

    op_as_typed_op!();
}

impl EvalOp for SymmetricQuantizeI8 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let x = input.cast_to::<f32>()?;
        let plain = x.try_as_plain_ram()?;
        let x_values = plain.as_slice::<f32>()?;
        // SAFETY: i8 has no invalid bit patterns, and `symmetric_quantize` writes every element before it is read.
        let mut q = unsafe { Tensor::uninitialized_dt(i8::datum_type(), input.shape())? };
        let scale = {
            let mut q_plain = q.try_as_plain_ram_mut()?;
            symmetric_quantize(x_values, f32::from_bits(self.eps_bits), q_plain.as_slice_mut::<i8>()?)
        };
        Ok(tvec!(q.into_tvalue(), tensor0(scale).into_tvalue()))
    }
}

impl TypedOp for SymmetricQuantizeI8 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type(), "{QUANTIZE} takes one f32 tensor");
        Ok(tvec!(i8::fact(inputs[0].shape.clone()), f32::fact([0usize; 0])))
    }

    as_op!();
}

/// `(acc, s, w_scale[, bias]) ↦ Cast<f32>(acc) * (s * w_scale) [+ bias]` along the last axis: the epilogue as one op.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct DequantizeI32;

impl Expansion for DequantizeI32 {
    fn name(&self) -> StaticName {
        DEQUANTIZE.into()
    }

    fn rules<'r, 'p: 'r, 's: 'r>(
        &'s self,
        s: &mut Solver<'r>,
        inputs: &'p [TensorProxy],
        outputs: &'p [TensorProxy],
    ) -> InferenceResult {
        if inputs.len() != 3 && inputs.len() != 4 {
            bail!("{DEQUANTIZE} takes 3 or 4 inputs, got {}", inputs.len());
        }
        check_output_arity(outputs, 1)?;
        if let Some(bias) = inputs.get(3) {
            s.equals(&bias.datum_type, f32::datum_type())?;
            s.equals(&bias.rank, 1)?;
        }
        s.equals(&inputs[0].datum_type, i32::datum_type())?;
        s.equals(&inputs[1].datum_type, f32::datum_type())?;
        s.equals(&inputs[2].datum_type, f32::datum_type())?;
        s.equals(&inputs[1].rank, 0)?;
        s.equals(&inputs[2].rank, 1)?;
        s.equals(&inputs[0].shape, &outputs[0].shape)?;
        s.equals(&outputs[0].datum_type, f32::datum_type())?;
        Ok(())
    }

    fn wire(&self, prefix: &str, model: &mut TypedModel, inputs: &[OutletId]) -> TractResult<TVec<OutletId>> {
        model.wire_node(prefix, DequantizeI32, inputs)
    }
}

impl Op for DequantizeI32 {
    fn name(&self) -> StaticName {
        DEQUANTIZE.into()
    }

    op_as_typed_op!();
}

impl EvalOp for DequantizeI32 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(inputs.len() == 3 || inputs.len() == 4, "{DEQUANTIZE} takes 3 or 4 inputs");
        let bias = inputs.get(3).cloned();
        let (acc, s, w_scale) = (inputs[0].clone(), inputs[1].clone(), inputs[2].clone());
        let acc = acc.cast_to::<i32>()?;
        let s = *s.try_as_plain_ram()?.as_slice::<f32>()?.first().context("empty activation scale")?;
        let w_plain = w_scale.try_as_plain_ram()?;
        let w = w_plain.as_slice::<f32>()?;
        let cols = *acc.shape().last().context("scalar accumulator")?;
        ensure!(cols == w.len() && cols > 0, "{DEQUANTIZE}: {} column scales for {cols} columns", w.len());
        // The product of the two scales first, as the file's Mul(s, w_scale) does.
        let scales: Vec<f32> = w.iter().map(|w| s * w).collect();
        let bias_plain = bias.as_ref().map(|b| b.try_as_plain_ram()).transpose()?;
        let bias = match &bias_plain {
            Some(b) => b.as_slice::<f32>()?,
            None => &[][..],
        };
        ensure!(bias.is_empty() || bias.len() == cols, "{DEQUANTIZE}: {} biases for {cols} columns", bias.len());
        // SAFETY: f32 has no invalid bit patterns, and the loop below writes every element before it is read.
        let mut out = unsafe { Tensor::uninitialized_dt(f32::datum_type(), acc.shape())? };
        {
            let acc_plain = acc.try_as_plain_ram()?;
            let mut out_plain = out.try_as_plain_ram_mut()?;
            let rows = acc_plain.as_slice::<i32>()?.chunks_exact(cols);
            for (o, a) in out_plain.as_slice_mut::<f32>()?.chunks_exact_mut(cols).zip(rows) {
                if bias.is_empty() {
                    for ((o, a), s) in o.iter_mut().zip(a).zip(&scales) {
                        *o = *a as f32 * s;
                    }
                } else {
                    for (((o, a), s), b) in o.iter_mut().zip(a).zip(&scales).zip(bias) {
                        *o = *a as f32 * s + b;
                    }
                }
            }
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for DequantizeI32 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            (3..=4).contains(&inputs.len()) && inputs[0].datum_type == i32::datum_type(),
            "{DEQUANTIZE} takes an i32 product"
        );
        Ok(tvec!(f32::fact(inputs[0].shape.clone())))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{GraphProto, ValueInfoProto};

    #[test]
    fn quantization_matches_the_onnx_formula_ties_to_even_included() {
        for len in [1usize, 15, 16, 17, 50, 768] {
            let x: Vec<f32> = (0..len).map(|i| ((i * 41 % 97) as f32 - 48.0) * 0.173).collect();
            let mut q = vec![0i8; len];
            let s = symmetric_quantize(&x, 1e-12, &mut q);
            let amax = x.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
            assert_eq!(s, amax / 127.0);
            for (v, q) in x.iter().zip(&q) {
                assert_eq!(*q, (v / s).round_ties_even() as i8, "len {len}: {v}");
            }
            assert!(q.iter().any(|q| q.abs() == 127), "the largest magnitude maps to ±127");
        }
        // x / s = ±0.5, ±1.5, ±2.5 exactly: ties go to the even neighbour.
        let x = [0.5f32, 1.5, 2.5, -0.5, -1.5, -2.5, 127.0];
        let mut q = [0i8; 7];
        assert_eq!(symmetric_quantize(&x, 1e-12, &mut q), 1.0);
        assert_eq!(q, [0, 2, 2, 0, -2, -2, 127]);
        // All zeros: the eps floor keeps the scale finite and everything 0.
        let mut q = [5i8; 20];
        assert_eq!(symmetric_quantize(&[0.0; 20], 1e-12, &mut q), 1e-12 / 127.0);
        assert_eq!(q, [0; 20]);
        let mut q = [5i8; 3];
        assert!(symmetric_quantize(&[1.0, f32::NAN, 2.0], 1e-12, &mut q).is_nan());
        assert_eq!(q, [0; 3]);
        let mut q = [5i8; 3];
        assert_eq!(symmetric_quantize(&[1.0, f32::NEG_INFINITY, 2.0], 1e-12, &mut q), f32::INFINITY);
        assert_eq!(q, [0; 3]);
    }

    fn node(op: &str, inputs: &[&str], outputs: &[&str], attribute: Vec<tract_onnx::pb::AttributeProto>) -> NodeProto {
        NodeProto {
            op_type: op.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            attribute,
            ..Default::default()
        }
    }

    fn int(name: &str, i: i64) -> tract_onnx::pb::AttributeProto {
        tract_onnx::pb::AttributeProto { name: name.into(), i, ..Default::default() }
    }

    fn scalar(name: &str, v: f32) -> TensorProto {
        TensorProto {
            name: name.into(),
            data_type: DataType::Float as i32,
            raw_data: v.to_le_bytes().to_vec(),
            ..Default::default()
        }
    }

    /// The prologue and epilogue `model quantize` writes for one matmul, reading `x`, writing `y`.
    fn written(extra_reader_of_abs: bool, bias: bool) -> ModelProto {
        let mut nodes = vec![
            node("Abs", &["x"], &["abs"], vec![]),
            node("ReduceMax", &["abs"], &["amax"], vec![int("keepdims", 0)]),
            node("Max", &["amax", "eps"], &["amax_eps"], vec![]),
            node("Div", &["amax_eps", "c127"], &["xs"], vec![]),
            node("Div", &["x", "xs"], &["xd"], vec![]),
            node("Round", &["xd"], &["xr"], vec![]),
            node("Cast", &["xr"], &["xq"], vec![int("to", DataType::Int8 as i64)]),
            node("MatMulInteger", &["xq", "wq"], &["yi"], vec![]),
            node("Cast", &["yi"], &["yf"], vec![int("to", DataType::Float as i64)]),
            node("Mul", &["xs", "ws"], &["s"], vec![]),
            node("Mul", &["yf", "s"], &["y"], vec![]),
        ];
        if extra_reader_of_abs {
            nodes.push(node("Neg", &["abs"], &["other"], vec![]));
        }
        let vector = |name: &str| TensorProto {
            name: name.into(),
            data_type: DataType::Float as i32,
            dims: vec![2],
            raw_data: [1f32, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        };
        let (ws, b) = (vector("ws"), vector("b"));
        if bias {
            nodes.push(node("Add", &["b", "y"], &["z"], vec![]));
        }
        ModelProto {
            graph: Some(GraphProto {
                node: nodes,
                initializer: vec![scalar("eps", 1e-12), scalar("c127", 127.0), ws, b],
                output: vec![ValueInfoProto { name: if bias { "z" } else { "y" }.into(), ..Default::default() }],
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    /// The agent's int8 node (dense_i8.rs) against tract running the same group as `MatMulInteger` between the
    /// fused quantize and rescale: the same values, bit for bit, for a weight with every int8 value.
    #[test]
    fn the_agents_int8_matmul_computes_what_tracts_matmul_integer_computes() {
        use tract_onnx::prelude::*;
        if crate::ops::dense_i8::isa().is_none() {
            eprintln!("no int8 kernel for this CPU: the group stays with tract, nothing to compare");
            return;
        }
        let (rows, k, n) = (50usize, 97usize, 70usize);
        // Every int8 value (the i16 kernel), and the 7-bit range `model quantize` writes (the u8 kernel).
        for weight_value in [|i: usize| (i * 73 % 256) as u8, |i: usize| ((i * 73 % 127) as i8 - 63) as u8] {
            let mut model = written(false, true);
            let graph = model.graph.as_mut().expect("graph");
            graph.initializer.retain(|t| t.name != "ws" && t.name != "b");
            let floats = |name: &str, v: Vec<f32>| TensorProto {
                name: name.into(),
                data_type: DataType::Float as i32,
                dims: vec![v.len() as i64],
                raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                ..Default::default()
            };
            graph.initializer.push(floats("ws", (0..n).map(|c| 0.002 + c as f32 * 3e-5).collect()));
            graph.initializer.push(floats("b", (0..n).map(|c| (c as f32 - 30.0) * 0.07).collect()));
            graph.initializer.push(TensorProto {
                name: "wq".into(),
                data_type: DataType::Int8 as i32,
                dims: vec![k as i64, n as i64],
                raw_data: (0..k * n).map(weight_value).collect(),
                ..Default::default()
            });
            use tract_onnx::pb::{
                tensor_shape_proto::dimension::Value as Dim, type_proto, TensorShapeProto, TypeProto,
            };
            let dim = |d: usize| tract_onnx::pb::tensor_shape_proto::Dimension {
                value: Some(Dim::DimValue(d as i64)),
                ..Default::default()
            };
            let tensor_type = type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(TensorShapeProto { dim: vec![dim(1), dim(rows), dim(k)] }),
            };
            graph.input = vec![ValueInfoProto {
                name: "x".into(),
                r#type: Some(TypeProto {
                    value: Some(type_proto::Value::TensorType(tensor_type)),
                    ..Default::default()
                }),
                ..Default::default()
            }];
            fuse(&mut model);
            let mut dense = model.clone();
            assert_eq!(fuse_dense(&mut dense), 1);
            let ops: Vec<&str> = dense.graph.as_ref().expect("graph").node.iter().map(|n| n.op_type.as_str()).collect();
            assert_eq!(ops, [DENSE], "the quantize node, read by nothing else, goes too");

            let run = |proto: &ModelProto, x: &[f32]| -> Vec<f32> {
                let mut onnx = tract_onnx::onnx();
                register(&mut onnx);
                let plan = onnx
                    .model_for_proto_model(proto)
                    .expect("parses")
                    .with_input_fact(0, f32::fact([1, rows, k]).into())
                    .expect("input")
                    .into_optimized()
                    .expect("optimises")
                    .into_runnable()
                    .expect("plan");
                let input = Tensor::from_shape(&[1, rows, k], x).expect("tensor");
                let out = plan.run(tvec!(input.into())).expect("runs");
                out[0].to_plain_array_view::<f32>().expect("f32").iter().copied().collect()
            };
            for seed in [1usize, 7, 29] {
                let x: Vec<f32> = (0..rows * k).map(|i| ((i * seed * 37 % 1009) as f32 - 504.0) * 0.0137).collect();
                let (theirs, ours) = (run(&model, &x), run(&dense, &x));
                assert_eq!(theirs.len(), rows * n);
                for (i, (t, o)) in theirs.iter().zip(&ours).enumerate() {
                    assert_eq!(t.to_bits(), o.to_bits(), "seed {seed}, value {i}: tract {t}, agent {o}");
                }
            }
        }
    }

    #[test]
    fn the_written_groups_become_one_node_each_and_anything_else_stays() {
        let mut model = written(false, false);
        assert_eq!(fuse(&mut model), Fused { quantize: 1, dequantize: 1 });
        let ops: Vec<&str> = model.graph.as_ref().expect("graph").node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, [QUANTIZE, "MatMulInteger", DEQUANTIZE]);
        let nodes = &model.graph.as_ref().expect("graph").node;
        assert_eq!(
            (nodes[0].input.as_slice(), nodes[0].output.as_slice()),
            (&["x".to_string()][..], &["xq".to_string(), "xs".to_string()][..])
        );
        assert_eq!(nodes[2].input, ["yi", "xs", "ws"]);
        assert_eq!(nodes[2].output, ["y"]);

        // An intermediate value read by something else: that prologue is left as written (the epilogue still fuses).
        let mut model = written(true, false);
        assert_eq!(fuse(&mut model), Fused { quantize: 0, dequantize: 1 });
        assert!(model.graph.as_ref().expect("graph").node.iter().any(|n| n.op_type == "Abs"));

        // Malformed nodes (a Round with no input, a Div with one) are not a pattern, and not a panic either.
        let mut model = written(false, false);
        let graph = model.graph.as_mut().expect("graph");
        graph.node[5].input.clear();
        graph.node[3].input.truncate(1);
        assert_eq!(fuse(&mut model), Fused { quantize: 0, dequantize: 1 });

        // The bias added right after goes into the epilogue, whichever side of the Add it is on.
        let mut model = written(false, true);
        assert_eq!(fuse(&mut model), Fused { quantize: 1, dequantize: 1 });
        let nodes = &model.graph.as_ref().expect("graph").node;
        assert_eq!(
            nodes.iter().map(|n| n.op_type.as_str()).collect::<Vec<_>>(),
            [QUANTIZE, "MatMulInteger", DEQUANTIZE]
        );
        assert_eq!(nodes[2].input, ["yi", "xs", "ws", "b"]);
        assert_eq!(nodes[2].output, ["z"]);
    }
}

/// Against the bundled fixture encoder and its `model quantize` copy.
#[cfg(test)]
mod file_tests {
    fn fixture_model() -> std::path::PathBuf {
        std::path::PathBuf::from(
            std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_else(|| env!("CARGO_MANIFEST_DIR").into()),
        )
        .join("../tests/fixtures/models/clip-vit-tiny-untrained-random-init.onnx")
    }

    fn cosine(a: &[f32], b: &[f32]) -> f32 {
        let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
        dot / (a.iter().map(|x| x * x).sum::<f32>().sqrt() * b.iter().map(|x| x * x).sum::<f32>().sqrt())
    }

    /// The agent runs an int8 file with its quantization steps fused (int8_ops.rs): the same result as tract running
    /// the file's standard ONNX nodes one by one, and every prologue and epilogue found.
    #[test]
    fn fused_int8_steps_compute_what_the_file_says() {
        use tract_onnx::prelude::*;
        let tmp = tempfile::tempdir().expect("tmp");
        let out = tmp.path().join("q.onnx");
        let summary = crate::quantize_file(&fixture_model(), &out).expect("quantizes");

        let mut proto = tract_onnx::onnx().proto_model_for_path(&out).expect("reads");
        let fused = super::fuse(&mut proto);
        assert_eq!((fused.quantize, fused.dequantize), (summary.quantized, summary.quantized), "every group fused");
        let graph = proto.graph.as_ref().expect("graph");
        for gone in ["Abs", "ReduceMax", "Round", "Cast"] {
            assert!(graph.node.iter().all(|n| n.op_type != gone), "{gone} left after fusing");
        }
        assert_eq!(graph.node.iter().filter(|n| n.domain == super::DOMAIN).count(), 2 * summary.quantized);

        let agent = crate::ClipEncoder::load(&out).expect("loads fused");
        let rewrites = agent.info().rewrites;
        if crate::ops::dense_i8::isa().is_some() {
            assert_eq!(rewrites.agent_int8_matmuls, summary.quantized, "every int8 matmul on the agent's kernel");
        }
        assert_eq!(
            (rewrites.int8_quantize_fused, rewrites.int8_dequantize_fused),
            (summary.quantized, summary.quantized),
            "`model info` says so"
        );
        let side = agent.info().input_size as usize;
        let input: Vec<f32> = (0..3 * side * side).map(|i| ((i * 31 % 211) as f32 - 105.0) / 60.0).collect();
        let fused_out = agent.run_preprocessed(input.clone()).expect("runs");

        let plain = tract_onnx::onnx()
            .with_ignore_value_info(true)
            .model_for_path(&out)
            .expect("parses")
            .with_input_fact(0, f32::fact([1, 3, side, side]).into())
            .expect("input")
            .into_optimized()
            .expect("optimises")
            .into_runnable()
            .expect("plan");
        let tensor = Tensor::from_shape(&[1, 3, side, side], &input).expect("tensor");
        let unfused = plain.run(tvec!(tensor.into())).expect("runs unfused");
        let unfused: Vec<f32> = unfused[0].to_plain_array_view::<f32>().expect("f32").iter().copied().collect();
        assert_eq!(fused_out.len(), unfused.len());
        let cos = cosine(&fused_out, &unfused);
        let worst = fused_out.iter().zip(&unfused).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let scale = unfused.iter().map(|v| v.abs()).fold(0f32, f32::max);
        eprintln!("fused vs unfused: cosine {cos:.8}, max abs difference {worst:.3e} (largest value {scale:.3e})");
        // tract turns x / s into x * (1 / s), which rounds a rare activation to the neighbouring int8 value.
        assert!(cos > 0.99999, "cosine {cos}");
        assert!(worst <= 1e-3 * scale, "max abs difference {worst}");
    }
}
