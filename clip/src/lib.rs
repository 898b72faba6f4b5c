//! The CLIP image engine: loads an ONNX CLIP image encoder (open_clip, torch dynamo and Hugging Face exports) and
//! runs it on the CPU with tract, in pure Rust.
//!
//! The public surface is small: [`ClipEncoder::load_with`] a file with [`LoadOptions`], [`ClipEncoder::embed`] an
//! image (or [`ClipEncoder::run_preprocessed`] a tensor from [`to_clip_tensor`]), [`ClipEncoder::info`] to describe
//! the model and the loader's rewrites, and [`quantize_file`] to write an int8 copy. Everything that makes it fast —
//! the graph rewrites applied at load (patch embedding as a matmul, fused int8 steps, row softmax) and the agent's own
//! matmul kernels — is private to this crate. Errors are [`ClipError`].

mod attention;
mod dense;
mod dense_i8;
mod encoder;
mod error;
mod int8_ops;
mod layer_norm;
mod onnx_proto;
mod onnx_read;
mod patchify;
mod preprocess;
mod quantize;
mod row_softmax;

pub use dense_i8::IsaI8;
pub use encoder::{
    configure_threads, l2_normalise, sha256_file, ClipEncoder, EncoderIdentity, LoadOptions, ModelInfo, OpTime,
    Rewrites, TensorInfo,
};
pub use error::{ClipError, Result};
pub use preprocess::{resize_and_crop, to_clip_tensor, CLIP_MEAN, CLIP_STD};
pub use quantize::{
    metadata_value as quantization_mark, quantize_file, quantize_file_with, QuantizeOptions, QuantizeSummary,
};

/// Whether this CPU runs the constant-weight matmuls on the engine's own kernel (AVX-512F, or AVX2 with FMA); where
/// it does not, they run on tract's. Set `FAILRAG_DENSE_ISA=avx2` to pick the AVX2 kernels on an AVX-512 CPU,
/// `=portable` for the portable int8 kernel (and tract's f32 matmuls).
pub fn own_matmul_kernel_available() -> bool {
    dense::available()
}
