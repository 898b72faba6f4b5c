//! Small helpers on ONNX protobufs (tract-onnx's `pb` types), shared by the rewrites that edit a model before tract
//! parses it: `model quantize` (quantize.rs), the int8 fusion (int8_ops.rs) and the patch embedding (patchify.rs).

use std::collections::HashSet;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType, AttributeProto, GraphProto, NodeProto, TensorProto,
    ValueInfoProto,
};

/// The values of an f32 tensor stored in the file (raw or typed), if its dimensions agree with its data.
pub fn f32_values(t: &TensorProto) -> Option<Vec<f32>> {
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

/// A tensor with raw little-endian data.
pub fn tensor(name: &str, data_type: DataType, dims: Vec<i64>, raw: Vec<u8>) -> TensorProto {
    TensorProto { name: name.to_string(), data_type: data_type as i32, dims, raw_data: raw, ..Default::default() }
}

/// A node of the default domain with one output, named after it.
pub fn node(op: &str, inputs: &[&str], output: &str, attribute: Vec<AttributeProto>) -> NodeProto {
    NodeProto {
        op_type: op.to_string(),
        name: format!("{output}_node"),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        attribute,
        ..Default::default()
    }
}

pub fn int_attribute(name: &str, value: i64) -> AttributeProto {
    AttributeProto { name: name.to_string(), r#type: AttributeType::Int as i32, i: value, ..Default::default() }
}

pub fn ints_attribute(name: &str, values: &[i64]) -> AttributeProto {
    AttributeProto {
        name: name.to_string(),
        r#type: AttributeType::Ints as i32,
        ints: values.to_vec(),
        ..Default::default()
    }
}

pub fn attr<'a>(n: &'a NodeProto, name: &str) -> Option<&'a AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

pub fn default_domain(n: &NodeProto) -> bool {
    n.domain.is_empty() || n.domain == "ai.onnx"
}

/// Every name a node or the graph's outputs read.
pub fn read_names<'a>(nodes: &'a [NodeProto], outputs: &'a [ValueInfoProto]) -> HashSet<&'a str> {
    nodes
        .iter()
        .flat_map(|n| n.input.iter().map(String::as_str))
        .chain(outputs.iter().map(|o| o.name.as_str()))
        .collect()
}

/// Drops the initializers nothing reads any more. Files of IR version < 4 also list every initializer among the
/// graph's inputs; a dropped one goes there too, or it would become an input the encoder asks for.
pub fn drop_unread_initializers(graph: &mut GraphProto) {
    let read = read_names(&graph.node, &graph.output);
    let (kept, dropped): (Vec<TensorProto>, Vec<TensorProto>) =
        std::mem::take(&mut graph.initializer).into_iter().partition(|t| read.contains(t.name.as_str()));
    let dropped: HashSet<String> = dropped.into_iter().map(|t| t.name).collect();
    graph.input.retain(|i| !dropped.contains(&i.name));
    graph.initializer = kept;
}
