//! Masked attention over padded neighbour lists (DESIGN §2 steps 3 and 5), forward and backward.
//! Twin of `shaders/attention.wgsl` (`gpu::attention`).
//!
//! Shapes (DESIGN §1): B = E·N rows, row i = env·N + agent; q, k, v, out, dout, dq, dk, dv
//! [B, D]; idx [B, K] (neighbour agent indices within the same env, strictly ascending, never
//! self, the first count[i] valid, the rest padding that is never read); count [B]; gate z [B]
//! (0 or 1, optional); scores, weights [B, K+1] (saved by the forward); dscores [B, K+1] (the
//! backward's by-product: ∂L/∂(q_i·k_js/√D), written).
//!
//! For row i (env e, agent a), S(i) = {a} ∪ {idx[i, s] : s < count[i]}, self in slot 0 and
//! neighbour slot s in slot s+1:
//!   e_is = leaky_relu(q_i · k_js / √D, slope)  → scores[i, s]
//!   α_is = softmax_s e_is                       → weights[i, s]
//!   out_i = z_i · tanh(Σ_s α_is v_js)           with `tanh` (ungated: z ≡ 1)
//!   out_i = z_i · Σ_s α_is v_js                 without
//! The options are an [`AttnOpts`]: AC2C uses [`AttnOpts::AC2C`] (slope 0.01, tanh); the
//! baselines' plain scaled dot-product attention with a linear output is [`AttnOpts::PLAIN`]
//! (slope 1: leaky_relu is the identity). Slots past count[i] hold 0; a row with z_i = 0 is
//! skipped (out, scores, weights all 0); a row with count 0 attends to itself only (α = 1).
//! Because z is 0 or 1, out_i is the tanh itself on every open row, and the backward reads `out`
//! as the saved tanh (without tanh the backward does not read `out`).
//!
//! All gradients here are activation gradients and are written (`=`), dk and dv included: they are
//! gathered (every row whose set contains j contributes, summed over source agents ascending, then
//! slots ascending), never accumulated into. Summation orders match the shader: dot products over
//! d ascending, slot sums ascending.

use rayon::prelude::*;

use super::simd::Level;
use super::{Real, ROW_CHUNK};

/// How the attention scores and the output are shaped. AC2C (DESIGN §2) uses `AttnOpts::AC2C`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttnOpts {
    /// Negative slope of the leaky relu on the scores: 0.01 for AC2C; 1.0 = the plain scaled dot
    /// product.
    pub slope: f32,
    /// out = z·tanh(Σ α v) when true (AC2C); out = z·Σ α v when false.
    pub tanh: bool,
}

impl AttnOpts {
    /// AC2C's attention (DESIGN §2): leaky relu 0.01 on the scores, tanh on the output.
    pub const AC2C: AttnOpts = AttnOpts {
        slope: 0.01,
        tanh: true,
    };
    /// Plain scaled dot-product attention with a linear output (TarMAC, DGN, DICG, SARNet).
    pub const PLAIN: AttnOpts = AttnOpts {
        slope: 1.0,
        tanh: false,
    };

    /// The slope in `R`, taken from the shortest decimal that reads back as the f32 (0.01, not
    /// the widened 0.0099999998), so that the f64 reference computes with the slope as written;
    /// in f32 it is `slope` exactly (checked).
    fn slope_as<R: Real>(&self) -> R {
        let x: f64 = self
            .slope
            .to_string()
            .parse()
            .expect("an f32 prints as a number");
        assert!(
            x as f32 == self.slope,
            "attention: slope {} does not survive the decimal round trip",
            self.slope
        );
        R::lit(x)
    }
}

/// Shapes of one call, checked once.
#[derive(Clone, Copy, Debug)]
struct Dims {
    /// B
    rows: usize,
    /// N
    n: usize,
    /// K
    k: usize,
    /// D
    d: usize,
}

impl Dims {
    /// Slots per saved row: K + 1.
    fn ks(&self) -> usize {
        self.k + 1
    }
}

/// Validate the shapes and the list contents that the kernels rely on: valid entries are other
/// agents of the env (below N, not self), strictly ascending (the shader's dk/dv gather stops
/// searching a list at the first entry past j), gate values 0 or 1. Padding is not looked at.
#[allow(clippy::too_many_arguments)]
fn check<R: Real>(
    what: &str,
    q: &[R],
    k: &[R],
    v: &[R],
    idx: &[u32],
    count: &[u32],
    gate: Option<&[R]>,
    n: usize,
    kk: usize,
    d: usize,
) -> Dims {
    let rows = count.len();
    assert!(
        n > 0 && d > 0,
        "{what}: N = {n} and D = {d} must be positive"
    );
    assert!(
        rows.is_multiple_of(n),
        "{what}: B = {rows} rows is not a whole number of envs of N = {n}"
    );
    for (name, len) in [("q", q.len()), ("k", k.len()), ("v", v.len())] {
        assert_eq!(
            len,
            rows * d,
            "{what}: {name} has {len} values, B·D = {}",
            rows * d
        );
    }
    assert_eq!(
        idx.len(),
        rows * kk,
        "{what}: idx is not [B, K] = [{rows}, {kk}]"
    );
    if let Some(z) = gate {
        assert_eq!(z.len(), rows, "{what}: gate is not [B]");
        assert!(
            z.iter().all(|&x| x == R::zero() || x == R::one()),
            "{what}: gate values must be 0 or 1"
        );
    }
    for i in 0..rows {
        let c = count[i] as usize;
        assert!(c <= kk, "{what}: count[{i}] = {c} exceeds K = {kk}");
        let list = &idx[i * kk..i * kk + c];
        for (s, &j) in list.iter().enumerate() {
            assert!(
                (j as usize) < n && j as usize != i % n,
                "{what}: idx[{i}, {s}] = {j} is not another agent of the env (N = {n})"
            );
            assert!(
                s == 0 || list[s - 1] < j,
                "{what}: row {i}: neighbour list {list:?} is not strictly ascending"
            );
        }
    }
    Dims { rows, n, k: kk, d }
}

#[inline(always)]
fn leaky<R: Real>(x: R, slope: R) -> R {
    if x > R::zero() {
        x
    } else {
        slope * x
    }
}

