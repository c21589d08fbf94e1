//! One engine API over both backends, so model and training code is written once.
//!
//! [`Backend`] is implemented by [`CpuBackend`] (native Rust: the reference kernels' fast paths)
//! and by [`crate::gpu::Gpu`] (WGSL launchers recorded into one encoder, submitted once per step).
//! Every method is one kernel of the engine, named like its shader entry point; shapes use the
//! DESIGN §1 letters and are documented on the CPU and GPU functions each method calls.
//! Conventions: activation gradients are written (`=`), parameter gradients accumulated (`+=`),
//! exactly as in the kernels.

use std::cell::RefCell;

use super::{CpuBuf, DeviceMemory};
use crate::cpu;
pub use crate::cpu::activation::Act;
pub use crate::cpu::attention::AttnOpts;
pub use crate::cpu::optim::AdamConfig;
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
    /// Submit and wait until the device is idle (benchmarks; no-op on the CPU).
    fn sync(&self);
    /// (kernel dispatches recorded, bytes read back to the host) since the backend was made, for
    /// the per-step report; None on the CPU backend (no device, nothing to copy).
    fn device_counters(&self) -> Option<(u64, u64)> {
        None
    }
    /// The bytes of this backend's buffers, live and peak (see [`DeviceMemory`]): the training
    /// log's `perf/device_mib` and `perf/device_mib_peak`.
    fn device_memory(&self) -> DeviceMemory;
    /// Start the peak over from what is alive now (each training run reports its own).
    fn reset_device_peak(&self);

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
    /// ys[j] [R, O] = x [R, I] · W_jᵀ (written, no bias) for each W_j of `ws`: the projections
    /// of one input (q, k and v), each exactly [`Backend::linear_forward`]'s. This default runs
    /// them one by one (the GPU); the CPU backend in bf16 packs x's rows once for all of them
    /// (`cpu::linear::project_many`).
    fn linear_project_many(
        &self,
        x: &Self::Buf,
        ws: &[&Self::Buf],
        ys: &[&Self::Buf],
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        assert_eq!(
            ws.len(),
            ys.len(),
            "linear_project_many: one output per weight"
        );
        for (w, y) in ws.iter().zip(ys) {
            self.linear_forward(x, w, None, y, rows, din, dout);
        }
    }
    /// The backward of [`Backend::linear_project_many`]: dW_j += dy_jᵀ x for each weight
    /// (where `dws` is given, [`Backend::linear_weight_grads_many`]) and dx += Σ_j dy_j · W_j
    /// (accumulated, j ascending, [`Backend::linear_backward_input_add`]).
    #[allow(clippy::too_many_arguments)]
    fn linear_backward_many(
        &self,
        x: &Self::Buf,
        ws: &[&Self::Buf],
        dys: &[&Self::Buf],
        dx: &Self::Buf,
        dws: Option<&[&Self::Buf]>,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        assert_eq!(
            ws.len(),
            dys.len(),
            "linear_backward_many: one dy per weight"
        );
        if let Some(dws) = dws {
            self.linear_weight_grads_many(x, ws, dys, dws, rows, din, dout);
        }
        for (w, dy) in ws.iter().zip(dys) {
            self.linear_backward_input_add(w, dy, dx, rows, din, dout);
        }
    }
    /// dW_j += dy_jᵀ x for each dy_j of `dys` (the weight gradients of one input's projections
    /// W_j of `ws`), each exactly [`Backend::linear_backward`]'s. This default runs them one by
    /// one (the GPU); the CPU backend in bf16 packs x once for all of them
    /// (`cpu::linear::weight_grads_many`).
    #[allow(clippy::too_many_arguments)]
    fn linear_weight_grads_many(
        &self,
        x: &Self::Buf,
        ws: &[&Self::Buf],
        dys: &[&Self::Buf],
        dws: &[&Self::Buf],
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        assert_eq!(
            dys.len(),
            dws.len(),
            "linear_weight_grads_many: one dW per dy"
        );
        for ((w, dy), dw) in ws.iter().zip(dys).zip(dws) {
            self.linear_backward(x, w, dy, None, dw, None, rows, din, dout);
        }
    }
    /// ys[j] [B, O] = x [B, I] W_jᵀ for each W_j of `ws` on the rows where mask [B] ≠ 0, and 0
    /// on the others (written; no bias): layers whose masked-out rows nobody reads (AC2C's
    /// round-two q' and, through [`Backend::linear_forward_rows_tanh`], Wv2 of its sum, under
    /// the learned gate). Projections of one input under one mask share the row selection.
    /// Both backends multiply only the kept rows
    /// (`cpu::linear::forward_rows` gathers them once; `gpu::linear::forward_rows` lists them
    /// once on the device), so the cost follows the kept rows. This default projects every row
    /// ([`project_every_row`], `tmp` [B, O] scratch); the GPU falls back to it past one
    /// binding's size.
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_rows(
        &self,
        x: &Self::Buf,
        ws: &[&Self::Buf],
        mask: &Self::Buf,
        ys: &[&Self::Buf],
        tmp: &Self::Buf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        project_every_row(self, x, ws, mask, ys, tmp, rows, din, dout)
    }
    /// y [R, O] = tanh of [`Backend::linear_forward_rows`] for one weight: tanh(x[r] · Wᵀ) where
    /// mask[r] ≠ 0, 0 (= tanh 0) elsewhere. This default runs the two through `pre` [R, O] (`tmp`
    /// is the rows' scratch); the CPU applies the tanh to the kept rows as it scatters them and
    /// leaves `pre` alone, the same bits.
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_rows_tanh(
        &self,
        x: &Self::Buf,
        w: &Self::Buf,
        mask: &Self::Buf,
        pre: &Self::Buf,
        tmp: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        self.linear_forward_rows(x, &[w], mask, &[pre], tmp, rows, din, dout);
        self.act_forward(Act::Tanh, pre, y, rows * dout);
    }
    /// y [R, O] = [x_0 | x_1 | …] · Wᵀ (+ b): a linear layer over the column-wise concatenation
    /// of the blocks `xs` ((x_j [R, I_j], I_j)), W [O, ΣI_j]. This default writes the
    /// concatenation into `cat` [R, ΣI_j] ([`Backend::concat`]) and runs
    /// [`Backend::linear_forward`] on it (the GPU); the CPU backend multiplies each block by its
    /// columns of W in place (`cpu::linear::forward_cat`) and never touches `cat`, which
    /// [`Backend::cat_scratch`] allocates empty there. Its backward is
    /// [`Backend::linear_backward_cat`] over the same blocks and `cat`.
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_cat(
        &self,
        xs: &[(&Self::Buf, usize)],
        cat: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        y: &Self::Buf,
        rows: usize,
        dout: usize,
    ) {
        let din = xs.iter().map(|&(_, c)| c).sum();
        let mut off = 0;
        for &(x, c) in xs {
            self.concat(x, cat, rows, c, din, off);
            off += c;
        }
        self.linear_forward(cat, w, b, y, rows, din, dout);
    }
    /// y [R, O] = relu(x · Wᵀ (+ b)): [`Backend::linear_forward`] followed by
    /// [`Backend::act_forward`]'s relu, the same bits. This default runs the two through `pre`
    /// [R, O] (the GPU); the CPU backend applies the relu to the GEMM's output as it writes it
    /// (`cpu::linear::forward_relu`) and leaves `pre` alone. The backward reads y only (relu's
    /// gradient is [y > 0]).
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_relu(
        &self,
        x: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        pre: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        self.linear_forward(x, w, b, pre, rows, din, dout);
        self.act_forward(Act::Relu, pre, y, rows * dout);
    }
    /// y [R, O] = relu([x_0 | x_1 | …] · Wᵀ (+ b)): [`Backend::linear_forward_cat`] then relu,
    /// as [`Backend::linear_forward_relu`] (this default through `pre`; the CPU fused).
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_cat_relu(
        &self,
        xs: &[(&Self::Buf, usize)],
        cat: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        pre: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        dout: usize,
    ) {
        self.linear_forward_cat(xs, cat, w, b, pre, rows, dout);
        self.act_forward(Act::Relu, pre, y, rows * dout);
    }
    /// [`Backend::linear_forward_cat_relu`] for blocks whose last one is 0 on the rows where
    /// `mask` [R] is 0 (the caller's guarantee; AC2C's head, whose c2 is 0 where the gate stayed
    /// shut): a backend may skip those rows' products with it. This default does not (the GPU:
    /// the same result); the CPU forms the last block's product on the kept rows only
    /// (`cpu::linear::forward_cat_rows`; within rounding of the full product).
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_cat_relu_rows(
        &self,
        xs: &[(&Self::Buf, usize)],
        mask: &Self::Buf,
        cat: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        pre: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        dout: usize,
    ) {
        let _ = mask;
        self.linear_forward_cat_relu(xs, cat, w, b, pre, y, rows, dout)
    }
    /// [`Backend::linear_forward_cat_relu_rows`] (with `mask`; without it
    /// [`Backend::linear_forward_cat_relu`]) that leaves in `part` [R, O] what
    /// [`Backend::linear_forward_cat_relu_again`] starts from: a second pass over the same
    /// blocks but the last, with the same W and b (AC2C's head: the controller labels' pass
    /// differs from the forward in c2 alone). This default leaves `part` alone, and its
    /// `_again` forms the whole product (the GPU); the CPU keeps b + [x_0 | … | x_{n−2}] ·
    /// W[:, first]ᵀ there (`cpu::linear::forward_cat_keep`; within the products' rounding of
    /// the one product).
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_cat_relu_keep(
        &self,
        xs: &[(&Self::Buf, usize)],
        mask: Option<&Self::Buf>,
        cat: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        pre: &Self::Buf,
        part: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        dout: usize,
    ) {
        let _ = part;
        match mask {
            Some(m) => self.linear_forward_cat_relu_rows(xs, m, cat, w, b, pre, y, rows, dout),
            None => self.linear_forward_cat_relu(xs, cat, w, b, pre, y, rows, dout),
        }
    }
    /// y [R, O] = relu(b + [x_0 | … | x_{n−1}] · Wᵀ) after
    /// [`Backend::linear_forward_cat_relu_keep`] over the same blocks but the last (`part` as
    /// it left it, the same W and b), where the last block is 0 on the rows where `mask` is 0
    /// (the caller's guarantee). The CPU adds the last block's product on the other rows to
    /// `part` (`cpu::linear::forward_cat_again`); this default forms the whole product.
    #[allow(clippy::too_many_arguments)]
    fn linear_forward_cat_relu_again(
        &self,
        xs: &[(&Self::Buf, usize)],
        mask: Option<&Self::Buf>,
        part: &Self::Buf,
        cat: &Self::Buf,
        w: &Self::Buf,
        b: Option<&Self::Buf>,
        pre: &Self::Buf,
        y: &Self::Buf,
        rows: usize,
        dout: usize,
    ) {
        // The default's `_keep` keeps nothing: it is the whole layer too.
        self.linear_forward_cat_relu_keep(xs, mask, cat, w, b, pre, part, y, rows, dout)
    }
    /// The backward of [`Backend::linear_forward_cat`] over the same blocks `xs` and `cat`
    /// (neither changed since): dxs[j] [R, I_j] = dy · W[:, block j] (written, where given),
    /// dW += dyᵀ [x_0 | x_1 | …] and db += Σ_r dy (where given; db only with dW). This default
    /// reads the concatenation the forward left in `cat` and goes through `dcat` [R, ΣI_j]
    /// ([`Backend::linear_backward`], then [`Backend::split`]); the CPU backend multiplies the
    /// blocks in place and touches neither.
    #[allow(clippy::too_many_arguments)]
    fn linear_backward_cat(
        &self,
        xs: &[(&Self::Buf, usize)],
        cat: &Self::Buf,
        w: &Self::Buf,
        dy: &Self::Buf,
        dxs: &[Option<&Self::Buf>],
        dcat: &Self::Buf,
        dw: Option<&Self::Buf>,
        db: Option<&Self::Buf>,
        rows: usize,
        dout: usize,
    ) {
        assert_eq!(
            dxs.len(),
            xs.len(),
            "linear_backward_cat: one input gradient (or None) per block"
        );
        assert!(
            dw.is_some() || db.is_none(),
            "linear_backward_cat: db without dW"
        );
        let din = xs.iter().map(|&(_, c)| c).sum();
        let want_dx = dxs.iter().any(Option::is_some);
        match dw {
            Some(dw) => {
                self.linear_backward(cat, w, dy, want_dx.then_some(dcat), dw, db, rows, din, dout)
            }
            None if want_dx => self.linear_backward_input(w, dy, dcat, rows, din, dout),
            None => {}
        }
        let mut off = 0;
        for (&(_, c), dx) in xs.iter().zip(dxs) {
            if let Some(dx) = dx {
                self.split(dcat, dx, rows, din, off, c, false);
            }
            off += c;
        }
    }
    /// Rows per call that [`crate::model::actor::Actor::forward_inference`] splits a larger
    /// batch into (rounded down to whole envs), so that one layer's output is still in cache
    /// when the next reads it: no split (this default) where a device wants the largest
    /// dispatches.
    fn inference_rows(&self) -> usize {
        usize::MAX
    }
    /// The `cat` / `dcat` scratch of [`Backend::linear_forward_cat`] and
    /// [`Backend::linear_backward_cat`] for a concatenation of `len` values: `len` zeros where the
    /// backend writes it (this default), an empty buffer where it never does (the CPU).
    fn cat_scratch(&self, len: usize, label: &str) -> Self::Buf {
        self.zeros(len, label)
    }
    /// The `part` of [`Backend::linear_forward_cat_relu_keep`] and
    /// [`Backend::linear_forward_cat_relu_again`] for `len` values: `len` zeros where the backend
    /// keeps the share (the CPU), an empty buffer where it forms the whole layer each time and
    /// never touches `part` (this default).
    fn part_scratch(&self, len: usize, label: &str) -> Self::Buf {
        let _ = len;
        self.zeros(0, label)
    }
    /// dx [B, I] = dy [B, O] · W [O, I] (written) and nothing else: the input gradient of
    /// [`Backend::linear_forward`] where the parameter gradients are not wanted.
    fn linear_backward_input(
        &self,
        w: &Self::Buf,
        dy: &Self::Buf,
        dx: &Self::Buf,
        rows: usize,
        din: usize,
        dout: usize,
    );
    /// dx [B, I] += dy [B, O] · W [O, I]: [`Backend::linear_backward_input`] added to dx, for an
    /// input that feeds several layers (q, k and v of one attention round read the same x), in
    /// place of writing a scratch and adding it.
    fn linear_backward_input_add(
        &self,
        w: &Self::Buf,
        dy: &Self::Buf,
        dx: &Self::Buf,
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
    /// y [n] *= x elementwise (masks).
    fn mul(&self, x: &Self::Buf, y: &Self::Buf, n: usize);
    /// dst [M, C] row m = src row idx[m] (idx [M] u32; src [S, C] with S ≥ max idx + 1, which the
    /// CPU backend checks; the GPU leaves a row with an index ≥ S unwritten). 32-bit words, so
    /// u32 data gathers too (replay-buffer minibatches).
    fn gather_rows(
        &self,
        src: &Self::Buf,
        idx: &Self::Buf,
        dst: &Self::Buf,
        rows: usize,
        cols: usize,
    );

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
    /// The actor's encoder and GRU in one call: x [B, I] = relu(obs W_encᵀ + b_enc) (`enc` =
    /// [obs [B, O], W_enc [I, O], b_enc [I]]; [`Backend::linear_forward_relu`] through `pre`
    /// [B, I]), then [`Backend::gru_forward`] of x with `gru` = [W_ih, W_hh, b_ih, b_hh]. This
    /// default runs the two (the GPU); the CPU fuses them by blocks of rows, x multiplied into
    /// the gates while in cache (`cpu::gru::forward_encoded`; within the encoder product's
    /// rounding of the two, in bf16 their bits) and leaves `pre` alone.
    #[allow(clippy::too_many_arguments)]
    fn encoder_gru_forward(
        &self,
        [obs, w_enc, b_enc]: [&Self::Buf; 3],
        pre: &Self::Buf,
        x: &Self::Buf,
        h: &Self::Buf,
        [w_ih, w_hh, b_ih, b_hh]: [&Self::Buf; 4],
        h_out: &Self::Buf,
        saved: &Self::Buf,
        rows: usize,
        o: usize,
        din: usize,
        d: usize,
    ) {
        self.linear_forward_relu(obs, w_enc, Some(b_enc), pre, x, rows, o, din);
        self.gru_forward(x, h, w_ih, w_hh, b_ih, b_hh, h_out, saved, rows, din, d);
    }
    /// dx (written, if given), dh (written, if given: without it, as in DDPG where h is data,
    /// its [B, 3D] × [3D, D] product is not formed); dW_ih, dW_hh, db_ih, db_hh (accumulated).
    fn gru_backward(
        &self,
        x: &Self::Buf,
        h: &Self::Buf,
        w_ih: &Self::Buf,
        w_hh: &Self::Buf,
        saved: &Self::Buf,
        dh_out: &Self::Buf,
        dx: Option<&Self::Buf>,
        dh: Option<&Self::Buf>,
        grads: [&Self::Buf; 4],
        rows: usize,
        din: usize,
        d: usize,
    );

    // ------------------------------------------------------------------ gate
    /// z [n] = p > t ? 1 : 0.
    fn threshold(&self, p: &Self::Buf, z: &Self::Buf, n: usize, t: f32);
    /// y [n] f32 = x [n] u32 as f32 (e.g. the `active` flags as a loss mask).
    fn cast_u32_f32(&self, x: &Self::Buf, y: &Self::Buf, n: usize);
    /// a [B] u32 = argmax_j x [B, cols], ties to the lowest j (greedy discrete actions).
    fn argmax_rows(&self, x: &Self::Buf, a: &Self::Buf, rows: usize, cols: usize);
    /// label [B] = 1 if ‖a1_r − a2_r‖₂ > t else 0, a1, a2 [B, U] (the controller's
    /// self-supervised label, DESIGN §2); compared as Σ (a1 − a2)² > t² on both backends.
    fn controller_label(
        &self,
        a1: &Self::Buf,
        a2: &Self::Buf,
        label: &Self::Buf,
        rows: usize,
        u: usize,
        t: f32,
    );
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
    /// idx [B, K] u32, count [B] u32, gate [B] → out [B, D], scores, weights [B, K+1]; the score
    /// slope and the output tanh as `opts` says.
    fn attention_forward_with(
        &self,
        opts: AttnOpts,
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
    /// Backward of [`Backend::attention_forward_with`] (the same `opts`): dq, dk, dv [B, D],
    /// dscores [B, K+1] written.
    fn attention_backward_with(
        &self,
        opts: AttnOpts,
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
    /// [`Backend::attention_forward_with`] with AC2C's options ([`AttnOpts::AC2C`]).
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
    ) {
        self.attention_forward_with(
            AttnOpts::AC2C,
            q,
            k,
            v,
            idx,
            count,
            gate,
            out,
            scores,
            weights,
            n_agents,
            k_slots,
            d,
        )
    }
    /// [`Backend::attention_backward_with`] with AC2C's options ([`AttnOpts::AC2C`]).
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
    ) {
        self.attention_backward_with(
            AttnOpts::AC2C,
            q,
            k,
            v,
            idx,
            count,
            gate,
            out,
            scores,
            weights,
            dout,
            dq,
            dk,
            dv,
            dscores,
            n_agents,
            k_slots,
            d,
        )
    }

    /// One folded attention round with AC2C's options ([`AttnRound`]): [q', v] = x · [m; wv]ᵀ,
    /// then [`Backend::attention_forward`] over q', the keys x itself and v, ungated, into the
    /// round's `saved` [out, scores, weights] (q' and v written too: the backward reads them).
    /// This default composes the two calls (the GPU); the CPU backend runs it by blocks of envs,
    /// the same bits (`cpu::attention::round_forward`).
    fn attention_round_forward(&self, r: &AttnRound<'_, Self::Buf>) {
        compose_round(self, r)
    }

    /// The input half of [`Backend::attention_round_forward`]'s backward: the attention's
    /// backward from the round's buffers and `dout` into `grads` = [dq', dk, dv] and `dscores`
    /// (written), then dx += dq' · m, dx += dv · wv, dx += dk (accumulated into what dx holds).
    /// The weight gradients are the caller's. This default composes the calls (the GPU); the
    /// CPU backend runs it by blocks of envs, the same bits (`cpu::attention::round_backward`).
    fn attention_round_backward(
        &self,
        r: &AttnRound<'_, Self::Buf>,
        dout: &Self::Buf,
        grads: [&Self::Buf; 3],
        dscores: &Self::Buf,
        dx: &Self::Buf,
    ) {
        compose_round_backward(self, r, dout, grads, dscores, dx)
    }

    // ------------------------------------------------------------------ softmax, sampling, noise
    /// y [B, U] = softmax(x) per row.
    fn softmax_forward(&self, x: &Self::Buf, y: &Self::Buf, rows: usize, u: usize);
    /// y [B, U] = log_softmax(x) per row.
    fn log_softmax_forward(&self, x: &Self::Buf, y: &Self::Buf, rows: usize, u: usize);
    /// dx = y ⊙ (dy − Σ dy ⊙ y) (written).
    fn softmax_backward(
        &self,
        y: &Self::Buf,
        dy: &Self::Buf,
        dx: &Self::Buf,
        rows: usize,
        u: usize,
    );
    /// dx = dy − softmax · Σ dy (written), from the saved log-softmax y.
    fn log_softmax_backward(
        &self,
        y: &Self::Buf,
        dy: &Self::Buf,
        dx: &Self::Buf,
        rows: usize,
        u: usize,
    );
    /// H [B] = −Σ p log p of softmax(x).
    fn entropy_forward(&self, x: &Self::Buf, h: &Self::Buf, rows: usize, u: usize);
    /// dx [B, U] = dH · ∂H/∂x (written).
    fn entropy_backward(
        &self,
        x: &Self::Buf,
        dh: &Self::Buf,
        dx: &Self::Buf,
        rows: usize,
        u: usize,
    );
    /// actions [B] u32 ~ softmax(x) with the counter RNG (identical on both backends).
    fn categorical_sample(
        &self,
        x: &Self::Buf,
        actions: &Self::Buf,
        rows: usize,
        u: usize,
        key: [u32; 4],
        ctr: u32,
    );
    /// x [n] += sigma · N(0, 1) from the counter RNG.
    fn gaussian_noise(&self, x: &Self::Buf, n: usize, key: [u32; 4], sigma: f32, ctr0: u32);

    // ------------------------------------------------------------------ losses (per row)
    /// loss [B] = scale · mask · (pred − target)².
    fn mse_forward(
        &self,
        pred: &Self::Buf,
        target: &Self::Buf,
        mask: Option<&Self::Buf>,
        loss: &Self::Buf,
        rows: usize,
        scale: f32,
    );
    /// dpred [B] = 2 · scale · mask · (pred − target) (written).
    fn mse_backward(
        &self,
        pred: &Self::Buf,
        target: &Self::Buf,
        mask: Option<&Self::Buf>,
        dpred: &Self::Buf,
        rows: usize,
        scale: f32,
    );
    /// loss [B] = scale · mask · weight · BCE-with-logits(logit, label).
    fn bce_forward(
        &self,
        logit: &Self::Buf,
        label: &Self::Buf,
        weight: Option<&Self::Buf>,
        mask: Option<&Self::Buf>,
        loss: &Self::Buf,
        rows: usize,
        scale: f32,
    );
    /// dlogit [B] = scale · mask · weight · (σ(logit) − label) (written).
    fn bce_backward(
        &self,
        logit: &Self::Buf,
        label: &Self::Buf,
        weight: Option<&Self::Buf>,
        mask: Option<&Self::Buf>,
        dlogit: &Self::Buf,
        rows: usize,
        scale: f32,
    );
    /// loss [B] = scale · mask · (−(G − b) · logp[a] + c_v (G − b)²), advantage detached.
    fn pg_forward(
        &self,
        logp: &Self::Buf,
        action: &Self::Buf,
        ret: &Self::Buf,
        value: &Self::Buf,
        mask: Option<&Self::Buf>,
        loss: &Self::Buf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
    );
    /// dlogp [B, U], dvalue [B] of [`Backend::pg_forward`] (written).
    fn pg_backward(
        &self,
        action: &Self::Buf,
        ret: &Self::Buf,
        value: &Self::Buf,
        mask: Option<&Self::Buf>,
        dlogp: &Self::Buf,
        dvalue: &Self::Buf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
    );

    /// loss [B] = scale · mask · (−min(ρA, clamp(ρ, 1 − ε, 1 + ε)A) + c_v A²), A = G − b
    /// detached, ρ = exp(logp[a] − old[a]) (PPO's clipped surrogate); clipped [B] = 1 on a live
    /// row where the clip binds, else 0 (both written).
    fn pg_clip_forward(
        &self,
        logp: &Self::Buf,
        old: &Self::Buf,
        action: &Self::Buf,
        ret: &Self::Buf,
        value: &Self::Buf,
        mask: Option<&Self::Buf>,
        loss: &Self::Buf,
        clipped: &Self::Buf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
        clip: f32,
    );
    /// dlogp [B, U], dvalue [B] of [`Backend::pg_clip_forward`] (written).
    fn pg_clip_backward(
        &self,
        logp: &Self::Buf,
        old: &Self::Buf,
        action: &Self::Buf,
        ret: &Self::Buf,
        value: &Self::Buf,
        mask: Option<&Self::Buf>,
        dlogp: &Self::Buf,
        dvalue: &Self::Buf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
        clip: f32,
    );

    /// g [T, B] = discounted returns of r [T, B] (time-major): g[T−1] = r[T−1],
    /// g[t] = r[t] + γ·cont[t+1]·g[t+1] (cont [T, B]: 1 where the row's agent at t+1 continues
    /// the one at t).
    fn discounted_returns(
        &self,
        r: &Self::Buf,
        cont: &Self::Buf,
        g: &Self::Buf,
        steps: usize,
        rows: usize,
        gamma: f32,
    );

    // ------------------------------------------------------------------ reductions, optimizer
    /// out [C] = Σ_r x [R, C] (deterministic blocked order).
    fn sum_rows(&self, x: &Self::Buf, out: &Self::Buf, rows: usize, cols: usize);
    /// out [1] = √Σ x² (stays on the device).
    fn global_norm(&self, x: &Self::Buf, out: &Self::Buf, n: usize);
    /// out [1] u32 = number of NaN / Inf entries of x [n].
    fn count_nonfinite(&self, x: &Self::Buf, out: &Self::Buf, n: usize);
    /// One Adam step over flat buffers, gradients clipped by the norm in `norm` [1].
    fn adam_step(
        &self,
        param: &Self::Buf,
        grad: &Self::Buf,
        m: &Self::Buf,
        v: &Self::Buf,
        norm: &Self::Buf,
        t: u32,
        cfg: &AdamConfig,
    );
    /// target = (1 − τ) target + τ source.
    fn polyak_update(&self, target: &Self::Buf, source: &Self::Buf, tau: f64);
}

