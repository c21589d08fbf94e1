// Deterministic reductions: a fixed summation order, no atomics. x [R, C] is reduced over rows
// in two passes (the flat sums are the case C = 1, R = n):
//   pass 1  partial [NB, C]: partial[k, c] = Σ_{r in block k} f(x[r, c]), rows walked in order,
//           blocks of `block` rows (block = cpu::reduce::block_rows(R), a multiple of 256 near √R,
//           so neither pass walks more than ~√R values);
//   pass 2  out [C]: out[c] = g(Σ_k partial[k, c]), blocks walked in order.
// (When R fits one block, pass 1 writes `out` directly.) One invocation per (block, column),
// no workgroup memory, no barriers. The CPU twin (cpu::reduce) sums in exactly this order.
//
// Both bindings are raw 32-bit words so f32 and u32 entry points share them:
//   1 x    [R, C] words (f32 bits, or u32 counts for sum_rows_u32), read
//   2 out  [NB, C] or [C] words, written (=)

struct Params {
    rows: u32,      // R (rows of this pass's input)
    cols: u32,      // C
    block: u32,     // rows per block
    square: u32,    // f(v) = v² instead of v (sum_squares / global_norm, pass 1)
    sqrt_out: u32,  // g(s) = √s instead of s (global_norm, last pass)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<u32>;
@group(0) @binding(2) var<storage, read_write> out: array<u32>;

const WG: u32 = 64u;

// (block k, column c) of this invocation; k ≥ n_blocks() past the last one.
fn task(gid: vec3<u32>, nwg: vec3<u32>) -> vec2<u32> {
    let t = gid.x + gid.y * nwg.x * WG;
    return vec2<u32>(t / p.cols, t % p.cols);
}

fn n_blocks() -> u32 {
    return max(1u, (p.rows + p.block - 1u) / p.block);
}

// partial[k, c] = g(Σ_{r in block k} f(x[r, c]))   x [R, C] f32 → out [NB, C] f32
@compute @workgroup_size(64)
fn sum_rows(@builtin(global_invocation_id) gid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let kc = task(gid, nwg);
    let k = kc.x;
    let c = kc.y;
    if (k >= n_blocks()) { return; }
    let r0 = k * p.block;
    let r1 = min(p.rows, r0 + p.block);
    var s = 0.0;
    for (var r = r0; r < r1; r += 1u) {
        let v = bitcast<f32>(x[r * p.cols + c]);
        if (p.square != 0u) { s += v * v; } else { s += v; }
    }
    if (p.sqrt_out != 0u) { s = sqrt(s); }
    out[k * p.cols + c] = bitcast<u32>(s);
}

// True for ±Inf and NaN: the exponent bits are all ones (WGSL has no isnan/isinf).
fn nonfinite(bits: u32) -> bool {
    return (bits & 0x7f800000u) == 0x7f800000u;
}

// counts[k, c] = #{r in block k : x[r, c] is NaN or ±Inf}   x [R, C] f32 → out [NB, C] u32
@compute @workgroup_size(64)
fn count_nonfinite(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let kc = task(gid, nwg);
    let k = kc.x;
    let c = kc.y;
    if (k >= n_blocks()) { return; }
    let r0 = k * p.block;
    let r1 = min(p.rows, r0 + p.block);
    var n = 0u;
    for (var r = r0; r < r1; r += 1u) {
        n += select(0u, 1u, nonfinite(x[r * p.cols + c]));
    }
    out[k * p.cols + c] = n;
}

// out[k, c] = Σ_{r in block k} x[r, c]   x [R, C] u32 → out [NB, C] u32 (count_nonfinite pass 2)
@compute @workgroup_size(64)
fn sum_rows_u32(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let kc = task(gid, nwg);
    let k = kc.x;
    let c = kc.y;
    if (k >= n_blocks()) { return; }
    let r0 = k * p.block;
    let r1 = min(p.rows, r0 + p.block);
    var n = 0u;
    for (var r = r0; r < r1; r += 1u) { n += x[r * p.cols + c]; }
    out[k * p.cols + c] = n;
}
