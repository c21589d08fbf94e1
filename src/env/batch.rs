//! One interface over the three tasks and the two backends: what a training loop, the rollout
//! dump and the env benchmark drive. [`EnvConfig`] is the `[env]` table of a config (its `kind`
//! picks the task); [`EnvBackend::make_env`] builds E copies on the backend that trains, so on the
//! GPU the state, observations, rewards and neighbour lists never leave the device.
//!
//! Per step a loop calls, in this order:
//! ```text
//!   env.observe(be, obs, keep)   obs [E, N, O] f32, keep [E, N] f32
//!   env.build_lists(be)          one/two-hop lists of the current positions (env.lists())
//!   ... the policy acts ...      actions: f32 [E, N, U] (CN/PP forces) or u32 [E, N] (TJ)
//!   env.accumulate_cost(be, z)   the communication the policy used in this step
//!   env.step(be, actions, reward, done)   reward [E, N] f32, done [E] u32; done envs reset
//! ```

use anyhow::{bail, ensure, Context, Result};

use crate::engine::Backend;
use crate::env::coop_nav::CoopNavConfig;
use crate::env::graph::{u64_at, u64_words, CommCounts};
use crate::env::predator_prey::PredatorPreyConfig;
use crate::env::traffic_junction::TjConfig;
use crate::model::actor::Lists;

/// The task and its settings: the `[env]` table of a config.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvConfig {
    CoopNav(CoopNavConfig),
    PredatorPrey(PredatorPreyConfig),
    /// `kind = "tj_medium"` or `"tj_hard"`.
    TrafficJunction(TjConfig),
}

/// What an actor needs to know about a task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EnvSpec {
    /// N agents (TJ: car slots).
    pub agents: usize,
    /// O observation features.
    pub obs: usize,
    pub actions: ActionSpace,
    /// Steps per episode (every episode has this length).
    pub episode_len: u32,
    /// Communication range L.
    pub comm_range: f32,
}

/// How a policy's output becomes an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionSpace {
    /// A force in [−1, 1]^dims (tanh of the policy output), f32 [E, N, dims] (CN, PP; DDPG).
    Continuous { dims: usize },
    /// One of `choices` (softmax of the policy output), u32 [E, N] (TJ: 0 gas, 1 brake; REINFORCE).
    Discrete { choices: usize },
}

impl ActionSpace {
    /// U, the width of the policy output.
    pub fn width(&self) -> usize {
        match *self {
            ActionSpace::Continuous { dims } => dims,
            ActionSpace::Discrete { choices } => choices,
        }
    }
}

impl EnvConfig {
    /// Parse the `[env]` table: `kind` is one of `coop_nav`, `predator_prey`, `tj_medium`,
    /// `tj_hard`; every other key belongs to that task (unknown keys are errors naming the key).
    pub fn from_toml_table(table: &toml::Table) -> Result<EnvConfig> {
        let kind = match table.get("kind") {
            Some(toml::Value::String(s)) => s.as_str(),
            Some(other) => bail!("[env] kind must be a string, got {other}"),
            None => bail!(
                "[env] needs `kind = \"coop_nav\" | \"predator_prey\" | \"tj_medium\" | \"tj_hard\"`"
            ),
        };
        Ok(match kind {
            "coop_nav" => EnvConfig::CoopNav(CoopNavConfig::from_toml_table(table)?),
            "predator_prey" => EnvConfig::PredatorPrey(PredatorPreyConfig::from_toml_table(table)?),
            "tj_medium" | "tj_hard" => EnvConfig::TrafficJunction(TjConfig::from_toml_table(table)?),
            other => bail!(
                "[env] kind = \"{other}\" is not a task: use coop_nav, predator_prey, tj_medium or tj_hard"
            ),
        })
    }

