// Linear layers as one strided matmul family (PyTorch convention: W is [out, in], y = x Wᵀ + b).
//
//   C[m, n] = beta * C[m, n] + Σ_k A[m, k] · B[k, n]  (+ bias[n] when has_bias)
//
// with A and B addressed through strides, so one kernel serves
//   forward   y [R,O]  = x [R,I] · Wᵀ        A = x  (I, 1), B = W  (1, I)   beta 0, bias b
//   dX        dx [R,I] = dy [R,O] · W        A = dy (O, 1), B = W  (I, 1)   beta 0 (written)
//   dW        dW [O,I] += dyᵀ [O,R] · x      A = dy (1, O), B = x  (I, 1)   beta 1 (accumulated)
// and `linear_bias_backward` does db[O] += Σ_r dy[r, O] (accumulated).
//
// Two variants of the matmul:
//   matmul_reg  — register tiling: each invocation owns a TM×TN tile of C (4×4) and walks k with
//                 scalar loads; no barriers. Fast on llvmpipe (CI), where barriers are costly.
//   matmul_smem — shared-memory tiling: a 64×64 tile per workgroup of 16×16 invocations, 4×4
//                 outputs each, 16-deep k slabs staged in workgroup memory. For discrete GPUs.
// Both guard every load and store, so any M, N, K (including 1) are valid.

struct Params {
    m: u32, n: u32, k: u32,
    sam: u32, sak: u32,     // A strides (m, k)
    sbk: u32, sbn: u32,     // B strides (k, n)
    beta: f32,              // 0: C is written; 1: C is accumulated into
    has_bias: u32,
    tiles_n: u32,           // tiles along n (matmul_reg)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

const TM: u32 = 4u;
const TN: u32 = 4u;

fn load_a(m: u32, k: u32) -> f32 {
    if (m < p.m && k < p.k) { return a[m * p.sam + k * p.sak]; }
    return 0.0;
}
fn load_b(k: u32, n: u32) -> f32 {
    if (k < p.k && n < p.n) { return b[k * p.sbk + n * p.sbn]; }
    return 0.0;
}
fn store_c(m: u32, n: u32, v: f32) {
    if (m < p.m && n < p.n) {
        var out = v;
        if (p.has_bias != 0u) { out += bias[n]; }
        let idx = m * p.n + n;
        if (p.beta != 0.0) { out += p.beta * c[idx]; }
        c[idx] = out;
    }
}

@compute @workgroup_size(64)
fn matmul_reg(@builtin(global_invocation_id) gid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let tiles_m = (p.m + TM - 1u) / TM;
    if (t >= tiles_m * p.tiles_n) { return; }
    let m0 = (t / p.tiles_n) * TM;
    let n0 = (t % p.tiles_n) * TN;
    var acc: array<array<f32, 4>, 4>;
    for (var kk = 0u; kk < p.k; kk += 1u) {
        var av: array<f32, 4>;
        var bv: array<f32, 4>;
        for (var i = 0u; i < TM; i += 1u) { av[i] = load_a(m0 + i, kk); }
        for (var j = 0u; j < TN; j += 1u) { bv[j] = load_b(kk, n0 + j); }
        for (var i = 0u; i < TM; i += 1u) {
            for (var j = 0u; j < TN; j += 1u) {
                acc[i][j] = fma(av[i], bv[j], acc[i][j]);
            }
        }
    }
    for (var i = 0u; i < TM; i += 1u) {
        for (var j = 0u; j < TN; j += 1u) { store_c(m0 + i, n0 + j, acc[i][j]); }
    }
}

const BT: u32 = 64u;   // C tile edge per workgroup
const BK: u32 = 16u;   // k slab depth
var<workgroup> sa: array<f32, 1024>;   // BT × BK
var<workgroup> sb: array<f32, 1024>;   // BK × BT

@compute @workgroup_size(16, 16)
fn matmul_smem(@builtin(local_invocation_id) lid: vec3<u32>,
               @builtin(workgroup_id) wid: vec3<u32>) {
    let m_base = wid.y * BT;
    let n_base = wid.x * BT;
    let lin = lid.y * 16u + lid.x;
    var acc: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k; k0 += BK) {
        // 256 invocations stage 1024 values of each slab: 4 apiece.
        for (var s = 0u; s < 4u; s += 1u) {
            let e = lin + s * 256u;
            let row = e / BK;
            let kk = e % BK;
            sa[e] = load_a(m_base + row, k0 + kk);
            let kb = e / BT;
            let col = e % BT;
            sb[e] = load_b(k0 + kb, n_base + col);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk += 1u) {
            var av: array<f32, 4>;
            var bv: array<f32, 4>;
            for (var i = 0u; i < 4u; i += 1u) { av[i] = sa[(lid.y + 16u * i) * BK + kk]; }
            for (var j = 0u; j < 4u; j += 1u) { bv[j] = sb[kk * BT + lid.x + 16u * j]; }
            for (var i = 0u; i < 4u; i += 1u) {
                for (var j = 0u; j < 4u; j += 1u) { acc[i][j] = fma(av[i], bv[j], acc[i][j]); }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i += 1u) {
        for (var j = 0u; j < 4u; j += 1u) {
            store_c(m_base + lid.y + 16u * i, n_base + lid.x + 16u * j, acc[i][j]);
        }
    }
}

// db[o] += Σ_r dy[r, o]   — dy [R, O] is binding `a`, db [O] is `c`; p.m = R, p.n = O.
// One invocation per output column; rows walked in order (deterministic, no atomics).
@compute @workgroup_size(64)
fn linear_bias_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                        @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = gid.x + gid.y * nwg.x * 64u;
    if (o >= p.n) { return; }
    var s = 0.0;
    for (var r = 0u; r < p.m; r += 1u) { s += a[r * p.n + o]; }
    c[o] = c[o] + s;
}
