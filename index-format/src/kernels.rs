//! The inner loops of search, written so the compiler vectorises them: 16 independent accumulators (floating-point
//! sums are not reassociated automatically), compiled once for the baseline target and once with AVX2 enabled,
//! chosen at run time. f16 rows are widened to f32 block by block (F16C where the CPU has it, through `half`).

use half::f16;

const LANES: usize = 16;

#[inline(always)]
fn dot_body(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn l2sq_body(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| (x - y) * (x - y)).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..LANES {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// What to compute per row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    Dot,
    L2Squared,
}

/// Calls `visit(row, value)` for every row `i` of `rows` (row-major, `dim` wide) with `keep(i)`.
#[inline(always)]
fn scan_f32_body(q: &[f32], rows: &[f32], dim: usize, kernel: Kernel, keep: &dyn Fn(usize) -> bool, visit: &mut dyn FnMut(usize, f32)) {
    for (i, row) in rows.chunks_exact(dim).enumerate() {
        if keep(i) {
            let v = match kernel {
                Kernel::Dot => dot_body(q, row),
                Kernel::L2Squared => l2sq_body(q, row),
            };
            visit(i, v);
        }
    }
}

#[inline(always)]
fn scan_f16_body(q: &[f32], rows: &[f16], dim: usize, kernel: Kernel, keep: &dyn Fn(usize) -> bool, visit: &mut dyn FnMut(usize, f32)) {
    use half::slice::HalfFloatSliceExt;
    let mut wide = vec![0f32; dim];
    for (i, row) in rows.chunks_exact(dim).enumerate() {
        if keep(i) {
            row.convert_to_f32_slice(&mut wide);
            let v = match kernel {
                Kernel::Dot => dot_body(q, &wide),
                Kernel::L2Squared => l2sq_body(q, &wide),
            };
            visit(i, v);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn scan_f32_avx2(q: &[f32], rows: &[f32], dim: usize, kernel: Kernel, keep: &dyn Fn(usize) -> bool, visit: &mut dyn FnMut(usize, f32)) {
    scan_f32_body(q, rows, dim, kernel, keep, visit)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,f16c")]
unsafe fn scan_f16_avx2(q: &[f32], rows: &[f16], dim: usize, kernel: Kernel, keep: &dyn Fn(usize) -> bool, visit: &mut dyn FnMut(usize, f32)) {
    scan_f16_body(q, rows, dim, kernel, keep, visit)
}

pub fn scan_f32(q: &[f32], rows: &[f32], dim: usize, kernel: Kernel, keep: &dyn Fn(usize) -> bool, visit: &mut dyn FnMut(usize, f32)) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { scan_f32_avx2(q, rows, dim, kernel, keep, visit) };
    }
    scan_f32_body(q, rows, dim, kernel, keep, visit)
}

pub fn scan_f16(q: &[f32], rows: &[f16], dim: usize, kernel: Kernel, keep: &dyn Fn(usize) -> bool, visit: &mut dyn FnMut(usize, f32)) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("f16c") {
        // SAFETY: the CPU supports AVX2 and F16C (checked just above).
        return unsafe { scan_f16_avx2(q, rows, dim, kernel, keep, visit) };
    }
    scan_f16_body(q, rows, dim, kernel, keep, visit)
}

/// Plain dot product (baseline code), for callers outside the scan.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    dot_body(a, b)
}
