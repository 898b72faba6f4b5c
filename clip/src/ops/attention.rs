//! The attention core of each ViT layer — scores, scale, softmax, weighted sum of the values — as one operator whose
//! heads run on tract's pool.
//!
//! Why: tract runs the two products of attention (`Q·Kᵀ` and `P·V`, both operands computed at run time) as generic
//! matmuls that pack both operands first, and the softmax and the scale between them as ops of their own, all on the
//! one thread that runs the pass: on ViT-B/32, 24 products, 48 packings, 12 softmaxes and 12 scales took 15–20 % of
//! a 2-thread pass (`model bench --profile`, BENCHMARKS.md) while the other core waited. Here each head is one task
//! (12 per layer, taken one at a time by the pool's workers from a counter, as dense.rs's panels are): its rows of
//! Q, K and V gathered into contiguous blocks, the scores computed row by row as sums of scaled rows of Kᵀ (inner
//! loops over contiguous memory, which the compiler vectorises), each row's softmax by row_softmax.rs's, then the
//! output row as a sum of rows of V.
//!
//! [`substitute`] finds the pattern in the decluttered model — an `EinSum` of two run-time f32 tensors, an optional
//! multiply by a scalar constant, a softmax over the key axis, an `EinSum` of that with a third tensor — in whatever
//! axis layout the exporter left, by each axis's role (head, query, key, feature), and leaves anything else to
//! tract. The summation order differs from tract's (results differ in the last bits; the conformance tests hold
//! both to the exporters' reference outputs).

use crate::kernels::pool::{on_pool, pool_threads, SendPtr};
use crate::ops::row_softmax::softmax_row;
use crate::rewrite::sole_reader;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::Slice;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

/// Where a role's axis is in a tensor: its stride in elements (0 if the tensor has no such axis of size > 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
struct Strides {
    /// The image of a batch (0 for a batch of one).
    image: usize,
    head: usize,
    /// Query (Q and the output), key (K and V) or feature (Q and K; V and the output): the tensor's second role.
    row: usize,
    col: usize,
}

/// `softmax(Q·Kᵀ · scale) · V` per head, reading Q, K, V in their layouts, writing the output in its own.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct AttentionCore {
    /// Images in the batch (1 without a batch axis); each image's heads are tasks of their own.
    images: usize,
    heads: usize,
    /// The queries computed: `queries` of them from `query_offset` (a ViT's last layer needs only the class token's,
    /// and tract slices them off after the softmax).
    queries: usize,
    query_offset: usize,
    keys: usize,
    /// Features of Q and K.
    depth: usize,
    /// Features of V (and the output).
    width: usize,
    /// Strides: Q (head, query, depth), K (head, key, depth), V (head, key, width), output (head, query, width).
    q: Strides,
    k: Strides,
    v: Strides,
    out: Strides,
    output_shape: TVec<usize>,
    scale_bits: Option<u32>,
    isa: Isa,
}

/// The instruction set the loops are compiled for (the compiler vectorises them for it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Isa {
    Avx512,
    Avx2Fma,
    Portable,
}

impl Op for AttentionCore {
    fn name(&self) -> StaticName {
        "AttentionCore".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "images={} heads={} queries={} (from {}) keys={} depth={} width={} scale={:?} {:?}",
            self.images,
            self.heads,
            self.queries,
            self.query_offset,
            self.keys,
            self.depth,
            self.width,
            self.scale_bits.map(f32::from_bits),
            self.isa
        )])
    }

    op_as_typed_op!();
}

