//! Training (DESIGN §4, §8): `ac2c-gpu train` and `ac2c-gpu eval`. One file per algorithm,
//! read top to bottom (collect → update → log): [`ddpg`] for CN and PP (continuous forces, a
//! centralized critic), [`reinforce`] for TJ (gas/brake, a value-head baseline). What they share
//! lives here: a network's parameters with their Adam state ([`Net`]), the method's gate and
//! lists, the run folder (config, metrics, checkpoints), the NaN guard and Ctrl-C.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod ddpg;
pub mod eval;
pub mod metrics;
pub mod policy;
pub mod reinforce;
pub mod state_file;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};

use crate::engine::{AdamConfig, Backend, ParamLayout};
use crate::env::batch::{EnvBackend, EnvBatch};
use crate::model::actor::{Gate, Lists};
use checkpoint::Checkpoint;
use config::{Method, RunConfig};
use metrics::{MetricsWriter, Row};

/// Words between device scalars that get their own views (256 bytes: every adapter's storage
/// offset alignment).
pub const ALIGN: usize = crate::engine::PARAM_ALIGN;

/// One network's flat parameters, gradients and Adam moments (one layout, llm.c style).
pub struct Net<B: Backend> {
    pub layout: ParamLayout,
    pub params: B::Buf,
    pub grads: B::Buf,
    pub m: B::Buf,
    pub v: B::Buf,
    /// √Σ grad² of the last [`Net::adam`] ([1], on the device).
    pub norm: B::Buf,
    /// Adam steps taken.
    pub t: u32,
    pub adam: AdamConfig,
    /// Each tensor's gradient norm, when `[train] log_tensor_grad_norms` asks for them.
    pub tensor_norms: Option<TensorNorms<B>>,
}

/// Each tensor's gradient norm before clipping (`[train] log_tensor_grad_norms`): one word per
/// layout entry every [`ALIGN`] words, the last update's in `last` and their sum since the last
/// metrics row in `acc`, with the metric names `grads/<tensor>`.
pub struct TensorNorms<B: Backend> {
    pub last: B::Buf,
    pub acc: B::Buf,
    /// Per layout entry: its view of the gradient, its word of `last` and its length (made
    /// once, not per update).
    parts: Vec<(B::Buf, B::Buf, usize)>,
    /// `grads/` + the layout entry's name, in layout order. Built once per run and leaked, since
    /// a metrics [`Row`] takes `&'static str` names.
    pub keys: Vec<&'static str>,
}

impl<B: Backend> Net<B> {
    pub fn new(be: &B, layout: ParamLayout, init: &[f32], lr: f64, clip: f64, label: &str) -> Self {
        let n = layout.total();
        assert_eq!(init.len(), n, "Net::new: init must match the layout");
        Net {
            params: be.upload(init, &format!("{label}.params")),
            grads: be.zeros(n, &format!("{label}.grads")),
            m: be.zeros(n, &format!("{label}.adam_m")),
            v: be.zeros(n, &format!("{label}.adam_v")),
            norm: be.zeros(1, &format!("{label}.grad_norm")),
            t: 0,
            adam: AdamConfig {
                lr,
                max_norm: Some(clip),
                ..AdamConfig::default()
            },
            layout,
            tensor_norms: None,
        }
    }

    /// Also measure each tensor's gradient norm in every [`Net::adam`] (one norm per tensor and
    /// one add per update on the device: a diagnostic, off by default).
    pub fn track_tensor_norms(&mut self, be: &B, label: &str) {
        let k = self.layout.entries().len();
        let keys = self
            .layout
            .entries()
            .iter()
            .map(|e| &*Box::leak(format!("grads/{}", e.name).into_boxed_str()))
            .collect();
        let last = be.zeros(k * ALIGN, &format!("{label}.tensor_grad_norms"));
        let parts = (self.layout.entries().iter().enumerate())
            .map(|(i, e)| {
                let g = be.slice(&self.grads, e.offset, e.len);
                (g, be.slice(&last, i * ALIGN, 1), e.len)
            })
            .collect();
        self.tensor_norms = Some(TensorNorms {
            acc: be.zeros(k * ALIGN, &format!("{label}.tensor_grad_norms_acc")),
            last,
            parts,
            keys,
        });
    }

