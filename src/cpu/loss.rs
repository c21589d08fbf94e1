//! Per-row losses and their gradients; twin of `shaders/loss.wgsl` (`gpu::loss`).
//!
//! B rows, U actions. Every loss is l_b = scale·mask_b·(row term): the caller picks `scale`
//! (1/count for a mean) and reduces l [B] with [`crate::cpu::reduce`]. `mask` [B] is optional and
//! 0/1: a row whose mask is 0 gets l_b = 0 and a zero gradient whatever its inputs hold (NaN
//! padding included); any other value multiplies the row. Losses are terminal, so their gradients
//! are activation gradients and are written (`=`).
//!
//! These plain loops are the reference (generic over [`Real`], run at f64 by the gradient checks)
//! and also the f32 path the backend runs: one pass over B rows costs microseconds.

use super::Real;

/// scale·mask_r, or None for a masked-out row.
fn row_scale<R: Real>(scale: R, mask: Option<&[R]>, r: usize) -> Option<R> {
    match mask {
        None => Some(scale),
        Some(m) if m[r] == R::zero() => None,
        Some(m) => Some(scale * m[r]),
    }
}

fn check_rows<R>(what: &str, rows: usize, bufs: &[(&str, usize)], mask: Option<&[R]>) {
    for (name, len) in bufs {
        assert!(
            *len >= rows,
            "loss::{what}: `{name}` holds {len} values, fewer than the {rows} rows"
        );
    }
    if let Some(m) = mask {
        assert!(
            m.len() >= rows,
            "loss::{what}: mask holds {} values, fewer than the {rows} rows",
            m.len()
        );
    }
}

// ---------------------------------------------------------------- MSE (TD loss)

/// l [B] = scale·mask·(pred − target)².  pred [B], target [B], mask [B]?, l [B] (written).
pub fn mse_forward<R: Real>(
    pred: &[R],
    target: &[R],
    mask: Option<&[R]>,
    loss: &mut [R],
    rows: usize,
    scale: R,
) {
    check_rows(
        "mse_forward",
        rows,
        &[
            ("pred", pred.len()),
            ("target", target.len()),
            ("loss", loss.len()),
        ],
        mask,
    );
    for r in 0..rows {
        loss[r] = match row_scale(scale, mask, r) {
            None => R::zero(),
            Some(s) => {
                let d = pred[r] - target[r];
                s * d * d
            }
        };
    }
}

/// Inverts `l = scale·mask·(pred − target)²`:
/// dpred [B] = 2·scale·mask·(pred − target) (written).
pub fn mse_backward<R: Real>(
    pred: &[R],
    target: &[R],
    mask: Option<&[R]>,
    dpred: &mut [R],
    rows: usize,
    scale: R,
) {
    check_rows(
        "mse_backward",
        rows,
        &[
            ("pred", pred.len()),
            ("target", target.len()),
            ("dpred", dpred.len()),
        ],
        mask,
    );
    for r in 0..rows {
        dpred[r] = match row_scale(scale, mask, r) {
            None => R::zero(),
            Some(s) => R::lit(2.0) * s * (pred[r] - target[r]),
        };
    }
}

// ---------------------------------------------------------------- BCE with logits

/// σ(x), without overflow for either sign.
pub fn sigmoid<R: Real>(x: R) -> R {
    if x >= R::zero() {
        R::one() / (R::one() + (-x).exp())
    } else {
        let e = x.exp();
        e / (R::one() + e)
    }
}

fn bce_scale<R: Real>(scale: R, mask: Option<&[R]>, weight: Option<&[R]>, r: usize) -> Option<R> {
    row_scale(scale, mask, r).map(|s| match weight {
        Some(w) => s * w[r],
        None => s,
    })
}

/// l [B] = scale·mask·w·(max(x, 0) − x·y + log(1 + exp(−|x|))), numerically stable for any x.
/// logit x [B], label y [B] (0/1, or a soft label in [0, 1]), weight w [B]?, mask [B]?,
/// l [B] (written).
#[allow(clippy::too_many_arguments)]
pub fn bce_forward<R: Real>(
    logit: &[R],
    label: &[R],
    weight: Option<&[R]>,
    mask: Option<&[R]>,
    loss: &mut [R],
    rows: usize,
    scale: R,
) {
    check_rows(
        "bce_forward",
        rows,
        &[
            ("logit", logit.len()),
            ("label", label.len()),
            ("loss", loss.len()),
        ],
        mask,
    );
    if let Some(w) = weight {
        check_rows::<R>("bce_forward", rows, &[("weight", w.len())], None);
    }
    for r in 0..rows {
        loss[r] = match bce_scale(scale, mask, weight, r) {
            None => R::zero(),
            Some(s) => {
                let (x, y) = (logit[r], label[r]);
                s * (x.max(R::zero()) - x * y + (-x.abs()).exp().ln_1p())
            }
        };
    }
}

