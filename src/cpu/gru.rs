//! GRU cell, PyTorch GRUCell equations (DESIGN §2). Twin of `shaders/gru.wgsl` (`gpu::gru`).
//!
//! Shapes: x [B, I], h [B, D], W_ih [3D, I], W_hh [3D, D], b_ih [3D], b_hh [3D] (gate blocks
//! r | z | n, PyTorch layout), h' [B, D]:
//!   gi = x W_ihᵀ + b_ih,  gh = h W_hhᵀ + b_hh                       [B, 3D]  (`cpu::linear`)
//!   r = σ(gi_r + gh_r);  z = σ(gi_z + gh_z);  n = tanh(gi_n + r ⊙ gh_n);  h' = (1 − z) ⊙ n + z ⊙ h
//! Saved for the backward: `saved` [B, 4D], each row r | z | n | gh_n (same layout as the GPU).
//! Activation gradients (dx, dh) are written (`=`), parameter gradients accumulated (`+=`).
//!
//! The `_naive` functions are plain loops generic over [`Real`] (the f64 gradient check runs
//! them); the f32 functions the backend runs use the GEMM and one fused row-parallel pass.

use rayon::prelude::*;

use super::{linear, Real, ROW_CHUNK};

fn sigmoid<R: Real>(v: R) -> R {
    R::one() / (R::one() + (-v).exp())
}

// ------------------------------------------------------------------------------ f32 fast math
//
// Branch-free f32 exp / sigmoid / tanh for the fast cell: libm's `expf`/`tanhf` are scalar calls
// that made the gate pass cost as much as the two GEMMs (B = 40 960, D = 128, release: ~175 ms on
// one thread with libm, 16 ms on two with these); these inline into the row loop, which then
// vectorises (AVX-512 or AVX2 where the CPU has it, see `cell_forward_biased`). Cephes-style
// range reduction and minimax polynomials; the test `gru_fast_math_matches_f64` bounds their
// error (≤ 3 ulp for exp, ≤ 4 for tanh; measured ≤ 1.2 ulp on its sweep).

/// e^x in f32 (within 1 ulp on the test sweep). Inputs are clamped to [−87.3, 88.3], where e^x is a normal f32.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.3, 88.3);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let er = p * r * r + r + 1.0;
    // 2ⁿ from the integer in t's mantissa: (n + 127) << 23.
    let bits = t.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127) << 23;
    er * f32::from_bits(bits)
}

/// σ(x) = 1 / (1 + e^−x) in f32.
#[inline(always)]
pub fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// tanh(x) in f32 (within 1 ulp on the test sweep): an odd polynomial for |x| < 0.625, 1 − 2/(e^{2|x|} + 1) beyond.
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let small =
        ((((-5.704_988_7e-3 * z + 2.063_909e-2) * z - 5.373_971_6e-2) * z + 1.333_144_2e-1) * z
            - 3.333_328e-1)
            * z
            * x
            + x;
    let big = (1.0 - 2.0 / (exp_f32(2.0 * a) + 1.0)).copysign(x);
    if a < 0.625 {
        small
    } else {
        big
    }
}

/// Scratch for the f32 path: gi = x W_ihᵀ and gh = h W_hhᵀ [B, 3D] in the forward (without the
/// biases, which the cell pass adds), dgi and dgh in the backward.
/// Grows on demand, so one `Scratch` kept across steps allocates only once.
#[derive(Default)]
pub struct Scratch {
    pub gi: Vec<f32>,
    pub gh: Vec<f32>,
    /// The cell's direct term of dh [B, D] when the caller does not want dh ([`backward`]
    /// with `dh = None`).
    pub dh: Vec<f32>,
}

impl Scratch {
    /// Scratch for `rows` rows of hidden size `d`.
    pub fn new(rows: usize, d: usize) -> Scratch {
        Scratch {
            gi: vec![0.0; rows * 3 * d],
            gh: vec![0.0; rows * 3 * d],
            dh: Vec::new(),
        }
    }

