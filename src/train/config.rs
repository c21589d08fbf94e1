//! A run's configuration: the `[env]`, `[model]` and `[train]` tables of `configs/<env>.toml`.
//! Every key has the paper's value (DESIGN §4) as its default, unknown keys and tables are
//! errors naming the file and the key, and the resolved config (with command-line overrides) is
//! written into the run folder as `config.toml` so a run can be repeated from it.

use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};

use crate::env::batch::{ActionSpace, EnvConfig};
use crate::model::actor::{ActorDims, Comm, Gate, DGN_HEADS};

/// Which communication the actor uses (DESIGN §2, §7 ablations).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// AC2C: round two over two-hop lists, opened by the learned controller (z = 1[p > T]).
    Ac2c,
    /// AC2C without controller: round two for every agent (z ≡ 1).
    Ac2cNoController,
    /// AC2C one round: round two never opened (z ≡ 0).
    Ac2cOneRound,
    /// AC2C-GNN: round two over the one-hop lists again (two rounds of one-hop, the baselines'
    /// protocol), for every agent; cost Σ|N1|·w per round (DESIGN §5, §7).
    Ac2cGnn,
    /// No communication at all: both rounds see only the agent itself (the lists are empty).
    NoComm,
    /// TarMAC (DESIGN §7): signature/query/value soft attention over one-hop neighbours, two
    /// rounds, each round's message updating the recurrent state through a GRU cell.
    Tarmac,
    /// SARNet (DESIGN §7): query/key/value attention read from a memory written every round
    /// and carried across steps.
    Sarnet,
    /// DICG (DESIGN §7): an attention-derived coordination graph masked by the one-hop lists,
    /// two GCN layers, residual.
    Dicg,
    /// DGN (DESIGN §7): two layers of multi-head dot-product attention convolution over
    /// neighbours ∪ self, head on [h, h', h''].
    Dgn,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Ac2c => "ac2c",
            Method::Ac2cNoController => "ac2c_no_controller",
            Method::Ac2cOneRound => "ac2c_one_round",
            Method::Ac2cGnn => "ac2c_gnn",
            Method::NoComm => "no_comm",
            Method::Tarmac => "tarmac",
            Method::Sarnet => "sarnet",
            Method::Dicg => "dicg",
            Method::Dgn => "dgn",
        }
    }

    /// Every method, in the order the tables list them.
    pub const ALL: [Method; 9] = [
        Method::Ac2c,
        Method::Tarmac,
        Method::Sarnet,
        Method::Dicg,
        Method::Dgn,
        Method::Ac2cNoController,
        Method::Ac2cGnn,
        Method::Ac2cOneRound,
        Method::NoComm,
    ];

    /// The method named `s` (a config's `method` value).
    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }

    /// The actor's communication module.
    pub fn comm(self) -> Comm {
        match self {
            Method::Tarmac => Comm::Tarmac,
            Method::Sarnet => Comm::Sarnet,
            Method::Dicg => Comm::Dicg,
            Method::Dgn => Comm::Dgn,
            _ => Comm::Ac2c,
        }
    }

    /// Whether round two runs over the one-hop lists again (two rounds of one-hop, the GNN
    /// protocol of DESIGN §5, §7): AC2C-GNN and every baseline.
    pub fn one_hop_twice(self) -> bool {
        self == Method::Ac2cGnn || self.comm() != Comm::Ac2c
    }

    /// Whether the method trains AC2C's controller (only AC2C itself gates round two by it).
    pub fn has_controller(self) -> bool {
        self == Method::Ac2c
    }
}

/// `[model]`: the actor (and critic) shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Communication method (see [`Method`]): "ac2c", "ac2c_no_controller", "ac2c_one_round",
    /// "ac2c_gnn", "no_comm", or a baseline: "tarmac", "sarnet", "dicg", "dgn".
    pub method: Method,
    /// D, the hidden size of every layer and message (128 in the paper).
    pub hidden: usize,
    /// Controller threshold T: round two opens where p > T (paper: CN/PP 0.1–0.6, TJ 0.1–0.2).
    pub threshold: f32,
    /// The controller's label threshold T_label: label 1 where ‖a_I − a_II‖₂ > T_label.
    /// Negative (the default) means "the same as `threshold`".
    pub label_threshold: f32,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            method: Method::Ac2c,
            hidden: 128,
            threshold: 0.1,
            label_threshold: -1.0,
        }
    }
}

impl ModelConfig {
    /// T_label, resolved.
    pub fn label_t(&self) -> f32 {
        if self.label_threshold < 0.0 {
            self.threshold
        } else {
            self.label_threshold
        }
    }
}

