//! Traffic Junction (IC3Net's grid world, vision 0; DESIGN §6), E envs stepped at once: the
//! struct-of-arrays state, the native CPU step (rayon over chunks of envs) and the observation.
//! The WGSL twin is `shaders/env_tj.wgsl` (launchers in [`crate::gpu::env_tj`]); both give the
//! same episodes bit for bit (the state is integers; rewards and observations come from the same
//! host-computed tables by exact operations).
//!
//! # Shapes and layout
//! E envs (`num_envs`), N car slots (`max_cars`), O observation size, B = E·N rows.
//! - `cars` u32 [6, E, N]: one plane per field of [`car`], planes `plane_stride(E, N)` words
//!   apart (E·N rounded up to 64, so each plane is a bindable GPU view); plane 0 is `active`.
//! - `envs` u32 [E, S]: per-env fields of [`env_field`].
//! - `pos` f32 [E, N, 2]: (row, col) of each car's cell, (0, 0) for an empty slot (IC3Net parks
//!   dead cars there too; the graph uses `active`).
//!
//! An empty slot has every field 0. A car's `cell` is `row · dim + col`; `route` is IC3Net's
//! route id (entry · routes_per_entry + index, see [`layout`]); `progress` its index along the
//! route; `tau` the steps since it entered (IC3Net `wait`); `last_act` 0 gas / 1 brake.
//!
//! # One step (IC3Net's order: `_take_action` for every car, `_add_cars`, `_get_obs`,
//! `_get_reward`)
//! 1. **Move.** Every active car: τ += 1; brake (action ≠ 0): stays, `last_act` = 1; gas (0):
//!    `progress` += 1; past the route's last cell it **leaves** (its slot is emptied and can be
//!    reused by an arrival in this same step; `completions` += 1; its reward this step is 0),
//!    else it moves to the next route cell, `last_act` = 0. Actions of empty slots are ignored.
//! 2. **Arrive.** For each entry point k in order, while fewer than N cars are active: with
//!    probability `p_arrive` a car enters at the entry cell on a route uniform among the entry's,
//!    in a free slot uniform among the free ones (progress 0, τ 0, last_act 0).
//! 3. **Collide and reward.** A car **collides** when another active car is in its cell
//!    (newly arrived cars included: a car waiting on an entry cell is hit by an arrival there,
//!    as in IC3Net). Reward of an active car: `time_penalty · τ` plus `crash_penalty` if it
//!    collides; empty slots (and cars that left in this step) get 0. Any collision marks the
//!    episode failed; `ep_collisions` counts colliding cars (car-steps).
//! 4. **Episode end.** The step counter advances; at `episode_len`, `done` = 1, the episode's
//!    statistics are added to the env's totals (episodes, successes = episodes without a
//!    collision, collisions), and the env resets itself: no cars, step 0, next episode number.
//!    Otherwise `done` = 0. The next [`TrafficJunction::observe`] sees the new state (a fresh
//!    episode starts empty, as IC3Net's `reset`).
//!
//! Randomness: step t of episode `ep` of env e uses the key
//! `env_key(seed, stream::STEP, e, ep)` at counters `t · CTR_PER_STEP + 3k + {0, 1, 2}` for entry k:
//! the arrival uniform (`u < p_arrive`), the free-slot draw and the route draw. A draw in [0, m)
//! is `((bits >> 8) · m) >> 24` (exact in u32 for m ≤ 255). Counters are fixed whether or not a
//! draw is used, so episodes do not depend on the backend, the thread count or E.
//!
//! # Observation (IC3Net `vocab_type = bool`, vision 0), O = 2 + BASE + 3
//! Per car: `o[0]` last action / (2 − 1); `o[1]` route id / (npath − 1); `o[2 + v]` = 1 for the
//! class v of its cell (its road number); `o[2 + BASE + 2]` = the number of cars in its cell, itself
//! included (IC3Net's CAR_CLASS channel). All zeros for an empty slot. Medium 6×6: BASE = 24,
//! O = 29; hard 9×9: BASE = 72, O = 77 (DESIGN §6).
//!
//! # Where this differs from IC3Net (`ic3net_envs/traffic_junction_env.py`)
//! - Sizes follow DESIGN §6 (medium 6×6, 60 steps; hard 9×9, 80 steps, the smallest hard grid
//!   IC3Net accepts). IC3Net's published runs use medium dim 14 with 40 steps and hard dim 18
//!   with 80 steps; `dim` is a config key and the routes match IC3Net's for those sides too
//!   (medium O = 61, hard O = 149 there).
//! - `crash_penalty` defaults to −20 (DESIGN) instead of −10.
//! - `p_arrive` is fixed per run (IC3Net ramps `add_rate` between `add_rate_min` and
//!   `add_rate_max` over epochs); a trainer can change it with `set_p_arrive`.
//! - An arrival happens when the uniform is `< p_arrive` (IC3Net: `<=`; on the 2^-24 grid the
//!   probabilities agree to 2^-24, and p = 0 means no car at all).
//! - A new car starts with last action 0 (gas). IC3Net leaves the slot's previous car's last
//!   action in place on arrival (its reset value is 0, "GAS when awake").
//! - An empty slot keeps no route id or progress (all fields 0); IC3Net keeps stale values
//!   there but zeroes the observation and masks the reward, so nothing observable changes.
//! - Any action other than 0 brakes (IC3Net checks `action <= naction`, so a 2 would slip
//!   through and neither move nor set the last action).

