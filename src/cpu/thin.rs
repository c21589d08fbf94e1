//! The matmul's thin shapes: one of m, n, k at most [`THIN`]. They are the one- and two-column
//! layers (the controller's logit, the policy's force, the critic's Q): their forwards (n ≤ 4),
//! their input gradients (k ≤ 4) and their weight gradients (m ≤ 4), and the action's two-column
//! block of the critic's encoder input (k = U, a block of a concatenated input, so B is a
//! transposed slice of the weight).
//!
//! The general kernels pad such a product to whole tiles: AMX multiplies 32 columns to keep one
//! and packs all of A for it, and the f32 GEMM's micro-kernel is as wide. Here each is one pass
//! over the long operand, vectorised over its contiguous direction (under
//! [`super::simd::run_at`]; the few-column dot products in explicit AVX2 and AVX-512 loops, which
//! the compiler left in partial vectors), and the thin operand is read from a small copy.
//!
//! Same contract as [`super::gemm::matmul_init`] on one strided A. In bf16 (`bf16 = true`) every
//! input is first rounded as the AMX path rounds it ([`super::amx::bf16_bits`]); the products of
//! two bf16 values are exact in f32 and are summed in f32, like the tile unit's (in another order,
//! as the tile unit's differs from the reference's). Each sum's order is fixed by the shape alone:
//! the threads split rows (n ≤ 4, k ≤ 4) or fixed chunks of k summed in order (m ≤ 4), so the
//! result does not depend on the thread count or the vector unit.

use rayon::prelude::*;

use super::amx::{bf16_bits, bf16_value};
use super::gemm::{Init, Strides};

/// The largest thin dimension handled here.
pub const THIN: usize = 4;

/// Lanes of the partial sums over k (one AVX-512 register of f32).
const LANES: usize = 16;

/// k per task of the m ≤ 4 case: the partial sums of each chunk are added in chunk order.
const K_CHUNK: usize = 1024;

/// `x` as the product's inputs see it: itself in f32, rounded to bf16 in bf16.
#[inline(always)]
fn input<const BF16: bool>(x: f32) -> f32 {
    if BF16 {
        bf16_value(bf16_bits(x))
    } else {
        x
    }
}

/// C = init + A·B where the shape is thin and the strides suit it (see the module doc); `false`
/// (C untouched) where not, for the general kernels. Extents are checked by the caller; m, n,
/// k ≥ 1.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    init: Init,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    bf16: bool,
) -> bool {
    let shape = if n <= THIN && sa.cs == 1 {
        Shape::FewColumns
    } else if k <= THIN {
        Shape::ShortK
    } else if m <= THIN && sb.cs == 1 {
        Shape::FewRows
    } else {
        return false;
    };
    if let Init::Bias(bias) = init {
        assert_eq!(
            bias.len(),
            n,
            "matmul: bias has {} entries, expected {n}",
            bias.len()
        );
    }
    let p = Problem {
        a,
        sa,
        b,
        sb,
        init,
        m,
        n,
        k,
        par: 2 * m * n * k >= 1 << 20,
    };
    let c = &mut c[..m * n];
    match (shape, bf16) {
        (Shape::FewColumns, false) => few_columns::<false>(p, c),
        (Shape::FewColumns, true) => few_columns::<true>(p, c),
        (Shape::ShortK, false) => short_k::<false>(p, c),
        (Shape::ShortK, true) => short_k::<true>(p, c),
        (Shape::FewRows, false) => few_rows::<false>(p, c),
        (Shape::FewRows, true) => few_rows::<true>(p, c),
    }
    true
}

#[derive(Clone, Copy)]
enum Shape {
    /// n ≤ THIN, A's rows contiguous: per row of C, n dot products over k.
    FewColumns,
    /// k ≤ THIN (B in any layout: its k rows are copied): per row of C, k scaled rows of B.
    ShortK,
    /// m ≤ THIN, B's rows contiguous: C's m rows summed over B's k rows.
    FewRows,
}

#[derive(Clone, Copy)]
struct Problem<'a> {
    a: &'a [f32],
    sa: Strides,
    b: &'a [f32],
    sb: Strides,
    init: Init<'a>,
    m: usize,
    n: usize,
    k: usize,
    par: bool,
}

