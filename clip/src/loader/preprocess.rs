//! Image preprocessing identical to open_clip's: resize the shortest side to the model's input size with PIL's
//! bicubic filter, centre-crop a square, scale to [0, 1], normalise with the OpenAI CLIP mean and std, lay out as
//! 1×3×S×S channel-major.
//!
//! The resampler reproduces PIL's `ImagingResample` for 8-bit images (separable bicubic with a = -0.5, support
//! widened by the downscale factor for antialiasing, 22-bit fixed-point coefficients, horizontal pass first with an
//! 8-bit intermediate), because that is what the reference embeddings of every real CLIP export were computed with.
//! Every output pixel is its own sum, so only the pixels the centre crop keeps are computed (a 1920×1080 frame
//! resizes to 398×224 of which 224×224 are kept) and only the input rows they read are resampled across. The
//! horizontal pass, most of the work, has an AVX2 kernel (two RGB pixels a step, 32-bit products: the same integers
//! as PIL's, so the same pixels); the portable code does the same sums one channel at a time.
//! `FAILRAG_RESIZE_ISA=none` (or `portable`) forces the portable code, as for the compositor.

use image::RgbImage;

// The constants exactly as open_clip (and OpenAI's CLIP) write them.
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

const PRECISION_BITS: u32 = 32 - 8 - 2;
/// PIL's rounding term, the start of every sum.
const HALF: i32 = 1 << (PRECISION_BITS - 1);

fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output pixel: first input index and fixed-point weights, as PIL's `precompute_coeffs` + `normalize_coeffs_8bpc`.
fn coefficients(in_size: u32, out_size: u32) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = 2.0 * filter_scale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filter_scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let mut k: Vec<f64> = (xmin..xmax.max(xmin)).map(|x| bicubic((x as f64 - center + 0.5) * ss)).collect();
            let sum: f64 = k.iter().sum();
            if sum != 0.0 {
                k.iter_mut().for_each(|w| *w /= sum);
            }
            let fixed = k
                .iter()
                .map(|w| {
                    let v = w * (1u32 << PRECISION_BITS) as f64;
                    (if v < 0.0 { v - 0.5 } else { v + 0.5 }) as i32
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

/// PIL's `clip8`: the sum (rounding term included) back to a byte.
fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One axis of the resampling, for the output indices the crop keeps: each one's first input index and `taps`
/// weights. Every window has the same tap count (zero weights pad the shorter ones; a window that would run past
/// the input's end starts earlier, with zeros in front), so a kernel loops without bounds checks on the count.
/// Zero weights add nothing, so the sums are PIL's exactly.
struct Axis {
    first: Vec<usize>,
    weights: Vec<i32>,
    taps: usize,
}

impl Axis {
    /// The axis resizing `in_size` to `out_size`, for the outputs `keep_from .. keep_from + keep`.
    fn new(in_size: u32, out_size: u32, keep_from: u32, keep: u32) -> Axis {
        let all = coefficients(in_size, out_size);
        let kept = &all[keep_from as usize..(keep_from + keep) as usize];
        let longest = kept.iter().map(|(_, k)| k.len()).max().unwrap_or(0);
        // Tap counts in fours let the AVX2 kernel take four pixels a step with no tail, where the input is long enough
        // (else the portable code does that axis).
        let taps = if longest.next_multiple_of(4) <= in_size as usize { longest.next_multiple_of(4) } else { longest };
        let mut first = Vec::with_capacity(kept.len());
        let mut weights = Vec::with_capacity(kept.len() * taps);
        for (start, k) in kept {
            let shift = (start + taps).saturating_sub(in_size as usize);
            first.push(start - shift);
            weights.extend(std::iter::repeat_n(0, shift));
            weights.extend_from_slice(k);
            weights.extend(std::iter::repeat_n(0, taps - shift - k.len()));
        }
        Axis { first, weights, taps }
    }

    fn window(&self, out: usize) -> (usize, &[i32]) {
        (self.first[out], &self.weights[out * self.taps..(out + 1) * self.taps])
    }

    /// The input indices this axis reads: `lo..hi`.
    fn span(&self) -> (usize, usize) {
        let lo = self.first.iter().copied().min().unwrap_or(0);
        let hi = self.first.iter().map(|f| f + self.taps).max().unwrap_or(0);
        (lo, hi)
    }
}

/// Which code does the horizontal pass: the AVX2 kernel where the CPU has it, unless `FAILRAG_RESIZE_ISA` asks for
/// the portable one.
fn use_avx2() -> bool {
    static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVX2.get_or_init(|| {
        let forced_portable = std::env::var("FAILRAG_RESIZE_ISA")
            .map(|v| matches!(v.to_ascii_lowercase().as_str(), "none" | "portable"))
            .unwrap_or(false);
        !forced_portable && cpu_has_avx2()
    })
}

fn cpu_has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The part of a PIL resize of `src` to `out_w`×`out_h` that a crop at (`left`, `top`) of `side`×`side` keeps,
/// with the horizontal kernel `avx2` says.
fn resize_cropped(src: &RgbImage, out_w: u32, out_h: u32, left: u32, top: u32, side: u32, avx2: bool) -> RgbImage {
    let (in_w, in_h) = src.dimensions();
    let pixels = src.as_raw();
    let in_row = in_w as usize * 3;
    let out_row = side as usize * 3;
    // PIL skips a pass whose size does not change; then the crop only selects.
    let vertical = (out_h != in_h).then(|| Axis::new(in_h, out_h, top, side));
    let (row_lo, row_hi) = match &vertical {
        Some(axis) => axis.span(),
        None => (top as usize, (top + side) as usize),
    };
    // The horizontal pass over the rows the vertical one reads (or the kept rows), the kept columns only.
    let horizontal: Vec<u8> = if out_w != in_w {
        let axis = Axis::new(in_w, out_w, left, side);
        let mut mid = vec![0u8; (row_hi - row_lo) * out_row];
        #[cfg(target_arch = "x86_64")]
        let spread = if avx2 { x86::spread_weights(&axis) } else { None };
        #[cfg(target_arch = "x86_64")]
        if let Some(spread) = &spread {
            // Two rows at a time share the weights' loads and the final reduction.
            let mut spare = vec![0u8; out_row];
            let mut rows = (row_lo..row_hi).zip(mid.chunks_exact_mut(out_row));
            while let Some((y, out)) = rows.next() {
                // The row and everything after it: the kernel loads 16 bytes for 12 and may look past a row's end.
                let from_row = &pixels[y * in_row..];
                // An odd last row goes through as both rows, its second result thrown away.
                let (next_row, next_out) = match rows.next() {
                    Some((_, next_out)) => (&pixels[(y + 1) * in_row..], next_out),
                    None => (from_row, spare.as_mut_slice()),
                };
                // SAFETY: `spread` is Some only when `avx2`, true only when the CPU has AVX2 (use_avx2, or a test
                // that checked it); it was made from `axis`.
                unsafe { x86::horizontal_rows(from_row, next_row, &axis, spread, out, next_out) };
            }
            return finish_vertical(mid, vertical, row_lo, side, out_row, avx2);
        }
        for (y, out) in (row_lo..row_hi).zip(mid.chunks_exact_mut(out_row)) {
            horizontal_row(&pixels[y * in_row..], &axis, out);
        }
        mid
    } else {
        let cols = left as usize * 3..left as usize * 3 + out_row;
        (row_lo..row_hi).flat_map(|y| &pixels[y * in_row..][cols.clone()]).copied().collect()
    };
    finish_vertical(horizontal, vertical, row_lo, side, out_row, avx2)
}

/// The vertical pass over the horizontal one's rows (from input row `row_lo`), or those rows as they are.
fn finish_vertical(
    horizontal: Vec<u8>,
    vertical: Option<Axis>,
    row_lo: usize,
    side: u32,
    out_row: usize,
    avx2: bool,
) -> RgbImage {
    let out = match vertical {
        Some(axis) => {
            let mut out = vec![0u8; side as usize * out_row];
            if avx2 {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `avx2` is true only when the CPU has AVX2.
                unsafe {
                    x86::vertical(&horizontal, out_row, &axis, row_lo, &mut out)
                };
            } else {
                vertical_pass(&horizontal, out_row, &axis, row_lo, &mut out);
            }
            out
        }
        None => horizontal,
    };
    RgbImage::from_raw(side, side, out).expect("side × side × 3 bytes")
}

/// One row's kept columns, one output pixel and channel at a time (the AVX2 kernel: `x86::horizontal_rows`). No sum can overflow: |weights| sum to under
/// 2^23 and a byte is under 2^8 (PIL sums in 32 bits too); wrapping arithmetic only keeps the overflow checks of
/// the test build from blocking vectorisation.
fn horizontal_row(from_row: &[u8], axis: &Axis, out: &mut [u8]) {
    for (o, px) in out.chunks_exact_mut(3).enumerate() {
        let (first, weights) = axis.window(o);
        let input = &from_row[first * 3..(first + axis.taps) * 3];
        let mut sums = [HALF; 3];
        for (p, &k) in input.chunks_exact(3).zip(weights) {
            for c in 0..3 {
                sums[c] = sums[c].wrapping_add((p[c] as i32).wrapping_mul(k));
            }
        }
        for c in 0..3 {
            px[c] = clip8(sums[c]);
        }
    }
}

/// The vertical pass: each kept output row is a weighted sum of whole rows of `mid` (which starts at input row
/// `row_lo`), a loop the compiler vectorises; the AVX2 build of it is `x86::vertical`.
#[inline(always)]
fn vertical_pass(mid: &[u8], row_len: usize, axis: &Axis, row_lo: usize, out: &mut [u8]) {
    let mut sums = vec![0i32; row_len];
    for (o, out_row) in out.chunks_exact_mut(row_len).enumerate() {
        let (first, weights) = axis.window(o);
        sums.fill(HALF);
        for (j, &k) in weights.iter().enumerate() {
            if k == 0 {
                continue;
            }
            let row = &mid[(first + j - row_lo) * row_len..][..row_len];
            for (s, &p) in sums.iter_mut().zip(row) {
                *s = s.wrapping_add((p as i32).wrapping_mul(k));
            }
        }
        for (d, &s) in out_row.iter_mut().zip(&sums) {
            *d = clip8(s);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Axis, HALF, PRECISION_BITS};
    use std::arch::x86_64::*;

    /// [`super::vertical_pass`] compiled for AVX2 (8 sums a step instead of SSE2's 4, and `vpmulld`).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn vertical(mid: &[u8], row_len: usize, axis: &Axis, row_lo: usize, out: &mut [u8]) {
        super::vertical_pass(mid, row_len, axis, row_lo, out)
    }

    /// Bits of a weight's low part: a 22-bit weight is `high << LOW_BITS | low`, both fit 16-bit lanes.
    const LOW_BITS: i32 = 11;

    /// The weights laid out for [`horizontal_row`]: per output pixel, per four taps, the high parts then the low
    /// parts as 16 × i16 `[k0 k1 k0 k1 k0 k1 0 0 | k2 k3 k2 k3 k2 k3 0 0]`, the layout of the spread pixels;
    /// `None` if the axis's tap count is not a multiple of 4 (a very short input), which the portable code does.
    pub(super) fn spread_weights(axis: &Axis) -> Option<Vec<i16>> {
        if axis.taps == 0 || !axis.taps.is_multiple_of(4) {
            return None;
        }
        let mut spread = Vec::with_capacity(axis.weights.len() * 8);
        for k in axis.weights.chunks_exact(4) {
            for split in [|w: i32| w >> LOW_BITS, |w: i32| w & ((1 << LOW_BITS) - 1)] {
                let [k0, k1, k2, k3] = [k[0], k[1], k[2], k[3]].map(|w| split(w) as i16);
                spread.extend_from_slice(&[k0, k1, k0, k1, k0, k1, 0, 0, k2, k3, k2, k3, k2, k3, 0, 0]);
            }
        }
        Some(spread)
    }

    /// A window's bytes (3 × taps + 4 from `base`), or, past the image's end, those bytes copied into `padded`.
    #[inline(always)]
    fn window<'a>(from_row: &'a [u8], base: usize, taps: usize, padded: &'a mut [u8]) -> &'a [u8] {
        if base + taps * 3 + 4 <= from_row.len() {
            &from_row[base..base + taps * 3 + 4]
        } else {
            padded[..taps * 3].copy_from_slice(&from_row[base..base + taps * 3]);
            padded
        }
    }

    /// [`super::horizontal_row`] on two rows at once (`from_row`, and `next_row` after it), four input pixels a
    /// step: 16 bytes of each row loaded into both halves of a register, spread to 16-bit lanes
    /// `[r0 r1 g0 g1 b0 b1 0 0 | r2 r3 g2 g3 b2 b3 0 0]`, and `vpmaddwd` with the high and with the low parts of the
    /// weights; `high << 11 + low` is PIL's 32-bit sum exactly (each stays far inside 32 bits). One load of each
    /// weight step serves both rows, and the two pixels' sums are reduced, rounded and packed in one register. Each
    /// row is the row and all that follows it in the image; `spread` from [`spread_weights`].
    ///
    /// # Safety
    /// The CPU must have AVX2; `spread` must come from `spread_weights(axis)`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn horizontal_rows(
        from_row: &[u8],
        next_row: &[u8],
        axis: &Axis,
        spread: &[i16],
        out: &mut [u8],
        next_out: &mut [u8],
    ) {
        let steps = axis.taps / 4;
        #[rustfmt::skip]
        let lanes = _mm256_setr_epi8(
            0, -1, 3, -1, 1, -1, 4, -1, 2, -1, 5, -1, -1, -1, -1, -1,
            6, -1, 9, -1, 7, -1, 10, -1, 8, -1, 11, -1, -1, -1, -1, -1,
        );
        let half = _mm256_set1_epi32(HALF);
        let (mut padded, mut next_padded) = (vec![0u8; axis.taps * 3 + 4], vec![0u8; axis.taps * 3 + 4]);
        for (o, (px, next_px)) in out.chunks_exact_mut(3).zip(next_out.chunks_exact_mut(3)).enumerate() {
            let base = axis.first[o] * 3;
            let a = window(from_row, base, axis.taps, &mut padded);
            let b = window(next_row, base, axis.taps, &mut next_padded);
            let weights = &spread[o * steps * 32..(o + 1) * steps * 32];
            let zero = _mm256_setzero_si256();
            let (mut high_a, mut low_a, mut high_b, mut low_b) = (zero, zero, zero, zero);
            for s in 0..steps {
                // SAFETY: each window holds 3 × taps + 4 bytes, so 16 from 12 × s are inside; `weights` 32 × steps.
                unsafe {
                    let w = weights.as_ptr().add(32 * s) as *const __m256i;
                    let (w_high, w_low) = (_mm256_loadu_si256(w), _mm256_loadu_si256(w.add(1)));
                    let pa = _mm256_broadcastsi128_si256(_mm_loadu_si128(a.as_ptr().add(12 * s) as *const __m128i));
                    let pb = _mm256_broadcastsi128_si256(_mm_loadu_si128(b.as_ptr().add(12 * s) as *const __m128i));
                    let (pa, pb) = (_mm256_shuffle_epi8(pa, lanes), _mm256_shuffle_epi8(pb, lanes));
                    high_a = _mm256_add_epi32(high_a, _mm256_madd_epi16(pa, w_high));
                    low_a = _mm256_add_epi32(low_a, _mm256_madd_epi16(pa, w_low));
                    high_b = _mm256_add_epi32(high_b, _mm256_madd_epi16(pb, w_high));
                    low_b = _mm256_add_epi32(low_b, _mm256_madd_epi16(pb, w_low));
                }
            }
            // [a's pixel | b's pixel]: each row's two halves added, a's in the low lane, b's in the high.
            let fold = |x: __m256i, y: __m256i| {
                _mm256_add_epi32(_mm256_permute2x128_si256::<0x20>(x, y), _mm256_permute2x128_si256::<0x31>(x, y))
            };
            let sums = _mm256_add_epi32(_mm256_slli_epi32::<LOW_BITS>(fold(high_a, high_b)), fold(low_a, low_b));
            let shifted = _mm256_srai_epi32::<{ PRECISION_BITS as i32 }>(_mm256_add_epi32(sums, half));
            // Signed saturation to 16 bits, then unsigned to 8, within each lane: PIL's clamp to 0..=255.
            let bytes = _mm256_packus_epi16(_mm256_packs_epi32(shifted, shifted), _mm256_setzero_si256());
            px.copy_from_slice(&(_mm256_cvtsi256_si32(bytes) as u32).to_le_bytes()[..3]);
            next_px.copy_from_slice(&(_mm256_extract_epi32::<4>(bytes) as u32).to_le_bytes()[..3]);
        }
    }
}

/// Python's `round`, which rounds halves to even (torchvision's centre crop uses it).
fn round_half_even(v: f64) -> i64 {
    let r = v.round();
    if (v - v.trunc()).abs() == 0.5 && (r as i64) % 2 != 0 {
        (r - v.signum()) as i64
    } else {
        r as i64
    }
}

/// torchvision `Resize(side)` then `CenterCrop(side)`: the resized size and the crop's corner.
fn resize_then_crop_geometry(w: u32, h: u32, side: u32) -> (u32, u32, u32, u32) {
    let (new_w, new_h) = if w <= h {
        (side, ((side as u64 * h as u64) / w.max(1) as u64) as u32)
    } else {
        (((side as u64 * w as u64) / h.max(1) as u64) as u32, side)
    };
    let top = round_half_even((new_h as f64 - side as f64) / 2.0).max(0) as u32;
    let left = round_half_even((new_w as f64 - side as f64) / 2.0).max(0) as u32;
    (new_w, new_h, left, top)
}

/// torchvision `Resize(side)` + `CenterCrop(side)` on a PIL image.
pub fn resize_and_crop(src: &RgbImage, side: u32) -> RgbImage {
    resize_and_crop_with(src, side, use_avx2())
}

fn resize_and_crop_with(src: &RgbImage, side: u32, avx2: bool) -> RgbImage {
    let (w, h) = src.dimensions();
    let (new_w, new_h, left, top) = resize_then_crop_geometry(w, h, side);
    resize_cropped(src, new_w, new_h, left, top, side, avx2)
}

/// The model input tensor data, 3×side×side channel-major, normalised.
pub fn to_clip_tensor(src: &RgbImage, side: u32) -> Vec<f32> {
    let img = resize_and_crop(src, side);
    // Each channel's 256 possible values, computed as open_clip does (ToTensor's /255, then Normalize).
    let table: Vec<[f32; 256]> =
        (0..3).map(|c| std::array::from_fn(|v| (v as f32 / 255.0 - CLIP_MEAN[c]) / CLIP_STD[c])).collect();
    let plane = (side * side) as usize;
    let mut out = vec![0f32; 3 * plane];
    let (r, gb) = out.split_at_mut(plane);
    let (g, b) = gb.split_at_mut(plane);
    for (((p, r), g), b) in img.as_raw().chunks_exact(3).zip(r).zip(g).zip(b) {
        *r = table[0][p[0] as usize];
        *g = table[1][p[1] as usize];
        *b = table[2][p[2] as usize];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// PIL's resample written plainly, the whole image, both passes in full: what the fast path must equal.
    fn pil_resize_reference(src: &RgbImage, out_w: u32, out_h: u32) -> RgbImage {
        let (in_w, in_h) = src.dimensions();
        let horizontal = if out_w != in_w {
            let mut out = RgbImage::new(out_w, in_h);
            for (xx, (xmin, k)) in coefficients(in_w, out_w).iter().enumerate() {
                for y in 0..in_h {
                    for c in 0..3 {
                        let sum = k
                            .iter()
                            .enumerate()
                            .map(|(j, w)| src.get_pixel(*xmin as u32 + j as u32, y)[c] as i64 * *w as i64);
                        out.get_pixel_mut(xx as u32, y)[c] = clip8((HALF as i64 + sum.sum::<i64>()) as i32);
                    }
                }
            }
            out
        } else {
            src.clone()
        };
        if out_h == in_h {
            return horizontal;
        }
        let mut out = RgbImage::new(out_w, out_h);
        for (yy, (ymin, k)) in coefficients(in_h, out_h).iter().enumerate() {
            for x in 0..out_w {
                for c in 0..3 {
                    let sum = k
                        .iter()
                        .enumerate()
                        .map(|(j, w)| horizontal.get_pixel(x, *ymin as u32 + j as u32)[c] as i64 * *w as i64);
                    out.get_pixel_mut(x, yy as u32)[c] = clip8((HALF as i64 + sum.sum::<i64>()) as i32);
                }
            }
        }
        out
    }

    /// A busy picture: gradients, a checkerboard of full-range steps (the bicubic's overshoot must clamp), noise.
    fn busy(w: u32, h: u32) -> RgbImage {
        let mut state = 0x2545_f491_u32 ^ (w * 31 + h);
        RgbImage::from_fn(w, h, |x, y| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let check = if (x / 3 + y / 2) % 2 == 0 { 255 } else { 0 };
            image::Rgb([check, (x * 255 / w.max(1)) as u8, (state >> 24) as u8 ^ (y as u8)])
        })
    }

    fn avx2_variants() -> Vec<bool> {
        if cpu_has_avx2() {
            vec![false, true]
        } else {
            vec![false]
        }
    }

    #[test]
    fn the_cropped_resize_is_pils_resize_then_crop_on_every_path() {
        for (w, h) in [
            (1920, 1080),
            (640, 240),
            (240, 640),
            (225, 300),
            (224, 224),
            (50, 40),
            (223, 224),
            (300, 224),
            (224, 301),
            (7, 5),
            (1, 1),
            (401, 229),
        ] {
            let img = busy(w, h);
            let (new_w, new_h, left, top) = resize_then_crop_geometry(w, h, 224);
            let full = pil_resize_reference(&img, new_w, new_h);
            let want = image::imageops::crop_imm(&full, left, top, 224, 224).to_image();
            for avx2 in avx2_variants() {
                let got = resize_and_crop_with(&img, 224, avx2);
                assert_eq!(got.dimensions(), (224, 224));
                let differing = got.pixels().zip(want.pixels()).filter(|(a, b)| a != b).count();
                assert_eq!(differing, 0, "{w}x{h} (avx2: {avx2}): {differing} pixels differ from PIL's");
            }
        }
    }

    #[test]
    fn python_rounding() {
        assert_eq!(round_half_even(186.5), 186);
        assert_eq!(round_half_even(187.5), 188);
        assert_eq!(round_half_even(2.4), 2);
        assert_eq!(round_half_even(0.0), 0);
    }

    #[test]
    fn constant_images_stay_constant() {
        let img = RgbImage::from_pixel(640, 240, image::Rgb([10, 128, 250]));
        for avx2 in avx2_variants() {
            let out = resize_and_crop_with(&img, 224, avx2);
            assert_eq!(out.dimensions(), (224, 224));
            assert!(out.pixels().all(|p| p.0 == [10, 128, 250]));
        }
    }

    #[test]
    fn upscaling_and_square_inputs() {
        let img = RgbImage::from_fn(50, 40, |x, y| image::Rgb([(x * 5) as u8, (y * 6) as u8, 0]));
        let out = resize_and_crop(&img, 224);
        assert_eq!(out.dimensions(), (224, 224));
        let sq = RgbImage::from_pixel(224, 224, image::Rgb([1, 2, 3]));
        assert_eq!(resize_and_crop(&sq, 224), sq);
        let tensor = to_clip_tensor(&sq, 224);
        assert_eq!(tensor.len(), 3 * 224 * 224);
        assert_eq!(tensor[0], (1.0 / 255.0 - CLIP_MEAN[0]) / CLIP_STD[0]);
        assert_eq!(tensor[2 * 224 * 224], (3.0 / 255.0 - CLIP_MEAN[2]) / CLIP_STD[2]);
    }
}
