//! The int8 quantization arithmetic of a `model quantize` file's activations (symmetric, per tensor), shared by the
//! fused quantization operator and the int8 GEMM, which must compute it bit for bit alike.

/// One pass for the largest magnitude, one for the quantization (the arithmetic of the ONNX nodes it replaces).
pub fn symmetric_quantize(x: &[f32], eps: f32, out: &mut [i8]) -> f32 {
    let scale = symmetric_scale_inline(x, eps);
    quantize_with_inline(x, scale, out);
    scale
}

/// The scale of [`symmetric_quantize`] (its two steps are inlined where callers compile them for a wider
/// instruction set, dense_i8.rs: the same arithmetic, maxima and one division per value, nothing reassociated): the
/// largest magnitude of `x` (at least `eps`) over 127, NaN if `x` holds a
/// NaN, infinite if it holds an infinity.
#[inline(always)]
pub(crate) fn symmetric_scale_inline(x: &[f32], eps: f32) -> f32 {
    const LANES: usize = 16;
    let mut lanes = [0f32; LANES];
    let mut nan = [false; LANES];
    let mut chunks = x.chunks_exact(LANES);
    for c in &mut chunks {
        for ((m, n), v) in lanes.iter_mut().zip(&mut nan).zip(c) {
            let a = v.abs();
            *m = if a > *m { a } else { *m };
            *n |= v.is_nan();
        }
    }
    let mut amax = 0f32;
    let mut any_nan = nan.contains(&true);
    for v in chunks.remainder() {
        amax = if v.abs() > amax { v.abs() } else { amax };
        any_nan |= v.is_nan();
    }
    for m in lanes {
        amax = if m > amax { m } else { amax };
    }
    // A NaN activation gives a NaN scale, so the product is NaN too (the comparisons above skip NaN).
    let amax = if any_nan { f32::NAN } else { amax.max(eps) };
    amax / 127.0
}

/// The quantization step of [`symmetric_quantize`] with its scale known: any slice of `x` (here `x` and `out` are
/// that slice), since each value is quantized on its own.
#[inline(always)]
pub(crate) fn quantize_with_inline(x: &[f32], scale: f32, out: &mut [i8]) {
    if !scale.is_finite() {
        // A NaN or an infinity in x: x / scale is 0 or NaN everywhere, which tract's Cast<i8> makes 0.
        out.fill(0);
        return;
    }
    // |x / scale| ≤ 127 here, so adding 1.5·2^23 rounds half to even in the float unit and leaves the integer in
    // the low mantissa bits: no call to a rounding function, no saturating conversion, and the loop vectorises.
    const ROUND: f32 = 12_582_912.0;
    for (q, v) in out.iter_mut().zip(x) {
        *q = ((v / scale + ROUND).to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32) as i8;
    }
}
