//! Launchers for `shaders/attention.wgsl`: masked attention over padded neighbour lists
//! (DESIGN §2 steps 3 and 5). Same contract and shapes as [`crate::cpu::attention`]:
//! B = E·N rows; q, k, v, out, dout, dq, dk, dv [B, D]; idx [B, K] u32; count [B] u32; gate z [B]
//! (0 or 1, optional); scores, weights, dscores [B, K+1]. All gradients are written (`=`).
//! The [`AttnOpts`] (leaky-relu slope on the scores, tanh on the output or not) are uniforms, so
//! every option runs on the same pipelines.
//!
//! Two layouts of the same arithmetic (same summation orders, hence the same bits), neither with
//! barriers or atomics:
//! - [`Variant::Row`]: one invocation per row for the whole forward (and two per row for the
//!   backward), D-long loops inside the invocation. The simple reference.
//! - [`Variant::Wide`]: passes over (row, slot), rows, and (row, group of 16 channels strided
//!   by ⌈D/16⌉): three dispatches each way, more parallelism, contiguous loads across
//!   neighbouring invocations, and the dk/dv list search shared by 16 channels.
//!
//! Rows never look outside their env, so a batch whose views exceed the adapter's binding size
//! is split into chunks of whole envs (a multiple of 64 envs, so every view starts on a 256-byte
//! boundary).

use super::{grid_for, r, rw, Gpu, GpuBuf};
use crate::cpu::attention::AttnOpts;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    has_gate: u32,
    inv_sqrt_d: f32,
    n_agents: u32,
    k_slots: u32,
    slope: f32,
    tanh: u32,
    _pad: u32,
}

/// Channels per invocation of the wide variant's (row, channel) passes; mirrors `CH` in the
/// shader (a smaller value here only launches idle invocations; a larger one would leave channels
/// unwritten, which the NaN-prefilled tests catch).
const WIDE_CHANNELS: usize = 16;

/// Which layout a launch uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// One invocation per row (the reference).
    Row,
    /// Passes over (row, slot), rows and (row, channel) elements.
    Wide,
}

/// The variant the launchers use by default: [`Variant::Wide`] on every adapter. Measured on
/// lavapipe (2 cores, N = 10, D = 128, about half the agents in range), B = 640 / 5 120 / 40 960:
/// forward 1.6 / 10.6 / 83 ms (Row 1.9 / 11.7 / 106), backward 3.4 / 24 / 190 ms (Row 6.8 / 49 /
/// 382). On discrete GPUs it is also the layout whose loads coalesce (not measured here).
pub fn default_variant(_g: &Gpu) -> Variant {
    Variant::Wide
}

/// Row ranges (start, len) of the dispatches: whole envs, each chunk's views within the
/// adapter's `max_storage_buffer_binding_size`.
fn chunks(g: &Gpu, rows: usize, n: usize, k: usize, d: usize) -> Vec<(usize, usize)> {
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    chunks_within(limit, rows, n, k, d)
}

/// [`chunks`] for a binding limit of `limit` words.
fn chunks_within(limit: usize, rows: usize, n: usize, k: usize, d: usize) -> Vec<(usize, usize)> {
    let widest = d.max(k + 1);
    let envs = rows / n;
    if envs == 0 {
        return Vec::new();
    }
    let fit = limit / (widest * n);
    let per = if fit >= envs { envs } else { fit / 64 * 64 };
    assert!(
        per > 0,
        "attention: 64 envs of N = {n} at width {widest} exceed the binding limit"
    );
    (0..envs)
        .step_by(per.max(1))
        .map(|e0| (e0 * n, per.min(envs - e0) * n))
        .collect()
}

fn check(what: &str, bufs: &[(&str, &GpuBuf, usize)], rows: usize, n: usize) {
    assert!(n > 0, "{what}: N must be positive");
    assert!(
        rows.is_multiple_of(n),
        "{what}: B = {rows} is not a whole number of envs of N = {n}"
    );
    for (name, b, want) in bufs {
        assert_eq!(
            b.len(),
            *want,
            "{what}: {name} has {} words, expected {want}",
            b.len()
        );
    }
}

/// Forward: for every row i, scores[i, s] = e_is = leaky_relu(q_i·k_js/√D, opts.slope),
/// weights[i, s] = α_is = softmax_s e_is (both 0 past count[i]), out_i = z_i·tanh(Σ_s α_is v_js)
/// (z_i·Σ_s α_is v_js when `!opts.tanh`); rows with z_i = 0 are skipped (all three 0). B is
/// `count.len()`.
///   q, k, v [B, D], idx [B, K], count [B], gate [B] → out [B, D], scores, weights [B, K+1].
#[allow(clippy::too_many_arguments)]
pub fn forward(
    g: &Gpu,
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
    let v0 = default_variant(g);
    forward_with(
        g, v0, opts, q, k, v, idx, count, gate, out, scores, weights, n_agents, k_slots, d,
    )
}

