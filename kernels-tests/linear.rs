//! `linear` family: GPU (both matmul variants) vs CPU, CPU fast path vs plain loops, and the
//! finite-difference check of the CPU backward in f64.

mod common;
use ac2c_gpu::cpu;
use ac2c_gpu::gpu::{self, linear::Variant};
use common::*;

/// (rows, in, out): K = 1, sizes off the 4/64 tiles, the actor's shapes, a 10⁵+ row batch.
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (3, 5, 7),
    (67, 29, 33),
    (130, 384, 128),
    (641, 128, 128),
    (5, 512, 3),
    (100_003, 17, 512),
];

fn inputs(
    seed: u64,
    rows: usize,
    din: usize,
    dout: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut r = rng(seed);
    let x = uniform(&mut r, rows * din, -1.0, 1.0);
    let w = uniform(&mut r, dout * din, -1.0, 1.0);
    let b = uniform(&mut r, dout, -1.0, 1.0);
    let dy = uniform(&mut r, rows * dout, -1.0, 1.0);
    (x, w, b, dy)
}

/// Seeded inputs of a layer over blocks of `widths` columns: each block [rows, width], W
/// [dout, Σ widths] and b [dout], all U(−1, 1), and the RNG to draw more from.
fn cat_inputs(
    seed: u64,
    rows: usize,
    widths: &[usize],
    dout: usize,
) -> (Vec<Vec<f32>>, Vec<f32>, Vec<f32>, rand::rngs::StdRng) {
    let mut r = rng(seed);
    let xs = widths
        .iter()
        .map(|&c| uniform(&mut r, rows * c, -1.0, 1.0))
        .collect();
    let din: usize = widths.iter().sum();
    let w = uniform(&mut r, dout * din, -1.0, 1.0);
    let b = uniform(&mut r, dout, -1.0, 1.0);
    (xs, w, b, r)
}

#[test]
fn linear_forward_matches_cpu() {
    let Some(g) = gpu("linear_forward_matches_cpu") else {
        return;
    };
    for (si, &(rows, din, dout)) in SHAPES.iter().enumerate() {
        let (x, w, b, _) = inputs(si as u64, rows, din, dout);
        let mut want = vec![0.0; rows * dout];
        cpu::linear::forward(&x, &w, &b, &mut want, rows, din, dout);
        for v in [Variant::Register4, Variant::Register, Variant::Shared] {
            let (gx, gw, gb) = (g.upload(&x, "x"), g.upload(&w, "w"), g.upload(&b, "b"));
            let gy = g.zeros(rows * dout, "y");
            gpu::linear::forward_with(&g, v, &gx, &gw, &gb, &gy, rows, din, dout);
            let got = g.read(&gy);
            let err = assert_close(
                &format!("linear_forward {v:?} {rows}x{din}->{dout}"),
                &got,
                &want,
                &[("row", rows), ("out", dout)],
                atol_for_sum(din),
                RTOL,
            );
            eprintln!("  {v:?} {rows}x{din}->{dout}: max err {err:e}");
        }
    }
}

#[test]
fn linear_backward_matches_cpu() {
    let Some(g) = gpu("linear_backward_matches_cpu") else {
        return;
    };
    for (si, &(rows, din, dout)) in SHAPES.iter().enumerate() {
        let (x, w, _, dy) = inputs(100 + si as u64, rows, din, dout);
        // Parameter gradients accumulate: start from non-zero values to check `+=`.
        let mut r = rng(200 + si as u64);
        let dw0 = uniform(&mut r, dout * din, -1.0, 1.0);
        let db0 = uniform(&mut r, dout, -1.0, 1.0);
        let (mut dx, mut dw, mut db) = (vec![0.0; rows * din], dw0.clone(), db0.clone());
        cpu::linear::backward(
            &x,
            &w,
            &dy,
            Some(&mut dx),
            &mut dw,
            &mut db,
            rows,
            din,
            dout,
        );
        for v in [Variant::Register4, Variant::Register, Variant::Shared] {
            let (gx, gw, gdy) = (g.upload(&x, "x"), g.upload(&w, "w"), g.upload(&dy, "dy"));
            let gdx = g.zeros(rows * din, "dx");
            let (gdw, gdb) = (g.upload(&dw0, "dw"), g.upload(&db0, "db"));
            gpu::linear::backward_with(
                &g,
                v,
                &gx,
                &gw,
                &gdy,
                Some(&gdx),
                &gdw,
                &gdb,
                rows,
                din,
                dout,
            );
            let name = format!("{v:?} {rows}x{din}->{dout}");
            assert_close(
                &format!("linear dx {name}"),
                &g.read(&gdx),
                &dx,
                &[("row", rows), ("in", din)],
                atol_for_sum(dout),
                RTOL,
            );
            assert_close(
                &format!("linear dW {name}"),
                &g.read(&gdw),
                &dw,
                &[("out", dout), ("in", din)],
                atol_for_sum(rows),
                RTOL,
            );
            assert_close(
                &format!("linear db {name}"),
                &g.read(&gdb),
                &db,
                &[("out", dout)],
                atol_for_sum(rows),
                RTOL,
            );
        }
    }
}

#[test]
fn linear_fast_path_matches_naive() {
    for (si, &(rows, din, dout)) in SHAPES.iter().enumerate() {
        if rows * din * dout > 50_000_000 {
            continue; // the naive loops would dominate the test time; 641×128×128 covers threading
        }
        let (x, w, b, dy) = inputs(300 + si as u64, rows, din, dout);
        let (mut y0, mut y1) = (vec![0.0; rows * dout], vec![0.0; rows * dout]);
        cpu::linear::forward_naive(&x, &w, &b, &mut y0, rows, din, dout);
        cpu::linear::forward(&x, &w, &b, &mut y1, rows, din, dout);
        let dims = [("row", rows), ("out", dout)];
        assert_close(
            "linear forward fast vs naive",
            &y1,
            &y0,
            &dims,
            atol_for_sum(din),
            RTOL,
        );
        let (mut dx0, mut dw0, mut db0) = (
            vec![0.0; rows * din],
            vec![0.5; dout * din],
            vec![0.5; dout],
        );
        let (mut dx1, mut dw1, mut db1) = (dx0.clone(), dw0.clone(), db0.clone());
        cpu::linear::backward_naive(
            &x,
            &w,
            &dy,
            Some(&mut dx0),
            &mut dw0,
            &mut db0,
            rows,
            din,
            dout,
        );
        cpu::linear::backward(
            &x,
            &w,
            &dy,
            Some(&mut dx1),
            &mut dw1,
            &mut db1,
            rows,
            din,
            dout,
        );
        assert_close(
            "linear dx fast vs naive",
            &dx1,
            &dx0,
            &[("row", rows), ("in", din)],
            atol_for_sum(dout),
            RTOL,
        );
        assert_close(
            "linear dW fast vs naive",
            &dw1,
            &dw0,
            &[("out", dout), ("in", din)],
            atol_for_sum(rows),
            RTOL,
        );
        assert_close(
            "linear db fast vs naive",
            &db1,
            &db0,
            &[("out", dout)],
            atol_for_sum(rows),
            RTOL,
        );
    }
}

#[test]
fn linear_backward_gradcheck_f64() {
    let (rows, din, dout) = (5, 7, 3);
    let mut r = rng(7);
    let x = uniform64(&mut r, rows * din, -1.0, 1.0);
    let w = uniform64(&mut r, dout * din, -1.0, 1.0);
    let b = uniform64(&mut r, dout, -1.0, 1.0);
    let gy = uniform64(&mut r, rows * dout, -1.0, 1.0);
    let loss = |x: &[f64], w: &[f64], b: &[f64]| {
        let mut y = vec![0.0; rows * dout];
        cpu::linear::forward_naive(x, w, b, &mut y, rows, din, dout);
        dot(&y, &gy)
    };
    let (mut dx, mut dw, mut db) = (
        vec![0.0; rows * din],
        vec![0.0; dout * din],
        vec![0.0; dout],
    );
    cpu::linear::backward_naive(
        &x,
        &w,
        &gy,
        Some(&mut dx),
        &mut dw,
        &mut db,
        rows,
        din,
        dout,
    );
    grad_check("linear dx", &x, &dx, |v| loss(v, &w, &b), 1000);
    grad_check("linear dW", &w, &dw, |v| loss(&x, v, &b), 1000);
    grad_check("linear db", &b, &db, |v| loss(&x, &w, v), 1000);
}