impl EvalOp for AttentionCore {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (q, k, v) = args_3!(inputs);
        let (q, k, v) = (q.try_as_plain_ram()?, k.try_as_plain_ram()?, v.try_as_plain_ram()?);
        let (q, k, v) = (q.as_slice::<f32>()?, k.as_slice::<f32>()?, v.as_slice::<f32>()?);
        let last = |s: Strides, a: usize, b: usize, c: usize| {
            (self.images.saturating_sub(1)) * s.image
                + (a.saturating_sub(1)) * s.head
                + (b.saturating_sub(1)) * s.row
                + (c.saturating_sub(1)) * s.col
        };
        ensure!(
            last(self.q, self.heads, self.query_offset + self.queries, self.depth) < q.len()
                && last(self.k, self.heads, self.keys, self.depth) < k.len()
                && last(self.v, self.heads, self.keys, self.width) < v.len(),
            "AttentionCore: inputs of {}, {} and {} values",
            q.len(),
            k.len(),
            v.len()
        );
        // SAFETY: f32 has no invalid bit patterns, and every output element is written below before it is read.
        let mut out = unsafe { Tensor::uninitialized::<f32>(&self.output_shape)? };
        {
            let mut plain = out.try_as_plain_ram_mut()?;
            let o = plain.as_slice_mut::<f32>()?;
            ensure!(last(self.out, self.heads, self.queries, self.width) < o.len(), "AttentionCore: output size");
            let out_ptr = SendPtr(o.as_mut_ptr());
            let next = std::sync::atomic::AtomicUsize::new(0);
            let tasks = self.images * self.heads;
            let worker = || {
                let mut scratch = Scratch::default();
                loop {
                    let t = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if t >= tasks {
                        break;
                    }
                    // SAFETY: each head's output elements (offsets image * out.image + h * out.head + …) are written
                    // by this worker only; the bounds were checked above.
                    unsafe { self.head(t / self.heads, t % self.heads, q, k, v, out_ptr.get(), &mut scratch) };
                }
            };
            on_pool(pool_threads(), tasks, worker);
        }
        Ok(tvec!(out.into_tvalue()))
    }
}

impl TypedOp for AttentionCore {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 3 && inputs.iter().all(|f| f.datum_type == f32::datum_type()), "AttentionCore: f32");
        Ok(tvec!(f32::fact(&*self.output_shape)))
    }

    as_op!();
}

/// A worker's buffers, kept across the heads it takes.
#[derive(Default)]
struct Scratch {
    /// Q's rows (queries × depth), Kᵀ (depth × keys), V's rows (keys × width), one row of scores, one output row.
    q: Vec<f32>,
    kt: Vec<f32>,
    v: Vec<f32>,
    scores: Vec<f32>,
    row: Vec<f32>,
}

impl AttentionCore {
    /// Head `h` of image `image`: gathers its Q, Kᵀ and V, then each query's scores, softmax and output row.
    ///
    /// # Safety
    ///
    /// `out` must be valid for writes at every offset of that head in the output layout, which nothing else writes.
    #[allow(clippy::too_many_arguments)]
    unsafe fn head(&self, image: usize, h: usize, q: &[f32], k: &[f32], v: &[f32], out: *mut f32, s: &mut Scratch) {
        let (nq, nk, d, w) = (self.queries, self.keys, self.depth, self.width);
        let at = |st: Strides| image * st.image + h * st.head;
        gather(&mut s.q, q, at(self.q) + self.query_offset * self.q.row, nq, self.q.row, d, self.q.col);
        // Kᵀ: depth rows of keys.
        gather(&mut s.kt, k, at(self.k), d, self.k.col, nk, self.k.row);
        gather(&mut s.v, v, at(self.v), nk, self.v.row, w, self.v.col);
        s.scores.resize(nk, 0.0);
        s.row.resize(w, 0.0);
        let scale = self.scale_bits.map(f32::from_bits);
        for i in 0..nq {
            let q_row = &s.q[i * d..(i + 1) * d];
            match self.isa {
                // SAFETY: the instruction sets were found on this CPU when the op was made (`substitute`).
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 => unsafe { x86::row_avx512(q_row, &s.kt, &s.v, scale, &mut s.scores, &mut s.row) },
                // SAFETY: as above.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2Fma => unsafe { x86::row_avx2(q_row, &s.kt, &s.v, scale, &mut s.scores, &mut s.row) },
                _ => attend_row(q_row, &s.kt, &s.v, scale, &mut s.scores, &mut s.row),
            }
            let base = at(self.out) + i * self.out.row;
            for (c, value) in s.row.iter().enumerate() {
                // SAFETY: an offset of head h (the contract).
                unsafe { *out.add(base + c * self.out.col) = *value };
            }
        }
    }
}