/// Rows of the agents in S(i), slot order (self first).
#[inline(always)]
fn set_rows(i: usize, idx: &[u32], count: &[u32], dm: Dims, rows: &mut Vec<usize>) {
    let base = (i / dm.n) * dm.n;
    let c = (count[i] as usize).min(dm.k);
    rows.clear();
    rows.push(i);
    rows.extend(
        idx[i * dm.k..i * dm.k + c]
            .iter()
            .map(|&j| base + j as usize),
    );
}

#[inline(always)]
fn open<R: Real>(gate: Option<&[R]>, i: usize) -> bool {
    gate.is_none_or(|z| z[i] != R::zero())
}

#[inline(always)]
fn gate_of<R: Real>(gate: Option<&[R]>, i: usize) -> R {
    gate.map_or(R::one(), |z| z[i])
}

/// Plain-loop reference of the forward (generic; f64 in the gradient check). Writes
/// out [B, D], scores [B, K+1] (e), weights [B, K+1] (α); see the module doc.
#[allow(clippy::too_many_arguments)]
pub fn forward_naive<R: Real>(
    opts: AttnOpts,
    q: &[R],
    k: &[R],
    v: &[R],
    idx: &[u32],
    count: &[u32],
    gate: Option<&[R]>,
    out: &mut [R],
    scores: &mut [R],
    weights: &mut [R],
    n_agents: usize,
    k_slots: usize,
    d: usize,
) {
    let dm = check(
        "attention::forward",
        q,
        k,
        v,
        idx,
        count,
        gate,
        n_agents,
        k_slots,
        d,
    );
    let ks = dm.ks();
    assert_eq!(
        out.len(),
        dm.rows * d,
        "attention::forward: out is not [B, D]"
    );
    assert_eq!(
        scores.len(),
        dm.rows * ks,
        "attention::forward: scores is not [B, K+1]"
    );
    assert_eq!(
        weights.len(),
        dm.rows * ks,
        "attention::forward: weights is not [B, K+1]"
    );
    let inv = R::one() / R::lit(d as f64).sqrt();
    let slope = opts.slope_as::<R>();
    let mut set = Vec::new();
    for i in 0..dm.rows {
        for s in 0..ks {
            scores[i * ks + s] = R::zero();
            weights[i * ks + s] = R::zero();
        }
        if !open(gate, i) {
            for x in &mut out[i * d..(i + 1) * d] {
                *x = R::zero();
            }
            continue;
        }
        set_rows(i, idx, count, dm, &mut set);
        // e_is = leaky_relu(q_i · k_js / √D, slope)
        for (s, &j) in set.iter().enumerate() {
            let mut dot = R::zero();
            for c in 0..d {
                dot = dot + q[i * d + c] * k[j * d + c];
            }
            scores[i * ks + s] = leaky(dot * inv, slope);
        }
        // α_is = softmax_s e_is
        let mut m = scores[i * ks];
        for s in 1..set.len() {
            m = m.max(scores[i * ks + s]);
        }
        let mut sum = R::zero();
        for s in 0..set.len() {
            let w = (scores[i * ks + s] - m).exp();
            weights[i * ks + s] = w;
            sum = sum + w;
        }
        for s in 0..set.len() {
            weights[i * ks + s] = weights[i * ks + s] / sum;
        }
        // out_i = z_i · tanh(Σ_s α_is v_js), or z_i · Σ_s α_is v_js without tanh
        let z = gate_of(gate, i);
        for c in 0..d {
            let mut h = R::zero();
            for (s, &j) in set.iter().enumerate() {
                h = h + weights[i * ks + s] * v[j * d + c];
            }
            out[i * d + c] = z * if opts.tanh { h.tanh() } else { h };
        }
    }
}

/// Plain-loop reference of the backward (generic; f64 in the gradient check), inverting
///   out_i = z_i · tanh(Σ_s α_is v_js),  α_is = softmax_s e_is,
///   e_is = leaky_relu(q_i·k_js/√D, slope):
///   dh_i = z_i · dout_i ⊙ (1 − out_i²)  (without tanh: dh_i = z_i · dout_i);  dα_is = dh_i · v_js;
///   dscores[i, s] = leaky'(·) · α_is (dα_is − Σ_r α_ir dα_ir)   (∂L/∂(q_i·k_js/√D); leaky' is
///   1 where the saved e_is > 0, else the slope)
///   dq_i = Σ_s (dscores[i, s]/√D) k_js;  dk_j = Σ_(i,s): js=j (dscores[i, s]/√D) q_i;
///   dv_j = Σ_(i,s): js=j α_is dh_i.
/// dq, dk, dv [B, D] and dscores [B, K+1] are written (0 for closed rows / unused slots).
#[allow(clippy::too_many_arguments)]
pub fn backward_naive<R: Real>(
    opts: AttnOpts,
    q: &[R],
    k: &[R],
    v: &[R],
    idx: &[u32],
    count: &[u32],
    gate: Option<&[R]>,
    out: &[R],
    scores: &[R],
    weights: &[R],
    dout: &[R],
    dq: &mut [R],
    dk: &mut [R],
    dv: &mut [R],
    dscores: &mut [R],
    n_agents: usize,
    k_slots: usize,
    d: usize,
) {
    let dm = check(
        "attention::backward",
        q,
        k,
        v,
        idx,
        count,
        gate,
        n_agents,
        k_slots,
        d,
    );
    let ks = dm.ks();
    check_backward_lens(dm, out.len(), scores.len(), weights.len(), dout.len());
    check_grad_lens(dm, dq.len(), dk.len(), dv.len(), dscores.len());
    let inv = R::one() / R::lit(d as f64).sqrt();
    let slope = opts.slope_as::<R>();
    for buf in [&mut *dq, &mut *dk, &mut *dv, &mut *dscores] {
        buf.iter_mut().for_each(|x| *x = R::zero());
    }
    let mut set = Vec::new();
    let mut dh = vec![R::zero(); d];
    for i in 0..dm.rows {
        if !open(gate, i) {
            continue;
        }
        set_rows(i, idx, count, dm, &mut set);
        let z = gate_of(gate, i);
        for c in 0..d {
            dh[c] = if opts.tanh {
                let t = out[i * d + c];
                z * dout[i * d + c] * (R::one() - t * t)
            } else {
                z * dout[i * d + c]
            };
        }
        let mut adot = R::zero();
        for (s, &j) in set.iter().enumerate() {
            let mut da = R::zero();
            for c in 0..d {
                da = da + dh[c] * v[j * d + c];
            }
            dscores[i * ks + s] = da;
            adot = adot + weights[i * ks + s] * da;
        }
        for s in 0..set.len() {
            let de = weights[i * ks + s] * (dscores[i * ks + s] - adot);
            dscores[i * ks + s] = if scores[i * ks + s] > R::zero() {
                de
            } else {
                slope * de
            };
        }
        for c in 0..d {
            let mut acc = R::zero();
            for (s, &j) in set.iter().enumerate() {
                acc = acc + (dscores[i * ks + s] * inv) * k[j * d + c];
            }
            dq[i * d + c] = acc;
        }
        // Scatter in (i, s) ascending order: for each j the same order as the GPU's gather.
        for (s, &j) in set.iter().enumerate() {
            let ck = dscores[i * ks + s] * inv;
            let cv = weights[i * ks + s];
            for c in 0..d {
                dk[j * d + c] = dk[j * d + c] + ck * q[i * d + c];
                dv[j * d + c] = dv[j * d + c] + cv * dh[c];
            }
        }
    }
}

