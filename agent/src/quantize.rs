//! `failrag-agent model quantize`: an ONNX image encoder rewritten with int8 weights for its matmuls.
//!
//! Each `MatMul(x, W)` whose `W` is a 2-D f32 initializer becomes
//!
//! ```text
//! s_x = max(max|x|, 1e-12) / 127                      (per tensor, computed at run time: "dynamic")
//! y   = Cast<f32>(MatMulInteger(Cast<i8>(Round(x / s_x)), W_q)) * (s_x * s_W)
//! ```
//!
//! with `W_q = round(W / s_W)` in int8 and one scale `s_W = max|W[:, j]| / 127` per output column. Both sides are
//! symmetric (zero point 0): tract then runs the product on its int8 kernels (AMX or VNNI where the CPU has them)
//! without the zero-point corrections that an asymmetric uint8 activation (`DynamicQuantizeLinear`) costs it, which
//! made onnxruntime's own `quantize_dynamic` output slower than f32 in tract (BENCHMARKS.md). Only standard ONNX
//! operators are used (opset ≥ 13), so the file still loads anywhere.
//!
//! Weights that reach a matmul through other nodes (torch's dynamo exporter splits and transposes the attention
//! projections at run time) and f16 or externally stored weights are left in f32; the summary counts them.
//! The result is a different model: its SHA-256 differs, so an index must be built with it.

use anyhow::{bail, Context, Result};
use prost::Message;
use std::collections::{HashMap, HashSet};
use std::path::Path;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, ModelProto, NodeProto, StringStringEntryProto, TensorProto,
};

/// Written into the model's `metadata_props` so `model info` and people can tell a quantized file.
pub const METADATA_KEY: &str = "failrag.quantization";
pub const METADATA_VALUE: &str = "int8 weights per output column, int8 activations per tensor, symmetric, dynamic";

/// What a rewrite did.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct QuantizeSummary {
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

fn f32_values(t: &TensorProto) -> Option<Vec<f32>> {
    if t.data_type != DataType::Float as i32 || t.data_location == Some(1) {
        return None;
    }
    // Checked: the dimensions come from the file.
    let n = t.dims.iter().try_fold(1usize, |n, &d| n.checked_mul(usize::try_from(d).ok()?))?;
    if !t.raw_data.is_empty() {
        if Some(t.raw_data.len()) != n.checked_mul(4) {
            return None;
        }
        return Some(t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect());
    }
    (t.float_data.len() == n).then(|| t.float_data.clone())
}

fn tensor(name: &str, data_type: DataType, dims: Vec<i64>, raw: Vec<u8>) -> TensorProto {
    TensorProto { name: name.to_string(), data_type: data_type as i32, dims, raw_data: raw, ..Default::default() }
}

