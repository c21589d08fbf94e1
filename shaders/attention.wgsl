// Masked attention over padded neighbour lists (DESIGN §2 steps 3 and 5), forward and backward.
//
// Shapes (DESIGN §1): B = E·N rows, row i = env·N + agent; q, k, v, out, dout, dq, dk, dv [B, D];
// idx [B, K] u32 (neighbour agent indices within the same env, strictly ascending, never self,
// the first count[i] valid, the rest padding that is never read); count [B] u32; gate z [B] (0 or 1, optional);
// scores, weights, dscores [B, K+1].
//
// For row i (env e, agent a) the attention set is S(i) = {a} ∪ {idx[i, s] : s < count[i]}, with
// self in slot 0 and neighbour slot s in slot s+1:
//   e_is = leaky_relu(q_i · k_js / √D, p.slope)    scores[i, s]
//   α_is = softmax_s e_is                           weights[i, s]
//   out_i = z_i · tanh(Σ_s α_is v_js)               p.tanh = 1 (ungated: z_i = 1)
//   out_i = z_i · Σ_s α_is v_js                     p.tanh = 0
// (cpu::attention::AttnOpts: AC2C is slope 0.01 with tanh; the baselines' plain scaled dot
// product is slope 1 without tanh.) Slots past count[i] hold 0 in scores and weights. A row with
// z_i = 0 is skipped: out, scores and weights are 0. Because z is 0 or 1, out_i is tanh(...)
// itself on every open row, so the backward reads out as the saved tanh (no extra buffer; without
// tanh it does not read out).
//
// Summation orders (mirrored by cpu::attention): dot products over d ascending; softmax sums and
// weighted sums over slots ascending; dk and dv gathered over source agents ascending, then their
// slots ascending. No barriers, no atomics (deterministic).
//
// Two layouts of that arithmetic (gpu::attention::Variant), giving the same bits:
//   Row  (reference): attention_forward; attention_backward_query → attention_backward_kv;
//        one invocation per row, D-long loops inside it.
//   Wide (default):   attention_scores → attention_softmax → attention_mix;
//        attention_backward_dalpha → attention_backward_softmax → attention_backward_grads;
//        invocations per (row, slot), per row, and per (row, group of CH channels).
// Neighbour lists must be strictly ascending and never name self (cpu::attention checks it): the
// dk/dv gathers stop scanning a list at the first entry past j.

struct Params {
    rows: u32,        // B of this dispatch (a whole number of envs)
    has_gate: u32,    // 0: ungated (z ≡ 1)
    inv_sqrt_d: f32,  // 1/√D
    n_agents: u32,    // N
    k_slots: u32,     // K
    slope: f32,       // negative slope of the leaky relu on the scores (1: plain dot product)
    tanh: u32,        // 1: out = z·tanh(Σ α v); 0: out = z·Σ α v
    _pad: u32,
}

// D is specialised per pipeline (a pipeline constant), so the (row, channel) index arithmetic
// divides by a constant and the D loops have a known trip count: about 2× on lavapipe. N and K
// stay uniforms: specialising them too gained nothing measurable and made every (N, K) pair a
// fresh set of pipelines (~0.3 s of LLVM each on lavapipe). No default: a launch that forgets it
// fails at pipeline creation.
override D: u32;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(2) var<storage, read> k: array<f32>;
@group(0) @binding(3) var<storage, read> v: array<f32>;
@group(0) @binding(4) var<storage, read> idx: array<u32>;
@group(0) @binding(5) var<storage, read> count: array<u32>;
@group(0) @binding(6) var<storage, read> gate: array<f32>;
// Forward outputs; read (never written) by the backward entry points.
@group(0) @binding(7) var<storage, read_write> out: array<f32>;
@group(0) @binding(8) var<storage, read_write> scores: array<f32>;
@group(0) @binding(9) var<storage, read_write> weights: array<f32>;
// Backward only.
@group(0) @binding(10) var<storage, read> dout: array<f32>;
@group(0) @binding(11) var<storage, read_write> dscores: array<f32>;
@group(0) @binding(12) var<storage, read_write> dq: array<f32>;
@group(0) @binding(13) var<storage, read_write> dk: array<f32>;
@group(0) @binding(14) var<storage, read_write> dv: array<f32>;

