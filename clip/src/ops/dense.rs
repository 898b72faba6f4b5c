//! The f32 matmuls with a constant weight (every projection and MLP layer of a ViT), run by the agent's own kernel.
//!
//! Why: on the x86-64 machine measured (BENCHMARKS.md), tract's f32 matmul reached about half of what a core can do
//! on these shapes (50 tokens × 768 or 3072), and the matmuls were the whole gap to onnxruntime: a graph of bare
//! matmuls showed the same ratio as the full encoder. What this module does differently is how the data moves, not
//! the arithmetic:
//! - the weight is packed once, at load, into panels of 32 columns, k-major, so one panel row is two 64-byte loads;
//! - the activations are repacked per call into blocks of 10 rows, k-major, so the kernel's ten broadcasts per k
//!   step read one cache line;
//! - k is cut into blocks of 64 so that a panel's block (8 KB) and the activation blocks stay in L1 while all row
//!   blocks use them, and the next weight block is prefetched while the current one is in use (the weights of an
//!   encoder, 335 MB for ViT-B/32, come from memory on every pass);
//! - the kernel holds a 10 × 32 tile in 20 AVX-512 registers (two loads and ten broadcasts for twenty FMAs); on a
//!   CPU with AVX2 and FMA but no AVX-512, each 10-row block is done as 3-row slices of 12 ymm accumulators;
//! - with more than one thread, tract's pool workers take panels one at a time from a shared counter, so each panel
//!   of the weights is read once, by one worker, and a slower or late-waking worker takes fewer.
//!
//! It is used only where the CPU has one of those; elsewhere tract's matmul stays. [`substitute`] finds the matmuls in
//! the decluttered model (tract's `EinSum` with a constant operand, in whatever axis layout the exporter left), folds
//! a bias `Add` that follows, and puts a [`DenseF32`] in their place. The summation order differs from tract's, so
//! results differ in the last bits (the conformance tests hold both to the exporters' reference outputs).

use crate::kernels::activation::Activation;
use crate::kernels::cpu::{available, cpu_isas, isa, Isa};
use crate::kernels::pool::{on_pool, pool_threads, SendPtr};
use crate::rewrite::{substitute_node, ActivatedMatmul};
use std::sync::Arc;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;

/// Columns per weight panel (two AVX-512 registers).
const NR: usize = 32;
/// Rows per kernel call (twenty accumulators with NR = 32).
const MR: usize = 10;
/// k per block: a panel block is KB × NR × 4 = 8 KB.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const KB: usize = 64;

/// A `k × n` weight in panels of [`NR`] columns (the last one zero-padded), each `k × NR`, k-major; and the bias,
/// padded the same way.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedWeights {
    pub k: usize,
    pub n: usize,
    panels: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl PackedWeights {
    /// Packs the weight whose element (kk, col) is `at(kk, col)`.
    pub fn pack(k: usize, n: usize, at: impl Fn(usize, usize) -> f32, bias: Option<&[f32]>) -> Self {
        let panel_count = n.div_ceil(NR);
        let mut panels = vec![0f32; panel_count * k * NR];
        if k > 0 {
            for (j, panel) in panels.chunks_exact_mut(k * NR).enumerate() {
                for (kk, row) in panel.chunks_exact_mut(NR).enumerate() {
                    for (c, v) in row.iter_mut().enumerate() {
                        let col = j * NR + c;
                        if col < n {
                            *v = at(kk, col);
                        }
                    }
                }
            }
        }
        let bias = bias.map(|b| {
            let mut padded = vec![0f32; panel_count * NR];
            let m = n.min(b.len());
            padded[..m].copy_from_slice(&b[..m]);
            padded
        });
        PackedWeights { k, n, panels, bias }
    }

    fn panel_count(&self) -> usize {
        self.n.div_ceil(NR)
    }
}

impl std::hash::Hash for PackedWeights {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        (self.k, self.n, self.panels.len(), self.bias.is_some()).hash(state);
    }
}

impl Eq for PackedWeights {}

/// `out[rows × n] = activation(x[rows × k] · W (+ bias))`, row-major, on `threads` of tract's pool (1: on this
/// thread).
#[cfg(test)]
pub fn matmul(x: &[f32], rows: usize, w: &PackedWeights, out: &mut [f32], threads: usize) -> TractResult<()> {
    matmul_then(x, rows, w, out, threads, Activation::None)
}

/// [`matmul`] with an activation applied to every output value.
pub fn matmul_then(
    x: &[f32],
    rows: usize,
    w: &PackedWeights,
    out: &mut [f32],
    threads: usize,
    activation: Activation,
) -> TractResult<()> {
    matmul_on(
        isa().context("the agent's matmul needs AVX-512F or AVX2 with FMA")?,
        x,
        rows,
        w,
        out,
        threads,
        activation,
    )
}

/// [`matmul_then`] on the kernel for `isa`, which this CPU must have.
fn matmul_on(
    isa: Isa,
    x: &[f32],
    rows: usize,
    w: &PackedWeights,
    out: &mut [f32],
    threads: usize,
    activation: Activation,
) -> TractResult<()> {
    ensure!(
        x.len() == rows * w.k && out.len() == rows * w.n,
        "dense matmul: {} and {} values for {rows} rows",
        x.len(),
        out.len()
    );
    let (avx512, avx2) = cpu_isas();
    ensure!(if isa == Isa::Avx512 { avx512 } else { avx2 }, "this CPU has no {isa:?}");
    if rows == 0 || w.n == 0 {
        return Ok(());
    }
    // The packed activations go to a buffer kept per thread: a fresh 150–600 KB allocation per call is a fresh
    // mapping to fault in and zero. (A thread that meets a second matmul while its first is still running, as a pool
    // worker waiting inside one pass can when another pass is queued, takes a fresh one.)
    thread_local! {
        static PACKED: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    PACKED.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buffer) => multiply_packed(isa, x, rows, w, out, threads, activation, &mut buffer),
        Err(_) => multiply_packed(isa, x, rows, w, out, threads, activation, &mut Vec::new()),
    });
    Ok(())
}

