//! `gru` family tests: GPU vs CPU for the GRU forward (h' and every saved gate) and backward
//! (every gradient, parameter gradients from non-zero starts), the CPU fast path vs the plain
//! loops, a finite-difference check of the full backward in f64, and a 1×1×1 GRU against values
//! computed by hand with PyTorch's GRUCell equations.

mod common;
use ac2c_gpu::cpu;
use ac2c_gpu::cpu::simd::{with_level, Level};
use ac2c_gpu::gpu;
use common::*;

const ROWS: &[usize] = &[1, 3, 67, 641];
const INS: &[usize] = &[29, 128];
const HIDS: &[usize] = &[5, 128];

/// Seeded inputs of one shape. Weights and biases are U(−1/√D, 1/√D) as PyTorch initialises a
/// GRUCell; x, h, dh' and the starting parameter gradients are U(−1, 1).
struct Case {
    rows: usize,
    din: usize,
    d: usize,
    x: Vec<f32>,
    h: Vec<f32>,
    w_ih: Vec<f32>,
    w_hh: Vec<f32>,
    b_ih: Vec<f32>,
    b_hh: Vec<f32>,
    dh_out: Vec<f32>,
    dw_ih0: Vec<f32>,
    dw_hh0: Vec<f32>,
    db_ih0: Vec<f32>,
    db_hh0: Vec<f32>,
}

impl Case {
    fn new(seed: u64, rows: usize, din: usize, d: usize) -> Case {
        let mut r = rng(seed);
        let k = 1.0 / (d as f32).sqrt();
        Case {
            rows,
            din,
            d,
            x: uniform(&mut r, rows * din, -1.0, 1.0),
            h: uniform(&mut r, rows * d, -1.0, 1.0),
            w_ih: uniform(&mut r, 3 * d * din, -k, k),
            w_hh: uniform(&mut r, 3 * d * d, -k, k),
            b_ih: uniform(&mut r, 3 * d, -k, k),
            b_hh: uniform(&mut r, 3 * d, -k, k),
            dh_out: uniform(&mut r, rows * d, -1.0, 1.0),
            dw_ih0: uniform(&mut r, 3 * d * din, -1.0, 1.0),
            dw_hh0: uniform(&mut r, 3 * d * d, -1.0, 1.0),
            db_ih0: uniform(&mut r, 3 * d, -1.0, 1.0),
            db_hh0: uniform(&mut r, 3 * d, -1.0, 1.0),
        }
    }

    fn name(&self) -> String {
        format!("B={} I={} D={}", self.rows, self.din, self.d)
    }

    /// CPU fast forward: (h', saved).
    fn cpu_forward(&self) -> (Vec<f32>, Vec<f32>) {
        let (rows, d) = (self.rows, self.d);
        let mut h_out = vec![0.0; rows * d];
        let mut saved = vec![0.0; rows * 4 * d];
        cpu::gru::forward(
            &self.x, &self.h, &self.w_ih, &self.w_hh, &self.b_ih, &self.b_hh, &mut h_out,
            &mut saved, rows, self.din, d,
        );
        (h_out, saved)
    }

    /// The CPU's gate pre-activations gi = x W_ihᵀ + b_ih and gh = h W_hhᵀ + b_hh [B, 3D] (the
    /// fused forward never writes them out).
    fn cpu_gates(&self) -> (Vec<f32>, Vec<f32>) {
        let (rows, d) = (self.rows, self.d);
        let (mut gi, mut gh) = (vec![0.0; rows * 3 * d], vec![0.0; rows * 3 * d]);
        cpu::linear::forward(
            &self.x,
            &self.w_ih,
            &self.b_ih,
            &mut gi,
            rows,
            self.din,
            3 * d,
        );
        cpu::linear::forward(&self.h, &self.w_hh, &self.b_hh, &mut gh, rows, d, 3 * d);
        (gi, gh)
    }
}

/// Gradients of one backward: dx, dh, dW_ih, dW_hh, db_ih, db_hh.
struct Grads {
    dx: Vec<f32>,
    dh: Vec<f32>,
    dw_ih: Vec<f32>,
    dw_hh: Vec<f32>,
    db_ih: Vec<f32>,
    db_hh: Vec<f32>,
}

impl Grads {
    /// dx, dh zero, the parameter gradients at the case's starting values.
    fn start(c: &Case) -> Grads {
        Grads {
            dx: vec![0.0; c.rows * c.din],
            dh: vec![0.0; c.rows * c.d],
            dw_ih: c.dw_ih0.clone(),
            dw_hh: c.dw_hh0.clone(),
            db_ih: c.db_ih0.clone(),
            db_hh: c.db_hh0.clone(),
        }
    }
}

fn cpu_backward(
    c: &Case,
    saved: &[f32],
    with_dx: bool,
    with_dh: bool,
) -> (Grads, cpu::gru::Scratch) {
    let (rows, din, d) = (c.rows, c.din, c.d);
    let mut gr = Grads::start(c);
    let mut s = cpu::gru::Scratch::new(rows, d);
    cpu::gru::backward(
        &c.x,
        &c.h,
        &c.w_ih,
        &c.w_hh,
        saved,
        &c.dh_out,
        if with_dx { Some(&mut gr.dx) } else { None },
        if with_dh { Some(&mut gr.dh) } else { None },
        &mut gr.dw_ih,
        &mut gr.dw_hh,
        &mut gr.db_ih,
        &mut gr.db_hh,
        &mut s,
        rows,
        din,
        d,
    );
    (gr, s)
}

