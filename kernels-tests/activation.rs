//! `activation` family: relu, leaky_relu, tanh, sigmoid forward/backward and concat, split, add,
//! fill — GPU vs CPU on awkward lengths, finite-difference checks of the CPU backwards in f64,
//! and the concat∘split round trip.

mod common;
use ac2c_gpu::cpu::activation::Act;
use ac2c_gpu::cpu::simd::{with_level, Level};
use ac2c_gpu::{cpu, gpu};
use common::*;

/// Flat lengths: 1, one under and one over the 64-lane mark, and a million (off the 256 grid).
const LENGTHS: &[usize] = &[1, 63, 65, 1_000_003];

/// Inputs in [−6, 6] with exact zeros and saturating values (±40) sprinkled in.
fn inputs(seed: u64, n: usize) -> Vec<f32> {
    let mut x = uniform(&mut rng(seed), n, -6.0, 6.0);
    for (i, v) in x.iter_mut().enumerate() {
        match i % 17 {
            3 => *v = 0.0,
            7 => *v = 40.0,
            11 => *v = -40.0,
            _ => {}
        }
    }
    x
}

fn forward_matches_cpu(act: Act) {
    let name = act.forward_name();
    let Some(g) = gpu(&format!("{name}_matches_cpu")) else {
        return;
    };
    for &n in LENGTHS {
        let x = inputs(n as u64, n);
        let mut want = vec![0.0; n];
        cpu::activation::forward(act, &x, &mut want);
        let (gx, gy) = (g.upload(&x, "x"), g.zeros(n, "y"));
        gpu::activation::forward(&g, act, &gx, &gy, n);
        let err = assert_close(
            &format!("{name} n={n}"),
            &g.read(&gy),
            &want,
            &[("i", n)],
            ATOL,
            RTOL,
        );
        eprintln!("  {name} n={n}: max err {err:e}");
    }
}

fn backward_matches_cpu(act: Act) {
    let name = act.backward_name();
    let Some(g) = gpu(&format!("{name}_matches_cpu")) else {
        return;
    };
    for &n in LENGTHS {
        let x = inputs(10 + n as u64, n);
        let mut y = vec![0.0; n];
        cpu::activation::forward(act, &x, &mut y);
        let dy = uniform(&mut rng(20 + n as u64), n, -1.0, 1.0);
        let mut want = vec![0.0; n];
        cpu::activation::backward(act, &y, &dy, &mut want);
        let (gy, gdy) = (g.upload(&y, "y"), g.upload(&dy, "dy"));
        // dx is written: start from garbage to catch a `+=`.
        let gdx = g.upload(&vec![7.0f32; n], "dx");
        gpu::activation::backward(&g, act, &gy, &gdy, &gdx, n);
        let err = assert_close(
            &format!("{name} n={n}"),
            &g.read(&gdx),
            &want,
            &[("i", n)],
            ATOL,
            RTOL,
        );
        eprintln!("  {name} n={n}: max err {err:e}");
    }
}

#[test]
fn relu_forward_matches_cpu() {
    forward_matches_cpu(Act::Relu)
}
#[test]
fn leaky_relu_forward_matches_cpu() {
    forward_matches_cpu(Act::LeakyRelu)
}
#[test]
fn tanh_forward_matches_cpu() {
    forward_matches_cpu(Act::Tanh)
}
#[test]
fn sigmoid_forward_matches_cpu() {
    forward_matches_cpu(Act::Sigmoid)
}
#[test]
fn relu_backward_matches_cpu() {
    backward_matches_cpu(Act::Relu)
}
#[test]
fn leaky_relu_backward_matches_cpu() {
    backward_matches_cpu(Act::LeakyRelu)
}
#[test]
fn tanh_backward_matches_cpu() {
    backward_matches_cpu(Act::Tanh)
}
#[test]
fn sigmoid_backward_matches_cpu() {
    backward_matches_cpu(Act::Sigmoid)
}