/// [`matmul`] after its checks, with `buffer` for the packed activations.
#[allow(clippy::too_many_arguments)]
fn multiply_packed(
    isa: Isa,
    x: &[f32],
    rows: usize,
    w: &PackedWeights,
    out: &mut [f32],
    threads: usize,
    activation: Activation,
    buffer: &mut Vec<f32>,
) {
    pack_rows(x, rows, w.k, buffer);
    let packed = &buffer[..];
    let panels = w.panel_count();
    let out_ptr = SendPtr(out.as_mut_ptr());
    // Panels are handed out one at a time from a shared counter, not split in fixed shares: the two vCPUs of the
    // machines measured run at different speeds (one took 1.5x as long for the same panels), and a pool worker that
    // wakes late finds the work that is left instead of a share the others wait for.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let worker = || {
        let mut tile = vec![0f32; rows * NR];
        loop {
            let j = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if j >= panels {
                break;
            }
            // SAFETY: the features were checked above; each panel is taken by one worker, which writes its columns only.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                match isa {
                    Isa::Avx512 => x86::panel_avx512(packed, rows, w, j, out_ptr.get(), &mut tile, activation),
                    Isa::Avx2Fma => x86::panel_avx2(packed, rows, w, j, out_ptr.get(), &mut tile, activation),
                }
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (isa, packed, out_ptr, &mut tile, activation);
        }
    };
    on_pool(threads, panels, worker);
}