    /// The metrics of [`Net::track_tensor_norms`]: each tensor's mean gradient norm over the
    /// `updates` since the last call, which restarts the sums (none when not tracked).
    pub fn take_tensor_norms(&self, be: &B, updates: f64) -> Row {
        let Some(tn) = &self.tensor_norms else {
            return Vec::new();
        };
        let sums = be.read(&tn.acc);
        be.clear(&tn.acc);
        tn.keys
            .iter()
            .zip(sums.into_iter().step_by(ALIGN))
            .map(|(k, s)| (*k, s as f64 / updates))
            .collect()
    }

    /// Clip by the global gradient norm, take one Adam step, zero the gradients.
    pub fn adam(&mut self, be: &B) {
        let n = self.layout.total();
        if let Some(tn) = &self.tensor_norms {
            for (g, out, len) in &tn.parts {
                be.global_norm(g, out, *len);
            }
            be.add(&tn.last, &tn.acc, B::len(&tn.acc), 1.0);
        }
        be.global_norm(&self.grads, &self.norm, n);
        self.t += 1;
        be.adam_step(
            &self.params,
            &self.grads,
            &self.m,
            &self.v,
            &self.norm,
            self.t,
            &self.adam,
        );
        be.clear(&self.grads);
    }

    /// Parameters and Adam moments into a checkpoint (`{prefix}`, `optim.exp_avg.`,
    /// `optim.exp_avg_sq.`).
    pub fn save(&self, be: &B, ck: &mut Checkpoint) {
        ck.add_flat("", &self.layout, &be.read(&self.params));
        ck.add_flat("optim.exp_avg.", &self.layout, &be.read(&self.m));
        ck.add_flat("optim.exp_avg_sq.", &self.layout, &be.read(&self.v));
    }

    /// Restore what [`Net::save`] wrote (`t` comes from the run state).
    pub fn load(&mut self, be: &B, ck: &Checkpoint, file: &str, t: u32) -> Result<()> {
        be.write(&self.params, &ck.read_flat("", &self.layout, file)?);
        be.write(
            &self.m,
            &ck.read_flat("optim.exp_avg.", &self.layout, file)?,
        );
        be.write(
            &self.v,
            &ck.read_flat("optim.exp_avg_sq.", &self.layout, file)?,
        );
        self.t = t;
        Ok(())
    }
}

/// The round-two gate of a method (rollouts and updates use the same).
pub fn gate_of(method: Method, threshold: f32) -> Gate {
    match method {
        Method::Ac2c => Gate::Learned { threshold },
        Method::Ac2cNoController | Method::Ac2cGnn => Gate::Open,
        Method::Ac2cOneRound | Method::NoComm => Gate::Closed,
        // The baselines' second round always happens (z ≡ 1).
        Method::Tarmac | Method::Sarnet | Method::Dicg | Method::Dgn => Gate::Open,
    }
}

/// The lists a method's actor sees given the env's: no_comm sees `empty` (self only), AC2C-GNN
/// and the baselines run round two over the one-hop lists (two rounds of one-hop), AC2C and its
/// other ablations use the one- and two-hop lists as built.
pub fn method_lists<'a, T>(method: Method, env: Lists<'a, T>, empty: Lists<'a, T>) -> Lists<'a, T> {
    match method {
        Method::NoComm => empty,
        m if m.one_hop_twice() => Lists {
            n2_idx: env.n1_idx,
            n2_count: env.n1_count,
            ..env
        },
        _ => env,
    }
}

/// Messages per timestep per env (1e5 bits) under the method's protocol (DESIGN §5).
pub fn comm_overhead(method: Method, c: &crate::env::graph::CommCost) -> f64 {
    match method {
        Method::NoComm => 0.0,
        Method::Ac2cOneRound => c.cost1,
        m if m.one_hop_twice() => c.total_gnn,
        _ => c.total_ac2c,
    }
}

