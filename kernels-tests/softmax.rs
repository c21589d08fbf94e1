//! `softmax` family: softmax, log-softmax and entropy forward/backward GPU vs CPU, finite-
//! difference checks of every CPU backward in f64, and categorical sampling: integer weights and
//! sampled actions exactly equal on both backends, empirical frequencies matching softmax.

mod common;
use ac2c_gpu::cpu::softmax::{cat_weight, EXP2_Q31};
use ac2c_gpu::{cpu, gpu};
use common::*;

/// (rows, U): single row and single action, the paper's action sizes (2 for TJ, up to 9),
/// rows off the 64-row workgroup, 5000+ rows, and wide rows up to 130.
const SHAPES: &[(usize, usize)] = &[
    (1, 1),
    (1, 2),
    (3, 5),
    (67, 9),
    (641, 2),
    (5127, 3),
    (7, 64),
    (100, 130),
];

/// Logits in [−5, 5]; every 5th row shifted by +80 (stability), every 7th row all equal (ties).
fn logits(seed: u64, rows: usize, u: usize) -> Vec<f32> {
    let mut x = uniform(&mut rng(seed), rows * u, -5.0, 5.0);
    for r in 0..rows {
        let row = &mut x[r * u..(r + 1) * u];
        if r % 5 == 4 {
            row.iter_mut().for_each(|v| *v += 80.0);
        }
        if r % 7 == 6 {
            row.iter_mut().for_each(|v| *v = 1.25);
        }
    }
    x
}

