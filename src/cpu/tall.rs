//! The f32 matmul's tall shapes on an AVX2 + FMA CPU without AVX-512: C [m, n] = A [m, k] · B
//! [k, n] with A's rows contiguous and k short (the layers' forwards and input gradients at
//! thousands of agent rows: [10 240, 128] · [128, 128], · [128, 384], [10 240, 384] · [384, 128]).
//!
//! The gemm crate packs A into panels for each product and splits the work between the threads
//! by its own blocking. At k ≤ 512 a row of A is at most 2 KiB, so here A is read where it lies:
//! B is packed once per product into panels of 16 columns ([n/16][k][16], zero padded), and a
//! 6 × 16 tile of C is twelve AVX2 registers, each row's A value broadcast from memory, one FMA
//! per register per step of k. The rows are split between the threads in fixed chunks. Each tile
//! asks for its lines of C (a software prefetch) before its k loop: C is read (where the product
//! accumulates) or written only at the tile's end, and at thousands of rows it is no longer in
//! cache by then, which cost the accumulating products ≈ 10 % before. And while a group of six
//! rows runs against the panels, each of its tiles asks for a share of the next group's rows of
//! A ([`AheadA`]), which the group's first tile would otherwise read from L3 or memory (≈ 10 %
//! of [10 240, 128] · [128, 128] with A out of cache, session 28).
//!
//! Each element of C is one FMA chain over k ascending from 0 (then added to C where the product
//! accumulates). That is the gemm crate's own order on these shapes (its k block is 512), so the
//! results are its bits (`kernels-tests/linear.rs` holds the two to each other on random shapes),
//! and they depend on neither the thread count nor the row blocking.
//!
//! Where it runs ([`applies`]): the CPU has AVX2 and FMA and no AVX-512 (there the crate's
//! 16-lane kernels are the faster), [`super::simd::level`] is not capped below AVX2, A's columns
//! are contiguous (`sa.cs == 1`), m ≥ 32, n ≥ 16 and 5 ≤ k ≤ [`MAX_K`] (on smaller products the
//! crate sums in another order). Measured on the AMD EPYC (Zen 3, 2 cores) of sessions 13–16,
//! 2 threads, 10 240 rows, against the crate in the same process (a standalone microbenchmark,
//! best of ten rounds of ten, on a busy host): 128→128 84–90 → 96–108 GFLOP/s, 128→384 72–80 →
//! 101–114, 384→128 92–114 → 102–123. One thread: about the crate's rate (55–65 GFLOP/s, where
//! an FMA-only loop reaches 90); the gain on two is in the split of the rows.

use super::gemm::{Init, Start, Strides};
#[cfg(target_arch = "x86_64")]
use super::simd::Level;

/// The longest k taken here: the gemm crate's k block, so its products are one chain too.
pub const MAX_K: usize = 512;
/// Rows of C per register tile.
const MR: usize = 6;
/// Columns of C per register tile (two AVX2 registers) and per packed panel of B.
const NR: usize = 16;
/// Rows of C per rayon task (a multiple of [`MR`]).
const TASK_ROWS: usize = 8 * MR;

thread_local! {
    static PANELS: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Whether [`matmul`] takes this product on this thread (see the module doc).
pub fn applies(sa: Strides, m: usize, n: usize, k: usize) -> bool {
    sa.cs == 1 && m >= 32 && takes_b(k, n)
}

/// Whether a B [k, n] suits [`Panels`] on this thread (the rest of [`applies`] is A's).
pub fn takes_b(k: usize, n: usize) -> bool {
    n >= 16 && (5..=MAX_K).contains(&k) && cpu_fits()
}

/// AVX2 and FMA, no AVX-512, and the thread's level not capped below AVX2.
fn cpu_fits() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        super::simd::level() == Level::Avx2
            && Level::detected() == Level::Avx2
            && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// C (=, or += with `accumulate`) A·B, C row-major [m, n], rows split between rayon's threads
/// where `par`. Only where [`applies`] (checked). B is packed on this thread into a scratch
/// buffer it keeps.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    par: bool,
) {
    let start = Init::accumulating(accumulate).into();
    matmul_then(a, sa, b, sb, c, m, n, k, start, false, par);
}