    /// Read `path` and parse its `[env]` table (other tables are ignored here).
    pub fn from_file(path: &std::path::Path) -> Result<EnvConfig> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let doc: toml::Table = text
            .parse()
            .with_context(|| format!("{}: not valid TOML", path.display()))?;
        let env = match doc.get("env") {
            Some(toml::Value::Table(t)) => t,
            _ => bail!("{}: needs an [env] table", path.display()),
        };
        EnvConfig::from_toml_table(env).with_context(|| format!("{}: [env]", path.display()))
    }

    /// The `kind` string.
    pub fn kind(&self) -> &'static str {
        match self {
            EnvConfig::CoopNav(_) => "coop_nav",
            EnvConfig::PredatorPrey(_) => "predator_prey",
            EnvConfig::TrafficJunction(c) => match c.kind {
                crate::env::traffic_junction::TjKind::Medium => "tj_medium",
                crate::env::traffic_junction::TjKind::Hard => "tj_hard",
            },
        }
    }

    pub fn spec(&self) -> EnvSpec {
        match self {
            EnvConfig::CoopNav(c) => EnvSpec {
                agents: c.agents,
                obs: c.obs_dim(),
                actions: ActionSpace::Continuous { dims: 2 },
                episode_len: c.episode_len,
                comm_range: c.comm_range,
            },
            EnvConfig::PredatorPrey(c) => EnvSpec {
                agents: c.predators,
                obs: c.obs_dim(),
                actions: ActionSpace::Continuous { dims: 2 },
                episode_len: c.episode_len,
                comm_range: c.comm_range,
            },
            EnvConfig::TrafficJunction(c) => EnvSpec {
                agents: c.max_cars as usize,
                obs: crate::env::traffic_junction::TjLayout::new(c.kind, c.dim).obs_dim() as usize,
                actions: ActionSpace::Discrete { choices: 2 },
                episode_len: c.episode_len,
                comm_range: c.comm_range,
            },
        }
    }

    /// Set the communication range L (the range sweep).
    pub fn set_comm_range(&mut self, l: f32) {
        match self {
            EnvConfig::CoopNav(c) => c.comm_range = l,
            EnvConfig::PredatorPrey(c) => c.comm_range = l,
            EnvConfig::TrafficJunction(c) => c.comm_range = l,
        }
    }

    /// The resolved settings as JSON (written into run folders and safetensors metadata).
    pub fn to_json(&self) -> serde_json::Value {
        let v = match self {
            EnvConfig::CoopNav(c) => serde_json::to_value(c),
            EnvConfig::PredatorPrey(c) => serde_json::to_value(c),
            EnvConfig::TrafficJunction(c) => serde_json::to_value(c),
        };
        let mut v = v.expect("env configs serialise");
        if let Some(m) = v.as_object_mut() {
            m.insert("kind".into(), self.kind().into());
        }
        v
    }
}

/// Episode statistics summed over envs since the last [`EnvBatch::take_stats`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeStats {
    /// Episodes that finished.
    pub episodes: u64,
    /// Of those, episodes with no collision (TJ success; 0 for CN/PP).
    pub successes: u64,
    /// Colliding car-steps (TJ) in the finished episodes.
    pub collisions: u64,
}

impl EpisodeStats {
    /// Words of [`EnvState`]'s `env.stats_taken`: (lo, hi) pairs of episodes, successes,
    /// collisions.
    pub const WORDS: usize = 6;

    pub fn to_words(&self) -> [u32; Self::WORDS] {
        u64_words(&[self.episodes, self.successes, self.collisions])
    }

    pub fn from_words(w: &[u32]) -> Self {
        assert_eq!(w.len(), Self::WORDS, "EpisodeStats::from_words: 6 words");
        EpisodeStats {
            episodes: u64_at(w, 0),
            successes: u64_at(w, 1),
            collisions: u64_at(w, 2),
        }
    }
}

/// How the 32-bit words of a [`StateTensor`] are meant (safetensors F32 or U32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WordType {
    F32,
    U32,
}

/// One named tensor of an env batch's dynamic state, as raw 32-bit words (bit-exact).
#[derive(Clone, Debug, PartialEq)]
pub struct StateTensor {
    pub name: String,
    pub dtype: WordType,
    pub shape: Vec<usize>,
    pub words: Vec<u32>,
}

/// The dynamic state of E envs ([`EnvBatch::save_state`]): what a resumed run needs to continue
/// every env's episode exactly. Names (shapes for E envs of N agents, M targets):
///
/// | tensor | dtype | shape | |
/// |---|---|---|---|
/// | `env.pos`, `env.vel` | F32 | [E, N, 2] | CN, PP |
/// | `env.prey_pos`, `env.prey_vel` | F32 | [E, M, 2] | PP |
/// | `env.step`, `env.episode` | U32 | [E] | CN, PP: step within the episode, episode number |
/// | `env.cars`, `env.envs`, `env.pos` | U32, U32, F32 | [6, plane], [E, S], [E, N, 2] | TJ ([`crate::env::traffic_junction::TjState`]) |
/// | `env.comm_counts` | U32 | [12] | the cost counters since the last `take_cost` |
/// | `env.stats_taken` | U32 | [6] | the episode totals at the last `take_stats` |
///
/// The neighbour lists are not part of it: they are a function of the positions
/// ([`EnvBatch::build_lists`] after [`EnvBatch::load_state`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EnvState {
    /// Where the state came from (a file), for errors.
    pub source: String,
    pub tensors: Vec<StateTensor>,
}

impl EnvState {
    pub fn push_f32(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        self.push(
            name,
            WordType::F32,
            shape,
            bytemuck::cast_slice(data).to_vec(),
        );
    }

