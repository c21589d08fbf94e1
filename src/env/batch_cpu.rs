//! [`EnvBatch`] on the native CPU backend: the CPU envs ([`CoopNav`], [`PredatorPrey`],
//! [`TrafficJunction`]) stepping in host memory (rayon over chunks of envs), with observations,
//! keep masks, rewards, dones and the neighbour lists read from and written into [`CpuBuf`]s in
//! place (no per-step allocation). The GPU twin is [`super::batch_gpu`]; both give the same
//! episodes for a seed (`kernels-tests/env_batch.rs`).

use anyhow::Result;

use super::batch::{EnvBackend, EnvBatch, EnvConfig, EnvSpec, EnvState, EpisodeStats, Snapshot};
use super::coop_nav::CoopNav;
use super::graph::{self, CommCounts};
use super::mpe::MpeEnv;
use super::predator_prey::PredatorPrey;
use super::traffic_junction::{env_field, TjStats, TrafficJunction};
use crate::engine::{CpuBackend, CpuBuf};
use crate::model::actor::Lists;

/// The task of a [`CpuEnvBatch`].
enum Task {
    CoopNav(CoopNav),
    PredatorPrey(PredatorPrey),
    Tj(TrafficJunction),
}

impl Task {
    fn mpe(&self) -> Option<&dyn MpeEnv> {
        match self {
            Task::CoopNav(e) => Some(e),
            Task::PredatorPrey(e) => Some(e),
            Task::Tj(_) => None,
        }
    }

    fn pos(&self) -> &[f32] {
        match self {
            Task::CoopNav(e) => e.pos(),
            Task::PredatorPrey(e) => e.pos(),
            Task::Tj(e) => e.pos(),
        }
    }

    fn active(&self) -> &[u32] {
        match self {
            Task::CoopNav(e) => MpeEnv::active(e),
            Task::PredatorPrey(e) => MpeEnv::active(e),
            Task::Tj(e) => e.active(),
        }
    }

    /// Cumulative episode statistics since construction.
    fn totals(&self) -> EpisodeStats {
        match self {
            Task::Tj(e) => {
                let s: TjStats = e.stats();
                EpisodeStats {
                    episodes: s.episodes,
                    successes: s.successes,
                    collisions: s.collisions,
                }
            }
            other => {
                let m = other.mpe().expect("an MPE task");
                EpisodeStats {
                    episodes: m.episodes().iter().map(|&x| x as u64).sum(),
                    successes: 0,
                    collisions: 0,
                }
            }
        }
    }
}

fn as_u32(x: &[f32]) -> &[u32] {
    bytemuck::cast_slice(x)
}

fn as_u32_mut(x: &mut [f32]) -> &mut [u32] {
    bytemuck::cast_slice_mut(x)
}

/// E copies of one task on the CPU backend.
pub struct CpuEnvBatch {
    cfg: EnvConfig,
    spec: EnvSpec,
    num_envs: usize,
    task: Task,
    /// [E·N, K] u32, [E·N] u32, [E·N, K] u32, [E·N] u32.
    n1_idx: CpuBuf,
    n1_count: CpuBuf,
    n2_idx: CpuBuf,
    n2_count: CpuBuf,
    /// active [E, N] u32 of the current state (TJ: refreshed after every step).
    active: CpuBuf,
    /// z ≡ 0 for `accumulate_cost(None)`, [E·N].
    zeros: Vec<f32>,
    counts: CommCounts,
    /// Totals at the last `take_stats`.
    taken: EpisodeStats,
}

impl CpuEnvBatch {
    /// E = `num_envs` envs of `cfg` (episode 0 of every env, RNG keyed by `seed`).
    pub fn new(cfg: &EnvConfig, num_envs: usize, seed: u32) -> Result<Self> {
        let task = match cfg {
            EnvConfig::CoopNav(c) => Task::CoopNav(CoopNav::new(c, num_envs, seed)?),
            EnvConfig::PredatorPrey(c) => Task::PredatorPrey(PredatorPrey::new(c, num_envs, seed)?),
            EnvConfig::TrafficJunction(c) => {
                c.validate()?;
                Task::Tj(TrafficJunction::new(c, num_envs, seed))
            }
        };
        let spec = cfg.spec();
        let n = spec.agents;
        anyhow::ensure!(
            n <= graph::MAX_AGENTS,
            "N = {n} agents: the communication graph supports at most {}",
            graph::MAX_AGENTS
        );
        let b = num_envs * n;
        let k = n.saturating_sub(1);
        let pad = vec![graph::PAD; b * k];
        let active = CpuBuf::from_u32(task.active());
        Ok(CpuEnvBatch {
            cfg: cfg.clone(),
            spec,
            num_envs,
            n1_idx: CpuBuf::from_u32(&pad),
            n1_count: CpuBuf::from_u32(&vec![0; b]),
            n2_idx: CpuBuf::from_u32(&pad),
            n2_count: CpuBuf::from_u32(&vec![0; b]),
            active,
            zeros: vec![0.0; b],
            counts: CommCounts::default(),
            taken: EpisodeStats::default(),
            task,
        })
    }