/// The input-only backward (the critic in the actor's step): GPU (every variant) = CPU on the
/// awkward shapes, CPU fast = plain loops, and equal to `backward`'s dx; accumulated (dx += dy·W,
/// the q, k and v of one input) = the written one added to the start, on both backends.
#[test]
fn linear_backward_input_matches_cpu() {
    let g = gpu("linear_backward_input_matches_cpu");
    for (si, &(rows, din, dout)) in SHAPES.iter().enumerate() {
        let (x, w, _, dy) = inputs(400 + si as u64, rows, din, dout);
        let mut want = vec![0.0; rows * din];
        cpu::linear::backward_input(&w, &dy, &mut want, rows, din, dout, false);
        // The dx of the full backward is computed the same way: bit-equal.
        let (mut dx, mut dw, mut db) = (
            vec![0.0; rows * din],
            vec![0.0; dout * din],
            vec![0.0; dout],
        );
        cpu::linear::backward(
            &x,
            &w,
            &dy,
            Some(&mut dx),
            &mut dw,
            &mut db,
            rows,
            din,
            dout,
        );
        assert!(
            dx == want,
            "{rows}x{din}->{dout}: backward_input != backward's dx"
        );
        if rows * din * dout <= 50_000_000 {
            let mut naive = vec![0.0; rows * din];
            cpu::linear::backward_input_naive(&w, &dy, &mut naive, rows, din, dout, false);
            assert_close(
                &format!("linear dx (input only) fast vs naive {rows}x{din}->{dout}"),
                &want,
                &naive,
                &[("row", rows), ("in", din)],
                atol_for_sum(dout),
                RTOL,
            );
        }
        // Accumulated (dx += dy·W): dx0 + the written dx, fast and plain loops.
        let dx0 = uniform(&mut rng(450 + si as u64), rows * din, -1.0, 1.0);
        let mut acc = dx0.clone();
        cpu::linear::backward_input(&w, &dy, &mut acc, rows, din, dout, true);
        let sum: Vec<f32> = dx0.iter().zip(&want).map(|(a, b)| a + b).collect();
        let dims = [("row", rows), ("in", din)];
        let tol = atol_for_sum(dout);
        let what = format!("linear dx += (input only) {rows}x{din}->{dout}");
        assert_close(&what, &acc, &sum, &dims, tol, RTOL);
        if rows * din * dout <= 50_000_000 {
            let mut naive = dx0.clone();
            cpu::linear::backward_input_naive(&w, &dy, &mut naive, rows, din, dout, true);
            assert_close(&format!("{what} naive"), &naive, &sum, &dims, tol, RTOL);
        }
        let Some(g) = &g else { continue };
        for v in [Variant::Register4, Variant::Register, Variant::Shared] {
            let (gw, gdy) = (g.upload(&w, "w"), g.upload(&dy, "dy"));
            // Written, not accumulated: start from garbage.
            let gdx = g.upload(&vec![7.0f32; rows * din], "dx");
            gpu::linear::backward_input_with(g, v, &gw, &gdy, &gdx, rows, din, dout, false);
            assert_close(
                &format!("linear dx (input only) {v:?} {rows}x{din}->{dout}"),
                &g.read(&gdx),
                &want,
                &dims,
                tol,
                RTOL,
            );
            let gdx = g.upload(&dx0, "dx0");
            gpu::linear::backward_input_with(g, v, &gw, &gdy, &gdx, rows, din, dout, true);
            assert_close(
                &format!("{what} {v:?}"),
                &g.read(&gdx),
                &acc,
                &dims,
                tol,
                RTOL,
            );
        }
    }
}

#[test]
fn linear_backward_input_gradcheck_f64() {
    let (rows, din, dout) = (4, 6, 5);
    let mut r = rng(8);
    let x = uniform64(&mut r, rows * din, -1.0, 1.0);
    let w = uniform64(&mut r, dout * din, -1.0, 1.0);
    let b = uniform64(&mut r, dout, -1.0, 1.0);
    let gy = uniform64(&mut r, rows * dout, -1.0, 1.0);
    let mut dx = vec![0.0; rows * din];
    cpu::linear::backward_input_naive(&w, &gy, &mut dx, rows, din, dout, false);
    let loss = |x: &[f64]| {
        let mut y = vec![0.0; rows * dout];
        cpu::linear::forward_naive(x, &w, &b, &mut y, rows, din, dout);
        dot(&y, &gy)
    };
    grad_check("linear dx (input only)", &x, &dx, loss, 1000);
}

/// The row-masked forward (round two's projections under the learned gate), two weights sharing
/// one mask as k and v do: the CPU fast path (gather once, GEMM, scatter) = the plain loops, and
/// the GPU (rows listed on the device) = the CPU, with masks keeping no row, every row, and a
/// random third of them; masked rows are exactly 0.
#[test]
fn linear_forward_rows_matches_cpu() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    /// Both outputs of one call, starting from garbage (they are written, not accumulated).
    fn run<B: Backend>(
        be: &B,
        x: &[f32],
        ws: [&[f32]; 2],
        mask: &[f32],
        shape: (usize, usize, usize),
    ) -> Vec<Vec<f32>> {
        let (rows, din, dout) = shape;
        let (bx, bm) = (be.upload(x, "x"), be.upload(mask, "m"));
        let bw = ws.map(|w| be.upload(w, "w"));
        let by = [0, 1].map(|_| be.upload(&vec![7.0f32; rows * dout], "y"));
        let bt = be.zeros(rows * dout, "t");
        let (wr, yr) = ([&bw[0], &bw[1]], [&by[0], &by[1]]);
        be.linear_forward_rows(&bx, &wr, &bm, &yr, &bt, rows, din, dout);
        by.iter().map(|y| be.read(y)).collect()
    }
    let g = gpu("linear_forward_rows_matches_cpu").map(GpuBackend::new);
    let cb = CpuBackend::new();
    for (si, &(rows, din, dout)) in SHAPES.iter().enumerate() {
        if rows * din * dout > 50_000_000 {
            continue;
        }
        let (x, w, _, _) = inputs(500 + si as u64, rows, din, dout);
        let (_, w2, _, _) = inputs(700 + si as u64, rows, din, dout);
        let mut r = rng(600 + si as u64);
        let third: Vec<f32> = uniform(&mut r, rows, 0.0, 1.0)
            .into_iter()
            .map(|u| if u < 0.33 { 1.0 } else { 0.0 })
            .collect();
        for (mi, mask) in [vec![0.0; rows], vec![1.0; rows], third].iter().enumerate() {
            // The masked rows' inputs are NaN: neither backend may read them.
            let mut x = x.clone();
            for (row, &m) in mask.iter().enumerate() {
                if m == 0.0 {
                    x[row * din..(row + 1) * din].fill(f32::NAN);
                }
            }
            let shape = (rows, din, dout);
            let cpu_got = run(&cb, &x, [&w, &w2], mask, shape);
            let gpu_got = g.as_ref().map(|gb| {
                let first = run(gb, &x, [&w, &w2], mask, shape);
                // Twice in a row on the same scratch (the row list is rebuilt, not appended to).
                let second = run(gb, &x, [&w, &w2], mask, shape);
                (first, second)
            });
            for (j, wj) in [&w, &w2].into_iter().enumerate() {
                let mut want = vec![0.0; rows * dout];
                cpu::linear::forward_rows_naive(&x, wj, mask, &mut want, rows, din, dout);
                let name = format!("{rows}x{din}->{dout} mask {mi} weight {j}");
                assert_close(
                    &format!("linear_forward_rows cpu {name}"),
                    &cpu_got[j],
                    &want,
                    &[("row", rows), ("out", dout)],
                    atol_for_sum(din),
                    RTOL,
                );
                let masked_rows_are_zero = |got: &[f32], what: &str| {
                    for (row, &m) in mask.iter().enumerate() {
                        if m == 0.0 {
                            assert!(
                                got[row * dout..(row + 1) * dout].iter().all(|&v| v == 0.0),
                                "linear_forward_rows {what} {name}: masked row {row} is not 0"
                            );
                        }
                    }
                };
                masked_rows_are_zero(&cpu_got[j], "cpu");
                if let Some((first, second)) = &gpu_got {
                    assert_close(
                        &format!("linear_forward_rows gpu {name}"),
                        &first[j],
                        &cpu_got[j],
                        &[("row", rows), ("out", dout)],
                        atol_for_sum(din),
                        RTOL,
                    );
                    masked_rows_are_zero(&first[j], "gpu");
                    assert_eq!(
                        second[j], first[j],
                        "linear_forward_rows gpu {name}: a second call differs"
                    );
                }
            }
        }
    }
}

