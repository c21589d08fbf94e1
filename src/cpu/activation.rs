//! CPU twin of `shaders/activation.wgsl` (`gpu::activation`): relu, leaky_relu (slope 0.01),
//! tanh and sigmoid forward/backward on flat slices [n], `concat`, `split`, `add`, `fill`, `copy` on
//! row-major [B, ·] tensors (B = E·N rows), and `mul` (y ⊙= x, masks). Generic over [`Real`]
//! (f64 for the gradient checks, f32 for the backend); long slices are split across both cores,
//! each element computed by the same scalar formula, so the parallel result equals the plain
//! loop.
//!
//! Activation gradients are written (`=`); `split` optionally accumulates (`+=`), `add` always does.

use super::Real;
use rayon::prelude::*;

/// Elements per rayon task; shorter slices run on the calling thread.
const CHUNK: usize = 1 << 14;

/// Slope of leaky_relu on the negative side (DESIGN §2: attention scores).
pub const LEAKY_SLOPE: f64 = 0.01;

/// The four activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Act {
    Relu,
    LeakyRelu,
    Tanh,
    Sigmoid,
}

impl Act {
    pub const ALL: [Act; 4] = [Act::Relu, Act::LeakyRelu, Act::Tanh, Act::Sigmoid];

    /// The entry point / function name of the forward (`relu_forward`, ...).
    pub fn forward_name(self) -> &'static str {
        match self {
            Act::Relu => "relu_forward",
            Act::LeakyRelu => "leaky_relu_forward",
            Act::Tanh => "tanh_forward",
            Act::Sigmoid => "sigmoid_forward",
        }
    }

    /// The entry point / function name of the backward (`relu_backward`, ...).
    pub fn backward_name(self) -> &'static str {
        match self {
            Act::Relu => "relu_backward",
            Act::LeakyRelu => "leaky_relu_backward",
            Act::Tanh => "tanh_backward",
            Act::Sigmoid => "sigmoid_backward",
        }
    }

    /// y = f(x).
    #[inline]
    pub fn f<R: Real>(self, x: R) -> R {
        let zero = R::zero();
        match self {
            Act::Relu => {
                if x > zero {
                    x
                } else {
                    zero
                }
            }
            Act::LeakyRelu => {
                if x > zero {
                    x
                } else {
                    R::lit(LEAKY_SLOPE) * x
                }
            }
            Act::Tanh => x.tanh(),
            Act::Sigmoid => R::one() / (R::one() + (-x).exp()),
        }
    }

    /// dx = dy · f'(x), expressed through the saved output y = f(x).
    #[inline(always)]
    pub fn df<R: Real>(self, y: R, dy: R) -> R {
        let zero = R::zero();
        match self {
            Act::Relu => {
                if y > zero {
                    dy
                } else {
                    zero
                }
            }
            Act::LeakyRelu => {
                if y > zero {
                    dy
                } else {
                    R::lit(LEAKY_SLOPE) * dy
                }
            }
            Act::Tanh => dy * (R::one() - y * y),
            Act::Sigmoid => dy * y * (R::one() - y),
        }
    }
}

/// y [n] = act(x [n]) (written).
pub fn forward<R: Real>(act: Act, x: &[R], y: &mut [R]) {
    assert_eq!(
        x.len(),
        y.len(),
        "{}: x and y lengths differ",
        act.forward_name()
    );
    y.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(yb, xb)| {
            for (o, &v) in yb.iter_mut().zip(xb) {
                *o = act.f(v);
            }
        });
}

/// dx [n] = dy [n] · act'(from the saved output y [n]) (written): [`Act::df`] element by
/// element, one loop per activation (the match outside it, the loop compiled for the widest
/// vector unit), so relu's and leaky relu's choice is a vector select instead of a branch per
/// element, which mispredicted on the half of a relu's outputs that are 0. The same bits at
/// every vector level (tested against the formula).
pub fn backward<R: Real>(act: Act, y: &[R], dy: &[R], dx: &mut [R]) {
    let name = act.backward_name();
    assert_eq!(y.len(), dx.len(), "{name}: y and dx lengths differ");
    assert_eq!(dy.len(), dx.len(), "{name}: dy and dx lengths differ");
    // Read on this thread, used by the tasks on rayon's.
    let level = super::simd::level();
    dx.par_chunks_mut(CHUNK)
        .zip(y.par_chunks(CHUNK).zip(dy.par_chunks(CHUNK)))
        .for_each(|(db, (yb, gb))| {
            super::simd::run_at(
                level,
                #[inline(always)]
                || match act {
                    Act::Relu => each_df(Act::Relu, yb, gb, db),
                    Act::LeakyRelu => each_df(Act::LeakyRelu, yb, gb, db),
                    Act::Tanh => each_df(Act::Tanh, yb, gb, db),
                    Act::Sigmoid => each_df(Act::Sigmoid, yb, gb, db),
                },
            )
        });
}

