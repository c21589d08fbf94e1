//! `ac2c-gpu rollout`: run a policy in E envs for T steps through [`EnvBatch`] and dump every step
//! to a safetensors file that PyTorch, NumPy or any safetensors reader opens.
//!
//! # File layout (T steps, E envs, N agents or TJ car slots, O obs, K = N − 1, M targets)
//! Row t holds the state the agents observed at step t, the action they took, and the reward and
//! done that followed; after a row with `done[t, e] = 1`, row t + 1 of env e is the first state
//! of a fresh episode (`step[t + 1, e] = 0`, `keep[t + 1, e, :] = 0`).
//!
//! | tensor | dtype | shape | |
//! |---|---|---|---|
//! | `obs` | F32 | [T, E, N, O] | observations |
//! | `keep` | F32 | [T, E, N] | 1 = same agent as at step t − 1 (see [`EnvBatch::observe`]) |
//! | `actions` | F32 | [T, E, N, U] | CN/PP: the force (before the env's clip to [−1, 1]), U = 2; TJ: the action **index** as f32 (0 gas, 1 brake), U = 1 |
//! | `pos` | F32 | [T, E, N, 2] | positions (TJ: (row, col) of the car's cell, (0, 0) when empty) |
//! | `vel` | F32 | [T, E, N, 2] | velocities (CN/PP only) |
//! | `active` | U32 | [T, E, N] | 1 = agent present (TJ cars come and go; CN/PP all 1) |
//! | `reward` | F32 | [T, E, N] | reward of the action of row t |
//! | `done` | U32 | [T, E] | 1 = the episode ended with the step of row t |
//! | `step` | U32 | [T, E] | step within the episode of the observed state |
//! | `n1_idx`, `n2_idx` | U32 | [T, E, N, K] | one-/two-hop neighbours, ascending, 0xFFFFFFFF past the count |
//! | `n1_count`, `n2_count` | U32 | [T, E, N] | list lengths |
//! | `landmarks` | F32 | [M, 2] | CN: the run's landmark layout (the same in every env and step) |
//! | `prey` | F32 | [T, E, M, 2] | PP: prey positions |
//! | extras | F32 | [T, ...] | what the policy records (e.g. `z` [T, E, N], the round-two gate) |
//!
//! Metadata (string → string): `config` (the resolved `[env]` settings as JSON,
//! [`EnvConfig::to_json`]), `kind`, `policy`, `seed`, `envs`, `steps`, `actions` (how actions are
//! stored). The file is written to `FILE.tmp` and renamed, so a reader never sees half a file.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::cpu::rng::rng_uniform;
use crate::engine::Backend;
use crate::env::batch::{ActionSpace, EnvBackend, EnvConfig, EnvSpec};
use crate::env::{env_key, stream};
use crate::model::actor::Lists;

/// A policy that a rollout runs. It owns its action buffer and returns a view of it.
pub trait RolloutPolicy<B: Backend> {
    /// Name written into the metadata.
    fn name(&self) -> String;
    /// Actions for step t from obs [E, N, O], keep [E, N] and the lists of this step: f32
    /// [E, N, 2] (CN/PP forces) or u32 [E, N] (TJ: 0 gas, 1 brake), see [`ActionSpace`].
    fn act(
        &mut self,
        be: &B,
        obs: &B::Buf,
        keep: &B::Buf,
        lists: &Lists<'_, B::Buf>,
        t: usize,
    ) -> B::Buf;
    /// Extra f32 tensors of this step to record after `act`: (name, shape of one step, buffer).
    /// One named `z` (shape [E, N]) is also the round-two gate of the cost accounting.
    fn extras(&self) -> Vec<(String, Vec<usize>, B::Buf)> {
        Vec::new()
    }
}

/// `--policy`: the built-in policies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PolicyKind {
    /// CN/PP: force uniform in [−1, 1)²; TJ: gas or brake with probability ½. From the counter
    /// RNG keyed by (seed, POLICY, 0, t), so the same on every backend.
    Random,
    /// CN/PP: zero force; TJ: always gas.
    Zero,
}