    /// The TJ envs (for tests and tools that need the full state), if this is TJ.
    pub fn traffic_junction(&self) -> Option<&TrafficJunction> {
        match &self.task {
            Task::Tj(e) => Some(e),
            _ => None,
        }
    }
}

impl EnvBatch<CpuBackend> for CpuEnvBatch {
    fn spec(&self) -> EnvSpec {
        self.spec
    }
    fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    fn num_envs(&self) -> usize {
        self.num_envs
    }

    fn observe(&mut self, _be: &CpuBackend, obs: &CpuBuf, keep: &CpuBuf) {
        let b = self.num_envs * self.spec.agents;
        assert_eq!(
            obs.len(),
            b * self.spec.obs,
            "observe: obs must be [E, N, O]"
        );
        assert_eq!(keep.len(), b, "observe: keep must be [E, N]");
        let task = &self.task;
        CpuBuf::borrow_set(&[], &[obs, keep], |_, w| {
            let (o, k) = w.split_at_mut(1);
            match task {
                Task::Tj(e) => {
                    e.observe(o[0]);
                    e.keep(k[0]);
                }
                other => {
                    let m = other.mpe().expect("an MPE task");
                    m.observe(o[0]);
                    m.keep(k[0]);
                }
            }
        });
    }

    fn build_lists(&mut self, _be: &CpuBackend) {
        let (e, n) = (self.num_envs, self.spec.agents);
        let (pos, active) = (self.task.pos(), self.task.active());
        let range = self.spec.comm_range;
        CpuBuf::borrow_set(
            &[],
            &[&self.n1_idx, &self.n1_count, &self.n2_idx, &self.n2_count],
            |_, w| {
                let [i1, c1, i2, c2] = w else {
                    unreachable!("four list views")
                };
                graph::build(
                    pos,
                    active,
                    e,
                    n,
                    range,
                    as_u32_mut(i1),
                    as_u32_mut(c1),
                    as_u32_mut(i2),
                    as_u32_mut(c2),
                );
            },
        );
    }

