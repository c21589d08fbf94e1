//! Launchers for `shaders/loss.wgsl`: per-row losses l [B] and their gradients (written, `=`).
//! B rows, U actions; l_b = scale·mask_b·(row term), `mask` [B] optional (0 zeroes a row).
//! The scalar loss is `gpu::reduce::sum_all` of l. Twin: `cpu::loss`.

use super::{grid_for, r, rw, Gpu, GpuBuf};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    has_mask: u32,
    has_weight: u32,
    scale: f32,
    c_v: f32,
    clip: f32,
}

const WG: u32 = 64;

fn params(rows: usize, cols: usize, mask: Option<&GpuBuf>, weight: bool, scale: f32) -> Params {
    Params {
        rows: rows as u32,
        cols: cols as u32,
        has_mask: mask.is_some() as u32,
        has_weight: weight as u32,
        scale,
        c_v: 0.0,
        clip: 0.0,
    }
}

fn check(what: &str, rows: usize, bufs: &[(&str, Option<&GpuBuf>, usize)]) {
    for (name, b, per_row) in bufs {
        if let Some(b) = b {
            assert!(
                b.len() >= rows * per_row,
                "loss::{what}: `{name}` holds {} words, fewer than {rows}×{per_row}",
                b.len()
            );
        }
    }
}

/// Two-input row losses (mse, bce): bindings a, b, c, mask, act(alias), out.
#[allow(clippy::too_many_arguments)]
fn dispatch_rows(
    g: &Gpu,
    entry: &'static str,
    p: &Params,
    a: &GpuBuf,
    b: &GpuBuf,
    c: Option<&GpuBuf>,
    mask: Option<&GpuBuf>,
    out: &GpuBuf,
    rows: usize,
) {
    if rows == 0 {
        return;
    }
    let c = c.unwrap_or(a);
    let mask = mask.unwrap_or(a);
    g.dispatch(
        "loss",
        entry,
        &[],
        p,
        &[r(a), r(b), r(c), r(mask), r(a), rw(out)],
        grid_for(rows, WG),
    );
}

/// l [B] = scale·mask·(pred − target)².  pred [B], target [B], mask [B]?, loss [B] (written).
pub fn mse_forward(
    g: &Gpu,
    pred: &GpuBuf,
    target: &GpuBuf,
    mask: Option<&GpuBuf>,
    loss: &GpuBuf,
    rows: usize,
    scale: f32,
) {
    check(
        "mse_forward",
        rows,
        &[
            ("pred", Some(pred), 1),
            ("target", Some(target), 1),
            ("mask", mask, 1),
            ("loss", Some(loss), 1),
        ],
    );
    let p = params(rows, 1, mask, false, scale);
    dispatch_rows(g, "mse_forward", &p, pred, target, None, mask, loss, rows);
}

/// Inverts `l = scale·mask·(pred − target)²`: dpred [B] = 2·scale·mask·(pred − target) (written).
pub fn mse_backward(
    g: &Gpu,
    pred: &GpuBuf,
    target: &GpuBuf,
    mask: Option<&GpuBuf>,
    dpred: &GpuBuf,
    rows: usize,
    scale: f32,
) {
    check(
        "mse_backward",
        rows,
        &[
            ("pred", Some(pred), 1),
            ("target", Some(target), 1),
            ("mask", mask, 1),
            ("dpred", Some(dpred), 1),
        ],
    );
    let p = params(rows, 1, mask, false, scale);
    dispatch_rows(g, "mse_backward", &p, pred, target, None, mask, dpred, rows);
}

/// l [B] = scale·mask·w·(max(x, 0) − x·y + log(1 + exp(−|x|))) (stable BCE with logits).
/// logit x [B], label y [B], weight w [B]?, mask [B]?, loss [B] (written).
#[allow(clippy::too_many_arguments)]
pub fn bce_forward(
    g: &Gpu,
    logit: &GpuBuf,
    label: &GpuBuf,
    weight: Option<&GpuBuf>,
    mask: Option<&GpuBuf>,
    loss: &GpuBuf,
    rows: usize,
    scale: f32,
) {
    check(
        "bce_forward",
        rows,
        &[
            ("logit", Some(logit), 1),
            ("label", Some(label), 1),
            ("weight", weight, 1),
            ("mask", mask, 1),
            ("loss", Some(loss), 1),
        ],
    );
    let p = params(rows, 1, mask, weight.is_some(), scale);
    dispatch_rows(g, "bce_forward", &p, logit, label, weight, mask, loss, rows);
}

