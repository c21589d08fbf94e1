//! Predator Prey (DESIGN §6): N predators (the learning agents) chase M faster prey driven by a
//! fixed bot, E envs stepped at once on the CPU (both cores). The WGSL twin is the `pp_*` entry
//! points of `shaders/env_mpe.wgsl` (`gpu::env_mpe::GpuPredatorPrey`). Physics, reward and
//! nearest-k rules: [`super::mpe`] (the reward's targets are the prey).
//!
//! State (struct of arrays): `pos [E, N, 2]`, `vel [E, N, 2]` (predators), `prey_pos [E, M, 2]`,
//! `prey_vel [E, M, 2]`, `step [E]`, `episode [E]`.
//!
//! Prey bot (from the state before the step; per prey q, nearest predator a by squared distance,
//! ties to the lower index, δ = p_q − p_a):
//! 1. flee along the dominant axis: u = (sign δx, 0) if |δx| ≥ |δy| else (0, sign δy)
//!    (sign 0 = +1);
//! 2. on each axis, beyond ±prey_bound the component is replaced by a push inward (∓1);
//! 3. caught (δ² ≤ (predator_size + prey_size)²): u = 0.
//!
//! The prey's force is u·prey_accel. Bodies are the N predators then the M prey; predators
//! collide with each other, and with `prey_collide` (default, as in MPE's simple_tag) prey collide
//! with predators and with each other too.
//!
//! Observation of predator i (O = 4 + 2·obs_prey + 2·obs_predators = 16 by default):
//! `[p_i (2), v_i (2), q − p_i for the obs_prey closest prey q, p_j − p_i for the obs_predators
//! closest other predators j]`, nearest first.
//!
//! Episodes: reset draws predators then prey uniform in [−1, 1)² (velocities 0) from
//! `env_key(seed, RESET, env, episode)` (body b at counters 2b, 2b + 1); auto-reset as in CN.

use anyhow::Result;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::mpe::{self, *};

/// `[env]` keys of Predator Prey (`kind = "predator_prey"`). Defaults are DESIGN §6's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PredatorPreyConfig {
    /// N, predators per env (the agents; 2..=32). 10.
    pub predators: usize,
    /// M, prey per env (1..=32). 10.
    pub prey: usize,
    /// Predator radius. 0.04.
    pub predator_size: f32,
    /// Prey radius. 0.05.
    pub prey_size: f32,
    /// Predator action scale: force = clip(a, −1, 1)·accel. 5.
    pub accel: f32,
    /// Prey bot force scale (prey are faster). 7.
    pub prey_accel: f32,
    /// Prey beyond ±prey_bound on an axis are pushed back inward. 0.8.
    pub prey_bound: f32,
    /// Prey take part in contact forces (with predators and each other). true.
    pub prey_collide: bool,
    /// Steps per episode. 50.
    pub episode_len: u32,
    /// Closest prey in the observation (1..=min(8, prey)); the paper's text says 2, DESIGN 3. 3.
    pub obs_prey: usize,
    /// Closest other predators in the observation (1..=min(8, predators − 1)). 3.
    pub obs_predators: usize,
    /// Communication range L: 1.0; the paper sweeps 0.3, 0.5, 1.0, 1.5; 0 = nobody,
    /// inf = everybody.
    pub comm_range: f32,
    /// Physics time step. 0.1.
    pub dt: f32,
    /// Velocity damping per step. 0.25.
    pub damping: f32,
    /// Contact force scale. 100.
    pub contact_force: f32,
    /// Contact softness k. 1e-3.
    pub contact_margin: f32,
    /// Body mass (predators and prey). 1.
    pub mass: f32,
    /// Scale of the shared prey-distance term and of collisions in the reward. 0.01.
    pub dist_scale: f32,
    /// Radius of the crowding penalty (other predators). 0.5.
    pub near_range: f32,
    /// Penalty per other predator closer than near_range. 0.25.
    pub near_penalty: f32,
    /// Detection radius for the full bonus (nearest prey). 0.1.
    pub detect_near: f32,
    /// Bonus when the nearest prey is closer than detect_near. 1.0.
    pub detect_near_bonus: f32,
    /// Detection radius for the half bonus (≥ detect_near). 0.2.
    pub detect_far: f32,
    /// Bonus when the nearest prey is closer than detect_far (and not detect_near). 0.5.
    pub detect_far_bonus: f32,
}

