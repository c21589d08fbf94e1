//! DDPG with a centralized critic for Cooperative Navigation and Predator Prey (DESIGN §3–§4,
//! the paper's algorithm 2): the AC2C actor acts in E envs with Gaussian exploration noise; every
//! env transition (o, h, a, r, o', keep', h', lists at t and t + 1) goes into a replay buffer on
//! the training device; each update samples env transitions (all N agents of an env together,
//! so the critic sees the whole env), regresses Q on r + γ·keep'·Q'(o', μ'(o')), moves the actor
//! along ∂Q/∂a, trains the controller on its self-supervised labels, and every
//! `target_update_period` updates Polyak-averages the target networks. No backprop through time:
//! h is stored with each transition.
//!
//! keep' (0 when the next observation starts a new episode) masks the bootstrap: the episode's
//! time limit is treated as terminal, as the auto-reset makes o' the next episode's first state.
//!
//! Resume is exact: every checkpoint (periodic ones at step boundaries, the final one, Ctrl-C's)
//! comes after `replay.safetensors`, which holds what the loop carries between steps besides
//! the networks ([`Carry`], [`LoopCounters`], the envs' [`EnvState`]) and the checkpoint's
//! counters as its stamp; `--resume` restores it and rebuilds the lists from the restored
//! positions, so the run goes on as if never stopped (`[train] save_replay = false`: no file,
//! a refilled replay and new episodes, with a warning).

use anyhow::{ensure, Context, Result};

use crate::cpu::activation::Act;
use crate::cpu::rng::rng_u32;
use crate::engine::Backend;
use crate::env::batch::{EnvBackend, EnvBatch, EnvState, StateTensor, WordType};
use crate::env::stream;
use crate::model::actor::{self, Actor, LabelAct, Lists};
use crate::model::critic::{self, Critic, CriticDims};
use crate::model::init::init_uniform;
use crate::train::checkpoint::Checkpoint;
use crate::train::{
    check_finite, comm_overhead, counts_per, gate_of, memory_metrics, method_lists, EmptyLists,
    Net, RunCtx, RunState, ALIGN,
};

/// RNG stream of minibatch sampling (key: seed, stream, update, 0).
const SAMPLE_STREAM: u32 = 0x5A3E;

/// Per-env-transition fields of the replay buffer: words per env.
struct Fields {
    obs: usize,
    h: usize,
    act: usize,
    n: usize,
    nk: usize,
}

/// One set of per-env buffers [rows_env, width] for every replay field.
struct Batch<B: Backend> {
    obs: B::Buf,
    h: B::Buf,
    act: B::Buf,
    rew: B::Buf,
    lists: [B::Buf; 4],
    obs2: B::Buf,
    keep2: B::Buf,
    h2: B::Buf,
    lists2: [B::Buf; 4],
}

impl<B: Backend> Batch<B> {
    fn new(be: &B, envs: usize, f: &Fields, label: &str) -> Self {
        let z = |w: usize, what: &str| be.zeros((envs * w).max(1), &format!("{label}.{what}"));
        Batch {
            obs: z(f.obs, "obs"),
            h: z(f.h, "h"),
            act: z(f.act, "act"),
            rew: z(f.n, "rew"),
            lists: [
                z(f.nk, "n1_idx"),
                z(f.n, "n1_count"),
                z(f.nk, "n2_idx"),
                z(f.n, "n2_count"),
            ],
            obs2: z(f.obs, "obs2"),
            keep2: z(f.n, "keep2"),
            h2: z(f.h, "h2"),
            lists2: [
                z(f.nk, "n1_idx2"),
                z(f.n, "n1_count2"),
                z(f.nk, "n2_idx2"),
                z(f.n, "n2_count2"),
            ],
        }
    }

    /// The fields with their widths, in one order (for copies, gathers and the replay file).
    fn fields<'a>(&'a self, f: &Fields) -> Vec<(&'a B::Buf, usize)> {
        let l =
            |ls: &'a [B::Buf; 4]| [(&ls[0], f.nk), (&ls[1], f.n), (&ls[2], f.nk), (&ls[3], f.n)];
        let mut v = vec![
            (&self.obs, f.obs),
            (&self.h, f.h),
            (&self.act, f.act),
            (&self.rew, f.n),
        ];
        v.extend(l(&self.lists));
        v.extend([(&self.obs2, f.obs), (&self.keep2, f.n), (&self.h2, f.h)]);
        v.extend(l(&self.lists2));
        v
    }
}

/// Names (`replay.{name}` in the replay file) and word types of [`Batch::fields`], in order.
const FIELD_NAMES: [(&str, WordType); 15] = [
    ("obs", WordType::F32),
    ("h", WordType::F32),
    ("act", WordType::F32),
    ("rew", WordType::F32),
    ("n1_idx", WordType::U32),
    ("n1_count", WordType::U32),
    ("n2_idx", WordType::U32),
    ("n2_count", WordType::U32),
    ("obs2", WordType::F32),
    ("keep2", WordType::F32),
    ("h2", WordType::F32),
    ("n1_idx2", WordType::U32),
    ("n1_count2", WordType::U32),
    ("n2_idx2", WordType::U32),
    ("n2_count2", WordType::U32),
];

