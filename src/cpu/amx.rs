//! The bf16 matmul on Intel AMX (Sapphire Rapids and later, Linux ≥ 5.16): the contract of
//! [`super::gemm::matmul`] with A and B rounded to bf16 (round to nearest even) and the products
//! summed in f32 by the tile unit. `--device cpu-bf16` routes every CPU GEMM through it; the f32
//! path stays the default (and the reference).
//!
//! Layout. A is packed per panel of 32 rows into blocks of 32 rows × 32 k (two 16 × 32 A tiles,
//! row stride 64 bytes); B is packed once per call into VNNI tiles of 16 k-pairs × 16 columns
//! (one u32 per pair and column: the two k side by side), the column tiles of one k block side by
//! side (packed a k block per task, so B's rows are read once, in order); zeros pad m, n and k up
//! to the tiles.
//! Each panel runs 2 × 2 accumulator tiles (32 × 32 of C) over the k blocks: a whole block is
//! loaded from (when accumulating) and stored to C by the tile unit in place, an edge block goes
//! through a stack tile and only its valid part is written. Panels are split over rayon's threads;
//! every task loads the tile configuration itself (it is per-thread state). The packed operands
//! live in thread-local buffers that only grow.
//!
//! [`matmul_bf16_naive`] is the plain-loop reference: the same rounding, the sum in f64.

use super::gemm::{ASrc, Init, Strides};

/// Rows of a panel (two A tiles) and columns of a C block pair (two B tiles).
const MR: usize = 32;
const NR: usize = 32;
/// k per A tile row (bf16) and per B tile (16 pairs).
const KB: usize = 32;
/// u16 words of one A block (32 rows × 32 k) and one B tile (16 pairs × 16 columns × 2).
const A_BLOCK: usize = MR * KB;
const B_TILE: usize = 16 * 16 * 2;

/// f32 → bf16 as the AVX512-BF16 and AMX units round: to nearest even; NaN stays NaN (quiet);
/// ±inf and overflow give ±inf; subnormals flush to a signed zero (the tile unit treats bf16
/// subnormal inputs as zero anyway). Branch-free, so the packing loops vectorise.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1))) >> 16;
    let nan = (b >> 16) | 0x40;
    let zero = (b >> 16) & 0x8000;
    let r = if b & 0x7fff_ffff > 0x7f80_0000 {
        nan
    } else if b & 0x7f80_0000 == 0 {
        zero
    } else {
        rounded
    };
    r as u16
}

/// The f32 a bf16 stands for.
#[inline(always)]
pub fn bf16_value(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// dst[i] = bf16_bits(src[i]) over the shorter of the two, by the packers' vector conversion
/// where [`available`] (so tests can hold it to [`bf16_bits`]), else by [`bf16_bits`].
pub fn to_bf16(src: &[f32], dst: &mut [u16]) {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    if available() {
        // SAFETY: `available` checked AVX512-BF16.
        unsafe { kernel::convert(src, dst) };
        return;
    }
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = bf16_bits(s);
    }
}

/// Whether this machine runs the AMX kernels: the CPU has AMX-TILE and AMX-BF16, the OS saves
/// the tile state (XCR0 bits 17, 18) and grants this process the tile data (arch_prctl). Checked
/// once.
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::__cpuid_count;
    // SAFETY: cpuid exists on every x86_64; xgetbv only runs where cpuid reports OSXSAVE; the
    // arch_prctl syscall only reads its integer arguments.
    unsafe {
        if __cpuid_count(0, 0).eax < 7 {
            return false;
        }
        let leaf7 = __cpuid_count(7, 0);
        let (amx_bf16, amx_tile) = (leaf7.edx >> 22 & 1 == 1, leaf7.edx >> 24 & 1 == 1);
        // The packers are compiled for AVX-512 with BF16 (every AMX CPU has them; checked all
        // the same).
        let avx512 = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512bf16");
        if !avx512 {
            return false;
        }
        let osxsave = __cpuid_count(1, 0).ecx >> 27 & 1 == 1;
        if !(amx_bf16 && amx_tile && osxsave) {
            return false;
        }
        let (lo, _hi): (u32, u32);
        std::arch::asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") _hi,
                        options(nomem, nostack));
        if lo >> 17 & 3 != 3 {
            return false;
        }
        // arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA): permission for the whole process.
        let ret: i64;
        std::arch::asm!("syscall", inlateout("rax") 158i64 => ret, in("rdi") 0x1023u64,
                        in("rsi") 18u64, lateout("rcx") _, lateout("r11") _, options(nostack));
        ret == 0
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}

/// Plain loops: C[m, n] (row-major) = beta·C + bf16(A)·bf16(B), the sum in f64.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16_naive(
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
    // The plain-loop matmul in f64 on the rounded inputs (products of bf16s are exact there).
    let r =
        |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| bf16_value(bf16_bits(x)) as f64).collect() };
    let mut s = vec![0.0f64; m * n];
    super::gemm::matmul_naive(&r(a), sa, &r(b), sb, &mut s, m, n, k, false);
    for (dst, &v) in c[..m * n].iter_mut().zip(&s) {
        *dst = if accumulate {
            *dst + v as f32
        } else {
            v as f32
        };
    }
}

/// AMX path of [`super::gemm::matmul`] (extents already checked, m, n, k ≥ 1). Panics where
/// [`available`] is false.
#[allow(clippy::too_many_arguments)]
pub fn matmul_bf16(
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
    let init = Init::accumulating(accumulate);
    matmul_init_bf16(ASrc::Strided(a, sa), b, sb, init, c, m, n, k);
}

