//! [`EnvBatch`] on the GPU backend: the device envs ([`GpuMpe`] for CN and PP, [`TjGpu`] for TJ)
//! and the device graph ([`GpuNeighbourLists`]). Every per-step call only records dispatches
//! (observe, keep, graph build, cost, step); nothing is read back except in `take_cost`,
//! `take_stats` and `snapshot`. The CPU twin is [`super::batch_cpu`].

use anyhow::{ensure, Result};

use super::batch::{EnvBackend, EnvBatch, EnvConfig, EnvSpec, EnvState, EpisodeStats, Snapshot};
use super::graph::{CommCounts, MAX_AGENTS};
use super::traffic_junction::{car, env_field, plane_stride, TjLayout, TjState};
use crate::engine::GpuBackend;
use crate::gpu::env_graph::GpuNeighbourLists;
use crate::gpu::env_mpe::{GpuMpe, MpeKind, MpeState};
use crate::gpu::env_tj::TjGpu;
use crate::gpu::GpuBuf;
use crate::model::actor::Lists;

enum Task {
    Mpe(GpuMpe),
    Tj(TjGpu),
}

/// E copies of one task on the GPU backend.
pub struct GpuEnvBatch {
    cfg: EnvConfig,
    spec: EnvSpec,
    num_envs: usize,
    task: Task,
    lists: GpuNeighbourLists,
    /// z ≡ 0 for `accumulate_cost(None)`, [E·N] f32.
    zeros: GpuBuf,
    /// Totals at the last `take_stats`.
    taken: EpisodeStats,
}

impl GpuEnvBatch {
    /// E = `num_envs` envs of `cfg` on `be`'s device (the same episodes as
    /// [`super::batch_cpu::CpuEnvBatch::new`] with this seed).
    pub fn new(be: &GpuBackend, cfg: &EnvConfig, num_envs: usize, seed: u32) -> Result<Self> {
        let g = &be.gpu;
        let spec = cfg.spec();
        let n = spec.agents;
        ensure!(
            n <= MAX_AGENTS,
            "N = {n} agents: the communication graph supports at most {MAX_AGENTS}"
        );
        let limit = (g.limits().max_storage_buffer_binding_size / 4) as usize;
        let b = num_envs * n;
        ensure!(
            b * spec.obs <= limit && b * n <= limit,
            "{} with {num_envs} envs: obs [E, N, O] = {} words exceeds the adapter's largest \
             storage binding ({limit} words); use fewer envs",
            cfg.kind(),
            b * spec.obs
        );
        let task = match cfg {
            EnvConfig::CoopNav(c) => Task::Mpe(GpuMpe::coop_nav(g, c, num_envs, seed)?),
            EnvConfig::PredatorPrey(c) => Task::Mpe(GpuMpe::predator_prey(g, c, num_envs, seed)?),
            EnvConfig::TrafficJunction(c) => {
                c.validate()?;
                let o = TjLayout::new(c.kind, c.dim).obs_dim() as usize;
                ensure!(
                    car::FIELDS * plane_stride(num_envs, n) <= limit && b * o <= limit,
                    "{} with {num_envs} envs exceeds the adapter's largest storage binding; \
                     use fewer envs",
                    cfg.kind()
                );
                Task::Tj(TjGpu::new(g, c, num_envs, seed))
            }
        };
        Ok(GpuEnvBatch {
            cfg: cfg.clone(),
            spec,
            num_envs,
            task,
            lists: GpuNeighbourLists::new(g, num_envs, n),
            zeros: g.zeros(b, "env z = 0"),
            taken: EpisodeStats::default(),
        })
    }

    fn pos(&self) -> &GpuBuf {
        match &self.task {
            Task::Mpe(e) => e.pos(),
            Task::Tj(e) => e.pos(),
        }
    }

    fn active_view(&self) -> GpuBuf {
        match &self.task {
            Task::Mpe(e) => e.active().clone(),
            Task::Tj(e) => e.active(),
        }
    }

