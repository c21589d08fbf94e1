//! `ac2c-gpu reproduce`: the paper's tables (DESIGN §9) from one command.
//!
//! A table is a set of **cells**; one cell is one training run and its evaluation, identified by
//! (task, method, threshold T, range L, seed) and named canonically, e.g. `cn-ac2c-T0.3-L1-s1`.
//! Tables reference cells, so a cell two tables need (CN AC2C at L = 1 is in tables 2, 4, 5 and
//! the ablation) trains once. Everything lives under `--out`:
//!
//! ```text
//!   OUT/cells/<id>/config.toml   the resolved config of the cell (budget config + overrides)
//!   OUT/cells/<id>/run/          the training run folder (metrics.jsonl, checkpoint, ...)
//!   OUT/cells/<id>/eval.json     the EvalResult, written atomically once eval has finished
//!   OUT/table1.md ... table5.md, OUT/ablation.md
//!   OUT/curves/<table>-<task>.svg   mean ± std across seeds of the training curves
//!   OUT/jobs.txt                 (--emit-jobs) one self-contained command per cell
//! ```
//!
//! Resumable cell by cell: a cell with `eval.json` is skipped. A cell whose run stopped before
//! its last env-step (a crash, Ctrl-C, a job's time limit) continues according to how `train
//! --resume`: it resumes exactly (the metrics rows logged after the checkpoint are dropped
//! first, so the resumed run writes the rows an uninterrupted run would): REINFORCE (TJ) from
//! its episode-boundary checkpoint, DDPG (CN, PP) from its checkpoint and the replay file
//! written with it. A DDPG run without a matching replay file (`save_replay = false`, or a crash
//! between the two writes) starts over instead, so the tables hold uninterrupted runs' numbers.
//! Either way a crash loses at most the cell in progress. Ctrl-C stops after the current cell
//! has written its final checkpoint; rerunning the same command continues.
//!
//! Beyond one machine: `--emit-jobs` writes one command per cell (`--cell ID` trains and
//! evaluates only that cell), for GNU parallel or a SLURM job array; `--collect DIR...` reads the
//! finished cells of several result folders and writes the tables and curves without training.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, ensure, Context, Result};
use serde::Deserialize;

use crate::env::batch::EnvBackend;
use crate::train::checkpoint::{write_file_atomic, Checkpoint};
use crate::train::config::{Method, RunConfig};
use crate::train::eval::{eval, EvalArgs, EvalFrom};
use crate::train::{checkpoint_path, checkpoint_state, mean_std, RunState, TrainArgs};

/// A task of the paper's tables.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Task {
    /// Cooperative Navigation (`coop_nav`), DDPG.
    CoopNav,
    /// Predator Prey (`predator_prey`), DDPG.
    PredatorPrey,
    /// Traffic Junction medium (`tj_medium`), REINFORCE.
    TjMedium,
    /// Traffic Junction hard (`tj_hard`), REINFORCE.
    TjHard,
}

impl Task {
    /// Every task, in the order of [`Budget::configs`].
    pub const ALL: [Task; 4] = [
        Task::CoopNav,
        Task::PredatorPrey,
        Task::TjMedium,
        Task::TjHard,
    ];

    /// The prefix of its cell ids: `cn`, `pp`, `tjm`, `tjh`.
    pub fn short(self) -> &'static str {
        match self {
            Task::CoopNav => "cn",
            Task::PredatorPrey => "pp",
            Task::TjMedium => "tjm",
            Task::TjHard => "tjh",
        }
    }

    /// The env `kind` (also the task's name in curve file names).
    pub fn kind(self) -> &'static str {
        match self {
            Task::CoopNav => "coop_nav",
            Task::PredatorPrey => "predator_prey",
            Task::TjMedium => "tj_medium",
            Task::TjHard => "tj_hard",
        }
    }

    /// Whether the task is Traffic Junction (success rate, REINFORCE).
    pub fn is_tj(self) -> bool {
        matches!(self, Task::TjMedium | Task::TjHard)
    }

    /// Index into a budget's per-task arrays.
    fn index(self) -> usize {
        self as usize
    }

    /// The training-curve metric and its axis label.
    fn curve_metric(self) -> (&'static str, &'static str) {
        if self.is_tj() {
            (
                "charts/success_rate",
                "success rate (training, sampled actions)",
            )
        } else {
            (
                "charts/episode_reward",
                "reward per agent-step (training, with noise)",
            )
        }
    }
}

/// The five methods of tables 1, 2, 3 and 5 (the paper's comparison).
pub const COMPARED: [Method; 5] = [
    Method::Ac2c,
    Method::Tarmac,
    Method::Sarnet,
    Method::Dicg,
    Method::Dgn,
];

/// The methods of the ablation table.
pub const ABLATED: [Method; 5] = [
    Method::Ac2c,
    Method::Ac2cNoController,
    Method::Ac2cGnn,
    Method::Ac2cOneRound,
    Method::NoComm,
];

/// Table 4's thresholds T = 0, 0.1, ..., 0.6.
pub fn sweep_thresholds() -> Vec<f32> {
    (0..=6).map(|i| i as f32 / 10.0).collect()
}

/// Table 5's communication ranges L.
pub const SWEEP_RANGES: [f32; 4] = [0.3, 0.5, 1.0, 1.5];

/// One of the paper's tables (DESIGN §9).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Table {
    /// TJ success % (medium, hard) and overhead, five methods.
    T1,
    /// CN reward at L = 1, five methods.
    T2,
    /// PP reward at L = 1, five methods.
    T3,
    /// AC2C's threshold sweep on CN: reward, overhead, opening rate per T.
    T4,
    /// Range sweep on CN and PP, five methods × L.
    T5,
    /// AC2C's ablations on CN, PP and TJ medium.
    Ablation,
}

impl Table {
    /// Every table, in the order `--table all` writes them.
    pub const ALL: [Table; 6] = [
        Table::T1,
        Table::T2,
        Table::T3,
        Table::T4,
        Table::T5,
        Table::Ablation,
    ];

