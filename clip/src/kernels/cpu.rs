//! Which f32 kernels this CPU runs: AVX-512F, AVX2 with FMA, or neither (then tract's own), and the
//! `FAILRAG_DENSE_ISA` override a benchmark uses to force a path.

/// Whether this CPU runs the kernel (checked once; [`substitute`] does nothing without it).
pub fn available() -> bool {
    isa().is_some()
}

/// The instruction sets the agent's kernel is written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// A 10 × 32 tile in 20 of the 32 zmm registers.
    Avx512,
    /// 3 × 32 tiles in 12 of the 16 ymm registers (most industrial PCs: no AVX-512).
    Avx2Fma,
}

/// The kernel this CPU runs: AVX-512F where present, else AVX2 with FMA, else none (tract's matmul stays).
/// `FAILRAG_DENSE_ISA=avx2` picks the AVX2 kernel on an AVX-512 CPU, to measure what an AVX2 machine gets;
/// `portable` leaves the f32 matmuls to tract (there is no portable f32 kernel of the agent's) and runs the int8 ones
/// on the portable kernel of dense_i8.rs; `sse2` the same with the int8 ones on its SSE2 kernel, as an x86-64 CPU
/// without AVX2 does.
pub fn isa() -> Option<Isa> {
    static CHOSEN: std::sync::OnceLock<Option<Isa>> = std::sync::OnceLock::new();
    *CHOSEN.get_or_init(|| {
        let (avx512, avx2) = cpu_isas();
        match (requested_isa().as_deref(), avx512, avx2) {
            // Either names a CPU without AVX2: no f32 kernel of the agent's runs there.
            (Some("portable" | "sse2"), _, _) => None,
            (Some("avx2"), _, true) => Some(Isa::Avx2Fma),
            (_, true, _) => Some(Isa::Avx512),
            (_, _, true) => Some(Isa::Avx2Fma),
            _ => None,
        }
    })
}

/// `FAILRAG_DENSE_ISA`, lowercase, if set: the kernel a benchmark asks for instead of the best this CPU has.
pub(crate) fn requested_isa() -> Option<String> {
    std::env::var("FAILRAG_DENSE_ISA").ok().map(|v| v.to_ascii_lowercase())
}

/// (AVX-512F, AVX2 + FMA) on this CPU.
pub(crate) fn cpu_isas() -> (bool, bool) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        (has!("avx512f"), has!("avx2") && has!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        (false, false)
    }
}
