// Elementwise activations and feature-axis plumbing; CPU twin in src/cpu/activation.rs.
// Flat buffers of n elements (any length), one invocation per element, 1-D grid folded to 2-D.
//
// Activations, forward y = f(x) and backward from the saved output y (dx = dy · f'(y), written):
//   relu        y = max(x, 0)                  dx = dy · [y > 0]
//   leaky_relu  y = x > 0 ? x : 0.01·x         dx = dy · (y > 0 ? 1 : 0.01)
//   tanh        y = tanh(x)                    dx = dy · (1 − y²)
//   sigmoid     y = 1 / (1 + e^−x)             dx = dy · y · (1 − y)
// Bindings: forward (a = x, b = x (unused), out = y); backward (a = y, b = dy, out = dx).
//
// Plumbing on row-major [B, ·] tensors (B = E·N rows):
//   concat  a = src [B, cols] → out = dst [B, wide], columns [off, off + cols) written, the
//           others untouched;                                     n = B·cols
//   split   a = src [B, wide], columns [off, off + cols) → out = dst [B, cols],
//           written, or accumulated (dst +=) when `accumulate` ≠ 0 (a tensor with several
//           consumers sums their gradients);                      n = B·cols
//   add     out = y [n] += alpha · a = x [n]
//   mul     out = y [n] *= a = x [n]   (masks)
//   fill    fill_out = y [n] = value   (binding 1: it has no inputs)
//   cast_u32_f32  out = y [n] = f32(bits of a = x [n] read as u32)  (masks from u32 flags)
//   argmax_rows   out = a [B] u32 bits = argmax_j x [B, cols], ties to the lowest j   n = B
//   threshold   out = z [n] = (a = p [n]) > value ? 1 : 0   (the controller's hard gate; no gradient)
//   scale_rows  out = y [B, cols] = a = x [B, cols] ⊙ b = s [B] per row (written, or accumulated
//               with `accumulate`); its backward is itself: dx = dy ⊙ s.   n = B·cols

struct Params {
    n: u32,
    cols: u32,
    wide: u32,
    off: u32,
    accumulate: u32,
    alpha: f32,
    value: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(1) var<storage, read_write> fill_out: array<f32>;

const WG: u32 = 256u;
const LEAKY_SLOPE: f32 = 0.01;

fn flat_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// ---------------------------------------------------------------- forward: out = f(a)

@compute @workgroup_size(256)
fn relu_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let x = a[i];
    out[i] = select(0.0, x, x > 0.0);
}

@compute @workgroup_size(256)
fn leaky_relu_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                      @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let x = a[i];
    out[i] = select(LEAKY_SLOPE * x, x, x > 0.0);
}

@compute @workgroup_size(256)
fn tanh_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    // Some drivers evaluate tanh as sinh/cosh and return NaN once those overflow (|x| ≳ 89);
    // tanh(±15) is already ±1 in f32, so clamping changes no result.
    out[i] = tanh(clamp(a[i], -15.0, 15.0));
}

@compute @workgroup_size(256)
fn sigmoid_forward(@builtin(global_invocation_id) gid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    out[i] = 1.0 / (1.0 + exp(-a[i]));
}

// ---------------------------------------------------------------- backward: out = dx from y = a, dy = b

// Inverts `y = max(x, 0)`.
@compute @workgroup_size(256)
fn relu_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    out[i] = select(0.0, b[i], a[i] > 0.0);
}

// Inverts `y = x > 0 ? x : 0.01·x` (y > 0 exactly when x > 0).
@compute @workgroup_size(256)
fn leaky_relu_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                       @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let dy = b[i];
    out[i] = select(LEAKY_SLOPE * dy, dy, a[i] > 0.0);
}

// Inverts `y = tanh(x)`: dy/dx = 1 − y².
@compute @workgroup_size(256)
fn tanh_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let y = a[i];
    out[i] = b[i] * (1.0 - y * y);
}

// Inverts `y = 1 / (1 + e^−x)`: dy/dx = y·(1 − y).
@compute @workgroup_size(256)
fn sigmoid_backward(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let y = a[i];
    out[i] = b[i] * y * (1.0 - y);
}

// ---------------------------------------------------------------- plumbing

@compute @workgroup_size(256)
fn concat(@builtin(global_invocation_id) gid: vec3<u32>,
          @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let row = i / p.cols;
    let c = i % p.cols;
    out[row * p.wide + p.off + c] = a[i];
}

@compute @workgroup_size(256)
fn split(@builtin(global_invocation_id) gid: vec3<u32>,
         @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let row = i / p.cols;
    let c = i % p.cols;
    let v = a[row * p.wide + p.off + c];
    if (p.accumulate != 0u) {
        out[i] = out[i] + v;
    } else {
        out[i] = v;
    }
}

@compute @workgroup_size(256)
fn add(@builtin(global_invocation_id) gid: vec3<u32>,
       @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    out[i] = out[i] + p.alpha * a[i];
}

@compute @workgroup_size(256)
fn mul(@builtin(global_invocation_id) gid: vec3<u32>,
       @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    out[i] = out[i] * a[i];
}

@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    fill_out[i] = p.value;
}

@compute @workgroup_size(256)
fn threshold(@builtin(global_invocation_id) gid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    out[i] = select(0.0, 1.0, a[i] > p.value);
}

@compute @workgroup_size(256)
fn scale_rows(@builtin(global_invocation_id) gid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    let v = a[i] * b[i / p.cols];
    if (p.accumulate != 0u) {
        out[i] = out[i] + v;
    } else {
        out[i] = v;
    }
}

@compute @workgroup_size(256)
fn cast_u32_f32(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = flat_index(gid, nwg);
    if (i >= p.n) { return; }
    out[i] = f32(bitcast<u32>(a[i]));
}

@compute @workgroup_size(256)
fn argmax_rows(@builtin(global_invocation_id) gid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = flat_index(gid, nwg);
    if (row >= p.n) { return; }
    let base = row * p.cols;
    var best = a[base];
    var arg = 0u;
    for (var j = 1u; j < p.cols; j = j + 1u) {
        let v = a[base + j];
        if (v > best) {
            best = v;
            arg = j;
        }
    }
    out[row] = bitcast<f32>(arg);
}
