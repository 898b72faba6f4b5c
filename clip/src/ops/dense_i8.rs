//! The int8 matmuls of `model quantize` files, run by the agent's own integer kernels.
//!
//! Why: tract runs `MatMulInteger` well where the CPU has VNNI or AMX, and on a generic loop elsewhere: on an
//! AVX-512 CPU without VNNI (BENCHMARKS.md) the int8 ViT-B/32 took 6× its f32 time. [`fuse_dense`] (int8_ops.rs, at
//! parse time) replaces each group `model quantize` writes — quantize the activation, `MatMulInteger` with a constant
//! int8 weight, rescale, add the bias — by one [`DenseI8`], which does the same arithmetic:
//!
//! - the activation is quantized per tensor exactly as the fused prologue does
//!   ([`crate::kernels::int8::symmetric_quantize`]), a row at a time on every pool worker once its scale is known;
//! - the product is exact in i32, as `MatMulInteger`'s, by one of three kinds of kernel (the weight's layout,
//!   chosen at load):
//!   - *pairs*: int8 values sign-extended to i16, pairs of k multiplied and added by `vpmaddwd` (AVX-512BW, AVX2);
//!   - *quads* without VNNI: the activation made unsigned by + 128 (taken off again exactly through each column's
//!     sum), four k values a step by `vpmaddubsw` then `vpmaddwd` with ones — `vpmaddubsw` saturates its pair sums,
//!     so only weights whose pairs stay within ±128 together take it (every `--weight-bits 7` file);
//!   - *quads* with VNNI: `vpdpbusd` (AVX-512 VNNI, AVX-VNNI) adds the four products into i32 without saturating,
//!     so every weight takes the quads layout, 8-bit ones included;
//! - each value is rescaled as the epilogue does: `acc as f32 * (s_x * s_w[col]) + bias[col]`, a multiply then an
//!   add (no fused multiply-add, which would round once instead of twice).
//!
//! So its result is the file's, bit for bit, whichever kernel runs (tests). Data movement is dense.rs's: the weight
//! packed at load into panels of 32 columns (k-pair- or k-quad-major: a column's two or four int8 values side by
//! side), the activations repacked per call into blocks of 10 rows, k in blocks that stay in L1, panels taken one at
//! a time by tract's pool workers.
//!
//! The VNNI kernels could not be run on any machine this was built on (none had VNNI, and QEMU 7.2 and 10.0 emulate
//! neither VNNI extension). What is tested here is their code with `vpdpbusd` computed exactly in AVX2 instead (the
//! same macro, another dot-product step); and [`isa`] takes a VNNI kernel only after it has computed a test product
//! bit for bit as the portable kernel does on the CPU itself, so an error in the one untested instruction falls back
//! to the AVX-512BW or AVX2 kernel with a warning instead of wrong embeddings.

use crate::kernels::activation::Activation;
#[cfg(test)]
use crate::kernels::int8::symmetric_quantize;
use crate::kernels::int8::{quantize_with_inline, symmetric_scale_inline};
use crate::kernels::pool::{on_pool_prepared, pool_threads, SendPtr};
use crate::rewrite::ActivatedMatmul;
use std::sync::Arc;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

/// Columns per weight panel.
const NR: usize = 32;
/// Rows per row block.
const MR: usize = 10;
/// Bytes of a panel's k block (8 KB, as dense.rs's: it stays in L1 while every row block uses it).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
const STEP_BLOCK_BYTES: usize = 8192;
/// The largest k whose i32 sums cannot overflow (127 × 127 × k < 2³¹).
pub const MAX_K: usize = 133_000;

/// The int8 kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum IsaI8 {
    /// AVX-512 VNNI: `vpdpbusd` on zmm (four products of unsigned × signed bytes added into each i32, exactly), so
    /// every weight takes the quads layout; the pairs layout, if a weight has it, on the AVX-512BW kernel.
    #[serde(rename = "avx512-vnni")]
    Avx512Vnni,
    /// `vpmaddwd` on zmm: a 10 × 32 tile in 20 registers.
    #[serde(rename = "avx512-bw")]
    Avx512Bw,
    /// AVX-VNNI: `vpdpbusd` on ymm, as [`IsaI8::Avx512Vnni`] with the AVX2 tiles.
    AvxVnni,
    /// `vpmaddwd` on ymm: 3 × 32 tiles in 12 registers.
    Avx2,
    /// SSE2's `pmaddwd` on xmm, 4 rows × 8 columns (x86-64 without AVX2: SSE2 is in every x86-64 CPU).
    Sse2,
    /// Plain Rust, for any CPU (what the others are tested against).
    Portable,
}

impl IsaI8 {
    /// Whether the kernel adds unsigned × signed byte products without saturating (`vpdpbusd`): then any int8
    /// weight, not only one within ±63 pairwise, can take the quads layout.
    pub fn has_vnni(self) -> bool {
        matches!(self, IsaI8::Avx512Vnni | IsaI8::AvxVnni)
    }
}

/// The int8 kernel this CPU runs: AVX-512 VNNI, AVX-512BW, AVX-VNNI, AVX2, then SSE2 on any other x86-64 CPU, in
/// that order of preference; elsewhere none (tract's `MatMulInteger` stays: on aarch64 tract has NEON integer
/// kernels of its own, and the portable kernel is slower than tract's plain loop). On x86-64 without AVX2 the SSE2
/// kernel is 2.4× faster than tract's int8 loop (and faster than the f32 file on tract), measured in BENCHMARKS.md.
/// `FAILRAG_DENSE_ISA=avx2`, `=sse2` or `=portable` picks that kernel. A VNNI kernel is taken only once it has
/// computed a test product exactly as the portable kernel does on this CPU ([`agrees_with_portable`]): the VNNI
/// kernels were written on machines without VNNI (first run on an AMD Zen 5 EPYC), so every CPU checks them before
/// trusting them.
pub fn isa() -> Option<IsaI8> {
    static CHOSEN: std::sync::OnceLock<Option<IsaI8>> = std::sync::OnceLock::new();
    *CHOSEN.get_or_init(|| {
        let usable = |isa: IsaI8| {
            runs_here(isa)
                && (!isa.has_vnni() || {
                    let agrees = agrees_with_portable(isa);
                    if !agrees {
                        tracing::warn!(
                            ?isa,
                            "the int8 VNNI kernel disagreed with the portable one on a test product; not using it"
                        );
                    }
                    agrees
                })
        };
        choose(crate::kernels::cpu::requested_isa().as_deref(), usable)
    })
}

/// The kernel [`isa`] takes, given what `FAILRAG_DENSE_ISA` asks for and which kernels are usable here.
fn choose(requested: Option<&str>, usable: impl Fn(IsaI8) -> bool) -> Option<IsaI8> {
    match requested {
        Some("portable") => Some(IsaI8::Portable),
        Some("avx2") if usable(IsaI8::Avx2) => Some(IsaI8::Avx2),
        Some("sse2") if usable(IsaI8::Sse2) => Some(IsaI8::Sse2),
        _ => [IsaI8::Avx512Vnni, IsaI8::Avx512Bw, IsaI8::AvxVnni, IsaI8::Avx2, IsaI8::Sse2]
            .into_iter()
            .find(|i| usable(*i)),
    }
}

/// Whether `isa` computes a product of every int8 weight value (−128 and ±127 included), over k with a tail and
/// across k blocks, bit for bit as the portable kernel does.
pub fn agrees_with_portable(isa: IsaI8) -> bool {
    let (rows, k, n) = (13, 1029, 40);
    let x: Vec<f32> = (0..rows * k).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.05).collect();
    let w: Vec<i8> = (0..k * n).map(|i| (i * 13 % 256) as u8 as i8).collect();
    let scales: Vec<f32> = (0..n).map(|i| 0.001 + i as f32 * 1e-4).collect();
    let quads = if isa.has_vnni() { Quads::Always } else { Quads::WhereExact };
    let packed = PackedI8::pack(k, n, |p, c| w[p * n + c], &scales, None, quads);
    let plain = PackedI8::pack(k, n, |p, c| w[p * n + c], &scales, None, Quads::Never);
    let (mut got, mut want) = (vec![f32::NAN; rows * n], vec![f32::NAN; rows * n]);
    let ran = matmul_on(isa, &x, rows, RowImages::ONE, 1e-12, &packed, &mut got, 1, Activation::None).and_then(|_| {
        matmul_on(IsaI8::Portable, &x, rows, RowImages::ONE, 1e-12, &plain, &mut want, 1, Activation::None)
    });
    ran.is_ok() && got.iter().zip(&want).all(|(g, e)| g.to_bits() == e.to_bits())
}

/// What this CPU has of the int8 kernels' instruction sets.
#[derive(Clone, Copy)]
struct CpuI8 {
    avx512bw: bool,
    avx512vnni: bool,
    avx2: bool,
    avxvnni: bool,
}

fn cpu_isas() -> CpuI8 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let avx512bw = has!("avx512f") && has!("avx512bw");
        CpuI8 {
            avx512bw,
            avx512vnni: avx512bw && has!("avx512vnni"),
            avx2: has!("avx2"),
            avxvnni: has!("avx2") && has!("avxvnni"),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        CpuI8 { avx512bw: false, avx512vnni: false, avx2: false, avxvnni: false }
    }
}

fn runs_here(isa: IsaI8) -> bool {
    let cpu = cpu_isas();
    match isa {
        IsaI8::Avx512Vnni => cpu.avx512vnni,
        IsaI8::Avx512Bw => cpu.avx512bw,
        IsaI8::AvxVnni => cpu.avxvnni,
        IsaI8::Avx2 => cpu.avx2,
        IsaI8::Sse2 => cfg!(target_arch = "x86_64"),
        IsaI8::Portable => true,
    }
}

/// Which weights [`PackedI8::pack`] puts in the quads layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quads {
    /// None: the pairs layout for every weight.
    Never,
    /// Those no pair of which can saturate `vpmaddubsw` (every 7-bit weight); the others in pairs.
    WhereExact,
    /// Every weight: for the VNNI kernels, whose `vpdpbusd` does not saturate.
    Always,
}

