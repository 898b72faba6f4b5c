//! The ViT patch embedding as a plain matmul: a `Conv` whose kernel equals its stride cuts the image into patches
//! and projects each one, which is `reshape → transpose → reshape → MatMul`.
//!
//! Why: tract runs such a convolution through its im2col path, which packs the 3072-long patches on the fly; on
//! ViT-B/32 that made the patch embedding, 2.6 % of the multiply-adds, take ~11 % of the forward pass (the same
//! graph with this rewrite ran 11 % faster, BENCHMARKS.md). As a matmul against a constant weight it goes through
//! tract's prepacked-weight path like every other projection. The loader applies [`patchify`] to the ONNX protobuf
//! before tract parses it, so the NNEF cache and `model quantize` files get the same graph; the result is the same
//! function (standard ONNX operators only).

use crate::onnx::proto::{attr, default_domain, drop_unread_initializers, f32_values, ints_attribute, node, tensor};
use tract_onnx::pb::{tensor_proto::DataType, type_proto, ModelProto, NodeProto};

fn ints<'a>(n: &'a NodeProto, name: &str) -> Option<&'a [i64]> {
    attr(n, name).map(|a| a.ints.as_slice())
}

fn shape_tensor(name: &str, dims: &[i64]) -> tract_onnx::pb::TensorProto {
    tensor(name, DataType::Int64, vec![dims.len() as i64], dims.iter().flat_map(|d| d.to_le_bytes()).collect())
}

/// The image input's spatial size from the graph, `default` where the file leaves it symbolic (as the loader does).
fn spatial_size(model: &ModelProto, input: &str, default: i64) -> Option<(i64, i64, i64)> {
    let graph = model.graph.as_ref()?;
    let info = graph.input.iter().find(|i| i.name == input)?;
    let Some(type_proto::Value::TensorType(t)) = info.r#type.as_ref()?.value.as_ref() else { return None };
    let dims: Vec<Option<i64>> = t
        .shape
        .as_ref()?
        .dim
        .iter()
        .map(|d| match d.value {
            Some(tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(v)) if v > 0 => Some(v),
            _ => None,
        })
        .collect();
    match dims.as_slice() {
        [_, c, h, w] => Some((c.unwrap_or(3), h.unwrap_or(default), w.unwrap_or(default))),
        _ => None,
    }
}