/// `dst[r * cols + c] = src[base + r * row_stride + c * col_stride]`.
fn gather(
    dst: &mut Vec<f32>,
    src: &[f32],
    base: usize,
    rows: usize,
    row_stride: usize,
    cols: usize,
    col_stride: usize,
) {
    dst.clear();
    for r in 0..rows {
        let start = base + r * row_stride;
        if col_stride == 1 {
            dst.extend_from_slice(&src[start..start + cols]);
        } else {
            dst.extend((0..cols).map(|c| src[start + c * col_stride]));
        }
    }
}

/// One query row: `scores = softmax((q · Kᵀ) · scale)`, `row = scores · V`, for any CPU and any length. The score
/// row is a sum of rows of Kᵀ weighted by q's features and the output a sum of rows of V weighted by the scores:
/// inner loops over contiguous rows, which vectorise without reassociating any sum.
fn attend_row(q: &[f32], kt: &[f32], v: &[f32], scale: Option<f32>, scores: &mut [f32], row: &mut [f32]) {
    attend_row_with(q, kt, v, scale, scores, row, weighted_rows);
}

/// `out = Σ_i a[i] · rows[i]` with `rows` of `out.len()` values, in plain loops.
fn weighted_rows(a: &[f32], rows: &[f32], len: usize, out: &mut [f32]) {
    out.fill(0.0);
    for (ai, r) in a.iter().zip(rows.chunks_exact(len)) {
        for (o, x) in out.iter_mut().zip(r) {
            *o += ai * x;
        }
    }
}

/// Whether a query row of `nk` keys and `w` features suits the SIMD paths, which hold a score row and an output row
/// of at most 64 values in registers, and whether Kᵀ and V hold the rows they read.
#[cfg(target_arch = "x86_64")]
fn row_fits_registers(q: &[f32], kt: &[f32], v: &[f32], nk: usize, w: usize) -> bool {
    (1..=64).contains(&nk) && (1..=64).contains(&w) && kt.len() >= q.len() * nk && v.len() >= nk * w
}