/// `[train]`: the algorithm's settings. DDPG keys apply to CN/PP, REINFORCE keys to TJ.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// E, the env copies stepped at once (`--envs` overrides).
    pub envs: usize,
    /// Seed of everything random: envs, initialisation, noise, sampling (`--seed` overrides).
    pub seed: u32,
    /// Stop after this many env-steps (E per step; `--total-env-steps` overrides). 0 writes the
    /// initial checkpoint and stops (the untrained policy, for `eval`).
    pub total_env_steps: u64,
    /// Actor learning rate (Adam).
    pub lr_actor: f64,
    /// Critic learning rate (Adam, DDPG).
    pub lr_critic: f64,
    /// Global gradient-norm clip of each network's update.
    pub grad_clip: f64,
    /// Discount γ.
    pub gamma: f32,
    /// Write metrics every this many updates.
    pub log_every: u64,
    /// Also log each parameter tensor's gradient norm before clipping, `grads/<tensor>` (the
    /// checkpoint's names), averaged over the row's updates like `losses/actor_grad_norm`: a
    /// diagnostic of where a gradient explodes. Costs one norm per tensor per update.
    pub log_tensor_grad_norms: bool,
    /// Write a checkpoint every this many updates (and at the end).
    pub checkpoint_every: u64,

    // ---- DDPG (CN, PP)
    /// Replay capacity in env transitions (one env's step, all its agents).
    pub replay_size: usize,
    /// Env transitions per minibatch (B·N agent rows).
    pub batch_size: usize,
    /// Gradient updates per env step (of all E envs), when `replay_ratio` is 0.
    pub updates_per_step: usize,
    /// Env transitions sampled per env transition collected (0: off, `updates_per_step` counts
    /// the updates). Sets the updates per step of all E envs to round(replay_ratio · E /
    /// batch_size), at least 1, so a run makes the same updates per env-step at any `--envs`
    /// (the paper's CN config, 64 envs and batch 256, is replay_ratio 4).
    pub replay_ratio: f64,
    /// Env transitions in the replay before the first update.
    pub warmup_transitions: usize,
    /// Polyak coefficient τ of the target networks.
    pub tau: f64,
    /// Apply the Polyak update every this many updates (DESIGN §4: 200).
    pub target_update_period: u64,
    /// Exploration noise σ (Gaussian, on the tanh action) at the start ...
    pub noise_start: f32,
    /// ... decayed linearly to this ...
    pub noise_end: f32,
    /// ... over this fraction of `total_env_steps`.
    pub noise_decay_fraction: f64,
    /// Penalty c·mean over agent rows of Σ_u y² on the actor's pre-tanh output (MADDPG's
    /// `p_reg`, 1e-3, which takes the mean over every element: U times smaller), which keeps
    /// tanh from saturating at ±1 where its gradient vanishes.
    pub action_reg: f32,
    /// Write the loop state beside every checkpoint, in `replay.safetensors`: the replay buffer's
    /// filled part, the envs (bodies, counters), the current step and the metric accumulators, so
    /// that `--resume` continues exactly as an uninterrupted run would (same seed, same device).
    /// About 4 bytes × (2O + 2D + U + 6 + 4K) × N per stored env transition: 1.4 GB at the
    /// paper's CN sizes (100 000 transitions). `false`: no file; a resume then starts with an
    /// empty replay buffer and new episodes (not exact, and it says so).
    pub save_replay: bool,

    // ---- REINFORCE (TJ)
    /// Envs per Adam step (0: all E envs, one step per iteration). An iteration's episodes are
    /// split into groups of G envs in env order, G the largest divisor of E that is ≤ this (a
    /// fresh run whose G comes out smaller says so), each group's loss is its mean over its
    /// slot-steps, and each group takes one Adam step with the parameters the previous group
    /// left: so a run makes E / G steps per iteration, the same number of steps per env-step at
    /// any `--envs`. Groups after the first learn from episodes sampled by parameters up to
    /// E / G − 1 steps older. Without `pg_clip` there are no importance weights: on TJ medium's
    /// CPU config two groups (32 envs) learned, but sixteen (256 envs) collapsed both seeds that
    /// learn at 16 envs; with `pg_clip = 0.2` sixteen learned (README, "More envs than the
    /// config's"). The TJ configs set it to their own envs, with `pg_clip`.
    pub update_envs: usize,
    /// PPO's ratio clip ε (0, the default: plain REINFORCE). With ε > 0 the rollout keeps the
    /// log-probs of the policy that sampled each action, and the policy term becomes the
    /// clipped surrogate −min(ρA, clamp(ρ, 1 − ε, 1 + ε)A), ρ = π(a)/π_old(a): the same gradient
    /// as REINFORCE's while ρ = 1 (a single group's one pass: exactly 1 where the rollout's and
    /// the update's products round alike, as on the CPU configs, checked bit for bit; on a GPU
    /// the ratio can differ from 1 by rounding, and an AC2C gate within rounding of its
    /// threshold can flip), and none for a row whose ratio
    /// has left the clip in the direction its advantage pushes. This is what lets the later
    /// `update_envs` groups and `update_epochs` passes learn from episodes an older policy
    /// sampled. PPO's usual value is 0.2.
    pub pg_clip: f32,
    /// Passes over each iteration's episodes (1, the default). Each pass takes the iteration's
    /// E / G Adam steps again on the same episodes; more than one needs `pg_clip` > 0.
    pub update_epochs: usize,
    /// Envs per minibatch of the update (activations are recomputed per minibatch; at most
    /// the group of `update_envs`).
    pub minibatch_envs: usize,
    /// Truncation window W of backprop through time, in steps (0: the whole episode). The
    /// episode is cut into consecutive blocks of W steps from its start; a step's loss reaches
    /// back through the carried state to its block's first step only (at most W − 1
    /// transitions; W = 1: no backprop through time).
    pub bptt_window: usize,
    /// Coefficient c_v of the value-baseline loss.
    pub value_coef: f32,
    /// Coefficient c_ent of the entropy bonus.
    pub entropy_coef: f32,
    /// Rewards are multiplied by this before the returns (TJ's crash penalty −20 makes returns
    /// O(100), which drowns the entropy bonus; metrics report the unscaled reward).
    pub return_scale: f32,
    /// Arrival-rate curriculum (IC3Net's `add_rate_min` → `add_rate_max`): TJ's `p_arrive`
    /// starts at this value and ramps linearly to `[env] p_arrive` between the env-steps
    /// `curriculum_start` and `curriculum_end`. Negative: no curriculum (`[env] p_arrive` from
    /// the start).
    pub p_arrive_start: f32,
    /// Env-step where the curriculum's ramp begins (`p_arrive_start` before it).
    pub curriculum_start: u64,
    /// Env-step where the ramp reaches `[env] p_arrive` (kept after it).
    pub curriculum_end: u64,

    // ---- AC2C's gate
    /// Before this env-step, AC2C's rollouts and updates run round two for every agent (z ≡ 1,
    /// as the ablation without controller) while the controller still learns from its labels;
    /// from it on, the learned gate z = 1[p > T] acts. A row with z = 0 passes no gradient into
    /// round two, so a controller that shuts round two early leaves it untrained (TJ). 0: the
    /// learned gate from the start. `method = "ac2c"` only.
    pub gate_open_until: u64,
}