/// Compare every gradient. Tolerances: dx is a sum over 3D products, dh over 3D plus the direct
/// term, parameter gradients sums over the B rows (plus the O(1) starting value).
fn compare_grads(what: &str, c: &Case, got: &Grads, want: &Grads, [with_dx, with_dh]: [bool; 2]) {
    let (rows, din, d) = (c.rows, c.din, c.d);
    if with_dx {
        assert_close(
            &format!("{what} dx"),
            &got.dx,
            &want.dx,
            &[("row", rows), ("in", din)],
            atol_for_sum(3 * d),
            RTOL,
        );
    }
    if with_dh {
        assert_close(
            &format!("{what} dh"),
            &got.dh,
            &want.dh,
            &[("row", rows), ("ch", d)],
            atol_for_sum(3 * d + 1),
            RTOL,
        );
    }
    assert_close(
        &format!("{what} dW_ih"),
        &got.dw_ih,
        &want.dw_ih,
        &[("gate", 3), ("ch", d), ("in", din)],
        atol_for_sum(rows + 1),
        RTOL,
    );
    assert_close(
        &format!("{what} dW_hh"),
        &got.dw_hh,
        &want.dw_hh,
        &[("gate", 3), ("ch", d), ("in", d)],
        atol_for_sum(rows + 1),
        RTOL,
    );
    assert_close(
        &format!("{what} db_ih"),
        &got.db_ih,
        &want.db_ih,
        &[("gate", 3), ("ch", d)],
        atol_for_sum(rows + 1),
        RTOL,
    );
    assert_close(
        &format!("{what} db_hh"),
        &got.db_hh,
        &want.db_hh,
        &[("gate", 3), ("ch", d)],
        atol_for_sum(rows + 1),
        RTOL,
    );
}

/// Compare saved [B, 4D] gate by gate (r, z, n, gh_n), with a tolerance per gate.
fn compare_saved(what: &str, got: &[f32], want: &[f32], rows: usize, d: usize, atols: [f32; 4]) {
    for (gi, gate) in ["r", "z", "n", "gh_n"].iter().enumerate() {
        let pick = |s: &[f32]| -> Vec<f32> {
            s.chunks_exact(4 * d)
                .flat_map(|row| row[gi * d..(gi + 1) * d].iter().copied())
                .collect()
        };
        assert_close(
            &format!("{what} saved {gate}"),
            &pick(got),
            &pick(want),
            &[("row", rows), ("ch", d)],
            atols[gi],
            RTOL,
        );
    }
}

#[test]
fn gru_forward_matches_cpu() {
    let Some(g) = gpu("gru_forward_matches_cpu") else {
        return;
    };
    let mut seed = 0;
    for &rows in ROWS {
        for &din in INS {
            for &d in HIDS {
                seed += 1;
                let c = Case::new(seed, rows, din, d);
                let (h_out, saved) = c.cpu_forward();
                let (want_gi, want_gh) = c.cpu_gates();
                let gx = g.upload(&c.x, "x");
                let gh = g.upload(&c.h, "h");
                let (gwi, gwh) = (g.upload(&c.w_ih, "w_ih"), g.upload(&c.w_hh, "w_hh"));
                let (gbi, gbh) = (g.upload(&c.b_ih, "b_ih"), g.upload(&c.b_hh, "b_hh"));
                let gho = g.zeros(rows * d, "h_out");
                let gsaved = g.zeros(rows * 4 * d, "saved");
                let gs = gpu::gru::Scratch::new(&g, rows, d);
                gpu::gru::forward(
                    &g, &gx, &gh, &gwi, &gwh, &gbi, &gbh, &gho, &gsaved, &gs, rows, din, d,
                );
                let name = format!("gru_forward {}", c.name());
                // gi: sums of I products; gh: of D products; the gates and h' see both.
                let (ai, ah, ag) = (atol_for_sum(din), atol_for_sum(d), atol_for_sum(din + d));
                let dims3 = [("row", rows), ("gate", 3), ("ch", d)];
                // The GPU's scratch holds x W_ihᵀ + b_ih (and h W_hhᵀ + b_hh).
                assert_close(
                    &format!("{name} gi"),
                    &g.read(&gs.gi),
                    &want_gi,
                    &dims3,
                    ai,
                    RTOL,
                );
                assert_close(
                    &format!("{name} gh"),
                    &g.read(&gs.gh),
                    &want_gh,
                    &dims3,
                    ah,
                    RTOL,
                );
                compare_saved(&name, &g.read(&gsaved), &saved, rows, d, [ag, ag, ag, ah]);
                let err = assert_close(
                    &format!("{name} h'"),
                    &g.read(&gho),
                    &h_out,
                    &[("row", rows), ("ch", d)],
                    ag,
                    RTOL,
                );
                eprintln!("  {name}: h' max err {err:e}");
            }
        }
    }
}

#[test]
fn gru_backward_matches_cpu() {
    let Some(g) = gpu("gru_backward_matches_cpu") else {
        return;
    };
    let mut seed = 100;
    for &rows in ROWS {
        for &din in INS {
            for &d in HIDS {
                seed += 1;
                let c = Case::new(seed, rows, din, d);
                // Both sides start from the same saved gates (the CPU's), so only the backward
                // is compared here.
                let (_, saved) = c.cpu_forward();
                // Once per (I, D) also without dx, as for a first layer, and once without dh,
                // as in DDPG (h is data).
                let (with_dx, with_dh) = (rows != 3, rows != 1);
                let (want, s) = cpu_backward(&c, &saved, with_dx, with_dh);
                let gx = g.upload(&c.x, "x");
                let gh = g.upload(&c.h, "h");
                let (gwi, gwh) = (g.upload(&c.w_ih, "w_ih"), g.upload(&c.w_hh, "w_hh"));
                let gsaved = g.upload(&saved, "saved");
                let gdho = g.upload(&c.dh_out, "dh_out");
                let gdx = g.zeros(rows * din, "dx");
                // dh starts as garbage: it must be written, not accumulated.
                let gdh = g.upload(&vec![7.0f32; rows * d], "dh");
                let (gdwi, gdwh) = (g.upload(&c.dw_ih0, "dw_ih"), g.upload(&c.dw_hh0, "dw_hh"));
                let (gdbi, gdbh) = (g.upload(&c.db_ih0, "db_ih"), g.upload(&c.db_hh0, "db_hh"));
                let gs = gpu::gru::Scratch::new(&g, rows, d);
                gpu::gru::backward(
                    &g,
                    &gx,
                    &gh,
                    &gwi,
                    &gwh,
                    &gsaved,
                    &gdho,
                    with_dx.then_some(&gdx),
                    with_dh.then_some(&gdh),
                    &gdwi,
                    &gdwh,
                    &gdbi,
                    &gdbh,
                    &gs,
                    rows,
                    din,
                    d,
                );
                let got = Grads {
                    dx: g.read(&gdx),
                    dh: g.read(&gdh),
                    dw_ih: g.read(&gdwi),
                    dw_hh: g.read(&gdwh),
                    db_ih: g.read(&gdbi),
                    db_hh: g.read(&gdbh),
                };
                let name = format!("gru_backward {}", c.name());
                let dims3 = [("row", rows), ("gate", 3), ("ch", d)];
                assert_close(
                    &format!("{name} dgi"),
                    &g.read(&gs.gi),
                    &s.gi,
                    &dims3,
                    ATOL,
                    RTOL,
                );
                assert_close(
                    &format!("{name} dgh"),
                    &g.read(&gs.gh),
                    &s.gh,
                    &dims3,
                    ATOL,
                    RTOL,
                );
                compare_grads(&name, &c, &got, &want, [with_dx, with_dh]);
                if !with_dx {
                    assert!(got.dx.iter().all(|&v| v == 0.0), "{name}: dx None wrote dx");
                }
                let said = |w: bool| if w { "written" } else { "None" };
                eprintln!("  {name}: ok (dx {}, dh {})", said(with_dx), said(with_dh));
            }
        }
    }
}

