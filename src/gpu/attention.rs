//! Launchers for `shaders/attention.wgsl`: masked attention over padded neighbour lists
//! (DESIGN §2 steps 3 and 5). Same contract and shapes as [`crate::cpu::attention`]:
//! B = E·N rows; q, k, v, out, dout, dq, dk, dv [B, D]; idx [B, K] u32; count [B] u32; gate z [B]
//! (0 or 1, optional); scores, weights, dscores [B, K+1]. All gradients are written (`=`).
//!
//! One invocation per row (no barriers, no atomics). Rows never look outside their env, so a
//! batch whose views exceed the adapter's binding size is split into chunks of whole envs (a
//! multiple of 64 envs, so every view starts on a 256-byte boundary).

use super::{grid_for, r, rw, Gpu, GpuBuf};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    rows: u32,
    n_agents: u32,
    k_slots: u32,
    d: u32,
    has_gate: u32,
    inv_sqrt_d: f32,
}

/// Row ranges (start, len) of the dispatches: whole envs, each chunk's views within the
/// adapter's `max_storage_buffer_binding_size`.
fn chunks(g: &Gpu, rows: usize, n: usize, k: usize, d: usize) -> Vec<(usize, usize)> {
    let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
    let widest = d.max(k + 1);
    let envs = rows / n;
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
        rows % n == 0,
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

/// Forward: for every row i, scores[i, s] = e_is = leaky_relu(q_i·k_js/√D, 0.01),
/// weights[i, s] = α_is = softmax_s e_is (both 0 past count[i]), out_i = z_i·tanh(Σ_s α_is v_js);
/// rows with z_i = 0 are skipped (all three 0). B is `count.len()`.
///   q, k, v [B, D], idx [B, K], count [B], gate [B] → out [B, D], scores, weights [B, K+1].
#[allow(clippy::too_many_arguments)]
pub fn forward(
    g: &Gpu,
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
        let p = params(nr, n_agents, k_slots, d, gate.is_some());
        let v4 = views(r0, nr, k_slots, d);
        let (q, k, v) = (v4.bd(q), v4.bd(k), v4.bd(v));
        let (idx, count) = (v4.bk0(idx), v4.b(count));
        let gate = gate.map(|z| v4.b(z)).unwrap_or_else(|| count.clone());
        let (out, scores, weights) = (v4.bd(out), v4.bk(scores), v4.bk(weights));
        g.dispatch(
            "attention",
            "attention_forward",
            &[],
            &p,
            &[
                r(&q),
                r(&k),
                r(&v),
                r(&idx),
                r(&count),
                r(&gate),
                rw(&out),
                rw(&scores),
                rw(&weights),
            ],
            grid_for(nr, 64),
        );
    }
}

/// Backward of [`forward`] (two dispatches), inverting
///   out_i = z_i · tanh(Σ_s α_is v_js),  α_is = softmax_s e_is,  e_is = leaky_relu(q_i·k_js/√D):
/// pass 1 per row i: dscores[i, s] = ∂L/∂(q_i·k_js/√D) and dq_i = Σ_s (dscores[i, s]/√D) k_js;
/// pass 2 per row j, gathered over the rows of j's env whose sets contain j (source agents
/// ascending, then slots): dk_j = Σ (dscores[i, s]/√D) q_i, dv_j = Σ α_is z_i dout_i ⊙ (1 − out_i²).
///   q, k, v, out, dout [B, D], idx [B, K], count [B], gate [B], scores, weights [B, K+1]
///   → dq, dk, dv [B, D], dscores [B, K+1], all written.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    g: &Gpu,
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
        let p = params(nr, n_agents, k_slots, d, gate.is_some());
        let v4 = views(r0, nr, k_slots, d);
        let (q, k, v) = (v4.bd(q), v4.bd(k), v4.bd(v));
        let (idx, count) = (v4.bk0(idx), v4.b(count));
        let gate = gate.map(|z| v4.b(z)).unwrap_or_else(|| count.clone());
        let (out, scores, weights) = (v4.bd(out), v4.bk(scores), v4.bk(weights));
        let (dout, dscores) = (v4.bd(dout), v4.bk(dscores));
        let (dq, dk, dv) = (v4.bd(dq), v4.bd(dk), v4.bd(dv));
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
        for entry in ["attention_backward_query", "attention_backward_kv"] {
            g.dispatch("attention", entry, &[], &p, &bufs, grid_for(nr, 64));
        }
    }
}

fn params(rows: usize, n: usize, k: usize, d: usize, gated: bool) -> Params {
    Params {
        rows: rows as u32,
        n_agents: n as u32,
        k_slots: k as u32,
        d: d as u32,
        has_gate: gated as u32,
        inv_sqrt_d: 1.0 / (d as f32).sqrt(),
    }
}

/// Sub-views of one chunk of rows [r0, r0 + nr).
struct Views {
    r0: usize,
    nr: usize,
    k: usize,
    d: usize,
}

fn views(r0: usize, nr: usize, k: usize, d: usize) -> Views {
    Views { r0, nr, k, d }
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
