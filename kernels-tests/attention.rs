//! `attention` family tests: GPU vs CPU (forward: out, scores, weights; backward: dq, dk, dv and
//! the dscores intermediate) over random neighbour lists, the CPU fast path vs the plain loops,
//! the layout of the saved buffers, hand-worked cases, exact masking, and the f64
//! finite-difference check of the CPU backward. The unsuffixed tests run AC2C's options; the
//! `*_options_*` tests repeat the GPU-vs-CPU, fast-vs-naive and gradient checks for every other
//! entry of [`OPTS`].

mod common;
use ac2c_gpu::cpu::attention as cpu_attn;
use ac2c_gpu::cpu::simd::{with_level, Level};
use ac2c_gpu::engine::{AttnOpts, AttnRound};
use ac2c_gpu::gpu::attention::{self as gpu_attn, Variant};
use common::*;
use rand::rngs::StdRng;
use rand::Rng;

/// One problem: E envs of N agents, K = N − 1 slots (K = 0 for N = 1), width D.
#[derive(Clone, Copy, Debug)]
struct Case {
    e: usize,
    n: usize,
    d: usize,
    gated: bool,
    /// Lists from random directed graphs (j ∈ N(i) without i ∈ N(j)) instead of symmetric ones.
    directed: bool,
}

impl Case {
    fn b(&self) -> usize {
        self.e * self.n
    }
    fn k(&self) -> usize {
        self.n - 1
    }
    fn ks(&self) -> usize {
        self.n
    }
}

/// D ∈ {128, 5} × N ∈ {10, 1, 3, 20, 2} × E ∈ {7, 67} × gate/no gate on symmetric graphs, plus
/// directed graphs for N = 10 and (D = 5) N = 4 (a gather that confused "j lists i" with
/// "i lists j" would pass on symmetric lists). No B is a multiple of 64.
fn cases() -> Vec<Case> {
    let mut v = Vec::new();
    for d in [128, 5] {
        for (n, directed) in [
            (10, false),
            (1, false),
            (3, false),
            (20, false),
            (2, false),
            (10, true),
            (4, true),
        ] {
            if n == 4 && d != 5 {
                continue; // one more shape is one more set of pipelines to compile on lavapipe
            }
            for e in [7, 67] {
                for gated in [false, true] {
                    v.push(Case {
                        e,
                        n,
                        d,
                        gated,
                        directed,
                    });
                }
            }
        }
    }
    v
}

/// Neighbour lists of one env from a random graph over n agents: `adj[a][b]` says b ∈ N(a).
/// Lists ascending, padding filled with garbage (huge values, u32::MAX, in-range agent ids).
fn lists_from(
    rng: &mut StdRng,
    adj: &[Vec<bool>],
    k: usize,
    idx: &mut Vec<u32>,
    count: &mut Vec<u32>,
) {
    let n = adj.len();
    for (a, row) in adj.iter().enumerate() {
        let list: Vec<u32> = (0..n)
            .filter(|&b| b != a && row[b])
            .map(|b| b as u32)
            .collect();
        assert!(list.len() <= k);
        count.push(list.len() as u32);
        for s in 0..k {
            idx.push(if s < list.len() {
                list[s]
            } else {
                match rng.random_range(0..3) {
                    0 => rng.random::<u32>(),
                    1 => u32::MAX,
                    _ => rng.random_range(0..n as u32),
                }
            });
        }
    }
}

/// Random graphs, one per env: edge probability cycling over 0 (nobody has
/// neighbours), 1 (full rows), 0.5 and 0.2; in the random envs one agent is isolated and
/// another connected to everyone.
/// With `directed`, each edge direction is drawn on its own.
#[allow(clippy::needless_range_loop)] // adjacency matrices read best indexed
fn random_lists(rng: &mut StdRng, e: usize, n: usize, directed: bool) -> (Vec<u32>, Vec<u32>) {
    let (mut idx, mut count) = (Vec::new(), Vec::new());
    for env in 0..e {
        let p = [0.0, 1.0, 0.5, 0.2][env % 4];
        let mut adj = vec![vec![false; n]; n];
        for a in 0..n {
            for b in a + 1..n {
                let on = rng.random_bool(p);
                adj[a][b] = on;
                adj[b][a] = if directed { rng.random_bool(p) } else { on };
            }
        }
        if n >= 3 && p > 0.0 && p < 1.0 {
            let (iso, hub) = (env % n, (env + 1) % n);
            for b in 0..n {
                adj[iso][b] = false;
                adj[b][iso] = false;
            }
            for b in 0..n {
                if b != hub && b != iso {
                    adj[hub][b] = true;
                    adj[b][hub] = !directed || adj[b][hub];
                }
            }
        }
        lists_from(rng, &adj, n - 1, &mut idx, &mut count);
    }
    (idx, count)
}

#[derive(Clone)]
struct Inputs {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    idx: Vec<u32>,
    count: Vec<u32>,
    gate: Option<Vec<f32>>,
    dout: Vec<f32>,
}

fn inputs(seed: u64, c: Case) -> Inputs {
    let mut r = rng(seed);
    let bd = c.b() * c.d;
    let q = uniform(&mut r, bd, -1.0, 1.0);
    let k = uniform(&mut r, bd, -1.0, 1.0);
    let v = uniform(&mut r, bd, -1.0, 1.0);
    let dout = uniform(&mut r, bd, -1.0, 1.0);
    let (idx, count) = random_lists(&mut r, c.e, c.n, c.directed);
    let gate = c.gated.then(|| {
        (0..c.b())
            .map(|_| if r.random_bool(0.5) { 1.0 } else { 0.0 })
            .collect()
    });
    Inputs {
        q,
        k,
        v,
        idx,
        count,
        gate,
        dout,
    }
}

struct Fwd {
    out: Vec<f32>,
    scores: Vec<f32>,
    weights: Vec<f32>,
}

struct Bwd {
    dq: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
    dscores: Vec<f32>,
}

/// The options the tests run: AC2C's, the baselines' plain dot product with a linear output, and
/// the two in between (each nonlinearity on its own), plus a slope other than 0.01 and 1 without
/// tanh.
const OPTS: [AttnOpts; 5] = [
    AttnOpts::AC2C,
    AttnOpts::PLAIN,
    AttnOpts {
        slope: 0.2,
        tanh: true,
    },
    AttnOpts {
        slope: 1.0,
        tanh: true,
    },
    AttnOpts {
        slope: 0.2,
        tanh: false,
    },
];

fn cpu_forward(x: &Inputs, c: Case, naive: bool) -> Fwd {
    cpu_forward_with(AttnOpts::AC2C, x, c, naive)
}

fn cpu_forward_with(opts: AttnOpts, x: &Inputs, c: Case, naive: bool) -> Fwd {
    let mut f = Fwd {
        out: vec![f32::NAN; c.b() * c.d],
        scores: vec![f32::NAN; c.b() * c.ks()],
        weights: vec![f32::NAN; c.b() * c.ks()],
    };
    let run = if naive {
        cpu_attn::forward_naive::<f32>
    } else {
        cpu_attn::forward
    };
    run(
        opts,
        &x.q,
        &x.k,
        &x.v,
        &x.idx,
        &x.count,
        x.gate.as_deref(),
        &mut f.out,
        &mut f.scores,
        &mut f.weights,
        c.n,
        c.k(),
        c.d,
    );
    f
}

