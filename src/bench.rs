//! `ac2c-gpu bench kernels`: the kernel measurements of `benches/kernels.rs` as a command users run
//! on their own machine. One result per (kernel, backend, shape); `--json` prints one JSON object
//! per line, e.g. `{"suite":"kernels","name":"linear_forward","backend":"cpu","rows":40960,
//! "in":128,"out":128,"gflops":123.4}`.

use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};

use crate::engine::{Act, AdamConfig, Backend, CpuBackend, GpuBackend};

/// Agent rows benchmarked: E = 64, 512, 4096 envs × N = 10 agents.
pub const BENCH_ROWS: [usize; 3] = [640, 5_120, 40_960];

/// One measurement.
#[derive(Clone, Debug)]
pub struct BenchResult {
    pub name: String,
    pub backend: String,
    /// Shape fields in a stable order (rows, in, out, ...).
    pub shape: Vec<(&'static str, usize)>,
    pub seconds: f64,
    /// Floating-point operations per call (0 when the kernel is memory-bound and reported in GB/s).
    pub flops: f64,
    /// Bytes moved per call (inputs read + outputs written once).
    pub bytes: f64,
}

impl BenchResult {
    pub fn gflops(&self) -> f64 {
        self.flops / self.seconds / 1e9
    }
    pub fn gbytes(&self) -> f64 {
        self.bytes / self.seconds / 1e9
    }
    pub fn to_json(&self) -> Value {
        let mut m = Map::new();
        m.insert("suite".into(), json!("kernels"));
        m.insert("name".into(), json!(self.name));
        m.insert("backend".into(), json!(self.backend));
        for (k, v) in &self.shape {
            m.insert((*k).into(), json!(v));
        }
        m.insert("us_per_call".into(), json!(round(self.seconds * 1e6, 2)));
        if self.flops > 0.0 {
            m.insert("gflops".into(), json!(round(self.gflops(), 2)));
        }
        m.insert("gbytes_per_s".into(), json!(round(self.gbytes(), 2)));
        Value::Object(m)
    }
    pub fn to_row(&self) -> String {
        let shape: Vec<String> = self.shape.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let rate = if self.flops > 0.0 {
            format!("{:8.2} GFLOP/s", self.gflops())
        } else {
            format!("{:8.2} GB/s    ", self.gbytes())
        };
        format!(
            "{:<24} {:<4} {:<32} {:>10.1} us  {}",
            self.name,
            self.backend,
            shape.join(" "),
            self.seconds * 1e6,
            rate
        )
    }
}

fn round(v: f64, digits: i32) -> f64 {
    let p = 10f64.powi(digits);
    (v * p).round() / p
}

/// Seconds per call of `f`: warm up, then repeat until `min_time` has passed (at least 3 calls).
/// `sync` waits for asynchronous work (the GPU queue) and is called before reading the clock.
pub fn time_per_call(mut f: impl FnMut(), sync: impl Fn(), min_time: Duration) -> f64 {
    f();
    sync();
    let start = Instant::now();
    let mut calls = 0u32;
    while calls < 3 || start.elapsed() < min_time {
        f();
        calls += 1;
        if calls.is_multiple_of(8) {
            sync();
        }
    }
    sync();
    start.elapsed().as_secs_f64() / calls as f64
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn seeded(n: usize, seed: u64) -> Vec<f32> {
    // A cheap deterministic fill; values in [-1, 1).
    (0..n)
        .map(|i| {
            let h = splitmix64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ i as u64);
            (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// Which backends to measure.
pub struct Targets<'a> {
    pub cpu: Option<&'a CpuBackend>,
    pub gpu: Option<&'a GpuBackend>,
}

/// One benchmark case: a closure that runs the kernel once (recording it, on the GPU) and a sync
/// that waits for the device. Shared by `ac2c-gpu bench kernels` and `benches/kernels.rs`.
pub struct Case<'a> {
    pub name: &'static str,
    pub backend: &'static str,
    pub shape: Vec<(&'static str, usize)>,
    pub flops: f64,
    pub bytes: f64,
    pub run: Box<dyn FnMut() + 'a>,
    pub sync: Box<dyn Fn() + 'a>,
}

impl Case<'_> {
    /// Time the case (see [`time_per_call`]).
    pub fn measure(mut self, min_time: Duration) -> BenchResult {
        let seconds = time_per_call(&mut self.run, &self.sync, min_time);
        BenchResult {
            name: self.name.into(),
            backend: self.backend.into(),
            shape: self.shape,
            seconds,
            flops: self.flops,
            bytes: self.bytes,
        }
    }
}

/// Every kernel case for the chosen backends at [`BENCH_ROWS`] (or the rows given).
pub fn kernel_cases<'a>(t: &Targets<'a>, rows: &[usize]) -> Vec<Case<'a>> {
    let mut cases = Vec::new();
    for &r in rows {
        if let Some(be) = t.cpu {
            cases_for(be, be.label(), r, &mut cases);
        }
        if let Some(be) = t.gpu {
            cases_for(be, "gpu", r, &mut cases);
        }
    }
    cases
}

/// N agents per env and D hidden in the kernel benches (the paper's CN/PP sizes).
const N: usize = 10;
const D: usize = 128;

fn case<'a, B: Backend>(
    be: &'a B,
    backend: &'static str,
    name: &'static str,
    shape: Vec<(&'static str, usize)>,
    (flops, bytes): (f64, f64),
    run: impl FnMut(&B) + 'a,
) -> Case<'a> {
    let mut run = run;
    Case {
        name,
        backend,
        shape,
        flops,
        bytes,
        run: Box::new(move || run(be)),
        sync: Box::new(move || be.sync()),
    }
}

