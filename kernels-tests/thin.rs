//! The matmul's thin shapes (`cpu::thin`: one of m, n, k ≤ 4, the one- and two-column layers'
//! forwards and gradients): equal to the plain-loop references within summation-order rounding,
//! in f32 and in bf16 (the inputs rounded as the AMX path rounds them), on every layout the
//! module takes and none it does not; reached through `gemm::matmul` and `matmul_init`; and the
//! same bits on one thread or two and at every vector level. Needs no AMX: the bf16 rounding here
//! is done by the vector unit's integer operations.

mod common;
use ac2c_gpu::cpu::amx::matmul_bf16_naive;
use ac2c_gpu::cpu::gemm::{
    matmul, matmul_init, matmul_naive, row_major, transposed, with_precision, ASrc, Init,
    Precision, Strides,
};
use ac2c_gpu::cpu::simd::{with_level, Level};
use ac2c_gpu::cpu::thin::{self, THIN};

/// (m, n, k): few columns (n ≤ 4), short k (k ≤ 4), few rows (m ≤ 4), with sizes off the 16
/// lanes, long k over several chunks, and some large enough to run on both threads.
const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (300, 1, 128),
    (1000, 2, 17),
    (257, 3, 5),
    (700, 4, 1000),
    (300, 128, 1),
    (513, 33, 2),
    (70, 700, 4),
    (3000, 200, 3),
    (1, 128, 5000),
    (2, 33, 1025),
    (4, 384, 3000),
    (3, 1, 2049),
    (1, 17, 1),
];

#[derive(Clone, Copy, Debug, PartialEq)]
enum Start {
    Zero,
    Accumulate,
    Bias,
}

struct Case {
    m: usize,
    n: usize,
    k: usize,
    a: Vec<f32>,
    sa: Strides,
    b: Vec<f32>,
    sb: Strides,
    c0: Vec<f32>,
    bias: Vec<f32>,
}

fn case(m: usize, n: usize, k: usize, ta: bool, tb: bool, seed: u64) -> Case {
    let mut r = common::rng(seed);
    Case {
        m,
        n,
        k,
        a: common::uniform(&mut r, m * k, -1.0, 1.0),
        sa: if ta { transposed(m) } else { row_major(k) },
        b: common::uniform(&mut r, k * n, -1.0, 1.0),
        sb: if tb { transposed(k) } else { row_major(n) },
        c0: common::uniform(&mut r, m * n, -1.0, 1.0),
        bias: common::uniform(&mut r, n, -1.0, 1.0),
    }
}

fn init<'a>(s: Start, bias: &'a [f32]) -> Init<'a> {
    match s {
        Start::Zero => Init::Zero,
        Start::Accumulate => Init::Accumulate,
        Start::Bias => Init::Bias(bias),
    }
}

/// `cpu::thin::matmul` on the case: Some(C) where it took the case, None where it declined.
fn run_thin(c: &Case, s: Start, bf16: bool) -> Option<Vec<f32>> {
    let mut out = c.c0.clone();
    if s == Start::Bias {
        // Must not be read.
        out.fill(f32::NAN);
    }
    let (a, b) = (&c.a[..], &c.b[..]);
    let it = init(s, &c.bias);
    thin::matmul(a, c.sa, b, c.sb, it, &mut out, c.m, c.n, c.k, bf16).then_some(out)
}

/// The layouts the module takes (its documented rule): n ≤ 4 with A's rows contiguous, k ≤ 4
/// in any layout, or m ≤ 4 with B's rows contiguous.
fn taken(c: &Case) -> bool {
    (c.n <= THIN && c.sa.cs == 1) || c.k <= THIN || (c.m <= THIN && c.sb.cs == 1)
}

/// The plain-loop reference (f64 sums; in bf16 of the rounded inputs) and the tolerance per
/// element: the f32 sums differ from it by summation-order rounding only, a few √k ulps of
/// Σ|a||b|, plus the rounding of adding the start.
fn reference(c: &Case, s: Start, bf16: bool) -> (Vec<f32>, Vec<f32>) {
    let (m, n, k) = (c.m, c.n, c.k);
    let naive = |a: &[f32], b: &[f32], out: &mut [f32], acc: bool| {
        if bf16 {
            matmul_bf16_naive(a, c.sa, b, c.sb, out, m, n, k, acc);
        } else {
            let (a, b): (Vec<f64>, Vec<f64>) = (common::f64s(a), common::f64s(b));
            let mut o: Vec<f64> = common::f64s(out);
            matmul_naive(&a, c.sa, &b, c.sb, &mut o, m, n, k, acc);
            for (d, v) in out.iter_mut().zip(o) {
                *d = v as f32;
            }
        }
    };
    let mut want = c.c0.clone();
    naive(&c.a, &c.b, &mut want, s == Start::Accumulate);
    if s == Start::Bias {
        for (e, w) in want.iter_mut().enumerate() {
            *w += c.bias[e % n];
        }
    }
    let abs = |v: &[f32]| -> Vec<f32> { v.iter().map(|x| x.abs()).collect() };
    let mut mag = vec![0f32; m * n];
    naive(&abs(&c.a), &abs(&c.b), &mut mag, false);
    let tol = (0..m * n)
        .map(|e| {
            4.0 * (k as f32).sqrt() * f32::EPSILON * mag[e]
                + match s {
                    Start::Zero => 0.0,
                    Start::Accumulate => 2.0 * f32::EPSILON * c.c0[e].abs(),
                    Start::Bias => 2.0 * f32::EPSILON * c.bias[e % n].abs(),
                }
        })
        .collect();
    (want, tol)
}

