//! The CPU matmul: `C[m, n] = beta·C + Σ_k A[m, k]·B[k, n]` with arbitrary strides, on both cores.
//!
//! Backed by the `gemm` crate (the GEMM candle uses): register-blocked micro-kernels for
//! AVX-512/AVX2+FMA/NEON picked at run time, with a portable fallback, packing and rayon
//! threading. Chosen by measurement over a hand-written micro-kernel on the AVX-512 machine of
//! sessions 1–12 (see the README's benchmark section); on an AVX2 CPU without AVX-512 the tall
//! shapes (A's rows contiguous, k ≤ 512) go to [`super::tall`], which reads A in place and
//! measured faster there, with the crate's bits. [`matmul_naive`] is the plain-loop reference
//! the fast path is tested against.

use rayon::prelude::*;
use std::cell::Cell;

use super::Real;

/// How [`matmul`] multiplies: f32 (the default and the reference), or bf16 inputs with f32 sums
/// on Intel AMX ([`super::amx`]). Set per calling thread with [`with_precision`]: the CPU
/// backend wraps its GEMM-using kernels in it, so one backend's choice never leaks into another's.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    Bf16,
}

thread_local! {
    static PRECISION: Cell<Precision> = const { Cell::new(Precision::F32) };
}

/// Run `f` with [`matmul`] at precision `p` on this thread (restored afterwards, also on panic).
pub fn with_precision<T>(p: Precision, f: impl FnOnce() -> T) -> T {
    struct Restore(Precision);
    impl Drop for Restore {
        fn drop(&mut self) {
            PRECISION.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(PRECISION.with(|c| c.replace(p)));
    f()
}

/// This thread's [`matmul`] precision (set by [`with_precision`]).
pub fn precision() -> Precision {
    PRECISION.with(Cell::get)
}

/// Strided matrix view: element (i, j) is at `i * rs + j * cs`.
#[derive(Clone, Copy, Debug)]
pub struct Strides {
    pub rs: usize,
    pub cs: usize,
}

/// Row-major with `cols` columns.
pub const fn row_major(cols: usize) -> Strides {
    Strides { rs: cols, cs: 1 }
}
/// The transpose of a row-major matrix with `cols` columns (viewed as [cols, rows]).
pub const fn transposed(cols: usize) -> Strides {
    Strides { rs: 1, cs: cols }
}

/// Plain loops: C[m, n] (row-major, n columns) = beta·C + A·B.
#[allow(clippy::too_many_arguments)]
pub fn matmul_naive<R: Real>(
    a: &[R],
    sa: Strides,
    b: &[R],
    sb: Strides,
    c: &mut [R],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    for i in 0..m {
        for j in 0..n {
            let mut s = R::zero();
            for kk in 0..k {
                s = s + a[i * sa.rs + kk * sa.cs] * b[kk * sb.rs + j * sb.cs];
            }
            let dst = &mut c[i * n + j];
            *dst = if accumulate { *dst + s } else { s };
        }
    }
}

fn check_extent(len: usize, s: Strides, rows: usize, cols: usize, what: &str) {
    if rows == 0 || cols == 0 {
        return;
    }
    let last = (rows - 1) * s.rs + (cols - 1) * s.cs;
    assert!(
        last < len,
        "matmul: {what} needs {} elements, has {len}",
        last + 1
    );
}

/// Fast path: same contract as [`matmul_naive`], in f32 or (under [`with_precision`]) bf16. Thin
/// shapes (one of m, n, k ≤ 4) go to [`super::thin`], the rest to the gemm crate or AMX.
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
) {
    check_extent(a.len(), sa, m, k, "A");
    check_extent(b.len(), sb, k, n, "B");
    assert!(c.len() >= m * n, "matmul: C has {} < {m}×{n}", c.len());
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.0);
        }
        return;
    }
    let bf16 = PRECISION.with(Cell::get) == Precision::Bf16;
    if super::thin::matmul(
        a,
        sa,
        b,
        sb,
        Init::accumulating(accumulate),
        c,
        m,
        n,
        k,
        bf16,
    ) {
        return;
    }
    if bf16 {
        super::amx::matmul_bf16(a, sa, b, sb, c, m, n, k, accumulate);
        return;
    }
    // Small problems: threads cost more than they save.
    let par = 2 * m * n * k >= 1 << 20;
    if par && k >= 2 * K_PART && m * n <= K_PARTS_MAX_MN {
        matmul_k_parts(a, sa, b, sb, c, m, n, k, accumulate);
        return;
    }
    let threads = if par { rayon::current_num_threads() } else { 1 };
    matmul_f32(a, sa, b, sb, c, m, n, k, accumulate, threads);
}