    /// Grow gi and gh to [rows, 3D] and, with `direct`, dh to [rows, D].
    fn grow(&mut self, rows: usize, d: usize, direct: bool) {
        let n = rows * 3 * d;
        if self.gi.len() < n {
            self.gi.resize(n, 0.0);
        }
        if self.gh.len() < n {
            self.gh.resize(n, 0.0);
        }
        if direct && self.dh.len() < rows * d {
            self.dh.resize(rows * d, 0.0);
        }
    }
}

// ------------------------------------------------------------------------------ the cell

/// One row of the cell forward: gi, gh [3D], h [D] → h_out [D], saved [4D] = r | z | n | gh_n.
#[inline]
fn cell_forward_row<R: Real>(gi: &[R], gh: &[R], h: &[R], h_out: &mut [R], saved: &mut [R]) {
    let d = h.len();
    // Fixed-length views (all of length D) so the loop carries no bounds checks.
    let (gi_r, gi_z, gi_n) = (&gi[..d], &gi[d..2 * d], &gi[2 * d..3 * d]);
    let (gh_r, gh_z, gh_n) = (&gh[..d], &gh[d..2 * d], &gh[2 * d..3 * d]);
    let h_out = &mut h_out[..d];
    let (sr, rest) = saved[..4 * d].split_at_mut(d);
    let (sz, rest) = rest.split_at_mut(d);
    let (sn, sg) = rest.split_at_mut(d);
    for j in 0..d {
        let r = sigmoid(gi_r[j] + gh_r[j]);
        let z = sigmoid(gi_z[j] + gh_z[j]);
        let n = (gi_n[j] + r * gh_n[j]).tanh();
        h_out[j] = (R::one() - z) * n + z * h[j];
        sr[j] = r;
        sz[j] = z;
        sn[j] = n;
        sg[j] = gh_n[j];
    }
}

/// [`cell_forward_row`] for the f32 fast path, with the inline exp/σ/tanh.
#[inline(always)]
fn cell_forward_row_f32(
    gi: &[f32],
    gh: &[f32],
    (bi, bh): (&[f32], &[f32]),
    h: &[f32],
    h_out: &mut [f32],
    saved: &mut [f32],
) {
    let d = h.len();
    let (gi_r, gi_z, gi_n) = (&gi[..d], &gi[d..2 * d], &gi[2 * d..3 * d]);
    let (gh_r, gh_z, gh_n) = (&gh[..d], &gh[d..2 * d], &gh[2 * d..3 * d]);
    let (bi_r, bi_z, bi_n) = (&bi[..d], &bi[d..2 * d], &bi[2 * d..3 * d]);
    let (bh_r, bh_z, bh_n) = (&bh[..d], &bh[d..2 * d], &bh[2 * d..3 * d]);
    let h_out = &mut h_out[..d];
    let (sr, rest) = saved[..4 * d].split_at_mut(d);
    let (sz, rest) = rest.split_at_mut(d);
    let (sn, sg) = rest.split_at_mut(d);
    for j in 0..d {
        let r = sigmoid_f32((gi_r[j] + bi_r[j]) + (gh_r[j] + bh_r[j]));
        let z = sigmoid_f32((gi_z[j] + bi_z[j]) + (gh_z[j] + bh_z[j]));
        let ghn = gh_n[j] + bh_n[j];
        let n = tanh_f32((gi_n[j] + bi_n[j]) + r * ghn);
        h_out[j] = (1.0 - z) * n + z * h[j];
        sr[j] = r;
        sz[j] = z;
        sn[j] = n;
        sg[j] = ghn;
    }
}

/// A block of rows of the fast cell forward (gi, gh [rows, 3D], h, h_out [rows, D],
/// saved [rows, 4D]).
#[inline(always)]
fn cell_forward_rows_f32(
    gi: &[f32],
    gh: &[f32],
    b: (&[f32], &[f32]),
    h: &[f32],
    h_out: &mut [f32],
    saved: &mut [f32],
    d: usize,
) {
    for ((((ho, sv), gi), gh), h) in h_out
        .chunks_exact_mut(d)
        .zip(saved.chunks_exact_mut(4 * d))
        .zip(gi.chunks_exact(3 * d))
        .zip(gh.chunks_exact(3 * d))
        .zip(h.chunks_exact(d))
    {
        cell_forward_row_f32(gi, gh, b, h, ho, sv);
    }
}

