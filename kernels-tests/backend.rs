//! The Backend trait's wiring: every method not already exercised by the actor test, called
//! through `CpuBackend` and `GpuBackend` on the same random inputs, gives the same result (an
//! argument swapped in a trait impl would show here, not only deep inside training).

mod common;
use ac2c_gpu::engine::{AdamConfig, AttnOpts, Backend, CpuBackend, GpuBackend};
use common::*;

fn cmp(what: &str, got: Vec<f32>, want: Vec<f32>, atol: f32) {
    let err = assert_close(what, &got, &want, &[], atol, RTOL);
    eprintln!("  {what}: max err {err:e}");
}

/// One scenario on a backend, returning every output as f32 words (u32 outputs as their value).
fn scenario<B: Backend>(be: &B, rows: usize, u: usize) -> Vec<(&'static str, Vec<f32>)> {
    let mut r = rng(rows as u64 * 31 + u as u64);
    let x = be.upload(&uniform(&mut r, rows * u, -3.0, 3.0), "x");
    let y = be.zeros(rows * u, "y");
    let dy = be.upload(&uniform(&mut r, rows * u, -1.0, 1.0), "dy");
    let dx = be.zeros(rows * u, "dx");
    let per_row = be.upload(&uniform(&mut r, rows, -1.0, 1.0), "per_row");
    let target = be.upload(&uniform(&mut r, rows, -1.0, 1.0), "target");
    let label: Vec<f32> = (0..rows).map(|i| (i % 2) as f32).collect();
    let label = be.upload(&label, "label");
    let mask: Vec<f32> = (0..rows)
        .map(|i| if i % 5 == 3 { 0.0 } else { 1.0 })
        .collect();
    let mask = be.upload(&mask, "mask");
    let actions: Vec<u32> = (0..rows).map(|i| (i % u) as u32).collect();
    let actions = be.upload_u32(&actions, "actions");
    let out_b = be.zeros(rows, "out_b");
    let out_b2 = be.zeros(rows, "out_b2");
    let mut outs = Vec::new();
    let f = |be: &B, b: &B::Buf| be.read(b);

    be.softmax_forward(&x, &y, rows, u);
    outs.push(("softmax_forward", f(be, &y)));
    be.softmax_backward(&y, &dy, &dx, rows, u);
    outs.push(("softmax_backward", f(be, &dx)));
    be.log_softmax_forward(&x, &y, rows, u);
    outs.push(("log_softmax_forward", f(be, &y)));
    be.log_softmax_backward(&y, &dy, &dx, rows, u);
    outs.push(("log_softmax_backward", f(be, &dx)));
    be.entropy_forward(&x, &out_b, rows, u);
    outs.push(("entropy_forward", f(be, &out_b)));
    be.entropy_backward(&x, &per_row, &dx, rows, u);
    outs.push(("entropy_backward", f(be, &dx)));
    let sampled = be.zeros(rows, "sampled");
    be.categorical_sample(&x, &sampled, rows, u, [7, 8, 9, 10], 3);
    outs.push((
        "categorical_sample",
        be.read_u32(&sampled).iter().map(|&a| a as f32).collect(),
    ));
    let noisy = be.upload(&vec![0.5; rows * u], "noisy");
    be.gaussian_noise(&noisy, rows * u, [1, 2, 3, 4], 0.3, 11);
    outs.push(("gaussian_noise", f(be, &noisy)));

    be.mse_forward(&per_row, &target, Some(&mask), &out_b, rows, 0.5);
    outs.push(("mse_forward", f(be, &out_b)));
    be.mse_backward(&per_row, &target, None, &out_b2, rows, 0.5);
    outs.push(("mse_backward", f(be, &out_b2)));
    be.bce_forward(
        &per_row,
        &label,
        Some(&target),
        Some(&mask),
        &out_b,
        rows,
        0.7,
    );
    outs.push(("bce_forward", f(be, &out_b)));
    be.bce_backward(&per_row, &label, None, Some(&mask), &out_b2, rows, 0.7);
    outs.push(("bce_backward", f(be, &out_b2)));
    be.log_softmax_forward(&x, &y, rows, u);
    be.pg_forward(
        &y,
        &actions,
        &target,
        &per_row,
        Some(&mask),
        &out_b,
        rows,
        u,
        0.9,
        0.5,
    );
    outs.push(("pg_forward", f(be, &out_b)));
    be.pg_backward(
        &actions,
        &target,
        &per_row,
        Some(&mask),
        &dx,
        &out_b2,
        rows,
        u,
        0.9,
        0.5,
    );
    outs.push(("pg_backward dlogp", f(be, &dx)));
    outs.push(("pg_backward dvalue", f(be, &out_b2)));
    // The clipped surrogate against an older policy: log-softmax of x/2 (ratios inside and
    // outside the clip of 0.3, on rows of both advantage signs).
    let half: Vec<f32> = be.read(&x).iter().map(|v| v * 0.5).collect();
    let old = be.zeros(rows * u, "old");
    be.log_softmax_forward(&be.upload(&half, "x/2"), &old, rows, u);
    be.pg_clip_forward(
        &y,
        &old,
        &actions,
        &target,
        &per_row,
        Some(&mask),
        &out_b,
        &out_b2,
        rows,
        u,
        0.9,
        0.5,
        0.3,
    );
    outs.push(("pg_clip_forward loss", f(be, &out_b)));
    outs.push(("pg_clip_forward clipped", f(be, &out_b2)));
    be.pg_clip_backward(
        &y,
        &old,
        &actions,
        &target,
        &per_row,
        Some(&mask),
        &dx,
        &out_b2,
        rows,
        u,
        0.9,
        0.5,
        0.3,
    );
    outs.push(("pg_clip_backward dlogp", f(be, &dx)));
    outs.push(("pg_clip_backward dvalue", f(be, &out_b2)));

    let col = be.zeros(u, "col");
    be.sum_rows(&x, &col, rows, u);
    outs.push(("sum_rows", f(be, &col)));
    let one = be.zeros(1, "one");
    be.global_norm(&x, &one, rows * u);
    outs.push(("global_norm", f(be, &one)));
    let cnt = be.zeros(1, "count");
    let bad = be.upload(&[1.0, f32::NAN, 2.0, f32::INFINITY, -0.0], "bad");
    be.count_nonfinite(&bad, &cnt, 5);
    outs.push((
        "count_nonfinite",
        be.read_u32(&cnt).iter().map(|&c| c as f32).collect(),
    ));

    // Reductions of three sizes recorded back to back, nothing read between: on the GPU they
    // share one scratch buffer, grown for the largest and overwritten by each.
    let (o1, o2, col2) = (be.zeros(1, "o1"), be.zeros(1, "o2"), be.zeros(u, "col2"));
    be.global_norm(&dy, &o1, rows * u);
    be.global_norm(&x, &o2, rows * u / 2 + 1);
    be.sum_rows(&dy, &col2, rows, u);
    outs.push(("global_norm back to back, 1", f(be, &o1)));
    outs.push(("global_norm back to back, 2", f(be, &o2)));
    outs.push(("sum_rows back to back", f(be, &col2)));

    let p = be.upload(&uniform(&mut r, rows * u, -1.0, 1.0), "p");
    let (m, v) = (be.zeros(rows * u, "m"), be.zeros(rows * u, "v"));
    let cfg = AdamConfig {
        lr: 1e-2,
        max_norm: Some(0.1),
        ..AdamConfig::default()
    };
    for t in 1..=3 {
        be.global_norm(&dy, &one, rows * u);
        be.adam_step(&p, &dy, &m, &v, &one, t, &cfg);
    }
    outs.push(("adam_step p", f(be, &p)));
    outs.push(("adam_step m", f(be, &m)));
    outs.push(("adam_step v", f(be, &v)));
    be.polyak_update(&p, &x, 0.01);
    outs.push(("polyak_update", f(be, &p)));
    be.scale_rows(&x, &per_row, &y, rows, u, false);
    outs.push(("scale_rows", f(be, &y)));
    be.copy(&x, &y);
    outs.push(("copy", f(be, &y)));

    // Attention with the baselines' options (AC2C's go through the actor test): 5 envs of N = 3,
    // D = u, env e's agents listing the first e % 3 of the others, every fourth row gated off.
    let (n, kk, ba) = (3usize, 2usize, 15usize);
    let (mut idx, mut count) = (Vec::new(), Vec::new());
    for i in 0..ba {
        idx.extend((0..n as u32).filter(|&b| b as usize != i % n));
        count.push(((i / n) % n) as u32);
    }
    let gate: Vec<f32> = (0..ba)
        .map(|i| if i % 4 == 1 { 0.0 } else { 1.0 })
        .collect();
    let (idx, count, gate) = (
        be.upload_u32(&idx, "idx"),
        be.upload_u32(&count, "count"),
        be.upload(&gate, "gate"),
    );
    let bd = |be: &B, r: &mut rand::rngs::StdRng, label| {
        be.upload(&uniform(r, ba * u, -1.0, 1.0), label)
    };
    let (q, k, v, dout) = (
        bd(be, &mut r, "q"),
        bd(be, &mut r, "k"),
        bd(be, &mut r, "v"),
        bd(be, &mut r, "dout"),
    );
    let zd = |label| be.zeros(ba * u, label);
    let (out, dq, dk, dv) = (zd("out"), zd("dq"), zd("dk"), zd("dv"));
    let zk = |label| be.zeros(ba * (kk + 1), label);
    let (scores, weights, dscores) = (zk("scores"), zk("weights"), zk("dscores"));
    let opts = AttnOpts::PLAIN;
    be.attention_forward_with(
        opts,
        &q,
        &k,
        &v,
        &idx,
        &count,
        Some(&gate),
        &out,
        &scores,
        &weights,
        n,
        kk,
        u,
    );
    outs.push(("attention_forward_with out", f(be, &out)));
    outs.push(("attention_forward_with scores", f(be, &scores)));
    outs.push(("attention_forward_with weights", f(be, &weights)));
    be.attention_backward_with(
        opts,
        &q,
        &k,
        &v,
        &idx,
        &count,
        Some(&gate),
        &out,
        &scores,
        &weights,
        &dout,
        &dq,
        &dk,
        &dv,
        &dscores,
        n,
        kk,
        u,
    );
    outs.push(("attention_backward_with dq", f(be, &dq)));
    outs.push(("attention_backward_with dk", f(be, &dk)));
    outs.push(("attention_backward_with dv", f(be, &dv)));
    outs.push(("attention_backward_with dscores", f(be, &dscores)));
    outs
}