impl std::str::FromStr for PolicyKind {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "random" => Ok(PolicyKind::Random),
            "zero" => Ok(PolicyKind::Zero),
            other => bail!("unknown policy `{other}`: expected random or zero"),
        }
    }
}

/// The built-in policies ([`PolicyKind`]).
pub struct SimplePolicy<B: Backend> {
    kind: PolicyKind,
    spec: EnvSpec,
    rows: usize,
    seed: u32,
    buf: B::Buf,
}

impl<B: Backend> SimplePolicy<B> {
    pub fn new(be: &B, kind: PolicyKind, spec: EnvSpec, num_envs: usize, seed: u32) -> Self {
        let rows = num_envs * spec.agents;
        let width = action_words(&spec);
        SimplePolicy {
            kind,
            spec,
            rows,
            seed,
            buf: be.zeros(rows * width, "policy actions"),
        }
    }
}

/// Words per agent of an action buffer: U for forces, 1 for an index.
pub fn action_words(spec: &EnvSpec) -> usize {
    match spec.actions {
        ActionSpace::Continuous { dims } => dims,
        ActionSpace::Discrete { .. } => 1,
    }
}

impl<B: Backend> RolloutPolicy<B> for SimplePolicy<B> {
    fn name(&self) -> String {
        match self.kind {
            PolicyKind::Random => "random".into(),
            PolicyKind::Zero => "zero".into(),
        }
    }

    fn act(
        &mut self,
        be: &B,
        _obs: &B::Buf,
        _keep: &B::Buf,
        _lists: &Lists<'_, B::Buf>,
        t: usize,
    ) -> B::Buf {
        if self.kind == PolicyKind::Random {
            let key = env_key(self.seed, stream::POLICY, 0, t as u32);
            match self.spec.actions {
                ActionSpace::Continuous { dims } => {
                    let a: Vec<f32> = (0..self.rows * dims)
                        .map(|c| 2.0 * rng_uniform(key, c as u32) - 1.0)
                        .collect();
                    be.write(&self.buf, &a);
                }
                ActionSpace::Discrete { choices } => {
                    let a: Vec<u32> = (0..self.rows)
                        .map(|c| ((rng_uniform(key, c as u32) * choices as f32) as u32).min(1))
                        .collect();
                    be.write_u32(&self.buf, &a);
                }
            }
        }
        self.buf.clone()
    }
}

/// One recorded tensor: T steps of `step_shape`, as 32-bit words.
struct Series {
    dtype: Dtype,
    step_shape: Vec<usize>,
    steps: usize,
    words: Vec<u32>,
}

/// A finished rollout in memory (tensors and metadata), ready to [`Rollout::write`].
pub struct Rollout {
    series: BTreeMap<String, Series>,
    pub metadata: HashMap<String, String>,
}

impl Rollout {
    fn new() -> Self {
        Rollout {
            series: BTreeMap::new(),
            metadata: HashMap::new(),
        }
    }

    fn push_words(&mut self, name: &str, dtype: Dtype, shape: &[usize], words: &[u32]) {
        let n: usize = shape.iter().product();
        assert_eq!(
            words.len(),
            n,
            "rollout tensor {name}: {shape:?} vs {}",
            words.len()
        );
        let s = self
            .series
            .entry(name.to_string())
            .or_insert_with(|| Series {
                dtype,
                step_shape: shape.to_vec(),
                steps: 0,
                words: Vec::new(),
            });
        assert_eq!(s.step_shape, shape, "rollout tensor {name} changed shape");
        s.words.extend_from_slice(words);
        s.steps += 1;
    }

    fn push_f32(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        self.push_words(name, Dtype::F32, shape, bytemuck::cast_slice(data));
    }

    fn push_u32(&mut self, name: &str, shape: &[usize], data: &[u32]) {
        self.push_words(name, Dtype::U32, shape, data);
    }

    /// Tensor names and their full shapes.
    pub fn shapes(&self) -> Vec<(String, Vec<usize>)> {
        self.series
            .iter()
            .map(|(k, s)| (k.clone(), full_shape(k, s)))
            .collect()
    }

