//! Vector-unit helpers shared by the CPU kernels.

/// Run `f` compiled for the widest vector unit this CPU has: AVX-512F or AVX2 where detected
/// (checked once per process by std's cache), else the baseline build. The crate targets
/// baseline x86-64 (SSE2), so loops over D vectorise 4 wide unless they run inside such a
/// function; `f` and what it calls must inline into it (`#[inline(always)]` on the closure and
/// its helpers) to be compiled for the wider unit. The arithmetic is the same in every build
/// (Rust never contracts a·b + c into an FMA), so the results are bit for bit the same.
#[inline(always)]
pub fn with_simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        /// # Safety
        /// The CPU has AVX-512F.
        #[target_feature(enable = "avx512f")]
        unsafe fn avx512<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        /// # Safety
        /// The CPU has AVX2.
        #[target_feature(enable = "avx2")]
        unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: AVX-512F was just detected.
            return unsafe { avx512(f) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 was just detected.
            return unsafe { avx2(f) };
        }
    }
    f()
}

/// Transpose a 16 × 16 matrix of u32 held as 16 rows: unpack 32- and 64-bit pairs within
/// 128-bit lanes, then exchange the lanes (two rounds of `vshufi32x4`).
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx512f")]
pub unsafe fn transpose16(r: &mut [std::arch::x86_64::__m512i; 16]) {
    use std::arch::x86_64::*;
    let mut t = [_mm512_setzero_si512(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
    }
    // r[4g + c] lane L: column 4L + c, rows 4g .. 4g + 3.
    for g in 0..4 {
        r[4 * g] = _mm512_unpacklo_epi64(t[4 * g], t[4 * g + 2]);
        r[4 * g + 1] = _mm512_unpackhi_epi64(t[4 * g], t[4 * g + 2]);
        r[4 * g + 2] = _mm512_unpacklo_epi64(t[4 * g + 1], t[4 * g + 3]);
        r[4 * g + 3] = _mm512_unpackhi_epi64(t[4 * g + 1], t[4 * g + 3]);
    }
    // Then a 4 × 4 transpose of the 128-bit lanes among r[c], r[4 + c], r[8 + c], r[12 + c].
    for b in [0, 8] {
        for j in 0..4 {
            t[b + j] = _mm512_shuffle_i32x4::<0x88>(r[b + j], r[b + 4 + j]);
            t[b + 4 + j] = _mm512_shuffle_i32x4::<0xdd>(r[b + j], r[b + 4 + j]);
        }
    }
    for j in 0..8 {
        r[j] = _mm512_shuffle_i32x4::<0x88>(t[j], t[8 + j]);
        r[8 + j] = _mm512_shuffle_i32x4::<0xdd>(t[j], t[8 + j]);
    }
}
