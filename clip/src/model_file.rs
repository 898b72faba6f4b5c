//! What the engine expects of a model file and writes into one: shared by the loader and `model quantize`.

/// The input side assumed where a graph leaves its spatial size symbolic (CLIP's own).
pub(crate) const DEFAULT_INPUT_SIZE: u32 = 224;

/// Written into the model's `metadata_props` so `model info` and people can tell a quantized file.
pub(crate) const METADATA_KEY: &str = "failrag.quantization";
