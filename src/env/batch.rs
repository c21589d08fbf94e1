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

use anyhow::{bail, Context, Result};

use crate::engine::Backend;
use crate::env::coop_nav::CoopNavConfig;
use crate::env::graph::CommCounts;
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