/// C[i, j] from its old value and the sum s of the products.
#[inline(always)]
fn start(init: Init, old: f32, j: usize, s: f32) -> f32 {
    match init {
        Init::Zero => s,
        Init::Accumulate => old + s,
        Init::Bias(b) => b[j] + s,
    }
}

/// Whether this thread's kernels take the AVX-512 loops (the CPU has AVX-512F and
/// [`super::simd::with_level`] does not cap it). Both paths do the same operations in the same
/// order, lane by lane, so they agree bit for bit. The portable loops run under
/// [`super::simd::run_at`] at this thread's level, so with AVX2 they are compiled 8 lanes wide.
fn wide() -> bool {
    cfg!(target_arch = "x86_64") && super::simd::level() == super::simd::Level::Avx512
}

/// `f(first row, C's rows)` over blocks of [`super::ROW_CHUNK`] rows of C (n columns), in
/// parallel where `par`.
fn row_blocks(par: bool, c: &mut [f32], n: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    let rows = super::ROW_CHUNK;
    super::each_chunk(par, c, rows * n, |(t, blk)| f(t * rows, blk));
}

/// n ≤ THIN: C[i, j] = init + Σ_k A[i, k]·B[k, j], each sum in [`LANES`] lanes (lane k mod 16,
/// k ascending), then the lanes in order.
fn few_columns<const BF16: bool>(p: Problem, c: &mut [f32]) {
    match p.n {
        1 => few_columns_n::<BF16, 1>(p, c),
        2 => few_columns_n::<BF16, 2>(p, c),
        3 => few_columns_n::<BF16, 3>(p, c),
        4 => few_columns_n::<BF16, 4>(p, c),
        n => unreachable!("few_columns: n = {n} > THIN"),
    }
}

fn few_columns_n<const BF16: bool, const N: usize>(p: Problem, c: &mut [f32]) {
    let k = p.k;
    // B's columns, rounded, each contiguous over k and zero-padded to whole lanes: bt[j·kp + kk].
    let kp = k.div_ceil(LANES) * LANES;
    let mut bt = vec![0f32; N * kp];
    for j in 0..N {
        for kk in 0..k {
            bt[j * kp + kk] = input::<BF16>(p.b[kk * p.sb.rs + j * p.sb.cs]);
        }
    }
    let (wide, level) = (wide(), super::simd::level());
    let on_avx2 = cfg!(target_arch = "x86_64") && level == super::simd::Level::Avx2;
    row_blocks(p.par, c, N, |i0, blk| {
        super::simd::run_at(
            level,
            #[inline(always)]
            || {
                for (r, cr) in blk.chunks_exact_mut(N).enumerate() {
                    let row = &p.a[(i0 + r) * p.sa.rs..][..k];
                    let mut acc = [[0f32; LANES]; N];
                    if wide {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: `wide` holds only where the CPU has AVX-512F; bt is [N][kp].
                        unsafe {
                            avx512::dots::<BF16, N>(row, &bt, kp, &mut acc)
                        };
                    } else if on_avx2 && !BF16 {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: `on_avx2` holds only where the CPU has AVX2; bt is [N][kp].
                        unsafe {
                            avx2::dots::<N>(row, &bt, kp, &mut acc)
                        };
                    } else {
                        dots::<BF16, N>(row, &bt, kp, &mut acc);
                    }
                    for (j, out) in cr.iter_mut().enumerate() {
                        let s = acc[j].iter().fold(0f32, |s, &v| s + v);
                        *out = start(p.init, *out, j, s);
                    }
                }
            },
        )
    });
}

/// acc[j][l] = Σ over the k ≡ l (mod 16), ascending, of A's row at k times bt[j][k] (the row
/// zero-padded to kp: the padding adds +0 products, as the masked vector loads do).
#[inline(always)]
fn dots<const BF16: bool, const N: usize>(
    row: &[f32],
    bt: &[f32],
    kp: usize,
    acc: &mut [[f32; LANES]; N],
) {
    for c0 in (0..kp).step_by(LANES) {
        let mut x = [0f32; LANES];
        for (x, &v) in x.iter_mut().zip(&row[c0.min(row.len())..]) {
            *x = input::<BF16>(v);
        }
        for (j, aj) in acc.iter_mut().enumerate() {
            let b: &[f32; LANES] = bt[j * kp + c0..][..LANES].try_into().unwrap();
            for ((a, &x), &b) in aj.iter_mut().zip(&x).zip(b) {
                *a += x * b;
            }
        }
    }
}

