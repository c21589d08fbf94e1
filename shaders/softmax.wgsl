// Softmax family over rows [B, U] (B = E·N agent rows, U actions; any U ≥ 1, 2–9 in practice),
// one invocation per row, columns walked in order (deterministic); CPU twin src/cpu/softmax.rs.
// shaders/lib/rng.wgsl is prepended (categorical_sample draws from it).
//
//   softmax_forward       a = x [B,U]               → out = y [B,U] = e^(x−m) / Σ e^(x−m), m = max x
//   log_softmax_forward   a = x [B,U]               → out = y [B,U] = x − m − log Σ e^(x−m)
//   softmax_backward      a = y [B,U], b = dy [B,U] → out = dx [B,U] = y ⊙ (dy − Σ dy⊙y)
//   log_softmax_backward  a = y [B,U], b = dy [B,U] → out = dx [B,U] = dy − e^y · Σ dy
//   entropy_forward       a = x [B,U]               → out = H [B] = −Σ p log p, p = softmax(x)
//   entropy_backward      a = x [B,U], b = dH [B]   → out = dx [B,U] = −dH · p ⊙ (log p + H)
//   categorical_weights   a = x [B,U]               → out_u = w [B,U] (u32, the sampler's weights)
//   categorical_sample    a = x [B,U]               → out_u = action [B] (u32)
// Gradients are written (=). The sampler's exact rule is documented in src/cpu/softmax.rs
// (`categorical_sample`) and implemented here in integer arithmetic, so both backends choose
// the same action.

struct Params {
    rows: u32,
    u: u32,
    ctr: u32,
    _pad: u32,
    key0: u32, key1: u32, key2: u32, key3: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
// The u32 output of the categorical entry points (they use no f32 output).
@group(0) @binding(3) var<storage, read_write> out_u: array<u32>;

const WG: u32 = 64u;

fn row_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

fn row_max(base: u32) -> f32 {
    var m = a[base];
    for (var j = 1u; j < p.u; j += 1u) { m = max(m, a[base + j]); }
    return m;
}

// Σ_j e^(a[base + j] − m).
fn row_sum_exp(base: u32, m: f32) -> f32 {
    var s = 0.0;
    for (var j = 0u; j < p.u; j += 1u) { s += exp(a[base + j] - m); }
    return s;
}

@compute @workgroup_size(64)
fn softmax_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    let m = row_max(base);
    let s = row_sum_exp(base, m);
    for (var j = 0u; j < p.u; j += 1u) { out[base + j] = exp(a[base + j] - m) / s; }
}

@compute @workgroup_size(64)
fn log_softmax_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                       @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    let m = row_max(base);
    let lse = log(row_sum_exp(base, m));
    for (var j = 0u; j < p.u; j += 1u) { out[base + j] = a[base + j] - m - lse; }
}

// Inverts `y = e^(x−m) / Σ e^(x−m)`: dx_j = y_j (dy_j − Σ_k dy_k y_k).
@compute @workgroup_size(64)
fn softmax_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    var d = 0.0;
    for (var j = 0u; j < p.u; j += 1u) { d += b[base + j] * a[base + j]; }
    for (var j = 0u; j < p.u; j += 1u) { out[base + j] = a[base + j] * (b[base + j] - d); }
}

// Inverts `y = x − m − log Σ e^(x−m)`: dx_j = dy_j − e^(y_j) Σ_k dy_k.
@compute @workgroup_size(64)
fn log_softmax_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                        @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    var s = 0.0;
    for (var j = 0u; j < p.u; j += 1u) { s += b[base + j]; }
    for (var j = 0u; j < p.u; j += 1u) { out[base + j] = b[base + j] - exp(a[base + j]) * s; }
}

// H = −Σ_j p_j log p_j with log p_j = x_j − m − lse (stable for any logits).
fn row_entropy(base: u32, m: f32, lse: f32) -> f32 {
    var h = 0.0;
    for (var j = 0u; j < p.u; j += 1u) {
        let lp = a[base + j] - m - lse;
        h -= exp(lp) * lp;
    }
    return h;
}

@compute @workgroup_size(64)
fn entropy_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    let m = row_max(base);
    let lse = log(row_sum_exp(base, m));
    out[row] = row_entropy(base, m, lse);
}

