//! What a matmul kernel applies to each value it writes (nothing, or CLIP's QuickGELU).

/// What is applied to each output value as it leaves the kernel.
#[derive(Debug, Clone, Copy, Default, Hash, PartialEq, Eq)]
pub enum Activation {
    #[default]
    None,
    /// `y · sigmoid(α y)` (CLIP's QuickGELU, α = 1.702), α as its f32 bits. In the graph it is three nodes after the
    /// MLP's first matmul, each a pass over 50 × 3072 values on one thread; here it is done on the tile while it is
    /// in cache, on every worker.
    QuickGelu { alpha_bits: u32 },
}

impl Activation {
    #[inline(always)]
    pub(crate) fn apply(self, y: f32) -> f32 {
        match self {
            Activation::None => y,
            Activation::QuickGelu { alpha_bits } => y * sigmoid(f32::from_bits(alpha_bits) * y),
        }
    }
}

/// `1 / (1 + e^-z)` from `e^-|z|` (the exp of the softmax, for arguments ≤ 0), branch-free so that loops vectorise.
#[inline(always)]
fn sigmoid(z: f32) -> f32 {
    let e = crate::kernels::math::exp(-z.abs());
    let numerator = if z >= 0.0 { 1.0 } else { e };
    numerator / (1.0 + e)
}
