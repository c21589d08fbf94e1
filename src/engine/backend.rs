//! One engine API over both backends, so model and training code is written once.
//!
//! [`Backend`] is implemented by [`CpuBackend`] (native Rust: the reference kernels' fast paths)
//! and by [`crate::gpu::Gpu`] (WGSL launchers recorded into one encoder, submitted once per step).
//! Every method is one kernel of the engine, named like its shader entry point; shapes use the
//! DESIGN §1 letters and are documented on the CPU and GPU functions each method calls.
//! Conventions: activation gradients are written (`=`), parameter gradients accumulated (`+=`),
//! exactly as in the kernels.

use std::cell::RefCell;

use super::CpuBuf;
use crate::cpu;
pub use crate::cpu::activation::Act;
use crate::gpu::{self, Gpu, GpuBuf};

/// The operations model code needs, on either backend.
#[allow(clippy::too_many_arguments)]
pub trait Backend {
    /// A view of 32-bit words on the device (f32, or u32 for indices and counts).
    type Buf: Clone + std::fmt::Debug;

    /// What this backend runs on, for logs.
    fn describe(&self) -> String;

    // ------------------------------------------------------------------ memory
    fn zeros(&self, len: usize, label: &str) -> Self::Buf;
    fn upload(&self, data: &[f32], label: &str) -> Self::Buf;
    fn upload_u32(&self, data: &[u32], label: &str) -> Self::Buf;
    /// Read back (on the GPU: submits and waits).
    fn read(&self, b: &Self::Buf) -> Vec<f32>;
    fn read_u32(&self, b: &Self::Buf) -> Vec<u32>;
    /// Overwrite a view with host data (in order with recorded work).
    fn write(&self, b: &Self::Buf, data: &[f32]);
    fn write_u32(&self, b: &Self::Buf, data: &[u32]);
    fn slice(&self, b: &Self::Buf, off: usize, len: usize) -> Self::Buf;
    fn len(b: &Self::Buf) -> usize;
    /// Zero a view (the "zero the gradients" fill).
    fn clear(&self, b: &Self::Buf);
    /// dst = src (views of equal length, different buffers).
    fn copy(&self, src: &Self::Buf, dst: &Self::Buf);
    /// Submit recorded work (no-op on the CPU).
    fn submit(&self);

    // ------------------------------------------------------------------ linear
    /// y [R, O] = x [R, I] · Wᵀ (+ b).
    fn linear_forward(
        &self,
        x: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        y: &Self::Buf,
        rows: usize,
        din: usize,
        dout: usize,
    );
    /// dx = dy·W (written, if given); dW += dyᵀx; db += Σ_r dy (if given).
    fn linear_backward(
        &self,
        x: &Self::Buf,
        w: &Self::Buf,
        dy: &Self::Buf,
        dx: Option<&Self::Buf>,
        dw: &Self::Buf,
        db: Option<&Self::Buf>,
        rows: usize,
        din: usize,
        dout: usize,
    );

    // ------------------------------------------------------------------ activation
    /// y [n] = act(x).
    fn act_forward(&self, act: Act, x: &Self::Buf, y: &Self::Buf, n: usize);
    /// dx [n] = dy ⊙ act'(from saved y) (written).
    fn act_backward(&self, act: Act, y: &Self::Buf, dy: &Self::Buf, dx: &Self::Buf, n: usize);
    /// dst [B, wide] columns [off, off + cols) = src [B, cols].
    fn concat(
        &self,
        src: &Self::Buf,
        dst: &Self::Buf,
        rows: usize,
        cols: usize,
        wide: usize,
        off: usize,
    );
    /// dst [B, cols] (=, or += with `accumulate`) src [B, wide] columns [off, off + cols).
    fn split(
        &self,
        src: &Self::Buf,
        dst: &Self::Buf,
        rows: usize,
        wide: usize,
        off: usize,
        cols: usize,
        accumulate: bool,
    );
    /// y [n] += alpha · x.
    fn add(&self, x: &Self::Buf, y: &Self::Buf, n: usize, alpha: f32);
    /// y [n] = value.
    fn fill(&self, y: &Self::Buf, n: usize, value: f32);

