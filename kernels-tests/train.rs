//! Training end to end on the CPU backend: every config parses; each smoke config trains and its
//! final policy beats its own starting policy on the same evaluation episodes; a run resumes from
//! its checkpoint; a NaN in the parameters stops training with a message naming the tensor and
//! keeps the checkpoint.

mod common;
use std::path::{Path, PathBuf};

use ac2c_gpu::cpu::optim::{clip_coef, AdamConfig};
use ac2c_gpu::engine::{CpuBackend, GpuBackend};
use ac2c_gpu::train::checkpoint::Checkpoint;
use ac2c_gpu::train::config::{Method, RunConfig};
use ac2c_gpu::train::eval::{eval, EvalArgs, EvalFrom, EvalPolicy, EvalResult};
use ac2c_gpu::train::metrics::read_jsonl;
use ac2c_gpu::train::state_file::StateFile;
use ac2c_gpu::train::{checkpoint_path, replay_path, train, TrainArgs};

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ac2c-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn args(config: &str, out: &Path, steps: Option<u64>) -> TrainArgs {
    TrainArgs {
        config: repo(config),
        out: Some(out.to_path_buf()),
        total_env_steps: steps,
        ..Default::default()
    }
}

fn evaluate(run: &Path, episodes: usize) -> EvalResult {
    let be = CpuBackend::new();
    eval(
        &be,
        &EvalArgs {
            from: EvalFrom::Run(run.to_path_buf()),
            episodes,
            envs: Some(64),
            threshold: None,
            seed: Some(4242),
            policy: EvalPolicy::Actor,
        },
    )
    .unwrap()
}

#[test]
fn every_config_parses() {
    for dir in ["configs", "configs/smoke", "configs/cpu"] {
        for entry in std::fs::read_dir(repo(dir)).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") {
                let c =
                    RunConfig::from_file(&p).unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
                // The resolved config round-trips through the run folder's config.toml.
                assert_eq!(
                    RunConfig::parse(&c.to_toml(), "resolved").unwrap(),
                    c,
                    "{}",
                    p.display()
                );
            }
        }
    }
}

/// Each `configs/cpu/X_no_comm.toml` is `X.toml` with `method = "no_comm"` and nothing else
/// changed (the README compares the two as "the same model with communication turned off"),
/// but for AC2C's hold of round two (`gate_open_until`), which no_comm has no gate for.
#[test]
fn no_comm_configs_are_their_base_without_communication() {
    let dir = repo("configs/cpu");
    let mut pairs = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let p = entry.unwrap().path();
        let name = p.file_name().unwrap().to_str().unwrap().to_string();
        let Some(base) = name.strip_suffix("_no_comm.toml") else {
            continue;
        };
        let off = RunConfig::from_file(&p).unwrap();
        let mut on = RunConfig::from_file(&dir.join(format!("{base}.toml"))).unwrap();
        assert_ne!(on.model.method, Method::NoComm, "{base}.toml");
        on.model.method = Method::NoComm;
        on.train.gate_open_until = 0;
        assert_eq!(off, on, "{name} differs from {base}.toml beyond the method");
        pairs += 1;
    }
    assert!(pairs >= 3, "found {pairs} no_comm configs in configs/cpu");
}

/// `configs/tj_medium_ic3net.toml` (the README's main command) and `configs/tj_hard_ic3net.toml`
/// (`reproduce --budget full`) are `configs/cpu/tj_medium.toml` and `configs/cpu/tj_hard.toml`
/// at 256 times the envs: 4 times the envs per Adam step (64, a 64th of an iteration, against all
/// 16), 4 times the env-steps with the curriculum and the hold of round two stretched alike, and
/// nothing else changed (but where checkpoints fall). So they make about as many Adam steps as
/// the CPU configs, each on 4 times the episodes.
#[test]
fn gpu_tj_configs_are_the_cpu_recipes_scaled() {
    for (task, cpu_steps, plan) in [
        ("medium", 5625, (88, 88 * 64)),
        ("hard", 10938, (171, 171 * 64)),
    ] {
        let cpu = RunConfig::from_file(&repo(&format!("configs/cpu/tj_{task}.toml"))).unwrap();
        let gpu = RunConfig::from_file(&repo(&format!("configs/tj_{task}_ic3net.toml"))).unwrap();
        let mut want = cpu.clone();
        let t = &mut want.train;
        t.envs *= 256;
        t.update_envs *= 4;
        t.minibatch_envs *= 4;
        t.total_env_steps *= 4;
        t.curriculum_start *= 4;
        t.curriculum_end *= 4;
        t.gate_open_until *= 4;
        t.checkpoint_every = gpu.train.checkpoint_every;
        assert_eq!(gpu, want, "{task}");
        assert_eq!(gpu.reinforce_plan(), plan, "{task}");
        assert_eq!(cpu.reinforce_plan().1, cpu_steps, "{task}");
    }
}

/// Train a smoke config, then evaluate it and its own initial policy on the same episodes.
fn learns(config: &str, name: &str) -> (EvalResult, EvalResult) {
    let (before, after, _) = learns_with_metrics(config, name);
    (before, after)
}

/// [`learns`], also returning the run's metrics rows.
type Row = serde_json::Map<String, serde_json::Value>;

fn learns_with_metrics(config: &str, name: &str) -> (EvalResult, EvalResult, Vec<Row>) {
    learns_on(&CpuBackend::new(), config, name)
}

/// [`learns_with_metrics`] trained on the CPU backend `be` (evaluated in f32).
fn learns_on(be: &CpuBackend, config: &str, name: &str) -> (EvalResult, EvalResult, Vec<Row>) {
    let start = tmp(&format!("{name}-start"));
    train(be, &args(config, &start, Some(0))).unwrap();
    let run = tmp(name);
    let t0 = std::time::Instant::now();
    train(be, &args(config, &run, None)).unwrap();
    println!("{name}: trained in {:.1} s", t0.elapsed().as_secs_f64());
    let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
    assert!(!rows.is_empty(), "{name}: no metrics written");
    for r in &rows {
        let (live, peak) = (
            r["perf/device_mib"].as_f64(),
            r["perf/device_mib_peak"].as_f64(),
        );
        assert!(
            matches!((live, peak), (Some(l), Some(p)) if 0.0 < l && l <= p),
            "{name}: device memory {live:?} MiB alive, {peak:?} at most"
        );
    }
    let (before, after) = (evaluate(&start, 512), evaluate(&run, 512));
    println!("{name}: before {before:?}\n{name}: after {after:?}");
    let _ = std::fs::remove_dir_all(&start);
    let _ = std::fs::remove_dir_all(&run);
    (before, after, rows)
}

/// A real improvement: the mean reward per agent-step rises by more than 3 standard errors of
/// the difference over the 512 evaluation episodes.
fn assert_reward_improves(name: &str, before: &EvalResult, after: &EvalResult) {
    let se = ((before.reward_per_agent_step_std.powi(2) + after.reward_per_agent_step_std.powi(2))
        / before.episodes as f64)
        .sqrt();
    assert!(
        after.reward_per_agent_step > before.reward_per_agent_step + 3.0 * se,
        "{name}: reward per agent-step {:.4} after training vs {:.4} before (3 s.e. = {:.4})",
        after.reward_per_agent_step,
        before.reward_per_agent_step,
        3.0 * se
    );
}

#[test]
fn smoke_coop_nav_learns() {
    let (before, after) = learns("configs/smoke/coop_nav.toml", "coop_nav");
    assert_reward_improves("coop_nav", &before, &after);
}

/// Training with every matrix product in bf16 (`--device cpu-bf16`, Intel AMX) still learns:
/// the policy it ends with beats its own start, evaluated in f32. Skips without AMX unless
/// `AC2C_REQUIRE_AMX` is set.
#[test]
fn smoke_coop_nav_learns_in_bf16() {
    if !common::amx("smoke_coop_nav_learns_in_bf16") {
        return;
    }
    let be = CpuBackend::bf16().unwrap();
    let (before, after, _) = learns_on(&be, "configs/smoke/coop_nav.toml", "coop_nav_bf16");
    assert_reward_improves("coop_nav in bf16", &before, &after);
}

#[test]
fn smoke_tj_medium_learns() {
    let (before, after) = learns("configs/smoke/tj_medium.toml", "tj_medium");
    assert_success_improves("tj_medium", &before, &after);
}

/// TJ's success rate rises by more than 3 binomial standard errors of the difference.
fn assert_success_improves(name: &str, before: &EvalResult, after: &EvalResult) {
    let (p0, p1) = (before.success_rate.unwrap(), after.success_rate.unwrap());
    let se = ((p0 * (1.0 - p0) + p1 * (1.0 - p1)) / before.episodes as f64).sqrt();
    assert!(
        p1 > p0 + 3.0 * se,
        "{name}: success {:.3} after training vs {:.3} before (3 s.e. = {:.3})",
        p1,
        p0,
        3.0 * se
    );
}

/// `config` with `[model] method = "{method}"`, written next to the test's runs (`tag` keeps
/// tests running in parallel off each other's files).
fn with_method(config: &str, method: &str, tag: &str) -> String {
    let text = std::fs::read_to_string(repo(config))
        .unwrap()
        .replace("[model]", &format!("[model]\nmethod = \"{method}\""));
    let path = tmp(&format!("{tag}-{method}-{}", config.replace('/', "_")));
    std::fs::write(&path, text).unwrap();
    path.display().to_string()
}

/// Each baseline (DESIGN §7) learns CN with the same DDPG code.
#[test]
fn smoke_baselines_learn_coop_nav() {
    for method in ["tarmac", "sarnet", "dicg", "dgn"] {
        let config = with_method("configs/smoke/coop_nav.toml", method, "learn");
        let name = format!("coop_nav-{method}");
        let (before, after) = learns(&config, &name);
        assert_reward_improves(&name, &before, &after);
    }
}

/// Each baseline learns TJ with the same REINFORCE code (backprop through time included): the
/// success rate of the policy being trained (sampled actions) rises from the first logged
/// metrics row to the last by more than 3 binomial standard errors. The greedy evaluation is
/// not the criterion here: in the smoke world "always gas" is a strong greedy policy that some
/// initialisations already are (SARNet's at seed 1), so greedy success can start at its plateau.
#[test]
fn smoke_baselines_learn_tj_medium() {
    for method in ["tarmac", "sarnet", "dicg", "dgn"] {
        let config = with_method("configs/smoke/tj_medium.toml", method, "learn");
        let name = format!("tj_medium-{method}");
        let (_, _, rows) = learns_with_metrics(&config, &name);
        let get = |r: &Row, k: &str| r[k].as_f64().unwrap();
        let (first, last) = (&rows[0], &rows[rows.len() - 1]);
        let (p0, n0) = (
            get(first, "charts/success_rate"),
            get(first, "charts/episodes"),
        );
        let (p1, n1) = (
            get(last, "charts/success_rate"),
            get(last, "charts/episodes"),
        );
        let se = (p0 * (1.0 - p0) / n0 + p1 * (1.0 - p1) / n1).sqrt();
        println!("{name}: training success {p0:.3} ({n0} episodes) → {p1:.3} ({n1} episodes)");
        assert!(
            p1 > p0 + 3.0 * se,
            "{name}: training success {p1:.3} at the end vs {p0:.3} at the first log (3 s.e. = {:.3})",
            3.0 * se
        );
    }
}

#[test]
fn smoke_predator_prey_learns() {
    let (before, after) = learns("configs/smoke/predator_prey.toml", "predator_prey");
    assert_reward_improves("predator_prey", &before, &after);
}

