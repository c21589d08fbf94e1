//! Launchers for `shaders/activation.wgsl`: relu, leaky_relu (slope 0.01), tanh and sigmoid
//! forward/backward on flat buffers [n], and the feature-axis plumbing `concat`, `split`, `add`,
//! `fill` on row-major [B, ·] tensors, and `mul` (y ⊙= x, masks). Activation gradients are
//! written (`=`); `split` can accumulate (`+=`) for tensors with several consumers; `add`
//! accumulates by definition.

use super::{grid_for, r, rw, Gpu, GpuBuf};
pub use crate::cpu::activation::Act;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    cols: u32,
    wide: u32,
    off: u32,
    accumulate: u32,
    alpha: f32,
    value: f32,
    _pad: u32,
}

const WG: u32 = 256;

/// Pieces `(offset, len)` of a flat launch over `n` words so that every view fits one binding
/// (`max_storage_buffer_binding_size`); offsets are multiples of 64 words (256 bytes), so views
/// keep the storage offset alignment. Empty for n = 0.
pub(crate) fn flat_chunks(g: &Gpu, n: usize) -> Vec<(usize, usize)> {
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    let chunk = (limit / 64 * 64).max(64);
    (0..n)
        .step_by(chunk)
        .map(|o| (o, chunk.min(n - o)))
        .collect()
}

fn binding_limit(g: &Gpu) -> usize {
    (g.limits().max_storage_buffer_binding_size / 4) as usize
}

/// One flat elementwise launch: `a`, `b` read, `out` written, over [n] in binding-sized pieces.
fn elementwise(
    g: &Gpu,
    entry: &'static str,
    a: &GpuBuf,
    b: &GpuBuf,
    out: &GpuBuf,
    n: usize,
    p: Params,
) {
    for buf in [a, b, out] {
        assert!(
            buf.len() >= n,
            "activation::{entry}: a buffer holds {} < {n}",
            buf.len()
        );
    }
    for (off, len) in flat_chunks(g, n) {
        let (av, bv, ov) = (a.slice(off, len), b.slice(off, len), out.slice(off, len));
        let p = Params { n: len as u32, ..p };
        g.dispatch(
            "activation",
            entry,
            &[],
            &p,
            &[r(&av), r(&bv), rw(&ov)],
            grid_for(len, WG),
        );
    }
}

/// y [n] = act(x [n]) (written).
pub fn forward(g: &Gpu, act: Act, x: &GpuBuf, y: &GpuBuf, n: usize) {
    elementwise(g, act.forward_name(), x, x, y, n, Params::default());
}

/// dx [n] = dy [n] · act'(from the saved output y [n]) (written).
pub fn backward(g: &Gpu, act: Act, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, n: usize) {
    elementwise(g, act.backward_name(), y, dy, dx, n, Params::default());
}

/// y [n] = max(x, 0).
pub fn relu_forward(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize) {
    forward(g, Act::Relu, x, y, n)
}
/// dx [n] = dy · [y > 0] (inverts `y = max(x, 0)`; written).
pub fn relu_backward(g: &Gpu, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, n: usize) {
    backward(g, Act::Relu, y, dy, dx, n)
}
/// y [n] = x > 0 ? x : 0.01·x.
pub fn leaky_relu_forward(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize) {
    forward(g, Act::LeakyRelu, x, y, n)
}
/// dx [n] = dy · (y > 0 ? 1 : 0.01) (inverts `y = x > 0 ? x : 0.01·x`; written).
pub fn leaky_relu_backward(g: &Gpu, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, n: usize) {
    backward(g, Act::LeakyRelu, y, dy, dx, n)
}
/// y [n] = tanh(x).
pub fn tanh_forward(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize) {
    forward(g, Act::Tanh, x, y, n)
}
/// dx [n] = dy · (1 − y²) (inverts `y = tanh(x)`; written).
pub fn tanh_backward(g: &Gpu, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, n: usize) {
    backward(g, Act::Tanh, y, dy, dx, n)
}
/// y [n] = 1 / (1 + e^−x).
pub fn sigmoid_forward(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize) {
    forward(g, Act::Sigmoid, x, y, n)
}
/// dx [n] = dy · y · (1 − y) (inverts `y = 1 / (1 + e^−x)`; written).
pub fn sigmoid_backward(g: &Gpu, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, n: usize) {
    backward(g, Act::Sigmoid, y, dy, dx, n)
}

/// dst [B, wide] columns [off, off + cols) = src [B, cols] (written; other columns untouched).
pub fn concat(
    g: &Gpu,
    src: &GpuBuf,
    dst: &GpuBuf,
    rows: usize,
    cols: usize,
    wide: usize,
    off: usize,
) {
    assert!(
        off + cols <= wide,
        "concat: columns [{off}, {}) exceed width {wide}",
        off + cols
    );
    assert!(
        src.len() >= rows * cols,
        "concat: src holds {} < {rows}×{cols}",
        src.len()
    );
    assert!(
        dst.len() >= rows * wide,
        "concat: dst holds {} < {rows}×{wide}",
        dst.len()
    );
    assert!(
        rows * wide <= binding_limit(g),
        "concat: {rows}×{wide} exceeds one binding"
    );
    let n = rows * cols;
    if n == 0 {
        return;
    }
    let p = Params {
        n: n as u32,
        cols: cols as u32,
        wide: wide as u32,
        off: off as u32,
        ..Default::default()
    };
    g.dispatch(
        "activation",
        "concat",
        &[],
        &p,
        &[r(src), r(src), rw(dst)],
        grid_for(n, WG),
    );
}

