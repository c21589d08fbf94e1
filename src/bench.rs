//! `ac2c-gpu bench kernels`: the kernel measurements of `benches/kernels.rs` as a command users run
//! on their own machine. One result per (kernel, backend, shape); `--json` prints one JSON object
//! per line, e.g. `{"suite":"kernels","name":"linear_forward","backend":"cpu","rows":40960,
//! "in":128,"out":128,"gflops":123.4}`.

use std::time::{Duration, Instant};

use serde_json::{json, Map, Value};

use crate::cpu;
use crate::gpu::{self, Gpu};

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
        if calls % 8 == 0 {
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
    pub cpu: bool,
    pub gpu: Option<&'a Gpu>,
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

/// Every kernel case for the chosen backends at [`BENCH_ROWS`].
pub fn kernel_cases<'a>(t: &Targets<'a>) -> Vec<Case<'a>> {
    let mut cases = Vec::new();
    for &rows in &BENCH_ROWS {
        linear_cases(t, rows, &mut cases);
    }
    cases
}

fn linear_cases<'a>(t: &Targets<'a>, rows: usize, cases: &mut Vec<Case<'a>>) {
    for &(din, dout) in &[(128usize, 128usize), (384, 128)] {
        let x = seeded(rows * din, 1);
        let w = seeded(dout * din, 2);
        let b = seeded(dout, 3);
        let dy = seeded(rows * dout, 4);
        let shape = vec![("rows", rows), ("in", din), ("out", dout)];
        let flops = 2.0 * (rows * din * dout) as f64;
        let bytes = 4.0 * (rows * din + dout * din + rows * dout) as f64;
        if t.cpu {
            let (xf, wf, bf) = (x.clone(), w.clone(), b.clone());
            let mut y = vec![0.0f32; rows * dout];
            cases.push(Case {
                name: "linear_forward",
                backend: "cpu",
                shape: shape.clone(),
                flops,
                bytes,
                run: Box::new(move || cpu::linear::forward(&xf, &wf, &bf, &mut y, rows, din, dout)),
                sync: Box::new(|| {}),
            });
            let (xb, wb, dyb) = (x.clone(), w.clone(), dy.clone());
            let (mut dx, mut dw, mut db) = (
                vec![0.0f32; rows * din],
                vec![0.0f32; dout * din],
                vec![0.0f32; dout],
            );
            cases.push(Case {
                name: "linear_backward",
                backend: "cpu",
                shape: shape.clone(),
                flops: 2.0 * flops,
                bytes: 2.0 * bytes,
                run: Box::new(move || {
                    cpu::linear::backward(
                        &xb,
                        &wb,
                        &dyb,
                        Some(&mut dx),
                        &mut dw,
                        &mut db,
                        rows,
                        din,
                        dout,
                    )
                }),
                sync: Box::new(|| {}),
            });
        }
        if let Some(g) = t.gpu {
            let (gx, gw, gb, gdy) = (
                g.upload(&x, "x"),
                g.upload(&w, "w"),
                g.upload(&b, "b"),
                g.upload(&dy, "dy"),
            );
            let gy = g.zeros(rows * dout, "y");
            let (fx, fw) = (gx.clone(), gw.clone());
            cases.push(Case {
                name: "linear_forward",
                backend: "gpu",
                shape: shape.clone(),
                flops,
                bytes,
                run: Box::new(move || gpu::linear::forward(g, &fx, &fw, &gb, &gy, rows, din, dout)),
                sync: Box::new(move || g.wait()),
            });
            let (gdx, gdw, gdb) = (
                g.zeros(rows * din, "dx"),
                g.zeros(dout * din, "dw"),
                g.zeros(dout, "db"),
            );
            cases.push(Case {
                name: "linear_backward",
                backend: "gpu",
                shape: shape.clone(),
                flops: 2.0 * flops,
                bytes: 2.0 * bytes,
                run: Box::new(move || {
                    gpu::linear::backward(
                        g,
                        &gx,
                        &gw,
                        &gdy,
                        Some(&gdx),
                        &gdw,
                        &gdb,
                        rows,
                        din,
                        dout,
                    )
                }),
                sync: Box::new(move || g.wait()),
            });
        }
    }
}
