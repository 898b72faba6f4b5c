//! Scalar math the kernels share, written so that loops over it vectorise.

/// `e^x` for x ≤ 0 (the softmax range; values below -87.3 give 0), branch-free so that loops over it vectorise.
/// Cephes `expf`: x = n·ln 2 + r with |r| ≤ ln 2 / 2, a degree-6 polynomial for e^r, 2^n from the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by the 1.5·2^23 trick: no rounding instruction needed, so SSE2 vectorises it.
    const ROUND: f32 = 12_582_912.0;
    let below = x < -87.3;
    let x = if below { -87.3 } else { x };
    let shifted = x * LOG2E + ROUND;
    // n sits in the low mantissa bits of `shifted`: an integer subtraction gives it, without a float-to-int
    // conversion (whose saturating semantics keep loops from vectorising).
    let n_int = (shifted.to_bits() as i32).wrapping_sub(ROUND.to_bits() as i32);
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let two_n = f32::from_bits((n_int.wrapping_add(127) << 23) as u32);
    if below {
        0.0
    } else {
        e * two_n
    }
}