/// k per part of a long-k product in [`matmul_k_parts`].
const K_PART: usize = 5120;
/// The largest C (m·n) split that way: the weight gradients (at most a [3D, D] one at D = 128).
const K_PARTS_MAX_MN: usize = 384 * 128;

/// C (=, or += with `accumulate`) A·B for a small C and a long k: a weight gradient, summed over
/// every agent row of the batch (C [128, 128] from k = 10 240 rows). The gemm crate splits C's
/// tiles between the threads, which leaves each thread few tiles and packs both long operands
/// in every k block; here k is cut into parts of [`K_PART`] (their count fixed by k alone, not by
/// the threads), each part's product formed on its own (its threads: the pool's share), and the
/// parts added in order, so the result depends on the shape alone, as the gemm crate's does.
/// 7–12 % faster on these products on 2 cores (AMD EPYC Zen 3, `bench update`'s shapes, timed
/// per shape by a temporary patch in three alternating pairs).
#[allow(clippy::too_many_arguments)]
fn matmul_k_parts(
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    let parts = k.div_ceil(K_PART);
    let inner = (rayon::current_num_threads() / parts).max(1);
    let mut sums = vec![0f32; parts * m * n];
    sums.par_chunks_mut(m * n)
        .enumerate()
        .for_each(|(p, part)| {
            let k0 = p * K_PART;
            let kp = K_PART.min(k - k0);
            matmul_f32(
                &a[k0 * sa.cs..],
                sa,
                &b[k0 * sb.rs..],
                sb,
                part,
                m,
                n,
                kp,
                false,
                inner,
            );
        });
    let (first, rest) = sums.split_at(m * n);
    for (e, out) in c[..m * n].iter_mut().enumerate() {
        let s = rest
            .chunks_exact(m * n)
            .fold(first[e], |s, part| s + part[e]);
        *out = if accumulate { *out + s } else { s };
    }
}

/// The gemm crate's product (extents checked, m, n, k ≥ 1) over `threads` of rayon's threads
/// (1: this one only), or [`super::tall`]'s where it applies (the same bits; its threads are
/// the pool's where `threads` > 1).
#[allow(clippy::too_many_arguments)]
fn matmul_f32(
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
    threads: usize,
) {
    if super::tall::applies(sa, m, n, k) {
        return super::tall::matmul(a, sa, b, sb, c, m, n, k, accumulate, threads > 1);
    }
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: extents checked by the callers; C does not alias A or B (distinct borrows).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            sa.cs as isize,
            sa.rs as isize,
            b.as_ptr(),
            sb.cs as isize,
            sb.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// B [k, n] made ready once for many products over blocks of A's rows, each on the thread that
/// asks for it (no rayon tasks inside): the fused GRU forward runs one product per block of rows
/// in its own rayon task and uses the output while it is in cache. In bf16 B is packed for AMX
/// here, once; the precision is the preparing thread's (a rayon worker's own is f32, so it is
/// read here, not in the tasks).
pub struct Prepared<'a> {
    b: &'a [f32],
    sb: Strides,
    k: usize,
    n: usize,
    amx: Option<super::amx::PackedB>,
    /// B packed for [`super::tall`] (f32, where it takes B).
    tall: Option<super::tall::Panels>,
}

impl<'a> Prepared<'a> {
    /// Whether the products run in bf16 on AMX (B packed), else f32.
    pub fn bf16(&self) -> bool {
        self.amx.is_some()
    }

