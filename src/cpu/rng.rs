//! The counter-based RNG of the whole program — this file is its single definition; the WGSL
//! twin is `shaders/lib/rng.wgsl` (helpers prepended to every shader that draws random numbers)
//! and the fill kernels are `shaders/rng.wgsl` (`gpu::rng`).
//!
//! # Definition
//! A stream is named by a key of four u32 words `(seed, stream, a, b)` (e.g. `a` = env or row,
//! `b` = step); `ctr` indexes the numbers within the stream. All arithmetic is mod 2^32.
//!
//! ```text
//! pcg_hash(v):  s = v·747796405 + 2891336453
//!               w = ((s >> ((s >> 28) + 4)) ^ s) · 277803737
//!               return (w >> 22) ^ w                                    (a bijection on u32)
//! pcg4d(k):     v = k·1664525 + 1013904223                               (each word)
//!               v.x += v.y·v.w; v.y += v.z·v.x; v.z += v.x·v.y; v.w += v.y·v.z   (in order)
//!               v ^= v >> 16                                              (each word)
//!               v.x += v.y·v.w; v.y += v.z·v.x; v.z += v.x·v.y; v.w += v.y·v.z
//!               return v                                                  (a bijection on 128 bits)
//! rng_u32(key, ctr):  m = pcg4d(key)
//!                     return pcg_hash(pcg_hash(pcg_hash(ctr + m.x) ^ m.y) + m.z)
//! rng_uniform(key, ctr) = (rng_u32(key, ctr) >> 8) · 2^-24        f32, exact, in [0, 1)
//! rng_normal(key, ctr):   u1 = rng_uniform(key, 2·ctr), u2 = rng_uniform(key, 2·ctr + 1)
//!                         r = sqrt(2·L),  L = −ln(1 − u1) = neg_log1m(u1)   (r ≤ 5.77)
//!                           neg_log1m(u) = u·(1 + u·(1/2 + u·(1/3 + u·(1/4 + u·(1/5)))))  if u < 2^-6
//!                                        = −ln(1 − u)   otherwise (1 − u exact, in (0, 63/64])
//!                         θ = π_f32·(2·u2 − 1)            in [−π, π) (WGSL's cos accuracy range)
//!                         return r·cos(θ)                  (f32 throughout)
//! ```
//! Both hashes are from Jarzynski & Olano, "Hash functions for GPU rendering" (JCGT 2020).
//! pcg4d folds all four key words into 128 bits without collisions, so changing any key word
//! gives an unrelated stream (two keys share a stream only if their (m.x, m.y, m.z) agree:
//! probability 2^-96); for a fixed key, `ctr ↦ rng_u32` is a bijection (no repeats within 2^32
//! counters) mixed by three PCG rounds.
//!
//! `rng_u32` and `rng_uniform` are bit-identical on CPU and GPU (integer ops and one exact
//! conversion). `rng_normal` goes through `ln`, `cos` and `sqrt`, whose last bits depend on the
//! math library (libm here, the driver on the GPU): the two agree to ~1e-6 (see the test
//! `gaussian_noise_matches_cpu`). The series branch of `neg_log1m` exists for that agreement:
//! GPU logs are accurate near 1 only in absolute terms (WGSL: 2^-21), and Box–Muller divides
//! that error by r, which is small exactly when u1 is.
//!
//! The normal at `ctr` consumes counters `2·ctr` and `2·ctr + 1` (wrapping), so a stream should
//! not mix uniforms and normals over the same counters.

/// PCG hash of one word (see the module docs).
#[inline]
pub fn pcg_hash(v: u32) -> u32 {
    let s = v.wrapping_mul(747796405).wrapping_add(2891336453);
    let w = ((s >> ((s >> 28) + 4)) ^ s).wrapping_mul(277803737);
    (w >> 22) ^ w
}