impl Default for PredatorPreyConfig {
    fn default() -> Self {
        PredatorPreyConfig {
            predators: 10,
            prey: 10,
            predator_size: 0.04,
            prey_size: 0.05,
            accel: 5.0,
            prey_accel: 7.0,
            prey_bound: 0.8,
            prey_collide: true,
            episode_len: 50,
            obs_prey: 3,
            obs_predators: 3,
            comm_range: 1.0,
            dt: 0.1,
            damping: 0.25,
            contact_force: 100.0,
            contact_margin: 1e-3,
            mass: 1.0,
            dist_scale: 0.01,
            near_range: 0.5,
            near_penalty: 0.25,
            detect_near: 0.1,
            detect_near_bonus: 1.0,
            detect_far: 0.2,
            detect_far_bonus: 0.5,
        }
    }
}

impl PredatorPreyConfig {
    /// Parse and validate an `[env]` table with `kind = "predator_prey"`; unknown keys and
    /// out-of-range values are errors naming the key.
    pub fn from_toml_table(table: &toml::Table) -> Result<Self> {
        let c: Self = mpe::from_table(table, "predator_prey")?;
        c.validate()?;
        Ok(c)
    }

    /// Range checks (errors name the key).
    pub fn validate(&self) -> Result<()> {
        check(
            "predators",
            self.predators,
            (2..=MAX_N).contains(&self.predators),
            "in 2..=32 (each predator observes and talks to at least one other)",
        )?;
        check(
            "prey",
            self.prey,
            (1..=MAX_M).contains(&self.prey),
            "in 1..=32",
        )?;
        check_pos("predator_size", self.predator_size)?;
        check_pos("prey_size", self.prey_size)?;
        check_nonneg("accel", self.accel)?;
        check_nonneg("prey_accel", self.prey_accel)?;
        check_nonneg("prey_bound", self.prey_bound)?;
        check(
            "episode_len",
            self.episode_len,
            self.episode_len >= 1,
            "≥ 1",
        )?;
        check(
            "obs_prey",
            self.obs_prey,
            self.obs_prey >= 1 && self.obs_prey <= MAX_OBS_K.min(self.prey),
            &format!(
                "in 1..={} (at most 8 and at most prey = {})",
                MAX_OBS_K.min(self.prey),
                self.prey
            ),
        )?;
        check(
            "obs_predators",
            self.obs_predators,
            self.obs_predators >= 1 && self.obs_predators <= MAX_OBS_K.min(self.predators - 1),
            &format!(
                "in 1..={} (at most 8 and at most predators − 1 = {})",
                MAX_OBS_K.min(self.predators - 1),
                self.predators - 1
            ),
        )?;
        check_range("comm_range", self.comm_range)?;
        check_physics(&self.physics())?;
        check_reward(&self.reward())
    }

    /// O = 4 + 2·obs_prey + 2·obs_predators.
    pub fn obs_dim(&self) -> usize {
        4 + 2 * self.obs_prey + 2 * self.obs_predators
    }

    pub(crate) fn consts(&self) -> Consts {
        let mut c = Consts::empty();
        c.n = self.predators;
        c.m = self.prey;
        c.o = self.obs_dim();
        c.episode_len = self.episode_len;
        c.size_a = self.predator_size;
        c.size_b = self.prey_size;
        c.accel_a = self.accel;
        c.accel_b = self.prey_accel;
        c.obs_a = self.obs_predators;
        c.obs_b = self.obs_prey;
        c.bound = self.prey_bound;
        c.prey_collide = self.prey_collide;
        c.fill(&self.physics(), &self.reward());
        c
    }
}