    // ------------------------------------------------------------------ GRU
    /// h_out [B, D] = GRUCell(x [B, I], h [B, D]); saved [B, 4D] = r | z | n | gh_n.
    fn gru_forward(
        &self,
        x: &Self::Buf,
        h: &Self::Buf,
        w_ih: &Self::Buf,
        w_hh: &Self::Buf,
        b_ih: &Self::Buf,
        b_hh: &Self::Buf,
        h_out: &Self::Buf,
        saved: &Self::Buf,
        rows: usize,
        din: usize,
        d: usize,
    );
    /// dx (written, if given), dh (written); dW_ih, dW_hh, db_ih, db_hh (accumulated).
    fn gru_backward(
        &self,
        x: &Self::Buf,
        h: &Self::Buf,
        w_ih: &Self::Buf,
        w_hh: &Self::Buf,
        saved: &Self::Buf,
        dh_out: &Self::Buf,
        dx: Option<&Self::Buf>,
        dh: &Self::Buf,
        grads: [&Self::Buf; 4],
        rows: usize,
        din: usize,
        d: usize,
    );

    // ------------------------------------------------------------------ gate
    /// z [n] = p > t ? 1 : 0.
    fn threshold(&self, p: &Self::Buf, z: &Self::Buf, n: usize, t: f32);
    /// y [B, cols] (=, or +=) x ⊙ s [B] per row.
    fn scale_rows(
        &self,
        x: &Self::Buf,
        s: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        cols: usize,
        accumulate: bool,
    );

    // ------------------------------------------------------------------ attention
    /// Masked attention over padded neighbour lists (see `cpu::attention`): q, k, v [B, D],
    /// idx [B, K] u32, count [B] u32, gate [B] → out [B, D], scores, weights [B, K+1].
    fn attention_forward(
        &self,
        q: &Self::Buf,
        k: &Self::Buf,
        v: &Self::Buf,
        idx: &Self::Buf,
        count: &Self::Buf,
        gate: Option<&Self::Buf>,
        out: &Self::Buf,
        scores: &Self::Buf,
        weights: &Self::Buf,
        n_agents: usize,
        k_slots: usize,
        d: usize,
    );
    /// Backward of [`Backend::attention_forward`]: dq, dk, dv [B, D], dscores [B, K+1] written.
    fn attention_backward(
        &self,
        q: &Self::Buf,
        k: &Self::Buf,
        v: &Self::Buf,
        idx: &Self::Buf,
        count: &Self::Buf,
        gate: Option<&Self::Buf>,
        out: &Self::Buf,
        scores: &Self::Buf,
        weights: &Self::Buf,
        dout: &Self::Buf,
        dq: &Self::Buf,
        dk: &Self::Buf,
        dv: &Self::Buf,
        dscores: &Self::Buf,
        n_agents: usize,
        k_slots: usize,
        d: usize,
    );
}

/// The native CPU backend.
#[derive(Default)]
pub struct CpuBackend {
    gru_scratch: RefCell<cpu::gru::Scratch>,
}

impl CpuBackend {
    pub fn new() -> Self {
        Self::default()
    }
}

/// Borrow a set of CPU views (inputs, outputs) for one kernel call.
macro_rules! cpu_call {
    ([$($r:expr),*], [$($w:expr),*], |$rs:ident, $ws:ident| $body:expr) => {
        CpuBuf::borrow_set(&[$($r),*], &[$($w),*], |$rs, $ws| $body)
    };
}

impl Backend for CpuBackend {
    type Buf = CpuBuf;

    fn describe(&self) -> String {
        format!("cpu ({} threads)", rayon::current_num_threads())
    }
    fn zeros(&self, len: usize, _label: &str) -> CpuBuf {
        CpuBuf::zeros(len)
    }
    fn upload(&self, data: &[f32], _label: &str) -> CpuBuf {
        CpuBuf::from_f32(data)
    }
    fn upload_u32(&self, data: &[u32], _label: &str) -> CpuBuf {
        CpuBuf::from_u32(data)
    }
    fn read(&self, b: &CpuBuf) -> Vec<f32> {
        b.to_f32()
    }
    fn read_u32(&self, b: &CpuBuf) -> Vec<u32> {
        b.to_u32()
    }
    fn write(&self, b: &CpuBuf, data: &[f32]) {
        b.write_f32(data)
    }
    fn write_u32(&self, b: &CpuBuf, data: &[u32]) {
        b.write_f32(bytemuck::cast_slice(data))
    }
    fn slice(&self, b: &CpuBuf, off: usize, len: usize) -> CpuBuf {
        b.slice(off, len)
    }
    fn len(b: &CpuBuf) -> usize {
        b.len()
    }
    fn clear(&self, b: &CpuBuf) {
        cpu_call!([], [b], |_r, w| w[0].fill(0.0))
    }
    fn copy(&self, src: &CpuBuf, dst: &CpuBuf) {
        cpu_call!([src], [dst], |r, w| w[0].copy_from_slice(r[0]))
    }
    fn submit(&self) {}

