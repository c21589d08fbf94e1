//! Deterministic reductions; twin of `shaders/reduce.wgsl` (`gpu::reduce`).
//!
//! Both backends sum in one fixed, blocked order: x [R, C] is cut into blocks of
//! [`block_rows`]`(R)` rows; pass 1 sums each block's rows in order into partial [NB, C], pass 2
//! sums the partials in block order into out [C]. The flat reductions are the case C = 1, R = n.
//! Results are therefore reproducible run to run and thread count to thread count, and close to
//! the GPU's (only contraction of `v·v + s` into an FMA may differ there).
//!
//! The generic functions are both the reference (f64 in tests) and the f32 path the backend runs:
//! pass 1 runs its blocks in parallel (rayon), which does not change any sum.

use rayon::prelude::*;

use super::Real;

/// Rows per block: a multiple of 256 (one workgroup's worth) near √R, so that neither pass walks
/// more than ~√R values serially (R = 2²⁰ + 5: blocks of 1280 rows, 820 partials).
pub fn block_rows(rows: usize) -> usize {
    const WG_BLOCK: usize = 256;
    let root = (rows as f64).sqrt().ceil() as usize;
    root.next_multiple_of(WG_BLOCK).max(WG_BLOCK)
}

/// Blocks pass 1 produces for R rows (1 when everything fits one block: a single pass).
pub fn num_blocks(rows: usize) -> usize {
    rows.div_ceil(block_rows(rows)).max(1)
}

/// Pass 1: partial [NB, C], partial[k, c] = Σ_{r in block k} f(x[r, c]), rows in order.
fn block_sums<T, A>(
    x: &[T],
    rows: usize,
    cols: usize,
    zero: A,
    f: impl Fn(A, T) -> A + Sync,
) -> Vec<A>
where
    T: Copy + Sync,
    A: Copy + Send + Sync,
{
    assert!(
        x.len() >= rows * cols,
        "reduce: input holds {} values, fewer than {rows}×{cols}",
        x.len()
    );
    let block = block_rows(rows);
    let one = |blk: &[T]| {
        let mut s = vec![zero; cols];
        for row in blk.chunks_exact(cols) {
            for (a, v) in s.iter_mut().zip(row) {
                *a = f(*a, *v);
            }
        }
        s
    };
    if rows == 0 || cols == 0 {
        return vec![zero; cols];
    }
    let x = &x[..rows * cols];
    let parts: Vec<Vec<A>> = if rows * cols < 1 << 15 {
        x.chunks(block * cols).map(one).collect()
    } else {
        x.par_chunks(block * cols).map(one).collect()
    };
    parts.concat()
}

/// Pass 2: out[c] = Σ_k partial[k, c], blocks in order.
fn finish<A: Copy>(partial: &[A], cols: usize, zero: A, add: impl Fn(A, A) -> A) -> Vec<A> {
    let mut out = vec![zero; cols];
    if cols == 0 {
        return out;
    }
    for blk in partial.chunks_exact(cols) {
        for (o, v) in out.iter_mut().zip(blk) {
            *o = add(*o, *v);
        }
    }
    out
}

fn blocked_sum<R: Real>(x: &[R], rows: usize, cols: usize, square: bool) -> Vec<R> {
    let partial = if square {
        block_sums(x, rows, cols, R::zero(), |s, v| s + v * v)
    } else {
        block_sums(x, rows, cols, R::zero(), |s, v| s + v)
    };
    if num_blocks(rows) == 1 {
        partial
    } else {
        finish(&partial, cols, R::zero(), |a, b| a + b)
    }
}

/// out [C] = Σ_r x[r, :] (column sums of x [R, C]; written).
pub fn sum_rows<R: Real>(x: &[R], out: &mut [R], rows: usize, cols: usize) {
    assert!(
        out.len() >= cols,
        "reduce::sum_rows: out holds {} values, fewer than C = {cols}",
        out.len()
    );
    out[..cols].copy_from_slice(&blocked_sum(x, rows, cols, false));
}

/// Σ x over x [n].
pub fn sum_all<R: Real>(x: &[R], n: usize) -> R {
    blocked_sum(x, n, 1, false)[0]
}

/// Σ x² over x [n].
pub fn sum_squares<R: Real>(x: &[R], n: usize) -> R {
    blocked_sum(x, n, 1, true)[0]
}

/// √(Σ x²) over x [n] (the global gradient norm over the flat gradient buffer).
pub fn global_norm<R: Real>(x: &[R], n: usize) -> R {
    sum_squares(x, n).sqrt()
}

/// Number of NaN and ±Inf entries of x [n].
pub fn count_nonfinite<R: Real>(x: &[R], n: usize) -> u32 {
    let partial = block_sums(x, n, 1, 0u32, |c, v| c + (!v.is_finite()) as u32);
    finish(&partial, 1, 0u32, |a, b| a + b)[0]
}