    /// B [k, n] at `sb`, at this thread's precision.
    pub fn new(b: &'a [f32], sb: Strides, k: usize, n: usize) -> Prepared<'a> {
        check_extent(b.len(), sb, k, n, "B");
        let bf16 = PRECISION.with(Cell::get) == Precision::Bf16;
        let amx = (bf16 && k > 0 && n > 0).then(|| super::amx::pack_bf16(b, sb, k, n));
        let tall =
            (!bf16 && super::tall::takes_b(k, n)).then(|| super::tall::Panels::new(b, sb, k, n));
        Prepared {
            b,
            sb,
            k,
            n,
            amx,
            tall,
        }
    }

    /// C [m, n] = A·B (written) on this thread only. In bf16 each row of C depends on its own row
    /// of A alone, so the products over blocks of rows are, bit for bit, those rows of
    /// [`matmul`]'s product of the whole A (for shapes it does not send to [`super::thin`], which
    /// this never uses). In f32 the gemm crate picks its kernels by the block's shape, so a row's
    /// last bits depend on the block it is in (not on the thread count): the same blocks give the
    /// same bits. Where [`super::tall`] takes B it is packed here once for every block.
    pub fn matmul(&self, a: &[f32], sa: Strides, c: &mut [f32], m: usize) {
        self.matmul_init(a, sa, Init::Zero, c, m)
    }

    /// [`Prepared::matmul`] with C starting as `init` says (in bf16 a bias is the AMX
    /// accumulators' start, as in [`matmul_init`]; in f32 it is seeded into C first), so a block
    /// of rows of a biased layer is, in bf16, bit for bit those rows of [`matmul_init`]'s (for
    /// the shapes it does not send to [`super::thin`]).
    pub fn matmul_init(&self, a: &[f32], sa: Strides, init: Init, c: &mut [f32], m: usize) {
        self.matmul_init_then(a, sa, init, false, c, m)
    }

    /// [`Prepared::matmul_init`], then C = relu(C) where `relu` (`x > 0 ? x : 0`, the same
    /// bits as the relu after); where [`super::tall`] takes the product the bias and the relu
    /// are applied as its tiles are stored.
    pub fn matmul_init_then(
        &self,
        a: &[f32],
        sa: Strides,
        init: Init,
        relu: bool,
        c: &mut [f32],
        m: usize,
    ) {
        let (n, k) = (self.n, self.k);
        check_extent(a.len(), sa, m, k, "A");
        assert!(c.len() >= m * n, "matmul: C has {} < {m}×{n}", c.len());
        if m == 0 || n == 0 {
            return;
        }
        if let Init::Bias(bias) = init {
            assert_eq!(
                bias.len(),
                n,
                "matmul: bias has {} entries, expected {n}",
                bias.len()
            );
        }
        // The relu on this thread, as the product (a caller runs one block per thread).
        let finish = |c: &mut [f32]| {
            if relu {
                c[..m * n]
                    .iter_mut()
                    .for_each(|v| *v = super::activation::relu_f32(*v));
            }
        };
        if let (Some(packed), true) = (&self.amx, k > 0) {
            super::amx::matmul_packed_bf16(ASrc::Strided(a, sa), packed, init, c, m);
            return finish(c);
        }
        if let Some(panels) = &self.tall {
            if k > 0 && super::tall::applies(sa, m, n, k) {
                return panels.matmul_then(a, sa, c, m, init.into(), relu, false);
            }
        }
        let accumulate = match init {
            Init::Zero => false,
            Init::Accumulate => true,
            Init::Bias(bias) => {
                // On this thread (seed_bias hands the rows to rayon).
                seed_rows(bias, &mut c[..m * n], n);
                true
            }
        };
        if k == 0 {
            if !accumulate {
                c[..m * n].fill(0.0);
            }
        } else {
            matmul_f32(a, sa, self.b, self.sb, c, m, n, k, accumulate, 1);
        }
        finish(c)
    }
}

/// How a product starts C.
#[derive(Clone, Copy, Debug)]
pub enum Init<'a> {
    /// C = A·B.
    Zero,
    /// C += A·B.
    Accumulate,
    /// C[i, j] = bias[j] + (A·B)[i, j] (`bias` has n entries).
    Bias(&'a [f32]),
}

impl Init<'static> {
    /// C += A·B where `accumulate`, else C = A·B: [`matmul`]'s flag as a start.
    pub fn accumulating(accumulate: bool) -> Init<'static> {
        if accumulate {
            Init::Accumulate
        } else {
            Init::Zero
        }
    }
}