/// Inverts `l = scale·mask·w·(max(x, 0) − x·y + log(1 + exp(−|x|)))`:
/// dlogit [B] = scale·mask·w·(σ(x) − y) (written).
#[allow(clippy::too_many_arguments)]
pub fn bce_backward(
    g: &Gpu,
    logit: &GpuBuf,
    label: &GpuBuf,
    weight: Option<&GpuBuf>,
    mask: Option<&GpuBuf>,
    dlogit: &GpuBuf,
    rows: usize,
    scale: f32,
) {
    check(
        "bce_backward",
        rows,
        &[
            ("logit", Some(logit), 1),
            ("label", Some(label), 1),
            ("weight", weight, 1),
            ("mask", mask, 1),
            ("dlogit", Some(dlogit), 1),
        ],
    );
    let p = params(rows, 1, mask, weight.is_some(), scale);
    dispatch_rows(
        g,
        "bce_backward",
        &p,
        logit,
        label,
        weight,
        mask,
        dlogit,
        rows,
    );
}

/// l [B] = scale·mask·(−(G − b)·logp[a] + c_v·(G − b)²), advantage detached in the policy term.
/// logp [B, U], action a [B] u32, ret G [B], value b [B], mask [B]?, loss [B] (written).
/// Actions ≥ U are clamped to U − 1 (the CPU twin does the same).
#[allow(clippy::too_many_arguments)]
pub fn pg_forward(
    g: &Gpu,
    logp: &GpuBuf,
    action: &GpuBuf,
    ret: &GpuBuf,
    value: &GpuBuf,
    mask: Option<&GpuBuf>,
    loss: &GpuBuf,
    rows: usize,
    cols: usize,
    scale: f32,
    c_v: f32,
) {
    assert!(cols >= 1, "loss::pg_forward: U must be at least 1");
    check(
        "pg_forward",
        rows,
        &[
            ("logp", Some(logp), cols),
            ("action", Some(action), 1),
            ("ret", Some(ret), 1),
            ("value", Some(value), 1),
            ("mask", mask, 1),
            ("loss", Some(loss), 1),
        ],
    );
    if rows == 0 {
        return;
    }
    let p = Params {
        c_v,
        ..params(rows, cols, mask, false, scale)
    };
    let m = mask.unwrap_or(ret);
    g.dispatch(
        "loss",
        "pg_forward",
        &[],
        &p,
        &[r(logp), r(ret), r(value), r(m), r(action), rw(loss)],
        grid_for(rows, WG),
    );
}

/// Inverts `l = scale·mask·(−(G − b)·logp[a] + c_v·(G − b)²)` (advantage detached in the first
/// term):
///   dlogp [B, U] = −scale·mask·(G − b) in column a, 0 in the others (written, every column)
///   dvalue [B]   = −2·scale·mask·c_v·(G − b)                         (written)
#[allow(clippy::too_many_arguments)]
pub fn pg_backward(
    g: &Gpu,
    action: &GpuBuf,
    ret: &GpuBuf,
    value: &GpuBuf,
    mask: Option<&GpuBuf>,
    dlogp: &GpuBuf,
    dvalue: &GpuBuf,
    rows: usize,
    cols: usize,
    scale: f32,
    c_v: f32,
) {
    assert!(cols >= 1, "loss::pg_backward: U must be at least 1");
    check(
        "pg_backward",
        rows,
        &[
            ("action", Some(action), 1),
            ("ret", Some(ret), 1),
            ("value", Some(value), 1),
            ("mask", mask, 1),
            ("dlogp", Some(dlogp), cols),
            ("dvalue", Some(dvalue), 1),
        ],
    );
    if rows == 0 {
        return;
    }
    let p = Params {
        c_v,
        ..params(rows, cols, mask, false, scale)
    };
    let m = mask.unwrap_or(ret);
    // Binding 1 (logp) is not read by the backward; `ret` stands in for it.
    g.dispatch(
        "loss",
        "pg_backward",
        &[],
        &p,
        &[
            r(ret),
            r(ret),
            r(value),
            r(m),
            r(action),
            rw(dlogp),
            rw(dvalue),
        ],
        grid_for(rows, WG),
    );
}