/// The metrics row's memory pair: the backend's buffers now and at most so far, in MiB
/// ([`Backend::device_memory`]; on the CPU backend, the training thread's buffers).
pub fn memory_metrics<B: Backend>(be: &B) -> [(&'static str, f64); 2] {
    let m = be.device_memory();
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    [
        ("perf/device_mib", mib(m.live)),
        ("perf/device_mib_peak", mib(m.peak)),
    ]
}

/// Dispatches and bytes read back per unit (update, step) between two
/// [`Backend::device_counters`] readings, over `k` units (at least 1); None on the CPU.
pub fn counts_per(then: Option<(u64, u64)>, now: Option<(u64, u64)>, k: u64) -> Option<(f64, f64)> {
    let (then, now) = (then?, now?);
    let k = k.max(1) as f64;
    Some(((now.0 - then.0) as f64 / k, (now.1 - then.1) as f64 / k))
}

/// Empty lists (every count 0) for the `no_comm` method: each agent attends to itself only.
pub struct EmptyLists<B: Backend> {
    pub(crate) idx: B::Buf,
    pub(crate) count: B::Buf,
}

impl<B: Backend> EmptyLists<B> {
    pub fn new(be: &B, rows: usize, k: usize) -> Self {
        EmptyLists {
            idx: be.upload_u32(&vec![u32::MAX; (rows * k).max(1)], "empty.idx"),
            count: be.upload_u32(&vec![0; rows], "empty.count"),
        }
    }
    pub fn lists(&self) -> Lists<'_, B::Buf> {
        Lists {
            n1_idx: &self.idx,
            n1_count: &self.count,
            n2_idx: &self.idx,
            n2_count: &self.count,
        }
    }
}

/// Stop with a message naming the tensor if any of `bufs` (name, buffer, layout or None) holds a
/// NaN or an Inf, then `advice()` (what is kept and what to do: [`RunCtx::nan_advice`], formed
/// only on failure). Reads back one word per buffer (and, on failure, the offending buffer).
pub fn check_finite<B: Backend>(
    be: &B,
    what: &str,
    bufs: &[(&str, &B::Buf, Option<&ParamLayout>)],
    advice: impl FnOnce() -> String,
) -> Result<()> {
    // One 256-byte-aligned word per buffer (GPU views must start on the offset alignment).
    let count = be.zeros(bufs.len() * ALIGN, "nonfinite");
    for (i, (_, b, _)) in bufs.iter().enumerate() {
        be.count_nonfinite(b, &be.slice(&count, i * ALIGN, 1), B::len(b));
    }
    let counts = be.read_u32(&count);
    for (i, (name, b, layout)) in bufs.iter().enumerate() {
        let c = counts[i * ALIGN];
        if c == 0 {
            continue;
        }
        let c = c as u64;
        let mut detail = String::new();
        if let Some(l) = layout {
            let host = be.read(b);
            let bad: Vec<&str> = l
                .entries()
                .iter()
                .filter(|e| {
                    host[e.offset..e.offset + e.len]
                        .iter()
                        .any(|x| !x.is_finite())
                })
                .map(|e| e.name.as_str())
                .collect();
            detail = format!(" (tensors: {})", bad.join(", "));
        }
        bail!(
            "{what}: {c} NaN/Inf values in `{name}`{detail}. {}",
            advice()
        );
    }
    Ok(())
}

/// Command-line overrides of `ac2c-gpu train`.
#[derive(Clone, Debug, Default)]
pub struct TrainArgs {
    pub config: PathBuf,
    pub envs: Option<usize>,
    pub seed: Option<u32>,
    pub total_env_steps: Option<u64>,
    pub out: Option<PathBuf>,
    pub resume: bool,
    /// Show the progress bar (off in tests).
    pub progress: bool,
    /// Stop as Ctrl-C does once this many env-steps are done (a final checkpoint; the schedules
    /// still follow `total_env_steps`, so a resumed run continues as if never stopped). For
    /// tests and scripts that train in pieces.
    pub stop_at_env_steps: Option<u64>,
}