fn check_backward_lens(dm: Dims, out: usize, scores: usize, weights: usize, dout: usize) {
    let (bd, bk) = (dm.rows * dm.d, dm.rows * dm.ks());
    assert_eq!(out, bd, "attention::backward: out is not [B, D]");
    assert_eq!(dout, bd, "attention::backward: dout is not [B, D]");
    assert_eq!(scores, bk, "attention::backward: scores is not [B, K+1]");
    assert_eq!(weights, bk, "attention::backward: weights is not [B, K+1]");
}

fn check_grad_lens(dm: Dims, dq: usize, dk: usize, dv: usize, dscores: usize) {
    let (bd, bk) = (dm.rows * dm.d, dm.rows * dm.ks());
    assert_eq!(dq, bd, "attention::backward: dq is not [B, D]");
    assert_eq!(dk, bd, "attention::backward: dk is not [B, D]");
    assert_eq!(dv, bd, "attention::backward: dv is not [B, D]");
    assert_eq!(dscores, bk, "attention::backward: dscores is not [B, K+1]");
}

/// Envs per rayon task: about [`ROW_CHUNK`] rows, whole envs (the gather stays in the task).
fn envs_per_task(n: usize) -> usize {
    (ROW_CHUNK / n).max(1)
}

/// acc[s] = Σ_c a[c] · b_j[c] for every row j = `set[s]` of `b` [·, D] (D = a's length), c
/// ascending (the shader's order). Four independent accumulators at a time keep the FMA pipes
/// busy without reordering any sum.
#[inline(always)]
fn dots(a: &[f32], b: &[f32], set: &[usize], acc: &mut [f32]) {
    let d = a.len();
    let row = |s: usize| &b[set[s] * d..][..d];
    let mut s = 0;
    while s + 4 <= set.len() {
        let (b0, b1, b2, b3) = (row(s), row(s + 1), row(s + 2), row(s + 3));
        let (mut x0, mut x1, mut x2, mut x3) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for c in 0..d {
            let ac = a[c];
            x0 += ac * b0[c];
            x1 += ac * b1[c];
            x2 += ac * b2[c];
            x3 += ac * b3[c];
        }
        acc[s..s + 4].copy_from_slice(&[x0, x1, x2, x3]);
        s += 4;
    }
    for (t, out) in acc[..set.len()].iter_mut().enumerate().skip(s) {
        let b = row(t);
        let mut x = 0.0f32;
        for c in 0..d {
            x += a[c] * b[c];
        }
        *out = x;
    }
}

/// acc[s] = a · b_j for j = `set[s]`, where `a` is row `base + il` of the env whose rows start at
/// `base`: read from `env` where it holds the env's dots (computed with that row wanted), else by
/// [`dots`]; bit for bit the same either way.
#[inline(always)]
fn set_dots(
    env: Option<&EnvDots>,
    a: &[f32],
    b: &[f32],
    base: usize,
    il: usize,
    set: &[usize],
    acc: &mut [f32],
) {
    match env {
        Some(env) => {
            for (x, &j) in acc.iter_mut().zip(set) {
                *x = env.get(il, j - base);
            }
        }
        None => dots(a, b, set, acc),
    }
}

/// Every dot product a_i · b_j of one env's rows at once (i, j < N, c ascending, each lane's sum
/// the plain loop's chain, so bit for bit [`dots`]): b's rows are transposed once per env into
/// [D][L] (L = N rounded up to 16 lanes with AVX-512F, to 8 with AVX2, zero padded), then each
/// requested row i runs Σ_c a_i[c] · bᵀ[c][·] with lane j = agent j, several rows side by side.
/// Built where the CPU has AVX2 or AVX-512F ([`EnvDots::new`] gives `None` below
/// [`Level::Avx2`], and the callers use [`dots`]): with AVX-512F four rows at a time
/// ([`env_dots4`]), with AVX2 up to six ([`env_dots_avx2`]), the rows transposed in 8 × 8 blocks
/// ([`transpose_rows_avx2`]).
struct EnvDots {
    n: usize,
    d: usize,
    lanes: usize,
    /// The AVX-512F intrinsics (else the AVX2 ones).
    wide: bool,
    /// bᵀ [D][L]
    bt: Vec<f32>,
    /// a_i · b_j at [i·L + j]
    all: Vec<f32>,
    /// The rows asked for.
    rows: Vec<usize>,
}

impl EnvDots {
    fn new(level: Level, n: usize, d: usize) -> Option<EnvDots> {
        let level = level.min(Level::detected());
        if level >= Level::Avx2 {
            let wide = cfg!(target_arch = "x86_64") && level == Level::Avx512;
            let lanes = if wide {
                n.div_ceil(16) * 16
            } else {
                n.div_ceil(8) * 8
            };
            return Some(EnvDots {
                n,
                d,
                lanes,
                wide,
                bt: vec![0.0; d * lanes],
                all: vec![0.0; n * lanes],
                rows: Vec::with_capacity(n),
            });
        }
        None
    }