fn node(op: &str, inputs: &[&str], output: &str, attribute: Vec<AttributeProto>) -> NodeProto {
    NodeProto {
        op_type: op.to_string(),
        name: format!("{output}_node"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        attribute,
        ..Default::default()
    }
}

fn int_attr(name: &str, value: i64) -> AttributeProto {
    AttributeProto { name: name.to_string(), r#type: AttributeType::Int as i32, i: value, ..Default::default() }
}

/// Quantizes `W` (row-major `k × n`) per output column: returns the int8 values and the `n` scales.
fn quantize_columns(w: &[f32], k: usize, n: usize) -> (Vec<i8>, Vec<f32>) {
    let mut scales = vec![0f32; n];
    for row in w.chunks_exact(n) {
        for (s, v) in scales.iter_mut().zip(row) {
            *s = s.max(v.abs());
        }
    }
    for s in &mut scales {
        // An all-zero column quantizes to zeros whatever the scale; 1 keeps the division finite.
        *s = if *s > 0.0 && s.is_finite() { *s / 127.0 } else { 1.0 };
    }
    let mut q = Vec::with_capacity(k * n);
    for row in w.chunks_exact(n) {
        q.extend(row.iter().zip(&scales).map(|(v, s)| (v / s).round().clamp(-127.0, 127.0) as i8));
    }
    (q, scales)
}

/// Rewrites `model` in place.
pub fn quantize_model(model: &mut ModelProto) -> Result<QuantizeSummary> {
    if model.metadata_props.iter().any(|p| p.key == METADATA_KEY) {
        bail!("this model is already quantized ({METADATA_KEY} is set)");
    }
    let opset = model.opset_import.iter().filter(|o| o.domain.is_empty() || o.domain == "ai.onnx").map(|o| o.version).max().unwrap_or(0);
    if opset < 13 {
        bail!("the model's ONNX opset is {opset}; the int8 rewrite needs 13 or later");
    }
    let graph = model.graph.as_mut().context("the model has no graph")?;
    let initializers: HashMap<String, usize> = graph.initializer.iter().enumerate().map(|(i, t)| (t.name.clone(), i)).collect();
    let mut taken: HashSet<String> = graph.node.iter().flat_map(|n| n.output.iter().cloned()).collect();
    taken.extend(initializers.keys().cloned());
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
    let mut summary = QuantizeSummary::default();
    let mut nodes = Vec::with_capacity(graph.node.len());
    let mut new_initializers = Vec::new();
    // Shared constants.
    let c127 = fresh("c127");
    let eps = fresh("eps");
    new_initializers.push(tensor(&c127, DataType::Float, vec![], 127f32.to_le_bytes().to_vec()));
    new_initializers.push(tensor(&eps, DataType::Float, vec![], 1e-12f32.to_le_bytes().to_vec()));
    for n in std::mem::take(&mut graph.node) {
        if n.op_type != "MatMul" || !(n.domain.is_empty() || n.domain == "ai.onnx") || n.input.len() != 2 || n.output.len() != 1 {
            nodes.push(n);
            continue;
        }
        summary.matmuls += 1;
        let Some(&wi) = initializers.get(&n.input[1]) else {
            summary.dynamic_operand += 1;
            nodes.push(n);
            continue;
        };
        let w = &graph.initializer[wi];
        let values = match (w.dims.as_slice(), f32_values(w)) {
            ([k, c], Some(v)) if *k > 0 && *c > 0 => v,
            _ => {
                summary.unsupported_weight += 1;
                nodes.push(n);
                continue;
            }
        };
        let (k, c) = (w.dims[0] as usize, w.dims[1] as usize);
        let (q, scales) = quantize_columns(&values, k, c);
        summary.quantized += 1;
        summary.weight_bytes_f32 += (values.len() * 4) as u64;
        summary.weight_bytes_int8 += (q.len() + scales.len() * 4) as u64;
        let wq = fresh("weight_int8");
        let ws = fresh("weight_scale");
        new_initializers.push(tensor(&wq, DataType::Int8, vec![k as i64, c as i64], q.iter().map(|&b| b as u8).collect()));
        new_initializers.push(tensor(&ws, DataType::Float, vec![c as i64], scales.iter().flat_map(|s| s.to_le_bytes()).collect()));
        let x = n.input[0].as_str();
        let [abs, amax, amax_eps, xs, xd, xr, xq, yi, yf, s] =
            ["abs", "amax", "amax_eps", "x_scale", "x_div", "x_round", "x_int8", "y_int32", "y_f32", "scale"].map(&mut fresh);
        nodes.extend([
            node("Abs", &[x], &abs, vec![]),
            // No axes: the maximum over the whole tensor, the same in every opset.
            node("ReduceMax", &[&abs], &amax, vec![int_attr("keepdims", 0)]),
            node("Max", &[&amax, &eps], &amax_eps, vec![]),
            node("Div", &[&amax_eps, &c127], &xs, vec![]),
            node("Div", &[x, &xs], &xd, vec![]),
            node("Round", &[&xd], &xr, vec![]),
            node("Cast", &[&xr], &xq, vec![int_attr("to", DataType::Int8 as i64)]),
            node("MatMulInteger", &[&xq, &wq], &yi, vec![]),
            node("Cast", &[&yi], &yf, vec![int_attr("to", DataType::Float as i64)]),
            node("Mul", &[&xs, &ws], &s, vec![]),
            NodeProto { op_type: "Mul".into(), name: n.name.clone(), input: vec![yf, s], output: n.output.clone(), ..Default::default() },
        ]);
    }
    graph.node = nodes;
    // Drop the f32 weights nothing reads any more.
    let used: HashSet<&str> = graph.node.iter().flat_map(|n| n.input.iter().map(String::as_str)).chain(graph.output.iter().map(|o| o.name.as_str())).collect();
    let (kept, dropped): (Vec<TensorProto>, Vec<TensorProto>) =
        std::mem::take(&mut graph.initializer).into_iter().partition(|t| used.contains(t.name.as_str()));
    // Files of IR version < 4 also list every initializer among the graph's inputs; a dropped one must go there too,
    // or it would become an input the encoder asks for.
    let dropped: HashSet<String> = dropped.into_iter().map(|t| t.name).collect();
    graph.input.retain(|i| !dropped.contains(&i.name));
    graph.initializer = kept;
    graph.initializer.extend(new_initializers);
    model.metadata_props.push(StringStringEntryProto { key: METADATA_KEY.into(), value: METADATA_VALUE.into() });
    Ok(summary)
}

/// Reads `input`, rewrites it and writes `output` atomically (temporary file, fsync, rename).
pub fn quantize_file(input: &Path, output: &Path) -> Result<QuantizeSummary> {
    let bytes = std::fs::read(input).with_context(|| format!("reading {}", input.display()))?;
    let mut model = ModelProto::decode(bytes.as_slice()).with_context(|| format!("{} is not an ONNX model", input.display()))?;
    drop(bytes);
    let summary = quantize_model(&mut model).with_context(|| format!("quantizing {}", input.display()))?;
    if summary.quantized == 0 {
        bail!(
            "{}: none of its {} MatMuls has a 2-D f32 weight stored in the file; nothing to quantize",
            input.display(),
            summary.matmuls
        );
    }
    let encoded = model.encode_to_vec();
    write_atomically(output, &encoded).with_context(|| format!("writing {}", output.display()))?;
    Ok(summary)
}

/// Temporary file beside the target, fsync, rename, fsync of the directory: a reader never sees half a model.
fn write_atomically(target: &Path, bytes: &[u8]) -> std::io::Result<()> {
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

    #[test]
    fn column_scales_bound_the_rounding_error() {
        let (k, n) = (5, 3);
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1 * (1 + i % n) as f32).collect();
        let (q, s) = quantize_columns(&w, k, n);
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
        let huge = TensorProto { dims: vec![1 << 40, 1 << 40], data_type: DataType::Float as i32, raw_data: vec![0; 16], ..Default::default() };
        assert_eq!(f32_values(&huge), None);
        let short = TensorProto { dims: vec![2, 3], data_type: DataType::Float as i32, raw_data: vec![0; 20], ..Default::default() };
        assert_eq!(f32_values(&short), None);
        let negative = TensorProto { dims: vec![-1, 4], data_type: DataType::Float as i32, float_data: vec![0.0; 4], ..Default::default() };
        assert_eq!(f32_values(&negative), None);
        let ok = TensorProto { dims: vec![1, 2], data_type: DataType::Float as i32, float_data: vec![1.5, -2.0], ..Default::default() };
        assert_eq!(f32_values(&ok), Some(vec![1.5, -2.0]));
    }

    #[test]
    fn zero_column_stays_zero() {
        let (q, s) = quantize_columns(&[0.0, 1.0, 0.0, -2.0], 2, 2);
        assert_eq!(q, vec![0, 64, 0, -127]);
        assert_eq!(s[0], 1.0);
    }
}
