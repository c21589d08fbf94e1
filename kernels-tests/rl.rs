//! `rl` family: gather_rows, controller_label, discounted_returns — GPU vs CPU on awkward shapes
//! (and through the Backend trait), each CPU function against a plain loop written here. None
//! has a backward (they build inputs and targets of the losses), so no gradient checks.

mod common;
use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
use ac2c_gpu::{cpu, gpu};
use common::*;
use rand::Rng;

/// (M rows gathered, C words per row, S source rows).
const GATHER_SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (63, 7, 200),
    (65, 280, 129),
    (1000, 3, 5),
    (4099, 29, 10_000),
];

/// Source words: arbitrary 32-bit patterns (NaN payloads, denormals, u32 indices alike).
fn words(seed: u64, n: usize) -> Vec<u32> {
    let mut r = rng(seed);
    let mut v: Vec<u32> = (0..n).map(|_| r.random()).collect();
    for (i, w) in v.iter_mut().enumerate() {
        match i % 13 {
            1 => *w = 0x7FC0_1234, // quiet NaN with a payload
            5 => *w = 0x0000_0003, // f32 denormal
            9 => *w = 0x8000_0000, // −0
            _ => {}
        }
    }
    v
}

fn indices(seed: u64, m: usize, s: usize) -> Vec<u32> {
    let mut r = rng(seed);
    let mut idx: Vec<u32> = (0..m).map(|_| r.random_range(0..s as u32)).collect();
    // Both ends of the source and a repeat.
    idx[0] = (s - 1) as u32;
    if m > 2 {
        idx[1] = 0;
        idx[2] = idx[0];
    }
    idx
}

fn gather_loop(src: &[u32], idx: &[u32], cols: usize) -> Vec<u32> {
    let mut out = Vec::with_capacity(idx.len() * cols);
    for &j in idx {
        let j = j as usize;
        out.extend_from_slice(&src[j * cols..(j + 1) * cols]);
    }
    out
}

#[test]
fn gather_rows_cpu_matches_loop() {
    for &(m, c, s) in GATHER_SHAPES {
        let src = words(m as u64, s * c);
        let idx = indices(7 + m as u64, m, s);
        let mut got = vec![0u32; m * c];
        cpu::rl::gather_rows(&src, &idx, &mut got, m, c);
        assert_equal_u32(
            &format!("gather_rows cpu m={m} c={c}"),
            &got,
            &gather_loop(&src, &idx, c),
            &[("m", m), ("c", c)],
        );
    }
}

#[test]
#[should_panic(expected = "src holds only 5 rows")]
fn gather_rows_cpu_rejects_an_index_past_the_source() {
    let src = vec![0.0f32; 5 * 3];
    let mut dst = vec![0.0f32; 2 * 3];
    cpu::rl::gather_rows(&src, &[4, 5], &mut dst, 2, 3);
}

#[test]
fn gather_rows_matches_cpu() {
    let Some(g) = gpu("gather_rows_matches_cpu") else {
        return;
    };
    for &(m, c, s) in GATHER_SHAPES {
        let src = words(m as u64, s * c);
        let idx = indices(7 + m as u64, m, s);
        let mut want = vec![0u32; m * c];
        cpu::rl::gather_rows(&src, &idx, &mut want, m, c);
        let (gs, gi) = (g.upload(&src, "src"), g.upload(&idx, "idx"));
        // Limits: the adapter's (one piece), and small ones that cut src and dst into several
        // row pieces of 64 (or 128) rows.
        let full = (g.limits().max_storage_buffer_binding_size / 4) as usize;
        for limit in [full, 64 * c, 130 * c] {
            // Prefilled with a marker so an unwritten row shows.
            let gd = g.upload(&vec![0xDEAD_BEEFu32; m * c], "dst");
            gpu::rl::gather_rows_within(&g, limit, &gs, &gi, &gd, m, c);
            assert_equal_u32(
                &format!("gather_rows m={m} c={c} s={s} limit={limit}"),
                &g.read_u32(&gd),
                &want,
                &[("m", m), ("c", c)],
            );
        }
    }
}

