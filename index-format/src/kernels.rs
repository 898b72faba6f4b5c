//! The inner loops of search. On x86-64 CPUs with AVX-512F explicit 512-bit intrinsics, else with AVX2 and FMA
//! 256-bit ones (checked once per search; `FAILRAG_NO_AVX512=1` forces the AVX2 loop, to compare): four rows per
//! pass, f16 rows widened in registers. Elsewhere a portable loop. The compiler does not vectorise a float reduction by itself (it may not reassociate the sum),
//! which is why this is written out; `bench/search_vs_faiss.py` measures the result against faiss and numpy.

use half::f16;

/// What to compute per row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    Dot,
    L2Squared,
}

fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn l2sq_portable(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The row loop both vector paths share: four rows per pass through `four` when all four are kept, else row by row
/// through `one`. Inlined into each path's `#[target_feature]` function, so the closures compile with its features.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn scan_rows<T>(
    rows: &[T],
    dim: usize,
    keep: &impl Fn(usize) -> bool,
    visit: &mut impl FnMut(usize, f32),
    one: impl Fn(&[T]) -> f32,
    four: impl Fn([&[T]; 4]) -> [f32; 4],
) {
    let count = rows.len() / dim.max(1);
    let row = |r: usize| &rows[r * dim..(r + 1) * dim];
    let mut i = 0;
    while i + 4 <= count {
        if (i..i + 4).all(keep) {
            for (r, v) in four([row(i), row(i + 1), row(i + 2), row(i + 3)]).into_iter().enumerate() {
                visit(i + r, v);
            }
        } else {
            for r in (i..i + 4).filter(|&r| keep(r)) {
                visit(r, one(row(r)));
            }
        }
        i += 4;
    }
    for r in (i..count).filter(|&r| keep(r)) {
        visit(r, one(row(r)));
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use half::f16;
    use std::arch::x86_64::*;

    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have AVX2; no memory is read.
    unsafe fn hsum(v: __m256) -> f32 {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            let mut lanes = [0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), v);
            lanes.iter().sum()
        }
    }

    /// Loads 8 entry components as f32: plain for f32 rows, widened by F16C for f16 rows.
    trait Load8: Copy {
        /// # Safety
        ///
        /// `p` must be valid for reading 8 values, and the CPU must have AVX2 (and F16C for f16 values).
        unsafe fn load8(p: *const Self) -> __m256;
        fn widen(self) -> f32;
    }
    impl Load8 for f32 {
        #[inline(always)]
        /// # Safety
        ///
        /// `p` must be valid for reading 8 values, and the CPU must have AVX2 (and F16C for f16 values).
        unsafe fn load8(p: *const f32) -> __m256 {
            // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
            // needs: the CPU features, and reads within the slices' lengths.
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        fn widen(self) -> f32 {
            self
        }
    }
    impl Load8 for f16 {
        #[inline(always)]
        /// # Safety
        ///
        /// `p` must be valid for reading 8 values, and the CPU must have AVX2 (and F16C for f16 values).
        unsafe fn load8(p: *const f16) -> __m256 {
            // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
            // needs: the CPU features, and reads within the slices' lengths.
            unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)) }
        }
        #[inline(always)]
        fn widen(self) -> f32 {
            self.to_f32()
        }
    }

    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have this module's instruction set (checked by the dispatcher in `search.rs`). Nothing else:
    /// every read stays within the shorter of the two slices.
    unsafe fn reduce<T: Load8, const L2: bool>(q: &[f32], e: &[T]) -> f32 {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            let n = q.len().min(e.len());
            let (pq, pe) = (q.as_ptr(), e.as_ptr());
            let mut acc = [_mm256_setzero_ps(); 4];
            let mut i = 0;
            let step = |acc: __m256, i: usize| {
                let (x, y) = (_mm256_loadu_ps(pq.add(i)), T::load8(pe.add(i)));
                if L2 {
                    let d = _mm256_sub_ps(x, y);
                    _mm256_fmadd_ps(d, d, acc)
                } else {
                    _mm256_fmadd_ps(x, y, acc)
                }
            };
            while i + 32 <= n {
                acc[0] = step(acc[0], i);
                acc[1] = step(acc[1], i + 8);
                acc[2] = step(acc[2], i + 16);
                acc[3] = step(acc[3], i + 24);
                i += 32;
            }
            while i + 8 <= n {
                acc[0] = step(acc[0], i);
                i += 8;
            }
            let mut s = hsum(_mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3])));
            while i < n {
                let (x, y) = (q[i], e[i].widen());
                s += if L2 { (x - y) * (x - y) } else { x * y };
                i += 1;
            }
            s
        }
    }

    /// Four rows at once: four memory streams in flight instead of one, which is what lets a memory-bound scan
    /// approach the machine's bandwidth; the query is loaded once for all four. Written out by hand (named
    /// accumulators, no arrays) so that everything stays in the 16 ymm registers instead of spilling to the stack.
    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have this module's instruction set (checked by the dispatcher in `search.rs`). Nothing else:
    /// every read stays within the shortest of the slices.
    unsafe fn reduce4<T: Load8, const L2: bool>(q: &[f32], rows: [&[T]; 4]) -> [f32; 4] {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            let n = rows.iter().fold(q.len(), |n, r| n.min(r.len()));
            let pq = q.as_ptr();
            let (p0, p1, p2, p3) = (rows[0].as_ptr(), rows[1].as_ptr(), rows[2].as_ptr(), rows[3].as_ptr());
            let z = _mm256_setzero_ps();
            let (mut a0, mut b0, mut a1, mut b1, mut a2, mut b2, mut a3, mut b3) = (z, z, z, z, z, z, z, z);
            let term = |x: __m256, y: __m256, acc: __m256| {
                if L2 {
                    let d = _mm256_sub_ps(x, y);
                    _mm256_fmadd_ps(d, d, acc)
                } else {
                    _mm256_fmadd_ps(x, y, acc)
                }
            };
            // Ask for the data eight rows ahead (two blocks on) while this one is summed: a single query is
            // memory-bound, and the hardware prefetcher alone does not keep enough lines in flight. (wrapping_add:
            // the address may lie past the mapping; a prefetch never faults.)
            let ahead = 8 * n;
            let mut i = 0;
            while i + 16 <= n {
                let (x0, x1) = (_mm256_loadu_ps(pq.add(i)), _mm256_loadu_ps(pq.add(i + 8)));
                _mm_prefetch::<_MM_HINT_T0>(p0.wrapping_add(i + ahead) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(p1.wrapping_add(i + ahead) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(p2.wrapping_add(i + ahead) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(p3.wrapping_add(i + ahead) as *const i8);
                a0 = term(x0, T::load8(p0.add(i)), a0);
                b0 = term(x1, T::load8(p0.add(i + 8)), b0);
                a1 = term(x0, T::load8(p1.add(i)), a1);
                b1 = term(x1, T::load8(p1.add(i + 8)), b1);
                a2 = term(x0, T::load8(p2.add(i)), a2);
                b2 = term(x1, T::load8(p2.add(i + 8)), b2);
                a3 = term(x0, T::load8(p3.add(i)), a3);
                b3 = term(x1, T::load8(p3.add(i + 8)), b3);
                i += 16;
            }
            let mut out = [
                hsum(_mm256_add_ps(a0, b0)),
                hsum(_mm256_add_ps(a1, b1)),
                hsum(_mm256_add_ps(a2, b2)),
                hsum(_mm256_add_ps(a3, b3)),
            ];
            for (r, o) in out.iter_mut().enumerate() {
                for j in i..n {
                    let (x, y) = (q[j], rows[r][j].widen());
                    *o += if L2 { (x - y) * (x - y) } else { x * y };
                }
            }
            out
        }
    }

    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have this module's instruction set (checked by the dispatcher in `search.rs`).
    unsafe fn scan<T: Load8>(
        q: &[f32],
        rows: &[T],
        dim: usize,
        l2: bool,
        keep: &impl Fn(usize) -> bool,
        visit: &mut impl FnMut(usize, f32),
    ) {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            if l2 {
                super::scan_rows(rows, dim, keep, visit, |r| reduce::<T, true>(q, r), |b| reduce4::<T, true>(q, b))
            } else {
                super::scan_rows(rows, dim, keep, visit, |r| reduce::<T, false>(q, r), |b| reduce4::<T, false>(q, b))
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    /// # Safety
    ///
    /// The CPU must have the features this function is compiled for (`is_x86_feature_detected!` before the call).
    pub unsafe fn scan_f32(
        q: &[f32],
        rows: &[f32],
        dim: usize,
        l2: bool,
        keep: &impl Fn(usize) -> bool,
        visit: &mut impl FnMut(usize, f32),
    ) {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe { scan(q, rows, dim, l2, keep, visit) }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    /// # Safety
    ///
    /// The CPU must have the features this function is compiled for (`is_x86_feature_detected!` before the call).
    pub unsafe fn scan_f16(
        q: &[f32],
        rows: &[f16],
        dim: usize,
        l2: bool,
        keep: &impl Fn(usize) -> bool,
        visit: &mut impl FnMut(usize, f32),
    ) {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe { scan(q, rows, dim, l2, keep, visit) }
    }
}

/// The same loops with 512-bit registers, for CPUs with AVX-512F: 16 lanes per instruction, and f16 rows widened
/// 16 at a time (`vcvtph2ps zmm`), which is what makes f16 storage pay off where widening, not memory, limits the
/// AVX2 loop.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use half::f16;
    use std::arch::x86_64::*;

    trait Load16: Copy {
        /// # Safety
        ///
        /// `p` must be valid for reading 16 values, and the CPU must have AVX-512F.
        unsafe fn load16(p: *const Self) -> __m512;
        fn widen(self) -> f32;
    }
    impl Load16 for f32 {
        #[inline(always)]
        /// # Safety
        ///
        /// `p` must be valid for reading 16 values, and the CPU must have AVX-512F.
        unsafe fn load16(p: *const f32) -> __m512 {
            // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
            // needs: the CPU features, and reads within the slices' lengths.
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        fn widen(self) -> f32 {
            self
        }
    }
    impl Load16 for f16 {
        #[inline(always)]
        /// # Safety
        ///
        /// `p` must be valid for reading 16 values, and the CPU must have AVX-512F.
        unsafe fn load16(p: *const f16) -> __m512 {
            // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
            // needs: the CPU features, and reads within the slices' lengths.
            unsafe { _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i)) }
        }
        #[inline(always)]
        fn widen(self) -> f32 {
            self.to_f32()
        }
    }

    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have AVX-512F; no memory is read.
    unsafe fn term<const L2: bool>(x: __m512, y: __m512, acc: __m512) -> __m512 {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            if L2 {
                let d = _mm512_sub_ps(x, y);
                _mm512_fmadd_ps(d, d, acc)
            } else {
                _mm512_fmadd_ps(x, y, acc)
            }
        }
    }

    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have this module's instruction set (checked by the dispatcher in `search.rs`). Nothing else:
    /// every read stays within the shorter of the two slices.
    unsafe fn reduce<T: Load16, const L2: bool>(q: &[f32], e: &[T]) -> f32 {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            let n = q.len().min(e.len());
            let (pq, pe) = (q.as_ptr(), e.as_ptr());
            let (mut a, mut b) = (_mm512_setzero_ps(), _mm512_setzero_ps());
            let mut i = 0;
            while i + 32 <= n {
                a = term::<L2>(_mm512_loadu_ps(pq.add(i)), T::load16(pe.add(i)), a);
                b = term::<L2>(_mm512_loadu_ps(pq.add(i + 16)), T::load16(pe.add(i + 16)), b);
                i += 32;
            }
            while i + 16 <= n {
                a = term::<L2>(_mm512_loadu_ps(pq.add(i)), T::load16(pe.add(i)), a);
                i += 16;
            }
            let mut s = _mm512_reduce_add_ps(_mm512_add_ps(a, b));
            while i < n {
                let (x, y) = (q[i], e[i].widen());
                s += if L2 { (x - y) * (x - y) } else { x * y };
                i += 1;
            }
            s
        }
    }

    /// Four rows per pass, two 16-lane accumulators each (see the AVX2 version for why four rows and the prefetch).
    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have this module's instruction set (checked by the dispatcher in `search.rs`). Nothing else:
    /// every read stays within the shortest of the slices.
    unsafe fn reduce4<T: Load16, const L2: bool>(q: &[f32], rows: [&[T]; 4]) -> [f32; 4] {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            let n = rows.iter().fold(q.len(), |n, r| n.min(r.len()));
            let pq = q.as_ptr();
            let (p0, p1, p2, p3) = (rows[0].as_ptr(), rows[1].as_ptr(), rows[2].as_ptr(), rows[3].as_ptr());
            let z = _mm512_setzero_ps();
            let (mut a0, mut b0, mut a1, mut b1, mut a2, mut b2, mut a3, mut b3) = (z, z, z, z, z, z, z, z);
            let ahead = 8 * n;
            let mut i = 0;
            while i + 32 <= n {
                let (x0, x1) = (_mm512_loadu_ps(pq.add(i)), _mm512_loadu_ps(pq.add(i + 16)));
                // 32 components are one 64-byte line of f16 but two of f32: prefetch every line. Into L2 (T1), not
                // L1: an L2 prefetch does not hold one of the core's few L1 fill buffers, so more lines are in flight
                // (f32 at 10^6 rows: ~140 instead of ~160 ms, bench/search_vs_faiss.py).
                _mm_prefetch::<_MM_HINT_T1>(p0.wrapping_add(i + ahead) as *const i8);
                _mm_prefetch::<_MM_HINT_T1>(p1.wrapping_add(i + ahead) as *const i8);
                _mm_prefetch::<_MM_HINT_T1>(p2.wrapping_add(i + ahead) as *const i8);
                _mm_prefetch::<_MM_HINT_T1>(p3.wrapping_add(i + ahead) as *const i8);
                if std::mem::size_of::<T>() == 4 {
                    _mm_prefetch::<_MM_HINT_T1>(p0.wrapping_add(i + ahead + 16) as *const i8);
                    _mm_prefetch::<_MM_HINT_T1>(p1.wrapping_add(i + ahead + 16) as *const i8);
                    _mm_prefetch::<_MM_HINT_T1>(p2.wrapping_add(i + ahead + 16) as *const i8);
                    _mm_prefetch::<_MM_HINT_T1>(p3.wrapping_add(i + ahead + 16) as *const i8);
                }
                a0 = term::<L2>(x0, T::load16(p0.add(i)), a0);
                b0 = term::<L2>(x1, T::load16(p0.add(i + 16)), b0);
                a1 = term::<L2>(x0, T::load16(p1.add(i)), a1);
                b1 = term::<L2>(x1, T::load16(p1.add(i + 16)), b1);
                a2 = term::<L2>(x0, T::load16(p2.add(i)), a2);
                b2 = term::<L2>(x1, T::load16(p2.add(i + 16)), b2);
                a3 = term::<L2>(x0, T::load16(p3.add(i)), a3);
                b3 = term::<L2>(x1, T::load16(p3.add(i + 16)), b3);
                i += 32;
            }
            let mut out = [
                _mm512_reduce_add_ps(_mm512_add_ps(a0, b0)),
                _mm512_reduce_add_ps(_mm512_add_ps(a1, b1)),
                _mm512_reduce_add_ps(_mm512_add_ps(a2, b2)),
                _mm512_reduce_add_ps(_mm512_add_ps(a3, b3)),
            ];
            for (r, o) in out.iter_mut().enumerate() {
                for j in i..n {
                    let (x, y) = (q[j], rows[r][j].widen());
                    *o += if L2 { (x - y) * (x - y) } else { x * y };
                }
            }
            out
        }
    }

    #[inline(always)]
    /// # Safety
    ///
    /// The CPU must have this module's instruction set (checked by the dispatcher in `search.rs`).
    unsafe fn scan<T: Load16>(
        q: &[f32],
        rows: &[T],
        dim: usize,
        l2: bool,
        keep: &impl Fn(usize) -> bool,
        visit: &mut impl FnMut(usize, f32),
    ) {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe {
            if l2 {
                super::scan_rows(rows, dim, keep, visit, |r| reduce::<T, true>(q, r), |b| reduce4::<T, true>(q, b))
            } else {
                super::scan_rows(rows, dim, keep, visit, |r| reduce::<T, false>(q, r), |b| reduce4::<T, false>(q, b))
            }
        }
    }

    #[target_feature(enable = "avx512f")]
    /// # Safety
    ///
    /// The CPU must have the features this function is compiled for (`is_x86_feature_detected!` before the call).
    pub unsafe fn scan_f32(
        q: &[f32],
        rows: &[f32],
        dim: usize,
        l2: bool,
        keep: &impl Fn(usize) -> bool,
        visit: &mut impl FnMut(usize, f32),
    ) {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe { scan(q, rows, dim, l2, keep, visit) }
    }

    #[target_feature(enable = "avx512f")]
    /// # Safety
    ///
    /// The CPU must have the features this function is compiled for (`is_x86_feature_detected!` before the call).
    pub unsafe fn scan_f16(
        q: &[f32],
        rows: &[f16],
        dim: usize,
        l2: bool,
        keep: &impl Fn(usize) -> bool,
        visit: &mut impl FnMut(usize, f32),
    ) {
        // SAFETY: this function's `# Safety` contract, which its caller upholds, is what every operation below
        // needs: the CPU features, and reads within the slices' lengths.
        unsafe { scan(q, rows, dim, l2, keep, visit) }
    }
}