/// Inverts `l = scale·mask·w·(max(x, 0) − x·y + log(1 + exp(−|x|)))`:
/// dlogit [B] = scale·mask·w·(σ(x) − y) (written).
#[allow(clippy::too_many_arguments)]
pub fn bce_backward<R: Real>(
    logit: &[R],
    label: &[R],
    weight: Option<&[R]>,
    mask: Option<&[R]>,
    dlogit: &mut [R],
    rows: usize,
    scale: R,
) {
    check_rows(
        "bce_backward",
        rows,
        &[
            ("logit", logit.len()),
            ("label", label.len()),
            ("dlogit", dlogit.len()),
        ],
        mask,
    );
    if let Some(w) = weight {
        check_rows::<R>("bce_backward", rows, &[("weight", w.len())], None);
    }
    for r in 0..rows {
        dlogit[r] = match bce_scale(scale, mask, weight, r) {
            None => R::zero(),
            Some(s) => s * (sigmoid(logit[r]) - label[r]),
        };
    }
}

// ---------------------------------------------------------------- REINFORCE with baseline

/// The column of the taken action of a live row; out-of-range actions are clamped to U − 1
/// exactly as the shader does (such an action is a caller bug, caught in debug builds).
fn action_col(action: u32, cols: usize) -> usize {
    debug_assert!(
        (action as usize) < cols,
        "loss::pg: action {action} out of range for U = {cols}"
    );
    (action as usize).min(cols - 1)
}

/// l [B] = scale·mask·(−(G − b)·logp[a] + c_v·(G − b)²), the advantage G − b detached (a
/// constant) in the policy term. logp [B, U] (log-softmax output), action a [B], ret G [B],
/// value b [B], mask [B]?, l [B] (written). The entropy bonus lives in the softmax family.
#[allow(clippy::too_many_arguments)]
pub fn pg_forward<R: Real>(
    logp: &[R],
    action: &[u32],
    ret: &[R],
    value: &[R],
    mask: Option<&[R]>,
    loss: &mut [R],
    rows: usize,
    cols: usize,
    scale: R,
    c_v: R,
) {
    assert!(cols >= 1, "loss::pg_forward: U must be at least 1");
    check_rows(
        "pg_forward",
        rows,
        &[
            ("logp / U", logp.len() / cols),
            ("action", action.len()),
            ("ret", ret.len()),
            ("value", value.len()),
            ("loss", loss.len()),
        ],
        mask,
    );
    for r in 0..rows {
        loss[r] = match row_scale(scale, mask, r) {
            None => R::zero(),
            Some(s) => {
                let adv = ret[r] - value[r];
                let lp = logp[r * cols + action_col(action[r], cols)];
                s * (-adv * lp + c_v * adv * adv)
            }
        };
    }
}

/// Inverts `l = scale·mask·(−(G − b)·logp[a] + c_v·(G − b)²)` (advantage detached in the first
/// term):
///   dlogp [B, U] = −scale·mask·(G − b) in column a, 0 in the others (written, every column)
///   dvalue [B]   = −2·scale·mask·c_v·(G − b)                         (written)
#[allow(clippy::too_many_arguments)]
pub fn pg_backward<R: Real>(
    action: &[u32],
    ret: &[R],
    value: &[R],
    mask: Option<&[R]>,
    dlogp: &mut [R],
    dvalue: &mut [R],
    rows: usize,
    cols: usize,
    scale: R,
    c_v: R,
) {
    assert!(cols >= 1, "loss::pg_backward: U must be at least 1");
    check_rows(
        "pg_backward",
        rows,
        &[
            ("dlogp / U", dlogp.len() / cols),
            ("action", action.len()),
            ("ret", ret.len()),
            ("value", value.len()),
            ("dvalue", dvalue.len()),
        ],
        mask,
    );
    for r in 0..rows {
        let s = row_scale(scale, mask, r);
        let row = &mut dlogp[r * cols..(r + 1) * cols];
        row.fill(R::zero());
        match s {
            None => dvalue[r] = R::zero(),
            Some(s) => {
                let adv = ret[r] - value[r];
                row[action_col(action[r], cols)] = -s * adv;
                dvalue[r] = R::lit(-2.0) * s * c_v * adv;
            }
        }
    }
}

