//! Launchers for `shaders/gru.wgsl`: the GRU cell, PyTorch GRUCell equations (DESIGN §2).
//!
//! Shapes: x [B, I], h [B, D], W_ih [3D, I], W_hh [3D, D], b_ih [3D], b_hh [3D] (gate blocks
//! r | z | n, PyTorch layout), h' [B, D]. The two matmuls are `gpu::linear`; the gate math is one
//! fused elementwise kernel per direction. Saved for the backward: `saved` [B, 4D], each row
//! r | z | n | gh_n (gh_n = W_hn h + b_hn, the term the reset gate multiplies), the same layout as
//! `cpu::gru`. Activation gradients (dx, dh) are written (`=`), parameter gradients accumulated
//! (`+=`).

use super::linear::{self, default_variant};
use super::{grid_for, r, rw, Gpu, GpuBuf};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    d: u32,
}

/// Per-step scratch of the GRU: two [B, 3D] buffers. The forward holds gi and gh in them, the
/// backward overwrites them with dgi and dgh (it needs only `saved`), so one `Scratch` serves
/// both directions and every step; allocate it once for the largest B.
pub struct Scratch {
    /// gi [B, 3D] in the forward, dgi [B, 3D] in the backward.
    pub gi: GpuBuf,
    /// gh [B, 3D] in the forward, dgh [B, 3D] in the backward.
    pub gh: GpuBuf,
    /// The cell's direct term of dh [B, D] when the backward's caller does not want dh.
    pub dh: GpuBuf,
}

impl Scratch {
    /// Scratch for up to `rows` rows of hidden size `d`.
    pub fn new(g: &Gpu, rows: usize, d: usize) -> Scratch {
        Scratch {
            gi: g.zeros(rows * 3 * d, "gru scratch gi/dgi"),
            gh: g.zeros(rows * 3 * d, "gru scratch gh/dgh"),
            dh: g.zeros(rows * d, "gru scratch dh"),
        }
    }

    fn views(&self, rows: usize, d: usize) -> (GpuBuf, GpuBuf) {
        let n = rows * 3 * d;
        assert!(
            self.gi.len() >= n && self.gh.len() >= n,
            "gru: scratch holds {} words, {rows} rows of D={d} need {n}",
            self.gi.len().min(self.gh.len())
        );
        (self.gi.slice(0, n), self.gh.slice(0, n))
    }
}

/// Rows per cell dispatch such that the widest binding ([rows, 4D]) fits the adapter's storage
/// binding limit (llvmpipe: 128 MiB); a multiple of 64 rows keeps every view 256-byte aligned.
fn row_chunk(g: &Gpu, rows: usize, d: usize) -> usize {
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    let chunk = ((limit / (4 * d).max(1)) / 64 * 64).max(64);
    chunk.min(rows.max(1))
}

/// The fused cell, forward: gi [B, 3D], gh [B, 3D], h [B, D] → h_out [B, D],
/// saved [B, 4D] = r | z | n | gh_n (both written).
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_forward(
    g: &Gpu,
    gi: &GpuBuf,
    gh: &GpuBuf,
    h: &GpuBuf,
    h_out: &GpuBuf,
    saved: &GpuBuf,
    rows: usize,
    d: usize,
) {
    let chunk = row_chunk(g, rows, d);
    for r0 in (0..rows).step_by(chunk) {
        let rr = chunk.min(rows - r0);
        let p = Params {
            rows: rr as u32,
            d: d as u32,
        };
        let (s3, s1, s4) = (
            (r0 * 3 * d, rr * 3 * d),
            (r0 * d, rr * d),
            (r0 * 4 * d, rr * 4 * d),
        );
        g.dispatch(
            "gru",
            "gru_cell_forward",
            &[],
            &p,
            &[
                r(&gi.slice(s3.0, s3.1)),
                r(&gh.slice(s3.0, s3.1)),
                r(&h.slice(s1.0, s1.1)),
                rw(&h_out.slice(s1.0, s1.1)),
                rw(&saved.slice(s4.0, s4.1)),
            ],
            grid_for(rr * d, 64),
        );
    }
}