/// The clipped surrogate's bindings, shared by its forward and backward: logp, ret, value,
/// mask, action, out, out2, old.
#[allow(clippy::too_many_arguments)]
fn dispatch_pg_clip(
    g: &Gpu,
    entry: &'static str,
    logp: &GpuBuf,
    old: &GpuBuf,
    action: &GpuBuf,
    ret: &GpuBuf,
    value: &GpuBuf,
    mask: Option<&GpuBuf>,
    out: (&GpuBuf, usize),
    out2: &GpuBuf,
    rows: usize,
    cols: usize,
    scale: f32,
    c_v: f32,
    clip: f32,
) {
    assert!(cols >= 1, "loss::{entry}: U must be at least 1");
    check(
        entry,
        rows,
        &[
            ("logp", Some(logp), cols),
            ("old", Some(old), cols),
            ("action", Some(action), 1),
            ("ret", Some(ret), 1),
            ("value", Some(value), 1),
            ("mask", mask, 1),
            ("out", Some(out.0), out.1),
            ("out2", Some(out2), 1),
        ],
    );
    if rows == 0 {
        return;
    }
    let p = Params {
        c_v,
        clip,
        ..params(rows, cols, mask, false, scale)
    };
    let m = mask.unwrap_or(ret);
    g.dispatch(
        "loss",
        entry,
        &[],
        &p,
        &[
            r(logp),
            r(ret),
            r(value),
            r(m),
            r(action),
            rw(out.0),
            rw(out2),
            r(old),
        ],
        grid_for(rows, WG),
    );
}

/// l [B] = scale·mask·(−min(ρ·A, clamp(ρ, 1 − ε, 1 + ε)·A) + c_v·A²), A = G − b detached and
/// ρ = exp(logp[a] − old[a]); clipped [B] = 1 on a live row where the clip binds, else 0 (both
/// written). logp, old [B, U], action a [B] u32, ret G [B], value b [B], mask [B]?, ε = `clip`.
#[allow(clippy::too_many_arguments)]
pub fn pg_clip_forward(
    g: &Gpu,
    logp: &GpuBuf,
    old: &GpuBuf,
    action: &GpuBuf,
    ret: &GpuBuf,
    value: &GpuBuf,
    mask: Option<&GpuBuf>,
    loss: &GpuBuf,
    clipped: &GpuBuf,
    rows: usize,
    cols: usize,
    scale: f32,
    c_v: f32,
    clip: f32,
) {
    dispatch_pg_clip(
        g,
        "pg_clip_forward",
        logp,
        old,
        action,
        ret,
        value,
        mask,
        (loss, 1),
        clipped,
        rows,
        cols,
        scale,
        c_v,
        clip,
    );
}

/// Inverts [`pg_clip_forward`] (advantage detached in the surrogate):
///   dlogp [B, U] = −scale·mask·ρ·A in column a where the clip does not bind, 0 elsewhere
///   dvalue [B]   = −2·scale·mask·c_v·A                                  (both written)
#[allow(clippy::too_many_arguments)]
pub fn pg_clip_backward(
    g: &Gpu,
    logp: &GpuBuf,
    old: &GpuBuf,
    action: &GpuBuf,
    ret: &GpuBuf,
    value: &GpuBuf,
    mask: Option<&GpuBuf>,
    dlogp: &GpuBuf,
    dvalue: &GpuBuf,
    rows: usize,
    cols: usize,
    scale: f32,
    c_v: f32,
    clip: f32,
) {
    dispatch_pg_clip(
        g,
        "pg_clip_backward",
        logp,
        old,
        action,
        ret,
        value,
        mask,
        (dlogp, cols),
        dvalue,
        rows,
        cols,
        scale,
        c_v,
        clip,
    );
}
