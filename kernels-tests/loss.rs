//! `loss` family: GPU vs CPU for every forward and backward (masked and unmasked, weighted and
//! unweighted, extreme logits), and the f64 finite-difference check of every CPU backward.

mod common;
use ac2c_gpu::cpu;
use ac2c_gpu::gpu;
use common::*;
use rand::Rng;

/// B: one row, sizes off the 64-wide workgroup, a 5120+7 batch.
const ROWS: &[usize] = &[1, 3, 67, 641, 5127];

/// A 0/1 mask with about a third of the rows masked out (the first row live, the last masked
/// when there are at least two rows, so both cases appear at every size).
fn mask_for(seed: u64, rows: usize) -> Vec<f32> {
    let mut r = rng(seed);
    let mut m: Vec<f32> = (0..rows)
        .map(|_| {
            if r.random_range(0.0..1.0) < 0.33 {
                0.0
            } else {
                1.0
            }
        })
        .collect();
    m[0] = 1.0;
    if rows > 1 {
        m[rows - 1] = 0.0;
    }
    m
}

/// Masked-out rows hold NaN inputs (padding garbage): the outputs must still be exactly 0.
fn poison(v: &mut [f32], mask: &[f32]) {
    for (x, m) in v.iter_mut().zip(mask) {
        if *m == 0.0 {
            *x = f32::NAN;
        }
    }
}

#[test]
fn mse_forward_backward_matches_cpu() {
    let Some(g) = gpu("mse_forward_backward_matches_cpu") else {
        return;
    };
    for (si, &rows) in ROWS.iter().enumerate() {
        for masked in [false, true] {
            let mut r = rng(10 + si as u64);
            let mut pred = uniform(&mut r, rows, -3.0, 3.0);
            let target = uniform(&mut r, rows, -3.0, 3.0);
            let mask = mask_for(20 + si as u64, rows);
            if masked {
                poison(&mut pred, &mask);
            }
            let m = masked.then_some(&mask[..]);
            // An O(1) scale (not 1/B) keeps the outputs O(1), so ATOL stays a tight bound.
            let scale = 0.7;
            let (mut l, mut d) = (vec![0.0; rows], vec![0.0; rows]);
            cpu::loss::mse_forward(&pred, &target, m, &mut l, rows, scale);
            cpu::loss::mse_backward(&pred, &target, m, &mut d, rows, scale);

            let (gp, gt, gm) = (
                g.upload(&pred, "pred"),
                g.upload(&target, "target"),
                g.upload(&mask, "mask"),
            );
            let gm = masked.then_some(&gm);
            // Outputs start as garbage: both are written, not accumulated.
            let gl = g.upload(&vec![7.0f32; rows], "loss");
            let gd = g.upload(&vec![7.0f32; rows], "dpred");
            gpu::loss::mse_forward(&g, &gp, &gt, gm, &gl, rows, scale);
            gpu::loss::mse_backward(&g, &gp, &gt, gm, &gd, rows, scale);
            let name = format!("B={rows} masked={masked}");
            let dims = [("row", rows)];
            assert_close(
                &format!("mse l {name}"),
                &g.read(&gl),
                &l,
                &dims,
                ATOL,
                RTOL,
            );
            assert_close(
                &format!("mse dpred {name}"),
                &g.read(&gd),
                &d,
                &dims,
                ATOL,
                RTOL,
            );
            if masked {
                for (i, &mv) in mask.iter().enumerate() {
                    if mv == 0.0 {
                        assert!(l[i] == 0.0 && d[i] == 0.0, "masked row {i} not zero");
                    }
                }
            }
        }
    }
}