/// The activations in blocks of [`MR`] rows (the last one shorter), each block k-major: element (r, p) of the block
/// starting at row r0 with rr rows is at `r0 * k + p * rr + r`. Into `packed`, resized to `rows * k` (every value
/// is written).
fn pack_rows(x: &[f32], rows: usize, k: usize, packed: &mut Vec<f32>) {
    packed.resize(rows * k, 0.0);
    #[cfg(target_arch = "x86_64")]
    let (avx512, avx2) = cpu_isas();
    let mut r0 = 0;
    while r0 < rows {
        let rr = MR.min(rows - r0);
        let block = &mut packed[r0 * k..(r0 + rr) * k];
        let src = &x[r0 * k..(r0 + rr) * k];
        // The first 16·⌊k/16⌋ steps by AVX-512 gathers, or 8·⌊k/8⌋ by AVX2's (this copy was 3.6 ms of a ViT-B/32
        // pass element by element on a Xeon, 4.4 on Zen 3, on the one thread that runs the pass between matmuls), the
        // rest one by one.
        // (The gathers' i32 indices bound rr × k; the shuffles have no such bound.)
        #[cfg(target_arch = "x86_64")]
        let done = if avx512 && k * rr < i32::MAX as usize {
            // SAFETY: AVX-512F is present; both slices hold rr × k values (the function reads and writes no others).
            unsafe { x86::transpose_block(src, block, rr, k) }
        } else if avx2 {
            // SAFETY: as above, with AVX2.
            unsafe { x86::transpose_block_avx2(src, block, rr, k) }
        } else {
            0
        };
        #[cfg(not(target_arch = "x86_64"))]
        let done = 0;
        // Sequential writes, rr sequential read streams.
        for (p, step) in block.chunks_exact_mut(rr).enumerate().skip(done) {
            for (r, v) in step.iter_mut().enumerate() {
                *v = src[r * k + p];
            }
        }
        r0 += rr;
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{PackedWeights, KB, MR, NR};

    /// `dst[p * rr + r] = src[r * k + p]` for the first `16 * (k / 16)` values of p (returned); `src` and `dst` hold
    /// `rr * k` values, `rr <= MR`. Each 16 × rr group of outputs is rr gathers: output o of a group reads row
    /// o % rr, step o / rr, so the same rr index vectors serve every group, 16 steps further along each time.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX-512F, and `src` and `dst` must each hold at least `rr * k` values with `rr <= MR`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose_block(src: &[f32], dst: &mut [f32], rr: usize, k: usize) -> usize {
        debug_assert!(rr <= MR && src.len() == rr * k && dst.len() == rr * k);
        let groups = k / 16;
        let mut index = [_mm512_setzero_si512(); MR];
        for (v, idx) in index.iter_mut().enumerate().take(rr) {
            let mut lanes = [0i32; 16];
            for (i, lane) in lanes.iter_mut().enumerate() {
                let o = v * 16 + i;
                *lane = ((o % rr) * k + o / rr) as i32;
            }
            // SAFETY: `lanes` is 16 i32 = 64 bytes, what the unaligned load reads; AVX-512F is this function's contract.
            *idx = unsafe { _mm512_loadu_si512(lanes.as_ptr().cast()) };
        }
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        for g in 0..groups {
            for (v, idx) in index.iter().enumerate().take(rr) {
                // SAFETY: the largest index read is (rr - 1) · k + 16 · groups - 1 < rr · k; the store writes outputs
                // 16 · (g · rr + v) .. + 16 ≤ 16 · groups · rr ≤ rr · k.
                unsafe {
                    let values = _mm512_i32gather_ps::<4>(*idx, s.wrapping_add(g * 16).cast());
                    _mm512_storeu_ps(d.wrapping_add((g * rr + v) * 16), values);
                }
            }
        }
        groups * 16
    }

    /// [`transpose_block`] on AVX2 for the first `8 * (k / 8)` steps (returned), in shuffles: each 8 steps, rows
    /// 8 at a time by an 8 × 8 transpose in registers, then 2 at a time by interleaving, then the last one alone.
    /// AVX2 gathers were no faster than the scalar copy on Zen 3 (4.4 ms of a 65 ms ViT-B/32 pass, on the pass's own
    /// thread while the pool waited).
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2, and `src` and `dst` must each hold at least `rr * k` values with `rr <= MR`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn transpose_block_avx2(src: &[f32], dst: &mut [f32], rr: usize, k: usize) -> usize {
        assert!(rr <= MR && src.len() >= rr * k && dst.len() >= rr * k);
        let steps = 8 * (k / 8);
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        // SAFETY: every access below has row r < rr and step p + i < steps ≤ k: it reads src[r * k + p + i] < rr * k,
        // and writes dst[(p + i) * rr + r] < rr * k.
        unsafe {
            let row = |r: usize, p: usize| _mm256_loadu_ps(s.add(r * k + p));
            let mut p = 0;
            while p < steps {
                let mut r = 0;
                while r + 8 <= rr {
                    let [a0, a1, a2, a3, a4, a5, a6, a7] = std::array::from_fn(|i| row(r + i, p));
                    let (t0, t1) = (_mm256_unpacklo_ps(a0, a1), _mm256_unpackhi_ps(a0, a1));
                    let (t2, t3) = (_mm256_unpacklo_ps(a2, a3), _mm256_unpackhi_ps(a2, a3));
                    let (t4, t5) = (_mm256_unpacklo_ps(a4, a5), _mm256_unpackhi_ps(a4, a5));
                    let (t6, t7) = (_mm256_unpacklo_ps(a6, a7), _mm256_unpackhi_ps(a6, a7));
                    // Per 128-bit half: steps 0, 1, 2, 3 (and 4 … 7) of rows r .. r + 4 (and r + 4 .. r + 8).
                    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
                    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
                    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
                    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
                    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
                    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
                    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
                    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
                    let columns = [
                        _mm256_permute2f128_ps::<0x20>(u0, u4),
                        _mm256_permute2f128_ps::<0x20>(u1, u5),
                        _mm256_permute2f128_ps::<0x20>(u2, u6),
                        _mm256_permute2f128_ps::<0x20>(u3, u7),
                        _mm256_permute2f128_ps::<0x31>(u0, u4),
                        _mm256_permute2f128_ps::<0x31>(u1, u5),
                        _mm256_permute2f128_ps::<0x31>(u2, u6),
                        _mm256_permute2f128_ps::<0x31>(u3, u7),
                    ];
                    for (i, c) in columns.into_iter().enumerate() {
                        _mm256_storeu_ps(d.add((p + i) * rr + r), c);
                    }
                    r += 8;
                }
                while r + 2 <= rr {
                    let (a, b) = (row(r, p), row(r + 1, p));
                    // (a0 b0 a1 b1 | a4 b4 a5 b5) and (a2 b2 a3 b3 | a6 b6 a7 b7): each 64-bit lane is one step.
                    let (lo, hi) = (_mm256_unpacklo_ps(a, b), _mm256_unpackhi_ps(a, b));
                    let halves = [
                        _mm256_castps256_ps128(lo),
                        _mm256_castps256_ps128(hi),
                        _mm256_extractf128_ps::<1>(lo),
                        _mm256_extractf128_ps::<1>(hi),
                    ];
                    for (h, v) in halves.into_iter().enumerate() {
                        // movlpd / movhpd: 8 bytes each, no alignment needed.
                        _mm_storel_pd(d.add((p + 2 * h) * rr + r).cast(), _mm_castps_pd(v));
                        _mm_storeh_pd(d.add((p + 2 * h + 1) * rr + r).cast(), _mm_castps_pd(v));
                    }
                    r += 2;
                }
                if r < rr {
                    for i in 0..8 {
                        *d.add((p + i) * rr + r) = *s.add(r * k + p + i);
                    }
                }
                p += 8;
            }
        }
        steps
    }
    use std::arch::x86_64::*;

    /// Where a kernel call's accumulators start.
    #[derive(Clone, Copy)]
    enum Start {
        Zero,
        Bias(*const f32),
        Output,
    }

    /// One tile: `R` rows × `NR` columns over `kc` steps of k. `x`: the row block at this k block (k-major, R per
    /// step); `w`: the panel at this k block (NR per step); `c`: the panel's output tile (rows of NR);
    /// `prefetch`: 64 bytes of it are fetched per k step.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX-512F; `x` must be valid for `kc * R` reads, `w` for `kc * NR`, `c` for `R * NR` reads and
    /// writes that nothing else touches meanwhile, a `Start::Bias` pointer for `NR` reads. `prefetch` may point
    /// anywhere (a prefetch never faults).
    #[target_feature(enable = "avx512f")]
    unsafe fn kernel<const R: usize>(
        kc: usize,
        x: *const f32,
        w: *const f32,
        c: *mut f32,
        start: Start,
        prefetch: *const f32,
    ) {
        // SAFETY: every pointer below is one of the arguments offset within the extents this function's `# Safety`
        // section requires; the CPU has AVX-512F by the same contract.
        unsafe {
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            match start {
                Start::Zero => {}
                Start::Bias(b) => {
                    let b = [_mm512_loadu_ps(b), _mm512_loadu_ps(b.add(16))];
                    acc.iter_mut().for_each(|a| *a = b);
                }
                Start::Output => {
                    for (r, a) in acc.iter_mut().enumerate() {
                        let row = c.add(r * NR);
                        *a = [_mm512_loadu_ps(row), _mm512_loadu_ps(row.add(16))];
                    }
                }
            }
            // Pointer bumps, not indices: the dev profile keeps overflow and pointer checks on, and checked index
            // arithmetic in this loop halves its speed.
            let (mut xp, mut wp, mut pf) = (x, w, prefetch);
            for _ in 0..kc {
                _mm_prefetch::<_MM_HINT_T0>(pf as *const i8);
                let w0 = _mm512_loadu_ps(wp);
                let w1 = _mm512_loadu_ps(wp.wrapping_add(16));
                for (r, a) in acc.iter_mut().enumerate() {
                    // An intrinsic load, not `*p`: the dev profile checks every raw-pointer dereference for null, which took a
                    // third of this loop's instructions.
                    let xv = _mm512_broadcastss_ps(_mm_load_ss(xp.wrapping_add(r)));
                    a[0] = _mm512_fmadd_ps(xv, w0, a[0]);
                    a[1] = _mm512_fmadd_ps(xv, w1, a[1]);
                }
                xp = xp.wrapping_add(R);
                wp = wp.wrapping_add(NR);
                pf = pf.wrapping_add(16);
            }
            for (r, a) in acc.iter().enumerate() {
                let row = c.add(r * NR);
                _mm512_storeu_ps(row, a[0]);
                _mm512_storeu_ps(row.add(16), a[1]);
            }
        }
    }

    /// [`kernel`] for AVX2 with FMA: `R` ≤ 3 rows × `NR` columns, four ymm accumulators per row; `x` steps by
    /// `x_step` per k step (the rows are a slice of a packed row block).
    ///
    /// # Safety
    ///
    /// As [`kernel`], with AVX2 and FMA instead of AVX-512F, and `x` valid for `kc * x_step` reads.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn kernel_avx2<const R: usize>(
        kc: usize,
        x: *const f32,
        x_step: usize,
        w: *const f32,
        c: *mut f32,
        start: Start,
        prefetch: *const f32,
    ) {
        // SAFETY: as in `kernel`: pointers within the extents of the `# Safety` contract; AVX2 and FMA by it too.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); 4]; R];
            match start {
                Start::Zero => {}
                Start::Bias(b) => {
                    let b = [
                        _mm256_loadu_ps(b),
                        _mm256_loadu_ps(b.add(8)),
                        _mm256_loadu_ps(b.add(16)),
                        _mm256_loadu_ps(b.add(24)),
                    ];
                    acc.iter_mut().for_each(|a| *a = b);
                }
                Start::Output => {
                    for (r, a) in acc.iter_mut().enumerate() {
                        for (q, v) in a.iter_mut().enumerate() {
                            *v = _mm256_loadu_ps(c.add(r * NR + 8 * q));
                        }
                    }
                }
            }
            let (mut xp, mut wp, mut pf) = (x, w, prefetch);
            for _ in 0..kc {
                _mm_prefetch::<_MM_HINT_T0>(pf as *const i8);
                let mut xs = [_mm256_setzero_ps(); R];
                for (r, v) in xs.iter_mut().enumerate() {
                    *v = _mm256_broadcastss_ps(_mm_load_ss(xp.wrapping_add(r)));
                }
                for q in 0..4 {
                    let wv = _mm256_loadu_ps(wp.wrapping_add(8 * q));
                    for (a, xv) in acc.iter_mut().zip(&xs) {
                        a[q] = _mm256_fmadd_ps(*xv, wv, a[q]);
                    }
                }
                xp = xp.wrapping_add(x_step);
                wp = wp.wrapping_add(NR);
                pf = pf.wrapping_add(16);
            }
            for (r, a) in acc.iter().enumerate() {
                for (q, v) in a.iter().enumerate() {
                    _mm256_storeu_ps(c.add(r * NR + 8 * q), *v);
                }
            }
        }
    }

    /// The output columns of panel `j` for all rows, on the AVX-512 kernel.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX-512F; `x` is `rows` packed rows of `w.k` values, `j < w.n / NR` rounded up, `tile` holds
    /// `rows * NR` values, and `out` is valid for `rows * w.n` writes of which this call is the only writer of panel
    /// `j`'s columns.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn panel_avx512(
        x: &[f32],
        rows: usize,
        w: &PackedWeights,
        j: usize,
        out: *mut f32,
        tile: &mut [f32],
        activation: super::Activation,
    ) {
        let run = |kc: usize,
                   xb: *const f32,
                   rr: usize,
                   block: *const f32,
                   c: *mut f32,
                   start: Start,
                   prefetch: *const f32| {
            macro_rules! tile {
                ($r:literal) => {
                    // SAFETY: as for `panel_loop`.
                    unsafe { kernel::<$r>(kc, xb, block, c, start, prefetch) }
                };
            }
            match rr {
                10 => tile!(10),
                9 => tile!(9),
                8 => tile!(8),
                7 => tile!(7),
                6 => tile!(6),
                5 => tile!(5),
                4 => tile!(4),
                3 => tile!(3),
                2 => tile!(2),
                _ => tile!(1),
            }
        };
        // SAFETY: this function's contract is `panel_loop`'s, and `run` calls the kernel within the extents it hands over.
        unsafe { panel_loop(x, rows, w, j, out, tile, activation, run) }
    }

    /// The output columns of panel `j` for all rows, on the AVX2 kernel: each row block in slices of 3 rows.
    ///
    /// # Safety
    ///
    /// As [`panel_avx512`], with AVX2 and FMA instead of AVX-512F.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn panel_avx2(
        x: &[f32],
        rows: usize,
        w: &PackedWeights,
        j: usize,
        out: *mut f32,
        tile: &mut [f32],
        activation: super::Activation,
    ) {
        let run = |kc: usize,
                   xb: *const f32,
                   rr: usize,
                   block: *const f32,
                   c: *mut f32,
                   start: Start,
                   prefetch: *const f32| {
            let mut r = 0;
            while r < rr {
                let (xs, cs) = (xb.wrapping_add(r), c.wrapping_add(r * NR));
                // SAFETY: as for `panel_loop`; rows r.. of the block, read with the block's step rr.
                unsafe {
                    match rr - r {
                        1 => kernel_avx2::<1>(kc, xs, rr, block, cs, start, prefetch),
                        2 => kernel_avx2::<2>(kc, xs, rr, block, cs, start, prefetch),
                        _ => kernel_avx2::<3>(kc, xs, rr, block, cs, start, prefetch),
                    }
                }
                r += 3;
            }
        };
        // SAFETY: this function's contract is `panel_loop`'s, and `run` calls the kernel within the extents it hands over.
        unsafe { panel_loop(x, rows, w, j, out, tile, activation, run) }
    }

    /// The k-block and row-block loops over panel `j` both kernels share; `run(kc, x block, rows in it, weight block,
    /// output tile, start, prefetch)` computes one row block at one k block.
    ///
    /// # Safety
    ///
    /// As [`panel_avx512`] (the instruction set is `run`'s concern).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn panel_loop(
        x: &[f32],
        rows: usize,
        w: &PackedWeights,
        j: usize,
        out: *mut f32,
        tile: &mut [f32],
        activation: super::Activation,
        run: impl Fn(usize, *const f32, usize, *const f32, *mut f32, Start, *const f32),
    ) {
        let k = w.k;
        // A panel's rows × NR outputs accumulate here, contiguous, and are copied out when the panel is done: written
        // in place, rows n floats apart, the tiles' rows fall on the same 4 KiB offsets (n = 768 or 3072) and every
        // load and store of them waits on the others.
        let scratch = tile.as_mut_ptr();
        // SAFETY: `panels` holds `ceil(n / NR) * k * NR` values and `j` is a panel of it (the contract).
        let panel = unsafe { w.panels.as_ptr().add(j * k * NR) };
        let valid = (w.n - j * NR).min(NR);
        let mut k0 = 0;
        while k0 < k {
            let kc = KB.min(k - k0);
            // SAFETY: `k0 < k`, so the block starts inside this panel.
            let block = unsafe { panel.add(k0 * NR) };
            // The next weight block in memory: this panel's next k block, or the next panel's first.
            let next = block.wrapping_add(kc * NR);
            let start = match (k0, &w.bias) {
                // SAFETY: the bias is padded to whole panels, `ceil(n / NR) * NR` values.
                (0, Some(b)) => Start::Bias(unsafe { b.as_ptr().add(j * NR) }),
                (0, None) => Start::Zero,
                _ => Start::Output,
            };
            let mut r0 = 0;
            let mut call = 0;
            while r0 < rows {
                let rr = MR.min(rows - r0);
                // The first two calls fetch the next block (64 bytes per k step each); the others re-touch this one.
                let prefetch = if call < 2 { next.wrapping_add(call * kc * 16) } else { block };
                call += 1;
                // SAFETY: `r0 < rows`, so both offsets are inside `x` (rows * k values) and `tile` (rows * NR).
                let (xb, c) = unsafe { (x.as_ptr().add(r0 * k + k0 * rr), scratch.add(r0 * NR)) };
                run(kc, xb, rr, block, c, start, prefetch);
                r0 += rr;
            }
            k0 += kc;
        }
        for (r, row) in tile.chunks_exact(NR).enumerate() {
            match activation {
                // SAFETY: this row's `valid` columns of this panel, which only this call writes; `row` is NR values.
                super::Activation::None => unsafe {
                    std::ptr::copy_nonoverlapping(row.as_ptr(), out.add(r * w.n + j * NR), valid)
                },
                _ => {
                    // SAFETY: this row's `valid` columns of this panel, which only this call writes.
                    let dst = unsafe { std::slice::from_raw_parts_mut(out.add(r * w.n + j * NR), valid) };
                    for (d, &y) in dst.iter_mut().zip(row) {
                        *d = activation.apply(y);
                    }
                }
            }
        }
    }
}

