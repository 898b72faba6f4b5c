//! The engine's tract operators, each with the substitution that puts it into a decluttered graph and the SIMD
//! kernels it runs: the f32 GEMM ([`dense`]), the int8 GEMM ([`dense_i8`]) and the fused int8 steps around it
//! ([`int8_ops`]), the attention cores ([`attention`]), layer norms ([`layer_norm`]) and the row softmax
//! ([`row_softmax`]). They build on `rewrite/` and `kernels/`, never on the loader.

pub(crate) mod attention;
pub(crate) mod dense;
pub mod dense_i8;
pub(crate) mod int8_ops;
pub(crate) mod layer_norm;
pub(crate) mod row_softmax;