/// [`forward`] with an explicit variant (tests and benches run both).
#[allow(clippy::too_many_arguments)]
pub fn forward_with(
    g: &Gpu,
    variant: Variant,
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
    let rows = count.len();
    let (bd, bk) = (rows * d, rows * (k_slots + 1));
    let mut shapes = vec![
        ("q", q, bd),
        ("k", k, bd),
        ("v", v, bd),
        ("idx", idx, rows * k_slots),
        ("out", out, bd),
        ("scores", scores, bk),
        ("weights", weights, bk),
    ];
    if let Some(z) = gate {
        shapes.push(("gate", z, rows));
    }
    check("attention::forward", &shapes, rows, n_agents);
    for (r0, nr) in chunks(g, rows, n_agents, k_slots, d) {
        let p = params(opts, nr, n_agents, k_slots, d, gate.is_some());
        let cs = [("D", d as u64)];
        let cv = Views {
            r0,
            nr,
            k: k_slots,
            d,
        };
        let (q, k, v) = (cv.bd(q), cv.bd(k), cv.bd(v));
        let (idx, count) = (cv.bk0(idx), cv.b(count));
        let gate = gate.map(|z| cv.b(z)).unwrap_or_else(|| count.clone());
        let (out, scores, weights) = (cv.bd(out), cv.bk(scores), cv.bk(weights));
        let bufs = [
            r(&q),
            r(&k),
            r(&v),
            r(&idx),
            r(&count),
            r(&gate),
            rw(&out),
            rw(&scores),
            rw(&weights),
        ];
        match variant {
            Variant::Row => g.dispatch(
                "attention",
                "attention_forward",
                &cs,
                &p,
                &bufs,
                grid_for(nr, 64),
            ),
            Variant::Wide => {
                let ks = k_slots + 1;
                for (entry, n) in [
                    ("attention_scores", nr * ks),
                    ("attention_softmax", nr),
                    ("attention_mix", nr * d.div_ceil(WIDE_CHANNELS)),
                ] {
                    g.dispatch("attention", entry, &cs, &p, &bufs, grid_for(n, 64));
                }
            }
        }
    }
}

/// Backward of [`forward`], inverting
///   out_i = z_i · tanh(Σ_s α_is v_js),  α_is = softmax_s e_is,
///   e_is = leaky_relu(q_i·k_js/√D, opts.slope):
///   dscores[i, s] = ∂L/∂(q_i·k_js/√D),  dq_i = Σ_s (dscores[i, s]/√D) k_js,
/// and, gathered over the rows i of j's env whose sets contain j (source agents ascending, then
/// slots; no atomics): dk_j = Σ (dscores[i, s]/√D) q_i, dv_j = Σ α_is z_i dout_i ⊙ (1 − out_i²)
/// (without tanh: out_i = z_i · Σ_s α_is v_js, and dv_j = Σ α_is z_i dout_i; `out` is not read).
///   q, k, v, out, dout [B, D], idx [B, K], count [B], gate [B], scores, weights [B, K+1]
///   → dq, dk, dv [B, D], dscores [B, K+1], all written.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    g: &Gpu,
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
    let v0 = default_variant(g);
    backward_with(
        g, v0, opts, q, k, v, idx, count, gate, out, scores, weights, dout, dq, dk, dv, dscores,
        n_agents, k_slots, d,
    )
}

