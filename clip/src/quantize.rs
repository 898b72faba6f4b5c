//! [`quantize_file`] (`failrag-agent model quantize`): an ONNX image encoder rewritten with int8 weights for its matmuls.
//!
//! Each `MatMul(x, W)` whose `W` is a 2-D f32 initializer becomes
//!
//! ```text
//! s_x = max(max|x|, 1e-12) / 127                      (per tensor, computed at run time: "dynamic")
//! y   = Cast<f32>(MatMulInteger(Cast<i8>(Round(x / s_x)), W_q)) * (s_x * s_W)
//! ```
//!
//! with `W_q = round(W / s_W)` in int8 and one scale `s_W = max|W[:, j]| / 127` per output column (`/ 63` with 7-bit
//! weights, see [`QuantizeOptions`]). Both sides are
//! symmetric (zero point 0): tract then runs the product on its int8 kernels (AMX or VNNI where the CPU has them)
//! without the zero-point corrections that an asymmetric uint8 activation (`DynamicQuantizeLinear`) costs it, which
//! made onnxruntime's own `quantize_dynamic` output slower than f32 in tract (BENCHMARKS.md). Only standard ONNX
//! operators are used (opset ≥ 13), so the file still loads anywhere.
//!
//! The ViT patch embedding's `Conv` is first rewritten as the matmul the loader would make of it (patchify.rs:
//! reshape, transpose, `MatMul`, standard operators), then quantized like the rest: it is 2.6 % of the multiply-adds
//! and was the one f32 matmul left, 2 of 32 ms of the int8 ViT-B/32 pass on 2 threads (BENCHMARKS.md).
//!
//! A weight is traced back through the constant `Transpose` and row-`Split` nodes exporters put in front of it
//! (torch's dynamo exporter splits one `in_proj_weight` into q, k and v and transposes each) and through `Constant`
//! nodes; the nodes left unread then go. f16 or externally stored weights stay f32; the summary counts them.
//! The result is a different model: its SHA-256 differs, so an index must be built with it.

use crate::error::{ClipError, Result};
use crate::model_file::METADATA_KEY;
use crate::onnx::proto::{
    attr, default_domain, drop_unread_initializers, f32_values, int_attribute, node, read_names, tensor,
};
use prost::Message;
use std::collections::{HashMap, HashSet};
use std::path::Path;
use tract_onnx::pb::{tensor_proto::DataType, ModelProto, NodeProto, StringStringEntryProto, TensorProto};

/// The mark's value, which [`ModelInfo::quantization`](crate::ModelInfo::quantization) reports for such a file, for
/// weights of `weight_bits` (7: within ±63; 8: within ±127).
pub fn metadata_value(weight_bits: u8) -> String {
    format!("int8 weights per output column ({weight_bits}-bit range), int8 activations per tensor, symmetric, dynamic")
}

/// How [`quantize_file_with`] quantizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QuantizeOptions {
    /// 8 (the default): weights within ±127. 7: within ±63, which lets the agent's int8 kernel use `vpmaddubsw` on
    /// CPUs without VNNI (most industrial PCs), exactly, with fewer instructions per product (0.77–0.79×
    /// the ViT-B/32 pass on the CPUs of BENCHMARKS.md), at about 2.8× the embedding's error. Activations are 8-bit either way.
    pub weight_bits: u8,
}

impl Default for QuantizeOptions {
    fn default() -> Self {
        QuantizeOptions { weight_bits: 8 }
    }
}

/// What a rewrite did.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct QuantizeSummary {
    /// Patch-embedding convolutions first rewritten as the matmul the loader makes of them (patchify.rs), so that
    /// they are quantized like the other projections (counted in `matmuls` and `quantized` too).
    pub patch_embeddings: usize,
    /// MatMul nodes in the graph.
    pub matmuls: usize,
    /// MatMul nodes rewritten to int8.
    pub quantized: usize,
    /// MatMuls whose second input is computed at run time (attention products, weights reached through nodes).
    pub dynamic_operand: usize,
    /// MatMuls with a constant weight the rewrite does not handle (not 2-D, not f32, stored outside the file).
    pub unsupported_weight: usize,
    /// Weight bytes before and after.
    pub weight_bytes_f32: u64,
    pub weight_bytes_int8: u64,
}