    /// The `--table` value of this table.
    pub fn name(self) -> &'static str {
        match self {
            Table::T1 => "1",
            Table::T2 => "2",
            Table::T3 => "3",
            Table::T4 => "4",
            Table::T5 => "5",
            Table::Ablation => "ablation",
        }
    }

    /// The stem of its files: `table1` ... `table5`, `ablation`.
    pub fn stem(self) -> &'static str {
        match self {
            Table::T1 => "table1",
            Table::T2 => "table2",
            Table::T3 => "table3",
            Table::T4 => "table4",
            Table::T5 => "table5",
            Table::Ablation => "ablation",
        }
    }

    /// Parse a `--table` value: `1` ... `5`, `ablation`, or `all` (every table).
    pub fn parse_list(s: &str) -> Result<Vec<Table>> {
        if s == "all" {
            return Ok(Table::ALL.to_vec());
        }
        match Table::ALL.into_iter().find(|t| t.name() == s) {
            Some(t) => Ok(vec![t]),
            None => bail!("--table `{s}` is not a table: use 1, 2, 3, 4, 5, ablation or all"),
        }
    }

    /// The rows of the table as cell keys (seed left open), in display order; its curves
    /// group them by task.
    pub fn keys(self, budget: &Budget) -> Result<Vec<Key>> {
        let base = |task: Task| -> Result<(f32, f32)> {
            let c = budget.base(task)?;
            Ok((c.model.threshold, c.env.spec().comm_range))
        };
        let key = |task, method, threshold, comm_range| Key {
            task,
            method,
            threshold,
            comm_range,
        };
        let mut keys = Vec::new();
        match self {
            Table::T1 => {
                for task in [Task::TjMedium, Task::TjHard] {
                    let (t, l) = base(task)?;
                    keys.extend(COMPARED.map(|m| key(task, m, t, l)));
                }
            }
            Table::T2 | Table::T3 => {
                let task = if self == Table::T2 {
                    Task::CoopNav
                } else {
                    Task::PredatorPrey
                };
                let (t, _) = base(task)?;
                keys.extend(COMPARED.map(|m| key(task, m, t, 1.0)));
            }
            Table::T4 => {
                keys.extend(
                    sweep_thresholds()
                        .into_iter()
                        .map(|t| key(Task::CoopNav, Method::Ac2c, t, 1.0)),
                );
            }
            Table::T5 => {
                for task in [Task::CoopNav, Task::PredatorPrey] {
                    let (t, _) = base(task)?;
                    for m in COMPARED {
                        keys.extend(SWEEP_RANGES.map(|l| key(task, m, t, l)));
                    }
                }
            }
            Table::Ablation => {
                for task in [Task::CoopNav, Task::PredatorPrey, Task::TjMedium] {
                    let (t, l) = base(task)?;
                    let l = if task.is_tj() { l } else { 1.0 };
                    keys.extend(ABLATED.map(|m| key(task, m, t, l)));
                }
            }
        }
        Ok(keys)
    }
}

/// A cell without its seed: one row entry of a table (its value is the mean over seeds).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Key {
    /// The task.
    pub task: Task,
    /// The method (`[model] method`).
    pub method: Method,
    /// Controller threshold T (`[model] threshold`; only AC2C's gate uses it).
    pub threshold: f32,
    /// Communication range L (`[env] comm_range`; TJ: cells).
    pub comm_range: f32,
}

impl Key {
    /// The cell of this key with seed `seed`.
    pub fn cell(self, seed: u32) -> Cell {
        Cell { key: self, seed }
    }
}

/// One training run + evaluation: a key and a seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Cell {
    /// Task, method, T and L.
    pub key: Key,
    /// `[train] seed`.
    pub seed: u32,
}

impl Cell {
    /// The canonical id, `<task>-<method>-T<T>-L<L>-s<seed>`, e.g. `cn-ac2c-T0.3-L1-s1` (numbers
    /// in their shortest form: T0, L1, L0.5).
    pub fn id(&self) -> String {
        let k = &self.key;
        format!(
            "{}-{}-T{}-L{}-s{}",
            k.task.short(),
            k.method.name(),
            k.threshold,
            k.comm_range,
            self.seed
        )
    }

    /// The resolved config: the budget's base config of the task with this cell's method,
    /// threshold, range and seed.
    pub fn config(&self, budget: &Budget) -> Result<RunConfig> {
        let mut c = budget.base(self.key.task)?;
        c.model.method = self.key.method;
        if c.model.method != Method::Ac2c {
            // The hold of AC2C's learned gate means nothing to a method without one.
            c.train.gate_open_until = 0;
        }
        c.model.threshold = self.key.threshold;
        c.env.set_comm_range(self.key.comm_range);
        c.train.seed = self.seed;
        c.validate()
            .with_context(|| format!("cell {} of budget `{}`", self.id(), budget.name))?;
        Ok(c)
    }
}

/// Per-task overrides a budget applies to its base configs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Overrides {
    /// `[train] total_env_steps`, if not the config's.
    pub total_env_steps: Option<u64>,
    /// `[train] log_every`, if not the config's (points on the training curves).
    pub log_every: Option<u64>,
}

/// A compute budget: the base config of every task and the evaluation size. The configs are
/// compiled into the binary, so the commands of `--emit-jobs` run wherever the binary does
/// (edit `configs/...` and rebuild to change a budget).
#[derive(Clone, Copy, Debug)]
pub struct Budget {
    /// `--budget` value.
    pub name: &'static str,
    /// One line for table headers and the help.
    pub about: &'static str,
    /// (repository path, text) of the base config of each task, in [`Task::ALL`] order.
    pub configs: [(&'static str, &'static str); 4],
    /// Overrides of each task's config, in [`Task::ALL`] order.
    pub overrides: [Overrides; 4],
    /// Evaluation episodes per cell.
    pub eval_episodes: usize,
}

const NO_OVERRIDES: Overrides = Overrides {
    total_env_steps: None,
    log_every: None,
};

