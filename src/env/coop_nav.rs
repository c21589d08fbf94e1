//! Cooperative Navigation (DESIGN §6; MPE `simple_spread` with the paper's observation and
//! reward), E envs stepped at once on the CPU (both cores). The WGSL twin is the `coop_nav_*`
//! entry points of `shaders/env_mpe.wgsl` (`gpu::env_mpe::GpuCoopNav`). Physics, reward and
//! nearest-k rules: [`super::mpe`].
//!
//! State (struct of arrays): `pos [E, N, 2]`, `vel [E, N, 2]`, `step [E]`, `episode [E]`, and the
//! run's landmark layout `landmarks [M, 2]` (one for all envs, drawn from the seed).
//!
//! Observation of agent i (O = 4 + 2M + 2·obs_agents = 28 by default):
//! `[p_i (2), v_i (2), l_m − p_i for m = 0..M (2M), p_j − p_i for the obs_agents closest other
//! agents j, nearest first (2·obs_agents)]`.
//!
//! Episodes: reset draws agent positions uniform in [−1, 1)² (velocities 0) from
//! `env_key(seed, RESET, env, episode)`; a step increments `step`, and when it reaches
//! `episode_len` the step reports done = 1 and the env starts episode + 1 at once.

use anyhow::Result;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::mpe::{self, *};

/// `[env]` keys of Cooperative Navigation (`kind = "coop_nav"`). Defaults are DESIGN §6's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CoopNavConfig {
    /// N, agents per env (2..=32). 10.
    pub agents: usize,
    /// M, landmarks (1..=32). 10.
    pub landmarks: usize,
    /// Agent radius (collisions). 0.05.
    pub agent_size: f32,
    /// Landmark radius (drawing only: landmarks do not collide). 0.05.
    pub landmark_size: f32,
    /// Action scale: force = clip(a, −1, 1)·accel. 5.
    pub accel: f32,
    /// Steps per episode. 50.
    pub episode_len: u32,
    /// Closest other agents in the observation (1..=min(8, N − 1)). 2.
    pub obs_agents: usize,
    /// Minimum pairwise landmark distance of the run's layout. 0.22.
    pub landmark_min_dist: f32,
    /// Seed of the landmark layout; unset (the default) uses the run's seed. `eval` sets it to
    /// the training seed so evaluation episodes are new but the landmarks are the trained ones.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layout_seed: Option<u32>,
    /// Communication range L (one-hop radius): 1.0; the paper sweeps 0.3, 0.5, 1.0, 1.5;
    /// 0 = nobody, inf = everybody.
    pub comm_range: f32,
    /// Physics time step. 0.1.
    pub dt: f32,
    /// Velocity damping per step (v ← v·(1 − damping) + …). 0.25.
    pub damping: f32,
    /// Contact force scale. 100.
    pub contact_force: f32,
    /// Contact softness k (softplus margin). 1e-3.
    pub contact_margin: f32,
    /// Body mass. 1.
    pub mass: f32,
    /// Scale of the shared distance term and of collisions in the reward. 0.01.
    pub dist_scale: f32,
    /// Radius of the crowding penalty. 0.5.
    pub near_range: f32,
    /// Penalty per other agent closer than near_range. 0.25.
    pub near_penalty: f32,
    /// Detection radius for the full bonus. 0.1.
    pub detect_near: f32,
    /// Bonus when the nearest landmark is closer than detect_near. 1.0.
    pub detect_near_bonus: f32,
    /// Detection radius for the half bonus (≥ detect_near). 0.2.
    pub detect_far: f32,
    /// Bonus when the nearest landmark is closer than detect_far (and not detect_near). 0.5.
    pub detect_far_bonus: f32,
}

impl Default for CoopNavConfig {
    fn default() -> Self {
        CoopNavConfig {
            agents: 10,
            landmarks: 10,
            agent_size: 0.05,
            landmark_size: 0.05,
            accel: 5.0,
            episode_len: 50,
            obs_agents: 2,
            landmark_min_dist: 0.22,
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
            layout_seed: None,
        }
    }
}

impl CoopNavConfig {
    /// Parse and validate an `[env]` table with `kind = "coop_nav"`; unknown keys and
    /// out-of-range values are errors naming the key.
    pub fn from_toml_table(table: &toml::Table) -> Result<Self> {
        let c: Self = mpe::from_table(table, "coop_nav")?;
        c.validate()?;
        Ok(c)
    }