/// dx = `act.df(y, dy)` element by element, `act` a constant at each call of [`backward`] (so
/// the match inside `df` folds away).
#[inline(always)]
fn each_df<R: Real>(act: Act, y: &[R], dy: &[R], dx: &mut [R]) {
    for ((o, &yv), &g) in dx.iter_mut().zip(y).zip(dy) {
        *o = act.df(yv, g);
    }
}

/// y [n] = max(x, 0).
pub fn relu_forward<R: Real>(x: &[R], y: &mut [R]) {
    forward(Act::Relu, x, y)
}
/// dx [n] = dy · [y > 0] (inverts `y = max(x, 0)`; written).
pub fn relu_backward<R: Real>(y: &[R], dy: &[R], dx: &mut [R]) {
    backward(Act::Relu, y, dy, dx)
}
/// y [n] = x > 0 ? x : 0.01·x.
pub fn leaky_relu_forward<R: Real>(x: &[R], y: &mut [R]) {
    forward(Act::LeakyRelu, x, y)
}
/// dx [n] = dy · (y > 0 ? 1 : 0.01) (inverts `y = x > 0 ? x : 0.01·x`; written).
pub fn leaky_relu_backward<R: Real>(y: &[R], dy: &[R], dx: &mut [R]) {
    backward(Act::LeakyRelu, y, dy, dx)
}
/// y [n] = tanh(x).
pub fn tanh_forward<R: Real>(x: &[R], y: &mut [R]) {
    forward(Act::Tanh, x, y)
}
/// dx [n] = dy · (1 − y²) (inverts `y = tanh(x)`; written).
pub fn tanh_backward<R: Real>(y: &[R], dy: &[R], dx: &mut [R]) {
    backward(Act::Tanh, y, dy, dx)
}
/// y [n] = 1 / (1 + e^−x).
pub fn sigmoid_forward<R: Real>(x: &[R], y: &mut [R]) {
    forward(Act::Sigmoid, x, y)
}
/// dx [n] = dy · y · (1 − y) (inverts `y = 1 / (1 + e^−x)`; written).
pub fn sigmoid_backward<R: Real>(y: &[R], dy: &[R], dx: &mut [R]) {
    backward(Act::Sigmoid, y, dy, dx)
}

/// dst [B, wide] columns [off, off + cols) = src [B, cols] (written; other columns untouched).
pub fn concat<R: Real>(
    src: &[R],
    dst: &mut [R],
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
        src.len() >= rows * cols && dst.len() >= rows * wide,
        "concat: buffers too short"
    );
    if cols == 0 {
        return;
    }
    // Blocks of rows in parallel (a copy is memory-bound, but one core cannot saturate it).
    let rb = (CHUNK / wide).max(1);
    dst[..rows * wide]
        .par_chunks_mut(rb * wide)
        .zip(src[..rows * cols].par_chunks(rb * cols))
        .for_each(|(db, sb)| {
            for (d, s) in db.chunks_exact_mut(wide).zip(sb.chunks_exact(cols)) {
                d[off..off + cols].copy_from_slice(s);
            }
        });
}

/// dst [B, cols] = (or, with `accumulate`, +=) src [B, wide] columns [off, off + cols).
pub fn split<R: Real>(
    src: &[R],
    dst: &mut [R],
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
        src.len() >= rows * wide && dst.len() >= rows * cols,
        "split: buffers too short"
    );
    if cols == 0 {
        return;
    }
    let rb = (CHUNK / wide).max(1);
    dst[..rows * cols]
        .par_chunks_mut(rb * cols)
        .zip(src[..rows * wide].par_chunks(rb * wide))
        .for_each(|(db, sb)| {
            for (d, s) in db.chunks_exact_mut(cols).zip(sb.chunks_exact(wide)) {
                let s = &s[off..off + cols];
                if accumulate {
                    for (a, &b) in d.iter_mut().zip(s) {
                        *a = *a + b;
                    }
                } else {
                    d.copy_from_slice(s);
                }
            }
        });
}

/// dst [n] = src [n], long slices split across both cores.
pub fn copy<R: Real>(src: &[R], dst: &mut [R]) {
    assert_eq!(src.len(), dst.len(), "copy: src and dst lengths differ");
    dst.par_chunks_mut(4 * CHUNK)
        .zip(src.par_chunks(4 * CHUNK))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

/// y [n] += alpha · x [n].
pub fn add<R: Real>(x: &[R], y: &mut [R], alpha: R) {
    assert_eq!(x.len(), y.len(), "add: x and y lengths differ");
    y.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(yb, xb)| {
            for (o, &v) in yb.iter_mut().zip(xb) {
                *o = *o + alpha * v;
            }
        });
}

/// y [n] *= x [n] elementwise (masks; written in place).
pub fn mul<R: Real>(x: &[R], y: &mut [R]) {
    assert_eq!(x.len(), y.len(), "mul: x and y lengths differ");
    y.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(yb, xb)| {
            for (o, &v) in yb.iter_mut().zip(xb) {
                *o = *o * v;
            }
        });
}