/// One row of the cell backward (forward lines inverted):
///   h' = (1 − z) ⊙ n + z ⊙ h   →  dn = dh'(1 − z),  dz = dh'(h − n),  dh = dh' z
///   n  = tanh(gi_n + r ⊙ gh_n) →  da_n = dn(1 − n²);  dgi_n = da_n;  dgh_n = da_n r;  dr = da_n gh_n
///   z  = σ(gi_z + gh_z)        →  dgi_z = dgh_z = dz z(1 − z)
///   r  = σ(gi_r + gh_r)        →  dgi_r = dgh_r = dr r(1 − r)
#[inline]
fn cell_backward_row<R: Real>(
    saved: &[R],
    h: &[R],
    dh_out: &[R],
    dgi: &mut [R],
    dgh: &mut [R],
    dh: &mut [R],
) {
    let d = h.len();
    let one = R::one();
    let (sr, sz, sn, sg) = (
        &saved[..d],
        &saved[d..2 * d],
        &saved[2 * d..3 * d],
        &saved[3 * d..4 * d],
    );
    let dh_out = &dh_out[..d];
    let dh = &mut dh[..d];
    let (dgi_r, rest) = dgi[..3 * d].split_at_mut(d);
    let (dgi_z, dgi_n) = rest.split_at_mut(d);
    let (dgh_r, rest) = dgh[..3 * d].split_at_mut(d);
    let (dgh_z, dgh_n) = rest.split_at_mut(d);
    for j in 0..d {
        let (r, z, n) = (sr[j], sz[j], sn[j]);
        let dho = dh_out[j];
        let dn = dho * (one - z);
        let dz = dho * (h[j] - n);
        let da_n = dn * (one - n * n);
        let dr = da_n * sg[j];
        let da_r = dr * r * (one - r);
        let da_z = dz * z * (one - z);
        dgi_r[j] = da_r;
        dgi_z[j] = da_z;
        dgi_n[j] = da_n;
        dgh_r[j] = da_r;
        dgh_z[j] = da_z;
        dgh_n[j] = da_n * r;
        dh[j] = dho * z;
    }
}

/// Reference cell forward: gi [B, 3D], gh [B, 3D], h [B, D] → h_out [B, D],
/// saved [B, 4D] = r | z | n | gh_n (both written). Plain loop over rows.
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_forward_naive<R: Real>(
    gi: &[R],
    gh: &[R],
    h: &[R],
    h_out: &mut [R],
    saved: &mut [R],
    rows: usize,
    d: usize,
) {
    for b in 0..rows {
        cell_forward_row(
            &gi[b * 3 * d..(b + 1) * 3 * d],
            &gh[b * 3 * d..(b + 1) * 3 * d],
            &h[b * d..(b + 1) * d],
            &mut h_out[b * d..(b + 1) * d],
            &mut saved[b * 4 * d..(b + 1) * 4 * d],
        );
    }
}

/// Reference cell backward: saved [B, 4D], h [B, D], dh_out [B, D] → dgi [B, 3D], dgh [B, 3D],
/// dh [B, D] = dh' ⊙ z (the direct part only). All written.
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_backward_naive<R: Real>(
    saved: &[R],
    h: &[R],
    dh_out: &[R],
    dgi: &mut [R],
    dgh: &mut [R],
    dh: &mut [R],
    rows: usize,
    d: usize,
) {
    for b in 0..rows {
        cell_backward_row(
            &saved[b * 4 * d..(b + 1) * 4 * d],
            &h[b * d..(b + 1) * d],
            &dh_out[b * d..(b + 1) * d],
            &mut dgi[b * 3 * d..(b + 1) * 3 * d],
            &mut dgh[b * 3 * d..(b + 1) * 3 * d],
            &mut dh[b * d..(b + 1) * d],
        );
    }
}

