//! The bf16 AMX matmul (`--device cpu-bf16`): its rounding, its equivalence with the plain-loop
//! reference of the same rounding on awkward shapes and strides (the f32 sums may differ only by
//! summation order), its distance from the f32 matmul (bf16's rounding, bounded), and that the
//! CPU backend's choice of precision stays with that backend. Runs where the CPU and OS offer
//! AMX; elsewhere it says so and skips, unless `AC2C_REQUIRE_AMX` is set (CI sets it where
//! /proc/cpuinfo lists amx_bf16), which turns the skip into a failure.

mod common;
use ac2c_gpu::cpu::amx::{
    bf16_bits, bf16_value, matmul_bf16, matmul_bf16_naive, matmul_init_bf16, to_bf16,
};
use ac2c_gpu::cpu::gemm::{matmul, matmul_naive, row_major, transposed, ASrc, Init, Strides};
use ac2c_gpu::engine::{Backend, CpuBackend};

#[test]
fn bf16_rounds_to_nearest_even() {
    for (x, want) in [
        (1.0f32, 0x3f80u16),
        (-2.0, 0xc000),
        // 1 + 2^-8 is half-way between 1 and 1 + 2^-7: ties go to the even mantissa (1).
        (f32::from_bits(0x3f80_8000), 0x3f80),
        // 1 + 3·2^-8 is half-way between 1 + 2^-7 and 1 + 2^-6: to the even one.
        (f32::from_bits(0x3f81_8000), 0x3f82),
        // Just above half-way rounds up.
        (f32::from_bits(0x3f80_8001), 0x3f81),
        (f32::INFINITY, 0x7f80),
        (f32::NEG_INFINITY, 0xff80),
        // The largest f32 rounds to infinity; zero keeps its sign.
        (f32::MAX, 0x7f80),
        (-0.0, 0x8000),
        // Subnormals flush to a signed zero, as the AVX512-BF16 and AMX units treat them.
        (f32::from_bits(0x0000_0001), 0x0000),
        (f32::from_bits(0x807f_ffff), 0x8000),
    ] {
        assert_eq!(bf16_bits(x), want, "bf16({x:e}) = {:#06x}", bf16_bits(x));
    }
    // A NaN whose payload sits in the low bits must stay a NaN (not become infinity).
    for bits in [0x7f80_0001u32, 0xff80_0001, 0x7fc0_0000, 0x7fff_ffff] {
        let h = bf16_bits(f32::from_bits(bits));
        assert!(bf16_value(h).is_nan(), "{bits:#x} → {h:#06x}");
    }
    // Every bf16 value converts to itself (subnormals to their signed zero).
    for h in (0..=u16::MAX).step_by(7) {
        let v = bf16_value(h);
        let want = if h & 0x7f80 == 0 { h & 0x8000 } else { h };
        if !v.is_nan() {
            assert_eq!(bf16_bits(v), want, "{h:#06x}");
        }
    }
}

/// The packers' vector conversion (`vcvtne2ps2bf16`, 32 at a time) gives `bf16_bits` bit for bit:
/// on every exponent with mantissas at and around the rounding ties, on NaN payloads, infinities,
/// subnormals and signed zeros, at lengths with and without a scalar tail.
#[test]
fn vector_bf16_conversion_matches_bf16_bits() {
    if !common::amx("vector_bf16_conversion_matches_bf16_bits") {
        return;
    }
    let mut bits = Vec::new();
    for sign in [0u32, 0x8000_0000] {
        for exp in 0..=255u32 {
            for mant in [
                0u32, 1, 0x7fff, 0x8000, 0x8001, 0x1_7fff, 0x1_8000, 0x1_8001, 0x40_0000, 0x7f_ffff,
            ] {
                bits.push(sign | exp << 23 | mant);
            }
        }
    }
    let mut r = common::rng(11);
    bits.extend((0..4000).map(|_| rand::Rng::random::<u32>(&mut r)));
    let src: Vec<f32> = bits.iter().map(|&b| f32::from_bits(b)).collect();
    for len in [src.len(), 31, 32, 33, 1000, 0] {
        let mut got = vec![0u16; len];
        to_bf16(&src[..len], &mut got);
        for (i, (&g, &x)) in got.iter().zip(&src).enumerate() {
            assert_eq!(
                g,
                bf16_bits(x),
                "len {len}, element {i}: {:#010x}",
                x.to_bits()
            );
        }
    }
}