/// The host counters the loop carries between iterations (metadata `loop` of the replay file).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
struct LoopCounters {
    /// Env transitions in the replay (rows [0, filled) of every field).
    filled: usize,
    /// The slot (of E env transitions) the next step writes.
    next_slot: usize,
    updates_since_log: u64,
    steps_since_log: u64,
    /// The replay's capacity in env transitions (a check: `replay_size` and `envs` unchanged).
    capacity: usize,
}

/// Which (env-steps, updates) a replay file belongs to: the checkpoint written after it has the
/// same counters (metadata `stamp`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
struct Stamp {
    env_steps: u64,
    updates: u64,
}

impl From<RunState> for Stamp {
    fn from(s: RunState) -> Self {
        Stamp {
            env_steps: s.env_steps,
            updates: s.updates,
        }
    }
}

/// The metric sums carried from one metrics row to the next, one word each every [`ALIGN`]
/// words: the critic's, actor's and controller's losses, then the critic's and the actor's
/// gradient norms before clipping (replay file: `acc.losses`).
const ACC: usize = 5;

/// Everything the loop carries between iterations besides the networks and the host counters:
/// what the replay file holds.
struct Carry<'a, B: Backend> {
    f: &'a Fields,
    replay: &'a Batch<B>,
    /// The current step: its obs and h are the next step's o and h.
    cur: &'a Batch<B>,
    /// Σ reward [E·N] and the sums [ACC · ALIGN] since the last log (see [`ACC`]).
    rew_acc: &'a B::Buf,
    loss_acc: &'a B::Buf,
    /// The nets' per-tensor gradient-norm sums (`[train] log_tensor_grad_norms`), views of
    /// [`super::TensorNorms::acc`] with their replay-file names.
    grad_accs: Vec<(&'static str, B::Buf)>,
    /// E, N, O, D.
    dims: [usize; 4],
}

impl<B: Backend> Carry<'_, B> {
    /// The f32 tensors besides the replay fields, with their replay-file names and shapes.
    fn device_tensors(&self) -> [(&'static str, Vec<usize>, &B::Buf); 3] {
        let [e, n, o, d] = self.dims;
        [
            ("step.obs", vec![e, n, o], &self.cur.obs),
            ("step.h", vec![e, n, d], &self.cur.h),
            ("acc.reward", vec![e, n], self.rew_acc),
        ]
    }
}

/// Write the replay file of `dir` (the carried state at `st`), atomically; returns its size.
fn save_carry<B: Backend>(
    be: &B,
    dir: &std::path::Path,
    env: &dyn EnvBatch<B>,
    c: &Carry<'_, B>,
    lc: LoopCounters,
    st: RunState,
) -> Result<u64> {
    use crate::train::state_file::{self, Tensor};
    let envs = env.save_state(be)?;
    let losses: Vec<u32> = be
        .read_u32(c.loss_acc)
        .into_iter()
        .step_by(ALIGN)
        .take(ACC)
        .collect();
    let mut ts: Vec<Tensor<'_, B>> = Vec::new();
    for ((name, dtype), (buf, w)) in FIELD_NAMES.iter().zip(c.replay.fields(c.f)) {
        if w > 0 && lc.filled > 0 {
            let name = format!("replay.{name}");
            ts.push(Tensor::device(be, &name, *dtype, &[lc.filled, w], buf));
        }
    }
    for (name, shape, buf) in c.device_tensors() {
        ts.push(Tensor::device(be, name, WordType::F32, &shape, buf));
    }
    ts.push(Tensor::host("acc.losses", WordType::F32, &[ACC], &losses));
    for (name, buf) in &c.grad_accs {
        ts.push(Tensor::device(be, name, WordType::F32, &[B::len(buf)], buf));
    }
    for t in &envs.tensors {
        ts.push(Tensor::host(&t.name, t.dtype, &t.shape, &t.words));
    }
    let mut meta = std::collections::HashMap::new();
    meta.insert("stamp".into(), serde_json::to_string(&Stamp::from(st))?);
    meta.insert("loop".into(), serde_json::to_string(&lc)?);
    meta.insert(
        "about".into(),
        "ac2c-gpu DDPG loop state for an exact --resume: replay.* [filled, width] (the filled \
         rows of the replay ring), step.* (the next step's o and h), acc.* (metric sums since \
         the last log), env.* (the envs' state)"
            .into(),
    );
    state_file::write(be, &crate::train::replay_path(dir), &ts, meta)
}