/// Fast f32 cell forward, same contract as [`gru_cell_forward_naive`]: one fused pass, rows in
/// parallel in blocks of [`ROW_CHUNK`], with the inline [`exp_f32`]/[`sigmoid_f32`]/[`tanh_f32`]
/// (vectorised; AVX2 where available) in place of libm.
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_forward(
    gi: &[f32],
    gh: &[f32],
    h: &[f32],
    h_out: &mut [f32],
    saved: &mut [f32],
    rows: usize,
    d: usize,
) {
    let zero = vec![0.0; 3 * d];
    cell_forward_biased(gi, gh, (&zero, &zero), h, h_out, saved, rows, d)
}

/// [`gru_cell_forward`] with the GEMMs' biases added in the pass: gi + b_ih and gh + b_hh
/// (`b` = (b_ih, b_hh), [3D] each), so [`forward`] runs its two GEMMs without seeding [B, 3D]
/// outputs with the biases first. `saved` holds the biased gh_n, as the unfused path does.
#[allow(clippy::too_many_arguments)]
fn cell_forward_biased(
    gi: &[f32],
    gh: &[f32],
    b: (&[f32], &[f32]),
    h: &[f32],
    h_out: &mut [f32],
    saved: &mut [f32],
    rows: usize,
    d: usize,
) {
    if rows == 0 || d == 0 {
        return;
    }
    assert!(b.0.len() >= 3 * d && b.1.len() >= 3 * d, "gru: biases [3D]");
    let c = ROW_CHUNK;
    // Read on this thread, used by the tasks on rayon's: the AVX-512 or AVX2 build of the row
    // loop where the CPU has it (the same arithmetic in each).
    let level = super::simd::level();
    h_out[..rows * d]
        .par_chunks_mut(c * d)
        .zip(saved[..rows * 4 * d].par_chunks_mut(c * 4 * d))
        .zip(gi[..rows * 3 * d].par_chunks(c * 3 * d))
        .zip(gh[..rows * 3 * d].par_chunks(c * 3 * d))
        .zip(h[..rows * d].par_chunks(c * d))
        .for_each(|((((ho, sv), gi), gh), h)| {
            super::simd::run_at(
                level,
                #[inline(always)]
                || cell_forward_rows_f32(gi, gh, b, h, ho, sv, d),
            )
        });
}

/// Fast f32 cell backward, same contract as [`gru_cell_backward_naive`]: one fused pass, rows in
/// parallel in blocks of [`ROW_CHUNK`].
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_backward(
    saved: &[f32],
    h: &[f32],
    dh_out: &[f32],
    dgi: &mut [f32],
    dgh: &mut [f32],
    dh: &mut [f32],
    rows: usize,
    d: usize,
) {
    if rows == 0 || d == 0 {
        return;
    }
    let c = ROW_CHUNK;
    dgi[..rows * 3 * d]
        .par_chunks_mut(c * 3 * d)
        .zip(dgh[..rows * 3 * d].par_chunks_mut(c * 3 * d))
        .zip(dh[..rows * d].par_chunks_mut(c * d))
        .zip(saved[..rows * 4 * d].par_chunks(c * 4 * d))
        .zip(h[..rows * d].par_chunks(c * d))
        .zip(dh_out[..rows * d].par_chunks(c * d))
        .for_each(|(((((dgi, dgh), dh), sv), h), dho)| {
            for (((((dgi, dgh), dh), sv), h), dho) in dgi
                .chunks_exact_mut(3 * d)
                .zip(dgh.chunks_exact_mut(3 * d))
                .zip(dh.chunks_exact_mut(d))
                .zip(sv.chunks_exact(4 * d))
                .zip(h.chunks_exact(d))
                .zip(dho.chunks_exact(d))
            {
                cell_backward_row(sv, h, dho, dgi, dgh, dh);
            }
        });
}

// ------------------------------------------------------------------------------ the layer