    /// a_i · b_j for every row i of `a` [N, D] with `want(i)` and every j, from `b` [N, D].
    #[inline(always)]
    fn compute(&mut self, a: &[f32], b: &[f32], want: impl Fn(usize) -> bool) {
        let (n, d, l) = (self.n, self.d, self.lanes);
        self.rows.clear();
        self.rows.extend((0..n).filter(|&i| want(i)));
        if self.rows.is_empty() {
            // A gated round with the whole env closed: nothing to transpose.
            return;
        }
        if self.wide {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `wide` is set only where AVX-512F is present; bt is [D][L].
            unsafe {
                transpose_rows(&b[..n * d], n, d, l, &mut self.bt)
            };
        } else {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `new` built self only where AVX2 is present; bt is [D][L].
            unsafe {
                transpose_rows_avx2(&b[..n * d], n, d, l, &mut self.bt)
            };
        }
        if !self.wide {
            #[cfg(target_arch = "x86_64")]
            for group in self.rows.chunks(AVX2_ROWS) {
                let (bt, all) = (&self.bt[..], &mut self.all[..]);
                // SAFETY: `new` built self only where AVX2 is present; the rows are below N and
                // as many as the call's R.
                unsafe {
                    match group.len() {
                        6 => env_dots_avx2::<6>(a, bt, all, group, d, l),
                        5 => env_dots_avx2::<5>(a, bt, all, group, d, l),
                        4 => env_dots_avx2::<4>(a, bt, all, group, d, l),
                        3 => env_dots_avx2::<3>(a, bt, all, group, d, l),
                        2 => env_dots_avx2::<2>(a, bt, all, group, d, l),
                        _ => env_dots_avx2::<1>(a, bt, all, group, d, l),
                    }
                }
            }
            return;
        }
        for group in self.rows.chunks(4) {
            // Short groups repeat their last row (computed twice, stored once per copy).
            let g = |t: usize| group[t.min(group.len() - 1)];
            let rows = [g(0), g(1), g(2), g(3)];
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `wide` is set only where AVX-512F is present; the rows are below N.
            unsafe {
                env_dots4(a, &self.bt, &mut self.all, rows, d, l)
            };
        }
    }

    /// a_i · b_j (after [`EnvDots::compute`] with row i wanted).
    #[inline(always)]
    fn get(&self, i: usize, j: usize) -> f32 {
        self.all[i * self.lanes + j]
    }
}

/// bt[c·L + j] = b[j·D + c] for j < N (lanes N .. L stay 0): 16 × 16 blocks through registers
/// ([`super::simd::transpose16`]), the columns past the last whole 16 one at a time.
///
/// # Safety
/// The CPU has AVX-512F; `b` is [N, D], `bt` [D][L], N ≤ L, L a multiple of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn transpose_rows(b: &[f32], n: usize, d: usize, l: usize, bt: &mut [f32]) {
    use std::arch::x86_64::*;
    let whole = d / 16 * 16;
    for j0 in (0..n).step_by(16) {
        let jn = (n - j0).min(16);
        for c0 in (0..whole).step_by(16) {
            let mut r = [_mm512_setzero_si512(); 16];
            for (t, x) in r[..jn].iter_mut().enumerate() {
                *x = _mm512_loadu_si512(b[(j0 + t) * d + c0..][..16].as_ptr().cast());
            }
            super::simd::transpose16(&mut r);
            for (cc, x) in r.iter().enumerate() {
                _mm512_storeu_si512(bt[(c0 + cc) * l + j0..][..16].as_mut_ptr().cast(), *x);
            }
        }
        for j in j0..j0 + jn {
            for c in whole..d {
                bt[c * l + j] = b[j * d + c];
            }
        }
    }
}

/// all[i·L + j] = Σ_c a[i·D + c] · bt[c·L + j] for the four rows i in `rows`, every lane j
/// (mul, then add: no FMA, the plain loop's rounding).
///
/// # Safety
/// The CPU has AVX-512F; `a` has the rows, `bt` is [D][L], `all` [N][L], L a multiple of 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn env_dots4(a: &[f32], bt: &[f32], all: &mut [f32], rows: [usize; 4], d: usize, l: usize) {
    use std::arch::x86_64::*;
    // Row pointers, bounds checked once here: indexing the four rows inside the c loop kept
    // four compares and branches per step, a third of the loop's instructions.
    let a_rows: [*const f32; 4] = rows.map(|i| a[i * d..(i + 1) * d].as_ptr());
    assert!(bt.len() >= d * l, "env_dots4: bt is not [D][L]");
    for lb in (0..l).step_by(16) {
        let mut acc = [_mm512_setzero_ps(); 4];
        let col = bt.as_ptr().add(lb);
        for c in 0..d {
            let kv = _mm512_loadu_ps(col.add(c * l));
            for t in 0..4 {
                let x = _mm512_set1_ps(*a_rows[t].add(c));
                acc[t] = _mm512_add_ps(acc[t], _mm512_mul_ps(x, kv));
            }
        }
        for t in 0..4 {
            _mm512_storeu_ps(all[rows[t] * l + lb..][..16].as_mut_ptr(), acc[t]);
        }
    }
}

/// Rows past the last whole 8 that [`transpose_rows_avx2`] copies one value at a time.
#[cfg(target_arch = "x86_64")]
const SCALAR_ROWS: usize = 3;

/// [`transpose_rows`] with AVX2: bt[c·L + j] = b[j·D + c] for j < N (lanes N .. L stay 0), 8 × 8
/// blocks through registers ([`transpose8`]), the columns past the last whole 8 one at a time,
/// and a last block of at most [`SCALAR_ROWS`] rows one value at a time (N = 10's two: cheaper
/// than 8 × 8 blocks of mostly zero rows; their lanes past N stay 0 from the allocation).
///
/// # Safety
/// The CPU has AVX2; `b` is [N, D], `bt` [D][L], N ≤ L, L a multiple of 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn transpose_rows_avx2(b: &[f32], n: usize, d: usize, l: usize, bt: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(b.len() >= n * d && bt.len() >= d * l && n <= l && l.is_multiple_of(8));
    let whole = d / 8 * 8;
    for j0 in (0..n).step_by(8) {
        let jn = (n - j0).min(8);
        if jn <= SCALAR_ROWS {
            for j in j0..n {
                for c in 0..d {
                    // SAFETY: j < N ≤ L and c < D (checked above: b is [N, D], bt [D][L]).
                    *bt.get_unchecked_mut(c * l + j) = *b.get_unchecked(j * d + c);
                }
            }
            continue;
        }
        for c0 in (0..whole).step_by(8) {
            let at = |t: usize| b.as_ptr().add((j0 + t) * d + c0);
            // A whole block's rows straight into registers (an array filled in a loop over the
            // rows went through the stack).
            let r: [__m256; 8] = if jn == 8 {
                std::array::from_fn(|t| _mm256_loadu_ps(at(t)))
            } else {
                std::array::from_fn(|t| {
                    if t < jn {
                        _mm256_loadu_ps(at(t))
                    } else {
                        _mm256_setzero_ps()
                    }
                })
            };
            for (cc, x) in transpose8(r).iter().enumerate() {
                _mm256_storeu_ps(bt.as_mut_ptr().add((c0 + cc) * l + j0), *x);
            }
        }
        for j in j0..j0 + jn {
            for c in whole..d {
                bt[c * l + j] = b[j * d + c];
            }
        }
    }
}

