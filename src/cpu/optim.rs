//! Optimizer kernels; twin of `shaders/optim.wgsl` (`gpu::optim`).
//!
//! Flat and elementwise over P words: parameters, gradients and Adam moments share one layout
//! ([`crate::engine::ParamLayout`]), so one call updates every tensor. The generic functions are
//! the reference and the f32 path alike; they split the buffer across threads (rayon), which does
//! not change any value (every element is independent).

use rayon::prelude::*;

use super::Real;

/// Elements per rayon task.
const CHUNK: usize = 1 << 14;

/// Adam hyper-parameters (PyTorch `torch.optim.Adam` names and defaults, plus the global
/// gradient-norm clip of `torch.nn.utils.clip_grad_norm_`). f64, like the Python floats PyTorch
/// holds them in: derived scalars (1 − β, the bias corrections) are formed in f64 and rounded to
/// the buffers' precision once, as PyTorch does (1 − 0.999 formed in f32 would be 1.3e-5 off).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to √v̂ (outside the square root, as PyTorch does).
    pub eps: f64,
    /// L2 penalty added to the gradient (PyTorch Adam's `weight_decay`, not AdamW's).
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (`clip_grad_norm_(max_norm)`); None: no clipping.
    pub max_norm: Option<f64>,
}

impl Default for AdamConfig {
    /// PyTorch's defaults (lr 1e-3, betas (0.9, 0.999), eps 1e-8, no weight decay), no clipping.
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
            max_norm: None,
        }
    }
}

/// The scalars of one Adam step, formed in f64 (what both backends round to f32 and use).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamScalars {
    /// 1 − β1 (β1 itself enters only through it: the lerp form of the m update).
    pub one_minus_beta1: f64,
    pub beta2: f64,
    pub one_minus_beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// lr / (1 − β1^t).
    pub step_size: f64,
    /// √(1 − β2^t).
    pub bc2_sqrt: f64,
    pub max_norm: Option<f64>,
}

impl AdamConfig {
    /// The step's scalars at the 1-based step count t, computed as PyTorch's `_single_tensor_adam`
    /// does (bias_correction1 = 1 − β1^t, step_size = lr / bias_correction1,
    /// bias_correction2_sqrt = √(1 − β2^t)).
    pub fn scalars(&self, t: u32) -> AdamScalars {
        assert!(t >= 1, "Adam step count t starts at 1");
        let bc1 = 1.0 - self.beta1.powi(t as i32);
        let bc2 = 1.0 - self.beta2.powi(t as i32);
        AdamScalars {
            one_minus_beta1: 1.0 - self.beta1,
            beta2: self.beta2,
            one_minus_beta2: 1.0 - self.beta2,
            eps: self.eps,
            weight_decay: self.weight_decay,
            step_size: self.lr / bc1,
            bc2_sqrt: bc2.sqrt(),
            max_norm: self.max_norm,
        }
    }
}

/// The clip factor of `clip_grad_norm_`: min(1, max_norm / (norm + 1e-6)).
pub fn clip_coef<R: Real>(max_norm: R, norm: R) -> R {
    R::one().min(max_norm / (norm + R::lit(1e-6)))
}

/// One PyTorch Adam step at step count t (1-based) after global grad-norm clipping, in place:
///   g ← g·min(1, max_norm/(norm + 1e-6))   (when `cfg.max_norm` is set; `norm` = ‖g‖ over the
///                                           whole buffer, from `cpu::reduce::global_norm`)
///   g ← g + wd·p
///   m ← m + (1 − β1)·(g − m)               (PyTorch: exp_avg.lerp_(grad, 1 − β1))
///   v ← β2·v + (1 − β2)·g·g
///   p ← p − lr/(1 − β1^t) · m / (√v/√(1 − β2^t) + eps)
/// p, g, m, v are [P]. `g` is not modified (the clipped gradient is never stored).
pub fn adam_step<R: Real>(
    p: &mut [R],
    g: &[R],
    m: &mut [R],
    v: &mut [R],
    norm: R,
    t: u32,
    cfg: &AdamConfig,
) {
    let n = p.len();
    assert!(
        g.len() == n && m.len() == n && v.len() == n,
        "optim::adam_step: p, g, m, v hold {}, {}, {}, {} values (must be equal)",
        n,
        g.len(),
        m.len(),
        v.len()
    );
    let s = cfg.scalars(t);
    let coef = s.max_norm.map(|mx| clip_coef(R::lit(mx), norm));
    let (wd, eps) = (R::lit(s.weight_decay), R::lit(s.eps));
    let one_b1 = R::lit(s.one_minus_beta1);
    let (b2, one_b2) = (R::lit(s.beta2), R::lit(s.one_minus_beta2));
    let (step_size, bc2_sqrt) = (R::lit(s.step_size), R::lit(s.bc2_sqrt));
    p.par_chunks_mut(CHUNK)
        .zip(g.par_chunks(CHUNK))
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK))
        .for_each(|(((p, g), m), v)| {
            for i in 0..p.len() {
                let mut gi = g[i];
                if let Some(c) = coef {
                    gi = gi * c;
                }
                let w = p[i];
                gi = gi + wd * w;
                let mi = m[i] + one_b1 * (gi - m[i]);
                let vi = b2 * v[i] + one_b2 * gi * gi;
                m[i] = mi;
                v[i] = vi;
                p[i] = w - step_size * (mi / (vi.sqrt() / bc2_sqrt + eps));
            }
        });
}

/// Polyak soft update, in place: θ' ← (1 − τ)·θ' + τ·θ.  target θ' [P], source θ [P].
/// τ and 1 − τ are formed in f64 and rounded once to R (the shader receives the same f32s).
pub fn polyak_update<R: Real>(target: &mut [R], source: &[R], tau: f64) {
    assert_eq!(
        target.len(),
        source.len(),
        "optim::polyak_update: target and source lengths differ"
    );
    let (tau, one_minus_tau) = (R::lit(tau), R::lit(1.0 - tau));
    target
        .par_chunks_mut(CHUNK)
        .zip(source.par_chunks(CHUNK))
        .for_each(|(t, s)| {
            for (t, s) in t.iter_mut().zip(s) {
                *t = one_minus_tau * *t + tau * *s;
            }
        });
}

/// Zero the flat gradient buffer (one fill, padding included). On the GPU: `gpu::optim::zero_grad`.
pub fn zero_grad<R: Real>(grad: &mut [R]) {
    grad.fill(R::zero());
}
