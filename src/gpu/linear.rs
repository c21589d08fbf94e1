//! Launchers for `shaders/linear.wgsl`. Shapes: x [R, I], W [O, I] (PyTorch layout), b [O],
//! y [R, O]. Activation gradients are written (`=`), parameter gradients accumulated (`+=`).

use super::{grid_for, r, rw, Gpu, GpuBuf};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    sam: u32,
    sak: u32,
    sbk: u32,
    sbn: u32,
    beta: f32,
    has_bias: u32,
    tiles_n: u32,
    a_kc: u32,
    b_kc: u32,
}

/// Which matmul variant a launch uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Register-tiled with vec4 loads where the operands allow it (contiguous dimension and
    /// strides multiples of 4), else [`Variant::Register`]. Software adapters (llvmpipe).
    Register4,
    /// Register-tiled, scalar loads, barrier-free: any shape.
    Register,
    /// Shared-memory tiled (discrete and integrated GPUs).
    Shared,
}

/// The variant the adapter type calls for.
pub fn default_variant(g: &Gpu) -> Variant {
    if g.prefers_shared_memory() {
        Variant::Shared
    } else {
        Variant::Register4
    }
}

/// C[m, n] = beta·C + Σ_k A[m, k]·B[k, n] (+ bias[n]) with strided A and B.
///
/// Problems whose bindings exceed the adapter's `max_storage_buffer_binding_size` (llvmpipe:
/// 128 MiB, e.g. 10⁵ rows × 512) are split into chunks along m and k of multiples of 64, so every
/// view starts on a 256-byte boundary; k chunks after the first accumulate (bias added once).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    g: &Gpu,
    variant: Variant,
    a: &GpuBuf,
    (sam, sak): (usize, usize),
    b: &GpuBuf,
    (sbk, sbn): (usize, usize),
    bias: Option<&GpuBuf>,
    c: &GpuBuf,
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
) {
    assert!(c.len() >= m * n, "matmul: C holds {} < {m}×{n}", c.len());
    if m == 0 || n == 0 {
        return;
    }
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    let extent = |s0: usize, s1: usize, d0: usize, d1: usize| {
        (d0.max(1) - 1) * s0 + (d1.max(1) - 1) * s1 + 1
    };
    let fits = |mc: usize, kc: usize| {
        extent(sam, sak, mc, kc) <= limit && extent(sbk, sbn, kc, n) <= limit && mc * n <= limit
    };
    let (mut mc, mut kc) = (m, k.max(1));
    while !fits(mc, kc) {
        assert!(
            mc > 64 || kc > 64,
            "matmul: a 64-row chunk of {m}×{n}×{k} exceeds the binding limit"
        );
        if mc >= kc {
            mc = (mc / 2).next_multiple_of(64);
        } else {
            kc = (kc / 2).next_multiple_of(64);
        }
    }
    let view = |buf: &GpuBuf, off: usize, ext: usize| buf.slice(off, ext.min(buf.len() - off));
    for m0 in (0..m).step_by(mc) {
        let mm = mc.min(m - m0);
        let mut first = true;
        let mut k0 = 0;
        loop {
            let kk = kc.min(k - k0.min(k));
            let av = view(a, m0 * sam + k0 * sak, extent(sam, sak, mm, kk));
            let bv = view(b, k0 * sbk, extent(sbk, sbn, kk, n));
            let cv = c.slice(m0 * n, mm * n);
            let acc = accumulate || !first;
            dispatch_matmul(
                g,
                variant,
                &av,
                (sam, sak),
                &bv,
                (sbk, sbn),
                bias.filter(|_| first),
                &cv,
                (mm, n, kk),
                acc,
            );
            first = false;
            k0 += kc;
            if k0 >= k {
                break;
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn dispatch_matmul(
    g: &Gpu,
    variant: Variant,
    a: &GpuBuf,
    (sam, sak): (usize, usize),
    b: &GpuBuf,
    (sbk, sbn): (usize, usize),
    bias: Option<&GpuBuf>,
    c: &GpuBuf,
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
) {
    let tiles_n = n.div_ceil(4) as u32;
    let p = Params {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        sam: sam as u32,
        sak: sak as u32,
        sbk: sbk as u32,
        sbn: sbn as u32,
        beta: if accumulate { 1.0 } else { 0.0 },
        has_bias: bias.is_some() as u32,
        tiles_n,
        a_kc: (sak == 1) as u32,
        b_kc: (sbk == 1) as u32,
    };
    let bias = bias.unwrap_or(a);
    let bufs = [r(a), r(b), r(bias), rw(c)];
    // vec4 loads need one unit stride per operand, the other stride a multiple of 4, and views
    // starting on 16 bytes (chunk offsets are multiples of 64 rows, so they do).
    let a_ok = (sak == 1 && sam % 4 == 0) || (sam == 1 && sak % 4 == 0);
    let b_ok = (sbk == 1 && sbn % 4 == 0) || (sbn == 1 && sbk % 4 == 0);
    let variant = match variant {
        Variant::Register4
            if !(a_ok
                && b_ok
                && a.byte_offset().is_multiple_of(16)
                && b.byte_offset().is_multiple_of(16)) =>
        {
            Variant::Register
        }
        v => v,
    };
    match variant {
        Variant::Register4 => {
            let tiles = m.div_ceil(4) * tiles_n as usize;
            let bufs = [r(a), r(b), r(bias), rw(c), r(a), r(b)];
            g.dispatch("linear", "matmul_reg4", &[], &p, &bufs, grid_for(tiles, 64));
        }
        Variant::Register => {
            let tiles = m.div_ceil(4) * tiles_n as usize;
            g.dispatch("linear", "matmul_reg", &[], &p, &bufs, grid_for(tiles, 64));
        }
        Variant::Shared => {
            let wg = [n.div_ceil(64) as u32, m.div_ceil(64) as u32, 1];
            assert!(
                wg[1] <= g.limits().max_compute_workgroups_per_dimension,
                "matmul_smem: m too large"
            );
            g.dispatch("linear", "matmul_smem", &[], &p, &bufs, wg);
        }
    }
}

/// y [R, O] = x [R, I] · Wᵀ + b.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    g: &Gpu,
    x: &GpuBuf,
    w: &GpuBuf,
    b: &GpuBuf,
    y: &GpuBuf,
    rows: usize,
    din: usize,
    dout: usize,
) {
    forward_with(g, default_variant(g), x, w, b, y, rows, din, dout)
}

/// [`forward`] with an explicit variant (tests and benches run both).
#[allow(clippy::too_many_arguments)]
pub fn forward_with(
    g: &Gpu,
    v: Variant,
    x: &GpuBuf,
    w: &GpuBuf,
    b: &GpuBuf,
    y: &GpuBuf,
    rows: usize,
    din: usize,
    dout: usize,
) {
    matmul(
        g,
        v,
        x,
        (din, 1),
        w,
        (1, din),
        Some(b),
        y,
        (rows, dout, din),
        false,
    )
}

/// Backward of `y = x Wᵀ + b`:
///   dx [R, I]  = dy · W          (written; skipped when `dx` is None, e.g. for the first layer)
///   dW [O, I] += dyᵀ · x         (accumulated)
///   db [O]    += Σ_r dy[r, :]    (accumulated)
#[allow(clippy::too_many_arguments)]
pub fn backward(
    g: &Gpu,
    x: &GpuBuf,
    w: &GpuBuf,
    dy: &GpuBuf,
    dx: Option<&GpuBuf>,
    dw: &GpuBuf,
    db: &GpuBuf,
    rows: usize,
    din: usize,
    dout: usize,
) {
    backward_with(g, default_variant(g), x, w, dy, dx, dw, db, rows, din, dout)
}

/// dx [B, I] = dy [B, O] · W [O, I] (written), no parameter gradients: the CPU twin is
/// `cpu::linear::backward_input`.
#[allow(clippy::too_many_arguments)]
pub fn backward_input(
    g: &Gpu,
    w: &GpuBuf,
    dy: &GpuBuf,
    dx: &GpuBuf,
    rows: usize,
    din: usize,
    dout: usize,
    accumulate: bool,
) {
    backward_input_with(
        g,
        default_variant(g),
        w,
        dy,
        dx,
        rows,
        din,
        dout,
        accumulate,
    )
}

/// [`backward_input`] with an explicit variant.
#[allow(clippy::too_many_arguments)]
pub fn backward_input_with(
    g: &Gpu,
    v: Variant,
    w: &GpuBuf,
    dy: &GpuBuf,
    dx: &GpuBuf,
    rows: usize,
    din: usize,
    dout: usize,
    accumulate: bool,
) {
    matmul(
        g,
        v,
        dy,
        (dout, 1),
        w,
        (din, 1),
        None,
        dx,
        (rows, din, dout),
        accumulate,
    );
}

/// [`backward`] with an explicit variant.
#[allow(clippy::too_many_arguments)]
pub fn backward_with(
    g: &Gpu,
    v: Variant,
    x: &GpuBuf,
    w: &GpuBuf,
    dy: &GpuBuf,
    dx: Option<&GpuBuf>,
    dw: &GpuBuf,
    db: &GpuBuf,
    rows: usize,
    din: usize,
    dout: usize,
) {
    if let Some(dx) = dx {
        backward_input_with(g, v, w, dy, dx, rows, din, dout, false);
    }
    matmul(
        g,
        v,
        dy,
        (1, dout),
        x,
        (din, 1),
        None,
        dw,
        (dout, din, rows),
        true,
    );
    let p = Params {
        m: rows as u32,
        n: dout as u32,
        k: 0,
        sam: 0,
        sak: 0,
        sbk: 0,
        sbn: 0,
        beta: 1.0,
        has_bias: 0,
        tiles_n: 0,
        a_kc: 0,
        b_kc: 0,
    };
    // Rows in chunks that fit one binding (multiples of 64 rows keep views aligned).
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    let chunk = ((limit / dout.max(1)) / 64 * 64).max(64);
    for r0 in (0..rows).step_by(chunk) {
        let rr = chunk.min(rows - r0);
        let dyv = dy.slice(r0 * dout, rr * dout);
        let p = Params { m: rr as u32, ..p };
        g.dispatch(
            "linear",
            "linear_bias_backward",
            &[],
            &p,
            &[r(&dyv), r(&dyv), r(&dyv), rw(db)],
            grid_for(dout, 64),
        );
    }
}

/// Row-masked forward without bias (`matmul_rows`; CPU twin `cpu::linear::forward_rows`) of
/// projections sharing one input and mask: ys[j] [R, O] = x [R, I] · W_jᵀ on the rows with
/// `mask` [R] ≠ 0, 0 on the others (written). The kept rows are listed once on the device
/// (`idx` u32 [≥ R], `count` u32 [≥ 1] are scratch), then only they are multiplied, one
/// `matmul_rows` per weight: no readback, and the cost follows the kept rows. Returns false,
/// recording nothing, when x or a y exceeds one binding (the caller then projects every row).
#[allow(clippy::too_many_arguments)]
pub fn forward_rows(
    g: &Gpu,
    x: &GpuBuf,
    ws: &[&GpuBuf],
    mask: &GpuBuf,
    ys: &[&GpuBuf],
    (idx, count): (&GpuBuf, &GpuBuf),
    rows: usize,
    din: usize,
    dout: usize,
) -> bool {
    assert_eq!(ws.len(), ys.len(), "forward_rows: one output per weight");
    assert!(
        idx.len() >= rows && !count.is_empty(),
        "forward_rows: scratch too small"
    );
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    if rows * din.max(dout) > limit || din * dout > limit {
        return false;
    }
    let ys: Vec<GpuBuf> = ys.iter().map(|y| y.slice(0, rows * dout)).collect();
    for y in &ys {
        g.clear(y);
    }
    if rows == 0 || dout == 0 || ws.is_empty() {
        return true;
    }
    let count = count.slice(0, 1);
    g.clear(&count);
    let x = x.slice(0, rows * din);
    let params = |w: &GpuBuf| Params {
        m: rows as u32,
        n: dout as u32,
        k: din as u32,
        sam: din as u32,
        sak: 1,
        sbk: 1,
        sbn: din as u32,
        beta: 0.0,
        has_bias: 0,
        tiles_n: dout.div_ceil(4) as u32,
        a_kc: (din.is_multiple_of(4)
            && x.byte_offset().is_multiple_of(16)
            && w.byte_offset().is_multiple_of(16)) as u32,
        b_kc: 1,
    };
    // Bindings 1–9 (x, W, bias, y, x4, W4, mask, idx, count); the compaction reads only the
    // mask and writes idx and count, the others are placeholders.
    let bufs = |w, y| {
        [
            r(&x),
            r(w),
            r(&x),
            rw(y),
            r(&x),
            r(w),
            r(mask),
            rw(idx),
            rw(&count),
        ]
    };
    let p = params(ws[0]);
    g.dispatch(
        "linear",
        "linear_rows_compact",
        &[],
        &p,
        &bufs(ws[0], &ys[0]),
        grid_for(rows, 64),
    );
    let tiles = rows.div_ceil(4) * p.tiles_n as usize;
    for (w, y) in ws.iter().zip(&ys) {
        g.dispatch(
            "linear",
            "matmul_rows",
            &[],
            &params(w),
            &bufs(w, y),
            grid_for(tiles, 64),
        );
    }
    true
}