/// What a product's sums are added to ([`matmul_then`]): a start more general than [`Init`]'s.
#[derive(Clone, Copy, Debug)]
pub enum Start<'a> {
    /// Nothing: C = A·B.
    Zero,
    /// C itself: C += A·B.
    C,
    /// One row of n values (a bias) under every row: C[i, j] = row[j] + (A·B)[i, j].
    Row(&'a [f32]),
    /// Another [m, n] row-major matrix: C[i, j] = P[i, j] + (A·B)[i, j] (C not read).
    Matrix(&'a [f32]),
}

impl<'a> From<Init<'a>> for Start<'a> {
    fn from(init: Init<'a>) -> Start<'a> {
        match init {
            Init::Zero => Start::Zero,
            Init::Accumulate => Start::C,
            Init::Bias(bias) => Start::Row(bias),
        }
    }
}

/// C [m, n] = start + A·B, then C = relu(C) where `relu` (`x > 0 ? x : 0`): in f32 where
/// [`super::tall`] takes the product, one pass, the start added and the relu applied as each
/// register tile is stored; elsewhere C is seeded from the start, [`matmul`] accumulates into it
/// and the relu is a pass of its own. The same bits both ways (each element `start + chain`).
#[allow(clippy::too_many_arguments)]
pub fn matmul_then(
    a: &[f32],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    start: Start,
    relu: bool,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
) {
    check_extent(a.len(), sa, m, k, "A");
    check_extent(b.len(), sb, k, n, "B");
    assert!(c.len() >= m * n, "matmul: C has {} < {m}×{n}", c.len());
    let bf16 = PRECISION.with(Cell::get) == Precision::Bf16;
    if !bf16 && super::tall::applies(sa, m, n, k) {
        let par = 2 * m * n * k >= 1 << 20;
        return super::tall::matmul_then(a, sa, b, sb, c, m, n, k, start, relu, par);
    }
    let accumulate = seed_start(start, c, m, n);
    matmul(a, sa, b, sb, c, m, n, k, accumulate);
    if relu {
        super::activation::relu_in_place(&mut c[..m * n]);
    }
}

/// C [m, n] seeded from `start` for a product that adds into it (a bias row or a start matrix
/// written into C); whether that product accumulates (false only for [`Start::Zero`]).
fn seed_start(start: Start, c: &mut [f32], m: usize, n: usize) -> bool {
    match start {
        Start::Zero => false,
        Start::C => true,
        Start::Row(bias) => {
            seed_bias(bias, c, m, n);
            true
        }
        Start::Matrix(p) => {
            assert!(
                p.len() >= m * n,
                "matmul: the start matrix has {} < {m}×{n} values",
                p.len()
            );
            c[..m * n].copy_from_slice(&p[..m * n]);
            true
        }
    }
}

/// Where a product's A [m, k] comes from.
#[derive(Clone, Copy)]
pub enum ASrc<'a> {
    /// One matrix at the given strides.
    Strided(&'a [f32], Strides),
    /// The column-wise concatenation of row-major blocks ((block [m, k_j], k_j); Σk_j = k),
    /// never written out.
    Cat(&'a [(&'a [f32], usize)]),
}