/// Counters saved with each checkpoint (metadata key `state`).
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize, PartialEq, Eq)]
pub struct RunState {
    pub env_steps: u64,
    pub updates: u64,
    pub actor_t: u32,
    pub critic_t: u32,
}

/// The run folder and everything an algorithm reports to.
pub struct RunCtx {
    pub cfg: RunConfig,
    pub dir: PathBuf,
    pub device: String,
    pub metrics: MetricsWriter,
    pub bar: indicatif::ProgressBar,
    /// [`TrainArgs::stop_at_env_steps`].
    pub stop_at: Option<u64>,
    pub start: Instant,
    /// Where a resumed run starts (None: a fresh run).
    pub resume_from: Option<(Checkpoint, RunState)>,
    /// Sync the device at phase boundaries so `perf/update_share` is real on a GPU (bench only).
    pub timing: bool,
    /// `resume_from` holds another run's networks to start from (this run folder, whose
    /// checkpoint it is), with the counters the caller chose, in a folder with no replay file
    /// (`bench update --policy`): the replay fills anew, which is what is meant, so it is not
    /// warned about, and an error loading the networks names that run's checkpoint.
    pub warm_start: Option<PathBuf>,
    /// `config.toml` is to be written from `cfg` with the first checkpoint: a resume changed
    /// the run's length (`--total-env-steps`), and a resume refused before it trains (a stale
    /// replay, a non-finite checkpoint) leaves the file as it was.
    pub rewrite_config: bool,
}

impl RunCtx {
    /// The checkpoint file `resume_from` was read from, as load errors name it: the warm
    /// start's run's, else this run's own.
    pub fn resume_source(&self) -> String {
        checkpoint_path(self.warm_start.as_deref().unwrap_or(&self.dir))
            .display()
            .to_string()
    }
}

/// The checkpoint file of a run folder.
pub fn checkpoint_path(dir: &Path) -> PathBuf {
    dir.join("checkpoint.safetensors")
}

/// The counters `ck` was saved with (its metadata `state`); `path`, its file, names it in the
/// errors.
pub fn checkpoint_state(ck: &Checkpoint, path: &Path) -> Result<RunState> {
    let s = ck
        .metadata
        .get("state")
        .with_context(|| format!("{}: no `state` metadata", path.display()))?;
    serde_json::from_str(s).with_context(|| format!("{}: bad `state` metadata", path.display()))
}

/// DDPG's loop state beside the checkpoint (replay buffer, envs, current step, accumulators;
/// `[train] save_replay`).
pub fn replay_path(dir: &Path) -> PathBuf {
    dir.join("replay.safetensors")
}

/// Set by the first Ctrl-C (or SIGTERM) of the process.
static STOP: AtomicBool = AtomicBool::new(false);
static HANDLER: OnceLock<()> = OnceLock::new();

/// Install the process-wide Ctrl-C / SIGTERM handler (once; later calls do nothing). The first
/// signal sets the flag [`stop_requested`] reads: every training loop then stops after its
/// current update and writes its final checkpoint, and `reproduce` stops after the current
/// cell. A second signal exits at once with status 130; every file is written atomically, so
/// the last complete checkpoint is kept.
pub fn install_stop_handler() {
    HANDLER.get_or_init(|| {
        let set = ctrlc::set_handler(|| {
            if STOP.swap(true, Ordering::SeqCst) {
                eprintln!(
                    "\ninterrupted again: exiting now (the last complete checkpoint is kept)"
                );
                std::process::exit(130);
            }
            eprintln!(
                "\ninterrupted: stopping after the current update and writing a final checkpoint \
                 (Ctrl-C again to quit at once)"
            );
        });
        if let Err(e) = set {
            eprintln!(
                "warning: could not install the Ctrl-C handler ({e}); Ctrl-C will end training \
                 without a final checkpoint"
            );
        }
    });
}