/// A matmul with a constant weight (and maybe a bias) in the forward pass: `input[…, k…] → output[…, n…]`, both
/// row-major, computed as `rows × K` times `K × N`.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct DenseF32 {
    weights: Arc<PackedWeights>,
    output_shape: TVec<usize>,
    gather: Option<Arc<Gather>>,
    activation: Activation,
}

impl Op for DenseF32 {
    fn name(&self) -> StaticName {
        "DenseF32".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "k={} n={} bias={} then {:?}",
            self.weights.k,
            self.weights.n,
            self.weights.bias.is_some(),
            self.activation
        )])
    }

    op_as_typed_op!();
}

impl DenseF32 {
    /// This operator on `other`'s packed weights, when they are equal and not already the same copy.
    /// Where the packed weights are (to tell shared copies apart).
    pub(crate) fn weights_address(&self) -> usize {
        Arc::as_ptr(&self.weights) as usize
    }

    pub(crate) fn sharing(&self, other: &DenseF32) -> Option<DenseF32> {
        (!Arc::ptr_eq(&self.weights, &other.weights) && *self.weights == *other.weights)
            .then(|| DenseF32 { weights: Arc::clone(&other.weights), ..self.clone() })
    }
}

impl EvalOp for DenseF32 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let plain = input.try_as_plain_ram()?;
        let gathered;
        let x = match &self.gather {
            Some(g) => {
                gathered = g.rows_by_k(plain.as_slice::<f32>()?)?;
                gathered.as_slice()
            }
            None => plain.as_slice::<f32>()?,
        };
        let k = self.weights.k;
        ensure!(k > 0 && x.len() % k == 0, "DenseF32: {} input values for k = {k}", x.len());
        let rows = x.len() / k;
        // SAFETY: f32 has no invalid bit patterns, and the matmul below writes every element before anything reads it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape)? };
        ensure!(out.len() == rows * self.weights.n, "DenseF32: output {:?} for {rows} rows", self.output_shape);
        {
            let mut out_plain = out.try_as_plain_ram_mut()?;
            matmul_then(x, rows, &self.weights, out_plain.as_slice_mut::<f32>()?, pool_threads(), self.activation)?;
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for DenseF32 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type(), "DenseF32 takes one f32 tensor");
        Ok(tvec!(f32::fact(&*self.output_shape)))
    }

    as_op!();
}