mpe::shared_keys!(PredatorPreyConfig);

/// E Predator Prey envs (struct of arrays; see the module docs).
#[derive(Clone, Debug)]
pub struct PredatorPrey {
    cfg: PredatorPreyConfig,
    c: Consts,
    seed: u32,
    first_env: u32,
    num_envs: usize,
    pos: Vec<f32>,
    vel: Vec<f32>,
    prey_pos: Vec<f32>,
    prey_vel: Vec<f32>,
    step: Vec<u32>,
    episode: Vec<u32>,
    active: Vec<u32>,
}

impl PredatorPrey {
    /// E = `num_envs` envs at episode 0.
    pub fn new(cfg: &PredatorPreyConfig, num_envs: usize, seed: u32) -> Result<Self> {
        Self::with_first_env(cfg, num_envs, seed, 0)
    }

    /// As [`PredatorPrey::new`], local env e being global env `first_env + e` for the RNG.
    pub fn with_first_env(
        cfg: &PredatorPreyConfig,
        num_envs: usize,
        seed: u32,
        first_env: u32,
    ) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.consts();
        let (n, m) = (c.n, c.m);
        let mut env = PredatorPrey {
            cfg: cfg.clone(),
            c,
            seed,
            first_env,
            num_envs,
            pos: vec![0.0; 2 * num_envs * n],
            vel: vec![0.0; 2 * num_envs * n],
            prey_pos: vec![0.0; 2 * num_envs * m],
            prey_vel: vec![0.0; 2 * num_envs * m],
            step: vec![0; num_envs],
            episode: vec![0; num_envs],
            active: vec![1; num_envs * n],
        };
        for e in 0..num_envs {
            let mut b = [[0.0f32; 2]; MAX_N + MAX_M];
            reset_bodies(seed, first_env + e as u32, 0, &mut b[..n + m]);
            store(&b[..n], &mut env.pos[2 * n * e..2 * n * (e + 1)]);
            store(&b[n..n + m], &mut env.prey_pos[2 * m * e..2 * m * (e + 1)]);
        }
        Ok(env)
    }

    pub fn config(&self) -> &PredatorPreyConfig {
        &self.cfg
    }

    pub fn seed(&self) -> u32 {
        self.seed
    }

    /// M.
    pub fn num_prey(&self) -> usize {
        self.c.m
    }

    /// prey_pos [E, M, 2].
    pub fn prey_pos(&self) -> &[f32] {
        &self.prey_pos
    }

    /// prey_vel [E, M, 2].
    pub fn prey_vel(&self) -> &[f32] {
        &self.prey_vel
    }

    /// Mutable (pos, vel, prey_pos, prey_vel), for hand-built states or syncing.
    pub fn state_mut(&mut self) -> (&mut [f32], &mut [f32], &mut [f32], &mut [f32]) {
        (
            &mut self.pos,
            &mut self.vel,
            &mut self.prey_pos,
            &mut self.prey_vel,
        )
    }

    /// Mutable (step within the episode, episode number), [E] each (a resumed run's state).
    pub fn counters_mut(&mut self) -> (&mut [u32], &mut [u32]) {
        (&mut self.step, &mut self.episode)
    }

    /// Step one env (local index e): `actions [N, 2]` → `reward [N]`; returns done.
    pub fn step_env(&mut self, e: usize, actions: &[f32], reward: &mut [f32]) -> u32 {
        let (n2, m2) = (2 * self.c.n, 2 * self.c.m);
        step_one(
            &self.c,
            self.seed,
            self.first_env + e as u32,
            &mut self.pos[n2 * e..n2 * (e + 1)],
            &mut self.vel[n2 * e..n2 * (e + 1)],
            &mut self.prey_pos[m2 * e..m2 * (e + 1)],
            &mut self.prey_vel[m2 * e..m2 * (e + 1)],
            &mut self.step[e],
            &mut self.episode[e],
            actions,
            reward,
        )
    }
}