fn cpu_backward(x: &Inputs, f: &Fwd, c: Case, naive: bool) -> Bwd {
    cpu_backward_with(AttnOpts::AC2C, x, f, c, naive)
}

fn cpu_backward_with(opts: AttnOpts, x: &Inputs, f: &Fwd, c: Case, naive: bool) -> Bwd {
    let bd = c.b() * c.d;
    let mut b = Bwd {
        dq: vec![f32::NAN; bd],
        dk: vec![f32::NAN; bd],
        dv: vec![f32::NAN; bd],
        dscores: vec![f32::NAN; c.b() * c.ks()],
    };
    let run = if naive {
        cpu_attn::backward_naive::<f32>
    } else {
        cpu_attn::backward
    };
    run(
        opts,
        &x.q,
        &x.k,
        &x.v,
        &x.idx,
        &x.count,
        x.gate.as_deref(),
        &f.out,
        &f.scores,
        &f.weights,
        &x.dout,
        &mut b.dq,
        &mut b.dk,
        &mut b.dv,
        &mut b.dscores,
        c.n,
        c.k(),
        c.d,
    );
    b
}

/// Output buffers are pre-filled with NaN so that an element the kernel forgets to write fails.
fn nan_buf(g: &Gpu, len: usize, label: &str) -> ac2c_gpu::gpu::GpuBuf {
    g.upload(&vec![f32::NAN; len], label)
}

fn gpu_forward(g: &Gpu, var: Variant, x: &Inputs, c: Case) -> Fwd {
    gpu_forward_with(g, var, AttnOpts::AC2C, x, c)
}

fn gpu_forward_with(g: &Gpu, var: Variant, opts: AttnOpts, x: &Inputs, c: Case) -> Fwd {
    let (q, k, v) = (
        g.upload(&x.q, "q"),
        g.upload(&x.k, "k"),
        g.upload(&x.v, "v"),
    );
    let (idx, count) = (g.upload(&x.idx, "idx"), g.upload(&x.count, "count"));
    let gate = x.gate.as_ref().map(|z| g.upload(z, "gate"));
    let out = nan_buf(g, c.b() * c.d, "out");
    let scores = nan_buf(g, c.b() * c.ks(), "scores");
    let weights = nan_buf(g, c.b() * c.ks(), "weights");
    gpu_attn::forward_with(
        g,
        var,
        opts,
        &q,
        &k,
        &v,
        &idx,
        &count,
        gate.as_ref(),
        &out,
        &scores,
        &weights,
        c.n,
        c.k(),
        c.d,
    );
    Fwd {
        out: g.read(&out),
        scores: g.read(&scores),
        weights: g.read(&weights),
    }
}

fn gpu_backward_with(g: &Gpu, var: Variant, opts: AttnOpts, x: &Inputs, f: &Fwd, c: Case) -> Bwd {
    let (q, k, v) = (
        g.upload(&x.q, "q"),
        g.upload(&x.k, "k"),
        g.upload(&x.v, "v"),
    );
    let (idx, count) = (g.upload(&x.idx, "idx"), g.upload(&x.count, "count"));
    let gate = x.gate.as_ref().map(|z| g.upload(z, "gate"));
    let (out, scores, weights) = (
        g.upload(&f.out, "out"),
        g.upload(&f.scores, "scores"),
        g.upload(&f.weights, "weights"),
    );
    let dout = g.upload(&x.dout, "dout");
    let bd = c.b() * c.d;
    let (dq, dk, dv) = (
        nan_buf(g, bd, "dq"),
        nan_buf(g, bd, "dk"),
        nan_buf(g, bd, "dv"),
    );
    let dscores = nan_buf(g, c.b() * c.ks(), "dscores");
    gpu_attn::backward_with(
        g,
        var,
        opts,
        &q,
        &k,
        &v,
        &idx,
        &count,
        gate.as_ref(),
        &out,
        &scores,
        &weights,
        &dout,
        &dq,
        &dk,
        &dv,
        &dscores,
        c.n,
        c.k(),
        c.d,
    );
    Bwd {
        dq: g.read(&dq),
        dk: g.read(&dk),
        dv: g.read(&dv),
        dscores: g.read(&dscores),
    }
}