    /// Cumulative episode statistics since construction (reads back).
    fn totals(&self, be: &GpuBackend) -> EpisodeStats {
        let g = &be.gpu;
        match &self.task {
            Task::Mpe(e) => {
                let c = g.read_u32(e.counters());
                EpisodeStats {
                    episodes: c.iter().skip(1).step_by(2).map(|&x| x as u64).sum(),
                    successes: 0,
                    collisions: 0,
                }
            }
            Task::Tj(e) => {
                let s = e.read_stats(g);
                EpisodeStats {
                    episodes: s.episodes,
                    successes: s.successes,
                    collisions: s.collisions,
                }
            }
        }
    }
}

impl EnvBatch<GpuBackend> for GpuEnvBatch {
    fn spec(&self) -> EnvSpec {
        self.spec
    }
    fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    fn num_envs(&self) -> usize {
        self.num_envs
    }

    fn observe(&mut self, be: &GpuBackend, obs: &GpuBuf, keep: &GpuBuf) {
        let b = self.num_envs * self.spec.agents;
        assert_eq!(
            obs.len(),
            b * self.spec.obs,
            "observe: obs must be [E, N, O]"
        );
        assert_eq!(keep.len(), b, "observe: keep must be [E, N]");
        let g = &be.gpu;
        match &self.task {
            Task::Mpe(e) => {
                e.observe(g, obs);
                e.keep(g, keep);
            }
            Task::Tj(e) => {
                e.observe(g, obs);
                e.keep(g, keep);
            }
        }
    }

    fn build_lists(&mut self, be: &GpuBackend) {
        let active = self.active_view();
        self.lists
            .build(&be.gpu, self.pos(), &active, self.spec.comm_range);
    }