#[test]
fn activation_known_values() {
    // The definitions themselves (so that a sign or slope slip on both sides is still caught).
    let x = [-2.0f64, -0.5, 0.0, 0.5, 3.0];
    let mut y = [0.0; 5];
    cpu::activation::relu_forward(&x, &mut y);
    assert_eq!(y, [0.0, 0.0, 0.0, 0.5, 3.0]);
    cpu::activation::leaky_relu_forward(&x, &mut y);
    assert_eq!(y, [-0.02, -0.005, 0.0, 0.5, 3.0]);
    cpu::activation::tanh_forward(&x, &mut y);
    assert!((y[4] - 0.995054753686730).abs() < 1e-12 && y[2] == 0.0 && (y[0] + y[4]) != 0.0);
    cpu::activation::sigmoid_forward(&x, &mut y);
    assert!((y[0] - 0.119202922022118).abs() < 1e-12 && y[2] == 0.5);
}

#[test]
fn activation_backward_gradcheck_f64() {
    let n = 40;
    // Keep |x| ≥ 0.05 so the finite differences never straddle the relu kinks.
    let x: Vec<f64> = uniform64(&mut rng(3), n, 0.05, 3.0)
        .iter()
        .enumerate()
        .map(|(i, v)| if i % 2 == 0 { -v } else { *v })
        .collect();
    let gy = uniform64(&mut rng(4), n, -1.0, 1.0);
    for act in Act::ALL {
        let loss = |x: &[f64]| {
            let mut y = vec![0.0; n];
            cpu::activation::forward(act, x, &mut y);
            dot(&y, &gy)
        };
        let mut y = vec![0.0; n];
        cpu::activation::forward(act, &x, &mut y);
        let mut dx = vec![0.0; n];
        cpu::activation::backward(act, &y, &gy, &mut dx);
        grad_check(act.backward_name(), &x, &dx, loss, n);
    }
}

/// (rows, source width, destination width, column offset): B = 1, width 1, the actor's
/// [c0; c1; c2] concatenation, an odd full-width copy.
const PLUMBING: &[(usize, usize, usize, usize)] = &[
    (1, 3, 8, 5),
    (3, 1, 5, 4),
    (67, 128, 384, 128),
    (641, 7, 7, 0),
    (5127, 33, 100, 50),
];

#[test]
fn concat_matches_cpu() {
    let Some(g) = gpu("concat_matches_cpu") else {
        return;
    };
    for (si, &(rows, cols, wide, off)) in PLUMBING.iter().enumerate() {
        let src = uniform(&mut rng(si as u64), rows * cols, -1.0, 1.0);
        // The other columns must stay as they were: start from random values.
        let dst0 = uniform(&mut rng(50 + si as u64), rows * wide, -1.0, 1.0);
        let mut want = dst0.clone();
        cpu::activation::concat(&src, &mut want, rows, cols, wide, off);
        let (gs, gd) = (g.upload(&src, "src"), g.upload(&dst0, "dst"));
        gpu::activation::concat(&g, &gs, &gd, rows, cols, wide, off);
        let name = format!("concat {rows}x{cols} -> {rows}x{wide} @{off}");
        assert_close(
            &name,
            &g.read(&gd),
            &want,
            &[("row", rows), ("col", wide)],
            0.0,
            0.0,
        );
        // And the CPU result is what concat means.
        for r in 0..rows {
            for c in 0..wide {
                let w = if (off..off + cols).contains(&c) {
                    src[r * cols + c - off]
                } else {
                    dst0[r * wide + c]
                };
                assert_eq!(want[r * wide + c], w, "{name}: cpu at row {r} col {c}");
            }
        }
    }
}