/// A [m, k] and B [k, n] in the layout a stride pair asks for (the element values do not depend
/// on the layout).
fn operands(
    m: usize,
    n: usize,
    k: usize,
    ta: bool,
    tb: bool,
    seed: u64,
) -> (Vec<f32>, Strides, Vec<f32>, Strides) {
    let mut r = common::rng(seed);
    let a = common::uniform(&mut r, m * k, -1.0, 1.0);
    let b = common::uniform(&mut r, k * n, -1.0, 1.0);
    let sa = if ta { transposed(m) } else { row_major(k) };
    let sb = if tb { transposed(k) } else { row_major(n) };
    (a, sa, b, sb)
}

/// How C starts in [`matmul_bf16_matches_its_reference`].
#[derive(Clone, Copy, Debug, PartialEq)]
enum Start {
    Zero,
    Accumulate,
    /// `amx::matmul_init_bf16` from a bias: the tiles start from the bias (C holds NaN before: it
    /// must not be read).
    Bias,
}

#[test]
fn matmul_bf16_matches_its_reference() {
    if !common::amx("matmul_bf16_matches_its_reference") {
        return;
    }
    let shapes = [
        (1, 1, 1),
        (1, 128, 256),
        (17, 1, 33),
        (31, 15, 31),
        (33, 17, 65),
        (64, 32, 32),
        (100, 129, 7),
        (300, 384, 384),
        (128, 128, 1000),
        // A long k (the weight gradients' k is the row count), not a multiple of 32.
        (45, 20, 4500),
    ];
    for (i, &(m, n, k)) in shapes.iter().enumerate() {
        for (ta, tb) in [(false, true), (false, false), (true, false), (true, true)] {
            for start in [Start::Zero, Start::Accumulate, Start::Bias] {
                let accumulate = start == Start::Accumulate;
                let (a, sa, b, sb) = operands(m, n, k, ta, tb, 100 + i as u64);
                let c0 = common::uniform(&mut common::rng(7), m * n, -1.0, 1.0);
                let bias = common::uniform(&mut common::rng(8), n, -1.0, 1.0);
                let (mut got, mut want) = (c0.clone(), c0.clone());
                if start == Start::Bias {
                    got.fill(f32::NAN);
                    // The AMX entry itself: gemm::matmul_init sends the thin shapes to cpu::thin.
                    let asrc = ASrc::Strided(&a, sa);
                    matmul_init_bf16(asrc, &b, sb, Init::Bias(&bias), &mut got, m, n, k);
                    matmul_bf16_naive(&a, sa, &b, sb, &mut want, m, n, k, false);
                    for (e, w) in want.iter_mut().enumerate() {
                        *w += bias[e % n];
                    }
                } else {
                    matmul_bf16(&a, sa, &b, sb, &mut got, m, n, k, accumulate);
                    matmul_bf16_naive(&a, sa, &b, sb, &mut want, m, n, k, accumulate);
                }
                // Σ|a||b| per element: the f32 sums of exact bf16 products differ from the f64
                // one by summation-order rounding only, ≤ a few √k ulps of that.
                let (aa, bb): (Vec<f32>, Vec<f32>) = (
                    a.iter().map(|x| x.abs()).collect(),
                    b.iter().map(|x| x.abs()).collect(),
                );
                let mut mag = vec![0f32; m * n];
                matmul_bf16_naive(&aa, sa, &bb, sb, &mut mag, m, n, k, false);
                for e in 0..m * n {
                    let tol = 4.0 * (k as f32).sqrt() * f32::EPSILON * mag[e]
                        + match start {
                            Start::Zero => 0.0,
                            Start::Accumulate => 2.0 * f32::EPSILON * c0[e].abs(),
                            Start::Bias => 2.0 * f32::EPSILON * bias[e % n].abs(),
                        };
                    assert!(
                        (got[e] - want[e]).abs() <= tol,
                        "m={m} n={n} k={k} ta={ta} tb={tb} {start:?}: C[{}, {}] = {} \
                         want {} (tol {tol:e})",
                        e / n,
                        e % n,
                        got[e],
                        want[e]
                    );
                }
            }
        }
    }
}