/// Whether a run folder's replay file can continue its checkpoint (at `st`) exactly.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ReplayStatus {
    /// It belongs to the checkpoint: `--resume` continues exactly.
    Matches,
    /// `[train] save_replay = false`: resume refills the replay (not exact, with a warning).
    Off,
    /// No file (a run made before replay files, or one that had it off): as `Off`.
    Missing,
    /// The file belongs to other counters than the checkpoint (the run stopped between writing
    /// the two): `--resume` refuses, with this message and the fix.
    Stale(String),
}

/// The [`ReplayStatus`] of `dir` for `cfg` and the checkpoint's counters `st` (reads the
/// replay file's header only).
pub fn replay_status(
    dir: &std::path::Path,
    cfg: &crate::train::config::RunConfig,
    st: RunState,
) -> Result<ReplayStatus> {
    let path = crate::train::replay_path(dir);
    if !cfg.train.save_replay {
        return Ok(ReplayStatus::Off);
    }
    if !path.exists() {
        return Ok(ReplayStatus::Missing);
    }
    let p = path.display();
    let file = crate::train::state_file::StateFile::open(&path)?;
    let stamp: Stamp = serde_json::from_str(file.meta("stamp")?)
        .with_context(|| format!("{p}: bad `stamp` metadata"))?;
    if stamp == Stamp::from(st) {
        return Ok(ReplayStatus::Matches);
    }
    Ok(ReplayStatus::Stale(format!(
        "{p} belongs to env-step {} / update {}, but the checkpoint to env-step {} / update {} \
         (the run stopped between writing the two). Delete {p} to resume with an empty replay \
         buffer and new episodes (not exact), or start the run again",
        stamp.env_steps, stamp.updates, st.env_steps, st.updates
    )))
}

/// Restore the carried state from the replay file of `dir` (whose stamp the caller has checked:
/// [`ReplayStatus::Matches`]); returns the host counters. The caller rebuilds the lists
/// (`env.build_lists`).
fn load_carry<B: Backend>(
    be: &B,
    dir: &std::path::Path,
    env: &mut dyn EnvBatch<B>,
    c: &Carry<'_, B>,
    capacity: usize,
) -> Result<LoopCounters> {
    use crate::train::state_file::StateFile;
    let path = crate::train::replay_path(dir);
    let p = path.display();
    let e = c.dims[0];
    let mut file = StateFile::open(&path)?;
    let lc: LoopCounters = serde_json::from_str(file.meta("loop")?)
        .with_context(|| format!("{p}: bad `loop` metadata"))?;
    ensure!(
        lc.capacity == capacity && lc.filled <= capacity && lc.next_slot * e < capacity.max(1),
        "{p}: a replay of {} env transitions, this run's holds {capacity} (were [train] \
         replay_size or envs changed since the checkpoint?). Restore them in config.toml, or \
         delete {p} to resume with an empty replay buffer (not exact)",
        lc.capacity
    );
    for ((name, dtype), (buf, w)) in FIELD_NAMES.iter().zip(c.replay.fields(c.f)) {
        if w > 0 && lc.filled > 0 {
            let name = format!("replay.{name}");
            file.read_into(be, &name, *dtype, &[lc.filled, w], buf)?;
        }
    }
    for (name, shape, buf) in c.device_tensors() {
        file.read_into(be, name, WordType::F32, &shape, buf)?;
    }
    // Files from before the gradient norms were logged hold the three loss sums only; their
    // norms' sums start from zero (the first row after the resume reads low; training is exact).
    let k = match file.info("acc.losses") {
        Some((_, shape)) if shape == [3] => 3,
        _ => ACC,
    };
    let losses = file.read_host("acc.losses", WordType::F32, &[k])?;
    be.clear(c.loss_acc);
    for (i, w) in losses.into_iter().enumerate() {
        be.write_u32(&be.slice(c.loss_acc, i * ALIGN, 1), &[w]);
    }
    // A run that turned `log_tensor_grad_norms` on at the resume has no sums for the updates
    // since the last row: NaN, so its first row logs them missing (null) rather than low.
    for (name, buf) in &c.grad_accs {
        if file.info(name).is_some() {
            file.read_into(be, name, WordType::F32, &[B::len(buf)], buf)?;
        } else {
            be.fill(buf, B::len(buf), f32::NAN);
        }
    }
    let mut envs = EnvState {
        source: p.to_string(),
        ..Default::default()
    };
    let names: Vec<String> = file
        .names()
        .into_iter()
        .filter(|x| x.starts_with("env."))
        .map(String::from)
        .collect();
    for name in names {
        let (dtype, shape) = file.info(&name).expect("a listed tensor");
        let words = file.read_host(&name, dtype, &shape)?;
        envs.tensors.push(StateTensor {
            name,
            dtype,
            shape,
            words,
        });
    }
    env.load_state(be, &envs)?;
    Ok(lc)
}