/// One query row, with `weighted(a, rows, len, out)` computing `out[..len] = Σ_i a[i] · rows[i][..len]`: the
/// scores as q's weights on the rows of Kᵀ, the scale, the softmax, then the scores' weights on the rows of V. Every
/// path shares it, and inlined into a SIMD path's function it takes that path's instruction set.
#[inline(always)]
fn attend_row_with(
    q: &[f32],
    kt: &[f32],
    v: &[f32],
    scale: Option<f32>,
    scores: &mut [f32],
    row: &mut [f32],
    weighted: impl Fn(&[f32], &[f32], usize, &mut [f32]),
) {
    let (nk, w) = (scores.len(), row.len());
    weighted(q, kt, nk, scores);
    if let Some(scale) = scale {
        scores.iter_mut().for_each(|s| *s *= scale);
    }
    softmax_row(scores);
    weighted(scores, v, w, row);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// [`super::attend_row`] for AVX-512F: with at most 64 keys and 64 features (ViT-B/32: 50 and 64), the score row
    /// and the output row each stay in four zmm registers (the last one masked) while every row of Kᵀ or V is added
    /// in; longer rows take the generic loops.
    ///
    /// # Safety
    ///
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn row_avx512(
        q: &[f32],
        kt: &[f32],
        v: &[f32],
        scale: Option<f32>,
        scores: &mut [f32],
        row: &mut [f32],
    ) {
        if !super::row_fits_registers(q, kt, v, scores.len(), row.len()) {
            return super::attend_row(q, kt, v, scale, scores, row);
        }
        // SAFETY: AVX-512F is this function's contract; every masked load and store of `weighted_rows` touches only
        // the first `nk` (or `w`) values of a row of that length, checked above.
        super::attend_row_with(q, kt, v, scale, scores, row, |a, rows, len, out| unsafe {
            weighted_rows(a, rows, len, out)
        });
    }

    /// `out[..len] = Σ_i a[i] · rows[i][..len]` with `rows` of `len` values, `len` ≤ 64, held in four registers.
    ///
    /// # Safety
    ///
    /// AVX-512F; `1 <= len <= 64`, `out.len() == len`, `rows.len() >= a.len() * len`.
    #[target_feature(enable = "avx512f")]
    unsafe fn weighted_rows(a: &[f32], rows: &[f32], len: usize, out: &mut [f32]) {
        let masks: [__mmask16; 4] = std::array::from_fn(|b| {
            let lanes = len.saturating_sub(16 * b).min(16);
            ((1u32 << lanes) - 1) as __mmask16
        });
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut p = rows.as_ptr();
        for &ai in a {
            let av = _mm512_set1_ps(ai);
            for (b, acc) in acc.iter_mut().enumerate() {
                if masks[b] != 0 {
                    // SAFETY: lanes past `len` are masked off, so the load reads this row's values only.
                    let x = unsafe { _mm512_maskz_loadu_ps(masks[b], p.wrapping_add(16 * b)) };
                    *acc = _mm512_fmadd_ps(av, x, *acc);
                }
            }
            p = p.wrapping_add(len);
        }
        for (b, acc) in acc.iter().enumerate() {
            if masks[b] != 0 {
                // SAFETY: as above, `out` holds `len` values.
                unsafe { _mm512_mask_storeu_ps(out.as_mut_ptr().wrapping_add(16 * b), masks[b], *acc) };
            }
        }
    }

    /// [`row_avx512`] for AVX2 and FMA: the rows in eight ymm registers (the last one masked).
    ///
    /// # Safety
    ///
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn row_avx2(
        q: &[f32],
        kt: &[f32],
        v: &[f32],
        scale: Option<f32>,
        scores: &mut [f32],
        row: &mut [f32],
    ) {
        if !super::row_fits_registers(q, kt, v, scores.len(), row.len()) {
            return super::attend_row(q, kt, v, scale, scores, row);
        }
        // SAFETY: AVX2 and FMA are this function's contract; the lengths were checked above.
        super::attend_row_with(q, kt, v, scale, scores, row, |a, rows, len, out| unsafe {
            weighted_rows_avx2(a, rows, len, out)
        });
    }

    /// [`weighted_rows`] on AVX2: eight ymm accumulators. Only a partial last block is loaded masked: `vmaskmovps`
    /// is several times slower than a plain load on AMD's cores (Zen 3: the attention pass was 2.5× onnxruntime's
    /// with every block masked), and the stores go through a spare row, since its masked store is slower still.
    ///
    /// # Safety
    ///
    /// AVX2 and FMA; `1 <= len <= 64`, `out.len() == len`, `rows.len() >= a.len() * len`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn weighted_rows_avx2(a: &[f32], rows: &[f32], len: usize, out: &mut [f32]) {
        let (full, tail) = (len / 8, len % 8);
        // Lane i on where i < tail.
        let tail_mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(tail as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        let mut acc = [_mm256_setzero_ps(); 8];
        let mut p = rows.as_ptr();
        for &ai in a {
            let av = _mm256_set1_ps(ai);
            for (b, acc) in acc.iter_mut().enumerate() {
                let x = if b < full {
                    // SAFETY: block b lies wholly within this row of `len` values.
                    unsafe { _mm256_loadu_ps(p.wrapping_add(8 * b)) }
                } else if b == full && tail > 0 {
                    // SAFETY: lanes past `len` are masked off, so the load reads this row's values only.
                    unsafe { _mm256_maskload_ps(p.wrapping_add(8 * b), tail_mask) }
                } else {
                    break;
                };
                *acc = _mm256_fmadd_ps(av, x, *acc);
            }
            p = p.wrapping_add(len);
        }
        let mut spill = [0f32; 64];
        for (b, acc) in acc.iter().enumerate().take(len.div_ceil(8)) {
            // SAFETY: `spill` holds 64 values and b < 8.
            unsafe { _mm256_storeu_ps(spill.as_mut_ptr().add(8 * b), *acc) };
        }
        out.copy_from_slice(&spill[..len]);
    }
}