pub mod config;
pub mod layout;
pub mod planner;

pub use config::{TjConfig, TjKind};
pub use layout::TjLayout;

use super::{env_key, stream, CTR_PER_STEP};
use crate::cpu::rng::{rng_u32, rng_uniform};
use rayon::prelude::*;

/// Per-car fields: planes of [`TjState::cars`], each [E, N].
pub mod car {
    /// 1 while a car occupies the slot.
    pub const ACTIVE: usize = 0;
    /// Cell index row · dim + col (0 when empty).
    pub const CELL: usize = 1;
    /// Route id (entry · routes_per_entry + index).
    pub const ROUTE: usize = 2;
    /// Index of the current cell along the route.
    pub const PROGRESS: usize = 3;
    /// Steps since the car entered (IC3Net `wait`).
    pub const TAU: usize = 4;
    /// Last action: 0 gas, 1 brake.
    pub const LAST_ACT: usize = 5;
    /// Number of per-car fields.
    pub const FIELDS: usize = 6;
}

/// Per-env fields: columns of [`TjState::envs`] [E, S].
pub mod env_field {
    /// Step within the episode (0 right after a reset).
    pub const STEP: usize = 0;
    /// Episode number of this env (part of the RNG key).
    pub const EPISODE: usize = 1;
    /// 1 once a collision happened in this episode.
    pub const COLLIDED: usize = 2;
    /// Colliding car-steps in this episode.
    pub const EP_COLLISIONS: usize = 3;
    /// Finished episodes (total since construction).
    pub const EPISODES: usize = 4;
    /// Finished episodes without a collision.
    pub const SUCCESSES: usize = 5;
    /// Colliding car-steps summed over finished episodes.
    pub const COLLISIONS: usize = 6;
    /// Cars that entered (every step so far, the current episode included).
    pub const ARRIVALS: usize = 7;
    /// Cars that completed their route and left (every step so far).
    pub const COMPLETIONS: usize = 8;
    /// Number of per-env fields S.
    pub const FIELDS: usize = 9;
}

/// Words between two planes of `cars` for E envs of N slots: E·N rounded up to 64 (256 bytes).
pub fn plane_stride(num_envs: usize, n: usize) -> usize {
    (num_envs * n).next_multiple_of(64)
}

/// The whole mutable state of E envs, in the layout both backends share.
#[derive(Clone, Debug, PartialEq)]
pub struct TjState {
    /// u32 [6, E, N] (planes `plane_stride` apart; see [`car`]).
    pub cars: Vec<u32>,
    /// u32 [E, S] (see [`env_field`]).
    pub envs: Vec<u32>,
    /// f32 [E, N, 2]: (row, col) of each car, (0, 0) for an empty slot.
    pub pos: Vec<f32>,
}