fn dims(rows: usize, u: usize) -> [(&'static str, usize); 2] {
    [("row", rows), ("action", u)]
}

#[test]
fn softmax_forward_matches_cpu() {
    let Some(g) = gpu("softmax_forward_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = logits(si as u64, rows, u);
        let mut want = vec![0.0; rows * u];
        cpu::softmax::softmax_forward(&x, &mut want, rows, u);
        let gy = g.zeros(rows * u, "y");
        gpu::softmax::softmax_forward(&g, &g.upload(&x, "x"), &gy, rows, u);
        let name = format!("softmax_forward {rows}x{u}");
        // Each output is e^(x−m) divided by a U-term sum.
        assert_close(
            &name,
            &g.read(&gy),
            &want,
            &dims(rows, u),
            atol_for_sum(u),
            RTOL,
        );
        for r in want.chunks_exact(u) {
            let s: f32 = r.iter().sum();
            assert!((s - 1.0).abs() < 1e-5 * u as f32, "{name}: row sums to {s}");
        }
    }
}

#[test]
fn log_softmax_forward_matches_cpu() {
    let Some(g) = gpu("log_softmax_forward_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = logits(10 + si as u64, rows, u);
        let mut want = vec![0.0; rows * u];
        cpu::softmax::log_softmax_forward(&x, &mut want, rows, u);
        let gy = g.zeros(rows * u, "y");
        gpu::softmax::log_softmax_forward(&g, &g.upload(&x, "x"), &gy, rows, u);
        let name = format!("log_softmax_forward {rows}x{u}");
        // log of a U-term sum: relative error of the sum becomes absolute error here.
        assert_close(
            &name,
            &g.read(&gy),
            &want,
            &dims(rows, u),
            atol_for_sum(u),
            RTOL,
        );
    }
}

#[test]
fn softmax_backward_matches_cpu() {
    let Some(g) = gpu("softmax_backward_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = logits(20 + si as u64, rows, u);
        let mut y = vec![0.0; rows * u];
        cpu::softmax::softmax_forward(&x, &mut y, rows, u);
        let dy = uniform(&mut rng(30 + si as u64), rows * u, -1.0, 1.0);
        let mut want = vec![0.0; rows * u];
        cpu::softmax::softmax_backward(&y, &dy, &mut want, rows, u);
        let gdx = g.upload(&vec![5.0f32; rows * u], "dx"); // written, not accumulated
        gpu::softmax::softmax_backward(&g, &g.upload(&y, "y"), &g.upload(&dy, "dy"), &gdx, rows, u);
        let name = format!("softmax_backward {rows}x{u}");
        assert_close(
            &name,
            &g.read(&gdx),
            &want,
            &dims(rows, u),
            atol_for_sum(u),
            RTOL,
        );
    }
}

#[test]
fn log_softmax_backward_matches_cpu() {
    let Some(g) = gpu("log_softmax_backward_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = logits(40 + si as u64, rows, u);
        let mut y = vec![0.0; rows * u];
        cpu::softmax::log_softmax_forward(&x, &mut y, rows, u);
        let dy = uniform(&mut rng(50 + si as u64), rows * u, -1.0, 1.0);
        let mut want = vec![0.0; rows * u];
        cpu::softmax::log_softmax_backward(&y, &dy, &mut want, rows, u);
        let gdx = g.upload(&vec![5.0f32; rows * u], "dx");
        gpu::softmax::log_softmax_backward(
            &g,
            &g.upload(&y, "y"),
            &g.upload(&dy, "dy"),
            &gdx,
            rows,
            u,
        );
        let name = format!("log_softmax_backward {rows}x{u}");
        // Σ dy over U terms, times e^y ≤ 1.
        assert_close(
            &name,
            &g.read(&gdx),
            &want,
            &dims(rows, u),
            atol_for_sum(u),
            RTOL,
        );
    }
}

#[test]
fn entropy_forward_matches_cpu() {
    let Some(g) = gpu("entropy_forward_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = logits(60 + si as u64, rows, u);
        let mut want = vec![0.0; rows];
        cpu::softmax::entropy_forward(&x, &mut want, rows, u);
        let gh = g.zeros(rows, "H");
        gpu::softmax::entropy_forward(&g, &g.upload(&x, "x"), &gh, rows, u);
        let name = format!("entropy_forward {rows}x{u}");
        // H is a U-term sum of terms |p log p| ≤ 1/e.
        assert_close(
            &name,
            &g.read(&gh),
            &want,
            &[("row", rows)],
            atol_for_sum(u),
            RTOL,
        );
        // Bounds: 0 ≤ H ≤ log U, with equality at the uniform (tied) rows.
        for (r, &h) in want.iter().enumerate() {
            let hmax = (u as f32).ln();
            assert!(
                h >= -1e-6 && h <= hmax + 1e-5,
                "{name}: H[{r}] = {h} outside [0, {hmax}]"
            );
            if r % 7 == 6 {
                assert!(
                    (h - hmax).abs() < 1e-5,
                    "{name}: tied row {r} has H = {h} ≠ log U"
                );
            }
        }
    }
}

#[test]
fn entropy_backward_matches_cpu() {
    let Some(g) = gpu("entropy_backward_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = logits(70 + si as u64, rows, u);
        let dh = uniform(&mut rng(80 + si as u64), rows, -1.0, 1.0);
        let mut want = vec![0.0; rows * u];
        cpu::softmax::entropy_backward(&x, &dh, &mut want, rows, u);
        let gdx = g.upload(&vec![5.0f32; rows * u], "dx");
        gpu::softmax::entropy_backward(&g, &g.upload(&x, "x"), &g.upload(&dh, "dH"), &gdx, rows, u);
        let name = format!("entropy_backward {rows}x{u}");
        assert_close(
            &name,
            &g.read(&gdx),
            &want,
            &dims(rows, u),
            atol_for_sum(u),
            RTOL,
        );
    }
}

#[test]
fn softmax_backward_gradcheck_f64() {
    let (rows, u) = (4, 6);
    let mut r = rng(5);
    let x = uniform64(&mut r, rows * u, -3.0, 3.0);
    let gy = uniform64(&mut r, rows * u, -1.0, 1.0);
    let gh = uniform64(&mut r, rows, -1.0, 1.0);
    let n = rows * u;

    let mut y = vec![0.0; n];
    cpu::softmax::softmax_forward(&x, &mut y, rows, u);
    let mut dx = vec![0.0; n];
    cpu::softmax::softmax_backward(&y, &gy, &mut dx, rows, u);
    let f = |x: &[f64]| {
        let mut y = vec![0.0; n];
        cpu::softmax::softmax_forward(x, &mut y, rows, u);
        dot(&y, &gy)
    };
    grad_check("softmax_backward", &x, &dx, f, n);

    cpu::softmax::log_softmax_forward(&x, &mut y, rows, u);
    cpu::softmax::log_softmax_backward(&y, &gy, &mut dx, rows, u);
    let f = |x: &[f64]| {
        let mut y = vec![0.0; n];
        cpu::softmax::log_softmax_forward(x, &mut y, rows, u);
        dot(&y, &gy)
    };
    grad_check("log_softmax_backward", &x, &dx, f, n);

    cpu::softmax::entropy_backward(&x, &gh, &mut dx, rows, u);
    let f = |x: &[f64]| {
        let mut h = vec![0.0; rows];
        cpu::softmax::entropy_forward(x, &mut h, rows, u);
        dot(&h, &gh)
    };
    grad_check("entropy_backward", &x, &dx, f, n);
}

#[test]
fn categorical_weight_table_and_values() {
    // The table is what its doc says (f64 is exact enough: no entry is near a .5 tie).
    for (i, &c) in EXP2_Q31.iter().enumerate() {
        let want = (2f64.powi(31) * 2f64.powf(-((1u32 << i) as f64) / 65536.0)).round();
        assert_eq!(c as f64, want, "EXP2_Q31[{i}]");
    }
    assert_eq!(cat_weight(0.0), 1 << 24);
    assert_eq!(cat_weight(-1000.0), 0);
    assert_eq!(cat_weight(f32::NEG_INFINITY), 0);
    // w ≈ 2^24·e^d: truncating −d·log2(e)·2^16 makes w at most 2^(1/65536) ≈ 1 + 1.06e-5 too
    // large; the Q31 products and the final >> 7 lose at most ~2 units.
    for i in 0..20_000 {
        let d = -(i as f32) * 0.001;
        let w = cat_weight(d) as f64;
        let exact = 2f64.powi(24) * (d as f64).exp();
        assert!(
            w >= exact * (1.0 - 2e-6) - 2.0 && w <= exact * (1.0 + 1.3e-5) + 2.0,
            "cat_weight({d}) = {w}, 2^24·e^d = {exact}"
        );
    }
}

/// Logit rows for the samplers: random rows plus rows with an action masked by −1e30, and
/// near-ties (differences of one f32 ulp).
fn sampler_logits(seed: u64, rows: usize, u: usize) -> Vec<f32> {
    let mut x = logits(seed, rows, u);
    for r in 0..rows {
        let row = &mut x[r * u..(r + 1) * u];
        match r % 11 {
            3 => row[r % u] = -1e30,
            8 if u > 1 => row[1] = f32::from_bits(row[0].to_bits() + 1),
            _ => {}
        }
    }
    x
}

#[test]
fn categorical_weights_matches_cpu() {
    let Some(g) = gpu("categorical_weights_matches_cpu") else {
        return;
    };
    for (si, &(rows, u)) in SHAPES.iter().enumerate() {
        let x = sampler_logits(90 + si as u64, rows, u);
        let mut want = vec![0u32; rows * u];
        cpu::softmax::categorical_weights(&x, &mut want, rows, u);
        let gw = g.zeros(rows * u, "w");
        gpu::softmax::categorical_weights(&g, &g.upload(&x, "x"), &gw, rows, u);
        let name = format!("categorical_weights {rows}x{u}");
        assert_equal_u32(&name, &g.read_u32(&gw), &want, &dims(rows, u));
    }
}

#[test]
fn categorical_sample_matches_cpu() {
    let Some(g) = gpu("categorical_sample_matches_cpu") else {
        return;
    };
    let keys = [[2023u32, 5, 0, 0], [1, 2, 3, 4], [u32::MAX, 0, 0, 77]];
    for (si, &(rows, u)) in SHAPES.iter().chain(&[(6007, 2), (5003, 9)]).enumerate() {
        let x = sampler_logits(110 + si as u64, rows, u);
        let gx = g.upload(&x, "x");
        for (ki, key) in keys.iter().enumerate() {
            for ctr in [0u32, 1, 987_654] {
                let mut want = vec![0u32; rows];
                cpu::softmax::categorical_sample(&x, &mut want, rows, u, *key, ctr);
                let ga = g.upload(&vec![u32::MAX; rows], "actions");
                gpu::softmax::categorical_sample(&g, &gx, &ga, rows, u, *key, ctr);
                let name = format!("categorical_sample {rows}x{u} key {ki} ctr {ctr}");
                assert_equal_u32(&name, &g.read_u32(&ga), &want, &[("row", rows)]);
                for (r, &a) in want.iter().enumerate() {
                    assert!((a as usize) < u, "{name}: action {a} ≥ U at row {r}");
                    if r % 11 == 3 && u > 1 {
                        assert_ne!(a as usize, r % u, "{name}: masked action drawn at row {r}");
                    }
                }
            }
        }
    }
}

#[test]
fn categorical_sample_frequencies_cpu() {
    // Empirical frequencies against softmax in f64, with rows varying the key (a = row) and,
    // separately, one row varying the counter. Bound: 6σ of a binomial frequency plus the
    // weights' ~1.1e-5 relative quantisation.
    const N: usize = 400_000;
    let cases: &[&[f32]] = &[
        &[0.3, -0.2],
        &[2.0, 0.0, -1.0],
        &[0.5, -1.5, 1.0, 0.0, -0.25, 2.5, -3.0, 0.75, 0.1],
        &[-8.0, 0.0, -8.0, -1e30],
    ];
    for (ci, &row) in cases.iter().enumerate() {
        let u = row.len();
        let m = row.iter().fold(f64::MIN, |m, &v| m.max(v as f64));
        let e: Vec<f64> = row.iter().map(|&v| (v as f64 - m).exp()).collect();
        let s: f64 = e.iter().sum();
        let p: Vec<f64> = e.iter().map(|v| v / s).collect();
        let x: Vec<f32> = (0..N).flat_map(|_| row.iter().copied()).collect();
        let mut by_row = vec![0u32; N];
        cpu::softmax::categorical_sample(&x, &mut by_row, N, u, [7, 1, 0, 3], 11);
        let by_ctr: Vec<u32> = (0..N as u32)
            .map(|c| {
                let mut a = [0u32];
                cpu::softmax::categorical_sample(row, &mut a, 1, u, [7, 2, 0, 3], c);
                a[0]
            })
            .collect();
        for (what, acts) in [("rows", &by_row), ("counters", &by_ctr)] {
            let mut count = vec![0usize; u];
            for &a in acts.iter() {
                count[a as usize] += 1;
            }
            for j in 0..u {
                let f = count[j] as f64 / N as f64;
                let tol = 6.0 * (p[j] * (1.0 - p[j]) / N as f64).sqrt() + 1.2e-5 * p[j] + 1e-9;
                assert!(
                    (f - p[j]).abs() <= tol,
                    "case {ci} over {what}: action {j} frequency {f}, softmax {} (tol {tol:e})",
                    p[j]
                );
            }
        }
    }
}
