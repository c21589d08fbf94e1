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
//   matmul_reg4 — the same 4×4 register tile with vec4 loads (16 FMAs per 8 loads become 64):
//                 for operands whose contiguous dimension and strides are multiples of 4; edge
//                 tiles and the k tail fall back to guarded scalar loads.
//   matmul_smem — shared-memory tiling: a 64×64 tile per workgroup of 16×16 invocations, 4×4
//                 outputs each, 16-deep k slabs staged in workgroup memory. For discrete GPUs.
// Both guard every load and store, so any M, N, K (including 1) are valid.

struct Params {
    m: u32, n: u32, k: u32,
    sam: u32, sak: u32,     // A strides (m, k)
    sbk: u32, sbn: u32,     // B strides (k, n)
    beta: f32,              // 0: C is written; 1: C is accumulated into
    has_bias: u32,
    tiles_n: u32,           // tiles along n (matmul_reg, matmul_reg4)
    a_kc: u32,              // matmul_reg4: 1 = A contiguous along k (sak = 1), 0 = along m (sam = 1)
    b_kc: u32,              // matmul_reg4: 1 = B contiguous along k (sbk = 1), 0 = along n (sbn = 1)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
// vec4 views of the same A and B buffers (matmul_reg4 only).
@group(0) @binding(5) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> b4: array<vec4<f32>>;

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

@compute @workgroup_size(64)
fn matmul_reg4(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let tiles_m = (p.m + TM - 1u) / TM;
    if (t >= tiles_m * p.tiles_n) { return; }
    let m0 = (t / p.tiles_n) * TM;
    let n0 = (t % p.tiles_n) * TN;
    // acc[i] holds C[m0 + i, n0 .. n0 + 4].
    var acc: array<vec4<f32>, 4>;
    var k0 = 0u;
    if (m0 + TM <= p.m && n0 + TN <= p.n) {
        for (; k0 + 4u <= p.k; k0 += 4u) {
            // acol[kk] = A[m0 .. m0+4, k0+kk];  brow[kk] = B[k0+kk, n0 .. n0+4].
            var acol: array<vec4<f32>, 4>;
            var brow: array<vec4<f32>, 4>;
            if (p.a_kc != 0u) {
                let at = transpose(mat4x4<f32>(
                    a4[(m0 * p.sam + k0) / 4u], a4[((m0 + 1u) * p.sam + k0) / 4u],
                    a4[((m0 + 2u) * p.sam + k0) / 4u], a4[((m0 + 3u) * p.sam + k0) / 4u]));
                acol[0] = at[0]; acol[1] = at[1]; acol[2] = at[2]; acol[3] = at[3];
            } else {
                for (var kk = 0u; kk < 4u; kk += 1u) { acol[kk] = a4[(m0 + (k0 + kk) * p.sak) / 4u]; }
            }
            if (p.b_kc != 0u) {
                let bt = transpose(mat4x4<f32>(
                    b4[(n0 * p.sbn + k0) / 4u], b4[((n0 + 1u) * p.sbn + k0) / 4u],
                    b4[((n0 + 2u) * p.sbn + k0) / 4u], b4[((n0 + 3u) * p.sbn + k0) / 4u]));
                brow[0] = bt[0]; brow[1] = bt[1]; brow[2] = bt[2]; brow[3] = bt[3];
            } else {
                for (var kk = 0u; kk < 4u; kk += 1u) { brow[kk] = b4[((k0 + kk) * p.sbk + n0) / 4u]; }
            }
            for (var kk = 0u; kk < 4u; kk += 1u) {
                acc[0] = fma(vec4<f32>(acol[kk].x), brow[kk], acc[0]);
                acc[1] = fma(vec4<f32>(acol[kk].y), brow[kk], acc[1]);
                acc[2] = fma(vec4<f32>(acol[kk].z), brow[kk], acc[2]);
                acc[3] = fma(vec4<f32>(acol[kk].w), brow[kk], acc[3]);
            }
        }
    }
    // Edge tiles and the k tail: guarded scalar loads.
    for (var kk = k0; kk < p.k; kk += 1u) {
        let bv = vec4<f32>(load_b(kk, n0), load_b(kk, n0 + 1u), load_b(kk, n0 + 2u), load_b(kk, n0 + 3u));
        for (var i = 0u; i < TM; i += 1u) { acc[i] = fma(vec4<f32>(load_a(m0 + i, kk)), bv, acc[i]); }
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

// ---------------------------------------------------------------------------------------------
// Row-masked forward without bias (CPU twin: `cpu::linear::forward_rows`):
//   y[r, :] = x[r, :] · Wᵀ  where mask[r] ≠ 0; the other rows of y are not touched (the launcher
//   clears y first, so they read 0).
// For a layer whose masked-out rows nobody reads (round two's q/k/v under the learned gate): the
// cost follows the kept rows. `linear_rows_compact` lists the kept rows in rows_idx[0 .. count)
// (one atomic per kept row, so in any order: a row's result does not depend on where it is
// listed); `matmul_rows` runs matmul_reg4's 4×4 register tile over the listed rows only, k in the
// same order, so a kept row equals the dense forward's row bit for bit. The grid covers every row;
// tiles past the count return at once.
//   p.m = R (rows), p.n = O, p.k = I, p.tiles_n = ⌈O/4⌉; a = x [R, I], b = W [O, I], c = y [R, O];
//   p.a_kc = 1 when I % 4 == 0 and both views start on 16 bytes (vec4 loads along k).
@group(0) @binding(7) var<storage, read> rows_mask: array<f32>;
@group(0) @binding(8) var<storage, read_write> rows_idx: array<u32>;
@group(0) @binding(9) var<storage, read_write> rows_count: array<atomic<u32>>;

@compute @workgroup_size(64)
fn linear_rows_compact(@builtin(global_invocation_id) gid: vec3<u32>,
                       @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = gid.x + gid.y * nwg.x * 64u;
    if (r >= p.m) { return; }
    if (rows_mask[r] != 0.0) {
        let s = atomicAdd(&rows_count[0], 1u);
        rows_idx[s] = r;
    }
}

@compute @workgroup_size(64)
fn matmul_rows(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = gid.x + gid.y * nwg.x * 64u;
    let count = atomicLoad(&rows_count[0]);
    let tiles_m = (count + TM - 1u) / TM;
    if (t >= tiles_m * p.tiles_n) { return; }
    let i0 = (t / p.tiles_n) * TM;
    let n0 = (t % p.tiles_n) * TN;
    // The tile's rows of x and y; slots past the count read row 0 (always valid) and store nothing.
    var rr: array<u32, 4>;
    for (var i = 0u; i < TM; i += 1u) {
        rr[i] = 0u;
        if (i0 + i < count) { rr[i] = rows_idx[i0 + i]; }
    }
    var acc: array<vec4<f32>, 4>;
    var k0 = 0u;
    if (p.a_kc != 0u && n0 + TN <= p.n) {
        for (; k0 + 4u <= p.k; k0 += 4u) {
            let at = transpose(mat4x4<f32>(
                a4[(rr[0] * p.k + k0) / 4u], a4[(rr[1] * p.k + k0) / 4u],
                a4[(rr[2] * p.k + k0) / 4u], a4[(rr[3] * p.k + k0) / 4u]));
            let bt = transpose(mat4x4<f32>(
                b4[(n0 * p.k + k0) / 4u], b4[((n0 + 1u) * p.k + k0) / 4u],
                b4[((n0 + 2u) * p.k + k0) / 4u], b4[((n0 + 3u) * p.k + k0) / 4u]));
            for (var kk = 0u; kk < 4u; kk += 1u) {
                acc[0] = fma(vec4<f32>(at[kk].x), bt[kk], acc[0]);
                acc[1] = fma(vec4<f32>(at[kk].y), bt[kk], acc[1]);
                acc[2] = fma(vec4<f32>(at[kk].z), bt[kk], acc[2]);
                acc[3] = fma(vec4<f32>(at[kk].w), bt[kk], acc[3]);
            }
        }
    }
    // Edge tiles (n past O), unaligned widths and the k tail: guarded scalar loads.
    for (var kk = k0; kk < p.k; kk += 1u) {
        var bv: vec4<f32>;
        for (var j = 0u; j < TN; j += 1u) {
            if (n0 + j < p.n) { bv[j] = b[(n0 + j) * p.k + kk]; }
        }
        for (var i = 0u; i < TM; i += 1u) { acc[i] = fma(vec4<f32>(a[rr[i] * p.k + kk]), bv, acc[i]); }
    }
    for (var i = 0u; i < TM; i += 1u) {
        if (i0 + i < count) {
            for (var j = 0u; j < TN; j += 1u) {
                if (n0 + j < p.n) { c[rr[i] * p.n + n0 + j] = acc[i][j]; }
            }
        }
    }
}