/// The 8 × 8 transpose of eight rows in registers: pairs of rows interleaved, then pairs of
/// pairs, then the 128-bit halves.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
fn transpose8(r: [std::arch::x86_64::__m256; 8]) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

/// Rows of an env per [`env_dots_avx2`] call: two registers of lanes per row, twelve in all.
#[cfg(target_arch = "x86_64")]
const AVX2_ROWS: usize = 6;

/// [`env_dots4`] with AVX2 for R ≤ [`AVX2_ROWS`] rows at once (a whole env of N = 10 in two
/// calls, no row computed twice): all[i·L + j] = Σ_c a[i·D + c] · bt[c·L + j] for the rows i in
/// `rows`, every lane j, 16 lanes (two registers) per pass and 8 in a last one (mul, then add:
/// the plain loop's rounding, c ascending).
///
/// # Safety
/// The CPU has AVX2; `rows` holds R rows of `a`; `bt` is [D][L], `all` has the rows' [L], L a
/// multiple of 8.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn env_dots_avx2<const R: usize>(
    a: &[f32],
    bt: &[f32],
    all: &mut [f32],
    rows: &[usize],
    d: usize,
    l: usize,
) {
    assert!(
        rows.len() == R && bt.len() >= d * l && l.is_multiple_of(8),
        "env_dots_avx2: not {R} rows, or bt is not [D][L]"
    );
    // Row pointers, bounds checked once here (as in env_dots4).
    let a_rows: [*const f32; R] = std::array::from_fn(|t| a[rows[t] * d..][..d].as_ptr());
    let outs: [*mut f32; R] = std::array::from_fn(|t| all[rows[t] * l..][..l].as_mut_ptr());
    let mut lb = 0;
    while lb < l {
        if l - lb >= 16 {
            dots_pass::<R, 2>(&a_rows, &outs, bt.as_ptr().add(lb), lb, d, l);
            lb += 16;
        } else {
            dots_pass::<R, 1>(&a_rows, &outs, bt.as_ptr().add(lb), lb, d, l);
            lb += 8;
        }
    }
}

/// One pass of [`env_dots_avx2`]: lanes lb .. lb + 8·W of every row, from `col` = bt's lane lb.
///
/// # Safety
/// As [`env_dots_avx2`]'s, with lb + 8·W ≤ L.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn dots_pass<const R: usize, const W: usize>(
    a_rows: &[*const f32; R],
    outs: &[*mut f32; R],
    col: *const f32,
    lb: usize,
    d: usize,
    l: usize,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm256_setzero_ps(); W]; R];
    for c in 0..d {
        let k: [__m256; W] = std::array::from_fn(|w| _mm256_loadu_ps(col.add(c * l + 8 * w)));
        for t in 0..R {
            let x = _mm256_broadcast_ss(&*a_rows[t].add(c));
            for w in 0..W {
                acc[t][w] = _mm256_add_ps(acc[t][w], _mm256_mul_ps(x, k[w]));
            }
        }
    }
    for (out, acc) in outs.iter().zip(&acc) {
        for (w, x) in acc.iter().enumerate() {
            _mm256_storeu_ps(out.add(lb + 8 * w), *x);
        }
    }
}

/// tanh for f32 as an odd rational function (numerator degree 13, denominator 6, the input
/// clamped to ±7.905, where it is 1 to f32 precision), so that a row of D values vectorises; libm's
/// `tanhf` is a scalar call that dominated the forward. |tanh_fast(x) − tanh(x)| ≤ 4.1e-7 for every
/// x (measured over [−20, 20] against f64; `attention_tanh_fast_is_accurate`).
#[inline(always)]
pub fn tanh_fast(x: f32) -> f32 {
    let x = x.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = x2 * p + -8.604_672e-11;
    let p = x2 * p + 5.122_297e-8;
    let p = x2 * p + 1.485_722_4e-5;
    let p = x2 * p + 6.372_619_3e-4;
    let p = x2 * p + 4.893_524_6e-3;
    let q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    let q = x2 * q + 2.268_434_6e-3;
    let q = x2 * q + 4.893_525e-3;
    x * p / q
}

/// Columns of [`sum_rows`]'s accumulators: four AVX-512 registers.
const SUM_LANES: usize = 64;

/// o = finish(Σ_t c_t · src_{r_t}) for the terms (c_t, r_t) of `terms` (rows of `src` [·, D],
/// D = o's length), each column's sum from 0 over the terms in order, as the plain loops; a
/// block of [`SUM_LANES`] columns at a time is summed in registers over every term and written
/// once (accumulating into o loads and stores the whole row per term).
#[inline(always)]
fn sum_rows(terms: &[(f32, usize)], src: &[f32], o: &mut [f32], finish: impl Fn(f32) -> f32) {
    let d = o.len();
    let mut blocks = o.chunks_exact_mut(SUM_LANES);
    for (b, ob) in (&mut blocks).enumerate() {
        let c0 = b * SUM_LANES;
        let mut acc = [0.0f32; SUM_LANES];
        for &(c, r) in terms {
            let x: &[f32; SUM_LANES] = src[r * d + c0..][..SUM_LANES].try_into().unwrap();
            for (h, &x) in acc.iter_mut().zip(x) {
                *h += c * x;
            }
        }
        for (dst, &x) in ob.iter_mut().zip(&acc) {
            *dst = finish(x);
        }
    }
    let rest = blocks.into_remainder();
    let c0 = d - rest.len();
    rest.fill(0.0);
    for &(c, r) in terms {
        for (h, &x) in rest.iter_mut().zip(&src[r * d + c0..(r + 1) * d]) {
            *h += c * x;
        }
    }
    for h in rest.iter_mut() {
        *h = finish(*h);
    }
}