    pub fn push_u32(&mut self, name: &str, shape: &[usize], data: &[u32]) {
        self.push(name, WordType::U32, shape, data.to_vec());
    }

    fn push(&mut self, name: &str, dtype: WordType, shape: &[usize], words: Vec<u32>) {
        assert_eq!(
            shape.iter().product::<usize>(),
            words.len(),
            "env state `{name}`: shape {shape:?} vs {} words",
            words.len()
        );
        self.tensors.push(StateTensor {
            name: name.into(),
            dtype,
            shape: shape.to_vec(),
            words,
        });
    }

    /// CN/PP tensors of E envs of N agents: bodies, (PP) prey [E, M, 2] as (pos, vel), counters.
    #[allow(clippy::too_many_arguments)]
    pub fn push_mpe(
        &mut self,
        e: usize,
        n: usize,
        pos: &[f32],
        vel: &[f32],
        prey: Option<(&[f32], &[f32])>,
        step: &[u32],
        episode: &[u32],
    ) {
        self.push_f32("env.pos", &[e, n, 2], pos);
        self.push_f32("env.vel", &[e, n, 2], vel);
        if let Some((pp, pv)) = prey {
            let m = pp.len() / (2 * e.max(1));
            self.push_f32("env.prey_pos", &[e, m, 2], pp);
            self.push_f32("env.prey_vel", &[e, m, 2], pv);
        }
        self.push_u32("env.step", &[e], step);
        self.push_u32("env.episode", &[e], episode);
    }

    /// TJ tensors of E envs of N car slots.
    pub fn push_tj(&mut self, e: usize, n: usize, st: &crate::env::traffic_junction::TjState) {
        use crate::env::traffic_junction::{car, env_field};
        let stride = st.cars.len() / car::FIELDS;
        self.push_u32("env.cars", &[car::FIELDS, stride], &st.cars);
        self.push_u32("env.envs", &[e, env_field::FIELDS], &st.envs);
        self.push_f32("env.pos", &[e, n, 2], &st.pos);
    }

    /// The counters every task has: cost counts since the last `take_cost`, the `take_stats`
    /// baseline.
    pub fn push_counters(&mut self, cost: &CommCounts, taken: &EpisodeStats) {
        self.push_u32("env.comm_counts", &[CommCounts::WORDS], &cost.to_words());
        self.push_u32("env.stats_taken", &[EpisodeStats::WORDS], &taken.to_words());
    }

