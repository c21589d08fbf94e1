// Cooperative Navigation and Predator Prey (DESIGN §6) stepping E envs on the device. The RNG
// helpers of shaders/lib/rng.wgsl are prepended by the registry. The CPU twins are
// src/env/coop_nav.rs and src/env/predator_prey.rs, the shared rules src/env/mpe.rs (read its
// module docs); every formula here repeats the CPU's operation order.
//
//   mpe_reset         one invocation per env: step = episode = 0, bodies drawn for episode 0
//   coop_nav_step     one invocation per env: actions [E, N, 2] → physics, reward [E, N],
//                     done [E], auto-reset
//   coop_nav_observe  one invocation per row r = e·N + i: obs [E, N, O]
//   pp_step           as coop_nav_step with the prey bot and prey bodies
//   pp_observe        as coop_nav_observe for Predator Prey
//   mpe_keep          one invocation per row r = e·N + i: keep [E, N] f32 (binding 8) = 1 where
//                     the env's step counter ≠ 0 (the row holds the agent of the previous
//                     observe), 0 at the start of an episode (MpeEnv::keep on the CPU)
//
// state [..] f32 holds pos [E, N, 2] at 0, vel [E, N, 2] at off_vel, prey_pos [E, M, 2] at
// off_ppos and prey_vel [E, M, 2] at off_pvel (PP only). counters [E, 2] u32 = (step, episode).
// All entry points share the bindings below; a launcher passes bindings 1..7 (mpe_keep also 8).

