//! A softmax over short contiguous rows, put in place of tract's in the optimised plan.
//!
//! Why: a ViT's attention softmax runs over rows of `tokens` values (50 for ViT-B/32 at 224 px). tract's vectorised
//! softmax needs a row length that is a multiple of 4; other lengths take its per-row path, which sets up three
//! kernels for every row of 50 values and made the 12 softmaxes 7–8 % of the forward pass (`model bench
//! --profile`). This one does one pass for the max and one for exp-and-sum per row, in loops the compiler
//! vectorises, with a polynomial `exp` (Cephes `expf`: relative error below 2e-7 on the range a softmax feeds it).
//! Anything else — another type, axis or layout — goes to the wrapped tract op.

use crate::kernels::math::exp;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

/// tract's softmax, with a fast path for f32 over the last axis of a contiguous tensor.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct RowSoftmax {
    pub inner: Softmax,
}

/// Swaps every plain f32 softmax over the last axis in an optimised model for [`RowSoftmax`]; returns how many.
pub fn substitute(model: &mut TypedModel) -> TractResult<usize> {
    let mut swapped = 0;
    for id in 0..model.nodes().len() {
        let node = &model.nodes()[id];
        let Some(softmax) = node.op_as::<Softmax>() else { continue };
        let fact = model.outlet_fact(node.inputs[0])?;
        let last_axis = fact.rank().checked_sub(1);
        if softmax.kind == SoftmaxKind::Softmax
            && softmax.quant_output_dt.is_none()
            && fact.datum_type == f32::datum_type()
            && last_axis.is_some_and(|last| *softmax.axes == [last])
        {
            let inner = softmax.clone();
            model.node_mut(id).op = Box::new(RowSoftmax { inner });
            swapped += 1;
        }
    }
    Ok(swapped)
}

impl Op for RowSoftmax {
    fn name(&self) -> StaticName {
        "RowSoftmax".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        self.inner.info()
    }

    op_as_typed_op!();
}

impl EvalOp for RowSoftmax {
    op_out_of_plan!();

    fn eval(&self, ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let contiguous_f32 = inputs.len() == 1
            && inputs[0].datum_type() == f32::datum_type()
            && inputs[0].rank() >= 1
            && inputs[0].strides() == &*Tensor::natural_strides(inputs[0].shape());
        if !contiguous_f32 {
            return self.inner.eval(ctx, inputs);
        }
        let input = args_1!(inputs);
        let row_len = *input.shape().last().unwrap_or(&0);
        let mut output = input.into_tensor();
        if row_len > 0 {
            let mut plain = output.try_as_plain_ram_mut()?;
            plain.as_slice_mut::<f32>()?.chunks_exact_mut(row_len).for_each(softmax_row);
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for RowSoftmax {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        self.inner.output_facts(inputs)
    }

    fn axes_mapping(&self, inputs: &[&TypedFact], outputs: &[&TypedFact]) -> TractResult<AxesMapping> {
        self.inner.axes_mapping(inputs, outputs)
    }

    as_op!();
}

const LANES: usize = 16;

/// In place: `row[i] = exp(row[i] - max) / Σ exp(row[j] - max)`. NaN in, NaN out (as a softmax should).
#[inline(always)]
pub fn softmax_row(row: &mut [f32]) {
    // Lane-wise accumulators so the reductions vectorise without reassociating a single sum.
    let mut lanes = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (m, &x) in lanes.iter_mut().zip(c) {
            *m = if x > *m { x } else { *m };
        }
    }
    let mut max = chunks.remainder().iter().fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
    for m in lanes {
        max = if m > max { m } else { max };
    }
    if !max.is_finite() {
        // A +inf (inf - inf) or a row of -inf only (0 / 0): the formula gives NaN everywhere.
        row.fill(f32::NAN);
        return;
    }
    // A NaN is never the max (comparisons with it are false), and it makes the sum NaN, so every output is NaN.
    let mut sums = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for (s, x) in sums.iter_mut().zip(c.iter_mut()) {
            *x = exp(*x - max);
            *s += *x;
        }
    }
    let mut sum = 0f32;
    for x in chunks.into_remainder() {
        *x = exp(*x - max);
        sum += *x;
    }
    sum += sums.iter().sum::<f32>();
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|x| *x *= inv);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(row: &[f32]) -> Vec<f32> {
        let max = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
        let e: Vec<f64> = row.iter().map(|&x| (x as f64 - max).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().map(|v| (v / s) as f32).collect()
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm_over_the_softmax_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let want = (x as f64).exp();
            let rel = ((exp(x) as f64 - want) / want).abs();
            worst = worst.max(rel);
            x += 0.001_3;
        }
        assert!(worst < 2.5e-7, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
    }

    #[test]
    fn rows_of_every_length_match_a_f64_softmax() {
        for len in [1usize, 2, 15, 16, 17, 50, 64, 197, 257] {
            let row: Vec<f32> = (0..len).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.37).collect();
            let mut got = row.clone();
            softmax_row(&mut got);
            let want = reference(&row);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-6 + 1e-5 * w.abs(), "len {len}: {g} vs {w}");
            }
            let total: f32 = got.iter().sum();
            assert!((total - 1.0).abs() < 1e-5, "len {len} sums to {total}");
        }
    }

    #[test]
    fn infinities_and_nan_give_what_the_formula_gives() {
        let mut inf = vec![0.0, f32::INFINITY, 1.0];
        softmax_row(&mut inf);
        assert!(inf.iter().all(|x| x.is_nan()));
        let mut masked = vec![f32::NEG_INFINITY, 0.0, f32::NEG_INFINITY, 0.0];
        softmax_row(&mut masked);
        assert_eq!(masked, vec![0.0, 0.5, 0.0, 0.5]);
        let mut nan = vec![1.0, f32::NAN, 2.0];
        softmax_row(&mut nan);
        assert!(nan.iter().all(|x| x.is_nan()));
    }

    fn eval(op: &dyn EvalOp, t: Tensor) -> Tensor {
        op.eval(&EvalContext::out_of_plan(), tvec!(t.into_tvalue())).expect("evaluates").remove(0).into_tensor()
    }

    #[test]
    fn the_op_agrees_with_tracts_softmax_and_hands_it_what_it_does_not_cover() {
        let inner = Softmax { axes: tvec![2], quant_output_dt: None, kind: SoftmaxKind::Softmax };
        let op = RowSoftmax { inner: inner.clone() };
        let values: Vec<f32> = (0..3 * 5 * 50).map(|i| ((i * 53 % 89) as f32 - 44.0) * 0.2).collect();
        let t = Tensor::from_shape(&[3, 5, 50], &values).expect("tensor");
        let ours = eval(&op, t.clone());
        let tracts = eval(&inner, t.clone());
        let (ours, tracts) =
            (ours.to_plain_array_view::<f32>().expect("f32"), tracts.to_plain_array_view::<f32>().expect("f32"));
        for (a, b) in ours.iter().zip(tracts) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        // f64 is not the fast path: exactly tract's result.
        let t64 = t.cast_to::<f64>().expect("cast").into_owned();
        assert_eq!(eval(&op, t64.clone()), eval(&inner, t64));
    }
}