/// The budgets (README: "Reproducing the paper's tables").
///
/// | budget | configs | training | eval episodes | meant for |
/// |---|---|---|---|---|
/// | `tiny` | `configs/smoke/*.toml` (4 agents / 4 cars, 6 on TJ hard; D = 32; short episodes) | CN, PP 1 280 env-steps (64 DDPG updates), TJ 8 REINFORCE iterations | 64 | CI: `--table all --seeds 1` in ≈ 2 min (dev profile, 2 cores) |
/// | `cpu` | `configs/cpu/*.toml` (the paper's envs but TJ on IC3Net's 14×14 / 18×18 grids, D = 128, larger lr/clip) | the configs' (CN, PP 400 k; TJ medium 3.6 M, hard 14 M env-steps) | 2 048 | a CPU: tens of minutes per cell |
/// | `full` | `configs/*.toml` (CN, PP: the paper's settings; TJ: `configs/tj_*_ic3net.toml`, IC3Net's grids at 4096 envs) | the configs' (CN, PP 2 M; TJ medium 14.4 M, hard 56 M env-steps) | 20 000 (the paper's) | a GPU |
pub const BUDGETS: [Budget; 3] = [
    Budget {
        name: "tiny",
        about:
            "smoke configs (tiny worlds, D = 32), a few dozen updates per cell, 64 eval episodes: \
                checks the pipeline, not the paper's numbers",
        configs: [
            (
                "configs/smoke/coop_nav.toml",
                include_str!("../configs/smoke/coop_nav.toml"),
            ),
            (
                "configs/smoke/predator_prey.toml",
                include_str!("../configs/smoke/predator_prey.toml"),
            ),
            (
                "configs/smoke/tj_medium.toml",
                include_str!("../configs/smoke/tj_medium.toml"),
            ),
            (
                "configs/smoke/tj_hard.toml",
                include_str!("../configs/smoke/tj_hard.toml"),
            ),
        ],
        overrides: [
            // 16 envs: 16 warm-up steps (256 transitions), then 64 updates.
            Overrides {
                total_env_steps: Some(16 * 80),
                log_every: Some(8),
            },
            Overrides {
                total_env_steps: Some(16 * 80),
                log_every: Some(8),
            },
            // 64 envs × 12 steps per iteration: 8 iterations.
            Overrides {
                total_env_steps: Some(64 * 12 * 8),
                log_every: Some(1),
            },
            // 64 envs × 16 steps per iteration: 8 iterations.
            Overrides {
                total_env_steps: Some(64 * 16 * 8),
                log_every: Some(1),
            },
        ],
        eval_episodes: 64,
    },
    Budget {
        name: "cpu",
        about: "configs/cpu (the paper's envs and D = 128, larger learning rates and clip 1.0 so \
                learning shows on 2 cores; TJ in IC3Net's 14×14 medium and 18×18 hard settings \
                with their arrival curricula, AC2C's round two held open for the first third of \
                training; TJ hard 89.5 / 67.8 / 47.5 % on seeds 1–3), 2048 eval episodes",
        configs: [
            (
                "configs/cpu/coop_nav.toml",
                include_str!("../configs/cpu/coop_nav.toml"),
            ),
            (
                "configs/cpu/predator_prey.toml",
                include_str!("../configs/cpu/predator_prey.toml"),
            ),
            (
                "configs/cpu/tj_medium.toml",
                include_str!("../configs/cpu/tj_medium.toml"),
            ),
            (
                "configs/cpu/tj_hard.toml",
                include_str!("../configs/cpu/tj_hard.toml"),
            ),
        ],
        overrides: [NO_OVERRIDES; 4],
        eval_episodes: 2048,
    },
    Budget {
        name: "full",
        about: "configs/*.toml for a GPU: CN and PP with the paper's settings, TJ in IC3Net's \
                grids (14×14 medium, 18×18 hard) at 4096 envs with the CPU recipes scaled \
                (configs/tj_*_ic3net.toml; DESIGN §6's 6×6 and 9×9 grids are too dense for the \
                paper's numbers), 20000 eval episodes (the paper's count)",
        configs: [
            (
                "configs/coop_nav.toml",
                include_str!("../configs/coop_nav.toml"),
            ),
            (
                "configs/predator_prey.toml",
                include_str!("../configs/predator_prey.toml"),
            ),
            (
                "configs/tj_medium_ic3net.toml",
                include_str!("../configs/tj_medium_ic3net.toml"),
            ),
            (
                "configs/tj_hard_ic3net.toml",
                include_str!("../configs/tj_hard_ic3net.toml"),
            ),
        ],
        overrides: [NO_OVERRIDES; 4],
        eval_episodes: 20_000,
    },
];

impl Budget {
    /// The budget named `name` (`tiny`, `cpu`, `full`).
    pub fn parse(name: &str) -> Result<&'static Budget> {
        BUDGETS
            .iter()
            .find(|b| b.name == name)
            .with_context(|| format!("--budget `{name}` is not a budget: use tiny, cpu or full"))
    }

    /// The task's base config with the budget's overrides (the file named in errors is the
    /// repository path it was compiled from).
    pub fn base(&self, task: Task) -> Result<RunConfig> {
        let (file, text) = self.configs[task.index()];
        let mut c = RunConfig::parse(text, &format!("{file} (budget `{}`)", self.name))?;
        ensure!(
            c.env.kind() == task.kind(),
            "{file}: [env] kind = \"{}\", but budget `{}` uses it for {}",
            c.env.kind(),
            self.name,
            task.kind()
        );
        let o = self.overrides[task.index()];
        if let Some(t) = o.total_env_steps {
            c.train.total_env_steps = t;
        }
        if let Some(l) = o.log_every {
            c.train.log_every = l;
        }
        Ok(c)
    }
}

/// What `reproduce` is asked to do (the command line's flags).
#[derive(Clone, Debug)]
pub struct ReproduceArgs {
    /// `--table`: `1` ... `5`, `ablation` or `all`.
    pub table: String,
    /// `--seeds S`: seeds 1..=S.
    pub seeds: u32,
    /// `--budget`: `tiny`, `cpu` or `full`.
    pub budget: String,
    /// `--device` as given (`auto`, `gpu`, `cpu`): repeated in the commands of `--emit-jobs`.
    pub device: String,
    /// `--out`: the results folder.
    pub out: PathBuf,
    /// `--emit-jobs`: write `OUT/jobs.txt` and train nothing.
    pub emit_jobs: bool,
    /// `--cell ID`: train and evaluate only this cell, write no tables.
    pub cell: Option<String>,
    /// `--collect DIR...`: write tables and curves from these folders' cells, train nothing.
    pub collect: Vec<PathBuf>,
    /// The program `--emit-jobs` names in its commands (the CLI passes its own path).
    pub program: String,
    /// The command line, for the tables' headers.
    pub command: String,
    /// Show each training run's progress bar.
    pub progress: bool,
    /// `--from`, `--y-range`, `--smooth`: how the curves are drawn (each seed's curve is cut and
    /// smoothed before the seeds' mean and std are taken).
    pub view: crate::plot::View,
}

impl ReproduceArgs {
    /// Defaults for `--table table --budget budget --out out` (1 seed, CPU, no progress bar).
    pub fn new(table: &str, budget: &str, out: &Path) -> Self {
        ReproduceArgs {
            table: table.into(),
            seeds: 1,
            budget: budget.into(),
            device: "cpu".into(),
            out: out.to_path_buf(),
            emit_jobs: false,
            cell: None,
            collect: Vec::new(),
            program: "ac2c-gpu".into(),
            command: format!(
                "ac2c-gpu reproduce --table {table} --budget {budget} --out {}",
                out.display()
            ),
            progress: false,
            view: crate::plot::View::default(),
        }
    }
}

/// What a `reproduce` call did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Summary {
    /// Cells the requested tables need (all seeds), or 1 with `--cell`.
    pub cells: usize,
    /// Cells trained from scratch (stopped DDPG cells without their replay file count here).
    pub trained: usize,
    /// Cells whose stopped run was resumed from its checkpoint.
    pub resumed: usize,
    /// Cells evaluated in this call (trained, resumed, or trained earlier without an eval).
    pub evaluated: usize,
    /// Cells skipped because their `eval.json` exists.
    pub skipped: usize,
    /// Ids of cells with no `eval.json` anywhere (`--collect`), left out of the means.
    pub missing: Vec<String>,
    /// Cells whose training or evaluation failed in this call: (id, error).
    pub failed: Vec<(String, String)>,
    /// Table files written.
    pub tables: Vec<PathBuf>,
    /// Curve files written.
    pub curves: Vec<PathBuf>,
    /// `OUT/jobs.txt`, with `--emit-jobs`.
    pub jobs: Option<PathBuf>,
}