/// A threshold for which no row's squared distance is within a relative 1e-4 of t² (so an FMA
/// contraction on the GPU cannot flip a label), near the median distance so both labels occur.
fn tie_free_threshold(a1: &[f32], a2: &[f32], rows: usize, u: usize) -> f32 {
    let sq: Vec<f64> = (0..rows)
        .map(|r| {
            (0..u)
                .map(|c| (a1[r * u + c] as f64 - a2[r * u + c] as f64).powi(2))
                .sum()
        })
        .collect();
    let mut sorted = sq.clone();
    sorted.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    let med = sorted[rows / 2].sqrt() as f32;
    for k in 0..1000 {
        let t = med * (1.0 + 0.0137 * k as f32) + 1e-3;
        let t2 = (t * t) as f64;
        if sq.iter().all(|&s| (s - t2).abs() > 1e-4 * t2) {
            return t;
        }
    }
    panic!("no tie-free threshold found");
}

fn label_loop(a1: &[f32], a2: &[f32], rows: usize, u: usize, t: f32) -> Vec<f32> {
    (0..rows)
        .map(|r| {
            let d: f64 = (0..u)
                .map(|c| (a1[r * u + c] as f64 - a2[r * u + c] as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            if d > t as f64 {
                1.0
            } else {
                0.0
            }
        })
        .collect()
}

#[test]
fn controller_label_matches_cpu() {
    let g = gpu("controller_label_matches_cpu");
    for &(rows, u) in &[(1usize, 2usize), (63, 1), (65, 2), (1000, 5), (4099, 2)] {
        let mut r = rng(rows as u64 * 3 + u as u64);
        let a1 = uniform(&mut r, rows * u, -1.0, 1.0);
        let a2 = uniform(&mut r, rows * u, -1.0, 1.0);
        let t = tie_free_threshold(&a1, &a2, rows, u);
        let mut want = vec![0.0; rows];
        cpu::rl::controller_label(&a1, &a2, &mut want, rows, u, t);
        // The CPU against ‖a1 − a2‖ > t in f64 (no row is near the tie).
        assert_close(
            &format!("controller_label cpu rows={rows} u={u}"),
            &want,
            &label_loop(&a1, &a2, rows, u, t),
            &[("b", rows)],
            0.0,
            0.0,
        );
        if rows > 10 {
            let ones = want.iter().filter(|&&l| l == 1.0).count();
            assert!(ones > 0 && ones < rows, "both labels occur");
        }
        if let Some(g) = &g {
            let (g1, g2, gl) = (
                g.upload(&a1, "a1"),
                g.upload(&a2, "a2"),
                g.upload(&vec![f32::NAN; rows], "label"),
            );
            gpu::rl::controller_label(g, &g1, &g2, &gl, rows, u, t);
            assert_close(
                &format!("controller_label rows={rows} u={u}"),
                &g.read(&gl),
                &want,
                &[("b", rows)],
                0.0,
                0.0,
            );
        }
    }
}

/// Constructed rows with exactly representable distances: an exact tie (‖d‖ = t, strict >
/// gives 0), identical actions (0 even at t = 0), a tiny difference at t = 0 (1), and clear
/// cases on either side, U = 2. Exact on both backends (every step is exact in f32).
#[test]
fn controller_label_constructed_cases() {
    let cases: &[([f32; 2], [f32; 2], f32, f32)] = &[
        ([0.5, 0.25], [0.0, 0.25], 0.5, 0.0), // tie: d = (0.5, 0), t = 0.5
        ([0.3, -0.7], [0.3, -0.7], 0.0, 0.0), // identical, t = 0
        ([0.0, 0.0], [0.0, 0.0009765625], 0.0, 1.0), // d = 2⁻¹⁰ > 0
        ([1.0, 1.0], [0.25, 0.0], 1.0, 1.0),  // d² = 0.5625 + 1 > 1
        ([0.75, 0.0], [0.0, 0.0], 1.0, 0.0),  // 0.5625 < 1
        ([-1.0, -1.0], [1.0, 1.0], 2.75, 1.0), // 8 > 7.5625
        ([-1.0, -1.0], [1.0, 1.0], 2.875, 0.0), // 8 < 8.265625
    ];
    let rows = cases.len();
    let a1: Vec<f32> = cases.iter().flat_map(|c| c.0).collect();
    let a2: Vec<f32> = cases.iter().flat_map(|c| c.1).collect();
    let want: Vec<f32> = cases.iter().map(|c| c.3).collect();
    let g = gpu("controller_label_constructed_cases").map(GpuBackend::new);
    let cb = CpuBackend::new();
    // Per-row thresholds: one call per case.
    let run = |be: &dyn Fn(usize, f32) -> f32| -> Vec<f32> {
        (0..rows).map(|i| be(i, cases[i].2)).collect()
    };
    fn one<B: Backend>(be: &B, a1: &[f32], a2: &[f32], t: f32) -> f32 {
        let (b1, b2, l) = (be.upload(a1, "a1"), be.upload(a2, "a2"), be.zeros(1, "l"));
        be.controller_label(&b1, &b2, &l, 1, 2, t);
        be.read(&l)[0]
    }
    let got_cpu = run(&|i, t| one(&cb, &a1[2 * i..2 * i + 2], &a2[2 * i..2 * i + 2], t));
    assert_close("controller_label cpu cases", &got_cpu, &want, &[], 0.0, 0.0);
    if let Some(gb) = &g {
        let got = run(&|i, t| one(gb, &a1[2 * i..2 * i + 2], &a2[2 * i..2 * i + 2], t));
        assert_close("controller_label gpu cases", &got, &want, &[], 0.0, 0.0);
    }
}

/// The recurrence as written in DESIGN §4, in f64, one row at a time.
fn returns_loop(r: &[f32], cont: &[f32], steps: usize, rows: usize, gamma: f32) -> Vec<f32> {
    let mut g = vec![0.0f32; steps * rows];
    for b in 0..rows {
        let mut next = 0.0f64;
        for t in (0..steps).rev() {
            let i = t * rows + b;
            next = if t == steps - 1 {
                r[i] as f64
            } else {
                r[i] as f64 + gamma as f64 * cont[i + rows] as f64 * next
            };
            g[i] = next as f32;
        }
    }
    g
}

fn returns_inputs(steps: usize, rows: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rg = rng(seed);
    let r = uniform(&mut rg, steps * rows, -1.0, 1.0);
    // Mostly continuing; about one in eight steps starts a new agent (TJ: a car enters).
    let cont: Vec<f32> = (0..steps * rows)
        .map(|_| if rg.random_range(0..8) == 0 { 0.0 } else { 1.0 })
        .collect();
    (r, cont)
}

const RETURN_SHAPES: &[(usize, usize)] = &[(1, 1), (1, 65), (2, 63), (60, 130), (80, 1001)];

#[test]
fn discounted_returns_cpu_matches_loop() {
    for &(steps, rows) in RETURN_SHAPES {
        let (r, cont) = returns_inputs(steps, rows, steps as u64 * 7 + rows as u64);
        let mut got = vec![f32::NAN; steps * rows];
        cpu::rl::discounted_returns(&r, &cont, &mut got, steps, rows, 0.99);
        // f32 against f64: a sum of up to T rounded terms of size ≤ 1.
        assert_close(
            &format!("discounted_returns cpu T={steps} B={rows}"),
            &got,
            &returns_loop(&r, &cont, steps, rows, 0.99),
            &[("t", steps), ("b", rows)],
            atol_for_sum(steps),
            RTOL,
        );
        if steps == 1 {
            assert_eq!(got, r, "T = 1: g = r");
        }
    }
}

#[test]
fn discounted_returns_matches_cpu() {
    let Some(g) = gpu("discounted_returns_matches_cpu") else {
        return;
    };
    for &(steps, rows) in RETURN_SHAPES {
        let (r, cont) = returns_inputs(steps, rows, steps as u64 * 7 + rows as u64);
        for gamma in [0.99f32, 0.0, 1.0] {
            let mut want = vec![0.0; steps * rows];
            cpu::rl::discounted_returns(&r, &cont, &mut want, steps, rows, gamma);
            let (gr, gc, gg) = (
                g.upload(&r, "r"),
                g.upload(&cont, "cont"),
                g.upload(&vec![f32::NAN; steps * rows], "g"),
            );
            gpu::rl::discounted_returns(&g, &gr, &gc, &gg, steps, rows, gamma);
            // Same order of operations; only FMA contraction may differ (≤ 1 ulp per step).
            let err = assert_close(
                &format!("discounted_returns T={steps} B={rows} γ={gamma}"),
                &g.read(&gg),
                &want,
                &[("t", steps), ("b", rows)],
                atol_for_sum(steps),
                RTOL,
            );
            eprintln!("  T={steps} B={rows} γ={gamma}: max err {err:e}");
        }
    }
}

/// The three kernels and `mul` through `CpuBackend` and `GpuBackend` (the trait's wiring).
#[test]
fn rl_backend_methods_match_between_backends() {
    let Some(g) = gpu("rl_backend_methods_match_between_backends") else {
        return;
    };
    fn scenario<B: Backend>(be: &B) -> Vec<(&'static str, Vec<u32>)> {
        let (m, c, s) = (67, 9, 150);
        let src = be.upload_u32(&words(1, s * c), "src");
        let idx = be.upload_u32(&indices(2, m, s), "idx");
        let dst = be.zeros(m * c, "dst");
        be.gather_rows(&src, &idx, &dst, m, c);
        let mut out = vec![("gather_rows", be.read_u32(&dst))];
        let mut r = rng(3);
        let (rows, u) = (130, 2);
        let a1 = uniform(&mut r, rows * u, -1.0, 1.0);
        let a2 = uniform(&mut r, rows * u, -1.0, 1.0);
        let t = tie_free_threshold(&a1, &a2, rows, u);
        let (b1, b2, l) = (
            be.upload(&a1, "a1"),
            be.upload(&a2, "a2"),
            be.zeros(rows, "l"),
        );
        be.controller_label(&b1, &b2, &l, rows, u, t);
        out.push(("controller_label", be.read_u32(&l)));
        let (steps, rb) = (5, 70);
        let (rv, cv) = returns_inputs(steps, rb, 4);
        let (rr, cc, gg) = (
            be.upload(&rv, "r"),
            be.upload(&cv, "cont"),
            be.zeros(steps * rb, "g"),
        );
        be.discounted_returns(&rr, &cc, &gg, steps, rb, 0.9);
        // Compared below with a tolerance (read as f32 bits).
        out.push(("discounted_returns", be.read_u32(&gg)));
        let y = be.upload(&uniform(&mut r, 300, -2.0, 2.0), "y");
        be.mul(&cc, &y, 300);
        out.push(("mul", be.read_u32(&y)));
        out
    }
    let (want, got) = (scenario(&CpuBackend::new()), scenario(&GpuBackend::new(g)));
    for ((name, w), (_, gv)) in want.into_iter().zip(got) {
        if name == "discounted_returns" {
            let f = |v: &[u32]| v.iter().map(|&b| f32::from_bits(b)).collect::<Vec<_>>();
            assert_close(name, &f(&gv), &f(&w), &[], atol_for_sum(5), RTOL);
        } else {
            assert_equal_u32(name, &gv, &w, &[]);
        }
    }
}