/// C [m, n] = init + A·B, A from `a` (one strided matrix, or the concatenation of row-major
/// blocks), B [k, n] at `sb`, C starting from 0, from itself or from a bias row. In f32 the bias
/// is seeded into C and each block multiplies its own rows of B into C (one [`matmul`] per block,
/// C accumulating); in bf16 (under [`with_precision`]) the AMX accumulators start from the bias
/// (C only written) and the kernel packs its A panels from the blocks, one product bit for bit
/// that of the concatenation. One strided A of a thin shape goes to [`super::thin`] at either
/// precision.
#[allow(clippy::too_many_arguments)]
pub fn matmul_init(
    a: ASrc,
    b: &[f32],
    sb: Strides,
    init: Init,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
) {
    matmul_init_then(a, b, sb, init, false, c, m, n, k)
}

/// [`matmul_init`], then C = relu(C) (as [`super::activation`]'s relu: `x > 0 ? x : 0`, so the
/// same bits as the product followed by that relu). In bf16 the AMX kernel applies it to each
/// block of C as it stores it, while the block is in L1; in f32 and on the thin shapes it is a
/// pass over C after the product.
#[allow(clippy::too_many_arguments)]
pub fn matmul_init_relu(
    a: ASrc,
    b: &[f32],
    sb: Strides,
    init: Init,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
) {
    matmul_init_then(a, b, sb, init, true, c, m, n, k)
}

#[allow(clippy::too_many_arguments)]
fn matmul_init_then(
    a: ASrc,
    b: &[f32],
    sb: Strides,
    init: Init,
    relu: bool,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
) {
    match a {
        ASrc::Strided(x, sa) => check_extent(x.len(), sa, m, k, "A"),
        ASrc::Cat(blocks) => {
            for &(x, kj) in blocks {
                check_extent(x.len(), row_major(kj), m, kj, "an A block");
            }
            let sum: usize = blocks.iter().map(|&(_, kj)| kj).sum();
            assert_eq!(
                sum, k,
                "matmul_init: the A blocks' widths sum to {sum}, not k = {k}"
            );
        }
    }
    check_extent(b.len(), sb, k, n, "B");
    assert!(c.len() >= m * n, "matmul_init: C has {} < {m}×{n}", c.len());
    if m == 0 || n == 0 {
        return;
    }
    let bf16 = PRECISION.with(Cell::get) == Precision::Bf16;
    let thin = match a {
        ASrc::Strided(x, sa) => k > 0 && super::thin::matmul(x, sa, b, sb, init, c, m, n, k, bf16),
        ASrc::Cat(_) => false,
    };
    if thin {
        if relu {
            super::activation::relu_in_place(&mut c[..m * n]);
        }
    } else if k > 0 && bf16 {
        // The AMX kernel applies the relu itself.
        super::amx::matmul_init_then_bf16(a, b, sb, init, relu, c, m, n, k);
    } else {
        matmul_init_f32(a, b, sb, init, relu, c, m, n, k);
    }
}

/// The f32 path of [`matmul_init`] past the thin shapes, the relu included: one
/// [`matmul_then`] per block of A, the first starting from `init`, the others from C, the last
/// applying the relu (so where [`super::tall`] takes the blocks the bias and the relu are no
/// passes of their own).
#[allow(clippy::too_many_arguments)]
fn matmul_init_f32(
    a: ASrc,
    b: &[f32],
    sb: Strides,
    init: Init,
    relu: bool,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
) {
    match a {
        ASrc::Strided(x, sa) => matmul_then(x, sa, b, sb, init.into(), relu, c, m, n, k),
        ASrc::Cat(blocks) => {
            let mut k0 = 0;
            let mut start = Start::from(init);
            let last = blocks.iter().rposition(|&(_, kj)| kj > 0);
            for (j, &(x, kj)) in blocks.iter().enumerate() {
                if kj > 0 {
                    let relu = relu && Some(j) == last;
                    let b = &b[k0 * sb.rs..];
                    matmul_then(x, row_major(kj), b, sb, start, relu, c, m, n, kj);
                    start = Start::C;
                }
                k0 += kj;
            }
            if last.is_none() {
                // Every block empty: C = its start.
                if !seed_start(init.into(), c, m, n) {
                    c[..m * n].fill(0.0);
                }
                if relu {
                    super::activation::relu_in_place(&mut c[..m * n]);
                }
            }
        }
    }
}