    /// Write to `path` atomically (a temp file beside it, fsync, rename).
    pub fn write(&self, path: &Path) -> Result<()> {
        let views: Vec<(String, TensorView<'_>)> = self
            .series
            .iter()
            .map(|(k, s)| {
                let v = TensorView::new(s.dtype, full_shape(k, s), bytemuck::cast_slice(&s.words))
                    .with_context(|| format!("rollout tensor {k}"))?;
                Ok((k.clone(), v))
            })
            .collect::<Result<_>>()?;
        let bytes = safetensors::serialize(views, Some(self.metadata.clone()))
            .with_context(|| format!("serialising rollout {}", path.display()))?;
        crate::train::checkpoint::write_file_atomic(path, &bytes)
    }
}

/// `landmarks` is recorded once (no T axis); everything else is [T, step_shape..].
fn full_shape(name: &str, s: &Series) -> Vec<usize> {
    if name == "landmarks" {
        s.step_shape.clone()
    } else {
        std::iter::once(s.steps)
            .chain(s.step_shape.iter().copied())
            .collect()
    }
}

/// Run `policy` in `num_envs` envs of `cfg` for `steps` steps on `be` (seed `seed`) and record
/// every step (module docs for the layout).
pub fn run<B: EnvBackend>(
    be: &B,
    cfg: &EnvConfig,
    num_envs: usize,
    steps: usize,
    seed: u32,
    policy: &mut dyn RolloutPolicy<B>,
) -> Result<Rollout> {
    ensure!(
        num_envs >= 1 && steps >= 1,
        "rollout: needs --envs ≥ 1 and --steps ≥ 1"
    );
    let mut env = be.make_env(cfg, num_envs, seed)?;
    let spec = env.spec();
    let (e, n, o) = (num_envs, spec.agents, spec.obs);
    let k = n.saturating_sub(1);
    let u = action_words(&spec);
    let b = e * n;
    let obs = be.zeros(b * o, "rollout obs");
    let keep = be.zeros(b, "rollout keep");
    let reward = be.zeros(b, "rollout reward");
    let done = be.zeros(e, "rollout done");
    let mpe = matches!(spec.actions, ActionSpace::Continuous { .. });
    let mut out = Rollout::new();
    for t in 0..steps {
        env.observe(be, &obs, &keep);
        env.build_lists(be);
        let snap = env.snapshot(be);
        out.push_f32("obs", &[e, n, o], &be.read(&obs));
        out.push_f32("keep", &[e, n], &be.read(&keep));
        out.push_f32("pos", &[e, n, 2], &snap.pos);
        if mpe {
            out.push_f32("vel", &[e, n, 2], &snap.vel);
        }
        out.push_u32("active", &[e, n], &snap.active);
        out.push_u32("step", &[e], &snap.step);
        match cfg {
            EnvConfig::CoopNav(_) if t == 0 => {
                out.push_f32("landmarks", &[snap.targets.len() / 2, 2], &snap.targets)
            }
            EnvConfig::PredatorPrey(_) => {
                out.push_f32("prey", &[e, snap.targets.len() / (2 * e), 2], &snap.targets)
            }
            _ => {}
        }
        let lists = env.lists();
        out.push_u32("n1_idx", &[e, n, k], &be.read_u32(lists.n1_idx));
        out.push_u32("n1_count", &[e, n], &be.read_u32(lists.n1_count));
        out.push_u32("n2_idx", &[e, n, k], &be.read_u32(lists.n2_idx));
        out.push_u32("n2_count", &[e, n], &be.read_u32(lists.n2_count));

        let actions = policy.act(be, &obs, &keep, &lists, t);
        if mpe {
            out.push_f32("actions", &[e, n, u], &be.read(&actions));
        } else {
            let a: Vec<f32> = be.read_u32(&actions).iter().map(|&x| x as f32).collect();
            out.push_f32("actions", &[e, n, 1], &a);
        }
        let extras = policy.extras();
        let mut gate = None;
        for (name, shape, buf) in &extras {
            out.push_f32(name, shape, &be.read(buf));
            if name == "z" {
                gate = Some(buf);
            }
        }
        env.accumulate_cost(be, gate);
        env.step(be, &actions, &reward, &done);
        out.push_f32("reward", &[e, n], &be.read(&reward));
        out.push_u32("done", &[e], &be.read_u32(&done));
    }
    let stats = env.take_stats(be);
    let md = &mut out.metadata;
    md.insert("config".into(), cfg.to_json().to_string());
    md.insert("kind".into(), cfg.kind().into());
    md.insert("policy".into(), policy.name());
    md.insert("seed".into(), seed.to_string());
    md.insert("envs".into(), num_envs.to_string());
    md.insert("steps".into(), steps.to_string());
    md.insert("episodes_finished".into(), stats.episodes.to_string());
    md.insert(
        "actions".into(),
        if mpe {
            "f32 force [T, E, N, 2] as the policy gave it (the env clips to [-1, 1] and scales by accel)"
        } else {
            "TJ action index as f32 [T, E, N, 1]: 0 gas, 1 brake"
        }
        .into(),
    );
    Ok(out)
}

// ------------------------------------------------------------------ reading back

/// A rollout file read back (used by `render` and the tests).
pub struct RolloutFile {
    bytes: Vec<u8>,
}

impl RolloutFile {
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{}: not a safetensors file", path.display()))?;
        Ok(RolloutFile { bytes })
    }