/// C = relu?(start + A·B): [`matmul`] with the sums added to `start` and the relu (where
/// `relu`) applied as each tile is stored, so a biased layer (and its relu) is no pass over C of
/// its own. Each element is `start + chain`, then `x > 0 ? x : 0`: the bits of C seeded with the
/// start, the accumulating product, then `activation::relu_f32`.
#[allow(clippy::too_many_arguments)]
pub fn matmul_then(
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    start: Start,
    relu: bool,
    par: bool,
) {
    super::scratch(&PANELS, |panels| {
        pack_b(b, sb, k, n, panels);
        run(a, sa, panels, c, m, n, k, start, relu, par);
    });
}

/// A B [k, n] packed once for many products (the fused GRU forward's blocks of rows).
pub struct Panels {
    data: Vec<f32>,
    k: usize,
    n: usize,
}

impl Panels {
    /// B [k, n] at `sb`, where [`takes_b`] (checked).
    pub fn new(b: &[f32], sb: Strides, k: usize, n: usize) -> Panels {
        assert!(
            takes_b(k, n),
            "tall::Panels: B [{k}, {n}] is not taken here"
        );
        let mut data = Vec::new();
        pack_b(b, sb, k, n, &mut data);
        Panels { data, k, n }
    }

    /// [`matmul`] with this B, where [`applies`] to A [m, k] at `sa` (checked).
    pub fn matmul(
        &self,
        a: &[f32],
        sa: Strides,
        c: &mut [f32],
        m: usize,
        accumulate: bool,
        par: bool,
    ) {
        let start = Init::accumulating(accumulate).into();
        self.matmul_then(a, sa, c, m, start, false, par);
    }

    /// [`matmul_then`] with this B, where [`applies`] to A [m, k] at `sa` (checked).
    #[allow(clippy::too_many_arguments)]
    pub fn matmul_then(
        &self,
        a: &[f32],
        sa: Strides,
        c: &mut [f32],
        m: usize,
        start: Start,
        relu: bool,
        par: bool,
    ) {
        run(a, sa, &self.data, c, m, self.n, self.k, start, relu, par);
    }
}

/// The product from packed panels, where [`applies`] (checked here for both callers).
#[allow(clippy::too_many_arguments)]
fn run(
    a: &[f32],
    sa: Strides,
    panels: &[f32],
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    start: Start,
    relu: bool,
    par: bool,
) {
    assert!(
        applies(sa, m, n, k),
        "tall: [{m}, {k}] · [{k}, {n}] at A strides {sa:?} is not a tall shape here"
    );
    assert!(
        a.len() >= (m - 1) * sa.rs + k
            && c.len() >= m * n
            && panels.len() >= n.div_ceil(NR) * k * NR,
        "tall: A, C or the panels are short for [{m}, {k}] · [{k}, {n}]"
    );
    match start {
        Start::Row(row) => assert_eq!(
            row.len(),
            n,
            "tall: the start row has {} values, expected n = {n}",
            row.len()
        ),
        Start::Matrix(p) => assert!(
            p.len() >= m * n,
            "tall: the start matrix has {} < {m}×{n} values",
            p.len()
        ),
        Start::Zero | Start::C => {}
    }
    #[cfg(target_arch = "x86_64")]
    super::each_chunk(par, &mut c[..m * n], TASK_ROWS * n, |(t, c)| {
        let rows = c.len() / n;
        let a = &a[t * TASK_ROWS * sa.rs..];
        let start = match start {
            Start::Matrix(p) => Start::Matrix(&p[t * TASK_ROWS * n..]),
            s => s,
        };
        // SAFETY: `applies` found AVX2 and FMA; A holds `rows` rows of k at stride sa.rs from
        // here (checked above for all m rows), the panels ⌈n/16⌉·k·16 values, a start row n
        // values and a start matrix these rows of n (checked above).
        unsafe { rows_avx2(a, sa.rs, panels, c, rows, n, k, start, relu) }
    });
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (a, panels, c, start, relu, par);
}

/// B [k, n] at `sb` into `out` as ⌈n/16⌉ panels of [k][16], columns past n zero.
fn pack_b(b: &[f32], sb: Strides, k: usize, n: usize, out: &mut Vec<f32>) {
    let panels = n.div_ceil(NR);
    out.clear();
    out.resize(panels * k * NR, 0.0);
    for (p, panel) in out.chunks_exact_mut(k * NR).enumerate() {
        let cols = NR.min(n - p * NR);
        for (kk, row) in panel.chunks_exact_mut(NR).enumerate() {
            for (j, x) in row[..cols].iter_mut().enumerate() {
                *x = b[kk * sb.rs + (p * NR + j) * sb.cs];
            }
        }
    }
}