/// An `EinSum`'s axes by where they occur: `(in input 0, in input 1, in the output, size)`, each a position or
/// `None`; axes of size 1 left out. `None` if an axis occurs twice in one tensor.
type AxisUse = (Option<usize>, Option<usize>, Option<usize>, usize);

fn axis_uses(model: &TypedModel, node: &TypedNode, op: &EinSum) -> TractResult<Option<Vec<AxisUse>>> {
    let facts = model.node_input_facts(node.id)?;
    let out = model.outlet_fact(node.id.into())?;
    let (Some(a), Some(b), Some(o)) =
        (facts[0].shape.as_concrete(), facts[1].shape.as_concrete(), out.shape.as_concrete())
    else {
        return Ok(None);
    };
    let mut uses = vec![];
    for axis in op.axes.iter_all_axes() {
        let (pa, pb, po) = (&axis.inputs[0], &axis.inputs[1], &axis.outputs[0]);
        if pa.len() > 1 || pb.len() > 1 || po.len() > 1 {
            return Ok(None);
        }
        let (pa, pb, po) = (pa.first().copied(), pb.first().copied(), po.first().copied());
        let size = pa.map(|p| a[p]).or(pb.map(|p| b[p])).or(po.map(|p| o[p])).unwrap_or(1);
        if size > 1 {
            uses.push((pa, pb, po, size));
        }
    }
    Ok(Some(uses))
}

/// The stride of each axis of a concrete shape (row-major).
fn strides_of(model: &TypedModel, outlet: OutletId) -> TractResult<Option<Vec<usize>>> {
    let shape = model.outlet_fact(outlet)?.shape.as_concrete().map(|s| s.to_vec());
    Ok(shape.map(|s| Tensor::natural_strides(&s).iter().map(|&x| x as usize).collect()))
}