/// `linear_forward_cat` / `linear_backward_cat` (a linear layer over the column-wise
/// concatenation of blocks, the actor's and critic's heads and the controller) against the same
/// backend's concat + `linear_forward` / `linear_backward` + split on the materialised
/// concatenation: on the CPU in f32 (each block multiplies its own columns of W, so only the
/// summation order differs) and in bf16 where AMX exists (the A panels are packed from the blocks:
/// the forward is bit for bit the concatenation's), and on the GPU (the trait's composition).
/// The CPU gets empty `cat`/`dcat` buffers, as the models allocate them there: it must not touch
/// them. Widths off the 32-k blocks, a width-1 block, bias and no bias, some input gradients not
/// asked for, dW and db accumulating onto nonzero values, parameter gradients not asked for.
#[test]
fn linear_cat_matches_concat_then_linear() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    const CASES: &[(usize, &[usize], usize)] = &[
        (1, &[1, 1], 1),
        (67, &[29, 3, 17], 33),
        (130, &[128, 128, 128], 128),
        (641, &[128, 128], 128),
        (5, &[17, 2, 128], 7),
        (97, &[40, 1, 64], 65),
    ];
    struct Out {
        y: Vec<f32>,
        dxs: Vec<Vec<f32>>,
        dw: Vec<f32>,
        db: Vec<f32>,
    }
    /// One case's inputs; `want_dx[j]`: ask for block j's input gradient; `grads`: ask for dW
    /// and db (accumulating onto `dw0`, `db0`).
    struct Inputs<'a> {
        xs: &'a [Vec<f32>],
        widths: &'a [usize],
        w: &'a [f32],
        bias: Option<&'a [f32]>,
        dy: &'a [f32],
        dw0: &'a [f32],
        db0: &'a [f32],
        want_dx: &'a [bool],
        grads: bool,
        rows: usize,
        dout: usize,
    }
    /// `fused`: the cat ops; else the composition on an explicit concatenation.
    fn run<B: Backend>(be: &B, fused: bool, c: &Inputs) -> Out {
        let (rows, dout, widths) = (c.rows, c.dout, c.widths);
        let din: usize = widths.iter().sum();
        let bx: Vec<B::Buf> = c.xs.iter().map(|x| be.upload(x, "x")).collect();
        let blocks: Vec<(&B::Buf, usize)> = bx.iter().zip(widths).map(|(x, &w)| (x, w)).collect();
        // The fused ops get the scratch the models allocate; the composition a full one.
        let scratch = |l: &str| {
            if fused {
                be.cat_scratch(rows * din, l)
            } else {
                be.zeros(rows * din, l)
            }
        };
        let (cat, dcat) = (scratch("cat"), scratch("dcat"));
        let (bw, bdy) = (be.upload(c.w, "w"), be.upload(c.dy, "dy"));
        let bb = c.bias.map(|b| be.upload(b, "b"));
        let y = be.upload(&vec![7.0; rows * dout], "y");
        let dxs: Vec<Option<B::Buf>> = widths
            .iter()
            .zip(c.want_dx)
            .map(|(&w, &want)| want.then(|| be.upload(&vec![f32::NAN; rows * w], "dx")))
            .collect();
        let (dw, db) = (be.upload(c.dw0, "dw"), be.upload(c.db0, "db"));
        let dx_refs: Vec<Option<&B::Buf>> = dxs.iter().map(Option::as_ref).collect();
        if fused {
            be.linear_forward_cat(&blocks, &cat, &bw, bb.as_ref(), &y, rows, dout);
            let (gw, gb) = if c.grads {
                (Some(&dw), Some(&db))
            } else {
                (None, None)
            };
            be.linear_backward_cat(
                &blocks, &cat, &bw, &bdy, &dx_refs, &dcat, gw, gb, rows, dout,
            );
        } else {
            let mut off = 0;
            for &(x, w) in &blocks {
                be.concat(x, &cat, rows, w, din, off);
                off += w;
            }
            be.linear_forward(&cat, &bw, bb.as_ref(), &y, rows, din, dout);
            if c.grads {
                be.linear_backward(
                    &cat,
                    &bw,
                    &bdy,
                    Some(&dcat),
                    &dw,
                    Some(&db),
                    rows,
                    din,
                    dout,
                );
            } else {
                be.linear_backward_input(&bw, &bdy, &dcat, rows, din, dout);
            }
            let mut off = 0;
            for (&w, dx) in widths.iter().zip(&dx_refs) {
                if let Some(dx) = dx {
                    be.split(&dcat, dx, rows, din, off, w, false);
                }
                off += w;
            }
        }
        Out {
            y: be.read(&y),
            dxs: dxs
                .iter()
                .map(|d| d.as_ref().map(|d| be.read(d)).unwrap_or_default())
                .collect(),
            dw: be.read(&dw),
            db: be.read(&db),
        }
    }
    let cpu = CpuBackend::new();
    let bf16 = common::amx("linear_cat_matches_concat_then_linear (bf16)")
        .then(|| CpuBackend::bf16().expect("AMX is available"));
    let g = gpu("linear_cat_matches_concat_then_linear").map(GpuBackend::new);
    for (ci, &(rows, widths, dout)) in CASES.iter().enumerate() {
        let din: usize = widths.iter().sum();
        let (xs, w, b, mut r) = cat_inputs(900 + ci as u64, rows, widths, dout);
        let dy = uniform(&mut r, rows * dout, -1.0, 1.0);
        let (dw0, db0) = (
            uniform(&mut r, dout * din, -1.0, 1.0),
            uniform(&mut r, dout, -1.0, 1.0),
        );
        for variant in 0..2 {
            // Variant 0: bias, every dx, dW/db; variant 1: no bias, the middle dx only, no dW/db.
            let bias = (variant == 0).then_some(&b[..]);
            let want_dx: Vec<bool> = (0..widths.len())
                .map(|j| variant == 0 || j == widths.len() / 2)
                .collect();
            let grads = variant == 0;
            let inputs = Inputs {
                xs: &xs,
                widths,
                w: &w,
                bias,
                dy: &dy,
                dw0: &dw0,
                db0: &db0,
                want_dx: &want_dx,
                grads,
                rows,
                dout,
            };
            let check = |what: &str, be_name: &str, got: &Out, want: &Out, exact_y: bool| {
                let name = format!(
                    "{be_name} {what} case {ci} ({rows}, {widths:?} -> {dout}) variant {variant}"
                );
                if exact_y {
                    assert_eq!(got.y, want.y, "linear_forward_cat {name}: not bit for bit");
                }
                assert_close(
                    &format!("y {name}"),
                    &got.y,
                    &want.y,
                    &[("row", rows), ("out", dout)],
                    atol_for_sum(din),
                    RTOL,
                );
                for (j, (gd, wd)) in got.dxs.iter().zip(&want.dxs).enumerate() {
                    assert_eq!(gd.len(), if want_dx[j] { rows * widths[j] } else { 0 });
                    assert_close(
                        &format!("dx{j} {name}"),
                        gd,
                        wd,
                        &[],
                        atol_for_sum(dout),
                        RTOL,
                    );
                }
                assert_close(
                    &format!("dW {name}"),
                    &got.dw,
                    &want.dw,
                    &[("out", dout), ("in", din)],
                    atol_for_sum(rows),
                    RTOL,
                );
                assert_close(
                    &format!("db {name}"),
                    &got.db,
                    &want.db,
                    &[],
                    atol_for_sum(rows),
                    RTOL,
                );
                if !grads {
                    assert_eq!(got.dw, dw0, "{name}: dW changed without being asked for");
                }
            };
            let on_cpu = |be: &CpuBackend| (run(be, true, &inputs), run(be, false, &inputs));
            let (got, want) = on_cpu(&cpu);
            check("f32", "cpu", &got, &want, false);
            if let Some(bf) = &bf16 {
                let (got, want) = on_cpu(bf);
                check("bf16", "cpu-bf16", &got, &want, true);
            }
            if let Some(gb) = &g {
                let got = run(gb, true, &inputs);
                let (want, _) = on_cpu(&cpu);
                check("gpu vs cpu", "gpu", &got, &want, false);
            }
        }
    }
}