/// Whether Ctrl-C (or SIGTERM) asked this process to stop ([`install_stop_handler`]).
pub fn stop_requested() -> bool {
    STOP.load(Ordering::Relaxed)
}

impl RunCtx {
    /// Write metrics (and update the progress bar's message).
    pub fn log(&mut self, row: Row) -> Result<()> {
        let get = |k: &str| row.iter().find(|(n, _)| *n == k).map(|(_, v)| *v);
        let mut msg = String::new();
        if let Some(v) = get("perf/env_steps_per_s") {
            msg += &format!("{v:.0} env-steps/s");
        }
        if let Some(v) = get("charts/success_rate").filter(|v| v.is_finite()) {
            msg += &format!("  success {:.1}%", 100.0 * v);
        }
        if let Some(v) = get("charts/episode_reward").filter(|v| v.is_finite()) {
            msg += &format!("  reward {v:.3}");
        }
        if let Some(v) = get("comm/opening_rate").filter(|v| v.is_finite()) {
            msg += &format!("  open {:.2}", v);
        }
        self.bar.set_message(msg);
        self.metrics.write(&row)
    }

    /// Write the checkpoint atomically, with the config and the counters in its metadata. A
    /// resumed run that has not logged a row yet first drops the rows logged after the checkpoint
    /// it resumed from, so no later resume finds rows that this run did not write.
    pub fn save(&mut self, mut ck: Checkpoint, state: RunState) -> Result<()> {
        self.metrics.settle()?;
        ck.metadata
            .insert("config".into(), self.cfg.to_json().to_string());
        ck.metadata
            .insert("state".into(), serde_json::to_string(&state)?);
        ck.write_atomic(&checkpoint_path(&self.dir))?;
        self.write_config_if_due()
    }

    /// Write `config.toml` if [`RunCtx::rewrite_config`] asks for it (once).
    fn write_config_if_due(&mut self) -> Result<()> {
        if std::mem::take(&mut self.rewrite_config) {
            let path = self.dir.join("config.toml");
            checkpoint::write_file_atomic(&path, self.cfg.to_toml().as_bytes())?;
        }
        Ok(())
    }

    /// What a NaN stop keeps and what to do next ([`check_finite`]'s advice). Every checkpoint
    /// is written after a check passed, so the one on disk (if any) is finite.
    pub fn nan_advice(&self) -> String {
        let ck = checkpoint_path(&self.dir);
        let lr = self.lr_keys();
        if self.timing || self.warm_start.is_some() {
            // `bench update`: a temporary folder, nothing to keep or resume.
            format!("Stopped (a benchmark's temporary run): try a lower {lr} or grad_clip in its config")
        } else if ck.exists() {
            format!(
                "Training stopped; the last checkpoint, {}, is kept (it was checked): lower \
                 {lr} or grad_clip in {} and --resume, or train anew",
                ck.display(),
                self.dir.join("config.toml").display()
            )
        } else {
            format!(
                "Training stopped before its first checkpoint (every {} updates), so there is \
                 none to keep: train again with a lower {lr} or grad_clip (another --out, or \
                 delete {} first)",
                self.cfg.train.checkpoint_every,
                self.dir.display()
            )
        }
    }

    /// [`check_finite`]'s advice when the checkpoint a run resumed from is itself not finite.
    pub fn resumed_nan_advice(&self) -> String {
        format!(
            "{} itself holds them, so the run cannot continue from it: train it again (another \
             --out), with a lower {} or grad_clip",
            self.resume_source(),
            self.lr_keys()
        )
    }

    /// The config's learning rates, by name.
    fn lr_keys(&self) -> &'static str {
        match self.cfg.algo() {
            "ddpg" => "lr_actor / lr_critic",
            _ => "lr_actor",
        }
    }

    /// Whether the loop should stop (before its next iteration) at `env_steps`: Ctrl-C, or
    /// [`RunCtx::stop_at`] reached.
    pub fn stopped(&self, env_steps: u64) -> bool {
        stop_requested() || self.stop_at.is_some_and(|s| env_steps >= s)
    }
}