#[test]
fn backend_trait_methods_match_between_backends() {
    let Some(g) = gpu("backend_trait_methods_match_between_backends") else {
        return;
    };
    let gb = GpuBackend::new(g);
    let cb = CpuBackend::new();
    for &(rows, u) in &[(1usize, 2usize), (67, 3), (641, 9)] {
        let (want, got) = (scenario(&cb, rows, u), scenario(&gb, rows, u));
        for ((name, w), (_, gv)) in want.into_iter().zip(got) {
            // Sums over all rows (sum_rows, global_norm) differ by summation order.
            let atol = if name.starts_with("sum_rows") || name.starts_with("global_norm") {
                atol_for_sum(rows)
            } else {
                ATOL
            };
            cmp(&format!("{name} rows={rows} u={u}"), gv, w, atol);
        }
    }
}

/// `Backend::device_memory` (the training log's `perf/device_mib`, `perf/device_mib_peak`):
/// a buffer counts from its creation, rounded up as the backend stores it, until its last view
/// drops; views and copies of views add nothing; the peak keeps the most alive at once until a
/// reset (each training run's start).
fn device_memory_meters<B: Backend>(be: &B, unit: u64) {
    let round = |words: u64| (4 * words).next_multiple_of(unit);
    let start = be.device_memory();
    let a = be.zeros(1000, "a");
    let b = be.upload(&[1.0; 37], "b");
    let (ra, rb) = (round(1000), round(37));
    let m = be.device_memory();
    assert_eq!(m.live, start.live + ra + rb, "two buffers");
    let view = be.slice(&a, 100, 50);
    let copy = view.clone();
    drop(a);
    assert_eq!(be.device_memory().live, m.live, "a view keeps its buffer");
    drop((view, copy));
    let after = be.device_memory();
    assert_eq!(
        after.live,
        start.live + rb,
        "the last view dropped frees it"
    );
    assert_eq!(after.peak, m.peak, "the peak stays");
    assert!(m.peak >= m.live, "the peak is at least what is alive");
    let c = be.upload_u32(&[7; 3000], "c");
    let m = be.device_memory();
    assert_eq!(m.live, start.live + rb + round(3000));
    assert_eq!(
        m.peak,
        after.peak.max(m.live),
        "a larger buffer raises the peak"
    );
    drop((b, c));
    assert_eq!(be.device_memory().live, start.live, "all freed");
    be.reset_device_peak();
    let m = be.device_memory();
    assert_eq!(
        m.peak, m.live,
        "a reset starts the peak over from what is alive"
    );
}

#[test]
fn device_memory_counts_buffers_until_their_last_view_drops() {
    // CPU storage is whole 64-byte lines, metered per thread.
    device_memory_meters(&CpuBackend::new(), 64);
    let Some(g) = gpu("device_memory_counts_buffers_until_their_last_view_drops") else {
        return;
    };
    // GPU buffers are rounded up to 16 bytes.
    device_memory_meters(&GpuBackend::new(g), 16);
}