#[test]
fn gru_fast_path_matches_naive() {
    for (si, &(rows, din, d)) in [(1, 29, 5), (67, 29, 5), (641, 128, 128), (700, 3, 2)]
        .iter()
        .enumerate()
    {
        let c = Case::new(300 + si as u64, rows, din, d);
        let name = c.name();
        let dims = [("row", rows), ("ch", d)];

        // The cell alone. Forward: the fast path swaps libm for the inline exp/σ/tanh (a few
        // ulp, bounded in gru_fast_math_matches_f64), so the default tolerances apply. Backward:
        // the same row function as the plain loop over ROW_CHUNK blocks, so bit for bit.
        let mut r = rng(400 + si as u64);
        let gi = uniform(&mut r, rows * 3 * d, -3.0, 3.0);
        let gh = uniform(&mut r, rows * 3 * d, -3.0, 3.0);
        let (mut ho0, mut sv0) = (vec![0.0; rows * d], vec![0.0; rows * 4 * d]);
        cpu::gru::gru_cell_forward_naive(&gi, &gh, &c.h, &mut ho0, &mut sv0, rows, d);
        // At every vector level this CPU has (the portable build too): within the tolerance of
        // the plain cell, and bit for bit the same as each other (the same arithmetic).
        let mut widest: Option<(Vec<f32>, Vec<f32>)> = None;
        for level in Level::available().into_iter().rev() {
            let (mut ho1, mut sv1) = (vec![1.0; rows * d], vec![1.0; rows * 4 * d]);
            with_level(level, || {
                cpu::gru::gru_cell_forward(&gi, &gh, &c.h, &mut ho1, &mut sv1, rows, d)
            });
            let name = format!("{name} {level:?}");
            assert_close(&format!("cell h' {name}"), &ho1, &ho0, &dims, ATOL, RTOL);
            compare_saved(&format!("cell {name}"), &sv1, &sv0, rows, d, [ATOL; 4]);
            let (wh, ws) = widest.get_or_insert_with(|| (ho1.clone(), sv1.clone()));
            assert_close(
                &format!("cell h' vs widest {name}"),
                &ho1,
                wh,
                &dims,
                0.0,
                0.0,
            );
            let sdims = [("row", rows), ("saved", 4 * d)];
            assert_close(
                &format!("saved vs widest {name}"),
                &sv1,
                ws,
                &sdims,
                0.0,
                0.0,
            );
        }
        let n3 = rows * 3 * d;
        let (mut dgi0, mut dgh0, mut dh0) = (vec![0.0; n3], vec![0.0; n3], vec![0.0; rows * d]);
        let (mut dgi1, mut dgh1, mut dh1) = (vec![1.0; n3], vec![1.0; n3], vec![1.0; rows * d]);
        cpu::gru::gru_cell_backward_naive(
            &sv0, &c.h, &c.dh_out, &mut dgi0, &mut dgh0, &mut dh0, rows, d,
        );
        cpu::gru::gru_cell_backward(
            &sv0, &c.h, &c.dh_out, &mut dgi1, &mut dgh1, &mut dh1, rows, d,
        );
        let dims3 = [("row", rows), ("gate", 3), ("ch", d)];
        assert_close(&format!("cell dgi {name}"), &dgi1, &dgi0, &dims3, 0.0, 0.0);
        assert_close(&format!("cell dgh {name}"), &dgh1, &dgh0, &dims3, 0.0, 0.0);
        assert_close(&format!("cell dh {name}"), &dh1, &dh0, &dims, 0.0, 0.0);

        // The whole layer: GEMM + fused cell vs the naive linear loops + plain cell.
        let (h_out, saved) = c.cpu_forward();
        let (mut ho_n, mut sv_n) = (vec![0.0; rows * d], vec![0.0; rows * 4 * d]);
        cpu::gru::forward_naive(
            &c.x, &c.h, &c.w_ih, &c.w_hh, &c.b_ih, &c.b_hh, &mut ho_n, &mut sv_n, rows, din, d,
        );
        let ag = atol_for_sum(din + d);
        assert_close(
            &format!("forward h' {name}"),
            &h_out,
            &ho_n,
            &dims,
            ag,
            RTOL,
        );
        let ah = atol_for_sum(d);
        compare_saved(
            &format!("forward {name}"),
            &saved,
            &sv_n,
            rows,
            d,
            [ag, ag, ag, ah],
        );
        let (fast, _) = cpu_backward(&c, &sv_n, true, true);
        // Without dh (DDPG): every other gradient bit for bit the same.
        let (fast_no_dh, _) = cpu_backward(&c, &sv_n, true, false);
        same_but_dh(&format!("no dh {name}"), &fast_no_dh, &fast);
        let naive = naive_backward(&c, &sv_n, true);
        compare_grads(
            &format!("fast vs naive {name}"),
            &c,
            &fast,
            &naive,
            [true, true],
        );
        // The plain loops without dh: the same as with it, bit for bit.
        same_but_dh(
            &format!("naive no dh {name}"),
            &naive_backward(&c, &sv_n, false),
            &naive,
        );
    }
}