fn row_dims(c: Case) -> [(&'static str, usize); 3] {
    [("env", c.e), ("agent", c.n), ("channel", c.d)]
}
fn slot_dims(c: Case) -> [(&'static str, usize); 3] {
    [("env", c.e), ("agent", c.n), ("slot", c.ks())]
}

// Tolerances. Both sides sum in the same order (measured on lavapipe: scores and every backward
// output bit-identical, out and weights within 2.4e-7 from exp/tanh ulps). A GPU compiler may
// still contract a·b + c into an FMA, which changes the rounding of the D-term dot products that
// every output is built from (O(1) terms, ≤ K + 1 = 20 slots): hence atol_for_sum(D).
fn tol(c: Case) -> f32 {
    atol_for_sum(c.d)
}

/// Both GPU layouts are checked everywhere.
const VARIANTS: [Variant; 2] = [Variant::Row, Variant::Wide];

/// Largest error per output over all cases, printed once per variant.
fn report(test: &str, var: Variant, names: &[&str], worst: &[f32]) {
    let parts: Vec<String> = names
        .iter()
        .zip(worst)
        .map(|(n, e)| format!("{n} {e:e}"))
        .collect();
    eprintln!(
        "  {test} {var:?}: max |gpu − cpu| over all cases: {}",
        parts.join(", ")
    );
}

/// GPU forward (both variants) vs the CPU fast path over every case with `opts`; case ci draws
/// its inputs from seed `seed0 + ci`.
fn forward_matches_cpu(g: &Gpu, opts: AttnOpts, seed0: u64) {
    for var in VARIANTS {
        let mut worst = [0.0f32; 3];
        for (ci, c) in cases().into_iter().enumerate() {
            let x = inputs(seed0 + ci as u64, c);
            let want = cpu_forward_with(opts, &x, c, false);
            let got = gpu_forward_with(g, var, opts, &x, c);
            let name = format!("{var:?} {opts:?} {c:?}");
            let (t, rd, sd) = (tol(c), row_dims(c), slot_dims(c));
            let errs = [
                assert_close(&format!("out {name}"), &got.out, &want.out, &rd, t, RTOL),
                assert_close(
                    &format!("scores {name}"),
                    &got.scores,
                    &want.scores,
                    &sd,
                    t,
                    RTOL,
                ),
                assert_close(
                    &format!("weights {name}"),
                    &got.weights,
                    &want.weights,
                    &sd,
                    t,
                    RTOL,
                ),
            ];
            for (w, e) in worst.iter_mut().zip(errs) {
                *w = w.max(e);
            }
        }
        report(
            &format!("forward {opts:?}"),
            var,
            &["out", "scores", "weights"],
            &worst,
        );
    }
}

#[test]
fn attention_forward_matches_cpu() {
    let Some(g) = gpu("attention_forward_matches_cpu") else {
        return;
    };
    forward_matches_cpu(&g, AttnOpts::AC2C, 0);
}

/// [`attention_forward_matches_cpu`] for the options other than AC2C's.
#[test]
fn attention_forward_options_match_cpu() {
    let Some(g) = gpu("attention_forward_options_match_cpu") else {
        return;
    };
    for (oi, &opts) in OPTS.iter().enumerate().skip(1) {
        forward_matches_cpu(&g, opts, 10_000 * oi as u64);
    }
}

/// GPU backward (both variants) vs the CPU fast path over every case with `opts`, from the CPU
/// forward's saved buffers; case ci draws its inputs from seed `seed0 + ci`.
fn backward_matches_cpu(g: &Gpu, opts: AttnOpts, seed0: u64) {
    for var in VARIANTS {
        let mut worst = [0.0f32; 4];
        for (ci, c) in cases().into_iter().enumerate() {
            let x = inputs(seed0 + ci as u64, c);
            let f = cpu_forward_with(opts, &x, c, false);
            let want = cpu_backward_with(opts, &x, &f, c, false);
            let got = gpu_backward_with(g, var, opts, &x, &f, c);
            let name = format!("{var:?} {opts:?} {c:?}");
            let (t, rd, sd) = (tol(c), row_dims(c), slot_dims(c));
            let errs = [
                assert_close(&format!("dq {name}"), &got.dq, &want.dq, &rd, t, RTOL),
                assert_close(&format!("dk {name}"), &got.dk, &want.dk, &rd, t, RTOL),
                assert_close(&format!("dv {name}"), &got.dv, &want.dv, &rd, t, RTOL),
                assert_close(
                    &format!("dscores {name}"),
                    &got.dscores,
                    &want.dscores,
                    &sd,
                    t,
                    RTOL,
                ),
            ];
            for (w, e) in worst.iter_mut().zip(errs) {
                *w = w.max(e);
            }
        }
        report(
            &format!("backward {opts:?}"),
            var,
            &["dq", "dk", "dv", "dscores"],
            &worst,
        );
    }
}

#[test]
fn attention_backward_matches_cpu() {
    let Some(g) = gpu("attention_backward_matches_cpu") else {
        return;
    };
    backward_matches_cpu(&g, AttnOpts::AC2C, 1000);
}

/// [`attention_backward_matches_cpu`] for the options other than AC2C's.
#[test]
fn attention_backward_options_match_cpu() {
    let Some(g) = gpu("attention_backward_options_match_cpu") else {
        return;
    };
    for (oi, &opts) in OPTS.iter().enumerate().skip(1) {
        backward_matches_cpu(&g, opts, 1000 + 10_000 * oi as u64);
    }
}

/// The CPU rejects lists the kernels do not support (the GPU trusts them): entries that are not
/// strictly ascending (the shader's gather stops at the first entry past j) or name self.
#[test]
#[should_panic(expected = "not strictly ascending")]
fn attention_rejects_unsorted_lists() {
    let c = Case {
        e: 1,
        n: 3,
        d: 2,
        gated: false,
        directed: false,
    };
    let mut x = inputs(5, c);
    x.count = vec![2, 0, 0];
    x.idx[..2].copy_from_slice(&[2, 1]);
    cpu_forward(&x, c, false);
}

#[test]
#[should_panic(expected = "not another agent")]
fn attention_rejects_self_in_list() {
    let c = Case {
        e: 2,
        n: 3,
        d: 2,
        gated: false,
        directed: false,
    };
    let mut x = inputs(6, c);
    x.count = vec![0, 0, 0, 0, 1, 0]; // env 1, agent 1 lists itself
    x.idx[4 * 2] = 1;
    cpu_forward(&x, c, false);
}

/// CPU-only shapes on top of [`cases`] (no GPU pipelines to compile): D = 37 (two whole 16-column
/// blocks of the per-env transpose and a tail) with N = 17 and 16 (two lane blocks, one full).
fn cpu_cases() -> Vec<Case> {
    let mut v = cases();
    // D with whole 64-column blocks and a remainder (the fast sums' two paths).
    for gated in [false, true] {
        v.push(Case {
            e: 5,
            n: 10,
            d: 100,
            gated,
            directed: false,
        });
    }
    for n in [17, 16] {
        for gated in [false, true] {
            v.push(Case {
                e: 3,
                n,
                d: 37,
                gated,
                directed: n == 17,
            });
        }
    }
    v
}

/// The fast path (per-env dot products with lane j = agent j where the CPU has AVX2 or AVX-512F, else
/// four accumulators) keeps the plain loops' summation order exactly, so it agrees with them bit
/// for bit, except `out` with tanh, where the fast path's rational tanh is within 4.1e-7 of
/// libm's (the tanh argument itself is bit-identical). Checked at every vector level this CPU has
/// (`simd::with_level`: the portable build and the AVX2 one too, not only the widest). Case ci
/// draws from seed `seed0 + ci`.
fn fast_path_matches_naive(opts: AttnOpts, seed0: u64) {
    let out_tol = if opts.tanh { 4.1e-7 } else { 0.0 };
    let levels = Level::available();
    eprintln!("  attention fast path {opts:?} checked at {levels:?}");
    for (ci, c) in cpu_cases().into_iter().enumerate() {
        let x = inputs(seed0 + ci as u64, c);
        let f0 = cpu_forward_with(opts, &x, c, true);
        let b0 = cpu_backward_with(opts, &x, &f0, c, true);
        for &level in &levels {
            let (f1, b1) = with_level(level, || {
                (
                    cpu_forward_with(opts, &x, c, false),
                    cpu_backward_with(opts, &x, &f0, c, false),
                )
            });
            let name = format!("{opts:?} {c:?} {level:?}");
            assert_close(
                &format!("out {name}"),
                &f1.out,
                &f0.out,
                &row_dims(c),
                out_tol,
                0.0,
            );
            let sd = slot_dims(c);
            assert_close(
                &format!("scores {name}"),
                &f1.scores,
                &f0.scores,
                &sd,
                0.0,
                0.0,
            );
            assert_close(
                &format!("weights {name}"),
                &f1.weights,
                &f0.weights,
                &sd,
                0.0,
                0.0,
            );
            let rd = row_dims(c);
            assert_close(&format!("dq {name}"), &b1.dq, &b0.dq, &rd, 0.0, 0.0);
            assert_close(&format!("dk {name}"), &b1.dk, &b0.dk, &rd, 0.0, 0.0);
            assert_close(&format!("dv {name}"), &b1.dv, &b0.dv, &rd, 0.0, 0.0);
            assert_close(
                &format!("dscores {name}"),
                &b1.dscores,
                &b0.dscores,
                &sd,
                0.0,
                0.0,
            );
        }
    }
}

#[test]
fn attention_fast_path_matches_naive() {
    fast_path_matches_naive(AttnOpts::AC2C, 2000);
}

/// [`attention_fast_path_matches_naive`] for the options other than AC2C's.
#[test]
fn attention_fast_path_options_match_naive() {
    for (oi, &opts) in OPTS.iter().enumerate().skip(1) {
        fast_path_matches_naive(opts, 2000 + 10_000 * oi as u64);
    }
}

/// `tanh_fast` against f64 tanh on a dense grid over [−20, 20] (and ±∞): within 4.1e-7, odd,
/// saturating at ±1, exact at 0.
#[test]
fn attention_tanh_fast_is_accurate() {
    let n = 400_000;
    let mut worst = (0.0f64, 0.0f32);
    for i in 0..=n {
        let x = (-20.0 + 40.0 * i as f64 / n as f64) as f32;
        let got = cpu_attn::tanh_fast(x);
        let err = (got as f64 - (x as f64).tanh()).abs();
        if err > worst.0 {
            worst = (err, x);
        }
        assert_eq!(got, -cpu_attn::tanh_fast(-x), "odd at {x}");
        assert!(got.abs() <= 1.0, "|tanh_fast({x})| = {got} > 1");
    }
    assert!(
        worst.0 <= 4.1e-7,
        "tanh_fast: max error {:e} at {}",
        worst.0,
        worst.1
    );
    assert_eq!(cpu_attn::tanh_fast(0.0), 0.0);
    assert_eq!(cpu_attn::tanh_fast(f32::INFINITY), 1.0);
    assert_eq!(cpu_attn::tanh_fast(f32::NEG_INFINITY), -1.0);
    eprintln!("tanh_fast: max |err| {:e} at {}", worst.0, worst.1);
}

/// What the saved buffers must look like: closed rows all zero (forward and backward), unused
/// slots zero, weights summing to 1 on open rows, a row with no neighbours attending to itself
/// with α = 1 and out = tanh(v_self).
#[test]
fn attention_saved_layout() {
    let mut seen = [0usize; 3]; // closed rows, self-only rows, full rows
    for (ci, c) in cases().into_iter().enumerate() {
        let x = inputs(3000 + ci as u64, c);
        let f = cpu_forward(&x, c, false);
        let b = cpu_backward(&x, &f, c, false);
        let (d, ks) = (c.d, c.ks());
        for i in 0..c.b() {
            let (w, e) = (
                &f.weights[i * ks..(i + 1) * ks],
                &f.scores[i * ks..(i + 1) * ks],
            );
            let ds = &b.dscores[i * ks..(i + 1) * ks];
            let closed = x.gate.as_ref().is_some_and(|z| z[i] == 0.0);
            if closed {
                seen[0] += 1;
                let all = [
                    w,
                    e,
                    ds,
                    &f.out[i * d..(i + 1) * d],
                    &b.dq[i * d..(i + 1) * d],
                ];
                assert!(
                    all.iter().all(|r| r.iter().all(|&v| v == 0.0)),
                    "closed row {i} {c:?}"
                );
                continue;
            }
            let cnt = x.count[i] as usize;
            for s in cnt + 1..ks {
                assert!(
                    w[s] == 0.0 && e[s] == 0.0 && ds[s] == 0.0,
                    "unused slot {i},{s} {c:?}"
                );
            }
            let sum: f32 = w.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5, "row {i}: Σα = {sum} {c:?}");
            if cnt == 0 {
                seen[1] += 1;
                assert_eq!(w[0], 1.0, "self-only row {i} {c:?}");
                for ch in 0..d {
                    let want = cpu_attn::tanh_fast(x.v[i * d + ch]);
                    assert_eq!(f.out[i * d + ch], want, "row {i} {c:?}");
                }
            }
            if cnt == c.k() && c.k() > 0 {
                seen[2] += 1;
            }
        }
    }
    assert!(
        seen.iter().all(|&s| s > 0),
        "cases cover closed/self-only/full rows: {seen:?}"
    );
}

/// N = 2, D = 2 (K = 1), worked by hand. Env 0: the two agents see each other; env 1: nobody
/// has neighbours (self only). Agent 1 of env 0 has a negative score (leaky slope).
#[test]
fn attention_forward_hand_worked() {
    let (n, k, d) = (2, 1, 2);
    let q = [1.0, 0.0, 0.0, 1.0, 0.5, 0.5, -1.0, 2.0];
    let kk = [1.0, 1.0, 2.0, -1.0, 1.0, -1.0, 0.5, 0.25];
    let v = [0.5, -0.5, 1.0, 2.0, 0.25, 0.75, -0.125, 0.875]; // exact in f32
    let idx = [1, 0, 7, 99]; // env 1: padding garbage
    let count = [1, 1, 0, 0];
    let r2 = 2f64.sqrt();
    let lk = |x: f64| if x > 0.0 { x } else { 0.01 * x };
    // env 0, row 0: S = {0, 1}; q0·k0 = 1, q0·k1 = 2.
    let (e00, e01) = (lk(1.0 / r2), lk(2.0 / r2));
    let a00 = e00.exp() / (e00.exp() + e01.exp());
    let a01 = e01.exp() / (e00.exp() + e01.exp());
    // row 1: S = {1, 0} (self first); q1·k1 = −1, q1·k0 = 1.
    let (e11, e10) = (lk(-1.0 / r2), lk(1.0 / r2));
    assert!(e11 < 0.0);
    let a11 = e11.exp() / (e11.exp() + e10.exp());
    let a10 = e10.exp() / (e11.exp() + e10.exp());
    // env 1: rows 2, 3 attend to themselves; q2·k2 = 0, q3·k3 = −0.5 + 0.5 = 0.
    let (e22, e33) = (lk(0.0), lk(0.0));
    let want_scores = [e00, e01, e11, e10, e22, 0.0, e33, 0.0];
    let want_weights = [a00, a01, a11, a10, 1.0, 0.0, 1.0, 0.0];
    let want_out = [
        (a00 * 0.5 + a01 * 1.0).tanh(),
        (a00 * -0.5 + a01 * 2.0).tanh(),
        (a11 * 1.0 + a10 * 0.5).tanh(),
        (a11 * 2.0 + a10 * -0.5).tanh(),
        0.25f64.tanh(),
        0.75f64.tanh(),
        (-0.125f64).tanh(),
        0.875f64.tanh(),
    ];
    let to32 = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<_>>();
    let c = Case {
        e: 2,
        n,
        d,
        gated: false,
        directed: false,
    };
    let x = Inputs {
        q: q.to_vec(),
        k: kk.to_vec(),
        v: v.to_vec(),
        idx: idx.to_vec(),
        count: count.to_vec(),
        gate: None,
        dout: vec![0.0; 8],
    };
    let check = |who: &str, f: &Fwd, gated: bool| {
        let mut wo = to32(&want_out);
        if gated {
            wo[2..4].fill(0.0); // z = [1, 0, 1, 1]: row 1 closed
        }
        let (mut ws, mut ww) = (to32(&want_scores), to32(&want_weights));
        if gated {
            ws[2..4].fill(0.0);
            ww[2..4].fill(0.0);
        }
        assert_close(&format!("{who} out"), &f.out, &wo, &row_dims(c), ATOL, RTOL);
        assert_close(
            &format!("{who} scores"),
            &f.scores,
            &ws,
            &slot_dims(c),
            ATOL,
            RTOL,
        );
        assert_close(
            &format!("{who} weights"),
            &f.weights,
            &ww,
            &slot_dims(c),
            ATOL,
            RTOL,
        );
    };
    // f64 reference too (the gradient check's instantiation).
    let mut f64s_out = vec![0.0f64; 8];
    let (mut s64, mut w64) = (vec![0.0f64; 8], vec![0.0f64; 8]);
    cpu_attn::forward_naive::<f64>(
        AttnOpts::AC2C,
        &f64s(&x.q),
        &f64s(&x.k),
        &f64s(&x.v),
        &x.idx,
        &x.count,
        None,
        &mut f64s_out,
        &mut s64,
        &mut w64,
        n,
        k,
        d,
    );
    for (got, want) in [
        (&f64s_out, &want_out[..]),
        (&s64, &want_scores[..]),
        (&w64, &want_weights[..]),
    ] {
        for (a, b) in got.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "f64 reference: {a} vs {b}");
        }
    }
    check("cpu", &cpu_forward(&x, c, false), false);
    check("cpu naive", &cpu_forward(&x, c, true), false);
    let xg = Inputs {
        gate: Some(vec![1.0, 0.0, 1.0, 1.0]),
        ..x.clone()
    };
    let cg = Case { gated: true, ..c };
    check("cpu gated", &cpu_forward(&xg, cg, false), true);
    check("cpu naive gated", &cpu_forward(&xg, cg, true), true);
    if let Some(g) = gpu("attention_forward_hand_worked") {
        for var in VARIANTS {
            check(&format!("gpu {var:?}"), &gpu_forward(&g, var, &x, c), false);
            check(
                &format!("gpu {var:?} gated"),
                &gpu_forward(&g, var, &xg, cg),
                true,
            );
        }
    }
}