/// How a packed weight's k steps are grouped, which decides the kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Layout {
    /// Two k values per column per step, for `vpmaddwd` on i16 (any int8 weight).
    Pairs,
    /// Four k values per column per step, for `vpmaddubsw` (the activation made unsigned by + 128) then `vpmaddwd`
    /// by ones: possible only when no pair of a step can saturate `vpmaddubsw`'s i16 sum, that is when
    /// `|w[k]| + |w[k + 1]| <= 128` for every pair it adds (255 × 128 = 32640 < 32767). A file of `model quantize`
    /// (weights within ±63 since it writes 7-bit weights) always is; 1.4× fewer instructions per product than pairs.
    Quads,
}

impl Layout {
    /// k values per column per step.
    fn group(self) -> usize {
        match self {
            Layout::Pairs => 2,
            Layout::Quads => 4,
        }
    }
}

/// A `k × n` int8 weight in panels of [`NR`] columns (the last zero-padded), each in steps of
/// [`Layout::group`] k values: step p of panel j holds, for its columns c, `w[g p][c] … w[g p + g - 1][c]` side by
/// side (0 past k). With the column scales, the bias, and for [`Layout::Quads`] each column's sum (the + 128 shift
/// of the activations adds 128 × that to the product, taken off again exactly).
#[derive(Debug, Clone, PartialEq)]
pub struct PackedI8 {
    pub k: usize,
    pub n: usize,
    pub layout: Layout,
    /// Whether no pair of the weight can saturate `vpmaddubsw` (so the non-VNNI quads kernels may run it).
    exact_on_maddubs: bool,
    steps: usize,
    panels: Vec<i8>,
    column_sums: Vec<i32>,
    scales: Vec<f32>,
    bias: Option<Vec<f32>>,
}

impl PackedI8 {
    /// Packs the weight whose element (kk, col) is `at(kk, col)`, with one scale per column and maybe a bias, in
    /// the quads layout where `quads` says so, else in pairs.
    pub fn pack(
        k: usize,
        n: usize,
        at: impl Fn(usize, usize) -> i8,
        scales: &[f32],
        bias: Option<&[f32]>,
        quads: Quads,
    ) -> Self {
        let fits_quads = (0..n).all(|col| {
            (0..k).step_by(2).all(|kk| {
                let second = if kk + 1 < k { at(kk + 1, col).unsigned_abs() } else { 0 };
                at(kk, col).unsigned_abs() as u32 + second as u32 <= 128
            })
        });
        let layout = match quads {
            Quads::Always => Layout::Quads,
            Quads::WhereExact if fits_quads => Layout::Quads,
            _ => Layout::Pairs,
        };
        let group = layout.group();
        let steps = k.div_ceil(group);
        let panel_count = n.div_ceil(NR);
        let step_bytes = NR * group;
        let mut panels = vec![0i8; panel_count * steps * step_bytes];
        for (j, panel) in panels.chunks_exact_mut((steps * step_bytes).max(1)).enumerate().take(panel_count) {
            for (p, step) in panel.chunks_exact_mut(step_bytes).enumerate() {
                for c in 0..NR {
                    let col = j * NR + c;
                    for i in 0..group {
                        let kk = group * p + i;
                        if col < n && kk < k {
                            step[group * c + i] = at(kk, col);
                        }
                    }
                }
            }
        }
        let column_sums = match layout {
            Layout::Quads => (0..n).map(|col| (0..k).map(|kk| at(kk, col) as i32).sum()).collect(),
            Layout::Pairs => Vec::new(),
        };
        PackedI8 {
            k,
            n,
            layout,
            exact_on_maddubs: fits_quads,
            steps,
            panels,
            column_sums,
            scales: scales.to_vec(),
            bias: bias.map(<[f32]>::to_vec),
        }
    }

    fn panel_count(&self) -> usize {
        self.n.div_ceil(NR)
    }

    /// Bytes of one panel.
    fn panel_len(&self) -> usize {
        self.steps * NR * self.layout.group()
    }
}

impl std::hash::Hash for PackedI8 {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        (self.k, self.n, self.layout, self.panels.len(), self.bias.is_some()).hash(state);
    }
}

impl Eq for PackedI8 {}

/// Which image of a batch each row of an activation belongs to: image `(r / stride) % images` (the batch axis
/// with `stride` rows under each of its steps). Each image's rows are quantized with a scale of their own, so an
/// image's result does not depend on the others in its batch: exactly what a pass of that image alone computes.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub(crate) struct RowImages {
    pub images: usize,
    pub stride: usize,
}

impl RowImages {
    /// No batch: one scale for the whole tensor, as the file's nodes compute it.
    pub(crate) const ONE: RowImages = RowImages { images: 1, stride: 1 };

    #[inline(always)]
    fn of(self, row: usize) -> usize {
        (row / self.stride) % self.images
    }
}