/// k ≤ THIN: C[i, ·] = init + Σ_k A[i, k]·B[k, ·], k ascending.
fn short_k<const BF16: bool>(p: Problem, c: &mut [f32]) {
    let (n, k) = (p.n, p.k);
    // B's rows, rounded and contiguous whatever B's layout: br[kk·n + j].
    let mut br = vec![0f32; k * n];
    for kk in 0..k {
        for j in 0..n {
            br[kk * n + j] = input::<BF16>(p.b[kk * p.sb.rs + j * p.sb.cs]);
        }
    }
    let (wide, level) = (wide(), super::simd::level());
    row_blocks(p.par, c, n, |i0, blk| {
        super::simd::run_at(
            level,
            #[inline(always)]
            || {
                for (r, cr) in blk.chunks_exact_mut(n).enumerate() {
                    let i = i0 + r;
                    let mut x = [0f32; THIN];
                    for (kk, v) in x[..k].iter_mut().enumerate() {
                        *v = input::<BF16>(p.a[i * p.sa.rs + kk * p.sa.cs]);
                    }
                    if wide {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: `wide` holds only where the CPU has AVX-512F; br is [k][n], cr [n].
                        unsafe {
                            avx512::scaled_rows(&x[..k], &br, p.init, cr)
                        };
                    } else {
                        scaled_rows(&x[..k], &br, p.init, cr);
                    }
                }
            },
        )
    });
}

/// cr[j] = init + Σ_k x[k]·br[k][j] (k ascending; br is [k][n], n = cr's length), [`LANES`]
/// columns at a time in fixed-size arrays (whole vectors), the last partial chunk one by one.
#[inline(always)]
fn scaled_rows(x: &[f32], br: &[f32], init: Init, cr: &mut [f32]) {
    let n = cr.len();
    let whole = n / LANES * LANES;
    for j0 in (0..whole).step_by(LANES) {
        let mut s = [0f32; LANES];
        for (kk, &xk) in x.iter().enumerate() {
            let b: &[f32; LANES] = br[kk * n + j0..][..LANES].try_into().unwrap();
            for l in 0..LANES {
                s[l] += xk * b[l];
            }
        }
        let out: &mut [f32; LANES] = (&mut cr[j0..j0 + LANES]).try_into().unwrap();
        for l in 0..LANES {
            out[l] = start(init, out[l], j0 + l, s[l]);
        }
    }
    for j in whole..n {
        let mut s = 0f32;
        for (kk, &xk) in x.iter().enumerate() {
            s += xk * br[kk * n + j];
        }
        cr[j] = start(init, cr[j], j, s);
    }
}

/// m ≤ THIN: C[i, ·] = init + Σ_k A[i, k]·B[k, ·], k in chunks of [`K_CHUNK`] (each summed k
/// ascending, in parallel where large), the chunks' sums added in order.
fn few_rows<const BF16: bool>(p: Problem, c: &mut [f32]) {
    let (m, n, k) = (p.m, p.n, p.k);
    let (wide, level) = (wide(), super::simd::level());
    let chunk = |ch: usize| -> Vec<f32> {
        super::simd::run_at(
            level,
            #[inline(always)]
            || {
                let mut s = vec![0f32; m * n];
                for kk in ch * K_CHUNK..((ch + 1) * K_CHUNK).min(k) {
                    let mut x = [0f32; THIN];
                    for (i, v) in x[..m].iter_mut().enumerate() {
                        *v = input::<BF16>(p.a[i * p.sa.rs + kk * p.sa.cs]);
                    }
                    let brow = &p.b[kk * p.sb.rs..][..n];
                    if wide {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: `wide` holds only where the CPU has AVX-512F; s is [m][n], brow [n].
                        unsafe {
                            avx512::add_scaled_row::<BF16>(&x[..m], brow, &mut s)
                        };
                    } else {
                        add_scaled_row::<BF16>(&x[..m], brow, &mut s);
                    }
                }
                s
            },
        )
    };
    let chunks = k.div_ceil(K_CHUNK);
    let parts: Vec<Vec<f32>> = if p.par {
        (0..chunks).into_par_iter().map(chunk).collect()
    } else {
        (0..chunks).map(chunk).collect()
    };
    for (e, out) in c.iter_mut().enumerate() {
        let s = parts[1..].iter().fold(parts[0][e], |s, part| s + part[e]);
        *out = start(p.init, *out, e % n, s);
    }
}

