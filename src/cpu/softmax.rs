//! CPU twin of `shaders/softmax.wgsl` (`gpu::softmax`): softmax, log-softmax and entropy over rows
//! [B, U] (B = E·N agent rows, U actions) with their backwards, and categorical sampling.
//! The float kernels are generic over [`Real`] (f64 for the gradient checks), rows split across
//! both cores in blocks of [`ROW_CHUNK`], each row computed by the same loop as the plain
//! version. Every row is max-subtracted (stable for any finite logits). Gradients are written.
//!
//! # Categorical sampling: the exact rule
//! For row b with finite logits x [U] (1 ≤ U ≤ 255), key `[seed, stream, ·, b2]` and counter c:
//! 1. m = max_j x_j; d_j = x_j − m (f32, ≤ 0).
//! 2. Integer weights w_j ≈ 2^24·e^(d_j) ([`cat_weight`]): t = max(d_j · LOG2E_Q16, −25·2^16)
//!    (f32, LOG2E_Q16 = f32(log2 e · 2^16) = 94548.4609375), q = ⌊−t⌋ (u32), n = q >> 16,
//!    f = q & 0xFFFF; acc = 2^31, and for every set bit i of f, acc = ⌊acc · EXP2_Q31[i] / 2^31⌋
//!    with EXP2_Q31[i] = round(2^31 · 2^(−2^i/2^16)); w_j = (acc >> 7) >> n. So w_j is 2^24 at the
//!    row's maximum and approximates 2^24 · 2^(−q/2^16) to ~1e-5 relative (weights under 2^-25 of
//!    the maximum are 0: such actions are never drawn).
//! 3. total = Σ_j w_j (< 2^32 since U ≤ 255); k = rng_u32([seed, stream, b, b2], c) >> 8, i.e.
//!    u = k·2^-24 = `rng_uniform(key with a = row, c)`; threshold T = ⌊k·total / 2^24⌋ = ⌊u·total⌋
//!    (exact, 64-bit product).
//! 4. action = the first j with w_0 + … + w_j > T (exists, since T < total).
//!
//! Only the two f32 operations in step 1–2 (one subtraction, one multiplication by a constant,
//! both correctly rounded in IEEE and in WGSL, and no fused multiply-add is possible between
//! them) touch floats; everything after is integer. Hence CPU and GPU choose the same action.
//! P(action = j) = w_j / total, i.e. softmax(x)_j up to the ~1e-5 relative quantisation of w.

use super::rng::rng_u32;
use super::{Real, ROW_CHUNK};
use rayon::prelude::*;

fn check(what: &str, lens: &[(&str, usize, usize)]) {
    for &(name, have, need) in lens {
        assert!(have >= need, "{what}: {name} holds {have} < {need}");
    }
}

/// Run `f(row, out_row)` over the rows of `out` [B, out_width] in parallel blocks.
fn per_row<T: Send>(
    out: &mut [T],
    out_width: usize,
    rows: usize,
    f: impl Fn(usize, &mut [T]) + Sync,
) {
    if out_width == 0 {
        return;
    }
    out[..rows * out_width]
        .par_chunks_mut(ROW_CHUNK * out_width)
        .enumerate()
        .for_each(|(c, blk)| {
            for (i, o) in blk.chunks_exact_mut(out_width).enumerate() {
                f(c * ROW_CHUNK + i, o);
            }
        });
}

fn max_of<R: Real>(x: &[R]) -> R {
    x[1..].iter().fold(x[0], |m, &v| m.max(v))
}

/// (m, log Σ_j e^(x_j − m)) of one row.
fn max_lse<R: Real>(x: &[R]) -> (R, R) {
    let m = max_of(x);
    let s: R = x.iter().fold(R::zero(), |s, &v| s + (v - m).exp());
    (m, s.ln())
}