/// `out[rows × n] = activation(dequantize(quantize(x) · W))` as [`DenseI8`] computes it, on `isa` (which this CPU
/// must have) and `threads` of tract's pool, each image's rows (`images`) quantized with their own scale.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_on(
    isa: IsaI8,
    x: &[f32],
    rows: usize,
    images: RowImages,
    eps: f32,
    w: &PackedI8,
    out: &mut [f32],
    threads: usize,
    activation: Activation,
) -> TractResult<()> {
    ensure!(images.images >= 1 && images.stride >= 1, "int8 matmul: {images:?}");
    ensure!(
        x.len() == rows * w.k && out.len() == rows * w.n,
        "int8 matmul: {} and {} values for {rows} rows of k = {}, n = {}",
        x.len(),
        out.len(),
        w.k,
        w.n
    );
    ensure!(w.scales.len() == w.n && w.bias.as_ref().is_none_or(|b| b.len() == w.n), "int8 matmul: {} scales", w.n);
    ensure!(runs_here(isa), "this CPU has no {isa:?}");
    ensure!(
        w.layout == Layout::Pairs
            || w.exact_on_maddubs
            || isa.has_vnni()
            || matches!(isa, IsaI8::Portable | IsaI8::Sse2),
        "int8 matmul: a weight packed for VNNI (pairs that would saturate vpmaddubsw) on the {isa:?} kernel"
    );
    if rows == 0 || w.n == 0 {
        return Ok(());
    }
    // The buffers are kept per thread, as dense.rs's (a fresh one if a second matmul meets the first on a thread).
    thread_local! {
        static BUFFERS: std::cell::RefCell<(Vec<i8>, Vec<i32>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
    }
    BUFFERS.with(|cell| match cell.try_borrow_mut() {
        Ok(mut b) => {
            let (q, packed) = &mut *b;
            multiply(isa, x, rows, images, eps, w, out, threads, activation, q, packed)
        }
        Err(_) => multiply(isa, x, rows, images, eps, w, out, threads, activation, &mut Vec::new(), &mut Vec::new()),
    });
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn multiply(
    isa: IsaI8,
    x: &[f32],
    rows: usize,
    images: RowImages,
    eps: f32,
    w: &PackedI8,
    out: &mut [f32],
    threads: usize,
    activation: Activation,
    q: &mut Vec<i8>,
    packed: &mut Vec<i32>,
) {
    q.resize(x.len(), 0);
    // Outside the portable kernel (the only one off x86-64) the steps around the kernel are compiled for AVX2: the
    // SIMD kernels run only where `runs_here` found their instruction set, and each of those CPUs has AVX2 (AVX-512BW
    // implies it, AVX-VNNI is checked with it); 8 lanes where the baseline build has SSE2's 4. They were a fifth of the int8 pass on one thread.
    // (SSE2's kernel reads the rows as the portable one does, and runs on CPUs without AVX2.)
    let portable = matches!(isa, IsaI8::Portable | IsaI8::Sse2);
    let scale_of = |values: &[f32]| {
        // SAFETY: AVX2 is on this CPU when the kernel is not the portable one (above).
        #[cfg(target_arch = "x86_64")]
        let s = if portable { symmetric_scale_inline(values, eps) } else { unsafe { x86::scale(values, eps) } };
        #[cfg(not(target_arch = "x86_64"))]
        let s = symmetric_scale_inline(values, eps);
        s
    };
    let k = w.k;
    // One scale per image: the largest of its rows' (the scale is max(|x|, eps) / 127, and a NaN anywhere makes it
    // NaN, so the largest row scale is the scale of all its rows, bit for bit).
    let s_x: Vec<f32> = if images.images == 1 {
        vec![scale_of(x)]
    } else {
        let mut s = vec![0f32; images.images];
        for (r, row) in x.chunks_exact(k.max(1)).take(rows).enumerate() {
            let (v, g) = (scale_of(row), &mut s[images.of(r)]);
            *g = if v.is_nan() || g.is_nan() { f32::NAN } else { g.max(v) };
        }
        s
    };
    // The epilogue's order: the scale product first, then the multiply.
    let scales: Vec<f32> = s_x.iter().flat_map(|s| w.scales.iter().map(move |s_w| s * s_w)).collect();
    if !portable {
        packed.resize(rows * w.steps, 0);
    }
    let scales = &scales[..];
    let (q_len, packed_len) = (q.len(), packed.len());
    let (q_ptr, packed_ptr) = (SendPtr(q.as_mut_ptr()), SendPtr(packed.as_mut_ptr()));
    // Phase one on every worker, in parts of a row block × CHUNK values of k (a part's packed steps are one run of
    // memory: parts of single rows would share cache lines between threads): quantize with the scale of the whole
    // tensor, and pack.
    const CHUNK: usize = 256;
    let chunks = k.div_ceil(CHUNK);
    let prepare = |part: usize| {
        let (r0, k0) = ((part / chunks) * MR, (part % chunks) * CHUNK);
        let k1 = (k0 + CHUNK).min(k);
        for r in r0..(r0 + MR).min(rows) {
            let x_part = &x[r * k + k0..r * k + k1];
            // SAFETY: row r's values k0..k1 of `q`, written by this part only; nothing reads them meanwhile.
            let q_part = unsafe { std::slice::from_raw_parts_mut(q_ptr.get().add(r * k + k0), k1 - k0) };
            #[cfg(target_arch = "x86_64")]
            if !portable {
                // SAFETY: AVX2 (above); row r's steps from k0 of the packed rows, which only this part writes.
                unsafe {
                    x86::quantize_with(x_part, s_x[images.of(r)], q_part);
                    pack_row(q_part, k0 / w.layout.group(), w.steps, r, rows, w.layout, packed_ptr.get());
                }
                continue;
            }
            quantize_with_inline(x_part, s_x[images.of(r)], q_part);
        }
    };
    let panels = w.panel_count();
    let out_ptr = SendPtr(out.as_mut_ptr());
    let next = std::sync::atomic::AtomicUsize::new(0);
    let worker = || {
        // SAFETY: every row was quantized and packed before any worker gets here (on_pool_prepared), and nothing
        // writes the buffers any more.
        let (q, packed) = unsafe {
            (
                std::slice::from_raw_parts(q_ptr.get().cast_const(), q_len),
                std::slice::from_raw_parts(packed_ptr.get().cast_const(), packed_len),
            )
        };
        let mut tile = vec![0i32; rows * NR];
        loop {
            let j = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            if j >= panels {
                break;
            }
            // SAFETY (each arm): `runs_here(isa)` was checked by `matmul_on`; `packed` holds `rows` rows of
            // `w.steps` packed steps of this layout; `tile` holds rows × NR values.
            #[cfg(target_arch = "x86_64")]
            match (isa, w.layout) {
                (IsaI8::Portable, _) => panel_portable(q, rows, w, j, &mut tile),
                // SAFETY: SSE2 is part of x86-64 itself: every CPU this build runs on has it.
                (IsaI8::Sse2, _) => unsafe { x86::panel_sse2(q, rows, w, j, &mut tile) },
                // SAFETY: as above.
                (IsaI8::Avx512Bw | IsaI8::Avx512Vnni, Layout::Pairs) => unsafe {
                    x86::panel_avx512(packed, rows, w, j, &mut tile)
                },
                // SAFETY: as above.
                (IsaI8::Avx512Vnni, Layout::Quads) => unsafe { x86::panel_avx512_vnni(packed, rows, w, j, &mut tile) },
                // SAFETY: as above.
                (IsaI8::Avx512Bw, Layout::Quads) => unsafe { x86::panel_avx512_u8(packed, rows, w, j, &mut tile) },
                // SAFETY: as above.
                (IsaI8::Avx2 | IsaI8::AvxVnni, Layout::Pairs) => unsafe {
                    x86::panel_avx2(packed, rows, w, j, &mut tile)
                },
                // SAFETY: as above.
                (IsaI8::AvxVnni, Layout::Quads) => unsafe { x86::panel_avxvnni(packed, rows, w, j, &mut tile) },
                // SAFETY: as above.
                (IsaI8::Avx2, Layout::Quads) => unsafe { x86::panel_avx2_u8(packed, rows, w, j, &mut tile) },
            }
            #[cfg(not(target_arch = "x86_64"))]
            {
                let _ = packed;
                panel_portable(q, rows, w, j, &mut tile);
            }
            #[cfg(target_arch = "x86_64")]
            if !portable {
                // SAFETY: panel j's columns of every row, which only this worker writes (one panel, one worker);
                // AVX2 outside the portable kernel (as above).
                unsafe { x86::dequantize_panel(&mut tile, rows, images, w, j, scales, out_ptr.get(), activation) };
                continue;
            }
            // SAFETY: panel j's columns of every row, which only this worker writes.
            unsafe { dequantize_panel(&mut tile, rows, images, w, j, scales, out_ptr.get(), activation, portable) };
        }
    };
    on_pool_prepared(threads, panels, rows.div_ceil(MR) * chunks, prepare, worker);
}

/// Writes panel `j`'s `rows × valid` outputs from its i32 tile: `activation(acc as f32 * scale (+ bias))`, the
/// scales of row r's image (`scales`: n per image).
///
/// # Safety
///
/// `out` must be valid for `rows * w.n` writes, and nothing else may read or write panel `j`'s columns meanwhile.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn dequantize_panel(
    tile: &mut [i32],
    rows: usize,
    images: RowImages,
    w: &PackedI8,
    j: usize,
    scales: &[f32],
    out: *mut f32,
    activation: Activation,
    portable: bool,
) {
    let (c0, valid) = (j * NR, (w.n - j * NR).min(NR));
    // The + 128 of the activations in the quads layout, taken off: exact, so both layouts give the same sums (the
    // portable kernel reads unshifted activations, so nothing is added to take off).
    let mut shift = [0i32; NR];
    if w.layout == Layout::Quads && !portable {
        for (s, sum) in shift.iter_mut().zip(&w.column_sums[c0..c0 + valid]) {
            *s = 128 * sum;
        }
    }
    for (r, acc) in tile.chunks_exact_mut(NR).take(rows).enumerate() {
        for (a, s) in acc.iter_mut().zip(&shift) {
            *a -= s;
        }
        let first = images.of(r) * w.n + c0;
        let scales = &scales[first..first + valid];
        let acc = &*acc;
        // SAFETY: row r's columns c0 .. c0 + valid, inside `rows * w.n` (the contract).
        let dst = unsafe { std::slice::from_raw_parts_mut(out.add(r * w.n + c0), valid) };
        match &w.bias {
            Some(b) => {
                for (((d, a), s), b) in dst.iter_mut().zip(acc).zip(scales).zip(&b[c0..c0 + valid]) {
                    *d = activation.apply(*a as f32 * s + b);
                }
            }
            None => {
                for ((d, a), s) in dst.iter_mut().zip(acc).zip(scales) {
                    *d = activation.apply(*a as f32 * s);
                }
            }
        }
    }
}

/// The int8 activations in blocks of [`MR`] rows (the last one shorter), each block step-major: step p of row r in
/// the block starting at row r0 with rr rows is the i32 at `r0 * steps + p * rr + (r - r0)`. [`Layout::Pairs`]: the
/// k = 2p value as i16 in the low half, k = 2p + 1 in the high half; [`Layout::Quads`]: k = 4p … 4p + 3 as bytes,
/// each + 128 (unsigned, for `vpmaddubsw`). Past k: 0 (pairs) or 128 (quads; the weight there is 0 either way).
#[cfg(test)]
fn pack_activations(q: &[i8], rows: usize, k: usize, layout: Layout, packed: &mut Vec<i32>) {
    let steps = k.div_ceil(layout.group());
    packed.resize(rows * steps, 0);
    for (r, row) in q.chunks_exact(k).take(rows).enumerate() {
        // SAFETY: `packed` holds rows × steps values, and row r's are written by this call only.
        unsafe { pack_row(row, 0, steps, r, rows, layout, packed.as_mut_ptr()) };
    }
}

/// Writes the steps of row `r` (of `rows`) from step `first` on, from `values`, its int8 values from k = `first`
/// × group (to k's end, or a whole number of steps), where [`pack_activations`]'s layout puts them.
///
/// # Safety
///
/// `packed` must be valid for `rows * steps` writes, the steps written must be below `steps`, and nothing else may
/// touch them meanwhile.
#[inline(always)]
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
unsafe fn pack_row(values: &[i8], first: usize, steps: usize, r: usize, rows: usize, layout: Layout, packed: *mut i32) {
    let r0 = r - r % MR;
    let rr = MR.min(rows - r0);
    // Step p of this row is at `base + p * rr`, inside the block's rr × steps values.
    // SAFETY: r0 * steps + (r - r0) < rows * steps (the contract's size).
    let base = unsafe { packed.add(r0 * steps + (r - r0)) };
    if layout == Layout::Quads && values.len().is_multiple_of(4) {
        // Whole steps (every real model's k): + 128 on an i8 is its sign bit flipped, four bytes at once.
        for (p, v) in values.chunks_exact(4).enumerate() {
            let bytes = [v[0] as u8, v[1] as u8, v[2] as u8, v[3] as u8];
            // SAFETY: first + p < steps, so the step is inside the block (above).
            unsafe { *base.add((first + p) * rr) = (u32::from_le_bytes(bytes) ^ 0x8080_8080) as i32 };
        }
        return;
    }
    for (p, v) in values.chunks(layout.group()).enumerate() {
        let at = |i: usize| v.get(i).copied().unwrap_or(0);
        let step = match layout {
            Layout::Pairs => (at(0) as i16 as u16 as u32 | ((at(1) as i16 as u16 as u32) << 16)) as i32,
            Layout::Quads => {
                let u = |i: usize| (at(i) as i16 + 128) as u8;
                i32::from_le_bytes([u(0), u(1), u(2), u(3)])
            }
        };
        // SAFETY: as above.
        unsafe { *base.add((first + p) * rr) = step };
    }
}

/// Panel `j`'s i32 products for all rows, in plain Rust from the unpacked int8 activations (either layout): the
/// reference every other kernel is tested against, and the kernel of CPUs that have none of theirs.
fn panel_portable(q: &[i8], rows: usize, w: &PackedI8, j: usize, tile: &mut [i32]) {
    let panel = &w.panels[j * w.panel_len()..(j + 1) * w.panel_len()];
    for (r, acc) in tile.chunks_exact_mut(NR).take(rows).enumerate() {
        let row = &q[r * w.k..(r + 1) * w.k];
        let acc: &mut [i32; NR] = acc.try_into().expect("a tile row is NR values");
        match w.layout {
            Layout::Pairs => portable_row::<2>(row, panel, acc),
            Layout::Quads => portable_row::<4>(row, panel, acc),
        }
    }
}

/// One row of a panel's tile, `G` k values per step, on fixed-size steps and a column loop of constant length
/// (which the compiler unrolls; twice the speed of the same sums over iterators of slices). A row shorter than the
/// panel's steps (k padded to a whole step) reads zeros there.
fn portable_row<const G: usize>(row: &[i8], panel: &[i8], acc: &mut [i32; NR]) {
    acc.fill(0);
    for (x, step) in row.chunks(G).zip(panel.chunks_exact(NR * G)) {
        let mut xs = [0i32; G];
        for (d, s) in xs.iter_mut().zip(x) {
            *d = *s as i32;
        }
        for (c, a) in acc.iter_mut().enumerate() {
            let w = &step[c * G..c * G + G];
            let mut sum = 0i32;
            for g in 0..G {
                sum += xs[g] * w[g] as i32;
            }
            *a += sum;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Layout, PackedI8, MR, NR, STEP_BLOCK_BYTES};

    /// The SSE2 kernel's tile of panel `j` (as [`super::panel_portable`], from the rows `q` as they are): blocks of
    /// 4 rows × 8 columns; the weights sign-extended to i16 once per step and used by the four rows, each row's step
    /// broadcast, `pmaddwd` for the products summed in pairs. A quads step is two pairs: its two halves' sums are
    /// kept apart in the accumulators and added at the end (addition does not mind when). SSE2 is in every x86-64
    /// CPU, so this needs no detection; it is the int8 kernel of the x86-64 CPUs without AVX2.
    #[target_feature(enable = "sse2")]
    pub(super) fn panel_sse2(q: &[i8], rows: usize, w: &PackedI8, j: usize, tile: &mut [i32]) {
        use std::arch::x86_64::*;
        const ROWS: usize = 4;
        let g = w.layout.group();
        let panel = &w.panels[j * w.panel_len()..(j + 1) * w.panel_len()];
        let steps = w.steps;
        // Columns per block: 8 for pairs (16 weight bytes a step), 4 for quads (16 bytes too).
        let cols = 16 / g;
        // Each row's steps as broadcastable i32 (pairs: two i16) or i64 (quads: four i16), zero past k.
        let mut xs = vec![0i64; ROWS * steps];
        for r0 in (0..rows).step_by(ROWS) {
            let n = (rows - r0).min(ROWS);
            xs.fill(0);
            for i in 0..n {
                let row = &q[(r0 + i) * w.k..(r0 + i + 1) * w.k];
                for (s, x) in row.chunks(g).enumerate() {
                    let mut v = 0u64;
                    for (l, &b) in x.iter().enumerate() {
                        v |= (b as i16 as u16 as u64) << (16 * l);
                    }
                    xs[i * steps + s] = v as i64;
                }
            }
            for c0 in (0..NR).step_by(cols) {
                // Two accumulators a row: the block's columns' sums (pairs), or its halves' (quads).
                let mut acc = [[_mm_setzero_si128(); 2]; ROWS];
                for s in 0..steps {
                    let at = s * NR * g + c0 * g;
                    // SAFETY: 16 bytes of the panel from `at`: a block of `cols` columns × g of one step, inside
                    // the panel (NR is a multiple of `cols`); an unaligned load.
                    let wb = unsafe { _mm_loadu_si128(panel[at..at + 16].as_ptr().cast()) };
                    // Sign-extended to i16: each byte in the high half of its lane, shifted down arithmetically.
                    let lo = _mm_srai_epi16(_mm_unpacklo_epi8(wb, wb), 8);
                    let hi = _mm_srai_epi16(_mm_unpackhi_epi8(wb, wb), 8);
                    for (i, a) in acc.iter_mut().enumerate().take(n) {
                        let x = xs[i * steps + s];
                        let xv = match w.layout {
                            Layout::Pairs => _mm_set1_epi32(x as i32),
                            Layout::Quads => _mm_set1_epi64x(x),
                        };
                        a[0] = _mm_add_epi32(a[0], _mm_madd_epi16(xv, lo));
                        a[1] = _mm_add_epi32(a[1], _mm_madd_epi16(xv, hi));
                    }
                }
                for (i, a) in acc.iter().enumerate().take(n) {
                    let mut sums = [0i32; 8];
                    // SAFETY: 8 i32 of `sums`, unaligned stores.
                    unsafe {
                        _mm_storeu_si128(sums.as_mut_ptr().cast(), a[0]);
                        _mm_storeu_si128(sums.as_mut_ptr().add(4).cast(), a[1]);
                    }
                    let out = &mut tile[(r0 + i) * NR + c0..(r0 + i) * NR + c0 + cols];
                    match w.layout {
                        Layout::Pairs => out.copy_from_slice(&sums),
                        Layout::Quads => {
                            for (c, o) in out.iter_mut().enumerate() {
                                *o = sums[2 * c] + sums[2 * c + 1];
                            }
                        }
                    }
                }
            }
        }
    }

    /// [`crate::kernels::int8::symmetric_scale_inline`] compiled for AVX2.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn scale(x: &[f32], eps: f32) -> f32 {
        crate::kernels::int8::symmetric_scale_inline(x, eps)
    }

    /// [`crate::kernels::int8::quantize_with_inline`] compiled for AVX2.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn quantize_with(x: &[f32], scale: f32, out: &mut [i8]) {
        crate::kernels::int8::quantize_with_inline(x, scale, out)
    }

    /// [`super::dequantize_panel`] compiled for AVX2 (never the portable kernel's tile).
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2; otherwise as [`super::dequantize_panel`].
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn dequantize_panel(
        tile: &mut [i32],
        rows: usize,
        images: super::RowImages,
        w: &PackedI8,
        j: usize,
        scales: &[f32],
        out: *mut f32,
        activation: crate::kernels::activation::Activation,
    ) {
        // SAFETY: the caller's contract.
        unsafe { super::dequantize_panel(tile, rows, images, w, j, scales, out, activation, false) }
    }
    use std::arch::x86_64::*;

    /// One tile of the AVX-512BW pairs kernel: `R` rows × [`NR`] columns over `kp` pair steps. `x`: the row block at
    /// this k block (step-major, R i32 per step); `w`: the panel at this k block (64 bytes per step); `c`: the tile's
    /// i32 rows of NR, added to when `accumulate`, else overwritten; `prefetch`: 64 bytes of it fetched per step.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX-512F and AVX-512BW; `x` must be valid for `kp * R` reads, `w` for `kp * 64` bytes, `c`
    /// for `R * NR` reads and writes nothing else touches meanwhile. `prefetch` may point anywhere.
    #[target_feature(enable = "avx512f,avx512bw")]
    unsafe fn kernel_avx512<const R: usize>(
        kp: usize,
        x: *const i32,
        w: *const i8,
        c: *mut i32,
        accumulate: bool,
        prefetch: *const i8,
    ) {
        // SAFETY: every pointer is an argument offset within the extents of the `# Safety` section.
        unsafe {
            let mut acc = load_or_zero_512::<R>(c, accumulate);
            // Pointer bumps and intrinsic loads, not indices and `*p`: see dense.rs's kernel (the dev profile's checks).
            let (mut xp, mut wp, mut pf) = (x, w, prefetch);
            for _ in 0..kp {
                _mm_prefetch::<_MM_HINT_T0>(pf);
                let w0 = _mm512_cvtepi8_epi16(_mm256_loadu_si256(wp.cast()));
                let w1 = _mm512_cvtepi8_epi16(_mm256_loadu_si256(wp.wrapping_add(32).cast()));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm512_broadcastd_epi32(_mm_loadu_si32(xp.wrapping_add(r).cast()));
                    a[0] = _mm512_add_epi32(a[0], _mm512_madd_epi16(xv, w0));
                    a[1] = _mm512_add_epi32(a[1], _mm512_madd_epi16(xv, w1));
                }
                xp = xp.wrapping_add(R);
                wp = wp.wrapping_add(2 * NR);
                pf = pf.wrapping_add(64);
            }
            store_512(c, &acc);
        }
    }

    /// Defines a quads kernel on zmm: `kq` steps of four k values, unsigned activations (+ 128) times the int8 weight,
    /// each i32 lane's four products added to it by `$dot!(acc, x, w)`. `w`: 128 bytes per step; otherwise as
    /// [`kernel_avx512`].
    macro_rules! quads_kernel_512 {
        ($(#[$doc:meta])* $name:ident, $features:literal, $dot:ident) => {
            $(#[$doc])*
            ///
            /// # Safety
            ///
            /// As [`kernel_avx512`], with the CPU features this kernel is compiled for and `w` valid for `kq * 128`
            /// bytes.
            #[target_feature(enable = $features)]
            unsafe fn $name<const R: usize>(
                kq: usize,
                x: *const i32,
                w: *const i8,
                c: *mut i32,
                accumulate: bool,
                prefetch: *const i8,
            ) {
                // SAFETY: as in `kernel_avx512`.
                unsafe {
                    let mut acc = load_or_zero_512::<R>(c, accumulate);
                    let (mut xp, mut wp, mut pf) = (x, w, prefetch);
                    for _ in 0..kq {
                        _mm_prefetch::<_MM_HINT_T0>(pf);
                        let w0 = _mm512_loadu_si512(wp.cast());
                        let w1 = _mm512_loadu_si512(wp.wrapping_add(64).cast());
                        for (r, a) in acc.iter_mut().enumerate() {
                            let xv = _mm512_broadcastd_epi32(_mm_loadu_si32(xp.wrapping_add(r).cast()));
                            a[0] = $dot!(a[0], xv, w0);
                            a[1] = $dot!(a[1], xv, w1);
                        }
                        xp = xp.wrapping_add(R);
                        wp = wp.wrapping_add(4 * NR);
                        pf = pf.wrapping_add(64);
                    }
                    store_512(c, &acc);
                }
            }
        };
    }

    /// `vpmaddubsw` (pairs of products in i16, which the weight's layout keeps from saturating), then the pairs
    /// added into i32 by `vpmaddwd` with ones.
    macro_rules! dot_maddubs_512 {
        ($acc:expr, $x:expr, $w:expr) => {
            _mm512_add_epi32($acc, _mm512_madd_epi16(_mm512_maddubs_epi16($x, $w), _mm512_set1_epi16(1)))
        };
    }

    /// `vpdpbusd`: the four products in i32, any weight.
    macro_rules! dot_vnni_512 {
        ($acc:expr, $x:expr, $w:expr) => {
            _mm512_dpbusd_epi32($acc, $x, $w)
        };
    }

    quads_kernel_512!(
        /// The quads kernel on AVX-512BW: `vpmaddubsw` then `vpmaddwd` by ones.
        kernel_avx512_u8,
        "avx512f,avx512bw",
        dot_maddubs_512
    );

    quads_kernel_512!(
        /// The quads kernel on AVX-512 VNNI: one `vpdpbusd` a step and register.
        kernel_avx512_vnni,
        "avx512f,avx512bw,avx512vnni",
        dot_vnni_512
    );

    /// # Safety
    ///
    /// AVX-512F; `c` valid for `R * NR` reads when `accumulate`.
    #[inline(always)]
    unsafe fn load_or_zero_512<const R: usize>(c: *const i32, accumulate: bool) -> [[__m512i; 2]; R] {
        // SAFETY: the caller's contract.
        unsafe {
            let mut acc = [[_mm512_setzero_si512(); 2]; R];
            if accumulate {
                for (r, a) in acc.iter_mut().enumerate() {
                    let row = c.add(r * NR);
                    *a = [_mm512_loadu_si512(row.cast()), _mm512_loadu_si512(row.add(16).cast())];
                }
            }
            acc
        }
    }

    /// # Safety
    ///
    /// AVX-512F; `c` valid for `R * NR` writes.
    #[inline(always)]
    unsafe fn store_512<const R: usize>(c: *mut i32, acc: &[[__m512i; 2]; R]) {
        // SAFETY: the caller's contract.
        unsafe {
            for (r, a) in acc.iter().enumerate() {
                let row = c.add(r * NR);
                _mm512_storeu_si512(row.cast(), a[0]);
                _mm512_storeu_si512(row.add(16).cast(), a[1]);
            }
        }
    }

    /// [`kernel_avx512`] on AVX2, on half a panel: `R` ≤ 5 rows × 16 columns, two ymm accumulators a row; `w`
    /// points at the half's 32 bytes of the first step (steps 64 bytes apart), `c` at its first column of the tile,
    /// and `x` steps by `x_step` (the rows are a slice of a packed row block). Why half a panel: the 3 × 32 tile this
    /// replaced needs 12 accumulators, 3 broadcasts, a weight and a product, 17 registers of AVX2's 16, and the
    /// compiled loop kept one accumulator on the stack, whose store-to-load chain every step bounded the loop; here
    /// at most 10 + 2 + 1 + 1.
    ///
    /// # Safety
    ///
    /// As [`kernel_avx512`], with AVX2 instead of AVX-512, `x` valid for `kp * x_step` reads, `w` for `kp * 64`
    /// bytes from the panel's step start, `c` for `R` rows of [`NR`] from the panel's.
    #[target_feature(enable = "avx2")]
    unsafe fn kernel_avx2_half<const R: usize>(
        kp: usize,
        x: *const i32,
        x_step: usize,
        w: *const i8,
        c: *mut i32,
        accumulate: bool,
        prefetch: *const i8,
    ) {
        // SAFETY: as in `kernel_avx512`.
        unsafe {
            let mut acc = [[_mm256_setzero_si256(); 2]; R];
            if accumulate {
                for (r, a) in acc.iter_mut().enumerate() {
                    for (q, v) in a.iter_mut().enumerate() {
                        *v = _mm256_loadu_si256(c.add(r * NR + 8 * q).cast());
                    }
                }
            }
            let (mut xp, mut wp, mut pf) = (x, w, prefetch);
            for _ in 0..kp {
                _mm_prefetch::<_MM_HINT_T0>(pf);
                let w0 = _mm256_cvtepi8_epi16(_mm_loadu_si128(wp.cast()));
                let w1 = _mm256_cvtepi8_epi16(_mm_loadu_si128(wp.wrapping_add(16).cast()));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm256_set1_epi32(_mm_cvtsi128_si32(_mm_loadu_si32(xp.wrapping_add(r).cast())));
                    a[0] = _mm256_add_epi32(a[0], _mm256_madd_epi16(xv, w0));
                    a[1] = _mm256_add_epi32(a[1], _mm256_madd_epi16(xv, w1));
                }
                xp = xp.wrapping_add(x_step);
                wp = wp.wrapping_add(2 * NR);
                pf = pf.wrapping_add(64);
            }
            for (r, a) in acc.iter().enumerate() {
                for (q, v) in a.iter().enumerate() {
                    _mm256_storeu_si256(c.add(r * NR + 8 * q).cast(), *v);
                }
            }
        }
    }

    /// Runs [`kernel_avx2_half`] over a row block of `$rr` rows in slices of at most 5, each slice on both halves of
    /// the panel (the half's weights 32 bytes in, its tile columns 16 in).
    macro_rules! by_halves_256 {
        ($kernel:ident, $rr:expr, $steps:expr, $x:expr, $w:expr, $c:expr, $acc:expr, $pf:expr) => {{
            let rr: usize = $rr;
            let mut r = 0;
            while r < rr {
                for half in 0..2 {
                    let (xs, ws, cs) =
                        ($x.wrapping_add(r), $w.wrapping_add(32 * half), $c.wrapping_add(r * NR + 16 * half));
                    // Rows r.. of the block: inside it, as the caller's contract says of the whole block.
                    match rr - r {
                        1 => $kernel::<1>($steps, xs, rr, ws, cs, $acc, $pf),
                        2 => $kernel::<2>($steps, xs, rr, ws, cs, $acc, $pf),
                        3 => $kernel::<3>($steps, xs, rr, ws, cs, $acc, $pf),
                        4 => $kernel::<4>($steps, xs, rr, ws, cs, $acc, $pf),
                        _ => $kernel::<5>($steps, xs, rr, ws, cs, $acc, $pf),
                    }
                }
                r += 5;
            }
        }};
    }

    /// Defines a quads kernel on ymm, as `quads_kernel_512` with AVX2's tiles: `R` ≤ 3 rows, four ymm accumulators
    /// each, 128 weight bytes per step, `x` stepping by `x_step`.
    macro_rules! quads_kernel_256 {
        ($(#[$doc:meta])* $name:ident, $features:literal, $dot:ident) => {
            $(#[$doc])*
            ///
            /// # Safety
            ///
            /// As [`kernel_avx2`], with the CPU features this kernel is compiled for and `w` valid for `kq * 128`
            /// bytes.
            #[target_feature(enable = $features)]
            unsafe fn $name<const R: usize>(
                kq: usize,
                x: *const i32,
                x_step: usize,
                w: *const i8,
                c: *mut i32,
                accumulate: bool,
                prefetch: *const i8,
            ) {
                // SAFETY: as in `kernel_avx512`.
                unsafe {
                    let mut acc = load_or_zero_256::<R>(c, accumulate);
                    let (mut xp, mut wp, mut pf) = (x, w, prefetch);
                    for _ in 0..kq {
                        _mm_prefetch::<_MM_HINT_T0>(pf);
                        for q in 0..4 {
                            let wv = _mm256_loadu_si256(wp.wrapping_add(32 * q).cast());
                            for (r, a) in acc.iter_mut().enumerate() {
                                let xv = _mm256_set1_epi32(_mm_cvtsi128_si32(_mm_loadu_si32(xp.wrapping_add(r).cast())));
                                a[q] = $dot!(a[q], xv, wv);
                            }
                        }
                        xp = xp.wrapping_add(x_step);
                        wp = wp.wrapping_add(4 * NR);
                        pf = pf.wrapping_add(64);
                    }
                    store_256(c, &acc);
                }
            }
        };
    }

    /// As `dot_maddubs_512`, on ymm.
    macro_rules! dot_maddubs_256 {
        ($acc:expr, $x:expr, $w:expr) => {
            _mm256_add_epi32($acc, _mm256_madd_epi16(_mm256_maddubs_epi16($x, $w), _mm256_set1_epi16(1)))
        };
    }

    /// AVX-VNNI's `vpdpbusd` on ymm.
    macro_rules! dot_vnni_256 {
        ($acc:expr, $x:expr, $w:expr) => {
            _mm256_dpbusd_avx_epi32($acc, $x, $w)
        };
    }

    /// What `vpdpbusd` computes, in AVX2 and exactly (the bytes widened to i16, two `vpmaddwd`): the stand-in by
    /// which this machine's tests run the VNNI kernels' code with any int8 weight in the quads layout.
    #[cfg(test)]
    macro_rules! dot_vnni_on_avx2 {
        ($acc:expr, $x:expr, $w:expr) => {{
            let (x, w) = ($x, $w);
            let (x_even, x_odd) = (_mm256_and_si256(x, _mm256_set1_epi16(0x00FF)), _mm256_srli_epi16::<8>(x));
            let (w_even, w_odd) = (_mm256_srai_epi16::<8>(_mm256_slli_epi16::<8>(w)), _mm256_srai_epi16::<8>(w));
            _mm256_add_epi32($acc, _mm256_add_epi32(_mm256_madd_epi16(x_even, w_even), _mm256_madd_epi16(x_odd, w_odd)))
        }};
    }

    quads_kernel_256!(
        /// The quads kernel on AVX2: `vpmaddubsw` then `vpmaddwd` by ones.
        kernel_avx2_u8,
        "avx2",
        dot_maddubs_256
    );

    quads_kernel_256!(
        /// The quads kernel on AVX-VNNI: one `vpdpbusd` a step and register.
        kernel_avxvnni,
        "avx2,avxvnni",
        dot_vnni_256
    );

    #[cfg(test)]
    quads_kernel_256!(
        /// The AVX-VNNI kernel's code with `vpdpbusd` computed in AVX2.
        kernel_vnni_on_avx2,
        "avx2",
        dot_vnni_on_avx2
    );

    /// # Safety
    ///
    /// AVX2; `c` valid for `R * NR` reads when `accumulate`.
    #[inline(always)]
    unsafe fn load_or_zero_256<const R: usize>(c: *const i32, accumulate: bool) -> [[__m256i; 4]; R] {
        // SAFETY: the caller's contract.
        unsafe {
            let mut acc = [[_mm256_setzero_si256(); 4]; R];
            if accumulate {
                for (r, a) in acc.iter_mut().enumerate() {
                    for (q, v) in a.iter_mut().enumerate() {
                        *v = _mm256_loadu_si256(c.add(r * NR + 8 * q).cast());
                    }
                }
            }
            acc
        }
    }

    /// # Safety
    ///
    /// AVX2; `c` valid for `R * NR` writes.
    #[inline(always)]
    unsafe fn store_256<const R: usize>(c: *mut i32, acc: &[[__m256i; 4]; R]) {
        // SAFETY: the caller's contract.
        unsafe {
            for (r, a) in acc.iter().enumerate() {
                for (q, v) in a.iter().enumerate() {
                    _mm256_storeu_si256(c.add(r * NR + 8 * q).cast(), *v);
                }
            }
        }
    }

    /// Dispatches a row count to a const-generic AVX-512 kernel.
    macro_rules! by_rows_512 {
        ($kernel:ident, $rr:expr, $($arg:expr),*) => {
            match $rr {
                10 => $kernel::<10>($($arg),*),
                9 => $kernel::<9>($($arg),*),
                8 => $kernel::<8>($($arg),*),
                7 => $kernel::<7>($($arg),*),
                6 => $kernel::<6>($($arg),*),
                5 => $kernel::<5>($($arg),*),
                4 => $kernel::<4>($($arg),*),
                3 => $kernel::<3>($($arg),*),
                2 => $kernel::<2>($($arg),*),
                _ => $kernel::<1>($($arg),*),
            }
        };
    }

    /// Runs an AVX2 kernel over a row block of `$rr` rows in slices of at most 3 (its tile's rows), each slice
    /// reading the block's activations with the block's step `$rr`.
    macro_rules! by_slices_256 {
        ($kernel:ident, $rr:expr, $steps:expr, $x:expr, $w:expr, $c:expr, $acc:expr, $pf:expr) => {{
            let rr: usize = $rr;
            let mut r = 0;
            while r < rr {
                let (xs, cs) = ($x.wrapping_add(r), $c.wrapping_add(r * NR));
                // Rows r.. of the block: inside it, as the caller's contract says of the whole block.
                match rr - r {
                    1 => $kernel::<1>($steps, xs, rr, $w, cs, $acc, $pf),
                    2 => $kernel::<2>($steps, xs, rr, $w, cs, $acc, $pf),
                    _ => $kernel::<3>($steps, xs, rr, $w, cs, $acc, $pf),
                }
                r += 3;
            }
        }};
    }

    /// Defines a `panel_*` function: panel `j`'s i32 products for all rows on one kernel, each row block at each k
    /// block handed to `$by` (`by_rows_512`, or `by_slices_256` for the 3-row AVX2 tiles) by `panel_loop`.
    macro_rules! panel_fn {
        ($(#[$doc:meta])* $name:ident, $features:literal, $by:ident, $kernel:ident) => {
            $(#[$doc])*
            ///
            /// # Safety
            ///
            /// The CPU must have the features this is compiled for; `x` is `rows` rows of `w.steps` packed steps
            /// of `w`'s layout, `j` a panel of `w`, `tile` `rows * NR` values.
            #[target_feature(enable = $features)]
            pub(super) unsafe fn $name(x: &[i32], rows: usize, w: &PackedI8, j: usize, tile: &mut [i32]) {
                let run = |steps: usize, xb: *const i32, rr: usize, block: *const i8, c: *mut i32, acc: bool, pf: *const i8| {
                    // SAFETY: as for `panel_loop`.
                    unsafe { $by!($kernel, rr, steps, xb, block, c, acc, pf) }
                };
                // SAFETY: this function's contract is `panel_loop`'s; `run` stays within what it is handed.
                unsafe { panel_loop(x, rows, w, j, tile, run) }
            }
        };
    }

    panel_fn!(
        /// On the AVX-512BW pairs kernel.
        panel_avx512, "avx512f,avx512bw", by_rows_512, kernel_avx512
    );
    panel_fn!(
        /// On the AVX-512BW quads kernel (activations + 128).
        panel_avx512_u8, "avx512f,avx512bw", by_rows_512, kernel_avx512_u8
    );
    panel_fn!(
        /// On the AVX-512 VNNI quads kernel (activations + 128).
        panel_avx512_vnni, "avx512f,avx512bw,avx512vnni", by_rows_512, kernel_avx512_vnni
    );
    panel_fn!(
        /// On the AVX2 pairs kernel, each row block in slices of 5 rows, each slice on both halves of the panel.
        panel_avx2, "avx2", by_halves_256, kernel_avx2_half
    );
    panel_fn!(
        /// On the AVX2 quads kernel (activations + 128).
        panel_avx2_u8, "avx2", by_slices_256, kernel_avx2_u8
    );
    panel_fn!(
        /// On the AVX-VNNI quads kernel (activations + 128).
        panel_avxvnni, "avx2,avxvnni", by_slices_256, kernel_avxvnni
    );
    #[cfg(test)]
    panel_fn!(
        /// The AVX-VNNI quads kernel's code with `vpdpbusd` computed in AVX2 (tests).
        panel_vnni_on_avx2, "avx2", by_slices_256, kernel_vnni_on_avx2
    );

    /// The k-block and row-block loops over panel `j`, in steps of `w`'s layout; `run(steps, x block, rows in it,
    /// weight block, tile rows, accumulate, prefetch)` computes one row block at one k block.
    ///
    /// # Safety
    ///
    /// As [`panel_avx512`] (the instruction set is `run`'s concern).
    #[inline(always)]
    unsafe fn panel_loop(
        x: &[i32],
        rows: usize,
        w: &PackedI8,
        j: usize,
        tile: &mut [i32],
        run: impl Fn(usize, *const i32, usize, *const i8, *mut i32, bool, *const i8),
    ) {
        let (steps, step_bytes) = (w.steps, NR * w.layout.group());
        let block_steps = STEP_BLOCK_BYTES / step_bytes;
        let scratch = tile.as_mut_ptr();
        // SAFETY: `panels` holds `ceil(n / NR)` panels of `panel_len` bytes and `j` is one of them (the contract).
        let panel = unsafe { w.panels.as_ptr().add(j * w.panel_len()) };
        let mut p0 = 0;
        while p0 < steps {
            let kc = block_steps.min(steps - p0);
            // SAFETY: `p0 < steps`, so the block starts inside this panel.
            let block = unsafe { panel.add(p0 * step_bytes) };
            // The next weight block in memory (this panel's next, or the next panel's first), 64 bytes a step by
            // each of the first step_bytes / 64 row-block calls: the whole block.
            let next = block.wrapping_add(kc * step_bytes);
            let (mut r0, mut call) = (0, 0);
            while r0 < rows {
                let rr = MR.min(rows - r0);
                let prefetch = if call < step_bytes / 64 { next.wrapping_add(call * kc * 64) } else { block };
                call += 1;
                // SAFETY: `r0 < rows`, so both offsets are inside `x` (rows * steps values) and `tile` (rows * NR).
                let (xb, c) = unsafe { (x.as_ptr().add(r0 * steps + p0 * rr), scratch.add(r0 * NR)) };
                run(kc, xb, rr, block, c, p0 > 0, prefetch);
                r0 += rr;
            }
            p0 += kc;
        }
    }
}

/// `model quantize`'s quantize → `MatMulInteger` → rescale (+ bias) for one constant weight: `input[…, k] →
/// output[…, n]`, f32 both, the int8 steps inside.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct DenseI8 {
    weights: Arc<PackedI8>,
    eps_bits: u32,
    output_shape: TVec<usize>,
    activation: Activation,
    /// The images of a batch among the rows (one scale each); [`RowImages::ONE`] outside a batch plan.
    images: RowImages,
}

impl DenseI8 {
    /// The operator for weight `wq` (`k × n` int8), column scales `ws` (n), bias `b` (n), reading an activation of
    /// `input_shape` (last axis k).
    pub fn new(wq: &Tensor, ws: &Tensor, b: Option<&Tensor>, eps: f32, input_shape: &[usize]) -> TractResult<Self> {
        let &[k, n] = wq.shape() else { bail!("the int8 weight is {:?}, not k × n", wq.shape()) };
        ensure!(wq.datum_type() == i8::datum_type(), "the int8 weight is {:?}", wq.datum_type());
        ensure!(input_shape.last() == Some(&k), "an activation of {input_shape:?} for a weight of k = {k}");
        ensure!(k <= MAX_K, "k = {k}: the i32 sums could overflow");
        let wq_plain = wq.try_as_plain_ram()?;
        let w = wq_plain.as_slice::<i8>()?;
        let ws_plain = ws.cast_to::<f32>()?;
        let scales = ws_plain.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
        ensure!(scales.len() == n, "{} column scales for n = {n}", scales.len());
        let bias = match b {
            Some(b) => {
                let values = b.cast_to::<f32>()?.try_as_plain_ram()?.as_slice::<f32>()?.to_vec();
                ensure!(values.len() == n, "{} biases for n = {n}", values.len());
                Some(values)
            }
            None => None,
        };
        let quads = if isa().is_some_and(IsaI8::has_vnni) { Quads::Always } else { Quads::WhereExact };
        let weights = PackedI8::pack(k, n, |kk, col| w[kk * n + col], &scales, bias.as_deref(), quads);
        let mut output_shape: TVec<usize> = input_shape.into();
        if let Some(last) = output_shape.last_mut() {
            *last = n;
        }
        Ok(DenseI8 {
            weights: Arc::new(weights),
            eps_bits: eps.to_bits(),
            output_shape,
            activation: Activation::None,
            images: RowImages::ONE,
        })
    }
}

impl DenseI8 {
    /// This operator on `other`'s packed weights, when they are equal and not already the same copy.
    /// Where the packed weights are (to tell shared copies apart).
    pub(crate) fn weights_address(&self) -> usize {
        Arc::as_ptr(&self.weights) as usize
    }

    /// This operator in a plan for `batch` images, where `one` is the same operator in the plan for one image: the
    /// batch axis is the output axis of size `batch` there and 1 in `one`, every other axis alike. `None` when the
    /// shapes do not show that (then the batch plan must not be used: its images would share a scale).
    pub(crate) fn for_batch(&self, one: &DenseI8, batch: usize) -> Option<DenseI8> {
        let (b, o) = (&self.output_shape, &one.output_shape);
        if b.len() != o.len() || b.len() < 2 {
            return None;
        }
        let rows_axes = b.len() - 1;
        let differing: Vec<usize> = (0..b.len()).filter(|&a| b[a] != o[a]).collect();
        let &[axis] = differing.as_slice() else { return None };
        if axis >= rows_axes || b[axis] != batch || o[axis] != 1 {
            return None;
        }
        let stride = b[axis + 1..rows_axes].iter().product::<usize>().max(1);
        Some(DenseI8 { images: RowImages { images: batch, stride }, ..self.clone() })
    }

    pub(crate) fn sharing(&self, other: &DenseI8) -> Option<DenseI8> {
        (!Arc::ptr_eq(&self.weights, &other.weights) && *self.weights == *other.weights)
            .then(|| DenseI8 { weights: Arc::clone(&other.weights), ..self.clone() })
    }
}

/// How many [`DenseI8`] of `model` run on the unsigned × signed kernel ([`Layout::Quads`]).
pub fn count_unsigned(model: &TypedModel) -> usize {
    model.nodes().iter().filter_map(|n| n.op_as::<DenseI8>()).filter(|d| d.weights.layout == Layout::Quads).count()
}

impl ActivatedMatmul for DenseI8 {
    fn activation(&self) -> Activation {
        self.activation
    }

    fn then(&self, activation: Activation) -> Self {
        DenseI8 { activation, ..self.clone() }
    }
}

impl Op for DenseI8 {
    fn name(&self) -> StaticName {
        "DenseI8".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "k={} n={} {:?} bias={} then {:?}",
            self.weights.k,
            self.weights.n,
            self.weights.layout,
            self.weights.bias.is_some(),
            self.activation
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for DenseI8 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let plain = input.try_as_plain_ram()?;
        let x = plain.as_slice::<f32>()?;
        let k = self.weights.k;
        ensure!(k > 0 && x.len() % k == 0, "DenseI8: {} input values for k = {k}", x.len());
        let rows = x.len() / k;
        // SAFETY: f32 has no invalid bit patterns, and the matmul writes every element before anything reads it.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape)? };
        ensure!(out.len() == rows * self.weights.n, "DenseI8: output {:?} for {rows} rows", self.output_shape);
        let isa = isa().context("DenseI8 on a CPU with no int8 kernel")?;
        {
            let mut out_plain = out.try_as_plain_ram_mut()?;
            let eps = f32::from_bits(self.eps_bits);
            let o = out_plain.as_slice_mut::<f32>()?;
            matmul_on(isa, x, rows, self.images, eps, &self.weights, o, pool_threads(), self.activation)?;
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for DenseI8 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type(), "DenseI8 takes one f32 tensor");
        Ok(tvec!(f32::fact(&*self.output_shape)))
    }

    as_op!();
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the file's nodes compute, written out: quantize, i32 product, rescale, bias.
    fn reference(
        x: &[f32],
        rows: usize,
        k: usize,
        w: &[i8],
        n: usize,
        scales: &[f32],
        bias: Option<&[f32]>,
    ) -> Vec<f32> {
        let mut q = vec![0i8; x.len()];
        let s_x = symmetric_quantize(x, 1e-12, &mut q);
        let mut out = vec![0f32; rows * n];
        for r in 0..rows {
            for c in 0..n {
                let acc: i32 = (0..k).map(|p| q[r * k + p] as i32 * w[p * n + c] as i32).sum();
                let y = acc as f32 * (s_x * scales[c]);
                out[r * n + c] = match bias {
                    Some(b) => y + b[c],
                    None => y,
                };
            }
        }
        out
    }

    /// Without AVX2 an x86-64 CPU gets the SSE2 kernel, not tract's int8 loop; elsewhere (no kernel usable) none,
    /// and tract's own stays; a request names its kernel where it runs.
    #[test]
    fn a_cpu_without_avx2_gets_the_sse2_kernel_and_one_without_any_gets_tracts() {
        let only = |have: &'static [IsaI8]| move |i: IsaI8| have.contains(&i);
        assert_eq!(choose(None, only(&[IsaI8::Sse2, IsaI8::Portable])), Some(IsaI8::Sse2));
        assert_eq!(choose(None, only(&[IsaI8::Portable])), None, "aarch64: tract's NEON kernels");
        assert_eq!(choose(None, only(&[IsaI8::Avx2, IsaI8::Sse2, IsaI8::Portable])), Some(IsaI8::Avx2));
        let all = only(&[IsaI8::Avx512Vnni, IsaI8::Avx512Bw, IsaI8::Avx2, IsaI8::Sse2, IsaI8::Portable]);
        assert_eq!(choose(None, all), Some(IsaI8::Avx512Vnni));
        assert_eq!(choose(Some("sse2"), all), Some(IsaI8::Sse2));
        assert_eq!(choose(Some("portable"), only(&[])), Some(IsaI8::Portable));
        assert_eq!(choose(Some("sse2"), only(&[IsaI8::Portable])), None, "not an x86-64 CPU");
    }

    fn isas_here() -> Vec<IsaI8> {
        [IsaI8::Avx512Vnni, IsaI8::Avx512Bw, IsaI8::AvxVnni, IsaI8::Avx2, IsaI8::Sse2, IsaI8::Portable]
            .into_iter()
            .filter(|i| runs_here(*i))
            .collect()
    }

    #[test]
    fn every_kernel_computes_the_files_arithmetic_bit_for_bit() {
        use tract_linalg::multithread::{multithread_tract_scope, Executor};
        // Rows across the 10-row blocks and 3-row slices, k odd and across the k blocks, n across panels.
        let shapes = [(1, 1, 1), (10, 64, 32), (11, 65, 33), (50, 768, 96), (7, 257, 17), (23, 3, 70), (4, 1031, 40)];
        let pool = Executor::multithread(3);
        for &(rows, k, n) in &shapes {
            let x: Vec<f32> = (0..rows * k).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.05).collect();
            // Every int8 value, -128 included (pairs layout), and every value of ±63 (the quads layout).
            let any: Vec<i8> = (0..k * n).map(|i| (i * 13 % 256) as u8 as i8).collect();
            let seven_bit: Vec<i8> = (0..k * n).map(|i| (i * 13 % 127) as i8 - 63).collect();
            let scales: Vec<f32> = (0..n).map(|i| 0.001 + i as f32 * 1e-4).collect();
            let bias: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 1.0).collect();
            for (w, quads, layout) in [
                (&any, Quads::WhereExact, if k * n == 1 { Layout::Quads } else { Layout::Pairs }),
                (&any, Quads::Always, Layout::Quads),
                (&seven_bit, Quads::WhereExact, Layout::Quads),
                (&seven_bit, Quads::Never, Layout::Pairs),
            ] {
                for with_bias in [false, true] {
                    let b = with_bias.then_some(bias.as_slice());
                    let packed = PackedI8::pack(k, n, |p, c| w[p * n + c], &scales, b, quads);
                    assert_eq!(packed.layout, layout, "{rows}x{k}x{n}");
                    let want = reference(&x, rows, k, w, n, &scales, b);
                    // A weight that only VNNI (or plain Rust) can run in quads is refused by the others (a test below).
                    let runs = |i: &IsaI8| {
                        packed.exact_on_maddubs
                            || packed.layout == Layout::Pairs
                            || i.has_vnni()
                            || matches!(*i, IsaI8::Portable | IsaI8::Sse2)
                    };
                    for (isa, threads) in isas_here().into_iter().filter(runs).flat_map(|i| [(i, 1), (i, 3)]) {
                        let mut got = vec![f32::NAN; rows * n];
                        // On a pool of its own, so that 3 threads really share the rows and panels.
                        let executor = if threads == 1 { Executor::SingleThread } else { pool.clone() };
                        multithread_tract_scope(executor, || {
                            matmul_on(
                                isa,
                                &x,
                                rows,
                                RowImages::ONE,
                                1e-12,
                                &packed,
                                &mut got,
                                threads,
                                Activation::None,
                            )
                        })
                        .expect("runs");
                        for (i, (g, e)) in got.iter().zip(&want).enumerate() {
                            assert_eq!(
                                g.to_bits(),
                                e.to_bits(),
                                "{isa:?} {layout:?} {rows}x{k}x{n} bias={with_bias} t={threads} [{i}]"
                            );
                        }
                    }
                }
            }
        }
    }

    /// A batch's images, laid image-major (a ViT's rows) or interleaved (sequence-first layouts), each with its own
    /// range of values: every kernel gives each image's rows bit for bit what a pass of that image alone gives, so
    /// a bright frame beside a dark one changes nothing of the dark one's result; a NaN stays in its image.
    #[test]
    fn each_image_of_a_batch_is_quantized_as_alone() {
        let (images, per_image, k, n) = (3usize, 5usize, 65usize, 33usize);
        let w: Vec<i8> = (0..k * n).map(|i| (i * 13 % 127) as i8 - 63).collect();
        let scales: Vec<f32> = (0..n).map(|i| 0.001 + i as f32 * 1e-4).collect();
        let packed = PackedI8::pack(k, n, |p, c| w[p * n + c], &scales, None, Quads::WhereExact);
        let alone: Vec<Vec<f32>> = (0..images)
            .map(|g| (0..per_image * k).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.05 * 10f32.powi(g as i32)).collect())
            .collect();
        let mut with_nan = alone.clone();
        with_nan[1][7] = f32::NAN;
        for inputs in [alone, with_nan] {
            for isa in isas_here() {
                let want: Vec<Vec<f32>> = inputs
                    .iter()
                    .map(|x| {
                        let mut out = vec![0f32; per_image * n];
                        matmul_on(isa, x, per_image, RowImages::ONE, 1e-12, &packed, &mut out, 1, Activation::None)
                            .expect("runs");
                        out
                    })
                    .collect();
                // Image-major: image g's rows are g * per_image ..; interleaved: row r is image r % images.
                for (stride, row_of) in [
                    (per_image, Box::new(|g: usize, r: usize| g * per_image + r) as Box<dyn Fn(usize, usize) -> usize>),
                    (1, Box::new(|g: usize, r: usize| r * images + g)),
                ] {
                    let rows = images * per_image;
                    let mut x = vec![0f32; rows * k];
                    for (g, image) in inputs.iter().enumerate() {
                        for r in 0..per_image {
                            x[row_of(g, r) * k..][..k].copy_from_slice(&image[r * k..][..k]);
                        }
                    }
                    let mut got = vec![0f32; rows * n];
                    let batch = RowImages { images, stride };
                    matmul_on(isa, &x, rows, batch, 1e-12, &packed, &mut got, 2, Activation::None).expect("runs");
                    for (g, want) in want.iter().enumerate() {
                        for r in 0..per_image {
                            let got_row = &got[row_of(g, r) * n..][..n];
                            for (c, (a, b)) in got_row.iter().zip(&want[r * n..][..n]).enumerate() {
                                assert_eq!(
                                    a.to_bits(),
                                    b.to_bits(),
                                    "{isa:?} stride {stride} image {g} row {r} col {c}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_largest_sums_do_not_overflow_and_nan_spreads_as_the_file_would() {
        // Every product at its extreme, k = 3072 (ViT-B/32's MLP): 3072 × 127 × 128 fits in i32. And the quads
        // layout's edge: pairs of 64 + 64 against the largest unsigned activation (127 + 128 = 255): 255 × 128 =
        // 32640, just inside vpmaddubsw's i16.
        let (rows, k, n) = (3, 3072, 40);
        for (x_value, w_value, layout) in [
            (-1.0f32, -128i8, Layout::Pairs),
            (1.0, 64, Layout::Quads),
            (1.0, -64, Layout::Quads),
            (-1.0, 64, Layout::Quads),
            (1.0, 65, Layout::Pairs),
        ] {
            let x = vec![x_value; rows * k];
            let w = vec![w_value; k * n];
            let scales = vec![1.0f32; n];
            let packed = PackedI8::pack(k, n, |p, c| w[p * n + c], &scales, None, Quads::WhereExact);
            assert_eq!(packed.layout, layout, "w = {w_value}");
            let want = reference(&x, rows, k, &w, n, &scales, None);
            let exact = (w_value as i32 * 3072) as f32 * x_value.signum();
            assert!((want[0] / exact - 1.0).abs() < 1e-6, "the reference itself: {} vs {exact}", want[0]);
            for isa in isas_here() {
                let mut got = vec![0f32; rows * n];
                matmul_on(isa, &x, rows, RowImages::ONE, 1e-12, &packed, &mut got, 2, Activation::None).expect("runs");
                assert_eq!(got, want, "{isa:?} {layout:?} x = {x_value} w = {w_value}");
                let mut nan_in = x.clone();
                nan_in[5] = f32::NAN;
                matmul_on(isa, &nan_in, rows, RowImages::ONE, 1e-12, &packed, &mut got, 1, Activation::None)
                    .expect("runs");
                assert!(got.iter().all(|v| v.is_nan()), "{isa:?}: a NaN activation gives a NaN scale, as in the file");
            }
        }
    }

    #[test]
    fn quick_gelu_is_applied_to_the_rescaled_value() {
        let (rows, k, n) = (13, 70, 45);
        let x: Vec<f32> = (0..rows * k).map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.1).collect();
        let w: Vec<i8> = (0..k * n).map(|i| ((i * 7 % 19) as i8) - 9).collect();
        let scales = vec![0.02f32; n];
        let packed = PackedI8::pack(k, n, |p, c| w[p * n + c], &scales, None, Quads::WhereExact);
        let gelu = Activation::QuickGelu { alpha_bits: 1.702f32.to_bits() };
        for isa in isas_here() {
            let (mut plain, mut fused) = (vec![0f32; rows * n], vec![0f32; rows * n]);
            matmul_on(isa, &x, rows, RowImages::ONE, 1e-12, &packed, &mut plain, 1, Activation::None).expect("runs");
            matmul_on(isa, &x, rows, RowImages::ONE, 1e-12, &packed, &mut fused, 2, gelu).expect("runs");
            for (p, f) in plain.iter().zip(&fused) {
                assert_eq!(gelu.apply(*p).to_bits(), f.to_bits(), "{isa:?}");
            }
        }
    }

    #[test]
    fn packed_steps_hold_every_value_where_the_kernel_reads_it() {
        for &(rows, k) in &[(1usize, 1usize), (1, 2), (10, 16), (9, 17), (50, 768), (23, 45), (3, 7)] {
            let q: Vec<i8> = (0..rows * k).map(|i| (i % 251) as u8 as i8).collect();
            for layout in [Layout::Pairs, Layout::Quads] {
                let group = layout.group();
                let steps = k.div_ceil(group);
                let mut packed = vec![7i32; 3];
                pack_activations(&q, rows, k, layout, &mut packed);
                assert_eq!(packed.len(), rows * steps);
                for r in 0..rows {
                    let (r0, rr) = (r / MR * MR, MR.min(rows - r / MR * MR));
                    for p in 0..steps {
                        let v = packed[r0 * steps + p * rr + (r - r0)];
                        for i in 0..group {
                            let value = q.get(r * k + group * p + i).filter(|_| group * p + i < k).copied();
                            let got = match layout {
                                Layout::Pairs => (v >> (16 * i)) as i16,
                                Layout::Quads => (v.to_le_bytes()[i] as i16) - 128,
                            };
                            assert_eq!(got, value.unwrap_or(0) as i16, "{layout:?} ({r}, {p}, {i})");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn wrong_sizes_and_a_missing_kernel_are_errors() {
        let packed = PackedI8::pack(4, 3, |_, _| 1, &[1.0; 3], None, Quads::WhereExact);
        let mut out = vec![0f32; 6];
        assert!(matmul_on(
            IsaI8::Portable,
            &[0.0; 7],
            2,
            RowImages::ONE,
            1e-12,
            &packed,
            &mut out,
            1,
            Activation::None
        )
        .is_err());
        assert!(matmul_on(
            IsaI8::Portable,
            &[0.0; 8],
            2,
            RowImages::ONE,
            1e-12,
            &packed,
            &mut out[..5],
            1,
            Activation::None
        )
        .is_err());
        let short_scales = PackedI8::pack(4, 3, |_, _| 1, &[1.0; 2], None, Quads::WhereExact);
        assert!(matmul_on(
            IsaI8::Portable,
            &[0.0; 8],
            2,
            RowImages::ONE,
            1e-12,
            &short_scales,
            &mut out,
            1,
            Activation::None
        )
        .is_err());
        for isa in [IsaI8::Avx512Bw, IsaI8::Avx2].into_iter().filter(|i| !runs_here(*i)) {
            assert!(
                matmul_on(isa, &[0.0; 8], 2, RowImages::ONE, 1e-12, &packed, &mut out, 1, Activation::None).is_err(),
                "{isa:?}"
            );
        }
    }

    /// The VNNI kernels' code, with `vpdpbusd` computed in AVX2 (this machine has no VNNI): every int8 weight value
    /// in the quads layout, rows across the slices, k with a tail and across k blocks, n across panels; each panel's
    /// tile holds Σ (x + 128) · w exactly.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_vnni_kernel_code_takes_any_int8_weight_in_quads_exactly() {
        if !runs_here(IsaI8::Avx2) {
            return;
        }
        for &(rows, k, n) in &[(1, 4, 1), (11, 65, 33), (50, 768, 96), (4, 2053, 40)] {
            let x: Vec<f32> = (0..rows * k).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.05).collect();
            let w: Vec<i8> = (0..k * n).map(|i| (i * 13 % 256) as u8 as i8).collect();
            let packed = PackedI8::pack(k, n, |p, c| w[p * n + c], &vec![1.0; n], None, Quads::Always);
            assert_eq!(packed.layout, Layout::Quads);
            let mut q = vec![0i8; rows * k];
            symmetric_quantize(&x, 1e-12, &mut q);
            let mut xp = Vec::new();
            pack_activations(&q, rows, k, Layout::Quads, &mut xp);
            let mut tile = vec![0i32; rows * NR];
            for j in 0..n.div_ceil(NR) {
                // SAFETY: AVX2 checked above; `xp` holds the packed rows of this layout, `tile` rows × NR values.
                unsafe { x86::panel_vnni_on_avx2(&xp, rows, &packed, j, &mut tile) };
                for r in 0..rows {
                    for c in 0..NR.min(n - j * NR) {
                        let col = j * NR + c;
                        let want: i32 = (0..k).map(|p| (q[r * k + p] as i32 + 128) * w[p * n + col] as i32).sum();
                        assert_eq!(tile[r * NR + c], want, "{rows}x{k}x{n} ({r}, {col})");
                    }
                }
            }
        }
    }

    #[test]
    fn a_weight_packed_for_vnni_is_refused_by_the_kernels_that_would_saturate() {
        let w = [127i8, 127, 127, 127];
        let packed = PackedI8::pack(4, 1, |p, _| w[p], &[1.0], None, Quads::Always);
        assert!(!packed.exact_on_maddubs);
        let mut out = [0.0f32];
        for isa in isas_here() {
            let r = matmul_on(isa, &[1.0; 4], 1, RowImages::ONE, 1e-12, &packed, &mut out, 1, Activation::None);
            assert_eq!(r.is_ok(), isa.has_vnni() || matches!(isa, IsaI8::Portable | IsaI8::Sse2), "{isa:?}: {r:?}");
        }
    }

    #[test]
    fn every_kernel_here_passes_the_check_a_vnni_kernel_must_pass_before_it_is_used() {
        for isa in isas_here() {
            assert!(agrees_with_portable(isa), "{isa:?}");
        }
    }
}
