//! `optim` family: Adam (with and without global-norm clipping and weight decay) GPU vs CPU over
//! several steps on awkward lengths, the norm produced on the device by `reduce::global_norm`;
//! Adam against PyTorch's formulas written out by hand; Polyak against its formula; zero_grad.
//! Optimizers have no backward.

mod common;
use ac2c_gpu::cpu::{self, optim::AdamConfig};
use ac2c_gpu::engine::ParamLayout;
use ac2c_gpu::gpu;
use common::*;

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0.0f32, |a, x| a.max(x.abs()))
}

/// A layout with tensors of awkward sizes, so the flat buffer has zero padding between them.
fn layout() -> ParamLayout {
    let mut l = ParamLayout::new();
    l.add("a.weight", &[3, 5]);
    l.add("a.bias", &[7]);
    l.add("b.weight", &[100_003]);
    l
}

#[test]
fn adam_step_matches_cpu() {
    let Some(g) = gpu("adam_step_matches_cpu") else {
        return;
    };
    let lay = layout();
    let configs = [
        // Clipping active (‖g‖ ≈ √(n/3) ≫ 1), plus weight decay.
        AdamConfig {
            lr: 1e-2,
            max_norm: Some(1.0),
            weight_decay: 0.01,
            ..AdamConfig::default()
        },
        // Clipping on but inactive (factor 1): the kernel reads the norm and leaves g alone.
        AdamConfig {
            lr: 1e-2,
            max_norm: Some(1e9),
            ..AdamConfig::default()
        },
        // No clipping, the paper's lr.
        AdamConfig {
            lr: 1e-4,
            ..AdamConfig::default()
        },
    ];
    for (name, n) in [("P=1", 1), ("P=100003", 100_003), ("layout", lay.total())] {
        for (ci, cfg) in configs.iter().enumerate() {
            let mut r = rng(10 * ci as u64 + n as u64);
            let mut p = uniform(&mut r, n, -1.0, 1.0);
            if name == "layout" {
                // Padding words hold zeros in all four buffers, as a fresh layout does.
                let mut keep = vec![false; n];
                for e in lay.entries() {
                    keep[e.offset..e.offset + e.len].fill(true);
                }
                p.iter_mut()
                    .zip(&keep)
                    .for_each(|(x, k)| *x *= *k as u8 as f32);
            }
            let p0 = p.clone();
            let (mut m, mut v) = (vec![0.0f32; n], vec![0.0f32; n]);
            let (gp, gm, gv) = (g.upload(&p, "param"), g.zeros(n, "m"), g.zeros(n, "v"));
            let ggrad = g.zeros(n, "grad");
            let gnorm = g.zeros(1, "norm");
            let scratch = g.zeros(gpu::reduce::scratch_len(n, 1).max(1), "norm scratch");
            for t in 1..=5u32 {
                let mut grad = uniform(&mut r, n, -1.0, 1.0);
                if name == "layout" {
                    for (i, x) in grad.iter_mut().enumerate() {
                        if p0[i] == 0.0 {
                            *x = 0.0;
                        }
                    }
                }
                let norm = cpu::reduce::global_norm(&grad, n);
                cpu::optim::adam_step(&mut p, &grad, &mut m, &mut v, norm, t, cfg);

                g.write(&ggrad, &grad);
                gpu::reduce::global_norm(&g, &ggrad, &gnorm, n, Some(&scratch));
                gpu::optim::adam_step(&g, &gp, &ggrad, &gm, &gv, &gnorm, t, cfg);

                let what = format!("adam {name} cfg{ci} t={t}");
                let dims = [("i", n)];
                assert_close(
                    &format!("{what} norm"),
                    &g.read(&gnorm),
                    &[norm],
                    &[],
                    ATOL,
                    RTOL,
                );
                // m and v scale with the clip factor (≈ 1/180 here) and v with its square: the
                // absolute tolerance is the default per unit of each buffer's own scale.
                let (gm_, gv_) = (g.read(&gm), g.read(&gv));
                assert_close(
                    &format!("{what} m"),
                    &gm_,
                    &m,
                    &dims,
                    ATOL * max_abs(&m),
                    RTOL,
                );
                assert_close(
                    &format!("{what} v"),
                    &gv_,
                    &v,
                    &dims,
                    ATOL * max_abs(&v),
                    RTOL,
                );
                // p moves by ~lr per step: compare the displacement p − p0, not p, so that an
                // error in the update cannot hide under p's own O(1) tolerance. 1e-6 absolute is
                // a few f32 ulps of |p| ≤ 1, where the rounding of p itself lives.
                let gp_ = g.read(&gp);
                let dg: Vec<f32> = gp_.iter().zip(&p0).map(|(a, b)| a - b).collect();
                let dc: Vec<f32> = p.iter().zip(&p0).map(|(a, b)| a - b).collect();
                assert_close(&format!("{what} p - p0"), &dg, &dc, &dims, 1e-6, RTOL);
                if t == 1 {
                    // Adam's first step moves every live parameter by about lr.
                    let moved = max_abs(&dc) as f64;
                    assert!(moved > 0.5 * cfg.lr, "{what}: parameters did not move");
                }
            }
            if name == "layout" {
                let (gp_, gm_, gv_) = (g.read(&gp), g.read(&gm), g.read(&gv));
                for i in (0..n).filter(|&i| p0[i] == 0.0) {
                    assert!(
                        gp_[i] == 0.0 && gm_[i] == 0.0 && gv_[i] == 0.0 && p[i] == 0.0,
                        "padding word {i} changed"
                    );
                }
            }
        }
    }
}