// Inverts `H = −Σ p log p, p = softmax(x)`: ∂H/∂x_j = −p_j (log p_j + H); times dH[row].
@compute @workgroup_size(64)
fn entropy_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    let m = row_max(base);
    let lse = log(row_sum_exp(base, m));
    let h = row_entropy(base, m, lse);
    let dh = b[row];
    for (var j = 0u; j < p.u; j += 1u) {
        let lp = a[base + j] - m - lse;
        out[base + j] = -dh * exp(lp) * (lp + h);
    }
}

// ---------------------------------------------------------------- categorical sampling (integer)

// 32×32 → 64-bit product as (lo, hi), from 16-bit halves.
fn mul_wide(x: u32, y: u32) -> vec2<u32> {
    let x0 = x & 0xFFFFu;
    let x1 = x >> 16u;
    let y0 = y & 0xFFFFu;
    let y1 = y >> 16u;
    let p00 = x0 * y0;
    let p01 = x0 * y1;
    let p10 = x1 * y0;
    let p11 = x1 * y1;
    let mid = (p00 >> 16u) + (p01 & 0xFFFFu) + (p10 & 0xFFFFu);
    let lo = (p00 & 0xFFFFu) | (mid << 16u);
    let hi = p11 + (p01 >> 16u) + (p10 >> 16u) + (mid >> 16u);
    return vec2<u32>(lo, hi);
}

// round(2^31 · 2^(−2^i / 65536)), i = 0..15 (same table in src/cpu/softmax.rs).
const EXP2_Q31 = array<u32, 16>(
    2147460935u, 2147438222u, 2147392798u, 2147301951u,
    2147120270u, 2146756953u, 2146030505u, 2144578345u,
    2141676973u, 2135885998u, 2124350982u, 2101467502u,
    2056437387u, 1969251188u, 1805811301u, 1518500250u,
);
// f32(log2(e) · 2^16), exactly representable.
const LOG2E_Q16: f32 = 94548.4609375;
// Weights below 2^-25 of the row's largest are zero.
const CAT_LIMIT: f32 = 1638400.0;   // 25 · 2^16

// The sampler's weight of a logit d = x_j − max_j x ≤ 0: ≈ 2^24 · e^d as an integer.
fn cat_weight(d: f32) -> u32 {
    let t = max(d * LOG2E_Q16, -CAT_LIMIT);     // log2 of the weight, in 2^-16 units, ≤ 0
    let q = u32(-t);                             // truncated toward zero
    let n = q >> 16u;                            // integer part, 0..25
    let f = q & 0xFFFFu;                         // fraction, in 2^-16 units
    var acc = 0x80000000u;                       // 1.0 in Q31
    for (var i = 0u; i < 16u; i += 1u) {
        if (((f >> i) & 1u) != 0u) {
            let w = mul_wide(acc, EXP2_Q31[i]);
            acc = (w.y << 1u) | (w.x >> 31u);    // (acc · c) >> 31
        }
    }
    return (acc >> 7u) >> n;                     // Q24, ≤ 2^24
}

@compute @workgroup_size(64)
fn categorical_weights(@builtin(global_invocation_id) gid: vec3<u32>,
                       @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    let m = row_max(base);
    for (var j = 0u; j < p.u; j += 1u) { out_u[base + j] = cat_weight(a[base + j] - m); }
}

@compute @workgroup_size(64)
fn categorical_sample(@builtin(global_invocation_id) gid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = row_index(gid, nwg);
    if (row >= p.rows) { return; }
    let base = row * p.u;
    let m = row_max(base);
    var total = 0u;
    for (var j = 0u; j < p.u; j += 1u) { total += cat_weight(a[base + j] - m); }
    // u = k · 2^-24 = rng_uniform(key with a = row, ctr); threshold T = floor(u · total).
    let k = rng_u32(vec4<u32>(p.key0, p.key1, row, p.key3), p.ctr) >> 8u;
    let prod = mul_wide(k, total);
    let thr = (prod.y << 8u) | (prod.x >> 24u);
    var cum = 0u;
    var action = p.u - 1u;
    for (var j = 0u; j < p.u; j += 1u) {
        cum += cat_weight(a[base + j] - m);
        if (cum > thr) {
            action = j;
            break;
        }
    }
    out_u[row] = action;
}