/// C_j = A·B_j (written) for each B_j of `bs` [k, n] at `sb` and C_j of `cs` [m, n]: the
/// projections of one input (q, k and v of one h), each C_j exactly [`matmul`]'s. In bf16 on
/// AMX (shapes that are not thin, A's rows contiguous) each 32-row panel of A is packed once for
/// all of them; otherwise one [`matmul`] each.
#[allow(clippy::too_many_arguments)]
pub fn matmul_many(
    a: &[f32],
    sa: Strides,
    bs: &[&[f32]],
    sb: Strides,
    cs: &mut [&mut [f32]],
    m: usize,
    n: usize,
    k: usize,
) {
    assert_eq!(bs.len(), cs.len(), "matmul_many: one C per B");
    check_extent(a.len(), sa, m, k, "A");
    for (b, c) in bs.iter().zip(cs.iter()) {
        check_extent(b.len(), sb, k, n, "B");
        assert!(c.len() >= m * n, "matmul_many: C has {} < {m}×{n}", c.len());
    }
    let bf16 = PRECISION.with(Cell::get) == Precision::Bf16;
    let thin = m.min(n).min(k) <= super::thin::THIN;
    if bf16 && !thin && sa.cs == 1 && bs.len() > 1 {
        super::amx::matmul_many_bf16(a, sa, bs, sb, cs, m, n, k);
        return;
    }
    for (b, c) in bs.iter().zip(cs.iter_mut()) {
        matmul(a, sa, b, sb, c, m, n, k, false);
    }
}

/// C_j = beta·C_j + A_j·B for each A_j of `as_` [m, k] at `sa` and C_j of `cs` [m, n]: one B
/// for all (the weight gradients of one input's projections: dW_j += dy_jᵀ x), each C_j exactly
/// [`matmul`]'s. In bf16 on AMX (shapes that are not thin) B is packed once for all of them;
/// otherwise one [`matmul`] each.
#[allow(clippy::too_many_arguments)]
pub fn matmul_shared_b(
    as_: &[&[f32]],
    sa: Strides,
    b: &[f32],
    sb: Strides,
    cs: &mut [&mut [f32]],
    m: usize,
    n: usize,
    k: usize,
    accumulate: bool,
) {
    assert_eq!(as_.len(), cs.len(), "matmul_shared_b: one C per A");
    check_extent(b.len(), sb, k, n, "B");
    for (a, c) in as_.iter().zip(cs.iter()) {
        check_extent(a.len(), sa, m, k, "A");
        assert!(
            c.len() >= m * n,
            "matmul_shared_b: C has {} < {m}×{n}",
            c.len()
        );
    }
    let bf16 = PRECISION.with(Cell::get) == Precision::Bf16;
    let thin = m.min(n).min(k) <= super::thin::THIN;
    if bf16 && !thin && as_.len() > 1 {
        super::amx::matmul_shared_b_bf16(as_, sa, b, sb, cs, m, n, k, accumulate);
        return;
    }
    for (a, c) in as_.iter().zip(cs.iter_mut()) {
        matmul(a, sa, b, sb, c, m, n, k, accumulate);
    }
}

/// Every row of C [m, n] = bias (row blocks in parallel).
fn seed_bias(bias: &[f32], c: &mut [f32], m: usize, n: usize) {
    use rayon::prelude::*;
    let rb = crate::cpu::ROW_CHUNK;
    c[..m * n]
        .par_chunks_mut(rb * n.max(1))
        .for_each(|blk| seed_rows(bias, blk, n));
}

/// Every row of `c` [·, n] = bias, on this thread (n ≥ 1).
fn seed_rows(bias: &[f32], c: &mut [f32], n: usize) {
    assert_eq!(
        bias.len(),
        n,
        "matmul: bias has {} entries, expected {n}",
        bias.len()
    );
    c.chunks_exact_mut(n)
        .for_each(|row| row.copy_from_slice(bias));
}