#[test]
fn bce_forward_backward_matches_cpu() {
    let Some(g) = gpu("bce_forward_backward_matches_cpu") else {
        return;
    };
    for (si, &rows) in ROWS.iter().enumerate() {
        for (masked, weighted) in [(false, false), (true, false), (false, true), (true, true)] {
            let mut r = rng(30 + si as u64);
            let mut logit = uniform(&mut r, rows, -8.0, 8.0);
            // Extreme logits where a naive log(σ) would overflow or lose everything.
            for (i, x) in logit.iter_mut().enumerate().step_by(5) {
                *x = [-100.0, 100.0, -30.0, 30.0, 0.0][(i / 5) % 5];
            }
            let label: Vec<f32> = (0..rows)
                .map(|_| {
                    if r.random_range(0.0..1.0) < 0.5 {
                        0.0
                    } else {
                        1.0
                    }
                })
                .collect();
            let weight = uniform(&mut r, rows, 0.1, 2.0);
            let mask = mask_for(40 + si as u64, rows);
            if masked {
                poison(&mut logit, &mask);
            }
            let (m, w) = (masked.then_some(&mask[..]), weighted.then_some(&weight[..]));
            let scale = 0.7;
            let (mut l, mut d) = (vec![0.0; rows], vec![0.0; rows]);
            cpu::loss::bce_forward(&logit, &label, w, m, &mut l, rows, scale);
            cpu::loss::bce_backward(&logit, &label, w, m, &mut d, rows, scale);
            assert!(
                l.iter().chain(&d).all(|v| v.is_finite()),
                "CPU BCE not finite"
            );

            let (gx, gy) = (g.upload(&logit, "logit"), g.upload(&label, "label"));
            let (gw, gm) = (g.upload(&weight, "weight"), g.upload(&mask, "mask"));
            let (gw, gm) = (weighted.then_some(&gw), masked.then_some(&gm));
            let gl = g.upload(&vec![7.0f32; rows], "loss");
            let gd = g.upload(&vec![7.0f32; rows], "dlogit");
            gpu::loss::bce_forward(&g, &gx, &gy, gw, gm, &gl, rows, scale);
            gpu::loss::bce_backward(&g, &gx, &gy, gw, gm, &gd, rows, scale);
            let name = format!("B={rows} masked={masked} weighted={weighted}");
            let dims = [("row", rows)];
            // The shader has no log1p: log(1 + e) with e = exp(−|x|) < 2⁻²⁴ rounds to 0, an
            // absolute error below e·scale·w < 2e-7, inside ATOL.
            assert_close(
                &format!("bce l {name}"),
                &g.read(&gl),
                &l,
                &dims,
                ATOL,
                RTOL,
            );
            assert_close(
                &format!("bce dlogit {name}"),
                &g.read(&gd),
                &d,
                &dims,
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn pg_forward_backward_matches_cpu() {
    let Some(g) = gpu("pg_forward_backward_matches_cpu") else {
        return;
    };
    for (si, &rows) in ROWS.iter().enumerate() {
        for cols in [1usize, 2, 5] {
            for masked in [false, true] {
                let mut r = rng(50 + si as u64 + 7 * cols as u64);
                let logp = uniform(&mut r, rows * cols, -5.0, 0.0);
                let action: Vec<u32> = (0..rows).map(|_| r.random_range(0..cols as u32)).collect();
                let ret = uniform(&mut r, rows, -10.0, 10.0);
                let mut value = uniform(&mut r, rows, -10.0, 10.0);
                let mask = mask_for(60 + si as u64, rows);
                if masked {
                    poison(&mut value, &mask);
                }
                let m = masked.then_some(&mask[..]);
                let (scale, c_v) = (0.7, 0.5);
                let mut l = vec![0.0; rows];
                let (mut dl, mut dv) = (vec![0.0; rows * cols], vec![0.0; rows]);
                cpu::loss::pg_forward(
                    &logp, &action, &ret, &value, m, &mut l, rows, cols, scale, c_v,
                );
                cpu::loss::pg_backward(
                    &action, &ret, &value, m, &mut dl, &mut dv, rows, cols, scale, c_v,
                );

                let (glp, ga) = (g.upload(&logp, "logp"), g.upload(&action, "action"));
                let (gr, gv, gm) = (
                    g.upload(&ret, "ret"),
                    g.upload(&value, "value"),
                    g.upload(&mask, "mask"),
                );
                let gm = masked.then_some(&gm);
                let gl = g.upload(&vec![7.0f32; rows], "loss");
                let gdl = g.upload(&vec![7.0f32; rows * cols], "dlogp");
                let gdv = g.upload(&vec![7.0f32; rows], "dvalue");
                gpu::loss::pg_forward(&g, &glp, &ga, &gr, &gv, gm, &gl, rows, cols, scale, c_v);
                gpu::loss::pg_backward(&g, &ga, &gr, &gv, gm, &gdl, &gdv, rows, cols, scale, c_v);
                let name = format!("B={rows} U={cols} masked={masked}");
                // |l| terms reach c_v·20² = 200: their f32 rounding is covered by RTOL.
                assert_close(
                    &format!("pg l {name}"),
                    &g.read(&gl),
                    &l,
                    &[("row", rows)],
                    ATOL,
                    RTOL,
                );
                assert_close(
                    &format!("pg dlogp {name}"),
                    &g.read(&gdl),
                    &dl,
                    &[("row", rows), ("action", cols)],
                    ATOL,
                    RTOL,
                );
                assert_close(
                    &format!("pg dvalue {name}"),
                    &g.read(&gdv),
                    &dv,
                    &[("row", rows)],
                    ATOL,
                    RTOL,
                );
                // Only the taken action's column is non-zero.
                for b in 0..rows {
                    for u in 0..cols {
                        if u != action[b] as usize {
                            assert_eq!(dl[b * cols + u], 0.0, "dlogp[{b}, {u}] off the action");
                        }
                    }
                }
            }
        }
    }
}

/// Log-ratios log ρ for the clipped surrogate at ε = `clip`: spread over (−0.7, 0.7) so that
/// rows fall inside the clip and beyond both ends, each at least 1e-3 from a kink (1 ± ε), where
/// a last-ulp difference in exp between the backends could flip a row.
fn log_ratios(r: &mut rand::rngs::StdRng, rows: usize, clip: f64) -> Vec<f64> {
    (0..rows)
        .map(|_| loop {
            let lr: f64 = r.random_range(-0.7..0.7);
            let rho = lr.exp();
            if (rho - (1.0 + clip)).abs() > 1e-3 && (rho - (1.0 - clip)).abs() > 1e-3 {
                break lr;
            }
        })
        .collect()
}

/// old [B, U] = logp with the taken action's column moved by −log ρ (the others as logp).
fn old_from<T: Copy + std::ops::Sub<Output = T>>(
    logp: &[T],
    action: &[u32],
    log_rho: &[T],
    cols: usize,
) -> Vec<T> {
    let mut old = logp.to_vec();
    for (b, (&a, &lr)) in action.iter().zip(log_rho).enumerate() {
        old[b * cols + a as usize] = logp[b * cols + a as usize] - lr;
    }
    old
}

#[test]
fn pg_clip_forward_backward_matches_cpu() {
    let Some(g) = gpu("pg_clip_forward_backward_matches_cpu") else {
        return;
    };
    let clip = 0.2;
    for (si, &rows) in ROWS.iter().enumerate() {
        for cols in [1usize, 2, 5] {
            for masked in [false, true] {
                let mut r = rng(80 + si as u64 + 7 * cols as u64);
                let logp = uniform(&mut r, rows * cols, -5.0, 0.0);
                let action: Vec<u32> = (0..rows).map(|_| r.random_range(0..cols as u32)).collect();
                let lr: Vec<f32> = log_ratios(&mut r, rows, clip as f64)
                    .into_iter()
                    .map(|v| v as f32)
                    .collect();
                let mut old = old_from(&logp, &action, &lr, cols);
                let ret = uniform(&mut r, rows, -10.0, 10.0);
                let mut value = uniform(&mut r, rows, -10.0, 10.0);
                let mask = mask_for(90 + si as u64, rows);
                if masked {
                    poison(&mut value, &mask);
                    for (b, &m) in mask.iter().enumerate() {
                        if m == 0.0 {
                            old[b * cols..(b + 1) * cols].fill(f32::NAN);
                        }
                    }
                }
                let m = masked.then_some(&mask[..]);
                let (scale, c_v) = (0.7, 0.5);
                let (mut l, mut c) = (vec![0.0; rows], vec![0.0; rows]);
                let (mut dl, mut dv) = (vec![0.0; rows * cols], vec![0.0; rows]);
                cpu::loss::pg_clip_forward(
                    &logp, &old, &action, &ret, &value, m, &mut l, &mut c, rows, cols, scale, c_v,
                    clip,
                );
                cpu::loss::pg_clip_backward(
                    &logp, &old, &action, &ret, &value, m, &mut dl, &mut dv, rows, cols, scale,
                    c_v, clip,
                );
                // Both sides of the clip are exercised once there are rows enough.
                let live = (0..rows).filter(|&b| m.is_none_or(|m| m[b] != 0.0)).count();
                let clipped = c.iter().filter(|&&v| v == 1.0).count();
                if rows >= 67 {
                    assert!(
                        clipped > 0 && clipped < live,
                        "B={rows}: {clipped} of {live} live rows clipped"
                    );
                }

                let up = |v: &[f32], n| g.upload(v, n);
                let (glp, gold, ga) = (up(&logp, "logp"), up(&old, "old"), g.upload(&action, "a"));
                let (gr, gv, gm) = (up(&ret, "ret"), up(&value, "value"), up(&mask, "mask"));
                let gm = masked.then_some(&gm);
                let sev = |n: usize, label| g.upload(&vec![7.0f32; n], label);
                let (gl, gc) = (sev(rows, "loss"), sev(rows, "clipped"));
                let (gdl, gdv) = (sev(rows * cols, "dlogp"), sev(rows, "dvalue"));
                gpu::loss::pg_clip_forward(
                    &g, &glp, &gold, &ga, &gr, &gv, gm, &gl, &gc, rows, cols, scale, c_v, clip,
                );
                gpu::loss::pg_clip_backward(
                    &g, &glp, &gold, &ga, &gr, &gv, gm, &gdl, &gdv, rows, cols, scale, c_v, clip,
                );
                let name = format!("B={rows} U={cols} masked={masked}");
                let row = [("row", rows)];
                assert_close(
                    &format!("pg_clip l {name}"),
                    &g.read(&gl),
                    &l,
                    &row,
                    ATOL,
                    RTOL,
                );
                assert_eq!(g.read(&gc), c, "pg_clip clipped {name}");
                assert_close(
                    &format!("pg_clip dlogp {name}"),
                    &g.read(&gdl),
                    &dl,
                    &[("row", rows), ("action", cols)],
                    ATOL,
                    RTOL,
                );
                assert_close(
                    &format!("pg_clip dvalue {name}"),
                    &g.read(&gdv),
                    &dv,
                    &row,
                    ATOL,
                    RTOL,
                );
            }
        }
    }
}

#[test]
fn pg_clip_at_the_sampling_policy_has_pg_gradients() {
    // old = logp: every ρ is exactly 1, nothing is clipped, and the gradients are pg_backward's
    // bit for bit (the surrogate's value is −A where pg's is −A·logp[a]).
    let (rows, cols) = (641, 3);
    let mut r = rng(95);
    let logp = uniform(&mut r, rows * cols, -5.0, 0.0);
    let action: Vec<u32> = (0..rows).map(|_| r.random_range(0..cols as u32)).collect();
    let ret = uniform(&mut r, rows, -10.0, 10.0);
    let value = uniform(&mut r, rows, -10.0, 10.0);
    let mask = mask_for(96, rows);
    let (scale, c_v) = (0.7f32, 0.5);
    let (mut l, mut c) = (vec![0.0; rows], vec![0.0; rows]);
    let (mut dl, mut dv) = (vec![0.0; rows * cols], vec![0.0; rows]);
    let (mut pl, mut pdl, mut pdv) = (vec![0.0; rows], vec![0.0; rows * cols], vec![0.0; rows]);
    let m = Some(&mask[..]);
    cpu::loss::pg_clip_forward(
        &logp, &logp, &action, &ret, &value, m, &mut l, &mut c, rows, cols, scale, c_v, 0.2,
    );
    cpu::loss::pg_clip_backward(
        &logp, &logp, &action, &ret, &value, m, &mut dl, &mut dv, rows, cols, scale, c_v, 0.2,
    );
    cpu::loss::pg_backward(
        &action, &ret, &value, m, &mut pdl, &mut pdv, rows, cols, scale, c_v,
    );
    assert_eq!(dl, pdl, "dlogp at ρ = 1");
    assert_eq!(dv, pdv, "dvalue at ρ = 1");
    assert!(c.iter().all(|&v| v == 0.0), "a row clipped at ρ = 1");
    for b in 0..rows {
        let adv = ret[b] - value[b];
        let want = scale * mask[b] * (-adv + c_v * adv * adv);
        assert!(
            (l[b] - want).abs() <= 1e-6 * want.abs().max(1.0),
            "l[{b}] = {} against {want}",
            l[b]
        );
    }
    cpu::loss::pg_forward(
        &logp, &action, &ret, &value, m, &mut pl, rows, cols, scale, c_v,
    );
    assert_ne!(l, pl, "the surrogate's value is not pg's");
}

// ---------------------------------------------------------------- f64 gradient checks

fn mask64(rows: usize) -> Vec<f64> {
    (0..rows)
        .map(|i| if i % 3 == 1 { 0.0 } else { 1.0 })
        .collect()
}

#[test]
fn mse_backward_gradcheck_f64() {
    let rows = 7;
    let mut r = rng(70);
    let pred = uniform64(&mut r, rows, -2.0, 2.0);
    let target = uniform64(&mut r, rows, -2.0, 2.0);
    for mask in [None, Some(mask64(rows))] {
        let m = mask.as_deref();
        let scale = 1.0 / rows as f64;
        let loss = |p: &[f64]| {
            let mut l = vec![0.0; rows];
            cpu::loss::mse_forward(p, &target, m, &mut l, rows, scale);
            l.iter().sum::<f64>()
        };
        let mut d = vec![0.0; rows];
        cpu::loss::mse_backward(&pred, &target, m, &mut d, rows, scale);
        grad_check("mse dpred", &pred, &d, loss, 100);
    }
}

#[test]
fn bce_backward_gradcheck_f64() {
    let rows = 9;
    let mut r = rng(71);
    // Logits on both sides of 0 and far out (the stable form's two branches).
    let mut logit = uniform64(&mut r, rows, -4.0, 4.0);
    logit[0] = -12.0;
    logit[1] = 15.0;
    // Soft labels too: the formula holds for y in [0, 1].
    let label = [0.0, 1.0, 1.0, 0.0, 0.3, 1.0, 0.0, 0.8, 1.0];
    let weight = uniform64(&mut r, rows, 0.2, 2.0);
    for (mask, w) in [(None, None), (Some(mask64(rows)), Some(weight.clone()))] {
        let (m, w) = (mask.as_deref(), w.as_deref());
        let scale = 0.7;
        let loss = |x: &[f64]| {
            let mut l = vec![0.0; rows];
            cpu::loss::bce_forward(x, &label, w, m, &mut l, rows, scale);
            l.iter().sum::<f64>()
        };
        let mut d = vec![0.0; rows];
        cpu::loss::bce_backward(&logit, &label, w, m, &mut d, rows, scale);
        grad_check("bce dlogit", &logit, &d, loss, 100);
    }
}

#[test]
fn pg_backward_gradcheck_f64() {
    let (rows, cols) = (6, 3);
    let mut r = rng(72);
    let logp = uniform64(&mut r, rows * cols, -3.0, 0.0);
    let action: Vec<u32> = vec![0, 2, 1, 1, 0, 2];
    let ret = uniform64(&mut r, rows, -3.0, 3.0);
    let value = uniform64(&mut r, rows, -3.0, 3.0);
    let (scale, c_v) = (0.4, 0.5);
    for mask in [None, Some(mask64(rows))] {
        let m = mask.as_deref();
        let (mut dl, mut dv) = (vec![0.0; rows * cols], vec![0.0; rows]);
        cpu::loss::pg_backward(
            &action, &ret, &value, m, &mut dl, &mut dv, rows, cols, scale, c_v,
        );
        // dlogp: the advantage does not depend on logp, so the plain forward is the right loss.
        let loss_lp = |lp: &[f64]| {
            let mut l = vec![0.0; rows];
            cpu::loss::pg_forward(lp, &action, &ret, &value, m, &mut l, rows, cols, scale, c_v);
            l.iter().sum::<f64>()
        };
        grad_check("pg dlogp", &logp, &dl, loss_lp, 100);
        // dvalue: the advantage is detached in the policy term, so differentiating the forward in
        // b must see only the value term. With logp ≡ 0 the policy term vanishes identically
        // (its detached gradient is 0 anyway), leaving exactly the loss that dvalue inverts;
        // dvalue itself does not depend on logp.
        let zeros = vec![0.0; rows * cols];
        let loss_v = |v: &[f64]| {
            let mut l = vec![0.0; rows];
            cpu::loss::pg_forward(&zeros, &action, &ret, v, m, &mut l, rows, cols, scale, c_v);
            l.iter().sum::<f64>()
        };
        grad_check("pg dvalue", &value, &dv, loss_v, 100);
        // And the detachment really holds: with logp ≠ 0 the full forward's derivative in b
        // differs from dvalue by exactly the detached term scale·mask·logp[a].
        for b in 0..rows {
            let s = scale * m.map_or(1.0, |m| m[b]);
            let eps = 1e-6;
            let mut vp = value.clone();
            vp[b] += eps;
            let mut vm = value.clone();
            vm[b] -= eps;
            let num = (loss_lp_with(&logp, &action, &ret, &vp, m, rows, cols, scale, c_v)
                - loss_lp_with(&logp, &action, &ret, &vm, m, rows, cols, scale, c_v))
                / (2.0 * eps);
            let want = dv[b] + s * logp[b * cols + action[b] as usize];
            assert!(
                (num - want).abs() <= 1e-6 * want.abs().max(1.0),
                "pg forward d/db row {b}: {num} vs {want}"
            );
        }
    }
}

#[test]
fn pg_clip_backward_gradcheck_f64() {
    let (rows, cols, clip) = (40, 3, 0.2);
    let mut r = rng(97);
    let logp = uniform64(&mut r, rows * cols, -3.0, 0.0);
    let action: Vec<u32> = (0..rows).map(|b| (b % cols) as u32).collect();
    let lr = log_ratios(&mut r, rows, clip);
    let old = old_from(&logp, &action, &lr, cols);
    let ret = uniform64(&mut r, rows, -3.0, 3.0);
    let value = uniform64(&mut r, rows, -3.0, 3.0);
    let (scale, c_v) = (0.4, 0.5);
    for mask in [None, Some(mask64(rows))] {
        let m = mask.as_deref();
        let (mut dl, mut dv) = (vec![0.0; rows * cols], vec![0.0; rows]);
        cpu::loss::pg_clip_backward(
            &logp, &old, &action, &ret, &value, m, &mut dl, &mut dv, rows, cols, scale, c_v, clip,
        );
        let forward = |lp: &[f64], v: &[f64]| {
            let (mut l, mut c) = (vec![0.0; rows], vec![0.0; rows]);
            cpu::loss::pg_clip_forward(
                lp, &old, &action, &ret, v, m, &mut l, &mut c, rows, cols, scale, c_v, clip,
            );
            (l.iter().sum::<f64>(), c)
        };
        // dlogp: the advantage does not depend on logp, so the forward is the right loss; the
        // clipped rows' zero gradient is checked with the rest.
        grad_check("pg_clip dlogp", &logp, &dl, |lp| forward(lp, &value).0, 200);
        let (_, clipped) = forward(&logp, &value);
        let live = |b: usize| m.is_none_or(|m| m[b] != 0.0);
        let n_clipped = (0..rows).filter(|&b| live(b) && clipped[b] == 1.0).count();
        let n_live = (0..rows).filter(|&b| live(b)).count();
        assert!(
            n_clipped > 0 && n_clipped < n_live,
            "{n_clipped} of {n_live} live rows clipped: both sides must be checked"
        );
        // dvalue: the forward's derivative in b is dvalue plus the detached surrogate's
        // derivative in A, scale·mask·(ρ unclipped, its clamp where the clip binds).
        for b in 0..rows {
            let s = scale * m.map_or(1.0, |m| m[b]);
            let eps = 1e-6;
            let (mut vp, mut vm) = (value.clone(), value.clone());
            vp[b] += eps;
            vm[b] -= eps;
            let num = (forward(&logp, &vp).0 - forward(&logp, &vm).0) / (2.0 * eps);
            let rho = lr[b].exp();
            let dsur = if clipped[b] == 1.0 {
                rho.clamp(1.0 - clip, 1.0 + clip)
            } else {
                rho
            };
            let want = dv[b] + s * dsur;
            assert!(
                (num - want).abs() <= 1e-6 * want.abs().max(1.0),
                "pg_clip forward d/db row {b}: {num} vs {want}"
            );
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn loss_lp_with(
    logp: &[f64],
    action: &[u32],
    ret: &[f64],
    value: &[f64],
    mask: Option<&[f64]>,
    rows: usize,
    cols: usize,
    scale: f64,
    c_v: f64,
) -> f64 {
    let mut l = vec![0.0; rows];
    cpu::loss::pg_forward(
        logp, action, ret, value, mask, &mut l, rows, cols, scale, c_v,
    );
    l.iter().sum()
}
