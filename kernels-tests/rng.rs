//! `rng` family: the counter-based RNG of `cpu::rng` (the single definition) against golden
//! values computed independently from the documented formulas, GPU vs CPU bit equality of
//! `rng_u32` and `rng_uniform`, Gaussian noise within a justified tolerance, and statistical
//! sanity of the CPU streams.

mod common;
use ac2c_gpu::cpu::rng::{pcg_hash, rng_normal, rng_u32, rng_uniform};
use ac2c_gpu::{cpu, gpu};
use common::*;

/// Keys exercising zeros, all-ones, small and large words.
const KEYS: &[[u32; 4]] = &[
    [0, 0, 0, 0],
    [1, 2, 3, 4],
    [0xFFFF_FFFF; 4],
    [12345, 7, 99, 1 << 31],
    [2023, 1, 4095, 49],
];

/// (counter offset, length): ~100k counters, a length off the workgroup size, and a range that
/// wraps past u32::MAX.
const RANGES: &[(u32, usize)] = &[(0, 100_003), (1000, 1), (u32::MAX - 50, 3001)];

#[test]
fn rng_golden_values() {
    // Computed with a separate Python transcription of the formulas in src/cpu/rng.rs; a change
    // to the definition (which would change every environment's episodes) breaks this test.
    assert_eq!(
        [pcg_hash(0), pcg_hash(1), pcg_hash(u32::MAX)],
        [129708002, 2831084092, 3861530882]
    );
    let cases: &[([u32; 4], u32, u32)] = &[
        ([0, 0, 0, 0], 0, 2423797267),
        ([0, 0, 0, 0], 1, 3470048494),
        ([1, 2, 3, 4], 5, 2138984748),
        ([u32::MAX; 4], u32::MAX, 983576797),
        ([42, 7, 1000, 3], 123456, 4282510726),
    ];
    for &(key, ctr, want) in cases {
        assert_eq!(rng_u32(key, ctr), want, "rng_u32({key:?}, {ctr})");
        assert_eq!(rng_uniform(key, ctr), (want >> 8) as f32 / 16_777_216.0);
    }
    // Normals: the same transcription in f64 (math.log1p, math.cos); f32 evaluation differs by
    // a few ulps of values ≤ 2.
    let normals: &[([u32; 4], u32, f64)] = &[
        ([0, 0, 0, 0], 0, -0.4589451856232473),
        ([1, 2, 3, 4], 5, 1.7221137189125901),
        ([42, 7, 1000, 3], 123456, 0.7502244522564907),
        ([7, 7, 7, 7], 0x8000_0001, -1.4277675756337451),
    ];
    for &(key, ctr, want) in normals {
        let z = rng_normal(key, ctr) as f64;
        assert!(
            (z - want).abs() < 1e-6,
            "rng_normal({key:?}, {ctr}) = {z}, want {want}"
        );
    }
}

#[test]
fn u32_fill_matches_cpu() {
    let Some(g) = gpu("u32_fill_matches_cpu") else {
        return;
    };
    for key in KEYS {
        for &(ctr0, n) in RANGES {
            let mut want = vec![0u32; n];
            cpu::rng::u32_fill(&mut want, *key, ctr0);
            let buf = g.zeros(n, "bits");
            gpu::rng::u32_fill(&g, &buf, n, *key, ctr0);
            let got = g.read_u32(&buf);
            assert_equal_u32(
                &format!("u32_fill {key:?} ctr0 {ctr0}"),
                &got,
                &want,
                &[("i", n)],
            );
        }
    }
}

#[test]
fn uniform_fill_matches_cpu() {
    let Some(g) = gpu("uniform_fill_matches_cpu") else {
        return;
    };
    for key in KEYS {
        for &(ctr0, n) in RANGES {
            let mut want = vec![0f32; n];
            cpu::rng::uniform_fill(&mut want, *key, ctr0);
            assert!(want.iter().all(|&u| (0.0..1.0).contains(&u)));
            let buf = g.zeros(n, "uniform");
            gpu::rng::uniform_fill(&g, &buf, n, *key, ctr0);
            let got = g.read(&buf);
            // Bit equality: compare the f32 words as integers.
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            assert_equal_u32(
                &format!("uniform_fill {key:?} ctr0 {ctr0}"),
                &bits(&got),
                &bits(&want),
                &[("i", n)],
            );
        }
    }
}