/// dst [B, cols] = (or, with `accumulate`, +=) src [B, wide] columns [off, off + cols).
#[allow(clippy::too_many_arguments)]
pub fn split(
    g: &Gpu,
    src: &GpuBuf,
    dst: &GpuBuf,
    rows: usize,
    wide: usize,
    off: usize,
    cols: usize,
    accumulate: bool,
) {
    assert!(
        off + cols <= wide,
        "split: columns [{off}, {}) exceed width {wide}",
        off + cols
    );
    assert!(
        src.len() >= rows * wide,
        "split: src holds {} < {rows}×{wide}",
        src.len()
    );
    assert!(
        dst.len() >= rows * cols,
        "split: dst holds {} < {rows}×{cols}",
        dst.len()
    );
    assert!(
        rows * wide <= binding_limit(g),
        "split: {rows}×{wide} exceeds one binding"
    );
    let n = rows * cols;
    if n == 0 {
        return;
    }
    let p = Params {
        n: n as u32,
        cols: cols as u32,
        wide: wide as u32,
        off: off as u32,
        accumulate: accumulate as u32,
        ..Default::default()
    };
    g.dispatch(
        "activation",
        "split",
        &[],
        &p,
        &[r(src), r(src), rw(dst)],
        grid_for(n, WG),
    );
}

/// y [n] += alpha · x [n].
pub fn add(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize, alpha: f32) {
    elementwise(
        g,
        "add",
        x,
        x,
        y,
        n,
        Params {
            alpha,
            ..Default::default()
        },
    );
}

/// y [n] *= x [n] elementwise (masks).
pub fn mul(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize) {
    elementwise(g, "mul", x, x, y, n, Params::default());
}

/// y [n] = value.
pub fn fill(g: &Gpu, y: &GpuBuf, n: usize, value: f32) {
    assert!(y.len() >= n, "fill: buffer holds {} < {n}", y.len());
    for (off, len) in flat_chunks(g, n) {
        let v = y.slice(off, len);
        let p = Params {
            n: len as u32,
            value,
            ..Default::default()
        };
        g.dispatch("activation", "fill", &[], &p, &[rw(&v)], grid_for(len, WG));
    }
}

/// y [n] f32 = x [n] u32 as f32 (masks from u32 flags).
pub fn cast_u32_f32(g: &Gpu, x: &GpuBuf, y: &GpuBuf, n: usize) {
    elementwise(g, "cast_u32_f32", x, x, y, n, Params::default());
}

/// a [B] u32 = argmax_j x [B, cols], ties to the lowest j. Rows are not chunked: B·cols must
/// fit one binding.
pub fn argmax_rows(g: &Gpu, x: &GpuBuf, a: &GpuBuf, rows: usize, cols: usize) {
    assert!(cols >= 1, "argmax_rows: cols must be ≥ 1");
    assert!(
        x.len() >= rows * cols && a.len() >= rows,
        "argmax_rows: buffers too short"
    );
    assert!(
        rows * cols <= binding_limit(g),
        "argmax_rows: B·cols exceeds one binding"
    );
    if rows == 0 {
        return;
    }
    let p = Params {
        n: rows as u32,
        cols: cols as u32,
        ..Default::default()
    };
    let (xv, av) = (x.slice(0, rows * cols), a.slice(0, rows));
    g.dispatch(
        "activation",
        "argmax_rows",
        &[],
        &p,
        &[r(&xv), r(&xv), rw(&av)],
        grid_for(rows, WG),
    );
}

/// z [n] = p [n] > t ? 1 : 0 (the controller's hard gate z = 1[p > T]).
pub fn threshold(g: &Gpu, p: &GpuBuf, z: &GpuBuf, n: usize, t: f32) {
    elementwise(
        g,
        "threshold",
        p,
        p,
        z,
        n,
        Params {
            value: t,
            ..Default::default()
        },
    );
}

/// y [B, cols] (=, or += with `accumulate`) x [B, cols] ⊙ s [B] (one factor per row). Rows are
/// not chunked: B·cols must fit one binding.
#[allow(clippy::too_many_arguments)]
pub fn scale_rows(
    g: &Gpu,
    x: &GpuBuf,
    s: &GpuBuf,
    y: &GpuBuf,
    rows: usize,
    cols: usize,
    accumulate: bool,
) {
    let n = rows * cols;
    assert!(
        x.len() >= n && y.len() >= n && s.len() >= rows,
        "scale_rows: buffers too short"
    );
    assert!(
        n <= binding_limit(g),
        "scale_rows: {rows}×{cols} exceeds one binding"
    );
    if n == 0 {
        return;
    }
    let p = Params {
        n: n as u32,
        cols: cols as u32,
        accumulate: accumulate as u32,
        ..Default::default()
    };
    g.dispatch(
        "activation",
        "scale_rows",
        &[],
        &p,
        &[r(x), r(s), rw(y)],
        grid_for(n, WG),
    );
}
