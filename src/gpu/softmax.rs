//! Launchers for `shaders/softmax.wgsl`: softmax, log-softmax, entropy (forward and backward) and
//! categorical sampling over rows [B, U] (B = E·N agent rows, U actions). One invocation per row.
//! Gradients are written (`=`). The sampling rule is documented in [`crate::cpu::softmax`].

use super::{grid_for, r, rw, Gpu, GpuBuf};
use crate::cpu::softmax::CAT_MAX_U;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    u: u32,
    ctr: u32,
    _pad: u32,
    key: [u32; 4],
}

const WG: u32 = 64;

/// Check sizes and record `entry` with bindings a, b (read) and out (written).
#[allow(clippy::too_many_arguments)]
fn launch(
    g: &Gpu,
    entry: &'static str,
    a: &GpuBuf,
    b: &GpuBuf,
    out: &GpuBuf,
    (a_len, b_len, out_len): (usize, usize, usize),
    rows: usize,
    p: Params,
) {
    for (name, buf, need) in [("a", a, a_len), ("b", b, b_len), ("out", out, out_len)] {
        assert!(
            buf.len() >= need,
            "softmax::{entry}: {name} holds {} < {need}",
            buf.len()
        );
    }
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    assert!(
        a_len.max(out_len) <= limit,
        "softmax::{entry}: {a_len} words exceed one binding"
    );
    if rows == 0 || p.u == 0 {
        return;
    }
    g.dispatch(
        "softmax",
        entry,
        &[],
        &p,
        &[r(a), r(b), rw(out)],
        grid_for(rows, WG),
    );
}

fn params(rows: usize, u: usize) -> Params {
    Params {
        rows: rows as u32,
        u: u as u32,
        ..Default::default()
    }
}

/// y [B, U] = softmax(x [B, U]) per row.
pub fn softmax_forward(g: &Gpu, x: &GpuBuf, y: &GpuBuf, rows: usize, u: usize) {
    let n = rows * u;
    launch(
        g,
        "softmax_forward",
        x,
        x,
        y,
        (n, 0, n),
        rows,
        params(rows, u),
    );
}

/// y [B, U] = log_softmax(x [B, U]) per row.
pub fn log_softmax_forward(g: &Gpu, x: &GpuBuf, y: &GpuBuf, rows: usize, u: usize) {
    let n = rows * u;
    launch(
        g,
        "log_softmax_forward",
        x,
        x,
        y,
        (n, 0, n),
        rows,
        params(rows, u),
    );
}

/// Backward of `y = softmax(x)`: dx [B, U] = y ⊙ (dy − Σ dy⊙y) from y, dy [B, U] (written).
pub fn softmax_backward(g: &Gpu, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, rows: usize, u: usize) {
    let n = rows * u;
    launch(
        g,
        "softmax_backward",
        y,
        dy,
        dx,
        (n, n, n),
        rows,
        params(rows, u),
    );
}

/// Backward of `y = log_softmax(x)`: dx [B, U] = dy − e^y · Σ dy from y, dy [B, U] (written).
pub fn log_softmax_backward(g: &Gpu, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, rows: usize, u: usize) {
    let n = rows * u;
    launch(
        g,
        "log_softmax_backward",
        y,
        dy,
        dx,
        (n, n, n),
        rows,
        params(rows, u),
    );
}

/// H [B] = −Σ p log p with p = softmax(x [B, U]).
pub fn entropy_forward(g: &Gpu, x: &GpuBuf, h: &GpuBuf, rows: usize, u: usize) {
    launch(
        g,
        "entropy_forward",
        x,
        x,
        h,
        (rows * u, 0, rows),
        rows,
        params(rows, u),
    );
}

/// Backward of `H = −Σ p log p`: dx [B, U] = −dH · p ⊙ (log p + H) from the logits x [B, U] and
/// dH [B] (written).
pub fn entropy_backward(g: &Gpu, x: &GpuBuf, dh: &GpuBuf, dx: &GpuBuf, rows: usize, u: usize) {
    let n = rows * u;
    launch(
        g,
        "entropy_backward",
        x,
        dh,
        dx,
        (n, rows, n),
        rows,
        params(rows, u),
    );
}

/// w [B, U] (u32): the sampler's integer weights of the logits x [B, U] (for tests and
/// inspection; `categorical_sample` recomputes them).
pub fn categorical_weights(g: &Gpu, x: &GpuBuf, w: &GpuBuf, rows: usize, u: usize) {
    assert!(
        (1..=CAT_MAX_U).contains(&u),
        "categorical_weights: U = {u} not in 1..={CAT_MAX_U}"
    );
    let n = rows * u;
    launch(
        g,
        "categorical_weights",
        x,
        x,
        w,
        (n, 0, n),
        rows,
        params(rows, u),
    );
}

/// action [B] (u32) ~ softmax(x [B, U]), drawn at counter `ctr` of the stream
/// `[key[0], key[1], row, key[3]]` (key[2] is replaced by the row index).
pub fn categorical_sample(
    g: &Gpu,
    x: &GpuBuf,
    actions: &GpuBuf,
    rows: usize,
    u: usize,
    key: [u32; 4],
    ctr: u32,
) {
    assert!(
        (1..=CAT_MAX_U).contains(&u),
        "categorical_sample: U = {u} not in 1..={CAT_MAX_U}"
    );
    let p = Params {
        ctr,
        key,
        ..params(rows, u)
    };
    launch(
        g,
        "categorical_sample",
        x,
        x,
        actions,
        (rows * u, 0, rows),
        rows,
        p,
    );
}