/// The part of `eval.json` (an [`crate::train::eval::EvalResult`]) the tables use.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct CellEval {
    /// Env kind.
    pub env: String,
    /// Method name.
    pub method: String,
    /// T at evaluation.
    pub threshold: f32,
    /// Episodes evaluated.
    pub episodes: u64,
    /// TJ success rate (fraction).
    pub success_rate: Option<f64>,
    /// Mean reward per agent-step.
    #[serde(deserialize_with = "nan_if_null")]
    pub reward_per_agent_step: f64,
    /// Overhead, 1e5 bits per timestep.
    #[serde(deserialize_with = "nan_if_null")]
    pub comm_overhead_1e5_bits: f64,
    /// Fraction of agent-steps with z = 1 (null in the file where no agent was active).
    #[serde(deserialize_with = "nan_if_null")]
    pub opening_rate: f64,
    /// The machine that evaluated it.
    pub device: String,
}

/// A number `eval.json` holds as null (serde_json writes NaN so) read back as NaN.
fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// The resolved tables, budget and the unique cells (seeds outer, table order inner).
struct Plan {
    tables: Vec<Table>,
    budget: &'static Budget,
    cells: Vec<(Cell, RunConfig)>,
}

fn plan(args: &ReproduceArgs) -> Result<Plan> {
    let tables = Table::parse_list(&args.table)?;
    let budget = Budget::parse(&args.budget)?;
    ensure!(
        args.seeds >= 1,
        "--seeds {} must be ≥ 1 (seeds 1..=S are run)",
        args.seeds
    );
    // Before any training: a bad curve option would otherwise fail only once every cell is done.
    ensure!(
        !args.view.log_y,
        "--log-y is for `plot`: reproduce's curves include CN's and PP's rewards, which are \
         negative (draw a run's curve on a log axis with `ac2c-gpu plot RUN --log-y`)"
    );
    args.view.check()?;
    let mut keys: Vec<Key> = Vec::new();
    for t in &tables {
        for k in t.keys(budget)? {
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
    }
    let mut cells = Vec::new();
    for seed in 1..=args.seeds {
        for k in &keys {
            let c = k.cell(seed);
            cells.push((c, c.config(budget)?));
        }
    }
    Ok(Plan {
        tables,
        budget,
        cells,
    })
}

/// A cell's folder under a results folder.
pub fn cell_dir(out: &Path, id: &str) -> PathBuf {
    out.join("cells").join(id)
}

/// Run `reproduce` on `be`: `--emit-jobs` and `--collect` need no backend (see [`emit_jobs`],
/// [`collect`]) and are handed on; otherwise train and evaluate every missing cell (or only
/// `--cell`), then write the tables and curves.
pub fn reproduce<B: EnvBackend>(be: &B, args: &ReproduceArgs) -> Result<Summary> {
    if args.emit_jobs || !args.collect.is_empty() {
        return without_backend(args);
    }
    let plan = plan(args)?;
    let mut sum = Summary::default();
    let todo: Vec<&(Cell, RunConfig)> = match &args.cell {
        Some(id) => vec![plan
            .cells
            .iter()
            .find(|(c, _)| c.id() == *id)
            .with_context(|| unknown_cell(id, args, &plan))?],
        None => plan.cells.iter().collect(),
    };
    sum.cells = todo.len();
    std::fs::create_dir_all(args.out.join("cells"))
        .with_context(|| format!("creating {}", args.out.join("cells").display()))?;
    // A folder made with another budget fails here, before anything trains.
    for (cell, cfg) in &todo {
        let dir = cell_dir(&args.out, &cell.id());
        if dir.join("config.toml").exists() {
            check_config(&dir, cfg, plan.budget.name)?;
        }
    }
    for (i, (cell, cfg)) in todo.iter().enumerate() {
        let id = cell.id();
        let t0 = Instant::now();
        let secs = || t0.elapsed().as_secs_f64();
        let (i, n) = (i + 1, todo.len());
        // A failing cell (e.g. the NaN guard) would fail again on every rerun: report it, go on
        // with the others, and fail at the end.
        let result = run_cell(be, args, plan.budget, cell, cfg, &mut sum);
        if crate::train::stop_requested() {
            // Ctrl-C: the cell's training has written its final checkpoint (or the cell
            // finished); nothing else starts.
            let what = match &result {
                Ok(_) => "done",
                Err(_) => "stopped, checkpoint written",
            };
            println!("[{i}/{n}] {id} ... {what} ({:.0} s)", secs());
            bail!(
                "reproduce: interrupted after cell {id} ({i} of {n}); every finished cell and the \
                 stopped cell's checkpoint are kept. Rerun the same command to continue:\n  {}",
                args.command
            );
        }
        match result {
            Ok((what, r)) => println!("[{i}/{n}] {id} ... {what}: {} ({:.0} s)", brief(&r), secs()),
            Err(e) => {
                println!("[{i}/{n}] {id} ... FAILED ({:.0} s): {e:#}", secs());
                sum.failed.push((id, format!("{e:#}")));
            }
        }
    }
    if args.cell.is_none() {
        let sources = vec![args.out.clone()];
        write_outputs(args, &plan, &sources, &mut sum)?;
    }
    if !sum.failed.is_empty() {
        let list: Vec<String> = sum
            .failed
            .iter()
            .map(|(id, e)| format!("{id}: {e}"))
            .collect();
        bail!(
            "{} of {} cells failed (the tables leave them out; the other cells are kept, and a \
             rerun continues with the failed ones):\n  {}",
            sum.failed.len(),
            sum.cells,
            list.join("\n  ")
        );
    }
    Ok(sum)
}

/// `--emit-jobs` or `--collect` (no backend needed).
pub fn without_backend(args: &ReproduceArgs) -> Result<Summary> {
    ensure!(
        !args.emit_jobs || args.collect.is_empty(),
        "--emit-jobs and --collect do different things: run one, then the other"
    );
    ensure!(
        args.cell.is_none(),
        "--cell trains one cell; it does not combine with --emit-jobs or --collect"
    );
    if args.emit_jobs {
        emit_jobs(args)
    } else {
        collect(args)
    }
}

fn unknown_cell(id: &str, args: &ReproduceArgs, plan: &Plan) -> String {
    let example = plan.cells.first().map(|(c, _)| c.id()).unwrap_or_default();
    format!(
        "--cell `{id}` is not a cell of --table {} with --seeds {} (budget `{}`): ids look like \
         `{example}`; `--emit-jobs` writes every id of the table to {}",
        args.table,
        args.seeds,
        args.budget,
        args.out.join("jobs.txt").display()
    )
}

/// One-line result of a cell for the progress line.
fn brief(r: &CellEval) -> String {
    let mut s = String::new();
    if let Some(p) = r.success_rate {
        let _ = write!(s, "success {:.1}%  ", 100.0 * p);
    }
    let _ = write!(
        s,
        "reward {:.3}  overhead {:.3}",
        r.reward_per_agent_step, r.comm_overhead_1e5_bits
    );
    if r.method == Method::Ac2c.name() {
        let _ = write!(s, "  open {:.2}", r.opening_rate);
    }
    s
}

/// Read a cell's `eval.json`.
pub fn read_eval(path: &Path) -> Result<CellEval> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not an eval result (delete it to evaluate the cell again)",
            path.display()
        )
    })
}