/// s[i][j] += x[i]·B's row at j (rounded), for i < x's length (s is [m][n], n = brow's length),
/// [`LANES`] columns at a time in fixed-size arrays (whole vectors), the last partial chunk one
/// by one.
#[inline(always)]
fn add_scaled_row<const BF16: bool>(x: &[f32], brow: &[f32], s: &mut [f32]) {
    let n = brow.len();
    let whole = n / LANES * LANES;
    for j0 in (0..whole).step_by(LANES) {
        let b: &[f32; LANES] = brow[j0..j0 + LANES].try_into().unwrap();
        let mut bv = [0f32; LANES];
        for l in 0..LANES {
            bv[l] = input::<BF16>(b[l]);
        }
        for (i, &xi) in x.iter().enumerate() {
            let si: &mut [f32; LANES] =
                (&mut s[i * n + j0..i * n + j0 + LANES]).try_into().unwrap();
            for l in 0..LANES {
                si[l] += xi * bv[l];
            }
        }
    }
    for j in whole..n {
        let bv = input::<BF16>(brow[j]);
        for (i, &xi) in x.iter().enumerate() {
            s[i * n + j] += xi * bv;
        }
    }
}

/// [`super::dots`] in f32 on AVX2: the 16 lanes as two registers. The portable loop compiles
/// to partial vectors there (five times slower at n = 2, k = 128, 10 240 rows: 1 503 against
/// 282 µs on 2 threads).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::LANES;
    use std::arch::x86_64::*;

    /// [`super::dots`] with `BF16 = false`.
    ///
    /// # Safety
    /// The CPU has AVX2; bt has N·kp elements, kp ≥ row's length, a multiple of 16.
    #[target_feature(enable = "avx2")]
    pub unsafe fn dots<const N: usize>(
        row: &[f32],
        bt: &[f32],
        kp: usize,
        acc: &mut [[f32; LANES]; N],
    ) {
        assert!(bt.len() >= N * kp && kp >= row.len() && kp.is_multiple_of(LANES));
        let k = row.len();
        let mut lo = [_mm256_setzero_ps(); N];
        let mut hi = [_mm256_setzero_ps(); N];
        let mut step = |c0: usize, x: *const f32| {
            let (x0, x1) = (_mm256_loadu_ps(x), _mm256_loadu_ps(x.add(8)));
            for j in 0..N {
                let b = bt.as_ptr().add(j * kp + c0);
                lo[j] = _mm256_add_ps(lo[j], _mm256_mul_ps(x0, _mm256_loadu_ps(b)));
                hi[j] = _mm256_add_ps(hi[j], _mm256_mul_ps(x1, _mm256_loadu_ps(b.add(8))));
            }
        };
        let whole = k / LANES * LANES;
        for c0 in (0..whole).step_by(LANES) {
            step(c0, row.as_ptr().add(c0));
        }
        if whole < kp {
            // The last partial chunk, zero padded as the portable loop pads it.
            let mut x = [0f32; LANES];
            x[..k - whole].copy_from_slice(&row[whole..]);
            step(whole, x.as_ptr());
        }
        for (a, (l, h)) in acc.iter_mut().zip(lo.into_iter().zip(hi)) {
            _mm256_storeu_ps(a.as_mut_ptr(), l);
            _mm256_storeu_ps(a.as_mut_ptr().add(8), h);
        }
    }
}

