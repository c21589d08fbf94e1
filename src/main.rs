//! The `ac2c-gpu` command line.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use ac2c_gpu::bench;
use ac2c_gpu::bench_envs;
use ac2c_gpu::engine::{self, Backend, CpuBackend, DeviceChoice, GpuBackend, Resolved};
use ac2c_gpu::gpu;
use ac2c_gpu::train;

#[derive(Parser)]
#[command(
    name = "ac2c-gpu",
    version,
    about = "AC2C multi-agent RL on a from-scratch WGSL tensor engine (with a native CPU backend)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeviceArg {
    /// A hardware GPU if wgpu finds one, else the native CPU backend.
    Auto,
    /// Any GPU adapter (software ones such as llvmpipe included); an error if none.
    Gpu,
    /// The native CPU backend.
    Cpu,
    /// The native CPU backend with every matrix product in bf16 on Intel AMX (f32 sums; the
    /// other kernels f32). Faster where the CPU has AMX (Xeon Sapphire Rapids and later); an
    /// error elsewhere. Its numbers differ from `cpu`'s by bf16 rounding.
    CpuBf16,
}

impl From<DeviceArg> for DeviceChoice {
    fn from(d: DeviceArg) -> Self {
        match d {
            DeviceArg::Auto => DeviceChoice::Auto,
            DeviceArg::Gpu => DeviceChoice::Gpu,
            DeviceArg::Cpu => DeviceChoice::Cpu,
            DeviceArg::CpuBf16 => DeviceChoice::CpuBf16,
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// Train AC2C (or an ablation) on a task: DDPG for CN/PP, REINFORCE for TJ.
    Train {
        /// The run configuration (configs/<env>.toml).
        #[arg(long, required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Env copies stepped at once (overrides [train] envs).
        #[arg(long)]
        envs: Option<usize>,
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// Seed of envs, initialisation, noise and sampling (overrides [train] seed).
        #[arg(long)]
        seed: Option<u32>,
        /// Stop after this many env-steps (overrides [train] total_env_steps).
        #[arg(long)]
        total_env_steps: Option<u64>,
        /// The run folder (default runs/<config>-s<seed>-<time>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the run in --out from its checkpoint.
        #[arg(long)]
        resume: bool,
        /// Stop as Ctrl-C does once this many env-steps are done (final checkpoint; the noise
        /// and curriculum schedules still follow the total), to train in pieces that a later
        /// --resume joins exactly, e.g. one per job of a time-limited queue.
        #[arg(long)]
        stop_at_env_steps: Option<u64>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Evaluate a trained run (or, with --config, a reference policy on a config's env): success
    /// rate, reward per agent-step, comm overhead, opening rate.
    Eval {
        /// The run folder (holds config.toml and checkpoint.safetensors).
        #[arg(long, required_unless_present = "config")]
        run: Option<PathBuf>,
        /// Measure a reference policy (--random, --zero, --planner) on this config's env instead
        /// of a run's (no run needed).
        #[arg(long, conflicts_with = "run")]
        config: Option<PathBuf>,
        #[arg(long, default_value_t = 20_000)]
        episodes: usize,
        /// Envs stepped at once (default: the run's or the config's).
        #[arg(long)]
        envs: Option<usize>,
        /// Controller threshold T at evaluation (default: the run's).
        #[arg(long, conflicts_with = "config")]
        threshold: Option<f32>,
        /// Env seed (default: the run's or the config's seed + 1000003).
        #[arg(long)]
        seed: Option<u32>,
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// One JSON object instead of a table.
        #[arg(long)]
        json: bool,
        /// Act at random instead (TJ: gas/brake ½ each; CN/PP: N(0, 1) forces, clipped).
        #[arg(long, conflicts_with_all = ["zero", "planner"])]
        random: bool,
        /// Act with the zero action instead (TJ: always gas; CN/PP: no force), the reference a
        /// TJ policy must beat to have learned to brake.
        #[arg(long, conflicts_with = "planner")]
        zero: bool,
        /// TJ only: a centralized greedy planner acts instead, seeing every car and braking
        /// whichever car would move into another's cell (oldest cars first); calibrates what a
        /// setting allows with full information.
        #[arg(long)]
        planner: bool,
    },
    /// Training curves of run folders as one SVG line chart (a metric against env-steps).
    Plot {
        /// Run folders (or metrics.jsonl files).
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// The metric to draw (a metrics.jsonl name), or several separated by commas (one line
        /// per run and name).
        #[arg(long, default_value = "charts/episode_reward")]
        y: String,
        #[arg(long)]
        title: Option<String>,
        #[command(flatten)]
        view: ViewArgs,
        #[arg(long, default_value = "curves.svg")]
        out: PathBuf,
    },
    /// List every GPU adapter with its limits and features, and say which backend `auto` picks.
    Info,
    /// Run a policy in E envs for T steps and dump every step to a safetensors file (obs,
    /// actions, positions, rewards, dones, neighbour lists; the config in the metadata).
    Rollout {
        /// A config with an [env] table (configs/*.toml).
        #[arg(long)]
        config: std::path::PathBuf,
        /// E, envs stepped at once.
        #[arg(long, default_value_t = 8)]
        envs: usize,
        /// T, steps recorded.
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// random (uniform force / gas-brake), zero (no force / always gas), or a run folder
        /// (runs/NAME): its trained actor, acting greedily; also records z, p and y.
        #[arg(long, default_value = "random")]
        policy: String,
        /// RNG seed (episodes, CN landmark layout, the random policy).
        #[arg(long, default_value_t = 0)]
        seed: u32,
        /// Output file (written atomically).
        #[arg(long, default_value = "rollout.safetensors")]
        out: std::path::PathBuf,
        /// Backend the envs run on.
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
    },
    /// Draw one episode of one env of a rollout file as an SVG grid of frames.
    Render {
        /// A file written by `ac2c-gpu rollout`.
        #[arg(long)]
        input: std::path::PathBuf,
        /// Which env of the file.
        #[arg(long, default_value_t = 0)]
        env: usize,
        /// Which episode of that env (0 = the first that starts in the file).
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Most frames in the grid (evenly spaced over the episode).
        #[arg(long, default_value_t = 12)]
        frames: usize,
        /// Frames per row.
        #[arg(long, default_value_t = 4)]
        cols: usize,
        /// One animated frame (every step in turn, looping) instead of the grid.
        #[arg(long)]
        animate: bool,
        /// Output SVG.
        #[arg(long, default_value = "episode.svg")]
        out: std::path::PathBuf,
    },
    /// Train and evaluate every cell of the paper's tables (DESIGN §9) and write them as markdown
    /// beside the paper's numbers, with training curves (mean ± std over seeds) as SVG.
    /// Resumable cell by cell: rerun the same command after a crash or Ctrl-C.
    Reproduce {
        /// 1, 2, 3, 4, 5, ablation, or all.
        #[arg(long)]
        table: String,
        /// Seeds 1..=S of every cell.
        #[arg(long, default_value_t = 5)]
        seeds: u32,
        /// tiny (minutes, CI), cpu (hours on 2 cores), full (the paper's scale, a GPU).
        #[arg(long, default_value = "cpu")]
        budget: String,
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// The results folder (cells/, table*.md, ablation.md, curves/, jobs.txt).
        #[arg(long, default_value = "results")]
        out: PathBuf,
        /// Write OUT/jobs.txt (one self-contained command per cell, for GNU parallel or a SLURM
        /// job array) and train nothing.
        #[arg(long)]
        emit_jobs: bool,
        /// Train and evaluate only this cell (an id of jobs.txt, e.g. cn-ac2c-T0.3-L1-s1), write
        /// no tables.
        #[arg(long)]
        cell: Option<String>,
        /// Write the tables and curves from the cells of these results folders into --out,
        /// without training (missing cells are listed and left out of the means).
        #[arg(long, num_args = 1..)]
        collect: Vec<PathBuf>,
        /// No progress bar for each cell's training.
        #[arg(long)]
        quiet: bool,
        /// How the curves are drawn (each seed's curve is cut and smoothed before the mean).
        #[command(flatten)]
        view: ViewArgs,
    },
    /// Measure this machine: the kernels, the envs, acting (`rollout`) or DDPG updates (`update`).
    Bench {
        #[command(subcommand)]
        suite: BenchSuite,
    },
}

#[derive(Subcommand)]
enum BenchSuite {
    /// Every engine kernel at B = 640, 5120, 40960 rows (E = 64, 512, 4096 × N = 10).
    Kernels {
        /// Backend to measure; `auto` measures the CPU backend and, if present, the GPU it would pick.
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Minimum seconds of timing per measurement.
        #[arg(long, default_value_t = 0.5)]
        min_time: f64,
        /// Agent rows to measure (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = bench::BENCH_ROWS)]
        rows: Vec<usize>,
        /// Only the kernels whose name contains this.
        #[arg(long)]
        only: Option<String>,
    },
    /// Acting: env step + lists + the AC2C actor forward (gate as configured), agent-steps/s.
    Rollout {
        /// Run configurations to measure (default: CN, PP, TJ medium, TJ hard).
        #[arg(long, value_delimiter = ',')]
        config: Vec<PathBuf>,
        /// Env counts E (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [64usize, 512, 4096])]
        envs: Vec<usize>,
        /// Timed steps per measurement.
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// A trained run folder (runs/NAME): measure its task with its actor's weights, so the
        /// controller opens round two as trained (random weights open it for every agent).
        /// Replaces --config.
        #[arg(long)]
        policy: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// DDPG updates (CN/PP): agent-samples/s at B env transitions per update.
    Update {
        /// Run configuration (a CN or PP config; default configs/coop_nav.toml).
        #[arg(long)]
        config: Option<PathBuf>,
        /// A trained DDPG run folder (runs/NAME): start from its actor, critic, targets and
        /// Adam moments, so the controller opens round two as trained (fresh networks open it
        /// for every agent). Replaces --config.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Env transitions per update (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = [1024usize])]
        batch: Vec<usize>,
        /// Timed updates per measurement.
        #[arg(long, default_value_t = 20)]
        updates: u64,
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Env throughput through EnvBatch (observe + lists + cost + step, random actions) for
    /// coop_nav, predator_prey, tj_medium, tj_hard at E = 64, 512, 4096.
    Envs {
        /// Backend to measure; `auto` measures the CPU backend and, if present, the GPU it would pick.
        #[arg(long, value_enum, default_value = "auto")]
        device: DeviceArg,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Minimum seconds of timing per measurement.
        #[arg(long, default_value_t = 1.0)]
        min_time: f64,
        /// Env counts to measure (comma-separated).
        #[arg(long, value_delimiter = ',', default_values_t = bench_envs::BENCH_ENVS)]
        envs: Vec<usize>,
        /// Only the envs whose kind contains this (coop_nav, predator_prey, tj_medium, tj_hard).
        #[arg(long)]
        only: Option<String>,
    },
}

/// What a training-curve chart shows (`plot`, and the curves of `reproduce`).
#[derive(Args)]
struct ViewArgs {
    /// Start the curves at this many env-steps (hides early exploration, which sets the y range).
    #[arg(long)]
    from: Option<f64>,
    /// A fixed y axis, LO,HI (e.g. --y-range -0.2,0.1); lines outside it are clipped.
    #[arg(long, allow_hyphen_values = true, value_parser = parse_range)]
    y_range: Option<(f64, f64)>,
    /// Draw the mean of the last W logged values at each point (1: raw).
    #[arg(long, default_value_t = 1)]
    smooth: usize,
    /// A log10 y axis (e.g. for losses/actor_grad_norm or grads/*); values ≤ 0 are left out
    /// (plot only: reproduce's CN and PP curves are negative rewards).
    #[arg(long)]
    log_y: bool,
}

impl From<ViewArgs> for ac2c_gpu::plot::View {
    fn from(v: ViewArgs) -> Self {
        ac2c_gpu::plot::View {
            from: v.from,
            y_range: v.y_range,
            smooth: v.smooth,
            log_y: v.log_y,
        }
    }
}

/// `LO,HI` of `--y-range`.
fn parse_range(s: &str) -> Result<(f64, f64), String> {
    let bad = || format!("`{s}`: give LO,HI, two numbers with LO < HI (e.g. -0.2,0.1)");
    let (lo, hi) = s.split_once(',').ok_or_else(bad)?;
    let lo: f64 = lo.trim().parse().map_err(|_| bad())?;
    let hi: f64 = hi.trim().parse().map_err(|_| bad())?;
    if !(lo.is_finite() && hi.is_finite() && lo < hi) {
        return Err(bad());
    }
    Ok((lo, hi))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    // The command runs on one of rayon's own threads (the pool's size is rayon's default, or
    // RAYON_NUM_THREADS). From the main thread, every parallel kernel call would hand its work to
    // the pool and sleep until it is done: two thread wake-ups per call, hundreds per update.
    // From a worker, the calling thread takes its share at once and the other workers steal the
    // rest (bench update: ≈ 122 000 → 18 000 context switches in 60 updates, 7–8 % faster).
    // The stack is the main thread's usual 8 MiB.
    let pool = rayon::ThreadPoolBuilder::new()
        .stack_size(8 << 20)
        .build()
        .context("starting the CPU backend's thread pool")?;
    pool.install(|| run_cli(cli))
}

fn run_cli(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Train {
            config,
            envs,
            device,
            seed,
            total_env_steps,
            out,
            resume,
            stop_at_env_steps,
            quiet,
        } => {
            let args = train::TrainArgs {
                config: config.unwrap_or_default(),
                envs,
                seed,
                total_env_steps,
                out,
                resume,
                progress: !quiet,
                stop_at_env_steps,
            };
            let dir = on_backend(
                device.into(),
                |be| train::train(be, &args),
                |be| train::train(be, &args),
            )?;
            println!("run folder: {}", dir.display());
            let unfinished = || -> Result<bool> {
                let (cfg, ck) = train::eval::load_run(&dir)?;
                let state: train::RunState = serde_json::from_str(
                    ck.metadata.get("state").map(String::as_str).unwrap_or("{}"),
                )?;
                Ok(state.env_steps < cfg.train.total_env_steps)
            };
            if train::stop_requested() || (stop_at_env_steps.is_some() && unfinished()?) {
                println!(
                    "stopped early; the final checkpoint is written. Continue with: ac2c-gpu \
                     train --resume --out {}",
                    dir.display()
                );
            }
            Ok(())
        }
        Cmd::Eval {
            run,
            config,
            episodes,
            envs,
            threshold,
            seed,
            device,
            json,
            random,
            zero,
            planner,
        } => {
            let args = train::eval::EvalArgs {
                from: match (run, config) {
                    (Some(run), _) => train::eval::EvalFrom::Run(run),
                    (None, Some(config)) => train::eval::EvalFrom::Config(config),
                    (None, None) => unreachable!("clap requires --run or --config"),
                },
                episodes,
                envs,
                threshold,
                seed,
                policy: if random {
                    train::eval::EvalPolicy::Random
                } else if zero {
                    train::eval::EvalPolicy::Zero
                } else if planner {
                    train::eval::EvalPolicy::Planner
                } else {
                    train::eval::EvalPolicy::Actor
                },
            };
            let r = on_backend(
                device.into(),
                |be| train::eval::eval(be, &args),
                |be| train::eval::eval(be, &args),
            )?;
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!("{}", r.table());
            }
            Ok(())
        }
        Cmd::Bench {
            suite:
                BenchSuite::Update {
                    config,
                    policy,
                    batch,
                    updates,
                    device,
                    json,
                },
        } => {
            anyhow::ensure!(
                policy.is_none() || config.is_none(),
                "bench update: give --policy runs/NAME (its own config) or --config, not both"
            );
            for &b in &batch {
                train::bench::check_update_args(b, updates)?;
            }
            let trained = match &policy {
                Some(run) => Some((run.clone(), train::eval::load_run(run)?)),
                None => None,
            };
            let cfg = match &trained {
                Some((_, (cfg, _))) => cfg.clone(),
                None => train::config::RunConfig::from_file(
                    &config.unwrap_or_else(|| PathBuf::from("configs/coop_nav.toml")),
                )?,
            };
            let weights = trained.as_ref().map(|(run, (_, ck))| (run.as_path(), ck));
            let show = |r: train::bench::UpdateBench| -> Result<()> {
                if json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    let device = match (r.dispatches_per_update, r.bytes_read_back_per_update) {
                        (Some(d), Some(b)) => {
                            format!(", {d:.1} dispatches and {b:.1} bytes read back per update")
                        }
                        _ => String::new(),
                    };
                    println!(
                        "{} B = {} ({} agent rows): {:.0} agent-samples/s, {:.2} updates/s, updates {:.0}% of the loop, opening rate {:.2}{device} ({})",
                        r.env, r.batch, r.rows, r.agent_samples_per_s, r.updates_per_s, 100.0 * r.update_share, r.opening_rate, r.backend
                    );
                }
                Ok(())
            };
            on_backend(
                device.into(),
                |be| {
                    batch.iter().try_for_each(|&b| {
                        show(train::bench::update(be, &cfg, b, updates, weights)?)
                    })
                },
                |be| {
                    batch.iter().try_for_each(|&b| {
                        show(train::bench::update(be, &cfg, b, updates, weights)?)
                    })
                },
            )
        }
        Cmd::Plot {
            runs,
            y,
            title,
            view,
            out,
        } => {
            ac2c_gpu::plot::plot(&runs, &y, title.as_deref(), &view.into(), &out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Cmd::Info => info(),
        Cmd::Reproduce {
            table,
            seeds,
            budget,
            device,
            out,
            emit_jobs,
            cell,
            collect,
            quiet,
            view,
        } => {
            let device_name = match device {
                DeviceArg::Auto => "auto",
                DeviceArg::Gpu => "gpu",
                DeviceArg::Cpu => "cpu",
                DeviceArg::CpuBf16 => "cpu-bf16",
            };
            let program = std::env::current_exe()
                .map(|p| p.display().to_string())
                .unwrap_or_else(|_| "ac2c-gpu".into());
            let args = ac2c_gpu::reproduce::ReproduceArgs {
                table,
                seeds,
                budget,
                device: device_name.into(),
                out,
                emit_jobs,
                cell,
                collect,
                program,
                command: std::iter::once("ac2c-gpu".to_string())
                    .chain(std::env::args().skip(1))
                    .collect::<Vec<_>>()
                    .join(" "),
                progress: !quiet,
                view: view.into(),
            };
            if args.emit_jobs || !args.collect.is_empty() {
                ac2c_gpu::reproduce::without_backend(&args)?;
                return Ok(());
            }
            // Ctrl-C stops the sweep after the current cell has written its final checkpoint
            // (the process-wide handler that training uses); a second Ctrl-C exits at once.
            ac2c_gpu::train::install_stop_handler();
            let sum = match on_backend(
                device.into(),
                |be| ac2c_gpu::reproduce::reproduce(be, &args),
                |be| ac2c_gpu::reproduce::reproduce(be, &args),
            ) {
                Ok(s) => s,
                Err(e) if train::stop_requested() => {
                    eprintln!("{e:#}");
                    std::process::exit(130);
                }
                Err(e) => return Err(e),
            };
            println!(
                "{} cells: {} trained, {} resumed, {} evaluated, {} skipped (already evaluated)",
                sum.cells, sum.trained, sum.resumed, sum.evaluated, sum.skipped
            );
            Ok(())
        }
        Cmd::Render {
            input,
            env,
            episode,
            frames,
            cols,
            animate,
            out,
        } => {
            let opts = ac2c_gpu::render::RenderOptions {
                env,
                episode,
                frames,
                cols,
                animate,
            };
            ac2c_gpu::render::render(&input, &out, &opts)?;
            eprintln!("render: {} -> {}", input.display(), out.display());
            Ok(())
        }
        Cmd::Rollout {
            config,
            envs,
            steps,
            policy,
            seed,
            out,
            device,
        } => rollout_cmd(&config, envs, steps, policy, seed, &out, device.into()),
        Cmd::Bench {
            suite:
                BenchSuite::Kernels {
                    device,
                    json,
                    min_time,
                    rows,
                    only,
                },
        } => bench_kernels(device.into(), json, min_time, &rows, only.as_deref()),
        Cmd::Bench {
            suite:
                BenchSuite::Rollout {
                    config,
                    envs,
                    steps,
                    policy,
                    device,
                    json,
                },
        } => {
            anyhow::ensure!(
                policy.is_none() || config.is_empty(),
                "bench rollout: give --policy runs/NAME (its own config) or --config, not both"
            );
            at_least_one("rollout", "--envs", &envs, "64,512")?;
            at_least_one("rollout", "--steps", &[steps], "20")?;
            let trained = match &policy {
                Some(run) => Some((run.clone(), train::eval::load_run(run)?)),
                None => None,
            };
            let configs = if config.is_empty() {
                ["coop_nav", "predator_prey", "tj_medium", "tj_hard"]
                    .iter()
                    .map(|c| PathBuf::from(format!("configs/{c}.toml")))
                    .collect()
            } else {
                config
            };
            let cfgs = match &trained {
                // The run's task, with the training landmark layout (CN), and its weights.
                Some((_, (cfg, _))) => {
                    let mut c = cfg.clone();
                    c.env = cfg.env_for_new_episodes();
                    vec![c]
                }
                None => configs
                    .iter()
                    .map(|c| train::config::RunConfig::from_file(c))
                    .collect::<Result<Vec<_>>>()?,
            };
            let weights = trained.as_ref().map(|(run, (_, ck))| (run.as_path(), ck));
            let run = |be: &dyn Fn(
                &train::config::RunConfig,
                usize,
            ) -> Result<train::bench::RolloutBench>|
             -> Result<()> {
                if !json {
                    println!(
                        "{:<14} {:>6} {:>14} {:>12} {:>7} {:>7} {:>6} {:>9} {:>11} {:>11}",
                        "env",
                        "E",
                        "agent-steps/s",
                        "env-steps/s",
                        "env %",
                        "actor %",
                        "open",
                        "1e5 bits",
                        "disp./step",
                        "bytes/step"
                    );
                }
                for c in &cfgs {
                    for &e in &envs {
                        let r = be(c, e)?;
                        if json {
                            println!("{}", serde_json::to_string(&r)?);
                        } else {
                            let opt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
                            println!(
                                "{:<14} {:>6} {:>14.0} {:>12.0} {:>7.1} {:>7.1} {:>6.2} {:>9.3} {:>11} {:>11}",
                                r.env,
                                r.envs,
                                r.agent_steps_per_s,
                                r.env_steps_per_s,
                                100.0 * r.share_env,
                                100.0 * r.share_actor,
                                r.opening_rate,
                                r.comm_overhead_1e5_bits,
                                opt(r.dispatches_per_step),
                                opt(r.bytes_read_back_per_step)
                            );
                        }
                    }
                }
                Ok(())
            };
            on_backend(
                device.into(),
                |be| run(&|c, e| train::bench::rollout(be, c, e, steps, weights)),
                |be| run(&|c, e| train::bench::rollout(be, c, e, steps, weights)),
            )
        }
        Cmd::Bench {
            suite:
                BenchSuite::Envs {
                    device,
                    json,
                    min_time,
                    envs,
                    only,
                },
        } => bench_envs_cmd(device.into(), json, min_time, &envs, only.as_deref()),
    }
}

/// Run `cpu` or `gpu` on the backend `--device` resolves to (saying which on stderr).
fn on_backend<T>(
    device: DeviceChoice,
    cpu: impl FnOnce(&CpuBackend) -> Result<T>,
    gpu: impl FnOnce(&GpuBackend) -> Result<T>,
) -> Result<T> {
    match engine::resolve(device)? {
        Resolved::Cpu(p) => {
            let be = engine::cpu_backend(p)?;
            eprintln!("device: {}", be.describe());
            cpu(&be)
        }
        Resolved::Gpu(g) => {
            let be = GpuBackend::new(*g);
            eprintln!("device: {}", be.describe());
            gpu(&be)
        }
    }
}

fn rollout_cmd(
    config: &std::path::Path,
    envs: usize,
    steps: usize,
    policy: String,
    seed: u32,
    out: &std::path::Path,
    device: DeviceChoice,
) -> Result<()> {
    use ac2c_gpu::env::batch::{EnvBackend, EnvConfig};
    use ac2c_gpu::rollout::{self, SimplePolicy};
    fn go<B: EnvBackend>(
        be: &B,
        cfg: &EnvConfig,
        envs: usize,
        steps: usize,
        policy: &str,
        seed: u32,
        out: &std::path::Path,
    ) -> Result<()> {
        let r = match policy {
            "random" | "zero" => {
                let mut p = SimplePolicy::new(be, policy.parse()?, cfg.spec(), envs, seed);
                rollout::run(be, cfg, envs, steps, seed, &mut p)?
            }
            run => {
                let mut p = train::policy::ActorPolicy::load(
                    be,
                    std::path::Path::new(run),
                    cfg,
                    envs,
                    None,
                )?;
                rollout::run(be, cfg, envs, steps, seed, &mut p)?
            }
        };
        r.write(out)?;
        eprintln!(
            "rollout: {} on {}: {envs} envs x {steps} steps -> {} ({} tensors)",
            cfg.kind(),
            be.describe(),
            out.display(),
            r.shapes().len()
        );
        Ok(())
    }
    anyhow::ensure!(
        envs >= 1 && steps >= 1,
        "rollout --envs {envs} --steps {steps}: give at least 1 of each (e.g. --envs 4 --steps 50)"
    );
    // Before the rollout runs, not after: the file is written only at the end.
    anyhow::ensure!(
        !out.is_dir(),
        "rollout --out {}: that is a folder; give a file path (e.g. {}/rollout.safetensors)",
        out.display(),
        out.display()
    );
    if policy != "random" && policy != "zero" {
        let run = std::path::Path::new(&policy);
        // A folder that is not a complete run gets `load_run`'s message (what it lacks).
        anyhow::ensure!(
            run.is_dir(),
            "rollout --policy {policy}: give random, zero or a run folder (one holding \
             config.toml and checkpoint.safetensors)"
        );
    }
    let mut cfg = EnvConfig::from_file(config)?;
    if policy != "random" && policy != "zero" {
        // A trained actor acts on its training run's task (CN: the run's landmark layout).
        // (`load_run` says what a folder lacks; the checkpoint is read again to act.)
        let (run, _) = train::eval::load_run(std::path::Path::new(&policy))?;
        cfg = train::config::RunConfig { env: cfg, ..run }.env_for_new_episodes();
    }
    match engine::resolve(device)? {
        Resolved::Gpu(g) => go(&GpuBackend::new(*g), &cfg, envs, steps, &policy, seed, out),
        Resolved::Cpu(p) => go(
            &engine::cpu_backend(p)?,
            &cfg,
            envs,
            steps,
            &policy,
            seed,
            out,
        ),
    }
}

/// The backends a `--device` choice measures: `auto` and `cpu` the CPU backend (`cpu-bf16`
/// its bf16 form), `auto` and `gpu` the GPU they resolve to.
fn bench_backends(device: DeviceChoice) -> Result<(Option<CpuBackend>, Option<GpuBackend>)> {
    use ac2c_gpu::cpu::gemm::Precision;
    Ok(match device {
        DeviceChoice::Cpu => (Some(CpuBackend::new()), None),
        DeviceChoice::CpuBf16 => (Some(engine::cpu_backend(Precision::Bf16)?), None),
        DeviceChoice::Gpu | DeviceChoice::Auto => {
            let gpu = match engine::resolve(device)? {
                Resolved::Gpu(g) => Some(GpuBackend::new(*g)),
                Resolved::Cpu(_) => None,
            };
            let cpu = (device == DeviceChoice::Auto).then(CpuBackend::new);
            (cpu, gpu)
        }
    })
}

fn bench_envs_cmd(
    device: DeviceChoice,
    json: bool,
    min_time: f64,
    envs: &[usize],
    only: Option<&str>,
) -> Result<()> {
    let min_time = min_time_arg("envs", min_time)?;
    at_least_one("envs", "--envs", envs, "64,512")?;
    let kinds: Vec<&str> = bench_envs::bench_configs()
        .iter()
        .map(|c| c.kind())
        .collect();
    if let Some(o) = only {
        anyhow::ensure!(
            kinds.iter().any(|k| k.contains(o)),
            "bench envs --only {o}: no env's kind contains it; give one of {} (or a part, e.g. tj)",
            kinds.join(", ")
        );
    }
    let (cpu, gpu) = bench_backends(device)?;
    if !json {
        let on: Vec<String> = [
            cpu.as_ref().map(|c| c.describe()),
            gpu.as_ref().map(|g| g.describe()),
        ]
        .into_iter()
        .flatten()
        .collect();
        println!(
            "# envs on {} (observe + lists + cost + step)",
            on.join(" and ")
        );
    }
    let print = |r: bench_envs::EnvBenchResult| {
        if json {
            println!("{}", r.to_json_line());
        } else {
            println!("{}", r.to_row());
        }
    };
    for cfg in bench_envs::bench_configs() {
        if only.is_some_and(|o| !cfg.kind().contains(o)) {
            continue;
        }
        for &e in envs {
            if let Some(be) = &cpu {
                print(bench_envs::measure(be, be.label(), &cfg, e, min_time)?);
            }
            if let Some(be) = &gpu {
                print(bench_envs::measure(be, "gpu", &cfg, e, min_time)?);
            }
        }
    }
    Ok(())
}

fn info() -> Result<()> {
    let adapters = gpu::list_adapters();
    if adapters.is_empty() {
        println!("GPU adapters: none (wgpu found no Vulkan/Metal/DX12 device)");
    }
    for (i, a) in adapters.iter().enumerate() {
        println!("adapter {i}: {}", a.name);
        println!(
            "  backend {}, type {}, driver {} {}",
            a.backend, a.device_type, a.driver, a.driver_info
        );
        println!(
            "  software: {}",
            if a.is_software {
                "yes (used by `auto` only with AC2C_ALLOW_SOFTWARE_GPU=1)"
            } else {
                "no"
            }
        );
        println!("  limits:");
        for (k, v) in &a.limits {
            println!("    {k:<40} {v}");
        }
        println!(
            "  features: {}",
            if a.features.is_empty() {
                "(none)".to_string()
            } else {
                a.features.join(", ")
            }
        );
    }
    println!("CPU backend: {} threads", rayon::current_num_threads());
    println!(
        "CPU bf16 AMX matmul (--device cpu-bf16): {}",
        if ac2c_gpu::cpu::amx::available() {
            "available"
        } else {
            "not available (needs amx-tile and amx-bf16, Linux ≥ 5.16)"
        }
    );
    let chosen = engine::resolve(DeviceChoice::Auto)?;
    println!("--device auto picks: {}", chosen.name());
    Ok(())
}

fn bench_kernels(
    device: DeviceChoice,
    json: bool,
    min_time: f64,
    rows: &[usize],
    only: Option<&str>,
) -> Result<()> {
    let min_time = min_time_arg("kernels", min_time)?;
    // The attention cases take whole envs of N = 10 agents (`bench::BENCH_ROWS`' N).
    if let Some(r) = rows.iter().find(|&&r| r == 0 || r % 10 != 0) {
        anyhow::bail!(
            "bench kernels --rows {r}: give agent rows that are a positive multiple of 10 (whole \
             envs of N = 10 agents), e.g. --rows 640,5120"
        );
    }
    let (cpu, gpu) = bench_backends(device)?;
    let targets = bench::Targets {
        cpu: cpu.as_ref(),
        gpu: gpu.as_ref(),
    };
    let cases = bench::kernel_cases(&targets, rows);
    if let Some(o) = only {
        let mut names: Vec<&str> = Vec::new();
        for c in &cases {
            if !names.contains(&c.name) {
                names.push(c.name);
            }
        }
        anyhow::ensure!(
            names.iter().any(|n| n.contains(o)),
            "bench kernels --only {o}: no kernel's name contains it; give one of {} (or a part, \
             e.g. linear)",
            names.join(", ")
        );
    }
    if !json {
        let mut on = Vec::new();
        if let Some(c) = &cpu {
            on.push(c.describe());
        }
        if let Some(g) = &gpu {
            on.push(g.describe());
        }
        println!("# kernels on {}", on.join(" and "));
    }
    for case in cases {
        if only.is_some_and(|o| !case.name.contains(o)) {
            continue;
        }
        let r = case.measure(min_time);
        if json {
            println!("{}", r.to_json());
        } else {
            println!("{}", r.to_row());
        }
    }
    Ok(())
}

/// `bench CMD --min-time S` as a duration: finite and > 0.
fn min_time_arg(cmd: &str, s: f64) -> Result<Duration> {
    match Duration::try_from_secs_f64(s) {
        Ok(d) if !d.is_zero() => Ok(d),
        _ => anyhow::bail!(
            "bench {cmd} --min-time {s}: give the seconds of timing per measurement, a number > 0 \
             (e.g. --min-time 0.5)"
        ),
    }
}

/// `bench CMD FLAG V,...`: every count ≥ 1 (`example` is a value to suggest).
fn at_least_one(cmd: &str, flag: &str, values: &[usize], example: &str) -> Result<()> {
    anyhow::ensure!(
        !values.contains(&0),
        "bench {cmd} {flag} 0: give counts ≥ 1 (e.g. {flag} {example})"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_flags_parse_for_plot_and_reproduce_and_reject_a_bad_range() {
        assert_eq!(parse_range("-0.2,0.1"), Ok((-0.2, 0.1)));
        assert_eq!(parse_range(" 0 , 1e-1 "), Ok((0.0, 0.1)));
        for bad in ["0.1,-0.2", "1,1", "0.1", "a,1", "0,inf", ""] {
            let e = parse_range(bad).unwrap_err();
            assert!(e.contains("LO,HI"), "{bad}: {e}");
        }
        // A negative LO is taken as the value, not as a flag.
        let cli = Cli::try_parse_from(["ac2c-gpu", "plot", "runs/a", "--y-range", "-0.2,0.1"])
            .expect("parses");
        match cli.cmd {
            Cmd::Plot { view, .. } => {
                assert_eq!(view.y_range, Some((-0.2, 0.1)));
                assert!(!view.log_y);
            }
            _ => panic!("not plot"),
        }
        let cli = Cli::try_parse_from(["ac2c-gpu", "plot", "runs/a", "--log-y"]).expect("parses");
        match cli.cmd {
            Cmd::Plot { view, .. } => assert!(view.log_y),
            _ => panic!("not plot"),
        }
        // reproduce takes the same view of its curves.
        let cli = Cli::try_parse_from([
            "ac2c-gpu",
            "reproduce",
            "--table",
            "3",
            "--from",
            "50000",
            "--smooth",
            "5",
            "--y-range",
            "-0.2,0.1",
        ])
        .expect("parses");
        match cli.cmd {
            Cmd::Reproduce { view, .. } => {
                let v = ac2c_gpu::plot::View::from(view);
                assert_eq!(
                    v,
                    ac2c_gpu::plot::View {
                        from: Some(50000.0),
                        y_range: Some((-0.2, 0.1)),
                        smooth: 5,
                        log_y: false
                    }
                );
            }
            _ => panic!("not reproduce"),
        }
    }
}