/// Reference GRU forward: h_out [B, D] = GRUCell(x [B, I], h [B, D]), saved [B, 4D] (written),
/// composed from `linear::forward_naive` and [`gru_cell_forward_naive`].
#[allow(clippy::too_many_arguments)]
pub fn forward_naive<R: Real>(
    x: &[R],
    h: &[R],
    w_ih: &[R],
    w_hh: &[R],
    b_ih: &[R],
    b_hh: &[R],
    h_out: &mut [R],
    saved: &mut [R],
    rows: usize,
    din: usize,
    d: usize,
) {
    let mut gi = vec![R::zero(); rows * 3 * d];
    let mut gh = vec![R::zero(); rows * 3 * d];
    linear::forward_naive(x, w_ih, b_ih, &mut gi, rows, din, 3 * d);
    linear::forward_naive(h, w_hh, b_hh, &mut gh, rows, d, 3 * d);
    gru_cell_forward_naive(&gi, &gh, h, h_out, saved, rows, d);
}

/// Reference GRU backward of [`forward_naive`], given dh_out = ∂L/∂h' [B, D]:
///   dx [B, I]      = dgi · W_ih                      (written, when given)
///   dh [B, D]      = dh' ⊙ z + dgh · W_hh            (written, when given: DDPG drops it,
///                                                     so its [B, 3D] × [3D, D] product is
///                                                     not formed)
///   dW_ih [3D, I] += dgiᵀ · x,   db_ih [3D] += Σ_b dgi  (accumulated)
///   dW_hh [3D, D] += dghᵀ · h,   db_hh [3D] += Σ_b dgh  (accumulated)
#[allow(clippy::too_many_arguments)]
pub fn backward_naive<R: Real>(
    x: &[R],
    h: &[R],
    w_ih: &[R],
    w_hh: &[R],
    saved: &[R],
    dh_out: &[R],
    dx: Option<&mut [R]>,
    dh: Option<&mut [R]>,
    dw_ih: &mut [R],
    dw_hh: &mut [R],
    db_ih: &mut [R],
    db_hh: &mut [R],
    rows: usize,
    din: usize,
    d: usize,
) {
    let mut dgi = vec![R::zero(); rows * 3 * d];
    let mut dgh = vec![R::zero(); rows * 3 * d];
    let mut direct = vec![R::zero(); rows * d];
    gru_cell_backward_naive(saved, h, dh_out, &mut dgi, &mut dgh, &mut direct, rows, d);
    linear::backward_naive(x, w_ih, &dgi, dx, dw_ih, db_ih, rows, din, 3 * d);
    let mut dh_gh = dh.as_ref().map(|_| vec![R::zero(); rows * d]);
    linear::backward_naive(
        h,
        w_hh,
        &dgh,
        dh_gh.as_deref_mut(),
        dw_hh,
        db_hh,
        rows,
        d,
        3 * d,
    );
    if let (Some(dh), Some(dh_gh)) = (dh, dh_gh) {
        for ((a, &b), &c) in dh[..rows * d].iter_mut().zip(&direct).zip(&dh_gh) {
            *a = b + c;
        }
    }
}

/// Rows per task of the fused [`forward`] in bf16: its gi and gh ([rows, 3D] each, 192 KiB at
/// D = 128) stay in the core's L2 between the two products and the cell.
const FUSED_ROWS_BF16: usize = 128;
/// The same in f32, larger: the gemm crate packs B on every call and runs ≈ 15 % slower on
/// 128-row blocks than on the whole product, ≈ 3 % on 512 (40 960 × 128 → 384, 2 threads); the
/// two blocks are 1.5 MiB at D = 128, within the 2 MiB L2.
const FUSED_ROWS_F32: usize = 512;