/// [`cpu_backward`] through the plain loops (`backward_naive`), dx written.
fn naive_backward(c: &Case, saved: &[f32], with_dh: bool) -> Grads {
    let (rows, din, d) = (c.rows, c.din, c.d);
    let mut gr = Grads::start(c);
    cpu::gru::backward_naive(
        &c.x,
        &c.h,
        &c.w_ih,
        &c.w_hh,
        saved,
        &c.dh_out,
        Some(&mut gr.dx),
        if with_dh { Some(&mut gr.dh) } else { None },
        &mut gr.dw_ih,
        &mut gr.dw_hh,
        &mut gr.db_ih,
        &mut gr.db_hh,
        rows,
        din,
        d,
    );
    gr
}

/// Every gradient but dh of `got` bit for bit `want`'s.
fn same_but_dh(what: &str, got: &Grads, want: &Grads) {
    for (t, g, w) in [
        ("dx", &got.dx, &want.dx),
        ("dW_ih", &got.dw_ih, &want.dw_ih),
        ("dW_hh", &got.dw_hh, &want.dw_hh),
        ("db_ih", &got.db_ih, &want.db_ih),
        ("db_hh", &got.db_hh, &want.db_hh),
    ] {
        assert_close(&format!("{what} {t}"), g, w, &[], 0.0, 0.0);
    }
}

/// The fast path's inline exp / σ / tanh against f64 on a dense sweep plus the edges: within a
/// few ulp (relative), or 1e-7 absolute for σ where it underflows toward 0, NaN kept NaN.
#[test]
fn gru_fast_math_matches_f64() {
    use cpu::gru::{exp_f32, sigmoid_f32, tanh_f32};
    let ulp = f32::EPSILON as f64;
    let mut xs: Vec<f32> = (0..=400_000).map(|i| -100.0 + i as f32 * 5e-4).collect();
    xs.extend((0..=20_000).map(|i| -1e-3 + i as f32 * 1e-7));
    xs.extend([
        0.0,
        -0.0,
        0.625,
        -0.625,
        0.624_999_9,
        1e-30,
        -1e-30,
        87.0,
        -87.0,
        88.0,
    ]);
    let mut worst = [0.0f64; 3];
    for &x in &xs {
        let xd = x as f64;
        if (-87.0..=88.0).contains(&x) {
            let (got, want) = (exp_f32(x) as f64, xd.exp());
            let e = (got - want).abs() / want / ulp;
            worst[0] = worst[0].max(e);
            assert!(
                e <= 3.0,
                "exp_f32({x:e}) = {got:e}, want {want:e} ({e:.1} ulp)"
            );
        }
        let (got, want) = (sigmoid_f32(x) as f64, 1.0 / (1.0 + (-xd).exp()));
        let e = (got - want).abs();
        if want >= 1e-30 {
            worst[1] = worst[1].max(e / want / ulp);
        }
        assert!(
            e <= 1e-7 * want.min(1.0) * 4.0 || (want < 1e-30 && e < 1e-30),
            "sigmoid_f32({x:e}) = {got:e}, want {want:e}"
        );
        let (got, want) = (tanh_f32(x) as f64, xd.tanh());
        let e = (got - want).abs() / want.abs().max(1e-38) / ulp;
        worst[2] = worst[2].max(e);
        assert!(
            e <= 4.0,
            "tanh_f32({x:e}) = {got:e}, want {want:e} ({e:.1} ulp)"
        );
    }
    eprintln!(
        "  worst error in ulp: exp {:.2}, sigmoid {:.2}, tanh {:.2}",
        worst[0], worst[1], worst[2]
    );
    assert_eq!(tanh_f32(f32::INFINITY), 1.0);
    assert_eq!(tanh_f32(f32::NEG_INFINITY), -1.0);
    assert_eq!(sigmoid_f32(f32::INFINITY), 1.0);
    assert!((0.0..1e-38).contains(&sigmoid_f32(f32::NEG_INFINITY)));
    assert!(
        exp_f32(f32::NAN).is_nan() && sigmoid_f32(f32::NAN).is_nan() && tanh_f32(f32::NAN).is_nan()
    );
}

