//! Launchers for `shaders/reduce.wgsl`: deterministic two-pass reductions (blocks of
//! `cpu::reduce::block_rows(R)` rows summed in order into partial [NB, C], then the partials in
//! order), no atomics. Results stay on the device (e.g. the global norm that `gpu::optim::adam_step`
//! reads). Twin: `cpu::reduce`, which sums in the same order.
//!
//! Pass 1 needs a scratch buffer of [`scratch_len`] words when R spans more than one block: pass
//! `Some(buf)` on hot paths (allocate it once), or `None` to let the launcher allocate one.

use super::{grid_for, r, rw, Gpu, GpuBuf};
use crate::cpu::reduce::{block_rows, num_blocks};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    cols: u32,
    block: u32,
    square: u32,
    sqrt_out: u32,
}

const WG: u32 = 64;

/// Scratch words a reduction of x [R, C] needs (0 when R fits one block).
pub fn scratch_len(rows: usize, cols: usize) -> usize {
    let nb = num_blocks(rows);
    if nb > 1 {
        nb * cols
    } else {
        0
    }
}

#[derive(Clone, Copy)]
enum Kind {
    Sum,
    Squares,
    Norm,
    CountNonfinite,
}

fn reduce(
    g: &Gpu,
    kind: Kind,
    x: &GpuBuf,
    out: &GpuBuf,
    rows: usize,
    cols: usize,
    scratch: Option<&GpuBuf>,
) {
    let what = match kind {
        Kind::Sum => "sum",
        Kind::Squares => "sum_squares",
        Kind::Norm => "global_norm",
        Kind::CountNonfinite => "count_nonfinite",
    };
    assert!(
        x.len() >= rows * cols,
        "reduce::{what}: input holds {} words, fewer than {rows}×{cols}",
        x.len()
    );
    assert!(
        out.len() >= cols,
        "reduce::{what}: out holds {} words, fewer than C = {cols}",
        out.len()
    );
    if cols == 0 {
        return;
    }
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    assert!(
        rows * cols <= limit,
        "reduce::{what}: {rows}×{cols} words exceed the adapter's storage binding limit of {limit}"
    );
    let (first, rest) = match kind {
        Kind::CountNonfinite => ("count_nonfinite", "sum_rows_u32"),
        _ => ("sum_rows", "sum_rows"),
    };
    let square = matches!(kind, Kind::Squares | Kind::Norm) as u32;
    let sqrt_out = matches!(kind, Kind::Norm) as u32;
    let x = x.slice(0, rows * cols);
    let out = out.slice(0, cols);
    let nb = num_blocks(rows);
    let p1 = Params {
        rows: rows as u32,
        cols: cols as u32,
        block: block_rows(rows) as u32,
        square,
        sqrt_out: if nb == 1 { sqrt_out } else { 0 },
    };
    if nb == 1 {
        g.dispatch(
            "reduce",
            first,
            &[],
            &p1,
            &[r(&x), rw(&out)],
            grid_for(cols, WG),
        );
        return;
    }
    let need = scratch_len(rows, cols);
    let scratch = match scratch {
        Some(s) => {
            assert!(
                s.len() >= need,
                "reduce::{what}: scratch holds {} words, {rows}×{cols} needs {need} \
                 (gpu::reduce::scratch_len)",
                s.len()
            );
            s.slice(0, need)
        }
        None => g.zeros(need, "reduce scratch"),
    };
    g.dispatch(
        "reduce",
        first,
        &[],
        &p1,
        &[r(&x), rw(&scratch)],
        grid_for(need, WG),
    );
    let p2 = Params {
        rows: nb as u32,
        cols: cols as u32,
        block: nb as u32,
        square: 0,
        sqrt_out,
    };
    g.dispatch(
        "reduce",
        rest,
        &[],
        &p2,
        &[r(&scratch), rw(&out)],
        grid_for(cols, WG),
    );
}

/// out [C] = Σ_r x[r, :] — column sums of x [R, C] (written).
pub fn sum_rows(
    g: &Gpu,
    x: &GpuBuf,
    out: &GpuBuf,
    rows: usize,
    cols: usize,
    scratch: Option<&GpuBuf>,
) {
    reduce(g, Kind::Sum, x, out, rows, cols, scratch)
}

/// out [1] = Σ x over x [n] (written).
pub fn sum_all(g: &Gpu, x: &GpuBuf, out: &GpuBuf, n: usize, scratch: Option<&GpuBuf>) {
    reduce(g, Kind::Sum, x, out, n, 1, scratch)
}

/// out [1] = Σ x² over x [n] (written).
pub fn sum_squares(g: &Gpu, x: &GpuBuf, out: &GpuBuf, n: usize, scratch: Option<&GpuBuf>) {
    reduce(g, Kind::Squares, x, out, n, 1, scratch)
}

/// out [1] = √(Σ x²) over x [n] (written): the global gradient norm, left on the device for
/// `gpu::optim::adam_step` to read.
pub fn global_norm(g: &Gpu, x: &GpuBuf, out: &GpuBuf, n: usize, scratch: Option<&GpuBuf>) {
    reduce(g, Kind::Norm, x, out, n, 1, scratch)
}

/// out u32 [1] = number of NaN / ±Inf entries of x f32 [n] (written; read it with `read_u32`).
pub fn count_nonfinite(g: &Gpu, x: &GpuBuf, out: &GpuBuf, n: usize, scratch: Option<&GpuBuf>) {
    reduce(g, Kind::CountNonfinite, x, out, n, 1, scratch)
}