/// The GEMM an `EinSum` node is, if it is one with a constant f32 operand: which input is the activation, and the
/// weight packed (bias not yet folded).
struct Gemm {
    activation: OutletId,
    k: usize,
    n: usize,
    /// Element (kk, col) of the weight is at `k_offsets[kk] + n_offsets[col]` in the constant's data.
    k_offsets: Vec<usize>,
    n_offsets: Vec<usize>,
    weight: Arc<Tensor>,
    /// Where the activation is not rows × K row-major (a patch embedding whose transposes tract folded into the
    /// matmul): where each of its rows and k steps is.
    gather: Option<Arc<Gather>>,
}

/// An activation read as rows × K: element (row, kk) is at `rows[row] + ks[kk]`.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct Gather {
    rows: Vec<usize>,
    ks: Vec<usize>,
}

impl Gather {
    fn rows_by_k(&self, x: &[f32]) -> TractResult<Vec<f32>> {
        let last = self.rows.iter().max().copied().unwrap_or(0) + self.ks.iter().max().copied().unwrap_or(0);
        ensure!(
            last < x.len() || self.rows.is_empty() || self.ks.is_empty(),
            "DenseF32: the input has {} values",
            x.len()
        );
        Ok(self.rows.iter().flat_map(|&r| self.ks.iter().map(move |&kk| x[r + kk])).collect())
    }
}