/// Error unless `dir/config.toml` is `cfg` (a results folder made with another budget or
/// another version of the configs).
fn check_config(dir: &Path, cfg: &RunConfig, budget: &str) -> Result<()> {
    let path = dir.join("config.toml");
    let have = RunConfig::from_file(&path)?;
    if have == *cfg {
        return Ok(());
    }
    let want = cfg.to_toml();
    let got = have.to_toml();
    let diff = got
        .lines()
        .zip(want.lines())
        .find(|(a, b)| a != b)
        .map(|(a, b)| format!("`{a}` where budget `{budget}` has `{b}`"))
        .unwrap_or_else(|| "a different set of keys".into());
    bail!(
        "{}: this cell was made with another config ({diff}). Was {} written with another \
         --budget or older configs? Pass that --budget, use another --out, or delete {}",
        path.display(),
        dir.parent().and_then(Path::parent).unwrap_or(dir).display(),
        dir.display()
    )
}

/// The counters of a run folder's checkpoint, if it has one.
fn run_state(run: &Path) -> Result<Option<RunState>> {
    let p = checkpoint_path(run);
    if !p.exists() {
        return Ok(None);
    }
    Ok(Some(checkpoint_state(&Checkpoint::read(&p)?, &p)?))
}

/// Train (or resume) and evaluate one cell unless its `eval.json` exists; returns what was done
/// and the result.
fn run_cell<B: EnvBackend>(
    be: &B,
    args: &ReproduceArgs,
    budget: &Budget,
    cell: &Cell,
    cfg: &RunConfig,
    sum: &mut Summary,
) -> Result<(&'static str, CellEval)> {
    let id = cell.id();
    let dir = cell_dir(&args.out, &id);
    let eval_path = dir.join("eval.json");
    if eval_path.exists() {
        sum.skipped += 1;
        return Ok(("skipped (eval.json exists)", read_eval(&eval_path)?));
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let cfg_path = dir.join("config.toml");
    write_file_atomic(&cfg_path, cfg.to_toml().as_bytes())?;
    let run = dir.join("run");
    let total = cfg.train.total_env_steps;
    let mut what = "trained";
    match run_state(&run)? {
        Some(s) if s.env_steps >= total => what = "evaluated (trained earlier)",
        Some(s) if resumes_exactly(&run, cfg, s)? => {
            // The resumed run drops the rows logged after the checkpoint (MetricsWriter, at its
            // first row) and writes them again.
            crate::train::train(
                be,
                &TrainArgs {
                    out: Some(run.clone()),
                    resume: true,
                    total_env_steps: Some(total),
                    progress: args.progress,
                    ..Default::default()
                },
            )?;
            what = "resumed";
            sum.resumed += 1;
        }
        state => {
            // A fresh run; a stopped run that cannot resume exactly (a DDPG run without its
            // replay file) starts over, so the tables hold uninterrupted runs' numbers.
            if state.is_some() || run.exists() {
                std::fs::remove_dir_all(&run)
                    .with_context(|| format!("removing the stopped run {}", run.display()))?;
            }
            crate::train::train(
                be,
                &TrainArgs {
                    config: cfg_path.clone(),
                    out: Some(run.clone()),
                    progress: args.progress,
                    ..Default::default()
                },
            )?;
            sum.trained += 1;
        }
    }
    let done = run_state(&run)?.map_or(0, |s| s.env_steps);
    ensure!(
        done >= total,
        "cell {id}: training stopped at {done} of {total} env-steps (interrupted?); rerun the \
         same command to continue it"
    );
    let r = eval(
        be,
        &EvalArgs {
            from: EvalFrom::Run(run.clone()),
            episodes: budget.eval_episodes,
            envs: None,
            threshold: None,
            seed: None,
            policy: Default::default(),
        },
    )
    .with_context(|| format!("evaluating cell {id}"))?;
    write_file_atomic(&eval_path, serde_json::to_string_pretty(&r)?.as_bytes())?;
    sum.evaluated += 1;
    Ok((what, read_eval(&eval_path)?))
}

/// Whether `train --resume` continues the stopped run in `run` (checkpoint at `s`) exactly:
/// REINFORCE always (the checkpoint is at an episode boundary); DDPG when its replay file
/// belongs to the checkpoint.
fn resumes_exactly(run: &Path, cfg: &RunConfig, s: RunState) -> Result<bool> {
    use crate::train::ddpg::{replay_status, ReplayStatus};
    Ok(cfg.algo() == "reinforce" || replay_status(run, cfg, s)? == ReplayStatus::Matches)
}

/// Quote `s` for a POSIX shell if it needs it.
fn sh_quote(s: &str) -> String {
    if !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:+,@%".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

/// `--emit-jobs`: write `OUT/jobs.txt`, one self-contained command per cell (every seed, each
/// cell once), and train nothing.
pub fn emit_jobs(args: &ReproduceArgs) -> Result<Summary> {
    let plan = plan(args)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let out = std::path::absolute(&args.out).unwrap_or_else(|_| args.out.clone());
    let mut text = String::new();
    for (c, _) in &plan.cells {
        let _ = writeln!(
            text,
            "{} reproduce --table {} --budget {} --device {} --seeds {} --out {} --cell {}",
            sh_quote(&args.program),
            sh_quote(&args.table),
            sh_quote(&args.budget),
            sh_quote(&args.device),
            args.seeds,
            sh_quote(&out.display().to_string()),
            c.id()
        );
    }
    let path = args.out.join("jobs.txt");
    write_file_atomic(&path, text.as_bytes())?;
    println!(
        "wrote {} ({} cells: one command each)",
        path.display(),
        plan.cells.len()
    );
    Ok(Summary {
        cells: plan.cells.len(),
        jobs: Some(path),
        ..Default::default()
    })
}

/// `--collect DIR...`: the tables and curves from the cells of several results folders (the
/// first folder holding a cell's `eval.json` wins), without training. Missing cells are listed
/// and left out of the means.
pub fn collect(args: &ReproduceArgs) -> Result<Summary> {
    let plan = plan(args)?;
    ensure!(
        !args.collect.is_empty(),
        "--collect needs at least one results folder"
    );
    for d in &args.collect {
        ensure!(
            d.join("cells").is_dir(),
            "--collect {}: not a results folder of `reproduce` (no {}): pass the --out of a \
             reproduce run, or a copy of it",
            d.display(),
            d.join("cells").display()
        );
    }
    let mut sum = Summary {
        cells: plan.cells.len(),
        ..Default::default()
    };
    write_outputs(args, &plan, &args.collect, &mut sum)?;
    if !sum.missing.is_empty() {
        println!(
            "{} of {} cells missing (left out of the means): {}",
            sum.missing.len(),
            plan.cells.len(),
            sum.missing.join(", ")
        );
    }
    Ok(sum)
}

/// The finished cells: id → (its folder, its eval), searching `sources` in order.
fn find_cells(
    plan: &Plan,
    sources: &[PathBuf],
    args: &ReproduceArgs,
    sum: &mut Summary,
) -> Result<HashMap<String, (PathBuf, CellEval)>> {
    let mut found = HashMap::new();
    for (cell, cfg) in &plan.cells {
        let id = cell.id();
        let mut hit = None;
        for s in sources {
            let dir = cell_dir(s, &id);
            if !dir.join("eval.json").exists() {
                continue;
            }
            if hit.is_some() {
                println!(
                    "note: cell {id} is also in {}; using the first folder's",
                    s.display()
                );
                continue;
            }
            if dir.join("config.toml").exists() {
                check_config(&dir, cfg, &args.budget)?;
            }
            hit = Some((dir.clone(), read_eval(&dir.join("eval.json"))?));
        }
        match hit {
            Some(h) => {
                found.insert(id, h);
            }
            None => sum.missing.push(id),
        }
    }
    Ok(found)
}

/// The paper's numbers (DESIGN §9), for the "paper" columns.
mod paper {
    use crate::train::config::Method;

    /// TJ success % (medium, hard).
    pub fn tj(m: Method) -> Option<(f64, f64)> {
        Some(match m {
            Method::Ac2c => (95.33, 71.85),
            Method::Tarmac => (93.81, 49.23),
            Method::Sarnet => (92.16, 46.73),
            Method::Dicg => (95.21, 53.71),
            Method::Dgn => (86.37, 17.43),
            _ => return None,
        })
    }

    /// TJ medium overhead (1e5 bits): AC2C 2.97; the paper gives only a range for the others.
    pub fn tj_medium_overhead(m: Method) -> &'static str {
        match m {
            Method::Ac2c => "2.97",
            Method::Tarmac | Method::Sarnet | Method::Dicg | Method::Dgn => "3.6–4.0¹",
            _ => "—",
        }
    }

    /// CN reward at L = 1.
    pub fn cn(m: Method) -> Option<f64> {
        Some(match m {
            Method::Ac2c => -1.573,
            Method::Tarmac => -2.043,
            Method::Sarnet => -3.055,
            Method::Dicg => -5.538,
            Method::Dgn => -6.696,
            _ => return None,
        })
    }

    /// PP reward at L = 1.
    pub fn pp(m: Method) -> Option<f64> {
        Some(match m {
            Method::Ac2c => -2.502,
            Method::Tarmac => -3.654,
            Method::Sarnet => -4.042,
            Method::Dicg => -5.478,
            Method::Dgn => -9.250,
            _ => return None,
        })
    }

    /// Table 4 (CN threshold sweep): reward and overhead at T.
    pub fn sweep(t: f32) -> (&'static str, &'static str) {
        let i = (t * 10.0).round() as i32;
        let reward = match i {
            0..=5 => "≈ −1.55",
            6 => "−3.86",
            _ => "—",
        };
        let overhead = match i {
            0 => "9.5",
            5 => "5.6",
            _ => "—",
        };
        (reward, overhead)
    }
}

/// `—` or the paper's number.
fn paper_num(v: Option<f64>, decimals: usize) -> String {
    v.map_or_else(|| "—".into(), |v| format!("{v:.decimals$}"))
}

/// Values of one key over the seeds, from the finished cells.
struct Stats<'a> {
    found: &'a HashMap<String, (PathBuf, CellEval)>,
    seeds: u32,
}