/// Fast f32 forward (the CPU backend's), same contract and summation orders as
/// [`forward_naive`]: envs in parallel, the scores of a whole env at once (`EnvDots`, with
/// AVX-512F) or four slots at a time (`dots`), the weighted sum and [`tanh_fast`] vectorised
/// over D in the widest build the CPU runs ([`super::simd::run_at`]). Only the tanh differs from
/// the plain loops (≤ 4.1e-7; without tanh the two agree bit for bit).
#[allow(clippy::too_many_arguments)]
pub fn forward(
    opts: AttnOpts,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    idx: &[u32],
    count: &[u32],
    gate: Option<&[f32]>,
    out: &mut [f32],
    scores: &mut [f32],
    weights: &mut [f32],
    n_agents: usize,
    k_slots: usize,
    d: usize,
) {
    let dm = check(
        "attention::forward",
        q,
        k,
        v,
        idx,
        count,
        gate,
        n_agents,
        k_slots,
        d,
    );
    let ks = dm.ks();
    assert_eq!(
        out.len(),
        dm.rows * d,
        "attention::forward: out is not [B, D]"
    );
    assert_eq!(
        scores.len(),
        dm.rows * ks,
        "attention::forward: scores is not [B, K+1]"
    );
    assert_eq!(
        weights.len(),
        dm.rows * ks,
        "attention::forward: weights is not [B, K+1]"
    );
    let inv = 1.0 / (d as f32).sqrt();
    let slope = opts.slope;
    let tr = envs_per_task(dm.n) * dm.n;
    // Read on this thread, used by the tasks on rayon's.
    let level = super::simd::level();
    out.par_chunks_mut(tr * d)
        .zip(scores.par_chunks_mut(tr * ks))
        .zip(weights.par_chunks_mut(tr * ks))
        .enumerate()
        .for_each(|(t, ((out, sc), wt))| {
            super::simd::run_at(
                level,
                #[inline(always)]
                || {
                    let mut set = Vec::with_capacity(ks);
                    let mut terms = Vec::with_capacity(ks);
                    let mut env = EnvDots::new(level, dm.n, d);
                    // Slots past a row's set and closed rows are 0: one fill of the task's
                    // rows, then only the open rows' sets are written (a gated round two opens
                    // few: three small fills per closed row cost more than its skip). An
                    // ungated task writes every out row itself.
                    sc.fill(0.0);
                    wt.fill(0.0);
                    if gate.is_some() {
                        out.fill(0.0);
                    }
                    for (r, ((o, e), a)) in out
                        .chunks_exact_mut(d)
                        .zip(sc.chunks_exact_mut(ks))
                        .zip(wt.chunks_exact_mut(ks))
                        .enumerate()
                    {
                        let i = t * tr + r;
                        let base = i - i % dm.n;
                        if let Some(env) = env.as_mut().filter(|_| i == base) {
                            let rows = base * d..(base + dm.n) * d;
                            env.compute(&q[rows.clone()], &k[rows], |a| open(gate, base + a));
                        }
                        if !open(gate, i) {
                            continue;
                        }
                        set_rows(i, idx, count, dm, &mut set);
                        let n = set.len();
                        let qi = &q[i * d..(i + 1) * d];
                        set_dots(env.as_ref(), qi, k, base, i - base, &set, &mut e[..n]);
                        for x in &mut e[..n] {
                            *x = leaky(*x * inv, slope);
                        }
                        let m = e[1..n].iter().fold(e[0], |m, &x| m.max(x));
                        let mut sum = 0.0f32;
                        for (w, &x) in a[..n].iter_mut().zip(&e[..n]) {
                            *w = (x - m).exp();
                            sum += *w;
                        }
                        for w in &mut a[..n] {
                            *w /= sum;
                        }
                        terms.clear();
                        terms.extend(a[..n].iter().zip(&set).map(|(&w, &j)| (w, j)));
                        let z = gate_of(gate, i);
                        if opts.tanh {
                            sum_rows(&terms, v, o, |x| z * tanh_fast(x));
                        } else {
                            sum_rows(&terms, v, o, |x| z * x);
                        }
                    }
                },
            )
        });
}