/// Resolve the config and the run folder, then run the algorithm on `be`.
pub fn train<B: EnvBackend>(be: &B, args: &TrainArgs) -> Result<PathBuf> {
    let (cfg, dir, resume_from, rewrite_config) = prepare_run(args)?;
    let opts = RunOptions {
        progress: args.progress,
        timing: false,
        stop_at: args.stop_at_env_steps,
        warm_start: None,
        rewrite_config,
    };
    run_with(be, cfg, &dir, resume_from, opts)?;
    Ok(dir)
}

/// Run the algorithm of `cfg` with its run folder `dir` (which must exist).
pub fn run_in<B: EnvBackend>(
    be: &B,
    cfg: RunConfig,
    dir: &Path,
    resume_from: Option<(Checkpoint, RunState)>,
    progress: bool,
    timing: bool,
) -> Result<()> {
    let opts = RunOptions {
        progress,
        timing,
        ..Default::default()
    };
    run_with(be, cfg, dir, resume_from, opts)
}

/// How [`run_with`] runs.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Show the progress bar.
    pub progress: bool,
    /// [`RunCtx::timing`].
    pub timing: bool,
    /// [`RunCtx::stop_at`].
    pub stop_at: Option<u64>,
    /// [`RunCtx::warm_start`].
    pub warm_start: Option<PathBuf>,
    /// [`RunCtx::rewrite_config`].
    pub rewrite_config: bool,
}

/// [`run_in`] with all its options.
pub fn run_with<B: EnvBackend>(
    be: &B,
    cfg: RunConfig,
    dir: &Path,
    resume_from: Option<(Checkpoint, RunState)>,
    opts: RunOptions,
) -> Result<()> {
    let RunOptions {
        progress,
        timing,
        stop_at,
        warm_start,
        rewrite_config,
    } = opts;
    // `perf/device_mib_peak` is this run's (a process may train several: `reproduce`, tests).
    be.reset_device_peak();
    let mut env: Box<dyn EnvBatch<B>> = be.make_env(&cfg.env, cfg.train.envs, cfg.train.seed)?;
    let bar = if progress {
        let b = indicatif::ProgressBar::new(cfg.train.total_env_steps);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} env-steps  {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        b
    } else {
        indicatif::ProgressBar::hidden()
    };
    install_stop_handler();
    let resumed_at = resume_from.as_ref().map(|(_, s)| s.env_steps);
    let mut ctx = RunCtx {
        metrics: MetricsWriter::open(dir, resumed_at)?,
        device: be.describe(),
        cfg,
        dir: dir.to_path_buf(),
        bar,
        stop_at,
        start: Instant::now(),
        resume_from,
        timing,
        warm_start,
        rewrite_config,
    };
    match ctx.cfg.algo() {
        "ddpg" => ddpg::run(be, env.as_mut(), &mut ctx)?,
        _ => reinforce::run(be, env.as_mut(), &mut ctx)?,
    }
    // A resume to exactly the steps done saves nothing, but its new length is still the run's.
    ctx.write_config_if_due()?;
    // A resumed run that had nothing left to do wrote no row and no checkpoint: its cut now.
    ctx.metrics.settle()?;
    ctx.bar.finish();
    Ok(())
}

/// Parse the config, apply the overrides, make (or reopen) the run folder.
/// A resolved run: its config, its folder, where a resumed run starts, and whether its
/// config.toml is to be rewritten ([`RunCtx::rewrite_config`]).
type PreparedRun = (RunConfig, PathBuf, Option<(Checkpoint, RunState)>, bool);