#[test]
fn split_matches_cpu() {
    let Some(g) = gpu("split_matches_cpu") else {
        return;
    };
    for (si, &(rows, cols, wide, off)) in PLUMBING.iter().enumerate() {
        let src = uniform(&mut rng(100 + si as u64), rows * wide, -1.0, 1.0);
        let dst0 = uniform(&mut rng(150 + si as u64), rows * cols, -1.0, 1.0);
        for accumulate in [false, true] {
            let mut want = dst0.clone();
            cpu::activation::split(&src, &mut want, rows, wide, off, cols, accumulate);
            for r in 0..rows {
                for c in 0..cols {
                    let s = src[r * wide + off + c];
                    let w = if accumulate {
                        dst0[r * cols + c] + s
                    } else {
                        s
                    };
                    assert_eq!(want[r * cols + c], w, "cpu split at row {r} col {c}");
                }
            }
            let (gs, gd) = (g.upload(&src, "src"), g.upload(&dst0, "dst"));
            gpu::activation::split(&g, &gs, &gd, rows, wide, off, cols, accumulate);
            let name = format!("split {rows}x{wide}[{off}..+{cols}] accumulate={accumulate}");
            assert_close(
                &name,
                &g.read(&gd),
                &want,
                &[("row", rows), ("col", cols)],
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn concat_split_round_trip() {
    // [a; b; c] then split back: bit-exact copies on both backends; B = 1 included.
    let Some(g) = gpu("concat_split_round_trip") else {
        return;
    };
    for rows in [1, 67, 1000] {
        let widths = [128, 1, 255];
        let wide: usize = widths.iter().sum();
        let parts: Vec<Vec<f32>> = widths
            .iter()
            .enumerate()
            .map(|(i, &w)| uniform(&mut rng(rows as u64 * 10 + i as u64), rows * w, -1.0, 1.0))
            .collect();
        let gd = g.zeros(rows * wide, "cat");
        let mut cat = vec![0.0f32; rows * wide];
        let mut off = 0;
        for (p, &w) in parts.iter().zip(&widths) {
            cpu::activation::concat(p, &mut cat, rows, w, wide, off);
            gpu::activation::concat(&g, &g.upload(p, "part"), &gd, rows, w, wide, off);
            off += w;
        }
        assert_close(
            "round trip: concatenation",
            &g.read(&gd),
            &cat,
            &[],
            0.0,
            0.0,
        );
        let mut off = 0;
        for (p, &w) in parts.iter().zip(&widths) {
            let mut back = vec![0.0f32; rows * w];
            cpu::activation::split(&cat, &mut back, rows, wide, off, w, false);
            assert_eq!(&back, p, "cpu round trip B={rows} width {w}");
            let gb = g.zeros(rows * w, "back");
            gpu::activation::split(&g, &gd, &gb, rows, wide, off, w, false);
            assert_eq!(&g.read(&gb), p, "gpu round trip B={rows} width {w}");
            off += w;
        }
    }
}

#[test]
fn add_matches_cpu() {
    let Some(g) = gpu("add_matches_cpu") else {
        return;
    };
    for &n in LENGTHS {
        let x = uniform(&mut rng(200 + n as u64), n, -1.0, 1.0);
        let y0 = uniform(&mut rng(300 + n as u64), n, -1.0, 1.0);
        for alpha in [1.0f32, -0.37] {
            let mut want = y0.clone();
            cpu::activation::add(&x, &mut want, alpha);
            assert_eq!(want[0], y0[0] + alpha * x[0]);
            let (gx, gy) = (g.upload(&x, "x"), g.upload(&y0, "y"));
            gpu::activation::add(&g, &gx, &gy, n, alpha);
            assert_close(
                &format!("add n={n} alpha={alpha}"),
                &g.read(&gy),
                &want,
                &[("i", n)],
                ATOL,
                RTOL,
            );
        }
    }
}

/// y ⊙= x with masks (exact 0/1) and general factors: one rounding per element on both sides,
/// so the results are equal.
#[test]
fn mul_matches_cpu() {
    let Some(g) = gpu("mul_matches_cpu") else {
        return;
    };
    for &n in LENGTHS {
        let mask: Vec<f32> = (0..n).map(|i| (i % 3 != 1) as u8 as f32).collect();
        let x = uniform(&mut rng(400 + n as u64), n, -2.0, 2.0);
        let y0 = uniform(&mut rng(500 + n as u64), n, -1.0, 1.0);
        for (what, x) in [("mask", mask), ("factor", x)] {
            let mut want = y0.clone();
            cpu::activation::mul(&x, &mut want);
            for i in 0..n.min(100) {
                assert_eq!(want[i], y0[i] * x[i], "mul CPU at {i}");
            }
            let (gx, gy) = (g.upload(&x, "x"), g.upload(&y0, "y"));
            gpu::activation::mul(&g, &gx, &gy, n);
            assert_close(
                &format!("mul {what} n={n}"),
                &g.read(&gy),
                &want,
                &[("i", n)],
                0.0,
                0.0,
            );
        }
    }
}

#[test]
fn fill_matches_cpu() {
    let Some(g) = gpu("fill_matches_cpu") else {
        return;
    };
    // The last length needs more than 65 535 workgroups of 256: the grid folds into 2-D.
    for n in [1, 63, 65, 1_000_003, 65_535 * 256 + 1000] {
        let mut want = vec![0.0f32; n];
        cpu::activation::fill(&mut want, 1.5);
        assert!(want.iter().all(|&v| v == 1.5));
        let gy = g.upload(&vec![-3.0f32; n], "y");
        gpu::activation::fill(&g, &gy, n, 1.5);
        assert_close(
            &format!("fill n={n}"),
            &g.read(&gy),
            &want,
            &[("i", n)],
            0.0,
            0.0,
        );
    }
    // A view: only its words change.
    let gy = g.upload(&[9.0f32; 200], "y");
    gpu::activation::fill(&g, &gy.slice(64, 100), 100, -1.0);
    let got = g.read(&gy);
    let want: Vec<f32> = (0..200)
        .map(|i| if (64..164).contains(&i) { -1.0 } else { 9.0 })
        .collect();
    assert_eq!(got, want);
}

#[test]
fn threshold_matches_cpu() {
    let Some(g) = gpu("threshold_matches_cpu") else {
        return;
    };
    for n in [1usize, 63, 65, 5127] {
        let mut r = rng(900 + n as u64);
        let mut p = uniform(&mut r, n, 0.0, 1.0);
        p[0] = 0.3; // exactly at the threshold: not open (strict >)
        let mut want = vec![9.0; n];
        cpu::activation::threshold(&p, &mut want, 0.3);
        assert_eq!(want[0], 0.0, "p == T must give z = 0");
        let gp = g.upload(&p, "p");
        let gz = g.upload(&vec![9.0f32; n], "z");
        gpu::activation::threshold(&g, &gp, &gz, n, 0.3);
        let got = g.read(&gz);
        assert!(
            got.iter().all(|&v| v == 0.0 || v == 1.0),
            "threshold outputs must be 0 or 1"
        );
        assert_close("threshold", &got, &want, &[("i", n)], 0.0, 0.0);
        let opened = want.iter().filter(|&&v| v == 1.0).count();
        assert!(
            n < 10 || (opened > 0 && opened < n),
            "a random p in [0,1) should open some gates"
        );
    }
}

#[test]
fn scale_rows_matches_cpu() {
    let Some(g) = gpu("scale_rows_matches_cpu") else {
        return;
    };
    for &(rows, cols) in &[(1usize, 1usize), (3, 5), (67, 128), (641, 7)] {
        let mut r = rng(1000 + rows as u64);
        let x = uniform(&mut r, rows * cols, -1.0, 1.0);
        let s: Vec<f32> = (0..rows).map(|i| [0.0, 1.0, -0.5][i % 3]).collect();
        let y0 = uniform(&mut r, rows * cols, -1.0, 1.0);
        for acc in [false, true] {
            let mut want = y0.clone();
            cpu::activation::scale_rows(&x, &s, &mut want, rows, cols, acc);
            // Against the formula, element by element.
            for i in 0..rows * cols {
                let f = x[i] * s[i / cols];
                let expect = if acc { y0[i] + f } else { f };
                assert_eq!(want[i], expect, "scale_rows CPU at {i}");
            }
            let (gx, gs, gy) = (g.upload(&x, "x"), g.upload(&s, "s"), g.upload(&y0, "y"));
            gpu::activation::scale_rows(&g, &gx, &gs, &gy, rows, cols, acc);
            assert_close(
                "scale_rows",
                &g.read(&gy),
                &want,
                &[("row", rows), ("col", cols)],
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn activation_fast_path_matches_reference() {
    // The CPU backend's f32 forward (polynomial exp) against the libm reference, every act.
    for act in [Act::Relu, Act::LeakyRelu, Act::Tanh, Act::Sigmoid] {
        let x = inputs(77, 100_003);
        let (mut want, mut got) = (vec![0.0; x.len()], vec![0.0; x.len()]);
        cpu::activation::forward(act, &x, &mut want);
        cpu::activation::forward_f32(act, &x, &mut got);
        // ≤ 2 ulp of values in [−1, 1] (tanh, sigmoid): 2.4e-7 absolute.
        assert_close(
            &format!("{act:?} fast vs reference"),
            &got,
            &want,
            &[("i", x.len())],
            2.4e-7,
            0.0,
        );
    }
}

/// The CPU backward (one vectorised loop per activation) against `Act::df` element by element,
/// bit for bit, every act, at every vector level this CPU has. y holds values that sit on each
/// activation's branch points (0, −0, tiny positives and negatives) besides random ones, and the
/// length is not a multiple of any vector width or of the parallel chunk.
#[test]
fn activation_backward_is_the_formula_at_every_level() {
    let n = 100_003;
    let mut y = inputs(78, n);
    let special = [
        0.0f32,
        -0.0,
        1e-30,
        -1e-30,
        1.0,
        -1.0,
        f32::MIN_POSITIVE,
        0.5,
    ];
    for (i, v) in y.iter_mut().enumerate().step_by(7) {
        *v = special[(i / 7) % special.len()];
    }
    let dy = inputs(79, n);
    for level in Level::available() {
        for act in Act::ALL {
            let want: Vec<f32> = y.iter().zip(&dy).map(|(&y, &g)| act.df(y, g)).collect();
            let mut got = vec![f32::NAN; n];
            with_level(level, || cpu::activation::backward(act, &y, &dy, &mut got));
            for i in 0..n {
                assert_eq!(
                    got[i].to_bits(),
                    want[i].to_bits(),
                    "{act:?} at {level:?}, element {i} (y {}, dy {})",
                    y[i],
                    dy[i]
                );
            }
        }
    }
}

#[test]
fn cast_u32_f32_matches_cpu() {
    let Some(g) = gpu("cast_u32_f32_matches_cpu") else {
        return;
    };
    for n in [1usize, 63, 257, 5127] {
        let x: Vec<u32> = (0..n as u32)
            .map(|i| i.wrapping_mul(2654435761) % 7)
            .collect();
        let mut want = vec![0.0f32; n];
        cpu::activation::cast_u32_f32(&x, &mut want);
        assert!(want.iter().zip(&x).all(|(&w, &v)| w == v as f32));
        let gx = g.upload(&x, "x");
        let gy = g.upload(&vec![9.0f32; n], "y");
        gpu::activation::cast_u32_f32(&g, &gx, &gy, n);
        assert_close("cast_u32_f32", &g.read(&gy), &want, &[("i", n)], 0.0, 0.0);
    }
}

#[test]
fn argmax_rows_matches_cpu() {
    let Some(g) = gpu("argmax_rows_matches_cpu") else {
        return;
    };
    for (rows, cols) in [(1usize, 1usize), (65, 2), (300, 3), (1031, 7)] {
        let mut r = rng(77 + rows as u64);
        let mut x = uniform(&mut r, rows * cols, -1.0, 1.0);
        // A tie for the maximum in row 0 (cols ≥ 2) must pick the lower index.
        if cols >= 2 {
            x[0] = 2.0;
            x[1] = 2.0;
        }
        let mut want = vec![u32::MAX; rows];
        cpu::activation::argmax_rows(&x, &mut want, cols);
        for (row, &a) in want.iter().enumerate() {
            let v = &x[row * cols..(row + 1) * cols];
            assert!(
                v.iter().all(|&y| y <= v[a as usize]),
                "row {row}: not the max"
            );
        }
        if cols >= 2 {
            assert_eq!(want[0], 0, "ties go to the lowest index");
        }
        let gx = g.upload(&x, "x");
        let ga = g.upload(&vec![u32::MAX; rows], "a");
        gpu::activation::argmax_rows(&g, &gx, &ga, rows, cols);
        assert_equal_u32("argmax_rows", &g.read_u32(&ga), &want, &[("row", rows)]);
    }
}