/// The search loop this CPU runs, after `FAILRAG_NO_AVX512` (`--version`).
pub fn search_kernel() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx512f() {
            return "avx512f";
        }
        if has_avx2_fma() {
            return "avx2+fma";
        }
    }
    "portable"
}

#[cfg(target_arch = "x86_64")]
fn has_avx512f() -> bool {
    static USE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *USE.get_or_init(|| std::is_x86_feature_detected!("avx512f") && std::env::var_os("FAILRAG_NO_AVX512").is_none())
}

#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
}

/// Calls `visit(row, value)` for every row `i` of `rows` (row-major, `dim` wide) with `keep(i)`.
pub fn scan_f32(
    q: &[f32],
    rows: &[f32],
    dim: usize,
    kernel: Kernel,
    keep: &impl Fn(usize) -> bool,
    visit: &mut impl FnMut(usize, f32),
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx512f() {
        // SAFETY: the CPU supports AVX-512F (checked just above); loads stay inside the slices.
        return unsafe { avx512::scan_f32(q, rows, dim, kernel == Kernel::L2Squared, keep, visit) };
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above); loads stay inside the slices.
        return unsafe { avx2::scan_f32(q, rows, dim, kernel == Kernel::L2Squared, keep, visit) };
    }
    for (i, row) in rows.chunks_exact(dim).enumerate() {
        if keep(i) {
            visit(i, if kernel == Kernel::L2Squared { l2sq_portable(q, row) } else { dot_portable(q, row) });
        }
    }
}