fn row_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * 64u;
}

fn is_open(i: u32) -> bool {
    return p.has_gate == 0u || gate[i] != 0.0;
}

fn gate_of(i: u32) -> f32 {
    if (p.has_gate == 0u) { return 1.0; }
    return gate[i];
}

fn n_valid(i: u32) -> u32 {
    return min(count[i], p.k_slots);
}

// Row (within this dispatch) of the agent in slot s of row i; `base` = first row of i's env.
fn slot_row(i: u32, base: u32, s: u32) -> u32 {
    if (s == 0u) { return i; }
    return base + idx[i * p.k_slots + s - 1u];
}

// Σ_d q[ri, d] · k[rj, d], d ascending.
fn dot_qk(ri: u32, rj: u32) -> f32 {
    var acc = 0.0;
    for (var d = 0u; d < D; d += 1u) { acc += q[ri * D + d] * k[rj * D + d]; }
    return acc;
}

// tanh, clamped so that the driver's formula cannot overflow (tanh(±10) is ±1 in f32).
fn tanh_safe(x: f32) -> f32 {
    return tanh(clamp(x, -10.0, 10.0));
}

// The output nonlinearity: tanh_safe, or the identity when p.tanh = 0.
fn act(h: f32) -> f32 {
    if (p.tanh == 0u) { return h; }
    return tanh_safe(h);
}

// e = leaky_relu(raw, p.slope).
fn leaky(raw: f32) -> f32 {
    return select(p.slope * raw, raw, raw > 0.0);
}

// ---------------------------------------------------------------- row variant (reference)

// Forward. One invocation per row i:
//   scores[i, s] = e_is, weights[i, s] = α_is (0 past count[i]), out[i, :] = z_i · act(Σ α v).
@compute @workgroup_size(64)
fn attention_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = row_index(gid, nwg);
    if (i >= p.rows) { return; }
    let ks = p.k_slots + 1u;
    let base = (i / p.n_agents) * p.n_agents;
    if (!is_open(i)) {
        for (var s = 0u; s < ks; s += 1u) {
            scores[i * ks + s] = 0.0;
            weights[i * ks + s] = 0.0;
        }
        for (var d = 0u; d < D; d += 1u) { out[i * D + d] = 0.0; }
        return;
    }
    let c = n_valid(i);
    var m = 0.0;
    for (var s = 0u; s <= c; s += 1u) {
        let raw = dot_qk(i, slot_row(i, base, s)) * p.inv_sqrt_d;
        let e = leaky(raw);
        scores[i * ks + s] = e;
        if (s == 0u || e > m) { m = e; }
    }
    var sum = 0.0;
    for (var s = 0u; s <= c; s += 1u) {
        let w = exp(scores[i * ks + s] - m);
        weights[i * ks + s] = w;
        sum += w;
    }
    for (var s = 0u; s <= c; s += 1u) { weights[i * ks + s] = weights[i * ks + s] / sum; }
    for (var s = c + 1u; s < ks; s += 1u) {
        scores[i * ks + s] = 0.0;
        weights[i * ks + s] = 0.0;
    }
    let z = gate_of(i);
    for (var d = 0u; d < D; d += 1u) {
        var h = 0.0;
        for (var s = 0u; s <= c; s += 1u) {
            h += weights[i * ks + s] * v[slot_row(i, base, s) * D + d];
        }
        out[i * D + d] = z * act(h);
    }
}