/// The prey bot's action u ∈ {−1, 0, 1}² for prey q at `pq` given predators `p [N]`
/// (module docs).
#[inline]
pub(crate) fn prey_action(c: &Consts, pq: [f32; 2], p: &[[f32; 2]]) -> [f32; 2] {
    let mut bd = [FAR; 1];
    let mut bi = [0u32; 1];
    for (a, pa) in p.iter().enumerate() {
        let dx = pq[0] - pa[0];
        let dy = pq[1] - pa[1];
        offer(&mut bd, &mut bi, dx * dx + dy * dy, a as u32);
    }
    let pa = p[bi[0] as usize];
    let (dx, dy) = (pq[0] - pa[0], pq[1] - pa[1]);
    let sx = if dx >= 0.0 { 1.0 } else { -1.0 };
    let sy = if dy >= 0.0 { 1.0 } else { -1.0 };
    let xdom = dx.abs() >= dy.abs();
    let mut u = if xdom { [sx, 0.0] } else { [0.0, sy] };
    for x in 0..2 {
        if pq[x] > c.bound {
            u[x] = -1.0;
        }
        if pq[x] < -c.bound {
            u[x] = 1.0;
        }
    }
    if bd[0] <= c.caught2 {
        u = [0.0, 0.0];
    }
    u
}

/// The whole step of one env (prey bot, physics, reward, done, auto-reset).
#[allow(clippy::too_many_arguments)]
#[inline]
fn step_one(
    c: &Consts,
    seed: u32,
    env: u32,
    pos: &mut [f32],
    vel: &mut [f32],
    prey_pos: &mut [f32],
    prey_vel: &mut [f32],
    step: &mut u32,
    episode: &mut u32,
    act: &[f32],
    reward: &mut [f32],
) -> u32 {
    let (n, m) = (c.n, c.m);
    let nb = n + m;
    let mut p = [[0.0f32; 2]; MAX_N + MAX_M];
    let mut v = [[0.0f32; 2]; MAX_N + MAX_M];
    let mut f = [[0.0f32; 2]; MAX_N + MAX_M];
    let mut size = [c.size_a; MAX_N + MAX_M];
    load(pos, &mut p[..n]);
    load(vel, &mut v[..n]);
    load(prey_pos, &mut p[n..nb]);
    load(prey_vel, &mut v[n..nb]);
    for a in 0..n {
        f[a] = [
            action_force(act[2 * a], c.accel_a),
            action_force(act[2 * a + 1], c.accel_a),
        ];
    }
    for q in n..nb {
        let u = prey_action(c, p[q], &p[..n]);
        f[q] = [u[0] * c.accel_b, u[1] * c.accel_b];
        size[q] = c.size_b;
    }
    let ncollide = if c.prey_collide { nb } else { n };
    physics_step(c, &mut p, &mut v, &mut f, &size, nb, ncollide);
    rewards(c, &p[..n], &p[n..nb], reward);
    *step += 1;
    let done = (*step >= c.episode_len) as u32;
    if done == 1 {
        *step = 0;
        *episode += 1;
        reset_bodies(seed, env, *episode, &mut p[..nb]);
        v = [[0.0; 2]; MAX_N + MAX_M];
    }
    store(&p[..n], pos);
    store(&v[..n], vel);
    store(&p[n..nb], prey_pos);
    store(&v[n..nb], prey_vel);
    done
}

/// Observation of one env: predators `pos, vel [N, 2]`, `prey_pos [M, 2]` → `obs [N, O]`.
#[inline]
fn observe_one(c: &Consts, pos: &[f32], vel: &[f32], prey_pos: &[f32], obs: &mut [f32]) {
    let (n, m, o) = (c.n, c.m, c.o);
    let mut p = [[0.0f32; 2]; MAX_N];
    let mut q = [[0.0f32; 2]; MAX_M];
    load(pos, &mut p[..n]);
    load(prey_pos, &mut q[..m]);
    for i in 0..n {
        let ob = &mut obs[o * i..o * (i + 1)];
        ob[0] = p[i][0];
        ob[1] = p[i][1];
        ob[2] = vel[2 * i];
        ob[3] = vel[2 * i + 1];
        nearest_rel(c.obs_b, p[i], &q[..m], usize::MAX, &mut ob[4..]);
        nearest_rel(c.obs_a, p[i], &p[..n], i, &mut ob[4 + 2 * c.obs_b..]);
    }
}