// ---------------------------------------------------------------- clipped surrogate (PPO)

/// One row's clipped surrogate: (ρ, clipped) with ρ = exp(logp[a] − old[a]); `clipped` when the
/// clip binds (A > 0 and ρ > 1 + ε, or A < 0 and ρ < 1 − ε), which leaves the row no policy
/// gradient.
fn pg_clip_ratio<R: Real>(lp: R, old: R, adv: R, clip: R) -> (R, bool) {
    let rho = (lp - old).exp();
    let clipped =
        (adv > R::zero() && rho > R::one() + clip) || (adv < R::zero() && rho < R::one() - clip);
    (rho, clipped)
}

/// l [B] = scale·mask·(−min(ρ·A, clamp(ρ, 1 − ε, 1 + ε)·A) + c_v·A²), PPO's clipped surrogate
/// with A = G − b detached and ρ = exp(logp[a] − old[a]) the ratio of the current policy to the
/// one that sampled a; clipped [B] (written) = 1 on a live row where the clip binds, else 0.
/// logp, old [B, U] (log-softmax outputs), action a [B], ret G [B], value b [B], mask [B]?,
/// ε = `clip` > 0. With logp = old every ρ is 1: the gradients are [`pg_backward`]'s, the loss
/// −A + c_v·A² where pg's is −A·logp[a] + c_v·A² (scaled).
#[allow(clippy::too_many_arguments)]
pub fn pg_clip_forward<R: Real>(
    logp: &[R],
    old: &[R],
    action: &[u32],
    ret: &[R],
    value: &[R],
    mask: Option<&[R]>,
    loss: &mut [R],
    clipped: &mut [R],
    rows: usize,
    cols: usize,
    scale: R,
    c_v: R,
    clip: R,
) {
    assert!(cols >= 1, "loss::pg_clip_forward: U must be at least 1");
    check_rows(
        "pg_clip_forward",
        rows,
        &[
            ("logp / U", logp.len() / cols),
            ("old / U", old.len() / cols),
            ("action", action.len()),
            ("ret", ret.len()),
            ("value", value.len()),
            ("loss", loss.len()),
            ("clipped", clipped.len()),
        ],
        mask,
    );
    for r in 0..rows {
        (loss[r], clipped[r]) = match row_scale(scale, mask, r) {
            None => (R::zero(), R::zero()),
            Some(s) => {
                let adv = ret[r] - value[r];
                let i = r * cols + action_col(action[r], cols);
                let (rho, c) = pg_clip_ratio(logp[i], old[i], adv, clip);
                let bound = rho.max(R::one() - clip).min(R::one() + clip);
                let surrogate = (rho * adv).min(bound * adv);
                let flag = if c { R::one() } else { R::zero() };
                (s * (-surrogate + c_v * adv * adv), flag)
            }
        };
    }
}

/// Inverts [`pg_clip_forward`] (advantage detached in the surrogate):
///   dlogp [B, U] = −scale·mask·ρ·A in column a where the clip does not bind, 0 elsewhere
///                  (written, every column)
///   dvalue [B]   = −2·scale·mask·c_v·A                                        (written)
#[allow(clippy::too_many_arguments)]
pub fn pg_clip_backward<R: Real>(
    logp: &[R],
    old: &[R],
    action: &[u32],
    ret: &[R],
    value: &[R],
    mask: Option<&[R]>,
    dlogp: &mut [R],
    dvalue: &mut [R],
    rows: usize,
    cols: usize,
    scale: R,
    c_v: R,
    clip: R,
) {
    assert!(cols >= 1, "loss::pg_clip_backward: U must be at least 1");
    check_rows(
        "pg_clip_backward",
        rows,
        &[
            ("logp / U", logp.len() / cols),
            ("old / U", old.len() / cols),
            ("dlogp / U", dlogp.len() / cols),
            ("action", action.len()),
            ("ret", ret.len()),
            ("value", value.len()),
            ("dvalue", dvalue.len()),
        ],
        mask,
    );
    for r in 0..rows {
        let row = &mut dlogp[r * cols..(r + 1) * cols];
        row.fill(R::zero());
        match row_scale(scale, mask, r) {
            None => dvalue[r] = R::zero(),
            Some(s) => {
                let adv = ret[r] - value[r];
                let a = action_col(action[r], cols);
                let i = r * cols + a;
                let (rho, clipped) = pg_clip_ratio(logp[i], old[i], adv, clip);
                if !clipped {
                    row[a] = -s * rho * adv;
                }
                dvalue[r] = R::lit(-2.0) * s * c_v * adv;
            }
        }
    }
}