/// GPU vs CPU Gaussian noise: the default f32 tolerance (atol 1e-5, rtol 1e-4) holds with a
/// margin. The uniforms are bit-identical, so only sqrt, log and cos (and a possible fused
/// multiply-add in x + σ·z) differ. z = r·cos θ with r = sqrt(2L) ≤ 5.8:
/// - L: the series branch (u1 < 2^-6) is plain arithmetic (≤ a few ulps); above it L ≥ 0.0157
///   and WGSL's log bound (2^-21 absolute on [0.5, 2]) gives ≤ 3e-5 relative on L, so ≤ 1.5e-5
///   relative on r and z: inside rtol.
/// - cos on [−π, π): real implementations are within ~4e-7 absolute (NVIDIA's approximate
///   cos ~2^-21.4; lavapipe and libm ~1 ulp), so r·Δcos ≤ 2.3e-6: inside atol.
///
/// Measured on lavapipe: max |gpu − cpu| ≈ 7e-7 over 5 keys × 103k counters.
#[test]
fn gaussian_noise_matches_cpu() {
    let Some(g) = gpu("gaussian_noise_matches_cpu") else {
        return;
    };
    for (ki, key) in KEYS.iter().enumerate() {
        for &(ctr0, n) in RANGES {
            let x0 = uniform(&mut rng(ki as u64), n, -1.0, 1.0);
            let sigma = 1.0;
            let mut want = x0.clone();
            cpu::rng::gaussian_noise(&mut want, *key, sigma, ctr0);
            let buf = g.upload(&x0, "x");
            gpu::rng::gaussian_noise(&g, &buf, n, *key, sigma, ctr0);
            let got = g.read(&buf);
            let err = assert_close(
                &format!("gaussian_noise {key:?} ctr0 {ctr0}"),
                &got,
                &want,
                &[("i", n)],
                ATOL,
                RTOL,
            );
            eprintln!("  gaussian_noise {key:?} ctr0 {ctr0} n {n}: max |gpu − cpu| {err:e}");
        }
    }
    // σ scales the noise (σ = 0 leaves x unchanged, bit for bit).
    let x0 = uniform(&mut rng(9), 1000, -1.0, 1.0);
    let buf = g.upload(&x0, "x");
    gpu::rng::gaussian_noise(&g, &buf, 1000, KEYS[1], 0.0, 0);
    assert_eq!(g.read(&buf), x0);
}

#[test]
fn fills_in_pieces_equal_one_fill() {
    // Counters follow the element index, so a buffer filled in two launches (second one with
    // ctr0 advanced) equals one launch, on both backends.
    let (n, cut, key) = (5000, 1234, KEYS[3]);
    let mut whole = vec![0u32; n];
    cpu::rng::u32_fill(&mut whole, key, 77);
    let mut parts = vec![0u32; n];
    cpu::rng::u32_fill(&mut parts[..cut], key, 77);
    cpu::rng::u32_fill(&mut parts[cut..], key, 77 + cut as u32);
    assert_equal_u32("cpu u32_fill in pieces", &parts, &whole, &[("i", n)]);
    let Some(g) = gpu("fills_in_pieces_equal_one_fill") else {
        return;
    };
    let buf = g.zeros(n, "bits");
    // Views must start on 64-word boundaries: cut at 1280.
    let cut = 1280;
    gpu::rng::u32_fill(&g, &buf.slice(0, cut), cut, key, 77);
    gpu::rng::u32_fill(&g, &buf.slice(cut, n - cut), n - cut, key, 77 + cut as u32);
    assert_equal_u32(
        "gpu u32_fill in pieces",
        &g.read_u32(&buf),
        &whole,
        &[("i", n)],
    );
}

fn mean_var(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (m, v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n)
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let (ma, va) = mean_var(a);
    let (mb, vb) = mean_var(b);
    let c = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - ma) * (y - mb))
        .sum::<f64>()
        / a.len() as f64;
    c / (va * vb).sqrt()
}

