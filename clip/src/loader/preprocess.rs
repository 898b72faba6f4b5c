//! Image preprocessing identical to open_clip's: resize the shortest side to the model's input size with PIL's
//! bicubic filter, centre-crop a square, scale to [0, 1], normalise with the OpenAI CLIP mean and std, lay out as
//! 1×3×S×S channel-major.
//!
//! The resampler reproduces PIL's `ImagingResample` for 8-bit images (separable bicubic with a = -0.5, support
//! widened by the downscale factor for antialiasing, 22-bit fixed-point coefficients, horizontal pass first with an
//! 8-bit intermediate), because that is what the reference embeddings of every real CLIP export were computed with.

use image::RgbImage;

// The constants exactly as open_clip (and OpenAI's CLIP) write them.
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

const PRECISION_BITS: u32 = 32 - 8 - 2;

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

fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes like PIL's `Image.resize((w, h), Image.BICUBIC)` on an RGB image.
pub fn resize_bicubic_pil(src: &RgbImage, out_w: u32, out_h: u32) -> RgbImage {
    let (in_w, in_h) = src.dimensions();
    let horizontal = if out_w != in_w {
        let coeffs = coefficients(in_w, out_w);
        let mut out = RgbImage::new(out_w, in_h);
        let s = src.as_raw();
        let row = in_w as usize * 3;
        for y in 0..in_h as usize {
            for (xx, (xmin, k)) in coeffs.iter().enumerate() {
                for c in 0..3 {
                    let mut acc: i64 = 1 << (PRECISION_BITS - 1);
                    for (j, w) in k.iter().enumerate() {
                        acc += s[y * row + (xmin + j) * 3 + c] as i64 * *w as i64;
                    }
                    out.as_mut()[(y * out_w as usize + xx) * 3 + c] = clip8(acc);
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
    let coeffs = coefficients(in_h, out_h);
    let mut out = RgbImage::new(out_w, out_h);
    let s = horizontal.as_raw();
    let row = out_w as usize * 3;
    for (yy, (ymin, k)) in coeffs.iter().enumerate() {
        for x in 0..row {
            let mut acc: i64 = 1 << (PRECISION_BITS - 1);
            for (j, w) in k.iter().enumerate() {
                acc += s[(ymin + j) * row + x] as i64 * *w as i64;
            }
            out.as_mut()[yy * row + x] = clip8(acc);
        }
    }
    out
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

/// torchvision `Resize(side)` + `CenterCrop(side)` on a PIL image.
pub fn resize_and_crop(src: &RgbImage, side: u32) -> RgbImage {
    let (w, h) = src.dimensions();
    let (new_w, new_h) = if w <= h {
        (side, ((side as u64 * h as u64) / w.max(1) as u64) as u32)
    } else {
        (((side as u64 * w as u64) / h.max(1) as u64) as u32, side)
    };
    let resized = if (new_w, new_h) == (w, h) { src.clone() } else { resize_bicubic_pil(src, new_w, new_h) };
    let top = round_half_even((new_h as f64 - side as f64) / 2.0).max(0) as u32;
    let left = round_half_even((new_w as f64 - side as f64) / 2.0).max(0) as u32;
    image::imageops::crop_imm(&resized, left, top, side, side).to_image()
}

/// The model input tensor data, 3×side×side channel-major, normalised.
pub fn to_clip_tensor(src: &RgbImage, side: u32) -> Vec<f32> {
    let img = resize_and_crop(src, side);
    let plane = (side * side) as usize;
    let mut out = vec![0f32; 3 * plane];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (p[c] as f32 / 255.0 - CLIP_MEAN[c]) / CLIP_STD[c];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let out = resize_and_crop(&img, 224);
        assert_eq!(out.dimensions(), (224, 224));
        assert!(out.pixels().all(|p| p.0 == [10, 128, 250]));
    }

    #[test]
    fn upscaling_and_square_inputs() {
        let img = RgbImage::from_fn(50, 40, |x, y| image::Rgb([(x * 5) as u8, (y * 6) as u8, 0]));
        let out = resize_and_crop(&img, 224);
        assert_eq!(out.dimensions(), (224, 224));
        let sq = RgbImage::from_pixel(224, 224, image::Rgb([1, 2, 3]));
        assert_eq!(resize_and_crop(&sq, 224), sq);
        assert_eq!(to_clip_tensor(&sq, 224).len(), 3 * 224 * 224);
    }
}