/// The AMX entries' precondition, checked on every call (`available` caches it).
fn require_amx() {
    assert!(
        available(),
        "the bf16 matmul needs Intel AMX (amx-tile, amx-bf16) on Linux ≥ 5.16"
    );
}

/// AMX path of [`super::gemm::matmul_init`]: A one strided matrix or the column-wise
/// concatenation of row-major blocks (its panels packed straight from the blocks, bit for bit the
/// concatenation's), C started as `init` says. With [`Init::Bias`] the accumulator tiles start
/// from the bias (a stride-0 tile load), so C is neither seeded nor read. Extents checked by the caller, m, n, k ≥ 1; panics
/// where [`available`] is false.
#[allow(clippy::too_many_arguments)]
pub fn matmul_init_bf16(
    a: ASrc,
    b: &[f32],
    sb: Strides,
    init: Init,
    c: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
) {
    matmul_init_then_bf16(a, b, sb, init, false, c, m, n, k)
}

/// C_j = bf16(A)·bf16(B_j) (written) for each B_j of `bs` [k, n] at `sb` and C_j of `cs`: the
/// projections of one input (q, k, v), each of A's 32-row panels packed once for all of them,
/// every C_j bit for bit [`matmul_bf16`]'s. A must not be transposed (`sa.cs == 1`); extents
/// checked by the caller, m, n, k ≥ 1; panics where [`available`] is false.
#[allow(clippy::too_many_arguments)]
pub fn matmul_many_bf16(
    a: &[f32],
    sa: Strides,
    bs: &[&[f32]],
    sb: Strides,
    cs: &mut [&mut [f32]],
    m: usize,
    n: usize,
    k: usize,
) {
    require_amx();
    assert_eq!(bs.len(), cs.len(), "matmul_many_bf16: one C per B");
    assert_eq!(sa.cs, 1, "matmul_many_bf16: A's rows must be contiguous");
    kernel::run_many(a, sa, bs, sb, cs, m, n, k);
}

/// C_j = beta·C_j + bf16(A_j)·bf16(B) for each A_j of `as_` [m, k] at `sa` and C_j of `cs`: one
/// B for all (the weight gradients of one input's projections, dW_j += dy_jᵀ x), packed once;
/// every C_j bit for bit [`matmul_bf16`]'s. Extents checked by the caller, m, n, k ≥ 1; panics
/// where [`available`] is false.
#[allow(clippy::too_many_arguments)]
pub fn matmul_shared_b_bf16(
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
    require_amx();
    assert_eq!(as_.len(), cs.len(), "matmul_shared_b_bf16: one C per A");
    let init = Init::accumulating(accumulate);
    let as_: Vec<ASrc> = as_.iter().map(|&a| ASrc::Strided(a, sa)).collect();
    kernel::run(&as_, b, sb, cs, m, n, k, init, false);
}

/// B [k, n] packed once into AMX tiles for [`matmul_packed_bf16`]: the right-hand side of many
/// products over row blocks of A (the fused GRU forward), packed once instead of per product.
pub struct PackedB {
    words: Vec<u32>,
    /// Where the 64-byte aligned tiles start in `words`.
    skip: usize,
    k: usize,
    n: usize,
}

impl PackedB {
    /// The packed tiles.
    fn tiles(&self) -> &[u32] {
        let len = self.n.div_ceil(NR) * 2 * self.k.div_ceil(KB) * B_TILE / 2;
        &self.words[self.skip..self.skip + len]
    }
}

/// B [k, n] at `sb` packed for [`matmul_packed_bf16`], on this thread. Extents checked by the
/// caller, n, k ≥ 1; panics where [`available`] is false.
pub fn pack_bf16(b: &[f32], sb: Strides, k: usize, n: usize) -> PackedB {
    require_amx();
    kernel::pack(b, sb, k, n)
}

/// C [m, n] = init + bf16(A)·B against B packed by [`pack_bf16`], on this thread only (no rayon
/// tasks): bit for bit [`matmul_init_bf16`]'s product (each row of C depends on its own row of A
/// alone, so a product over a block of rows gives those rows of the whole product). Extents
/// checked by the caller, m ≥ 1; panics where [`available`] is false.
pub fn matmul_packed_bf16(a: ASrc, b: &PackedB, init: Init, c: &mut [f32], m: usize) {
    require_amx();
    kernel::run_packed(a, b, init, c, m);
}