fn as_gemm(model: &TypedModel, node: &TypedNode) -> TractResult<Option<Gemm>> {
    let Some(op) = node.op_as::<EinSum>() else { return Ok(None) };
    if op.q_params.is_some() || op.operating_dt != f32::datum_type() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let facts = model.node_input_facts(node.id)?;
    let (wi, weight) = match (&facts[0].konst, &facts[1].konst) {
        (None, Some(w)) => (1, w.clone()),
        (Some(w), None) => (0, w.clone()),
        _ => return Ok(None),
    };
    let ai = 1 - wi;
    if weight.datum_type() != f32::datum_type() || facts[ai].datum_type != f32::datum_type() {
        return Ok(None);
    }
    let Some(act_shape) = facts[ai].shape.as_concrete().map(|s| s.to_vec()) else { return Ok(None) };
    let out_fact = model.outlet_fact(node.id.into())?;
    let Some(out_shape) = out_fact.shape.as_concrete().map(|s| s.to_vec()) else { return Ok(None) };
    let w_shape = weight.shape().to_vec();
    // Every axis with a size above 1 is m (activation and output), k (activation and weight) or n (weight and
    // output), each once per tensor.
    let mut m_axes = vec![]; // (position in act, position in out, size)
    let mut k_axes = vec![]; // (position in act, position in w, size)
    let mut n_axes = vec![]; // (position in w, position in out, size)
    for axis in op.axes.iter_all_axes() {
        let (a, w, o) = (&axis.inputs[ai], &axis.inputs[wi], &axis.outputs[0]);
        if a.len() > 1 || w.len() > 1 || o.len() > 1 {
            return Ok(None);
        }
        let size = a
            .first()
            .map(|&p| act_shape[p])
            .or(w.first().map(|&p| w_shape[p]))
            .or(o.first().map(|&p| out_shape[p]))
            .unwrap_or(1);
        if size == 1 {
            continue;
        }
        match (a.first(), w.first(), o.first()) {
            (Some(&pa), None, Some(&po)) => m_axes.push((pa, po, size)),
            (Some(&pa), Some(&pw), None) => k_axes.push((pa, pw, size)),
            (None, Some(&pw), Some(&po)) => n_axes.push((pw, po, size)),
            _ => return Ok(None),
        }
    }
    if k_axes.is_empty() || n_axes.is_empty() {
        return Ok(None);
    }
    // The output must be rows × N row-major: its m axes before its n axes. Rows are numbered in the output's order,
    // k steps in the activation's; the activation itself may be in any layout (read through a `Gather` if it is not
    // rows × K row-major).
    let by = |v: &mut Vec<(usize, usize, usize)>, f: fn(&(usize, usize, usize)) -> usize| v.sort_by_key(f);
    by(&mut k_axes, |a| a.0);
    by(&mut n_axes, |a| a.1);
    by(&mut m_axes, |a| a.1);
    let last_m_out = m_axes.iter().map(|a| a.1).max();
    let first_n_out = n_axes.iter().map(|a| a.1).min().unwrap_or(0);
    if last_m_out.is_some_and(|m| m > first_n_out) {
        return Ok(None);
    }
    let k: usize = k_axes.iter().map(|a| a.2).product();
    let n: usize = n_axes.iter().map(|a| a.2).product();
    let w_strides = Tensor::natural_strides(&w_shape);
    // Offset of (kk, col): kk split row-major over the k axes in activation order, col over the n axes in output order.
    let offset_of = |axes: &[(usize, usize, usize)], pos_in_w: fn(&(usize, usize, usize)) -> usize, mut idx: usize| {
        let mut off = 0usize;
        for a in axes.iter().rev() {
            off += (idx % a.2) * w_strides[pos_in_w(a)] as usize;
            idx /= a.2;
        }
        off
    };
    let k_off: Vec<usize> = (0..k).map(|kk| offset_of(&k_axes, |a| a.1, kk)).collect();
    let n_off: Vec<usize> = (0..n).map(|c| offset_of(&n_axes, |a| a.0, c)).collect();
    let act_strides = Tensor::natural_strides(&act_shape);
    let act_offset = |axes: &[(usize, usize, usize)], mut idx: usize| {
        let mut off = 0usize;
        for a in axes.iter().rev() {
            off += (idx % a.2) * act_strides[a.0] as usize;
            idx /= a.2;
        }
        off
    };
    let rows: usize = m_axes.iter().map(|a| a.2).product();
    let gather = Gather {
        rows: (0..rows).map(|r| act_offset(&m_axes, r)).collect(),
        ks: (0..k).map(|kk| act_offset(&k_axes, kk)).collect(),
    };
    let row_major = gather.rows.iter().enumerate().all(|(r, &o)| o == r * k)
        && gather.ks.iter().enumerate().all(|(kk, &o)| o == kk);
    let gather = (!row_major).then(|| Arc::new(gather));
    Ok(Some(Gemm { activation: node.inputs[ai], k, n, k_offsets: k_off, n_offsets: n_off, weight, gather }))
}