/// Quantizes `W` (row-major `k × n`) per output column into ±`max` (at most 127): returns the int8 values and the
/// `n` scales.
fn quantize_columns(w: &[f32], k: usize, n: usize, max: f32) -> (Vec<i8>, Vec<f32>) {
    let mut scales = vec![0f32; n];
    for row in w.chunks_exact(n) {
        for (s, v) in scales.iter_mut().zip(row) {
            *s = s.max(v.abs());
        }
    }
    for s in &mut scales {
        // An all-zero column quantizes to zeros whatever the scale; 1 keeps the division finite.
        *s = if *s > 0.0 && s.is_finite() { *s / max } else { 1.0 };
    }
    let mut q = Vec::with_capacity(k * n);
    for row in w.chunks_exact(n) {
        q.extend(row.iter().zip(&scales).map(|(v, s)| (v / s).round().clamp(-max, max) as i8));
    }
    (q, scales)
}

/// Where a MatMul's second operand comes from.
enum Operand {
    /// A constant `k × n` f32 matrix, row-major: an initializer, a `Constant` node, or one of those through the
    /// 2-D `Transpose` and row `Split` nodes exporters put in front of weights.
    Weight(Vec<f32>, usize, usize),
    /// Computed at run time from the input (attention products).
    Dynamic,
    /// Constant, but not something the rewrite handles (not 2-D, not f32, stored outside the file).
    Unsupported,
}

fn int64_values(t: &TensorProto) -> Option<Vec<i64>> {
    if t.data_type != DataType::Int64 as i32 || t.data_location == Some(1) {
        return None;
    }
    if !t.raw_data.is_empty() {
        return t
            .raw_data
            .len()
            .is_multiple_of(8)
            .then(|| t.raw_data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect());
    }
    Some(t.int64_data.clone())
}

fn matrix(t: &TensorProto) -> Operand {
    match (t.dims.as_slice(), f32_values(t)) {
        ([k, c], Some(v)) if *k > 0 && *c > 0 => Operand::Weight(v, *k as usize, *c as usize),
        _ => Operand::Unsupported,
    }
}

/// The graph's constants and who produces each value, to trace a MatMul's weight back to its bytes.
struct Constants<'a> {
    initializers: HashMap<&'a str, &'a TensorProto>,
    producers: HashMap<&'a str, (&'a NodeProto, usize)>,
}

impl<'a> Constants<'a> {
    fn new(initializer: &'a [TensorProto], nodes: &'a [NodeProto]) -> Self {
        let initializers = initializer.iter().map(|t| (t.name.as_str(), t)).collect();
        let producers =
            nodes.iter().flat_map(|n| n.output.iter().enumerate().map(move |(i, o)| (o.as_str(), (n, i)))).collect();
        Self { initializers, producers }
    }