    fn st(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).expect("checked in open")
    }

    /// The metadata map.
    pub fn metadata(&self) -> HashMap<String, String> {
        SafeTensors::read_metadata(&self.bytes)
            .ok()
            .and_then(|(_, m)| m.metadata().clone())
            .unwrap_or_default()
    }

    /// The env config of the `config` metadata key.
    pub fn config(&self) -> Result<EnvConfig> {
        let md = self.metadata();
        let text = md
            .get("config")
            .context("rollout file has no `config` metadata")?;
        config_from_json(&serde_json::from_str(text).context("`config` metadata is not JSON")?)
    }

    pub fn has(&self, name: &str) -> bool {
        self.st().tensor(name).is_ok()
    }

    fn words(&self, name: &str, want: Dtype) -> Result<(Vec<usize>, Vec<u32>)> {
        let st = self.st();
        let v = st
            .tensor(name)
            .with_context(|| format!("rollout file has no tensor `{name}`"))?;
        ensure!(
            v.dtype() == want,
            "tensor `{name}` is {:?}, expected {want:?}",
            v.dtype()
        );
        let w = v
            .data()
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok((v.shape().to_vec(), w))
    }

    /// An F32 tensor: (shape, data).
    pub fn f32(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let (s, w) = self.words(name, Dtype::F32)?;
        Ok((s, w.into_iter().map(f32::from_bits).collect()))
    }

    /// A U32 tensor: (shape, data).
    pub fn u32(&self, name: &str) -> Result<(Vec<usize>, Vec<u32>)> {
        self.words(name, Dtype::U32)
    }
}

/// Inverse of [`EnvConfig::to_json`].
pub fn config_from_json(v: &serde_json::Value) -> Result<EnvConfig> {
    let kind = v
        .get("kind")
        .and_then(|k| k.as_str())
        .context("the `config` metadata has no `kind` (not the env config `rollout` writes)")?;
    let mut rest = v.clone();
    // serde_json writes an infinite range (everybody) as null.
    let mut inf_range = false;
    if let Some(m) = rest.as_object_mut() {
        if m.get("comm_range").is_some_and(|r| r.is_null()) {
            m.insert("comm_range".into(), serde_json::json!(1.0));
            inf_range = true;
        }
    }
    let strip = |r: &mut serde_json::Value| {
        if let Some(m) = r.as_object_mut() {
            m.remove("kind");
        }
    };
    let mut cfg = match kind {
        "coop_nav" => {
            strip(&mut rest);
            EnvConfig::CoopNav(serde_json::from_value(rest)?)
        }
        "predator_prey" => {
            strip(&mut rest);
            EnvConfig::PredatorPrey(serde_json::from_value(rest)?)
        }
        "tj_medium" | "tj_hard" => EnvConfig::TrafficJunction(serde_json::from_value(rest)?),
        other => bail!("config JSON: unknown kind `{other}`"),
    };
    if inf_range {
        cfg.set_comm_range(f32::INFINITY);
    }
    Ok(cfg)
}
