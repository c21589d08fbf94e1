// Counter-based RNG shared by every shader that draws random numbers (helper functions only: no
// bindings, no entry points; the registry prepends this file to rng.wgsl and softmax.wgsl).
//
// The single definition is `src/cpu/rng.rs`, which documents the algorithm; this file mirrors
// it operation for operation. All integer arithmetic is mod 2^32 (WGSL u32 wraps), so
// `rng_u32` and `rng_uniform` give identical bits on every backend; `rng_normal` uses log, cos
// and sqrt and so agrees with the CPU up to the math library's last bits.
//
// key = (seed, stream, a, b); ctr = the counter within that stream (usually an element index).

// PCG hash (Jarzynski & Olano 2020, "Hash functions for GPU rendering", §2): a bijection on u32.
fn pcg_hash(v: u32) -> u32 {
    let s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

// pcg4d (same paper, §3): mixes four words into four words; a bijection on 128 bits, so distinct
// keys never collide here. The in-place updates use the words already updated on their left.
fn pcg4d(k: vec4<u32>) -> vec4<u32> {
    var v = k * 1664525u + 1013904223u;
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    v = v ^ (v >> vec4<u32>(16u));
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    return v;
}

// 32 random bits for (key, ctr): m = pcg4d(key); pcg_hash(pcg_hash(pcg_hash(ctr + m.x) ^ m.y) + m.z).
fn rng_u32(key: vec4<u32>, ctr: u32) -> u32 {
    let m = pcg4d(key);
    var h = pcg_hash(ctr + m.x);
    h = pcg_hash(h ^ m.y);
    return pcg_hash(h + m.z);
}

// Uniform in [0, 1) on the 2^-24 grid: (rng_u32 >> 8) · 2^-24, exact in f32.
fn rng_uniform(key: vec4<u32>, ctr: u32) -> f32 {
    return f32(rng_u32(key, ctr) >> 8u) * 5.9604644775390625e-8;
}

// −ln(1 − u) for u ∈ [0, 1) on the 2^-24 grid. Below 2^-6 the series u + u²/2 + … + u⁵/5
// (truncation < 2^-29 relative): log's absolute error near 1 would otherwise be amplified by
// 1/r in Box–Muller's r = sqrt(2L) for small r. Above, log itself (1 − u exact, in (0, 63/64]).
fn rng_neg_log1m(u: f32) -> f32 {
    if (u < 0.015625) {
        return u * (1.0 + u * (0.5 + u * (0.33333334 + u * (0.25 + u * 0.2))));
    }
    return -log(1.0 - u);
}

// Standard normal by Box–Muller from the uniforms at counters 2·ctr and 2·ctr + 1:
// r = sqrt(2·rng_neg_log1m(u1)), θ = π·(2·u2 − 1) ∈ [−π, π), z = r·cos θ.
fn rng_normal(key: vec4<u32>, ctr: u32) -> f32 {
    let u1 = rng_uniform(key, 2u * ctr);
    let u2 = rng_uniform(key, 2u * ctr + 1u);
    let r = sqrt(2.0 * rng_neg_log1m(u1));
    let theta = 3.1415927410125732 * (2.0 * u2 - 1.0);
    return r * cos(theta);
}