/// y [B, U] = softmax(x [B, U]) per row: e^(x−m) / Σ e^(x−m).
pub fn softmax_forward<R: Real>(x: &[R], y: &mut [R], rows: usize, u: usize) {
    check(
        "softmax_forward",
        &[("x", x.len(), rows * u), ("y", y.len(), rows * u)],
    );
    per_row(y, u, rows, |r, yr| {
        let xr = &x[r * u..(r + 1) * u];
        let m = max_of(xr);
        let s = xr.iter().fold(R::zero(), |s, &v| s + (v - m).exp());
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = (v - m).exp() / s;
        }
    });
}

/// y [B, U] = log_softmax(x [B, U]) per row: x − m − log Σ e^(x−m).
pub fn log_softmax_forward<R: Real>(x: &[R], y: &mut [R], rows: usize, u: usize) {
    check(
        "log_softmax_forward",
        &[("x", x.len(), rows * u), ("y", y.len(), rows * u)],
    );
    per_row(y, u, rows, |r, yr| {
        let xr = &x[r * u..(r + 1) * u];
        let (m, lse) = max_lse(xr);
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = v - m - lse;
        }
    });
}

/// Backward of `y = softmax(x)` from the saved y [B, U]: dx = y ⊙ (dy − Σ dy⊙y) (written).
pub fn softmax_backward<R: Real>(y: &[R], dy: &[R], dx: &mut [R], rows: usize, u: usize) {
    let n = rows * u;
    check(
        "softmax_backward",
        &[("y", y.len(), n), ("dy", dy.len(), n), ("dx", dx.len(), n)],
    );
    per_row(dx, u, rows, |r, dxr| {
        let (yr, gr) = (&y[r * u..(r + 1) * u], &dy[r * u..(r + 1) * u]);
        let d = yr.iter().zip(gr).fold(R::zero(), |s, (&a, &g)| s + g * a);
        for ((o, &a), &g) in dxr.iter_mut().zip(yr).zip(gr) {
            *o = a * (g - d);
        }
    });
}

/// Backward of `y = log_softmax(x)` from the saved y [B, U]: dx = dy − e^y · Σ dy (written).
pub fn log_softmax_backward<R: Real>(y: &[R], dy: &[R], dx: &mut [R], rows: usize, u: usize) {
    let n = rows * u;
    check(
        "log_softmax_backward",
        &[("y", y.len(), n), ("dy", dy.len(), n), ("dx", dx.len(), n)],
    );
    per_row(dx, u, rows, |r, dxr| {
        let (yr, gr) = (&y[r * u..(r + 1) * u], &dy[r * u..(r + 1) * u]);
        let s = gr.iter().fold(R::zero(), |s, &g| s + g);
        for ((o, &a), &g) in dxr.iter_mut().zip(yr).zip(gr) {
            *o = g - a.exp() * s;
        }
    });
}

/// H = −Σ_j p_j log p_j of one row of logits (log p = x − m − lse).
fn row_entropy<R: Real>(x: &[R], m: R, lse: R) -> R {
    x.iter().fold(R::zero(), |h, &v| {
        let lp = v - m - lse;
        h - lp.exp() * lp
    })
}

/// H [B] = −Σ_j p_j log p_j with p = softmax(x [B, U]) per row.
pub fn entropy_forward<R: Real>(x: &[R], h: &mut [R], rows: usize, u: usize) {
    check(
        "entropy_forward",
        &[("x", x.len(), rows * u), ("h", h.len(), rows)],
    );
    per_row(h, 1, rows, |r, hr| {
        let xr = &x[r * u..(r + 1) * u];
        let (m, lse) = max_lse(xr);
        hr[0] = row_entropy(xr, m, lse);
    });
}

/// Backward of `H = −Σ p log p, p = softmax(x)` from the logits x [B, U] and upstream dH [B]:
/// dx_j = −dH · p_j (log p_j + H) (written).
pub fn entropy_backward<R: Real>(x: &[R], dh: &[R], dx: &mut [R], rows: usize, u: usize) {
    let n = rows * u;
    check(
        "entropy_backward",
        &[
            ("x", x.len(), n),
            ("dH", dh.len(), rows),
            ("dx", dx.len(), n),
        ],
    );
    per_row(dx, u, rows, |r, dxr| {
        let xr = &x[r * u..(r + 1) * u];
        let (m, lse) = max_lse(xr);
        let h = row_entropy(xr, m, lse);
        for (o, &v) in dxr.iter_mut().zip(xr) {
            let lp = v - m - lse;
            *o = -dh[r] * lp.exp() * (lp + h);
        }
    });
}