    fn linear_forward(
        &self,
        x: &CpuBuf,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        y: &CpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        match b {
            Some(b) => cpu_call!([x, w, b], [y], |r, o| cpu::linear::forward(
                r[0], r[1], r[2], o[0], rows, din, dout
            )),
            None => cpu_call!([x, w], [y], |r, o| {
                use cpu::gemm::{matmul, row_major, transposed};
                matmul(
                    r[0],
                    row_major(din),
                    r[1],
                    transposed(din),
                    o[0],
                    rows,
                    dout,
                    din,
                    false,
                )
            }),
        }
    }

    fn linear_backward(
        &self,
        x: &CpuBuf,
        w: &CpuBuf,
        dy: &CpuBuf,
        dx: Option<&CpuBuf>,
        dw: &CpuBuf,
        db: Option<&CpuBuf>,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        use cpu::gemm::{matmul, row_major, transposed};
        if let Some(dx) = dx {
            cpu_call!([dy, w], [dx], |r, o| matmul(
                r[0],
                row_major(dout),
                r[1],
                row_major(din),
                o[0],
                rows,
                din,
                dout,
                false
            ));
        }
        cpu_call!([dy, x], [dw], |r, o| matmul(
            r[0],
            transposed(dout),
            r[1],
            row_major(din),
            o[0],
            dout,
            din,
            rows,
            true
        ));
        if let Some(db) = db {
            cpu_call!([dy], [db], |r, o| cpu::linear::bias_backward(
                r[0], o[0], rows, dout
            ));
        }
    }

    fn act_forward(&self, act: Act, x: &CpuBuf, y: &CpuBuf, n: usize) {
        cpu_call!([x], [y], |r, o| cpu::activation::forward(
            act,
            &r[0][..n],
            &mut o[0][..n]
        ))
    }
    fn act_backward(&self, act: Act, y: &CpuBuf, dy: &CpuBuf, dx: &CpuBuf, n: usize) {
        cpu_call!([y, dy], [dx], |r, o| cpu::activation::backward(
            act,
            &r[0][..n],
            &r[1][..n],
            &mut o[0][..n]
        ))
    }
    fn concat(
        &self,
        src: &CpuBuf,
        dst: &CpuBuf,
        rows: usize,
        cols: usize,
        wide: usize,
        off: usize,
    ) {
        cpu_call!([src], [dst], |r, o| cpu::activation::concat(
            r[0], o[0], rows, cols, wide, off
        ))
    }
    fn split(
        &self,
        src: &CpuBuf,
        dst: &CpuBuf,
        rows: usize,
        wide: usize,
        off: usize,
        cols: usize,
        accumulate: bool,
    ) {
        cpu_call!([src], [dst], |r, o| cpu::activation::split(
            r[0], o[0], rows, wide, off, cols, accumulate
        ))
    }
    fn add(&self, x: &CpuBuf, y: &CpuBuf, n: usize, alpha: f32) {
        cpu_call!([x], [y], |r, o| cpu::activation::add(
            &r[0][..n],
            &mut o[0][..n],
            alpha
        ))
    }
    fn fill(&self, y: &CpuBuf, n: usize, value: f32) {
        cpu_call!([], [y], |_r, o| cpu::activation::fill(
            &mut o[0][..n],
            value
        ))
    }

    fn gru_forward(
        &self,
        x: &CpuBuf,
        h: &CpuBuf,
        w_ih: &CpuBuf,
        w_hh: &CpuBuf,
        b_ih: &CpuBuf,
        b_hh: &CpuBuf,
        h_out: &CpuBuf,
        saved: &CpuBuf,
        rows: usize,
        din: usize,
        d: usize,
    ) {
        let mut s = self.gru_scratch.borrow_mut();
        cpu_call!([x, h, w_ih, w_hh, b_ih, b_hh], [h_out, saved], |r, o| {
            let (ho, rest) = o.split_at_mut(1);
            cpu::gru::forward(
                r[0], r[1], r[2], r[3], r[4], r[5], ho[0], rest[0], &mut s, rows, din, d,
            )
        })
    }