/// Rewrites every patch-embedding `Conv` on the image input or a cast of it (kernel = stride, no padding, no dilation, one group,
/// a constant f32 weight) as a matmul; returns how many. `default_side` is the input size the loader assumes where
/// the file does not fix it.
pub fn patchify(model: &mut ModelProto, default_side: i64) -> usize {
    let Some(graph) = model.graph.as_ref() else { return 0 };
    let initializers: Vec<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let Some(image) = graph.input.iter().map(|i| i.name.clone()).find(|n| !initializers.contains(&n.as_str())) else {
        return 0;
    };
    let Some((channels, h, w)) = spatial_size(model, &image, default_side) else { return 0 };
    // The image itself, or a Cast or Identity of it (Hugging Face exports cast the pixels to the weights' type).
    let same_shape: Vec<String> = std::iter::once(image.clone())
        .chain(
            graph
                .node
                .iter()
                .filter(|n| matches!(n.op_type.as_str(), "Cast" | "Identity") && n.input.first() == Some(&image))
                .filter_map(|n| n.output.first().cloned()),
        )
        .collect();
    let mut rewritten = 0;
    let Some(graph) = model.graph.as_mut() else { return 0 };
    let mut nodes = Vec::with_capacity(graph.node.len() + 8);
    let mut new_initializers = Vec::new();
    for (i, conv) in std::mem::take(&mut graph.node).into_iter().enumerate() {
        let plan = (|| {
            let input = conv.input.first()?;
            if conv.op_type != "Conv" || !default_domain(&conv) || !same_shape.contains(input) || conv.output.len() != 1
            {
                return None;
            }
            let weight = graph.initializer.iter().find(|t| Some(&t.name) == conv.input.get(1))?;
            let [o, c, kh, kw] = weight.dims.as_slice().try_into().ok()?;
            let kernel_ok = ints(&conv, "kernel_shape").is_none_or(|k| k == [kh, kw]);
            let strides_ok = ints(&conv, "strides") == Some(&[kh, kw][..]);
            let pads_ok = ints(&conv, "pads").is_none_or(|p| p.iter().all(|&p| p == 0));
            let dilations_ok = ints(&conv, "dilations").is_none_or(|d| d.iter().all(|&d| d == 1));
            let auto_pad_ok = attr(&conv, "auto_pad").is_none_or(|a| a.s.is_empty() || a.s == b"NOTSET");
            let shape_ok = c == channels
                && kh > 0
                && kw > 0
                && h % kh == 0
                && w % kw == 0
                && attr(&conv, "group").map_or(1, |a| a.i) == 1;
            if !(kernel_ok && strides_ok && pads_ok && dilations_ok && auto_pad_ok && shape_ok) {
                return None;
            }
            let values = f32_values(weight)?;
            let bias = match conv.input.get(2).filter(|b| !b.is_empty()) {
                Some(b) => {
                    let t = graph.initializer.iter().find(|t| &t.name == b)?;
                    if t.dims != [o] || f32_values(t).is_none() {
                        return None;
                    }
                    Some(b.clone())
                }
                None => None,
            };
            Some((values, o, c, kh, kw, bias))
        })();
        let Some((values, o, c, kh, kw, bias)) = plan else {
            nodes.push(conv);
            continue;
        };
        let (ph, pw, k) = (h / kh, w / kw, c * kh * kw);
        let p = format!("failrag_patchify/{i}");
        let name = |s: &str| format!("{p}/{s}");
        // W [o, c·kh·kw] transposed to the matmul's [c·kh·kw, o]: patch element (ci, y, x) is row ci·kh·kw + y·kw + x.
        let (o_us, k_us) = (o as usize, k as usize);
        let mut wt = vec![0f32; k_us * o_us];
        for (oi, row) in values.chunks_exact(k_us).enumerate() {
            for (ki, v) in row.iter().enumerate() {
                wt[ki * o_us + oi] = *v;
            }
        }
        new_initializers.push(tensor(
            &name("weight"),
            DataType::Float,
            vec![k, o],
            wt.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ));
        new_initializers.push(shape_tensor(&name("patches_shape"), &[0, c, ph, kh, pw, kw]));
        new_initializers.push(shape_tensor(&name("tokens_shape"), &[0, ph * pw, k]));
        new_initializers.push(shape_tensor(&name("map_shape"), &[0, o, ph, pw]));
        let projected = if bias.is_some() { name("projected") } else { name("embedded") };
        nodes.push(node("Reshape", &[&conv.input[0], &name("patches_shape")], &name("patches"), vec![]));
        nodes.push(node(
            "Transpose",
            &[&name("patches")],
            &name("patches_t"),
            vec![ints_attribute("perm", &[0, 2, 4, 1, 3, 5])],
        ));
        nodes.push(node("Reshape", &[&name("patches_t"), &name("tokens_shape")], &name("tokens"), vec![]));
        nodes.push(node("MatMul", &[&name("tokens"), &name("weight")], &projected, vec![]));
        if let Some(b) = &bias {
            nodes.push(node("Add", &[&projected, b], &name("embedded"), vec![]));
        }
        nodes.push(node(
            "Transpose",
            &[&name("embedded")],
            &name("embedded_t"),
            vec![ints_attribute("perm", &[0, 2, 1])],
        ));
        nodes.push(node("Reshape", &[&name("embedded_t"), &name("map_shape")], &conv.output[0], vec![]));
        rewritten += 1;
    }
    graph.node = nodes;
    graph.initializer.extend(new_initializers);
    if rewritten > 0 {
        // The convolution weights nothing reads any more.
        drop_unread_initializers(graph);
    }
    rewritten
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::pb::{tensor_shape_proto, GraphProto, TensorProto, TensorShapeProto, TypeProto, ValueInfoProto};

    fn model(strides: &[i64], pads: &[i64]) -> ModelProto {
        let dim = |v: i64| tensor_shape_proto::Dimension {
            value: Some(tensor_shape_proto::dimension::Value::DimValue(v)),
            ..Default::default()
        };
        let input = ValueInfoProto {
            name: "pixels".into(),
            r#type: Some(TypeProto {
                value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                    elem_type: DataType::Float as i32,
                    shape: Some(TensorShapeProto { dim: vec![dim(1), dim(3), dim(8), dim(8)] }),
                })),
                ..Default::default()
            }),
            ..Default::default()
        };
        let weight = TensorProto {
            name: "w".into(),
            data_type: DataType::Float as i32,
            dims: vec![5, 3, 4, 4],
            raw_data: vec![0; 5 * 3 * 16 * 4],
            ..Default::default()
        };
        let bias = TensorProto {
            name: "b".into(),
            data_type: DataType::Float as i32,
            dims: vec![5],
            raw_data: vec![0; 20],
            ..Default::default()
        };
        let conv = NodeProto {
            op_type: "Conv".into(),
            input: vec!["pixels".into(), "w".into(), "b".into()],
            output: vec!["map".into()],
            attribute: vec![
                ints_attribute("kernel_shape", &[4, 4]),
                ints_attribute("strides", strides),
                ints_attribute("pads", pads),
            ],
            ..Default::default()
        };
        ModelProto {
            graph: Some(GraphProto {
                node: vec![conv],
                initializer: vec![weight, bias],
                input: vec![input],
                output: vec![ValueInfoProto { name: "map".into(), ..Default::default() }],
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    #[test]
    fn a_patch_convolution_becomes_a_matmul_and_others_stay() {
        let mut m = model(&[4, 4], &[0, 0, 0, 0]);
        assert_eq!(patchify(&mut m, 224), 1);
        let g = m.graph.as_ref().expect("graph");
        let ops: Vec<&str> = g.node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops, ["Reshape", "Transpose", "Reshape", "MatMul", "Add", "Transpose", "Reshape"]);
        assert_eq!(g.node.last().expect("node").output, ["map"]);
        assert!(g.initializer.iter().all(|t| t.name != "w"), "the conv weight goes");
        let w = g.initializer.iter().find(|t| t.name.ends_with("/weight")).expect("matmul weight");
        assert_eq!(w.dims, [48, 5]);

        for (strides, pads) in [(&[2i64, 2][..], &[0i64, 0, 0, 0][..]), (&[4, 4], &[1, 1, 1, 1])] {
            let mut m = model(strides, pads);
            assert_eq!(patchify(&mut m, 224), 0, "strides {strides:?} pads {pads:?}");
            assert_eq!(m.graph.as_ref().expect("graph").node[0].op_type, "Conv");
        }
    }
}