/// The native CPU backend.
#[derive(Default)]
pub struct CpuBackend {
    gru_scratch: RefCell<cpu::gru::Scratch>,
    rows_scratch: RefCell<cpu::linear::RowsScratch>,
    /// dW of one block in `linear_backward_cat`.
    cat_scratch: RefCell<Vec<f32>>,
    /// How its matrix products multiply (`--device cpu-bf16`: bf16 on AMX).
    precision: cpu::gemm::Precision,
    /// [`Backend::inference_rows`] (`None`: [`cpu::INFERENCE_ROWS`]).
    inference_rows: Option<usize>,
}

impl CpuBackend {
    /// The f32 backend (the default, and the reference the GPU is tested against).
    pub fn new() -> Self {
        Self::default()
    }

    /// This backend with acting forwards split into chunks of `rows` rows (whole envs; at least
    /// one env) instead of [`cpu::INFERENCE_ROWS`]; `usize::MAX` never splits. The tests compare
    /// the chunked forward with the whole one this way.
    pub fn with_inference_rows(mut self, rows: usize) -> Self {
        self.inference_rows = Some(rows);
        self
    }

    /// The label benches give it: "cpu", or "cpu-bf16" (the `--device` that makes it).
    pub fn label(&self) -> &'static str {
        match self.precision {
            cpu::gemm::Precision::F32 => "cpu",
            cpu::gemm::Precision::Bf16 => "cpu-bf16",
        }
    }

    /// Whether `cpu::attention` runs this round by blocks of envs at this backend's precision.
    fn round_fuses(&self, r: &AttnRound<'_, CpuBuf>) -> bool {
        cpu::gemm::with_precision(self.precision, || {
            cpu::attention::round_fuses(r.rows, r.n_agents, r.d)
        })
    }

    /// `cpu::linear::forward_cat` over the blocks' views (then relu where `relu`): the CPU's
    /// [`Backend::linear_forward_cat`] and [`Backend::linear_forward_cat_relu`]; with
    /// `last_rows`, `cpu::linear::forward_cat_rows` (the last block's product on the rows it
    /// keeps: [`Backend::linear_forward_cat_relu_rows`]); with `part`,
    /// `cpu::linear::forward_cat_keep` ([`Backend::linear_forward_cat_relu_keep`]).
    #[allow(clippy::too_many_arguments)]
    fn forward_cat(
        &self,
        xs: &[(&CpuBuf, usize)],
        last_rows: Option<&CpuBuf>,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        part: Option<&CpuBuf>,
        y: &CpuBuf,
        rows: usize,
        dout: usize,
        relu: bool,
    ) {
        let n = xs.len();
        let reads: Vec<&CpuBuf> = xs
            .iter()
            .map(|&(x, _)| x)
            .chain([w])
            .chain(b)
            .chain(last_rows)
            .collect();
        let writes: Vec<&CpuBuf> = part.into_iter().chain([y]).collect();
        let mut s = self.rows_scratch.borrow_mut();
        cpu::gemm::with_precision(self.precision, || {
            CpuBuf::borrow_set(&reads, &writes, |r, o| {
                let blocks = cat_blocks(&r[..n], xs);
                let b = b.map(|_| r[n + 1]);
                let mask = last_rows.map(|_| r[r.len() - 1]);
                match o {
                    [part, y] => cpu::linear::forward_cat_keep(
                        &blocks, mask, r[n], b, part, y, &mut s, rows, dout, relu,
                    ),
                    [y] => match mask {
                        Some(mask) => cpu::linear::forward_cat_rows(
                            &blocks, mask, r[n], b, y, &mut s, rows, dout, relu,
                        ),
                        None => cpu::linear::forward_cat(&blocks, r[n], b, y, rows, dout, relu),
                    },
                    _ => unreachable!("forward_cat: y, or part and y"),
                }
            })
        })
    }

    /// The CPU's [`Backend::linear_forward_rows`] (and, with `tanh`, `_rows_tanh`).
    #[allow(clippy::too_many_arguments)]
    fn forward_rows(
        &self,
        x: &CpuBuf,
        ws: &[&CpuBuf],
        mask: &CpuBuf,
        ys: &[&CpuBuf],
        rows: usize,
        din: usize,
        dout: usize,
        tanh: bool,
    ) {
        let mut s = self.rows_scratch.borrow_mut();
        let reads: Vec<&CpuBuf> = [x, mask].into_iter().chain(ws.iter().copied()).collect();
        cpu::gemm::with_precision(self.precision, || {
            CpuBuf::borrow_set(&reads, ys, |r, o| {
                cpu::linear::forward_rows(r[0], &r[2..], r[1], o, &mut s, rows, din, dout, tanh)
            })
        })
    }

    /// `f(x, ins, outs)` over the views of one input, a list of inputs and a list of outputs, at
    /// the backend's GEMM precision: the CPU's [`Backend::linear_project_many`] (ins = the
    /// weights) and [`Backend::linear_weight_grads_many`] (ins = the dy's).
    fn one_input_many(
        &self,
        x: &CpuBuf,
        ins: &[&CpuBuf],
        outs: &[&CpuBuf],
        f: impl FnOnce(&[f32], &[&[f32]], &mut [&mut [f32]]),
    ) {
        let reads: Vec<&CpuBuf> = [x].into_iter().chain(ins.iter().copied()).collect();
        cpu::gemm::with_precision(self.precision, || {
            CpuBuf::borrow_set(&reads, outs, |r, o| f(r[0], &r[1..], o))
        })
    }

    /// Every matrix product with bf16 inputs and f32 sums on Intel AMX (`cpu::amx`); the other
    /// kernels stay f32. An error on a machine without AMX.
    pub fn bf16() -> anyhow::Result<Self> {
        anyhow::ensure!(
            cpu::amx::available(),
            "--device cpu-bf16 needs Intel AMX (a CPU with amx-tile and amx-bf16, e.g. Xeon \
             Sapphire Rapids, and Linux ≥ 5.16); this machine has none: use --device cpu"
        );
        Ok(CpuBackend {
            precision: cpu::gemm::Precision::Bf16,
            ..Self::default()
        })
    }
}