fn lists_of<B: Backend>(l: &[B::Buf; 4]) -> Lists<'_, B::Buf> {
    Lists {
        n1_idx: &l[0],
        n1_count: &l[1],
        n2_idx: &l[2],
        n2_count: &l[3],
    }
}

/// dst = the four list buffers of `l` (n1_idx, n1_count, n2_idx, n2_count).
fn copy_lists<B: Backend>(be: &B, l: Lists<'_, B::Buf>, dst: &[B::Buf; 4]) {
    for (src, dst) in [l.n1_idx, l.n1_count, l.n2_idx, l.n2_count]
        .into_iter()
        .zip(dst)
    {
        be.copy(src, dst);
    }
}

/// Fewer target-network updates than this in a whole run draw a warning.
const FEW_TARGET_UPDATES: u64 = 10;

/// The warning for a config whose fresh run would never update (its warm-up never ends) or make
/// fewer than [`FEW_TARGET_UPDATES`] target-network updates (None when it makes enough).
pub fn target_warning(cfg: &crate::train::config::RunConfig) -> Option<String> {
    let p = cfg.ddpg_plan();
    let t = &cfg.train;
    if p.warmup > p.capacity {
        return Some(format!(
            "warning: the replay holds {} env transitions at {} envs ([train] replay_size = {}), \
             fewer than the {} it waits for before the first update (warmup_transitions), so \
             the run never updates; lower warmup_transitions or raise replay_size",
            p.capacity, t.envs, t.replay_size, p.warmup
        ));
    }
    (p.target_updates < FEW_TARGET_UPDATES).then(|| {
        format!(
            "warning: {} env-steps at {} envs make {} updates ({} per step of all {} envs, \
             after a warm-up of {} transitions) and {} target-network updates (tau = {} every \
             {} updates), so the targets stay near their initial weights; raise [train] \
             replay_ratio (or updates_per_step) or total_env_steps, or lower \
             target_update_period",
            t.total_env_steps,
            t.envs,
            p.updates,
            p.updates_per_step,
            t.envs,
            p.warmup,
            p.target_updates,
            t.tau,
            t.target_update_period
        )
    })
}

