//! Bad input at the command line, through the built binary: every mistake a user is likely to
//! make exits non-zero with a message that names the file, the flag or the value and the fix,
//! and leaves the run folder as it was.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

#[path = "cli/tools.rs"]
mod tools;

/// A fresh scratch path under the temp dir, unique to this process.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ac2c-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::remove_file(&d);
    d
}

/// A path in the repository.
pub fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// The binary with `args` (no backtraces, one thread), to run.
pub fn command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ac2c-gpu"));
    c.args(args)
        .env_remove("RUST_BACKTRACE")
        .env("RAYON_NUM_THREADS", "1");
    c
}

/// Run the binary with `args` (as [`command`]).
pub fn cli(args: &[&str]) -> Output {
    command(args).output().unwrap()
}

/// [`cli`] with `args` then `more` (a command's fixed part, then the case's flags).
pub fn cli_plus(args: &[&str], more: &[&str]) -> Output {
    cli(&[args, more].concat())
}

/// `train --resume --out run` on the CPU backend, then `extra`.
fn resume(run: &Path, extra: &[&str]) -> Output {
    let args = [
        "train",
        "--device",
        "cpu",
        "--quiet",
        "--resume",
        "--out",
        s(run),
    ];
    cli_plus(&args, extra)
}

/// The run failed (exit 1, no panic) and its stderr holds every one of `needles`; returns stderr.
#[track_caller]
pub fn fails_with(out: &Output, needles: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert_eq!(
        out.status.code(),
        Some(1),
        "expected exit 1 (an error, not a panic or success): {}\nstdout: {}\nstderr: {stderr}",
        out.status,
        String::from_utf8_lossy(&out.stdout)
    );
    assert!(!stderr.contains("panicked"), "a panic: {stderr}");
    for n in needles {
        assert!(stderr.contains(n), "stderr lacks {n:?}:\n{stderr}");
    }
    stderr
}

/// The run succeeded; returns stderr (for notes).
#[track_caller]
pub fn succeeds(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{}\n{stderr}", out.status);
    stderr
}

/// A path as a command-line argument.
pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file of a folder with its bytes, to show a refused command changed nothing
/// ([`assert_unchanged`]).
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            let bytes = std::fs::read(&p).unwrap();
            (p, bytes)
        })
        .collect();
    v.sort();
    v
}

/// `dir`'s files are `before`'s, byte for byte (the failure names the files, not the bytes).
#[track_caller]
fn assert_unchanged(dir: &Path, before: &[(PathBuf, Vec<u8>)], what: &str) {
    let now = snapshot(dir);
    let names = |v: &[(PathBuf, Vec<u8>)]| v.iter().map(|(p, _)| p.clone()).collect::<Vec<_>>();
    assert_eq!(names(&now), names(before), "{what}: the files");
    for ((p, a), (_, b)) in now.iter().zip(before) {
        assert!(a == b, "{what}: {} changed", p.display());
    }
}

/// `train --config cfg --out run --total-env-steps steps` on the CPU backend.
fn train_fresh(cfg: &str, run: &str, steps: &str) -> Output {
    cli(&[
        "train",
        "--device",
        "cpu",
        "--quiet",
        "--config",
        cfg,
        "--out",
        run,
        "--total-env-steps",
        steps,
    ])
}

/// The smoke TJ config trained `steps` env-steps (768 per update) into a fresh folder.
fn smoke_run(name: &str, steps: u64) -> PathBuf {
    let run = tmp(name);
    let cfg = repo("configs/smoke/tj_medium.toml");
    let steps = steps.to_string();
    succeeds(&train_fresh(s(&cfg), s(&run), &steps));
    run
}