/// The first logged row of a short run of `config` on the CPU and on the GPU backend.
fn first_rows_on_both(
    config: &str,
    name: &str,
    steps: u64,
) -> Option<[serde_json::Map<String, serde_json::Value>; 2]> {
    let g = common::gpu(name)?;
    let gpu = GpuBackend::new(g);
    let cpu = CpuBackend::new();
    let (rc, rg) = (tmp(&format!("{name}-cpu")), tmp(&format!("{name}-gpu")));
    let text = std::fs::read_to_string(repo(config)).unwrap() + "";
    // log_every = 1: the first update's metrics (rollout statistics, losses and every tensor's
    // gradient norm).
    let on = "log_every = 1\nlog_tensor_grad_norms = true";
    let text = text
        .replace("log_every = 50", on)
        .replace("log_every = 20", on);
    let cfg_path = rc.with_extension("toml");
    std::fs::write(&cfg_path, text).unwrap();
    let a = |out: &Path| TrainArgs {
        config: cfg_path.clone(),
        out: Some(out.to_path_buf()),
        total_env_steps: Some(steps),
        ..Default::default()
    };
    train(&cpu, &a(&rc)).unwrap();
    train(&gpu, &a(&rg)).unwrap();
    let c = read_jsonl(&rc.join("metrics.jsonl")).unwrap().remove(0);
    let g = read_jsonl(&rg.join("metrics.jsonl")).unwrap().remove(0);
    let _ = std::fs::remove_dir_all(&rc);
    let _ = std::fs::remove_dir_all(&rg);
    let _ = std::fs::remove_file(&cfg_path);
    Some([c, g])
}

/// The `grads/<tensor>` keys of a row (`[train] log_tensor_grad_norms`).
fn grads_keys(row: &serde_json::Map<String, serde_json::Value>) -> Vec<&str> {
    let keys: Vec<&str> = row
        .keys()
        .map(String::as_str)
        .filter(|k| k.starts_with("grads/"))
        .collect();
    assert!(!keys.is_empty(), "no grads/* keys in the row");
    keys
}

fn assert_rows_close(
    name: &str,
    rows: &[serde_json::Map<String, serde_json::Value>; 2],
    keys: &[&str],
    rtol: f64,
) {
    for k in keys {
        let (c, g) = (rows[0][*k].as_f64().unwrap(), rows[1][*k].as_f64().unwrap());
        assert!(
            (c - g).abs() <= 1e-6 + rtol * c.abs(),
            "{name}: {k} = {c} on the CPU, {g} on the GPU"
        );
        println!("{name}: {k}: cpu {c}, gpu {g}");
    }
}

/// `a` and `b` equal to f32 rounding summed in another order (relative 1e-5, absolute 1e-8 near 0).
fn assert_rounding_close(a: f64, b: f64, what: &str) {
    assert!(
        (a - b).abs() <= 1e-5 * a.abs().max(1e-3),
        "{what}: {a} against {b}"
    );
}

/// REINFORCE's logged losses and its gradient norm.
const REINFORCE_LOSSES: [&str; 4] = [
    "losses/actor",
    "losses/entropy",
    "losses/controller",
    "losses/actor_grad_norm",
];

/// The whole REINFORCE pipeline on the GPU (env, lists, actor, sampling, returns, losses, the
/// controller's labels) gives the CPU's numbers: the rollout of the first iteration is the same
/// episode (TJ is exact; the sampled actions match unless a logit lands within rounding of a
/// draw's boundary), the losses agree to f32 rounding.
#[test]
fn reinforce_matches_between_backends() {
    let Some(rows) = first_rows_on_both(
        "configs/smoke/tj_medium.toml",
        "reinforce_matches_between_backends",
        64 * 12,
    ) else {
        return;
    };
    assert_rows_close(
        "tj_medium",
        &rows,
        &[
            "charts/success_rate",
            "charts/episode_reward",
            "comm/opening_rate",
            "comm/overhead_1e5_bits",
        ],
        1e-6,
    );
    assert_rows_close("tj_medium", &rows, &REINFORCE_LOSSES, 1e-3);
    assert_rows_close("tj_medium", &rows, &grads_keys(&rows[0]), 1e-3);

    // The smoke config with `keys` after its minibatch_envs line, on both backends.
    let rows_with = |keys: &str, tag: &str| {
        let text = std::fs::read_to_string(repo("configs/smoke/tj_medium.toml"))
            .unwrap()
            .replace(
                "minibatch_envs = 64",
                &format!("minibatch_envs = 64\n{keys}"),
            );
        let name = format!("reinforce_matches_between_backends-{tag}");
        let path = tmp(&format!("{name}.toml"));
        std::fs::write(&path, text).unwrap();
        let rows = first_rows_on_both(path.to_str().unwrap(), &name, 64 * 12)
            .expect("the adapter found above");
        let _ = std::fs::remove_file(&path);
        rows
    };
    // Two groups of 32 envs (`update_envs`): the second group's losses come after the first
    // group's Adam step, on each backend.
    let rows = rows_with("update_envs = 32", "groups");
    assert_rows_close("tj_medium, two groups", &rows, &REINFORCE_LOSSES, 1e-3);
    assert_rows_close("tj_medium, two groups", &rows, &grads_keys(&rows[0]), 1e-3);

    // PPO's clipped surrogate over two groups and two passes: the stored log-probs, the ratios
    // and the clip agree (a tight clip, so that some rows leave it in this one iteration).
    let rows = rows_with("update_envs = 32\nupdate_epochs = 2\npg_clip = 0.02", "ppo");
    let name = "tj_medium, pg_clip 0.02, two groups, two passes";
    let clipped = rows[0]["losses/clip_fraction"].as_f64().unwrap();
    assert!(clipped > 0.0, "{name}: nothing clipped on the CPU");
    assert_rows_close(name, &rows, &REINFORCE_LOSSES, 1e-3);
    assert_rows_close(name, &rows, &["losses/clip_fraction"], 1e-2);
    assert_rows_close(name, &rows, &grads_keys(&rows[0]), 1e-3);
}

/// Each baseline's whole pipeline gives the CPU's numbers on the GPU: REINFORCE on TJ (with
/// backprop through time through the carried state) and DDPG on CN, first logged update.
#[test]
fn baselines_match_between_backends() {
    for method in ["tarmac", "sarnet", "dicg", "dgn"] {
        let name = format!("baselines_match_between_backends-{method}");
        let tj = with_method("configs/smoke/tj_medium.toml", method, "match");
        let Some(rows) = first_rows_on_both(&tj, &name, 64 * 12) else {
            return;
        };
        let keys = [
            "charts/success_rate",
            "charts/episode_reward",
            "comm/overhead_1e5_bits",
        ];
        assert_rows_close(&format!("tj_medium {method}"), &rows, &keys, 1e-6);
        let losses = ["losses/actor", "losses/entropy"];
        assert_rows_close(&format!("tj_medium {method}"), &rows, &losses, 1e-3);
        let grads = grads_keys(&rows[0]);
        assert_rows_close(&format!("tj_medium {method}"), &rows, &grads, 1e-3);
        let cn = with_method("configs/smoke/coop_nav.toml", method, "match");
        let rows = first_rows_on_both(&cn, &name, 16 * 17).expect("the GPU was found above");
        assert_rows_close(&format!("coop_nav {method}"), &rows, &keys[1..], 1e-4);
        assert_rows_close(
            &format!("coop_nav {method}"),
            &rows,
            &["losses/actor", "losses/critic"],
            1e-3,
        );
        let grads = grads_keys(&rows[0]);
        assert_rows_close(&format!("coop_nav {method}"), &rows, &grads, 1e-3);
    }
}

/// DDPG on the GPU gives the CPU's numbers over the first update after warm-up: the same
/// exploration noise (counter RNG), the same replay samples, losses equal to f32 rounding.
#[test]
fn ddpg_matches_between_backends() {
    // Warm-up is 256 transitions = 16 steps of 16 envs; the 17th step makes the first update.
    let Some(rows) = first_rows_on_both(
        "configs/smoke/coop_nav.toml",
        "ddpg_matches_between_backends",
        16 * 17,
    ) else {
        return;
    };
    assert_rows_close(
        "coop_nav",
        &rows,
        &[
            "charts/episode_reward",
            "comm/opening_rate",
            "comm/overhead_1e5_bits",
        ],
        1e-4,
    );
    assert_rows_close(
        "coop_nav",
        &rows,
        &[
            "losses/critic",
            "losses/actor",
            "losses/controller",
            "losses/critic_grad_norm",
            "losses/actor_grad_norm",
        ],
        1e-3,
    );
    assert_rows_close("coop_nav", &rows, &grads_keys(&rows[0]), 1e-3);
}

/// `rollout --policy runs/NAME`: the trained actor acts greedily (actions = argmax y on TJ) and
/// its gate z, controller probability p and policy output y are recorded per step.
#[test]
fn rollout_records_the_trained_policy() {
    use ac2c_gpu::env::batch::EnvConfig;
    use ac2c_gpu::rollout::{self, RolloutFile};
    use ac2c_gpu::train::policy::ActorPolicy;
    let be = CpuBackend::new();
    let run = tmp("policy");
    train(
        &be,
        &args("configs/smoke/tj_medium.toml", &run, Some(64 * 12 * 3)),
    )
    .unwrap();
    let cfg = EnvConfig::from_file(&repo("configs/smoke/tj_medium.toml")).unwrap();
    let (e, t) = (5, 20);
    let mut p = ActorPolicy::load(&be, &run, &cfg, e, None).unwrap();
    let file = run.join("dump.safetensors");
    rollout::run(&be, &cfg, e, t, 3, &mut p)
        .unwrap()
        .write(&file)
        .unwrap();
    let f = RolloutFile::open(&file).unwrap();
    let n = cfg.spec().agents;
    let (ys, y) = f.f32("y").unwrap();
    assert_eq!(ys, vec![t, e, n, 2]);
    let (zs, z) = f.f32("z").unwrap();
    assert_eq!(zs, vec![t, e, n]);
    assert!(
        z.iter().all(|&v| v == 0.0 || v == 1.0),
        "z must be a hard gate"
    );
    let (_, p) = f.f32("p").unwrap();
    assert!(p.iter().all(|&v| (0.0..=1.0).contains(&v)));
    let (_, a) = f.f32("actions").unwrap();
    let (_, active) = f.u32("active").unwrap();
    for r in 0..t * e * n {
        if active[r] != 0 {
            let greedy = if y[2 * r + 1] > y[2 * r] { 1.0 } else { 0.0 };
            assert_eq!(a[r], greedy, "row {r}: not the greedy action");
        }
    }
    let _ = std::fs::remove_dir_all(&run);
}

#[test]
fn resume_continues_the_run() {
    let be = CpuBackend::new();
    let run = tmp("resume");
    train(
        &be,
        &args("configs/smoke/tj_medium.toml", &run, Some(64 * 12 * 4)),
    )
    .unwrap();
    let ck = Checkpoint::read(&checkpoint_path(&run)).unwrap();
    let state: serde_json::Value = serde_json::from_str(&ck.metadata["state"]).unwrap();
    assert_eq!(state["updates"], 4);
    // A second train into the same folder without --resume is refused (nothing is overwritten).
    let err = train(&be, &args("configs/smoke/tj_medium.toml", &run, Some(10))).unwrap_err();
    assert!(format!("{err:#}").contains("--resume"), "{err:#}");
    let a = TrainArgs {
        out: Some(run.clone()),
        total_env_steps: Some(64 * 12 * 6),
        resume: true,
        ..Default::default()
    };
    train(&be, &a).unwrap();
    let ck = Checkpoint::read(&checkpoint_path(&run)).unwrap();
    let state: serde_json::Value = serde_json::from_str(&ck.metadata["state"]).unwrap();
    assert_eq!(state["updates"], 6);
    assert_eq!(state["env_steps"], 64 * 12 * 6);
    let _ = std::fs::remove_dir_all(&run);
}