#[test]
fn matmul_bf16_is_within_bf16_rounding_of_f32() {
    if !common::amx("matmul_bf16_is_within_bf16_rounding_of_f32") {
        return;
    }
    let (m, n, k) = (77, 130, 257);
    let (a, sa, b, sb) = operands(m, n, k, false, true, 3);
    let mut got = vec![0f32; m * n];
    let mut f32_ref = vec![0f32; m * n];
    matmul_bf16(&a, sa, &b, sb, &mut got, m, n, k, false);
    matmul_naive(&a, sa, &b, sb, &mut f32_ref, m, n, k, false);
    let (aa, bb): (Vec<f32>, Vec<f32>) = (
        a.iter().map(|x| x.abs()).collect(),
        b.iter().map(|x| x.abs()).collect(),
    );
    let mut mag = vec![0f32; m * n];
    matmul_naive(&aa, sa, &bb, sb, &mut mag, m, n, k, false);
    let mut worst = 0f32;
    let mut differs = 0;
    for e in 0..m * n {
        // Each bf16 input is within 2^-9 relative of its f32: a product within ≈ 2^-8.
        let err = (got[e] - f32_ref[e]).abs();
        assert!(
            err <= mag[e] / 256.0 + 1e-6,
            "C[{e}]: {} vs f32 {}",
            got[e],
            f32_ref[e]
        );
        worst = worst.max(err / mag[e]);
        differs += (err > 0.0) as usize;
    }
    // The rounding really happens (this is not the f32 path under another name).
    assert!(
        differs > m * n / 2,
        "only {differs} of {} entries differ from f32",
        m * n
    );
    eprintln!("bf16 vs f32: worst |err| / Σ|a||b| = {worst:e}");
}

/// `CpuBackend::bf16()` multiplies in bf16; a plain backend in the same thread stays f32, bit
/// for bit the f32 matmul, before and after.
#[test]
fn cpu_bf16_backend_keeps_its_precision_to_itself() {
    if !common::amx("cpu_bf16_backend_keeps_its_precision_to_itself") {
        return;
    }
    let (rows, din, dout) = (70, 96, 33);
    let mut r = common::rng(11);
    let x = common::uniform(&mut r, rows * din, -1.0, 1.0);
    let w = common::uniform(&mut r, dout * din, -1.0, 1.0);
    let mut want32 = vec![0f32; rows * dout];
    matmul(
        &x,
        row_major(din),
        &w,
        transposed(din),
        &mut want32,
        rows,
        dout,
        din,
        false,
    );
    let mut want16 = vec![0f32; rows * dout];
    matmul_bf16(
        &x,
        row_major(din),
        &w,
        transposed(din),
        &mut want16,
        rows,
        dout,
        din,
        false,
    );
    let f32_be = CpuBackend::new();
    let bf16_be = CpuBackend::bf16().unwrap();
    let run = |be: &CpuBackend| {
        let (xb, wb, y) = (
            be.upload(&x, "x"),
            be.upload(&w, "w"),
            be.zeros(rows * dout, "y"),
        );
        be.linear_forward(&xb, &wb, None, &y, rows, din, dout);
        be.read(&y)
    };
    assert_eq!(run(&f32_be), want32, "f32 backend before");
    assert_eq!(run(&bf16_be), want16, "bf16 backend");
    assert_eq!(run(&f32_be), want32, "f32 backend after");
    assert_ne!(want16, want32);
    assert!(
        bf16_be.describe().contains("bf16"),
        "{}",
        bf16_be.describe()
    );
}

