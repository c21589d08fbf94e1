//! Linear layers, PyTorch convention: x [R, I], W [O, I], b [O], y [R, O]; y = x Wᵀ + b.
//! Twin of `shaders/linear.wgsl` (`gpu::linear`).

use super::gemm::{
    matmul, matmul_init, matmul_init_relu, matmul_naive, matmul_then, row_major, transposed, ASrc,
    Init, Start,
};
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
        backward_input_naive(w, dy, dx, rows, din, dout, false);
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
/// parameter gradients (the critic in the actor's step): dx[r, i] = Σ_o dy[r, o] · W[o, i],
/// written, or added to dx with `accumulate` (an input that feeds several layers, such as q, k and
/// v of one attention round). The same line as [`backward_naive`]'s `dx`.
pub fn backward_input_naive<R: Real>(
    w: &[R],
    dy: &[R],
    dx: &mut [R],
    rows: usize,
    din: usize,
    dout: usize,
    accumulate: bool,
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
        accumulate,
    );
}

/// Fast f32 input gradient, same contract as [`backward_input_naive`].
pub fn backward_input(
    w: &[f32],
    dy: &[f32],
    dx: &mut [f32],
    rows: usize,
    din: usize,
    dout: usize,
    accumulate: bool,
) {
    matmul(
        dy,
        row_major(dout),
        w,
        row_major(din),
        dx,
        rows,
        din,
        dout,
        accumulate,
    );
}

/// Reference row-masked forward without bias: y[r] = x[r] Wᵀ where mask[r] ≠ 0, y[r] = 0
/// elsewhere (written). For a layer whose masked-out rows nobody reads: round two's q/k/v of
/// agents that neither opened nor are attended to by one that did.
pub fn forward_rows_naive<R: Real>(
    x: &[R],
    w: &[R],
    mask: &[R],
    y: &mut [R],
    rows: usize,
    din: usize,
    dout: usize,
) {
    for r in 0..rows {
        let yr = &mut y[r * dout..(r + 1) * dout];
        if mask[r] == R::zero() {
            yr.fill(R::zero());
            continue;
        }
        let xr = &x[r * din..(r + 1) * din];
        for (o, v) in yr.iter_mut().enumerate() {
            let wo = &w[o * din..(o + 1) * din];
            *v = xr
                .iter()
                .zip(wo)
                .fold(R::zero(), |acc, (&a, &b)| acc + a * b);
        }
    }
}