/// The largest divisor of `of` that is at most `most` (1 when `most` is 0).
pub fn divisor_up_to(of: usize, most: usize) -> usize {
    (1..=most.min(of))
        .rev()
        .find(|m| of.is_multiple_of(*m))
        .unwrap_or(1)
}

impl TrainConfig {
    /// REINFORCE's envs per Adam step at `envs` envs: all of them when `update_envs` is 0, else
    /// the largest divisor of `envs` that is at most `update_envs`.
    pub fn update_group(&self, envs: usize) -> usize {
        match self.update_envs {
            0 => envs,
            g => divisor_up_to(envs, g),
        }
    }

    /// DDPG's updates per step of all `envs` envs: `updates_per_step`, or from `replay_ratio`
    /// round(replay_ratio · envs / batch_size), at least 1.
    pub fn updates_per_env_step(&self, envs: usize) -> usize {
        if self.replay_ratio > 0.0 {
            let u = self.replay_ratio * envs as f64 / self.batch_size.max(1) as f64;
            (u.round() as usize).max(1)
        } else {
            self.updates_per_step
        }
    }

    /// The TJ arrival probability for an iteration starting at `env_steps` (the curriculum of
    /// `p_arrive_start`, or `p_final` without one).
    pub fn p_arrive_at(&self, env_steps: u64, p_final: f32) -> f32 {
        if self.p_arrive_start < 0.0 {
            return p_final;
        }
        let (a, b) = (self.curriculum_start, self.curriculum_end);
        if env_steps <= a {
            return self.p_arrive_start;
        }
        if env_steps >= b {
            return p_final;
        }
        let f = (env_steps - a) as f64 / (b - a) as f64;
        (self.p_arrive_start as f64 + (p_final as f64 - self.p_arrive_start as f64) * f) as f32
    }