/// PLAIN (slope 1, no tanh) on 1 env of N = 2, D = 2 (K = 1), forward and backward, worked by
/// hand: the agents see each other, and agent 1's self score is negative, so a slope other than 1
/// or a leftover tanh shows. Gated too (z = [1, 0]): row 1 is skipped, but agent 1 is still
/// heard by agent 0.
#[test]
fn attention_plain_hand_worked() {
    let (n, k, d) = (2, 1, 2);
    let c = Case {
        e: 1,
        n,
        d,
        gated: false,
        directed: false,
    };
    let x = Inputs {
        q: vec![1.0, 0.0, 0.0, 1.0],  // q0 = (1, 0), q1 = (0, 1)
        k: vec![1.0, 1.0, 2.0, -1.0], // k0 = (1, 1), k1 = (2, −1)
        v: vec![0.5, -0.5, 1.0, 2.0], // v0 = (½, −½), v1 = (1, 2)
        idx: vec![1, 0],
        count: vec![1, 1],
        gate: None,
        dout: vec![0.25, -1.0, 0.5, 2.0], // dout0 = (¼, −1), dout1 = (½, 2)
    };
    let r2 = 2f64.sqrt();
    let sig = |t: f64| 1.0 / (1.0 + (-t).exp());
    // Row 0, S = (0, 1): e00 = q0·k0/√2 = 1/√2, e01 = q0·k1/√2 = 2/√2.
    // Row 1, S = (1, 0): e11 = q1·k1/√2 = −1/√2 (slope 1: kept), e10 = q1·k0/√2 = 1/√2.
    let (e00, e01, e11, e10) = (1.0 / r2, 2.0 / r2, -1.0 / r2, 1.0 / r2);
    // Two slots: α_first = σ(e_first − e_second).
    let (a00, a11) = (sig(e00 - e01), sig(e11 - e10));
    let (a01, a10) = (1.0 - a00, 1.0 - a11);
    // out_i = Σ_s α_is v_js (no tanh).
    let out = [
        a00 * 0.5 + a01 * 1.0,
        a00 * -0.5 + a01 * 2.0,
        a11 * 1.0 + a10 * 0.5,
        a11 * 2.0 + a10 * -0.5,
    ];
    // dα_is = dout_i · v_js: dα00 = ⅛ + ½, dα01 = ¼ − 2, dα11 = ½ + 4, dα10 = ¼ − 1. With two
    // slots de_first = α_first α_second (dα_first − dα_second) = −de_second; slope 1: dscores = de.
    let de00 = a00 * a01 * (0.625 - -1.75);
    let de11 = a11 * a10 * (4.5 - -0.75);
    // dq_i = Σ_s de_is k_js/√2;  dk_j = Σ_(i,s): js=j de_is q_i/√2;  dv_j = Σ α_is dout_i.
    let dq = [-de00 / r2, 2.0 * de00 / r2, de11 / r2, -2.0 * de11 / r2];
    let dk = [de00 / r2, -de11 / r2, -de00 / r2, de11 / r2];
    let dv = [
        a00 * 0.25 + a10 * 0.5,
        -a00 + a10 * 2.0,
        a01 * 0.25 + a11 * 0.5,
        -a01 + a11 * 2.0,
    ];
    let want = Worked64 {
        out: out.to_vec(),
        scores: vec![e00, e01, e11, e10],
        weights: vec![a00, a01, a11, a10],
        dq: dq.to_vec(),
        dk: dk.to_vec(),
        dv: dv.to_vec(),
        dscores: vec![de00, -de00, de11, -de11],
    };
    // Gated, z = [1, 0]: row 1's outputs, saved buffers, dscores and dq are 0, and only row 0
    // sends gradient to k and v.
    let want_gated = Worked64 {
        out: vec![out[0], out[1], 0.0, 0.0],
        scores: vec![e00, e01, 0.0, 0.0],
        weights: vec![a00, a01, 0.0, 0.0],
        dq: vec![dq[0], dq[1], 0.0, 0.0],
        dk: vec![de00 / r2, 0.0, -de00 / r2, 0.0],
        dv: vec![a00 * 0.25, -a00, a01 * 0.25, -a01],
        dscores: vec![de00, -de00, 0.0, 0.0],
    };
    let xg = Inputs {
        gate: Some(vec![1.0, 0.0]),
        ..x.clone()
    };
    let cg = Case { gated: true, ..c };
    let opts = AttnOpts::PLAIN;

    // f64 plain loops, to 1e-12.
    for (x, w) in [(&x, &want), (&xg, &want_gated)] {
        let g64 = x.gate.as_deref().map(f64s);
        let (q, kk, v, dout) = (f64s(&x.q), f64s(&x.k), f64s(&x.v), f64s(&x.dout));
        let mut o = vec![f64::NAN; 4];
        let (mut sc, mut wt) = (vec![f64::NAN; 4], vec![f64::NAN; 4]);
        cpu_attn::forward_naive(
            opts,
            &q,
            &kk,
            &v,
            &x.idx,
            &x.count,
            g64.as_deref(),
            &mut o,
            &mut sc,
            &mut wt,
            n,
            k,
            d,
        );
        let (mut gq, mut gk, mut gv, mut ds) = (
            vec![f64::NAN; 4],
            vec![f64::NAN; 4],
            vec![f64::NAN; 4],
            vec![f64::NAN; 4],
        );
        cpu_attn::backward_naive(
            opts,
            &q,
            &kk,
            &v,
            &x.idx,
            &x.count,
            g64.as_deref(),
            &o,
            &sc,
            &wt,
            &dout,
            &mut gq,
            &mut gk,
            &mut gv,
            &mut ds,
            n,
            k,
            d,
        );
        for (name, got, want) in [
            ("out", &o, &w.out),
            ("scores", &sc, &w.scores),
            ("weights", &wt, &w.weights),
            ("dq", &gq, &w.dq),
            ("dk", &gk, &w.dk),
            ("dv", &gv, &w.dv),
            ("dscores", &ds, &w.dscores),
        ] {
            for (i, (a, b)) in got.iter().zip(want.iter()).enumerate() {
                assert!(
                    (a - b).abs() < 1e-12,
                    "f64 reference {name}[{i}] (gated {}): {a} vs {b}",
                    x.gate.is_some()
                );
            }
        }
    }

    // f32: CPU fast and naive, GPU both variants (the backward from the CPU forward's buffers).
    let check = |who: &str, c: Case, f: &Fwd, b: &Bwd, w: &Worked64| {
        let to32 = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<_>>();
        let (rd, sd) = (row_dims(c), slot_dims(c));
        for (name, got, want, dims) in [
            ("out", &f.out, &w.out, &rd),
            ("scores", &f.scores, &w.scores, &sd),
            ("weights", &f.weights, &w.weights, &sd),
            ("dq", &b.dq, &w.dq, &rd),
            ("dk", &b.dk, &w.dk, &rd),
            ("dv", &b.dv, &w.dv, &rd),
            ("dscores", &b.dscores, &w.dscores, &sd),
        ] {
            assert_close(&format!("{who} {name}"), got, &to32(want), dims, ATOL, RTOL);
        }
    };
    let g = gpu("attention_plain_hand_worked");
    for (x, c, w) in [(&x, c, &want), (&xg, cg, &want_gated)] {
        let tag = if c.gated { " gated" } else { "" };
        for naive in [false, true] {
            let f = cpu_forward_with(opts, x, c, naive);
            let b = cpu_backward_with(opts, x, &f, c, naive);
            let who = if naive { "cpu naive" } else { "cpu" };
            check(&format!("{who}{tag}"), c, &f, &b, w);
        }
        if let Some(g) = &g {
            let f_cpu = cpu_forward_with(opts, x, c, false);
            for var in VARIANTS {
                let f = gpu_forward_with(g, var, opts, x, c);
                let b = gpu_backward_with(g, var, opts, x, &f_cpu, c);
                check(&format!("gpu {var:?}{tag}"), c, &f, &b, w);
            }
        }
    }
}

