//! `ac2c-gpu bench envs`: env throughput through [`EnvBatch`], as a training loop drives it. One
//! env-step is `observe` (obs and keep) + `build_lists` (one- and two-hop lists) +
//! `accumulate_cost` + `step` with random actions (MPE: uniform forces in [−1, 1]²; TJ: gas or
//! brake with probability ½), for every env of the batch. `--json` prints one JSON object per
//! line, e.g. `{"suite":"envs","env":"coop_nav","backend":"cpu","envs":4096,"agents":10,
//! "env_steps_per_s":...,"agent_steps_per_s":...}` (agent-steps = env-steps · N, N = agents or
//! TJ car slots).

use std::time::{Duration, Instant};

use anyhow::Result;
use rand::{Rng, SeedableRng};
use serde_json::{json, Value};

use crate::env::batch::{ActionSpace, EnvBackend, EnvConfig};
use crate::env::coop_nav::CoopNavConfig;
use crate::env::predator_prey::PredatorPreyConfig;
use crate::env::traffic_junction::TjConfig;

/// Env counts measured by default.
pub const BENCH_ENVS: [usize; 3] = [64, 512, 4096];

/// The measured tasks (DESIGN §6 defaults) by name.
pub fn bench_configs() -> Vec<EnvConfig> {
    vec![
        EnvConfig::CoopNav(CoopNavConfig::default()),
        EnvConfig::PredatorPrey(PredatorPreyConfig::default()),
        EnvConfig::TrafficJunction(TjConfig::medium()),
        EnvConfig::TrafficJunction(TjConfig::hard()),
    ]
}

/// One measurement.
#[derive(Clone, Debug)]
pub struct EnvBenchResult {
    pub env: String,
    pub backend: String,
    pub envs: usize,
    pub agents: usize,
    pub steps: usize,
    pub seconds: f64,
}

impl EnvBenchResult {
    pub fn env_steps_per_s(&self) -> f64 {
        (self.steps * self.envs) as f64 / self.seconds
    }
    pub fn agent_steps_per_s(&self) -> f64 {
        self.env_steps_per_s() * self.agents as f64
    }
    pub fn to_json(&self) -> Value {
        json!({
            "suite": "envs",
            "env": self.env,
            "backend": self.backend,
            "envs": self.envs,
            "agents": self.agents,
            "env_steps_per_s": self.env_steps_per_s().round() as u64,
            "agent_steps_per_s": self.agent_steps_per_s().round() as u64,
        })
    }
    /// One JSON line with the keys in the documented order (suite, env, backend, envs, agents,
    /// env_steps_per_s, agent_steps_per_s); `to_json` is the same object as a `Value`.
    pub fn to_json_line(&self) -> String {
        format!(
            r#"{{"suite":"envs","env":{},"backend":{},"envs":{},"agents":{},"env_steps_per_s":{},"agent_steps_per_s":{}}}"#,
            json!(self.env),
            json!(self.backend),
            self.envs,
            self.agents,
            self.env_steps_per_s().round() as u64,
            self.agent_steps_per_s().round() as u64
        )
    }
    pub fn to_row(&self) -> String {
        format!(
            "{:<14} {:<4} E={:<5} N={:<3} {:>12.0} env-steps/s {:>13.0} agent-steps/s",
            self.env,
            self.backend,
            self.envs,
            self.agents,
            self.env_steps_per_s(),
            self.agent_steps_per_s()
        )
    }
}

/// Random action sets cycled through by the benchmark.
const ACTION_SETS: usize = 8;

/// Measure `cfg` with `num_envs` envs on `be` for at least `min_time` (after a warm-up).
pub fn measure<B: EnvBackend>(
    be: &B,
    backend: &str,
    cfg: &EnvConfig,
    num_envs: usize,
    min_time: Duration,
) -> Result<EnvBenchResult> {
    let mut env = be.make_env(cfg, num_envs, 1)?;
    let spec = env.spec();
    let b = num_envs * spec.agents;
    let obs = be.zeros(b * spec.obs, "bench obs");
    let keep = be.zeros(b, "bench keep");
    let reward = be.zeros(b, "bench reward");
    let done = be.zeros(num_envs, "bench done");
    let mut r = rand::rngs::StdRng::seed_from_u64(7);
    let actions: Vec<B::Buf> = (0..ACTION_SETS)
        .map(|_| match spec.actions {
            ActionSpace::Continuous { dims } => {
                let a: Vec<f32> = (0..b * dims).map(|_| r.random_range(-1.0..1.0)).collect();
                be.upload(&a, "bench actions")
            }
            ActionSpace::Discrete { .. } => {
                let a: Vec<u32> = (0..b).map(|_| r.random_bool(0.5) as u32).collect();
                be.upload_u32(&a, "bench actions")
            }
        })
        .collect();
    let mut t = 0usize;
    let mut run = |steps: usize| {
        for _ in 0..steps {
            env.observe(be, &obs, &keep);
            env.build_lists(be);
            env.accumulate_cost(be, None);
            env.step(be, &actions[t % ACTION_SETS], &reward, &done);
            be.submit();
            t += 1;
        }
        be.sync();
    };
    run(10);
    // Batches of about 20 ms of work between clock reads (and GPU syncs).
    let batch = (200_000 / b.max(1)).clamp(1, 200);
    let start = Instant::now();
    let mut steps = 0;
    while steps < 3 * batch || start.elapsed() < min_time {
        run(batch);
        steps += batch;
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(EnvBenchResult {
        env: cfg.kind().into(),
        backend: backend.into(),
        envs: num_envs,
        agents: spec.agents,
        steps,
        seconds,
    })
}