/// `linear_forward_relu` and `linear_forward_cat_relu` are the layer followed by relu, the same
/// bits on the CPU in f32 and in bf16 (where AMX exists; the relu is applied to each block of C
/// as the AMX kernel stores it: whole 32 × 32 blocks and edge blocks here), and the GPU's (the
/// trait's composition through `pre`) within the linear tolerance of the CPU's. The CPU must
/// leave `pre` alone. Shapes with whole and edge blocks, a thin one (3 outputs), bias and none;
/// inputs centred so that about half the outputs are negative (relu really cuts).
#[test]
fn linear_relu_is_the_layer_then_relu() {
    use ac2c_gpu::engine::{Act, Backend, CpuBackend, GpuBackend};
    const CASES: &[(usize, &[usize], usize)] = &[
        (641, &[128], 128),
        (67, &[29, 3], 33),
        (130, &[128, 128, 128], 128),
        (5, &[512], 3),
        (97, &[40, 1], 65),
    ];
    /// (fused, composed) outputs of one case; the fused op's `pre` comes back too.
    fn run<B: Backend>(
        be: &B,
        xs: &[Vec<f32>],
        widths: &[usize],
        w: &[f32],
        bias: Option<&[f32]>,
        rows: usize,
        dout: usize,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let din: usize = widths.iter().sum();
        let bx: Vec<B::Buf> = xs.iter().map(|x| be.upload(x, "x")).collect();
        let blocks: Vec<(&B::Buf, usize)> = bx.iter().zip(widths).map(|(x, &w)| (x, w)).collect();
        let bw = be.upload(w, "w");
        let bb = bias.map(|b| be.upload(b, "b"));
        let pre = be.upload(&vec![7.0; rows * dout], "pre");
        let y = be.upload(&vec![f32::NAN; rows * dout], "y");
        let (want_pre, want) = (be.zeros(rows * dout, "pre0"), be.zeros(rows * dout, "y0"));
        if blocks.len() == 1 {
            be.linear_forward_relu(blocks[0].0, &bw, bb.as_ref(), &pre, &y, rows, din, dout);
            be.linear_forward(blocks[0].0, &bw, bb.as_ref(), &want_pre, rows, din, dout);
        } else {
            let cat = be.cat_scratch(rows * din, "cat");
            be.linear_forward_cat_relu(&blocks, &cat, &bw, bb.as_ref(), &pre, &y, rows, dout);
            be.linear_forward_cat(&blocks, &cat, &bw, bb.as_ref(), &want_pre, rows, dout);
        }
        be.act_forward(Act::Relu, &want_pre, &want, rows * dout);
        (be.read(&y), be.read(&want), be.read(&pre))
    }
    let cpu = CpuBackend::new();
    let bf16 = common::amx("linear_relu_is_the_layer_then_relu (bf16)")
        .then(|| CpuBackend::bf16().expect("AMX is available"));
    let g = gpu("linear_relu_is_the_layer_then_relu").map(GpuBackend::new);
    for (ci, &(rows, widths, dout)) in CASES.iter().enumerate() {
        let din: usize = widths.iter().sum();
        let (xs, w, b, _) = cat_inputs(950 + ci as u64, rows, widths, dout);
        for bias in [Some(&b[..]), None] {
            let name = format!(
                "rows={rows} widths={widths:?} dout={dout} bias={}",
                bias.is_some()
            );
            let dims = [("row", rows), ("out", dout)];
            let (y, want, pre) = run(&cpu, &xs, widths, &w, bias, rows, dout);
            assert_close(
                &format!("relu fused f32 {name}"),
                &y,
                &want,
                &dims,
                0.0,
                0.0,
            );
            assert!(pre.iter().all(|&v| v == 7.0), "{name}: the CPU wrote pre");
            let cut = y.iter().filter(|&&v| v == 0.0).count();
            assert!(
                cut > y.len() / 5 && cut < y.len() * 4 / 5,
                "{name}: relu cut {cut} of {}",
                y.len()
            );
            if let Some(be) = &bf16 {
                let (y16, want16, pre16) = run(be, &xs, widths, &w, bias, rows, dout);
                assert_close(
                    &format!("relu fused bf16 {name}"),
                    &y16,
                    &want16,
                    &dims,
                    0.0,
                    0.0,
                );
                assert!(pre16.iter().all(|&v| v == 7.0), "{name}: bf16 wrote pre");
            }
            if let Some(g) = &g {
                let (yg, wantg, _) = run(g, &xs, widths, &w, bias, rows, dout);
                assert_close(
                    &format!("relu GPU composed {name}"),
                    &yg,
                    &wantg,
                    &dims,
                    0.0,
                    0.0,
                );
                assert_close(
                    &format!("relu GPU vs CPU {name}"),
                    &yg,
                    &y,
                    &dims,
                    atol_for_sum(din),
                    RTOL,
                );
            }
        }
    }
}

/// `linear_project_many` is `linear_forward` (no bias) per weight, the same bits on the CPU in
/// f32 and in bf16 (where AMX exists: x packed once for all the weights) and on the GPU (the
/// trait's loop).
#[test]
fn linear_project_many_is_each_projection() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    fn check<B: Backend>(be: &B, name: &str) {
        for (ci, &(rows, din, dout)) in [(641, 128, 128), (67, 29, 33), (5, 512, 3)]
            .iter()
            .enumerate()
        {
            let mut r = rng(980 + ci as u64);
            let x = be.upload(&uniform(&mut r, rows * din, -1.0, 1.0), "x");
            let ws: Vec<B::Buf> = (0..3)
                .map(|_| be.upload(&uniform(&mut r, dout * din, -1.0, 1.0), "w"))
                .collect();
            let ys: Vec<B::Buf> = (0..3)
                .map(|_| be.upload(&vec![f32::NAN; rows * dout], "y"))
                .collect();
            let wr: Vec<&B::Buf> = ws.iter().collect();
            let yr: Vec<&B::Buf> = ys.iter().collect();
            be.linear_project_many(&x, &wr, &yr, rows, din, dout);
            for (j, (w, y)) in ws.iter().zip(&ys).enumerate() {
                let want = be.zeros(rows * dout, "want");
                be.linear_forward(&x, w, None, &want, rows, din, dout);
                let dims = [("row", rows), ("out", dout)];
                assert_close(
                    &format!("{name} rows={rows} din={din} dout={dout} output {j}"),
                    &be.read(y),
                    &be.read(&want),
                    &dims,
                    0.0,
                    0.0,
                );
            }
        }
    }
    check(&CpuBackend::new(), "cpu");
    if common::amx("linear_project_many_is_each_projection (bf16)") {
        check(&CpuBackend::bf16().expect("AMX is available"), "cpu-bf16");
    }
    if let Some(g) = gpu("linear_project_many_is_each_projection") {
        check(&GpuBackend::new(g), "gpu");
    }
}