/// Fast f32 backward (the CPU backend's), same contract and summation orders as
/// [`backward_naive`]. Envs in parallel; within an env, dh of every row first (and its dots with
/// every v, as in the forward), then pass 1 (dscores, dq) for every row, then dk and dv of every
/// row gathered over the source agents ascending (each agent is at most once in a set), the
/// order of the shader's gather. Every row's sums run in registers ([`sum_rows`]). dq, dk, dv
/// [B, D] and dscores [B, K+1] are written.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    opts: AttnOpts,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    idx: &[u32],
    count: &[u32],
    gate: Option<&[f32]>,
    out: &[f32],
    scores: &[f32],
    weights: &[f32],
    dout: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    dscores: &mut [f32],
    n_agents: usize,
    k_slots: usize,
    d: usize,
) {
    let dm = check(
        "attention::backward",
        q,
        k,
        v,
        idx,
        count,
        gate,
        n_agents,
        k_slots,
        d,
    );
    let ks = dm.ks();
    check_backward_lens(dm, out.len(), scores.len(), weights.len(), dout.len());
    check_grad_lens(dm, dq.len(), dk.len(), dv.len(), dscores.len());
    let inv = 1.0 / (d as f32).sqrt();
    let slope = opts.slope;
    let tr = envs_per_task(dm.n) * dm.n;
    // Read on this thread, used by the tasks on rayon's.
    let level = super::simd::level();
    dq.par_chunks_mut(tr * d)
        .zip(dk.par_chunks_mut(tr * d))
        .zip(dv.par_chunks_mut(tr * d))
        .zip(dscores.par_chunks_mut(tr * ks))
        .enumerate()
        .for_each(|(t, (((dq, dk), dv), ds))| {
            super::simd::run_at(
                level,
                #[inline(always)]
                || {
                    let r0 = t * tr;
                    let n_env = dm.n;
                    let mut set = Vec::with_capacity(ks);
                    let mut terms = Vec::with_capacity(ks.max(n_env));
                    // dh of every row of the current env (0 on closed rows).
                    let mut dh_env = vec![0.0f32; n_env * d];
                    let mut da = vec![0.0f32; ks];
                    // slot[il·N + jl]: agent jl's slot in the set of the env's row il (NONE
                    // where it is not in it, or row il is closed).
                    const NONE: usize = usize::MAX;
                    let mut slot = vec![NONE; n_env * n_env];
                    let mut env = EnvDots::new(level, n_env, d);
                    for e0 in (0..dq.len() / d).step_by(n_env) {
                        let base = r0 + e0;
                        for (a, dh) in dh_env.chunks_exact_mut(d).enumerate() {
                            let i = base + a;
                            if !open(gate, i) {
                                dh.fill(0.0);
                                continue;
                            }
                            let z = gate_of(gate, i);
                            let (ti, gi) = (&out[i * d..(i + 1) * d], &dout[i * d..(i + 1) * d]);
                            if opts.tanh {
                                for ((h, &t), &g) in dh.iter_mut().zip(ti).zip(gi) {
                                    *h = z * g * (1.0 - t * t);
                                }
                            } else {
                                for (h, &g) in dh.iter_mut().zip(gi) {
                                    *h = z * g;
                                }
                            }
                        }
                        if let Some(env) = env.as_mut() {
                            let rows = base * d..(base + n_env) * d;
                            env.compute(&dh_env, &v[rows], |a| open(gate, base + a));
                        }
                        slot.fill(NONE);
                        // Pass 1, each row: dscores, dq.
                        for il in 0..n_env {
                            let (i, r) = (base + il, e0 + il);
                            let dqi = &mut dq[r * d..(r + 1) * d];
                            let dsi = &mut ds[r * ks..(r + 1) * ks];
                            dsi.fill(0.0);
                            if !open(gate, i) {
                                dqi.fill(0.0);
                                continue;
                            }
                            set_rows(i, idx, count, dm, &mut set);
                            let n = set.len();
                            for (s, &j) in set.iter().enumerate() {
                                slot[il * n_env + (j - base)] = s;
                            }
                            let dh = &dh_env[il * d..(il + 1) * d];
                            set_dots(env.as_ref(), dh, v, base, il, &set, &mut da[..n]);
                            let (w, e) =
                                (&weights[i * ks..i * ks + n], &scores[i * ks..i * ks + n]);
                            let mut adot = 0.0f32;
                            for s in 0..n {
                                adot += w[s] * da[s];
                            }
                            for s in 0..n {
                                let de = w[s] * (da[s] - adot);
                                dsi[s] = if e[s] > 0.0 { de } else { slope * de };
                            }
                            terms.clear();
                            terms.extend(dsi[..n].iter().zip(&set).map(|(&x, &j)| (x * inv, j)));
                            sum_rows(&terms, k, dqi, |x| x);
                        }
                        // dk_j = Σ_i (dscores_is / √D) q_i and dv_j = Σ_i α_is dh_i over the
                        // rows i whose set holds j (in slot s), i ascending: gathered, each
                        // written once, the order of a scatter over i ascending.
                        for jl in 0..n_env {
                            let r = e0 + jl;
                            // (source row il, j's slot in its set), il ascending.
                            let sources = (0..n_env).filter_map(|il| {
                                let s = slot[il * n_env + jl];
                                (s != NONE).then_some((il, s))
                            });
                            terms.clear();
                            terms.extend(
                                sources
                                    .clone()
                                    .map(|(il, s)| (ds[(e0 + il) * ks + s] * inv, base + il)),
                            );
                            sum_rows(&terms, q, &mut dk[r * d..(r + 1) * d], |x| x);
                            terms.clear();
                            terms
                                .extend(sources.map(|(il, s)| (weights[(base + il) * ks + s], il)));
                            sum_rows(&terms, &dh_env, &mut dv[r * d..(r + 1) * d], |x| x);
                        }
                    }
                },
            )
        });
}

/// Rows per block of [`round_forward`] at least (whole envs, and never fewer than
/// [`super::tall`] takes, so each block's products are its bits).
const ROUND_BLOCK_ROWS: usize = 96;

/// Whether [`round_forward`] takes a round of `rows` rows, N = `n`, D = `d` on this thread: f32
/// products that [`super::tall`] computes (there a block of rows is, bit for bit, those rows of
/// the whole product) and at least one whole block. Elsewhere the caller composes the round
/// (`linear_project_many`, then [`forward`]), which gives the same results.
pub fn round_fuses(rows: usize, n: usize, d: usize) -> bool {
    super::gemm::precision() == super::gemm::Precision::F32
        && super::tall::takes_b(d, d)
        && n > 0
        && rows.is_multiple_of(n)
        && rows >= round_block_envs(n) * n
}

/// Envs per block of [`round_forward`]: whole envs, at least [`ROUND_BLOCK_ROWS`] rows.
fn round_block_envs(n: usize) -> usize {
    ROUND_BLOCK_ROWS.div_ceil(n.max(1))
}

/// One folded attention round (the critic's rounds, the actor's round one) by blocks of envs:
/// q' = x · mᵀ and v = x · wvᵀ (m, wv [D, D], weight layout [out, in]), then [`forward`] with
/// `opts` over q', the keys x itself and v, each block of whole envs on one thread from its
/// products to its outputs, so the block's rows of x, q' and v are read while they are in cache
/// (the composed round writes q' and v for all B rows, then reads them back). The same
/// arithmetic in the same order as the composed round: the products through
/// [`super::tall::Panels`] (row blocks of at least 32 rows, the whole product's bits), each env's
/// attention [`forward`]'s, so the same bits. Only where [`round_fuses`] (checked).
#[allow(clippy::too_many_arguments)]
pub fn round_forward(
    opts: AttnOpts,
    x: &[f32],
    [m, wv]: [&[f32]; 2],
    idx: &[u32],
    count: &[u32],
    [q, v]: [&mut [f32]; 2],
    out: &mut [f32],
    scores: &mut [f32],
    weights: &mut [f32],
    n_agents: usize,
    k_slots: usize,
    d: usize,
) {
    let (rows, ks) = (count.len(), k_slots + 1);
    check_round(
        "attention::round_forward",
        rows,
        n_agents,
        d,
        &[
            ("x", x.len(), rows * d),
            ("m", m.len(), d * d),
            ("wv", wv.len(), d * d),
            ("idx", idx.len(), rows * k_slots),
            ("q", q.len(), rows * d),
            ("v", v.len(), rows * d),
            ("out", out.len(), rows * d),
            ("scores", scores.len(), rows * ks),
            ("weights", weights.len(), rows * ks),
        ],
    );
    use super::gemm::{row_major, transposed};
    let pm = super::tall::Panels::new(m, transposed(d), d, d);
    let pv = super::tall::Panels::new(wv, transposed(d), d, d);
    let blocks = round_blocks(rows, n_agents);
    let parts: Vec<_> = blocks
        .iter()
        .cloned()
        .zip(cut(q, &blocks, d))
        .zip(cut(v, &blocks, d))
        .zip(cut(out, &blocks, d))
        .zip(cut(scores, &blocks, ks))
        .zip(cut(weights, &blocks, ks))
        .collect();
    // Read on this thread, used by the tasks on rayon's (a worker's own level is the default).
    let level = super::simd::level();
    parts
        .into_par_iter()
        .for_each(|(((((rs, q), v), out), scores), weights)| {
            let r = rs.len();
            let xb = &x[rs.start * d..rs.end * d];
            pm.matmul(xb, row_major(d), q, r, false, false);
            pv.matmul(xb, row_major(d), v, r, false, false);
            super::simd::with_level(level, || {
                forward(
                    opts,
                    q,
                    xb,
                    v,
                    &idx[rs.start * k_slots..rs.end * k_slots],
                    &count[rs.clone()],
                    None,
                    out,
                    scores,
                    weights,
                    n_agents,
                    k_slots,
                    d,
                )
            });
        });
}

