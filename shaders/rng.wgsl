// Fills from the counter-based RNG of shaders/lib/rng.wgsl (prepended by the registry); the
// definition and its CPU twin are in src/cpu/rng.rs. Flat buffers of n elements, one invocation
// per element; element i draws at counter ctr0 + i of the stream key = (key0, key1, key2, key3).
//
//   u32_fill        out_u [n]  = rng_u32(key, ctr0 + i)                 (written)
//   uniform_fill    x [n]      = rng_uniform(key, ctr0 + i)             (written)
//   gaussian_noise  x [n]     += sigma · rng_normal(key, ctr0 + i)      (in place)
//
// u32_fill's output and the f32 buffer share binding 1: no entry point uses both, and each
// launcher passes the one buffer its entry point writes.

struct Params {
    n: u32,
    ctr0: u32,
    sigma: f32,
    _pad: u32,
    key0: u32, key1: u32, key2: u32, key3: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> out_u: array<u32>;

const WG: u32 = 256u;

fn key() -> vec4<u32> {
    return vec4<u32>(p.key0, p.key1, p.key2, p.key3);
}

@compute @workgroup_size(256)
fn u32_fill(@builtin(global_invocation_id) gid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.n) { return; }
    out_u[i] = rng_u32(key(), p.ctr0 + i);
}

@compute @workgroup_size(256)
fn uniform_fill(@builtin(global_invocation_id) gid: vec3<u32>,
                @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.n) { return; }
    x[i] = rng_uniform(key(), p.ctr0 + i);
}

@compute @workgroup_size(256)
fn gaussian_noise(@builtin(global_invocation_id) gid: vec3<u32>,
                  @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= p.n) { return; }
    x[i] = x[i] + p.sigma * rng_normal(key(), p.ctr0 + i);
}