/// The attention core starting at `scores` (an `EinSum` node), if the pattern is there: the op, its inputs Q, K, V,
/// and the node whose output it replaces.
fn attention_at(
    model: &TypedModel,
    scores: &TypedNode,
    isa: Isa,
) -> TractResult<Option<(AttentionCore, [OutletId; 3], usize)>> {
    let Some(op) = scores.op_as::<EinSum>() else { return Ok(None) };
    let facts = model.node_input_facts(scores.id)?;
    if op.q_params.is_some()
        || op.operating_dt != f32::datum_type()
        || scores.inputs.len() != 2
        || facts.iter().any(|f| f.konst.is_some() || f.datum_type != f32::datum_type())
    {
        return Ok(None);
    }
    // Scores → [scale] → softmax → EinSum, each read only by the next.
    let Some(mut next) = sole_reader(model, scores.id.into())? else { return Ok(None) };
    let mut scale = None;
    if model.node(next).op().name() == "Mul" {
        let mul = model.node(next);
        let other = mul.inputs.iter().find(|i| **i != OutletId::from(scores.id));
        let Some(k) = other.and_then(|o| model.outlet_fact(*o).ok()).and_then(|f| f.konst.clone()) else {
            return Ok(None);
        };
        if mul.inputs.len() != 2 || k.len() != 1 || k.datum_type() != f32::datum_type() {
            return Ok(None);
        }
        scale = k.try_as_plain_ram()?.as_slice::<f32>()?.first().copied();
        if model.outlet_fact(mul.id.into())?.shape != model.outlet_fact(scores.id.into())?.shape {
            return Ok(None);
        }
        let Some(after) = sole_reader(model, mul.id.into())? else { return Ok(None) };
        next = after;
    }
    let softmax_node = model.node(next);
    let Some(softmax) = softmax_node.op_as::<Softmax>() else { return Ok(None) };
    let Some(s_shape) = model.outlet_fact(scores.id.into())?.shape.as_concrete().map(|s| s.to_vec()) else {
        return Ok(None);
    };
    if softmax.kind != SoftmaxKind::Softmax || softmax.quant_output_dt.is_some() || softmax.axes.len() != 1 {
        return Ok(None);
    }
    let key_axis = softmax.axes[0];
    let Some(mut weighted) = sole_reader(model, softmax_node.id.into())? else { return Ok(None) };
    let mut p_outlet = OutletId::from(softmax_node.id);
    // The rows of some queries only (tract slices the class token's off in a ViT's last layer).
    let mut query_slice = None;
    if let Some(slice) = model.node(weighted).op_as::<Slice>() {
        let (Ok(start), Ok(end)) = (slice.start.to_usize(), slice.end.to_usize()) else { return Ok(None) };
        if end <= start || slice.axis == key_axis {
            return Ok(None);
        }
        query_slice = Some((slice.axis, start, end - start));
        p_outlet = OutletId::from(weighted);
        let Some(after) = sole_reader(model, p_outlet)? else { return Ok(None) };
        weighted = after;
    }
    let weighted = model.node(weighted);
    let Some(op2) = weighted.op_as::<EinSum>() else { return Ok(None) };
    if op2.q_params.is_some() || op2.operating_dt != f32::datum_type() || weighted.inputs.len() != 2 {
        return Ok(None);
    }
    let p_slot = weighted.inputs.iter().position(|i| *i == p_outlet);
    let Some(p_slot) = p_slot else { return Ok(None) };
    let v_outlet = weighted.inputs[1 - p_slot];
    if model.outlet_fact(v_outlet)?.konst.is_some() || model.outlet_fact(v_outlet)?.datum_type != f32::datum_type() {
        return Ok(None);
    }

    // The scores' axes: head (both inputs and the output), query (one input and the output), key (the other input
    // and the output: the softmax's axis), depth (both inputs, summed).
    let Some(uses) = axis_uses(model, scores, op)? else { return Ok(None) };
    let key_use = uses.iter().find(|u| u.2 == Some(key_axis));
    let Some(&(ka, kb, _, n_keys)) = key_use else { return Ok(None) };
    let k_slot = match (ka, kb) {
        (None, Some(_)) => 1,
        (Some(_), None) => 0,
        _ => return Ok(None),
    };
    let q_slot = 1 - k_slot;
    let pos = |u: &AxisUse, slot: usize| if slot == 0 { u.0 } else { u.1 };
    let (q_outlet, k_outlet) = (scores.inputs[q_slot], scores.inputs[k_slot]);
    let (Some(q_str), Some(k_str)) = (strides_of(model, q_outlet)?, strides_of(model, k_outlet)?) else {
        return Ok(None);
    };
    // Two axes in all three are a batch's (images) and the heads; which is which does not change the arithmetic.
    let (mut head, mut image, mut query, mut depth) = (None, None, None, None);
    for u in &uses {
        match (pos(u, q_slot), pos(u, k_slot), u.2) {
            (Some(_), Some(_), Some(_)) if head.is_none() => head = Some(*u),
            (Some(_), Some(_), Some(_)) if image.is_none() => image = Some(*u),
            (Some(_), None, Some(_)) if query.is_none() => query = Some(*u),
            (None, Some(_), Some(o)) if o == key_axis => {}
            (Some(_), Some(_), None) if depth.is_none() => depth = Some(*u),
            _ => return Ok(None),
        }
    }
    let (Some(query), Some(depth)) = (query, depth) else { return Ok(None) };
    let (query_offset, queries) = match query_slice {
        Some((axis, start, len)) if query.2 == Some(axis) && start + len <= query.3 => (start, len),
        Some(_) => return Ok(None),
        None => (0, query.3),
    };
    let heads = head.map_or(1, |u| u.3);
    let images = image.map_or(1, |u| u.3);
    let stride = |s: &[usize], p: Option<usize>| p.map_or(0, |p| s[p]);
    let q = Strides {
        image: image.map_or(0, |u| stride(&q_str, pos(&u, q_slot))),
        head: head.map_or(0, |u| stride(&q_str, pos(&u, q_slot))),
        row: stride(&q_str, pos(&query, q_slot)),
        col: stride(&q_str, pos(&depth, q_slot)),
    };
    let k = Strides {
        image: image.map_or(0, |u| stride(&k_str, pos(&u, k_slot))),
        head: head.map_or(0, |u| stride(&k_str, pos(&u, k_slot))),
        row: stride(&k_str, pos(&key_use.copied().unwrap_or_default(), k_slot)),
        col: stride(&k_str, pos(&depth, k_slot)),
    };
    let _ = s_shape;

    // The weighted sum: P's head, query and key axes must be the scores' (by position in the scores' layout), V
    // has head, key and width, the output head, query and width.
    let Some(uses2) = axis_uses(model, weighted, op2)? else { return Ok(None) };
    let v_slot = 1 - p_slot;
    let (Some(v_str), Some(o_str)) = (strides_of(model, v_outlet)?, strides_of(model, weighted.id.into())?) else {
        return Ok(None);
    };
    let (mut v, mut out) = (Strides::default(), Strides::default());
    let mut width = None;
    let (mut saw_head, mut saw_image, mut saw_query, mut saw_key) = (false, false, false, false);
    for u in &uses2 {
        let (p_pos, v_pos, o_pos) = (pos(u, p_slot), pos(u, v_slot), u.2);
        match (p_pos, v_pos, o_pos) {
            (Some(p), Some(vp), Some(op)) if head.and_then(|h| h.2) == Some(p) => {
                (v.head, out.head, saw_head) = (v_str[vp], o_str[op], true);
            }
            (Some(p), Some(vp), Some(op)) if image.and_then(|h| h.2) == Some(p) => {
                (v.image, out.image, saw_image) = (v_str[vp], o_str[op], true);
            }
            (Some(p), None, Some(op)) if query.2 == Some(p) && u.3 == queries => {
                (out.row, saw_query) = (o_str[op], true)
            }
            (Some(p), Some(vp), None) if p == key_axis && u.3 == n_keys => (v.row, saw_key) = (v_str[vp], true),
            (None, Some(vp), Some(op)) if width.is_none() => {
                (v.col, out.col) = (v_str[vp], o_str[op]);
                width = Some(u.3);
            }
            _ => return Ok(None),
        }
    }
    let Some(width) = width else { return Ok(None) };
    // A single query's axis has size 1 in the weighted sum, so it is not among its axes.
    if !(saw_query || queries == 1) || !saw_key || saw_head != head.is_some() || saw_image != image.is_some() {
        return Ok(None);
    }
    let Some(output_shape) = model.outlet_fact(weighted.id.into())?.shape.as_concrete().map(|s| s.into()) else {
        return Ok(None);
    };
    let core = AttentionCore {
        images,
        heads,
        queries,
        query_offset,
        keys: n_keys,
        depth: depth.3,
        width,
        q,
        k,
        v,
        out,
        output_shape,
        scale_bits: scale.map(f32::to_bits),
        isa,
    };
    Ok(Some((core, [q_outlet, k_outlet, v_outlet], weighted.id)))
}