/// PyTorch's Adam and clip_grad_norm_ written out in f64, step by step, independently of the
/// kernels' arrangement of the same arithmetic (m̂ and v̂ formed explicitly):
///   total_norm = ‖g‖₂; clip_coef = max_norm / (total_norm + 1e-6); g *= min(clip_coef, 1)
///   g += wd·p; m = β1·m + (1 − β1)·g; v = β2·v + (1 − β2)·g²
///   m̂ = m / (1 − β1^t); v̂ = v / (1 − β2^t); p −= lr·m̂ / (√v̂ + eps)
#[test]
fn adam_step_matches_hand_computed() {
    let grads: [[f64; 2]; 3] = [[0.5, -0.2], [0.1, 0.3], [-0.4, 0.05]];
    let p_init = [1.0f64, -2.0];
    for (clip, wd) in [(None, 0.0), (Some(0.3), 0.0), (Some(0.3), 0.1)] {
        let cfg = AdamConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: wd,
            max_norm: clip,
        };
        let (b1, b2, lr, eps) = (0.9f64, 0.999f64, 0.1f64, 1e-8f64);
        let (mut p, mut m, mut v) = (p_init, [0.0f64; 2], [0.0f64; 2]);
        let mut pc: Vec<f32> = p_init.iter().map(|&x| x as f32).collect();
        let (mut mc, mut vc) = (vec![0.0f32; 2], vec![0.0f32; 2]);
        let gpu_ctx = gpu("adam_step_matches_hand_computed");
        let gbufs = gpu_ctx.as_ref().map(|g| {
            (
                g.upload(&pc, "p"),
                g.zeros(2, "m"),
                g.zeros(2, "v"),
                g.zeros(2, "grad"),
                g.zeros(1, "norm"),
            )
        });
        for (ti, gr) in grads.iter().enumerate() {
            let t = ti as i32 + 1;
            let mut gg = *gr;
            let total_norm = (gg[0] * gg[0] + gg[1] * gg[1]).sqrt();
            if let Some(mx) = clip {
                let clip_coef = (mx / (total_norm + 1e-6)).min(1.0);
                gg = [gg[0] * clip_coef, gg[1] * clip_coef];
            }
            for i in 0..2 {
                let gi = gg[i] + wd * p[i];
                m[i] = b1 * m[i] + (1.0 - b1) * gi;
                v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                let m_hat = m[i] / (1.0 - b1.powi(t));
                let v_hat = v[i] / (1.0 - b2.powi(t));
                p[i] -= lr * m_hat / (v_hat.sqrt() + eps);
            }
            if t == 1 && clip.is_none() {
                // At t = 1, m̂ = g and v̂ = g², so each parameter moves by lr·g/(|g| + eps):
                // 1.0 − 0.1 and −2.0 + 0.1 up to 1e-8 relative.
                assert!(
                    (p[0] - 0.9).abs() < 1e-8 && (p[1] + 1.9).abs() < 1e-8,
                    "{p:?}"
                );
            }

            let g32: Vec<f32> = gr.iter().map(|&x| x as f32).collect();
            let norm32 = cpu::reduce::global_norm(&g32, 2);
            cpu::optim::adam_step(&mut pc, &g32, &mut mc, &mut vc, norm32, t as u32, &cfg);
            let want_p: Vec<f32> = p.iter().map(|&x| x as f32).collect();
            let want_m: Vec<f32> = m.iter().map(|&x| x as f32).collect();
            let want_v: Vec<f32> = v.iter().map(|&x| x as f32).collect();
            let what = format!("adam hand clip={clip:?} wd={wd} t={t}");
            // f32 vs f64 arithmetic on O(0.1–1) values: a few ulps, far inside 1e-6.
            assert_close(&format!("{what} cpu p"), &pc, &want_p, &[], 1e-6, 1e-6);
            assert_close(&format!("{what} cpu m"), &mc, &want_m, &[], 1e-7, 1e-5);
            assert_close(&format!("{what} cpu v"), &vc, &want_v, &[], 1e-9, 1e-5);
            if let (Some(g), Some((gp, gm, gv, ggrad, gnorm))) = (&gpu_ctx, &gbufs) {
                g.write(ggrad, &g32);
                gpu::reduce::global_norm(g, ggrad, gnorm, 2, None);
                gpu::optim::adam_step(g, gp, ggrad, gm, gv, gnorm, t as u32, &cfg);
                assert_close(
                    &format!("{what} gpu p"),
                    &g.read(gp),
                    &want_p,
                    &[],
                    1e-6,
                    1e-6,
                );
                assert_close(
                    &format!("{what} gpu m"),
                    &g.read(gm),
                    &want_m,
                    &[],
                    1e-7,
                    1e-5,
                );
                assert_close(
                    &format!("{what} gpu v"),
                    &g.read(gv),
                    &want_v,
                    &[],
                    1e-9,
                    1e-5,
                );
            }
        }
    }
}

