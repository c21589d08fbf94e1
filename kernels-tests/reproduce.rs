//! `ac2c-gpu reproduce` end to end on the CPU backend with the tiny budget: every table and
//! curve file of `--table all`, a row per method with finite numbers, a rerun that skips every
//! cell, crashed cells that continue to the uninterrupted result, `--emit-jobs` listing every
//! cell once (and one of its commands training just that cell), and `--collect` over two folders
//! of disjoint seeds giving the table of one folder with both.

mod common;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use ac2c_gpu::engine::CpuBackend;
use ac2c_gpu::reproduce::{
    cell_dir, reproduce, without_backend, Budget, ReproduceArgs, Summary, Table, ABLATED, COMPARED,
};
use ac2c_gpu::train::checkpoint::Checkpoint;
use ac2c_gpu::train::config::RunConfig;
use ac2c_gpu::train::metrics::read_jsonl;
use ac2c_gpu::train::{checkpoint_path, replay_path, train, RunState, TrainArgs};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ac2c-repro-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// The counters of a run folder's checkpoint.
fn run_state(run: &Path) -> RunState {
    let ck = Checkpoint::read(&checkpoint_path(run)).unwrap();
    serde_json::from_str(&ck.metadata["state"]).unwrap()
}

fn run(args: &ReproduceArgs) -> Summary {
    let t0 = std::time::Instant::now();
    let s = reproduce(&CpuBackend::new(), args).unwrap_or_else(|e| panic!("{e:#}"));
    println!(
        "reproduce --table {} --seeds {}: {:?} in {:.1} s",
        args.table,
        args.seeds,
        (s.cells, s.trained, s.resumed, s.evaluated, s.skipped),
        t0.elapsed().as_secs_f64()
    );
    s
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// The markdown table rows (`| a | b |`) of a table file, as cells, header and rule excluded.
fn rows(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .filter(|l| l.starts_with('|') && !l.starts_with("|---"))
        .skip(1)
        .map(|l| {
            l.trim_matches('|')
                .split('|')
                .map(|c| c.trim().to_string())
                .collect()
        })
        .collect()
}

/// Every `mean ± std (n=k)` entry of a row: finite numbers and n = `n`.
fn assert_finite_entries(file: &str, row: &[String], n: usize) {
    let entries: Vec<&String> = row.iter().filter(|c| c.contains('±')).collect();
    assert!(!entries.is_empty(), "{file}: row {row:?} has no values");
    for c in entries {
        let (m, rest) = c.split_once(" ± ").unwrap();
        let (s, k) = rest.split_once(" (n=").unwrap();
        let (m, s): (f64, f64) = (m.parse().unwrap(), s.parse().unwrap());
        assert!(m.is_finite() && s.is_finite(), "{file}: `{c}` in {row:?}");
        assert_eq!(k, format!("{n})"), "{file}: `{c}`: expected n={n}");
    }
}

/// The eval.json mtimes of every cell of `out`.
fn eval_mtimes(out: &Path) -> Vec<(String, std::time::SystemTime)> {
    let mut v: Vec<_> = std::fs::read_dir(out.join("cells"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let m = std::fs::metadata(e.path().join("eval.json"))
                .unwrap()
                .modified()
                .unwrap();
            (e.file_name().to_string_lossy().into_owned(), m)
        })
        .collect();
    v.sort();
    v
}

/// Drop the line naming the command (the only line that differs between two ways of making one
/// table).
fn without_command(text: &str) -> String {
    text.lines()
        .filter(|l| !l.starts_with("- command:"))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn table_all_tiny_writes_every_table_and_curve_then_skips_every_cell() {
    let out = tmp("all");
    let args = ReproduceArgs::new("all", "tiny", &out);
    let s = run(&args);
    assert_eq!(s.cells, 68, "68 unique cells per seed");
    assert_eq!((s.trained, s.evaluated, s.skipped), (68, 68, 0));
    assert!(s.missing.is_empty(), "{:?}", s.missing);

    let methods = |ms: &[ac2c_gpu::train::config::Method]| -> Vec<String> {
        ms.iter().map(|m| m.name().to_string()).collect()
    };
    let t4: Vec<String> = (0..=6).map(|i| format!("{}", i as f32 / 10.0)).collect();
    let t5: Vec<String> = COMPARED
        .iter()
        .flat_map(|m| ["0.3", "0.5", "1", "1.5"].map(|l| format!("{} {l}", m.name())))
        .collect();
    let expect: [(&str, Vec<String>); 6] = [
        ("table1.md", methods(&COMPARED)),
        ("table2.md", methods(&COMPARED)),
        ("table3.md", methods(&COMPARED)),
        ("table4.md", t4),
        ("table5.md", t5),
        ("ablation.md", methods(&ABLATED)),
    ];
    for (file, want) in &expect {
        let text =
            std::fs::read_to_string(out.join(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert!(text.contains("budget: `tiny`"), "{file}: no budget line");
        assert!(text.contains("machine: "), "{file}: no machine line");
        assert!(text.contains("command: `ac2c-gpu reproduce"), "{file}");
        assert!(text.contains("| paper |"), "{file}: no paper column");
        let rows = rows(&text);
        let names: Vec<String> = rows
            .iter()
            .map(|r| {
                if *file == "table5.md" {
                    format!("{} {}", r[0], r[1])
                } else {
                    r[0].clone()
                }
            })
            .collect();
        assert_eq!(&names, want, "{file}: one row per method (T, method × L)");
        for r in &rows {
            assert_finite_entries(file, r, 1);
        }
    }
    // The paper's numbers stand beside ours where DESIGN §9 gives them.
    let t2 = std::fs::read_to_string(out.join("table2.md")).unwrap();
    assert!(rows(&t2)[0].contains(&"-1.573".to_string()), "{t2}");
    let t1 = std::fs::read_to_string(out.join("table1.md")).unwrap();
    assert!(rows(&t1)[4].contains(&"17.43".to_string()), "{t1}");

    let curves = [
        ("table1-tj_medium.svg", 5),
        ("table1-tj_hard.svg", 5),
        ("table2-coop_nav.svg", 5),
        ("table3-predator_prey.svg", 5),
        ("table4-coop_nav.svg", 7),
        ("table5-coop_nav.svg", 20),
        ("table5-predator_prey.svg", 20),
        ("ablation-coop_nav.svg", 5),
        ("ablation-predator_prey.svg", 5),
        ("ablation-tj_medium.svg", 5),
    ];
    assert_eq!(s.curves.len(), curves.len(), "{:?}", s.curves);
    for (file, series) in curves {
        let svg = std::fs::read_to_string(out.join("curves").join(file))
            .unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            svg.matches("<polyline").count(),
            series,
            "{file}: mean lines"
        );
        assert_eq!(svg.matches("<polygon").count(), series, "{file}: std bands");
        assert!(svg.contains("(1 seed)"), "{file}");
    }

    // Rerun: every cell is skipped, nothing is evaluated again, the tables come out the same.
    let before = eval_mtimes(&out);
    assert_eq!(before.len(), 68);
    let t1_before = std::fs::read_to_string(out.join("table1.md")).unwrap();
    let again = run(&args);
    assert_eq!(
        (again.trained, again.resumed, again.evaluated, again.skipped),
        (0, 0, 0, 68)
    );
    assert_eq!(eval_mtimes(&out), before, "a rerun rewrote an eval.json");
    assert_eq!(
        std::fs::read_to_string(out.join("table1.md")).unwrap(),
        t1_before
    );

    // A crash in the middle of a TJ cell and of a CN cell: both resume (REINFORCE from its
    // episode-boundary checkpoint, DDPG with its replay file) to the uninterrupted cell's
    // numbers; a CN cell without its replay file starts over, to the same numbers.
    let be = CpuBackend::new();
    // Halfway: 4 of 8 REINFORCE iterations; 40 of 80 DDPG steps of 16 envs.
    for (id, halfway, replay) in [
        ("tjm-ac2c-T0.1-L2-s1", 64 * 12 * 4u64, true),
        ("cn-tarmac-T0.3-L1-s1", 16 * 40u64, true),
        ("pp-ac2c-T0.3-L1-s1", 16 * 40u64, false),
    ] {
        let dir = cell_dir(&out, id);
        let tj = id.starts_with("tj");
        let eval_before = std::fs::read_to_string(dir.join("eval.json")).unwrap();
        let metrics_before = read_jsonl(&dir.join("run/metrics.jsonl")).unwrap();
        std::fs::remove_file(dir.join("eval.json")).unwrap();
        std::fs::remove_dir_all(dir.join("run")).unwrap();
        // The run as it was when the crash hit: a checkpoint halfway (stopped as Ctrl-C
        // stops it, the schedules unchanged), and a metrics row logged after it.
        train(
            &be,
            &TrainArgs {
                config: dir.join("config.toml"),
                out: Some(dir.join("run")),
                stop_at_env_steps: Some(halfway),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(
            ac2c_gpu::train::ddpg::replay_status(
                &dir.join("run"),
                &RunConfig::from_file(&dir.join("config.toml")).unwrap(),
                run_state(&dir.join("run")),
            )
            .unwrap()
                == ac2c_gpu::train::ddpg::ReplayStatus::Matches,
            !tj,
            "{id}: a DDPG checkpoint has its replay file"
        );
        if !replay {
            std::fs::remove_file(replay_path(&dir.join("run"))).unwrap();
        }
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join("run/metrics.jsonl"))
            .unwrap();
        std::io::Write::write_all(&mut f, b"{\"global_step\":1e9,\"updates\":1e6}\n").unwrap();
        drop(f);
        let mut one = args.clone();
        one.cell = Some(id.into());
        let s = run(&one);
        assert_eq!(
            (s.cells, s.resumed, s.trained, s.evaluated),
            (1, replay as usize, !replay as usize, 1),
            "{id}"
        );
        let eval_after = std::fs::read_to_string(dir.join("eval.json")).unwrap();
        let strip = |t: &str| {
            let mut v: serde_json::Value = serde_json::from_str(t).unwrap();
            v.as_object_mut().unwrap().remove("device");
            v
        };
        assert_eq!(
            strip(&eval_after),
            strip(&eval_before),
            "{id}: eval after the crash"
        );
        let metrics_after = read_jsonl(&dir.join("run/metrics.jsonl")).unwrap();
        assert_eq!(
            metrics_after.len(),
            metrics_before.len(),
            "{id}: metrics rows"
        );
        for (a, b) in metrics_after.iter().zip(&metrics_before) {
            for k in ["global_step", "updates", "charts/episode_reward"] {
                assert_eq!(a.get(k), b.get(k), "{id}: {k}");
            }
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn emit_jobs_lists_every_cell_exactly_once_and_a_job_trains_its_cell() {
    let out = tmp("jobs");
    let mut args = ReproduceArgs::new("all", "tiny", &out);
    args.seeds = 2;
    args.emit_jobs = true;
    let s = reproduce(&CpuBackend::new(), &args).unwrap();
    let text = std::fs::read_to_string(s.jobs.as_ref().unwrap()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let mut ids = Vec::new();
    for l in &lines {
        assert!(
            l.starts_with(
                "ac2c-gpu reproduce --table all --budget tiny --device cpu --seeds 2 --out /"
            ),
            "{l}"
        );
        ids.push(l.rsplit_once("--cell ").unwrap().1.to_string());
    }
    let b = Budget::parse("tiny").unwrap();
    let mut want = HashSet::new();
    for seed in 1..=2 {
        for t in Table::ALL {
            for k in t.keys(b).unwrap() {
                want.insert(k.cell(seed).id());
            }
        }
    }
    let got: HashSet<String> = ids.iter().cloned().collect();
    assert_eq!(got.len(), ids.len(), "a cell is listed twice");
    assert_eq!(got, want);
    assert_eq!(ids.len(), 136);
    assert!(
        !out.join("cells").exists() || std::fs::read_dir(out.join("cells")).unwrap().count() == 0,
        "--emit-jobs trained something"
    );

    // One job's command: only its cell trains, no tables are written.
    let line = lines
        .iter()
        .find(|l| l.ends_with("--cell tjh-dgn-T0.1-L2-s2"))
        .unwrap();
    let words: Vec<&str> = line.split(' ').collect();
    let flag = |f: &str| words[words.iter().position(|w| *w == f).unwrap() + 1];
    let mut job = ReproduceArgs::new(flag("--table"), flag("--budget"), Path::new(flag("--out")));
    job.seeds = flag("--seeds").parse().unwrap();
    job.cell = Some(flag("--cell").into());
    let s = run(&job);
    assert_eq!((s.cells, s.trained, s.evaluated), (1, 1, 1));
    let cells: Vec<_> = std::fs::read_dir(out.join("cells")).unwrap().collect();
    assert_eq!(cells.len(), 1);
    assert!(cell_dir(&out, "tjh-dgn-T0.1-L2-s2")
        .join("eval.json")
        .exists());
    assert!(!out.join("table1.md").exists(), "--cell wrote a table");

    // A cell that fails (here: the NaN guard, on a checkpoint poisoned halfway) is reported,
    // the call fails naming it, and nothing is evaluated for it.
    let id = "tjm-no_comm-T0.1-L2-s1";
    let dir = cell_dir(&out, id);
    let key = Table::Ablation
        .keys(b)
        .unwrap()
        .into_iter()
        .find(|k| k.cell(1).id() == id)
        .unwrap();
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("config.toml"),
        key.cell(1).config(b).unwrap().to_toml(),
    )
    .unwrap();
    train(
        &CpuBackend::new(),
        &TrainArgs {
            config: dir.join("config.toml"),
            out: Some(dir.join("run")),
            total_env_steps: Some(64 * 12 * 4),
            ..Default::default()
        },
    )
    .unwrap();
    let ck_path = ac2c_gpu::train::checkpoint_path(&dir.join("run"));
    let mut ck = ac2c_gpu::train::checkpoint::Checkpoint::read(&ck_path).unwrap();
    ck.tensors[0].2[0] = f32::NAN;
    ck.write_atomic(&ck_path).unwrap();
    let mut failing = job.clone();
    failing.cell = Some(id.into());
    let e = format!("{:#}", reproduce(&CpuBackend::new(), &failing).unwrap_err());
    assert!(
        e.contains("1 of 1 cells failed") && e.contains(id) && e.contains("NaN"),
        "{e}"
    );
    assert!(!dir.join("eval.json").exists());

    // Errors name what is wrong and the fix.
    let mut bad = job.clone();
    bad.cell = Some("tjh-dgn-T0.1-L2-s9".into());
    let e = format!("{:#}", reproduce(&CpuBackend::new(), &bad).unwrap_err());
    assert!(
        e.contains("`tjh-dgn-T0.1-L2-s9`") && e.contains("--emit-jobs"),
        "{e}"
    );
    let mut bad = job.clone();
    bad.table = "6".into();
    let e = format!("{:#}", reproduce(&CpuBackend::new(), &bad).unwrap_err());
    assert!(
        e.contains("`6`") && e.contains("1, 2, 3, 4, 5, ablation or all"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn collect_over_disjoint_seeds_equals_one_folder_with_both() {
    let whole = tmp("collect-whole");
    let mut args = ReproduceArgs::new("3", "tiny", &whole);
    args.seeds = 2;
    let s = run(&args);
    assert_eq!((s.cells, s.trained), (10, 10));

    // Seed 1's cells in one folder, seed 2's in another (as if from two machines).
    let (a, b) = (tmp("collect-a"), tmp("collect-b"));
    for e in std::fs::read_dir(whole.join("cells")).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        let to = if name.ends_with("-s1") { &a } else { &b };
        copy_dir(&e.path(), &to.join("cells").join(&name));
    }
    let merged = tmp("collect-merged");
    let mut c = ReproduceArgs::new("3", "tiny", &merged);
    c.seeds = 2;
    c.collect = vec![a.clone(), b.clone()];
    c.command = "ac2c-gpu reproduce --table 3 --seeds 2 --collect A B".into();
    let s = without_backend(&c).unwrap();
    assert!(s.missing.is_empty(), "{:?}", s.missing);
    assert_eq!((s.trained, s.evaluated), (0, 0));
    assert!(
        !merged.join("cells").exists(),
        "--collect trained into --out"
    );
    let table = |d: &Path| std::fs::read_to_string(d.join("table3.md")).unwrap();
    assert_eq!(
        without_command(&table(&merged)),
        without_command(&table(&whole))
    );
    for r in rows(&table(&merged)) {
        assert_finite_entries("table3.md", &r, 2);
    }
    let curve =
        |d: &Path| std::fs::read_to_string(d.join("curves/table3-predator_prey.svg")).unwrap();
    assert_eq!(curve(&merged), curve(&whole));
    assert!(curve(&merged).contains("(2 seeds)"));

    // One folder only: seed 2's cells are missing, reported, and left out of the means.
    let partial = tmp("collect-partial");
    let mut p = c.clone();
    p.out = partial.clone();
    p.collect = vec![a.clone()];
    let s = without_backend(&p).unwrap();
    assert_eq!(s.missing.len(), 5, "{:?}", s.missing);
    assert!(s.missing.iter().all(|id| id.ends_with("-s2")));
    let t = table(&partial);
    for r in rows(&t) {
        assert_finite_entries("table3.md", &r, 1);
    }
    assert!(t.contains("(5 of 10 cells here)"), "{t}");

    // The curves' view: each seed's curve cut at --from and smoothed before the mean, on a
    // fixed y axis (tiny PP trains 1 280 env-steps); a --from past every cell's end names one.
    let viewed = tmp("collect-viewed");
    let mut v = c.clone();
    v.out = viewed.clone();
    v.view = ac2c_gpu::plot::View {
        from: Some(640.0),
        y_range: Some((-4.0, 4.0)),
        smooth: 3,
        log_y: false,
    };
    without_backend(&v).unwrap();
    let cv = curve(&viewed);
    assert_ne!(cv, curve(&merged));
    assert!(cv.contains("(mean of the last 3 logged)"), "{cv}");
    assert!(
        cv.contains(">-4</text>") && cv.contains(">4</text>"),
        "{cv}"
    );
    assert!(cv.contains("(2 seeds)"), "{cv}");
    let mut late = v.clone();
    late.view.from = Some(1e9);
    let e = format!("{:#}", without_backend(&late).unwrap_err());
    assert!(e.contains("cell pp-") && e.contains("--from"), "{e}");
    let mut zero = v.clone();
    zero.view.smooth = 0;
    let e = format!("{:#}", without_backend(&zero).unwrap_err());
    assert!(e.contains("--smooth 0"), "{e}");
    let mut log = v.clone();
    log.view.log_y = true;
    let e = format!("{:#}", without_backend(&log).unwrap_err());
    assert!(e.contains("--log-y") && e.contains("plot"), "{e}");

    // A folder that is not a results folder, and cells made with another budget.
    let mut bad = c.clone();
    bad.collect = vec![a.clone(), a.join("cells")];
    let e = format!("{:#}", without_backend(&bad).unwrap_err());
    assert!(
        e.contains("not a results folder") && e.contains(&a.join("cells").display().to_string()),
        "{e}"
    );
    let mut bad = c.clone();
    bad.budget = "cpu".into();
    let e = format!("{:#}", without_backend(&bad).unwrap_err());
    assert!(
        e.contains("another config") && e.contains("config.toml"),
        "{e}"
    );
    for d in [&whole, &a, &b, &merged, &partial, &viewed] {
        let _ = std::fs::remove_dir_all(d);
    }
}

/// Ctrl-C (SIGINT) during `ac2c-gpu reproduce`: it stops after the current cell has written its
/// final checkpoint, starts no other cell, exits with 130 and says to rerun the same command;
/// rerunning it finishes the table.
#[cfg(unix)]
#[test]
fn ctrl_c_stops_reproduce_after_the_current_cell() {
    use std::process::{Command, Stdio};
    let out = tmp("ctrl-c");
    let cells = out.join("cells");
    let child = Command::new(env!("CARGO_BIN_EXE_ac2c-gpu"))
        .args([
            "reproduce",
            "--table",
            "3",
            "--budget",
            "tiny",
            "--seeds",
            "1",
        ])
        .args(["--device", "cpu", "--quiet", "--out"])
        .arg(&out)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let run_dirs = || -> Vec<PathBuf> {
        std::fs::read_dir(&cells)
            .map(|d| d.map(|e| e.unwrap().path().join("run")).collect())
            .unwrap_or_default()
    };
    // A cell's training has begun once its metrics file exists.
    let started = || run_dirs().iter().any(|r| r.join("metrics.jsonl").exists());
    let res = common::interrupt_when(child, started, 300);
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert_eq!(res.status.code(), Some(130), "{stderr}");
    assert!(
        stderr.contains("interrupted") && stderr.contains("Rerun the same command"),
        "{stderr}"
    );
    let evals = || {
        run_dirs()
            .iter()
            .filter(|r| r.with_file_name("eval.json").exists())
            .count()
    };
    let done = evals();
    assert!(
        done < 5,
        "the other cells were not started ({done} of 5 done)"
    );
    for r in run_dirs() {
        assert!(
            checkpoint_path(&r).exists(),
            "{}: a started cell has its checkpoint",
            r.display()
        );
    }
    let s = run(&ReproduceArgs::new("3", "tiny", &out));
    assert_eq!((s.cells, s.skipped, s.evaluated), (5, done, 5 - done));
    assert_eq!(evals(), 5);
    let _ = std::fs::remove_dir_all(&out);
}