#[test]
fn rng_statistics_cpu() {
    const N: usize = 1_000_000;
    let key = [2023, 3, 17, 5];
    // Bounds at 6σ of each estimator, so a correct generator fails with probability ~1e-9.
    let sd = 1.0 / (N as f64).sqrt();

    let u: Vec<f64> = (0..N as u32).map(|c| rng_uniform(key, c) as f64).collect();
    let (mu, vu) = mean_var(&u);
    assert!(
        (mu - 0.5).abs() < 6.0 * sd * (1.0f64 / 12.0).sqrt(),
        "uniform mean {mu}"
    );
    // Var of (u − 1/2)² estimator: 1/180 − 1/144 … ≈ 0.0056² per sample.
    assert!(
        (vu - 1.0 / 12.0).abs() < 6.0 * sd * 0.075,
        "uniform variance {vu}"
    );
    // 16 equal bins: chi-square with 15 degrees of freedom, p ≈ 1e-6 at 55.
    let mut bins = [0usize; 16];
    for &x in &u {
        bins[(x * 16.0) as usize] += 1;
    }
    let e = N as f64 / 16.0;
    let chi2: f64 = bins.iter().map(|&b| (b as f64 - e).powi(2) / e).sum();
    assert!(
        chi2 < 55.0,
        "uniform chi-square {chi2} over 16 bins: {bins:?}"
    );
    // Neighbouring counters are uncorrelated.
    let lag = correlation(&u[..N - 1], &u[1..]);
    assert!(lag.abs() < 6.0 * sd, "lag-1 correlation {lag}");
    // Every bit of rng_u32 is balanced.
    let mut ones = [0usize; 32];
    for c in 0..N as u32 {
        let v = rng_u32(key, c);
        for (b, o) in ones.iter_mut().enumerate() {
            *o += ((v >> b) & 1) as usize;
        }
    }
    for (b, &o) in ones.iter().enumerate() {
        let f = o as f64 / N as f64;
        assert!(
            (f - 0.5).abs() < 6.0 * sd * 0.5,
            "bit {b} set with frequency {f}"
        );
    }

    let z: Vec<f64> = (0..N as u32).map(|c| rng_normal(key, c) as f64).collect();
    let (mz, vz) = mean_var(&z);
    assert!(mz.abs() < 6.0 * sd, "normal mean {mz}");
    // Var of the sample variance of N(0,1): 2/N.
    assert!(
        (vz - 1.0).abs() < 6.0 * sd * 2f64.sqrt(),
        "normal variance {vz}"
    );
    let kurt = z.iter().map(|x| x.powi(4)).sum::<f64>() / N as f64;
    // Var of the 4th-moment estimator: (E z^8 − 9)/N = 96/N.
    assert!(
        (kurt - 3.0).abs() < 6.0 * sd * 96f64.sqrt(),
        "normal 4th moment {kurt}"
    );
    let tail = z.iter().filter(|x| x.abs() > 2.0).count() as f64 / N as f64;
    // P(|z| > 2) = 0.0455.
    assert!(
        (tail - 0.0455).abs() < 6.0 * sd * (0.0455f64 * 0.9545).sqrt(),
        "tail {tail}"
    );
}

#[test]
fn changing_any_key_word_changes_the_stream() {
    const N: usize = 100_000;
    let sd = 1.0 / (N as f64).sqrt();
    let base = [2023, 3, 17, 5];
    let stream = |k: [u32; 4]| (0..N as u32).map(|c| rng_u32(k, c)).collect::<Vec<u32>>();
    let unif = |s: &[u32]| s.iter().map(|&v| (v >> 8) as f64).collect::<Vec<f64>>();
    let s0 = stream(base);
    for word in 0..4 {
        for delta in [1u32, 1 << 31] {
            let mut k = base;
            k[word] ^= delta;
            let s1 = stream(k);
            let same = s0.iter().zip(&s1).filter(|(a, b)| a == b).count();
            // Independent 32-bit words agree with probability 2^-32: expect none.
            assert!(
                same <= 1,
                "key word {word} ^ {delta:#x}: {same} equal words"
            );
            let r = correlation(&unif(&s0), &unif(&s1));
            assert!(
                r.abs() < 6.0 * sd,
                "key word {word} ^ {delta:#x}: correlation {r}"
            );
            // Not a shifted copy either: the changed stream at counter c+1 is unrelated to the
            // base stream at c.
            let lag = correlation(&unif(&s0[..N - 1]), &unif(&s1[1..]));
            assert!(
                lag.abs() < 6.0 * sd,
                "key word {word}: lagged correlation {lag}"
            );
        }
    }
}
