//! Launchers for `shaders/env_mpe.wgsl`: Cooperative Navigation and Predator Prey with their
//! state resident on the device, so a training loop never copies it to the host between steps.
//! Same API shape as the CPU envs ([`crate::env::mpe::MpeEnv`]) and the same episodes for a seed
//! (the rules and their operation order: [`crate::env::mpe`]).
//!
//! ```ignore
//! let mut env = GpuMpe::coop_nav(&g, &cfg, num_envs, seed)?;
//! env.observe(&g, &obs);                          // obs [E, N, O]
//! lists.build(&g, env.pos(), env.active(), cfg.comm_range);
//! env.step(&g, &actions, &reward, &done);         // actions [E, N, 2], reward [E, N], done [E]
//! ```

use anyhow::Result;

use super::{grid_for, r, rw, Gpu, GpuBuf};
use crate::engine::PARAM_ALIGN;
use crate::env::coop_nav::CoopNavConfig;
use crate::env::mpe::{landmark_layout, Consts};
use crate::env::predator_prey::PredatorPreyConfig;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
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

/// Which task a [`GpuMpe`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MpeKind {
    CoopNav,
    PredatorPrey,
}

/// A host copy of a device env's state (for tests and the trajectory dump).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MpeState {
    /// [E, N, 2]
    pub pos: Vec<f32>,
    /// [E, N, 2]
    pub vel: Vec<f32>,
    /// [E, M, 2] (PP; empty for CN)
    pub prey_pos: Vec<f32>,
    /// [E, M, 2] (PP; empty for CN)
    pub prey_vel: Vec<f32>,
    /// [E] steps into the current episode
    pub step: Vec<u32>,
    /// [E] episode numbers
    pub episode: Vec<u32>,
}

/// E MPE envs (CN or PP) on the device.
pub struct GpuMpe {
    kind: MpeKind,
    params: Params,
    num_envs: usize,
    n: usize,
    m: usize,
    o: usize,
    comm_range: f32,
    /// [M, 2] (CN); a 1-word placeholder for PP.
    landmarks: GpuBuf,
    landmarks_host: Vec<f32>,
    state: GpuBuf,
    pos: GpuBuf,
    vel: GpuBuf,
    prey_pos: GpuBuf,
    prey_vel: GpuBuf,
    /// [E, 2] u32 (step, episode).
    counters: GpuBuf,
    /// [E, N] u32 ones.
    active: GpuBuf,
    /// Placeholders for bindings an entry point does not use.
    spare: [GpuBuf; 3],
}

fn params_of(c: &Consts, num_envs: usize, seed: u32, pp: bool) -> Params {
    Params {
        e: num_envs as u32,
        n: c.n as u32,
        m: c.m as u32,
        o: c.o as u32,
        episode_len: c.episode_len,
        seed,
        off_vel: 0,
        off_ppos: 0,
        off_pvel: 0,
        obs_a: c.obs_a as u32,
        obs_b: c.obs_b as u32,
        flags: (c.prey_collide as u32) | ((pp as u32) << 1),
        keep: c.keep,
        force_scale: c.force_scale,
        dt: c.dt,
        contact_force: c.contact_force,
        margin: c.margin,
        skip: c.skip,
        size_a: c.size_a,
        size_b: c.size_b,
        accel_a: c.accel_a,
        accel_b: c.accel_b,
        dist_scale: c.dist_scale,
        near2: c.near2,
        near_penalty: c.near_penalty,
        det1_2: c.det1_2,
        det1_bonus: c.det1_bonus,
        det2_2: c.det2_2,
        det2_bonus: c.det2_bonus,
        coll2: c.coll2,
        caught2: c.caught2,
        bound: c.bound,
    }
}