#[test]
fn gru_backward_gradcheck_f64() {
    let (rows, din, d) = (3, 4, 5);
    let mut r = rng(7);
    let x = uniform64(&mut r, rows * din, -1.0, 1.0);
    let h = uniform64(&mut r, rows * d, -1.0, 1.0);
    let w_ih = uniform64(&mut r, 3 * d * din, -1.0, 1.0);
    let w_hh = uniform64(&mut r, 3 * d * d, -1.0, 1.0);
    let b_ih = uniform64(&mut r, 3 * d, -1.0, 1.0);
    let b_hh = uniform64(&mut r, 3 * d, -1.0, 1.0);
    let gy = uniform64(&mut r, rows * d, -1.0, 1.0);
    type P<'a> = (
        &'a [f64],
        &'a [f64],
        &'a [f64],
        &'a [f64],
        &'a [f64],
        &'a [f64],
    );
    let loss = |(x, h, w_ih, w_hh, b_ih, b_hh): P| {
        let mut y = vec![0.0; rows * d];
        let mut saved = vec![0.0; rows * 4 * d];
        cpu::gru::forward_naive(
            x, h, w_ih, w_hh, b_ih, b_hh, &mut y, &mut saved, rows, din, d,
        );
        dot(&y, &gy)
    };
    let mut y = vec![0.0; rows * d];
    let mut saved = vec![0.0; rows * 4 * d];
    cpu::gru::forward_naive(
        &x, &h, &w_ih, &w_hh, &b_ih, &b_hh, &mut y, &mut saved, rows, din, d,
    );
    let (mut dx, mut dh) = (vec![0.0; rows * din], vec![0.0; rows * d]);
    let (mut dw_ih, mut dw_hh) = (vec![0.0; 3 * d * din], vec![0.0; 3 * d * d]);
    let (mut db_ih, mut db_hh) = (vec![0.0; 3 * d], vec![0.0; 3 * d]);
    cpu::gru::backward_naive(
        &x,
        &h,
        &w_ih,
        &w_hh,
        &saved,
        &gy,
        Some(&mut dx),
        Some(&mut dh),
        &mut dw_ih,
        &mut dw_hh,
        &mut db_ih,
        &mut db_hh,
        rows,
        din,
        d,
    );
    let n = 10_000;
    grad_check(
        "gru dx",
        &x,
        &dx,
        |v| loss((v, &h, &w_ih, &w_hh, &b_ih, &b_hh)),
        n,
    );
    grad_check(
        "gru dh",
        &h,
        &dh,
        |v| loss((&x, v, &w_ih, &w_hh, &b_ih, &b_hh)),
        n,
    );
    grad_check(
        "gru dW_ih",
        &w_ih,
        &dw_ih,
        |v| loss((&x, &h, v, &w_hh, &b_ih, &b_hh)),
        n,
    );
    grad_check(
        "gru dW_hh",
        &w_hh,
        &dw_hh,
        |v| loss((&x, &h, &w_ih, v, &b_ih, &b_hh)),
        n,
    );
    grad_check(
        "gru db_ih",
        &b_ih,
        &db_ih,
        |v| loss((&x, &h, &w_ih, &w_hh, v, &b_hh)),
        n,
    );
    grad_check(
        "gru db_hh",
        &b_hh,
        &db_hh,
        |v| loss((&x, &h, &w_ih, &w_hh, &b_ih, v)),
        n,
    );
}

/// A 1×1×1 GRU (B = I = D = 1) with distinct weights per gate and b_hn ≠ 0, so that the gate
/// order (r, z, n), the reset gate multiplying W_hn h + b_hn (not h), and h' = (1 − z) n + z h
/// (not z n + (1 − z) h) are all pinned.
mod hand {
    pub const X: f64 = 0.5;
    pub const H: f64 = -0.3;
    pub const W_IH: [f64; 3] = [0.2, -0.4, 0.7];
    pub const W_HH: [f64; 3] = [-0.6, 0.3, 0.9];
    pub const B_IH: [f64; 3] = [0.1, -0.2, 0.05];
    pub const B_HH: [f64; 3] = [0.3, 0.15, -0.25];

    /// Worked on paper:
    ///   r = σ(0.2·0.5 + 0.1 + (−0.6)(−0.3) + 0.3) = σ(0.68)       = 0.663738697
    ///   z = σ(−0.4·0.5 − 0.2 + 0.3(−0.3) + 0.15) = σ(−0.34)       = 0.415809477
    ///   gh_n = 0.9(−0.3) − 0.25                                   = −0.52
    ///   n = tanh(0.7·0.5 + 0.05 + r·gh_n) = tanh(0.054855878)     = 0.054800920
    ///   h' = (1 − z) n + z h                                      = −0.092728665
    pub const R: f64 = 0.6637386974043527;
    pub const Z: f64 = 0.4158094770645927;
    pub const N: f64 = 0.05480091999539577;
    pub const GH_N: f64 = -0.52;
    pub const H_OUT: f64 = -0.09272866500992613;

    /// ∂h'/∂(x, h, W_ih, W_hh, b_ih, b_hh) by the chain rule written out for one unit.
    pub fn grads() -> (f64, f64, [f64; 3], [f64; 3], [f64; 3], [f64; 3]) {
        let da_z = (H - N) * Z * (1.0 - Z);
        let da_n = (1.0 - Z) * (1.0 - N * N);
        let da_r = da_n * GH_N * R * (1.0 - R);
        let dx = da_r * W_IH[0] + da_z * W_IH[1] + da_n * W_IH[2];
        let dh = Z + da_r * W_HH[0] + da_z * W_HH[1] + da_n * R * W_HH[2];
        let db_ih = [da_r, da_z, da_n];
        let db_hh = [da_r, da_z, da_n * R];
        let dw_ih = db_ih.map(|v| v * X);
        let dw_hh = db_hh.map(|v| v * H);
        (dx, dh, dw_ih, dw_hh, db_ih, db_hh)
    }
}