// dh_i[d] = ∂L/∂(Σ_s α_is v_js)[d] = z_i · dout[i, d] · (1 − t_i[d]²), with t_i = out_i on open
// rows; z_i · dout[i, d] without tanh.
fn dh(i: u32, d: u32) -> f32 {
    let g = gate_of(i) * dout[i * D + d];
    if (p.tanh == 0u) { return g; }
    let t = out[i * D + d];
    return g * (1.0 - t * t);
}

// Backward, pass 1 (one invocation per row i), inverting
//   out_i = z_i · act(Σ_s α_is v_js),  α_is = softmax_s e_is,
//   e_is = leaky_relu(q_i·k_js/√D, p.slope):
//   dα_is = dh_i · v_js;  de_is = α_is (dα_is − Σ_r α_ir dα_ir);  dscores[i, s] = de_is · leaky'(·)
//   (the gradient w.r.t. q_i·k_js/√D, written; 0 past count[i] and on closed rows);
//   dq_i = Σ_s (dscores[i, s] / √D) · k_js   (written).
@compute @workgroup_size(64)
fn attention_backward_query(@builtin(global_invocation_id) gid: vec3<u32>,
                            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = row_index(gid, nwg);
    if (i >= p.rows) { return; }
    let ks = p.k_slots + 1u;
    let base = (i / p.n_agents) * p.n_agents;
    if (!is_open(i)) {
        for (var s = 0u; s < ks; s += 1u) { dscores[i * ks + s] = 0.0; }
        for (var d = 0u; d < D; d += 1u) { dq[i * D + d] = 0.0; }
        return;
    }
    let c = n_valid(i);
    // dα into dscores, and Σ_r α_ir dα_ir.
    var adot = 0.0;
    for (var s = 0u; s <= c; s += 1u) {
        let rj = slot_row(i, base, s);
        var da = 0.0;
        for (var d = 0u; d < D; d += 1u) { da += dh(i, d) * v[rj * D + d]; }
        dscores[i * ks + s] = da;
        adot += weights[i * ks + s] * da;
    }
    for (var s = 0u; s <= c; s += 1u) {
        let de = weights[i * ks + s] * (dscores[i * ks + s] - adot);
        dscores[i * ks + s] = select(p.slope * de, de, scores[i * ks + s] > 0.0);
    }
    for (var s = c + 1u; s < ks; s += 1u) { dscores[i * ks + s] = 0.0; }
    for (var d = 0u; d < D; d += 1u) {
        var acc = 0.0;
        for (var s = 0u; s <= c; s += 1u) {
            acc += (dscores[i * ks + s] * p.inv_sqrt_d) * k[slot_row(i, base, s) * D + d];
        }
        dq[i * D + d] = acc;
    }
}

// Backward, pass 2 (one invocation per row j, after pass 1), a deterministic gather over the
// rows i of j's env whose sets contain j (source agents ascending, then slots ascending):
//   dk_j = Σ_(i,s): js = j (dscores[i, s] / √D) · q_i   (written)
//   dv_j = Σ_(i,s): js = j α_is · dh_i                  (written)
@compute @workgroup_size(64)
fn attention_backward_kv(@builtin(global_invocation_id) gid: vec3<u32>,
                         @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = row_index(gid, nwg);
    if (j >= p.rows) { return; }
    let ks = p.k_slots + 1u;
    let base = (j / p.n_agents) * p.n_agents;
    for (var d = 0u; d < D; d += 1u) {
        dk[j * D + d] = 0.0;
        dv[j * D + d] = 0.0;
    }
    for (var a = 0u; a < p.n_agents; a += 1u) {
        let i = base + a;
        if (!is_open(i)) { continue; }
        let c = n_valid(i);
        for (var s = 0u; s <= c; s += 1u) {
            let r = slot_row(i, base, s);
            if (s > 0u && r > j) { break; }  // neighbour lists ascend: no later slot is j
            if (r != j) { continue; }
            let ck = dscores[i * ks + s] * p.inv_sqrt_d;
            let cv = weights[i * ks + s];
            for (var d = 0u; d < D; d += 1u) {
                dk[j * D + d] += ck * q[i * D + d];
                dv[j * D + d] += cv * dh(i, d);
            }
        }
    }
}