/// Every CPU backend kernel that multiplies matrices runs at the backend's precision: the bf16
/// backend's GRU forward and backward and linear backward and row-masked forward equal the CPU
/// functions run under `with_precision(Bf16)` exactly, and differ from the f32 backend's.
#[test]
fn cpu_bf16_backend_runs_every_gemm_kernel_in_bf16() {
    use ac2c_gpu::cpu::gemm::{with_precision, Precision};
    use ac2c_gpu::cpu::{gru, linear};
    if !common::amx("cpu_bf16_backend_runs_every_gemm_kernel_in_bf16") {
        return;
    }
    let (rows, din, d) = (37, 20, 24);
    let mut r = common::rng(5);
    let mut u = |n: usize| common::uniform(&mut r, n, -1.0, 1.0);
    let (x, h, w_ih, w_hh, b_ih, b_hh) = (
        u(rows * din),
        u(rows * d),
        u(3 * d * din),
        u(3 * d * d),
        u(3 * d),
        u(3 * d),
    );
    let dh_out = u(rows * d);
    let mask: Vec<f32> = (0..rows).map(|i| (i % 3 != 0) as u8 as f32).collect();
    let bufs =
        |be: &CpuBackend, v: &[&Vec<f32>]| v.iter().map(|x| be.upload(x, "in")).collect::<Vec<_>>();

    // Reference: the CPU functions under bf16 on this thread.
    let want = with_precision(Precision::Bf16, || {
        let (mut ho, mut saved) = (vec![0f32; rows * d], vec![0f32; rows * 4 * d]);
        gru::forward(
            &x, &h, &w_ih, &w_hh, &b_ih, &b_hh, &mut ho, &mut saved, rows, din, d,
        );
        let (mut dx, mut dh) = (vec![0f32; rows * din], vec![0f32; rows * d]);
        let mut s = gru::Scratch::default();
        let mut g = [
            vec![0f32; 3 * d * din],
            vec![0f32; 3 * d * d],
            vec![0f32; 3 * d],
            vec![0f32; 3 * d],
        ];
        let [g0, g1, g2, g3] = &mut g;
        gru::backward(
            &x,
            &h,
            &w_ih,
            &w_hh,
            &saved,
            &dh_out,
            Some(&mut dx),
            Some(&mut dh),
            g0,
            g1,
            g2,
            g3,
            &mut s,
            rows,
            din,
            d,
        );
        let mut y = vec![0f32; rows * 3 * d];
        let mut rs = linear::RowsScratch::default();
        linear::forward_rows(
            &x,
            &[&w_ih],
            &mask,
            &mut [&mut y[..]],
            &mut rs,
            rows,
            din,
            3 * d,
            false,
        );
        [ho, saved, dx, dh, g[0].clone(), g[1].clone(), y]
    });
    let run = |be: &CpuBackend| {
        let b = bufs(be, &[&x, &h, &w_ih, &w_hh, &b_ih, &b_hh, &dh_out, &mask]);
        let (ho, saved) = (be.zeros(rows * d, "ho"), be.zeros(rows * 4 * d, "saved"));
        be.gru_forward(
            &b[0], &b[1], &b[2], &b[3], &b[4], &b[5], &ho, &saved, rows, din, d,
        );
        let (dx, dh) = (be.zeros(rows * din, "dx"), be.zeros(rows * d, "dh"));
        let g = [
            be.zeros(3 * d * din, "g0"),
            be.zeros(3 * d * d, "g1"),
            be.zeros(3 * d, "g2"),
            be.zeros(3 * d, "g3"),
        ];
        be.gru_backward(
            &b[0],
            &b[1],
            &b[2],
            &b[3],
            &saved,
            &b[6],
            Some(&dx),
            Some(&dh),
            [&g[0], &g[1], &g[2], &g[3]],
            rows,
            din,
            d,
        );
        let (y, tmp) = (be.zeros(rows * 3 * d, "y"), be.zeros(rows * 3 * d, "tmp"));
        be.linear_forward_rows(&b[0], &[&b[2]], &b[7], &[&y], &tmp, rows, din, 3 * d);
        [ho, saved, dx, dh, g[0].clone(), g[1].clone(), y].map(|t| be.read(&t))
    };
    let got16 = run(&CpuBackend::bf16().unwrap());
    let got32 = run(&CpuBackend::new());
    let names = [
        "gru h_out",
        "gru saved",
        "gru dx",
        "gru dh",
        "gru dW_ih",
        "gru dW_hh",
        "forward_rows y",
    ];
    for ((name, (g16, g32)), w) in names.iter().zip(got16.iter().zip(&got32)).zip(&want) {
        assert!(
            g16 == w,
            "{name}: the bf16 backend equals the bf16 CPU functions"
        );
        assert!(g16 != g32, "{name}: and differs from the f32 backend");
    }
}