/// The bias added to `node`'s output by its only reader, if that is an `Add` of a constant along the last output axis.
fn folded_bias(model: &TypedModel, node: &TypedNode, n: usize) -> TractResult<Option<(usize, Vec<f32>)>> {
    let out = OutletId::new(node.id, 0);
    let readers = &node.outputs[0].successors;
    if readers.len() != 1 || model.output_outlets()?.contains(&out) {
        return Ok(None);
    }
    let add = model.node(readers[0].node);
    if add.op().name() != "Add" || add.inputs.len() != 2 {
        return Ok(None);
    }
    let other = add.inputs[1 - readers[0].slot];
    let Some(b) = model.outlet_fact(other)?.konst.clone() else { return Ok(None) };
    let out_fact = model.outlet_fact(out)?;
    if b.datum_type() != f32::datum_type()
        || b.len() != n
        || *b.shape().last().unwrap_or(&0) != n
        || b.rank() > out_fact.rank()
        || model.outlet_fact(add.id.into())?.shape != out_fact.shape
        || out_fact.shape.last().and_then(|d| d.to_usize().ok()) != Some(n)
    {
        return Ok(None);
    }
    let values = b.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
    Ok(Some((add.id, values)))
}

/// Puts a [`DenseF32`] in place of every f32 matmul with a constant operand (and of the bias `Add` after it) in a
/// decluttered model, and folds a QuickGELU after one into it; returns how many of each. Does nothing where the CPU
/// has neither AVX-512F nor AVX2 with FMA.
pub fn substitute(model: &mut TypedModel) -> TractResult<usize> {
    if !available() {
        return Ok(0);
    }
    let (mut done, started, mut packing) = (0, std::time::Instant::now(), std::time::Duration::ZERO);
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(gemm) = as_gemm(model, node)? else {
            if let Some(op) = node.op_as::<EinSum>() {
                let facts = model.node_input_facts(id)?;
                if facts.iter().any(|f| f.konst.is_some()) {
                    tracing::debug!(node = %node.name, axes = %op.axes, "matmul left to tract (its layout is not rows × k)");
                }
            }
            continue;
        };
        let bias = folded_bias(model, node, gemm.n)?;
        let plain = gemm.weight.try_as_plain_ram()?;
        let w = plain.as_slice::<f32>()?;
        let t = std::time::Instant::now();
        let at = |kk: usize, col: usize| w[gemm.k_offsets[kk] + gemm.n_offsets[col]];
        let weights = PackedWeights::pack(gemm.k, gemm.n, at, bias.as_ref().map(|b| b.1.as_slice()));
        packing += t.elapsed();
        let last = bias.as_ref().map(|b| b.0).unwrap_or(id);
        let output_shape: TVec<usize> = model
            .outlet_fact(OutletId::new(last, 0))?
            .shape
            .as_concrete()
            .map(|s| s.into())
            .context("dense output shape")?;
        let op = DenseF32 {
            weights: Arc::new(weights),
            output_shape,
            gather: gemm.gather.clone(),
            activation: Activation::None,
        };
        let name = format!("{}.dense", model.node(last).name);
        substitute_node(model, &[gemm.activation], last, name, op)?;
        done += 1;
    }
    tracing::debug!(
        matmuls = done,
        packing_ms = packing.as_secs_f64() * 1e3,
        total_ms = started.elapsed().as_secs_f64() * 1e3,
        "constant-weight matmuls moved to the agent's kernel"
    );
    Ok(done)
}

impl ActivatedMatmul for DenseF32 {
    fn activation(&self) -> Activation {
        self.activation
    }