/// [`round_forward`]'s and [`round_backward`]'s checks: the round is taken here
/// ([`round_fuses`]) and each buffer (name, length, wanted length) has its length.
fn check_round(what: &str, rows: usize, n: usize, d: usize, lens: &[(&str, usize, usize)]) {
    assert!(
        round_fuses(rows, n, d),
        "{what}: {rows} rows of N = {n}, D = {d} are not taken here"
    );
    for &(name, len, want) in lens {
        assert_eq!(len, want, "{what}: {name} has {len} values, not {want}");
    }
}

/// The row ranges of [`round_forward`]'s and [`round_backward`]'s blocks: whole envs, each at
/// least [`round_block_envs`] (the remainder spread over them), where [`round_fuses`].
fn round_blocks(rows: usize, n: usize) -> Vec<std::ops::Range<usize>> {
    let envs = rows / n;
    let nb = envs / round_block_envs(n);
    (0..nb)
        .map(|b| b * envs / nb * n..(b + 1) * envs / nb * n)
        .collect()
}

/// `s` [rows, w] cut at the blocks' rows (consecutive, from row 0).
fn cut<'a>(
    mut s: &'a mut [f32],
    blocks: &[std::ops::Range<usize>],
    w: usize,
) -> Vec<&'a mut [f32]> {
    let mut parts = Vec::with_capacity(blocks.len());
    for b in blocks {
        let (head, rest) = s.split_at_mut(b.len() * w);
        parts.push(head);
        s = rest;
    }
    parts
}

/// The input half of a folded round's backward by blocks of envs, where [`round_fuses`]
/// (checked): [`backward`] with `opts` (no gate) writes dq', dk, dv and dscores, then
/// dx += dq' · m, dx += dv · wv and dx += dk, in that order (the composed round's:
/// `linear_backward_input_add` for each weight, then `add`), each block of whole envs on one
/// thread while its gradients are in cache; the products through [`super::tall::Panels`], so
/// the same bits. The weight gradients (Σ over all rows) are the caller's.
#[allow(clippy::too_many_arguments)]
pub fn round_backward(
    opts: AttnOpts,
    x: &[f32],
    [m, wv]: [&[f32]; 2],
    [q, v]: [&[f32]; 2],
    idx: &[u32],
    count: &[u32],
    out: &[f32],
    scores: &[f32],
    weights: &[f32],
    dout: &[f32],
    [dq, dk, dv]: [&mut [f32]; 3],
    dscores: &mut [f32],
    dx: &mut [f32],
    n_agents: usize,
    k_slots: usize,
    d: usize,
) {
    let (rows, ks) = (count.len(), k_slots + 1);
    check_round(
        "attention::round_backward",
        rows,
        n_agents,
        d,
        &[
            ("x", x.len(), rows * d),
            ("m", m.len(), d * d),
            ("wv", wv.len(), d * d),
            ("q", q.len(), rows * d),
            ("v", v.len(), rows * d),
            ("idx", idx.len(), rows * k_slots),
            ("out", out.len(), rows * d),
            ("scores", scores.len(), rows * ks),
            ("weights", weights.len(), rows * ks),
            ("dout", dout.len(), rows * d),
            ("dq", dq.len(), rows * d),
            ("dk", dk.len(), rows * d),
            ("dv", dv.len(), rows * d),
            ("dscores", dscores.len(), rows * ks),
            ("dx", dx.len(), rows * d),
        ],
    );
    use super::gemm::row_major;
    let pm = super::tall::Panels::new(m, row_major(d), d, d);
    let pv = super::tall::Panels::new(wv, row_major(d), d, d);
    let blocks = round_blocks(rows, n_agents);
    let parts: Vec<_> = blocks
        .iter()
        .cloned()
        .zip(cut(dq, &blocks, d))
        .zip(cut(dk, &blocks, d))
        .zip(cut(dv, &blocks, d))
        .zip(cut(dscores, &blocks, ks))
        .zip(cut(dx, &blocks, d))
        .collect();
    let level = super::simd::level();
    parts
        .into_par_iter()
        .for_each(|(((((rs, dq), dk), dv), dscores), dx)| {
            let r = rs.len();
            let (rd, rk) = (rs.start * d..rs.end * d, rs.start * ks..rs.end * ks);
            super::simd::with_level(level, || {
                backward(
                    opts,
                    &q[rd.clone()],
                    &x[rd.clone()],
                    &v[rd.clone()],
                    &idx[rs.start * k_slots..rs.end * k_slots],
                    &count[rs.clone()],
                    None,
                    &out[rd.clone()],
                    &scores[rk.clone()],
                    &weights[rk],
                    &dout[rd],
                    dq,
                    dk,
                    dv,
                    dscores,
                    n_agents,
                    k_slots,
                    d,
                )
            });
            pm.matmul(dq, row_major(d), dx, r, true, false);
            pv.matmul(dv, row_major(d), dx, r, true, false);
            super::activation::add(dk, dx, 1.0);
        });
}