    /// Error unless the tensors are exactly `want` (name, dtype, shape), in any order.
    pub fn check(&self, want: &[(String, WordType, Vec<usize>)]) -> Result<()> {
        let src = &self.source;
        for t in &self.tensors {
            ensure!(
                want.iter().any(|w| w.0 == t.name),
                "{src}: env state tensor `{}` does not belong to this env (expected {}); was the \
                 file written by a run of another task?",
                t.name,
                want.iter()
                    .map(|w| format!("`{}`", w.0))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        for (name, dtype, shape) in want {
            let Some(t) = self.tensors.iter().find(|t| t.name == *name) else {
                bail!(
                    "{src}: no env state tensor `{name}`; was the file written by a run of \
                     another task?"
                );
            };
            ensure!(
                t.dtype == *dtype && t.shape == *shape,
                "{src}: env state tensor `{name}` is {:?} {:?}, this run's envs need {dtype:?} \
                 {shape:?} (were the run's [env] table or its envs changed since the checkpoint?)",
                t.dtype,
                t.shape
            );
        }
        Ok(())
    }

    /// The words of `name` (after [`EnvState::check`]).
    pub fn words(&self, name: &str) -> &[u32] {
        &self
            .tensors
            .iter()
            .find(|t| t.name == name)
            .unwrap_or_else(|| panic!("env state `{name}`: call check first"))
            .words
    }

    /// The words of `name` as f32 (after [`EnvState::check`]).
    pub fn f32s(&self, name: &str) -> &[f32] {
        bytemuck::cast_slice(self.words(name))
    }
}

impl EnvConfig {
    /// The tensors of [`EnvState`] for `num_envs` envs of this task (both backends save and
    /// check these).
    pub fn state_layout(&self, num_envs: usize) -> Vec<(String, WordType, Vec<usize>)> {
        use WordType::{F32, U32};
        let spec = self.spec();
        let (e, n) = (num_envs, spec.agents);
        let t = |name: &str, d: WordType, s: &[usize]| (name.to_string(), d, s.to_vec());
        let mut v = match self {
            EnvConfig::CoopNav(_) | EnvConfig::PredatorPrey(_) => {
                let mut v = vec![t("env.pos", F32, &[e, n, 2]), t("env.vel", F32, &[e, n, 2])];
                if let EnvConfig::PredatorPrey(c) = self {
                    v.push(t("env.prey_pos", F32, &[e, c.prey, 2]));
                    v.push(t("env.prey_vel", F32, &[e, c.prey, 2]));
                }
                v.push(t("env.step", U32, &[e]));
                v.push(t("env.episode", U32, &[e]));
                v
            }
            EnvConfig::TrafficJunction(_) => {
                use crate::env::traffic_junction::{car, env_field, plane_stride};
                vec![
                    t("env.cars", U32, &[car::FIELDS, plane_stride(e, n)]),
                    t("env.envs", U32, &[e, env_field::FIELDS]),
                    t("env.pos", F32, &[e, n, 2]),
                ]
            }
        };
        v.push(t("env.comm_counts", U32, &[CommCounts::WORDS]));
        v.push(t("env.stats_taken", U32, &[EpisodeStats::WORDS]));
        v
    }
}

/// Host copy of what a rollout dump or a picture needs from the current state.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Snapshot {
    /// pos [E, N, 2] (TJ: (row, col) of each car's cell).
    pub pos: Vec<f32>,
    /// vel [E, N, 2] (empty for TJ).
    pub vel: Vec<f32>,
    /// active [E, N].
    pub active: Vec<u32>,
    /// CN landmarks [M, 2] (shared by all envs), PP prey [E, M, 2]; empty for TJ.
    pub targets: Vec<f32>,
    /// Step within the episode [E] and episode number [E].
    pub step: Vec<u32>,
    pub episode: Vec<u32>,
}

/// E copies of one task on backend `B`.
pub trait EnvBatch<B: Backend> {
    fn spec(&self) -> EnvSpec;
    fn config(&self) -> &EnvConfig;
    /// E.
    fn num_envs(&self) -> usize;
    /// Write obs [E, N, O] and keep [E, N] f32: 1 where the row holds the same agent as at the
    /// previous observe (so its GRU state carries on), 0 where it is new (first observe, a new
    /// episode, a TJ car that just entered the slot) or the slot is empty.
    fn observe(&mut self, be: &B, obs: &B::Buf, keep: &B::Buf);
    /// Rebuild the one-hop and two-hop lists from the current positions (DESIGN §5).
    fn build_lists(&mut self, be: &B);
    /// The lists of the last [`EnvBatch::build_lists`]: idx [E·N, K] u32, count [E·N] u32.
    fn lists(&self) -> Lists<'_, B::Buf>;
    /// active [E, N] u32 of the current state (view; valid until the next step).
    fn active(&self) -> B::Buf;
    /// Add this step's communication to the device counters: z [E, N] f32 gate of round two
    /// (`None` = z ≡ 0, nobody opened).
    fn accumulate_cost(&mut self, be: &B, z: Option<&B::Buf>);
    /// Read the counters and zero them (reads back to the host).
    fn take_cost(&mut self, be: &B) -> CommCounts;
    /// One step: actions (f32 [E, N, U] or u32 [E, N], see [`ActionSpace`]) → reward [E, N],
    /// done [E] u32 written; envs whose episode ended have auto-reset.
    fn step(&mut self, be: &B, actions: &B::Buf, reward: &B::Buf, done: &B::Buf);
    /// Episode statistics since the last call (reads back to the host).
    fn take_stats(&mut self, be: &B) -> EpisodeStats;
    /// Host copy of the current state (reads back to the host).
    fn snapshot(&self, be: &B) -> Snapshot;
    /// Number every env's current episode `episode` (the episode counter is part of each env's
    /// RNG key), at an episode boundary (every env at step 0). `train --resume` uses it so that a
    /// resumed REINFORCE run sees the episodes an uninterrupted run would. TJ only.
    fn set_episode(&mut self, be: &B, episode: u32) -> Result<()>;
    /// Change TJ's arrival probability from the next step on (the training curriculum,
    /// `[train] p_arrive_start`). TJ only.
    fn set_p_arrive(&mut self, be: &B, p: f32) -> Result<()>;
    /// The dynamic state ([`EnvState`]: bodies, per-env counters, the cost counters since the
    /// last `take_cost`, the `take_stats` baseline), for an exact resume (reads back).
    fn save_state(&self, be: &B) -> Result<EnvState>;
    /// Restore what [`EnvBatch::save_state`] wrote for the same task, E and seed (errors name
    /// `state.source`, the tensor and the fix); call [`EnvBatch::build_lists`] after it.
    fn load_state(&mut self, be: &B, state: &EnvState) -> Result<()>;
}

/// A backend that can host batched envs.
pub trait EnvBackend: Backend + Sized {
    fn make_env(
        &self,
        cfg: &EnvConfig,
        num_envs: usize,
        seed: u32,
    ) -> Result<Box<dyn EnvBatch<Self>>>;
}