impl MpeEnv for PredatorPrey {
    fn num_envs(&self) -> usize {
        self.num_envs
    }
    fn num_agents(&self) -> usize {
        self.c.n
    }
    fn obs_dim(&self) -> usize {
        self.c.o
    }
    fn comm_range(&self) -> f32 {
        self.cfg.comm_range
    }

    fn observe(&self, obs: &mut [f32]) {
        let (n, m, o) = (self.c.n, self.c.m, self.c.o);
        assert_eq!(
            obs.len(),
            self.num_envs * n * o,
            "observe: obs must be [E, N, O]"
        );
        let c = &self.c;
        let ch = ENV_CHUNK;
        obs.par_chunks_mut(ch * n * o)
            .zip(self.pos.par_chunks(ch * 2 * n))
            .zip(self.vel.par_chunks(ch * 2 * n))
            .zip(self.prey_pos.par_chunks(ch * 2 * m))
            .for_each(|(((ob, p), v), q)| {
                for j in 0..p.len() / (2 * n) {
                    observe_one(
                        c,
                        &p[2 * n * j..2 * n * (j + 1)],
                        &v[2 * n * j..2 * n * (j + 1)],
                        &q[2 * m * j..2 * m * (j + 1)],
                        &mut ob[n * o * j..n * o * (j + 1)],
                    );
                }
            });
    }

    fn step(&mut self, actions: &[f32], reward: &mut [f32], done: &mut [u32]) {
        let (e, n, m) = (self.num_envs, self.c.n, self.c.m);
        assert_eq!(actions.len(), e * n * 2, "step: actions must be [E, N, 2]");
        assert_eq!(reward.len(), e * n, "step: reward must be [E, N]");
        assert_eq!(done.len(), e, "step: done must be [E]");
        let (c, seed, first) = (&self.c, self.seed, self.first_env);
        let ch = ENV_CHUNK;
        self.pos
            .par_chunks_mut(ch * 2 * n)
            .zip(self.vel.par_chunks_mut(ch * 2 * n))
            .zip(self.prey_pos.par_chunks_mut(ch * 2 * m))
            .zip(self.prey_vel.par_chunks_mut(ch * 2 * m))
            .zip(self.step.par_chunks_mut(ch))
            .zip(self.episode.par_chunks_mut(ch))
            .zip(actions.par_chunks(ch * 2 * n))
            .zip(reward.par_chunks_mut(ch * n))
            .zip(done.par_chunks_mut(ch))
            .enumerate()
            .for_each(|(k, ((((((((p, v), pq), vq), st), ep), a), r), d))| {
                for j in 0..st.len() {
                    let (s2, s1, sm) = (
                        2 * n * j..2 * n * (j + 1),
                        n * j..n * (j + 1),
                        2 * m * j..2 * m * (j + 1),
                    );
                    d[j] = step_one(
                        c,
                        seed,
                        first + (k * ch + j) as u32,
                        &mut p[s2.clone()],
                        &mut v[s2.clone()],
                        &mut pq[sm.clone()],
                        &mut vq[sm],
                        &mut st[j],
                        &mut ep[j],
                        &a[s2],
                        &mut r[s1],
                    );
                }
            });
    }

    fn pos(&self) -> &[f32] {
        &self.pos
    }
    fn vel(&self) -> &[f32] {
        &self.vel
    }
    fn active(&self) -> &[u32] {
        &self.active
    }
    fn steps(&self) -> &[u32] {
        &self.step
    }
    fn episodes(&self) -> &[u32] {
        &self.episode
    }
}
