//! Every use of SIMD intrinsics and `unsafe` outside the file mapping: functions compiled twice
//! (baseline and AVX2, picked at run time), and prefetch hints. The rest of the crate denies
//! `unsafe_code`.

#![allow(unsafe_code)]

use crate::film::{round_counts, ROUNDING_BIAS};

/// Defines `fn $name(args) body` compiled twice: for the baseline target, and with AVX2, which
/// is picked at run time where the CPU has it. The same IEEE operations in wider registers (no
/// fused multiply-adds: the compiler never contracts), so the same bits either way.
macro_rules! with_avx2 {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($a:ident: $t:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        #[allow(unsafe_code)]
        $vis fn $name($($a: $t),*) {
            #[inline(always)]
            fn body($($a: $t),*) $body
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") {
                #[target_feature(enable = "avx2")]
                unsafe fn wide($($a: $t),*) {
                    body($($a),*)
                }
                // SAFETY: the CPU has AVX2 (detected just above).
                return unsafe { wide($($a),*) };
            }
            body($($a),*)
        }
    };
}

/// A footprint's weights within the image, as [`accumulate`] adds them: `rows` rows of `len`
/// weights, `cols` apart in `weights`, onto film rows `stride` counts apart from count `first`.
pub(crate) struct FootprintRows<'w> {
    pub(crate) weights: &'w [f64],
    pub(crate) cols: usize,
    pub(crate) len: usize,
    pub(crate) rows: usize,
    pub(crate) first: usize,
    pub(crate) stride: usize,
}

/// A hint to fetch the cache line at `p` (any address: a prefetch never faults).
#[inline(always)]
pub(crate) fn prefetch(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: PREFETCHT0 reads nothing architecturally and never faults, whatever the address;
    // SSE is part of the x86-64 baseline.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p as *const i8);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// The fixed-point deposit of `render::splat` (its `accumulate_scalar`) four pixels at a time: the weights `[w0, w1, w2, w3]` spread over the
/// twelve interleaved counts as `[w0 w0 w0 w1] [w1 w1 w2 w2] [w2 w3 w3 w3]`, times the energies
/// in the matching order.
///
/// Returns false, having done nothing, where the processor lacks AVX2. Panics unless `rows` lie
/// within `counts` and their own weights.
pub(crate) fn accumulate_avx2(counts: &mut [u64], rows: &FootprintRows, e: [f64; 3]) -> bool {
    assert!(rows.rows > 0 && rows.weights.len() >= (rows.rows - 1) * rows.cols + rows.len);
    assert!(counts.len() >= rows.first + (rows.rows - 1) * rows.stride + 3 * rows.len);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the processor has AVX2; the bounds were asserted above.
        unsafe { accumulate_avx2_unchecked(counts, rows, e) };
        return true;
    }
    let _ = (counts, rows, e);
    false
}

/// # Safety
/// The processor must have AVX2, and `rows` must lie within `counts` and its own weights (as
/// [`accumulate_avx2`] asserts).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn accumulate_avx2_unchecked(counts: &mut [u64], rows: &FootprintRows, e: [f64; 3]) {
    use std::arch::x86_64::*;
    let ea = _mm256_setr_pd(e[0], e[1], e[2], e[0]);
    let eb = _mm256_setr_pd(e[1], e[2], e[0], e[1]);
    let ec = _mm256_setr_pd(e[2], e[0], e[1], e[2]);
    let bias = _mm256_set1_pd(ROUNDING_BIAS);
    let bias_bits = _mm256_set1_epi64x(ROUNDING_BIAS.to_bits() as i64);
    for r in 0..rows.rows {
        let w = rows.weights.as_ptr().add(r * rows.cols);
        let c = counts.as_mut_ptr().add(rows.first + r * rows.stride);
        let quads = rows.len / 4;
        for q in 0..quads {
            let wv = _mm256_loadu_pd(w.add(4 * q));
            let pc = c.add(12 * q) as *mut __m256i;
            let parts = [
                _mm256_mul_pd(_mm256_permute4x64_pd::<0b01_00_00_00>(wv), ea),
                _mm256_mul_pd(_mm256_permute4x64_pd::<0b10_10_01_01>(wv), eb),
                _mm256_mul_pd(_mm256_permute4x64_pd::<0b11_11_11_10>(wv), ec),
            ];
            for (k, v) in parts.into_iter().enumerate() {
                let rounded = _mm256_sub_epi64(_mm256_castpd_si256(_mm256_add_pd(v, bias)), bias_bits);
                let at = pc.add(k);
                _mm256_storeu_si256(at, _mm256_add_epi64(_mm256_loadu_si256(at), rounded));
            }
        }
        for i in 4 * quads..rows.len {
            let wt = *w.add(i);
            for (k, &ek) in e.iter().enumerate() {
                let at = c.add(3 * i + k);
                *at = (*at).wrapping_add(round_counts(wt * ek));
            }
        }
    }
}