    /// The gate an iteration starting at `env_steps` runs with: `Open` in place of the learned
    /// gate before `gate_open_until`, `gate` otherwise.
    pub fn gate_at(&self, env_steps: u64, gate: Gate) -> Gate {
        match gate {
            Gate::Learned { .. } if env_steps < self.gate_open_until => Gate::Open,
            g => g,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            envs: 64,
            seed: 1,
            total_env_steps: 1_000_000,
            lr_actor: 1e-4,
            lr_critic: 1e-4,
            grad_clip: 0.1,
            gamma: 0.99,
            log_every: 20,
            log_tensor_grad_norms: false,
            checkpoint_every: 500,
            replay_size: 100_000,
            batch_size: 256,
            updates_per_step: 1,
            replay_ratio: 0.0,
            warmup_transitions: 1024,
            tau: 0.01,
            target_update_period: 200,
            noise_start: 0.3,
            noise_end: 0.05,
            noise_decay_fraction: 0.5,
            action_reg: 1e-3,
            save_replay: true,
            update_envs: 0,
            pg_clip: 0.0,
            update_epochs: 1,
            minibatch_envs: 128,
            bptt_window: 0,
            value_coef: 0.5,
            entropy_coef: 0.01,
            return_scale: 1.0,
            p_arrive_start: -1.0,
            curriculum_start: 0,
            curriculum_end: 0,
            gate_open_until: 0,
        }
    }
}

/// A whole run configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct RunConfig {
    pub env: EnvConfig,
    pub model: ModelConfig,
    pub train: TrainConfig,
}

/// Deserialize a table into `T`, errors naming the table, the key and the file.
fn table<T: for<'de> Deserialize<'de> + Default>(
    doc: &toml::Table,
    name: &str,
    file: &str,
) -> Result<T> {
    match doc.get(name) {
        None => Ok(T::default()),
        Some(toml::Value::Table(t)) => {
            T::deserialize(toml::Value::Table(t.clone())).map_err(|e| {
                // serde's message for a value of the wrong type names no key: find the key by
                // reading each alone (every field has a default).
                let culprit = t.iter().find(|(k, v)| {
                    let one = toml::Table::from_iter([((*k).clone(), (*v).clone())]);
                    T::deserialize(toml::Value::Table(one)).is_err()
                });
                match culprit {
                    Some((k, v)) => anyhow::anyhow!("{file}: [{name}] {k} = {v}: {}", e.message()),
                    None => anyhow::anyhow!("{file}: [{name}]: {}", e.message()),
                }
            })
        }
        Some(_) => bail!("{file}: `{name}` must be a table ([{name}])"),
    }
}

/// What a fresh DDPG run will do ([`RunConfig::ddpg_plan`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DdpgPlan {
    /// Updates per step of all E envs ([`TrainConfig::updates_per_env_step`]).
    pub updates_per_step: usize,
    pub updates: u64,
    pub target_updates: u64,
    /// The replay's capacity in env transitions and the transitions it waits for.
    pub capacity: usize,
    pub warmup: usize,
}