/// Train CN or PP with DDPG; returns when `total_env_steps` are done or Ctrl-C was pressed.
pub fn run<B: EnvBackend>(be: &B, env: &mut dyn EnvBatch<B>, ctx: &mut RunCtx) -> Result<()> {
    let cfg = ctx.cfg.clone();
    let (tc, mc) = (&cfg.train, &cfg.model);
    let spec = env.spec();
    let (e, n, o, u, d) = (
        env.num_envs(),
        spec.agents,
        spec.obs,
        spec.actions.width(),
        mc.hidden,
    );
    let k = n.saturating_sub(1);
    let rows = e * n;
    let method = mc.method;
    let learned = gate_of(method, mc.threshold);

    // ---------------------------------------------------------------- networks
    let adims = ctx.cfg.actor_dims();
    debug_assert!(!adims.value_head, "DDPG runs on continuous actions");
    let cdims = CriticDims {
        agents: n,
        obs: o,
        actions: u,
        hidden: d,
    };
    let alay = actor::layout("actor", &adims);
    let clay = critic::layout("critic", &cdims);
    let a_init = init_uniform(&alay, tc.seed, |name, _| {
        actor::init_bound("actor", &adims, name)
    });
    let c_init = init_uniform(&clay, tc.seed ^ 0x00C0_FFEE, |name, _| {
        critic::init_bound("critic", &cdims, name)
    });
    let mut anet = Net::new(
        be,
        alay.clone(),
        &a_init,
        tc.lr_actor,
        tc.grad_clip,
        "actor",
    );
    let mut cnet = Net::new(
        be,
        clay.clone(),
        &c_init,
        tc.lr_critic,
        tc.grad_clip,
        "critic",
    );
    if tc.log_tensor_grad_norms {
        anet.track_tensor_norms(be, "actor");
        cnet.track_tensor_norms(be, "critic");
    }
    let a_targ = be.upload(&a_init, "target.actor");
    let c_targ = be.upload(&c_init, "target.critic");
    let mut st = RunState::default();
    let resuming = ctx.resume_from.is_some();
    if let Some((ck, s)) = ctx.resume_from.take() {
        let f = ctx.resume_source();
        anet.load(be, &ck, &f, s.actor_t)?;
        cnet.load(be, &ck, &f, s.critic_t)?;
        be.write(&a_targ, &ck.read_flat("target.", &alay, &f)?);
        be.write(&c_targ, &ck.read_flat("target.", &clay, &f)?);
        st = s;
        check_finite(
            be,
            "the resumed checkpoint",
            &[
                ("actor parameters", &anet.params, Some(&alay)),
                ("critic parameters", &cnet.params, Some(&clay)),
            ],
            || ctx.resumed_nan_advice(),
        )?;
    }
    let actor = Actor::new(be, "actor", adims, &anet.params);
    let critic = Critic::new(be, "critic", cdims, &cnet.params);
    let t_actor = Actor::new(be, "actor", adims, &a_targ);
    let t_critic = Critic::new(be, "critic", cdims, &c_targ);
    let ag = actor.grad_views(be, &anet.grads);
    let cg = critic.grad_views(be, &cnet.grads);

    // ---------------------------------------------------------------- rollout buffers
    let f = Fields {
        obs: n * o,
        h: n * d,
        act: n * u,
        n,
        nk: n * k,
    };
    let cur = Batch::new(be, e, &f, "step");
    // keep of the first observe: 0 everywhere, and h starts at 0 anyway.
    let keep = be.zeros(rows, "keep");
    let reward = be.zeros(rows, "reward");
    let done = be.zeros(e, "done");
    let mut roll = actor.alloc_acts(be, rows);
    let empty_roll = EmptyLists::new(be, rows, k);
    let rew_acc = be.zeros(rows, "reward_acc");

    // ---------------------------------------------------------------- replay (slots of E envs)
    // Its capacity, the warm-up it waits for and the updates per step, as `RunConfig::ddpg_plan`
    // counts them.
    let plan = cfg.ddpg_plan();
    debug_assert_eq!(e, tc.envs, "the env batch is the config's");
    let cap = plan.capacity;
    let slots = cap / e;
    let replay = Batch::new(be, cap, &f, "replay");

    // ---------------------------------------------------------------- update buffers
    let m = tc.batch_size;
    let r = m * n;
    let mb = Batch::new(be, m, &f, "mb");
    let idx = be.zeros(m, "mb.idx");
    let full = critic::full_lists(be, m, n);
    let empty_mb = EmptyLists::new(be, r, k);
    let mut ua = actor.alloc_acts(be, r);
    let mut ta = t_actor.alloc_acts(be, r);
    let us = actor.alloc_grad_scratch(be, r);
    let ls = actor.alloc_label_scratch(be, r);
    let mut ca = critic.alloc_acts(be, r);
    let mut tca = t_critic.alloc_acts(be, r);
    let cs = critic.alloc_grad_scratch(be, r);
    let t_act = be.zeros(r * u, "mb.target_act");
    let pi_act = be.zeros(r * u, "mb.pi_act");
    let y_td = be.zeros(r, "mb.y_td");
    let tmp = be.zeros(r, "mb.tmp");
    let dq = be.zeros(r, "mb.dq");
    let d_act = be.zeros(r * u, "mb.d_act");
    let dy = be.zeros(r * u, "mb.dy");
    let dlogit = be.zeros(r, "mb.dlogit");
    let loss = be.zeros(r, "mb.loss");
    // Sums since the last log, each per update (see ACC): critic loss, actor Σ Q, controller loss,
    // the critic's and the actor's gradient norms.
    let loss_acc = be.zeros(ACC * ALIGN, "loss_acc");
    let loss_one = be.zeros(1, "loss_one");
    let scale = 1.0 / r as f32;

    // ---------------------------------------------------------------- start, or continue
    let carry = Carry {
        f: &f,
        replay: &replay,
        cur: &cur,
        rew_acc: &rew_acc,
        loss_acc: &loss_acc,
        grad_accs: [("acc.grads.actor", &anet), ("acc.grads.critic", &cnet)]
            .into_iter()
            .filter_map(|(name, net)| {
                let acc = &net.tensor_norms.as_ref()?.acc;
                Some((name, be.slice(acc, 0, B::len(acc))))
            })
            .collect(),
        dims: [e, n, o, d],
    };
    // The host counters the loop carries (a resumed run's from the replay file).
    let mut lc = LoopCounters {
        capacity: cap,
        ..Default::default()
    };
    let status = match resuming {
        true => replay_status(&ctx.dir, &cfg, st)?,
        false => ReplayStatus::Missing,
    };
    match status {
        // Exactly where the checkpoint left off: replay, envs, current step, accumulators.
        ReplayStatus::Matches => lc = load_carry(be, &ctx.dir, env, &carry, cap)?,
        ReplayStatus::Stale(msg) => anyhow::bail!("{msg}"),
        why => {
            if resuming && ctx.warm_start.is_none() {
                let why = match why {
                    ReplayStatus::Off => "[train] save_replay = false".to_string(),
                    _ => format!("no {}", crate::train::replay_path(&ctx.dir).display()),
                };
                ctx.bar.suspend(|| {
                    eprintln!(
                        "warning: resuming {} without its replay buffer ({why}): the replay \
                         starts empty and refills, the envs start new episodes; the run \
                         continues, but not exactly as an uninterrupted run would",
                        ctx.dir.display()
                    )
                });
            }
            env.observe(be, &cur.obs, &keep);
        }
    }
    // A fresh run whose targets would barely move (e.g. `--envs 4096` on a config sized for
    // 64 envs: one update per step of all E envs) is told so before it trains.
    if !resuming && !ctx.timing {
        if let Some(w) = target_warning(&cfg) {
            ctx.bar.suspend(|| eprintln!("{w}"));
        }
    }
    // The lists are a function of the positions (the same as the stopped run's last build).
    env.build_lists(be);
    // The counters of the last save (a resumed run's checkpoint is already written).
    let mut saved = resuming.then_some(Stamp::from(st));

    // ---------------------------------------------------------------- loop
    let mut t_log = std::time::Instant::now();
    let mut counters_log = be.device_counters();
    let total = tc.total_env_steps;
    let decay_steps = (tc.noise_decay_fraction * total as f64).max(1.0);
    // Seconds in collection and in updates since the last log. On a GPU the phases are only
    // timed when `ctx.timing` (bench update): each then ends with a sync, which stalls the
    // pipeline, so training does not pay for it and reports the split as unknown (NaN).
    let timed = ctx.timing || be.device_counters().is_none();
    let (mut t_collect, mut t_update) = (0.0f64, 0.0f64);
    // A periodic checkpoint is due (written at the step boundary, before the next collect).
    let mut ck_due = false;
    loop {
        let finished = st.env_steps >= total || ctx.stopped(st.env_steps);
        // Every checkpoint is checked first: a periodic one comes up to a step's updates after
        // the check at its update.
        if finished || ck_due {
            check_finite(
                be,
                &if finished {
                    "end of training".to_string()
                } else {
                    format!("checkpoint at update {}", st.updates)
                },
                &[
                    ("actor parameters", &anet.params, Some(&alay)),
                    ("critic parameters", &cnet.params, Some(&clay)),
                ],
                || ctx.nan_advice(),
            )?;
        }
        // Checkpoints at step boundaries (with several updates per step a periodic one comes after
        // the rest of its step's updates), so a resumed run starts with a collect; the final one
        // unless this state is already saved.
        if ck_due || (finished && saved != Some(Stamp::from(st))) {
            let nets = Nets(&anet, &cnet, &a_targ, &c_targ);
            save(be, ctx, &*env, &carry, lc, nets, st)?;
            saved = Some(Stamp::from(st));
            ck_due = false;
        }
        if finished {
            break;
        }
        let t_phase = std::time::Instant::now();
        // ---- collect one step of every env
        let frac = (st.env_steps as f64 / decay_steps).min(1.0) as f32;
        let sigma = tc.noise_start + (tc.noise_end - tc.noise_start) * frac;
        // This step's gate, and its updates' (`gate_open_until`).
        let gate = tc.gate_at(st.env_steps, learned);
        {
            let lists = method_lists(method, env.lists(), empty_roll.lists());
            actor.forward_inference(be, &cur.obs, &cur.h, &lists, gate, &mut roll);
        }
        be.act_forward(Act::Tanh, &roll.y, &cur.act, rows * u);
        let step_no = (st.env_steps / e as u64) as u32;
        be.gaussian_noise(
            &cur.act,
            rows * u,
            [tc.seed, stream::POLICY, step_no, 0],
            sigma,
            0,
        );
        // z holds the gate the forward ran with (0/1 for every gate mode).
        env.accumulate_cost(be, Some(&roll.z));
        env.step(be, &cur.act, &reward, &done);
        be.add(&reward, &rew_acc, rows, 1.0);
        be.copy(&reward, &cur.rew);
        if k > 0 {
            copy_lists(be, env.lists(), &cur.lists);
        }
        env.observe(be, &cur.obs2, &cur.keep2);
        env.build_lists(be);
        if k > 0 {
            copy_lists(be, env.lists(), &cur.lists2);
        }
        // h for the next step (and h' of this transition): the new state where the agent stays.
        be.scale_rows(roll.h_next(), &cur.keep2, &cur.h2, rows, d, false);
        // ---- store the transition of every env in slot `next_slot`
        let base = lc.next_slot * e;
        for ((src, w), (dst, _)) in cur.fields(&f).into_iter().zip(replay.fields(&f)) {
            if w == 0 {
                continue;
            }
            be.copy(src, &be.slice(dst, base * w, e * w));
        }
        lc.next_slot = (lc.next_slot + 1) % slots;
        lc.filled = (lc.filled + e).min(cap);
        // The next step starts from o', keep', h'.
        be.copy(&cur.obs2, &cur.obs);
        be.copy(&cur.h2, &cur.h);
        st.env_steps += e as u64;
        lc.steps_since_log += e as u64;
        ctx.bar.set_position(st.env_steps);

        // ---- updates
        if lc.filled < plan.warmup {
            be.submit();
            // The first window's counts start at its first update: a warm-up step only acts.
            counters_log = be.device_counters();
            continue;
        }
        if ctx.timing {
            be.sync();
        }
        t_collect += t_phase.elapsed().as_secs_f64();
        for _ in 0..plan.updates_per_step {
            let t_up = std::time::Instant::now();
            let key = [
                tc.seed,
                SAMPLE_STREAM,
                st.updates as u32,
                (st.updates >> 32) as u32,
            ];
            let picks: Vec<u32> = (0..m as u32)
                .map(|j| rng_u32(key, j) % lc.filled as u32)
                .collect();
            be.write_u32(&idx, &picks);
            for ((src, w), (dst, _)) in replay.fields(&f).into_iter().zip(mb.fields(&f)) {
                if w == 0 {
                    continue;
                }
                be.gather_rows(src, &idx, dst, m, w);
            }
            let (l_t, l_t2) = (
                method_lists(method, lists_of::<B>(&mb.lists), empty_mb.lists()),
                method_lists(method, lists_of::<B>(&mb.lists2), empty_mb.lists()),
            );
            // Critic: Q(o, a, h) → r + γ keep' Q'(o', μ'(o'), h').
            t_actor.forward_inference(be, &mb.obs2, &mb.h2, &l_t2, gate, &mut ta);
            be.act_forward(Act::Tanh, &ta.y, &t_act, r * u);
            t_critic.forward(be, &mb.obs2, &t_act, &mb.h2, &full, &mut tca);
            be.copy(&tca.q, &tmp);
            be.mul(&mb.keep2, &tmp, r);
            be.copy(&mb.rew, &y_td);
            be.add(&tmp, &y_td, r, tc.gamma);
            critic.forward(be, &mb.obs, &mb.act, &mb.h, &full, &mut ca);
            be.mse_forward(&ca.q, &y_td, None, &loss, r, scale);
            be.sum_rows(&loss, &loss_one, r, 1);
            be.add(&loss_one, &be.slice(&loss_acc, 0, 1), 1, 1.0);
            be.mse_backward(&ca.q, &y_td, None, &dq, r, scale);
            critic.backward(
                be,
                [&mb.obs, &mb.act, &mb.h],
                &full,
                &ca,
                &dq,
                &cg,
                &cs,
                None,
            );
            cnet.adam(be);
            be.add(&cnet.norm, &be.slice(&loss_acc, 3 * ALIGN, 1), 1, 1.0);
            // Actor: maximise Q(o, tanh(μ(o)), h) (all agents' actions from the current policy).
            actor.forward(be, &mb.obs, &mb.h, &l_t, gate, &mut ua);
            be.act_forward(Act::Tanh, &ua.y, &pi_act, r * u);
            critic.forward(be, &mb.obs, &pi_act, &mb.h, &full, &mut ca);
            be.sum_rows(&ca.q, &loss_one, r, 1);
            be.add(&loss_one, &be.slice(&loss_acc, ALIGN, 1), 1, 1.0);
            be.fill(&dq, r, -scale);
            // ∂Q/∂a only: the critic's parameters are not trained by this pass.
            critic.backward_action(be, [&mb.obs, &pi_act, &mb.h], &full, &ca, &dq, &cs, &d_act);
            be.act_backward(Act::Tanh, &pi_act, &d_act, &dy, r * u);
            // + action_reg · mean over rows of Σ_u y²: ∂/∂y = 2 · action_reg · y / R.
            be.add(&ua.y, &dy, r * u, 2.0 * tc.action_reg * scale);
            actor.backward(be, &mb.obs, &mb.h, &l_t, &ua, &dy, None, &ag, &us);
            // Controller: BCE on its own labels, inputs detached.
            if method.has_controller() {
                actor.controller_labels(be, &l_t, &ua, LabelAct::Tanh, mc.label_t(), &ls);
                be.bce_forward(ua.logit(), &ls.label, None, None, &loss, r, scale);
                be.sum_rows(&loss, &loss_one, r, 1);
                be.add(&loss_one, &be.slice(&loss_acc, 2 * ALIGN, 1), 1, 1.0);
                be.bce_backward(ua.logit(), &ls.label, None, None, &dlogit, r, scale);
                actor.controller_backward(be, &ua, &dlogit, &ag, &us);
            }
            anet.adam(be);
            be.add(&anet.norm, &be.slice(&loss_acc, 4 * ALIGN, 1), 1, 1.0);
            st.updates += 1;
            lc.updates_since_log += 1;
            if st.updates % tc.target_update_period == 0 {
                be.polyak_update(&a_targ, &anet.params, tc.tau);
                be.polyak_update(&c_targ, &cnet.params, tc.tau);
            }
            if ctx.timing {
                be.sync();
            } else {
                be.submit();
            }
            t_update += t_up.elapsed().as_secs_f64();

            // ---- log and checkpoint
            let log_now = st.updates % tc.log_every == 0;
            let ck_now = st.updates % tc.checkpoint_every == 0;
            ck_due |= ck_now;
            if log_now || ck_now {
                check_finite(
                    be,
                    &format!("update {}", st.updates),
                    &[
                        ("actor parameters", &anet.params, Some(&alay)),
                        ("critic parameters", &cnet.params, Some(&clay)),
                        (
                            "losses (critic, actor, controller, gradient norms)",
                            &loss_acc,
                            None,
                        ),
                    ],
                    || ctx.nan_advice(),
                )?;
            }
            if log_now {
                let la: Vec<f32> = be.read(&loss_acc).into_iter().step_by(ALIGN).collect();
                let ra = be.read(&rew_acc);
                let cost = env.take_cost(be);
                let stats = env.take_stats(be);
                let c = cost.report(crate::env::graph::msg_bits(d), e);
                // A window of no env step (a second row in one step) has no reward: NaN.
                let steps = (lc.steps_since_log / e as u64) as f64;
                let reward_per_agent_step =
                    ra.iter().map(|&x| x as f64).sum::<f64>() / (steps * rows as f64);
                let dt = t_log.elapsed().as_secs_f64();
                let ul = lc.updates_since_log.max(1) as f64;
                let comm_total = comm_overhead(method, &c);
                let mut grads = cnet.take_tensor_norms(be, ul);
                grads.extend(anet.take_tensor_norms(be, ul));
                let per_update =
                    counts_per(counters_log, be.device_counters(), lc.updates_since_log)
                        .unwrap_or((f64::NAN, f64::NAN));
                let mut row = vec![
                    ("global_step", st.env_steps as f64),
                    ("updates", st.updates as f64),
                    ("charts/episode_reward", reward_per_agent_step),
                    ("charts/episodes", stats.episodes as f64),
                    ("charts/noise_sigma", sigma as f64),
                    ("comm/overhead_1e5_bits", comm_total),
                    ("comm/opening_rate", c.opening_rate),
                    ("losses/critic", la[0] as f64 / ul),
                    ("losses/actor", -(la[1] as f64) * scale as f64 / ul),
                    ("losses/controller", la[2] as f64 / ul),
                    ("losses/critic_grad_norm", la[3] as f64 / ul),
                    ("losses/actor_grad_norm", la[4] as f64 / ul),
                    (
                        "perf/env_steps_per_s",
                        lc.steps_since_log as f64 / dt.max(1e-9),
                    ),
                    (
                        "perf/updates_per_s",
                        lc.updates_since_log as f64 / dt.max(1e-9),
                    ),
                    ("perf/elapsed_s", ctx.start.elapsed().as_secs_f64()),
                    (
                        "perf/update_share",
                        if timed {
                            t_update / (t_update + t_collect).max(1e-12)
                        } else {
                            f64::NAN
                        },
                    ),
                    (
                        "perf/update_agent_samples_per_s",
                        if timed {
                            (lc.updates_since_log * (m * n) as u64) as f64 / t_update.max(1e-12)
                        } else {
                            f64::NAN
                        },
                    ),
                    ("perf/dispatches_per_update", per_update.0),
                    ("perf/bytes_read_back_per_update", per_update.1),
                ];
                row.extend(memory_metrics(be));
                row.extend(grads);
                ctx.log(row)?;
                be.clear(&loss_acc);
                be.clear(&rew_acc);
                lc.updates_since_log = 0;
                (t_collect, t_update) = (0.0, 0.0);
                counters_log = be.device_counters();
                lc.steps_since_log = 0;
                t_log = std::time::Instant::now();
            }
        }
    }
    Ok(())
}

