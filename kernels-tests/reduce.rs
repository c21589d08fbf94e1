//! `reduce` family: GPU vs CPU for every reduction at sizes around the block edges (1, 255, 256,
//! 257) and past them (100 003, 2²⁰ + 5; C ∈ {1, 3, 128}), exact non-finite counts, and the CPU
//! blocked sums against naive f64 sums. Reductions have no backward.

mod common;
use ac2c_gpu::cpu;
use ac2c_gpu::gpu;
use common::*;

const NS: &[usize] = &[1, 255, 256, 257, 100_003, (1 << 20) + 5];
const COLS: &[usize] = &[1, 3, 128];

/// Naive f64 column sums of f32 data (the reference for the CPU blocked order).
fn naive_cols(x: &[f32], rows: usize, cols: usize, square: bool) -> Vec<f64> {
    let mut s = vec![0.0f64; cols];
    for r in 0..rows {
        for c in 0..cols {
            let v = x[r * cols + c] as f64;
            s[c] += if square { v * v } else { v };
        }
    }
    s
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

#[test]
fn sum_rows_matches_cpu() {
    let Some(g) = gpu("sum_rows_matches_cpu") else {
        return;
    };
    for (si, &rows) in NS.iter().enumerate() {
        for &cols in COLS {
            if rows * cols > 1 << 24 {
                continue; // 2²⁰×128 floats is 512 MiB, past llvmpipe's 128 MiB binding limit
            }
            let mut r = rng(si as u64 * 10 + cols as u64);
            let x = uniform(&mut r, rows * cols, -1.0, 1.0);
            let mut want = vec![0.0f32; cols];
            cpu::reduce::sum_rows(&x, &mut want, rows, cols);
            let name = format!("sum_rows {rows}x{cols}");
            let dims = [("col", cols)];
            // Terms are O(1): a length-R sum in f32 carries ~√R·ε of rounding (atol_for_sum).
            let e_naive = assert_close(
                &format!("{name} cpu vs naive f64"),
                &want,
                &to_f32(&naive_cols(&x, rows, cols, false)),
                &dims,
                atol_for_sum(rows),
                RTOL,
            );
            let gx = g.upload(&x, "x");
            let out = g.upload(&vec![7.0f32; cols], "out"); // written, not accumulated
            gpu::reduce::sum_rows(&g, &gx, &out, rows, cols, None);
            let e_gpu = assert_close(&name, &g.read(&out), &want, &dims, atol_for_sum(rows), RTOL);
            eprintln!("  {name}: gpu-cpu {e_gpu:e}, cpu-naive {e_naive:e}");
        }
    }
}

#[test]
fn sum_all_matches_cpu() {
    let Some(g) = gpu("sum_all_matches_cpu") else {
        return;
    };
    for (si, &n) in NS.iter().enumerate() {
        let x = uniform(&mut rng(100 + si as u64), n, -1.0, 1.0);
        let want = cpu::reduce::sum_all(&x, n);
        let naive = naive_cols(&x, n, 1, false)[0] as f32;
        let name = format!("sum_all n={n}");
        assert_close(
            &format!("{name} cpu vs naive"),
            &[want],
            &[naive],
            &[],
            atol_for_sum(n),
            RTOL,
        );
        let gx = g.upload(&x, "x");
        let out = g.upload(&[7.0f32], "out");
        // A caller-provided scratch of exactly scratch_len words.
        let scratch = g.zeros(gpu::reduce::scratch_len(n, 1).max(1), "scratch");
        gpu::reduce::sum_all(&g, &gx, &out, n, Some(&scratch));
        let e = assert_close(&name, &g.read(&out), &[want], &[], atol_for_sum(n), RTOL);
        eprintln!("  {name}: gpu-cpu {e:e}");
    }
}

#[test]
fn sum_squares_and_global_norm_match_cpu() {
    let Some(g) = gpu("sum_squares_and_global_norm_match_cpu") else {
        return;
    };
    for (si, &n) in NS.iter().enumerate() {
        let x = uniform(&mut rng(200 + si as u64), n, -1.0, 1.0);
        let ss = cpu::reduce::sum_squares(&x, n);
        let norm = cpu::reduce::global_norm(&x, n);
        assert_eq!(norm, ss.sqrt(), "global_norm is √sum_squares on the CPU");
        let gx = g.upload(&x, "x");
        let (gss, gnorm) = (g.upload(&[7.0f32], "ss"), g.upload(&[7.0f32], "norm"));
        // Both in one encoder, sharing one scratch buffer (recorded in order).
        let scratch = g.zeros(gpu::reduce::scratch_len(n, 1).max(1), "scratch");
        gpu::reduce::sum_squares(&g, &gx, &gss, n, Some(&scratch));
        gpu::reduce::global_norm(&g, &gx, &gnorm, n, Some(&scratch));
        // Σx² of n terms in [0, 1): sum-of-n rounding, relative to the O(n) result via RTOL.
        let e1 = assert_close(
            &format!("sum_squares n={n}"),
            &g.read(&gss),
            &[ss],
            &[],
            atol_for_sum(n),
            RTOL,
        );
        let e2 = assert_close(
            &format!("global_norm n={n}"),
            &g.read(&gnorm),
            &[norm],
            &[],
            ATOL,
            RTOL,
        );
        eprintln!("  n={n}: sum_squares gpu-cpu {e1:e}, global_norm gpu-cpu {e2:e}");
    }
}

#[test]
fn global_norm_matches_naive_f64() {
    // CPU composite check: the blocked f32 norm against √(Σ g²) summed naively in f64. The worst
    // case relative error of the blocked sum of positive terms is (block + NB)·ε ≈ 1.3e-4 at
    // n = 2²⁰; random rounding makes it ~√(block + NB)·ε, far inside RTOL.
    for (si, &n) in NS.iter().enumerate() {
        let mut r = rng(300 + si as u64);
        // Gradient-like magnitudes spanning several decades.
        let x: Vec<f32> = uniform(&mut r, n, -1.0, 1.0)
            .iter()
            .enumerate()
            .map(|(i, v)| v * 10f32.powi((i % 7) as i32 - 4))
            .collect();
        let naive = naive_cols(&x, n, 1, true)[0].sqrt();
        let got = cpu::reduce::global_norm(&x, n) as f64;
        let rel = (got - naive).abs() / naive;
        eprintln!("  n={n}: norm {naive:.6e}, rel err {rel:e}");
        assert!(
            rel <= RTOL as f64,
            "global_norm n={n}: {got} vs naive f64 {naive} (rel {rel:e})"
        );
        // At f64 the blocked order agrees with the naive sum to f64 rounding.
        let x64 = f64s(&x);
        let got64 = cpu::reduce::global_norm(&x64, n);
        assert!(
            (got64 - naive).abs() <= 1e-12 * naive,
            "f64 global_norm n={n}: {got64} vs {naive}"
        );
    }
}

#[test]
fn count_nonfinite_matches_cpu() {
    let Some(g) = gpu("count_nonfinite_matches_cpu") else {
        return;
    };
    for (si, &n) in NS.iter().enumerate() {
        let mut x = uniform(&mut rng(400 + si as u64), n, -1.0, 1.0);
        // Finite values that look special: the largest finite, subnormals, −0.
        let finite_edge = [
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE / 4.0,
            -0.0,
            f32::EPSILON,
        ];
        for (k, v) in finite_edge.iter().enumerate() {
            let i = (k * 37) % n;
            x[i] = *v;
        }
        // Non-finite ones: NaN (quiet and a signalling payload, both signs), ±Inf, at spread
        // positions including the first and the last; distinct positions only.
        let bad = [
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7f80_0001),
            f32::INFINITY,
            f32::NEG_INFINITY,
        ];
        let mut expect = 0u32;
        if n >= 5 * 13 {
            for (k, v) in bad.iter().enumerate() {
                let i = if k == 0 {
                    0
                } else if k == 4 {
                    n - 1
                } else {
                    1 + k * (n / 5)
                };
                x[i] = *v;
                expect += 1;
            }
        } else if n > 1 {
            x[n - 1] = f32::NAN;
            expect = 1;
        }
        let want = cpu::reduce::count_nonfinite(&x, n);
        assert_eq!(want, expect, "cpu count_nonfinite n={n}");
        let gx = g.upload(&x, "x");
        let out = g.upload(&[7u32], "count");
        gpu::reduce::count_nonfinite(&g, &gx, &out, n, None);
        assert_equal_u32(
            &format!("count_nonfinite n={n}"),
            &g.read_u32(&out),
            &[want],
            &[],
        );
    }
    // All finite, and all Inf.
    let zeros = vec![0.0f32; 3000];
    let infs = vec![f32::INFINITY; 3000];
    for (what, x, want) in [("finite", &zeros, 0u32), ("inf", &infs, 3000)] {
        assert_eq!(cpu::reduce::count_nonfinite(x, x.len()), want, "cpu {what}");
        let (gx, out) = (g.upload(x, "x"), g.zeros(1, "count"));
        gpu::reduce::count_nonfinite(&g, &gx, &out, x.len(), None);
        assert_equal_u32(
            &format!("count_nonfinite all {what}"),
            &g.read_u32(&out),
            &[want],
            &[],
        );
    }
}

#[test]
fn block_order_is_two_passes_near_sqrt() {
    // The shared blocking rule: ≤ 256 rows is one pass; blocks are multiples of 256; neither
    // pass walks much more than √R values.
    assert_eq!(cpu::reduce::num_blocks(1), 1);
    assert_eq!(cpu::reduce::num_blocks(256), 1);
    assert_eq!(cpu::reduce::num_blocks(257), 2);
    for &n in NS {
        let (b, nb) = (cpu::reduce::block_rows(n), cpu::reduce::num_blocks(n));
        assert_eq!(b % 256, 0);
        assert!(
            b * nb >= n && b * (nb - 1) < n.max(1),
            "n={n}: {nb} blocks of {b}"
        );
        let root = (n as f64).sqrt();
        assert!(
            (b as f64) < root + 256.0 && (nb as f64) <= root + 1.0,
            "n={n}: {nb}×{b}"
        );
    }
}
