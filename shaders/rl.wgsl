// Kernels of the training algorithms (DESIGN §2, §4); CPU twin in src/cpu/rl.rs. No gradients.
//
//   gather_rows         src [S, C] words, idx [M] u32 → dst [M, C] words: dst row m = src row
//                       idx[m]. One invocation per dst element. The launcher may cut src into
//                       row pieces [row0, row0 + src_rows) that each fit one binding; a dst row
//                       is written by the piece holding its index, and left unwritten when no
//                       piece does (an index ≥ S: the CPU backend panics on it instead).
//                       Words are copied as u32, so f32 and u32 data gather bit-exactly.
//   controller_label    a1, a2 [B, U] → label [B] = Σ_u (a1 − a2)² > t² ? 1 : 0 (u ascending;
//                       t² rounded once on the host, like the CPU's). One invocation per row.
//   discounted_returns  r, cont [T, B] (time-major) → g [T, B]: g[T−1] = r[T−1],
//                       g[t] = r[t] + γ·cont[t+1]·g[t+1]. One invocation per row, t backwards.
//
// Each entry point uses its own three storage variables (bindings 1–3 read, read, read_write);
// only one set is statically used per entry, so sharing binding numbers is allowed.

struct Params {
    // gather_rows: M (rows of this dispatch), C, rows in this src piece, the piece's first row.
    // controller_label: B, U. discounted_returns: B, T.
    rows: u32,
    cols: u32,
    src_rows: u32,
    row0: u32,
    // discounted_returns: γ; controller_label: t².
    value: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;

@group(0) @binding(1) var<storage, read> g_src: array<u32>;
@group(0) @binding(2) var<storage, read> g_idx: array<u32>;
@group(0) @binding(3) var<storage, read_write> g_dst: array<u32>;

@group(0) @binding(1) var<storage, read> a1: array<f32>;
@group(0) @binding(2) var<storage, read> a2: array<f32>;
@group(0) @binding(3) var<storage, read_write> label: array<f32>;

@group(0) @binding(1) var<storage, read> rew: array<f32>;
@group(0) @binding(2) var<storage, read> cont: array<f32>;
@group(0) @binding(3) var<storage, read_write> ret: array<f32>;

const WG: u32 = 256u;

fn flat_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(256)
fn gather_rows(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.rows * p.cols) { return; }
    let m = i / p.cols;
    let c = i % p.cols;
    let j = g_idx[m];
    // j − row0 wraps for j < row0, so one compare checks both ends of the piece.
    let local = j - p.row0;
    if (local >= p.src_rows) { return; }
    g_dst[i] = g_src[local * p.cols + c];
}

@compute @workgroup_size(256)
fn controller_label(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = flat_index(gid, nwg);
    if (r >= p.rows) { return; }
    var s = 0.0;
    for (var c = 0u; c < p.cols; c = c + 1u) {
        let d = a1[r * p.cols + c] - a2[r * p.cols + c];
        s = s + d * d;
    }
    label[r] = select(0.0, 1.0, s > p.value);
}

@compute @workgroup_size(256)
fn discounted_returns(@builtin(global_invocation_id) gid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = flat_index(gid, nwg);
    let rows = p.rows;
    let steps = p.cols;
    if (b >= rows || steps == 0u) { return; }
    let gamma = p.value;
    var t = steps - 1u;
    var acc = rew[t * rows + b];
    ret[t * rows + b] = acc;
    while (t > 0u) {
        t = t - 1u;
        let i = t * rows + b;
        acc = rew[i] + gamma * cont[i + rows] * acc;
        ret[i] = acc;
    }
}