/// y [n] = value.
pub fn fill<R: Real>(y: &mut [R], value: R) {
    y.par_chunks_mut(CHUNK).for_each(|b| b.fill(value));
}

/// y [n] = x [n] as f32 (u32 flags such as `active` to f32 masks).
pub fn cast_u32_f32(x: &[u32], y: &mut [f32]) {
    assert_eq!(x.len(), y.len(), "cast_u32_f32: lengths differ");
    for (o, &v) in y.iter_mut().zip(x) {
        *o = v as f32;
    }
}

/// a [B] = argmax_j x [B, cols] per row, ties to the lowest j (the greedy discrete action).
pub fn argmax_rows<R: Real>(x: &[R], a: &mut [u32], cols: usize) {
    assert!(cols >= 1, "argmax_rows: cols must be ≥ 1");
    assert_eq!(x.len(), a.len() * cols, "argmax_rows: x must be [B, cols]");
    for (o, row) in a.iter_mut().zip(x.chunks_exact(cols)) {
        let mut arg = 0;
        for j in 1..cols {
            if row[j] > row[arg] {
                arg = j;
            }
        }
        *o = arg as u32;
    }
}

/// z [n] = p [n] > t ? 1 : 0 (the controller's hard gate; no gradient flows through it).
pub fn threshold<R: Real>(p: &[R], z: &mut [R], t: R) {
    assert_eq!(p.len(), z.len(), "threshold: lengths differ");
    for (o, &v) in z.iter_mut().zip(p) {
        *o = if v > t { R::one() } else { R::zero() };
    }
}

/// y [B, cols] (=, or += with `accumulate`) x [B, cols] ⊙ s [B] per row. Linear in x, so the
/// backward is the same call: dx = dy ⊙ s.
pub fn scale_rows<R: Real>(
    x: &[R],
    s: &[R],
    y: &mut [R],
    rows: usize,
    cols: usize,
    accumulate: bool,
) {
    assert!(
        x.len() >= rows * cols && y.len() >= rows * cols && s.len() >= rows,
        "scale_rows: buffers too short"
    );
    if cols == 0 {
        return;
    }
    for ((yr, xr), &f) in y[..rows * cols]
        .chunks_exact_mut(cols)
        .zip(x.chunks_exact(cols))
        .zip(s)
    {
        for (o, &v) in yr.iter_mut().zip(xr) {
            *o = if accumulate { *o + v * f } else { v * f };
        }
    }
}

/// relu in f32 as every fast path computes it: `x > 0 ? x : 0` (−0 and NaN give 0, as
/// `Act::f`'s branch does). `max(x, 0)` in this form vectorises.
#[inline(always)]
pub fn relu_f32(x: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        0.0
    }
}

/// y = relu(y) in place, as [`forward_f32`]'s relu (the fused relu of
/// [`super::gemm::matmul_init_relu`] where the GEMM cannot apply it itself).
pub fn relu_in_place(y: &mut [f32]) {
    y.par_chunks_mut(CHUNK)
        .for_each(|yb| yb.iter_mut().for_each(|v| *v = relu_f32(*v)));
}

/// y = tanh(y) in place, by [`forward_f32`]'s tanh (`gru::tanh_f32`), the same bits.
pub fn tanh_in_place(y: &mut [f32]) {
    use crate::cpu::gru::tanh_f32;
    y.par_chunks_mut(CHUNK)
        .for_each(|yb| yb.iter_mut().for_each(|v| *v = tanh_f32(*v)));
}

/// Fast f32 forward, the CPU backend's: tanh and sigmoid through the vectorisable polynomial
/// `exp` of [`crate::cpu::gru`] (≤ 2 ulp; libm's scalar calls dominated the pass), relu and
/// leaky relu exact. Same contract as [`forward`]; tested against it.
pub fn forward_f32(act: Act, x: &[f32], y: &mut [f32]) {
    use crate::cpu::gru::{sigmoid_f32, tanh_f32};
    assert_eq!(
        x.len(),
        y.len(),
        "{}: x and y lengths differ",
        act.forward_name()
    );
    y.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(yb, xb)| match act {
            // max(x, 0) vectorises; `Act::f`'s branch is the same function (−0 and NaN
            // included: both give 0 for them).
            Act::Relu => yb.iter_mut().zip(xb).for_each(|(o, &v)| *o = relu_f32(v)),
            Act::Tanh => yb.iter_mut().zip(xb).for_each(|(o, &v)| *o = tanh_f32(v)),
            Act::Sigmoid => yb
                .iter_mut()
                .zip(xb)
                .for_each(|(o, &v)| *o = sigmoid_f32(v)),
            _ => yb.iter_mut().zip(xb).for_each(|(o, &v)| *o = act.f(v)),
        });
}