/// Like [`scan_f32`] for f16 rows.
pub fn scan_f16(
    q: &[f32],
    rows: &[f16],
    dim: usize,
    kernel: Kernel,
    keep: &impl Fn(usize) -> bool,
    visit: &mut impl FnMut(usize, f32),
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx512f() {
        // SAFETY: the CPU supports AVX-512F (checked just above), which includes the 16-lane f16 conversion.
        return unsafe { avx512::scan_f16(q, rows, dim, kernel == Kernel::L2Squared, keep, visit) };
    }
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() && std::is_x86_feature_detected!("f16c") {
        // SAFETY: the CPU supports AVX2, FMA and F16C (checked just above); loads stay inside the slices.
        return unsafe { avx2::scan_f16(q, rows, dim, kernel == Kernel::L2Squared, keep, visit) };
    }
    let mut wide = vec![0f32; dim];
    for (i, row) in rows.chunks_exact(dim).enumerate() {
        if keep(i) {
            wide.iter_mut().zip(row).for_each(|(w, h)| *w = h.to_f32());
            visit(i, if kernel == Kernel::L2Squared { l2sq_portable(q, &wide) } else { dot_portable(q, &wide) });
        }
    }
}

/// Plain dot product, for callers outside the scan.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    dot_portable(a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn collect(f: impl Fn(&mut dyn FnMut(usize, f32))) -> Vec<f32> {
        let mut out = Vec::new();
        f(&mut |_, v| out.push(v));
        out
    }

    /// Both vector paths, whichever the dispatch picks on this CPU, against the portable loop.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx2_and_avx512_paths_agree_with_the_portable_loop() {
        for dim in [1usize, 15, 16, 17, 31, 32, 33, 48, 100, 512] {
            let rows: Vec<f32> = (0..9 * dim).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect();
            let q: Vec<f32> = (0..dim).map(|i| ((i * 11 % 13) as f32 - 6.0) / 3.0).collect();
            let halves: Vec<f16> = rows.iter().map(|v| f16::from_f32(*v)).collect();
            for l2 in [false, true] {
                let want: Vec<f32> = rows
                    .chunks_exact(dim)
                    .map(|r| if l2 { l2sq_portable(&q, r) } else { dot_portable(&q, r) })
                    .collect();
                let mut paths: Vec<(&str, Vec<f32>)> = Vec::new();
                if has_avx2_fma() && std::is_x86_feature_detected!("f16c") {
                    // SAFETY: AVX2, FMA and F16C checked just above.
                    let f = collect(|mut v| unsafe { avx2::scan_f32(&q, &rows, dim, l2, &|_| true, &mut v) });
                    paths.push(("avx2", f));
                    // SAFETY: as above.
                    let h = collect(|mut v| unsafe { avx2::scan_f16(&q, &halves, dim, l2, &|_| true, &mut v) });
                    assert_eq!(h.len(), want.len());
                }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F checked just above.
                    let f = collect(|mut v| unsafe { avx512::scan_f32(&q, &rows, dim, l2, &|_| true, &mut v) });
                    paths.push(("avx512", f));
                    // SAFETY: as above.
                    let h = collect(|mut v| unsafe { avx512::scan_f16(&q, &halves, dim, l2, &|_| true, &mut v) });
                    assert_eq!(h.len(), want.len());
                    // Every third row filtered out: the one-row path.
                    let mut seen = Vec::new();
                    // SAFETY: as above.
                    unsafe { avx512::scan_f32(&q, &rows, dim, l2, &|r| r % 3 != 0, &mut |r, v| seen.push((r, v))) };
                    assert!(seen
                        .iter()
                        .all(|(r, v)| r % 3 != 0 && (v - want[*r]).abs() <= 1e-3 * (1.0 + want[*r].abs())));
                }
                for (name, got) in paths {
                    for (g, w) in got.iter().zip(&want) {
                        assert!((g - w).abs() <= 1e-3 * (1.0 + w.abs()), "{name} dim {dim} l2 {l2}: {g} vs {w}");
                    }
                }
            }
        }
    }

    #[test]
    fn vector_and_portable_kernels_agree_at_every_length() {
        for dim in [1usize, 7, 8, 9, 31, 32, 33, 64, 100, 512] {
            let rows: Vec<f32> = (0..3 * dim).map(|i| ((i * 37 % 101) as f32 - 50.0) / 25.0).collect();
            let q: Vec<f32> = (0..dim).map(|i| ((i * 11 % 13) as f32 - 6.0) / 3.0).collect();
            let halves: Vec<f16> = rows.iter().map(|v| f16::from_f32(*v)).collect();
            let widened: Vec<f32> = halves.iter().map(|h| h.to_f32()).collect();
            for kernel in [Kernel::Dot, Kernel::L2Squared] {
                let fast = collect(|mut v| scan_f32(&q, &rows, dim, kernel, &|_| true, &mut v));
                let fast16 = collect(|mut v| scan_f16(&q, &halves, dim, kernel, &|_| true, &mut v));
                for (r, row) in rows.chunks_exact(dim).enumerate() {
                    let want = if kernel == Kernel::Dot { dot_portable(&q, row) } else { l2sq_portable(&q, row) };
                    assert!(
                        (fast[r] - want).abs() <= 1e-3 * (1.0 + want.abs()),
                        "dim {dim} {kernel:?}: {} vs {want}",
                        fast[r]
                    );
                    let w16 = &widened[r * dim..(r + 1) * dim];
                    let want16 = if kernel == Kernel::Dot { dot_portable(&q, w16) } else { l2sq_portable(&q, w16) };
                    assert!((fast16[r] - want16).abs() <= 1e-3 * (1.0 + want16.abs()), "f16 dim {dim} {kernel:?}");
                }
            }
        }
    }
}