    fn resolve(&self, name: &str, depth: usize) -> Operand {
        if let Some(t) = self.initializers.get(name) {
            return matrix(t);
        }
        let Some(&(node, output)) = self.producers.get(name) else { return Operand::Dynamic };
        if depth > 4 || !default_domain(node) {
            return Operand::Dynamic;
        }
        match node.op_type.as_str() {
            "Constant" => match attr(node, "value").and_then(|a| a.t.as_ref()) {
                Some(t) => matrix(t),
                None => Operand::Unsupported,
            },
            "Transpose" if node.input.len() == 1 => {
                let perm = attr(node, "perm").map(|a| a.ints.as_slice()).unwrap_or(&[]);
                match self.resolve(&node.input[0], depth + 1) {
                    Operand::Weight(..) if !(perm.is_empty() || perm == [1, 0]) => Operand::Unsupported,
                    Operand::Weight(v, k, c) => {
                        let mut t = vec![0f32; v.len()];
                        for (r, row) in v.chunks_exact(c).enumerate() {
                            for (j, x) in row.iter().enumerate() {
                                t[j * k + r] = *x;
                            }
                        }
                        Operand::Weight(t, c, k)
                    }
                    other => other,
                }
            }
            "Split" if !node.input.is_empty() => {
                let axis = attr(node, "axis").map(|a| a.i).unwrap_or(0);
                let Operand::Weight(v, k, c) = self.resolve(&node.input[0], depth + 1) else {
                    return Operand::Dynamic;
                };
                if axis != 0 && axis != -2 {
                    return Operand::Unsupported;
                }
                // Row counts: the `split` input (opset ≥ 13), the `split` attribute (older), else equal parts
                // (`num_outputs`, opset 18, where the last part may be shorter).
                let sizes: Option<Vec<i64>> = match node.input.get(1).filter(|s| !s.is_empty()) {
                    Some(s) => self.initializers.get(s.as_str()).and_then(|t| int64_values(t)),
                    None => match attr(node, "split") {
                        Some(a) => Some(a.ints.clone()),
                        None => {
                            let parts = node.output.len().max(1);
                            let chunk = k.div_ceil(parts) as i64;
                            Some((0..parts as i64).map(|i| chunk.min(k as i64 - i * chunk).max(0)).collect())
                        }
                    },
                };
                // Checked sum: the sizes come from the file.
                let total = |s: &[i64]| s.iter().try_fold(0i64, |a, &x| if x < 0 { None } else { a.checked_add(x) });
                let Some(sizes) = sizes.filter(|s| total(s) == Some(k as i64)) else {
                    return Operand::Unsupported;
                };
                let (Some(&rows), start) = (sizes.get(output), sizes.iter().take(output).sum::<i64>() as usize) else {
                    return Operand::Unsupported;
                };
                let rows = rows as usize;
                if rows == 0 {
                    return Operand::Unsupported;
                }
                Operand::Weight(v[start * c..(start + rows) * c].to_vec(), rows, c)
            }
            _ => Operand::Dynamic,
        }
    }
}