struct Params {
    e: u32,
    n: u32,
    m: u32,
    o: u32,
    episode_len: u32,
    seed: u32,
    off_vel: u32,
    off_ppos: u32,
    off_pvel: u32,
    obs_a: u32,
    obs_b: u32,
    // bit 0: prey collide (PP), bit 1: the env is Predator Prey (prey bodies exist)
    flags: u32,
    keep: f32,
    force_scale: f32,
    dt: f32,
    contact_force: f32,
    margin: f32,
    skip: f32,
    size_a: f32,
    size_b: f32,
    accel_a: f32,
    accel_b: f32,
    dist_scale: f32,
    near2: f32,
    near_penalty: f32,
    det1_2: f32,
    det1_bonus: f32,
    det2_2: f32,
    det2_bonus: f32,
    coll2: f32,
    caught2: f32,
    bound: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> landmarks: array<f32>;
@group(0) @binding(2) var<storage, read> actions: array<f32>;
@group(0) @binding(3) var<storage, read_write> state: array<f32>;
@group(0) @binding(4) var<storage, read_write> counters: array<u32>;
@group(0) @binding(5) var<storage, read_write> reward: array<f32>;
@group(0) @binding(6) var<storage, read_write> done: array<u32>;
@group(0) @binding(7) var<storage, read_write> obs: array<f32>;
@group(0) @binding(8) var<storage, read_write> keep_out: array<f32>;

const WG: u32 = 64u;
const MAXK: u32 = 8u;
const FAR: f32 = 3.40282347e+38;
// env::stream::RESET
const STREAM_RESET: u32 = 1u;
const FLAG_PREY_COLLIDE: u32 = 1u;
const FLAG_PP: u32 = 2u;

// One env's bodies (agents/predators first, then prey), forces, and the reward's targets.
var<private> bp: array<vec2<f32>, 64>;
var<private> bv: array<vec2<f32>, 64>;
var<private> bf: array<vec2<f32>, 64>;
var<private> tp: array<vec2<f32>, 32>;
// Nearest-k state (mpe::Nearest).
var<private> nd: array<f32, 8>;
var<private> ni: array<u32, 8>;

fn ld(off: u32, idx: u32) -> vec2<f32> {
    return vec2<f32>(state[off + 2u * idx], state[off + 2u * idx + 1u]);
}

fn st(off: u32, idx: u32, v: vec2<f32>) {
    state[off + 2u * idx] = v.x;
    state[off + 2u * idx + 1u] = v.y;
}

fn near_reset() {
    for (var s = 0u; s < MAXK; s += 1u) {
        nd[s] = FAR;
        ni[s] = 0u;
    }
}

// Keep the k nearest (ascending d2, ties to the earlier candidate; candidates in index order).
fn near_offer(k: u32, d2: f32, idx: u32) {
    if (!(d2 < nd[k - 1u])) { return; }
    var s = k - 1u;
    loop {
        if (s == 0u) { break; }
        if (!(d2 < nd[s - 1u])) { break; }
        nd[s] = nd[s - 1u];
        ni[s] = ni[s - 1u];
        s -= 1u;
    }
    nd[s] = d2;
    ni[s] = idx;
}

fn body_size(b: u32) -> f32 {
    return select(p.size_b, p.size_a, b < p.n);
}

// mpe::exp_nonpos: e^x for x ≤ 0 from basic operations (constants by their bits, as in mpe.rs).
fn exp_nonpos(x0: f32) -> f32 {
    let x = max(x0, -80.0);
    let n = floor(x * bitcast<f32>(0x3fb8aa3bu) + 0.5);
    let r = (x - n * bitcast<f32>(0x3f317200u)) - n * bitcast<f32>(0x35bfbe8eu);
    let q = 1.0 + r * (1.0 + r * (0.5 + r * (bitcast<f32>(0x3e2aaaabu)
        + r * (bitcast<f32>(0x3d2aaaabu) + r * (bitcast<f32>(0x3c088889u)
        + r * (bitcast<f32>(0x3ab60b61u) + r * bitcast<f32>(0x39500d01u)))))));
    return q * bitcast<f32>(u32(i32(n) + 127) << 23u);
}

// mpe::log1p_unit: ln(1 + t) for t ∈ [0, 1] = 2·atanh(t / (2 + t)) by its series.
fn log1p_unit(t: f32) -> f32 {
    let s = t / (2.0 + t);
    let w = s * s;
    let q = 1.0 + w * (bitcast<f32>(0x3eaaaaabu) + w * (bitcast<f32>(0x3e4ccccdu)
        + w * (bitcast<f32>(0x3e124925u) + w * (bitcast<f32>(0x3de38e39u)
        + w * (bitcast<f32>(0x3dba2e8cu) + w * (bitcast<f32>(0x3d9d89d9u)
        + w * (bitcast<f32>(0x3d888889u) + w * bitcast<f32>(0x3d70f0f1u))))))));
    return (s + s) * q;
}

fn softplus(z: f32) -> f32 {
    return max(z, 0.0) + log1p_unit(exp_nonpos(-abs(z)));
}

// mpe::contact_scale: force on a = s·(p_a − p_b).
fn contact_scale(d2: f32, dmin: f32) -> f32 {
    let d = sqrt(d2);
    let z = (dmin - d) / p.margin;
    let pen = p.margin * softplus(z);
    return p.contact_force * pen / max(d, 1e-30);
}

// mpe::physics_step over bp/bv with the action forces in bf; bodies 0..ncollide collide.
fn physics(nb: u32, ncollide: u32) {
    for (var a = 0u; a < ncollide; a += 1u) {
        for (var b = a + 1u; b < ncollide; b += 1u) {
            let dx = bp[a].x - bp[b].x;
            let dy = bp[a].y - bp[b].y;
            let d2 = dx * dx + dy * dy;
            let dmin = body_size(a) + body_size(b);
            let cut = dmin + p.skip;
            if (d2 < cut * cut) {
                let s = contact_scale(d2, dmin);
                let fx = dx * s;
                let fy = dy * s;
                bf[a].x += fx;
                bf[a].y += fy;
                bf[b].x -= fx;
                bf[b].y -= fy;
            }
        }
    }
    for (var b = 0u; b < nb; b += 1u) {
        bv[b].x = bv[b].x * p.keep + bf[b].x * p.force_scale;
        bp[b].x = bp[b].x + bv[b].x * p.dt;
        bv[b].y = bv[b].y * p.keep + bf[b].y * p.force_scale;
        bp[b].y = bp[b].y + bv[b].y * p.dt;
    }
}

// mpe::rewards for env e: agents bp[0..n], targets tp[0..m] → reward[e·N ..].
fn rewards(e: u32) {
    let n = p.n;
    let m = p.m;
    var tmin: array<f32, 32>;
    var amin: array<f32, 32>;
    var coll: array<u32, 32>;
    var near: array<u32, 32>;
    for (var l = 0u; l < m; l += 1u) { tmin[l] = FAR; }
    for (var a = 0u; a < n; a += 1u) {
        amin[a] = FAR;
        coll[a] = 0u;
        near[a] = 0u;
    }
    for (var a = 0u; a < n; a += 1u) {
        for (var l = 0u; l < m; l += 1u) {
            let dx = tp[l].x - bp[a].x;
            let dy = tp[l].y - bp[a].y;
            let d2 = dx * dx + dy * dy;
            tmin[l] = min(tmin[l], d2);
            amin[a] = min(amin[a], d2);
        }
    }
    var dsum = 0.0;
    for (var l = 0u; l < m; l += 1u) { dsum += sqrt(tmin[l]); }
    for (var a = 0u; a < n; a += 1u) {
        for (var b = a + 1u; b < n; b += 1u) {
            let dx = bp[b].x - bp[a].x;
            let dy = bp[b].y - bp[a].y;
            let d2 = dx * dx + dy * dy;
            let cl = select(0u, 1u, d2 < p.coll2);
            let nr = select(0u, 1u, d2 < p.near2);
            coll[a] += cl;
            coll[b] += cl;
            near[a] += nr;
            near[b] += nr;
        }
    }
    for (var a = 0u; a < n; a += 1u) {
        let det = select(select(0.0, p.det2_bonus, amin[a] < p.det2_2), p.det1_bonus,
                         amin[a] < p.det1_2);
        reward[e * n + a] = p.dist_scale * (-dsum - f32(coll[a])) + det
            - p.near_penalty * f32(near[a]);
    }
}

// mpe::reset_bodies: body b at counters 2b, 2b + 1 of env_key(seed, RESET, e, episode).
fn draw_bodies(e: u32, episode: u32, nb: u32) {
    let key = vec4<u32>(p.seed, STREAM_RESET, e, episode);
    for (var b = 0u; b < nb; b += 1u) {
        bp[b] = vec2<f32>(2.0 * rng_uniform(key, 2u * b) - 1.0,
                          2.0 * rng_uniform(key, 2u * b + 1u) - 1.0);
        bv[b] = vec2<f32>(0.0, 0.0);
    }
}

// Write bodies back: agents to pos/vel, prey (nb > n) to prey_pos/prey_vel.
fn store_bodies(e: u32, nb: u32) {
    for (var b = 0u; b < p.n; b += 1u) {
        st(0u, e * p.n + b, bp[b]);
        st(p.off_vel, e * p.n + b, bv[b]);
    }
    for (var b = p.n; b < nb; b += 1u) {
        st(p.off_ppos, e * p.m + b - p.n, bp[b]);
        st(p.off_pvel, e * p.m + b - p.n, bv[b]);
    }
}

// Counters, done and auto-reset after a step, then store.
fn finish(e: u32, nb: u32) {
    var step = counters[2u * e] + 1u;
    var episode = counters[2u * e + 1u];
    let d = step >= p.episode_len;
    done[e] = select(0u, 1u, d);
    if (d) {
        step = 0u;
        episode += 1u;
        draw_bodies(e, episode, nb);
    }
    counters[2u * e] = step;
    counters[2u * e + 1u] = episode;
    store_bodies(e, nb);
}

fn load_agents(e: u32) {
    for (var a = 0u; a < p.n; a += 1u) {
        let r = e * p.n + a;
        bp[a] = ld(0u, r);
        bv[a] = ld(p.off_vel, r);
        bf[a] = vec2<f32>(clamp(actions[2u * r], -1.0, 1.0) * p.accel_a,
                          clamp(actions[2u * r + 1u], -1.0, 1.0) * p.accel_a);
    }
}

fn env_index(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

// Bodies of one env: N agents, plus M prey in Predator Prey (flags bit 1).
fn num_bodies() -> u32 {
    return p.n + select(0u, p.m, (p.flags & FLAG_PP) != 0u);
}

@compute @workgroup_size(64)
fn mpe_reset(@builtin(global_invocation_id) gid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = env_index(gid, nwg);
    if (e >= p.e) { return; }
    let nb = num_bodies();
    draw_bodies(e, 0u, nb);
    counters[2u * e] = 0u;
    counters[2u * e + 1u] = 0u;
    store_bodies(e, nb);
}

@compute @workgroup_size(64)
fn coop_nav_step(@builtin(global_invocation_id) gid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = env_index(gid, nwg);
    if (e >= p.e) { return; }
    load_agents(e);
    physics(p.n, p.n);
    for (var l = 0u; l < p.m; l += 1u) {
        tp[l] = vec2<f32>(landmarks[2u * l], landmarks[2u * l + 1u]);
    }
    rewards(e);
    finish(e, p.n);
}

@compute @workgroup_size(64)
fn coop_nav_observe(@builtin(global_invocation_id) gid: vec3<u32>,
                    @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = env_index(gid, nwg);
    if (r >= p.e * p.n) { return; }
    let n = p.n;
    let e = r / n;
    let i = r - e * n;
    let pi = ld(0u, r);
    let vi = ld(p.off_vel, r);
    let ob = r * p.o;
    obs[ob] = pi.x;
    obs[ob + 1u] = pi.y;
    obs[ob + 2u] = vi.x;
    obs[ob + 3u] = vi.y;
    for (var l = 0u; l < p.m; l += 1u) {
        obs[ob + 4u + 2u * l] = landmarks[2u * l] - pi.x;
        obs[ob + 5u + 2u * l] = landmarks[2u * l + 1u] - pi.y;
    }
    near_reset();
    for (var j = 0u; j < n; j += 1u) {
        if (j == i) { continue; }
        let pj = ld(0u, e * n + j);
        let dx = pj.x - pi.x;
        let dy = pj.y - pi.y;
        near_offer(p.obs_a, dx * dx + dy * dy, j);
    }
    let base = ob + 4u + 2u * p.m;
    for (var s = 0u; s < p.obs_a; s += 1u) {
        let pj = ld(0u, e * n + ni[s]);
        obs[base + 2u * s] = pj.x - pi.x;
        obs[base + 2u * s + 1u] = pj.y - pi.y;
    }
}

// predator_prey::prey_action for body q (a prey) against predators bp[0..n].
fn prey_action(q: u32) -> vec2<f32> {
    near_reset();
    let pq = bp[q];
    for (var a = 0u; a < p.n; a += 1u) {
        let dx = pq.x - bp[a].x;
        let dy = pq.y - bp[a].y;
        near_offer(1u, dx * dx + dy * dy, a);
    }
    let pa = bp[ni[0]];
    let dx = pq.x - pa.x;
    let dy = pq.y - pa.y;
    let sx = select(-1.0, 1.0, dx >= 0.0);
    let sy = select(-1.0, 1.0, dy >= 0.0);
    var u = select(vec2<f32>(0.0, sy), vec2<f32>(sx, 0.0), abs(dx) >= abs(dy));
    if (pq.x > p.bound) { u.x = -1.0; }
    if (pq.x < -p.bound) { u.x = 1.0; }
    if (pq.y > p.bound) { u.y = -1.0; }
    if (pq.y < -p.bound) { u.y = 1.0; }
    if (nd[0] <= p.caught2) { u = vec2<f32>(0.0, 0.0); }
    return u;
}

@compute @workgroup_size(64)
fn pp_step(@builtin(global_invocation_id) gid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = env_index(gid, nwg);
    if (e >= p.e) { return; }
    let n = p.n;
    let nb = n + p.m;
    load_agents(e);
    for (var l = 0u; l < p.m; l += 1u) {
        bp[n + l] = ld(p.off_ppos, e * p.m + l);
        bv[n + l] = ld(p.off_pvel, e * p.m + l);
    }
    for (var q = n; q < nb; q += 1u) {
        let u = prey_action(q);
        bf[q] = vec2<f32>(u.x * p.accel_b, u.y * p.accel_b);
    }
    physics(nb, select(n, nb, (p.flags & FLAG_PREY_COLLIDE) != 0u));
    for (var l = 0u; l < p.m; l += 1u) { tp[l] = bp[n + l]; }
    rewards(e);
    finish(e, nb);
}

@compute @workgroup_size(64)
fn pp_observe(@builtin(global_invocation_id) gid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = env_index(gid, nwg);
    if (r >= p.e * p.n) { return; }
    let n = p.n;
    let e = r / n;
    let i = r - e * n;
    let pi = ld(0u, r);
    let vi = ld(p.off_vel, r);
    let ob = r * p.o;
    obs[ob] = pi.x;
    obs[ob + 1u] = pi.y;
    obs[ob + 2u] = vi.x;
    obs[ob + 3u] = vi.y;
    near_reset();
    for (var l = 0u; l < p.m; l += 1u) {
        let q = ld(p.off_ppos, e * p.m + l);
        let dx = q.x - pi.x;
        let dy = q.y - pi.y;
        near_offer(p.obs_b, dx * dx + dy * dy, l);
    }
    for (var s = 0u; s < p.obs_b; s += 1u) {
        let q = ld(p.off_ppos, e * p.m + ni[s]);
        obs[ob + 4u + 2u * s] = q.x - pi.x;
        obs[ob + 5u + 2u * s] = q.y - pi.y;
    }
    near_reset();
    for (var j = 0u; j < n; j += 1u) {
        if (j == i) { continue; }
        let pj = ld(0u, e * n + j);
        let dx = pj.x - pi.x;
        let dy = pj.y - pi.y;
        near_offer(p.obs_a, dx * dx + dy * dy, j);
    }
    let base = ob + 4u + 2u * p.obs_b;
    for (var s = 0u; s < p.obs_a; s += 1u) {
        let pj = ld(0u, e * n + ni[s]);
        obs[base + 2u * s] = pj.x - pi.x;
        obs[base + 2u * s + 1u] = pj.y - pi.y;
    }
}

@compute @workgroup_size(64)
fn mpe_keep(@builtin(global_invocation_id) gid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = env_index(gid, nwg);
    if (r >= p.e * p.n) { return; }
    keep_out[r] = select(0.0, 1.0, counters[2u * (r / p.n)] != 0u);
}