impl GpuMpe {
    /// E Cooperative Navigation envs at episode 0 (landmarks drawn on the host from `seed`,
    /// exactly as [`crate::env::coop_nav::CoopNav::new`]; agents drawn on the device).
    pub fn coop_nav(g: &Gpu, cfg: &CoopNavConfig, num_envs: usize, seed: u32) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.consts();
        let lm = landmark_layout(cfg.layout_seed.unwrap_or(seed), c.m, cfg.landmark_min_dist)?;
        Ok(Self::build(
            g,
            MpeKind::CoopNav,
            &c,
            num_envs,
            seed,
            lm,
            cfg.comm_range,
        ))
    }

    /// E Predator Prey envs at episode 0 (as [`crate::env::predator_prey::PredatorPrey::new`]).
    pub fn predator_prey(
        g: &Gpu,
        cfg: &PredatorPreyConfig,
        num_envs: usize,
        seed: u32,
    ) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.consts();
        Ok(Self::build(
            g,
            MpeKind::PredatorPrey,
            &c,
            num_envs,
            seed,
            Vec::new(),
            cfg.comm_range,
        ))
    }

    fn build(
        g: &Gpu,
        kind: MpeKind,
        c: &Consts,
        num_envs: usize,
        seed: u32,
        landmarks_host: Vec<f32>,
        comm_range: f32,
    ) -> Self {
        let pp = kind == MpeKind::PredatorPrey;
        let (n, m) = (c.n, c.m);
        let na = 2 * num_envs * n;
        let np = if pp { 2 * num_envs * m } else { 0 };
        let al = |x: usize| x.next_multiple_of(PARAM_ALIGN);
        let off_vel = al(na);
        let off_ppos = off_vel + al(na);
        let off_pvel = off_ppos + al(np);
        let total = off_pvel + np;
        let state = g.zeros(total, if pp { "pp state" } else { "cn state" });
        let mut params = params_of(c, num_envs, seed, pp);
        params.off_vel = off_vel as u32;
        params.off_ppos = off_ppos as u32;
        params.off_pvel = off_pvel as u32;
        let landmarks = if landmarks_host.is_empty() {
            g.zeros(1, "no landmarks")
        } else {
            g.upload(&landmarks_host, "cn landmarks")
        };
        let env = GpuMpe {
            kind,
            params,
            num_envs,
            n,
            m,
            o: c.o,
            comm_range,
            landmarks,
            landmarks_host,
            pos: state.slice(0, na),
            vel: state.slice(off_vel, na),
            prey_pos: state.slice(off_ppos, np),
            prey_vel: state.slice(off_pvel, np),
            state,
            counters: g.zeros(2 * num_envs, "mpe counters"),
            active: g.upload(&vec![1u32; num_envs * n], "mpe active"),
            spare: [
                g.zeros(1, "mpe spare 0"),
                g.zeros(1, "mpe spare 1"),
                g.zeros(1, "mpe spare 2"),
            ],
        };
        env.launch(
            g,
            "mpe_reset",
            &env.landmarks,
            &env.spare[0],
            &env.spare[1],
            &env.spare[2],
            num_envs,
        );
        env
    }

    #[allow(clippy::too_many_arguments)]
    fn launch(
        &self,
        g: &Gpu,
        entry: &'static str,
        actions: &GpuBuf,
        reward: &GpuBuf,
        done: &GpuBuf,
        obs: &GpuBuf,
        threads: usize,
    ) {
        g.dispatch(
            "env_mpe",
            entry,
            &[],
            &self.params,
            &[
                r(&self.landmarks),
                r(actions),
                rw(&self.state),
                rw(&self.counters),
                rw(reward),
                rw(done),
                rw(obs),
            ],
            grid_for(threads, 64),
        );
    }

    /// Record the observation of the current state: obs [E, N, O] (written).
    pub fn observe(&self, g: &Gpu, obs: &GpuBuf) {
        assert_eq!(
            obs.len(),
            self.num_envs * self.n * self.o,
            "observe: obs must be [E, N, O]"
        );
        let entry = match self.kind {
            MpeKind::CoopNav => "coop_nav_observe",
            MpeKind::PredatorPrey => "pp_observe",
        };
        let b = self.num_envs * self.n;
        self.launch(
            g,
            entry,
            &self.landmarks,
            &self.spare[0],
            &self.spare[1],
            obs,
            b,
        );
    }

    /// Record `mpe_keep`: keep [E, N] f32 (written) = 1 where the env's step counter is not 0
    /// (the row holds the same agent as at the previous observe), else 0 (the CPU twin is
    /// [`crate::env::mpe::MpeEnv::keep`]).
    pub fn keep(&self, g: &Gpu, keep: &GpuBuf) {
        let b = self.num_envs * self.n;
        assert_eq!(keep.len(), b, "keep: keep must be [E, N]");
        if b == 0 {
            return;
        }
        g.dispatch(
            "env_mpe",
            "mpe_keep",
            &[],
            &self.params,
            &[
                r(&self.landmarks),
                r(&self.landmarks),
                rw(&self.state),
                rw(&self.counters),
                rw(&self.spare[0]),
                rw(&self.spare[1]),
                rw(&self.spare[2]),
                rw(keep),
            ],
            grid_for(b, 64),
        );
    }

    /// Record one step of every env: actions [E, N, 2] f32 → reward [E, N], done [E] u32
    /// (written), with auto-reset (as [`crate::env::mpe::MpeEnv::step`]).
    pub fn step(&mut self, g: &Gpu, actions: &GpuBuf, reward: &GpuBuf, done: &GpuBuf) {
        let b = self.num_envs * self.n;
        assert_eq!(actions.len(), 2 * b, "step: actions must be [E, N, 2]");
        assert_eq!(reward.len(), b, "step: reward must be [E, N]");
        assert_eq!(done.len(), self.num_envs, "step: done must be [E]");
        let entry = match self.kind {
            MpeKind::CoopNav => "coop_nav_step",
            MpeKind::PredatorPrey => "pp_step",
        };
        self.launch(
            g,
            entry,
            actions,
            reward,
            done,
            &self.spare[2],
            self.num_envs,
        );
    }

    pub fn kind(&self) -> MpeKind {
        self.kind
    }
    /// E.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }
    /// N.
    pub fn num_agents(&self) -> usize {
        self.n
    }
    /// M (landmarks or prey).
    pub fn num_targets(&self) -> usize {
        self.m
    }
    /// O.
    pub fn obs_dim(&self) -> usize {
        self.o
    }
    /// U = 2.
    pub fn action_dim(&self) -> usize {
        2
    }
    /// The config's communication range L.
    pub fn comm_range(&self) -> f32 {
        self.comm_range
    }
    /// pos [E, N, 2] (a view of the state buffer; bind it for the graph).
    pub fn pos(&self) -> &GpuBuf {
        &self.pos
    }
    /// vel [E, N, 2].
    pub fn vel(&self) -> &GpuBuf {
        &self.vel
    }
    /// prey_pos [E, M, 2] (PP; empty for CN).
    pub fn prey_pos(&self) -> &GpuBuf {
        &self.prey_pos
    }
    /// prey_vel [E, M, 2] (PP; empty for CN).
    pub fn prey_vel(&self) -> &GpuBuf {
        &self.prey_vel
    }
    /// counters [E, 2] u32: (step within the episode, episode number).
    pub fn counters(&self) -> &GpuBuf {
        &self.counters
    }
    /// active [E, N] u32, all ones.
    pub fn active(&self) -> &GpuBuf {
        &self.active
    }
    /// The run's landmark layout [M, 2] (CN; empty for PP).
    pub fn landmarks(&self) -> &[f32] {
        &self.landmarks_host
    }

    /// Read the whole state back (submits and waits).
    pub fn read_state(&self, g: &Gpu) -> MpeState {
        let cnt = g.read_u32(&self.counters);
        MpeState {
            pos: g.read(&self.pos),
            vel: g.read(&self.vel),
            prey_pos: g.read(&self.prey_pos),
            prey_vel: g.read(&self.prey_vel),
            step: cnt.iter().step_by(2).copied().collect(),
            episode: cnt.iter().skip(1).step_by(2).copied().collect(),
        }
    }

    /// Overwrite the whole state, counters included (the inverse of [`GpuMpe::read_state`]; a
    /// resumed run). Lengths as `read_state` gives them; the prey fields are empty for CN.
    pub fn write_state(&self, g: &Gpu, s: &MpeState) {
        let e = self.num_envs;
        assert!(
            s.step.len() == e && s.episode.len() == e,
            "write_state: step and episode must be [E]"
        );
        self.write_bodies(g, &s.pos, &s.vel, &s.prey_pos, &s.prey_vel);
        let cnt: Vec<u32> = s
            .step
            .iter()
            .zip(&s.episode)
            .flat_map(|(&a, &b)| [a, b])
            .collect();
        g.write(&self.counters, &cnt);
    }

    /// Overwrite the bodies' state (pos, vel [E, N, 2]; prey_pos, prey_vel [E, M, 2] for PP,
    /// empty slices for CN); counters are kept. For hand-built states and syncing from the CPU.
    pub fn write_bodies(
        &self,
        g: &Gpu,
        pos: &[f32],
        vel: &[f32],
        prey_pos: &[f32],
        prey_vel: &[f32],
    ) {
        g.write(&self.pos, pos);
        g.write(&self.vel, vel);
        if self.kind == MpeKind::PredatorPrey {
            g.write(&self.prey_pos, prey_pos);
            g.write(&self.prey_vel, prey_vel);
        }
    }
}