/// round(2^31 · 2^(−2^i / 2^16)), i = 0..15 (the same literals as in `shaders/softmax.wgsl`).
pub const EXP2_Q31: [u32; 16] = [
    2147460935, 2147438222, 2147392798, 2147301951, 2147120270, 2146756953, 2146030505, 2144578345,
    2141676973, 2135885998, 2124350982, 2101467502, 2056437387, 1969251188, 1805811301, 1518500250,
];
/// f32(log2(e) · 2^16), written out exactly (the same literal as in the shader).
#[allow(clippy::excessive_precision)]
pub const LOG2E_Q16: f32 = 94548.4609375;
/// Clamp of the weight exponent: 25 · 2^16 (weights below 2^-25 of the maximum are 0).
pub const CAT_LIMIT: f32 = 1_638_400.0;
/// The largest U the sampler accepts (Σ of U weights ≤ 2^24 each must fit in u32).
pub const CAT_MAX_U: usize = 255;

/// The sampler's integer weight ≈ 2^24 · e^d of a max-subtracted logit d ≤ 0 (rule step 2).
#[inline]
pub fn cat_weight(d: f32) -> u32 {
    let t = (d * LOG2E_Q16).max(-CAT_LIMIT);
    let q = (-t) as u32;
    let n = q >> 16;
    let f = q & 0xFFFF;
    let mut acc: u32 = 0x8000_0000;
    for (i, &c) in EXP2_Q31.iter().enumerate() {
        if (f >> i) & 1 != 0 {
            acc = ((acc as u64 * c as u64) >> 31) as u32;
        }
    }
    (acc >> 7) >> n
}

fn row_weights(xr: &[f32], w: &mut [u32]) {
    let m = xr[1..].iter().fold(xr[0], |m, &v| m.max(v));
    for (o, &v) in w.iter_mut().zip(xr) {
        *o = cat_weight(v - m);
    }
}

/// w [B, U] (u32): the sampler's integer weights of logits x [B, U] (rule steps 1–2).
pub fn categorical_weights(x: &[f32], w: &mut [u32], rows: usize, u: usize) {
    assert!(
        (1..=CAT_MAX_U).contains(&u),
        "categorical_weights: U = {u} not in 1..={CAT_MAX_U}"
    );
    check(
        "categorical_weights",
        &[("x", x.len(), rows * u), ("w", w.len(), rows * u)],
    );
    per_row(w, u, rows, |r, wr| row_weights(&x[r * u..(r + 1) * u], wr));
}

/// action [B] (u32) ~ softmax(x [B, U]) per row, drawn at counter `ctr` of the stream
/// `[key[0], key[1], row, key[3]]` (key[2] is replaced by the row index); the exact rule is in
/// the module docs.
pub fn categorical_sample(
    x: &[f32],
    actions: &mut [u32],
    rows: usize,
    u: usize,
    key: [u32; 4],
    ctr: u32,
) {
    assert!(
        (1..=CAT_MAX_U).contains(&u),
        "categorical_sample: U = {u} not in 1..={CAT_MAX_U}"
    );
    check(
        "categorical_sample",
        &[("x", x.len(), rows * u), ("actions", actions.len(), rows)],
    );
    per_row(actions, 1, rows, |r, out| {
        let mut w = [0u32; CAT_MAX_U];
        let w = &mut w[..u];
        row_weights(&x[r * u..(r + 1) * u], w);
        let total: u32 = w.iter().sum();
        let k = rng_u32([key[0], key[1], r as u32, key[3]], ctr) >> 8;
        let thr = ((k as u64 * total as u64) >> 24) as u32;
        let mut cum = 0u32;
        out[0] = (u - 1) as u32;
        for (j, &wj) in w.iter().enumerate() {
            cum += wj;
            if cum > thr {
                out[0] = j as u32;
                break;
            }
        }
    });
}
