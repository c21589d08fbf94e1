//! Launchers for `shaders/rl.wgsl`, the kernels of the training algorithms: `gather_rows`
//! (replay-buffer minibatches), `controller_label` (DESIGN §2's self-supervised label) and
//! `discounted_returns` (REINFORCE). Shapes and formulas are those of [`crate::cpu::rl`]; every
//! output is written (`=`).

use super::{grid_for, r, rw, Gpu, GpuBuf};

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    src_rows: u32,
    row0: u32,
    value: f32,
    _pad: [u32; 3],
}

const WG: u32 = 256;

fn binding_limit(g: &Gpu) -> usize {
    (g.limits().max_storage_buffer_binding_size / 4) as usize
}

/// Rows per piece of a [·, cols] tensor so that a piece fits `limit` words and every piece
/// starts on a multiple of 64 words (256 bytes: any adapter's storage offset alignment).
fn rows_per_piece(limit: usize, cols: usize, total: usize) -> usize {
    let fit = limit / cols.max(1);
    if fit >= total {
        total.max(1)
    } else {
        let per = fit / 64 * 64;
        assert!(
            per > 0,
            "rl: 64 rows of {cols} words exceed the binding limit of {limit} words"
        );
        per
    }
}

/// dst [M, C] row m = src [S, C] row idx[m] (idx [M] u32; 32-bit words, so u32 data gathers
/// too). S = src.len() / C. src and dst are cut into row pieces that fit one binding (one
/// dispatch per pair; a single one in the usual case). An index ≥ S is not detected here (that
/// takes a read-back): its dst row is left unwritten. The CPU backend panics on it.
pub fn gather_rows(g: &Gpu, src: &GpuBuf, idx: &GpuBuf, dst: &GpuBuf, rows: usize, cols: usize) {
    gather_rows_within(g, binding_limit(g), src, idx, dst, rows, cols)
}

/// [`gather_rows`] with pieces of at most `limit` words (≤ the adapter's binding limit); tests
/// use a small one to run the multi-piece path.
pub fn gather_rows_within(
    g: &Gpu,
    limit: usize,
    src: &GpuBuf,
    idx: &GpuBuf,
    dst: &GpuBuf,
    rows: usize,
    cols: usize,
) {
    assert!(
        limit <= binding_limit(g),
        "gather_rows: piece limit {limit} over the adapter's binding limit"
    );
    assert!(
        idx.len() >= rows && dst.len() >= rows * cols,
        "gather_rows: idx holds {} < M = {rows} or dst {} < M·C = {}",
        idx.len(),
        dst.len(),
        rows * cols
    );
    if rows == 0 || cols == 0 {
        return;
    }
    let src_rows = src.len() / cols;
    let dst_per = rows_per_piece(limit, cols, rows);
    let src_per = rows_per_piece(limit, cols, src_rows);
    for m0 in (0..rows).step_by(dst_per) {
        let mn = dst_per.min(rows - m0);
        let (iv, dv) = (idx.slice(m0, mn), dst.slice(m0 * cols, mn * cols));
        for s0 in (0..src_rows).step_by(src_per) {
            let sn = src_per.min(src_rows - s0);
            let sv = src.slice(s0 * cols, sn * cols);
            let p = Params {
                rows: mn as u32,
                cols: cols as u32,
                src_rows: sn as u32,
                row0: s0 as u32,
                ..Default::default()
            };
            g.dispatch(
                "rl",
                "gather_rows",
                &[],
                &p,
                &[r(&sv), r(&iv), rw(&dv)],
                grid_for(mn * cols, WG),
            );
        }
    }
}

/// label [B] = 1 if ‖a1_r − a2_r‖₂ > t else 0 for a1, a2 [B, U], compared as Σ (a1 − a2)² >
/// t² with t² from [`crate::cpu::rl::label_threshold_sq`] (the CPU's rounding).
pub fn controller_label(
    g: &Gpu,
    a1: &GpuBuf,
    a2: &GpuBuf,
    label: &GpuBuf,
    rows: usize,
    u: usize,
    t: f32,
) {
    assert!(
        a1.len() >= rows * u && a2.len() >= rows * u && label.len() >= rows,
        "controller_label: buffers shorter than [B, U] = [{rows}, {u}] / [B]"
    );
    assert!(
        rows * u <= binding_limit(g),
        "controller_label: [{rows}, {u}] exceeds one binding"
    );
    if rows == 0 {
        return;
    }
    let p = Params {
        rows: rows as u32,
        cols: u as u32,
        value: crate::cpu::rl::label_threshold_sq(t),
        ..Default::default()
    };
    g.dispatch(
        "rl",
        "controller_label",
        &[],
        &p,
        &[r(a1), r(a2), rw(label)],
        grid_for(rows, WG),
    );
}

/// g [T, B] = discounted returns of r [T, B] with continuation flags cont [T, B] (time-major):
/// g[T−1] = r[T−1], g[t] = r[t] + γ·cont[t+1]·g[t+1]. One invocation per row; [T, B] must fit
/// one binding (TJ hard at 4096 envs: 80 × 81 920 words = 26 MB).
pub fn discounted_returns(
    g: &Gpu,
    rew: &GpuBuf,
    cont: &GpuBuf,
    ret: &GpuBuf,
    steps: usize,
    rows: usize,
    gamma: f32,
) {
    let n = steps * rows;
    assert!(
        rew.len() >= n && cont.len() >= n && ret.len() >= n,
        "discounted_returns: buffers shorter than [T, B] = [{steps}, {rows}]"
    );
    assert!(
        n <= binding_limit(g),
        "discounted_returns: [{steps}, {rows}] exceeds one binding"
    );
    if n == 0 {
        return;
    }
    let p = Params {
        rows: rows as u32,
        cols: steps as u32,
        value: gamma,
        ..Default::default()
    };
    g.dispatch(
        "rl",
        "discounted_returns",
        &[],
        &p,
        &[r(rew), r(cont), rw(ret)],
        grid_for(rows, WG),
    );
}

#[cfg(test)]
mod tests {
    use super::rows_per_piece;

    #[test]
    fn pieces_fit_and_align() {
        assert_eq!(rows_per_piece(1000, 7, 100), 100);
        assert_eq!(rows_per_piece(1000, 7, 0), 1);
        // 1000 / 7 = 142 rows fit; pieces of 128 rows start on multiples of 64 words.
        assert_eq!(rows_per_piece(1000, 7, 500), 128);
        assert_eq!(rows_per_piece(1 << 20, 280, 100_000), 3712);
    }
}