    fn lists(&self) -> Lists<'_, CpuBuf> {
        Lists {
            n1_idx: &self.n1_idx,
            n1_count: &self.n1_count,
            n2_idx: &self.n2_idx,
            n2_count: &self.n2_count,
        }
    }

    fn active(&self) -> CpuBuf {
        self.active.clone()
    }

    fn accumulate_cost(&mut self, _be: &CpuBackend, z: Option<&CpuBuf>) {
        let b = self.num_envs * self.spec.agents;
        let active = self.task.active();
        let counts = &mut self.counts;
        match z {
            Some(z) => {
                assert_eq!(z.len(), b, "accumulate_cost: z must be [E, N]");
                CpuBuf::borrow_set(&[&self.n1_count, &self.n2_count, z], &[], |r, _| {
                    counts.accumulate(as_u32(r[0]), as_u32(r[1]), r[2], active)
                })
            }
            None => {
                let zeros = &self.zeros;
                CpuBuf::borrow_set(&[&self.n1_count, &self.n2_count], &[], |r, _| {
                    counts.accumulate(as_u32(r[0]), as_u32(r[1]), zeros, active)
                })
            }
        }
    }

    fn take_cost(&mut self, _be: &CpuBackend) -> CommCounts {
        std::mem::take(&mut self.counts)
    }

    fn step(&mut self, _be: &CpuBackend, actions: &CpuBuf, reward: &CpuBuf, done: &CpuBuf) {
        let (e, n) = (self.num_envs, self.spec.agents);
        let u = match self.task {
            Task::Tj(_) => 1,
            _ => self.spec.actions.width(),
        };
        assert_eq!(
            actions.len(),
            e * n * u,
            "step: actions have the wrong length"
        );
        assert_eq!(reward.len(), e * n, "step: reward must be [E, N]");
        assert_eq!(done.len(), e, "step: done must be [E]");
        let task = &mut self.task;
        CpuBuf::borrow_set(&[actions], &[reward, done], |r, w| {
            let (rw, dw) = w.split_at_mut(1);
            match task {
                Task::CoopNav(env) => env.step(r[0], rw[0], as_u32_mut(dw[0])),
                Task::PredatorPrey(env) => env.step(r[0], rw[0], as_u32_mut(dw[0])),
                Task::Tj(env) => env.step(as_u32(r[0]), rw[0], as_u32_mut(dw[0])),
            }
        });
        if let Task::Tj(env) = &self.task {
            let a = env.active();
            CpuBuf::borrow_set(&[], &[&self.active], |_, w| {
                as_u32_mut(w[0]).copy_from_slice(a)
            });
        }
    }

    fn take_stats(&mut self, _be: &CpuBackend) -> EpisodeStats {
        let now = self.task.totals();
        let d = EpisodeStats {
            episodes: now.episodes - self.taken.episodes,
            successes: now.successes - self.taken.successes,
            collisions: now.collisions - self.taken.collisions,
        };
        self.taken = now;
        d
    }

    fn snapshot(&self, _be: &CpuBackend) -> Snapshot {
        match &self.task {
            Task::Tj(env) => {
                let envs = &env.state().envs;
                let col = |f: usize| -> Vec<u32> {
                    envs.chunks_exact(env_field::FIELDS).map(|v| v[f]).collect()
                };
                Snapshot {
                    pos: env.pos().to_vec(),
                    vel: Vec::new(),
                    active: env.active().to_vec(),
                    targets: Vec::new(),
                    step: col(env_field::STEP),
                    episode: col(env_field::EPISODE),
                }
            }
            Task::CoopNav(env) => Snapshot {
                pos: env.pos().to_vec(),
                vel: env.vel().to_vec(),
                active: MpeEnv::active(env).to_vec(),
                targets: env.landmarks().to_vec(),
                step: env.steps().to_vec(),
                episode: env.episodes().to_vec(),
            },
            Task::PredatorPrey(env) => Snapshot {
                pos: env.pos().to_vec(),
                vel: env.vel().to_vec(),
                active: MpeEnv::active(env).to_vec(),
                targets: env.prey_pos().to_vec(),
                step: env.steps().to_vec(),
                episode: env.episodes().to_vec(),
            },
        }
    }

    fn set_episode(&mut self, _be: &CpuBackend, episode: u32) -> Result<()> {
        use crate::env::traffic_junction::env_field;
        let Task::Tj(env) = &mut self.task else {
            anyhow::bail!("set_episode: only Traffic Junction supports it");
        };
        let envs = &mut env.state_mut().envs;
        for ev in envs.chunks_exact_mut(env_field::FIELDS) {
            anyhow::ensure!(
                ev[env_field::STEP] == 0,
                "set_episode: an env is mid-episode"
            );
            ev[env_field::EPISODE] = episode;
        }
        Ok(())
    }

    fn set_p_arrive(&mut self, _be: &CpuBackend, p: f32) -> Result<()> {
        let Task::Tj(env) = &mut self.task else {
            anyhow::bail!("set_p_arrive: only Traffic Junction has an arrival rate");
        };
        env.set_p_arrive(p)
    }

    fn save_state(&self, _be: &CpuBackend) -> Result<EnvState> {
        let mut s = EnvState::default();
        let (e, n) = (self.num_envs, self.spec.agents);
        match &self.task {
            Task::CoopNav(env) => s.push_mpe(
                e,
                n,
                env.pos(),
                env.vel(),
                None,
                env.steps(),
                env.episodes(),
            ),
            Task::PredatorPrey(env) => {
                let prey = Some((env.prey_pos(), env.prey_vel()));
                s.push_mpe(
                    e,
                    n,
                    env.pos(),
                    env.vel(),
                    prey,
                    env.steps(),
                    env.episodes(),
                )
            }
            Task::Tj(env) => s.push_tj(e, n, env.state()),
        }
        s.push_counters(&self.counts, &self.taken);
        Ok(s)
    }

    fn load_state(&mut self, _be: &CpuBackend, state: &EnvState) -> Result<()> {
        state.check(&self.cfg.state_layout(self.num_envs))?;
        match &mut self.task {
            Task::CoopNav(env) => {
                env.pos_mut().copy_from_slice(state.f32s("env.pos"));
                env.vel_mut().copy_from_slice(state.f32s("env.vel"));
                let (step, episode) = env.counters_mut();
                step.copy_from_slice(state.words("env.step"));
                episode.copy_from_slice(state.words("env.episode"));
            }
            Task::PredatorPrey(env) => {
                let (pos, vel, prey_pos, prey_vel) = env.state_mut();
                pos.copy_from_slice(state.f32s("env.pos"));
                vel.copy_from_slice(state.f32s("env.vel"));
                prey_pos.copy_from_slice(state.f32s("env.prey_pos"));
                prey_vel.copy_from_slice(state.f32s("env.prey_vel"));
                let (step, episode) = env.counters_mut();
                step.copy_from_slice(state.words("env.step"));
                episode.copy_from_slice(state.words("env.episode"));
            }
            Task::Tj(env) => {
                let st = env.state_mut();
                st.cars.copy_from_slice(state.words("env.cars"));
                st.envs.copy_from_slice(state.words("env.envs"));
                st.pos.copy_from_slice(state.f32s("env.pos"));
                let a = env.active();
                CpuBuf::borrow_set(&[], &[&self.active], |_, w| {
                    as_u32_mut(w[0]).copy_from_slice(a)
                });
            }
        }
        self.counts = CommCounts::from_words(state.words("env.comm_counts"));
        self.taken = EpisodeStats::from_words(state.words("env.stats_taken"));
        Ok(())
    }
}

impl EnvBackend for CpuBackend {
    fn make_env(
        &self,
        cfg: &EnvConfig,
        num_envs: usize,
        seed: u32,
    ) -> Result<Box<dyn EnvBatch<Self>>> {
        Ok(Box::new(CpuEnvBatch::new(cfg, num_envs, seed)?))
    }
}