// ---------------------------------------------------------------- wide variant
// The same computation as the three entry points above, split into passes over (row, slot),
// rows, and (row, channel) elements, so that the D-long loops run across invocations (contiguous
// loads across neighbouring invocations, B·D-fold parallelism) instead of inside one. Still no
// barriers and no atomics, and every sum in the same order as above, so both variants give the
// same bits. Forward: attention_scores → attention_softmax → attention_mix. Backward:
// attention_backward_dalpha → attention_backward_softmax → attention_backward_grads.

// scores[i, s] = e_is (one invocation per (row, slot); 0 for closed rows and unused slots).
@compute @workgroup_size(64)
fn attention_scores(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = row_index(gid, nwg);
    let ks = p.k_slots + 1u;
    if (t >= p.rows * ks) { return; }
    let i = t / ks;
    let s = t % ks;
    if (!is_open(i) || s > n_valid(i)) {
        scores[t] = 0.0;
        return;
    }
    let base = (i / p.n_agents) * p.n_agents;
    let raw = dot_qk(i, slot_row(i, base, s)) * p.inv_sqrt_d;
    scores[t] = leaky(raw);
}

// weights[i, :] = softmax of scores[i, 0..=count] (one invocation per row; 0 elsewhere).
@compute @workgroup_size(64)
fn attention_softmax(@builtin(global_invocation_id) gid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = row_index(gid, nwg);
    if (i >= p.rows) { return; }
    let ks = p.k_slots + 1u;
    let c = n_valid(i);
    if (!is_open(i)) {
        for (var s = 0u; s < ks; s += 1u) { weights[i * ks + s] = 0.0; }
        return;
    }
    var m = scores[i * ks];
    for (var s = 1u; s <= c; s += 1u) { m = max(m, scores[i * ks + s]); }
    var sum = 0.0;
    for (var s = 0u; s <= c; s += 1u) {
        let w = exp(scores[i * ks + s] - m);
        weights[i * ks + s] = w;
        sum += w;
    }
    for (var s = 0u; s <= c; s += 1u) { weights[i * ks + s] = weights[i * ks + s] / sum; }
    for (var s = c + 1u; s < ks; s += 1u) { weights[i * ks + s] = 0.0; }
}

// Channels per invocation in the (row, channel) passes: the slot walk and the list search are
// shared by CH channels (gpu::attention::WIDE_CHANNELS mirrors it). Invocation g of a row takes
// channels g, g + G, g + 2G, ... (G = groups()), so neighbouring invocations read neighbouring
// words.
const CH: u32 = 16u;

// Invocations per row.
fn groups() -> u32 {
    return (D + CH - 1u) / CH;
}

// out[i, d] = z_i · act(Σ_s α_is v[js, d]) (one invocation per (row, group of CH channels)).
@compute @workgroup_size(64)
fn attention_mix(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = row_index(gid, nwg);
    if (t >= p.rows * groups()) { return; }
    let i = t / groups();
    let g = t % groups();
    let nc = (D - g + groups() - 1u) / groups();  // channels g + u·G < D
    if (!is_open(i)) {
        for (var u = 0u; u < nc; u += 1u) { out[i * D + g + u * groups()] = 0.0; }
        return;
    }
    let ks = p.k_slots + 1u;
    let base = (i / p.n_agents) * p.n_agents;
    let c = n_valid(i);
    var h: array<f32, CH>;
    for (var s = 0u; s <= c; s += 1u) {
        let w = weights[i * ks + s];
        let rv = slot_row(i, base, s) * D + g;
        for (var u = 0u; u < nc; u += 1u) { h[u] += w * v[rv + u * groups()]; }
    }
    let z = gate_of(i);
    for (var u = 0u; u < nc; u += 1u) { out[i * D + g + u * groups()] = z * act(h[u]); }
}

