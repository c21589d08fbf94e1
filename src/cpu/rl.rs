//! Kernels of the training algorithms (DESIGN §2, §4); twin of `shaders/rl.wgsl` (`gpu::rl`):
//! replay-buffer minibatch gathers, the controller's self-supervised label and discounted
//! returns. None of them has a gradient (they build inputs and targets of the losses).
//!
//! Shapes (DESIGN §1): `gather_rows` src [S, C] (S ≥ max idx + 1, any 32-bit words), idx [M]
//! u32 → dst [M, C]; `controller_label` a1, a2 [B, U] → label [B]; `discounted_returns`
//! r, cont [T, B] → g [T, B]. Everything written (`=`); the references are generic over
//! [`Real`] and are also the f32 functions the backend runs (rows in parallel where it pays).

use rayon::prelude::*;

use super::{Real, ROW_CHUNK};

/// dst [M, C] row m = src [S, C] row idx[m] (written). Copies words (`T` is f32 or u32 data
/// alike: a replay buffer holds both). Panics when an index is ≥ S (the GPU cannot check it
/// without a read-back and leaves such a row unwritten).
pub fn gather_rows<T: Copy + Send + Sync>(
    src: &[T],
    idx: &[u32],
    dst: &mut [T],
    rows: usize,
    cols: usize,
) {
    assert!(
        idx.len() >= rows && dst.len() >= rows * cols,
        "gather_rows: idx holds {} < M = {rows} or dst {} < M·C = {}",
        idx.len(),
        dst.len(),
        rows * cols
    );
    if cols == 0 {
        return;
    }
    let src_rows = src.len() / cols;
    if let Some((m, &j)) = idx[..rows]
        .iter()
        .enumerate()
        .find(|(_, &j)| j as usize >= src_rows)
    {
        panic!("gather_rows: idx[{m}] = {j} but src holds only {src_rows} rows of {cols}");
    }
    dst[..rows * cols]
        .par_chunks_mut(cols * ROW_CHUNK.div_ceil(cols).max(1))
        .zip(idx[..rows].par_chunks(ROW_CHUNK.div_ceil(cols).max(1)))
        .for_each(|(d, ix)| {
            for (dr, &j) in d.chunks_exact_mut(cols).zip(ix) {
                let j = j as usize;
                dr.copy_from_slice(&src[j * cols..(j + 1) * cols]);
            }
        });
}

/// The squared threshold both backends compare with: t² rounded once in the working precision
/// (the GPU gets this f32 value through its params, so the comparison is the same on both).
pub fn label_threshold_sq<R: Real>(t: R) -> R {
    t * t
}

/// label [B] = 1 if ‖a1_r − a2_r‖₂ > t else 0, for a1, a2 [B, U] (DESIGN §2: y_i =
/// 1[‖a_I − a_II‖₂ > T_label]). Computed as Σ_u (a1 − a2)² (u ascending) > t², no square root,
/// so the backends agree bit for bit except where an FMA contraction on the GPU moves a sum
/// that lies within an ulp or so of t².
pub fn controller_label<R: Real>(a1: &[R], a2: &[R], label: &mut [R], rows: usize, u: usize, t: R) {
    assert!(
        a1.len() >= rows * u && a2.len() >= rows * u && label.len() >= rows,
        "controller_label: buffers shorter than [B, U] = [{rows}, {u}] / [B]"
    );
    let t2 = label_threshold_sq(t);
    for (r, l) in label[..rows].iter_mut().enumerate() {
        let mut s = R::zero();
        for c in 0..u {
            let d = a1[r * u + c] - a2[r * u + c];
            s = s + d * d;
        }
        *l = if s > t2 { R::one() } else { R::zero() };
    }
}

/// g [T, B] of r, cont [T, B] (time-major: element (t, b) at t·B + b): g[T−1] = r[T−1],
/// g[t] = r[t] + γ·cont[t+1]·g[t+1], evaluated as r + (γ·cont)·g. cont[t+1] is 1 when the
/// row's agent at t+1 continues the one at t (0 at an episode boundary or a new car), so a
/// return never crosses into another agent's episode; cont[0] is not read. Written.
pub fn discounted_returns<R: Real>(
    r: &[R],
    cont: &[R],
    g: &mut [R],
    steps: usize,
    rows: usize,
    gamma: R,
) {
    let n = steps * rows;
    assert!(
        r.len() >= n && cont.len() >= n && g.len() >= n,
        "discounted_returns: buffers shorter than [T, B] = [{steps}, {rows}]"
    );
    // Time outer, rows inner (contiguous); each element is the same scalar recurrence as the
    // shader's per-row loop.
    for t in (0..steps).rev() {
        let (head, tail) = g.split_at_mut((t + 1) * rows);
        let gt = &mut head[t * rows..];
        let rt = &r[t * rows..(t + 1) * rows];
        if t + 1 == steps {
            gt.copy_from_slice(rt);
        } else {
            let (gn, cn) = (&tail[..rows], &cont[(t + 1) * rows..(t + 2) * rows]);
            for b in 0..rows {
                gt[b] = rt[b] + gamma * cn[b] * gn[b];
            }
        }
    }
}