impl Stats<'_> {
    /// The evals of `key`'s seeds that exist.
    fn evals(&self, key: Key) -> Vec<&CellEval> {
        (1..=self.seeds)
            .filter_map(|s| self.found.get(&key.cell(s).id()).map(|(_, e)| e))
            .collect()
    }

    /// `mean ± std (n=k)` of `f` over the seeds of `key`, `— (n=0)` when none.
    fn cell(&self, key: Key, f: impl Fn(&CellEval) -> Option<f64>, decimals: usize) -> String {
        let v: Vec<f64> = self.evals(key).into_iter().filter_map(f).collect();
        if v.is_empty() {
            return "— (n=0)".into();
        }
        let (m, s) = mean_std(&v);
        format!("{m:.decimals$} ± {s:.decimals$} (n={})", v.len())
    }
}

fn reward(e: &CellEval) -> Option<f64> {
    Some(e.reward_per_agent_step)
}
fn overhead(e: &CellEval) -> Option<f64> {
    Some(e.comm_overhead_1e5_bits)
}
fn success_pct(e: &CellEval) -> Option<f64> {
    e.success_rate.map(|p| 100.0 * p)
}
fn opening(e: &CellEval) -> Option<f64> {
    Some(e.opening_rate)
}

/// A markdown table.
fn md_table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = format!("| {} |\n", header.join(" | "));
    let _ = writeln!(s, "|{}", "---|".repeat(header.len()));
    for r in rows {
        let _ = writeln!(s, "| {} |", r.join(" | "));
    }
    s
}