thread_local! {
    /// Each thread's gi | gh of one block of [`forward`] (grown only).
    static GATES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Fast f32 GRU forward, same contract as [`forward_naive`], fused by blocks of rows in parallel
/// ([`FUSED_ROWS_BF16`], [`FUSED_ROWS_F32`]): each task multiplies its rows into gi = x W_ihᵀ and gh = h W_hhᵀ (no bias
/// seed) in a thread-local buffer, then runs the cell over them, which adds the biases. The
/// [B, 3D] products are never written out to memory and read back (at D = 128 and 40 960 rows,
/// 250 MB of traffic per call). The weights are made ready once for every block
/// ([`Prepared`](super::gemm::Prepared): packed for AMX in bf16). In bf16 every output is bit for
/// bit that of the two whole products followed by the cell; in f32 within the products'
/// rounding of it. Either way the blocks are fixed by the row count, so the result does not
/// depend on the thread count.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    x: &[f32],
    h: &[f32],
    w_ih: &[f32],
    w_hh: &[f32],
    b_ih: &[f32],
    b_hh: &[f32],
    h_out: &mut [f32],
    saved: &mut [f32],
    rows: usize,
    din: usize,
    d: usize,
) {
    fused(
        None,
        x,
        h,
        (w_ih, w_hh, b_ih, b_hh),
        h_out,
        saved,
        rows,
        din,
        d,
    );
}

/// The encoder in front of [`forward_encoded`]'s GRU: x = relu(obs W_encᵀ + b_enc).
pub struct Encoder<'a> {
    /// obs [B, O].
    pub obs: &'a [f32],
    /// W_enc [I, O] (I = the GRU's input width).
    pub w: &'a [f32],
    /// b_enc [I].
    pub b: &'a [f32],
    /// O.
    pub o: usize,
}

/// [`forward`] with the encoder layer in front, fused into the same blocks of rows: each task
/// writes its rows of x = relu(obs W_encᵀ + b_enc) into `x` [B, I] (the backward's input) and
/// multiplies them into gi while they are still in cache, so x is not read back from memory and
/// the relu is no pass of its own. The same result as `linear::forward_relu` then [`forward`]:
/// in bf16 bit for bit where O and I are above 4 (the encoder's bias starts the AMX
/// accumulators, as in the whole product; thinner layers go to `cpu::thin` unfused); in f32
/// within the encoder product's rounding (the gemm crate picks its kernel by the block's
/// shape).
#[allow(clippy::too_many_arguments)]
pub fn forward_encoded(
    enc: Encoder,
    x: &mut [f32],
    h: &[f32],
    w_ih: &[f32],
    w_hh: &[f32],
    b_ih: &[f32],
    b_hh: &[f32],
    h_out: &mut [f32],
    saved: &mut [f32],
    rows: usize,
    din: usize,
    d: usize,
) {
    assert!(
        enc.o > 0,
        "gru::forward_encoded: the observation has no columns (O = 0)"
    );
    assert!(
        enc.obs.len() >= rows * enc.o && enc.w.len() >= din * enc.o && enc.b.len() >= din,
        "gru::forward_encoded: obs [B, O], W_enc [I, O], b_enc [I]"
    );
    fused(
        Some((enc, x)),
        &[],
        h,
        (w_ih, w_hh, b_ih, b_hh),
        h_out,
        saved,
        rows,
        din,
        d,
    );
}

