//! The CLIP image engine: loads an ONNX CLIP image encoder (open_clip, torch dynamo and Hugging Face exports) and
//! runs it on the CPU with tract, in pure Rust.
//!
//! The public surface is small: [`ClipEncoder::load_with`] a file with [`LoadOptions`], [`ClipEncoder::embed`] an
//! image (or [`ClipEncoder::run_preprocessed`] a tensor from [`to_clip_tensor`]), [`ClipEncoder::info`] to describe
//! the model and the loader's rewrites, and [`quantize_file`] to write an int8 copy. Everything that makes it fast —
//! the graph rewrites applied at load (patch embedding as a matmul, fused int8 steps, row softmax) and the agent's own
//! matmul kernels — is private to this crate. Errors are [`ClipError`].

//!
//! Inside, in layers, each importing only those below it:
//! - `loader/` — the encoder: reads the file, applies the rewrites, runs the plan; CLIP's preprocessing;
//! - `quantize.rs` — `model quantize`, on the ONNX protobuf (beside the loader, sharing `model_file.rs`);
//! - `ops/` — the engine's tract operators (f32 and int8 GEMM, attention cores, layer norms, row softmax, the fused
//!   int8 steps), each with its substitution into the graph and its own SIMD kernels;
//! - `rewrite/` — the graph surgery the substitutions share (one node in place of a pattern, the QuickGELU fold);
//! - `onnx/` — reading the protobuf through a window, its helpers, and the patch embedding rewritten as a matmul
//!   before tract parses; `kernels/` — the CPU's kernel family, the pool, the int8 arithmetic, the activations.

mod error;
mod kernels;
mod loader;
mod model_file;
mod onnx;
mod ops;
mod quantize;
mod rewrite;
mod spatial;

pub use error::{ClipError, Result};
pub use loader::encoder::{
    configure_threads, l2_normalise, sha256_file, ClipEncoder, EncoderIdentity, LoadOptions, ModelInfo, OpTime,
    Rewrites, TensorInfo,
};
pub use loader::preprocess::{resize_and_crop, to_clip_tensor, CLIP_MEAN, CLIP_STD};
pub use ops::dense_i8::IsaI8;
pub use quantize::{
    metadata_value as quantization_mark, quantize_file, quantize_file_reporting, quantize_file_with, QuantizeOptions,
    QuantizeSummary, QUANTIZE_STEPS,
};
pub use spatial::{spatial_grid_file, SpatialSummary};

/// The matmul kernels this CPU runs, after `FAILRAG_DENSE_ISA`: the f32 family and the int8 one (`--version`).
pub fn kernels_in_use() -> (&'static str, &'static str) {
    let f32_kernel = match kernels::cpu::isa() {
        Some(kernels::cpu::Isa::Avx512) => "avx512f",
        Some(kernels::cpu::Isa::Avx2Fma) => "avx2+fma",
        None => "tract's own",
    };
    let int8_kernel = match ops::dense_i8::isa() {
        Some(IsaI8::Avx512Vnni) => "avx512-vnni",
        Some(IsaI8::Avx512Bw) => "avx512-bw",
        Some(IsaI8::AvxVnni) => "avx-vnni",
        Some(IsaI8::Avx2) => "avx2",
        Some(IsaI8::Sse2) => "sse2",
        Some(IsaI8::Portable) => "portable",
        None => "tract's own",
    };
    (f32_kernel, int8_kernel)
}

/// Whether this CPU runs the constant-weight matmuls on the engine's own kernel (AVX-512F, or AVX2 with FMA); where
/// it does not, they run on tract's. Set `FAILRAG_DENSE_ISA=avx2` to pick the AVX2 kernels on an AVX-512 CPU,
/// `=portable` for the portable int8 kernel (and tract's f32 matmuls).
pub fn own_matmul_kernel_available() -> bool {
    kernels::cpu::available()
}