fn prepare_run(args: &TrainArgs) -> Result<PreparedRun> {
    if args.resume {
        let dir = args
            .out
            .clone()
            .context("--resume needs --out runs/NAME (the run folder to continue)")?;
        let cfg_path = dir.join("config.toml");
        let (mut cfg, ck) = eval::load_run(&dir)?;
        // The run's own values may be repeated (a script's one command line); others not.
        for (flag, differs) in [
            ("--config", !args.config.as_os_str().is_empty()),
            ("--envs", args.envs.is_some_and(|e| e != cfg.train.envs)),
            ("--seed", args.seed.is_some_and(|v| v != cfg.train.seed)),
        ] {
            ensure!(
                !differs,
                "{flag} cannot be used with --resume: a resumed run continues with its own {} \
                 (edit that file to change a setting, or start a new run with another --out)",
                cfg_path.display()
            );
        }
        let ck_path = checkpoint_path(&dir);
        let state = checkpoint_state(&ck, &ck_path)?;
        // Before --total-env-steps, which is a change asked for.
        if let Some(changes) = config_changes(&ck, &cfg) {
            eprintln!(
                "note: {} differs from the config its checkpoint was saved with ({changes}); the \
                 run continues with {}'s",
                cfg_path.display(),
                cfg_path.display()
            );
        }
        let done = state.env_steps;
        let mut rewrite = false;
        match args.total_env_steps {
            Some(t) => {
                ensure!(
                    t >= done,
                    "--total-env-steps {t} is below the {done} env-steps {} has already trained: \
                     give at least {done} (more to train further)",
                    dir.display()
                );
                // The folder's config stays the run's: a later --resume keeps this length.
                rewrite = t != cfg.train.total_env_steps;
                cfg.train.total_env_steps = t;
            }
            None if done >= cfg.train.total_env_steps => eprintln!(
                "note: {} has trained all its {} env-steps; nothing to do (pass \
                 --total-env-steps N with N above that to train further)",
                dir.display(),
                cfg.train.total_env_steps
            ),
            None => {}
        }
        return Ok((cfg, dir, Some((ck, state)), rewrite));
    }
    ensure!(
        args.envs != Some(0),
        "--envs 0: give at least 1 (the env copies stepped at once)"
    );
    let mut cfg = RunConfig::from_file(&args.config)?;
    if let Some(e) = args.envs {
        cfg.train.envs = e;
    }
    if let Some(s) = args.seed {
        cfg.train.seed = s;
    }
    if let Some(t) = args.total_env_steps {
        cfg.train.total_env_steps = t;
    }
    cfg.validate()?;
    let dir = match &args.out {
        Some(d) => d.clone(),
        None => {
            let stem = args
                .config
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "run".into());
            let stamp = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            PathBuf::from("runs").join(format!("{stem}-s{}-{stamp}", cfg.train.seed))
        }
    };
    ensure!(
        !dir.exists() || dir.is_dir(),
        "--out {}: that is a file; give a folder for the run (it is created)",
        dir.display()
    );
    if checkpoint_path(&dir).exists() {
        bail!(
            "{} already holds a run: pass --resume to continue it, or another --out",
            dir.display()
        );
    }
    // A run that stopped before its first checkpoint has nothing to resume, but the rows it
    // logged are still someone's: refuse rather than overwrite them. (One that failed before
    // logging a row left only its config and empty metrics files, which a retry may replace.)
    let metrics = dir.join("metrics.jsonl");
    if std::fs::metadata(&metrics).is_ok_and(|m| m.len() > 0) {
        bail!(
            "{} holds the metrics.jsonl rows of an earlier run but no checkpoint, so it cannot \
             be resumed; give another --out, or delete the folder to train there again",
            dir.display()
        );
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    checkpoint::write_file_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
    Ok((cfg, dir, None, false))
}