#[test]
fn thin_matmul_matches_the_reference() {
    let mut taken_cases = 0;
    for (si, &(m, n, k)) in SHAPES.iter().enumerate() {
        for (ta, tb) in [(false, true), (false, false), (true, false), (true, true)] {
            let c = case(m, n, k, ta, tb, 500 + si as u64);
            for bf16 in [false, true] {
                for s in [Start::Zero, Start::Accumulate, Start::Bias] {
                    let name = format!("m={m} n={n} k={k} ta={ta} tb={tb} bf16={bf16} {s:?}");
                    let got = run_thin(&c, s, bf16);
                    assert_eq!(
                        got.is_some(),
                        taken(&c),
                        "{name}: taken or declined wrongly"
                    );
                    let Some(got) = got else { continue };
                    taken_cases += 1;
                    let (want, tol) = reference(&c, s, bf16);
                    for e in 0..m * n {
                        assert!(
                            (got[e] - want[e]).abs() <= tol[e],
                            "{name}: C[{}, {}] = {} want {} (tol {:e})",
                            e / n,
                            e % n,
                            got[e],
                            want[e],
                            tol[e]
                        );
                    }
                    // The dispatch takes the same path: gemm's entry points give the same bits.
                    let p = if bf16 {
                        Precision::Bf16
                    } else {
                        Precision::F32
                    };
                    let mut via = c.c0.clone();
                    with_precision(p, || match s {
                        Start::Bias => {
                            let a = ASrc::Strided(&c.a, c.sa);
                            matmul_init(a, &c.b, c.sb, init(s, &c.bias), &mut via, m, n, k)
                        }
                        _ => matmul(
                            &c.a,
                            c.sa,
                            &c.b,
                            c.sb,
                            &mut via,
                            m,
                            n,
                            k,
                            s == Start::Accumulate,
                        ),
                    });
                    let same = via
                        .iter()
                        .zip(&got)
                        .all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "{name}: gemm's entry point differs from cpu::thin");
                }
            }
        }
    }
    // Every shape is taken in at least its natural layout (three starts, two precisions).
    assert!(
        taken_cases >= SHAPES.len() * 6,
        "only {taken_cases} cases taken"
    );
}

/// In bf16 the rounding really happens: most results differ from the f32 ones (by more than the
/// summation tolerance), all within bf16's rounding of the inputs.
#[test]
fn thin_matmul_bf16_rounds_its_inputs() {
    for &(m, n, k) in &[(300, 1, 128), (300, 128, 3), (2, 128, 3000)] {
        let c = case(m, n, k, m <= THIN, false, 9);
        let f = run_thin(&c, Start::Zero, false).expect("taken");
        let h = run_thin(&c, Start::Zero, true).expect("taken");
        let (_, tol) = reference(&c, Start::Zero, false);
        let abs = |v: &[f32]| -> Vec<f32> { v.iter().map(|x| x.abs()).collect() };
        let mut mag = vec![0f32; m * n];
        matmul_naive(&abs(&c.a), c.sa, &abs(&c.b), c.sb, &mut mag, m, n, k, false);
        let mut differ = 0;
        for e in 0..m * n {
            let d = (f[e] - h[e]).abs();
            assert!(
                d <= mag[e] / 128.0 + 1e-6,
                "m={m} n={n} k={k} C[{e}]: {} vs {}",
                h[e],
                f[e]
            );
            differ += (d > tol[e]) as usize;
        }
        assert!(
            differ > m * n / 2,
            "m={m} n={n} k={k}: only {differ} of {} differ from f32",
            m * n
        );
    }
}

/// The sums' order is fixed by the shape: one thread or the default pool, and every vector level
/// this CPU has (the portable loops included), give the same bits.
#[test]
fn thin_matmul_does_not_depend_on_threads_or_vector_unit() {
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let levels = Level::available();
    eprintln!("thin matmul checked at {levels:?}");
    for (si, &(m, n, k)) in SHAPES.iter().enumerate() {
        let c = case(m, n, k, m <= THIN && n > THIN, false, 700 + si as u64);
        for bf16 in [false, true] {
            for s in [Start::Zero, Start::Accumulate, Start::Bias] {
                let name = format!("m={m} n={n} k={k} bf16={bf16} {s:?}");
                let base = run_thin(&c, s, bf16).expect("taken");
                let single = one.install(|| run_thin(&c, s, bf16)).expect("taken");
                let bits = |v: &[f32]| -> Vec<u32> { v.iter().map(|x| x.to_bits()).collect() };
                assert_eq!(bits(&single), bits(&base), "{name}: one thread differs");
                for &level in &levels {
                    let got = with_level(level, || run_thin(&c, s, bf16)).expect("taken");
                    assert_eq!(bits(&got), bits(&base), "{name}: {level:?} differs");
                }
            }
        }
    }
}
