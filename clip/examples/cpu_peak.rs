//! This CPU's peak for each of the encoder's kernel families, measured, so that a forward pass can be written as a
//! share of it (BENCHMARKS.md, "The forward pass as a share of the CPU's peak"): f32 FMA (AVX2 `vfmadd231ps` on
//! ymm, and AVX-512 on zmm where present), the AVX2 int8 pairs (`vpmaddubsw` + `vpmaddwd` + `vpaddd`, the AVX2
//! int8 kernel's inner step: 32 8-bit products), `vpdpbusd` (AVX-512 VNNI on zmm, 64 products; AVX-VNNI on ymm,
//! 32), and `vpmaddwd` + `vpaddd` alone (the exact step of the 8-bit weights' kernel, 16 products). Each is a loop of
//! independent accumulators (no dependency stalls), run on one thread and on `--threads` at
//! once; one JSON line per family with multiply-adds per second. Two lines are not peaks but an A/B: the 8-bit
//! weights' AVX2 kernel's inner loop with its weights as stored (i8) and pre-extended to i16, in L1.
//!
//! `cargo run --release -p failrag-clip --example cpu_peak -- [--threads 2] [--seconds 0.5]`

use std::time::Instant;

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// 12 accumulators × `iters` FMAs on ymm: 96 multiply-adds an iteration.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma_ymm(iters: u64) -> f32 {
        let b = _mm256_set1_ps(1.000_001);
        let c = _mm256_set1_ps(1e-7);
        let mut a = [_mm256_set1_ps(1.0); 12];
        for _ in 0..iters {
            for v in a.iter_mut() {
                *v = _mm256_fmadd_ps(*v, b, c);
            }
        }
        let s = a.iter().fold(_mm256_setzero_ps(), |s, v| _mm256_add_ps(s, *v));
        _mm256_cvtss_f32(s)
    }

    /// 16 accumulators × `iters` FMAs on zmm: 256 multiply-adds an iteration.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma_zmm(iters: u64) -> f32 {
        let b = _mm512_set1_ps(1.000_001);
        let c = _mm512_set1_ps(1e-7);
        let mut a = [_mm512_set1_ps(1.0); 16];
        for _ in 0..iters {
            for v in a.iter_mut() {
                *v = _mm512_fmadd_ps(*v, b, c);
            }
        }
        let s = a.iter().fold(_mm512_setzero_ps(), |s, v| _mm512_add_ps(s, *v));
        _mm512_reduce_add_ps(s)
    }

    /// The AVX2 int8 step: `vpmaddubsw` (32 u8×i8 products into 16 i16 pair sums), `vpmaddwd` by ones (8 i32),
    /// `vpaddd`; 12 independent chains, 384 products an iteration. Each chain's bytes are its own accumulator, so
    /// the products cannot be hoisted out of the loop (with 12 chains the ~7-cycle chain latency stays hidden).
    #[target_feature(enable = "avx2")]
    pub unsafe fn pairs_ymm(iters: u64) -> i32 {
        let w = _mm256_set1_epi8(-2);
        let ones = _mm256_set1_epi16(1);
        let mut acc: [__m256i; 12] = std::array::from_fn(|i| _mm256_set1_epi8(i as i8 + 1));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_add_epi32(*v, _mm256_madd_epi16(_mm256_maddubs_epi16(*v, w), ones));
            }
        }
        let s = acc.iter().fold(_mm256_setzero_si256(), |s, v| _mm256_add_epi32(s, *v));
        _mm256_extract_epi32::<0>(s)
    }

    /// The exact int8 step of the 8-bit weights' kernel: `vpmaddwd` of i16 pairs (16 products into 8 i32) and
    /// `vpaddd`; 12 chains, 192 products an iteration. Its peak, not the pairs step's, is what that kernel can reach.
    #[target_feature(enable = "avx2")]
    pub unsafe fn madd_ymm(iters: u64) -> i32 {
        let w = _mm256_set1_epi16(-2);
        let mut acc: [__m256i; 12] = std::array::from_fn(|i| _mm256_set1_epi16(i as i16 + 1));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_add_epi32(*v, _mm256_madd_epi16(*v, w));
            }
        }
        let s = acc.iter().fold(_mm256_setzero_si256(), |s, v| _mm256_add_epi32(s, *v));
        _mm256_extract_epi32::<0>(s)
    }

    /// Steps of [`kernel_step`]'s weights, held in L1 (2 KB as i8, 4 KB as i16).
    const STEPS: usize = 64;
    pub const STEPS_F64: f64 = STEPS as f64;

    /// The 8-bit weights' AVX2 kernel inner loop as `dense_i8::kernel_avx2_half::<5>` runs it — per step of 2 k
    /// values, 5 rows × 16 columns: one broadcast of a row's i16 pair, two `vpmaddwd` and two `vpaddd` a row, 160
    /// products — over [`STEPS`] steps of weights in L1, `iters` times. `extended`: the weights stored as i16 (a plain
    /// load a step), else as i8 sign-extended by `vpmovsxbw` each step, as the kernel does: the A/B of the
    /// "pre-extended 8-bit weights" lever at its ceiling (no cache misses, no packing, no epilogue).
    #[target_feature(enable = "avx2")]
    pub unsafe fn kernel_step(iters: u64, extended: bool) -> i32 {
        let w8: Vec<i8> = (0..STEPS * 32).map(|i| (i % 251) as i8).collect();
        let w16: Vec<i16> = w8.iter().map(|&v| v as i16).collect();
        let x: Vec<i32> = (0..STEPS * 5).map(|i| (i as i32 % 97) * 0x0001_0003).collect();
        let mut acc = [[_mm256_setzero_si256(); 2]; 5];
        // SAFETY: every load is of step s < STEPS of buffers holding STEPS steps (32 values each).
        unsafe {
            for _ in 0..iters {
                for s in 0..STEPS {
                    let (w0, w1) = match extended {
                        true => (
                            _mm256_loadu_si256(w16.as_ptr().add(s * 32).cast()),
                            _mm256_loadu_si256(w16.as_ptr().add(s * 32 + 16).cast()),
                        ),
                        false => (
                            _mm256_cvtepi8_epi16(_mm_loadu_si128(w8.as_ptr().add(s * 32).cast())),
                            _mm256_cvtepi8_epi16(_mm_loadu_si128(w8.as_ptr().add(s * 32 + 16).cast())),
                        ),
                    };
                    for (r, a) in acc.iter_mut().enumerate() {
                        let xv = _mm256_set1_epi32(x[s * 5 + r]);
                        a[0] = _mm256_add_epi32(a[0], _mm256_madd_epi16(xv, w0));
                        a[1] = _mm256_add_epi32(a[1], _mm256_madd_epi16(xv, w1));
                    }
                }
            }
        }
        let s = acc.iter().flatten().fold(_mm256_setzero_si256(), |s, v| _mm256_add_epi32(s, *v));
        _mm256_extract_epi32::<0>(s)
    }

    /// `vpdpbusd` on zmm: 12 chains, 768 products an iteration.
    #[target_feature(enable = "avx512f,avx512vnni")]
    pub unsafe fn vnni_zmm(iters: u64) -> i32 {
        let x = _mm512_set1_epi8(3);
        let w = _mm512_set1_epi8(-2);
        let mut acc = [_mm512_setzero_si512(); 12];
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_dpbusd_epi32(*v, x, w);
            }
        }
        let s = acc.iter().fold(_mm512_setzero_si512(), |s, v| _mm512_add_epi32(s, *v));
        _mm512_reduce_add_epi32(s)
    }

    /// `vpdpbusd` on ymm (AVX-VNNI, VEX-encoded): 12 chains, 384 products an iteration.
    #[target_feature(enable = "avxvnni")]
    pub unsafe fn avxvnni_ymm(iters: u64) -> i32 {
        let x = _mm256_set1_epi8(3);
        let w = _mm256_set1_epi8(-2);
        let mut acc = [_mm256_setzero_si256(); 12];
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_dpbusd_avx_epi32(*v, x, w);
            }
        }
        let s = acc.iter().fold(_mm256_setzero_si256(), |s, v| _mm256_add_epi32(s, *v));
        _mm256_extract_epi32::<0>(s)
    }
}