/// `rows` rows of C from as many rows of A (row stride `ars`), tile by tile: six rows at a time
/// (fewer at the end) against every panel.
///
/// # Safety
/// The CPU has AVX2 and FMA; `a` holds `rows` rows of k values at stride `ars`; `panels` is
/// [`pack_b`]'s for this k and n; `c` is [rows, n]; a [`Start::Row`] has n values and a
/// [`Start::Matrix`] at least rows·n.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(
    a: &[f32],
    ars: usize,
    panels: &[f32],
    c: &mut [f32],
    rows: usize,
    n: usize,
    k: usize,
    start: Start,
    relu: bool,
) {
    debug_assert!(rows == 0 || a.len() >= (rows - 1) * ars + k);
    debug_assert!(panels.len() >= n.div_ceil(NR) * k * NR && c.len() >= rows * n);
    let cp = c.as_mut_ptr();
    let panels_n = n.div_ceil(NR);
    let mut r0 = 0;
    while r0 < rows {
        let rr = MR.min(rows - r0);
        // The next group's rows, which may be the next chunk's (on this thread or the other).
        let ahead = AheadA::new(a, ars, k, r0 + rr);
        for p in 0..panels_n {
            ahead.share(p, panels_n);
            let at = r0 * n + p * NR;
            let src = match start {
                Start::Zero => None,
                Start::C => Some((cp.add(at).cast_const(), n)),
                Start::Row(row) => Some((row.as_ptr().add(p * NR), 0)),
                Start::Matrix(m) => Some((m.as_ptr().add(at), n)),
            };
            let t = Tile {
                a: a.as_ptr().add(r0 * ars),
                ars,
                panel: panels.as_ptr().add(p * k * NR),
                k,
                c: cp.add(at),
                crs: n,
                cols: NR.min(n - p * NR),
                src,
                relu,
            };
            match rr {
                6 => t.run::<6>(),
                5 => t.run::<5>(),
                4 => t.run::<4>(),
                3 => t.run::<3>(),
                2 => t.run::<2>(),
                _ => t.run::<1>(),
            }
        }
        r0 += rr;
    }
}

/// The lines of the next row group of A, asked for (`_mm_prefetch`) a share per panel while this
/// group's tiles run: a group's first tile reads its rows of A for the first time, and at
/// thousands of rows they come from L3 or memory, a stall the hardware prefetcher does not hide
/// (its six rows are six streams read a line every 16 steps of k).
#[cfg(target_arch = "x86_64")]
struct AheadA {
    /// Row 0 of the group.
    a: *const f32,
    ars: usize,
    /// Bytes of a row (4k).
    bytes: usize,
    /// Lines asked for per row: one per 64 bytes and one for the row's last value, which reaches
    /// into one more line where the row does not start on a line.
    per_row: usize,
    /// Lines in all (rows · per_row).
    lines: usize,
}

#[cfg(target_arch = "x86_64")]
impl AheadA {
    /// Up to [`MR`] rows of A (rows of k at stride `ars`) from row `r`: as many as `a` holds.
    fn new(a: &[f32], ars: usize, k: usize, r: usize) -> AheadA {
        // The rows `a` holds (any number at stride 0).
        let held = match a.len().checked_sub(k) {
            Some(rest) => rest.checked_div(ars).map_or(usize::MAX, |q| q + 1),
            None => 0,
        };
        let per_row = (4 * k).div_ceil(64) + 1;
        AheadA {
            a: a.as_ptr().wrapping_add(r * ars),
            ars,
            bytes: 4 * k,
            per_row,
            lines: MR.min(held.saturating_sub(r)) * per_row,
        }
    }

    /// Asks for the p-th of `shares` equal parts of the lines (line l is row l / per_row's
    /// l % per_row-th; the row and line are stepped, not divided out per line).
    #[inline]
    fn share(&self, p: usize, shares: usize) {
        use std::arch::x86_64::*;
        let (l0, l1) = (p * self.lines / shares, (p + 1) * self.lines / shares);
        let (mut r, mut j) = (l0 / self.per_row, l0 % self.per_row);
        for l in l0..l1 {
            debug_assert_eq!((r, j), (l / self.per_row, l % self.per_row));
            let at = (64 * j).min(self.bytes - 4);
            // SAFETY: `new` kept only rows that `a` holds, so row r's byte `at` (< 4k) is
            // inside it; `_mm_prefetch` is SSE, which every x86-64 has.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(self.a.add(r * self.ars).cast::<i8>().add(at)) };
            j += 1;
            if j == self.per_row {
                (r, j) = (r + 1, 0);
            }
        }
    }
}