/// The AVX-512F loops: the portable functions above, 16 lanes at a time, with the partial last
/// vector masked (its lanes past the end loaded as 0 and never stored).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Init, LANES};
    use std::arch::x86_64::*;

    /// The lanes below `w` (≤ 16).
    #[inline(always)]
    fn mask(w: usize) -> __mmask16 {
        if w >= LANES {
            0xffff
        } else {
            (1u16 << w) - 1
        }
    }

    /// [`super::input`] on 16 lanes: [`crate::cpu::amx::bf16_bits`]'s integer steps (round to
    /// nearest even, NaN kept quiet, subnormals to a signed zero), back to f32.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn input<const BF16: bool>(v: __m512) -> __m512 {
        if !BF16 {
            return v;
        }
        let b = _mm512_castps_si512(v);
        let hi = _mm512_set1_epi32(0xffff_0000u32 as i32);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(b), _mm512_set1_epi32(1));
        let bias = _mm512_add_epi32(_mm512_set1_epi32(0x7fff), lsb);
        let rounded = _mm512_and_si512(_mm512_add_epi32(b, bias), hi);
        let abs = _mm512_and_si512(b, _mm512_set1_epi32(0x7fff_ffff));
        let is_nan = _mm512_cmpgt_epi32_mask(abs, _mm512_set1_epi32(0x7f80_0000));
        let nan = _mm512_and_si512(_mm512_or_si512(b, _mm512_set1_epi32(0x0040_0000)), hi);
        let is_zero = _mm512_testn_epi32_mask(b, _mm512_set1_epi32(0x7f80_0000));
        let zero = _mm512_and_si512(b, _mm512_set1_epi32(0x8000_0000u32 as i32));
        let r = _mm512_mask_mov_epi32(rounded, is_nan, nan);
        _mm512_castsi512_ps(_mm512_mask_mov_epi32(r, is_zero, zero))
    }

    /// [`super::dots`].
    ///
    /// # Safety
    /// The CPU has AVX-512F; bt has N·kp elements, kp ≥ row's length, a multiple of 16.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn dots<const BF16: bool, const N: usize>(
        row: &[f32],
        bt: &[f32],
        kp: usize,
        acc: &mut [[f32; LANES]; N],
    ) {
        assert!(bt.len() >= N * kp && kp >= row.len());
        let k = row.len();
        let mut s = [_mm512_setzero_ps(); N];
        for c0 in (0..kp).step_by(LANES) {
            let x = _mm512_maskz_loadu_ps(mask(k - c0), row.as_ptr().add(c0));
            let x = input::<BF16>(x);
            for (j, sj) in s.iter_mut().enumerate() {
                let b = _mm512_loadu_ps(bt.as_ptr().add(j * kp + c0));
                *sj = _mm512_add_ps(*sj, _mm512_mul_ps(x, b));
            }
        }
        for (a, sj) in acc.iter_mut().zip(s) {
            _mm512_storeu_ps(a.as_mut_ptr(), sj);
        }
    }

    /// [`super::scaled_rows`].
    ///
    /// # Safety
    /// The CPU has AVX-512F; br has x's length × cr's length elements.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn scaled_rows(x: &[f32], br: &[f32], init: Init, cr: &mut [f32]) {
        let n = cr.len();
        assert!(br.len() >= x.len() * n);
        if let Init::Bias(b) = init {
            assert!(b.len() >= n);
        }
        for j0 in (0..n).step_by(LANES) {
            let m = mask(n - j0);
            let mut s = _mm512_setzero_ps();
            for (kk, &xk) in x.iter().enumerate() {
                let b = _mm512_maskz_loadu_ps(m, br.as_ptr().add(kk * n + j0));
                s = _mm512_add_ps(s, _mm512_mul_ps(_mm512_set1_ps(xk), b));
            }
            let dst = cr.as_mut_ptr().add(j0);
            let out = match init {
                Init::Zero => s,
                Init::Accumulate => _mm512_add_ps(_mm512_maskz_loadu_ps(m, dst), s),
                Init::Bias(b) => _mm512_add_ps(_mm512_maskz_loadu_ps(m, b.as_ptr().add(j0)), s),
            };
            _mm512_mask_storeu_ps(dst, m, out);
        }
    }

    /// [`super::add_scaled_row`].
    ///
    /// # Safety
    /// The CPU has AVX-512F; s has x's length × brow's length elements.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn add_scaled_row<const BF16: bool>(x: &[f32], brow: &[f32], s: &mut [f32]) {
        let n = brow.len();
        assert!(s.len() >= x.len() * n);
        for j0 in (0..n).step_by(LANES) {
            let m = mask(n - j0);
            let b = input::<BF16>(_mm512_maskz_loadu_ps(m, brow.as_ptr().add(j0)));
            for (i, &xi) in x.iter().enumerate() {
                let dst = s.as_mut_ptr().add(i * n + j0);
                let v = _mm512_maskz_loadu_ps(m, dst);
                let v = _mm512_add_ps(v, _mm512_mul_ps(_mm512_set1_ps(xi), b));
                _mm512_mask_storeu_ps(dst, m, v);
            }
        }
    }
}
