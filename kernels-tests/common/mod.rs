//! Shared by the kernel test targets: seeded inputs, the tolerance comparison that prints
//! unravelled mismatches, the finite-difference checker, and GPU opening that names the adapter.
#![allow(dead_code)]

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

pub use ac2c_gpu::gpu::Gpu;

/// f32 default tolerances of the engine issue: |g − c| ≤ ATOL + RTOL·|c|.
pub const ATOL: f32 = 1e-5;
pub const RTOL: f32 = 1e-4;

/// Absolute tolerance for outputs that are sums of `k` products computed in different orders
/// on the two sides: f32 rounding error of a length-k sum grows like √k·ε·|terms|, so the
/// default 1e-5 (right for k ≲ 1) is scaled by √k. Terms here are O(1) by construction.
pub fn atol_for_sum(k: usize) -> f32 {
    ATOL * (k.max(1) as f32).sqrt()
}

pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

/// `n` values uniform in [lo, hi).
pub fn uniform(rng: &mut StdRng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// Same in f64.
pub fn uniform64(rng: &mut StdRng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// Open a GPU for a test, or skip (None) when no adapter exists and `AC2C_REQUIRE_GPU` is unset.
/// Prints the adapter so the test log shows where the test ran.
pub fn gpu(test: &str) -> Option<Gpu> {
    let g = Gpu::for_tests()?;
    eprintln!("[gpu] {test}: running on {}", g.describe());
    Some(g)
}

/// Whether a test can run the bf16 AMX matmul here. Without AMX it skips (false), unless
/// `AC2C_REQUIRE_AMX` is set, which makes the skip a failure. Prints where the test ran.
pub fn amx(test: &str) -> bool {
    if ac2c_gpu::cpu::amx::available() {
        eprintln!("[amx] {test}: running on AMX");
        return true;
    }
    assert!(
        std::env::var_os("AC2C_REQUIRE_AMX").is_none(),
        "{test}: AC2C_REQUIRE_AMX is set but this machine offers no AMX (cpu flags or arch_prctl)"
    );
    eprintln!("[amx] {test}: skipped, no AMX on this machine");
    false
}

fn unravel(mut i: usize, dims: &[(&str, usize)]) -> String {
    if dims.is_empty() {
        return format!("[{i}]");
    }
    let mut parts = vec![String::new(); dims.len()];
    for (d, (name, n)) in dims.iter().enumerate().rev() {
        let n = (*n).max(1);
        parts[d] = format!("{name}={}", i % n);
        i /= n;
    }
    format!("[{}]", parts.join(", "))
}

/// Compare `got` (GPU or fast path) with `want` (reference) elementwise:
/// |g − w| ≤ atol + rtol·|w|, NaN anywhere is a mismatch. On failure prints the first mismatches
/// with their index unravelled over `dims` (outermost first) and the max error, then panics.
/// Returns the max absolute error (for the log).
pub fn assert_close(
    what: &str,
    got: &[f32],
    want: &[f32],
    dims: &[(&str, usize)],
    atol: f32,
    rtol: f32,
) -> f32 {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: lengths differ (got {}, want {})",
        got.len(),
        want.len()
    );
    let expect: usize = dims.iter().map(|d| d.1).product();
    if !dims.is_empty() {
        assert_eq!(
            expect,
            want.len(),
            "{what}: dims {dims:?} do not match length {}",
            want.len()
        );
    }
    let mut max_err = 0.0f32;
    let mut bad = Vec::new();
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs();
        let ok = err <= atol + rtol * w.abs() && g.is_finite() == w.is_finite();
        if err.is_finite() {
            max_err = max_err.max(err);
        }
        if !ok || err.is_nan() {
            bad.push(i);
        }
    }
    if !bad.is_empty() {
        let mut msg = format!(
            "{what}: {} of {} elements differ (atol {atol:e}, rtol {rtol:e}); max |err| {max_err:e}\n",
            bad.len(),
            want.len()
        );
        for &i in bad.iter().take(8) {
            msg += &format!(
                "  at {}: got {:e}, want {:e}\n",
                unravel(i, dims),
                got[i],
                want[i]
            );
        }
        panic!("{msg}");
    }
    max_err
}

/// Exact equality for integer outputs (indices, counts, sampled actions, RNG bits).
pub fn assert_equal_u32(what: &str, got: &[u32], want: &[u32], dims: &[(&str, usize)]) {
    assert_eq!(got.len(), want.len(), "{what}: lengths differ");
    let bad: Vec<usize> = (0..got.len()).filter(|&i| got[i] != want[i]).collect();
    if !bad.is_empty() {
        let mut msg = format!("{what}: {} of {} entries differ\n", bad.len(), want.len());
        for &i in bad.iter().take(8) {
            msg += &format!(
                "  at {}: got {}, want {}\n",
                unravel(i, dims),
                got[i],
                want[i]
            );
        }
        panic!("{msg}");
    }
}

/// Central finite differences in f64 of a scalar loss `f` at `x`, compared with `analytic`
/// (∂f/∂x from the hand-written backward). Checks every coordinate (or `max_coords` evenly
/// spread ones for big inputs): |num − ana| ≤ tol·max(1, |num|, |ana|).
pub fn grad_check(
    what: &str,
    x: &[f64],
    analytic: &[f64],
    f: impl Fn(&[f64]) -> f64,
    max_coords: usize,
) {
    assert_eq!(x.len(), analytic.len(), "{what}: gradient length");
    let eps = 1e-6;
    let tol = 1e-6;
    let stride = (x.len() / max_coords.max(1)).max(1);
    let mut xp = x.to_vec();
    let mut worst = (0.0f64, 0usize, 0.0, 0.0);
    let mut checked = 0;
    for i in (0..x.len()).step_by(stride) {
        xp[i] = x[i] + eps;
        let fp = f(&xp);
        xp[i] = x[i] - eps;
        let fm = f(&xp);
        xp[i] = x[i];
        let num = (fp - fm) / (2.0 * eps);
        let ana = analytic[i];
        let err = (num - ana).abs() / 1f64.max(num.abs()).max(ana.abs());
        if err > worst.0 {
            worst = (err, i, num, ana);
        }
        checked += 1;
    }
    assert!(checked > 0, "{what}: nothing checked");
    assert!(
        worst.0 <= tol,
        "{what}: finite-difference mismatch at [{}]: numeric {:e}, analytic {:e} (rel err {:e})",
        worst.1,
        worst.2,
        worst.3,
        worst.0
    );
}

/// Σ y·gy, the scalar whose gradient w.r.t. y is gy: turns a vector output into a loss.
pub fn dot(y: &[f64], gy: &[f64]) -> f64 {
    y.iter().zip(gy).map(|(a, b)| a * b).sum()
}

/// f32 → f64 copy.
pub fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Send SIGINT to `child` once `ready()` holds (polled; panics after `secs` or if the child
/// exits first), then wait for it.
#[cfg(unix)]
pub fn interrupt_when(
    mut child: std::process::Child,
    ready: impl Fn() -> bool,
    secs: u64,
) -> std::process::Output {
    let t0 = std::time::Instant::now();
    while !ready() {
        if let Some(status) = child.try_wait().unwrap() {
            let out = child.wait_with_output().unwrap();
            panic!(
                "exited ({status}) before it could be interrupted:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        assert!(t0.elapsed().as_secs() < secs, "not ready after {secs} s");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let kill = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success(), "kill -INT");
    child.wait_with_output().unwrap()
}