#[test]
fn polyak_update_matches_formula() {
    let gpu_ctx = gpu("polyak_update_matches_formula");
    for n in [1usize, 3, 257, 100_003] {
        for tau in [0.0f64, 0.01, 0.3, 1.0] {
            let mut r = rng(n as u64 + (tau * 1000.0) as u64);
            let target = uniform(&mut r, n, -2.0, 2.0);
            let source = uniform(&mut r, n, -2.0, 2.0);
            let mut cpu_t = target.clone();
            cpu::optim::polyak_update(&mut cpu_t, &source, tau);
            let got_gpu = gpu_ctx.as_ref().map(|g| {
                let (gt, gs) = (g.upload(&target, "target"), g.upload(&source, "source"));
                gpu::optim::polyak_update(g, &gt, &gs, tau);
                g.read(&gt)
            });
            // The formula in f64 at the true τ: each side rounds τ and 1 − τ to f32, then two
            // products and a sum (or fuses them): at most 3·2⁻²⁴·(|(1−τ)θ'| + |τθ|) off;
            // 2⁻²² of it is the bound checked.
            let tau64 = tau;
            for (who, got) in [("cpu", Some(&cpu_t)), ("gpu", got_gpu.as_ref())] {
                let Some(got) = got else { continue };
                for i in 0..n {
                    let (a, b) = ((1.0 - tau64) * target[i] as f64, tau64 * source[i] as f64);
                    let exact = a + b;
                    let tol = (a.abs() + b.abs()) * 2f64.powi(-22);
                    assert!(
                        (got[i] as f64 - exact).abs() <= tol,
                        "polyak {who} n={n} tau={tau} [{i}]: {} vs {exact}",
                        got[i]
                    );
                    // τ = 0 keeps the target and τ = 1 copies the source, bit for bit.
                    if tau == 0.0 {
                        assert_eq!(
                            got[i].to_bits(),
                            target[i].to_bits(),
                            "polyak {who} τ=0 [{i}]"
                        );
                    }
                    if tau == 1.0 {
                        assert_eq!(
                            got[i].to_bits(),
                            source[i].to_bits(),
                            "polyak {who} τ=1 [{i}]"
                        );
                    }
                }
            }
            if let Some(gg) = &got_gpu {
                assert_close(
                    &format!("polyak n={n} tau={tau}"),
                    gg,
                    &cpu_t,
                    &[("i", n)],
                    ATOL,
                    RTOL,
                );
            }
        }
    }
}

#[test]
fn zero_grad_zeroes_exactly_the_view() {
    let mut h = vec![3.0f32; 200];
    cpu::optim::zero_grad(&mut h[64..128]);
    assert!(
        h[..64].iter().chain(&h[128..]).all(|&x| x == 3.0) && h[64..128].iter().all(|&x| x == 0.0)
    );
    let Some(g) = gpu("zero_grad_zeroes_exactly_the_view") else {
        return;
    };
    let buf = g.upload(&vec![3.0f32; 200], "grad");
    gpu::optim::zero_grad(&g, &buf.slice(64, 64));
    assert_close("zero_grad view", &g.read(&buf), &h, &[("i", 200)], 0.0, 0.0);
    gpu::optim::zero_grad(&g, &buf);
    assert_close(
        "zero_grad all",
        &g.read(&buf),
        &[0.0; 200],
        &[("i", 200)],
        0.0,
        0.0,
    );
}