/// What a hand-worked case must give, in f64: the forward's buffers and the backward's.
struct Worked64 {
    out: Vec<f64>,
    scores: Vec<f64>,
    weights: Vec<f64>,
    dq: Vec<f64>,
    dk: Vec<f64>,
    dv: Vec<f64>,
    dscores: Vec<f64>,
}

/// Rows whose set lacks agent b are bit-for-bit unchanged when b's k and v change, and nothing
/// changes when the padding garbage changes; rows whose set holds b do change (so the test can
/// fail). Checked on the CPU (fast and naive) and the GPU.
#[test]
fn attention_masking_is_exact() {
    let c = Case {
        e: 7,
        n: 10,
        d: 5,
        gated: true,
        directed: true,
    };
    let x = inputs(4242, c);
    let (n, kk, d, ks) = (c.n, c.k(), c.d, c.ks());
    // Perturb agent b = env % N of every env; re-roll all padding.
    let mut y = x.clone();
    let mut r = rng(99);
    for env in 0..c.e {
        let j = env * n + env % n;
        for ch in 0..d {
            y.k[j * d + ch] += 0.5;
            y.v[j * d + ch] -= 0.75;
        }
    }
    for i in 0..c.b() {
        for s in x.count[i] as usize..kk {
            y.idx[i * kk + s] = r.random();
        }
    }
    let contains = |i: usize| {
        let env = i / n;
        let b = (env % n) as u32;
        let a = (i % n) as u32;
        let open = x.gate.as_ref().is_none_or(|z| z[i] != 0.0);
        open && (a == b || x.idx[i * kk..i * kk + x.count[i] as usize].contains(&b))
    };
    let mut runs: Vec<(String, Fwd, Fwd)> = vec![
        (
            "cpu".into(),
            cpu_forward(&x, c, false),
            cpu_forward(&y, c, false),
        ),
        (
            "cpu naive".into(),
            cpu_forward(&x, c, true),
            cpu_forward(&y, c, true),
        ),
    ];
    if let Some(g) = gpu("attention_masking_is_exact") {
        for var in VARIANTS {
            let (f0, f1) = (gpu_forward(&g, var, &x, c), gpu_forward(&g, var, &y, c));
            runs.push((format!("gpu {var:?}"), f0, f1));
        }
    }
    for (who, f0, f1) in &runs {
        let (mut same, mut changed) = (0, 0);
        for i in 0..c.b() {
            let o = (i * d..(i + 1) * d, i * ks..(i + 1) * ks);
            let eq = f0.out[o.0.clone()] == f1.out[o.0.clone()]
                && f0.scores[o.1.clone()] == f1.scores[o.1.clone()]
                && f0.weights[o.1.clone()] == f1.weights[o.1.clone()];
            if contains(i) {
                assert!(
                    !eq,
                    "{who}: row {i} holds the perturbed agent but did not change"
                );
                changed += 1;
            } else {
                assert!(
                    eq,
                    "{who}: row {i} changed although its set lacks the perturbed agent"
                );
                same += 1;
            }
        }
        assert!(
            same > 0 && changed > 0,
            "{who}: {same} unchanged, {changed} changed"
        );
    }
}

