//! `ac2c-gpu bench rollout`: what acting costs. Per step of E envs: observe + neighbour lists +
//! cost accounting + env step ("env") and the config's actor acting as `eval` and `rollout
//! --policy` do ("actor": [`ActorPolicy`], so the method's lists, the GRU reset where keep = 0,
//! the greedy action, and the gate as configured: AC2C's controller really skips round two
//! where z = 0), with random initial weights (the untrained controller opens round two
//! everywhere) or a trained run's (`--policy`).
//! Reported as agent-steps/s with the share of time in each phase; on the GPU each phase is
//! closed by a sync so it can be timed (which costs a little throughput).

use std::time::Instant;

use anyhow::Context;

use crate::env::batch::EnvBackend;
use crate::model::actor;
use crate::model::init::init_uniform;
use crate::rollout::RolloutPolicy;
use crate::train::checkpoint::Checkpoint;
use crate::train::checkpoint_path;
use crate::train::config::RunConfig;
use crate::train::policy::ActorPolicy;

/// One measurement.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RolloutBench {
    pub suite: &'static str,
    pub env: String,
    pub method: String,
    pub backend: String,
    pub envs: usize,
    pub agents: usize,
    pub agent_steps_per_s: f64,
    pub env_steps_per_s: f64,
    /// Fraction of the time in env stepping (observe, lists, cost, step) and in the actor.
    pub share_env: f64,
    pub share_actor: f64,
    /// Fraction of agent-steps with round two opened.
    pub opening_rate: f64,
    /// Communication overhead under the method's protocol (10⁵ bits per timestep, DESIGN §5).
    pub comm_overhead_1e5_bits: f64,
    /// GPU backend: compute dispatches recorded and bytes read back to the host per timed step
    /// (env and actor together); None on the CPU.
    pub dispatches_per_step: Option<f64>,
    pub bytes_read_back_per_step: Option<f64>,
}

/// Measure `steps` steps (after 3 warm-up steps) of `cfg`'s task at E = `envs`, with random
/// initial weights or, given `weights` (a run folder and its checkpoint), the trained actor's.
pub fn rollout<B: EnvBackend>(
    be: &B,
    cfg: &RunConfig,
    envs: usize,
    steps: usize,
    weights: Option<(&std::path::Path, &Checkpoint)>,
) -> anyhow::Result<RolloutBench> {
    let dims = cfg.actor_dims();
    let (n, o, d) = (dims.agents, dims.obs, dims.hidden);
    let lay = actor::layout("actor", &dims);
    let init = match weights {
        Some((run, ck)) => ck.read_flat("", &lay, &checkpoint_path(run).display().to_string())?,
        None => init_uniform(&lay, 7, |name, _| actor::init_bound("actor", &dims, name)),
    };
    // The acting path of `eval` and `rollout --policy`: the method's lists, h reset where
    // keep = 0, the greedy action.
    let name = cfg.model.method.name().to_string();
    let mut policy = ActorPolicy::with_params(be, name, cfg, &init, envs, None);
    let mut env = be.make_env(&cfg.env, envs, 1)?;
    let rows = envs * n;
    let obs = be.zeros(rows * o, "bench.obs");
    let keep = be.zeros(rows, "bench.keep");
    let reward = be.zeros(rows, "bench.reward");
    let done = be.zeros(envs, "bench.done");
    let (mut t_env, mut t_actor) = (0.0f64, 0.0f64);
    let mut counters = None;
    for s in 0..steps + 3 {
        if s == 3 {
            t_env = 0.0;
            t_actor = 0.0;
            env.take_cost(be);
            counters = be.device_counters();
        }
        let t0 = Instant::now();
        env.observe(be, &obs, &keep);
        env.build_lists(be);
        be.sync();
        let t1 = Instant::now();
        let act = policy.act(be, &obs, &keep, &env.lists(), s);
        be.sync();
        let t2 = Instant::now();
        // z holds the gate the forward ran with (0/1 for every gate mode).
        env.accumulate_cost(be, Some(policy.z()));
        env.step(be, &act, &reward, &done);
        be.sync();
        let t3 = Instant::now();
        t_env += (t1 - t0 + (t3 - t2)).as_secs_f64();
        t_actor += (t2 - t1).as_secs_f64();
    }
    // Before the cost's read-back, which is the bench's, not a step's.
    let per_step = crate::train::counts_per(counters, be.device_counters(), steps as u64);
    let cost = env
        .take_cost(be)
        .report(crate::env::graph::msg_bits(d), envs);
    let total = t_env + t_actor;
    Ok(RolloutBench {
        suite: "rollout",
        env: cfg.env.kind().into(),
        method: cfg.model.method.name().into(),
        backend: be.describe(),
        envs,
        agents: n,
        agent_steps_per_s: (steps * rows) as f64 / total,
        env_steps_per_s: (steps * envs) as f64 / total,
        share_env: t_env / total,
        share_actor: t_actor / total,
        opening_rate: cost.opening_rate,
        comm_overhead_1e5_bits: crate::train::comm_overhead(cfg.model.method, &cost),
        dispatches_per_step: per_step.map(|p| p.0),
        bytes_read_back_per_step: per_step.map(|p| p.1),
    })
}

