//! `ac2c-gpu eval --run runs/NAME`: the trained actor acting greedily (tanh of the policy output
//! for forces, argmax for TJ), the controller's gate as in execution (threshold from the config
//! or `--threshold`), on fresh envs with a seed of their own. Reports TJ's success rate, reward
//! per agent per step, communication overhead in 10⁵ bits per timestep and the opening rate,
//! with mean ± std over episodes.
//!
//! The reference policies (`--random`, `--zero`, `--planner`) ignore any actor, so they can also
//! measure a config's env without a run (`eval --config C`): what a setting gives with no
//! learning, and (TJ's centralized greedy planner) with full information and a simple rule.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::env::batch::{ActionSpace, EnvBackend, EnvBatch};
use crate::rollout::RolloutPolicy;
use crate::train::checkpoint::Checkpoint;
use crate::train::config::RunConfig;
use crate::train::policy::ActorPolicy;
use crate::train::{checkpoint_path, mean_std};

/// Where `eval` takes the task (and the actor) from.
#[derive(Clone, Debug)]
pub enum EvalFrom {
    /// A run folder: its config.toml and checkpoint.safetensors.
    Run(PathBuf),
    /// A config file: its env and seed only, for a reference policy (no checkpoint is read, and
    /// the policy must not be [`EvalPolicy::Actor`]).
    Config(PathBuf),
}

impl EvalFrom {
    /// The run folder or the config file.
    pub fn path(&self) -> &Path {
        match self {
            EvalFrom::Run(p) | EvalFrom::Config(p) => p,
        }
    }
}

/// `ac2c-gpu eval` options.
#[derive(Clone, Debug)]
pub struct EvalArgs {
    pub from: EvalFrom,
    pub episodes: usize,
    /// Envs stepped at once (default: the run's or the config's, at most `episodes`).
    pub envs: Option<usize>,
    /// Override the controller threshold T.
    pub threshold: Option<f32>,
    /// Env seed (default: the run's or the config's seed + 1 000 003, so evaluation episodes are
    /// not training's).
    pub seed: Option<u32>,
    /// Who acts: the run's actor, or a reference policy that ignores it.
    pub policy: EvalPolicy,
}

/// The policy `eval` measures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EvalPolicy {
    /// The run's trained actor, greedy, gated as in execution.
    #[default]
    Actor,
    /// At random: TJ gas/brake with probability ½ each; CN/PP a force N(0, 1) per axis, clipped
    /// to [−1, 1] by the env. No communication is counted.
    Random,
    /// The zero action: TJ always gas, CN/PP no force. No communication is counted.
    Zero,
    /// TJ's centralized greedy planner ([`crate::env::traffic_junction::planner`]): it reads
    /// every car's state each step (on the GPU a read-back per step). No communication is
    /// counted. An error on CN and PP.
    Planner,
}

impl EvalPolicy {
    /// The name `eval` reports as the method.
    pub fn name(self) -> Option<&'static str> {
        match self {
            EvalPolicy::Actor => None,
            EvalPolicy::Random => Some("random"),
            EvalPolicy::Zero => Some("zero"),
            EvalPolicy::Planner => Some("planner"),
        }
    }
}

/// What `eval` measures (`--json` prints it as one object).
#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalResult {
    pub env: String,
    pub method: String,
    pub threshold: f32,
    pub episodes: u64,
    /// TJ: fraction of episodes without a collision (None for CN/PP).
    pub success_rate: Option<f64>,
    pub success_rate_std: Option<f64>,
    /// TJ: colliding car-steps per episode (None for CN/PP).
    pub collisions_per_episode: Option<f64>,
    /// Mean over episodes of (Σ reward) / (active agent-steps).
    pub reward_per_agent_step: f64,
    pub reward_per_agent_step_std: f64,
    /// Messages per timestep per env in 10⁵ bits (the method's protocol: DESIGN §5).
    pub comm_overhead_1e5_bits: f64,
    pub opening_rate: f64,
    pub device: String,
}