/// Every value some node reads or the graph outputs (fields apart, so the initializers can change meanwhile).
/// Rewrites `model` in place; the error says why it cannot.
pub(crate) fn quantize_model(
    model: &mut ModelProto,
    options: &QuantizeOptions,
) -> std::result::Result<QuantizeSummary, String> {
    if model.metadata_props.iter().any(|p| p.key == METADATA_KEY) {
        return Err(format!("this model is already quantized ({METADATA_KEY} is set)"));
    }
    if !(2..=8).contains(&options.weight_bits) {
        return Err(format!("weights of {} bits: 2 to 8 can be written", options.weight_bits));
    }
    let weight_max = ((1u32 << (options.weight_bits - 1)) - 1) as f32;
    let opset = model
        .opset_import
        .iter()
        .filter(|o| o.domain.is_empty() || o.domain == "ai.onnx")
        .map(|o| o.version)
        .max()
        .unwrap_or(0);
    if opset < 13 {
        return Err(format!("the model's ONNX opset is {opset}; the int8 rewrite needs 13 or later"));
    }
    let patch_embeddings = crate::onnx::patchify::patchify(model, crate::model_file::DEFAULT_INPUT_SIZE.into());
    let graph = model.graph.as_mut().ok_or("the model has no graph")?;
    let is_matmul =
        |n: &NodeProto| n.op_type == "MatMul" && default_domain(n) && n.input.len() == 2 && n.output.len() == 1;
    let operands: Vec<Option<Operand>> = {
        let constants = Constants::new(&graph.initializer, &graph.node);
        graph.node.iter().map(|n| is_matmul(n).then(|| constants.resolve(&n.input[1], 0))).collect()
    };
    let mut taken: HashSet<String> = graph.node.iter().flat_map(|n| n.output.iter().cloned()).collect();
    taken.extend(graph.initializer.iter().map(|t| t.name.clone()));
    let mut fresh = |stem: &str| {
        let mut i = 0usize;
        loop {
            let name = format!("failrag_q/{stem}/{i}");
            if taken.insert(name.clone()) {
                return name;
            }
            i += 1;
        }
    };
    let mut summary = QuantizeSummary { patch_embeddings, ..QuantizeSummary::default() };
    let mut nodes = Vec::with_capacity(graph.node.len());
    let mut new_initializers = Vec::new();
    // Shared constants.
    let c127 = fresh("c127");
    let eps = fresh("eps");
    new_initializers.push(tensor(&c127, DataType::Float, vec![], 127f32.to_le_bytes().to_vec()));
    new_initializers.push(tensor(&eps, DataType::Float, vec![], 1e-12f32.to_le_bytes().to_vec()));
    for (n, operand) in std::mem::take(&mut graph.node).into_iter().zip(operands) {
        let Some(operand) = operand else {
            nodes.push(n);
            continue;
        };
        summary.matmuls += 1;
        let (values, k, c) = match operand {
            Operand::Weight(v, k, c) => (v, k, c),
            Operand::Dynamic | Operand::Unsupported => {
                if matches!(operand, Operand::Dynamic) {
                    summary.dynamic_operand += 1;
                } else {
                    summary.unsupported_weight += 1;
                }
                nodes.push(n);
                continue;
            }
        };
        let (q, scales) = quantize_columns(&values, k, c, weight_max);
        summary.quantized += 1;
        summary.weight_bytes_f32 += (values.len() * 4) as u64;
        summary.weight_bytes_int8 += (q.len() + scales.len() * 4) as u64;
        let wq = fresh("weight_int8");
        let ws = fresh("weight_scale");
        new_initializers.push(tensor(
            &wq,
            DataType::Int8,
            vec![k as i64, c as i64],
            q.iter().map(|&b| b as u8).collect(),
        ));
        new_initializers.push(tensor(
            &ws,
            DataType::Float,
            vec![c as i64],
            scales.iter().flat_map(|s| s.to_le_bytes()).collect(),
        ));
        let x = n.input[0].as_str();
        let [abs, amax, amax_eps, xs, xd, xr, xq, yi, yf, s] =
            ["abs", "amax", "amax_eps", "x_scale", "x_div", "x_round", "x_int8", "y_int32", "y_f32", "scale"]
                .map(&mut fresh);
        nodes.extend([
            node("Abs", &[x], &abs, vec![]),
            // No axes: the maximum over the whole tensor, the same in every opset.
            node("ReduceMax", &[&abs], &amax, vec![int_attribute("keepdims", 0)]),
            node("Max", &[&amax, &eps], &amax_eps, vec![]),
            node("Div", &[&amax_eps, &c127], &xs, vec![]),
            node("Div", &[x, &xs], &xd, vec![]),
            node("Round", &[&xd], &xr, vec![]),
            node("Cast", &[&xr], &xq, vec![int_attribute("to", DataType::Int8 as i64)]),
            node("MatMulInteger", &[&xq, &wq], &yi, vec![]),
            node("Cast", &[&yi], &yf, vec![int_attribute("to", DataType::Float as i64)]),
            node("Mul", &[&xs, &ws], &s, vec![]),
            NodeProto {
                op_type: "Mul".into(),
                name: n.name.clone(),
                input: vec![yf, s],
                output: n.output.clone(),
                ..Default::default()
            },
        ]);
    }
    graph.node = nodes;
    // Drop the nodes that only fed replaced weights (the exporters' Split and Transpose), then the f32 weights
    // nothing reads any more. ONNX nodes have no side effects, so an unread one can go.
    loop {
        let read: HashSet<String> = read_names(&graph.node, &graph.output).into_iter().map(str::to_owned).collect();
        let before = graph.node.len();
        graph.node.retain(|n| n.output.iter().any(|o| read.contains(o)));
        if graph.node.len() == before {
            break;
        }
    }
    drop_unread_initializers(graph);
    graph.initializer.extend(new_initializers);
    let value = metadata_value(options.weight_bits);
    model.metadata_props.push(StringStringEntryProto { key: METADATA_KEY.into(), value });
    Ok(summary)
}

/// [`quantize_file_with`] the default options (8-bit weights).
pub fn quantize_file(input: &Path, output: &Path) -> Result<QuantizeSummary> {
    quantize_file_with(input, output, &QuantizeOptions::default())
}

/// Reads `input`, rewrites it and writes `output` atomically (temporary file, fsync, rename).
pub fn quantize_file_with(input: &Path, output: &Path, options: &QuantizeOptions) -> Result<QuantizeSummary> {
    quantize_file_reporting(input, output, options, &mut |_| {})
}

/// The steps of [`quantize_file_reporting`], in order, for a progress bar.
pub const QUANTIZE_STEPS: [&str; 4] = ["reading", "rewriting the weights", "encoding", "writing"];