/// The networks a checkpoint holds: actor, critic, target actor, target critic.
struct Nets<'a, B: Backend>(&'a Net<B>, &'a Net<B>, &'a B::Buf, &'a B::Buf);

/// Write the replay file (if `save_replay`; else remove a stale one), then the checkpoint: a
/// crash between the two leaves a replay file whose stamp is not the checkpoint's, which resume
/// detects.
fn save<B: Backend>(
    be: &B,
    ctx: &mut RunCtx,
    env: &dyn EnvBatch<B>,
    carry: &Carry<'_, B>,
    lc: LoopCounters,
    nets: Nets<'_, B>,
    mut st: RunState,
) -> Result<()> {
    // A resumed run's pending metrics cut first: should it fail, no newer replay file is left
    // beside the older checkpoint.
    ctx.metrics.settle()?;
    let rp = crate::train::replay_path(&ctx.dir);
    if ctx.cfg.train.save_replay {
        save_carry(be, &ctx.dir, env, carry, lc, st)?;
    } else if rp.exists() {
        std::fs::remove_file(&rp)
            .with_context(|| format!("removing the stale {}", rp.display()))?;
    }
    let Nets(actor, critic, actor_target, critic_target) = nets;
    let mut ck = Checkpoint::default();
    actor.save(be, &mut ck);
    critic.save(be, &mut ck);
    ck.add_flat("target.", &actor.layout, &be.read(actor_target));
    ck.add_flat("target.", &critic.layout, &be.read(critic_target));
    st.actor_t = actor.t;
    st.critic_t = critic.t;
    ctx.save(ck, st)
}