/// Load a run's config and its actor parameters.
pub fn load_run(run: &Path) -> Result<(RunConfig, Checkpoint)> {
    anyhow::ensure!(
        run.is_dir(),
        "{} is not a run folder ({}): give the --out of a `train` run",
        run.display(),
        if run.exists() {
            "a file"
        } else {
            "no such folder"
        }
    );
    let cfg_path = run.join("config.toml");
    anyhow::ensure!(
        cfg_path.exists(),
        "{} is not a run folder (no config.toml): give the --out of a `train` run",
        run.display()
    );
    let cfg = RunConfig::from_file(&cfg_path)?;
    let ck_path = checkpoint_path(run);
    anyhow::ensure!(
        ck_path.exists(),
        "{} has no checkpoint.safetensors: its run stopped before its first checkpoint \
         (every {} updates, [train] checkpoint_every). Train it again (delete the folder, or \
         give another --out); `train --total-env-steps 0` writes the untrained policy's",
        run.display(),
        cfg.train.checkpoint_every
    );
    let ck = Checkpoint::read(&ck_path)?;
    Ok((cfg, ck))
}

pub fn eval<B: EnvBackend>(be: &B, args: &EvalArgs) -> Result<EvalResult> {
    anyhow::ensure!(
        args.episodes >= 1,
        "eval --episodes 0: give at least 1 (the default is 20 000)"
    );
    anyhow::ensure!(
        args.envs != Some(0),
        "eval --envs 0: give at least 1 (the envs stepped at once; the default is the run's)"
    );
    if let Some(t) = args.threshold {
        anyhow::ensure!(
            t.is_finite() && (0.0..=1.0).contains(&t),
            "eval --threshold {t}: the gate's threshold must be in [0, 1] (round two opens where \
             the controller's p > T: 0 opens it for every agent, 1 for none)"
        );
    }
    let (cfg, ck) = match &args.from {
        EvalFrom::Run(run) => {
            let (cfg, ck) = load_run(run)?;
            (cfg, Some((run, ck)))
        }
        EvalFrom::Config(path) => {
            anyhow::ensure!(
                args.policy != EvalPolicy::Actor,
                "eval --config {}: a config has no trained actor to evaluate; give --random, \
                 --zero or --planner to measure a reference policy on its env, or --run \
                 runs/NAME for a trained one",
                path.display()
            );
            (RunConfig::from_file(path)?, None)
        }
    };
    let source = args.from.path().display();
    let planner_layout = match (&cfg.env, args.policy) {
        (crate::env::batch::EnvConfig::TrafficJunction(c), EvalPolicy::Planner) => {
            Some(crate::env::traffic_junction::TjLayout::new(c.kind, c.dim))
        }
        (env, EvalPolicy::Planner) => anyhow::bail!(
            "eval --planner: the planner drives Traffic Junction only, and {source} is {} \
             (use --random or --zero there)",
            env.kind()
        ),
        _ => None,
    };
    let spec = cfg.env.spec();
    let (n, o, u, d) = (
        spec.agents,
        spec.obs,
        spec.actions.width(),
        cfg.model.hidden,
    );
    let discrete = matches!(spec.actions, ActionSpace::Discrete { .. });
    let threshold = args.threshold.unwrap_or(cfg.model.threshold);
    let method = cfg.model.method;

    let episodes = args.episodes;
    let e = args.envs.unwrap_or(cfg.train.envs).min(episodes);
    let seed = args.seed.unwrap_or(cfg.train.seed.wrapping_add(1_000_003));
    let env_cfg = cfg.env_for_new_episodes();
    let mut env: Box<dyn EnvBatch<B>> = be.make_env(&env_cfg, e, seed)?;
    // The trained actor acts through the same code as `rollout --policy RUN` (greedy, gated,
    // GRU state carried where keep = 1).
    let mut policy = match &ck {
        Some((run, ck)) if args.policy == EvalPolicy::Actor => Some(ActorPolicy::from_run(
            be,
            run,
            &cfg,
            ck,
            &env_cfg,
            e,
            args.threshold,
        )?),
        _ => None,
    };
    let mut planned = vec![0u32; if planner_layout.is_some() { e * n } else { 0 }];
    let rows = e * n;
    let obs = be.zeros(rows * o, "eval.obs");
    let keep = be.zeros(rows, "eval.keep");
    let act = be.zeros(if discrete { rows } else { rows * u }, "eval.act");
    let reward = be.zeros(rows, "eval.reward");
    let done = be.zeros(e, "eval.done");
    let active_f = be.zeros(rows, "eval.active");
    let rew_acc = be.zeros(rows, "eval.reward_acc");
    let act_acc = be.zeros(rows, "eval.active_acc");

    let rounds = episodes.div_ceil(e);
    let (mut per_ep_reward, mut successes, mut eps, mut collisions) =
        (Vec::new(), 0u64, 0u64, 0u64);
    let zeros = be.zeros(rows * u, "eval.zero_logits");
    for round in 0..rounds {
        be.clear(&rew_acc);
        be.clear(&act_acc);
        for t in 0..spec.episode_len as usize {
            env.observe(be, &obs, &keep);
            env.build_lists(be);
            let a = match args.policy {
                EvalPolicy::Actor => {
                    let policy = policy.as_mut().expect("a run's actor");
                    let a = policy.act(be, &obs, &keep, &env.lists(), t);
                    env.accumulate_cost(be, Some(policy.z()));
                    a
                }
                EvalPolicy::Random => {
                    let key = [seed, crate::env::stream::POLICY, round as u32, t as u32];
                    if discrete {
                        be.categorical_sample(&zeros, &act, rows, u, key, 0);
                    } else {
                        be.clear(&act);
                        be.gaussian_noise(&act, rows * u, key, 1.0, 0);
                    }
                    env.accumulate_cost(be, None);
                    act.clone()
                }
                EvalPolicy::Zero => {
                    be.clear(&act);
                    env.accumulate_cost(be, None);
                    act.clone()
                }
                EvalPolicy::Planner => {
                    let lay = planner_layout.as_ref().expect("a TJ layout");
                    let state = env.save_state(be)?;
                    let cars = state
                        .tensors
                        .iter()
                        .find(|t| t.name == "env.cars")
                        .context("the TJ env state has no env.cars")?;
                    crate::env::traffic_junction::planner::planner_actions(
                        lay,
                        &cars.words,
                        e,
                        n,
                        &mut planned,
                    );
                    be.write_u32(&act, &planned);
                    env.accumulate_cost(be, None);
                    act.clone()
                }
            };
            be.cast_u32_f32(&env.active(), &active_f, rows);
            be.add(&active_f, &act_acc, rows, 1.0);
            env.step(be, &a, &reward, &done);
            be.add(&reward, &rew_acc, rows, 1.0);
            be.submit();
        }
        let (ra, aa) = (be.read(&rew_acc), be.read(&act_acc));
        for env_i in 0..e {
            let s = env_i * n..(env_i + 1) * n;
            let r: f64 = ra[s.clone()].iter().map(|&x| x as f64).sum();
            let a: f64 = aa[s].iter().map(|&x| x as f64).sum();
            per_ep_reward.push(if a > 0.0 { r / a } else { 0.0 });
        }
        let st = env.take_stats(be);
        successes += st.successes;
        eps += st.episodes;
        collisions += st.collisions;
    }
    let cost = env.take_cost(be).report(crate::env::graph::msg_bits(d), e);
    let (rm, rs) = mean_std(&per_ep_reward);
    let (success_rate, success_rate_std) = if discrete {
        let p = successes as f64 / eps.max(1) as f64;
        (Some(p), Some((p * (1.0 - p)).sqrt()))
    } else {
        (None, None)
    };
    let comm = if args.policy != EvalPolicy::Actor {
        0.0
    } else {
        crate::train::comm_overhead(method, &cost)
    };
    Ok(EvalResult {
        env: cfg.env.kind().into(),
        method: args.policy.name().unwrap_or(method.name()).into(),
        threshold,
        episodes: per_ep_reward.len() as u64,
        success_rate,
        success_rate_std,
        collisions_per_episode: discrete.then(|| collisions as f64 / eps.max(1) as f64),
        reward_per_agent_step: rm,
        reward_per_agent_step_std: rs,
        comm_overhead_1e5_bits: comm,
        opening_rate: cost.opening_rate,
        device: be.describe(),
    })
}

impl EvalResult {
    /// The table `eval` prints.
    pub fn table(&self) -> String {
        let mut s = format!(
            "env {}  method {}  T = {}  episodes {}  ({})\n",
            self.env, self.method, self.threshold, self.episodes, self.device
        );
        if let (Some(p), Some(sd)) = (self.success_rate, self.success_rate_std) {
            s += &format!(
                "  success rate            {:7.2} % ± {:.2}\n",
                100.0 * p,
                100.0 * sd
            );
        }
        if let Some(c) = self.collisions_per_episode {
            s += &format!("  collisions per episode  {c:9.3}\n");
        }
        s += &format!(
            "  reward per agent-step   {:9.4} ± {:.4}\n",
            self.reward_per_agent_step, self.reward_per_agent_step_std
        );
        s += &format!(
            "  comm overhead (1e5 bits per step) {:.3}\n",
            self.comm_overhead_1e5_bits
        );
        s += &format!("  opening rate            {:7.3}\n", self.opening_rate);
        s
    }
}