    fn lists(&self) -> Lists<'_, GpuBuf> {
        Lists {
            n1_idx: &self.lists.n1_idx,
            n1_count: &self.lists.n1_count,
            n2_idx: &self.lists.n2_idx,
            n2_count: &self.lists.n2_count,
        }
    }

    fn active(&self) -> GpuBuf {
        self.active_view()
    }

    fn accumulate_cost(&mut self, be: &GpuBackend, z: Option<&GpuBuf>) {
        let active = self.active_view();
        let z = z.unwrap_or(&self.zeros);
        self.lists.accumulate_cost(&be.gpu, z, &active);
    }

    fn take_cost(&mut self, be: &GpuBackend) -> CommCounts {
        let c = self.lists.read_counts(&be.gpu);
        self.lists.clear_counts(&be.gpu);
        c
    }

    fn step(&mut self, be: &GpuBackend, actions: &GpuBuf, reward: &GpuBuf, done: &GpuBuf) {
        let g = &be.gpu;
        match &mut self.task {
            Task::Mpe(e) => e.step(g, actions, reward, done),
            Task::Tj(e) => {
                let rows = self.num_envs * self.spec.agents;
                assert_eq!(actions.len(), rows, "step: TJ actions must be [E, N] u32");
                assert_eq!(reward.len(), rows, "step: reward must be [E, N]");
                assert_eq!(done.len(), self.num_envs, "step: done must be [E]");
                e.step(g, actions, reward, done)
            }
        }
    }

    fn take_stats(&mut self, be: &GpuBackend) -> EpisodeStats {
        let now = self.totals(be);
        let d = EpisodeStats {
            episodes: now.episodes - self.taken.episodes,
            successes: now.successes - self.taken.successes,
            collisions: now.collisions - self.taken.collisions,
        };
        self.taken = now;
        d
    }

    fn snapshot(&self, be: &GpuBackend) -> Snapshot {
        let g = &be.gpu;
        match &self.task {
            Task::Mpe(e) => {
                let s = e.read_state(g);
                let targets = if e.landmarks().is_empty() {
                    s.prey_pos
                } else {
                    e.landmarks().to_vec()
                };
                Snapshot {
                    pos: s.pos,
                    vel: s.vel,
                    active: g.read_u32(e.active()),
                    targets,
                    step: s.step,
                    episode: s.episode,
                }
            }
            Task::Tj(e) => {
                let s = e.read_state(g);
                let b = self.num_envs * self.spec.agents;
                let col = |f: usize| -> Vec<u32> {
                    s.envs
                        .chunks_exact(env_field::FIELDS)
                        .map(|v| v[f])
                        .collect()
                };
                Snapshot {
                    active: s.cars[..b].to_vec(),
                    step: col(env_field::STEP),
                    episode: col(env_field::EPISODE),
                    pos: s.pos,
                    vel: Vec::new(),
                    targets: Vec::new(),
                }
            }
        }
    }

    fn set_episode(&mut self, be: &GpuBackend, episode: u32) -> Result<()> {
        use crate::env::traffic_junction::env_field;
        let Task::Tj(env) = &self.task else {
            anyhow::bail!("set_episode: only Traffic Junction supports it");
        };
        let mut st = env.read_state(&be.gpu);
        for ev in st.envs.chunks_exact_mut(env_field::FIELDS) {
            anyhow::ensure!(
                ev[env_field::STEP] == 0,
                "set_episode: an env is mid-episode"
            );
            ev[env_field::EPISODE] = episode;
        }
        env.write_state(&be.gpu, &st);
        Ok(())
    }

    fn set_p_arrive(&mut self, _be: &GpuBackend, p: f32) -> Result<()> {
        let Task::Tj(env) = &mut self.task else {
            anyhow::bail!("set_p_arrive: only Traffic Junction has an arrival rate");
        };
        env.set_p_arrive(p)
    }

    fn save_state(&self, be: &GpuBackend) -> Result<EnvState> {
        let g = &be.gpu;
        let mut s = EnvState::default();
        let (e, n) = (self.num_envs, self.spec.agents);
        match &self.task {
            Task::Mpe(env) => {
                let st = env.read_state(g);
                let pp = env.kind() == MpeKind::PredatorPrey;
                let prey = pp.then_some((&st.prey_pos[..], &st.prey_vel[..]));
                s.push_mpe(e, n, &st.pos, &st.vel, prey, &st.step, &st.episode);
            }
            Task::Tj(env) => s.push_tj(e, n, &env.read_state(g)),
        }
        s.push_counters(&self.lists.read_counts(g), &self.taken);
        Ok(s)
    }

    fn load_state(&mut self, be: &GpuBackend, state: &EnvState) -> Result<()> {
        let g = &be.gpu;
        state.check(&self.cfg.state_layout(self.num_envs))?;
        match &self.task {
            Task::Mpe(env) => {
                let pp = env.kind() == MpeKind::PredatorPrey;
                let prey = |name: &str| {
                    if pp {
                        state.f32s(name).to_vec()
                    } else {
                        Vec::new()
                    }
                };
                env.write_state(
                    g,
                    &MpeState {
                        pos: state.f32s("env.pos").to_vec(),
                        vel: state.f32s("env.vel").to_vec(),
                        prey_pos: prey("env.prey_pos"),
                        prey_vel: prey("env.prey_vel"),
                        step: state.words("env.step").to_vec(),
                        episode: state.words("env.episode").to_vec(),
                    },
                );
            }
            Task::Tj(env) => env.write_state(
                g,
                &TjState {
                    cars: state.words("env.cars").to_vec(),
                    envs: state.words("env.envs").to_vec(),
                    pos: state.f32s("env.pos").to_vec(),
                },
            ),
        }
        self.lists
            .write_counts(g, &CommCounts::from_words(state.words("env.comm_counts")));
        self.taken = EpisodeStats::from_words(state.words("env.stats_taken"));
        Ok(())
    }
}

impl EnvBackend for GpuBackend {
    fn make_env(
        &self,
        cfg: &EnvConfig,
        num_envs: usize,
        seed: u32,
    ) -> Result<Box<dyn EnvBatch<Self>>> {
        Ok(Box::new(GpuEnvBatch::new(self, cfg, num_envs, seed)?))
    }
}