/// pcg4d: four words to four words, the in-place updates left to right (see the module docs).
#[inline]
pub fn pcg4d(k: [u32; 4]) -> [u32; 4] {
    let mut v = k.map(|x| x.wrapping_mul(1664525).wrapping_add(1013904223));
    let round = |v: &mut [u32; 4]| {
        v[0] = v[0].wrapping_add(v[1].wrapping_mul(v[3]));
        v[1] = v[1].wrapping_add(v[2].wrapping_mul(v[0]));
        v[2] = v[2].wrapping_add(v[0].wrapping_mul(v[1]));
        v[3] = v[3].wrapping_add(v[1].wrapping_mul(v[2]));
    };
    round(&mut v);
    v = v.map(|x| x ^ (x >> 16));
    round(&mut v);
    v
}

/// 32 random bits for `ctr` in the stream `key = [seed, stream, a, b]`.
#[inline]
pub fn rng_u32(key: [u32; 4], ctr: u32) -> u32 {
    let m = pcg4d(key);
    let h = pcg_hash(ctr.wrapping_add(m[0]));
    let h = pcg_hash(h ^ m[1]);
    pcg_hash(h.wrapping_add(m[2]))
}

/// Uniform in [0, 1) on the 2^-24 grid: `(rng_u32 >> 8) · 2^-24` (exact).
#[inline]
pub fn rng_uniform(key: [u32; 4], ctr: u32) -> f32 {
    (rng_u32(key, ctr) >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// −ln(1 − u) for u ∈ [0, 1): a 5-term series below 2^-6, else `ln` (see the module docs).
#[inline]
pub fn neg_log1m(u: f32) -> f32 {
    if u < 0.015625 {
        u * (1.0 + u * (0.5 + u * (0.333_333_34 + u * (0.25 + u * 0.2))))
    } else {
        -(1.0 - u).ln()
    }
}

/// Standard normal (Box–Muller, cosine branch) from the uniforms at `2·ctr` and `2·ctr + 1`.
#[inline]
pub fn rng_normal(key: [u32; 4], ctr: u32) -> f32 {
    let c = ctr.wrapping_mul(2);
    let u1 = rng_uniform(key, c);
    let u2 = rng_uniform(key, c.wrapping_add(1));
    let r = (2.0f32 * neg_log1m(u1)).sqrt();
    let theta = std::f32::consts::PI * (2.0f32 * u2 - 1.0f32);
    r * theta.cos()
}

/// Elements per rayon task in the fills.
const CHUNK: usize = 1 << 14;

/// `out[i] = rng_u32(key, ctr0 + i)` for out [n] (the bits behind every other draw).
pub fn u32_fill(out: &mut [u32], key: [u32; 4], ctr0: u32) {
    use rayon::prelude::*;
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, blk)| {
        let base = ctr0.wrapping_add((c * CHUNK) as u32);
        for (j, o) in blk.iter_mut().enumerate() {
            *o = rng_u32(key, base.wrapping_add(j as u32));
        }
    });
}

/// `out[i] = rng_uniform(key, ctr0 + i)` for out [n].
pub fn uniform_fill(out: &mut [f32], key: [u32; 4], ctr0: u32) {
    use rayon::prelude::*;
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, blk)| {
        let base = ctr0.wrapping_add((c * CHUNK) as u32);
        for (j, o) in blk.iter_mut().enumerate() {
            *o = rng_uniform(key, base.wrapping_add(j as u32));
        }
    });
}

/// In place, x [n]: `x[i] += sigma · rng_normal(key, ctr0 + i)` (exploration noise).
pub fn gaussian_noise(x: &mut [f32], key: [u32; 4], sigma: f32, ctr0: u32) {
    use rayon::prelude::*;
    x.par_chunks_mut(CHUNK).enumerate().for_each(|(c, blk)| {
        let base = ctr0.wrapping_add((c * CHUNK) as u32);
        for (j, v) in blk.iter_mut().enumerate() {
            *v += sigma * rng_normal(key, base.wrapping_add(j as u32));
        }
    });
}