#[test]
fn gru_matches_hand_computed_1x1x1() {
    use hand::*;
    // The constants agree with the formulas they were worked from.
    let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
    let r = sig(W_IH[0] * X + B_IH[0] + W_HH[0] * H + B_HH[0]);
    let z = sig(W_IH[1] * X + B_IH[1] + W_HH[1] * H + B_HH[1]);
    let n = (W_IH[2] * X + B_IH[2] + r * (W_HH[2] * H + B_HH[2])).tanh();
    for (got, want) in [(r, R), (z, Z), (n, N), ((1.0 - z) * n + z * H, H_OUT)] {
        assert!(
            (got - want).abs() < 1e-15,
            "hand constants: {got} vs {want}"
        );
    }
    let (hx, hh, hwi, hwh, hbi, hbh) = grads();
    let want_saved = [R, Z, N, GH_N];

    // f64 reference.
    let (mut y, mut saved) = ([0.0f64; 1], [0.0f64; 4]);
    cpu::gru::forward_naive(
        &[X],
        &[H],
        &W_IH,
        &W_HH,
        &B_IH,
        &B_HH,
        &mut y,
        &mut saved,
        1,
        1,
        1,
    );
    assert!((y[0] - H_OUT).abs() < 1e-15, "f64 h' {} vs {H_OUT}", y[0]);
    for (g, w) in saved.iter().zip(want_saved) {
        assert!(
            (g - w).abs() < 1e-15,
            "f64 saved {saved:?} vs {want_saved:?}"
        );
    }
    let (mut dx, mut dh) = ([0.0f64; 1], [0.0f64; 1]);
    let (mut dwi, mut dwh, mut dbi, mut dbh) = ([0.0f64; 3], [0.0f64; 3], [0.0f64; 3], [0.0f64; 3]);
    cpu::gru::backward_naive(
        &[X],
        &[H],
        &W_IH,
        &W_HH,
        &saved,
        &[1.0],
        Some(&mut dx),
        Some(&mut dh),
        &mut dwi,
        &mut dwh,
        &mut dbi,
        &mut dbh,
        1,
        1,
        1,
    );
    let flat = |a: f64, b: f64, c: [f64; 3], d: [f64; 3], e: [f64; 3], f: [f64; 3]| {
        let mut v = vec![a, b];
        v.extend(c.into_iter().chain(d).chain(e).chain(f));
        v
    };
    let want_g = flat(hx, hh, hwi, hwh, hbi, hbh);
    let got_g = flat(dx[0], dh[0], dwi, dwh, dbi, dbh);
    for (i, (g, w)) in got_g.iter().zip(&want_g).enumerate() {
        assert!((g - w).abs() < 1e-14, "f64 grad {i}: {g} vs {w}");
    }

    // f32 fast CPU path and the GPU against the same values.
    let f = |v: &[f64]| v.iter().map(|&a| a as f32).collect::<Vec<f32>>();
    let want32 = f(&want_g);
    let (x, h, wi, wh, bi, bh) = (f(&[X]), f(&[H]), f(&W_IH), f(&W_HH), f(&B_IH), f(&B_HH));
    let (mut y32, mut s32) = (vec![0.0f32; 1], vec![0.0f32; 4]);
    cpu::gru::forward(&x, &h, &wi, &wh, &bi, &bh, &mut y32, &mut s32, 1, 1, 1);
    assert_close("cpu f32 h'", &y32, &f(&[H_OUT]), &[], ATOL, RTOL);
    assert_close(
        "cpu f32 saved",
        &s32,
        &f(&want_saved),
        &[("gate", 4)],
        ATOL,
        RTOL,
    );
    let mut g32 = Grads {
        dx: vec![0.0; 1],
        dh: vec![0.0; 1],
        dw_ih: vec![0.0; 3],
        dw_hh: vec![0.0; 3],
        db_ih: vec![0.0; 3],
        db_hh: vec![0.0; 3],
    };
    let mut sc = cpu::gru::Scratch::default();
    cpu::gru::backward(
        &x,
        &h,
        &wi,
        &wh,
        &s32,
        &[1.0],
        Some(&mut g32.dx),
        Some(&mut g32.dh),
        &mut g32.dw_ih,
        &mut g32.dw_hh,
        &mut g32.db_ih,
        &mut g32.db_hh,
        &mut sc,
        1,
        1,
        1,
    );
    let flat32 = |g: &Grads| -> Vec<f32> {
        [&g.dx, &g.dh, &g.dw_ih, &g.dw_hh, &g.db_ih, &g.db_hh]
            .into_iter()
            .flatten()
            .copied()
            .collect()
    };
    assert_close("cpu f32 grads", &flat32(&g32), &want32, &[], ATOL, RTOL);

    let Some(g) = gpu("gru_matches_hand_computed_1x1x1") else {
        return;
    };
    let up = |v: &[f32], l: &str| g.upload(v, l);
    let (gx, gh, gwi, gwh, gbi, gbh) = (
        up(&x, "x"),
        up(&h, "h"),
        up(&wi, "w_ih"),
        up(&wh, "w_hh"),
        up(&bi, "b_ih"),
        up(&bh, "b_hh"),
    );
    let (gy, gsaved) = (g.zeros(1, "h_out"), g.zeros(4, "saved"));
    let gs = gpu::gru::Scratch::new(&g, 1, 1);
    gpu::gru::forward(
        &g, &gx, &gh, &gwi, &gwh, &gbi, &gbh, &gy, &gsaved, &gs, 1, 1, 1,
    );
    assert_close("gpu h'", &g.read(&gy), &f(&[H_OUT]), &[], ATOL, RTOL);
    assert_close(
        "gpu saved",
        &g.read(&gsaved),
        &f(&want_saved),
        &[("gate", 4)],
        ATOL,
        RTOL,
    );
    let gdho = up(&[1.0], "dh_out");
    let (gdx, gdh) = (g.zeros(1, "dx"), g.zeros(1, "dh"));
    let (gdwi, gdwh, gdbi, gdbh) = (
        g.zeros(3, "dwi"),
        g.zeros(3, "dwh"),
        g.zeros(3, "dbi"),
        g.zeros(3, "dbh"),
    );
    gpu::gru::backward(
        &g,
        &gx,
        &gh,
        &gwi,
        &gwh,
        &gsaved,
        &gdho,
        Some(&gdx),
        Some(&gdh),
        &gdwi,
        &gdwh,
        &gdbi,
        &gdbh,
        &gs,
        1,
        1,
        1,
    );
    let got = Grads {
        dx: g.read(&gdx),
        dh: g.read(&gdh),
        dw_ih: g.read(&gdwi),
        dw_hh: g.read(&gdwh),
        db_ih: g.read(&gdbi),
        db_hh: g.read(&gdbh),
    };
    assert_close("gpu grads", &flat32(&got), &want32, &[], ATOL, RTOL);
}