/// Episode statistics summed over envs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TjStats {
    /// Finished episodes.
    pub episodes: u64,
    /// Finished episodes without any collision (success, DESIGN §6).
    pub successes: u64,
    /// Colliding car-steps in finished episodes (each cost `crash_penalty`).
    pub collisions: u64,
    /// Cars that entered.
    pub arrivals: u64,
    /// Cars that completed their route.
    pub completions: u64,
    /// Steps of the finished episodes (episodes · episode_len: episodes have a fixed length).
    pub steps: u64,
}

impl TjStats {
    /// Sum the per-env totals of an `envs` array [E, S].
    pub fn from_envs(envs: &[u32], episode_len: u32) -> TjStats {
        let mut s = TjStats::default();
        for ev in envs.chunks_exact(env_field::FIELDS) {
            s.episodes += ev[env_field::EPISODES] as u64;
            s.successes += ev[env_field::SUCCESSES] as u64;
            s.collisions += ev[env_field::COLLISIONS] as u64;
            s.arrivals += ev[env_field::ARRIVALS] as u64;
            s.completions += ev[env_field::COMPLETIONS] as u64;
        }
        s.steps = s.episodes * episode_len as u64;
        s
    }

    /// Fraction of finished episodes without a collision (0 when none finished).
    pub fn success_rate(&self) -> f64 {
        if self.episodes == 0 {
            0.0
        } else {
            self.successes as f64 / self.episodes as f64
        }
    }
}

/// `((bits >> 8) · m) >> 24`: a draw in [0, m) from 32 random bits, exact for m ≤ 256.
#[inline]
pub fn pick(bits: u32, m: u32) -> u32 {
    ((bits >> 8) * m) >> 24
}

/// Reward table for τ = 0..=episode_len: `time_penalty · τ` in f32 (+0 at τ = 0). Both backends
/// look rewards up here, so no product is formed on the device (no fused multiply-add).
pub fn time_penalty_table(cfg: &TjConfig) -> Vec<f32> {
    (0..=cfg.episode_len)
        .map(|t| {
            if t == 0 {
                0.0
            } else {
                cfg.time_penalty * t as f32
            }
        })
        .collect()
}

/// Envs per rayon task.
const ENV_CHUNK: usize = 64;

/// E Traffic Junction envs on the CPU.
pub struct TrafficJunction {
    cfg: TjConfig,
    layout: TjLayout,
    time_pen: Vec<f32>,
    num_envs: usize,
    first_env: u32,
    seed: u32,
    state: TjState,
}

/// What one env's step reads (shared by every env of the batch).
struct Ctx<'a> {
    layout: &'a TjLayout,
    time_pen: &'a [f32],
    n: usize,
    episode_len: u32,
    p_arrive: f32,
    crash_penalty: f32,
    seed: u32,
}

/// One env's car fields, each [N].
struct Cars<'a> {
    active: &'a mut [u32],
    cell: &'a mut [u32],
    route: &'a mut [u32],
    progress: &'a mut [u32],
    tau: &'a mut [u32],
    last_act: &'a mut [u32],
}

impl Cars<'_> {
    fn clear(&mut self, i: usize) {
        self.active[i] = 0;
        self.cell[i] = 0;
        self.route[i] = 0;
        self.progress[i] = 0;
        self.tau[i] = 0;
        self.last_act[i] = 0;
    }
}