    /// Range checks (errors name the key).
    pub fn validate(&self) -> Result<()> {
        check(
            "agents",
            self.agents,
            (2..=MAX_N).contains(&self.agents),
            "in 2..=32 (each agent observes and talks to at least one other)",
        )?;
        check(
            "landmarks",
            self.landmarks,
            (1..=MAX_M).contains(&self.landmarks),
            "in 1..=32",
        )?;
        check_pos("agent_size", self.agent_size)?;
        check_nonneg("landmark_size", self.landmark_size)?;
        check_nonneg("accel", self.accel)?;
        check(
            "episode_len",
            self.episode_len,
            self.episode_len >= 1,
            "≥ 1",
        )?;
        check(
            "obs_agents",
            self.obs_agents,
            self.obs_agents >= 1 && self.obs_agents <= MAX_OBS_K.min(self.agents - 1),
            &format!(
                "in 1..={} (at most 8 and at most agents − 1 = {})",
                MAX_OBS_K.min(self.agents - 1),
                self.agents - 1
            ),
        )?;
        check(
            "landmark_min_dist",
            self.landmark_min_dist,
            self.landmark_min_dist.is_finite()
                && self.landmark_min_dist >= 0.0
                && self.landmark_min_dist < 2.0,
            "in [0, 2)",
        )?;
        check_range("comm_range", self.comm_range)?;
        check_physics(&self.physics())?;
        check_reward(&self.reward())
    }

    /// O = 4 + 2·landmarks + 2·obs_agents.
    pub fn obs_dim(&self) -> usize {
        4 + 2 * self.landmarks + 2 * self.obs_agents
    }

    pub(crate) fn consts(&self) -> Consts {
        let mut c = Consts::empty();
        c.n = self.agents;
        c.m = self.landmarks;
        c.o = self.obs_dim();
        c.episode_len = self.episode_len;
        c.size_a = self.agent_size;
        c.size_b = self.landmark_size;
        c.accel_a = self.accel;
        c.obs_a = self.obs_agents;
        c.fill(&self.physics(), &self.reward());
        c
    }
}

mpe::shared_keys!(CoopNavConfig);

/// E Cooperative Navigation envs (struct of arrays; see the module docs).
#[derive(Clone, Debug)]
pub struct CoopNav {
    cfg: CoopNavConfig,
    c: Consts,
    seed: u32,
    first_env: u32,
    num_envs: usize,
    pos: Vec<f32>,
    vel: Vec<f32>,
    step: Vec<u32>,
    episode: Vec<u32>,
    landmarks: Vec<f32>,
    active: Vec<u32>,
}

impl CoopNav {
    /// E = `num_envs` envs at episode 0, landmarks drawn from `seed`.
    pub fn new(cfg: &CoopNavConfig, num_envs: usize, seed: u32) -> Result<Self> {
        Self::with_first_env(cfg, num_envs, seed, 0)
    }

    /// As [`CoopNav::new`], but local env e is global env `first_env + e` for the RNG, so a batch
    /// can be split into pieces that step exactly like the whole.
    pub fn with_first_env(
        cfg: &CoopNavConfig,
        num_envs: usize,
        seed: u32,
        first_env: u32,
    ) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.consts();
        let landmarks =
            landmark_layout(cfg.layout_seed.unwrap_or(seed), c.m, cfg.landmark_min_dist)?;
        let b = num_envs * c.n;
        let mut env = CoopNav {
            cfg: cfg.clone(),
            c,
            seed,
            first_env,
            num_envs,
            pos: vec![0.0; 2 * b],
            vel: vec![0.0; 2 * b],
            step: vec![0; num_envs],
            episode: vec![0; num_envs],
            landmarks,
            active: vec![1; b],
        };
        let n = c.n;
        for e in 0..num_envs {
            let mut p = [[0.0f32; 2]; MAX_N];
            reset_bodies(seed, first_env + e as u32, 0, &mut p[..n]);
            store(&p[..n], &mut env.pos[2 * n * e..2 * n * (e + 1)]);
        }
        Ok(env)
    }

    pub fn config(&self) -> &CoopNavConfig {
        &self.cfg
    }

    pub fn seed(&self) -> u32 {
        self.seed
    }

    /// M.
    pub fn num_landmarks(&self) -> usize {
        self.c.m
    }

    /// The run's landmark layout, [M, 2] (the same in every env).
    pub fn landmarks(&self) -> &[f32] {
        &self.landmarks
    }

    /// Mutable pos [E, N, 2] (hand-built states in tests, or syncing from another backend).
    pub fn pos_mut(&mut self) -> &mut [f32] {
        &mut self.pos
    }

    /// Mutable vel [E, N, 2].
    pub fn vel_mut(&mut self) -> &mut [f32] {
        &mut self.vel
    }

    /// Mutable (step within the episode, episode number), [E] each (a resumed run's state).
    pub fn counters_mut(&mut self) -> (&mut [u32], &mut [u32]) {
        (&mut self.step, &mut self.episode)
    }

    /// Step one env (local index e): `actions [N, 2]` → `reward [N]`; returns done. This is what
    /// [`MpeEnv::step`] runs for every env.
    pub fn step_env(&mut self, e: usize, actions: &[f32], reward: &mut [f32]) -> u32 {
        let n2 = 2 * self.c.n;
        step_one(
            &self.c,
            &self.landmarks,
            self.seed,
            self.first_env + e as u32,
            &mut self.pos[n2 * e..n2 * (e + 1)],
            &mut self.vel[n2 * e..n2 * (e + 1)],
            &mut self.step[e],
            &mut self.episode[e],
            actions,
            reward,
        )
    }
}