/// [`forward`] and [`forward_encoded`]: with `enc`, x is computed per block into its given
/// buffer (and `x` is unused).
#[allow(clippy::too_many_arguments)]
fn fused(
    enc: Option<(Encoder, &mut [f32])>,
    x: &[f32],
    h: &[f32],
    (w_ih, w_hh, b_ih, b_hh): (&[f32], &[f32], &[f32], &[f32]),
    h_out: &mut [f32],
    saved: &mut [f32],
    rows: usize,
    din: usize,
    d: usize,
) {
    use super::gemm::{row_major, transposed, Init, Prepared};
    if rows == 0 || d == 0 {
        return;
    }
    assert!(din > 0, "gru: the input has no columns (I = 0)");
    assert!(
        b_ih.len() >= 3 * d && b_hh.len() >= 3 * d,
        "gru: biases [3D]"
    );
    let wi = Prepared::new(w_ih, transposed(din), din, 3 * d);
    let wh = Prepared::new(w_hh, transposed(d), d, 3 * d);
    let c = if wi.bf16() {
        FUSED_ROWS_BF16
    } else {
        FUSED_ROWS_F32
    };
    let g = 3 * d;
    // Read on this thread, used by the tasks on rayon's (as in `cell_forward_biased`).
    let level = super::simd::level();
    // One block: gi, gh of its rows, then the cell.
    let block = |x: &[f32], h: &[f32], ho: &mut [f32], sv: &mut [f32]| {
        let m = ho.len() / d;
        super::scratch(&GATES, |buf| {
            if buf.len() < 2 * c * g {
                buf.resize(2 * c * g, 0.0);
            }
            let (gi, gh) = buf.split_at_mut(c * g);
            wi.matmul(x, row_major(din), gi, m);
            wh.matmul(h, row_major(d), gh, m);
            let (gi, gh) = (&gi[..m * g], &gh[..m * g]);
            super::simd::run_at(
                level,
                #[inline(always)]
                || cell_forward_rows_f32(gi, gh, (b_ih, b_hh), h, ho, sv, d),
            )
        })
    };
    let outs = h_out[..rows * d]
        .par_chunks_mut(c * d)
        .zip(saved[..rows * 4 * d].par_chunks_mut(c * 4 * d))
        .zip(h[..rows * d].par_chunks(c * d));
    match enc {
        Some((e, xo)) => {
            // Prepared here, on the calling thread (the precision is its).
            let we = Prepared::new(e.w, transposed(e.o), e.o, din);
            outs.zip(xo[..rows * din].par_chunks_mut(c * din))
                .zip(e.obs[..rows * e.o].par_chunks(c * e.o))
                .for_each(|((((ho, sv), h), xb), ob)| {
                    let bias = Init::Bias(&e.b[..din]);
                    we.matmul_init_then(ob, row_major(e.o), bias, true, xb, ho.len() / d);
                    block(xb, h, ho, sv)
                })
        }
        None => outs
            .zip(x[..rows * din].par_chunks(c * din))
            .for_each(|(((ho, sv), h), xb)| block(xb, h, ho, sv)),
    }
}

/// Fast f32 GRU backward, same contract as [`backward_naive`]: the fused cell backward into
/// `scratch` (dgi, dgh) and `dh` (direct term; `scratch.dh` when dh is not wanted), then the
/// linear backwards, with dgh · W_hh accumulated onto dh by the GEMM (skipped without dh).
#[allow(clippy::too_many_arguments)]
pub fn backward(
    x: &[f32],
    h: &[f32],
    w_ih: &[f32],
    w_hh: &[f32],
    saved: &[f32],
    dh_out: &[f32],
    dx: Option<&mut [f32]>,
    dh: Option<&mut [f32]>,
    dw_ih: &mut [f32],
    dw_hh: &mut [f32],
    db_ih: &mut [f32],
    db_hh: &mut [f32],
    scratch: &mut Scratch,
    rows: usize,
    din: usize,
    d: usize,
) {
    use super::gemm::{matmul, row_major};
    let wanted = dh.is_some();
    scratch.grow(rows, d, !wanted);
    let Scratch { gi, gh, dh: direct } = scratch;
    let (dgi, dgh) = (&mut gi[..rows * 3 * d], &mut gh[..rows * 3 * d]);
    let dh = match dh {
        Some(dh) => dh,
        None => &mut direct[..rows * d],
    };
    gru_cell_backward(saved, h, dh_out, dgi, dgh, dh, rows, d);
    linear::backward(x, w_ih, dgi, dx, dw_ih, db_ih, rows, din, 3 * d);
    linear::backward(h, w_hh, dgh, None, dw_hh, db_hh, rows, d, 3 * d);
    if !wanted {
        return;
    }
    // dh += dgh [B, 3D] · W_hh [3D, D] (the dx product of the linear family, accumulated).
    matmul(
        dgh,
        row_major(3 * d),
        w_hh,
        row_major(d),
        dh,
        rows,
        d,
        3 * d,
        true,
    );
}