    fn gru_backward(
        &self,
        x: &CpuBuf,
        h: &CpuBuf,
        w_ih: &CpuBuf,
        w_hh: &CpuBuf,
        saved: &CpuBuf,
        dh_out: &CpuBuf,
        dx: Option<&CpuBuf>,
        dh: &CpuBuf,
        grads: [&CpuBuf; 4],
        rows: usize,
        din: usize,
        d: usize,
    ) {
        let mut s = self.gru_scratch.borrow_mut();
        let [dw_ih, dw_hh, db_ih, db_hh] = grads;
        match dx {
            Some(dx) => cpu_call!(
                [x, h, w_ih, w_hh, saved, dh_out],
                [dx, dh, dw_ih, dw_hh, db_ih, db_hh],
                |r, o| {
                    let [dx, dh, a, b, c, e] = o else {
                        unreachable!()
                    };
                    cpu::gru::backward(
                        r[0],
                        r[1],
                        r[2],
                        r[3],
                        r[4],
                        r[5],
                        Some(dx),
                        dh,
                        a,
                        b,
                        c,
                        e,
                        &mut s,
                        rows,
                        din,
                        d,
                    )
                }
            ),
            None => cpu_call!(
                [x, h, w_ih, w_hh, saved, dh_out],
                [dh, dw_ih, dw_hh, db_ih, db_hh],
                |r, o| {
                    let [dh, a, b, c, e] = o else { unreachable!() };
                    cpu::gru::backward(
                        r[0], r[1], r[2], r[3], r[4], r[5], None, dh, a, b, c, e, &mut s, rows,
                        din, d,
                    )
                }
            ),
        }
    }

    fn threshold(&self, p: &CpuBuf, z: &CpuBuf, n: usize, t: f32) {
        cpu_call!([p], [z], |r, o| cpu::activation::threshold(
            &r[0][..n],
            &mut o[0][..n],
            t
        ))
    }
    fn scale_rows(
        &self,
        x: &CpuBuf,
        s: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        cols: usize,
        accumulate: bool,
    ) {
        cpu_call!([x, s], [y], |r, o| cpu::activation::scale_rows(
            r[0], r[1], o[0], rows, cols, accumulate
        ))
    }

    fn attention_forward(
        &self,
        q: &CpuBuf,
        k: &CpuBuf,
        v: &CpuBuf,
        idx: &CpuBuf,
        count: &CpuBuf,
        gate: Option<&CpuBuf>,
        out: &CpuBuf,
        scores: &CpuBuf,
        weights: &CpuBuf,
        n_agents: usize,
        k_slots: usize,
        d: usize,
    ) {
        let gate_buf = gate.cloned().unwrap_or_else(|| CpuBuf::zeros(0));
        cpu_call!(
            [q, k, v, idx, count, &gate_buf],
            [out, scores, weights],
            |r, o| {
                let [out, scores, weights] = o else {
                    unreachable!()
                };
                cpu::attention::forward(
                    r[0],
                    r[1],
                    r[2],
                    bytemuck::cast_slice(r[3]),
                    bytemuck::cast_slice(r[4]),
                    gate.map(|_| r[5]),
                    out,
                    scores,
                    weights,
                    n_agents,
                    k_slots,
                    d,
                )
            }
        )
    }

    fn attention_backward(
        &self,
        q: &CpuBuf,
        k: &CpuBuf,
        v: &CpuBuf,
        idx: &CpuBuf,
        count: &CpuBuf,
        gate: Option<&CpuBuf>,
        out: &CpuBuf,
        scores: &CpuBuf,
        weights: &CpuBuf,
        dout: &CpuBuf,
        dq: &CpuBuf,
        dk: &CpuBuf,
        dv: &CpuBuf,
        dscores: &CpuBuf,
        n_agents: usize,
        k_slots: usize,
        d: usize,
    ) {
        let gate_buf = gate.cloned().unwrap_or_else(|| CpuBuf::zeros(0));
        cpu_call!(
            [q, k, v, idx, count, &gate_buf, out, scores, weights, dout],
            [dq, dk, dv, dscores],
            |r, o| {
                let [dq, dk, dv, ds] = o else { unreachable!() };
                cpu::attention::backward(
                    r[0],
                    r[1],
                    r[2],
                    bytemuck::cast_slice(r[3]),
                    bytemuck::cast_slice(r[4]),
                    gate.map(|_| r[5]),
                    r[6],
                    r[7],
                    r[8],
                    r[9],
                    dq,
                    dk,
                    dv,
                    ds,
                    n_agents,
                    k_slots,
                    d,
                )
            }
        )
    }
}