/// Lists for the gradient check (N = 4, K = 3): env 0 a random symmetric graph, env 1 a
/// hand-written asymmetric one, env 2 a random directed one.
#[allow(clippy::needless_range_loop)]
fn gradcheck_lists(r: &mut StdRng) -> (Vec<u32>, Vec<u32>) {
    let n = 4;
    let (mut idx, mut count) = (Vec::new(), Vec::new());
    let mut sym = vec![vec![false; n]; n];
    for a in 0..n {
        for b in a + 1..n {
            let on = r.random_bool(0.6);
            sym[a][b] = on;
            sym[b][a] = on;
        }
    }
    lists_from(r, &sym, 3, &mut idx, &mut count);
    // 0 → {1, 2}, 1 → {3}, 2 → {}, 3 → {0, 1, 2}
    let asym = [
        vec![false, true, true, false],
        vec![false, false, false, true],
        vec![false, false, false, false],
        vec![true, true, true, false],
    ];
    lists_from(r, &asym, 3, &mut idx, &mut count);
    let directed: Vec<Vec<bool>> = (0..n)
        .map(|a| (0..n).map(|b| a != b && r.random_bool(0.5)).collect())
        .collect();
    lists_from(r, &directed, 3, &mut idx, &mut count);
    (idx, count)
}