/// A fresh run refuses a folder that holds an earlier run's files without a checkpoint (one
/// stopped before its first): nothing is overwritten. `--envs 0` names the flag.
#[test]
fn train_keeps_an_earlier_runs_metrics() {
    let dir = tmp("earlier-metrics");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("metrics.jsonl"), "{\"global_step\":768}\n").unwrap();
    let before = snapshot(&dir);
    let cfg = repo("configs/smoke/tj_medium.toml");
    let out = train_fresh(s(&cfg), s(&dir), "0");
    fails_with(
        &out,
        &[s(&dir), "metrics.jsonl", "no checkpoint", "another --out"],
    );
    assert_unchanged(&dir, &before, "a refused fresh run");
    let out = cli(&[
        "train",
        "--device",
        "cpu",
        "--config",
        s(&cfg),
        "--envs",
        "0",
    ]);
    fails_with(&out, &["--envs 0", "at least 1"]);
    // --out a file; --config a folder or a binary file.
    let train = |extra: &[&str]| cli_plus(&["train", "--device", "cpu", "--quiet"], extra);
    let file = dir.join("metrics.jsonl");
    let out = train(&["--config", s(&cfg), "--out", s(&file)]);
    fails_with(&out, &["that is a file", "give a folder"]);
    fails_with(
        &train(&["--config", s(&dir)]),
        &["is a folder", "config.toml"],
    );
    let binary = dir.join("x.safetensors");
    std::fs::write(&binary, [0xffu8, 0xfe, 0, 1]).unwrap();
    let out = train(&["--config", s(&binary)]);
    fails_with(&out, &["x.safetensors is not a text file"]);
    std::fs::remove_file(&binary).unwrap();
    assert_unchanged(&dir, &before, "refused --out and --config");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--resume` keeps the run's own config: --envs, --seed and --config are refused, a length
/// below what was trained is refused, a finished run says so, an edited config.toml is noted,
/// and a longer `--total-env-steps` is written to config.toml so a later resume keeps it.
#[test]
fn resume_keeps_the_runs_config() {
    let run = smoke_run("resume-flags", 768 * 2);
    let cfg = repo("configs/smoke/tj_medium.toml");
    let before = snapshot(&run);
    let resume = |extra: &[&str]| resume(&run, extra);
    for extra in [
        &["--envs", "16"][..],
        &["--seed", "7"],
        &["--config", s(&cfg)],
    ] {
        let flag = format!("{} cannot be used with --resume", extra[0]);
        fails_with(&resume(extra), &[&flag, "config.toml", "another --out"]);
    }
    fails_with(
        &resume(&["--total-env-steps", "10"]),
        &[
            "--total-env-steps 10",
            "below the 1536 env-steps",
            "at least 1536",
        ],
    );
    assert_unchanged(&run, &before, "a refused resume");
    let note = succeeds(&resume(&[]));
    assert!(
        note.contains("has trained all its 1536 env-steps"),
        "{note}"
    );
    // The run's own values may be repeated (a script's one command line).
    let text = std::fs::read_to_string(run.join("config.toml")).unwrap();
    let value = |key: &str| {
        let line = text.lines().find(|l| l.starts_with(key)).unwrap();
        line.split('=').nth(1).unwrap().trim().to_string()
    };
    let (envs, seed) = (value("envs ="), value("seed ="));
    succeeds(&resume(&["--envs", &envs, "--seed", &seed]));

    // An edited config.toml is the run's from then on, and said so.
    let saved = run.join("config.toml");
    let text = std::fs::read_to_string(&saved).unwrap();
    let edited = text.replace("log_every = 20", "log_every = 1");
    assert_ne!(edited, text);
    std::fs::write(&saved, edited).unwrap();
    let note = succeeds(&resume(&["--total-env-steps", "2304"]));
    assert!(
        note.contains("differs from the config its checkpoint was saved with"),
        "{note}"
    );
    assert!(note.contains("[train] log_every 20 → 1"), "{note}");
    assert!(
        !note.contains("total_env_steps"),
        "the flag's change is asked for: {note}"
    );
    let now = std::fs::read_to_string(&saved).unwrap();
    assert!(now.contains("total_env_steps = 2304"), "{now}");
    let note = succeeds(&resume(&[]));
    assert!(
        note.contains("has trained all its 2304 env-steps"),
        "{note}"
    );
    assert!(!note.contains("differs"), "{note}");
    let _ = std::fs::remove_dir_all(&run);
}

/// A folder that is not a run, or a run with no checkpoint or a damaged one: `eval` and `train
/// --resume` say which and what to do, and change nothing.
#[test]
fn missing_or_damaged_checkpoints_are_named() {
    let gone = tmp("no-such-run");
    fails_with(
        &cli(&["eval", "--device", "cpu", "--run", s(&gone)]),
        &["no such folder"],
    );
    let run = smoke_run("damaged", 0);
    let ck = run.join("checkpoint.safetensors");
    let whole = std::fs::read(&ck).unwrap();
    std::fs::write(&ck, &whole[..whole.len() / 2]).unwrap();
    let before = snapshot(&run);
    let eval = [
        "eval",
        "--device",
        "cpu",
        "--episodes",
        "4",
        "--run",
        s(&run),
    ];
    for out in [resume(&run, &[]), cli(&eval)] {
        fails_with(&out, &["checkpoint.safetensors", "truncated or damaged"]);
    }
    std::fs::remove_file(&ck).unwrap();
    for out in [resume(&run, &[]), cli(&eval)] {
        fails_with(
            &out,
            &[
                "has no checkpoint.safetensors",
                "before its first checkpoint",
                "checkpoint_every",
            ],
        );
    }
    let before: Vec<_> = before.into_iter().filter(|(p, _)| *p != ck).collect();
    assert_unchanged(&run, &before, "a refused eval or resume");
    let _ = std::fs::remove_dir_all(&run);
}