impl RunConfig {
    /// Parse a config file's text; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<RunConfig> {
        let doc: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| anyhow::anyhow!("{file}: not valid TOML: {e}"))?;
        for k in doc.keys() {
            ensure!(
                matches!(k.as_str(), "env" | "model" | "train"),
                "{file}: unknown table or key `{k}` (expected [env], [model], [train])"
            );
        }
        let env = match doc.get("env") {
            Some(toml::Value::Table(t)) => {
                EnvConfig::from_toml_table(t).with_context(|| format!("{file}: [env]"))?
            }
            _ => bail!("{file}: needs an [env] table with `kind`"),
        };
        let cfg = RunConfig {
            env,
            model: table(&doc, "model", file)?,
            train: table(&doc, "train", file)?,
        };
        cfg.validate().with_context(|| file.to_string())?;
        Ok(cfg)
    }

    pub fn from_file(path: &Path) -> Result<RunConfig> {
        ensure!(
            !path.is_dir(),
            "config {0} is a folder: give a TOML file (a run folder's is {0}/config.toml)",
            path.display()
        );
        let bytes =
            std::fs::read(path).with_context(|| format!("reading config {}", path.display()))?;
        let text = String::from_utf8(bytes).map_err(|_| {
            anyhow::anyhow!(
                "config {} is not a text file (a checkpoint?): give a TOML config such as \
                 configs/coop_nav.toml",
                path.display()
            )
        })?;
        RunConfig::parse(&text, &path.display().to_string())
    }

    /// Range checks, naming the key.
    pub fn validate(&self) -> Result<()> {
        let t = &self.train;
        let m = &self.model;
        ensure!(
            m.hidden >= 1 && m.hidden <= 1024,
            "[model] hidden = {} must be in 1..=1024",
            m.hidden
        );
        ensure!(
            m.threshold.is_finite() && (0.0..1.0).contains(&m.threshold),
            "[model] threshold = {} must be in [0, 1)",
            m.threshold
        );
        ensure!(
            m.label_threshold.is_finite(),
            "[model] label_threshold must be finite"
        );
        ensure!(
            m.method != Method::Dgn || m.hidden.is_multiple_of(DGN_HEADS),
            "[model] hidden = {} must be a multiple of {DGN_HEADS} for method = \"dgn\" (its \
             attention heads)",
            m.hidden
        );
        ensure!(t.envs >= 1, "[train] envs must be ≥ 1");

        for (k, v) in [
            ("lr_actor", t.lr_actor),
            ("lr_critic", t.lr_critic),
            ("grad_clip", t.grad_clip),
        ] {
            ensure!(v.is_finite() && v > 0.0, "[train] {k} = {v} must be > 0");
        }
        ensure!(
            (0.0..=1.0).contains(&t.gamma),
            "[train] gamma = {} must be in [0, 1]",
            t.gamma
        );
        ensure!(t.log_every >= 1, "[train] log_every must be ≥ 1");
        ensure!(
            t.checkpoint_every >= 1,
            "[train] checkpoint_every must be ≥ 1"
        );
        ensure!(
            (0.0..=1.0).contains(&t.tau),
            "[train] tau = {} must be in [0, 1]",
            t.tau
        );
        ensure!(
            t.target_update_period >= 1,
            "[train] target_update_period must be ≥ 1"
        );
        ensure!(t.batch_size >= 1, "[train] batch_size must be ≥ 1");
        ensure!(
            t.updates_per_step >= 1,
            "[train] updates_per_step must be ≥ 1"
        );
        ensure!(
            t.replay_ratio.is_finite() && t.replay_ratio >= 0.0,
            "[train] replay_ratio = {} must be ≥ 0 (0: updates_per_step counts the updates)",
            t.replay_ratio
        );
        ensure!(
            t.replay_ratio == 0.0 || t.updates_per_step == 1,
            "[train] replay_ratio = {} and updates_per_step = {} both set the updates per step; \
             keep one (replay_ratio scales with --envs, updates_per_step does not)",
            t.replay_ratio,
            t.updates_per_step
        );
        ensure!(t.replay_size >= 1, "[train] replay_size must be ≥ 1");
        ensure!(
            t.noise_start >= 0.0 && t.noise_end >= 0.0,
            "[train] noise_start and noise_end must be ≥ 0"
        );
        ensure!(
            (0.0..=1.0).contains(&t.noise_decay_fraction),
            "[train] noise_decay_fraction must be in [0, 1]"
        );
        ensure!(
            t.action_reg.is_finite() && t.action_reg >= 0.0,
            "[train] action_reg = {} must be ≥ 0",
            t.action_reg
        );
        ensure!(
            t.return_scale.is_finite() && t.return_scale > 0.0,
            "[train] return_scale = {} must be > 0",
            t.return_scale
        );
        ensure!(t.minibatch_envs >= 1, "[train] minibatch_envs must be ≥ 1");
        ensure!(
            t.value_coef >= 0.0 && t.entropy_coef >= 0.0,
            "[train] value_coef and entropy_coef must be ≥ 0"
        );
        ensure!(
            t.gate_open_until == 0 || m.method == Method::Ac2c,
            "[train] gate_open_until = {} holds AC2C's learned gate open; method = \"{}\" has \
             no learned gate (remove the key)",
            t.gate_open_until,
            m.method.name()
        );
        let reinforce = self.algo() == "reinforce";
        ensure!(
            t.replay_ratio == 0.0 || !reinforce,
            "[train] replay_ratio = {} sets DDPG's updates; {} trains with REINFORCE (remove it, \
             or set update_envs)",
            t.replay_ratio,
            self.env.kind()
        );
        ensure!(
            t.update_envs == 0 || reinforce,
            "[train] update_envs = {} groups REINFORCE's envs; {} trains with DDPG (remove it, \
             or set replay_ratio)",
            t.update_envs,
            self.env.kind()
        );
        for (key, value, set) in [
            (
                "update_epochs",
                t.update_epochs.to_string(),
                t.update_epochs != 1,
            ),
            ("pg_clip", t.pg_clip.to_string(), t.pg_clip != 0.0),
        ] {
            ensure!(
                !set || reinforce,
                "[train] {key} = {value} is REINFORCE's; {} trains with DDPG (remove it)",
                self.env.kind()
            );
        }
        ensure!(
            t.pg_clip.is_finite() && (0.0..1.0).contains(&t.pg_clip),
            "[train] pg_clip = {} must be in [0, 1) (0: plain REINFORCE; PPO's usual 0.2)",
            t.pg_clip
        );
        ensure!(
            t.update_epochs >= 1,
            "[train] update_epochs = 0: the passes over each iteration's episodes must be ≥ 1"
        );
        ensure!(
            t.update_epochs == 1 || t.pg_clip > 0.0,
            "[train] update_epochs = {} passes over the same episodes with no ratio clip: every \
             pass after the first learns from a policy it no longer is; set pg_clip (PPO's 0.2) \
             or update_epochs = 1",
            t.update_epochs
        );
        if t.p_arrive_start >= 0.0 {
            ensure!(
                matches!(self.env, EnvConfig::TrafficJunction(_)),
                "[train] p_arrive_start = {} is a Traffic Junction curriculum; remove it for {} \
                 (or set it negative)",
                t.p_arrive_start,
                self.env.kind()
            );
            ensure!(
                t.p_arrive_start <= 1.0,
                "[train] p_arrive_start = {} must be in [0, 1] (negative: no curriculum)",
                t.p_arrive_start
            );
            ensure!(
                t.curriculum_end >= t.curriculum_start,
                "[train] curriculum_end = {} must be ≥ curriculum_start = {}",
                t.curriculum_end,
                t.curriculum_start
            );
        }
        Ok(())
    }

    /// The env config for fresh episodes of the trained task (eval, rollouts of a run): the
    /// same, except that CN pins its landmark layout to the training seed, so a new env seed
    /// changes the episodes but not the landmarks the policy learned.
    pub fn env_for_new_episodes(&self) -> EnvConfig {
        let mut env = self.env.clone();
        if let EnvConfig::CoopNav(c) = &mut env {
            c.layout_seed.get_or_insert(self.train.seed);
        }
        env
    }

    /// The actor's sizes for this config's task and model (a value head where the actions are
    /// discrete: REINFORCE's baseline).
    pub fn actor_dims(&self) -> ActorDims {
        let spec = self.env.spec();
        ActorDims {
            agents: spec.agents,
            obs: spec.obs,
            hidden: self.model.hidden,
            actions: spec.actions.width(),
            value_head: matches!(spec.actions, ActionSpace::Discrete { .. }),
            comm: self.model.method.comm(),
        }
    }

    /// DDPG's plan for a fresh run: the updates `total_env_steps` gives at `envs` envs, with
    /// [`TrainConfig::updates_per_env_step`] updates per step of all E envs from the step the replay first holds
    /// the warm-up's transitions (`max(warmup_transitions, min(batch_size, capacity))`), and the
    /// target-network updates among them.
    pub fn ddpg_plan(&self) -> DdpgPlan {
        let t = &self.train;
        let e = t.envs.max(1);
        let steps = t.total_env_steps.div_ceil(e as u64);
        // `ddpg::run` sizes the replay, waits for it and updates by this plan.
        let capacity = (t.replay_size / e).max(1) * e;
        let warmup = t.warmup_transitions.max(t.batch_size.min(capacity));
        let updates_per_step = t.updates_per_env_step(e);
        let updates = if warmup > capacity {
            0
        } else {
            let first = warmup.div_ceil(e).max(1) as u64;
            steps.saturating_sub(first - 1) * updates_per_step as u64
        };
        DdpgPlan {
            updates_per_step,
            updates,
            target_updates: updates / t.target_update_period.max(1),
            capacity,
            warmup,
        }
    }

    /// REINFORCE's plan for a fresh run: (iterations, Adam steps) that `total_env_steps` gives at
    /// `envs` envs, one episode of every env per iteration and E / G steps per pass (G the
    /// `update_envs` group, the largest divisor of E at most it; all E when 0), `update_epochs`
    /// passes per iteration.
    pub fn reinforce_plan(&self) -> (u64, u64) {
        let t = &self.train;
        let e = t.envs.max(1);
        let per_iter = (e * self.env.spec().episode_len as usize).max(1) as u64;
        let iterations = t.total_env_steps.div_ceil(per_iter);
        let per_iteration = (e / t.update_group(e) * t.update_epochs) as u64;
        (iterations, iterations * per_iteration)
    }

    /// The algorithm the env's action space implies.
    pub fn algo(&self) -> &'static str {
        match self.env.spec().actions {
            ActionSpace::Continuous { .. } => "ddpg",
            ActionSpace::Discrete { .. } => "reinforce",
        }
    }

    /// The resolved config as TOML (written into the run folder; parses back to `self`).
    pub fn to_toml(&self) -> String {
        let mut doc = toml::Table::new();
        let env = match &self.env {
            EnvConfig::CoopNav(c) => toml::Value::try_from(c),
            EnvConfig::PredatorPrey(c) => toml::Value::try_from(c),
            EnvConfig::TrafficJunction(c) => toml::Value::try_from(c),
        };
        let mut env = env.expect("env config serialises to TOML");
        if let toml::Value::Table(t) = &mut env {
            t.insert("kind".into(), self.env.kind().into());
        }
        doc.insert("env".into(), env);
        doc.insert(
            "model".into(),
            toml::Value::try_from(&self.model).expect("model config"),
        );
        doc.insert(
            "train".into(),
            toml::Value::try_from(&self.train).expect("train config"),
        );
        toml::to_string(&doc).expect("config serialises")
    }

    /// The resolved config as JSON (safetensors metadata, metrics headers).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "env": self.env.to_json(),
            "model": serde_json::to_value(&self.model).expect("model config"),
            "train": serde_json::to_value(&self.train).expect("train config"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_unknown_keys() {
        let text = "[env]\nkind = \"coop_nav\"\n[train]\nenvs = 8\n";
        let c = RunConfig::parse(text, "t.toml").unwrap();
        assert_eq!(c.train.envs, 8);
        let back = RunConfig::parse(&c.to_toml(), "back.toml").unwrap();
        assert_eq!(back, c);
        let err = RunConfig::parse(
            "[env]\nkind = \"coop_nav\"\n[train]\nlr = 1.0\n",
            "bad.toml",
        )
        .unwrap_err();
        let msg = format!("{err:#}");
        assert!(msg.contains("bad.toml") && msg.contains("lr"), "{msg}");
        let err =
            RunConfig::parse("[env]\nkind = \"coop_nav\"\n[trian]\n", "bad.toml").unwrap_err();
        assert!(format!("{err:#}").contains("trian"));
    }

    /// A value of the wrong type names its table, key and value (serde's message alone does not).
    #[test]
    fn a_wrong_type_names_its_key() {
        for (body, want) in [
            (
                "[train]\nenvs = 8\nlr_actor = \"3e-3\"\n",
                "[train] lr_actor = \"3e-3\"",
            ),
            ("[train]\nenvs = 64.0\n", "[train] envs = 64.0"),
            (
                "[train]\ntotal_env_steps = -5\n",
                "[train] total_env_steps = -5",
            ),
            ("[model]\nhidden = -1\n", "[model] hidden = -1"),
            (
                "[model]\nthreshold = \"0.3\"\n",
                "[model] threshold = \"0.3\"",
            ),
            (
                "[model]\nmethod = \"ac2cc\"\n",
                "[model] method = \"ac2cc\"",
            ),
        ] {
            let text = format!("[env]\nkind = \"coop_nav\"\n{body}");
            let msg = format!("{:#}", RunConfig::parse(&text, "bad.toml").unwrap_err());
            assert!(msg.starts_with("bad.toml: ") && msg.contains(want), "{msg}");
        }
    }

    #[test]
    fn p_arrive_curriculum_ramps_and_is_tj_only() {
        let text = "[env]\nkind = \"tj_medium\"\n[train]\np_arrive_start = 0.05\n\
                    curriculum_start = 100\ncurriculum_end = 300\n";
        let c = RunConfig::parse(text, "t.toml").unwrap();
        let t = &c.train;
        assert_eq!(t.p_arrive_at(0, 0.2), 0.05);
        assert_eq!(t.p_arrive_at(100, 0.2), 0.05);
        assert!((t.p_arrive_at(200, 0.2) - 0.125).abs() < 1e-7);
        assert_eq!(t.p_arrive_at(300, 0.2), 0.2);
        assert_eq!(t.p_arrive_at(10_000, 0.2), 0.2);
        // The resolved config keeps the schedule.
        assert_eq!(RunConfig::parse(&c.to_toml(), "back.toml").unwrap(), c);
        // Off by default: the env's rate from the start.
        let off = TrainConfig::default();
        assert_eq!(off.p_arrive_at(0, 0.2), 0.2);
        // A start equal to the end is a step at that env-step.
        let step = "[env]\nkind = \"tj_medium\"\n[train]\np_arrive_start = 0.0\n\
                    curriculum_start = 50\ncurriculum_end = 50\n";
        let c = RunConfig::parse(step, "t.toml").unwrap();
        assert_eq!(c.train.p_arrive_at(50, 0.2), 0.0);
        assert_eq!(c.train.p_arrive_at(51, 0.2), 0.2);
        for (bad, key) in [
            (
                "[env]\nkind = \"coop_nav\"\n[train]\np_arrive_start = 0.1\n",
                "Traffic Junction",
            ),
            (
                "[env]\nkind = \"tj_medium\"\n[train]\np_arrive_start = 1.5\n",
                "p_arrive_start",
            ),
            (
                "[env]\nkind = \"tj_medium\"\n[train]\np_arrive_start = 0.1\n\
                 curriculum_start = 9\ncurriculum_end = 3\n",
                "curriculum_end",
            ),
        ] {
            let err = RunConfig::parse(bad, "bad.toml").unwrap_err();
            let msg = format!("{err:#}");
            assert!(msg.contains("bad.toml") && msg.contains(key), "{msg}");
        }
    }

    #[test]
    fn gate_open_until_holds_only_the_learned_gate_open() {
        let text = "[env]\nkind = \"tj_medium\"\n[train]\ngate_open_until = 1000\n";
        let c = RunConfig::parse(text, "t.toml").unwrap();
        let t = &c.train;
        let learned = Gate::Learned { threshold: 0.1 };
        assert_eq!(t.gate_at(0, learned), Gate::Open);
        assert_eq!(t.gate_at(999, learned), Gate::Open);
        assert_eq!(t.gate_at(1000, learned), learned);
        // The ablations' fixed gates are theirs throughout.
        assert_eq!(t.gate_at(0, Gate::Closed), Gate::Closed);
        assert_eq!(t.gate_at(0, Gate::Open), Gate::Open);
        assert_eq!(TrainConfig::default().gate_at(0, learned), learned);
        assert_eq!(RunConfig::parse(&c.to_toml(), "back.toml").unwrap(), c);
        let bad = "[env]\nkind = \"tj_medium\"\n[model]\nmethod = \"no_comm\"\n\
                   [train]\ngate_open_until = 10\n";
        let msg = format!("{:#}", RunConfig::parse(bad, "bad.toml").unwrap_err());
        assert!(
            msg.contains("bad.toml") && msg.contains("gate_open_until") && msg.contains("no_comm"),
            "{msg}"
        );
    }

    #[test]
    fn replay_ratio_and_update_envs_scale_with_the_envs_on_their_algorithm_only() {
        let cn = "[env]\nkind = \"coop_nav\"\n[train]\nbatch_size = 256\nreplay_ratio = 4.0\n";
        let c = RunConfig::parse(cn, "t.toml").unwrap();
        let t = &c.train;
        assert_eq!(t.updates_per_env_step(64), 1);
        assert_eq!(t.updates_per_env_step(4096), 64);
        assert_eq!(t.updates_per_env_step(96), 2, "1.5 rounds to 2");
        assert_eq!(t.updates_per_env_step(8), 1, "at least one");
        assert_eq!(TrainConfig::default().updates_per_env_step(4096), 1);
        assert_eq!(RunConfig::parse(&c.to_toml(), "back.toml").unwrap(), c);
        for (bad, keys) in [
            (
                "[env]\nkind = \"coop_nav\"\n[train]\nreplay_ratio = 4.0\nupdates_per_step = 2\n",
                ["replay_ratio", "updates_per_step"],
            ),
            (
                "[env]\nkind = \"coop_nav\"\n[train]\nreplay_ratio = -1.0\n",
                ["replay_ratio", "≥ 0"],
            ),
            (
                "[env]\nkind = \"tj_medium\"\n[train]\nreplay_ratio = 4.0\n",
                ["replay_ratio", "REINFORCE"],
            ),
            (
                "[env]\nkind = \"predator_prey\"\n[train]\nupdate_envs = 16\n",
                ["update_envs", "DDPG"],
            ),
            (
                "[env]\nkind = \"coop_nav\"\n[train]\npg_clip = 5.0\n",
                ["pg_clip = 5", "DDPG (remove it)"],
            ),
            (
                "[env]\nkind = \"coop_nav\"\n[train]\nupdate_epochs = 2\npg_clip = 0.2\n",
                ["update_epochs", "DDPG"],
            ),
            (
                "[env]\nkind = \"tj_medium\"\n[train]\nupdate_epochs = 2\n",
                ["update_epochs = 2", "pg_clip"],
            ),
            (
                "[env]\nkind = \"tj_medium\"\n[train]\npg_clip = 1.0\n",
                ["pg_clip = 1", "[0, 1)"],
            ),
            (
                "[env]\nkind = \"tj_medium\"\n[train]\nupdate_epochs = 0\n",
                ["update_epochs = 0", "≥ 1"],
            ),
        ] {
            let msg = format!("{:#}", RunConfig::parse(bad, "bad.toml").unwrap_err());
            assert!(
                msg.contains("bad.toml") && keys.iter().all(|k| msg.contains(k)),
                "{msg}"
            );
        }
        let tj = "[env]\nkind = \"tj_medium\"\n[train]\nupdate_envs = 16\npg_clip = 0.2\n\
                  update_epochs = 3\nenvs = 64\ntotal_env_steps = 7680\n";
        let c = RunConfig::parse(tj, "t.toml").unwrap();
        assert_eq!(RunConfig::parse(&c.to_toml(), "back.toml").unwrap(), c);
        // 7 680 env-steps of 64 envs × 60 steps: 2 iterations of 4 groups × 3 passes.
        assert_eq!(c.reinforce_plan(), (2, 24));
    }
}