/// The settings in which `cfg` differs from the config `ck` was saved with (its metadata
/// `config`), as "[train] lr_actor 0.003 → 0.001, ..."; None when they agree or the checkpoint
/// has none.
fn config_changes(ck: &Checkpoint, cfg: &RunConfig) -> Option<String> {
    let saved: serde_json::Value = serde_json::from_str(ck.metadata.get("config")?).ok()?;
    let now = cfg.to_json();
    let mut changes = Vec::new();
    for table in ["env", "model", "train"] {
        let (a, b) = (&saved[table], &now[table]);
        let keys: std::collections::BTreeSet<&String> = a
            .as_object()
            .into_iter()
            .chain(b.as_object())
            .flat_map(|o| o.keys())
            .collect();
        for k in keys {
            if a.get(k) != b.get(k) {
                let show =
                    |v: Option<&serde_json::Value>| v.map_or("unset".into(), |v| v.to_string());
                changes.push(format!(
                    "[{table}] {k} {} → {}",
                    show(a.get(k)),
                    show(b.get(k))
                ));
            }
        }
    }
    (!changes.is_empty()).then(|| changes.join(", "))
}

/// Mean of `v` and its (population) standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64;
    (m, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::graph::CommCounts;

    /// A window of no steps reports no cost (NaN), one with no active agent no opening rate;
    /// no communication still costs nothing.
    #[test]
    fn an_empty_window_reports_nothing_measured() {
        let r = CommCounts::default().report(4096.0, 2);
        for m in [Method::Ac2c, Method::Ac2cOneRound, Method::Tarmac] {
            assert!(comm_overhead(m, &r).is_nan(), "{m:?}");
        }
        assert!(r.opening_rate.is_nan());
        assert_eq!(comm_overhead(Method::NoComm, &r), 0.0);
        let steps_no_agents = CommCounts {
            steps: 3,
            ..CommCounts::default()
        };
        let r = steps_no_agents.report(4096.0, 2);
        assert_eq!(comm_overhead(Method::Ac2c, &r), 0.0);
        assert!(r.opening_rate.is_nan());
    }

    #[test]
    fn each_method_pays_its_protocol() {
        // 2 envs, 1 step: Σ|N1| = 6, Σ|N2| = 4, two agents opened with 3 two-hop neighbours.
        let c = CommCounts {
            n1: 6,
            n2_open: 3,
            n2_all: 4,
            opened: 2,
            agents: 8,
            steps: 1,
        };
        let r = c.report(4096.0, 2);
        let w = 4096.0 / (2.0 * 1e5);
        assert!((comm_overhead(Method::Ac2cOneRound, &r) - 6.0 * w).abs() < 1e-12);
        assert!((comm_overhead(Method::Ac2cGnn, &r) - 12.0 * w).abs() < 1e-12);
        // The baselines pay the GNN protocol: two rounds of one-hop, whatever N2 is.
        for m in [Method::Tarmac, Method::Sarnet, Method::Dicg, Method::Dgn] {
            assert!((comm_overhead(m, &r) - 12.0 * w).abs() < 1e-12, "{m:?}");
        }
        assert!((comm_overhead(Method::Ac2c, &r) - (6.0 + 2.0 * 3.0) * w).abs() < 1e-12);
        assert_eq!(comm_overhead(Method::NoComm, &r), 0.0);
        let (a, b, e) = (1u32, 2u32, 0u32);
        let env = Lists {
            n1_idx: &a,
            n1_count: &a,
            n2_idx: &b,
            n2_count: &b,
        };
        let empty = Lists {
            n1_idx: &e,
            n1_count: &e,
            n2_idx: &e,
            n2_count: &e,
        };
        for m in [
            Method::Ac2cGnn,
            Method::Tarmac,
            Method::Sarnet,
            Method::Dicg,
            Method::Dgn,
        ] {
            let g = method_lists(m, env, empty);
            assert_eq!(
                (*g.n1_idx, *g.n1_count, *g.n2_idx, *g.n2_count),
                (1, 1, 1, 1),
                "{m:?}: both rounds use the one-hop lists"
            );
        }
        let l = method_lists(Method::Ac2c, env, empty);
        assert_eq!(*l.n2_idx, 2);
        let n = method_lists(Method::NoComm, env, empty);
        assert_eq!((*n.n1_count, *n.n2_count), (0, 0));
    }
}