/// Step one env (global index `e`): cars and `ev` [S] updated, `act` [N] read, `rew` [N],
/// `pos` [N, 2] and `done` written. The order of events is in the module docs. Index loops on
/// purpose: this is the reference the WGSL `step` mirrors line for line.
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn step_env(
    ctx: &Ctx,
    e: u32,
    c: &mut Cars,
    ev: &mut [u32],
    act: &[u32],
    rew: &mut [f32],
    pos: &mut [f32],
    done: &mut u32,
) {
    use env_field as f;
    let n = ctx.n;
    let lay = ctx.layout;
    let t = ev[f::STEP];
    let key = env_key(ctx.seed, stream::STEP, e, ev[f::EPISODE]);

    // 1. Move (and leave at the end of the route).
    let mut count = 0u32;
    for i in 0..n {
        if c.active[i] == 0 {
            continue;
        }
        c.tau[i] += 1;
        if act[i] != 0 {
            c.last_act[i] = 1;
        } else {
            let r = c.route[i] as usize;
            let (start, end) = (lay.route_start[r], lay.route_start[r + 1]);
            let p = c.progress[i] + 1;
            if start + p == end {
                c.clear(i);
                ev[f::COMPLETIONS] += 1;
                continue;
            }
            c.progress[i] = p;
            c.cell[i] = lay.route_cells[(start + p) as usize];
            c.last_act[i] = 0;
        }
        count += 1;
    }

    // 2. Arrive.
    let ctr0 = t * CTR_PER_STEP;
    for k in 0..lay.n_entries {
        if count as usize >= n {
            break;
        }
        let ctr = ctr0 + 3 * k;
        if rng_uniform(key, ctr) >= ctx.p_arrive {
            continue;
        }
        let mut j = pick(rng_u32(key, ctr + 1), n as u32 - count);
        let route = k * lay.routes_per_entry + pick(rng_u32(key, ctr + 2), lay.routes_per_entry);
        for i in 0..n {
            if c.active[i] == 0 {
                if j == 0 {
                    c.active[i] = 1;
                    c.cell[i] = lay.route_cells[lay.route_start[route as usize] as usize];
                    c.route[i] = route;
                    c.progress[i] = 0;
                    c.tau[i] = 0;
                    c.last_act[i] = 0;
                    break;
                }
                j -= 1;
            }
        }
        count += 1;
        ev[f::ARRIVALS] += 1;
    }

    // 3. Collide and reward; positions.
    let dim = lay.dim;
    for i in 0..n {
        if c.active[i] == 0 {
            rew[i] = 0.0;
            pos[2 * i] = 0.0;
            pos[2 * i + 1] = 0.0;
            continue;
        }
        let cell = c.cell[i];
        let hit = (0..n).any(|j| j != i && c.active[j] != 0 && c.cell[j] == cell);
        let mut r = ctx.time_pen[c.tau[i] as usize];
        if hit {
            r += ctx.crash_penalty;
            ev[f::COLLIDED] = 1;
            ev[f::EP_COLLISIONS] += 1;
        }
        rew[i] = r;
        pos[2 * i] = (cell / dim) as f32;
        pos[2 * i + 1] = (cell % dim) as f32;
    }

    // 4. Episode end and auto-reset.
    ev[f::STEP] = t + 1;
    if t + 1 == ctx.episode_len {
        *done = 1;
        ev[f::EPISODES] += 1;
        ev[f::SUCCESSES] += 1 - ev[f::COLLIDED];
        ev[f::COLLISIONS] += ev[f::EP_COLLISIONS];
        ev[f::STEP] = 0;
        ev[f::EPISODE] += 1;
        ev[f::COLLIDED] = 0;
        ev[f::EP_COLLISIONS] = 0;
        for i in 0..n {
            c.clear(i);
        }
        pos.fill(0.0);
    } else {
        *done = 0;
    }
}

/// Write one env's observation `obs` [N, O] from its car fields (each [N]).
fn observe_env(lay: &TjLayout, o_dim: usize, c: [&[u32]; 4], obs: &mut [f32]) {
    let [active, cell, route, last_act] = c;
    obs.fill(0.0);
    let car_ch = 2 + lay.car_class() as usize;
    for (i, o) in obs.chunks_exact_mut(o_dim).enumerate() {
        if active[i] == 0 {
            continue;
        }
        let here = cell[i];
        let count = (0..active.len())
            .filter(|&j| active[j] != 0 && cell[j] == here)
            .count();
        o[0] = last_act[i] as f32;
        o[1] = lay.route_norm[route[i] as usize];
        o[2 + lay.cell_vocab[here as usize] as usize] = 1.0;
        o[car_ch] = count as f32;
    }
}

impl TrafficJunction {
    /// E = `num_envs` envs (global indices 0..E), all at the start of episode 0.
    pub fn new(cfg: &TjConfig, num_envs: usize, seed: u32) -> TrafficJunction {
        Self::with_first_env(cfg, 0, num_envs, seed)
    }