/// `linear_backward_many` is `linear_backward` (dW only) per weight followed by
/// `linear_backward_input_add` per weight, the same bits on the CPU in f32 and in bf16 (where
/// AMX exists: x packed once for all the dW) and on the GPU (the trait's loops); with and
/// without weight gradients; dW and dx accumulate onto nonzero values.
#[test]
fn linear_backward_many_is_each_backward() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    fn check<B: Backend>(be: &B, name: &str) {
        for (ci, &(rows, din, dout)) in [(641, 128, 128), (67, 29, 33), (5, 512, 3)]
            .iter()
            .enumerate()
        {
            let mut r = rng(990 + ci as u64);
            let x = be.upload(&uniform(&mut r, rows * din, -1.0, 1.0), "x");
            let ws: Vec<B::Buf> = (0..3)
                .map(|_| be.upload(&uniform(&mut r, dout * din, -1.0, 1.0), "w"))
                .collect();
            let dys: Vec<B::Buf> = (0..3)
                .map(|_| be.upload(&uniform(&mut r, rows * dout, -1.0, 1.0), "dy"))
                .collect();
            let dx0 = uniform(&mut r, rows * din, -1.0, 1.0);
            let dw0: Vec<Vec<f32>> = (0..3)
                .map(|_| uniform(&mut r, dout * din, -1.0, 1.0))
                .collect();
            let wr: Vec<&B::Buf> = ws.iter().collect();
            let dyr: Vec<&B::Buf> = dys.iter().collect();
            for grads in [true, false] {
                let (dx, dws) = (
                    be.upload(&dx0, "dx"),
                    dw0.iter().map(|w| be.upload(w, "dw")).collect::<Vec<_>>(),
                );
                let (want_dx, want_dws) = (
                    be.upload(&dx0, "dx0"),
                    dw0.iter().map(|w| be.upload(w, "dw0")).collect::<Vec<_>>(),
                );
                let dwr: Vec<&B::Buf> = dws.iter().collect();
                be.linear_backward_many(
                    &x,
                    &wr,
                    &dyr,
                    &dx,
                    grads.then_some(&dwr[..]),
                    rows,
                    din,
                    dout,
                );
                for j in 0..3 {
                    if grads {
                        be.linear_backward(
                            &x,
                            &ws[j],
                            &dys[j],
                            None,
                            &want_dws[j],
                            None,
                            rows,
                            din,
                            dout,
                        );
                    }
                }
                for j in 0..3 {
                    be.linear_backward_input_add(&ws[j], &dys[j], &want_dx, rows, din, dout);
                }
                let tag = format!("{name} rows={rows} din={din} dout={dout} grads={grads}");
                assert_close(
                    &format!("{tag} dx"),
                    &be.read(&dx),
                    &be.read(&want_dx),
                    &[("row", rows), ("in", din)],
                    0.0,
                    0.0,
                );
                for j in 0..3 {
                    let got = be.read(&dws[j]);
                    assert_close(
                        &format!("{tag} dW {j}"),
                        &got,
                        &be.read(&want_dws[j]),
                        &[("out", dout), ("in", din)],
                        0.0,
                        0.0,
                    );
                    assert_eq!(
                        got == dw0[j],
                        !grads,
                        "{tag}: dW {j} changed {}",
                        if grads { "too little" } else { "without grads" }
                    );
                }
            }
        }
    }
    check(&CpuBackend::new(), "cpu");
    if common::amx("linear_backward_many_is_each_backward (bf16)") {
        check(&CpuBackend::bf16().expect("AMX is available"), "cpu-bf16");
    }
    if let Some(g) = gpu("linear_backward_many_is_each_backward") {
        check(&GpuBackend::new(g), "gpu");
    }
}

/// A mask keeping no row, every row, and a random third (seeded).
fn masks(rows: usize, seed: u64) -> [Vec<f32>; 3] {
    let mut r = rng(seed);
    let third = uniform(&mut r, rows, 0.0, 1.0)
        .into_iter()
        .map(|u| if u < 0.33 { 1.0 } else { 0.0 })
        .collect();
    [vec![0.0; rows], vec![1.0; rows], third]
}

/// `linear_forward_rows_tanh` is `linear_forward_rows` then tanh: the same bits on the CPU in
/// f32 and bf16 (the tanh applied to the kept rows as they are scattered; `pre` left alone),
/// the GPU's (the trait's composition through `pre`) within the linear tolerance of the CPU's.
/// Masked rows are exactly 0 and their inputs are NaN (no backend may read them).
#[test]
fn linear_forward_rows_tanh_is_the_rows_then_tanh() {
    use ac2c_gpu::engine::{Act, Backend, CpuBackend, GpuBackend};
    /// (fused y, composed y, the fused call's pre).
    fn run<B: Backend>(
        be: &B,
        x: &[f32],
        w: &[f32],
        mask: &[f32],
        (rows, din, dout): (usize, usize, usize),
    ) -> [Vec<f32>; 3] {
        let (bx, bw, bm) = (be.upload(x, "x"), be.upload(w, "w"), be.upload(mask, "m"));
        let pre = be.upload(&vec![7.0; rows * dout], "pre");
        let y = be.upload(&vec![f32::NAN; rows * dout], "y");
        let tmp = be.zeros(rows * dout, "tmp");
        be.linear_forward_rows_tanh(&bx, &bw, &bm, &pre, &tmp, &y, rows, din, dout);
        let (lin, want) = (be.zeros(rows * dout, "lin"), be.zeros(rows * dout, "want"));
        be.linear_forward_rows(&bx, &[&bw], &bm, &[&lin], &tmp, rows, din, dout);
        be.act_forward(Act::Tanh, &lin, &want, rows * dout);
        [be.read(&y), be.read(&want), be.read(&pre)]
    }
    let cpu = CpuBackend::new();
    let bf16 = common::amx("linear_forward_rows_tanh_is_the_rows_then_tanh (bf16)")
        .then(|| CpuBackend::bf16().expect("AMX is available"));
    let g = gpu("linear_forward_rows_tanh_is_the_rows_then_tanh").map(GpuBackend::new);
    for (si, &(rows, din, dout)) in SHAPES.iter().enumerate() {
        if rows * din * dout > 50_000_000 {
            continue;
        }
        let (x, w, _, _) = inputs(800 + si as u64, rows, din, dout);
        for (mi, mask) in masks(rows, 810 + si as u64).iter().enumerate() {
            let mut x = x.clone();
            for (row, &m) in mask.iter().enumerate() {
                if m == 0.0 {
                    x[row * din..(row + 1) * din].fill(f32::NAN);
                }
            }
            let shape = (rows, din, dout);
            let name = format!("{rows}x{din}->{dout} mask {mi}");
            let [y, want, pre] = run(&cpu, &x, &w, mask, shape);
            assert_eq!(
                y, want,
                "rows_tanh cpu f32 {name}: not the composition's bits"
            );
            // And against the plain loops through std's tanh (the scatter checked on its own).
            let mut plain = vec![0.0; rows * dout];
            cpu::linear::forward_rows_naive(&x, &w, mask, &mut plain, rows, din, dout);
            plain.iter_mut().for_each(|v| *v = v.tanh());
            assert_close(
                &format!("rows_tanh cpu f32 {name} vs the plain loops"),
                &y,
                &plain,
                &[("row", rows), ("out", dout)],
                atol_for_sum(din),
                RTOL,
            );
            assert!(
                pre.iter().all(|&v| v == 7.0),
                "rows_tanh cpu {name}: pre written"
            );
            for (row, &m) in mask.iter().enumerate() {
                if m == 0.0 {
                    assert!(
                        y[row * dout..(row + 1) * dout].iter().all(|&v| v == 0.0),
                        "rows_tanh cpu {name}: masked row {row} is not 0"
                    );
                }
            }
            if let Some(bf) = &bf16 {
                let [yb, wantb, _] = run(bf, &x, &w, mask, shape);
                assert_eq!(
                    yb, wantb,
                    "rows_tanh cpu bf16 {name}: not the composition's bits"
                );
            }
            if let Some(gb) = &g {
                let [yg, _, _] = run(gb, &x, &w, mask, shape);
                assert_close(
                    &format!("rows_tanh gpu vs cpu {name}"),
                    &yg,
                    &y,
                    &[("row", rows), ("out", dout)],
                    atol_for_sum(din),
                    RTOL,
                );
            }
        }
    }
}

