//! The lowest layer of the engine: what every operator's kernels share and nothing of the graph. The CPU's f32
//! kernel family ([`cpu`]), the pool the operators' parts run on ([`pool`]), the int8 quantization arithmetic
//! ([`int8`]), the activation a matmul applies as it writes ([`activation`]) and the math they use ([`math`]). The
//! operators' own SIMD kernels live beside their operators in `ops/`.

pub(crate) mod activation;
pub(crate) mod cpu;
pub(crate) mod int8;
pub(crate) mod math;
pub(crate) mod pool;