    /// E envs with global indices `first_env..first_env + E` (the index is part of the RNG key,
    /// so a batch can be split into pieces that together step exactly like the whole).
    pub fn with_first_env(
        cfg: &TjConfig,
        first_env: u32,
        num_envs: usize,
        seed: u32,
    ) -> TrafficJunction {
        cfg.validate()
            .expect("TrafficJunction::new: invalid config");
        let n = cfg.max_cars as usize;
        let layout = TjLayout::new(cfg.kind, cfg.dim);
        TrafficJunction {
            time_pen: time_penalty_table(cfg),
            cfg: cfg.clone(),
            layout,
            num_envs,
            first_env,
            seed,
            state: TjState {
                cars: vec![0; car::FIELDS * plane_stride(num_envs, n)],
                envs: vec![0; num_envs * env_field::FIELDS],
                pos: vec![0.0; num_envs * n * 2],
            },
        }
    }

    pub fn config(&self) -> &TjConfig {
        &self.cfg
    }
    pub fn layout(&self) -> &TjLayout {
        &self.layout
    }
    /// E.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }
    /// N (car slots per env).
    pub fn num_agents(&self) -> usize {
        self.cfg.max_cars as usize
    }
    /// O.
    pub fn obs_dim(&self) -> usize {
        self.layout.obs_dim() as usize
    }
    pub fn first_env(&self) -> u32 {
        self.first_env
    }
    pub fn seed(&self) -> u32 {
        self.seed
    }
    /// Change the arrival probability (e.g. a curriculum); takes effect from the next step.
    pub fn set_p_arrive(&mut self, p: f32) -> anyhow::Result<()> {
        anyhow::ensure!(
            (0.0..=1.0).contains(&p),
            "set_p_arrive: p = {p} not in [0, 1]"
        );
        self.cfg.p_arrive = p;
        Ok(())
    }

    /// The whole state (for tests, dumps and checkpoints).
    pub fn state(&self) -> &TjState {
        &self.state
    }
    /// Mutable state (tests set up hand-worked cases; keep empty slots all zero).
    pub fn state_mut(&mut self) -> &mut TjState {
        &mut self.state
    }

    fn plane(&self, field: usize) -> &[u32] {
        let s = plane_stride(self.num_envs, self.num_agents());
        &self.state.cars[field * s..field * s + self.num_envs * self.num_agents()]
    }
    /// active [E, N] u32.
    pub fn active(&self) -> &[u32] {
        self.plane(car::ACTIVE)
    }
    /// cell [E, N] u32 (row · dim + col).
    pub fn cell(&self) -> &[u32] {
        self.plane(car::CELL)
    }
    /// route [E, N] u32 (route id; 0 for empty slots).
    pub fn route(&self) -> &[u32] {
        self.plane(car::ROUTE)
    }
    /// pos [E, N, 2] f32: (row, col) cell coordinates, (0, 0) for empty slots.
    pub fn pos(&self) -> &[f32] {
        &self.state.pos
    }
    /// Episode statistics summed over the envs.
    pub fn stats(&self) -> TjStats {
        TjStats::from_envs(&self.state.envs, self.cfg.episode_len)
    }

    /// obs [E, N, O] (written) from the current state.
    pub fn observe(&self, obs: &mut [f32]) {
        let (n, o) = (self.num_agents(), self.obs_dim());
        assert_eq!(
            obs.len(),
            self.num_envs * n * o,
            "TrafficJunction::observe: obs must be [E, N, O]"
        );
        let lay = &self.layout;
        let (a, c, r, l) = (
            self.plane(car::ACTIVE),
            self.plane(car::CELL),
            self.plane(car::ROUTE),
            self.plane(car::LAST_ACT),
        );
        let cn = ENV_CHUNK * n;
        (
            obs.par_chunks_mut(cn * o),
            a.par_chunks(cn),
            c.par_chunks(cn),
            r.par_chunks(cn),
            l.par_chunks(cn),
        )
            .into_par_iter()
            .for_each(|(ob, a, c, r, l)| {
                for (k, ob) in ob.chunks_exact_mut(n * o).enumerate() {
                    let s = k * n..(k + 1) * n;
                    observe_env(
                        lay,
                        o,
                        [&a[s.clone()], &c[s.clone()], &r[s.clone()], &l[s]],
                        ob,
                    );
                }
            });
    }

