// Optimizer kernels, flat and elementwise over P words: parameters, gradients and Adam moments
// share one layout (crate::engine::ParamLayout), so one dispatch updates every tensor (the zero
// padding between tensors stays zero: g = 0, p = 0 ⇒ m, v, p stay 0).
//
// Bindings (shared by the entry points; polyak_update uses 1 and 3, binding 2 aliased):
//   1 src   f32 [P]  gradient g (adam_step) | source θ (polyak_update), read
//   2 norm  f32 [1]  global gradient norm from reduce::global_norm (adam_step with clipping), read
//   3 dst   f32 [P]  parameters p (adam_step) | target θ' (polyak_update), updated in place
//   4 m     f32 [P]  Adam first moment, updated in place
//   5 v     f32 [P]  Adam second moment, updated in place

struct Params {
    n: u32,              // P
    has_clip: u32,       // scale g by min(1, max_norm / (norm + 1e-6))
    max_norm: f32,
    weight_decay: f32,     // L2 added to the (clipped) gradient: g += wd·p
    one_minus_beta1: f32,  // scalars formed in f64 on the host and rounded once, as PyTorch
    beta2: f32,            // does (1 − 0.999 formed in f32 would be 1.3e-5 off)
    one_minus_beta2: f32,
    eps: f32,
    step_size: f32,        // lr / (1 − β1^t)
    bc2_sqrt: f32,         // √(1 − β2^t)
    tau: f32,              // polyak_update: τ
    one_minus_tau: f32,    //                1 − τ
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read> norm: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;
@group(0) @binding(4) var<storage, read_write> m: array<f32>;
@group(0) @binding(5) var<storage, read_write> v: array<f32>;

const WG: u32 = 256u;

// PyTorch Adam (torch.optim.Adam, non-amsgrad) after torch.nn.utils.clip_grad_norm_:
//   g  ← g · min(1, max_norm / (‖g‖ + 1e-6))          (when has_clip; ‖g‖ = norm[0])
//   g  ← g + wd · p                                   (weight_decay)
//   m  ← m + (1 − β1)·(g − m)                         (exp_avg.lerp_(g, 1 − β1))
//   v  ← β2·v + (1 − β2)·g·g
//   p  ← p − step_size · m / (√v / √(1 − β2^t) + eps) (= p − lr·m̂/(√v̂ + eps))
@compute @workgroup_size(256)
fn adam_step(@builtin(global_invocation_id) gid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.n) { return; }
    var g = src[i];
    if (p.has_clip != 0u) {
        g = g * min(1.0, p.max_norm / (norm[0] + 1e-6));
    }
    let w = dst[i];
    g = g + p.weight_decay * w;
    let mi = m[i] + p.one_minus_beta1 * (g - m[i]);
    let vi = p.beta2 * v[i] + p.one_minus_beta2 * g * g;
    m[i] = mi;
    v[i] = vi;
    dst[i] = w - p.step_size * (mi / (sqrt(vi) / p.bc2_sqrt + p.eps));
}

// Polyak soft update: θ' ← (1 − τ)·θ' + τ·θ.   src = θ [P], dst = θ' [P] (in place)
@compute @workgroup_size(256)
fn polyak_update(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.n) { return; }
    dst[i] = p.one_minus_tau * dst[i] + p.tau * src[i];
}