/// (rows, block widths, outputs) of the row-masked cat layers' tests: the head's three blocks,
/// two, one (no first blocks: bias only, then the kept rows), a thin output.
const ROWS_CASES: &[(usize, &[usize], usize)] = &[
    (641, &[128, 128, 128], 128),
    (67, &[29, 3], 33),
    (130, &[40], 65),
    (97, &[40, 1, 17], 3),
];

/// `linear_forward_cat_relu_rows` (the last block 0 on the masked rows, its product formed on
/// the kept rows only) against the f64 layer on the same inputs, and against the full
/// `linear_forward_cat_relu` of the same backend: on the CPU in f32 and bf16 the masked rows of
/// the last block are NaN (the CPU must skip them), and with every row kept the result is the
/// full layer's bits; the GPU (the trait's default: the full layer) gets the zeros the caller
/// guarantees. Cases: the head's three blocks, two, one (no first blocks: bias only, then the
/// kept rows), a thin output; bias and none; masks none, all, a third.
#[test]
fn linear_forward_cat_relu_rows_skips_the_zero_rows() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    /// (masked op, full op) outputs.
    #[allow(clippy::too_many_arguments)]
    fn run<B: Backend>(
        be: &B,
        xs: &[Vec<f32>],
        widths: &[usize],
        mask: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        rows: usize,
        dout: usize,
    ) -> [Vec<f32>; 2] {
        let din: usize = widths.iter().sum();
        let bx: Vec<B::Buf> = xs.iter().map(|x| be.upload(x, "x")).collect();
        let blocks: Vec<(&B::Buf, usize)> = bx.iter().zip(widths).map(|(x, &w)| (x, w)).collect();
        let (bw, bm) = (be.upload(w, "w"), be.upload(mask, "mask"));
        let bb = bias.map(|b| be.upload(b, "b"));
        let cat = be.cat_scratch(rows * din, "cat");
        let pre = be.zeros(rows * dout, "pre");
        let y = be.upload(&vec![f32::NAN; rows * dout], "y");
        be.linear_forward_cat_relu_rows(&blocks, &bm, &cat, &bw, bb.as_ref(), &pre, &y, rows, dout);
        let full = be.zeros(rows * dout, "full");
        be.linear_forward_cat_relu(&blocks, &cat, &bw, bb.as_ref(), &pre, &full, rows, dout);
        [be.read(&y), be.read(&full)]
    }
    let cpu = CpuBackend::new();
    let bf16 = common::amx("linear_forward_cat_relu_rows_skips_the_zero_rows (bf16)")
        .then(|| CpuBackend::bf16().expect("AMX is available"));
    let g = gpu("linear_forward_cat_relu_rows_skips_the_zero_rows").map(GpuBackend::new);
    for (ci, &(rows, widths, dout)) in ROWS_CASES.iter().enumerate() {
        let din: usize = widths.iter().sum();
        let kl = *widths.last().expect("a block");
        let (xs, w, b, _) = cat_inputs(900 + ci as u64, rows, widths, dout);
        for (mi, mask) in masks(rows, 910 + ci as u64).iter().enumerate() {
            // The guarantee: the last block is 0 on the masked rows (NaN for the CPU, which
            // must not read them).
            let with = |fill: f32| {
                let mut xs = xs.clone();
                let last = xs.last_mut().expect("a block");
                for (row, &m) in mask.iter().enumerate() {
                    if m == 0.0 {
                        last[row * kl..(row + 1) * kl].fill(fill);
                    }
                }
                xs
            };
            let (zeroed, poisoned) = (with(0.0), with(f32::NAN));
            for bias in [Some(&b[..]), None] {
                let name = format!(
                    "rows={rows} widths={widths:?} dout={dout} mask {mi} bias={}",
                    bias.is_some()
                );
                let dims = [("row", rows), ("out", dout)];
                // The f64 layer on the zeroed blocks.
                let mut want = vec![0f64; rows * dout];
                for row in 0..rows {
                    for o in 0..dout {
                        let mut acc = bias.map_or(0.0, |b| b[o] as f64);
                        let mut k0 = 0;
                        for (x, &kj) in zeroed.iter().zip(widths) {
                            for i in 0..kj {
                                acc += x[row * kj + i] as f64 * w[o * din + k0 + i] as f64;
                            }
                            k0 += kj;
                        }
                        want[row * dout + o] = acc.max(0.0);
                    }
                }
                let want: Vec<f32> = want.iter().map(|&v| v as f32).collect();
                // Within the sum's rounding of `want`; with every row kept, `full`'s bits.
                let check = |tag: &str, got: &[f32], want: &[f32], full: &[f32]| {
                    let name = format!("cat_rows {tag} {name}");
                    assert_close(&name, got, want, &dims, atol_for_sum(din), RTOL);
                    if mi == 1 {
                        assert_eq!(got, full, "{name}: every row kept is the full layer");
                    }
                };
                let [y, full] = run(&cpu, &poisoned, widths, mask, &w, bias, rows, dout);
                check("cpu f32", &y, &want, &full);
                if let Some(bf) = &bf16 {
                    let [yb, _] = run(bf, &poisoned, widths, mask, &w, bias, rows, dout);
                    let [_, fullb] = run(bf, &zeroed, widths, mask, &w, bias, rows, dout);
                    // The same bf16 products, the last block's sum added as one f32 term.
                    check("cpu bf16", &yb, &fullb, &fullb);
                }
                if let Some(gb) = &g {
                    let [yg, _] = run(gb, &zeroed, widths, mask, &w, bias, rows, dout);
                    assert_close(
                        &format!("cat_rows gpu {name}"),
                        &yg,
                        &want,
                        &dims,
                        atol_for_sum(din),
                        RTOL,
                    );
                }
            }
        }
    }
}