/// The table's title and its body (markdown table and notes).
fn table_body(table: Table, keys: &[Key], st: &Stats) -> (String, String) {
    let find = |task: Task, m: Method, l: Option<f32>| -> Key {
        *keys
            .iter()
            .find(|k| k.task == task && k.method == m && l.is_none_or(|l| k.comm_range == l))
            .expect("the table's own keys")
    };
    match table {
        Table::T1 => {
            let rows = COMPARED
                .iter()
                .map(|&m| {
                    let (med, hard) = (find(Task::TjMedium, m, None), find(Task::TjHard, m, None));
                    let p = paper::tj(m);
                    vec![
                        m.name().to_string(),
                        st.cell(med, success_pct, 2),
                        paper_num(p.map(|p| p.0), 2),
                        st.cell(hard, success_pct, 2),
                        paper_num(p.map(|p| p.1), 2),
                        st.cell(med, overhead, 3),
                        paper::tj_medium_overhead(m).into(),
                        st.cell(hard, overhead, 3),
                    ]
                })
                .collect::<Vec<_>>();
            let mut body = md_table(
                &[
                    "method",
                    "TJ medium success %",
                    "paper",
                    "TJ hard success %",
                    "paper",
                    "medium overhead (1e5 bits)",
                    "paper",
                    "hard overhead (1e5 bits)",
                ],
                &rows,
            );
            body +=
                "\n¹ The paper gives only the range 3.6–4.0 for the baselines' medium overhead.\n";
            (
                "Table 1 — Traffic Junction: success rate and communication overhead".into(),
                body,
            )
        }
        Table::T2 | Table::T3 => {
            type Paper = fn(Method) -> Option<f64>;
            let (task, name, pf): (Task, &str, Paper) = if table == Table::T2 {
                (Task::CoopNav, "Cooperative Navigation", paper::cn)
            } else {
                (Task::PredatorPrey, "Predator Prey", paper::pp)
            };
            let rows = COMPARED
                .iter()
                .map(|&m| {
                    let k = find(task, m, None);
                    vec![
                        m.name().to_string(),
                        st.cell(k, reward, 3),
                        paper_num(pf(m), 3),
                        st.cell(k, overhead, 3),
                    ]
                })
                .collect::<Vec<_>>();
            (
                format!(
                    "Table {} — {name}: reward per agent-step at L = 1",
                    table.name()
                ),
                md_table(&["method", "reward", "paper", "overhead (1e5 bits)"], &rows),
            )
        }
        Table::T4 => {
            let rows = keys
                .iter()
                .map(|&k| {
                    let (pr, po) = paper::sweep(k.threshold);
                    vec![
                        format!("{}", k.threshold),
                        st.cell(k, reward, 3),
                        pr.into(),
                        st.cell(k, overhead, 3),
                        po.into(),
                        st.cell(k, opening, 3),
                    ]
                })
                .collect::<Vec<_>>();
            (
                "Table 4 — AC2C threshold sweep on Cooperative Navigation (L = 1)".into(),
                md_table(
                    &[
                        "T",
                        "reward",
                        "paper",
                        "overhead (1e5 bits)",
                        "paper",
                        "opening rate",
                    ],
                    &rows,
                ),
            )
        }
        Table::T5 => {
            let mut rows = Vec::new();
            for &m in &COMPARED {
                for &l in &SWEEP_RANGES {
                    let (cn, pp) = (
                        find(Task::CoopNav, m, Some(l)),
                        find(Task::PredatorPrey, m, Some(l)),
                    );
                    let at1 = |v: Option<f64>| paper_num(v.filter(|_| l == 1.0), 3);
                    rows.push(vec![
                        m.name().to_string(),
                        format!("{l}"),
                        st.cell(cn, reward, 3),
                        at1(paper::cn(m)),
                        st.cell(cn, overhead, 3),
                        st.cell(pp, reward, 3),
                        at1(paper::pp(m)),
                        st.cell(pp, overhead, 3),
                    ]);
                }
            }
            (
                "Table 5 — range sweep on Cooperative Navigation and Predator Prey".into(),
                md_table(
                    &[
                        "method",
                        "L",
                        "CN reward",
                        "paper",
                        "CN overhead (1e5 bits)",
                        "PP reward",
                        "paper",
                        "PP overhead (1e5 bits)",
                    ],
                    &rows,
                ),
            )
        }
        Table::Ablation => {
            let rows = ABLATED
                .iter()
                .map(|&m| {
                    let (cn, pp, tj) = (
                        find(Task::CoopNav, m, None),
                        find(Task::PredatorPrey, m, None),
                        find(Task::TjMedium, m, None),
                    );
                    let ac = m == Method::Ac2c;
                    vec![
                        m.name().to_string(),
                        st.cell(cn, reward, 3),
                        paper_num(paper::cn(m).filter(|_| ac), 3),
                        st.cell(pp, reward, 3),
                        paper_num(paper::pp(m).filter(|_| ac), 3),
                        st.cell(tj, success_pct, 2),
                        paper_num(paper::tj(m).map(|p| p.0).filter(|_| ac), 2),
                        st.cell(cn, overhead, 3),
                        st.cell(pp, overhead, 3),
                        st.cell(tj, overhead, 3),
                    ]
                })
                .collect::<Vec<_>>();
            (
                "Ablation — AC2C's parts on CN (L = 1), PP (L = 1) and TJ medium".into(),
                md_table(
                    &[
                        "method",
                        "CN reward",
                        "paper",
                        "PP reward",
                        "paper",
                        "TJ medium success %",
                        "paper",
                        "CN overhead (1e5 bits)",
                        "PP overhead (1e5 bits)",
                        "TJ medium overhead (1e5 bits)",
                    ],
                    &rows,
                ),
            )
        }
    }
}

/// The curves of a table: per task, the series (label, key) in legend order.
fn curve_groups(table: Table, keys: &[Key]) -> BTreeMap<Task, Vec<(String, Key)>> {
    let mut g: BTreeMap<Task, Vec<(String, Key)>> = BTreeMap::new();
    for &k in keys {
        let label = match table {
            Table::T4 => format!("{} T={}", k.method.name(), k.threshold),
            Table::T5 => format!("{} L={}", k.method.name(), k.comm_range),
            _ => k.method.name().to_string(),
        };
        g.entry(k.task).or_default().push((label, k));
    }
    g
}

/// (global_step, metric) of a cell's `run/metrics.jsonl` (empty when it has none).
fn cell_curve(dir: &Path, metric: &str) -> Result<Vec<(f64, f64)>> {
    let file = dir.join("run").join("metrics.jsonl");
    if !file.exists() {
        return Ok(Vec::new());
    }
    let rows = crate::train::metrics::read_jsonl(&file)?;
    let mut pts: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|m| Some((m.get("global_step")?.as_f64()?, m.get(metric)?.as_f64()?)))
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(pts)
}