/// `gemm::matmul_init_relu` is `matmul_init` followed by relu, bit for bit, in bf16 (the AMX
/// kernel's fused relu on whole and edge blocks, and in the long-k path's final sum) and in f32
/// (a pass after the product); thin shapes too. Starts zero, accumulate and bias; about half of C
/// is cut.
#[test]
fn matmul_init_relu_is_the_product_then_relu() {
    use ac2c_gpu::cpu::activation::relu_in_place;
    use ac2c_gpu::cpu::gemm::{matmul_init, matmul_init_relu, with_precision, Precision};
    let bf16 = common::amx("matmul_init_relu_is_the_product_then_relu");
    // (m, n, k, A transposed): whole blocks, edges, a long k with A transposed (the long-k path
    // in bf16), a thin n.
    let shapes = [
        (64, 64, 64, false),
        (67, 33, 29, false),
        (300, 128, 128, false),
        (45, 20, 4500, true),
        (40, 3, 100, false),
    ];
    let mut precisions = vec![Precision::F32];
    if bf16 {
        precisions.push(Precision::Bf16);
    }
    for (i, &(m, n, k, ta)) in shapes.iter().enumerate() {
        let (a, sa, b, sb) = operands(m, n, k, ta, true, 300 + i as u64);
        let c0 = common::uniform(&mut common::rng(9), m * n, -1.0, 1.0);
        let bias = common::uniform(&mut common::rng(10), n, -1.0, 1.0);
        for &p in &precisions {
            for init in [Init::Zero, Init::Accumulate, Init::Bias(&bias)] {
                let name = format!("m={m} n={n} k={k} ta={ta} {p:?} {init:?}");
                let (mut got, mut want) = (c0.clone(), c0.clone());
                with_precision(p, || {
                    matmul_init_relu(ASrc::Strided(&a, sa), &b, sb, init, &mut got, m, n, k);
                    matmul_init(ASrc::Strided(&a, sa), &b, sb, init, &mut want, m, n, k);
                });
                relu_in_place(&mut want);
                let same = got
                    .iter()
                    .zip(&want)
                    .all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(
                    same,
                    "{name}: fused relu differs from the product then relu"
                );
                let cut = got.iter().filter(|&&v| v == 0.0).count();
                assert!(
                    cut > m * n / 5 && cut < m * n * 4 / 5,
                    "{name}: cut {cut} of {}",
                    m * n
                );
            }
        }
    }
}

/// `matmul_many_bf16` (each panel of A packed once for several B) gives every C exactly what
/// `matmul_bf16` gives it alone, and `gemm::matmul_many` is `matmul` per output at both
/// precisions (thin shapes included, which it sends to `matmul`). Whole and edge blocks, two
/// and three outputs, B transposed (the projections' Wᵀ) and not; C starts as NaN (written, not
/// read).
#[test]
fn matmul_many_is_each_matmul() {
    use ac2c_gpu::cpu::amx::matmul_many_bf16;
    use ac2c_gpu::cpu::gemm::{matmul_many, with_precision, Precision};
    let amx = common::amx("matmul_many_is_each_matmul");
    let shapes = [
        (641, 128, 128, 3),
        (67, 33, 29, 3),
        (300, 17, 384, 2),
        (64, 64, 64, 3),
        (40, 3, 100, 3),
    ];
    let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
    for (i, &(m, n, k, outs)) in shapes.iter().enumerate() {
        for tb in [true, false] {
            let (a, sa, _, sb) = operands(m, n, k, false, tb, 600 + i as u64);
            let bs: Vec<Vec<f32>> = (0..outs)
                .map(|j| operands(m, n, k, false, tb, 650 + (i * 4 + j) as u64).2)
                .collect();
            let brefs: Vec<&[f32]> = bs.iter().map(|b| &b[..]).collect();
            let name = format!("m={m} n={n} k={k} outs={outs} tb={tb}");
            let mut precisions = vec![Precision::F32];
            if amx {
                precisions.push(Precision::Bf16);
            }
            for p in precisions {
                let mut got: Vec<Vec<f32>> = vec![vec![f32::NAN; m * n]; outs];
                let mut views: Vec<&mut [f32]> = got.iter_mut().map(|c| &mut c[..]).collect();
                with_precision(p, || matmul_many(&a, sa, &brefs, sb, &mut views, m, n, k));
                for (j, b) in bs.iter().enumerate() {
                    let mut want = vec![0f32; m * n];
                    with_precision(p, || matmul(&a, sa, b, sb, &mut want, m, n, k, false));
                    assert_eq!(bits(&got[j]), bits(&want), "{name} {p:?}: output {j}");
                }
            }
            if amx && m.min(n).min(k) > 4 {
                let mut got: Vec<Vec<f32>> = vec![vec![f32::NAN; m * n]; outs];
                let mut views: Vec<&mut [f32]> = got.iter_mut().map(|c| &mut c[..]).collect();
                matmul_many_bf16(&a, sa, &brefs, sb, &mut views, m, n, k);
                for (j, b) in bs.iter().enumerate() {
                    let mut want = vec![0f32; m * n];
                    matmul_bf16(&a, sa, b, sb, &mut want, m, n, k, false);
                    assert_eq!(bits(&got[j]), bits(&want), "{name} AMX: output {j}");
                }
            }
        }
    }
}