    /// keep [E, N] f32 (written): 1 where a car occupies the slot and was there at the previous
    /// observe (active and τ ≠ 0: a car that entered in the last step has τ = 0), else 0 (empty
    /// slots, new cars, and every slot of a fresh episode). Mirrors `keep` in env_tj.wgsl.
    pub fn keep(&self, keep: &mut [f32]) {
        assert_eq!(
            keep.len(),
            self.num_envs * self.num_agents(),
            "TrafficJunction::keep: keep must be [E, N]"
        );
        let (a, t) = (self.plane(car::ACTIVE), self.plane(car::TAU));
        for ((k, &a), &t) in keep.iter_mut().zip(a).zip(t) {
            *k = if a != 0 && t != 0 { 1.0 } else { 0.0 };
        }
    }

    /// One step of every env: `actions` [E, N] read (0 gas, else brake; ignored for empty
    /// slots), `reward` [E, N] and `done` `[E]` written; envs whose episode ended have reset.
    pub fn step(&mut self, actions: &[u32], reward: &mut [f32], done: &mut [u32]) {
        let (e_n, n) = (self.num_envs, self.num_agents());
        assert_eq!(
            actions.len(),
            e_n * n,
            "TrafficJunction::step: actions [E, N]"
        );
        assert_eq!(
            reward.len(),
            e_n * n,
            "TrafficJunction::step: reward [E, N]"
        );
        assert_eq!(done.len(), e_n, "TrafficJunction::step: done [E]");
        let ctx = Ctx {
            layout: &self.layout,
            time_pen: &self.time_pen,
            n,
            episode_len: self.cfg.episode_len,
            p_arrive: self.cfg.p_arrive,
            crash_penalty: self.cfg.crash_penalty,
            seed: self.seed,
        };
        let stride = plane_stride(e_n, n);
        let len = e_n * n;
        let (p0, rest) = self.state.cars.split_at_mut(stride);
        let (p1, rest) = rest.split_at_mut(stride);
        let (p2, rest) = rest.split_at_mut(stride);
        let (p3, rest) = rest.split_at_mut(stride);
        let (p4, p5) = rest.split_at_mut(stride);
        let cn = ENV_CHUNK * n;
        let first = self.first_env;
        let planes = (
            p0[..len].par_chunks_mut(cn),
            p1[..len].par_chunks_mut(cn),
            p2[..len].par_chunks_mut(cn),
            p3[..len].par_chunks_mut(cn),
            p4[..len].par_chunks_mut(cn),
            p5[..len].par_chunks_mut(cn),
        );
        let io = (
            self.state
                .envs
                .par_chunks_mut(ENV_CHUNK * env_field::FIELDS),
            actions.par_chunks(cn),
            reward.par_chunks_mut(cn),
            done.par_chunks_mut(ENV_CHUNK),
            self.state.pos.par_chunks_mut(2 * cn),
        );
        (planes.into_par_iter(), io.into_par_iter())
            .into_par_iter()
            .enumerate()
            .for_each(
                |(chunk, ((p0, p1, p2, p3, p4, p5), (ev, act, rew, dn, pos)))| {
                    for k in 0..dn.len() {
                        let s = k * n..(k + 1) * n;
                        let mut cars = Cars {
                            active: &mut p0[s.clone()],
                            cell: &mut p1[s.clone()],
                            route: &mut p2[s.clone()],
                            progress: &mut p3[s.clone()],
                            tau: &mut p4[s.clone()],
                            last_act: &mut p5[s.clone()],
                        };
                        let e = first + (chunk * ENV_CHUNK + k) as u32;
                        step_env(
                            &ctx,
                            e,
                            &mut cars,
                            &mut ev[k * env_field::FIELDS..(k + 1) * env_field::FIELDS],
                            &act[s.clone()],
                            &mut rew[s.clone()],
                            &mut pos[2 * k * n..2 * (k + 1) * n],
                            &mut dn[k],
                        );
                    }
                },
            );
    }
}
