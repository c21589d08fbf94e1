// GRU cell, PyTorch GRUCell equations (DESIGN §2), the elementwise half. The two matmuls
//   gi [B, 3D] = x [B, I] · W_ihᵀ + b_ih        gh [B, 3D] = h [B, D] · W_hhᵀ + b_hh
// run in the linear family (shaders/linear.wgsl); gate blocks in each row are r | z | n.
//
//   r  = σ(gi_r + gh_r)
//   z  = σ(gi_z + gh_z)
//   n  = tanh(gi_n + r ⊙ gh_n)            (reset gate applied to W_hn h + b_hn)
//   h' = (1 − z) ⊙ n + z ⊙ h
//
// Saved layout for the backward: saved [B, 4D], each row r | z | n | gh_n.
// One invocation per (row, channel); no shared memory, no barriers.
//
// Both entry points share one binding list (same numbers and types), used as:
//              in0 (1)   in1 (2)   in2 (3)   out0 (4)   out1 (5)   out2 (6)
//   forward    gi        gh        h         h_out      saved      —
//   backward   saved     h         dh_out    dgi        dgh        dh

struct Params {
    rows: u32,  // B
    d: u32,     // D
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> in0: array<f32>;
@group(0) @binding(2) var<storage, read> in1: array<f32>;
@group(0) @binding(3) var<storage, read> in2: array<f32>;
@group(0) @binding(4) var<storage, read_write> out0: array<f32>;
@group(0) @binding(5) var<storage, read_write> out1: array<f32>;
@group(0) @binding(6) var<storage, read_write> out2: array<f32>;

const WG: u32 = 64u;

fn sigmoid(v: f32) -> f32 {
    return 1.0 / (1.0 + exp(-v));
}

// tanh(±15) is ±1 in f32; the clamp keeps implementations that form tanh from exp(2v) finite.
fn tanh_safe(v: f32) -> f32 {
    return tanh(clamp(v, -15.0, 15.0));
}

// gi [B, 3D], gh [B, 3D], h [B, D] → h_out [B, D] (written), saved [B, 4D] = r|z|n|gh_n (written).
@compute @workgroup_size(64)
fn gru_cell_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    let d = p.d;
    if (i >= p.rows * d) { return; }
    let row = i / d;
    let j = i % d;
    let g3 = row * 3u * d;
    let gh_n = in1[g3 + 2u * d + j];
    let r = sigmoid(in0[g3 + j] + in1[g3 + j]);
    let z = sigmoid(in0[g3 + d + j] + in1[g3 + d + j]);
    let n = tanh_safe(in0[g3 + 2u * d + j] + r * gh_n);
    let h = in2[i];
    out0[i] = (1.0 - z) * n + z * h;
    let s = row * 4u * d;
    out1[s + j] = r;
    out1[s + d + j] = z;
    out1[s + 2u * d + j] = n;
    out1[s + 3u * d + j] = gh_n;
}

// Backward of the cell. Forward lines inverted:
//   h' = (1 − z) ⊙ n + z ⊙ h   →  dn = dh'(1 − z),  dz = dh'(h − n),  dh = dh' z
//   n  = tanh(gi_n + r ⊙ gh_n) →  da_n = dn(1 − n²);  dgi_n = da_n;  dgh_n = da_n r;  dr = da_n gh_n
//   z  = σ(gi_z + gh_z)        →  dgi_z = dgh_z = dz z(1 − z)
//   r  = σ(gi_r + gh_r)        →  dgi_r = dgh_r = dr r(1 − r)
// saved [B, 4D], h [B, D], dh_out [B, D] → dgi [B, 3D], dgh [B, 3D], dh [B, D] (the direct term
// dh' z only; the path through gh is added by the dW_hh matmul). All written.
@compute @workgroup_size(64)
fn gru_cell_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                     @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    let d = p.d;
    if (i >= p.rows * d) { return; }
    let row = i / d;
    let j = i % d;
    let s = row * 4u * d;
    let r = in0[s + j];
    let z = in0[s + d + j];
    let n = in0[s + 2u * d + j];
    let gh_n = in0[s + 3u * d + j];
    let h = in1[i];
    let dho = in2[i];
    let dn = dho * (1.0 - z);
    let dz = dho * (h - n);
    let da_n = dn * (1.0 - n * n);
    let dr = da_n * gh_n;
    let da_r = dr * r * (1.0 - r);
    let da_z = dz * z * (1.0 - z);
    let g3 = row * 3u * d;
    out0[g3 + j] = da_r;
    out0[g3 + d + j] = da_z;
    out0[g3 + 2u * d + j] = da_n;
    out1[g3 + j] = da_r;
    out1[g3 + d + j] = da_z;
    out1[g3 + 2u * d + j] = da_n * r;
    out2[i] = dho * z;
}
