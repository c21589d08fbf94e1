//! Launchers for `shaders/optim.wgsl`: flat elementwise optimizer kernels over the whole
//! parameter / gradient / moment buffers (one [`crate::engine::ParamLayout`]). Twin: `cpu::optim`.
//!
//! A training step records, in one encoder: `zero_grad` → backward passes →
//! `gpu::reduce::global_norm(grad → norm)` → `adam_step(…, norm)`; the norm never leaves the device.

use super::{grid_for, r, rw, Gpu, GpuBuf};
pub use crate::cpu::optim::AdamConfig;

#[repr(C)]
#[derive(Clone, Copy, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    has_clip: u32,
    max_norm: f32,
    weight_decay: f32,
    one_minus_beta1: f32,
    beta2: f32,
    one_minus_beta2: f32,
    eps: f32,
    step_size: f32,
    bc2_sqrt: f32,
    tau: f32,
    one_minus_tau: f32,
}

const WG: u32 = 256;

/// One PyTorch Adam step at step count t (1-based) after global grad-norm clipping, in place on
/// p, m, v [P] (g [P] is read, not modified):
///   g ← g·min(1, max_norm/(norm[0] + 1e-6))   (when `cfg.max_norm` is set)
///   g ← g + wd·p
///   m ← m + (1 − β1)·(g − m);   v ← β2·v + (1 − β2)·g²
///   p ← p − lr/(1 − β1^t) · m / (√v/√(1 − β2^t) + eps)
/// `norm` [1] is the device buffer `gpu::reduce::global_norm` wrote (read only when clipping;
/// pass any buffer otherwise). A NaN norm gives min(1, NaN), whose value WGSL leaves to the
/// implementation: a non-finite gradient is caught by `reduce::count_nonfinite`, not here.
#[allow(clippy::too_many_arguments)]
pub fn adam_step(
    g: &Gpu,
    param: &GpuBuf,
    grad: &GpuBuf,
    m: &GpuBuf,
    v: &GpuBuf,
    norm: &GpuBuf,
    t: u32,
    cfg: &AdamConfig,
) {
    let n = param.len();
    assert!(
        grad.len() == n && m.len() == n && v.len() == n,
        "optim::adam_step: param, grad, m, v hold {}, {}, {}, {} words (must be equal)",
        n,
        grad.len(),
        m.len(),
        v.len()
    );
    assert!(!norm.is_empty(), "optim::adam_step: norm buffer is empty");
    if n == 0 {
        return;
    }
    // The scalars are formed in f64 and rounded to f32 once, exactly as cpu::optim does.
    let s = cfg.scalars(t);
    let p = Params {
        n: n as u32,
        has_clip: s.max_norm.is_some() as u32,
        max_norm: s.max_norm.unwrap_or(0.0) as f32,
        weight_decay: s.weight_decay as f32,
        one_minus_beta1: s.one_minus_beta1 as f32,
        beta2: s.beta2 as f32,
        one_minus_beta2: s.one_minus_beta2 as f32,
        eps: s.eps as f32,
        step_size: s.step_size as f32,
        bc2_sqrt: s.bc2_sqrt as f32,
        ..Params::default()
    };
    g.dispatch(
        "optim",
        "adam_step",
        &[],
        &p,
        &[r(grad), r(norm), rw(param), rw(m), rw(v)],
        grid_for(n, WG),
    );
}

/// Polyak soft update, in place: θ' ← (1 − τ)·θ' + τ·θ.  target θ' [P], source θ [P].
/// τ and 1 − τ are formed in f64 and rounded to f32 once (as `cpu::optim::polyak_update`).
pub fn polyak_update(g: &Gpu, target: &GpuBuf, source: &GpuBuf, tau: f64) {
    let n = target.len();
    assert_eq!(
        source.len(),
        n,
        "optim::polyak_update: target and source lengths differ"
    );
    if n == 0 {
        return;
    }
    let p = Params {
        n: n as u32,
        tau: tau as f32,
        one_minus_tau: (1.0 - tau) as f32,
        ..Params::default()
    };
    // Binding 2 (norm) is not read by polyak_update; the source stands in for it.
    g.dispatch(
        "optim",
        "polyak_update",
        &[],
        &p,
        &[r(source), r(source), rw(target)],
        grid_for(n, WG),
    );
}

/// Zero the flat gradient buffer (or any view): one recorded `clear_buffer`, no kernel.
pub fn zero_grad(g: &Gpu, grad: &GpuBuf) {
    g.clear(grad);
}