/// The whole step of one env (physics, reward, done, auto-reset); slices are that env's.
#[allow(clippy::too_many_arguments)]
#[inline]
fn step_one(
    c: &Consts,
    landmarks: &[f32],
    seed: u32,
    env: u32,
    pos: &mut [f32],
    vel: &mut [f32],
    step: &mut u32,
    episode: &mut u32,
    act: &[f32],
    reward: &mut [f32],
) -> u32 {
    let n = c.n;
    let mut p = [[0.0f32; 2]; MAX_N];
    let mut v = [[0.0f32; 2]; MAX_N];
    let mut f = [[0.0f32; 2]; MAX_N];
    let size = [c.size_a; MAX_N];
    load(pos, &mut p[..n]);
    load(vel, &mut v[..n]);
    for a in 0..n {
        f[a] = [
            action_force(act[2 * a], c.accel_a),
            action_force(act[2 * a + 1], c.accel_a),
        ];
    }
    physics_step(c, &mut p, &mut v, &mut f, &size, n, n);
    let mut t = [[0.0f32; 2]; MAX_M];
    load(landmarks, &mut t[..c.m]);
    rewards(c, &p[..n], &t[..c.m], reward);
    *step += 1;
    let done = (*step >= c.episode_len) as u32;
    if done == 1 {
        *step = 0;
        *episode += 1;
        reset_bodies(seed, env, *episode, &mut p[..n]);
        v = [[0.0; 2]; MAX_N];
    }
    store(&p[..n], pos);
    store(&v[..n], vel);
    done
}

/// Observation of one env: `pos, vel [N, 2]` → `obs [N, O]` (module docs for the layout).
#[inline]
fn observe_one(c: &Consts, landmarks: &[f32], pos: &[f32], vel: &[f32], obs: &mut [f32]) {
    let (n, m, o) = (c.n, c.m, c.o);
    let mut p = [[0.0f32; 2]; MAX_N];
    load(pos, &mut p[..n]);
    let (px, py) = soa(&p[..n]);
    let mut near = [[0u32; MAX_N]; MAX_OBS_K];
    nearest_all(c.obs_a, &px, &py, n, &px[..n], &py[..n], true, &mut near);
    for i in 0..n {
        let ob = &mut obs[o * i..o * (i + 1)];
        ob[0] = p[i][0];
        ob[1] = p[i][1];
        ob[2] = vel[2 * i];
        ob[3] = vel[2 * i + 1];
        for l in 0..m {
            ob[4 + 2 * l] = landmarks[2 * l] - p[i][0];
            ob[5 + 2 * l] = landmarks[2 * l + 1] - p[i][1];
        }
        let base = 4 + 2 * m;
        for s in 0..c.obs_a {
            let j = near[s][i] as usize;
            ob[base + 2 * s] = p[j][0] - p[i][0];
            ob[base + 2 * s + 1] = p[j][1] - p[i][1];
        }
    }
}

impl MpeEnv for CoopNav {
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
        let (n, o) = (self.c.n, self.c.o);
        assert_eq!(
            obs.len(),
            self.num_envs * n * o,
            "observe: obs must be [E, N, O]"
        );
        let (c, lm) = (&self.c, &self.landmarks[..]);
        let ch = ENV_CHUNK;
        obs.par_chunks_mut(ch * n * o)
            .zip(self.pos.par_chunks(ch * 2 * n))
            .zip(self.vel.par_chunks(ch * 2 * n))
            .for_each(|((ob, p), v)| {
                for j in 0..p.len() / (2 * n) {
                    observe_one(
                        c,
                        lm,
                        &p[2 * n * j..2 * n * (j + 1)],
                        &v[2 * n * j..2 * n * (j + 1)],
                        &mut ob[n * o * j..n * o * (j + 1)],
                    );
                }
            });
    }

    fn step(&mut self, actions: &[f32], reward: &mut [f32], done: &mut [u32]) {
        let (e, n) = (self.num_envs, self.c.n);
        assert_eq!(actions.len(), e * n * 2, "step: actions must be [E, N, 2]");
        assert_eq!(reward.len(), e * n, "step: reward must be [E, N]");
        assert_eq!(done.len(), e, "step: done must be [E]");
        let (c, lm, seed, first) = (&self.c, &self.landmarks[..], self.seed, self.first_env);
        let ch = ENV_CHUNK;
        self.pos
            .par_chunks_mut(ch * 2 * n)
            .zip(self.vel.par_chunks_mut(ch * 2 * n))
            .zip(self.step.par_chunks_mut(ch))
            .zip(self.episode.par_chunks_mut(ch))
            .zip(actions.par_chunks(ch * 2 * n))
            .zip(reward.par_chunks_mut(ch * n))
            .zip(done.par_chunks_mut(ch))
            .enumerate()
            .for_each(|(k, ((((((p, v), st), ep), a), r), d))| {
                for j in 0..st.len() {
                    let (s2, s1) = (2 * n * j..2 * n * (j + 1), n * j..n * (j + 1));
                    d[j] = step_one(
                        c,
                        lm,
                        seed,
                        first + (k * ch + j) as u32,
                        &mut p[s2.clone()],
                        &mut v[s2.clone()],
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
