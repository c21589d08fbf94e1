//! Vector-unit helpers shared by the CPU kernels.

use std::cell::Cell;

/// The vector unit a kernel's hot loops are compiled for ([`run_at`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// Baseline x86-64 (SSE2) or the target's default: what the crate is compiled for.
    Baseline,
    Avx2,
    Avx512,
}

impl Level {
    /// The widest unit this CPU has (std caches the detection).
    pub fn detected() -> Level {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Level::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Level::Avx2;
            }
        }
        Level::Baseline
    }

    /// Every level this CPU can run, narrowest first.
    pub fn available() -> Vec<Level> {
        [Level::Baseline, Level::Avx2, Level::Avx512]
            .into_iter()
            .filter(|&l| l <= Level::detected())
            .collect()
    }
}

thread_local! {
    static CAP: Cell<Option<Level>> = const { Cell::new(None) };
}

/// The level the kernels called on this thread use: the detected one, or narrower inside
/// [`with_level`]. A kernel reads it once, on the calling thread, and hands it to its tasks (which
/// run on rayon's threads).
pub fn level() -> Level {
    let d = Level::detected();
    CAP.with(Cell::get).map_or(d, |c| c.min(d))
}

/// Run `f` with [`level`] capped at `cap` on this thread (restored afterwards, also on panic):
/// the tests hold the portable paths to the wide ones this way.
pub fn with_level<R>(cap: Level, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Level>);
    impl Drop for Restore {
        fn drop(&mut self) {
            CAP.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(CAP.with(|c| c.replace(Some(cap))));
    f()
}

/// Run `f` compiled for `level` (at most [`Level::detected`]: a wider one runs the widest
/// detected). The crate targets baseline x86-64 (SSE2), so loops over D vectorise 4 wide unless
/// they run inside such a function; `f` and what it calls must inline into it (`#[inline(always)]`
/// on the closure and its helpers) to be compiled for the wider unit. The arithmetic is the same
/// in every build (Rust never contracts a·b + c into an FMA), so the results are bit for bit the
/// same.
#[inline(always)]
pub fn run_at<R>(level: Level, f: impl FnOnce() -> R) -> R {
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
        match level.min(Level::detected()) {
            // SAFETY: `detected` found AVX-512F.
            Level::Avx512 => return unsafe { avx512(f) },
            // SAFETY: `detected` found AVX2.
            Level::Avx2 => return unsafe { avx2(f) },
            Level::Baseline => {}
        }
    }
    let _ = level;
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
