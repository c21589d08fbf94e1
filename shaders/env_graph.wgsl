// Communication graph (DESIGN §5) and cost counters; CPU twin and full definition in
// src/env/graph.rs (read its module docs for the range semantics and why dist2 is written so).
//
//   graph_build      one invocation per env e < E:
//                    pos [E, N, 2], active [E, N] → n1_idx [E·N, K], n1_count [E·N],
//                    n2_idx [E·N, K], n2_count [E·N] (written; K = N − 1, padding 0xFFFFFFFF)
//   cost_accumulate  one invocation per env e < E: adds the env's integer counts from
//                    n1_count, n2_count [E·N], z [E·N] (open iff > 0.5), active [E·N] into
//                    acc [12] (u64 counters as (lo, hi) u32 pairs: Σ|N1|, Σ_{z=1}|N2|, Σ|N2|,
//                    #opened, #active, #steps) with integer atomics (order-independent, exact)
//
// Both entry points declare the same eight bindings; each launcher passes all of them.

struct Params {
    e: u32,
    n: u32,
    k: u32,
    // 0: nobody, 1: within r2, 2: everybody
    mode: u32,
    r2: f32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pos: array<f32>;
@group(0) @binding(2) var<storage, read> act_mask: array<u32>;
@group(0) @binding(3) var<storage, read> z: array<f32>;
@group(0) @binding(4) var<storage, read_write> n1_idx: array<u32>;
@group(0) @binding(5) var<storage, read_write> n1_count: array<u32>;
@group(0) @binding(6) var<storage, read_write> n2_idx: array<u32>;
@group(0) @binding(7) var<storage, read_write> n2_count: array<u32>;
@group(0) @binding(8) var<storage, read_write> acc: array<atomic<u32>>;

const WG: u32 = 64u;
const PAD: u32 = 0xFFFFFFFFu;
const MAXN: u32 = 32u;

// d² with exact products: hi = d with its low 12 mantissa bits cleared, lo = d − hi (exact);
// d² = hi·hi + ((hi + hi)·lo + lo·lo). Each product has ≤ 24 significant bits, so FMA
// contraction cannot change the result. Same expression order as graph::dist2.
fn sq_split(d: f32) -> f32 {
    let hi = bitcast<f32>(bitcast<u32>(d) & 0xFFFFF000u);
    let lo = d - hi;
    return hi * hi + ((hi + hi) * lo + lo * lo);
}

fn dist2(dx: f32, dy: f32) -> f32 {
    return sq_split(dx) + sq_split(dy);
}

fn write_list(m0: u32, row: u32, two_hop: bool) -> u32 {
    var m = m0;
    var c = 0u;
    let base = row * p.k;
    loop {
        if (m == 0u) { break; }
        let j = firstTrailingBit(m);
        if (two_hop) { n2_idx[base + c] = j; } else { n1_idx[base + c] = j; }
        c += 1u;
        m = m & (m - 1u);
    }
    for (var s = c; s < p.k; s += 1u) {
        if (two_hop) { n2_idx[base + s] = PAD; } else { n1_idx[base + s] = PAD; }
    }
    return c;
}

@compute @workgroup_size(64)
fn graph_build(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * WG;
    if (e >= p.e) { return; }
    let n = p.n;
    let r0 = e * n;
    var adj: array<u32, 32>;
    for (var i = 0u; i < n; i += 1u) { adj[i] = 0u; }
    if (p.mode != 0u) {
        for (var i = 0u; i < n; i += 1u) {
            if (act_mask[r0 + i] == 0u) { continue; }
            let xi = pos[2u * (r0 + i)];
            let yi = pos[2u * (r0 + i) + 1u];
            for (var j = i + 1u; j < n; j += 1u) {
                if (act_mask[r0 + j] == 0u) { continue; }
                var link = p.mode == 2u;
                if (p.mode == 1u) {
                    link = dist2(xi - pos[2u * (r0 + j)], yi - pos[2u * (r0 + j) + 1u]) <= p.r2;
                }
                let l = select(0u, 1u, link);
                adj[i] = adj[i] | (l << j);
                adj[j] = adj[j] | (l << i);
            }
        }
    }
    for (var i = 0u; i < n; i += 1u) {
        // Two-hop: (∪_{j ∈ N1(i)} N1(j)) \ N1(i) \ {i}
        var m = adj[i];
        var reach = 0u;
        loop {
            if (m == 0u) { break; }
            reach = reach | adj[firstTrailingBit(m)];
            m = m & (m - 1u);
        }
        let two = reach & ~adj[i] & ~(1u << i);
        n1_count[r0 + i] = write_list(adj[i], r0 + i, false);
        n2_count[r0 + i] = write_list(two, r0 + i, true);
    }
}

// acc[w] += v as a u64 (lo at w, hi at w + 1): a thread whose add wraps lo carries into hi.
fn add64(w: u32, v: u32) {
    let old = atomicAdd(&acc[w], v);
    if (old + v < old) {
        atomicAdd(&acc[w + 1u], 1u);
    }
}

@compute @workgroup_size(64)
fn cost_accumulate(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * WG;
    if (e >= p.e) { return; }
    var s_n1 = 0u;
    var s_open = 0u;
    var s_all = 0u;
    var s_opened = 0u;
    var s_act = 0u;
    for (var i = 0u; i < p.n; i += 1u) {
        let r = e * p.n + i;
        let act = select(0u, 1u, act_mask[r] != 0u);
        let open = act * select(0u, 1u, z[r] > 0.5);
        s_n1 += n1_count[r];
        s_all += n2_count[r];
        s_open += open * n2_count[r];
        s_opened += open;
        s_act += act;
    }
    add64(0u, s_n1);
    add64(2u, s_open);
    add64(4u, s_all);
    add64(6u, s_opened);
    add64(8u, s_act);
    if (e == 0u) {
        add64(10u, 1u);
    }
}