/// Write the requested tables and their curves into `args.out` from the cells in `sources`.
fn write_outputs(
    args: &ReproduceArgs,
    plan: &Plan,
    sources: &[PathBuf],
    sum: &mut Summary,
) -> Result<()> {
    let found = find_cells(plan, sources, args, sum)?;
    let st = Stats {
        found: &found,
        seeds: args.seeds,
    };
    let mut devices: Vec<&str> = found.values().map(|(_, e)| e.device.as_str()).collect();
    devices.sort();
    devices.dedup();
    let machine = if devices.is_empty() {
        "— (no finished cells)".to_string()
    } else {
        devices.join("; ")
    };
    std::fs::create_dir_all(args.out.join("curves"))
        .with_context(|| format!("creating {}", args.out.join("curves").display()))?;
    let b = plan.budget;
    for &table in &plan.tables {
        let keys = table.keys(b)?;
        let (title, body) = table_body(table, &keys, &st);
        let have = keys.iter().map(|k| st.evals(*k).len()).sum::<usize>();
        let want = keys.len() * args.seeds as usize;
        let mut s = format!("# {title}\n\n");
        let _ = writeln!(s, "- budget: `{}` — {}", b.name, b.about);
        let _ = writeln!(s, "- machine: {machine}");
        let _ = writeln!(s, "- command: `{}`", args.command);
        let _ = writeln!(
            s,
            "- ours: mean ± std over seeds 1..={} (population std), `(n=k)`: the seeds with an \
             evaluated cell ({have} of {want} cells here); {} greedy evaluation episodes per cell",
            args.seeds, b.eval_episodes
        );
        let _ = writeln!(
            s,
            "- **paper**: the value the AC2C paper reports (DESIGN §9), for the trend, not to \
             match digits; \"—\" where it gives none. Our reward is DESIGN §6's per agent-step \
             and the paper's scale differs."
        );
        let _ = writeln!(
            s,
            "- curves: {}\n",
            curve_groups(table, &keys)
                .keys()
                .map(|t| format!("`curves/{}-{}.svg`", table.stem(), t.kind()))
                .collect::<Vec<_>>()
                .join(", ")
        );
        s += &body;
        let path = args.out.join(format!("{}.md", table.stem()));
        write_file_atomic(&path, s.as_bytes())?;
        sum.tables.push(path);

        for (task, series) in curve_groups(table, &keys) {
            let (metric, y_label) = task.curve_metric();
            let mut bands = Vec::new();
            for (label, key) in series {
                let mut seeds = Vec::new();
                for seed in 1..=args.seeds {
                    let id = key.cell(seed).id();
                    if let Some((dir, _)) = found.get(&id) {
                        let points = cell_curve(dir, metric)?;
                        // No metrics.jsonl: the band counts the seeds it has.
                        if !points.is_empty() {
                            seeds.push(crate::plot::Series {
                                label: format!("cell {id}"),
                                points,
                            });
                        }
                    }
                }
                // Each seed's curve is cut and smoothed on its own, before the mean.
                let curves: Vec<_> = args
                    .view
                    .apply(seeds)?
                    .into_iter()
                    .map(|s| s.points)
                    .collect();
                bands.push(crate::plot::band(&label, &curves));
            }
            if bands.iter().all(|b| b.points.is_empty()) {
                println!(
                    "note: curves of {} {} are empty: none of its cells has run/metrics.jsonl",
                    table.stem(),
                    task.kind()
                );
            }
            let svg = crate::plot::svg_banded(
                &bands,
                &format!(
                    "{} {} — budget {} (mean ± std over seeds)",
                    table.stem(),
                    task.kind(),
                    b.name
                ),
                &args.view.y_label(y_label),
                args.view.y_axis(),
            );
            let path =
                args.out
                    .join("curves")
                    .join(format!("{}-{}.svg", table.stem(), task.kind()));
            write_file_atomic(&path, svg.as_bytes())?;
            sum.curves.push(path);
        }
    }
    println!(
        "wrote {} tables and {} curves into {}",
        sum.tables.len(),
        sum.curves.len(),
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_budget_resolves_every_cell_of_every_table() {
        for b in &BUDGETS {
            for task in Task::ALL {
                let c = b.base(task).unwrap_or_else(|e| panic!("{}: {e:#}", b.name));
                assert_eq!(c.env.kind(), task.kind());
                // The resolved config round-trips through a cell's config.toml.
                assert_eq!(RunConfig::parse(&c.to_toml(), "back").unwrap(), c);
            }
            for t in Table::ALL {
                for k in t.keys(b).unwrap() {
                    let c = k.cell(3).config(b).unwrap();
                    assert_eq!(c.model.method, k.method);
                    assert_eq!(c.model.threshold, k.threshold);
                    assert_eq!(c.env.spec().comm_range, k.comm_range);
                    assert_eq!(c.train.seed, 3);
                    // AC2C keeps the base config's hold of its gate; no other method has one.
                    let hold = b.base(k.task).unwrap().train.gate_open_until;
                    let want = if k.method == Method::Ac2c { hold } else { 0 };
                    assert_eq!(c.train.gate_open_until, want, "{}", k.cell(3).id());
                }
            }
        }
        assert_eq!(Budget::parse("full").unwrap().eval_episodes, 20_000);
        let e = format!("{:#}", Budget::parse("huge").unwrap_err());
        assert!(e.contains("huge") && e.contains("tiny, cpu or full"), "{e}");
    }

    #[test]
    fn ids_are_canonical_and_tables_share_cells() {
        let b = Budget::parse("tiny").unwrap();
        let k2 = Table::T2.keys(b).unwrap();
        assert_eq!(k2[0].cell(1).id(), "cn-ac2c-T0.3-L1-s1");
        let k4: Vec<String> = Table::T4
            .keys(b)
            .unwrap()
            .iter()
            .map(|k| k.cell(1).id())
            .collect();
        assert_eq!(k4[0], "cn-ac2c-T0-L1-s1");
        assert_eq!(k4[6], "cn-ac2c-T0.6-L1-s1");
        assert!(k4.contains(&"cn-ac2c-T0.3-L1-s1".to_string()));
        let k5: Vec<String> = Table::T5
            .keys(b)
            .unwrap()
            .iter()
            .map(|k| k.cell(2).id())
            .collect();
        assert!(k5.contains(&"pp-dgn-T0.3-L0.5-s2".to_string()));
        assert!(k5.contains(&"cn-ac2c-T0.3-L1-s2".to_string()));
        let k1 = Table::T1.keys(b).unwrap();
        assert_eq!(k1[5].cell(1).id(), "tjh-ac2c-T0.1-L2-s1");
        // --table all: 14 TJ cells, 30 CN, 24 PP per seed, each once.
        let mut a = ReproduceArgs::new("all", "tiny", Path::new("/nonexistent"));
        a.seeds = 2;
        let p = plan(&a).unwrap();
        assert_eq!(p.cells.len(), 2 * 68);
        let mut ids: Vec<String> = p.cells.iter().map(|(c, _)| c.id()).collect();
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), 2 * 68);
        let e = format!("{:#}", Table::parse_list("7").unwrap_err());
        assert!(e.contains("`7`") && e.contains("ablation or all"), "{e}");
    }

    #[test]
    fn paper_sweep_values() {
        assert_eq!(paper::sweep(0.0), ("≈ −1.55", "9.5"));
        assert_eq!(paper::sweep(0.5), ("≈ −1.55", "5.6"));
        assert_eq!(paper::sweep(0.6).0, "−3.86");
        assert_eq!(paper::sweep(0.3).1, "—");
    }

    /// An eval result whose opening rate is null (no agent was active) reads back as NaN.
    #[test]
    fn an_eval_with_a_null_number_reads_back() {
        let d = std::env::temp_dir().join(format!("ac2c-eval-null-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("eval.json");
        std::fs::write(
            &p,
            r#"{"env":"tj_medium","method":"ac2c","threshold":0.1,"episodes":4,
                "success_rate":1.0,"reward_per_agent_step":-0.1,"comm_overhead_1e5_bits":0.0,
                "opening_rate":null,"device":"cpu"}"#,
        )
        .unwrap();
        let e = read_eval(&p).unwrap();
        assert!(e.opening_rate.is_nan() && e.reward_per_agent_step == -0.1);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn shell_quoting() {
        assert_eq!(sh_quote("/a/b-c_1.x"), "/a/b-c_1.x");
        assert_eq!(sh_quote("a b"), "'a b'");
        assert_eq!(sh_quote("it's"), r"'it'\''s'");
    }
}
