//! `bench`, `plot`, `render` and `rollout` given bad arguments.

use std::process::{Output, Stdio};

use super::{cli, cli_plus, command, fails_with, repo, s, tmp};

/// `rollout --config configs/coop_nav.toml --device cpu`, then `extra`.
fn rollout_cn(extra: &[&str]) -> Output {
    let cn = repo("configs/coop_nav.toml");
    cli_plus(&["rollout", "--config", s(&cn), "--device", "cpu"], extra)
}

/// [`cli`], also giving the process id (which names `bench update`'s temporary run folder).
fn cli_with_pid(args: &[&str]) -> (Output, u32) {
    let child = command(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let id = child.id();
    (child.wait_with_output().unwrap(), id)
}

#[test]
fn bench_min_time_must_be_a_positive_number() {
    for (suite, flag, shown) in [
        ("kernels", "--min-time=-1", "--min-time -1"),
        ("kernels", "--min-time=nan", "--min-time NaN"),
        ("kernels", "--min-time=0", "--min-time 0"),
        ("envs", "--min-time=-1", "--min-time -1"),
        ("envs", "--min-time=inf", "--min-time inf"),
    ] {
        let size = if suite == "kernels" {
            "--rows=10"
        } else {
            "--envs=1"
        };
        let out = cli(&["bench", suite, "--device", "cpu", size, flag]);
        fails_with(
            &out,
            &[&format!("bench {suite} {shown}:"), "> 0", "--min-time 0.5"],
        );
    }
}

#[test]
fn bench_counts_must_be_at_least_one() {
    let cn = repo("configs/coop_nav.toml");
    for (suite, args, needles) in [
        (
            "kernels",
            vec!["--rows", "640,0"],
            ["bench kernels --rows 0:", "positive multiple of 10"],
        ),
        (
            "kernels",
            vec!["--rows", "5"],
            ["bench kernels --rows 5:", "positive multiple of 10"],
        ),
        ("envs", vec!["--envs", "0"], ["bench envs --envs 0:", "≥ 1"]),
        (
            "rollout",
            vec!["--envs", "0", "--config", s(&cn)],
            ["bench rollout --envs 0:", "≥ 1"],
        ),
        (
            "rollout",
            vec!["--steps", "0", "--config", s(&cn)],
            ["bench rollout --steps 0:", "≥ 1"],
        ),
    ] {
        let args = [&["bench", suite, "--device", "cpu"][..], &args].concat();
        let out = cli(&args);
        fails_with(&out, &needles);
        assert!(
            !String::from_utf8_lossy(&out.stdout).contains("/s"),
            "measured: {args:?}"
        );
    }
}

#[test]
fn bench_only_must_name_a_kernel_or_an_env() {
    let out = cli(&[
        "bench",
        "kernels",
        "--device",
        "cpu",
        "--rows",
        "10",
        "--only",
        "nosuchkernel",
    ]);
    fails_with(
        &out,
        &[
            "--only nosuchkernel",
            "linear_forward",
            "attention_forward",
            "give one of",
        ],
    );
    let out = cli(&[
        "bench",
        "envs",
        "--device",
        "cpu",
        "--envs",
        "1",
        "--only",
        "tj-medium",
    ]);
    fails_with(
        &out,
        &[
            "--only tj-medium",
            "coop_nav, predator_prey, tj_medium, tj_hard",
        ],
    );
}

#[test]
fn bench_update_checks_its_counts_first() {
    let cn = repo("configs/coop_nav.toml");
    for (flag, v, fix) in [("--batch", "0", "B ≥ 1"), ("--updates", "0", "at least 1")] {
        let (out, pid) = cli_with_pid(&[
            "bench",
            "update",
            "--device",
            "cpu",
            "--config",
            s(&cn),
            flag,
            v,
        ]);
        fails_with(&out, &[&format!("bench update {flag} {v}:"), fix]);
        let dir = std::env::temp_dir().join(format!("ac2c-bench-update-{pid}"));
        assert!(!dir.exists(), "{} left behind", dir.display());
    }
}

/// A `bench update` whose run fails (here a NaN from a huge critic learning rate) removes its
/// temporary run folder and says so without pointing at it.
#[test]
fn bench_update_removes_its_run_folder_when_the_run_fails() {
    let text = std::fs::read_to_string(repo("configs/smoke/coop_nav.toml")).unwrap();
    assert!(text.contains("lr_critic = 1e-3"));
    let cfg = tmp("bench-nan.toml");
    std::fs::write(&cfg, text.replace("lr_critic = 1e-3", "lr_critic = 1e30")).unwrap();
    let (out, pid) = cli_with_pid(&[
        "bench",
        "update",
        "--device",
        "cpu",
        "--config",
        s(&cfg),
        "--batch",
        "64",
        "--updates",
        "5",
    ]);
    let dir = std::env::temp_dir().join(format!("ac2c-bench-update-{pid}"));
    let err = fails_with(&out, &["NaN/Inf", "a benchmark's temporary run"]);
    assert!(!err.contains(s(&dir)), "{err}");
    assert!(!dir.exists(), "{} left behind", dir.display());
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn rollout_policy_must_be_random_zero_or_a_run_folder() {
    let dir = tmp("rollout-policy");
    std::fs::create_dir_all(&dir).unwrap();
    let out_file = dir.join("r.safetensors");
    let out = rollout_cn(&["--policy", "randm", "--out", s(&out_file)]);
    fails_with(
        &out,
        &[
            "--policy randm",
            "random, zero",
            "config.toml and checkpoint.safetensors",
        ],
    );
    assert!(!out_file.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn render_frames_and_cols_must_be_at_least_one() {
    let dir = tmp("render-frames");
    std::fs::create_dir_all(&dir).unwrap();
    let input = dir.join("r.safetensors");
    let out = rollout_cn(&["--envs", "1", "--steps", "4", "--out", s(&input)]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let svg = dir.join("e.svg");
    for (flag, fix) in [
        ("--frames", "at least 1 frame"),
        ("--cols", "at least 1 frame per row"),
    ] {
        let out = cli(&["render", "--input", s(&input), flag, "0", "--out", s(&svg)]);
        fails_with(&out, &[&format!("{flag} 0:"), fix]);
        assert!(!svg.exists());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn render_of_a_checkpoint_names_the_file_and_what_it_draws() {
    let dir = tmp("render-checkpoint");
    let out = cli(&[
        "train",
        "--config",
        s(&repo("configs/coop_nav.toml")),
        "--total-env-steps",
        "0",
        "--device",
        "cpu",
        "--quiet",
        "--out",
        s(&dir),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ck = dir.join("checkpoint.safetensors");
    let svg = dir.join("e.svg");
    let out = cli(&["render", "--input", s(&ck), "--out", s(&svg)]);
    fails_with(&out, &[s(&ck), "not a rollout file", "ac2c-gpu rollout"]);
    assert!(!svg.exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run folder holding `metrics.jsonl` with `text`.
fn run_with_metrics(name: &str, text: &str) -> std::path::PathBuf {
    let dir = tmp(name);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("metrics.jsonl"), text).unwrap();
    dir
}

/// Two rows of a CN run: no `charts/success_rate` (TJ's).
const CN_ROWS: &str = "{\"global_step\":640,\"charts/episode_reward\":-0.5,\"comm/opening_rate\":1.0,\"losses/critic\":null}\n\
                       {\"global_step\":1280,\"charts/episode_reward\":-0.4,\"comm/opening_rate\":0.9,\"losses/critic\":0.2}\n";

#[test]
fn plot_names_the_keys_the_file_holds() {
    let run = run_with_metrics("plot-keys", CN_ROWS);
    let svg = run.join("c.svg");
    let out = cli(&[
        "plot",
        s(&run),
        "--y",
        "charts/success_rate",
        "--out",
        s(&svg),
    ]);
    let err = fails_with(
        &out,
        &[
            "metrics.jsonl",
            "no `charts/success_rate` values",
            "charts/episode_reward, comm/opening_rate, global_step, losses/critic",
        ],
    );
    let names = err.split("names it holds:").nth(1).unwrap();
    assert!(!names.contains("success_rate"), "{err}");
    assert!(!svg.exists());
    let _ = std::fs::remove_dir_all(&run);
}

#[test]
fn plot_says_a_file_has_no_rows_or_a_value_is_not_a_number() {
    let run = run_with_metrics("plot-empty", "");
    let svg = run.join("c.svg");
    let out = cli(&["plot", s(&run), "--out", s(&svg)]);
    fails_with(
        &out,
        &[
            s(&run.join("metrics.jsonl")),
            "no rows yet",
            "has not logged",
        ],
    );
    let run2 = run_with_metrics(
        "plot-string",
        "{\"global_step\":640,\"charts/episode_reward\":\"abc\",\"comm/opening_rate\":1.0}\n",
    );
    let out = cli(&["plot", s(&run2), "--out", s(&svg)]);
    fails_with(
        &out,
        &[
            "`charts/episode_reward` is not a number",
            "\"abc\"",
            "comm/opening_rate",
        ],
    );
    assert!(!svg.exists());
    let _ = std::fs::remove_dir_all(&run);
    let _ = std::fs::remove_dir_all(&run2);
}

#[test]
fn plot_skips_a_cut_last_line_with_a_warning_and_refuses_a_bad_line_before_it() {
    let run = run_with_metrics(
        "plot-cut",
        &format!("{CN_ROWS}{{\"global_step\":1920,\"charts/episode_rew"),
    );
    let svg = run.join("c.svg");
    let out = cli(&["plot", s(&run), "--out", s(&svg)]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("warning:")
            && stderr.contains(s(&run.join("metrics.jsonl")))
            && stderr.contains("line 3 is cut short"),
        "{stderr}"
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    assert_eq!(text.matches("<polyline").count(), 1);

    // The same cut line with rows after it is not the end of a killed run: an error.
    std::fs::write(
        run.join("metrics.jsonl"),
        format!("{{\"global_step\":1920,\"charts/episode_rew\n{CN_ROWS}"),
    )
    .unwrap();
    std::fs::remove_file(&svg).unwrap();
    let out = cli(&["plot", s(&run), "--out", s(&svg)]);
    fails_with(&out, &["metrics.jsonl: line 1 is not a JSON object"]);
    assert!(!svg.exists());
    let _ = std::fs::remove_dir_all(&run);
}

/// `rollout` refuses zero envs or steps, and an `--out` that is a folder before it runs (the
/// file is written only at the end), leaving nothing behind.
#[test]
fn rollout_checks_its_counts_and_out_first() {
    let dir = tmp("rollout-out");
    std::fs::create_dir_all(dir.join("r.safetensors")).unwrap();
    let run = |extra: &[&str]| rollout_cn(extra);
    let folder = dir.join("r.safetensors");
    let out = run(&["--out", s(&folder)]);
    fails_with(&out, &["that is a folder", "give a file path"]);
    let file = dir.join("f.safetensors");
    for (flag, v) in [("--envs", "0"), ("--steps", "0")] {
        fails_with(&run(&[flag, v, "--out", s(&file)]), &["at least 1 of each"]);
    }
    assert!(!file.exists());
    let _ = std::fs::remove_dir_all(&dir);
}