/// `eval` refuses counts of zero and thresholds outside [0, 1] (1 itself shuts round two).
#[test]
fn eval_rejects_impossible_counts_and_thresholds() {
    let run = smoke_run("eval-args", 0);
    let eval = |extra: &[&str]| cli_plus(&["eval", "--device", "cpu", "--run", s(&run)], extra);
    fails_with(&eval(&["--episodes", "0"]), &["--episodes 0", "at least 1"]);
    fails_with(
        &eval(&["--episodes", "4", "--envs", "0"]),
        &["--envs 0", "at least 1"],
    );
    for t in ["2", "-0.5", "NaN"] {
        let out = eval(&["--episodes", "4", &format!("--threshold={t}")]);
        fails_with(&out, &[&format!("--threshold {t}"), "[0, 1]"]);
    }
    succeeds(&eval(&["--episodes", "4", "--threshold", "1", "--json"]));
    let _ = std::fs::remove_dir_all(&run);
}

/// A NaN before the first checkpoint says there is none to keep; one after it says it is kept
/// (and it is), and a resume that stops so leaves config.toml's length as it was. (A NaN in the
/// checkpoint a run resumes from: kernels-tests/train.rs.)
#[test]
fn nan_messages_say_what_is_kept() {
    let cfg = tmp("nan-early.toml");
    let text = std::fs::read_to_string(repo("configs/smoke/tj_medium.toml")).unwrap();
    let text = text
        .replace("lr_actor = 3e-3", "lr_actor = 1e30")
        .replace("log_every = 20", "log_every = 1");
    std::fs::write(&cfg, text).unwrap();
    let run = tmp("nan-early");
    let out = train_fresh(s(&cfg), s(&run), "7680");
    fails_with(
        &out,
        &[
            "NaN/Inf",
            "before its first checkpoint",
            "none to keep",
            "lr_actor",
        ],
    );
    assert!(!run.join("checkpoint.safetensors").exists());
    // It logged a row (update 1) before the NaN (update 2): that folder is kept from a retry.
    assert!(std::fs::metadata(run.join("metrics.jsonl")).unwrap().len() > 0);
    fails_with(
        &train_fresh(s(&cfg), s(&run), "0"),
        &["metrics.jsonl rows of an earlier run"],
    );
    std::fs::remove_dir_all(&run).unwrap();
    // A fresh folder: the untrained policy's checkpoint, then a resume that meets the NaN.
    succeeds(&train_fresh(s(&cfg), s(&run), "0"));
    let before = snapshot(&run);
    let out = resume(&run, &["--total-env-steps", "7680"]);
    let ck = run.join("checkpoint.safetensors");
    fails_with(
        &out,
        &[
            "NaN/Inf",
            "the last checkpoint",
            s(&ck),
            "is kept",
            "--resume",
        ],
    );
    // It logged update 1 before the NaN at update 2 (metrics.jsonl grew: that row is true);
    // the checkpoint and config.toml are as they were.
    for f in ["checkpoint.safetensors", "config.toml"] {
        let was = &before.iter().find(|(p, _)| p.ends_with(f)).unwrap().1;
        assert!(std::fs::read(run.join(f)).unwrap() == *was, "{f} changed");
    }
    let _ = std::fs::remove_file(&cfg);
    let _ = std::fs::remove_dir_all(&run);
}