/// One `bench update` measurement.
#[derive(Clone, Debug, serde::Serialize)]
pub struct UpdateBench {
    pub suite: &'static str,
    pub env: String,
    pub backend: String,
    /// Env transitions per update (B) and agent rows per update (B·N).
    pub batch: usize,
    pub rows: usize,
    pub updates: u64,
    pub agent_samples_per_s: f64,
    pub updates_per_s: f64,
    /// Share of the training loop's time spent in updates (the rest: acting and storing).
    pub update_share: f64,
    /// The acting steps' opening rate in the run's last log window (the learned gate's share of
    /// rows with round two open; the updates' forwards gate the same way, so their round two and
    /// the controller's labels cost more or less with it).
    pub opening_rate: f64,
    /// GPU backend: dispatches and bytes read back to the host per training step (one acting
    /// step and its update) over the timed updates, as the run's `perf/` metrics count them;
    /// None on the CPU.
    pub dispatches_per_update: Option<f64>,
    pub bytes_read_back_per_update: Option<f64>,
}

/// `bench update`'s counts: B ≥ 1 env transitions per update and at least one timed update.
pub fn check_update_args(batch: usize, updates: u64) -> anyhow::Result<()> {
    anyhow::ensure!(
        batch >= 1,
        "bench update --batch {batch}: give B ≥ 1 env transitions per update (e.g. --batch 1024)"
    );
    anyhow::ensure!(
        updates >= 1,
        "bench update --updates {updates}: give at least 1 timed update (e.g. --updates 20)"
    );
    Ok(())
}

/// A temporary folder, removed when dropped (on an error or a panic too).
struct TempDir(std::path::PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Time `updates` DDPG updates of B = `batch` env transitions on `cfg`'s task (CN or PP), inside
/// a real training run (temporary run folder): target actor and critic, critic step, actor step
/// through the critic, controller step, Polyak; E = 64 envs feed the replay, one update per step.
/// From fresh networks (the untrained controller opens every gate), or with `trained` (a run
/// folder and its checkpoint, whose config `cfg` is) from that run's actor, critic, their
/// targets and Adam moments, so the gates open as trained; the replay fills anew either way.
pub fn update<B: EnvBackend>(
    be: &B,
    cfg: &RunConfig,
    batch: usize,
    updates: u64,
    trained: Option<(&std::path::Path, &Checkpoint)>,
) -> anyhow::Result<UpdateBench> {
    check_update_args(batch, updates)?;
    anyhow::ensure!(
        cfg.algo() == "ddpg",
        "bench update: {} trains with REINFORCE, not DDPG",
        cfg.env.kind()
    );
    let mut c = cfg.clone();
    let t = &mut c.train;
    t.envs = 64;
    t.batch_size = batch;
    t.warmup_transitions = batch;
    t.replay_size = t.replay_size.max(4 * batch);
    t.updates_per_step = 1;
    t.replay_ratio = 0.0;
    t.log_every = updates;
    t.checkpoint_every = u64::MAX / 2;
    // The run folder is a temporary one: no replay file with its final checkpoint.
    t.save_replay = false;
    // The first update comes at the step that fills the warm-up: `updates` updates in all.
    let warm_steps = batch.div_ceil(t.envs) as u64;
    t.total_env_steps = (warm_steps - 1 + updates) * t.envs as u64;
    let dir =
        TempDir(std::env::temp_dir().join(format!("ac2c-bench-update-{}", std::process::id())));
    let _ = std::fs::remove_dir_all(&dir.0);
    std::fs::create_dir_all(&dir.0)
        .with_context(|| format!("bench update: creating {}", dir.0.display()))?;
    let start = match trained {
        Some((run, ck)) => {
            // The run's networks and Adam steps; the counters (noise schedule, logs) from 0.
            let state = crate::train::RunState {
                env_steps: 0,
                updates: 0,
                ..crate::train::checkpoint_state(ck, &checkpoint_path(run))?
            };
            Some((ck.clone(), state))
        }
        None => None,
    };
    let opts = crate::train::RunOptions {
        progress: false,
        timing: true,
        stop_at: None,
        warm_start: trained.map(|(run, _)| run.to_path_buf()),
        rewrite_config: false,
    };
    // The temporary folder goes whether the run succeeded or not (`dir`'s drop).
    crate::train::run_with(be, c.clone(), &dir.0, start, opts)?;
    let rows = crate::train::metrics::read_jsonl(&dir.0.join("metrics.jsonl"))?;
    drop(dir);
    let last = rows
        .last()
        .ok_or_else(|| anyhow::anyhow!("bench update: no metrics row"))?;
    let get = |k: &str| last.get(k).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
    let n = c.env.spec().agents;
    let sps = get("perf/update_agent_samples_per_s");
    Ok(UpdateBench {
        suite: "update",
        env: c.env.kind().into(),
        backend: be.describe(),
        batch,
        rows: batch * n,
        updates: get("updates") as u64,
        agent_samples_per_s: sps,
        updates_per_s: sps / (batch * n) as f64,
        update_share: get("perf/update_share"),
        opening_rate: get("comm/opening_rate"),
        dispatches_per_update: Some(get("perf/dispatches_per_update")).filter(|v| v.is_finite()),
        bytes_read_back_per_update: Some(get("perf/bytes_read_back_per_update"))
            .filter(|v| v.is_finite()),
    })
}