/// The fused cell kernels at B = 70 007, D = 128: saved [B, 4D] is 143 MB, past llvmpipe's
/// 128 MiB storage binding limit, so the cell launches split into row chunks. (The matmuls'
/// own chunking is tested by the linear family; they are left out here to keep the target fast.)
#[test]
fn gru_cell_large_batch_matches_cpu() {
    let Some(g) = gpu("gru_cell_large_batch_matches_cpu") else {
        return;
    };
    let (rows, d) = (70_007, 128);
    let limit = g.limits().max_storage_buffer_binding_size as usize / 4;
    eprintln!(
        "  saved: {} words, binding limit {limit} words",
        rows * 4 * d
    );
    let mut r = rng(900);
    let n3 = rows * 3 * d;
    let gi = uniform(&mut r, n3, -3.0, 3.0);
    let gh = uniform(&mut r, n3, -3.0, 3.0);
    let h = uniform(&mut r, rows * d, -1.0, 1.0);
    let dh_out = uniform(&mut r, rows * d, -1.0, 1.0);
    let (mut h_out, mut saved) = (vec![0.0; rows * d], vec![0.0; rows * 4 * d]);
    cpu::gru::gru_cell_forward(&gi, &gh, &h, &mut h_out, &mut saved, rows, d);
    let (mut dgi, mut dgh, mut dh) = (vec![0.0; n3], vec![0.0; n3], vec![0.0; rows * d]);
    cpu::gru::gru_cell_backward(&saved, &h, &dh_out, &mut dgi, &mut dgh, &mut dh, rows, d);

    let (ggi, ggh, gh_) = (g.upload(&gi, "gi"), g.upload(&gh, "gh"), g.upload(&h, "h"));
    let (gho, gsaved) = (g.zeros(rows * d, "h_out"), g.zeros(rows * 4 * d, "saved"));
    gpu::gru::gru_cell_forward(&g, &ggi, &ggh, &gh_, &gho, &gsaved, rows, d);
    let dims = [("row", rows), ("ch", d)];
    let name = format!("gru cell B={rows} D={d}");
    assert_close(
        &format!("{name} h'"),
        &g.read(&gho),
        &h_out,
        &dims,
        ATOL,
        RTOL,
    );
    compare_saved(&name, &g.read(&gsaved), &saved, rows, d, [ATOL; 4]);
    // Backward from the CPU's saved gates.
    let gsaved = g.upload(&saved, "saved");
    let gdho = g.upload(&dh_out, "dh_out");
    let (gdgi, gdgh, gdh) = (
        g.zeros(n3, "dgi"),
        g.zeros(n3, "dgh"),
        g.zeros(rows * d, "dh"),
    );
    gpu::gru::gru_cell_backward(&g, &gsaved, &gh_, &gdho, &gdgi, &gdgh, &gdh, rows, d);
    let dims3 = [("row", rows), ("gate", 3), ("ch", d)];
    assert_close(
        &format!("{name} dgi"),
        &g.read(&gdgi),
        &dgi,
        &dims3,
        ATOL,
        RTOL,
    );
    assert_close(
        &format!("{name} dgh"),
        &g.read(&gdgh),
        &dgh,
        &dims3,
        ATOL,
        RTOL,
    );
    assert_close(&format!("{name} dh"), &g.read(&gdh), &dh, &dims, ATOL, RTOL);
}

/// The fused forward (per block of rows: both products into a thread-local buffer, then the
/// cell) against the unfused one it replaced: the two whole products, the biases added, then the
/// cell pass. In bf16 (where AMX runs) bit for bit; in f32 within the products' rounding (the gemm
/// crate's kernels depend on the block's shape). At either precision one thread and two give the
/// same bits (the blocks are fixed by the row count). Row counts around the blocks (128 rows in
/// bf16, 512 in f32).
#[test]
fn gru_forward_fused_is_the_products_then_the_cell() {
    use ac2c_gpu::cpu::gemm::{matmul, row_major, transposed, with_precision, Precision};
    let amx = common::amx("gru_forward_fused_is_the_products_then_the_cell");
    let mut precisions = vec![Precision::F32];
    if amx {
        precisions.push(Precision::Bf16);
    }
    let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
    let pools: Vec<rayon::ThreadPool> = [1, 2]
        .iter()
        .map(|&t| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
        })
        .collect();
    for (si, &(rows, din, d)) in [(5, 29, 5), (129, 128, 128), (300, 28, 33), (1000, 7, 16)]
        .iter()
        .enumerate()
    {
        let c = Case::new(900 + si as u64, rows, din, d);
        for &p in &precisions {
            let name = format!("{} {p:?}", c.name());
            // Unfused: gi = x W_ihᵀ + b_ih and gh = h W_hhᵀ + b_hh whole, then the cell (which
            // adds zero biases: the same sums).
            let (want_h, want_s) = with_precision(p, || {
                let (mut gi, mut gh) = (vec![0.0; rows * 3 * d], vec![0.0; rows * 3 * d]);
                matmul(
                    &c.x,
                    row_major(din),
                    &c.w_ih,
                    transposed(din),
                    &mut gi,
                    rows,
                    3 * d,
                    din,
                    false,
                );
                matmul(
                    &c.h,
                    row_major(d),
                    &c.w_hh,
                    transposed(d),
                    &mut gh,
                    rows,
                    3 * d,
                    d,
                    false,
                );
                for (row_i, row_h) in gi.chunks_exact_mut(3 * d).zip(gh.chunks_exact_mut(3 * d)) {
                    row_i.iter_mut().zip(&c.b_ih).for_each(|(v, b)| *v += b);
                    row_h.iter_mut().zip(&c.b_hh).for_each(|(v, b)| *v += b);
                }
                let (mut ho, mut sv) = (vec![0.0; rows * d], vec![0.0; rows * 4 * d]);
                cpu::gru::gru_cell_forward(&gi, &gh, &c.h, &mut ho, &mut sv, rows, d);
                (ho, sv)
            });
            let runs: Vec<(Vec<f32>, Vec<f32>)> = pools
                .iter()
                .map(|pool| {
                    let (mut ho, mut sv) = (vec![f32::NAN; rows * d], vec![f32::NAN; rows * 4 * d]);
                    // The precision is set on the pool's thread (the caller), as the backend does.
                    pool.install(|| {
                        with_precision(p, || {
                            cpu::gru::forward(
                                &c.x, &c.h, &c.w_ih, &c.w_hh, &c.b_ih, &c.b_hh, &mut ho, &mut sv,
                                rows, din, d,
                            )
                        })
                    });
                    (ho, sv)
                })
                .collect();
            let (ho, sv) = &runs[0];
            assert_eq!(bits(ho), bits(&runs[1].0), "{name}: h' on 1 and 2 threads");
            assert_eq!(
                bits(sv),
                bits(&runs[1].1),
                "{name}: saved on 1 and 2 threads"
            );
            if p == Precision::Bf16 {
                assert_eq!(bits(ho), bits(&want_h), "{name}: h'");
                assert_eq!(bits(sv), bits(&want_s), "{name}: saved");
            } else {
                let (ah, ag) = (atol_for_sum(d), atol_for_sum(din + d));
                assert_close(
                    &format!("{name} h'"),
                    ho,
                    &want_h,
                    &[("row", rows), ("ch", d)],
                    ag,
                    RTOL,
                );
                compare_saved(&name, sv, &want_s, rows, d, [ag, ag, ag, ah]);
            }
        }
    }
}