/// The GPU backend: every method records dispatches into the context's encoder.
pub struct GpuBackend {
    pub gpu: Gpu,
    gru_scratch: RefCell<Option<(usize, gpu::gru::Scratch)>>,
}

impl GpuBackend {
    pub fn new(gpu: Gpu) -> Self {
        GpuBackend {
            gpu,
            gru_scratch: RefCell::new(None),
        }
    }

    fn with_gru_scratch<R>(
        &self,
        rows: usize,
        d: usize,
        f: impl FnOnce(&gpu::gru::Scratch) -> R,
    ) -> R {
        let mut s = self.gru_scratch.borrow_mut();
        let need = rows * d;
        if s.as_ref().is_none_or(|(cap, _)| *cap < need) {
            *s = Some((need, gpu::gru::Scratch::new(&self.gpu, rows, d)));
        }
        f(&s.as_ref().expect("just set").1)
    }
}

impl Backend for GpuBackend {
    type Buf = GpuBuf;

    fn describe(&self) -> String {
        format!("gpu: {}", self.gpu.describe())
    }
    fn zeros(&self, len: usize, label: &str) -> GpuBuf {
        self.gpu.zeros(len, label)
    }
    fn upload(&self, data: &[f32], label: &str) -> GpuBuf {
        self.gpu.upload(data, label)
    }
    fn upload_u32(&self, data: &[u32], label: &str) -> GpuBuf {
        self.gpu.upload(data, label)
    }
    fn read(&self, b: &GpuBuf) -> Vec<f32> {
        self.gpu.read(b)
    }
    fn read_u32(&self, b: &GpuBuf) -> Vec<u32> {
        self.gpu.read_u32(b)
    }
    fn write(&self, b: &GpuBuf, data: &[f32]) {
        self.gpu.write(b, data)
    }
    fn write_u32(&self, b: &GpuBuf, data: &[u32]) {
        self.gpu.write(b, data)
    }
    fn slice(&self, b: &GpuBuf, off: usize, len: usize) -> GpuBuf {
        b.slice(off, len)
    }
    fn len(b: &GpuBuf) -> usize {
        b.len()
    }
    fn clear(&self, b: &GpuBuf) {
        self.gpu.clear(b)
    }
    fn copy(&self, src: &GpuBuf, dst: &GpuBuf) {
        self.gpu.copy(src, dst)
    }
    fn submit(&self) {
        self.gpu.submit()
    }

    fn linear_forward(
        &self,
        x: &GpuBuf,
        w: &GpuBuf,
        b: Option<&GpuBuf>,
        y: &GpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        let g = &self.gpu;
        gpu::linear::matmul(
            g,
            gpu::linear::default_variant(g),
            x,
            (din, 1),
            w,
            (1, din),
            b,
            y,
            (rows, dout, din),
            false,
        )
    }

