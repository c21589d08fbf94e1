// Traffic Junction (IC3Net grid world, vision 0): the WGSL twin of src/env/traffic_junction.rs,
// which documents the rules, the order of events within a step and the state layout; this file
// mirrors `step_env` and `observe_env` operation for operation (the registry prepends
// shaders/lib/rng.wgsl). E envs, N car slots, O observation size.
//
//   step     one invocation per env e: cars [6, E, N] and envs [E, S] updated, actions [E, N]
//            read, reward [E, N], done [E] and pos [E, N, 2] written (auto-reset included)
//   observe  one invocation per row b = e·N + i: obs [E, N, O] written from cars
//   keep     one invocation per row b: keep [E, N] f32 (binding 9) = 1 where a car occupies the
//            slot and has been there since the previous observe (active and τ ≠ 0), 0 for an
//            empty slot or a car that entered in the last step (TrafficJunction::keep on the CPU)
//
// tables (u32 words, host-built): cell_vocab [dim·dim] at 0, route_start [npath + 1],
// route_cells, route_norm (f32 bits) [npath], time_pen (f32 bits) [episode_len + 1], at the
// offsets in Params. Rewards are table lookups plus one add, so both backends round alike.
// Entry points share one binding list; each launcher passes a buffer for every binding.

struct Params {
    num_envs: u32,
    n: u32,            // N car slots
    plane: u32,        // words between two planes of cars
    obs_dim: u32,      // O
    episode_len: u32,
    n_entries: u32,
    routes_per_entry: u32,
    dim: u32,
    car_ch: u32,       // obs channel of the car count: 2 + BASE + 2
    first_env: u32,    // global index of env 0 (RNG key)
    seed: u32,
    stream_step: u32,  // env::stream::STEP
    ctr_per_step: u32, // env::CTR_PER_STEP
    p_arrive: f32,
    crash_penalty: f32,
    off_route_start: u32,
    off_route_cells: u32,
    off_route_norm: u32,
    off_time_pen: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> tables: array<u32>;
@group(0) @binding(2) var<storage, read> actions: array<u32>;
@group(0) @binding(3) var<storage, read_write> cars: array<u32>;
@group(0) @binding(4) var<storage, read_write> envs: array<u32>;
@group(0) @binding(5) var<storage, read_write> reward: array<f32>;
@group(0) @binding(6) var<storage, read_write> done: array<u32>;
@group(0) @binding(7) var<storage, read_write> pos: array<f32>;
@group(0) @binding(8) var<storage, read_write> obs: array<f32>;
@group(0) @binding(9) var<storage, read_write> keep_out: array<f32>;

const WG: u32 = 64u;

// Car fields (planes of cars), as traffic_junction::car.
const ACTIVE: u32 = 0u;
const CELL: u32 = 1u;
const ROUTE: u32 = 2u;
const PROGRESS: u32 = 3u;
const TAU: u32 = 4u;
const LAST_ACT: u32 = 5u;

// Env fields (columns of envs [E, S]), as traffic_junction::env_field.
const F_STEP: u32 = 0u;
const F_EPISODE: u32 = 1u;
const F_COLLIDED: u32 = 2u;
const F_EP_COLLISIONS: u32 = 3u;
const F_EPISODES: u32 = 4u;
const F_SUCCESSES: u32 = 5u;
const F_COLLISIONS: u32 = 6u;
const F_ARRIVALS: u32 = 7u;
const F_COMPLETIONS: u32 = 8u;
const S: u32 = 9u;

fn ci(field: u32, row: u32) -> u32 {
    return field * p.plane + row;
}

fn clear_car(row: u32) {
    cars[ci(ACTIVE, row)] = 0u;
    cars[ci(CELL, row)] = 0u;
    cars[ci(ROUTE, row)] = 0u;
    cars[ci(PROGRESS, row)] = 0u;
    cars[ci(TAU, row)] = 0u;
    cars[ci(LAST_ACT, row)] = 0u;
}

// A draw in [0, m) from 32 random bits: ((bits >> 8) · m) >> 24 (exact for m ≤ 256).
fn pick(bits: u32, m: u32) -> u32 {
    return ((bits >> 8u) * m) >> 24u;
}

// One env's step (traffic_junction::step_env): move/leave, arrive, collide/reward, episode end.
@compute @workgroup_size(64)
fn step(@builtin(global_invocation_id) gid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * WG;
    if (e >= p.num_envs) { return; }
    let n = p.n;
    let row0 = e * n;
    let eb = e * S;
    let t = envs[eb + F_STEP];
    let key = vec4<u32>(p.seed, p.stream_step, p.first_env + e, envs[eb + F_EPISODE]);

    // 1. Move (and leave at the end of the route).
    var count = 0u;
    for (var i = 0u; i < n; i++) {
        let row = row0 + i;
        if (cars[ci(ACTIVE, row)] == 0u) { continue; }
        cars[ci(TAU, row)] += 1u;
        if (actions[row] != 0u) {
            cars[ci(LAST_ACT, row)] = 1u;
        } else {
            let r = cars[ci(ROUTE, row)];
            let start = tables[p.off_route_start + r];
            let end = tables[p.off_route_start + r + 1u];
            let pr = cars[ci(PROGRESS, row)] + 1u;
            if (start + pr == end) {
                clear_car(row);
                envs[eb + F_COMPLETIONS] += 1u;
                continue;
            }
            cars[ci(PROGRESS, row)] = pr;
            cars[ci(CELL, row)] = tables[p.off_route_cells + start + pr];
            cars[ci(LAST_ACT, row)] = 0u;
        }
        count += 1u;
    }

    // 2. Arrive.
    let ctr0 = t * p.ctr_per_step;
    let rpe = p.routes_per_entry;
    for (var k = 0u; k < p.n_entries; k++) {
        if (count >= n) { break; }
        let ctr = ctr0 + 3u * k;
        if (rng_uniform(key, ctr) >= p.p_arrive) { continue; }
        var j = pick(rng_u32(key, ctr + 1u), n - count);
        let route = k * rpe + pick(rng_u32(key, ctr + 2u), rpe);
        for (var i = 0u; i < n; i++) {
            let row = row0 + i;
            if (cars[ci(ACTIVE, row)] == 0u) {
                if (j == 0u) {
                    cars[ci(ACTIVE, row)] = 1u;
                    cars[ci(CELL, row)] =
                        tables[p.off_route_cells + tables[p.off_route_start + route]];
                    cars[ci(ROUTE, row)] = route;
                    cars[ci(PROGRESS, row)] = 0u;
                    cars[ci(TAU, row)] = 0u;
                    cars[ci(LAST_ACT, row)] = 0u;
                    break;
                }
                j -= 1u;
            }
        }
        count += 1u;
        envs[eb + F_ARRIVALS] += 1u;
    }

    // 3. Collide and reward; positions.
    for (var i = 0u; i < n; i++) {
        let row = row0 + i;
        if (cars[ci(ACTIVE, row)] == 0u) {
            reward[row] = 0.0;
            pos[2u * row] = 0.0;
            pos[2u * row + 1u] = 0.0;
            continue;
        }
        let cell = cars[ci(CELL, row)];
        var hit = false;
        for (var j = 0u; j < n; j++) {
            let other = row0 + j;
            if (j != i && cars[ci(ACTIVE, other)] != 0u && cars[ci(CELL, other)] == cell) {
                hit = true;
                break;
            }
        }
        var r = bitcast<f32>(tables[p.off_time_pen + cars[ci(TAU, row)]]);
        if (hit) {
            r += p.crash_penalty;
            envs[eb + F_COLLIDED] = 1u;
            envs[eb + F_EP_COLLISIONS] += 1u;
        }
        reward[row] = r;
        pos[2u * row] = f32(cell / p.dim);
        pos[2u * row + 1u] = f32(cell % p.dim);
    }

    // 4. Episode end and auto-reset.
    envs[eb + F_STEP] = t + 1u;
    if (t + 1u == p.episode_len) {
        done[e] = 1u;
        envs[eb + F_EPISODES] += 1u;
        envs[eb + F_SUCCESSES] += 1u - envs[eb + F_COLLIDED];
        envs[eb + F_COLLISIONS] += envs[eb + F_EP_COLLISIONS];
        envs[eb + F_STEP] = 0u;
        envs[eb + F_EPISODE] += 1u;
        envs[eb + F_COLLIDED] = 0u;
        envs[eb + F_EP_COLLISIONS] = 0u;
        for (var i = 0u; i < n; i++) {
            clear_car(row0 + i);
            pos[2u * (row0 + i)] = 0.0;
            pos[2u * (row0 + i) + 1u] = 0.0;
        }
    } else {
        done[e] = 0u;
    }
}

// One row's observation (traffic_junction::observe_env): [last_act, route id / (npath − 1),
// one-hot of the cell's class, car count at car_ch]; all zeros for an empty slot.
@compute @workgroup_size(64)
fn observe(@builtin(global_invocation_id) gid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * WG;
    if (row >= p.num_envs * p.n) { return; }
    let o0 = row * p.obs_dim;
    for (var k = 0u; k < p.obs_dim; k++) {
        obs[o0 + k] = 0.0;
    }
    if (cars[ci(ACTIVE, row)] == 0u) { return; }
    let row0 = (row / p.n) * p.n;
    let here = cars[ci(CELL, row)];
    var count = 0u;
    for (var j = 0u; j < p.n; j++) {
        let other = row0 + j;
        if (cars[ci(ACTIVE, other)] != 0u && cars[ci(CELL, other)] == here) {
            count += 1u;
        }
    }
    obs[o0] = f32(cars[ci(LAST_ACT, row)]);
    obs[o0 + 1u] = bitcast<f32>(tables[p.off_route_norm + cars[ci(ROUTE, row)]]);
    obs[o0 + 2u + tables[here]] = 1.0;
    obs[o0 + p.car_ch] = f32(count);
}

@compute @workgroup_size(64)
fn keep(@builtin(global_invocation_id) gid: vec3<u32>,
        @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = gid.x + gid.y * nwg.x * WG;
    if (row >= p.num_envs * p.n) { return; }
    let here = cars[ci(ACTIVE, row)] != 0u && cars[ci(TAU, row)] != 0u;
    keep_out[row] = select(0.0, 1.0, here);
}