/// Puts an [`AttentionCore`] in place of every attention core found in a decluttered model; returns how many.
pub fn substitute(model: &mut TypedModel) -> TractResult<usize> {
    let isa = match crate::kernels::cpu::isa() {
        Some(crate::kernels::cpu::Isa::Avx512) => Isa::Avx512,
        Some(crate::kernels::cpu::Isa::Avx2Fma) => Isa::Avx2Fma,
        None => Isa::Portable,
    };
    let mut done = 0;
    for id in model.eval_order()? {
        let Some(node) = model.nodes().get(id) else { continue };
        let Some((core, inputs, last)) = attention_at(model, node, isa)? else { continue };
        let name = format!("{}.attention", model.node(last).name);
        crate::rewrite::substitute_node(model, &inputs, last, name, core)?;
        done += 1;
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// softmax(Q Kᵀ s) V in f64 for row-major Q (h, m, d), K (h, n, d), V (h, n, w).
    fn reference(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        (h, m, n, d, w): (usize, usize, usize, usize, usize),
        s: f32,
    ) -> Vec<f32> {
        let mut out = vec![0f32; h * m * w];
        for hh in 0..h {
            for i in 0..m {
                let scores: Vec<f64> = (0..n)
                    .map(|j| {
                        (0..d).map(|c| q[(hh * m + i) * d + c] as f64 * k[(hh * n + j) * d + c] as f64).sum::<f64>()
                            * s as f64
                    })
                    .collect();
                let max = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = scores.iter().map(|x| (x - max).exp()).collect();
                let sum: f64 = e.iter().sum();
                for c in 0..w {
                    out[(hh * m + i) * w + c] =
                        (0..n).map(|j| e[j] / sum * v[(hh * n + j) * w + c] as f64).sum::<f64>() as f32;
                }
            }
        }
        out
    }

    #[test]
    fn every_path_matches_the_formula_for_strided_layouts() {
        // Short rows (in registers on the SIMD paths) and rows past 64 (their generic loops); one image and a batch.
        for images in [1, 3] {
            for (h, m, n, d, w) in [(3, 7, 9, 5, 6), (2, 3, 70, 4, 80), (1, 50, 50, 64, 64), (2, 1, 17, 33, 16)] {
                check_layouts((images, h, m, n, d, w));
            }
        }
    }

    fn check_layouts((b, h, m, n, d, w): (usize, usize, usize, usize, usize, usize)) {
        let q: Vec<f32> = (0..b * h * m * d).map(|i| ((i * 37 % 23) as f32 - 11.0) * 0.07).collect();
        let k: Vec<f32> = (0..b * h * n * d).map(|i| ((i * 13 % 29) as f32 - 14.0) * 0.05).collect();
        let v: Vec<f32> = (0..b * h * n * w).map(|i| ((i * 7 % 31) as f32 - 15.0) * 0.1).collect();
        // Row-major (image, head, row, col) is (image · heads + head, row, col) to the reference.
        let want = reference(&q, &k, &v, (b * h, m, n, d, w), 0.4);
        // Q, K, V row-major (image, head, row, col); the output written query-major (image, query, head, width), as
        // ViTs lay it.
        let core = |isa| AttentionCore {
            images: b,
            heads: h,
            queries: m,
            query_offset: 0,
            keys: n,
            depth: d,
            width: w,
            q: Strides { image: h * m * d, head: m * d, row: d, col: 1 },
            k: Strides { image: h * n * d, head: n * d, row: d, col: 1 },
            v: Strides { image: h * n * w, head: n * w, row: w, col: 1 },
            out: Strides { image: m * h * w, head: w, row: h * w, col: 1 },
            output_shape: tvec![b, m, h, w],
            scale_bits: Some(0.4f32.to_bits()),
            isa,
        };
        let (avx512, avx2) =
            (crate::kernels::cpu::isa() == Some(crate::kernels::cpu::Isa::Avx512), crate::kernels::cpu::available());
        for (isa, here) in [(Isa::Portable, true), (Isa::Avx2Fma, avx2), (Isa::Avx512, avx512)] {
            if !here {
                continue;
            }
            let inputs = tvec![
                Tensor::from_shape(&[b, h, m, d], &q).expect("q").into_tvalue(),
                Tensor::from_shape(&[b, h, n, d], &k).expect("k").into_tvalue(),
                Tensor::from_shape(&[b, h, n, w], &v).expect("v").into_tvalue(),
            ];
            let out = core(isa).eval(&EvalContext::out_of_plan(), inputs).expect("runs");
            let got = out[0].to_plain_array_view::<f32>().expect("f32");
            for img in 0..b {
                for hh in 0..h {
                    for i in 0..m {
                        for c in 0..w {
                            let (g, e) = (got[[img, i, hh, c]], want[((img * h + hh) * m + i) * w + c]);
                            assert!(
                                (g - e).abs() < 1e-5 * (1.0 + e.abs()),
                                "{isa:?} image {img} ({hh}, {i}, {c}): {g} vs {e}"
                            );
                        }
                    }
                }
            }
        }
    }
}