/// [`quantize_file_with`], calling `step` with each of [`QUANTIZE_STEPS`] as it starts.
pub fn quantize_file_reporting(
    input: &Path,
    output: &Path,
    options: &QuantizeOptions,
    step: &mut dyn FnMut(&'static str),
) -> Result<QuantizeSummary> {
    let refuse = |reason: String| ClipError::Quantize { path: input.to_path_buf(), reason };
    step(QUANTIZE_STEPS[0]);
    let bytes = std::fs::read(input).map_err(ClipError::io(input))?;
    let mut model = ModelProto::decode(bytes.as_slice()).map_err(|e| refuse(format!("not an ONNX model ({e})")))?;
    drop(bytes);
    step(QUANTIZE_STEPS[1]);
    let summary = quantize_model(&mut model, options).map_err(refuse)?;
    if summary.quantized == 0 {
        return Err(refuse(format!(
            "none of its {} MatMuls has a 2-D f32 weight stored in the file; nothing to quantize",
            summary.matmuls
        )));
    }
    step(QUANTIZE_STEPS[2]);
    let encoded = model.encode_to_vec();
    step(QUANTIZE_STEPS[3]);
    write_atomically(output, &encoded).map_err(ClipError::io(output))?;
    Ok(summary)
}

/// Temporary file beside the target, fsync, rename, fsync of the directory: a reader never sees half a model.
pub(crate) fn write_atomically(target: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model.onnx".into());
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, target)?;
        std::fs::File::open(&dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{attribute_proto::AttributeType, AttributeProto};

    #[test]
    fn column_scales_bound_the_rounding_error() {
        let (k, n) = (5, 3);
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1 * (1 + i % n) as f32).collect();
        let (q, s) = quantize_columns(&w, k, n, 127.0);
        for (i, (&v, &qi)) in w.iter().zip(&q).enumerate() {
            let scale = s[i % n];
            assert!((v - qi as f32 * scale).abs() <= scale / 2.0 + 1e-6, "entry {i}: {v} vs {} * {scale}", qi);
        }
        // The largest magnitude of each column maps to ±127.
        for j in 0..n {
            assert_eq!((0..k).map(|r| q[r * n + j].unsigned_abs()).max(), Some(127));
        }
    }

    #[test]
    fn weights_whose_dimensions_lie_are_left_alone() {
        let huge = TensorProto {
            dims: vec![1 << 40, 1 << 40],
            data_type: DataType::Float as i32,
            raw_data: vec![0; 16],
            ..Default::default()
        };
        assert_eq!(f32_values(&huge), None);
        let short = TensorProto {
            dims: vec![2, 3],
            data_type: DataType::Float as i32,
            raw_data: vec![0; 20],
            ..Default::default()
        };
        assert_eq!(f32_values(&short), None);
        let negative = TensorProto {
            dims: vec![-1, 4],
            data_type: DataType::Float as i32,
            float_data: vec![0.0; 4],
            ..Default::default()
        };
        assert_eq!(f32_values(&negative), None);
        let ok = TensorProto {
            dims: vec![1, 2],
            data_type: DataType::Float as i32,
            float_data: vec![1.5, -2.0],
            ..Default::default()
        };
        assert_eq!(f32_values(&ok), Some(vec![1.5, -2.0]));
    }

    fn f32_tensor(name: &str, dims: Vec<i64>, v: &[f32]) -> TensorProto {
        tensor(name, DataType::Float, dims, v.iter().flat_map(|x| x.to_le_bytes()).collect())
    }

    /// A weight the way torch's dynamo exporter hands it to attention: one `[3d, d]` tensor, split in rows, each
    /// part transposed; and one in a `Constant` node, split by an explicit `split` input.
    #[test]
    fn weights_behind_split_transpose_and_constant_nodes_are_traced_and_their_nodes_dropped() {
        let w: Vec<f32> = (0..12).map(|i| i as f32).collect(); // [6, 2]: rows (0,1) (2,3) … (10,11)
        let mut g = tract_onnx::pb::GraphProto {
            initializer: vec![
                f32_tensor("w", vec![6, 2], &w),
                tensor("sizes", DataType::Int64, vec![2], [4i64, 2].iter().flat_map(|x| x.to_le_bytes()).collect()),
            ],
            ..Default::default()
        };
        let mut split = node("Split", &["w"], "p0", vec![int_attribute("axis", 0), int_attribute("num_outputs", 3)]);
        split.output = vec!["p0".into(), "p1".into(), "p2".into()];
        let constant = NodeProto {
            op_type: "Constant".into(),
            output: vec!["c".into()],
            attribute: vec![AttributeProto {
                name: "value".into(),
                r#type: AttributeType::Tensor as i32,
                t: Some(f32_tensor("", vec![6, 2], &w)),
                ..Default::default()
            }],
            ..Default::default()
        };
        let mut split2 = node("Split", &["c", "sizes"], "s0", vec![]);
        split2.output = vec!["s0".into(), "s1".into()];
        g.node = vec![split, constant, split2];
        for i in 0..3 {
            g.node.push(node("Transpose", &[&format!("p{i}")], &format!("t{i}"), vec![]));
            g.node.push(node("MatMul", &["x", &format!("t{i}")], &format!("y{i}"), vec![]));
        }
        g.node.push(node("MatMul", &["x4", "s0"], "y3", vec![]));
        g.node.push(node("MatMul", &["x", "x"], "y4", vec![])); // both operands at run time
        {
            let c = Constants::new(&g.initializer, &g.node);
            let Operand::Weight(v, k, n) = c.resolve("t1", 0) else { panic!("t1 not traced") };
            assert_eq!((k, n, v), (2, 2, vec![4.0, 6.0, 5.0, 7.0]), "rows 2 and 3 of w, (4, 5) and (6, 7), transposed");
            let Operand::Weight(v, k, n) = c.resolve("s0", 0) else { panic!("s0 not traced") };
            assert_eq!((k, n), (4, 2));
            assert_eq!(v, w[..8].to_vec());
            assert!(matches!(c.resolve("x", 0), Operand::Dynamic));
        }
        g.output =
            (0..5).map(|i| tract_onnx::pb::ValueInfoProto { name: format!("y{i}"), ..Default::default() }).collect();
        let mut m = ModelProto {
            graph: Some(g),
            opset_import: vec![tract_onnx::pb::OperatorSetIdProto { domain: String::new(), version: 18 }],
            ..Default::default()
        };
        let summary = quantize_model(&mut m, &QuantizeOptions::default()).expect("quantizes");
        assert_eq!(
            (summary.matmuls, summary.quantized, summary.dynamic_operand, summary.unsupported_weight),
            (5, 4, 1, 0)
        );
        let g = m.graph.expect("graph");
        let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert!(!ops.iter().any(|o| matches!(*o, "Split" | "Transpose" | "Constant")), "dead nodes left: {ops:?}");
        assert_eq!(ops.iter().filter(|o| **o == "MatMulInteger").count(), 4);
        assert!(
            !g.initializer.iter().any(|t| t.name == "w" || t.name == "sizes"),
            "the f32 weight and the sizes are gone"
        );
    }

    #[test]
    fn split_sizes_that_overflow_or_go_negative_are_refused_not_a_panic() {
        let w = f32_tensor("w", vec![4, 1], &[1.0, 2.0, 3.0, 4.0]);
        for sizes in [[i64::MAX, i64::MAX], [-1, 5], [1, 2]] {
            let sz = tensor("sizes", DataType::Int64, vec![2], sizes.iter().flat_map(|x| x.to_le_bytes()).collect());
            let mut split = node("Split", &["w", "sizes"], "a", vec![]);
            split.output = vec!["a".into(), "b".into()];
            let (inits, nodes) = (vec![w.clone(), sz], vec![split]);
            let c = Constants::new(&inits, &nodes);
            assert!(matches!(c.resolve("b", 0), Operand::Unsupported), "sizes {sizes:?}");
        }
    }

    #[test]
    fn zero_column_stays_zero() {
        let (q, s) = quantize_columns(&[0.0, 1.0, 0.0, -2.0], 2, 2, 127.0);
        assert_eq!(q, vec![0, 64, 0, -127]);
        assert_eq!(s[0], 1.0);
    }
}