/// Finite differences of the f64 plain loops with `opts` (N = 4, K = 3, D = 3; the lists of
/// [`gradcheck_lists`]), ungated and gated, seeds `seed0` and `seed0 + 1`.
fn backward_gradcheck_f64(opts: AttnOpts, seed0: u64) {
    let (e, n, kk, d) = (3, 4, 3, 3);
    let b = e * n;
    for gated in [false, true] {
        let mut r = rng(seed0 + gated as u64);
        let (idx, count) = gradcheck_lists(&mut r);
        assert_eq!(&count[4..8], &[2, 1, 0, 3]);
        let q = uniform64(&mut r, b * d, -1.5, 1.5);
        let k = uniform64(&mut r, b * d, -1.5, 1.5);
        let v = uniform64(&mut r, b * d, -1.5, 1.5);
        let gy = uniform64(&mut r, b * d, -1.0, 1.0);
        let gate: Option<Vec<f64>> =
            gated.then(|| (0..b).map(|i| if i % 5 == 2 { 0.0 } else { 1.0 }).collect());
        let z = gate.as_deref();
        let fwd = |q: &[f64], k: &[f64], v: &[f64]| {
            let mut out = vec![0.0; b * d];
            let (mut s, mut w) = (vec![0.0; b * n], vec![0.0; b * n]);
            cpu_attn::forward_naive(
                opts, q, k, v, &idx, &count, z, &mut out, &mut s, &mut w, n, kk, d,
            );
            (out, s, w)
        };
        let (out, s, w) = fwd(&q, &k, &v);
        let (mut dq, mut dk, mut dv) = (vec![0.0; b * d], vec![0.0; b * d], vec![0.0; b * d]);
        let mut ds = vec![0.0; b * n];
        cpu_attn::backward_naive(
            opts, &q, &k, &v, &idx, &count, z, &out, &s, &w, &gy, &mut dq, &mut dk, &mut dv,
            &mut ds, n, kk, d,
        );
        let tag = format!("{}{opts:?}", if gated { " gated " } else { " " });
        grad_check(
            &format!("attention dq{tag}"),
            &q,
            &dq,
            |x| dot(&fwd(x, &k, &v).0, &gy),
            1000,
        );
        grad_check(
            &format!("attention dk{tag}"),
            &k,
            &dk,
            |x| dot(&fwd(&q, x, &v).0, &gy),
            1000,
        );
        grad_check(
            &format!("attention dv{tag}"),
            &v,
            &dv,
            |x| dot(&fwd(&q, &k, x).0, &gy),
            1000,
        );
        // Agent 2 of env 1 listens to nobody but is heard by 0 and 3: its dk must be non-zero.
        assert!(
            dk[6 * d..7 * d].iter().any(|&x| x != 0.0),
            "dk of a listed-only agent"
        );
    }
}

#[test]
fn attention_backward_gradcheck_f64() {
    backward_gradcheck_f64(AttnOpts::AC2C, 77);
}

/// [`attention_backward_gradcheck_f64`] for the options other than AC2C's.
#[test]
fn attention_backward_options_gradcheck_f64() {
    for (oi, &opts) in OPTS.iter().enumerate().skip(1) {
        backward_gradcheck_f64(opts, 77 + 10 * oi as u64);
    }
}

/// Each output `names[o]` of `got` has `want`'s bits (`what` names the path and the case).
fn assert_bits(what: &str, names: &[&str], got: &[Vec<f32>], want: &[Vec<f32>]) {
    for ((name, g), w) in names.iter().zip(got).zip(want) {
        assert!(
            g.len() == w.len() && g.iter().zip(w).all(|(a, b)| a.to_bits() == b.to_bits()),
            "{what}: {name} is not the composed round's bits"
        );
    }
}

/// One round through `Backend::attention_round_forward`: q', v, out, scores, weights read back.
fn backend_round<B: ac2c_gpu::engine::Backend>(
    be: &B,
    x: &[f32],
    m: &[f32],
    wv: &[f32],
    idx: &[u32],
    count: &[u32],
    c: Case,
) -> [Vec<f32>; 5] {
    let (rows, d, ks) = (c.b(), c.d, c.ks());
    let x = be.upload(x, "x");
    let (m, wv) = (be.upload(m, "m"), be.upload(wv, "wv"));
    let (idx, count) = (be.upload_u32(idx, "idx"), be.upload_u32(count, "count"));
    let z = |n: usize| be.zeros(n, "out");
    let (q, v, out, sc, wt) = (
        z(rows * d),
        z(rows * d),
        z(rows * d),
        z(rows * ks),
        z(rows * ks),
    );
    be.attention_round_forward(&AttnRound {
        x: &x,
        m: &m,
        wv: &wv,
        idx: &idx,
        count: &count,
        qv: [&q, &v],
        saved: [&out, &sc, &wt],
        rows,
        n_agents: c.n,
        k_slots: c.k(),
        d,
    });
    [&q, &v, &out, &sc, &wt].map(|b| be.read(b))
}

/// One round's backward through `Backend::attention_round_backward` from the composed forward's
/// buffers `f` = [q', v, out, scores, weights]: dq', dk, dv, dscores and dx (from `dx0`) read back.
#[allow(clippy::too_many_arguments)]
fn backend_round_backward<B: ac2c_gpu::engine::Backend>(
    be: &B,
    x: &[f32],
    m: &[f32],
    wv: &[f32],
    idx: &[u32],
    count: &[u32],
    f: &[Vec<f32>; 5],
    dout: &[f32],
    dx0: &[f32],
    c: Case,
) -> [Vec<f32>; 5] {
    let (rows, d, ks) = (c.b(), c.d, c.ks());
    let up = |v: &[f32]| be.upload(v, "in");
    let (x, m, wv, dout, dx) = (up(x), up(m), up(wv), up(dout), up(dx0));
    let [q, v, out, sc, wt] = f.each_ref().map(|b| up(b));
    let (idx, count) = (be.upload_u32(idx, "idx"), be.upload_u32(count, "count"));
    let z = |n: usize| be.zeros(n, "out");
    let (dq, dk, dv, ds) = (z(rows * d), z(rows * d), z(rows * d), z(rows * ks));
    let round = AttnRound {
        x: &x,
        m: &m,
        wv: &wv,
        idx: &idx,
        count: &count,
        qv: [&q, &v],
        saved: [&out, &sc, &wt],
        rows,
        n_agents: c.n,
        k_slots: c.k(),
        d,
    };
    be.attention_round_backward(&round, &dout, [&dq, &dk, &dv], &ds, &dx);
    [&dq, &dk, &dv, &ds, &dx].map(|b| be.read(b))
}