/// y [rows, dout] = x [rows, din] · wᵀ (w is [dout, din]), no bias: the GEMM of every linear
/// layer.
pub fn project(x: &[f32], w: &[f32], y: &mut [f32], rows: usize, din: usize, dout: usize) {
    matmul(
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
}

/// Host scratch of [`forward_rows`]: the kept rows' inputs and outputs and their indices.
#[derive(Default)]
pub struct RowsScratch {
    idx: Vec<usize>,
    xs: Vec<f32>,
    ys: Vec<f32>,
}

/// Fast f32 row-masked forward of several projections that share their input and mask:
/// ys[j] = [`forward_rows_naive`] of (x, ws[j], mask) for each j, and with `tanh` that through
/// the tanh (`gru::tanh_f32`, applied to the kept rows as they are scattered; the others stay 0
/// = tanh 0). The kept rows are listed and gathered once, then each weight is one GEMM whose
/// result is scattered back, so the cost follows the kept rows.
#[allow(clippy::too_many_arguments)]
pub fn forward_rows(
    x: &[f32],
    ws: &[&[f32]],
    mask: &[f32],
    ys: &mut [&mut [f32]],
    scratch: &mut RowsScratch,
    rows: usize,
    din: usize,
    dout: usize,
    tanh: bool,
) {
    assert_eq!(
        ws.len(),
        ys.len(),
        "linear::forward_rows: one output per weight"
    );
    let m = scratch.list(mask, rows);
    if m == rows {
        // Every row kept: the plain GEMMs (no copies).
        for (w, y) in ws.iter().zip(ys.iter_mut()) {
            project(x, w, y, rows, din, dout);
            if tanh {
                super::activation::tanh_in_place(&mut y[..rows * dout]);
            }
        }
        return;
    }
    if dout == 0 {
        return;
    }
    scratch.gather(x, din);
    let RowsScratch { idx, xs, ys: yk } = scratch;
    yk.resize(m * dout, 0.0);
    for (w, y) in ws.iter().zip(ys.iter_mut()) {
        if m > 0 {
            project(&xs[..m * din], w, &mut yk[..m * dout], m, din, dout);
        }
        // Scatter and zero in one pass over blocks of y.
        for_kept_rows(idx, &mut y[..rows * dout], dout, |yr, kept| match kept {
            Some(s) if tanh => {
                let src = &yk[s * dout..(s + 1) * dout];
                yr.iter_mut()
                    .zip(src)
                    .for_each(|(o, &v)| *o = super::gru::tanh_f32(v));
            }
            Some(s) => yr.copy_from_slice(&yk[s * dout..(s + 1) * dout]),
            None => yr.fill(0.0),
        });
    }
}

impl RowsScratch {
    /// Lists the rows where `mask` ≠ 0 (ascending) into `idx`; their count.
    fn list(&mut self, mask: &[f32], rows: usize) -> usize {
        self.idx.clear();
        self.idx.extend((0..rows).filter(|&r| mask[r] != 0.0));
        self.idx.len()
    }

    /// Lists every row.
    fn all(&mut self, rows: usize) {
        self.idx.clear();
        self.idx.extend(0..rows);
    }

    /// Copies the listed rows of x [R, I] into `xs` [m, I], in parallel.
    fn gather(&mut self, x: &[f32], din: usize) {
        use rayon::prelude::*;
        let (idx, m, rb) = (&self.idx, self.idx.len(), crate::cpu::ROW_CHUNK);
        self.xs.resize(m * din.max(1), 0.0);
        if m == 0 {
            return;
        }
        self.xs[..m * din]
            .par_chunks_mut(rb * din.max(1))
            .zip(idx.par_chunks(rb))
            .for_each(|(xb, ib)| {
                for (xr, &r) in xb.chunks_exact_mut(din.max(1)).zip(ib) {
                    xr[..din].copy_from_slice(&x[r * din..(r + 1) * din]);
                }
            });
    }
}

/// `f(row of y, Some(s))` for the row listed s-th in `idx` (ascending), `f(row, None)` for the
/// others, over blocks of y [R, width] in parallel: a block's listed rows are one run of `idx`.
fn for_kept_rows(
    idx: &[usize],
    y: &mut [f32],
    width: usize,
    f: impl Fn(&mut [f32], Option<usize>) + Sync,
) {
    use rayon::prelude::*;
    let (rb, m) = (crate::cpu::ROW_CHUNK, idx.len());
    y.par_chunks_mut(rb * width)
        .enumerate()
        .for_each(|(c, blk)| {
            let r0 = c * rb;
            let mut s = idx.partition_point(|&r| r < r0);
            for (i, yr) in blk.chunks_exact_mut(width).enumerate() {
                if s < m && idx[s] == r0 + i {
                    f(yr, Some(s));
                    s += 1;
                } else {
                    f(yr, None);
                }
            }
        });
}

/// [`forward_cat`] where the last block is 0 on the rows where `mask` is 0 (the caller's
/// guarantee: the head's c2 on the agents whose gate stayed shut), so that its product is
/// formed for the kept rows only: y = b + [x_0 | … | x_{n−2}] · W[:, first]ᵀ over every row,
/// then + x_{n−1}[r] · W[:, last]ᵀ on the kept rows (gathered, one GEMM, added back in one
/// pass that also applies the relu). Every row kept is [`forward_cat`] itself. Not the same
/// bits as [`forward_cat`] on the kept rows (the last block's sum is added as one term), within
/// the products' rounding.
#[allow(clippy::too_many_arguments)]
pub fn forward_cat_rows(
    xs: &[(&[f32], usize)],
    mask: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut RowsScratch,
    rows: usize,
    dout: usize,
    relu: bool,
) {
    let m = scratch.list(mask, rows);
    if m == rows {
        return forward_cat(xs, w, b, y, rows, dout, relu);
    }
    let (last, din) = first_blocks(xs, w, b, y, rows, dout, "linear::forward_cat_rows");
    add_last_block(last, w, din, y, scratch, rows, dout, relu);
}

/// out [R, O] = b + [x_0 | … | x_{n−2}] · W[:, first]ᵀ over every row: all the blocks of `xs`
/// but the last, which is returned with din (W [O, din] is the whole weight). The start of
/// [`forward_cat_rows`] and [`forward_cat_keep`]; `what` names the caller when `xs` is empty.
fn first_blocks<'a>(
    xs: &[(&'a [f32], usize)],
    w: &[f32],
    b: Option<&[f32]>,
    out: &mut [f32],
    rows: usize,
    dout: usize,
    what: &str,
) -> ((&'a [f32], usize), usize) {
    let din: usize = xs.iter().map(|&(_, c)| c).sum();
    let (&last, first) = xs
        .split_last()
        .unwrap_or_else(|| panic!("{what}: no blocks"));
    matmul_init(
        ASrc::Cat(first),
        w,
        transposed(din),
        bias_init(b),
        out,
        rows,
        dout,
        din - last.1,
    );
    (last, din)
}

/// [`forward_cat_rows`] (or, without `mask`, [`forward_cat`]) in two steps that leave the first
/// one's result in `part` [R, O]: part = b + [x_0 | … | x_{n−2}] · W[:, first]ᵀ over every row,
/// then y = [`forward_cat_again`] of the last block. A second pass over the same first blocks
/// (and W, b) with another last block starts from `part` ([`forward_cat_again`]): AC2C's head,
/// whose controller-label pass differs from the forward in c2 alone. Within the products'
/// rounding of [`forward_cat`] (the last block's sum is added as one term).
#[allow(clippy::too_many_arguments)]
pub fn forward_cat_keep(
    xs: &[(&[f32], usize)],
    mask: Option<&[f32]>,
    w: &[f32],
    b: Option<&[f32]>,
    part: &mut [f32],
    y: &mut [f32],
    scratch: &mut RowsScratch,
    rows: usize,
    dout: usize,
    relu: bool,
) {
    let (last, din) = first_blocks(xs, w, b, part, rows, dout, "linear::forward_cat_keep");
    forward_cat_again(last, mask, w, din, part, y, scratch, rows, dout, relu);
}

/// The last block's share on top of [`forward_cat_keep`]'s `part`: y = part + x_{n−1} ·
/// W[:, last]ᵀ (then the relu, with `relu`), the product formed on the rows where `mask` is not
/// 0 only (the caller's guarantee: the block is 0 on the others, where y = part); every row
/// without `mask`. W [O, din] is the whole weight (the last block's columns are its last I).
#[allow(clippy::too_many_arguments)]
pub fn forward_cat_again(
    (last, kl): (&[f32], usize),
    mask: Option<&[f32]>,
    w: &[f32],
    din: usize,
    part: &[f32],
    y: &mut [f32],
    scratch: &mut RowsScratch,
    rows: usize,
    dout: usize,
    relu: bool,
) {
    let n = rows * dout;
    if n == 0 {
        return;
    }
    match mask {
        Some(mask) => {
            scratch.list(mask, rows);
        }
        None => scratch.all(rows),
    }
    if scratch.idx.len() == rows {
        // Every row: y = part + the block's product (then the relu) in one product.
        let wl = &w[(din - kl).min(w.len())..];
        let start = Start::Matrix(&part[..n]);
        return matmul_then(
            last,
            row_major(kl),
            wl,
            transposed(din),
            start,
            relu,
            y,
            rows,
            dout,
            kl,
        );
    }
    y[..n].copy_from_slice(&part[..n]);
    add_last_block((last, kl), w, din, y, scratch, rows, dout, relu);
}

/// y += x_last[r] · W[:, last]ᵀ on the rows `scratch` lists (all rows: one accumulating GEMM;
/// else gathered, one GEMM, added back), then the relu on every row with `relu`. W [O, din];
/// the last block's columns are its last `kl`. The tail of [`forward_cat_rows`] and
/// [`forward_cat_again`].
#[allow(clippy::too_many_arguments)]
fn add_last_block(
    (last, kl): (&[f32], usize),
    w: &[f32],
    din: usize,
    y: &mut [f32],
    scratch: &mut RowsScratch,
    rows: usize,
    dout: usize,
    relu: bool,
) {
    let n = rows * dout;
    if n == 0 {
        return;
    }
    let m = scratch.idx.len();
    let wl = &w[(din - kl).min(w.len())..];
    let finish = |v: &mut f32| {
        if relu {
            *v = super::activation::relu_f32(*v)
        }
    };
    if m == rows {
        // y += the block's product, then the relu: one product where `cpu::tall` takes it.
        let (last, y) = (&last[..rows * kl], &mut y[..n]);
        return matmul_then(
            last,
            row_major(kl),
            wl,
            transposed(din),
            Start::C,
            relu,
            y,
            rows,
            dout,
            kl,
        );
    }
    scratch.gather(last, kl);
    let RowsScratch {
        idx,
        xs: xk,
        ys: yk,
    } = scratch;
    yk.resize(m * dout, 0.0);
    if m > 0 && kl > 0 {
        matmul(
            &xk[..m * kl],
            row_major(kl),
            wl,
            transposed(din),
            &mut yk[..m * dout],
            m,
            dout,
            kl,
            false,
        );
    } else {
        yk.fill(0.0);
    }
    for_kept_rows(idx, &mut y[..n], dout, |yr, kept| {
        if let Some(s) = kept {
            yr.iter_mut()
                .zip(&yk[s * dout..(s + 1) * dout])
                .for_each(|(o, &v)| *o += v);
        }
        yr.iter_mut().for_each(finish);
    });
}

/// y [R, O] = b + [x_0 | x_1 | …] · Wᵀ for the blocks `xs` ((x_j [R, I_j], I_j)) and W [O, ΣI_j]
/// (no bias where `b` is `None`): [`forward`] on the column-wise concatenation of the blocks,
/// without writing it ([`matmul_init`] on [`ASrc::Cat`]); with `relu`, y = relu(that)
/// ([`matmul_init_relu`], the same bits as the relu after).
pub fn forward_cat(
    xs: &[(&[f32], usize)],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    rows: usize,
    dout: usize,
    relu: bool,
) {
    let din: usize = xs.iter().map(|&(_, c)| c).sum();
    let gemm = if relu { matmul_init_relu } else { matmul_init };
    gemm(
        ASrc::Cat(xs),
        w,
        transposed(din),
        bias_init(b),
        y,
        rows,
        dout,
        din,
    );
}

/// How a layer's output starts: from its bias, or from 0.
fn bias_init(b: Option<&[f32]>) -> Init<'_> {
    match b {
        Some(b) => Init::Bias(b),
        None => Init::Zero,
    }
}

/// ys[j] [R, O] = x · W_jᵀ (written, no bias) for each W_j of `ws` [O, I]: [`project`] for each,
/// the same bits, with x's rows packed once for all of them in bf16 ([`super::gemm::matmul_many`]).
pub fn project_many(
    x: &[f32],
    ws: &[&[f32]],
    ys: &mut [&mut [f32]],
    rows: usize,
    din: usize,
    dout: usize,
) {
    super::gemm::matmul_many(x, row_major(din), ws, transposed(din), ys, rows, dout, din);
}

/// dws[j] += dys[j]ᵀ · x for each dy_j [R, O] (the weight gradients of [`project_many`]'s
/// projections, each [`weight_grad`]'s), x packed once for all of them in bf16
/// ([`super::gemm::matmul_shared_b`]; one dy is one [`matmul`]).
pub fn weight_grads_many(
    x: &[f32],
    dys: &[&[f32]],
    dws: &mut [&mut [f32]],
    rows: usize,
    din: usize,
    dout: usize,
) {
    super::gemm::matmul_shared_b(
        dys,
        transposed(dout),
        x,
        row_major(din),
        dws,
        dout,
        din,
        rows,
        true,
    );
}

/// y [R, O] = relu(x · Wᵀ (+ b)): [`forward`] (or [`project`] without a bias) and then relu, in
/// one call ([`matmul_init_relu`]: in bf16 the relu is applied to each block of y as the AMX
/// kernel stores it), the same bits as the two.
#[allow(clippy::too_many_arguments)]
pub fn forward_relu(
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    y: &mut [f32],
    rows: usize,
    din: usize,
    dout: usize,
) {
    if let Some(b) = b {
        assert_eq!(
            b.len(),
            dout,
            "linear::forward_relu: bias has {} entries, expected {dout}",
            b.len()
        );
    }
    let x = ASrc::Strided(x, row_major(din));
    matmul_init_relu(x, w, transposed(din), bias_init(b), y, rows, dout, din);
}

/// The backward of [`forward_cat`] over the same blocks: dxs[j] = dy · W[:, block j] (written,
/// where given), dW += dyᵀ [x_0 | x_1 | …] (where given; block j into its columns through the
/// scratch `tmp`, which grows to O × max I_j), db += Σ_r dy (where given). [`backward`] on the
/// concatenation, without writing it or its gradient.
#[allow(clippy::too_many_arguments)]
pub fn backward_cat(
    xs: &[(&[f32], usize)],
    w: &[f32],
    dy: &[f32],
    dxs: &mut [Option<&mut [f32]>],
    mut dw: Option<&mut [f32]>,
    db: Option<&mut [f32]>,
    tmp: &mut Vec<f32>,
    rows: usize,
    dout: usize,
) {
    assert_eq!(
        dxs.len(),
        xs.len(),
        "linear::backward_cat: one input gradient (or None) per block"
    );
    let din: usize = xs.iter().map(|&(_, c)| c).sum();
    if let Some(dw) = &dw {
        assert!(
            dw.len() >= dout * din,
            "linear::backward_cat: dW has {} < {dout}×{din}",
            dw.len()
        );
    }
    let mut off = 0;
    for (&(x, c), dx) in xs.iter().zip(dxs.iter_mut()) {
        if c == 0 {
            continue;
        }
        if let Some(dx) = dx {
            matmul(
                dy,
                row_major(dout),
                &w[off..],
                row_major(din),
                dx,
                rows,
                c,
                dout,
                false,
            );
        }
        if let Some(dw) = dw.as_deref_mut() {
            tmp.resize(tmp.len().max(dout * c), 0.0);
            let t = &mut tmp[..dout * c];
            matmul(
                dy,
                transposed(dout),
                x,
                row_major(c),
                t,
                dout,
                c,
                rows,
                false,
            );
            for (g, tr) in dw[..dout * din]
                .chunks_exact_mut(din)
                .zip(t.chunks_exact(c))
            {
                for (a, &v) in g[off..off + c].iter_mut().zip(tr) {
                    *a += v;
                }
            }
        }
        off += c;
    }
    if let Some(db) = db {
        bias_backward(dy, db, rows, dout);
    }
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
    let x = ASrc::Strided(x, row_major(din));
    matmul_init(x, w, transposed(din), Init::Bias(b), y, rows, dout, din);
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
        backward_input(w, dy, dx, rows, din, dout, false);
    }
    weight_grad(x, dy, dw, rows, din, dout);
    bias_backward(dy, db, rows, dout);
}

/// dW [O, I] += dyᵀ · x: a layer's weight gradient (one [`matmul`], A = dyᵀ).
pub fn weight_grad(x: &[f32], dy: &[f32], dw: &mut [f32], rows: usize, din: usize, dout: usize) {
    weight_grads_many(x, &[dy], &mut [dw], rows, din, dout);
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