/// [`backward`] with an explicit variant (tests and benches run both).
#[allow(clippy::too_many_arguments)]
pub fn backward_with(
    g: &Gpu,
    variant: Variant,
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
    let rows = count.len();
    let (bd, bk) = (rows * d, rows * (k_slots + 1));
    let mut shapes = vec![
        ("q", q, bd),
        ("k", k, bd),
        ("v", v, bd),
        ("idx", idx, rows * k_slots),
        ("out", out, bd),
        ("scores", scores, bk),
        ("weights", weights, bk),
        ("dout", dout, bd),
        ("dq", dq, bd),
        ("dk", dk, bd),
        ("dv", dv, bd),
        ("dscores", dscores, bk),
    ];
    if let Some(z) = gate {
        shapes.push(("gate", z, rows));
    }
    check("attention::backward", &shapes, rows, n_agents);
    for (r0, nr) in chunks(g, rows, n_agents, k_slots, d) {
        let p = params(opts, nr, n_agents, k_slots, d, gate.is_some());
        let cs = [("D", d as u64)];
        let cv = Views {
            r0,
            nr,
            k: k_slots,
            d,
        };
        let (q, k, v) = (cv.bd(q), cv.bd(k), cv.bd(v));
        let (idx, count) = (cv.bk0(idx), cv.b(count));
        let gate = gate.map(|z| cv.b(z)).unwrap_or_else(|| count.clone());
        let (out, scores, weights) = (cv.bd(out), cv.bk(scores), cv.bk(weights));
        let (dout, dscores) = (cv.bd(dout), cv.bk(dscores));
        let (dq, dk, dv) = (cv.bd(dq), cv.bd(dk), cv.bd(dv));
        // Forward outputs are declared read_write in the shader (the forward writes them), so
        // they are bound read-write here too; the backward entry points only read them.
        let bufs = [
            r(&q),
            r(&k),
            r(&v),
            r(&idx),
            r(&count),
            r(&gate),
            rw(&out),
            rw(&scores),
            rw(&weights),
            r(&dout),
            rw(&dscores),
            rw(&dq),
            rw(&dk),
            rw(&dv),
        ];
        let ks = k_slots + 1;
        let passes: &[(&'static str, usize)] = match variant {
            Variant::Row => &[
                ("attention_backward_query", nr),
                ("attention_backward_kv", nr),
            ],
            Variant::Wide => &[
                ("attention_backward_dalpha", nr * ks),
                ("attention_backward_softmax", nr),
                ("attention_backward_grads", nr * d.div_ceil(WIDE_CHANNELS)),
            ],
        };
        for &(entry, n) in passes {
            g.dispatch("attention", entry, &cs, &p, &bufs, grid_for(n, 64));
        }
    }
}

/// The uniform block; D also goes in as the pipeline constant `D` (one pipeline per width).
fn params(opts: AttnOpts, rows: usize, n: usize, k: usize, d: usize, gated: bool) -> Params {
    Params {
        rows: rows as u32,
        has_gate: gated as u32,
        inv_sqrt_d: 1.0 / (d as f32).sqrt(),
        n_agents: n as u32,
        k_slots: k as u32,
        slope: opts.slope,
        tanh: opts.tanh as u32,
        _pad: 0,
    }
}

/// Sub-views of one chunk of rows [r0, r0 + nr).
struct Views {
    r0: usize,
    nr: usize,
    k: usize,
    d: usize,
}

impl Views {
    /// A [B] buffer.
    fn b(&self, x: &GpuBuf) -> GpuBuf {
        x.slice(self.r0, self.nr)
    }
    /// A [B, D] buffer.
    fn bd(&self, x: &GpuBuf) -> GpuBuf {
        x.slice(self.r0 * self.d, self.nr * self.d)
    }
    /// A [B, K+1] buffer.
    fn bk(&self, x: &GpuBuf) -> GpuBuf {
        let ks = self.k + 1;
        x.slice(self.r0 * ks, self.nr * ks)
    }
    /// The [B, K] index buffer (empty when K = 0: the whole buffer, never read).
    fn bk0(&self, x: &GpuBuf) -> GpuBuf {
        if self.k == 0 {
            return x.clone();
        }
        x.slice(self.r0 * self.k, self.nr * self.k)
    }
}

#[cfg(test)]
mod tests {
    use super::chunks_within;

    /// Chunks cover the batch in order, hold whole envs, start on 256-byte boundaries in every
    /// view ([B], [B, K], [B, K+1], [B, D]) and fit the limit.
    #[test]
    fn chunks_are_aligned_whole_envs_within_the_limit() {
        for &(limit, envs, n, d) in &[
            (1usize << 25, 4096usize, 10usize, 128usize),
            (100_000, 1000, 10, 128),
            (64 * 20 * 128, 300, 20, 128),
            (50_000, 67, 3, 5),
            (1 << 20, 0, 4, 8),
        ] {
            let (rows, k) = (envs * n, n - 1);
            let c = chunks_within(limit, rows, n, k, d);
            let mut next = 0;
            for &(r0, nr) in &c {
                assert_eq!(r0, next, "chunks in order without gaps");
                assert!(nr > 0 && nr % n == 0, "whole envs");
                if c.len() > 1 {
                    for width in [1, k, k + 1, d] {
                        assert_eq!((r0 * width) % 64, 0, "view start aligned (width {width})");
                    }
                }
                assert!(nr * d.max(k + 1) <= limit, "chunk fits the binding limit");
                next = r0 + nr;
            }
            assert_eq!(next, rows, "chunks cover the batch");
        }
    }
}