/// REINFORCE (on-policy, one episode of every env per iteration) resumes exactly: a run stopped
/// after 4 updates and resumed to 8 writes the same metrics as one run of 8 updates (timings
/// aside), on the CPU backend. So does one killed after logging update 6 whose last checkpoint
/// is update 4's: the resume drops the rows past it (and a line cut mid-write) before it logs
/// those updates again, so no update has two rows.
#[test]
fn reinforce_resume_equals_an_uninterrupted_run() {
    let be = CpuBackend::new();
    let text = std::fs::read_to_string(repo("configs/smoke/tj_medium.toml"))
        .unwrap()
        .replace("log_every = 20", "log_every = 2");
    let cfg = tmp("exact.toml");
    std::fs::write(&cfg, text).unwrap();
    let per_update = 64 * 12;
    let (whole, split) = (tmp("exact-whole"), tmp("exact-split"));
    let a = |out: &Path, steps: u64, resume: bool| TrainArgs {
        // A resumed run reads its own folder's config.
        config: if resume { PathBuf::new() } else { cfg.clone() },
        out: Some(out.to_path_buf()),
        total_env_steps: Some(steps),
        resume,
        ..Default::default()
    };
    let killed = tmp("exact-killed");
    train(&be, &a(&whole, 8 * per_update, false)).unwrap();
    train(&be, &a(&split, 4 * per_update, false)).unwrap();
    // The killed run: rows for updates 2, 4 and 6 and a row cut short, but update 4's checkpoint.
    train(&be, &a(&killed, 6 * per_update, false)).unwrap();
    std::fs::copy(checkpoint_path(&split), checkpoint_path(&killed)).unwrap();
    for (f, cut) in [("metrics.jsonl", "{\"global_step\":"), ("metrics.csv", "7")] {
        let mut text = std::fs::read_to_string(killed.join(f)).unwrap();
        text.push_str(cut);
        std::fs::write(killed.join(f), text).unwrap();
    }
    train(&be, &a(&split, 8 * per_update, true)).unwrap();
    train(&be, &a(&killed, 8 * per_update, true)).unwrap();
    let rw = read_jsonl(&whole.join("metrics.jsonl")).unwrap();
    assert_eq!(rw.len(), 4);
    for run in [&split, &killed] {
        let rs = read_jsonl(&run.join("metrics.jsonl")).unwrap();
        assert_eq!(rs.len(), 4, "{}: one row per logged update", run.display());
        for (w, s) in rw.iter().zip(&rs) {
            for (k, v) in w {
                if k.starts_with("perf/") {
                    continue;
                }
                assert_eq!(
                    Some(v),
                    s.get(k),
                    "{}: update {}: {k} differs after resume",
                    run.display(),
                    w["updates"]
                );
            }
        }
        // The CSV: the header and the same four rows' steps.
        let steps = |d: &Path| -> Vec<String> {
            let text = std::fs::read_to_string(d.join("metrics.csv")).unwrap();
            let mut lines = text.lines();
            let col = lines
                .next()
                .unwrap()
                .split(',')
                .position(|c| c == "global_step")
                .unwrap();
            lines
                .map(|l| l.split(',').nth(col).unwrap().to_string())
                .collect()
        };
        assert_eq!(steps(&whole), steps(run), "{}: metrics.csv", run.display());
    }
    let (cw, cs) = (
        Checkpoint::read(&checkpoint_path(&whole)).unwrap(),
        Checkpoint::read(&checkpoint_path(&split)).unwrap(),
    );
    for (name, _, data) in &cw.tensors {
        let other = &cs.tensors.iter().find(|t| &t.0 == name).unwrap().2;
        assert!(data == other, "{name} differs after resume");
    }
    for d in [&whole, &split, &killed] {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn nan_stops_training_and_keeps_the_checkpoint() {
    let be = CpuBackend::new();
    let run = tmp("nan");
    train(
        &be,
        &args("configs/smoke/tj_medium.toml", &run, Some(64 * 12)),
    )
    .unwrap();
    // Poison one tensor of the checkpoint, then resume: the first check must stop the run.
    let mut ck = Checkpoint::read(&checkpoint_path(&run)).unwrap();
    let t = ck
        .tensors
        .iter_mut()
        .find(|t| t.0 == "actor.gru.weight_hh")
        .unwrap();
    t.2[5] = f32::NAN;
    ck.write_atomic(&checkpoint_path(&run)).unwrap();
    let before = std::fs::read(checkpoint_path(&run)).unwrap();
    let config_before = std::fs::read(run.join("config.toml")).unwrap();
    let a = TrainArgs {
        out: Some(run.clone()),
        total_env_steps: Some(64 * 12 * 40),
        resume: true,
        ..Default::default()
    };
    let err = format!("{:#}", train(&be, &a).unwrap_err());
    assert!(
        err.contains("NaN") && err.contains("actor.gru.weight_hh"),
        "{err}"
    );
    assert!(
        err.contains("checkpoint.safetensors itself holds them"),
        "the resumed checkpoint is named as the bad one: {err}"
    );
    assert_eq!(
        std::fs::read(checkpoint_path(&run)).unwrap(),
        before,
        "checkpoint was overwritten"
    );
    assert_eq!(
        std::fs::read(run.join("config.toml")).unwrap(),
        config_before,
        "a refused resume wrote its --total-env-steps to config.toml"
    );
    let _ = std::fs::remove_dir_all(&run);
}

/// Train `steps` env-steps of the config `text` (written to a temporary file) into a temporary
/// run folder; returns (run folder, config file).
fn train_config_text(be: &CpuBackend, name: &str, text: &str, steps: u64) -> (PathBuf, PathBuf) {
    let cfg = tmp(&format!("{name}.toml"));
    std::fs::write(&cfg, text).unwrap();
    let run = tmp(name);
    let a = TrainArgs {
        config: cfg.clone(),
        out: Some(run.clone()),
        total_env_steps: Some(steps),
        ..Default::default()
    };
    train(be, &a).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    (run, cfg)
}

/// Every `[model] method` trains (one REINFORCE iteration on TJ, the first DDPG update on CN) and
/// its metrics report its protocol: no_comm costs nothing, one round never opens round two,
/// no-controller and AC2C-GNN open it for every agent, every communicating method costs bits
/// (the cost formulas themselves are checked on a hand-made count in `train::tests`).
#[test]
fn every_method_trains_and_reports_its_cost() {
    let be = CpuBackend::new();
    for (config, steps) in [
        ("configs/smoke/tj_medium.toml", 64 * 12),
        ("configs/smoke/coop_nav.toml", 16 * 17),
    ] {
        for method in [
            "ac2c",
            "ac2c_no_controller",
            "ac2c_one_round",
            "ac2c_gnn",
            "no_comm",
            "tarmac",
            "sarnet",
            "dicg",
            "dgn",
        ] {
            let text = std::fs::read_to_string(repo(config))
                .unwrap()
                .replace("log_every = 50", "log_every = 1")
                .replace("log_every = 20", "log_every = 1")
                .replace("[model]", &format!("[model]\nmethod = \"{method}\""));
            let name = format!("method-{method}-{}", config.len());
            let (run, cfg) = train_config_text(&be, &name, &text, steps);
            let row = read_jsonl(&run.join("metrics.jsonl")).unwrap().remove(0);
            let (cost, open) = (
                row["comm/overhead_1e5_bits"].as_f64().unwrap(),
                row["comm/opening_rate"].as_f64().unwrap(),
            );
            match method {
                "no_comm" => assert_eq!(cost, 0.0, "{config}: no_comm must cost nothing"),
                "ac2c_one_round" => assert_eq!(open, 0.0, "{config}: one round never opens"),
                "ac2c_no_controller" | "ac2c_gnn" | "tarmac" | "sarnet" | "dicg" | "dgn" => {
                    assert_eq!(open, 1.0, "{config} {method}: every gate open")
                }
                _ => {}
            }
            if method != "no_comm" {
                assert!(cost > 0.0, "{config} {method}: communication costs bits");
            }
            let _ = std::fs::remove_dir_all(&run);
            let _ = std::fs::remove_file(&cfg);
        }
    }
}

/// The logged gradient norms are the norms of the gradients the update used, before clipping.
/// After the first update Adam's first moment is (1 − β1)·ĝ, with ĝ the clipped gradient, so
/// ‖exp_avg‖ / (1 − β1) from the checkpoint (in f64) is ‖ĝ‖: with a clip that does not bind it
/// must equal the logged norm; with a clip of 1e-3 it is that bound while the logged
/// norm stays the unclipped one (the same first gradient, except DDPG's actor, whose critic was
/// just updated: there only far above the clip). REINFORCE on TJ (the actor) and DDPG on CN (the
/// critic, then the actor).
#[test]
fn grad_norm_metrics_are_the_updates_gradient_norms_before_clipping() {
    let be = CpuBackend::new();
    // Net::new takes Adam's betas from AdamConfig's defaults.
    let beta1 = AdamConfig::default().beta1;
    for (config, steps, nets) in [
        (
            "configs/smoke/tj_medium.toml",
            64 * 12,
            &[("actor", "losses/actor_grad_norm", true)][..],
        ),
        (
            "configs/smoke/coop_nav.toml",
            ddpg_at(1),
            &[
                ("critic", "losses/critic_grad_norm", true),
                ("actor", "losses/actor_grad_norm", false),
            ][..],
        ),
    ] {
        // (logged norm, ‖exp_avg‖ / (1 − β1)) per net, for each clip.
        let mut seen: Vec<Vec<(f64, f64)>> = Vec::new();
        for clip in [1e30, 1e-3] {
            let mut c = RunConfig::from_file(&repo(config)).unwrap();
            c.train.log_every = 1;
            c.train.grad_clip = clip;
            let stem = Path::new(config).file_stem().unwrap().to_string_lossy();
            let name = format!("gradnorm-{stem}-{clip}");
            let (run, cfg) = train_config_text(&be, &name, &c.to_toml(), steps);
            let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
            assert_eq!(rows.len(), 1, "{config}: one update, one row");
            assert_eq!(rows[0]["updates"].as_f64(), Some(1.0), "{config}");
            let ck = Checkpoint::read(&checkpoint_path(&run)).unwrap();
            let mut per_net = Vec::new();
            for (net, key, _) in nets {
                let prefix = format!("optim.exp_avg.{net}.");
                let (mut sq, mut tensors) = (0.0f64, 0);
                for (n, _, data) in &ck.tensors {
                    if n.starts_with(&prefix) {
                        tensors += 1;
                        sq += data.iter().map(|&x| (x as f64).powi(2)).sum::<f64>();
                    }
                }
                assert!(
                    tensors > 0,
                    "{config}: no {prefix}* tensors in the checkpoint"
                );
                let moment = sq.sqrt() / (1.0 - beta1);
                let logged = rows[0][*key].as_f64().unwrap();
                println!("{config} clip {clip}: {key} = {logged}, first moment {moment}");
                per_net.push((logged, moment));
            }
            seen.push(per_net);
            let _ = std::fs::remove_dir_all(&run);
            let _ = std::fs::remove_file(&cfg);
        }
        for (i, (net, key, same_gradient)) in nets.iter().enumerate() {
            let ((free, free_moment), (clipped, clipped_moment)) = (seen[0][i], seen[1][i]);
            assert!(
                free_moment > 0.0,
                "{config} {net}: a zero gradient tests nothing"
            );
            assert!(
                (free - free_moment).abs() <= 1e-5 * free_moment,
                "{config}: {key} = {free}, the first moment says {free_moment}"
            );
            let bound = clipped * clip_coef(1e-3, clipped);
            assert!(
                (clipped_moment - bound).abs() <= 1e-5 * bound,
                "{config} {net}: the 1e-3 clip must bind (the moment says {clipped_moment})"
            );
            assert!(
                clipped > 10.0 * 1e-3,
                "{config}: {key} = {clipped} under the 1e-3 clip is not the unclipped norm"
            );
            if *same_gradient {
                assert_eq!(free, clipped, "{config}: {key} must not depend on the clip");
            }
        }
    }
}

/// `[train] log_tensor_grad_norms`: one `grads/<name>` per parameter tensor of the checkpoint
/// (the actor's; DDPG also the critic's), whose norms make up the global one — with one update
/// per row, √Σ grads/*² is `losses/*_grad_norm` — and training is unchanged: every other metric
/// and the checkpoint equal a run without them. REINFORCE on TJ (three updates) and DDPG on CN
/// (five).
#[test]
fn tensor_grad_norms_make_up_the_global_norm_and_leave_training_alone() {
    let be = CpuBackend::new();
    for (config, steps, nets) in [
        (
            "configs/smoke/tj_medium.toml",
            64 * 12 * 3,
            &[("actor", "losses/actor_grad_norm")][..],
        ),
        (
            "configs/smoke/coop_nav.toml",
            ddpg_at(5),
            &[
                ("critic", "losses/critic_grad_norm"),
                ("actor", "losses/actor_grad_norm"),
            ][..],
        ),
    ] {
        let stem = Path::new(config).file_stem().unwrap().to_string_lossy();
        let mut runs = Vec::new();
        for on in [false, true] {
            let mut c = RunConfig::from_file(&repo(config)).unwrap();
            c.train.log_every = 1;
            c.train.log_tensor_grad_norms = on;
            let name = format!("tensornorms-{stem}-{on}");
            runs.push(train_config_text(&be, &name, &c.to_toml(), steps));
        }
        let rows: Vec<_> = runs
            .iter()
            .map(|(run, _)| read_jsonl(&run.join("metrics.jsonl")).unwrap())
            .collect();
        let ck = Checkpoint::read(&checkpoint_path(&runs[1].0)).unwrap();
        assert_eq!(rows[1].len(), rows[0].len(), "{config}: rows");
        assert!(rows[1].len() >= 3, "{config}: {} rows", rows[1].len());
        for (plain, with) in rows[0].iter().zip(&rows[1]) {
            let u = &with["updates"];
            for (k, v) in plain {
                assert!(!k.starts_with("grads/"), "{config}: {k} logged while off");
                if !k.starts_with("perf/") {
                    assert_eq!(Some(v), with.get(k), "{config} update {u}: {k} changed");
                }
            }
            for (net, key) in nets {
                let names: Vec<&str> = ck
                    .tensors
                    .iter()
                    .map(|(n, _, _)| n.as_str())
                    .filter(|n| n.starts_with(&format!("{net}.")))
                    .collect();
                let logged: Vec<&str> = grads_keys(with)
                    .into_iter()
                    .filter_map(|k| k.strip_prefix("grads/"))
                    .filter(|n| n.starts_with(&format!("{net}.")))
                    .collect();
                let mut sorted = names.clone();
                sorted.sort_unstable();
                assert_eq!(logged, sorted, "{config}: one grads/* per {net} tensor");
                let sq: f64 = logged
                    .iter()
                    .map(|n| with[&format!("grads/{n}")].as_f64().unwrap().powi(2))
                    .sum();
                let global = with[*key].as_f64().unwrap();
                assert!(global > 0.0, "{config} update {u}: {key} = 0 tests nothing");
                assert!(
                    (sq.sqrt() - global).abs() <= 1e-5 * global,
                    "{config} update {u}: √Σ grads/{net}.*² = {}, {key} = {global}",
                    sq.sqrt()
                );
            }
        }
        assert_same_file(
            &format!("{config} checkpoint"),
            &checkpoint_path(&runs[0].0),
            &checkpoint_path(&runs[1].0),
            &["state"],
        );
        for (run, cfg) in runs {
            let _ = std::fs::remove_dir_all(&run);
            let _ = std::fs::remove_file(&cfg);
        }
    }
}

// ------------------------------------------------------------------ DDPG resume

/// Smoke DDPG envs: 16 envs, 256 warm-up transitions (16 steps without an update), then one
/// update per step: update `u` is made at env-step `ddpg_at(u)`.
fn ddpg_at(u: u64) -> u64 {
    16 * (15 + u)
}

/// A smoke DDPG config for the resume tests, written next to the test's runs: a metrics row
/// every 3 updates and a checkpoint every 7, so that the stops below (updates 20 and 31, and
/// one in the warm-up) fall on neither. σ is constant: the noise decays over
/// `total_env_steps`, which the first piece of a split run sets lower (the stop under test is
/// Ctrl-C's, which leaves the schedule alone: `stop_at_env_steps`).
fn ddpg_resume_config(config: &str, tag: &str) -> PathBuf {
    let mut c = RunConfig::from_file(&repo(config)).unwrap();
    assert_eq!(
        (c.train.envs, c.train.warmup_transitions),
        (16, 256),
        "ddpg_at"
    );
    c.train.log_every = 3;
    c.train.checkpoint_every = 7;
    c.train.noise_end = c.train.noise_start;
    let path = tmp(&format!("{tag}.toml"));
    std::fs::write(&path, c.to_toml()).unwrap();
    path
}

fn ddpg_args(cfg: &Path, out: &Path, total: u64, stop_at: Option<u64>, resume: bool) -> TrainArgs {
    TrainArgs {
        // A resumed run reads its own folder's config.
        config: if resume {
            PathBuf::new()
        } else {
            cfg.to_path_buf()
        },
        out: Some(out.to_path_buf()),
        total_env_steps: Some(total),
        resume,
        stop_at_env_steps: stop_at,
        ..Default::default()
    }
}

fn run_state(run: &Path) -> serde_json::Value {
    let ck = Checkpoint::read(&checkpoint_path(run)).unwrap();
    serde_json::from_str(&ck.metadata["state"]).unwrap()
}

/// Every tensor of two safetensors files (checkpoint or replay file) bit-equal, and the
/// metadata values `keys`.
fn assert_same_file(what: &str, a: &Path, b: &Path, keys: &[&str]) {
    let (mut fa, mut fb) = (StateFile::open(a).unwrap(), StateFile::open(b).unwrap());
    let names: Vec<String> = fa.names().into_iter().map(String::from).collect();
    assert_eq!(
        names,
        fb.names(),
        "{what}: the same tensors in {} and {}",
        a.display(),
        b.display()
    );
    for name in &names {
        let (dtype, shape) = fa.info(name).unwrap();
        assert_eq!(
            fb.info(name),
            Some((dtype, shape.clone())),
            "{what}: {name}"
        );
        let (wa, wb) = (
            fa.read_host(name, dtype, &shape).unwrap(),
            fb.read_host(name, dtype, &shape).unwrap(),
        );
        assert!(wa == wb, "{what}: tensor {name} differs after resume");
    }
    for k in keys {
        assert_eq!(
            fa.metadata.get(*k),
            fb.metadata.get(*k),
            "{what}: metadata {k}"
        );
    }
}

/// Every metrics row equal (all but perf/*, bit-equal f64 from the JSON), as many rows.
fn assert_same_rows(what: &str, whole: &Path, split: &Path) -> usize {
    let (rw, rs) = (
        read_jsonl(&whole.join("metrics.jsonl")).unwrap(),
        read_jsonl(&split.join("metrics.jsonl")).unwrap(),
    );
    assert_eq!(rw.len(), rs.len(), "{what}: metrics rows");
    for (w, s) in rw.iter().zip(&rs) {
        assert_eq!(w.len(), s.len(), "{what}: columns");
        for (k, v) in w {
            if !k.starts_with("perf/") {
                assert_eq!(
                    Some(v),
                    s.get(k),
                    "{what}: update {}: {k} differs",
                    w["updates"]
                );
            }
        }
    }
    rw.len()
}

/// DDPG resumes exactly on the CPU backend: a run stopped three times (in the warm-up by
/// `total_env_steps`, at updates 20 and 31 by Ctrl-C's path, none a log or checkpoint boundary)
/// and resumed each time writes the metrics rows of an uninterrupted run (timings aside), ends
/// with the same checkpoint tensors and counters, and the same replay file. With
/// `tensor_norms`, the per-tensor gradient norms' sums are carried through the stops too.
fn ddpg_resume_equals_an_uninterrupted_run(config: &str, tag: &str, tensor_norms: bool) {
    let be = CpuBackend::new();
    let cfg = ddpg_resume_config(config, tag);
    if tensor_norms {
        let mut c = RunConfig::from_file(&cfg).unwrap();
        c.train.log_tensor_grad_norms = true;
        std::fs::write(&cfg, c.to_toml()).unwrap();
    }
    let total = ddpg_at(40);
    let (whole, split) = (tmp(&format!("{tag}-whole")), tmp(&format!("{tag}-split")));
    let t0 = std::time::Instant::now();
    train(&be, &ddpg_args(&cfg, &whole, total, None, false)).unwrap();
    let t_whole = t0.elapsed().as_secs_f64();
    let t0 = std::time::Instant::now();
    train(&be, &ddpg_args(&cfg, &split, 16 * 10, None, false)).unwrap();
    assert_eq!(run_state(&split)["updates"], 0, "stopped in the warm-up");
    for stop in [ddpg_at(20), ddpg_at(31)] {
        train(&be, &ddpg_args(&cfg, &split, total, Some(stop), true)).unwrap();
        assert_eq!(run_state(&split)["env_steps"], stop);
    }
    train(&be, &ddpg_args(&cfg, &split, total, None, true)).unwrap();
    println!(
        "{tag}: uninterrupted {t_whole:.1} s, in four pieces {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(assert_same_rows(tag, &whole, &split), 13);
    let last = read_jsonl(&whole.join("metrics.jsonl")).unwrap().remove(12);
    assert_eq!(
        last.keys().any(|k| k.starts_with("grads/")),
        tensor_norms,
        "{tag}: grads/* keys"
    );
    assert_eq!(run_state(&split), run_state(&whole));
    assert_eq!(run_state(&whole)["updates"], 40);
    assert_same_file(
        &format!("{tag} checkpoint"),
        &checkpoint_path(&whole),
        &checkpoint_path(&split),
        &["state"],
    );
    assert_same_file(
        &format!("{tag} replay file"),
        &replay_path(&whole),
        &replay_path(&split),
        &["stamp", "loop"],
    );
    for d in [&whole, &split] {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_file(&cfg);
}

/// `log_tensor_grad_norms` turned on at a DDPG resume (mid log interval): the first row after it
/// has no sums for its updates before the resume, so it logs them missing (null), not low; the
/// next row logs them; the CSV's header grows the new columns and every line keeps its width.
#[test]
fn tensor_grad_norms_turned_on_at_a_resume() {
    let be = CpuBackend::new();
    let cfg = ddpg_resume_config("configs/smoke/coop_nav.toml", "tn-on-at-resume");
    let run = tmp("tn-on-at-resume");
    // Rows every 3 updates: update 20 is mid-interval, the next rows are 21 and 24.
    train(
        &be,
        &ddpg_args(&cfg, &run, ddpg_at(25), Some(ddpg_at(20)), false),
    )
    .unwrap();
    let saved = run.join("config.toml");
    let mut c = RunConfig::from_file(&saved).unwrap();
    c.train.log_tensor_grad_norms = true;
    std::fs::write(&saved, c.to_toml()).unwrap();
    train(&be, &ddpg_args(&cfg, &run, ddpg_at(25), None, true)).unwrap();
    let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
    let at = |u: f64| {
        rows.iter()
            .find(|r| r["updates"].as_f64() == Some(u))
            .unwrap()
    };
    assert!(!at(18.0).keys().any(|k| k.starts_with("grads/")));
    let (first, next) = (at(21.0), at(24.0));
    let keys = grads_keys(first);
    assert!(keys.iter().all(|k| first[*k].is_null()), "{first:?}");
    assert!(
        keys.iter()
            .all(|k| next[*k].as_f64().is_some_and(|v| v >= 0.0)),
        "{next:?}"
    );
    assert!(keys.iter().any(|k| next[*k].as_f64() > Some(0.0)));
    let csv = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let widths: Vec<usize> = csv.lines().map(|l| l.split(',').count()).collect();
    assert!(widths.iter().all(|w| *w == widths[0]), "{widths:?}");
    assert!(csv
        .lines()
        .next()
        .unwrap()
        .contains("grads/critic.head.0.weight"));
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn ddpg_resume_equals_an_uninterrupted_run_coop_nav() {
    ddpg_resume_equals_an_uninterrupted_run("configs/smoke/coop_nav.toml", "ddpg-exact-cn", false);
}

#[test]
fn ddpg_resume_equals_an_uninterrupted_run_predator_prey() {
    ddpg_resume_equals_an_uninterrupted_run(
        "configs/smoke/predator_prey.toml",
        "ddpg-exact-pp",
        true,
    );
}

/// Without its replay file a DDPG run still resumes, refilling the replay (the warm-up's 15
/// steps without an update come again) from new episodes; with a replay file of other
/// counters than the checkpoint it refuses, naming the file and the fix; with
/// `save_replay = false` it writes none and removes a stale one.
#[test]
fn ddpg_resume_without_its_replay_file_refills_or_refuses() {
    let be = CpuBackend::new();
    let cfg = ddpg_resume_config("configs/smoke/coop_nav.toml", "ddpg-refill");
    let run = tmp("ddpg-refill");
    train(&be, &ddpg_args(&cfg, &run, ddpg_at(20), None, false)).unwrap();
    let old = std::fs::read(replay_path(&run)).unwrap();
    train(&be, &ddpg_args(&cfg, &run, ddpg_at(31), None, true)).unwrap();
    // A crash between the replay file and the checkpoint: the file is one save older. And a
    // row past the checkpoint (as a run killed between checkpoints leaves), which the refused
    // resume must keep and the next one drop.
    std::fs::write(replay_path(&run), &old).unwrap();
    let jsonl = run.join("metrics.jsonl");
    let late = "{\"global_step\":1e12}\n";
    // The metrics with the late row appended, as written.
    let add_late = || {
        let m = std::fs::read_to_string(&jsonl).unwrap() + late;
        std::fs::write(&jsonl, &m).unwrap();
        m
    };
    let m = add_late();
    let err = format!(
        "{:#}",
        train(&be, &ddpg_args(&cfg, &run, ddpg_at(60), None, true)).unwrap_err()
    );
    assert!(
        err.contains("replay.safetensors")
            && err.contains("update 20")
            && err.contains("update 31")
            && err.contains("Delete"),
        "{err}"
    );
    assert_eq!(run_state(&run)["updates"], 31, "nothing was overwritten");
    assert_eq!(
        std::fs::read_to_string(&jsonl).unwrap(),
        m,
        "the refused resume left the metrics as they were"
    );
    std::fs::remove_file(replay_path(&run)).unwrap();
    train(&be, &ddpg_args(&cfg, &run, ddpg_at(60), None, true)).unwrap();
    assert!(
        !std::fs::read_to_string(&jsonl).unwrap().contains(late),
        "the resume that ran dropped the row past its checkpoint"
    );
    let s = run_state(&run);
    assert_eq!(s["env_steps"], ddpg_at(60));
    assert_eq!(s["updates"], 60 - 15, "the replay refilled from empty");
    let f = StateFile::open(&replay_path(&run)).unwrap();
    assert!(f.meta("stamp").unwrap().contains("\"updates\":45"));
    // save_replay = false (set in the run's config): no file, a stale one removed.
    let rc = run.join("config.toml");
    let mut c = RunConfig::from_file(&rc).unwrap();
    assert!(c.train.save_replay, "the default");
    c.train.save_replay = false;
    std::fs::write(&rc, c.to_toml()).unwrap();
    train(&be, &ddpg_args(&cfg, &run, ddpg_at(80), None, true)).unwrap();
    assert_eq!(run_state(&run)["updates"], 80 - 30, "refilled again");
    assert!(
        !replay_path(&run).exists(),
        "the stale replay file is removed"
    );
    // A resume with nothing left to do (its checkpoint already at the total) writes no row and
    // no checkpoint, and still drops a row past that checkpoint.
    add_late();
    train(&be, &ddpg_args(&cfg, &run, ddpg_at(80), None, true)).unwrap();
    assert_eq!(run_state(&run)["updates"], 80 - 30, "nothing trained");
    assert!(
        !std::fs::read_to_string(&jsonl).unwrap().contains(late),
        "the idle resume dropped the row past its checkpoint"
    );
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_file(&cfg);
}

/// A DDPG run on the GPU stops and resumes: its counters continue, and (the device kernels
/// being deterministic) it writes the uninterrupted GPU run's metrics and checkpoint.
#[test]
fn ddpg_resume_on_the_gpu_continues() {
    let Some(g) = common::gpu("ddpg_resume_on_the_gpu_continues") else {
        return;
    };
    let be = GpuBackend::new(g);
    let cfg = ddpg_resume_config("configs/smoke/coop_nav.toml", "ddpg-gpu");
    let total = ddpg_at(12);
    let (whole, split) = (tmp("ddpg-gpu-whole"), tmp("ddpg-gpu-split"));
    train(&be, &ddpg_args(&cfg, &whole, total, None, false)).unwrap();
    train(&be, &ddpg_args(&cfg, &split, ddpg_at(5), None, false)).unwrap();
    assert_eq!(run_state(&split)["updates"], 5);
    train(&be, &ddpg_args(&cfg, &split, total, None, true)).unwrap();
    assert_eq!(run_state(&split), run_state(&whole));
    assert_eq!(run_state(&split)["updates"], 12);
    assert_eq!(assert_same_rows("gpu", &whole, &split), 4);
    assert_same_file(
        "gpu checkpoint",
        &checkpoint_path(&whole),
        &checkpoint_path(&split),
        &["state"],
    );
    for d in [&whole, &split] {
        let _ = std::fs::remove_dir_all(d);
    }
    let _ = std::fs::remove_file(&cfg);
}

/// Ctrl-C (SIGINT) during `ac2c-gpu train`: the run stops after the current update, writes a
/// final checkpoint and a replay file that belongs to it, exits 0 and says how to continue.
/// Resumed without the replay file it warns that the resume is not exact, and continues.
#[cfg(unix)]
#[test]
fn ctrl_c_stops_train_with_a_final_checkpoint() {
    use std::process::{Command, Stdio};
    let cfg = ddpg_resume_config("configs/smoke/coop_nav.toml", "ctrl-c");
    let run = tmp("ctrl-c");
    let bin = env!("CARGO_BIN_EXE_ac2c-gpu");
    let child = Command::new(bin)
        .args([
            "train",
            "--device",
            "cpu",
            "--quiet",
            "--total-env-steps",
            "100000000",
        ])
        .arg("--config")
        .arg(&cfg)
        .arg("--out")
        .arg(&run)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The first periodic checkpoint (update 7) says training is under way.
    let out = common::interrupt_when(child, || checkpoint_path(&run).exists(), 300);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{}\n{stderr}", out.status);
    assert!(stderr.contains("interrupted"), "{stderr}");
    assert!(stdout.contains("train --resume --out"), "{stdout}");
    let s = run_state(&run);
    let steps = s["env_steps"].as_u64().unwrap();
    assert!(
        steps < 100_000_000 && s["updates"].as_u64().unwrap() >= 7,
        "{s}"
    );
    let state: ac2c_gpu::train::RunState = serde_json::from_value(s).unwrap();
    use ac2c_gpu::train::ddpg::{replay_status, ReplayStatus};
    let rc = RunConfig::from_file(&run.join("config.toml")).unwrap();
    assert_eq!(
        replay_status(&run, &rc, state).unwrap(),
        ReplayStatus::Matches
    );
    std::fs::remove_file(replay_path(&run)).unwrap();
    let out = Command::new(bin)
        .args(["train", "--resume", "--device", "cpu", "--quiet"])
        .args(["--total-env-steps", &(steps + 32).to_string()])
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("without its replay buffer") && stderr.contains("not exactly"),
        "{stderr}"
    );
    assert_eq!(run_state(&run)["env_steps"], steps + 32);
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_file(&cfg);
}

/// The arrival-rate curriculum drives the env: with `p_arrive_start = 0` held for two
/// iterations no car ever enters (no reward, no collision, every episode a success), then the
/// env's own rate takes over (cars, time penalties); `charts/p_arrive` logs the schedule. On the
/// CPU backend and, where there is one, the GPU.
fn check_curriculum<B: ac2c_gpu::env::batch::EnvBackend>(be: &B, name: &str) {
    let per_iter = 64 * 12;
    let text = std::fs::read_to_string(repo("configs/smoke/tj_medium.toml"))
        .unwrap()
        .replace("log_every = 20", "log_every = 1")
        + &format!(
            "p_arrive_start = 0.0\ncurriculum_start = {0}\ncurriculum_end = {0}\n",
            2 * per_iter - 1
        );
    let run = tmp(name);
    let cfg = run.with_extension("toml");
    std::fs::write(&cfg, text).unwrap();
    let a = TrainArgs {
        config: cfg.clone(),
        out: Some(run.clone()),
        total_env_steps: Some(4 * per_iter as u64),
        ..Default::default()
    };
    train(be, &a).unwrap();
    let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
    assert_eq!(rows.len(), 4);
    let f = |r: &Row, k: &str| r[k].as_f64().unwrap();
    for r in &rows[..2] {
        assert_eq!(f(r, "charts/p_arrive"), 0.0);
        assert_eq!(f(r, "charts/episode_reward"), 0.0, "no car, no reward");
        assert_eq!(f(r, "charts/collisions_per_episode"), 0.0);
        assert_eq!(f(r, "charts/success_rate"), 1.0);
    }
    for r in &rows[2..] {
        assert!((f(r, "charts/p_arrive") - 0.2).abs() < 1e-7, "{r:?}");
        assert!(f(r, "charts/episode_reward") < 0.0, "cars pay time: {r:?}");
    }
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn tj_curriculum_sets_the_arrival_rate() {
    check_curriculum(&CpuBackend::new(), "curriculum-cpu");
    if let Some(g) = common::gpu("tj_curriculum_sets_the_arrival_rate") {
        check_curriculum(&GpuBackend::new(g), "curriculum-gpu");
    }
}

/// `[train] gate_open_until` holds AC2C's round two open for every agent (opening rate exactly 1)
/// while the controller keeps learning (a controller loss is logged), then hands over to the
/// learned gate. The threshold 0.99 shuts the untrained controller's gate (p ≈ 0.5), so the
/// hand-over shows. REINFORCE (TJ) and DDPG (CN).
#[test]
fn gate_open_until_holds_round_two_open_then_hands_over() {
    let be = CpuBackend::new();
    for (config, threshold, until, total) in [
        (
            "configs/smoke/tj_medium.toml",
            "threshold = 0.1",
            2 * 64 * 12,
            4 * 64 * 12,
        ),
        (
            "configs/smoke/coop_nav.toml",
            "threshold = 0.3",
            16 * 20,
            16 * 26,
        ),
    ] {
        let text = std::fs::read_to_string(repo(config))
            .unwrap()
            .replace("log_every = 50", "log_every = 1")
            .replace("log_every = 20", "log_every = 1")
            .replace(threshold, "threshold = 0.99")
            + &format!("gate_open_until = {until}\n");
        let name = format!("gate-open-until-{}", config.len());
        let cfg = tmp(&format!("{name}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let run = tmp(&name);
        train(&be, &args(cfg.to_str().unwrap(), &run, Some(total))).unwrap();
        let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
        let f = |r: &Row, k: &str| r[k].as_f64().unwrap();
        let (mut held, mut learned, mut g0) = (0, 0, 0.0);
        for r in &rows {
            let (g, open) = (f(r, "global_step"), f(r, "comm/opening_rate"));
            if g <= until as f64 {
                assert_eq!(open, 1.0, "{config}: held open up to {until}: {r:?}");
                assert!(
                    f(r, "losses/controller") > 0.0,
                    "{config}: it learns: {r:?}"
                );
                held += 1;
            } else if g0 >= until as f64 {
                assert!(open < 0.5, "{config}: the learned gate at T = 0.99: {r:?}");
                learned += 1;
            }
            g0 = g;
        }
        assert!(
            held >= 1 && learned >= 1,
            "{config}: {held} held, {learned} learned rows"
        );
        let _ = std::fs::remove_dir_all(&run);
        let _ = std::fs::remove_file(&cfg);
    }
}

/// The checkpoint at `path` with the actor's controller output bias set to `bias` (p ≈ 0 or 1).
fn with_controller_bias(path: &std::path::Path, bias: f32) -> Checkpoint {
    let mut ck = Checkpoint::read(path).unwrap();
    let t = ck
        .tensors
        .iter_mut()
        .find(|t| t.0 == "actor.controller.1.bias")
        .expect("the controller's output bias");
    t.2.iter_mut().for_each(|b| *b = bias);
    ck
}

/// `bench rollout --policy RUN` measures with the run's actor weights: a checkpoint whose
/// controller bias is pushed to −100 (p ≈ 0) never opens round two, +100 always does, and
/// random weights (no run) open it everywhere on this config.
#[test]
fn bench_rollout_uses_the_runs_weights() {
    use ac2c_gpu::train::bench::rollout;
    let be = CpuBackend::new();
    let run = tmp("bench-policy");
    train(&be, &args("configs/smoke/coop_nav.toml", &run, Some(0))).unwrap();
    let cfg = RunConfig::from_file(&run.join("config.toml")).unwrap();
    let random = rollout(&be, &cfg, 8, 4, None).unwrap();
    assert_eq!(random.opening_rate, 1.0);
    let ck_path = checkpoint_path(&run);
    for (bias, want) in [(-100.0f32, 0.0), (100.0, 1.0)] {
        let ck = with_controller_bias(&ck_path, bias);
        let r = rollout(&be, &cfg, 8, 4, Some((&run, &ck))).unwrap();
        assert_eq!(r.opening_rate, want, "controller bias {bias}");
    }
    let _ = std::fs::remove_dir_all(&run);
}

/// DDPG's plan is what a run does: the updates `ddpg_plan` counts are the ones the run's
/// checkpoint records, for a smoke CN run with two updates per step (set directly, and as
/// replay_ratio 8 at 16 envs and batch 64), a warm-up and a length that are not multiples of
/// its 16 envs, and for one whose warm-up exceeds the replay (no update, and a warning that says
/// why). The shipped CN config (replay_ratio 4) makes about the same updates at its 64 envs and
/// at `--envs 4096` and warns at neither; with one update per step of all envs instead, 4096
/// envs make 489 updates and 2 target updates, and it warns.
#[test]
fn ddpg_plan_counts_a_runs_updates_and_warns_of_still_targets() {
    use ac2c_gpu::train::ddpg::target_warning;
    let be = CpuBackend::new();
    let base = std::fs::read_to_string(repo("configs/smoke/coop_nav.toml")).unwrap();
    for (tag, extra, steps, want) in [
        (
            "plan",
            "updates_per_step = 2\nwarmup_transitions = 250",
            1000,
            2 * (63 - 15),
        ),
        (
            "plan-ratio",
            "replay_ratio = 8.0\nwarmup_transitions = 250",
            1000,
            2 * (63 - 15),
        ),
        ("plan-never", "warmup_transitions = 30000", 400, 0),
    ] {
        let text = base
            .replace("warmup_transitions = 256\n", "")
            .replace("[train]", &format!("[train]\n{extra}"));
        let (run, cfg) = train_config_text(&be, tag, &text, steps);
        let resolved = RunConfig::from_file(&run.join("config.toml")).unwrap();
        let plan = resolved.ddpg_plan();
        assert_eq!(plan.updates, want, "{tag}: ddpg_plan");
        assert_eq!(run_state(&run)["updates"], want, "{tag}: the run");
        let warned = target_warning(&resolved);
        if want == 0 {
            let w = warned.expect("a warning for a warm-up the replay cannot hold");
            assert!(
                w.contains("never updates") && w.contains("replay_size"),
                "{w}"
            );
        }
        let _ = std::fs::remove_dir_all(&run);
        let _ = std::fs::remove_file(&cfg);
    }

    let mut cn = RunConfig::from_file(&repo("configs/coop_nav.toml")).unwrap();
    assert_eq!(cn.train.replay_ratio, 4.0);
    assert_eq!(target_warning(&cn), None, "64 envs");
    let at64 = cn.ddpg_plan().updates;
    assert_eq!(
        at64,
        31_250 - 15,
        "one update per step of 64 envs after the warm-up"
    );
    cn.train.envs = 4096;
    assert_eq!(target_warning(&cn), None, "4096 envs");
    let plan = cn.ddpg_plan();
    assert_eq!(plan.updates, 489 * 64, "64 updates per step of 4096 envs");
    assert_eq!(plan.target_updates, 489 * 64 / 200);
    cn.train.replay_ratio = 0.0;
    let plan = cn.ddpg_plan();
    assert_eq!((plan.updates, plan.target_updates), (489, 2));
    let w = target_warning(&cn).expect("a warning at 4096 envs, one update per step");
    assert!(
        w.contains("489 updates") && w.contains("replay_ratio"),
        "{w}"
    );
    // Both keys set is an error that names them.
    cn.train.replay_ratio = 4.0;
    cn.train.updates_per_step = 2;
    let e = format!("{:#}", cn.validate().unwrap_err());
    assert!(
        e.contains("replay_ratio") && e.contains("updates_per_step"),
        "{e}"
    );
}

/// REINFORCE's plan and its warning: the shipped TJ medium config makes 1 303 iterations of its
/// 20 M env-steps at its 256 envs (one Adam step each, its `update_envs` being its envs) and 82
/// at `--envs 4096`, which take 1 312 steps (16 groups each; no warning); without `update_envs`
/// those 82 iterations are 82 steps, which warns; a group size that does not divide E takes the
/// largest divisor below it, and passes multiply the steps.
#[test]
fn reinforce_plan_counts_its_steps_and_warns_of_few() {
    use ac2c_gpu::train::reinforce::step_warning;
    let mut tj = RunConfig::from_file(&repo("configs/tj_medium.toml")).unwrap();
    assert_eq!((tj.train.update_envs, tj.train.envs), (256, 256));
    assert_eq!(tj.reinforce_plan(), (1303, 1303));
    assert_eq!(step_warning(&tj), None);
    tj.train.envs = 4096;
    assert_eq!(tj.reinforce_plan(), (82, 82 * 16));
    assert_eq!(step_warning(&tj), None);
    tj.train.update_envs = 0;
    assert_eq!(tj.reinforce_plan(), (82, 82));
    let w = step_warning(&tj).expect("a warning at 4096 envs in one group");
    assert!(
        w.contains("82 iterations")
            && w.contains("82 Adam steps")
            && w.contains("--total-env-steps"),
        "{w}"
    );
    tj.train.update_epochs = 3;
    assert_eq!(tj.reinforce_plan(), (82, 82 * 3), "a step per pass");
    assert_eq!(step_warning(&tj), None);
    tj.train.update_epochs = 1;
    tj.train.update_envs = 300;
    assert_eq!(
        tj.reinforce_plan(),
        (82, 82 * 16),
        "groups of 256, 4096's divisor below 300"
    );
    tj.train.total_env_steps = 0;
    tj.train.update_envs = 0;
    assert_eq!(step_warning(&tj), None, "a run that trains nothing");
}

/// REINFORCE's first update is the same whatever the minibatch of envs (the activations are
/// recomputed per minibatch and the gradients summed: equal to f32 rounding), `bptt_window` = T
/// is the whole episode (bit for bit), and a shorter window changes the gradient (it cuts the
/// paths through the carried state, here for AC2C and for TarMAC, whose carried state is the
/// post-message c2).
#[test]
fn reinforce_gradient_does_not_depend_on_the_minibatch_and_the_window_cuts_it() {
    let be = CpuBackend::new();
    let base = std::fs::read_to_string(repo("configs/smoke/tj_medium.toml"))
        .unwrap()
        .replace("log_every = 20", "log_every = 1");
    let first_row = |name: &str, method: &str, mb: usize, w: usize| -> Row {
        let text = base
            .replace(
                "minibatch_envs = 64",
                &format!("minibatch_envs = {mb}\nbptt_window = {w}"),
            )
            .replace("[model]", &format!("[model]\nmethod = \"{method}\""));
        let (run, cfg) = train_config_text(&be, name, &text, 64 * 12);
        let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
        let _ = std::fs::remove_dir_all(&run);
        let _ = std::fs::remove_file(&cfg);
        assert_eq!(rows.len(), 1, "{name}: one update, one row");
        rows.into_iter().next().unwrap()
    };
    let get = |r: &Row, k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k}: {:?}", r[k]));
    for method in ["ac2c", "tarmac"] {
        let whole = first_row(&format!("mbw-{method}-64-0"), method, 64, 0);
        let small = first_row(&format!("mbw-{method}-8-0"), method, 8, 0);
        let window_t = first_row(&format!("mbw-{method}-64-12"), method, 64, 12);
        let cut = first_row(&format!("mbw-{method}-64-3"), method, 64, 3);
        for k in REINFORCE_LOSSES {
            let what = format!("{method} {k}: minibatch 64 against 8");
            assert_rounding_close(get(&whole, k), get(&small, k), &what);
            assert_eq!(
                whole[k], window_t[k],
                "{method} {k}: bptt_window = T against 0"
            );
        }
        // The loss is the forward's, which the window leaves alone (summed in another order:
        // equal to rounding); the gradient is not.
        let (a, c) = (get(&whole, "losses/actor"), get(&cut, "losses/actor"));
        assert!(
            (a - c).abs() <= 1e-6 * a.abs(),
            "{method}: loss {a} against {c}"
        );
        let (a, c) = (
            get(&whole, "losses/actor_grad_norm"),
            get(&cut, "losses/actor_grad_norm"),
        );
        eprintln!("{method}: gradient norm, whole episode {a}, bptt_window = 3 {c}");
        assert!(
            (a - c).abs() > 1e-4 * a,
            "{method}: bptt_window = 3 gives the whole episode's gradient norm ({a} against {c})"
        );
    }
}

/// `iters` logged iterations of `configs/smoke/tj_medium.toml` at `envs` envs and `lr_actor =
/// lr`, a metrics row per iteration, its `minibatch_envs = 64` line replaced by `train_keys`:
/// the run folder and its rows.
fn tj_smoke_run(
    be: &CpuBackend,
    name: &str,
    envs: usize,
    train_keys: &str,
    lr: f64,
    iters: u64,
) -> (PathBuf, Vec<Row>) {
    let smoke = std::fs::read_to_string(repo("configs/smoke/tj_medium.toml")).unwrap();
    for line in [
        "log_every = 20",
        "\nenvs = 64\n",
        "minibatch_envs = 64",
        "lr_actor = 3e-3",
    ] {
        assert!(
            smoke.contains(line),
            "the smoke config has `{}`",
            line.trim()
        );
    }
    let text = smoke
        .replace("log_every = 20", "log_every = 1")
        .replace("\nenvs = 64\n", &format!("\nenvs = {envs}\n"))
        .replace("minibatch_envs = 64", train_keys)
        .replace("lr_actor = 3e-3", &format!("lr_actor = {lr:e}"));
    let (run, cfg) = train_config_text(be, name, &text, iters * envs as u64 * 12);
    let _ = std::fs::remove_file(&cfg);
    let rows = read_jsonl(&run.join("metrics.jsonl")).unwrap();
    assert_eq!(rows.len() as u64, iters, "{name}: a row per iteration");
    (run, rows)
}

/// `update_envs` splits an iteration's envs into groups, one Adam step each. 0, E and more than E
/// are one group: bit for bit the default. E/2 makes two steps per iteration (the checkpoint's
/// Adam counter), and with the parameters held (lr 1e-30, below every parameter's rounding, so
/// both groups see the same policy) it
/// logs the losses of the whole batch (each group's mean over its slot-steps, averaged over the
/// groups: equal to rounding) and, as the gradient norm, the mean of the two halves' norms: at
/// least the norm of their mean (the single group's, n) and at most n + n1, n1 the first half's
/// own norm, from a run of only those envs (a group's gradient is the mean over its own rows;
/// scaled over all E it would be half as large).
#[test]
fn reinforce_update_envs_takes_a_step_per_group() {
    let be = CpuBackend::new();
    let iters = 3u64;
    let run_mb = |name: &str, envs: usize, groups: usize, lr: f64, mb: usize| {
        let keys = format!("minibatch_envs = {mb}\nupdate_envs = {groups}");
        tj_smoke_run(&be, name, envs, &keys, lr, iters)
    };
    let run = |name: &str, envs: usize, groups: usize, lr: f64| run_mb(name, envs, groups, lr, 64);
    let (whole, _) = run("ue-0", 8, 0, 3e-3);
    assert_eq!(run_state(&whole)["actor_t"], iters);
    for g in [8, 20] {
        let (r, _) = run(&format!("ue-{g}"), 8, g, 3e-3);
        let what = format!("update_envs = {g}");
        assert_same_file(
            &what,
            &checkpoint_path(&whole),
            &checkpoint_path(&r),
            &["state"],
        );
        assert_same_rows(&what, &whole, &r);
        let _ = std::fs::remove_dir_all(&r);
    }
    // 3 is no divisor of 8: groups of 2, four steps per iteration.
    for (g, per_iter) in [(4, 2), (3, 4)] {
        let (r, _) = run(&format!("ue-{g}"), 8, g, 3e-3);
        assert_eq!(
            run_state(&r)["actor_t"],
            iters * per_iter,
            "update_envs = {g}"
        );
        assert_eq!(
            run_state(&r)["updates"],
            iters,
            "iterations still count as updates"
        );
        let resolved = RunConfig::from_file(&r.join("config.toml")).unwrap();
        assert_eq!(
            resolved.reinforce_plan(),
            (iters, iters * per_iter),
            "update_envs = {g}: the plan is the run"
        );
        let (a, b) = (
            Checkpoint::read(&checkpoint_path(&whole)).unwrap(),
            Checkpoint::read(&checkpoint_path(&r)).unwrap(),
        );
        let enc = |c: &Checkpoint| {
            let t = c.tensors.iter().find(|t| t.0 == "actor.encoder.weight");
            t.expect("the encoder's weight").2.clone()
        };
        assert!(enc(&a) != enc(&b), "update_envs = {g} trains otherwise");
        let _ = std::fs::remove_dir_all(&r);
    }
    let _ = std::fs::remove_dir_all(&whole);
    // Minibatches inside a group (2 of 2 envs per group of 4) sum to the group's gradient: the
    // first iteration's row equals the one-minibatch group's to rounding.
    let get = |r: &Row, k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k}: {:?}", r[k]));
    let (g4, g4_rows) = run("ue-4-mb4", 8, 4, 3e-3);
    let (g4mb2, g4mb2_rows) = run_mb("ue-4-mb2", 8, 4, 3e-3, 2);
    for k in REINFORCE_LOSSES {
        let what = format!("{k}: minibatches of 4 against 2");
        assert_rounding_close(get(&g4_rows[0], k), get(&g4mb2_rows[0], k), &what);
    }
    for r in [g4, g4mb2] {
        let _ = std::fs::remove_dir_all(&r);
    }
    // The parameters held (lr must be > 0): two groups of 4 against one of 8 and against the
    // first 4 envs alone (envs 0..4 of the 8 roll out as a run of 4 does: each env's episodes
    // come from its own index, each row's action draws from its own row).
    let (one, one_rows) = run("ue-lr0-one", 8, 0, 1e-30);
    let (two, two_rows) = run("ue-lr0-two", 8, 4, 1e-30);
    let (half, half_rows) = run("ue-lr0-half", 4, 0, 1e-30);
    for ((o, t), h) in one_rows.iter().zip(&two_rows).zip(&half_rows) {
        for k in ["losses/actor", "losses/controller", "losses/entropy"] {
            assert_rounding_close(get(o, k), get(t, k), &format!("{k}: one group against two"));
        }
        let k = "losses/actor_grad_norm";
        let (n, mean2, n1) = (get(o, k), get(t, k), get(h, k));
        assert!(
            mean2 >= n * (1.0 - 1e-5) && mean2 <= (n + n1) * (1.0 + 1e-5),
            "gradient norms: one group {n}, mean of two {mean2}, first half alone {n1}"
        );
    }
    for r in [one, two, half] {
        let _ = std::fs::remove_dir_all(&r);
    }
}

/// PPO's clipped surrogate (`pg_clip`) and passes (`update_epochs`): one group's one pass at
/// ρ = 1 trains exactly as plain REINFORCE; held parameters keep every ratio at 1 over groups
/// and passes, so nothing is clipped and the losses are the single pass's; a run whose later
/// groups and passes move the policy clips some rows; the Adam counter and the plan count the
/// passes.
#[test]
fn reinforce_pg_clip_is_reinforce_on_policy_and_clips_stale_passes() {
    let be = CpuBackend::new();
    let iters = 3u64;
    let run = |name: &str, keys: &str, lr: f64| {
        let keys = format!("minibatch_envs = 64\n{keys}");
        tj_smoke_run(&be, name, 8, &keys, lr, iters)
    };
    let get = |r: &Row, k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k}: {:?}", r[k]));
    let clip_fraction = |rows: &[Row]| -> Vec<f64> {
        rows.iter()
            .map(|r| get(r, "losses/clip_fraction"))
            .collect()
    };

    // On policy: the parameters are plain REINFORCE's bit for bit (the surrogate's gradient at
    // ρ = 1 is pg's), the rows too apart from the policy loss's value (−A against −A·log π).
    let (plain, plain_rows) = run("ppo-plain", "", 3e-3);
    let (on, on_rows) = run("ppo-on-policy", "pg_clip = 0.2", 3e-3);
    assert_same_file(
        "pg_clip = 0.2, one group, one pass",
        &checkpoint_path(&plain),
        &checkpoint_path(&on),
        &["state"],
    );
    assert_eq!(clip_fraction(&on_rows), vec![0.0; iters as usize]);
    for (p, o) in plain_rows.iter().zip(&on_rows) {
        for (k, v) in p {
            if !k.starts_with("perf/") && k != "losses/actor" {
                assert_eq!(Some(v), o.get(k), "{k}: plain against pg_clip on policy");
            }
        }
        assert!(
            !p.contains_key("losses/clip_fraction"),
            "plain REINFORCE logs no clip"
        );
        assert_ne!(
            p["losses/actor"], o["losses/actor"],
            "the surrogate's value"
        );
    }

    // Parameters held (lr 1e-30): two groups × three passes see ratio 1 everywhere.
    let (held1, held1_rows) = run("ppo-held-one", "pg_clip = 0.2", 1e-30);
    let (held, held_rows) = run(
        "ppo-held-passes",
        "pg_clip = 0.2\nupdate_envs = 4\nupdate_epochs = 3",
        1e-30,
    );
    assert_eq!(clip_fraction(&held_rows), vec![0.0; iters as usize]);
    assert_eq!(
        run_state(&held)["actor_t"],
        iters * 2 * 3,
        "an Adam step per group and pass"
    );
    assert_eq!(
        run_state(&held)["updates"],
        iters,
        "iterations still count as updates"
    );
    let resolved = RunConfig::from_file(&held.join("config.toml")).unwrap();
    assert_eq!(
        resolved.reinforce_plan(),
        (iters, iters * 6),
        "the plan is the run"
    );
    for (o, h) in held1_rows.iter().zip(&held_rows) {
        for k in ["losses/actor", "losses/controller", "losses/entropy"] {
            assert_rounding_close(get(o, k), get(h, k), &format!("{k}: one pass against six"));
        }
    }

    // Moving the policy between groups and passes (a large lr, eight groups, four passes)
    // takes rows out of the clip, at a wide clip and a tight one (the two runs then differ, so
    // their fractions are not ordered).
    let stale = "update_envs = 1\nupdate_epochs = 4";
    let (wide, wide_rows) = run("ppo-stale-wide", &format!("pg_clip = 0.2\n{stale}"), 3e-2);
    let (tight, tight_rows) = run("ppo-stale-tight", &format!("pg_clip = 0.02\n{stale}"), 3e-2);
    for (eps, rows) in [(0.2, &wide_rows), (0.02, &tight_rows)] {
        let f = clip_fraction(rows);
        assert!(
            f.iter().any(|&v| v > 0.0) && f.iter().all(|&v| (0.0..1.0).contains(&v)),
            "ε {eps}: clip fractions {f:?}"
        );
    }
    for r in [plain, on, held1, held, wide, tight] {
        let _ = std::fs::remove_dir_all(&r);
    }
}

/// `bench rollout` acts as `eval` does for every method: the gate and the protocol's cost follow
/// the method (no communication: nothing sent; one round: round two shut; the baselines and the
/// ablation without a controller: round two for every row).
#[test]
fn bench_rollout_acts_with_each_methods_protocol() {
    use ac2c_gpu::train::bench::rollout;
    let be = CpuBackend::new();
    let bench = |m: &str| {
        let path = with_method("configs/smoke/coop_nav.toml", m, "bench-methods");
        let cfg = RunConfig::from_file(Path::new(&path)).unwrap();
        let _ = std::fs::remove_file(&path);
        assert_eq!(cfg.model.method.name(), m);
        rollout(&be, &cfg, 8, 3, None).unwrap()
    };
    let one = bench("ac2c_one_round");
    assert_eq!(one.opening_rate, 0.0);
    assert!(one.comm_overhead_1e5_bits > 0.0);
    let none = bench("no_comm");
    assert_eq!((none.opening_rate, none.comm_overhead_1e5_bits), (0.0, 0.0));
    for m in [
        "tarmac",
        "sarnet",
        "dicg",
        "dgn",
        "ac2c_gnn",
        "ac2c_no_controller",
    ] {
        let r = bench(m);
        assert_eq!(r.opening_rate, 1.0, "{m}");
        assert!(
            r.comm_overhead_1e5_bits > one.comm_overhead_1e5_bits,
            "{m}: {r:?}"
        );
    }
}

/// The benches count the GPU path's traffic: an acting step (env and actor) reads nothing back
/// to the host, and a training step nothing besides the metrics row (one per `bench update`
/// window: the bytes per window stay the same for 2 updates and 6); the CPU reports no counts.
#[test]
fn bench_counts_the_gpu_paths_dispatches_and_read_back() {
    use ac2c_gpu::train::bench::{rollout, update};
    let cfg = RunConfig::from_file(&repo("configs/smoke/coop_nav.toml")).unwrap();
    let cpu = CpuBackend::new();
    let r = rollout(&cpu, &cfg, 8, 3, None).unwrap();
    assert_eq!(
        (r.dispatches_per_step, r.bytes_read_back_per_step),
        (None, None)
    );
    let u = update(&cpu, &cfg, 16, 2, None).unwrap();
    assert_eq!(
        (u.dispatches_per_update, u.bytes_read_back_per_update),
        (None, None)
    );
    let Some(g) = common::gpu("bench_counts_the_gpu_paths_dispatches_and_read_back") else {
        return;
    };
    let be = GpuBackend::new(g);
    let r = rollout(&be, &cfg, 8, 3, None).unwrap();
    let d = r.dispatches_per_step.expect("GPU dispatch count");
    assert!(d >= 10.0, "{d} dispatches per acting step");
    assert_eq!(
        r.bytes_read_back_per_step,
        Some(0.0),
        "an acting step reads back"
    );
    let per_window: Vec<f64> = [2u64, 6]
        .iter()
        .map(|&n| {
            let u = update(&be, &cfg, 16, n, None).unwrap();
            assert_eq!(u.updates, n);
            assert!(u.dispatches_per_update.expect("GPU dispatch count") >= 50.0);
            u.bytes_read_back_per_update.expect("GPU read-back count") * n as f64
        })
        .collect();
    assert!(per_window[0] > 0.0, "the metrics row is read back");
    assert!(
        (per_window[0] - per_window[1]).abs() < 0.5,
        "bytes read back per window of updates: {per_window:?}"
    );
}

/// `bench update --policy RUN` starts from the run's networks: with the controller's output
/// bias pushed to −100 the acting steps never open round two, at +100 always, and fresh
/// networks (no run) open it everywhere on this config; a checkpoint that does not fit is an
/// error naming the run's checkpoint file.
#[test]
fn bench_update_starts_from_the_runs_networks() {
    use ac2c_gpu::train::bench::update;
    let be = CpuBackend::new();
    let run = tmp("bench-update-policy");
    train(&be, &args("configs/smoke/coop_nav.toml", &run, Some(0))).unwrap();
    let cfg = RunConfig::from_file(&run.join("config.toml")).unwrap();
    let fresh = update(&be, &cfg, 16, 3, None).unwrap();
    assert_eq!(fresh.opening_rate, 1.0);
    assert!(fresh.agent_samples_per_s > 0.0);
    let ck_path = checkpoint_path(&run);
    for (bias, want) in [(-100.0f32, 0.0), (100.0, 1.0)] {
        let ck = with_controller_bias(&ck_path, bias);
        let r = update(&be, &cfg, 16, 3, Some((&run, &ck))).unwrap();
        assert_eq!(r.opening_rate, want, "controller bias {bias}");
        assert_eq!(r.updates, 3, "controller bias {bias}");
    }
    // A checkpoint that does not fit: the error names the run's checkpoint (not the bench's
    // temporary folder), and the temporary folder is gone.
    let mut bad = Checkpoint::read(&ck_path).unwrap();
    bad.tensors.retain(|t| t.0 != "critic.head.1.bias");
    let err = format!(
        "{:#}",
        update(&be, &cfg, 16, 3, Some((&run, &bad))).unwrap_err()
    );
    assert!(
        err.contains(&ck_path.display().to_string()) && err.contains("critic.head.1.bias"),
        "{err}"
    );
    let scratch = std::env::temp_dir().join(format!("ac2c-bench-update-{}", std::process::id()));
    assert!(!scratch.exists(), "{} left behind", scratch.display());
    let _ = std::fs::remove_dir_all(&run);
}

/// `train --stop-at-env-steps N` stops where asked with a final checkpoint and says how to
/// continue; a `--resume` without it then finishes the run (and says nothing of continuing).
#[test]
fn train_stop_at_env_steps_trains_in_pieces() {
    use std::process::Command;
    let bin = env!("CARGO_BIN_EXE_ac2c-gpu");
    let run = tmp("stop-at");
    let train_cli = |extra: &[&str]| {
        let out = Command::new(bin)
            .args(["train", "--device", "cpu", "--quiet", "--out"])
            .arg(&run)
            .args(extra)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let cfg = repo("configs/smoke/coop_nav.toml");
    let stdout = train_cli(&[
        "--config",
        cfg.to_str().unwrap(),
        "--total-env-steps",
        "1024",
        "--stop-at-env-steps",
        "512",
    ]);
    assert_eq!(run_state(&run)["env_steps"], 512);
    assert!(stdout.contains("train --resume --out"), "{stdout}");
    let stdout = train_cli(&["--resume"]);
    assert_eq!(run_state(&run)["env_steps"], 1024);
    assert!(!stdout.contains("--resume"), "{stdout}");
    let _ = std::fs::remove_dir_all(&run);
}

/// `eval --zero` takes the zero action (TJ: always gas) whatever the actor says: its success
/// rate is that of stepping the same envs with all-zero actions, and no message is counted.
#[test]
fn eval_zero_is_always_gas() {
    use ac2c_gpu::engine::Backend;
    use ac2c_gpu::env::batch::EnvBackend;
    let be = CpuBackend::new();
    let run = tmp("eval-zero");
    train(&be, &args("configs/smoke/tj_medium.toml", &run, Some(0))).unwrap();
    let (e, seed, rounds) = (64usize, 77u32, 3usize);
    let r = eval(
        &be,
        &EvalArgs {
            from: EvalFrom::Run(run.clone()),
            episodes: e * rounds,
            envs: Some(e),
            threshold: None,
            seed: Some(seed),
            policy: EvalPolicy::Zero,
        },
    )
    .unwrap();
    assert_eq!(r.method, "zero");
    assert_eq!(r.comm_overhead_1e5_bits, 0.0);
    // The same episodes stepped by hand with action 0 (gas) for every car.
    let cfg = RunConfig::from_file(&run.join("config.toml")).unwrap();
    let env_cfg = cfg.env_for_new_episodes();
    let mut env = be.make_env(&env_cfg, e, seed).unwrap();
    let spec = env.spec();
    let rows = e * spec.agents;
    let (obs, keep) = (be.zeros(rows * spec.obs, "obs"), be.zeros(rows, "keep"));
    let (act, rew, done) = (
        be.zeros(rows, "act"),
        be.zeros(rows, "rew"),
        be.zeros(e, "done"),
    );
    for _ in 0..rounds * spec.episode_len as usize {
        env.observe(&be, &obs, &keep);
        env.build_lists(&be);
        env.step(&be, &act, &rew, &done);
    }
    let st = env.take_stats(&be);
    assert_eq!(st.episodes, (e * rounds) as u64);
    let want = st.successes as f64 / st.episodes as f64;
    assert_eq!(r.success_rate, Some(want), "{r:?}");
    // The untrained actor (greedy) brakes somewhere: a different policy (the test can tell).
    let actor = evaluate(&run, e * rounds);
    assert_ne!(actor.collisions_per_episode, r.collisions_per_episode);
    let _ = std::fs::remove_dir_all(&run);
}

/// `eval --config C --planner` needs no run: on IC3Net's 14×14 medium (the CPU TJ config, at its
/// p_arrive 0.2) the centralized planner avoids nearly every collision, far above always-gas on
/// the same episodes; both backends give the same result (the env is bit-exact, the planner
/// reads the state back). A config without a reference policy, and the planner on CN, are
/// errors that say what to do.
#[test]
fn eval_planner_on_a_config() {
    let config = repo("configs/cpu/tj_medium.toml");
    let args = |policy| EvalArgs {
        from: EvalFrom::Config(config.clone()),
        episodes: 128,
        envs: Some(64),
        threshold: None,
        seed: Some(31),
        policy,
    };
    let be = CpuBackend::new();
    let planner = eval(&be, &args(EvalPolicy::Planner)).unwrap();
    let gas = eval(&be, &args(EvalPolicy::Zero)).unwrap();
    assert_eq!(
        (planner.method.as_str(), planner.episodes),
        ("planner", 128)
    );
    let (p, g) = (planner.success_rate.unwrap(), gas.success_rate.unwrap());
    assert!(p >= 0.95 && g < 0.5, "planner {p}, always-gas {g}");
    assert!(
        planner.collisions_per_episode.unwrap() < gas.collisions_per_episode.unwrap(),
        "{planner:?} {gas:?}"
    );
    assert_eq!(planner.comm_overhead_1e5_bits, 0.0);

    let err = eval(&be, &args(EvalPolicy::Actor)).unwrap_err().to_string();
    assert!(
        err.contains("configs/cpu/tj_medium.toml") && err.contains("--planner"),
        "{err}"
    );
    let cn = EvalArgs {
        from: EvalFrom::Config(repo("configs/cpu/coop_nav.toml")),
        ..args(EvalPolicy::Planner)
    };
    let err = eval(&be, &cn).unwrap_err().to_string();
    assert!(
        err.contains("Traffic Junction only") && err.contains("coop_nav"),
        "{err}"
    );

    let Some(g) = common::gpu("eval_planner_on_a_config") else {
        return;
    };
    let on_gpu = eval(&GpuBackend::new(g), &args(EvalPolicy::Planner)).unwrap();
    assert_eq!(
        (on_gpu.success_rate, on_gpu.collisions_per_episode),
        (planner.success_rate, planner.collisions_per_episode)
    );
    assert_eq!(
        on_gpu.reward_per_agent_step, planner.reward_per_agent_step,
        "the same episodes"
    );
}