/// `matmul_shared_b_bf16` (one B packed once for several A) gives every C exactly what
/// `matmul_bf16` gives it alone, and `gemm::matmul_shared_b` is `matmul` per output at both
/// precisions: the weight gradients' shape (A = dyᵀ transposed with a long k, the long-k path),
/// short k (the panels), thin (sent to `matmul`), accumulating onto nonzero C and written.
#[test]
fn matmul_shared_b_is_each_matmul() {
    use ac2c_gpu::cpu::amx::matmul_shared_b_bf16;
    use ac2c_gpu::cpu::gemm::{matmul_shared_b, with_precision, Precision};
    let amx = common::amx("matmul_shared_b_is_each_matmul");
    // (m, n, k, A transposed, outputs)
    let shapes = [
        (128, 128, 10240, true, 3),
        (45, 20, 4500, true, 2),
        (67, 33, 29, false, 3),
        (3, 128, 5000, true, 3),
    ];
    let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
    for (i, &(m, n, k, ta, outs)) in shapes.iter().enumerate() {
        let (_, sa, b, sb) = operands(m, n, k, ta, false, 700 + i as u64);
        let as_: Vec<Vec<f32>> = (0..outs)
            .map(|j| operands(m, n, k, ta, false, 750 + (i * 4 + j) as u64).0)
            .collect();
        let arefs: Vec<&[f32]> = as_.iter().map(|a| &a[..]).collect();
        let c0 = common::uniform(&mut common::rng(12), m * n, -1.0, 1.0);
        let mut precisions = vec![Precision::F32];
        if amx {
            precisions.push(Precision::Bf16);
        }
        for accumulate in [true, false] {
            let name = format!("m={m} n={n} k={k} ta={ta} outs={outs} accumulate={accumulate}");
            let start = |o: usize| -> Vec<Vec<f32>> {
                let c = if accumulate {
                    c0.clone()
                } else {
                    vec![f32::NAN; m * n]
                };
                vec![c; o]
            };
            for &p in &precisions {
                let mut got = start(outs);
                let mut views: Vec<&mut [f32]> = got.iter_mut().map(|c| &mut c[..]).collect();
                with_precision(p, || {
                    matmul_shared_b(&arefs, sa, &b, sb, &mut views, m, n, k, accumulate)
                });
                for (j, a) in as_.iter().enumerate() {
                    let mut want = c0.clone();
                    with_precision(p, || matmul(a, sa, &b, sb, &mut want, m, n, k, accumulate));
                    assert_eq!(bits(&got[j]), bits(&want), "{name} {p:?}: output {j}");
                }
            }
            if amx && m.min(n).min(k) > 4 {
                let mut got = start(outs);
                let mut views: Vec<&mut [f32]> = got.iter_mut().map(|c| &mut c[..]).collect();
                matmul_shared_b_bf16(&arefs, sa, &b, sb, &mut views, m, n, k, accumulate);
                for (j, a) in as_.iter().enumerate() {
                    let mut want = c0.clone();
                    matmul_bf16(a, sa, &b, sb, &mut want, m, n, k, accumulate);
                    assert_eq!(bits(&got[j]), bits(&want), "{name} AMX: output {j}");
                }
            }
        }
    }
}

