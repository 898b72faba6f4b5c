//! Spatial features (#31): an encoder whose output is its last feature map pooled on a G × G grid instead of
//! globally, the cells' features side by side (channel-major: C × G × G). The cosine between two such vectors
//! compares the same region of both images, which the global average throws away; on the synthetic set it raised
//! every operation's lower bound (BENCHMARKS.md, "Retrieval levers beyond the paper").
//!
//! A rewrite of the file, like `quantize`: the result is an ordinary encoder file with its own digest, so an index
//! built with it records it and the agent refuses to query it with the global one. Convolutional encoders whose
//! output is `GlobalAveragePool → Flatten` only: a ViT's patch tokens would need the final norm and projection applied
//! to each, which no export here exposes (refused, with that reason).

use crate::error::{ClipError, Result};
use crate::onnx::proto::{ints_attribute, node};
use std::path::Path;
use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::*;

/// What [`spatial_grid_file`] made.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpatialSummary {
    /// The pooled feature map's side at the encoder's input size, and its channels.
    pub map_side: usize,
    pub channels: usize,
    /// The pooling window and its stride (cells overlap by a row where the side does not divide).
    pub kernel: usize,
    pub stride: usize,
    /// The new embedding size: channels × grid².
    pub embedding_dim: usize,
}

/// Reads `input`, replaces its global average pooling by a `grid` × `grid` one and writes `output` atomically.
/// `input_size`: the square input side the encoder takes (224 for the bundled ones), to learn the map's side.
pub fn spatial_grid_file(input: &Path, output: &Path, grid: usize, input_size: usize) -> Result<SpatialSummary> {
    let refuse = |reason: String| ClipError::Spatial { path: input.to_path_buf(), reason };
    let mut model = crate::onnx::read::read_model_proto(input).map_err(refuse)?;
    let summary = spatial_grid(&mut model, grid, input_size).map_err(refuse)?;
    use prost::Message;
    crate::quantize::write_atomically(output, &model.encode_to_vec()).map_err(ClipError::io(output))?;
    Ok(summary)
}

fn spatial_grid(model: &mut ModelProto, grid: usize, input_size: usize) -> std::result::Result<SpatialSummary, String> {
    let graph = model.graph.as_mut().ok_or("the file has no graph")?;
    let out_name = match graph.output.as_slice() {
        [one] => one.name.clone(),
        _ => return Err("the encoder must have one output".into()),
    };
    let flatten = graph.node.iter().position(|n| n.op_type == "Flatten" && n.output.first() == Some(&out_name)).ok_or(
        "its output is not made by Flatten (a ViT's is a projection: spatial features need a convolutional encoder)",
    )?;
    let pooled = graph.node[flatten].input.first().cloned().ok_or("Flatten without input")?;
    let pool = graph
        .node
        .iter()
        .position(|n| n.op_type == "GlobalAveragePool" && n.output.first() == Some(&pooled))
        .ok_or("the output is not a GlobalAveragePool's, flattened")?;
    let map = graph.node[pool].input.first().cloned().ok_or("GlobalAveragePool without input")?;
    let (channels, side) = feature_map_shape(model, &map, input_size)?;
    if !(1..=side).contains(&grid) {
        return Err(format!("a grid of {grid}: between 1 and the feature map's side, {side}"));
    }
    let kernel = side.div_ceil(grid);
    let stride = if grid > 1 { (side - kernel).div_ceil(grid - 1) } else { 1 };
    let graph = model.graph.as_mut().ok_or("the file has no graph")?;
    let grid_out = format!("{pooled}_grid{grid}");
    graph.node[pool] = node(
        "AveragePool",
        &[&map],
        &grid_out,
        vec![ints_attribute("kernel_shape", &[kernel as i64; 2]), ints_attribute("strides", &[stride as i64; 2])],
    );
    graph.node[flatten].input[0] = grid_out;
    let embedding_dim = channels * grid * grid;
    if let Some(shape) = graph.output[0].r#type.as_mut().and_then(|t| match t.value.as_mut() {
        Some(tract_onnx::pb::type_proto::Value::TensorType(t)) => t.shape.as_mut(),
        _ => None,
    }) {
        if let Some(d) = shape.dim.get_mut(1) {
            d.value = Some(tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(embedding_dim as i64));
        }
    }
    Ok(SpatialSummary { map_side: side, channels, kernel, stride, embedding_dim })
}

/// The channels and side of `tensor` (a square N × C × H × W map) with the input at `input_size`, from tract's
/// shape inference of the model.
fn feature_map_shape(
    model: &ModelProto,
    tensor: &str,
    input_size: usize,
) -> std::result::Result<(usize, usize), String> {
    let onnx = tract_onnx::onnx();
    let mut probe = model.clone();
    if let Some(g) = probe.graph.as_mut() {
        // The map as the only output: shape inference stops there.
        g.output = vec![tract_onnx::pb::ValueInfoProto { name: tensor.to_string(), ..Default::default() }];
    }
    let m = onnx
        .model_for_proto_model(&probe)
        .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, input_size, input_size]).into()))
        .and_then(|m| m.into_typed())
        .map_err(|e| format!("shape inference: {e}"))?;
    let fact = m.output_fact(0).map_err(|e| format!("shape inference: {e}"))?;
    let dims: Vec<usize> =
        fact.shape.iter().map(|d| d.as_i64().and_then(|v| usize::try_from(v).ok()).unwrap_or(0)).collect();
    match dims[..] {
        [1, c, h, w] if h == w && h > 0 && c > 0 => Ok((c, h)),
        _ => Err(format!("the pooled map is {dims:?}, not a square 1 × C × H × W")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bundled trained encoder (a 7 × 7 map of 1280 channels) pooled on 1, 2 and 3 cells a side: the sizes, and
    /// the 1 × 1 grid's embedding is the global one; the ViT fixture is refused with the reason.
    #[test]
    fn a_conv_encoder_gets_a_grid_and_a_vit_is_refused() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models");
        let conv = root.join("efficientnet-lite0-imagenet-not-clip.onnx");
        let dir = tempfile::tempdir().expect("tempdir");
        for (grid, kernel, stride) in [(1, 7, 1), (2, 4, 3), (3, 3, 2)] {
            let out = dir.path().join(format!("grid{grid}.onnx"));
            let s = spatial_grid_file(&conv, &out, grid, 224).expect("a conv encoder");
            assert_eq!((s.map_side, s.channels, s.kernel, s.stride), (7, 1280, kernel, stride));
            assert_eq!(s.embedding_dim, 1280 * grid * grid);
            let enc = crate::ClipEncoder::load(&out).expect("loads");
            assert_eq!(enc.identity().embedding_dim as usize, s.embedding_dim);
        }
        let plain = crate::ClipEncoder::load(&conv).expect("loads");
        let one = crate::ClipEncoder::load(&dir.path().join("grid1.onnx")).expect("loads");
        let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 90]));
        let (a, b) = (plain.embed_raw(&img).expect("embeds"), one.embed_raw(&img).expect("embeds"));
        let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "a 1 x 1 grid is the global average ({worst})");
        assert!(spatial_grid_file(&conv, &dir.path().join("g8.onnx"), 8, 224).is_err(), "more cells than the map");
        let vit = root.join("clip-vit-tiny-untrained-random-init.onnx");
        let err = spatial_grid_file(&vit, &dir.path().join("vit.onnx"), 2, 224).expect_err("a ViT");
        assert!(err.to_string().contains("convolutional encoder"), "{err}");
    }
}