/// One register tile: R rows × up to 16 columns of C.
#[cfg(target_arch = "x86_64")]
struct Tile {
    /// Row 0's first value of A; row r at `a + r·ars`.
    a: *const f32,
    ars: usize,
    /// The panel's row 0 ([k][16]).
    panel: *const f32,
    k: usize,
    /// C's element (row 0, the panel's column 0); row r at `c + r·crs`.
    c: *mut f32,
    crs: usize,
    /// Columns of C in this panel (16, or fewer in the last).
    cols: usize,
    /// What the sums are added to: its element (row 0, the panel's column 0) and its row stride
    /// (C itself, a start matrix, or a bias row at stride 0); none for C = A·B.
    src: Option<(*const f32, usize)>,
    /// relu on each stored value.
    relu: bool,
}

#[cfg(target_arch = "x86_64")]
impl Tile {
    /// # Safety
    /// As [`rows_avx2`]'s, for R ≤ 6 rows of this tile.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run<const R: usize>(&self) {
        use std::arch::x86_64::*;
        let mut lo = [_mm256_setzero_ps(); R];
        let mut hi = [_mm256_setzero_ps(); R];
        let rows: [*const f32; R] = std::array::from_fn(|r| self.a.add(r * self.ars));
        // C's lines of this tile are read (accumulating) or written at its end, and a start
        // matrix's read there: asked for now, they arrive while the k loop runs instead of
        // stalling the stores.
        for r in 0..R {
            let dst = self.c.add(r * self.crs);
            _mm_prefetch::<_MM_HINT_T0>(dst.cast());
            _mm_prefetch::<_MM_HINT_T0>(dst.add(self.cols - 1).cast());
            if let Some((s, srs)) = self.src {
                if srs != 0 && s != self.c.cast_const() {
                    let s = s.add(r * srs);
                    _mm_prefetch::<_MM_HINT_T0>(s.cast());
                    _mm_prefetch::<_MM_HINT_T0>(s.add(self.cols - 1).cast());
                }
            }
        }
        for kk in 0..self.k {
            let b0 = _mm256_loadu_ps(self.panel.add(kk * NR));
            let b1 = _mm256_loadu_ps(self.panel.add(kk * NR + 8));
            for r in 0..R {
                let x = _mm256_broadcast_ss(&*rows[r].add(kk));
                lo[r] = _mm256_fmadd_ps(x, b0, lo[r]);
                hi[r] = _mm256_fmadd_ps(x, b1, hi[r]);
            }
        }
        let zero = _mm256_setzero_ps();
        let mut t = [0.0f32; NR];
        for r in 0..R {
            let dst = self.c.add(r * self.crs);
            let src = self.src.map(|(s, srs)| s.add(r * srs));
            if self.cols == NR {
                // start + chain, then max(x, 0): `x > 0 ? x : 0` (MAXPS gives its second
                // operand, +0, for NaN, −0 and +0), relu_f32's bits.
                if let Some(s) = src {
                    lo[r] = _mm256_add_ps(_mm256_loadu_ps(s), lo[r]);
                    hi[r] = _mm256_add_ps(_mm256_loadu_ps(s.add(8)), hi[r]);
                }
                if self.relu {
                    lo[r] = _mm256_max_ps(lo[r], zero);
                    hi[r] = _mm256_max_ps(hi[r], zero);
                }
                _mm256_storeu_ps(dst, lo[r]);
                _mm256_storeu_ps(dst.add(8), hi[r]);
            } else {
                // The last panel's columns past n are not C's: through a copy.
                _mm256_storeu_ps(t.as_mut_ptr(), lo[r]);
                _mm256_storeu_ps(t.as_mut_ptr().add(8), hi[r]);
                for (j, &x) in t[..self.cols].iter().enumerate() {
                    let v = match src {
                        Some(s) => *s.add(j) + x,
                        None => x,
                    };
                    *dst.add(j) = if self.relu {
                        super::activation::relu_f32(v)
                    } else {
                        v
                    };
                }
            }
        }
    }
}