/// [`matmul_init_bf16`], then, where `relu`, C = relu(C) (`max(x, 0)`, −0 and NaN to 0, as
/// [`super::activation`]'s relu): applied to each 32 × 32 block of C right after the tiles store
/// it, while it is in L1, instead of another pass over C.
#[allow(clippy::too_many_arguments)]
pub fn matmul_init_then_bf16(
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
    require_amx();
    if let ASrc::Cat(blocks) = a {
        debug_assert_eq!(blocks.iter().map(|&(_, kj)| kj).sum::<usize>(), k);
    }
    if let Init::Bias(bias) = init {
        assert_eq!(
            bias.len(),
            n,
            "matmul_init_bf16: bias has {} entries, expected {n}",
            bias.len()
        );
    }
    kernel::run(&[a], b, sb, &mut [c], m, n, k, init, relu);
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod kernel {
    use super::*;
    use crate::cpu::activation::relu_f32;
    use crate::cpu::{each_chunk, scratch};
    use rayon::prelude::*;
    use std::arch::asm;

    /// How [`block`] starts its accumulator tiles.
    #[derive(Clone, Copy)]
    enum Start {
        Zero,
        /// From C.
        Load,
        /// From 32 bias values (every row the same).
        Bias(*const f32),
    }

    /// palette 1; tiles 0–7 all 16 rows × 64 bytes (C: 16 × 16 f32, A: 16 × 32 bf16,
    /// B: 16 pairs × 16 columns).
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    const CONFIG: TileConfig = {
        let mut c = [0u8; 64];
        c[0] = 1;
        let mut t = 0;
        while t < 8 {
            c[16 + 2 * t] = 64;
            c[48 + t] = 16;
            t += 1;
        }
        TileConfig(c)
    };

    /// Convert a contiguous run: 32 values per `vcvtne2ps2bf16` (AVX512-BF16 rounds exactly as
    /// [`bf16_bits`]: nearest even, NaN quieted, subnormals flushed), the tail through
    /// [`bf16_bits`].
    ///
    /// # Safety
    /// The CPU has AVX512-BF16 (`available` checks).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    pub(super) unsafe fn convert(src: &[f32], dst: &mut [u16]) {
        use std::arch::x86_64::*;
        let len = src.len().min(dst.len());
        let whole = len / 32 * 32;
        for (d, s) in dst[..whole]
            .chunks_exact_mut(32)
            .zip(src[..whole].chunks_exact(32))
        {
            let lo = _mm512_loadu_ps(s.as_ptr());
            let hi = _mm512_loadu_ps(s.as_ptr().add(16));
            // Element i of the result is bf16(lo[i]) for i < 16, bf16(hi[i − 16]) above.
            let r = _mm512_cvtne2ps_pbh(hi, lo);
            _mm512_storeu_si512(
                d.as_mut_ptr().cast(),
                std::mem::transmute::<__m512bh, __m512i>(r),
            );
        }
        for (d, &s) in dst[whole..len].iter_mut().zip(&src[whole..len]) {
            *d = bf16_bits(s);
        }
    }

    // The packers are compiled for AVX-512 with BF16 (every AMX CPU has them; `available`
    // checks): their conversions use `vcvtne2ps2bf16` ([`convert`], [`vnni_pairs`]).

    /// B [k, n] into VNNI tiles, one u32 per (k-pair, column): bf16(B[2p, j]) in the low half,
    /// bf16(B[2p + 1, j]) in the high half; pair p, column j of tile (kb, nb) at word
    /// (p % 16)·16 + j % 16, tiles ordered kb-major (the `nbn` column tiles of one k block side
    /// by side), so each task packs whole rows of B: a long-k B (the weight gradients' x) is read
    /// once, in order.
    fn pack_b(b: &[f32], sb: Strides, n: usize, k: usize, nbn: usize, bp: &mut [u32], par: bool) {
        let fill = |(kb, t): (usize, &mut [u32])| {
            // SAFETY: AVX-512 is present wherever this runs (`available`).
            unsafe { pack_b_kblock(b, sb, n, k, kb, t) }
        };
        each_chunk(par, bp, nbn * B_TILE / 2, fill);
    }

    /// The column tiles of B's k block `kb` (rows 32·kb .. 32·kb + 32) into `t`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    unsafe fn pack_b_kblock(b: &[f32], sb: Strides, n: usize, k: usize, kb: usize, t: &mut [u32]) {
        let (k0, kv) = (kb * KB, (k - kb * KB).min(KB));
        // Zero padding: k past the end, columns past n (the tiles cover whole 32-column pairs).
        if kv < KB || t.len() / (B_TILE / 2) * 16 > n {
            t.fill(0);
        }
        let pair = |lo: f32, hi: f32| bf16_bits(lo) as u32 | (bf16_bits(hi) as u32) << 16;
        // The word of pair q of this block (k = k0 + 2q, k0 + 2q + 1) and column j.
        let at = |q: usize, j: usize| (j / 16) * (B_TILE / 2) + q * 16 + j % 16;
        if sb.cs == 1 {
            use std::arch::x86_64::*;
            // Rows k0 + 2q and k0 + 2q + 1 side by side: 16 contiguous words per pair and
            // column tile, a whole tile's through `vnni_pairs`.
            let whole = n / 16 * 16;
            for q in 0..kv.div_ceil(2) {
                let r0 = &b[(k0 + 2 * q) * sb.rs..][..n];
                let r1 = (2 * q + 1 < kv).then(|| &b[(k0 + 2 * q + 1) * sb.rs..][..n]);
                match r1 {
                    Some(r1) => {
                        for j0 in (0..whole).step_by(16) {
                            let v = vnni_pairs(&r0[j0..], &r1[j0..]);
                            _mm512_storeu_si512(t[at(q, j0)..][..16].as_mut_ptr().cast(), v);
                        }
                        for j in whole..n {
                            t[at(q, j)] = pair(r0[j], r1[j]);
                        }
                    }
                    None => {
                        for j in 0..n {
                            t[at(q, j)] = pair(r0[j], 0.0);
                        }
                    }
                }
            }
        } else if sb.rs == 1 && kv == KB {
            use std::arch::x86_64::*;
            // B transposed (the forward's Wᵀ): column j's 32 k of this block are contiguous, and
            // as bf16s side by side they are its 16 pair words in order. 16 columns' words form
            // a 16 × 16 matrix [column][pair], transposed in registers into the tile's
            // [pair][column]; the columns past the last whole 16 go word by word.
            let whole = n / 16 * 16;
            for j0 in (0..whole).step_by(16) {
                let mut w = [_mm512_setzero_si512(); 16];
                for (jj, wj) in w.iter_mut().enumerate() {
                    let col = &b[(j0 + jj) * sb.cs + k0..][..KB];
                    let lo = _mm512_loadu_ps(col.as_ptr());
                    let hi = _mm512_loadu_ps(col.as_ptr().add(16));
                    // u16 i is bf16(col[i]): pair word q holds k 2q low and 2q + 1 high.
                    *wj = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo));
                }
                crate::cpu::simd::transpose16(&mut w);
                let tile = t[(j0 / 16) * (B_TILE / 2)..][..B_TILE / 2].as_mut_ptr();
                for (q, wq) in w.iter().enumerate() {
                    _mm512_storeu_si512(tile.add(q * 16).cast(), *wq);
                }
            }
            for j in whole..n {
                let col = &b[j * sb.cs + k0..][..KB];
                for q in 0..KB / 2 {
                    t[at(q, j)] = pair(col[2 * q], col[2 * q + 1]);
                }
            }
        } else {
            for j in 0..n {
                let col = j * sb.cs;
                for q in 0..kv.div_ceil(2) {
                    let lo = b[col + (k0 + 2 * q) * sb.rs];
                    let hi = if 2 * q + 1 < kv {
                        b[col + (k0 + 2 * q + 1) * sb.rs]
                    } else {
                        0.0
                    };
                    t[at(q, j)] = pair(lo, hi);
                }
            }
        }
    }

    /// Rows i0 .. i0 + mv of A into k blocks of 32 rows × 32 k (row stride 32 words).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    unsafe fn pack_a(a: &[f32], sa: Strides, i0: usize, mv: usize, k: usize, ap: &mut [u16]) {
        if sa.rs == 1 && sa.cs != 1 {
            // A transposed (dW's dyᵀ): block by block, each padding itself.
            for (kb, blk) in ap.chunks_exact_mut(A_BLOCK).enumerate() {
                pack_a_transposed_one(a, sa.cs, i0, mv, k, kb, blk);
            }
            return;
        }
        if mv < MR || !k.is_multiple_of(KB) {
            ap.fill(0);
        }
        if sa.cs == 1 {
            for r in 0..mv {
                let row = &a[(i0 + r) * sa.rs..][..k];
                for (kb, src) in row.chunks(KB).enumerate() {
                    convert(src, &mut ap[kb * A_BLOCK + r * KB..][..src.len()]);
                }
            }
        } else {
            for kk in 0..k {
                let base = kk * sa.cs + i0 * sa.rs;
                let blk = (kk / KB) * A_BLOCK + kk % KB;
                for r in 0..mv {
                    ap[blk + r * KB] = bf16_bits(a[base + r * sa.rs]);
                }
            }
        }
    }

    /// Block `kb` (k 32·kb .. 32·kb + 32) of the panel at rows i0 .. i0 + mv of a transposed A
    /// (A[i, kk] at `a[kk·ld + i]`) into `blk`, the layout of [`pack_a`]: a whole block through
    /// [`pack_a_transposed_block`]; an edge block (mv < 32 or k past the end, both zero) one k at
    /// a time, the panel's rows of one k contiguous, converted together and scattered down the
    /// block's rows.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    unsafe fn pack_a_transposed_one(
        a: &[f32],
        ld: usize,
        i0: usize,
        mv: usize,
        k: usize,
        kb: usize,
        blk: &mut [u16],
    ) {
        let (k0, kv) = (kb * KB, (k - kb * KB).min(KB));
        if mv == MR && kv == KB {
            pack_a_transposed_block(a, ld, i0, k0, blk);
            return;
        }
        blk.fill(0);
        let mut h = [0u16; MR];
        for kk in 0..kv {
            convert(&a[(k0 + kk) * ld + i0..][..mv], &mut h[..mv]);
            for (r, &v) in h[..mv].iter().enumerate() {
                blk[r * KB + kk] = v;
            }
        }
    }

    /// One whole 32 × 32 block of a transposed A (A[i, kk] at `a[kk·ld + i]`): rows i0 .. i0 + 32,
    /// k kk0 .. kk0 + 32, into `blk` (row r's 32 k at r·32). Each pair of k rows converts in one
    /// `vcvtne2ps2bf16` per 16 values and interleaves (`vpermw`) into u32 words (k = 2q low,
    /// 2q + 1 high, as the block's rows hold them); the two 16 × 16 word matrices (panel rows
    /// 0–15 and 16–31) are then transposed in registers, so each block row is one store.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    unsafe fn pack_a_transposed_block(
        a: &[f32],
        ld: usize,
        i0: usize,
        kk0: usize,
        blk: &mut [u16],
    ) {
        use std::arch::x86_64::*;
        let mut lo = [_mm512_setzero_si512(); 16];
        let mut hi = [_mm512_setzero_si512(); 16];
        for q in 0..16 {
            let x0 = &a[(kk0 + 2 * q) * ld + i0..][..MR];
            let x1 = &a[(kk0 + 2 * q + 1) * ld + i0..][..MR];
            lo[q] = vnni_pairs(&x0[..16], &x1[..16]);
            hi[q] = vnni_pairs(&x0[16..], &x1[16..]);
        }
        crate::cpu::simd::transpose16(&mut lo);
        crate::cpu::simd::transpose16(&mut hi);
        let out = blk[..A_BLOCK].as_mut_ptr().cast::<__m512i>();
        for r in 0..16 {
            _mm512_storeu_si512(out.add(r), lo[r]);
            _mm512_storeu_si512(out.add(16 + r), hi[r]);
        }
    }

    /// Word j = bf16(lo[j]) | bf16(hi[j]) << 16 for j < 16 (a VNNI pair of k rows): both rows in
    /// one `vcvtne2ps2bf16` (lo's 16 values in the low half), the halves interleaved by `vpermw`.
    ///
    /// # Safety
    /// The CPU has AVX512-BF16 and AVX512BW; `lo` and `hi` hold at least 16 values.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    unsafe fn vnni_pairs(lo: &[f32], hi: &[f32]) -> std::arch::x86_64::__m512i {
        use std::arch::x86_64::*;
        /// Output u16 w takes input u16 (w odd: 16 + w / 2; w even: w / 2).
        const INTERLEAVE: [u16; 32] = {
            let mut idx = [0u16; 32];
            let mut w = 0;
            while w < 32 {
                idx[w] = ((w % 2) * 16 + w / 2) as u16;
                w += 1;
            }
            idx
        };
        assert!(
            lo.len() >= 16 && hi.len() >= 16,
            "vnni_pairs: 16 values per row"
        );
        let both = _mm512_cvtne2ps_pbh(_mm512_loadu_ps(hi.as_ptr()), _mm512_loadu_ps(lo.as_ptr()));
        let idx = _mm512_loadu_si512(INTERLEAVE.as_ptr().cast());
        _mm512_permutexvar_epi16(idx, std::mem::transmute::<__m512bh, __m512i>(both))
    }

    /// Rows i0 .. i0 + mv of the concatenation of row-major `blocks` ([m, k_j], k_j; Σk_j = k)
    /// into the layout of [`pack_a`]: each block's row segment is converted in place, split at
    /// the 32-k block edges (whole 32-runs where the widths are multiples of 32).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512bf16")]
    unsafe fn pack_a_cat(
        blocks: &[(&[f32], usize)],
        i0: usize,
        mv: usize,
        k: usize,
        ap: &mut [u16],
    ) {
        if mv < MR || !k.is_multiple_of(KB) {
            ap.fill(0);
        }
        for r in 0..mv {
            let mut k0 = 0;
            for &(x, kj) in blocks {
                let row = &x[(i0 + r) * kj..][..kj];
                let mut done = 0;
                while done < kj {
                    let kk = k0 + done;
                    let len = (KB - kk % KB).min(kj - done);
                    let at = (kk / KB) * A_BLOCK + r * KB + kk % KB;
                    convert(&row[done..done + len], &mut ap[at..][..len]);
                    done += len;
                }
                k0 += kj;
            }
        }
    }

    /// 32 × 32 of C for one panel and one pair of B tile columns, at `c` with row stride
    /// `ldc` floats: C = start + A·B over the k blocks, the start 0, C itself (read by the tile
    /// unit) or the 32 bias values at `bias` in every row (`Start::Bias`), C written by the tile
    /// unit.
    ///
    /// # Safety
    /// The tile configuration is loaded on this thread; `ap` points at the first of `kbn` A
    /// blocks, `astep` u16 words apart, `b0` and `b1` at the first of `kbn` B tiles each, `bstep`
    /// words apart; `c` covers 32 rows of 32 floats at stride `ldc`.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn block(
        ap: *const u16,
        astep: usize,
        b0: *const u16,
        b1: *const u16,
        bstep: usize,
        kbn: usize,
        c: *mut f32,
        ldc: usize,
        start: Start,
    ) {
        let (c1, c2, c3, s) = (c.add(16), c.add(16 * ldc), c.add(16 * ldc + 16), ldc * 4);
        match start {
            Start::Load => asm!(
                "tileloadd tmm0, [{c0} + {s}]",
                "tileloadd tmm1, [{c1} + {s}]",
                "tileloadd tmm2, [{c2} + {s}]",
                "tileloadd tmm3, [{c3} + {s}]",
                c0 = in(reg) c, c1 = in(reg) c1, c2 = in(reg) c2, c3 = in(reg) c3, s = in(reg) s,
                options(nostack, readonly)
            ),
            Start::Zero => asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem)
            ),
            // Row stride 0: each of a tile's 16 rows loads the same 16 bias values.
            Start::Bias(bias) => asm!(
                "tileloadd tmm0, [{b0} + {z}]",
                "tileloadd tmm1, [{b1} + {z}]",
                "tileloadd tmm2, [{b0} + {z}]",
                "tileloadd tmm3, [{b1} + {z}]",
                b0 = in(reg) bias, b1 = in(reg) bias.add(16), z = in(reg) 0usize,
                options(nostack, readonly)
            ),
        }
        for kb in 0..kbn {
            let a = ap.add(kb * astep);
            asm!(
                "tileloadd tmm4, [{a0} + {s}]",
                "tileloadd tmm5, [{a1} + {s}]",
                "tileloadd tmm6, [{b0} + {s}]",
                "tileloadd tmm7, [{b1} + {s}]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a,
                a1 = in(reg) a.add(16 * KB),
                b0 = in(reg) b0.add(kb * bstep),
                b1 = in(reg) b1.add(kb * bstep),
                s = in(reg) 64usize,
                options(nostack, readonly)
            );
        }
        asm!(
            "tilestored [{c0} + {s}], tmm0",
            "tilestored [{c1} + {s}], tmm1",
            "tilestored [{c2} + {s}], tmm2",
            "tilestored [{c3} + {s}], tmm3",
            c0 = in(reg) c, c1 = in(reg) c1, c2 = in(reg) c2, c3 = in(reg) c3, s = in(reg) s,
            options(nostack)
        );
    }

    /// C_j = init + A_j·B for each A_j of `as_` and C_j of `cs`, B packed once for all of them:
    /// one product, or the weight gradients of one input's projections (dW_j += dy_jᵀ x, B = x).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run(
        as_: &[ASrc],
        b: &[f32],
        sb: Strides,
        cs: &mut [&mut [f32]],
        m: usize,
        n: usize,
        k: usize,
        init: Init,
        relu: bool,
    ) {
        let kbn = k.div_ceil(KB);
        let nbn = n.div_ceil(NR) * 2;
        // Small problems: threads cost more than they save (as the f32 path).
        let par = 2 * m * n * k >= 1 << 20;
        // Packed B and each thread's A panel live in thread-local buffers that only grow:
        // fresh allocations of this size are fresh pages (the kernel zeroes them) every call.
        // The packers write every word they use (padding included).
        scratch(&B_PACKED, |bp| {
            let bp = aligned(bp, nbn * kbn * B_TILE / 2);
            pack_b(b, sb, n, k, nbn, bp, par);
            let bp = &*bp;
            for (&a, c) in as_.iter().zip(cs.iter_mut()) {
                product(a, bp, c, m, n, k, init, relu, par);
            }
        });
    }

    /// [`super::pack_bf16`]: B packed into its own buffer, aligned as the thread-local one.
    pub(super) fn pack(b: &[f32], sb: Strides, k: usize, n: usize) -> PackedB {
        let (kbn, nbn) = (k.div_ceil(KB), n.div_ceil(NR) * 2);
        let mut words = Vec::new();
        let tiles = aligned(&mut words, nbn * kbn * B_TILE / 2);
        pack_b(b, sb, n, k, nbn, tiles, false);
        let skip = words.as_ptr().align_offset(64);
        PackedB { words, skip, k, n }
    }

    /// [`super::matmul_packed_bf16`]: [`product`] on this thread.
    pub(super) fn run_packed(a: ASrc, b: &PackedB, init: Init, c: &mut [f32], m: usize) {
        product(a, b.tiles(), c, m, b.n, b.k, init, false, false);
    }

    /// C = init + A·B against B packed by [`pack_b`] into `bp`: the long-k path for a transposed
    /// A with a long k, else the panels.
    #[allow(clippy::too_many_arguments)]
    fn product(
        a: ASrc,
        bp: &[u32],
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        init: Init,
        relu: bool,
        par: bool,
    ) {
        let kbn = k.div_ceil(KB);
        let nbn = n.div_ceil(NR) * 2;
        if let ASrc::Strided(a, sa) = a {
            if sa.rs == 1 && sa.cs != 1 && kbn > KC {
                long_k(a, sa.cs, bp, c, m, n, k, nbn, init, relu, par);
                return;
            }
        }
        // The bias padded to whole 32-column blocks (the tiles load 32 at a time).
        let bias: Option<Vec<f32>> = match init {
            Init::Bias(b) => {
                let mut v = vec![0.0; nbn / 2 * NR];
                v[..n].copy_from_slice(&b[..n]);
                Some(v)
            }
            _ => None,
        };
        let out = Out {
            bp,
            c: CPtr(c[..m * n].as_mut_ptr()),
            n,
            nbn,
            accumulate: matches!(init, Init::Accumulate),
            bias: bias.as_deref(),
            relu,
        };
        panels(a, &[out], m, k, kbn, par);
    }

    /// C_j = A·B_j (written) for every B_j of `bs` [k, n] at `sb`: each of A's panels is packed
    /// once for all of them (the projections of one input: q, k, v). A is not transposed with a
    /// long k (that is [`long_k`]'s case, never a projection's).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run_many(
        a: &[f32],
        sa: Strides,
        bs: &[&[f32]],
        sb: Strides,
        cs: &mut [&mut [f32]],
        m: usize,
        n: usize,
        k: usize,
    ) {
        let kbn = k.div_ceil(KB);
        let nbn = n.div_ceil(NR) * 2;
        let par = 2 * m * n * k * bs.len() >= 1 << 20;
        let size = nbn * kbn * B_TILE / 2;
        scratch(&B_PACKED, |bp| {
            let bp = aligned(bp, size * bs.len());
            for (b, dst) in bs.iter().zip(bp.chunks_exact_mut(size)) {
                pack_b(b, sb, n, k, nbn, dst, par);
            }
            let bp = &*bp;
            let outs: Vec<Out> = cs
                .iter_mut()
                .zip(bp.chunks_exact(size))
                .map(|(c, bp)| Out {
                    bp,
                    c: CPtr(c[..m * n].as_mut_ptr()),
                    n,
                    nbn,
                    accumulate: false,
                    bias: None,
                    relu: false,
                })
                .collect();
            panels(ASrc::Strided(a, sa), &outs, m, k, kbn, par);
        });
    }

    thread_local! {
        static B_PACKED: std::cell::RefCell<Vec<u32>> = const { std::cell::RefCell::new(Vec::new()) };
        static A_PANEL: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
        static A_WHOLE: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
        static PARTIAL: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }

    /// k blocks per chunk of [`long_k`] (1 024 k): a chunk's A and B tiles stay in L2 while all
    /// of C's blocks use them.
    const KC: usize = 32;

    /// A transposed with a long k (the weight gradients: A = dyᵀ, k = the row count): the whole
    /// of A is packed first, a k block per task (its rows of dy read once, in order; blocks
    /// kb-major), then each task multiplies one 32-row panel over one chunk of [`KC`] k blocks
    /// into that chunk's partial C, and C = start + the partials summed in chunk order. The
    /// chunks are fixed by k, not by the thread count, so the result does not depend on it.
    #[allow(clippy::too_many_arguments)]
    fn long_k(
        a: &[f32],
        ld: usize,
        bp: &[u32],
        c: &mut [f32],
        m: usize,
        n: usize,
        k: usize,
        nbn: usize,
        init: Init,
        relu: bool,
        par: bool,
    ) {
        let kbn = k.div_ceil(KB);
        let np = m.div_ceil(MR);
        let nch = kbn.div_ceil(KC);
        // A partial C has whole panels (np·32 rows) of n columns.
        let pl = np * MR * n;
        scratch(&A_WHOLE, |ap| {
            let ap = aligned(ap, kbn * np * A_BLOCK);
            // k block kb of every panel (panel p's block at p·A_BLOCK).
            let pack = |(kb, dst): (usize, &mut [u16])| {
                for (p, blk) in dst.chunks_exact_mut(A_BLOCK).enumerate() {
                    let mv = (m - p * MR).min(MR);
                    // SAFETY: AVX-512 is present wherever this runs (`available`).
                    unsafe { pack_a_transposed_one(a, ld, p * MR, mv, k, kb, blk) }
                }
            };
            each_chunk(par, ap, np * A_BLOCK, pack);
            let ap = &*ap;
            scratch(&PARTIAL, |part| {
                let part = aligned(part, nch * pl);
                let task = |(t, cc): (usize, &mut [f32])| {
                    let (ch, p) = (t / np, t % np);
                    let kb0 = ch * KC;
                    let kbc = (kbn - kb0).min(KC);
                    let mut tmp = EdgeTile([0.0; MR * NR]);
                    // SAFETY: as in `panels`; the A blocks of panel p from k block kb0 on are
                    // np·A_BLOCK words apart, the B tiles nbn·B_TILE; cc is this panel's 32 rows
                    // of the chunk's partial C.
                    unsafe {
                        asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
                        let a0 = ap.as_ptr().add((kb0 * np + p) * A_BLOCK);
                        let (astep, bstep) = (np * A_BLOCK, nbn * B_TILE);
                        for jp in 0..nbn / 2 {
                            let b0 = bp.as_ptr().cast::<u16>().add(kb0 * bstep + 2 * jp * B_TILE);
                            let b1 = b0.add(B_TILE);
                            let j0 = jp * NR;
                            let nv = (n - j0).min(NR);
                            if nv == NR {
                                let c = cc.as_mut_ptr().add(j0);
                                block(a0, astep, b0, b1, bstep, kbc, c, n, Start::Zero);
                                continue;
                            }
                            block(
                                a0,
                                astep,
                                b0,
                                b1,
                                bstep,
                                kbc,
                                tmp.0.as_mut_ptr(),
                                NR,
                                Start::Zero,
                            );
                            for r in 0..MR {
                                cc[r * n + j0..][..nv].copy_from_slice(&tmp.0[r * NR..][..nv]);
                            }
                        }
                        asm!("tilerelease", options(nostack, nomem));
                    }
                };
                each_chunk(par, part, MR * n, task);
                let part = &*part;
                let reduce = |(rb, cr): (usize, &mut [f32])| {
                    let e0 = rb * MR * n;
                    for (e, dst) in cr.iter_mut().enumerate() {
                        let mut s = part[e0 + e];
                        for ch in 1..nch {
                            s += part[ch * pl + e0 + e];
                        }
                        let v = match init {
                            Init::Zero => s,
                            Init::Accumulate => *dst + s,
                            Init::Bias(b) => b[(e0 + e) % n] + s,
                        };
                        *dst = if relu { relu_f32(v) } else { v };
                    }
                };
                each_chunk(par, &mut c[..m * n], MR * n, reduce);
            });
        });
    }

    /// The stack tile an edge block goes through, aligned as [`aligned`] says.
    #[repr(C, align(64))]
    struct EdgeTile([f32; MR * NR]);

    /// `len` elements of `v` from its first 64-byte boundary on, `v` grown (zeros) to hold them.
    /// A tile row is 64 bytes: loaded from an address that is not a multiple of 64, each row
    /// spans two cache lines, and the tile loads run ≈ 2.5 times slower (measured here).
    fn aligned<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
        let slack = 64 / std::mem::size_of::<T>();
        if v.len() < len + slack {
            v.resize(len + slack, T::default());
        }
        let skip = v.as_ptr().align_offset(64);
        &mut v[skip..skip + len]
    }

    /// relu on a whole 32 × 32 block of C in place (row stride `ld`), just stored by the tiles.
    /// `vmaxps(x, 0)` gives its second operand for a NaN and for two zeros, so it is
    /// [`relu_f32`] lane by lane.
    ///
    /// # Safety
    /// The CPU has AVX-512F (every AMX CPU: `available` checks it); c has 32 rows of 32 floats
    /// at stride ld.
    #[target_feature(enable = "avx512f")]
    unsafe fn relu_block(c: *mut f32, ld: usize) {
        use std::arch::x86_64::*;
        let zero = _mm512_setzero_ps();
        for r in 0..MR {
            for h in 0..NR / 16 {
                let p = c.add(r * ld + 16 * h);
                _mm512_storeu_ps(p, _mm512_max_ps(_mm512_loadu_ps(p), zero));
            }
        }
    }

    /// One product of [`panels`]: its packed B (`nbn` column tiles per k block), its C [m, n]
    /// (row-major, by pointer: the panels write disjoint rows of it from rayon's threads), how C
    /// starts, and whether relu follows.
    struct Out<'a> {
        bp: &'a [u32],
        c: CPtr,
        n: usize,
        nbn: usize,
        accumulate: bool,
        bias: Option<&'a [f32]>,
        relu: bool,
    }

    /// C's first element, sent to the panel tasks.
    #[derive(Clone, Copy)]
    struct CPtr(*mut f32);
    // SAFETY: each panel task writes only its own 32 rows of C (`panels`).
    unsafe impl Send for CPtr {}
    unsafe impl Sync for CPtr {}

    /// Every 32-row panel of A, packed once, against each output's packed B (one output for a
    /// plain product; several for [`run_many`]'s projections of one input).
    #[allow(clippy::too_many_arguments)]
    fn panels(a: ASrc, outs: &[Out], m: usize, k: usize, kbn: usize, par: bool) {
        let panel = |p: usize| {
            scratch(&A_PANEL, |ap| {
                let i0 = p * MR;
                let mv = (m - i0).min(MR);
                let ap = aligned(ap, kbn * A_BLOCK);
                // SAFETY: AVX-512 is present wherever this runs (`available`).
                unsafe {
                    match a {
                        ASrc::Strided(a, sa) => pack_a(a, sa, i0, mv, k, ap),
                        ASrc::Cat(blocks) => pack_a_cat(blocks, i0, mv, k, ap),
                    }
                };
                let mut tmp = EdgeTile([0.0; MR * NR]);
                // SAFETY: the configuration is loaded before the tiles are used and released
                // after; the pointers cover kbn blocks/tiles (sizes above); this task owns rows
                // i0 .. i0 + mv of every C (the panels split the rows), a whole block's 32 rows
                // of 32 columns lie in them, an edge block goes to tmp (32 × 32).
                unsafe {
                    asm!("ldtilecfg [{}]", in(reg) &CONFIG, options(nostack, readonly));
                    for o in outs {
                        let (n, nbn) = (o.n, o.nbn);
                        let cc = std::slice::from_raw_parts_mut(o.c.0.add(i0 * n), mv * n);
                        // u16 words from one k block's tiles to the next's.
                        let bstep = nbn * B_TILE;
                        for jp in 0..nbn / 2 {
                            let b0 = o.bp.as_ptr().cast::<u16>().add(2 * jp * B_TILE);
                            let b1 = b0.add(B_TILE);
                            let j0 = jp * NR;
                            let nv = (n - j0).min(NR);
                            let fresh = match o.bias {
                                Some(b) => Start::Bias(b.as_ptr().add(j0)),
                                None => Start::Zero,
                            };
                            if mv == MR && nv == NR {
                                // A whole block: the tiles load and store C in place.
                                let c = cc.as_mut_ptr().add(j0);
                                let start = if o.accumulate { Start::Load } else { fresh };
                                block(ap.as_ptr(), A_BLOCK, b0, b1, bstep, kbn, c, n, start);
                                if o.relu {
                                    relu_block(c, n);
                                }
                                continue;
                            }
                            // An edge block: through the stack tile, then its valid part.
                            block(
                                ap.as_ptr(),
                                A_BLOCK,
                                b0,
                                b1,
                                bstep,
                                kbn,
                                tmp.0.as_mut_ptr(),
                                NR,
                                fresh,
                            );
                            for r in 0..mv {
                                let dst = &mut cc[r * n + j0..][..nv];
                                let src = &tmp.0[r * NR..][..nv];
                                if o.accumulate {
                                    dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
                                } else {
                                    dst.copy_from_slice(src);
                                }
                                if o.relu {
                                    dst.iter_mut().for_each(|d| *d = relu_f32(*d));
                                }
                            }
                        }
                    }
                    asm!("tilerelease", options(nostack, nomem));
                }
            })
        };
        let np = m.div_ceil(MR);
        if par {
            (0..np).into_par_iter().for_each(panel);
        } else {
            (0..np).for_each(panel);
        }
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
mod kernel {
    use super::*;
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run(
        _: &[ASrc],
        _: &[f32],
        _: Strides,
        _: &mut [&mut [f32]],
        _: usize,
        _: usize,
        _: usize,
        _: Init,
        _: bool,
    ) {
        unreachable!("matmul_bf16 checks `available()` first")
    }
    #[allow(clippy::too_many_arguments)]
    pub(super) fn run_many(
        _: &[f32],
        _: Strides,
        _: &[&[f32]],
        _: Strides,
        _: &mut [&mut [f32]],
        _: usize,
        _: usize,
        _: usize,
    ) {
        unreachable!("matmul_many_bf16 checks `available()` first")
    }
    pub(super) fn pack(_: &[f32], _: Strides, _: usize, _: usize) -> PackedB {
        unreachable!("pack_bf16 checks `available()` first")
    }
    pub(super) fn run_packed(_: ASrc, _: &PackedB, _: Init, _: &mut [f32], _: usize) {
        unreachable!("matmul_packed_bf16 checks `available()` first")
    }
}