    fn then(&self, activation: Activation) -> Self {
        DenseF32 { activation, ..self.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: &[f32], rows: usize, k: usize, w: &[f32], n: usize, bias: Option<&[f32]>) -> Vec<f32> {
        let mut out = vec![0f32; rows * n];
        for r in 0..rows {
            for c in 0..n {
                let mut s = bias.map(|b| b[c] as f64).unwrap_or(0.0);
                for p in 0..k {
                    s += x[r * k + p] as f64 * w[p * n + c] as f64;
                }
                out[r * n + c] = s as f32;
            }
        }
        out
    }

    #[test]
    fn packed_rows_hold_every_value_where_the_kernel_reads_it() {
        for &(rows, k) in &[(1, 1), (1, 16), (10, 16), (9, 17), (50, 768), (49, 3072), (23, 45), (3, 200)] {
            let x: Vec<f32> = (0..rows * k).map(|i| i as f32).collect();
            let mut packed = vec![f32::NAN; 7];
            pack_rows(&x, rows, k, &mut packed);
            assert_eq!(packed.len(), rows * k);
            for r in 0..rows {
                let (r0, rr) = (r / MR * MR, MR.min(rows - r / MR * MR));
                for p in 0..k {
                    assert_eq!(packed[r0 * k + p * rr + (r - r0)], x[r * k + p], "rows={rows} k={k}: ({r}, {p})");
                }
            }
        }
    }

    /// The AVX2 shuffles directly, since an AVX-512 CPU packs with its gathers: every row count of a block (the 8-row
    /// transpose, the 2-row interleave, the single last row) and k with and without a tail of steps.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx2_transpose_puts_every_value_where_pack_rows_does() {
        if !cpu_isas().1 {
            return;
        }
        for rr in 1..=MR {
            for k in [8, 16, 21, 768] {
                let src: Vec<f32> = (0..rr * k).map(|i| i as f32).collect();
                let mut dst = vec![f32::NAN; rr * k];
                // SAFETY: AVX2 checked above; both slices hold rr × k values.
                let done = unsafe { x86::transpose_block_avx2(&src, &mut dst, rr, k) };
                assert_eq!(done, k / 8 * 8);
                for p in 0..k {
                    for r in 0..rr {
                        let got = dst[p * rr + r];
                        if p < done {
                            assert_eq!(got, src[r * k + p], "rr={rr} k={k}: ({r}, {p})");
                        } else {
                            assert!(got.is_nan(), "rr={rr} k={k}: step {p} past the returned count was written");
                        }
                    }
                }
            }
        }
    }

    /// Every kernel this CPU can run (an AVX-512 machine tests the AVX2 one too).
    fn isas_here() -> Vec<Isa> {
        let (avx512, avx2) = cpu_isas();
        [(avx512, Isa::Avx512), (avx2, Isa::Avx2Fma)].into_iter().filter(|(has, _)| *has).map(|(_, i)| i).collect()
    }

    #[test]
    fn every_shape_edge_matches_a_plain_product() {
        if !available() {
            eprintln!("no AVX-512F or AVX2 here: the kernel is not used, nothing to test");
            return;
        }
        // Rows across the 10-row blocks, k across the 64 blocks, n across the 32-column panels (partial ones too).
        for &(rows, k, n) in &[(1, 1, 1), (10, 64, 32), (11, 65, 33), (50, 768, 96), (7, 130, 17), (23, 3, 70)] {
            let x: Vec<f32> = (0..rows * k).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.05).collect();
            let w: Vec<f32> = (0..k * n).map(|i| ((i * 13 % 29) as f32 - 14.0) * 0.01).collect();
            let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 1.0).collect();
            for with_bias in [false, true] {
                let b = with_bias.then_some(bias.as_slice());
                let packed = PackedWeights::pack(k, n, |p, c| w[p * n + c], b);
                let want = reference(&x, rows, k, &w, n, b);
                for (isa, threads) in isas_here().into_iter().flat_map(|i| [(i, 1), (i, 3)]) {
                    let mut got = vec![f32::NAN; rows * n];
                    matmul_on(isa, &x, rows, &packed, &mut got, threads, Activation::None).expect("runs");
                    for (g, e) in got.iter().zip(&want) {
                        assert!(
                            (g - e).abs() <= 1e-4 * (1.0 + e.abs()),
                            "{isa:?} {rows}x{k}x{n} bias={with_bias} threads={threads}: {g} vs {e}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn quick_gelu_matches_its_definition_and_runs_inside_the_product() {
        let mut worst = 0f64;
        let mut y = -30.0f32;
        while y <= 30.0 {
            let want = y as f64 / (1.0 + (-1.702 * y as f64).exp());
            let got = Activation::QuickGelu { alpha_bits: 1.702f32.to_bits() }.apply(y) as f64;
            worst = worst.max((got - want).abs() / want.abs().max(1e-3));
            y += 0.0037;
        }
        assert!(worst < 1e-6, "worst relative error {worst}");
        if !available() {
            return;
        }
        let (rows, k, n) = (13, 70, 45);
        let x: Vec<f32> = (0..rows * k).map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.1).collect();
        let w: Vec<f32> = (0..k * n).map(|i| ((i * 7 % 19) as f32 - 9.0) * 0.03).collect();
        let packed = PackedWeights::pack(k, n, |p, c| w[p * n + c], None);
        let gelu = Activation::QuickGelu { alpha_bits: 1.702f32.to_bits() };
        let (mut plain, mut fused) = (vec![0f32; rows * n], vec![0f32; rows * n]);
        for isa in isas_here() {
            matmul_on(isa, &x, rows, &packed, &mut plain, 1, Activation::None).expect("runs");
            matmul_on(isa, &x, rows, &packed, &mut fused, 2, gelu).expect("runs");
            for (p, f) in plain.iter().zip(&fused) {
                assert_eq!(gelu.apply(*p).to_bits(), f.to_bits(), "{isa:?}");
            }
        }
    }

    #[test]
    fn wrong_sizes_are_an_error() {
        if !available() {
            return;
        }
        let packed = PackedWeights::pack(4, 3, |_, _| 1.0, None);
        let mut out = vec![0f32; 6];
        assert!(matmul(&[0.0; 7], 2, &packed, &mut out, 1).is_err());
        assert!(matmul(&[0.0; 8], 2, &packed, &mut out[..5], 1).is_err());
    }
}