/// `encoder_gru_forward` (the actor's encoder and GRU in one call; the CPU fuses them by blocks
/// of rows) against the same backend's `linear_forward_relu` then `gru_forward`: x, h' and every
/// saved gate. In bf16 (where AMX runs) bit for bit (the encoder's bias starts the accumulators
/// in both); in f32 within the encoder product's rounding (the gemm crate's kernel depends on
/// the block's shape) carried through the GRU; the GPU (the trait's composition) within that
/// tolerance of the CPU's fused call. Row counts around the blocks (128 in bf16, 512 in f32), about half
/// the encoder outputs negative (the relu cuts). Outputs start as NaN (each is written).
#[test]
fn encoder_gru_forward_is_the_encoder_then_the_gru() {
    use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
    /// [x, h', saved] of the fused call and of the two ops.
    fn run<B: Backend>(
        be: &B,
        c: &Case,
        obs: &[f32],
        w_enc: &[f32],
        b_enc: &[f32],
        o: usize,
    ) -> [[Vec<f32>; 3]; 2] {
        let (rows, din, d) = (c.rows, c.din, c.d);
        let up = |v: &[f32]| be.upload(v, "in");
        let (bo, bw, bb, h) = (up(obs), up(w_enc), up(b_enc), up(&c.h));
        let gru = [up(&c.w_ih), up(&c.w_hh), up(&c.b_ih), up(&c.b_hh)];
        let nan = |n: usize| be.upload(&vec![f32::NAN; n], "out");
        let outs = |x: &B::Buf, ho: &B::Buf, sv: &B::Buf| [be.read(x), be.read(ho), be.read(sv)];
        let pre = be.zeros(rows * din, "pre");
        let (x, ho, sv) = (nan(rows * din), nan(rows * d), nan(rows * 4 * d));
        be.encoder_gru_forward(
            [&bo, &bw, &bb],
            &pre,
            &x,
            &h,
            gru.each_ref(),
            &ho,
            &sv,
            rows,
            o,
            din,
            d,
        );
        let fused = outs(&x, &ho, &sv);
        let (x2, ho2, sv2) = (nan(rows * din), nan(rows * d), nan(rows * 4 * d));
        be.linear_forward_relu(&bo, &bw, Some(&bb), &pre, &x2, rows, o, din);
        let [wi, wh, bi, bh] = &gru;
        be.gru_forward(&x2, &h, wi, wh, bi, bh, &ho2, &sv2, rows, din, d);
        [fused, outs(&x2, &ho2, &sv2)]
    }
    let cpu = CpuBackend::new();
    let bf16 = common::amx("encoder_gru_forward_is_the_encoder_then_the_gru (bf16)")
        .then(|| CpuBackend::bf16().expect("AMX is available"));
    let g = gpu("encoder_gru_forward_is_the_encoder_then_the_gru").map(GpuBackend::new);
    for (si, &(rows, o, din, d)) in [
        (5, 13, 29, 5),
        (129, 28, 128, 128),
        (600, 29, 30, 33),
        (1100, 7, 16, 16),
    ]
    .iter()
    .enumerate()
    {
        let c = Case::new(950 + si as u64, rows, din, d);
        let mut r = rng(960 + si as u64);
        let obs = uniform(&mut r, rows * o, -1.0, 1.0);
        let w_enc = uniform(&mut r, din * o, -1.0, 1.0);
        let b_enc = uniform(&mut r, din, -0.5, 0.5);
        let names = ["x", "h'", "saved"];
        let [fused, two] = run(&cpu, &c, &obs, &w_enc, &b_enc, o);
        assert!(
            fused[0].iter().filter(|&&v| v == 0.0).count() > rows * din / 4,
            "the relu should cut"
        );
        for ((name, got), want) in names.iter().zip(&fused).zip(&two) {
            // x within the encoder sum's rounding; h' and the gates carry it through the GRU.
            let atol = atol_for_sum(o + din + d);
            assert_close(
                &format!("{} f32 {name}", c.name()),
                got,
                want,
                &[],
                atol,
                RTOL,
            );
        }
        if let Some(bf) = &bf16 {
            let [fused, two] = run(bf, &c, &obs, &w_enc, &b_enc, o);
            for ((name, got), want) in names.iter().zip(&fused).zip(&two) {
                assert_eq!(got, want, "{} bf16 {name}: not the two ops' bits", c.name());
            }
        }
        if let Some(gb) = &g {
            // The GPU runs the two ops; against the CPU's fused call.
            let [gpu_fused, _] = run(gb, &c, &obs, &w_enc, &b_enc, o);
            for ((name, got), want) in names.iter().zip(&gpu_fused).zip(&fused) {
                let atol = atol_for_sum(o + din + d);
                let what = format!("{} gpu vs cpu {name}", c.name());
                assert_close(&what, got, want, &[], atol, RTOL);
            }
        }
    }
}