/// `linear_forward_cat_relu_keep` then `linear_forward_cat_relu_again` with another last block
/// (AC2C's head, then the controller labels' pass that differs in c2 alone): each output
/// against the f64 layer on its own blocks, on the CPU (which keeps the first blocks' share and
/// forms the last block's product on its rows only: the others are NaN) and the GPU (the
/// trait's defaults: the whole layer each time). Masks for either pass: none, every row, no
/// row, a third; the cases ([`ROWS_CASES`]) and bias as
/// `linear_forward_cat_relu_rows_skips_the_zero_rows`.
#[test]
fn linear_forward_cat_relu_keep_then_again_is_the_layer() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    /// The two passes' outputs: over `xs`, then over `xs` with `other` for the last block.
    #[allow(clippy::too_many_arguments)]
    fn run<B: Backend>(
        be: &B,
        (xs, other): (&[Vec<f32>], &[f32]),
        widths: &[usize],
        (m1, m2): (Option<&[f32]>, Option<&[f32]>),
        w: &[f32],
        bias: Option<&[f32]>,
        rows: usize,
        dout: usize,
    ) -> [Vec<f32>; 2] {
        let din: usize = widths.iter().sum();
        let bx: Vec<B::Buf> = xs.iter().map(|x| be.upload(x, "x")).collect();
        let bo = be.upload(other, "other");
        let mut blocks: Vec<(&B::Buf, usize)> =
            bx.iter().zip(widths).map(|(x, &w)| (x, w)).collect();
        let bw = be.upload(w, "w");
        let (b1, b2) = (
            m1.map(|m| be.upload(m, "m1")),
            m2.map(|m| be.upload(m, "m2")),
        );
        let bb = bias.map(|b| be.upload(b, "b"));
        let cat = be.cat_scratch(rows * din, "cat");
        let pre = be.zeros(rows * dout, "pre");
        let part = be.zeros(rows * dout, "part");
        let y1 = be.upload(&vec![f32::NAN; rows * dout], "y1");
        let y2 = be.upload(&vec![f32::NAN; rows * dout], "y2");
        be.linear_forward_cat_relu_keep(
            &blocks,
            b1.as_ref(),
            &cat,
            &bw,
            bb.as_ref(),
            &pre,
            &part,
            &y1,
            rows,
            dout,
        );
        let last = blocks.len() - 1;
        blocks[last].0 = &bo;
        be.linear_forward_cat_relu_again(
            &blocks,
            b2.as_ref(),
            &part,
            &cat,
            &bw,
            bb.as_ref(),
            &pre,
            &y2,
            rows,
            dout,
        );
        [be.read(&y1), be.read(&y2)]
    }
    let cpu = CpuBackend::new();
    let g = gpu("linear_forward_cat_relu_keep_then_again_is_the_layer").map(GpuBackend::new);
    for (ci, &(rows, widths, dout)) in ROWS_CASES.iter().enumerate() {
        let din: usize = widths.iter().sum();
        let kl = *widths.last().expect("a block");
        let (xs, w, b, mut r) = cat_inputs(1900 + ci as u64, rows, widths, dout);
        let other = uniform(&mut r, rows * kl, -1.0, 1.0);
        let ms = masks(rows, 1910 + ci as u64);
        let choices: Vec<Option<&[f32]>> = std::iter::once(None)
            .chain(ms.iter().map(|m| Some(&m[..])))
            .collect();
        // The last block 0 off its mask's rows (NaN for the CPU, which must not read them).
        let off = |x: &[f32], m: Option<&[f32]>, fill: f32| -> Vec<f32> {
            let mut x = x.to_vec();
            if let Some(m) = m {
                for (row, &keep) in m.iter().enumerate() {
                    if keep == 0.0 {
                        x[row * kl..(row + 1) * kl].fill(fill);
                    }
                }
            }
            x
        };
        // The f64 layer over the first blocks and `last`.
        let layer = |last: &[f32], bias: Option<&[f32]>| -> Vec<f32> {
            (0..rows * dout)
                .map(|x| {
                    let (row, o) = (x / dout, x % dout);
                    let mut acc = bias.map_or(0.0, |b| b[o] as f64);
                    let mut k0 = 0;
                    for (j, &kj) in widths.iter().enumerate() {
                        let blk = if j + 1 == widths.len() {
                            last
                        } else {
                            &xs[j][..]
                        };
                        for i in 0..kj {
                            acc += blk[row * kj + i] as f64 * w[o * din + k0 + i] as f64;
                        }
                        k0 += kj;
                    }
                    acc.max(0.0) as f32
                })
                .collect()
        };
        for (i1, &m1) in choices.iter().enumerate() {
            for (i2, &m2) in choices.iter().enumerate() {
                for bias in [Some(&b[..]), None] {
                    let name = format!(
                        "rows={rows} widths={widths:?} dout={dout} masks {i1},{i2} bias={}",
                        bias.is_some()
                    );
                    let (l1, l2) = (off(&xs[xs.len() - 1], m1, 0.0), off(&other, m2, 0.0));
                    let want = [layer(&l1, bias), layer(&l2, bias)];
                    let dims = [("row", rows), ("out", dout)];
                    let mut poisoned = xs.clone();
                    *poisoned.last_mut().expect("a block") = off(&xs[xs.len() - 1], m1, f32::NAN);
                    let cpu_out = run(
                        &cpu,
                        (&poisoned, &off(&other, m2, f32::NAN)),
                        widths,
                        (m1, m2),
                        &w,
                        bias,
                        rows,
                        dout,
                    );
                    let mut zeroed = xs.clone();
                    *zeroed.last_mut().expect("a block") = l1.clone();
                    let gpu_out = g
                        .as_ref()
                        .map(|gb| run(gb, (&zeroed, &l2), widths, (m1, m2), &w, bias, rows, dout));
                    for (tag, out) in [("cpu", Some(cpu_out)), ("gpu", gpu_out)] {
                        let Some(out) = out else { continue };
                        for (pass, (got, want)) in
                            ["keep", "again"].iter().zip(out.iter().zip(&want))
                        {
                            assert_close(
                                &format!("{tag} {pass} {name}"),
                                got,
                                want,
                                &dims,
                                atol_for_sum(din),
                                RTOL,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Rayon pools of 1 and 3 threads: a product's bits must not depend on the pool it runs in.
fn one_and_three_threads() -> Vec<rayon::ThreadPool> {
    [1, 3]
        .iter()
        .map(|&t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .expect("a thread pool")
        })
        .collect()
}

/// The weight gradients' long-k products (C [m, n] small, k = every agent row, A = dYᵀ read
/// transposed), which `gemm::matmul` cuts into fixed parts of k added in order: equal to the f64
/// plain loop within summation-order rounding (a few √k ulps of Σ|a||b|, plus the start's
/// rounding when accumulating), for k just past one part, several parts with a ragged last one,
/// and C shapes off the 16-wide tiles; and the same bits on one thread, the default pool and
/// three threads (the parts are fixed by k, not by the threads).
#[test]
fn weight_gradient_products_over_many_rows() {
    use cpu::gemm::{matmul, matmul_naive, row_major, transposed};
    let pools = one_and_three_threads();
    for (ci, &(m, n, k)) in [(128, 128, 10_240), (37, 130, 10_241), (384, 128, 16_389)]
        .iter()
        .enumerate()
    {
        let mut r = rng(900 + ci as u64);
        // A = dYᵀ: dY is [k, m] row-major, read as [m, k] (column stride m).
        let dy = uniform(&mut r, k * m, -1.0, 1.0);
        let x = uniform(&mut r, k * n, -1.0, 1.0);
        let c0 = uniform(&mut r, m * n, -1.0, 1.0);
        let (sa, sb) = (transposed(m), row_major(n));
        for accumulate in [false, true] {
            let name = format!("m={m} n={n} k={k} accumulate={accumulate}");
            let run = || {
                let mut c = c0.clone();
                matmul(&dy, sa, &x, sb, &mut c, m, n, k, accumulate);
                c
            };
            let got = run();
            let f = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| x as f64).collect() };
            let mut want = f(&c0);
            matmul_naive(&f(&dy), sa, &f(&x), sb, &mut want, m, n, k, accumulate);
            let abs = |v: &[f32]| -> Vec<f64> { v.iter().map(|x| x.abs() as f64).collect() };
            let mut mag = vec![0f64; m * n];
            matmul_naive(&abs(&dy), sa, &abs(&x), sb, &mut mag, m, n, k, false);
            for e in 0..m * n {
                let start = if accumulate { c0[e].abs() as f64 } else { 0.0 };
                let tol = (4.0 * (k as f64).sqrt() * mag[e] + 2.0 * start) * f32::EPSILON as f64;
                assert!(
                    (got[e] as f64 - want[e]).abs() <= tol,
                    "{name}: C[{}, {}] = {} want {} (tol {tol:e})",
                    e / n,
                    e % n,
                    got[e],
                    want[e]
                );
            }
            let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
            for pool in &pools {
                let other = pool.install(run);
                assert_eq!(
                    bits(&other),
                    bits(&got),
                    "{name}: {} threads differ from the default pool",
                    pool.current_num_threads()
                );
            }
        }
    }
}

/// `cpu::tall` (the f32 products of AVX2 CPUs without AVX-512, A read in place): on awkward
/// shapes (rows not a multiple of its 6-row tile, columns not of its 16-column panel, k up to
/// its 512, padded rows of A, both layouts of B, = and +=), within summation rounding of the
/// f64 plain loops, the gemm crate's bits (the same FMA chain over k: the CPU training runs are
/// what they were before it), and the same bits on 1 thread, 3 threads and the default pool and
/// from a B packed once (`tall::Panels`, the fused GRU forward's).
/// Skips where the CPU does not run it (AVX-512, or no AVX2/FMA).
#[test]
fn tall_products_are_the_gemm_crates_bits() {
    use cpu::gemm::{matmul_naive, row_major, transposed, Strides};
    use cpu::simd::{with_level, Level};
    use cpu::tall;
    if !tall::applies(row_major(128), 128, 128, 128) {
        eprintln!(
            "cpu::tall does not run on this CPU (it needs AVX2 and FMA without AVX-512): skipped"
        );
        return;
    }
    let pools = one_and_three_threads();
    let shapes = [
        (32, 16, 5),
        (33, 37, 29),
        (97, 130, 128),
        (250, 17, 512),
        (1001, 384, 128),
        (1_501, 128, 384),
        (2_053, 128, 158),
    ];
    let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
    let f = |v: &[f32]| -> Vec<f64> { v.iter().map(|&x| x as f64).collect() };
    let abs = |v: &[f32]| -> Vec<f64> { v.iter().map(|x| x.abs() as f64).collect() };
    for (ci, &(m, n, k)) in shapes.iter().enumerate() {
        let mut r = rng(1300 + ci as u64);
        let pad = ci % 3;
        let sa = Strides { rs: k + pad, cs: 1 };
        let a = uniform(&mut r, m * (k + pad), -1.0, 1.0);
        let b = uniform(&mut r, k * n, -1.0, 1.0);
        let c0 = uniform(&mut r, m * n, -1.0, 1.0);
        for (sb, layout) in [(row_major(n), "B row-major"), (transposed(k), "B = Wᵀ")] {
            for accumulate in [false, true] {
                let name = format!(
                    "m={m} n={n} k={k} A row stride {} {layout} accumulate={accumulate}",
                    sa.rs
                );
                assert!(tall::applies(sa, m, n, k), "{name}: not taken");
                let run = |par: bool| {
                    let mut c = c0.clone();
                    tall::matmul(&a, sa, &b, sb, &mut c, m, n, k, accumulate, par);
                    c
                };
                let got = run(true);
                let mut want = f(&c0);
                matmul_naive(&f(&a), sa, &f(&b), sb, &mut want, m, n, k, accumulate);
                let mut mag = vec![0f64; m * n];
                matmul_naive(&abs(&a), sa, &abs(&b), sb, &mut mag, m, n, k, false);
                for e in 0..m * n {
                    let (i, j) = (e / n, e % n);
                    let start = if accumulate { c0[e].abs() as f64 } else { 0.0 };
                    let tol =
                        (2.0 * (k as f64).sqrt() * mag[e] + 2.0 * start) * f32::EPSILON as f64;
                    assert!(
                        (got[e] as f64 - want[e]).abs() <= tol,
                        "{name}: C[{i}, {j}] = {} want {} (tol {tol:e})",
                        got[e],
                        want[e]
                    );
                }
                // The crate's product: gemm::matmul with cpu::tall off (it runs only where
                // the thread's vector level is AVX2; the crate dispatches on the CPU itself).
                let mut crate_c = c0.clone();
                with_level(Level::Baseline, || {
                    cpu::gemm::matmul(&a, sa, &b, sb, &mut crate_c, m, n, k, accumulate)
                });
                assert!(!with_level(Level::Baseline, || tall::applies(sa, m, n, k)));
                assert_eq!(
                    bits(&got),
                    bits(&crate_c),
                    "{name}: not the gemm crate's bits"
                );
                assert_eq!(bits(&run(false)), bits(&got), "{name}: one thread differs");
                let mut packed_once = c0.clone();
                tall::Panels::new(&b, sb, k, n).matmul(
                    &a,
                    sa,
                    &mut packed_once,
                    m,
                    accumulate,
                    true,
                );
                assert_eq!(
                    bits(&packed_once),
                    bits(&got),
                    "{name}: B packed once differs"
                );
                for pool in &pools {
                    assert_eq!(
                        bits(&pool.install(|| run(true))),
                        bits(&got),
                        "{name}: {} threads differ",
                        pool.current_num_threads()
                    );
                }
            }
        }
    }
}

/// `cpu::tall::matmul_then` (the start added and the relu applied as each register tile is
/// stored) against the composed passes it replaces (C seeded from the start, the accumulating
/// product, then `relu_f32` over C): bit for bit for each start (none, C, a bias row, another
/// matrix) with and without the relu, on shapes whose rows end inside a 6-row tile and a 48-row
/// task and whose columns end inside a 16-column panel, on 1 thread and the default pool, from a
/// B packed once, and through `gemm::matmul_then`, whose composed path (tall off) gives the same
/// bits. The starts carry NaN and ±0 so the relu's `x > 0 ? x : 0` is what the epilogue keeps.
/// Skips where the CPU does not run `cpu::tall`.
#[test]
fn tall_start_and_relu_are_the_composed_passes_bits() {
    use cpu::activation::relu_f32;
    use cpu::gemm::{row_major, transposed, Start, Strides};
    use cpu::simd::{with_level, Level};
    use cpu::tall;
    if !tall::applies(row_major(128), 128, 128, 128) {
        eprintln!(
            "cpu::tall does not run on this CPU (it needs AVX2 and FMA without AVX-512): skipped"
        );
        return;
    }
    let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
    let shapes = [(32, 16, 5), (53, 37, 29), (97, 130, 128), (1_001, 128, 158)];
    for (ci, &(m, n, k)) in shapes.iter().enumerate() {
        let mut r = rng(1400 + ci as u64);
        let pad = ci % 2;
        let sa = Strides { rs: k + pad, cs: 1 };
        let a = uniform(&mut r, m * (k + pad), -1.0, 1.0);
        let b = uniform(&mut r, k * n, -1.0, 1.0);
        let mut c0 = uniform(&mut r, m * n, -1.0, 1.0);
        let mut row = uniform(&mut r, n, -1.0, 1.0);
        let mut p = uniform(&mut r, m * n, -1.0, 1.0);
        for v in [&mut c0, &mut row, &mut p] {
            let len = v.len();
            v[len / 3] = f32::NAN;
            v[len / 2] = -0.0;
            v[len - 1] = 0.0;
        }
        let sb = if ci % 2 == 0 {
            row_major(n)
        } else {
            transposed(k)
        };
        let starts = [
            ("none", Start::Zero),
            ("C", Start::C),
            ("bias row", Start::Row(&row)),
            ("matrix", Start::Matrix(&p)),
        ];
        for (label, start) in starts {
            for relu in [false, true] {
                let name = format!("m={m} n={n} k={k} start {label} relu={relu}");
                let composed = {
                    let mut c = c0.clone();
                    let accumulate = match start {
                        Start::Zero => false,
                        Start::C => true,
                        Start::Row(row) => {
                            c.chunks_exact_mut(n).for_each(|c| c.copy_from_slice(row));
                            true
                        }
                        Start::Matrix(p) => {
                            c.copy_from_slice(p);
                            true
                        }
                    };
                    tall::matmul(&a, sa, &b, sb, &mut c, m, n, k, accumulate, true);
                    if relu {
                        c.iter_mut().for_each(|v| *v = relu_f32(*v));
                    }
                    c
                };
                if relu {
                    assert!(composed.iter().all(|v| *v >= 0.0 && v.to_bits() >> 31 == 0));
                }
                let fused = |par: bool| {
                    let mut c = c0.clone();
                    tall::matmul_then(&a, sa, &b, sb, &mut c, m, n, k, start, relu, par);
                    c
                };
                let got = fused(true);
                assert_eq!(bits(&got), bits(&composed), "{name}: not the composed bits");
                assert_eq!(
                    bits(&fused(false)),
                    bits(&got),
                    "{name}: one thread differs"
                );
                let mut packed_once = c0.clone();
                tall::Panels::new(&b, sb, k, n).matmul_then(
                    &a,
                    sa,
                    &mut packed_once,
                    m,
                    start,
                    relu,
                    true,
                );
                assert_eq!(
                    bits(&packed_once),
                    bits(&got),
                    "{name}: B packed once differs"
                );
                for level in [Level::Avx2, Level::Baseline] {
                    let mut c = c0.clone();
                    with_level(level, || {
                        cpu::gemm::matmul_then(&a, sa, &b, sb, start, relu, &mut c, m, n, k)
                    });
                    assert_eq!(
                        bits(&c),
                        bits(&got),
                        "{name}: gemm::matmul_then at {level:?}"
                    );
                }
            }
        }
    }
}