/// `gemm::Prepared` (B made ready once, products over blocks of A's rows on the calling thread):
/// in bf16 the blocks give exactly the rows of `matmul`'s product of the whole A; in f32 they are
/// within f32's rounding of the exact product (the gemm crate picks its kernels by the block's
/// shape, so the last bits may differ from the whole product's). A row-major and transposed, B in
/// either layout, blocks of awkward sizes (1 row, 77, the fused GRU's 128, the rest). The
/// precision is the preparing thread's: blocks multiplied on a pool's workers (whose own
/// precision is f32) are still bf16 where B was prepared under bf16.
#[test]
fn prepared_matmul_is_matmul_by_row_blocks() {
    use ac2c_gpu::cpu::gemm::{with_precision, Precision, Prepared};
    let amx = common::amx("prepared_matmul_is_matmul_by_row_blocks");
    let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
    let mut precisions = vec![Precision::F32];
    if amx {
        precisions.push(Precision::Bf16);
    }
    // (m, n, k): the GRU's gates, edge blocks in n and k, a long k.
    let shapes = [(300, 384, 128), (206, 99, 28), (129, 15, 37), (64, 40, 700)];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    for (i, &(m, n, k)) in shapes.iter().enumerate() {
        for (ta, tb) in [(false, true), (false, false), (true, true)] {
            let (a, sa, b, sb) = operands(m, n, k, ta, tb, 800 + i as u64);
            // The exact product and Σ|a||b| per entry, in f64.
            let f64s = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
            let (a64, b64) = (f64s(&a), f64s(&b));
            let abs = |v: &[f64]| v.iter().map(|x| x.abs()).collect::<Vec<f64>>();
            let (mut exact, mut mag) = (vec![0f64; m * n], vec![0f64; m * n]);
            matmul_naive(&a64, sa, &b64, sb, &mut exact, m, n, k, false);
            matmul_naive(&abs(&a64), sa, &abs(&b64), sb, &mut mag, m, n, k, false);
            for &p in &precisions {
                let name = format!("m={m} n={n} k={k} ta={ta} tb={tb} {p:?}");
                let check = |got: &[f32], how: &str| {
                    if p == Precision::Bf16 {
                        let mut want = vec![0f32; m * n];
                        with_precision(p, || matmul(&a, sa, &b, sb, &mut want, m, n, k, false));
                        assert_eq!(bits(got), bits(&want), "{name}: {how}");
                        return;
                    }
                    // f32: the standard bound k·ε·Σ|a||b| of any summation order.
                    for (e, (&g, (&x, &s))) in got.iter().zip(exact.iter().zip(&mag)).enumerate() {
                        let bound = k as f64 * f32::EPSILON as f64 * s;
                        assert!(
                            (g as f64 - x).abs() <= bound,
                            "{name}: {how}: C[{}, {}] = {g} against {x} (bound {bound:e})",
                            e / n,
                            e % n
                        );
                    }
                };
                // Blocks of 1, 77 and 128 rows, then the rest, on this thread.
                let mut got = vec![f32::NAN; m * n];
                with_precision(p, || {
                    let prepared = Prepared::new(&b, sb, k, n);
                    let mut i0 = 0;
                    for rows in [1, 77, 128, m] {
                        let rows = rows.min(m - i0);
                        // Row i0 of A starts at element i0·rs.
                        prepared.matmul(&a[i0 * sa.rs..], sa, &mut got[i0 * n..], rows);
                        i0 += rows;
                    }
                    assert_eq!(i0, m);
                });
                check(&got, "blocks on this thread");
                // 128-row blocks on a pool's workers, B prepared here.
                let mut got = vec![f32::NAN; m * n];
                with_precision(p, || {
                    let prepared = Prepared::new(&b, sb, k, n);
                    pool.install(|| {
                        use rayon::prelude::*;
                        got.par_chunks_mut(128 * n).enumerate().for_each(|(j, c)| {
                            let rows = c.len() / n;
                            prepared.matmul(&a[j * 128 * sa.rs..], sa, c, rows);
                        });
                    });
                });
                check(&got, "blocks on a pool");
            }
        }
    }
}