/// Borrow a set of CPU views (inputs, outputs) for one kernel call.
/// [`Backend::linear_forward_rows`] by projecting every row into `tmp` and zeroing the masked
/// ones (linear + scale-rows, per weight): the trait's default and the GPU's fallback.
#[allow(clippy::too_many_arguments)]
fn project_every_row<B: Backend + ?Sized>(
    be: &B,
    x: &B::Buf,
    ws: &[&B::Buf],
    mask: &B::Buf,
    ys: &[&B::Buf],
    tmp: &B::Buf,
    rows: usize,
    din: usize,
    dout: usize,
) {
    assert_eq!(
        ws.len(),
        ys.len(),
        "linear_forward_rows: one output per weight"
    );
    for (w, y) in ws.iter().zip(ys) {
        be.linear_forward(x, w, None, tmp, rows, din, dout);
        be.scale_rows(tmp, mask, y, rows, dout, false);
    }
}

/// The buffers of one ungated folded attention round with projected values (the critic's
/// rounds, the actor's round one): its input x [B, D], fold m = Wkᵀ Wq and value weight wv
/// ([D, D] each), its lists (idx [B, K], count [B]), the forward's outputs q', v [B, D] and
/// saved [out, scores, weights], and its sizes (B rows of N agents, K slots, width D).
pub struct AttnRound<'a, T> {
    pub x: &'a T,
    pub m: &'a T,
    pub wv: &'a T,
    pub idx: &'a T,
    pub count: &'a T,
    pub qv: [&'a T; 2],
    pub saved: [&'a T; 3],
    pub rows: usize,
    pub n_agents: usize,
    pub k_slots: usize,
    pub d: usize,
}

/// [`Backend::attention_round_forward`] as its two calls: the trait's default, and the CPU's
/// where `cpu::attention::round_fuses` does not take the round.
fn compose_round<B: Backend + ?Sized>(be: &B, r: &AttnRound<'_, B::Buf>) {
    let ([q, v], [out, scores, weights]) = (r.qv, r.saved);
    be.linear_project_many(r.x, &[r.m, r.wv], &[q, v], r.rows, r.d, r.d);
    be.attention_forward(
        q, r.x, v, r.idx, r.count, None, out, scores, weights, r.n_agents, r.k_slots, r.d,
    );
}

/// [`Backend::attention_round_backward`] as its calls: the trait's default, and the CPU's where
/// `cpu::attention::round_fuses` does not take the round.
fn compose_round_backward<B: Backend + ?Sized>(
    be: &B,
    r: &AttnRound<'_, B::Buf>,
    dout: &B::Buf,
    [dq, dk, dv]: [&B::Buf; 3],
    dscores: &B::Buf,
    dx: &B::Buf,
) {
    let ([q, v], [out, scores, weights]) = (r.qv, r.saved);
    let (rows, d) = (r.rows, r.d);
    be.attention_backward(
        q, r.x, v, r.idx, r.count, None, out, scores, weights, dout, dq, dk, dv, dscores,
        r.n_agents, r.k_slots, d,
    );
    be.linear_backward_input_add(r.m, dq, dx, rows, d, d);
    be.linear_backward_input_add(r.wv, dv, dx, rows, d, d);
    be.add(dk, dx, rows * d, 1.0);
}

/// The CPU backend's name: its threads and, for bf16, its matmul.
pub fn describe_cpu(p: cpu::gemm::Precision) -> String {
    let t = rayon::current_num_threads();
    match p {
        cpu::gemm::Precision::F32 => format!("cpu ({t} threads)"),
        cpu::gemm::Precision::Bf16 => format!("cpu ({t} threads, bf16 AMX matmul)"),
    }
}

macro_rules! cpu_call {
    ([$($r:expr),*], [$($w:expr),*], |$rs:ident, $ws:ident| $body:expr) => {
        CpuBuf::borrow_set(&[$($r),*], &[$($w),*], |$rs, $ws| $body)
    };
}

/// [`cpu_call!`] for the kernels that multiply matrices, at the backend's GEMM precision.
macro_rules! cpu_gemm {
    ($be:expr, [$($r:expr),*], [$($w:expr),*], |$rs:ident, $ws:ident| $body:expr) => {
        cpu::gemm::with_precision($be.precision, || cpu_call!([$($r),*], [$($w),*], |$rs, $ws| $body))
    };
}

/// The borrowed slices of the blocks `xs` (in the order `CpuBuf::borrow_set` lent them) with
/// their widths: the A of `cpu::linear::forward_cat` / `backward_cat`.
fn cat_blocks<'a>(views: &[&'a [f32]], xs: &[(&CpuBuf, usize)]) -> Vec<(&'a [f32], usize)> {
    views.iter().zip(xs).map(|(&x, &(_, c))| (x, c)).collect()
}