// dscores[i, s] = dα_is = dh_i · v_js (one invocation per (row, slot); 0 for closed/unused).
@compute @workgroup_size(64)
fn attention_backward_dalpha(@builtin(global_invocation_id) gid: vec3<u32>,
                             @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = row_index(gid, nwg);
    let ks = p.k_slots + 1u;
    if (t >= p.rows * ks) { return; }
    let i = t / ks;
    let s = t % ks;
    if (!is_open(i) || s > n_valid(i)) {
        dscores[t] = 0.0;
        return;
    }
    let rj = slot_row(i, (i / p.n_agents) * p.n_agents, s);
    var da = 0.0;
    for (var d = 0u; d < D; d += 1u) { da += dh(i, d) * v[rj * D + d]; }
    dscores[t] = da;
}

// dscores[i, s] ← leaky'(·) · α_is (dα_is − Σ_r α_ir dα_ir), in place (one invocation per row).
@compute @workgroup_size(64)
fn attention_backward_softmax(@builtin(global_invocation_id) gid: vec3<u32>,
                              @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = row_index(gid, nwg);
    if (i >= p.rows || !is_open(i)) { return; }
    let ks = p.k_slots + 1u;
    let c = n_valid(i);
    var adot = 0.0;
    for (var s = 0u; s <= c; s += 1u) { adot += weights[i * ks + s] * dscores[i * ks + s]; }
    for (var s = 0u; s <= c; s += 1u) {
        let de = weights[i * ks + s] * (dscores[i * ks + s] - adot);
        dscores[i * ks + s] = select(p.slope * de, de, scores[i * ks + s] > 0.0);
    }
}

// One invocation per (row j, group of CH channels d):
//   dq[j, d] = Σ_s (dscores[j, s]/√D) k[js, d]             (0 for a closed row j)
//   dk[j, d] = Σ_(i,s): is = j (dscores[i, s]/√D) q[i, d]  (gathered, as attention_backward_kv)
//   dv[j, d] = Σ_(i,s): is = j α_is dh_i[d]
@compute @workgroup_size(64)
fn attention_backward_grads(@builtin(global_invocation_id) gid: vec3<u32>,
                            @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = row_index(gid, nwg);
    if (t >= p.rows * groups()) { return; }
    let j = t / groups();
    let g = t % groups();
    let nc = (D - g + groups() - 1u) / groups();  // channels g + u·G < D
    let ks = p.k_slots + 1u;
    let base = (j / p.n_agents) * p.n_agents;
    var gq: array<f32, CH>;
    if (is_open(j)) {
        let c = n_valid(j);
        for (var s = 0u; s <= c; s += 1u) {
            let ck = dscores[j * ks + s] * p.inv_sqrt_d;
            let rk = slot_row(j, base, s) * D + g;
            for (var u = 0u; u < nc; u += 1u) { gq[u] += ck * k[rk + u * groups()]; }
        }
    }
    var gk: array<f32, CH>;
    var gv: array<f32, CH>;
    for (var a = 0u; a < p.n_agents; a += 1u) {
        let i = base + a;
        if (!is_open(i)) { continue; }
        let c = n_valid(i);
        for (var s = 0u; s <= c; s += 1u) {
            let r = slot_row(i, base, s);
            if (s > 0u && r > j) { break; }  // neighbour lists ascend: no later slot is j
            if (r != j) { continue; }
            let ck = dscores[i * ks + s] * p.inv_sqrt_d;
            let cv = weights[i * ks + s];
            for (var u = 0u; u < nc; u += 1u) {
                let d = g + u * groups();
                gk[u] += ck * q[i * D + d];
                gv[u] += cv * dh(i, d);
            }
        }
    }
    for (var u = 0u; u < nc; u += 1u) {
        let d = j * D + g + u * groups();
        dq[d] = gq[u];
        dk[d] = gk[u];
        dv[d] = gv[u];
    }
}