/// Random neighbour lists for `rows` = E·N rows: every agent linked to a random subset.
fn random_lists(rows: usize) -> (Vec<u32>, Vec<u32>) {
    let k = N - 1;
    let (mut idx, mut count) = (vec![u32::MAX; rows * k], vec![0u32; rows]);
    for row in 0..rows {
        let me = row % N;
        let mut c = 0;
        for j in 0..N {
            if j != me && splitmix64((row * N + j) as u64).is_multiple_of(2) {
                idx[row * k + c] = j as u32;
                c += 1;
            }
        }
        count[row] = c as u32;
    }
    (idx, count)
}

fn cases_for<'a, B: Backend>(
    be: &'a B,
    backend: &'static str,
    rows: usize,
    out: &mut Vec<Case<'a>>,
) {
    let up = |n: usize, seed: u64| be.upload(&seeded(n, seed), "bench input");
    // Linear layers at the actor's shapes.
    for &(din, dout) in &[(128usize, 128usize), (384, 128)] {
        let (x, w, b, dy) = (
            up(rows * din, 1),
            up(dout * din, 2),
            up(dout, 3),
            up(rows * dout, 4),
        );
        let (y, dx, dw, db) = (
            be.zeros(rows * dout, "y"),
            be.zeros(rows * din, "dx"),
            be.zeros(dout * din, "dw"),
            be.zeros(dout, "db"),
        );
        let shape = vec![("rows", rows), ("in", din), ("out", dout)];
        let flops = 2.0 * (rows * din * dout) as f64;
        let bytes = 4.0 * (rows * din + dout * din + rows * dout) as f64;
        let (x2, w2) = (x.clone(), w.clone());
        out.push(case(
            be,
            backend,
            "linear_forward",
            shape.clone(),
            (flops, bytes),
            move |be| be.linear_forward(&x2, &w2, Some(&b), &y, rows, din, dout),
        ));
        out.push(case(
            be,
            backend,
            "linear_backward",
            shape,
            (2.0 * flops, 2.0 * bytes),
            move |be| be.linear_backward(&x, &w, &dy, Some(&dx), &dw, Some(&db), rows, din, dout),
        ));
    }
    // Row-masked projection (round two's q/k/v under the learned gate) with 5 % and 50 % of the
    // rows kept: the cost should follow the kept rows (FLOPs counted for those only).
    for kept_pct in [5usize, 50] {
        let (x, w) = (up(rows * D, 12), up(D * D, 13));
        let mask: Vec<f32> = (0..rows)
            .map(|r| (splitmix64(r as u64 ^ 0x5eed) % 100 < kept_pct as u64) as u32 as f32)
            .collect();
        let kept = mask.iter().filter(|&&m| m != 0.0).count();
        let mask = be.upload(&mask, "bench mask");
        let (y, tmp) = (be.zeros(rows * D, "y"), be.zeros(rows * D, "tmp"));
        let shape = vec![
            ("rows", rows),
            ("in", D),
            ("out", D),
            ("kept_pct", kept_pct),
        ];
        let flops = 2.0 * (kept * D * D) as f64;
        let bytes = 4.0 * (kept * 2 * D + D * D + rows) as f64;
        out.push(case(
            be,
            backend,
            "linear_forward_rows",
            shape,
            (flops, bytes),
            move |be| be.linear_forward_rows(&x, &[&w], &mask, &[&y], &tmp, rows, D, D),
        ));
    }
    // GRU cell (I = D = 128): two matmuls + the fused gates.
    {
        let (x, h) = (up(rows * D, 5), up(rows * D, 6));
        let (wih, whh, bih, bhh) = (
            up(3 * D * D, 7),
            up(3 * D * D, 8),
            up(3 * D, 9),
            up(3 * D, 10),
        );
        let (ho, saved, dho) = (
            be.zeros(rows * D, "h_out"),
            be.zeros(rows * 4 * D, "saved"),
            up(rows * D, 11),
        );
        let (dx, dh) = (be.zeros(rows * D, "dx"), be.zeros(rows * D, "dh"));
        let grads = [
            be.zeros(3 * D * D, "dwih"),
            be.zeros(3 * D * D, "dwhh"),
            be.zeros(3 * D, "dbih"),
            be.zeros(3 * D, "dbhh"),
        ];
        let shape = vec![("rows", rows), ("in", D), ("hidden", D)];
        let flops = 2.0 * (rows * 2 * D * 3 * D) as f64;
        let bytes = 4.0 * (rows * (2 * D + 4 * D + D)) as f64;
        let (x2, h2, wih2, whh2, saved2) = (
            x.clone(),
            h.clone(),
            wih.clone(),
            whh.clone(),
            saved.clone(),
        );
        out.push(case(
            be,
            backend,
            "gru_forward",
            shape.clone(),
            (flops, bytes),
            move |be| be.gru_forward(&x2, &h2, &wih2, &whh2, &bih, &bhh, &ho, &saved2, rows, D, D),
        ));
        out.push(case(
            be,
            backend,
            "gru_backward",
            shape,
            (2.0 * flops, 2.0 * bytes),
            move |be| {
                let [a, b, c, d] = &grads;
                be.gru_backward(
                    &x,
                    &h,
                    &wih,
                    &whh,
                    &saved,
                    &dho,
                    Some(&dx),
                    Some(&dh),
                    [a, b, c, d],
                    rows,
                    D,
                    D,
                )
            },
        ));
    }
    // Masked attention over random lists (N = 10, K = 9).
    {
        let (idx, count) = random_lists(rows);
        let (idx, count) = (be.upload_u32(&idx, "idx"), be.upload_u32(&count, "count"));
        let (q, k, v, dout) = (
            up(rows * D, 12),
            up(rows * D, 13),
            up(rows * D, 14),
            up(rows * D, 15),
        );
        let ks = N;
        let (o, sc, wt) = (
            be.zeros(rows * D, "out"),
            be.zeros(rows * ks, "scores"),
            be.zeros(rows * ks, "weights"),
        );
        let (dq, dk, dv, ds) = (
            be.zeros(rows * D, "dq"),
            be.zeros(rows * D, "dk"),
            be.zeros(rows * D, "dv"),
            be.zeros(rows * ks, "dscores"),
        );
        let shape = vec![("rows", rows), ("agents", N), ("hidden", D)];
        let flops = 4.0 * (rows * ks * D) as f64;
        let bytes = 4.0 * (4 * rows * D) as f64;
        let c = (
            q.clone(),
            k.clone(),
            v.clone(),
            idx.clone(),
            count.clone(),
            o.clone(),
            sc.clone(),
            wt.clone(),
        );
        out.push(case(
            be,
            backend,
            "attention_forward",
            shape.clone(),
            (flops, bytes),
            move |be| {
                let (q, k, v, idx, count, o, sc, wt) = &c;
                be.attention_forward(q, k, v, idx, count, None, o, sc, wt, N, N - 1, D)
            },
        ));
        out.push(case(
            be,
            backend,
            "attention_backward",
            shape,
            (2.0 * flops, 2.0 * bytes),
            move |be| {
                be.attention_backward(
                    &q,
                    &k,
                    &v,
                    &idx,
                    &count,
                    None,
                    &o,
                    &sc,
                    &wt,
                    &dout,
                    &dq,
                    &dk,
                    &dv,
                    &ds,
                    N,
                    N - 1,
                    D,
                )
            },
        ));
    }
    // Elementwise and per-row kernels (memory-bound: reported in GB/s).
    {
        let n = rows * D;
        let (x, y) = (up(n, 16), be.zeros(n, "y"));
        out.push(case(
            be,
            backend,
            "tanh_forward",
            vec![("rows", rows), ("cols", D)],
            (0.0, 8.0 * n as f64),
            move |be| be.act_forward(Act::Tanh, &x, &y, n),
        ));
        // relu's backward reads y and dy and writes dx (the encoders' and heads' backward).
        let (ry, dy, dx) = (up(n, 18), up(n, 19), be.zeros(n, "dx"));
        out.push(case(
            be,
            backend,
            "relu_backward",
            vec![("rows", rows), ("cols", D)],
            (0.0, 12.0 * n as f64),
            move |be| be.act_backward(Act::Relu, &ry, &dy, &dx, n),
        ));
        let u = 5;
        let (l, p, s) = (
            up(rows * u, 17),
            be.zeros(rows * u, "p"),
            be.zeros(rows, "sampled"),
        );
        let l2 = l.clone();
        out.push(case(
            be,
            backend,
            "softmax_forward",
            vec![("rows", rows), ("cols", u)],
            (0.0, 8.0 * (rows * u) as f64),
            move |be| be.softmax_forward(&l2, &p, rows, u),
        ));
        out.push(case(
            be,
            backend,
            "categorical_sample",
            vec![("rows", rows), ("cols", u)],
            (0.0, 4.0 * (rows * u + rows) as f64),
            move |be| be.categorical_sample(&l, &s, rows, u, [1, 2, 3, 4], 0),
        ));
    }
    // Replay minibatch gather (whole envs: rows / N env rows of N·O = 280 words, CN's O = 28,
    // from a buffer 4× that size) and discounted returns over a TJ-length episode (T = 60).
    {
        let (envs, cols) = ((rows / N).max(1), N * 28);
        let src_rows = 4 * envs;
        let src = up(src_rows * cols, 20);
        let idx: Vec<u32> = (0..envs)
            .map(|m| (splitmix64(m as u64) % src_rows as u64) as u32)
            .collect();
        let (idx, dst) = (be.upload_u32(&idx, "idx"), be.zeros(envs * cols, "dst"));
        out.push(case(
            be,
            backend,
            "gather_rows",
            vec![("rows", envs), ("cols", cols)],
            (0.0, 8.0 * (envs * cols) as f64),
            move |be| be.gather_rows(&src, &idx, &dst, envs, cols),
        ));
        let steps = 60;
        let (r, cont, g) = (
            up(steps * rows, 21),
            be.upload(&vec![1.0; steps * rows], "cont"),
            be.zeros(steps * rows, "g"),
        );
        out.push(case(
            be,
            backend,
            "discounted_returns",
            vec![("rows", rows), ("steps", steps)],
            (0.0, 12.0 * (steps * rows) as f64),
            move |be| be.discounted_returns(&r, &cont, &g, steps, rows, 0.99),
        ));
    }
    // The optimizer over an actor-sized parameter block (~250k parameters; independent of rows).
    if rows == BENCH_ROWS[0] {
        let n = 250_000;
        let (p, g, m, v, norm) = (
            up(n, 18),
            up(n, 19),
            be.zeros(n, "m"),
            be.zeros(n, "v"),
            be.zeros(1, "norm"),
        );
        let cfg = AdamConfig {
            lr: 1e-4,
            max_norm: Some(0.1),
            ..AdamConfig::default()
        };
        let mut t = 0;
        out.push(case(
            be,
            backend,
            "adam_step",
            vec![("params", n)],
            (0.0, 4.0 * 7.0 * n as f64),
            move |be| {
                t += 1;
                be.global_norm(&g, &norm, n);
                be.adam_step(&p, &g, &m, &v, &norm, t, &cfg)
            },
        ));
    }
}