/// The fused cell, backward (inverts the lines of [`gru_cell_forward`]):
/// saved [B, 4D], h [B, D], dh_out [B, D] → dgi [B, 3D], dgh [B, 3D] and dh [B, D] = dh' ⊙ z, the
/// direct part of dh only (all written).
#[allow(clippy::too_many_arguments)]
pub fn gru_cell_backward(
    g: &Gpu,
    saved: &GpuBuf,
    h: &GpuBuf,
    dh_out: &GpuBuf,
    dgi: &GpuBuf,
    dgh: &GpuBuf,
    dh: &GpuBuf,
    rows: usize,
    d: usize,
) {
    let chunk = row_chunk(g, rows, d);
    for r0 in (0..rows).step_by(chunk) {
        let rr = chunk.min(rows - r0);
        let p = Params {
            rows: rr as u32,
            d: d as u32,
        };
        let (s3, s1, s4) = (
            (r0 * 3 * d, rr * 3 * d),
            (r0 * d, rr * d),
            (r0 * 4 * d, rr * 4 * d),
        );
        g.dispatch(
            "gru",
            "gru_cell_backward",
            &[],
            &p,
            &[
                r(&saved.slice(s4.0, s4.1)),
                r(&h.slice(s1.0, s1.1)),
                r(&dh_out.slice(s1.0, s1.1)),
                rw(&dgi.slice(s3.0, s3.1)),
                rw(&dgh.slice(s3.0, s3.1)),
                rw(&dh.slice(s1.0, s1.1)),
            ],
            grid_for(rr * d, 64),
        );
    }
}

/// GRU cell forward: h_out [B, D] = GRUCell(x [B, I], h [B, D]) (written), saved [B, 4D] =
/// r | z | n | gh_n (written). Three dispatch groups: gi = x W_ihᵀ + b_ih, gh = h W_hhᵀ + b_hh
/// (into `scratch`), then the fused cell. `h_out` must not alias `h`.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    g: &Gpu,
    x: &GpuBuf,
    h: &GpuBuf,
    w_ih: &GpuBuf,
    w_hh: &GpuBuf,
    b_ih: &GpuBuf,
    b_hh: &GpuBuf,
    h_out: &GpuBuf,
    saved: &GpuBuf,
    scratch: &Scratch,
    rows: usize,
    din: usize,
    d: usize,
) {
    let (gi, gh) = scratch.views(rows, d);
    linear::forward(g, x, w_ih, b_ih, &gi, rows, din, 3 * d);
    linear::forward(g, h, w_hh, b_hh, &gh, rows, d, 3 * d);
    gru_cell_forward(g, &gi, &gh, h, h_out, saved, rows, d);
}

/// GRU cell backward of [`forward`], given dh_out = ∂L/∂h' [B, D]:
///   dx [B, I]      = dgi · W_ih                      (written; skipped when `dx` is None)
///   dh [B, D]      = dh' ⊙ z + dgh · W_hh            (written; skipped when `dh` is None)
///   dW_ih [3D, I] += dgiᵀ · x,   db_ih [3D] += Σ_b dgi  (accumulated)
///   dW_hh [3D, D] += dghᵀ · h,   db_hh [3D] += Σ_b dgh  (accumulated)
/// with dgi, dgh [B, 3D] from the fused cell backward (held in `scratch`, overwriting gi/gh).
/// `dh` must not alias `dh_out` or `h`.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    g: &Gpu,
    x: &GpuBuf,
    h: &GpuBuf,
    w_ih: &GpuBuf,
    w_hh: &GpuBuf,
    saved: &GpuBuf,
    dh_out: &GpuBuf,
    dx: Option<&GpuBuf>,
    dh: Option<&GpuBuf>,
    dw_ih: &GpuBuf,
    dw_hh: &GpuBuf,
    db_ih: &GpuBuf,
    db_hh: &GpuBuf,
    scratch: &Scratch,
    rows: usize,
    din: usize,
    d: usize,
) {
    let (dgi, dgh) = scratch.views(rows, d);
    // Without dh the cell's direct term goes to the scratch and the dh product is not formed.
    let direct = scratch.dh.slice(0, rows * d);
    gru_cell_backward(
        g,
        saved,
        h,
        dh_out,
        &dgi,
        &dgh,
        dh.unwrap_or(&direct),
        rows,
        d,
    );
    linear::backward(g, x, w_ih, &dgi, dx, dw_ih, db_ih, rows, din, 3 * d);
    linear::backward(g, h, w_hh, &dgh, None, dw_hh, db_hh, rows, d, 3 * d);
    let Some(dh) = dh else { return };
    // dh += dgh [B, 3D] · W_hh [3D, D]: the dx product of the linear family, accumulated onto
    // the direct term the cell wrote.
    linear::matmul(
        g,
        default_variant(g),
        &dgh,
        (3 * d, 1),
        w_hh,
        (d, 1),
        None,
        dh,
        (rows, d, 3 * d),
        true,
    );
}