/// A family: its name, multiply-adds per loop iteration, and the loop (None: this CPU lacks it).
type Family = (&'static str, f64, Option<fn(u64) -> f64>);

fn families() -> Vec<Family> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        let fma_ymm: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX2 and FMA were detected (below).
            unsafe { x86::fma_ymm(n) as f64 }
        };
        let fma_zmm: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX-512F was detected.
            unsafe { x86::fma_zmm(n) as f64 }
        };
        let pairs_ymm: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX2 was detected.
            unsafe { x86::pairs_ymm(n) as f64 }
        };
        let madd_ymm: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX2 was detected.
            unsafe { x86::madd_ymm(n) as f64 }
        };
        let kernel_i8: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX2 was detected.
            unsafe { x86::kernel_step(n, false) as f64 }
        };
        let kernel_i16: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX2 was detected.
            unsafe { x86::kernel_step(n, true) as f64 }
        };
        let vnni_zmm: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX-512F and AVX-512 VNNI were detected.
            unsafe { x86::vnni_zmm(n) as f64 }
        };
        let avxvnni_ymm: fn(u64) -> f64 = |n| {
            // SAFETY: listed only where AVX-VNNI was detected.
            unsafe { x86::avxvnni_ymm(n) as f64 }
        };
        vec![
            ("f32-fma-avx2", 96.0, (has!("avx2") && has!("fma")).then_some(fma_ymm)),
            ("f32-fma-avx512", 256.0, has!("avx512f").then_some(fma_zmm)),
            ("int8-avx2-pairs", 384.0, has!("avx2").then_some(pairs_ymm)),
            ("int8-avx2-madd", 192.0, has!("avx2").then_some(madd_ymm)),
            // Not peaks: the 8-bit kernel's inner loop on i8 weights as stored, and on weights pre-extended to i16.
            ("int8-avx2-kernel-i8-weights", 160.0 * x86::STEPS_F64, has!("avx2").then_some(kernel_i8)),
            ("int8-avx2-kernel-i16-weights", 160.0 * x86::STEPS_F64, has!("avx2").then_some(kernel_i16)),
            ("int8-avx512-vnni", 768.0, (has!("avx512f") && has!("avx512vnni")).then_some(vnni_zmm)),
            ("int8-avx-vnni", 384.0, has!("avxvnni").then_some(avxvnni_ymm)),
        ]
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Vec::new()
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = arg(&args, "--threads").map(|t| t.parse()).transpose()?.unwrap_or(2).max(1);
    let seconds: f64 = arg(&args, "--seconds").map(|s| s.parse()).transpose()?.unwrap_or(0.5);
    for (name, macs_per_iter, run) in families() {
        let Some(run) = run else {
            println!("{{\"family\": \"{name}\", \"available\": false}}");
            continue;
        };
        // Calibrate the iteration count to about `seconds` on one thread.
        let mut iters = 1_000_000u64;
        loop {
            let t = Instant::now();
            std::hint::black_box(run(iters));
            let dt = t.elapsed().as_secs_f64();
            if dt > seconds / 4.0 {
                iters = (iters as f64 * seconds / dt) as u64;
                break;
            }
            iters *= 4;
        }
        let rate = |n: usize| {
            let t = Instant::now();
            std::thread::scope(|s| {
                for _ in 0..n {
                    s.spawn(|| std::hint::black_box(run(iters)));
                }
            });
            iters as f64 * macs_per_iter * n as f64 / t.elapsed().as_secs_f64()
        };
        // The better of three, as a peak is what the CPU can do when nothing disturbs it.
        let best = |n: usize| (0..3).map(|_| rate(n)).fold(0.0, f64::max);
        let (one, all) = (best(1), best(threads));
        println!(
            "{{\"family\": \"{name}\", \"available\": true, \"gmac_per_s_1_thread\": {:.1}, \"gmac_per_s_{threads}_threads\": {:.1}}}",
            one / 1e9,
            all / 1e9
        );
    }
    Ok(())
}
