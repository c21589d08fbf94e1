//! Linear layers, PyTorch convention: x [R, I], W [O, I], b [O], y [R, O]; y = x Wᵀ + b.
//! Twin of `shaders/linear.wgsl` (`gpu::linear`).

use super::gemm::{matmul, matmul_naive, row_major, transposed};
use super::Real;

/// Reference: y[r, o] = b[o] + Σ_i x[r, i] · W[o, i].
pub fn forward_naive<R: Real>(
    x: &[R],
    w: &[R],
    b: &[R],
    y: &mut [R],
    rows: usize,
    din: usize,
    dout: usize,
) {
    matmul_naive(
        x,
        row_major(din),
        w,
        transposed(din),
        y,
        rows,
        dout,
        din,
        false,
    );
    for row in y[..rows * dout].chunks_exact_mut(dout) {
        for (v, bb) in row.iter_mut().zip(b) {
            *v = *v + *bb;
        }
    }
}

/// Reference backward of `y = x Wᵀ + b` (forward line above):
///   dx[r, i]  = Σ_o dy[r, o] · W[o, i]   (written, when `dx` is given)
///   dW[o, i] += Σ_r dy[r, o] · x[r, i]   (accumulated)
///   db[o]    += Σ_r dy[r, o]             (accumulated)
#[allow(clippy::too_many_arguments)]
pub fn backward_naive<R: Real>(
    x: &[R],
    w: &[R],
    dy: &[R],
    dx: Option<&mut [R]>,
    dw: &mut [R],
    db: &mut [R],
    rows: usize,
    din: usize,
    dout: usize,
) {
    if let Some(dx) = dx {
        matmul_naive(
            dy,
            row_major(dout),
            w,
            row_major(din),
            dx,
            rows,
            din,
            dout,
            false,
        );
    }
    matmul_naive(
        dy,
        transposed(dout),
        x,
        row_major(din),
        dw,
        dout,
        din,
        rows,
        true,
    );
    for row in dy[..rows * dout].chunks_exact(dout) {
        for (g, d) in db.iter_mut().zip(row) {
            *g = *g + *d;
        }
    }
}

/// Reference input gradient of `y = x Wᵀ + b` alone, for callers that need ∂L/∂x but not the
/// parameter gradients (the critic in the actor's step): dx[r, i] = Σ_o dy[r, o] · W[o, i]
/// (written). The same line as [`backward_naive`]'s `dx`.
pub fn backward_input_naive<R: Real>(
    w: &[R],
    dy: &[R],
    dx: &mut [R],
    rows: usize,
    din: usize,
    dout: usize,
) {
    matmul_naive(
        dy,
        row_major(dout),
        w,
        row_major(din),
        dx,
        rows,
        din,
        dout,
        false,
    );
}

/// Fast f32 input gradient, same contract as [`backward_input_naive`].
pub fn backward_input(w: &[f32], dy: &[f32], dx: &mut [f32], rows: usize, din: usize, dout: usize) {
    matmul(
        dy,
        row_major(dout),
        w,
        row_major(din),
        dx,
        rows,
        din,
        dout,
        false,
    );
}

/// Fast f32 forward (GEMM + bias), same contract as [`forward_naive`].
pub fn forward(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    y: &mut [f32],
    rows: usize,
    din: usize,
    dout: usize,
) {
    assert_eq!(
        b.len(),
        dout,
        "linear::forward: bias has {} entries, expected {dout}",
        b.len()
    );
    // Seed y with the bias (row blocks in parallel), then accumulate the product into it.
    {
        use rayon::prelude::*;
        let rb = crate::cpu::ROW_CHUNK;
        y[..rows * dout].par_chunks_mut(rb * dout).for_each(|blk| {
            for row in blk.chunks_exact_mut(dout) {
                row.copy_from_slice(b);
            }
        });
    }
    matmul(
        x,
        row_major(din),
        w,
        transposed(din),
        y,
        rows,
        dout,
        din,
        true,
    );
}

/// Fast f32 backward, same contract as [`backward_naive`].
#[allow(clippy::too_many_arguments)]
pub fn backward(
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    dx: Option<&mut [f32]>,
    dw: &mut [f32],
    db: &mut [f32],
    rows: usize,
    din: usize,
    dout: usize,
) {
    if let Some(dx) = dx {
        matmul(
            dy,
            row_major(dout),
            w,
            row_major(din),
            dx,
            rows,
            din,
            dout,
            false,
        );
    }
    matmul(
        dy,
        transposed(dout),
        x,
        row_major(din),
        dw,
        dout,
        din,
        rows,
        true,
    );
    bias_backward(dy, db, rows, dout);
}

/// db[o] += Σ_r dy[r, o], rows split across threads, partial sums added in a fixed order.
pub fn bias_backward(dy: &[f32], db: &mut [f32], rows: usize, dout: usize) {
    use rayon::prelude::*;
    let chunk = 4096;
    let partials: Vec<Vec<f32>> = dy[..rows * dout]
        .par_chunks(chunk * dout)
        .map(|blk| {
            let mut s = vec![0.0f32; dout];
            for row in blk.chunks_exact(dout) {
                for (a, v) in s.iter_mut().zip(row) {
                    *a += *v;
                }
            }
            s
        })
        .collect();
    for p in partials {
        for (g, v) in db.iter_mut().zip(&p) {
            *g += *v;
        }
    }
}