/// The round by blocks of envs (`cpu::attention::round_forward`: each block's projections and
/// attention on one thread) is, bit for bit, the composed round (`project_many` over all rows,
/// then `forward`), and its backward (`round_backward`) the composed one (`backward`, then
/// dx += dq'·m, += dv·wv, += dk): every output, at awkward sizes (blocks that do not divide the envs, N = 1,
/// 3, 7, 10, 20, D = 24, 40, 128), through the CPU backend too; where the products are not
/// [`ac2c_gpu::cpu::tall`]'s the backend composes instead (checked the same way). The GPU
/// backend's round (the trait's composition) agrees within the GPU tolerance.
#[test]
fn attention_round_by_env_blocks_is_the_composed_round() {
    use ac2c_gpu::cpu::activation::add;
    use ac2c_gpu::cpu::linear::{backward_input, project_many};
    use ac2c_gpu::engine::CpuBackend;
    let g = gpu("attention_round_by_env_blocks_is_the_composed_round")
        .map(ac2c_gpu::engine::GpuBackend::new);
    let tall_here = ac2c_gpu::cpu::tall::takes_b(24, 24);
    let mut fused = 0;
    for (ci, &(e, n, d)) in [
        (37, 10, 128),
        (53, 3, 40),
        (11, 20, 128),
        (41, 7, 24),
        (5, 10, 128),
        (9, 1, 24),
        (200, 1, 24),
    ]
    .iter()
    .enumerate()
    {
        let c = Case {
            e,
            n,
            d,
            gated: false,
            directed: ci % 2 == 1,
        };
        let (rows, ks) = (c.b(), c.ks());
        let mut r = rng(7100 + ci as u64);
        let x = uniform(&mut r, rows * d, -1.0, 1.0);
        let m = uniform(&mut r, d * d, -0.2, 0.2);
        let wv = uniform(&mut r, d * d, -0.2, 0.2);
        let (idx, count) = random_lists(&mut r, e, n, c.directed);
        // The composed round.
        let (mut q, mut v) = (vec![0.0; rows * d], vec![0.0; rows * d]);
        project_many(&x, &[&m, &wv], &mut [&mut q, &mut v], rows, d, d);
        let (mut out, mut sc, mut wt) = (
            vec![0.0; rows * d],
            vec![0.0; rows * ks],
            vec![0.0; rows * ks],
        );
        cpu_attn::forward(
            AttnOpts::AC2C,
            &q,
            &x,
            &v,
            &idx,
            &count,
            None,
            &mut out,
            &mut sc,
            &mut wt,
            n,
            c.k(),
            d,
        );
        let want = [q, v, out, sc, wt];
        let names = ["q'", "v", "out", "scores", "weights"];
        let fuses = cpu_attn::round_fuses(rows, n, d);
        // Where the CPU takes tall products, every round of at least one block fuses.
        assert_eq!(fuses, tall_here && rows >= 96, "{c:?}: round_fuses");
        if fuses {
            fused += 1;
            let mut got: [Vec<f32>; 5] = [
                vec![0.0; rows * d],
                vec![0.0; rows * d],
                vec![0.0; rows * d],
                vec![0.0; rows * ks],
                vec![0.0; rows * ks],
            ];
            let [gq, gv, go, gs, gw] = &mut got;
            cpu_attn::round_forward(
                AttnOpts::AC2C,
                &x,
                [&m, &wv],
                &idx,
                &count,
                [gq, gv],
                go,
                gs,
                gw,
                n,
                c.k(),
                d,
            );
            assert_bits(&format!("round_forward {c:?}"), &names, &got, &want);
        }
        let cpu = backend_round(&CpuBackend::new(), &x, &m, &wv, &idx, &count, c);
        assert_bits(&format!("CpuBackend round {c:?}"), &names, &cpu, &want);
        // The backward, composed: the attention's, then dx += dq'·m, dx += dv·wv, dx += dk.
        let dout = uniform(&mut r, rows * d, -1.0, 1.0);
        let dx0 = uniform(&mut r, rows * d, -1.0, 1.0);
        let (mut dq, mut dk, mut dv) = (
            vec![0.0; rows * d],
            vec![0.0; rows * d],
            vec![0.0; rows * d],
        );
        let mut ds = vec![0.0; rows * ks];
        let [q, v, out, sc, wt] = &want;
        cpu_attn::backward(
            AttnOpts::AC2C,
            q,
            &x,
            v,
            &idx,
            &count,
            None,
            out,
            sc,
            wt,
            &dout,
            &mut dq,
            &mut dk,
            &mut dv,
            &mut ds,
            n,
            c.k(),
            d,
        );
        let mut dx = dx0.clone();
        backward_input(&m, &dq, &mut dx, rows, d, d, true);
        backward_input(&wv, &dv, &mut dx, rows, d, d, true);
        add(&dk, &mut dx, 1.0);
        let want_b = [dq, dk, dv, ds, dx];
        let names_b = ["dq'", "dk", "dv", "dscores", "dx"];
        if fuses {
            let mut got = want_b.clone().map(|b| vec![f32::NAN; b.len()]);
            got[4] = dx0.clone();
            let [gq, gk, gv, gs, gx] = &mut got;
            cpu_attn::round_backward(
                AttnOpts::AC2C,
                &x,
                [&m, &wv],
                [q, v],
                &idx,
                &count,
                out,
                sc,
                wt,
                &dout,
                [gq, gk, gv],
                gs,
                gx,
                n,
                c.k(),
                d,
            );
            assert_bits(&format!("round_backward {c:?}"), &names_b, &got, &want_b);
        }
        let cpu_b = backend_round_backward(
            &CpuBackend::new(),
            &x,
            &m,
            &wv,
            &idx,
            &count,
            &want,
            &dout,
            &dx0,
            c,
        );
        assert_bits(
            &format!("CpuBackend round backward {c:?}"),
            &names_b,
            &cpu_b,
            &want_b,
        );
        if let Some(gb) = &g {
            let gpu = backend_round(gb, &x, &m, &wv, &idx, &count, c);
            let dims: &[(&str, usize)] = &[];
            for ((name, g), w) in names.iter().zip(&gpu).zip(&want) {
                assert_close(&format!("gpu round {name} {c:?}"), g, w, dims, tol(c), RTOL);
            }
            let gpu_b =
                backend_round_backward(gb, &x, &m, &wv, &idx, &count, &want, &dout, &dx0, c);
            for ((name, g), w) in names_b.iter().zip(&gpu_b).zip(&want_b) {
                // dx sums 2D products and dk: the products' sums in another order on the GPU.
                assert_close(
                    &format!("gpu round backward {name} {c:?}"),
                    g,
                    w,
                    dims,
                    atol_for_sum(2 * d),
                    RTOL,
                );
            }
        }
    }
    eprintln!(
        "  attention round: {fused} of 7 cases by env blocks (tall products here: {tall_here})"
    );
    if tall_here {
        assert_eq!(fused, 5, "the five cases of at least 96 rows fuse");
    }
}
