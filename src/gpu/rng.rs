//! Launchers for `shaders/rng.wgsl`: fills from the counter-based RNG defined in
//! [`crate::cpu::rng`] (keys `[seed, stream, a, b]`). Flat buffers [n]; element i draws at
//! counter `ctr0 + i`, so a buffer filled in pieces with matching `ctr0` equals one fill.

use super::activation::flat_chunks;
use super::{grid_for, rw, Gpu, GpuBuf};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    ctr0: u32,
    sigma: f32,
    _pad: u32,
    key: [u32; 4],
}

fn launch(
    g: &Gpu,
    entry: &'static str,
    buf: &GpuBuf,
    n: usize,
    key: [u32; 4],
    sigma: f32,
    ctr0: u32,
) {
    assert!(
        buf.len() >= n,
        "rng::{entry}: buffer holds {} < {n}",
        buf.len()
    );
    for (off, len) in flat_chunks(g, n) {
        let p = Params {
            n: len as u32,
            ctr0: ctr0.wrapping_add(off as u32),
            sigma,
            _pad: 0,
            key,
        };
        let v = buf.slice(off, len);
        g.dispatch("rng", entry, &[], &p, &[rw(&v)], grid_for(len, 256));
    }
}

/// out [n] (u32) = `rng_u32(key, ctr0 + i)` (written).
pub fn u32_fill(g: &Gpu, out: &GpuBuf, n: usize, key: [u32; 4], ctr0: u32) {
    launch(g, "u32_fill", out, n, key, 0.0, ctr0)
}

/// out [n] = `rng_uniform(key, ctr0 + i)` ∈ [0, 1) (written).
pub fn uniform_fill(g: &Gpu, out: &GpuBuf, n: usize, key: [u32; 4], ctr0: u32) {
    launch(g, "uniform_fill", out, n, key, 0.0, ctr0)
}

/// In place, x [n]: `x[i] += sigma · rng_normal(key, ctr0 + i)` (e.g. exploration noise on the
/// actor's actions, x = [B, U] flattened).
pub fn gaussian_noise(g: &Gpu, x: &GpuBuf, n: usize, key: [u32; 4], sigma: f32, ctr0: u32) {
    launch(g, "gaussian_noise", x, n, key, sigma, ctr0)
}