    fn linear_backward(
        &self,
        x: &GpuBuf,
        w: &GpuBuf,
        dy: &GpuBuf,
        dx: Option<&GpuBuf>,
        dw: &GpuBuf,
        db: Option<&GpuBuf>,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        let g = &self.gpu;
        match db {
            Some(db) => gpu::linear::backward(g, x, w, dy, dx, dw, db, rows, din, dout),
            None => {
                let v = gpu::linear::default_variant(g);
                if let Some(dx) = dx {
                    gpu::linear::matmul(
                        g,
                        v,
                        dy,
                        (dout, 1),
                        w,
                        (din, 1),
                        None,
                        dx,
                        (rows, din, dout),
                        false,
                    );
                }
                gpu::linear::matmul(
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
            }
        }
    }

    fn act_forward(&self, act: Act, x: &GpuBuf, y: &GpuBuf, n: usize) {
        gpu::activation::forward(&self.gpu, act, x, y, n)
    }
    fn act_backward(&self, act: Act, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, n: usize) {
        gpu::activation::backward(&self.gpu, act, y, dy, dx, n)
    }
    fn concat(
        &self,
        src: &GpuBuf,
        dst: &GpuBuf,
        rows: usize,
        cols: usize,
        wide: usize,
        off: usize,
    ) {
        gpu::activation::concat(&self.gpu, src, dst, rows, cols, wide, off)
    }
    fn split(
        &self,
        src: &GpuBuf,
        dst: &GpuBuf,
        rows: usize,
        wide: usize,
        off: usize,
        cols: usize,
        accumulate: bool,
    ) {
        gpu::activation::split(&self.gpu, src, dst, rows, wide, off, cols, accumulate)
    }
    fn add(&self, x: &GpuBuf, y: &GpuBuf, n: usize, alpha: f32) {
        gpu::activation::add(&self.gpu, x, y, n, alpha)
    }
    fn fill(&self, y: &GpuBuf, n: usize, value: f32) {
        gpu::activation::fill(&self.gpu, y, n, value)
    }

    fn gru_forward(
        &self,
        x: &GpuBuf,
        h: &GpuBuf,
        w_ih: &GpuBuf,
        w_hh: &GpuBuf,
        b_ih: &GpuBuf,
        b_hh: &GpuBuf,
        h_out: &GpuBuf,
        saved: &GpuBuf,
        rows: usize,
        din: usize,
        d: usize,
    ) {
        self.with_gru_scratch(rows, d, |s| {
            gpu::gru::forward(
                &self.gpu, x, h, w_ih, w_hh, b_ih, b_hh, h_out, saved, s, rows, din, d,
            )
        })
    }

    fn gru_backward(
        &self,
        x: &GpuBuf,
        h: &GpuBuf,
        w_ih: &GpuBuf,
        w_hh: &GpuBuf,
        saved: &GpuBuf,
        dh_out: &GpuBuf,
        dx: Option<&GpuBuf>,
        dh: &GpuBuf,
        grads: [&GpuBuf; 4],
        rows: usize,
        din: usize,
        d: usize,
    ) {
        let [dw_ih, dw_hh, db_ih, db_hh] = grads;
        self.with_gru_scratch(rows, d, |s| {
            gpu::gru::backward(
                &self.gpu, x, h, w_ih, w_hh, saved, dh_out, dx, dh, dw_ih, dw_hh, db_ih, db_hh, s,
                rows, din, d,
            )
        })
    }

    fn threshold(&self, p: &GpuBuf, z: &GpuBuf, n: usize, t: f32) {
        gpu::activation::threshold(&self.gpu, p, z, n, t)
    }
    fn scale_rows(
        &self,
        x: &GpuBuf,
        s: &GpuBuf,
        y: &GpuBuf,
        rows: usize,
        cols: usize,
        accumulate: bool,
    ) {
        gpu::activation::scale_rows(&self.gpu, x, s, y, rows, cols, accumulate)
    }

    fn attention_forward(
        &self,
        q: &GpuBuf,
        k: &GpuBuf,
        v: &GpuBuf,
        idx: &GpuBuf,
        count: &GpuBuf,
        gate: Option<&GpuBuf>,
        out: &GpuBuf,
        scores: &GpuBuf,
        weights: &GpuBuf,
        n_agents: usize,
        k_slots: usize,
        d: usize,
    ) {
        gpu::attention::forward(
            &self.gpu, q, k, v, idx, count, gate, out, scores, weights, n_agents, k_slots, d,
        )
    }

    fn attention_backward(
        &self,
        q: &GpuBuf,
        k: &GpuBuf,
        v: &GpuBuf,
        idx: &GpuBuf,
        count: &GpuBuf,
        gate: Option<&GpuBuf>,
        out: &GpuBuf,
        scores: &GpuBuf,
        weights: &GpuBuf,
        dout: &GpuBuf,
        dq: &GpuBuf,
        dk: &GpuBuf,
        dv: &GpuBuf,
        dscores: &GpuBuf,
        n_agents: usize,
        k_slots: usize,
        d: usize,
    ) {
        gpu::attention::backward(
            &self.gpu, q, k, v, idx, count, gate, out, scores, weights, dout, dq, dk, dv, dscores,
            n_agents, k_slots, d,
        )
    }
}