impl Backend for CpuBackend {
    type Buf = CpuBuf;

    fn describe(&self) -> String {
        describe_cpu(self.precision)
    }
    fn device_memory(&self) -> DeviceMemory {
        super::cpu_buf::device_memory()
    }
    fn reset_device_peak(&self) {
        super::cpu_buf::reset_device_peak()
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
        cpu_call!([], [b], |_r, w| cpu::activation::fill(w[0], 0.0))
    }
    fn copy(&self, src: &CpuBuf, dst: &CpuBuf) {
        cpu_call!([src], [dst], |r, w| cpu::activation::copy(r[0], w[0]))
    }
    fn submit(&self) {}
    fn sync(&self) {}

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
            Some(b) => cpu_gemm!(self, [x, w, b], [y], |r, o| cpu::linear::forward(
                r[0], r[1], r[2], o[0], rows, din, dout
            )),
            None => cpu_gemm!(self, [x, w], [y], |r, o| cpu::linear::project(
                r[0], r[1], o[0], rows, din, dout
            )),
        }
    }

    fn linear_project_many(
        &self,
        x: &CpuBuf,
        ws: &[&CpuBuf],
        ys: &[&CpuBuf],
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        assert_eq!(
            ws.len(),
            ys.len(),
            "linear_project_many: one output per weight"
        );
        self.one_input_many(x, ws, ys, |x, ws, ys| {
            cpu::linear::project_many(x, ws, ys, rows, din, dout)
        })
    }

    fn linear_weight_grads_many(
        &self,
        x: &CpuBuf,
        _ws: &[&CpuBuf],
        dys: &[&CpuBuf],
        dws: &[&CpuBuf],
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        assert_eq!(
            dys.len(),
            dws.len(),
            "linear_weight_grads_many: one dW per dy"
        );
        self.one_input_many(x, dys, dws, |x, dys, dws| {
            cpu::linear::weight_grads_many(x, dys, dws, rows, din, dout)
        })
    }

    fn linear_forward_rows(
        &self,
        x: &CpuBuf,
        ws: &[&CpuBuf],
        mask: &CpuBuf,
        ys: &[&CpuBuf],
        _tmp: &CpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        self.forward_rows(x, ws, mask, ys, rows, din, dout, false)
    }

    fn linear_forward_rows_tanh(
        &self,
        x: &CpuBuf,
        w: &CpuBuf,
        mask: &CpuBuf,
        _pre: &CpuBuf,
        _tmp: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        self.forward_rows(x, &[w], mask, &[y], rows, din, dout, true)
    }

    fn linear_forward_cat(
        &self,
        xs: &[(&CpuBuf, usize)],
        _cat: &CpuBuf,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        y: &CpuBuf,
        rows: usize,
        dout: usize,
    ) {
        self.forward_cat(xs, None, w, b, None, y, rows, dout, false)
    }

    fn linear_forward_relu(
        &self,
        x: &CpuBuf,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        _pre: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        match b {
            Some(b) => cpu_gemm!(self, [x, w, b], [y], |r, o| cpu::linear::forward_relu(
                r[0],
                r[1],
                Some(r[2]),
                o[0],
                rows,
                din,
                dout
            )),
            None => cpu_gemm!(self, [x, w], [y], |r, o| cpu::linear::forward_relu(
                r[0], r[1], None, o[0], rows, din, dout
            )),
        }
    }

    fn linear_forward_cat_relu(
        &self,
        xs: &[(&CpuBuf, usize)],
        _cat: &CpuBuf,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        _pre: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        dout: usize,
    ) {
        self.forward_cat(xs, None, w, b, None, y, rows, dout, true)
    }

    fn linear_forward_cat_relu_rows(
        &self,
        xs: &[(&CpuBuf, usize)],
        mask: &CpuBuf,
        _cat: &CpuBuf,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        _pre: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        dout: usize,
    ) {
        self.forward_cat(xs, Some(mask), w, b, None, y, rows, dout, true)
    }

    fn linear_forward_cat_relu_keep(
        &self,
        xs: &[(&CpuBuf, usize)],
        mask: Option<&CpuBuf>,
        _cat: &CpuBuf,
        w: &CpuBuf,
        b: Option<&CpuBuf>,
        _pre: &CpuBuf,
        part: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        dout: usize,
    ) {
        self.forward_cat(xs, mask, w, b, Some(part), y, rows, dout, true)
    }

    fn linear_forward_cat_relu_again(
        &self,
        xs: &[(&CpuBuf, usize)],
        mask: Option<&CpuBuf>,
        part: &CpuBuf,
        _cat: &CpuBuf,
        w: &CpuBuf,
        _b: Option<&CpuBuf>,
        _pre: &CpuBuf,
        y: &CpuBuf,
        rows: usize,
        dout: usize,
    ) {
        let &(last, kl) = xs.last().expect("linear_forward_cat_relu_again: no blocks");
        let din = xs.iter().map(|&(_, c)| c).sum();
        let reads: Vec<&CpuBuf> = [last, w, part].into_iter().chain(mask).collect();
        let mut s = self.rows_scratch.borrow_mut();
        cpu::gemm::with_precision(self.precision, || {
            CpuBuf::borrow_set(&reads, &[y], |r, o| {
                let mask = mask.map(|_| r[3]);
                cpu::linear::forward_cat_again(
                    (r[0], kl),
                    mask,
                    r[1],
                    din,
                    r[2],
                    o[0],
                    &mut s,
                    rows,
                    dout,
                    true,
                )
            })
        })
    }

    fn linear_backward_cat(
        &self,
        xs: &[(&CpuBuf, usize)],
        _cat: &CpuBuf,
        w: &CpuBuf,
        dy: &CpuBuf,
        dxs: &[Option<&CpuBuf>],
        _dcat: &CpuBuf,
        dw: Option<&CpuBuf>,
        db: Option<&CpuBuf>,
        rows: usize,
        dout: usize,
    ) {
        assert!(
            dw.is_some() || db.is_none(),
            "linear_backward_cat: db without dW"
        );
        let n = xs.len();
        let reads: Vec<&CpuBuf> = xs.iter().map(|&(x, _)| x).chain([w, dy]).collect();
        let writes: Vec<&CpuBuf> = dw
            .into_iter()
            .chain(db)
            .chain(dxs.iter().flatten().copied())
            .collect();
        let mut tmp = self.cat_scratch.borrow_mut();
        cpu::gemm::with_precision(self.precision, || {
            CpuBuf::borrow_set(&reads, &writes, |r, o| {
                let blocks = cat_blocks(&r[..n], xs);
                // The views in the order of `writes`: dW, db, then the given dxs.
                let mut views = o.iter_mut();
                let mut next = || &mut **views.next().expect("one view per written buffer");
                let dw = dw.map(|_| next());
                let db = db.map(|_| next());
                let mut dx: Vec<Option<&mut [f32]>> =
                    dxs.iter().map(|d| d.map(|_| next())).collect();
                cpu::linear::backward_cat(
                    &blocks,
                    r[n],
                    r[n + 1],
                    &mut dx,
                    dw,
                    db,
                    &mut tmp,
                    rows,
                    dout,
                )
            })
        })
    }

    fn cat_scratch(&self, _len: usize, label: &str) -> CpuBuf {
        self.zeros(0, label)
    }

    fn part_scratch(&self, len: usize, label: &str) -> CpuBuf {
        self.zeros(len, label)
    }

    fn inference_rows(&self) -> usize {
        self.inference_rows.unwrap_or(cpu::INFERENCE_ROWS)
    }

    fn linear_backward_input(
        &self,
        w: &CpuBuf,
        dy: &CpuBuf,
        dx: &CpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        cpu_gemm!(self, [w, dy], [dx], |r, o| cpu::linear::backward_input(
            r[0], r[1], o[0], rows, din, dout, false
        ))
    }

    fn linear_backward_input_add(
        &self,
        w: &CpuBuf,
        dy: &CpuBuf,
        dx: &CpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        cpu_gemm!(self, [w, dy], [dx], |r, o| cpu::linear::backward_input(
            r[0], r[1], o[0], rows, din, dout, true
        ))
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
        if let Some(dx) = dx {
            self.linear_backward_input(w, dy, dx, rows, din, dout);
        }
        cpu_gemm!(self, [x, dy], [dw], |r, o| cpu::linear::weight_grad(
            r[0], r[1], o[0], rows, din, dout
        ));
        if let Some(db) = db {
            cpu_call!([dy], [db], |r, o| cpu::linear::bias_backward(
                r[0], o[0], rows, dout
            ));
        }
    }

    fn act_forward(&self, act: Act, x: &CpuBuf, y: &CpuBuf, n: usize) {
        cpu_call!([x], [y], |r, o| cpu::activation::forward_f32(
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

    fn mul(&self, x: &CpuBuf, y: &CpuBuf, n: usize) {
        cpu_call!([x], [y], |r, o| cpu::activation::mul(
            &r[0][..n],
            &mut o[0][..n]
        ))
    }
    fn gather_rows(&self, src: &CpuBuf, idx: &CpuBuf, dst: &CpuBuf, rows: usize, cols: usize) {
        cpu_call!([src, idx], [dst], |r, o| {
            let dst: &mut [u32] = bytemuck::cast_slice_mut(o[0]);
            cpu::rl::gather_rows::<u32>(
                bytemuck::cast_slice(r[0]),
                bytemuck::cast_slice(r[1]),
                dst,
                rows,
                cols,
            )
        })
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
        cpu_gemm!(
            self,
            [x, h, w_ih, w_hh, b_ih, b_hh],
            [h_out, saved],
            |r, o| {
                let (ho, rest) = o.split_at_mut(1);
                cpu::gru::forward(
                    r[0], r[1], r[2], r[3], r[4], r[5], ho[0], rest[0], rows, din, d,
                )
            }
        )
    }

    fn encoder_gru_forward(
        &self,
        [obs, w_enc, b_enc]: [&CpuBuf; 3],
        _pre: &CpuBuf,
        x: &CpuBuf,
        h: &CpuBuf,
        [w_ih, w_hh, b_ih, b_hh]: [&CpuBuf; 4],
        h_out: &CpuBuf,
        saved: &CpuBuf,
        rows: usize,
        o: usize,
        din: usize,
        d: usize,
    ) {
        cpu_gemm!(
            self,
            [obs, w_enc, b_enc, h, w_ih, w_hh, b_ih, b_hh],
            [x, h_out, saved],
            |r, w| {
                let [x, ho, sv] = w else { unreachable!() };
                let enc = cpu::gru::Encoder {
                    obs: r[0],
                    w: r[1],
                    b: r[2],
                    o,
                };
                cpu::gru::forward_encoded(
                    enc, x, r[3], r[4], r[5], r[6], r[7], ho, sv, rows, din, d,
                )
            }
        )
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
        dh: Option<&CpuBuf>,
        grads: [&CpuBuf; 4],
        rows: usize,
        din: usize,
        d: usize,
    ) {
        let mut s = self.gru_scratch.borrow_mut();
        // The written views: dx and dh where given, then the four gradients.
        let mut writes: Vec<&CpuBuf> = dx.into_iter().chain(dh).collect();
        writes.extend(grads);
        let (has_dx, has_dh) = (dx.is_some(), dh.is_some());
        cpu::gemm::with_precision(self.precision, || {
            CpuBuf::borrow_set(&[x, h, w_ih, w_hh, saved, dh_out], &writes, |r, o| {
                let (opt, grads) = o.split_at_mut(o.len() - 4);
                let mut opt = opt.iter_mut();
                let dx = if has_dx { opt.next() } else { None };
                let dh = if has_dh { opt.next() } else { None };
                let [a, b, c, e] = grads else { unreachable!() };
                cpu::gru::backward(
                    r[0],
                    r[1],
                    r[2],
                    r[3],
                    r[4],
                    r[5],
                    dx.map(|v| &mut **v),
                    dh.map(|v| &mut **v),
                    a,
                    b,
                    c,
                    e,
                    &mut s,
                    rows,
                    din,
                    d,
                )
            })
        })
    }

    fn cast_u32_f32(&self, x: &CpuBuf, y: &CpuBuf, n: usize) {
        cpu_call!([x], [y], |r, o| cpu::activation::cast_u32_f32(
            &bytemuck::cast_slice::<f32, u32>(r[0])[..n],
            &mut o[0][..n]
        ))
    }
    fn argmax_rows(&self, x: &CpuBuf, a: &CpuBuf, rows: usize, cols: usize) {
        cpu_call!([x], [a], |r, o| cpu::activation::argmax_rows(
            &r[0][..rows * cols],
            bytemuck::cast_slice_mut::<f32, u32>(&mut o[0][..rows]),
            cols
        ))
    }
    fn threshold(&self, p: &CpuBuf, z: &CpuBuf, n: usize, t: f32) {
        cpu_call!([p], [z], |r, o| cpu::activation::threshold(
            &r[0][..n],
            &mut o[0][..n],
            t
        ))
    }
    fn controller_label(
        &self,
        a1: &CpuBuf,
        a2: &CpuBuf,
        label: &CpuBuf,
        rows: usize,
        u: usize,
        t: f32,
    ) {
        cpu_call!([a1, a2], [label], |r, o| cpu::rl::controller_label(
            r[0], r[1], o[0], rows, u, t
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

    fn attention_forward_with(
        &self,
        opts: AttnOpts,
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
                    opts,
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

    fn attention_round_forward(&self, r: &AttnRound<'_, CpuBuf>) {
        if !self.round_fuses(r) {
            return compose_round(self, r);
        }
        let ([q, v], [out, scores, weights]) = (r.qv, r.saved);
        cpu_call!(
            [r.x, r.m, r.wv, r.idx, r.count],
            [q, v, out, scores, weights],
            |i, o| {
                let [q, v, out, scores, weights] = o else {
                    unreachable!()
                };
                cpu::attention::round_forward(
                    AttnOpts::AC2C,
                    i[0],
                    [i[1], i[2]],
                    bytemuck::cast_slice(i[3]),
                    bytemuck::cast_slice(i[4]),
                    [q, v],
                    out,
                    scores,
                    weights,
                    r.n_agents,
                    r.k_slots,
                    r.d,
                )
            }
        )
    }

    fn attention_round_backward(
        &self,
        r: &AttnRound<'_, CpuBuf>,
        dout: &CpuBuf,
        grads: [&CpuBuf; 3],
        dscores: &CpuBuf,
        dx: &CpuBuf,
    ) {
        if !self.round_fuses(r) {
            return compose_round_backward(self, r, dout, grads, dscores, dx);
        }
        let ([q, v], [out, scores, weights]) = (r.qv, r.saved);
        cpu_call!(
            [r.x, r.m, r.wv, q, v, r.idx, r.count, out, scores, weights, dout],
            [grads[0], grads[1], grads[2], dscores, dx],
            |i, o| {
                let [dq, dk, dv, ds, dx] = o else {
                    unreachable!()
                };
                cpu::attention::round_backward(
                    AttnOpts::AC2C,
                    i[0],
                    [i[1], i[2]],
                    [i[3], i[4]],
                    bytemuck::cast_slice(i[5]),
                    bytemuck::cast_slice(i[6]),
                    i[7],
                    i[8],
                    i[9],
                    i[10],
                    [dq, dk, dv],
                    ds,
                    dx,
                    r.n_agents,
                    r.k_slots,
                    r.d,
                )
            }
        )
    }

    fn attention_backward_with(
        &self,
        opts: AttnOpts,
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
                    opts,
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

    fn softmax_forward(&self, x: &CpuBuf, y: &CpuBuf, rows: usize, u: usize) {
        cpu_call!([x], [y], |r, o| cpu::softmax::softmax_forward(
            r[0], o[0], rows, u
        ))
    }
    fn log_softmax_forward(&self, x: &CpuBuf, y: &CpuBuf, rows: usize, u: usize) {
        cpu_call!([x], [y], |r, o| cpu::softmax::log_softmax_forward(
            r[0], o[0], rows, u
        ))
    }
    fn softmax_backward(&self, y: &CpuBuf, dy: &CpuBuf, dx: &CpuBuf, rows: usize, u: usize) {
        cpu_call!([y, dy], [dx], |r, o| cpu::softmax::softmax_backward(
            r[0], r[1], o[0], rows, u
        ))
    }
    fn log_softmax_backward(&self, y: &CpuBuf, dy: &CpuBuf, dx: &CpuBuf, rows: usize, u: usize) {
        cpu_call!([y, dy], [dx], |r, o| cpu::softmax::log_softmax_backward(
            r[0], r[1], o[0], rows, u
        ))
    }
    fn entropy_forward(&self, x: &CpuBuf, h: &CpuBuf, rows: usize, u: usize) {
        cpu_call!([x], [h], |r, o| cpu::softmax::entropy_forward(
            r[0], o[0], rows, u
        ))
    }
    fn entropy_backward(&self, x: &CpuBuf, dh: &CpuBuf, dx: &CpuBuf, rows: usize, u: usize) {
        cpu_call!([x, dh], [dx], |r, o| cpu::softmax::entropy_backward(
            r[0], r[1], o[0], rows, u
        ))
    }
    fn categorical_sample(
        &self,
        x: &CpuBuf,
        actions: &CpuBuf,
        rows: usize,
        u: usize,
        key: [u32; 4],
        ctr: u32,
    ) {
        cpu_call!([x], [actions], |r, o| {
            cpu::softmax::categorical_sample(
                r[0],
                bytemuck::cast_slice_mut(o[0]),
                rows,
                u,
                key,
                ctr,
            )
        })
    }
    fn gaussian_noise(&self, x: &CpuBuf, n: usize, key: [u32; 4], sigma: f32, ctr0: u32) {
        cpu_call!([], [x], |_r, o| cpu::rng::gaussian_noise(
            &mut o[0][..n],
            key,
            sigma,
            ctr0
        ))
    }

    fn mse_forward(
        &self,
        pred: &CpuBuf,
        target: &CpuBuf,
        mask: Option<&CpuBuf>,
        loss: &CpuBuf,
        rows: usize,
        scale: f32,
    ) {
        let m = opt(mask);
        cpu_call!([pred, target, &m], [loss], |r, o| {
            cpu::loss::mse_forward(r[0], r[1], mask.map(|_| r[2]), o[0], rows, scale)
        })
    }
    fn mse_backward(
        &self,
        pred: &CpuBuf,
        target: &CpuBuf,
        mask: Option<&CpuBuf>,
        dpred: &CpuBuf,
        rows: usize,
        scale: f32,
    ) {
        let m = opt(mask);
        cpu_call!([pred, target, &m], [dpred], |r, o| {
            cpu::loss::mse_backward(r[0], r[1], mask.map(|_| r[2]), o[0], rows, scale)
        })
    }
    fn bce_forward(
        &self,
        logit: &CpuBuf,
        label: &CpuBuf,
        weight: Option<&CpuBuf>,
        mask: Option<&CpuBuf>,
        loss: &CpuBuf,
        rows: usize,
        scale: f32,
    ) {
        let (w, m) = (opt(weight), opt(mask));
        cpu_call!([logit, label, &w, &m], [loss], |r, o| {
            cpu::loss::bce_forward(
                r[0],
                r[1],
                weight.map(|_| r[2]),
                mask.map(|_| r[3]),
                o[0],
                rows,
                scale,
            )
        })
    }
    fn bce_backward(
        &self,
        logit: &CpuBuf,
        label: &CpuBuf,
        weight: Option<&CpuBuf>,
        mask: Option<&CpuBuf>,
        dlogit: &CpuBuf,
        rows: usize,
        scale: f32,
    ) {
        let (w, m) = (opt(weight), opt(mask));
        cpu_call!([logit, label, &w, &m], [dlogit], |r, o| {
            cpu::loss::bce_backward(
                r[0],
                r[1],
                weight.map(|_| r[2]),
                mask.map(|_| r[3]),
                o[0],
                rows,
                scale,
            )
        })
    }
    fn pg_forward(
        &self,
        logp: &CpuBuf,
        action: &CpuBuf,
        ret: &CpuBuf,
        value: &CpuBuf,
        mask: Option<&CpuBuf>,
        loss: &CpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
    ) {
        let m = opt(mask);
        cpu_call!([logp, action, ret, value, &m], [loss], |r, o| {
            let a = bytemuck::cast_slice(r[1]);
            cpu::loss::pg_forward(
                r[0],
                a,
                r[2],
                r[3],
                mask.map(|_| r[4]),
                o[0],
                rows,
                cols,
                scale,
                c_v,
            )
        })
    }
    fn pg_backward(
        &self,
        action: &CpuBuf,
        ret: &CpuBuf,
        value: &CpuBuf,
        mask: Option<&CpuBuf>,
        dlogp: &CpuBuf,
        dvalue: &CpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
    ) {
        let m = opt(mask);
        cpu_call!([action, ret, value, &m], [dlogp, dvalue], |r, o| {
            let [dl, dv] = o else { unreachable!() };
            let a = bytemuck::cast_slice(r[0]);
            cpu::loss::pg_backward(
                a,
                r[1],
                r[2],
                mask.map(|_| r[3]),
                dl,
                dv,
                rows,
                cols,
                scale,
                c_v,
            )
        })
    }
    fn pg_clip_forward(
        &self,
        logp: &CpuBuf,
        old: &CpuBuf,
        action: &CpuBuf,
        ret: &CpuBuf,
        value: &CpuBuf,
        mask: Option<&CpuBuf>,
        loss: &CpuBuf,
        clipped: &CpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
        clip: f32,
    ) {
        let m = opt(mask);
        cpu_call!(
            [logp, old, action, ret, value, &m],
            [loss, clipped],
            |r, o| {
                let [l, c] = o else { unreachable!() };
                let a = bytemuck::cast_slice(r[2]);
                cpu::loss::pg_clip_forward(
                    r[0],
                    r[1],
                    a,
                    r[3],
                    r[4],
                    mask.map(|_| r[5]),
                    l,
                    c,
                    rows,
                    cols,
                    scale,
                    c_v,
                    clip,
                )
            }
        )
    }
    fn pg_clip_backward(
        &self,
        logp: &CpuBuf,
        old: &CpuBuf,
        action: &CpuBuf,
        ret: &CpuBuf,
        value: &CpuBuf,
        mask: Option<&CpuBuf>,
        dlogp: &CpuBuf,
        dvalue: &CpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
        clip: f32,
    ) {
        let m = opt(mask);
        cpu_call!(
            [logp, old, action, ret, value, &m],
            [dlogp, dvalue],
            |r, o| {
                let [dl, dv] = o else { unreachable!() };
                let a = bytemuck::cast_slice(r[2]);
                cpu::loss::pg_clip_backward(
                    r[0],
                    r[1],
                    a,
                    r[3],
                    r[4],
                    mask.map(|_| r[5]),
                    dl,
                    dv,
                    rows,
                    cols,
                    scale,
                    c_v,
                    clip,
                )
            }
        )
    }

    fn discounted_returns(
        &self,
        r: &CpuBuf,
        cont: &CpuBuf,
        g: &CpuBuf,
        steps: usize,
        rows: usize,
        gamma: f32,
    ) {
        cpu_call!([r, cont], [g], |i, o| cpu::rl::discounted_returns(
            i[0], i[1], o[0], steps, rows, gamma
        ))
    }

    fn sum_rows(&self, x: &CpuBuf, out: &CpuBuf, rows: usize, cols: usize) {
        cpu_call!([x], [out], |r, o| cpu::reduce::sum_rows(
            r[0], o[0], rows, cols
        ))
    }
    fn global_norm(&self, x: &CpuBuf, out: &CpuBuf, n: usize) {
        cpu_call!([x], [out], |r, o| o[0][0] =
            cpu::reduce::global_norm(r[0], n))
    }
    fn count_nonfinite(&self, x: &CpuBuf, out: &CpuBuf, n: usize) {
        cpu_call!([x], [out], |r, o| o[0][0] =
            f32::from_bits(cpu::reduce::count_nonfinite(r[0], n)))
    }
    fn adam_step(
        &self,
        param: &CpuBuf,
        grad: &CpuBuf,
        m: &CpuBuf,
        v: &CpuBuf,
        norm: &CpuBuf,
        t: u32,
        cfg: &AdamConfig,
    ) {
        cpu_call!([grad, norm], [param, m, v], |r, o| {
            let [p, m, v] = o else { unreachable!() };
            cpu::optim::adam_step(p, r[0], m, v, r[1][0], t, cfg)
        })
    }
    fn polyak_update(&self, target: &CpuBuf, source: &CpuBuf, tau: f64) {
        cpu_call!([source], [target], |r, o| cpu::optim::polyak_update(
            o[0], r[0], tau
        ))
    }
}

/// An optional input as a view (an empty one when absent), so `cpu_call!` can borrow it.
fn opt(b: Option<&CpuBuf>) -> CpuBuf {
    b.cloned().unwrap_or_else(|| CpuBuf::zeros(0))
}

/// The GPU backend: every method records dispatches into the context's encoder.
pub struct GpuBackend {
    pub gpu: Gpu,
    gru_scratch: RefCell<Option<(usize, gpu::gru::Scratch)>>,
    /// `linear_forward_rows`' row list (u32 [≥ R]) and its length (one u32), grown on demand.
    rows_scratch: RefCell<Option<(GpuBuf, GpuBuf)>>,
    /// The reductions' block partials ([`gpu::reduce::scratch_len`] words), grown on demand, so
    /// the global norms of every update (and every tensor's, with `log_tensor_grad_norms`) do
    /// not allocate a buffer each.
    reduce_scratch: RefCell<Option<GpuBuf>>,
}

impl GpuBackend {
    pub fn new(gpu: Gpu) -> Self {
        GpuBackend {
            gpu,
            gru_scratch: RefCell::new(None),
            rows_scratch: RefCell::new(None),
            reduce_scratch: RefCell::new(None),
        }
    }

    /// The reduction scratch for x [rows, cols] (None when it fits one block).
    fn reduce_scratch(&self, rows: usize, cols: usize) -> Option<GpuBuf> {
        let need = gpu::reduce::scratch_len(rows, cols);
        if need == 0 {
            return None;
        }
        let mut s = self.reduce_scratch.borrow_mut();
        if s.as_ref().is_none_or(|b| b.len() < need) {
            *s = Some(self.gpu.zeros(need, "reduce scratch"));
        }
        s.clone()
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
    fn device_counters(&self) -> Option<(u64, u64)> {
        let c = self.gpu.counters();
        Some((c.dispatches, c.bytes_read_back))
    }
    fn device_memory(&self) -> DeviceMemory {
        self.gpu.device_memory()
    }
    fn reset_device_peak(&self) {
        self.gpu.reset_device_peak()
    }
    fn sync(&self) {
        self.gpu.wait()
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

    fn linear_forward_rows(
        &self,
        x: &GpuBuf,
        ws: &[&GpuBuf],
        mask: &GpuBuf,
        ys: &[&GpuBuf],
        tmp: &GpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        let g = &self.gpu;
        let mut s = self.rows_scratch.borrow_mut();
        if s.as_ref().is_none_or(|(idx, _)| idx.len() < rows) {
            *s = Some((
                g.zeros(rows, "linear_rows.idx"),
                g.zeros(1, "linear_rows.count"),
            ));
        }
        let (idx, count) = s.as_ref().expect("allocated above");
        if !gpu::linear::forward_rows(g, x, ws, mask, ys, (idx, count), rows, din, dout) {
            // Past one binding.
            project_every_row(self, x, ws, mask, ys, tmp, rows, din, dout);
        }
    }

    fn linear_backward_input(
        &self,
        w: &GpuBuf,
        dy: &GpuBuf,
        dx: &GpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        gpu::linear::backward_input(&self.gpu, w, dy, dx, rows, din, dout, false)
    }

    fn linear_backward_input_add(
        &self,
        w: &GpuBuf,
        dy: &GpuBuf,
        dx: &GpuBuf,
        rows: usize,
        din: usize,
        dout: usize,
    ) {
        gpu::linear::backward_input(&self.gpu, w, dy, dx, rows, din, dout, true)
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
                    gpu::linear::backward_input_with(g, v, w, dy, dx, rows, din, dout, false);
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

    fn mul(&self, x: &GpuBuf, y: &GpuBuf, n: usize) {
        gpu::activation::mul(&self.gpu, x, y, n)
    }
    fn gather_rows(&self, src: &GpuBuf, idx: &GpuBuf, dst: &GpuBuf, rows: usize, cols: usize) {
        gpu::rl::gather_rows(&self.gpu, src, idx, dst, rows, cols)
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
        dh: Option<&GpuBuf>,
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

    fn cast_u32_f32(&self, x: &GpuBuf, y: &GpuBuf, n: usize) {
        gpu::activation::cast_u32_f32(&self.gpu, x, y, n)
    }
    fn argmax_rows(&self, x: &GpuBuf, a: &GpuBuf, rows: usize, cols: usize) {
        gpu::activation::argmax_rows(&self.gpu, x, a, rows, cols)
    }
    fn threshold(&self, p: &GpuBuf, z: &GpuBuf, n: usize, t: f32) {
        gpu::activation::threshold(&self.gpu, p, z, n, t)
    }
    fn controller_label(
        &self,
        a1: &GpuBuf,
        a2: &GpuBuf,
        label: &GpuBuf,
        rows: usize,
        u: usize,
        t: f32,
    ) {
        gpu::rl::controller_label(&self.gpu, a1, a2, label, rows, u, t)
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

    fn attention_forward_with(
        &self,
        opts: AttnOpts,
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
            &self.gpu, opts, q, k, v, idx, count, gate, out, scores, weights, n_agents, k_slots, d,
        )
    }

    fn attention_backward_with(
        &self,
        opts: AttnOpts,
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
            &self.gpu, opts, q, k, v, idx, count, gate, out, scores, weights, dout, dq, dk, dv,
            dscores, n_agents, k_slots, d,
        )
    }

    fn softmax_forward(&self, x: &GpuBuf, y: &GpuBuf, rows: usize, u: usize) {
        gpu::softmax::softmax_forward(&self.gpu, x, y, rows, u)
    }
    fn log_softmax_forward(&self, x: &GpuBuf, y: &GpuBuf, rows: usize, u: usize) {
        gpu::softmax::log_softmax_forward(&self.gpu, x, y, rows, u)
    }
    fn softmax_backward(&self, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, rows: usize, u: usize) {
        gpu::softmax::softmax_backward(&self.gpu, y, dy, dx, rows, u)
    }
    fn log_softmax_backward(&self, y: &GpuBuf, dy: &GpuBuf, dx: &GpuBuf, rows: usize, u: usize) {
        gpu::softmax::log_softmax_backward(&self.gpu, y, dy, dx, rows, u)
    }
    fn entropy_forward(&self, x: &GpuBuf, h: &GpuBuf, rows: usize, u: usize) {
        gpu::softmax::entropy_forward(&self.gpu, x, h, rows, u)
    }
    fn entropy_backward(&self, x: &GpuBuf, dh: &GpuBuf, dx: &GpuBuf, rows: usize, u: usize) {
        gpu::softmax::entropy_backward(&self.gpu, x, dh, dx, rows, u)
    }
    fn categorical_sample(
        &self,
        x: &GpuBuf,
        actions: &GpuBuf,
        rows: usize,
        u: usize,
        key: [u32; 4],
        ctr: u32,
    ) {
        gpu::softmax::categorical_sample(&self.gpu, x, actions, rows, u, key, ctr)
    }
    fn gaussian_noise(&self, x: &GpuBuf, n: usize, key: [u32; 4], sigma: f32, ctr0: u32) {
        gpu::rng::gaussian_noise(&self.gpu, x, n, key, sigma, ctr0)
    }

    fn mse_forward(
        &self,
        pred: &GpuBuf,
        target: &GpuBuf,
        mask: Option<&GpuBuf>,
        loss: &GpuBuf,
        rows: usize,
        scale: f32,
    ) {
        gpu::loss::mse_forward(&self.gpu, pred, target, mask, loss, rows, scale)
    }
    fn mse_backward(
        &self,
        pred: &GpuBuf,
        target: &GpuBuf,
        mask: Option<&GpuBuf>,
        dpred: &GpuBuf,
        rows: usize,
        scale: f32,
    ) {
        gpu::loss::mse_backward(&self.gpu, pred, target, mask, dpred, rows, scale)
    }
    fn bce_forward(
        &self,
        logit: &GpuBuf,
        label: &GpuBuf,
        weight: Option<&GpuBuf>,
        mask: Option<&GpuBuf>,
        loss: &GpuBuf,
        rows: usize,
        scale: f32,
    ) {
        gpu::loss::bce_forward(&self.gpu, logit, label, weight, mask, loss, rows, scale)
    }
    fn bce_backward(
        &self,
        logit: &GpuBuf,
        label: &GpuBuf,
        weight: Option<&GpuBuf>,
        mask: Option<&GpuBuf>,
        dlogit: &GpuBuf,
        rows: usize,
        scale: f32,
    ) {
        gpu::loss::bce_backward(&self.gpu, logit, label, weight, mask, dlogit, rows, scale)
    }
    fn pg_forward(
        &self,
        logp: &GpuBuf,
        action: &GpuBuf,
        ret: &GpuBuf,
        value: &GpuBuf,
        mask: Option<&GpuBuf>,
        loss: &GpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
    ) {
        gpu::loss::pg_forward(
            &self.gpu, logp, action, ret, value, mask, loss, rows, cols, scale, c_v,
        )
    }
    fn pg_backward(
        &self,
        action: &GpuBuf,
        ret: &GpuBuf,
        value: &GpuBuf,
        mask: Option<&GpuBuf>,
        dlogp: &GpuBuf,
        dvalue: &GpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
    ) {
        gpu::loss::pg_backward(
            &self.gpu, action, ret, value, mask, dlogp, dvalue, rows, cols, scale, c_v,
        )
    }
    fn pg_clip_forward(
        &self,
        logp: &GpuBuf,
        old: &GpuBuf,
        action: &GpuBuf,
        ret: &GpuBuf,
        value: &GpuBuf,
        mask: Option<&GpuBuf>,
        loss: &GpuBuf,
        clipped: &GpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
        clip: f32,
    ) {
        gpu::loss::pg_clip_forward(
            &self.gpu, logp, old, action, ret, value, mask, loss, clipped, rows, cols, scale, c_v,
            clip,
        )
    }
    fn pg_clip_backward(
        &self,
        logp: &GpuBuf,
        old: &GpuBuf,
        action: &GpuBuf,
        ret: &GpuBuf,
        value: &GpuBuf,
        mask: Option<&GpuBuf>,
        dlogp: &GpuBuf,
        dvalue: &GpuBuf,
        rows: usize,
        cols: usize,
        scale: f32,
        c_v: f32,
        clip: f32,
    ) {
        gpu::loss::pg_clip_backward(
            &self.gpu, logp, old, action, ret, value, mask, dlogp, dvalue, rows, cols, scale, c_v,
            clip,
        )
    }

    fn discounted_returns(
        &self,
        r: &GpuBuf,
        cont: &GpuBuf,
        g: &GpuBuf,
        steps: usize,
        rows: usize,
        gamma: f32,
    ) {
        gpu::rl::discounted_returns(&self.gpu, r, cont, g, steps, rows, gamma)
    }

    fn sum_rows(&self, x: &GpuBuf, out: &GpuBuf, rows: usize, cols: usize) {
        let s = self.reduce_scratch(rows, cols);
        gpu::reduce::sum_rows(&self.gpu, x, out, rows, cols, s.as_ref())
    }
    fn global_norm(&self, x: &GpuBuf, out: &GpuBuf, n: usize) {
        let s = self.reduce_scratch(n, 1);
        gpu::reduce::global_norm(&self.gpu, x, out, n, s.as_ref())
    }
    fn count_nonfinite(&self, x: &GpuBuf, out: &GpuBuf, n: usize) {
        let s = self.reduce_scratch(n, 1);
        gpu::reduce::count_nonfinite(&self.gpu, x, out, n, s.as_ref())
    }
    fn adam_step(
        &self,
        param: &GpuBuf,
        grad: &GpuBuf,
        m: &GpuBuf,
        v: &GpuBuf,
        norm: &GpuBuf,
        t: u32,
        cfg: &AdamConfig,
    ) {
        gpu::optim::adam_step(&self.gpu, param, grad, m, v, norm, t, cfg)
    }
    fn polyak_update(&self, target: &GpuBuf, source: &GpuBuf, tau: f64) {
        gpu::optim::polyak_update(&self.gpu, target, source, tau)
    }
}
