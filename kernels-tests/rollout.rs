//! `rollout`: the trajectory dump. A small smoke rollout of each task is written, read back with
//! the `safetensors` crate and checked: shapes and dtypes, the config in the metadata, done rows
//! followed by fresh-episode rows, and rewards equal to a direct run of the CPU env with the
//! recorded actions. The dump is also the same on both backends (when a GPU exists).

mod common;
use std::path::{Path, PathBuf};

use ac2c_gpu::engine::Backend;
use ac2c_gpu::engine::{CpuBackend, GpuBackend};
use ac2c_gpu::env::batch::{EnvBackend, EnvConfig};
use ac2c_gpu::env::coop_nav::CoopNav;
use ac2c_gpu::env::mpe::MpeEnv;
use ac2c_gpu::env::predator_prey::PredatorPrey;
use ac2c_gpu::env::traffic_junction::TrafficJunction;
use ac2c_gpu::model::actor::Lists;
use ac2c_gpu::render::{render_file, RenderOptions};
use ac2c_gpu::rollout::{self, PolicyKind, RolloutFile, RolloutPolicy, SimplePolicy};
use common::*;
use safetensors::tensor::{Dtype, SafeTensors};

fn smoke(name: &str) -> EnvConfig {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("configs/smoke/{name}.toml"));
    EnvConfig::from_file(&p).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("rollout-tests");
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn dump<B: EnvBackend>(be: &B, cfg: &EnvConfig, e: usize, t: usize, seed: u32, out: &Path) {
    let mut p = SimplePolicy::new(be, PolicyKind::Random, cfg.spec(), e, seed);
    rollout::run(be, cfg, e, t, seed, &mut p)
        .unwrap()
        .write(out)
        .unwrap();
}

/// Rewards of a direct run of the CPU env fed the recorded actions, [T, E, N].
fn direct_rewards(cfg: &EnvConfig, e: usize, t: usize, seed: u32, actions: &[f32]) -> Vec<f32> {
    let n = cfg.spec().agents;
    let mut out = Vec::new();
    let mut rew = vec![0.0; e * n];
    let mut done = vec![0u32; e];
    match cfg {
        EnvConfig::CoopNav(c) => {
            let mut env = CoopNav::new(c, e, seed).unwrap();
            for s in 0..t {
                env.step(
                    &actions[s * e * n * 2..(s + 1) * e * n * 2],
                    &mut rew,
                    &mut done,
                );
                out.extend_from_slice(&rew);
            }
        }
        EnvConfig::PredatorPrey(c) => {
            let mut env = PredatorPrey::new(c, e, seed).unwrap();
            for s in 0..t {
                env.step(
                    &actions[s * e * n * 2..(s + 1) * e * n * 2],
                    &mut rew,
                    &mut done,
                );
                out.extend_from_slice(&rew);
            }
        }
        EnvConfig::TrafficJunction(c) => {
            let mut env = TrafficJunction::new(c, e, seed);
            for s in 0..t {
                let a: Vec<u32> = actions[s * e * n..(s + 1) * e * n]
                    .iter()
                    .map(|&x| x as u32)
                    .collect();
                env.step(&a, &mut rew, &mut done);
                out.extend_from_slice(&rew);
            }
        }
    }
    out
}

fn check_dump(name: &str, cfg: EnvConfig) {
    let (e, t, seed) = (3, 25, 4);
    let path = tmp(&format!("{name}.safetensors"));
    dump(&CpuBackend::new(), &cfg, e, t, seed, &path);
    assert!(
        !Path::new(&format!("{}.tmp", path.display())).exists(),
        "tmp file renamed"
    );

    // Read back with the safetensors crate itself.
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let spec = cfg.spec();
    let (n, o, k) = (spec.agents, spec.obs, spec.agents - 1);
    let mpe = !matches!(cfg, EnvConfig::TrafficJunction(_));
    let u = if mpe { 2 } else { 1 };
    let mut want: Vec<(&str, Dtype, Vec<usize>)> = vec![
        ("obs", Dtype::F32, vec![t, e, n, o]),
        ("keep", Dtype::F32, vec![t, e, n]),
        ("actions", Dtype::F32, vec![t, e, n, u]),
        ("pos", Dtype::F32, vec![t, e, n, 2]),
        ("active", Dtype::U32, vec![t, e, n]),
        ("reward", Dtype::F32, vec![t, e, n]),
        ("done", Dtype::U32, vec![t, e]),
        ("step", Dtype::U32, vec![t, e]),
        ("n1_idx", Dtype::U32, vec![t, e, n, k]),
        ("n1_count", Dtype::U32, vec![t, e, n]),
        ("n2_idx", Dtype::U32, vec![t, e, n, k]),
        ("n2_count", Dtype::U32, vec![t, e, n]),
    ];
    match &cfg {
        EnvConfig::CoopNav(c) => {
            want.push(("vel", Dtype::F32, vec![t, e, n, 2]));
            want.push(("landmarks", Dtype::F32, vec![c.landmarks, 2]));
        }
        EnvConfig::PredatorPrey(c) => {
            want.push(("vel", Dtype::F32, vec![t, e, n, 2]));
            want.push(("prey", Dtype::F32, vec![t, e, c.prey, 2]));
        }
        EnvConfig::TrafficJunction(_) => {}
    }
    assert_eq!(st.len(), want.len(), "{name}: tensors {:?}", st.names());
    for (tn, dt, shape) in &want {
        let v = st
            .tensor(tn)
            .unwrap_or_else(|_| panic!("{name}: no tensor {tn}"));
        assert_eq!(v.dtype(), *dt, "{name}: {tn} dtype");
        assert_eq!(v.shape(), &shape[..], "{name}: {tn} shape");
    }

    let f = RolloutFile::open(&path).unwrap();
    assert_eq!(
        f.config().unwrap(),
        cfg,
        "{name}: config round-trips through the metadata"
    );
    assert_eq!(f.metadata()["policy"], "random");

    // A done row is followed by the first state of a fresh episode.
    let (_, done) = f.u32("done").unwrap();
    let (_, step) = f.u32("step").unwrap();
    let (_, keep) = f.f32("keep").unwrap();
    let len = spec.episode_len as usize;
    let mut dones = 0;
    for s in 0..t {
        for env in 0..e {
            assert_eq!(step[s * e + env] as usize, s % len, "{name}: step counter");
            if done[s * e + env] == 1 && s + 1 < t {
                dones += 1;
                assert_eq!(
                    step[(s + 1) * e + env],
                    0,
                    "{name}: row after a done is step 0"
                );
                let kk = &keep[((s + 1) * e + env) * n..((s + 1) * e + env + 1) * n];
                assert!(kk.iter().all(|&x| x == 0.0), "{name}: keep 0 after a done");
            }
        }
    }
    assert!(dones > 0, "{name}: the rollout crosses an episode end");

    // Rewards equal a direct run with the recorded actions.
    let (_, actions) = f.f32("actions").unwrap();
    let (_, reward) = f.f32("reward").unwrap();
    let direct = direct_rewards(&cfg, e, t, seed, &actions);
    assert_close(&format!("{name}: reward"), &reward, &direct, &[], 0.0, 0.0);
    // Random actions really vary.
    assert!(
        actions.iter().any(|&a| a != actions[0]),
        "{name}: actions vary"
    );
}

#[test]
fn coop_nav_dump_reads_back() {
    check_dump("coop_nav", smoke("coop_nav"));
}

#[test]
fn predator_prey_dump_reads_back() {
    check_dump("predator_prey", smoke("predator_prey"));
}

#[test]
fn tj_medium_dump_reads_back() {
    check_dump("tj_medium", smoke("tj_medium"));
}

#[test]
fn config_json_round_trips_inf_range() {
    let mut c = smoke("coop_nav");
    c.set_comm_range(f32::INFINITY);
    assert_eq!(rollout::config_from_json(&c.to_json()).unwrap(), c);
}

#[test]
fn gpu_dump_matches_cpu() {
    let Some(g) = gpu("rollout gpu_dump_matches_cpu") else {
        return;
    };
    let gb = GpuBackend::new(g);
    for name in ["coop_nav", "tj_medium"] {
        let cfg = smoke(name);
        let (pc, pg) = (tmp(&format!("{name}-c.st")), tmp(&format!("{name}-g.st")));
        dump(&CpuBackend::new(), &cfg, 4, 15, 2, &pc);
        dump(&gb, &cfg, 4, 15, 2, &pg);
        let (fc, fg) = (
            RolloutFile::open(&pc).unwrap(),
            RolloutFile::open(&pg).unwrap(),
        );
        for t in ["obs", "reward", "pos", "actions"] {
            let (sc, c) = fc.f32(t).unwrap();
            let (sg, g) = fg.f32(t).unwrap();
            assert_eq!(sc, sg);
            assert_close(&format!("{name} {t}"), &g, &c, &[], 1e-5, 0.0);
        }
        for t in ["done", "n1_idx", "n2_count", "active"] {
            assert_eq!(fc.u32(t).unwrap(), fg.u32(t).unwrap(), "{name} {t}");
        }
    }
}

// ------------------------------------------------------------------ pluggable policy, render

/// A policy that records a gate z [E, N] (every other agent opens) on top of random actions, as
/// a trained AC2C actor would.
struct GatedPolicy<B: Backend> {
    inner: SimplePolicy<B>,
    z: B::Buf,
}

impl<B: Backend> RolloutPolicy<B> for GatedPolicy<B> {
    fn name(&self) -> String {
        "gated-test".into()
    }
    fn act(
        &mut self,
        be: &B,
        obs: &B::Buf,
        keep: &B::Buf,
        l: &Lists<'_, B::Buf>,
        t: usize,
    ) -> B::Buf {
        let n = B::len(&self.z);
        let z: Vec<f32> = (0..n).map(|r| ((r + t) % 2) as f32).collect();
        be.write(&self.z, &z);
        self.inner.act(be, obs, keep, l, t)
    }
    fn extras(&self) -> Vec<(String, Vec<usize>, B::Buf)> {
        let n = B::len(&self.z);
        vec![("z".into(), vec![n / 4, 4], self.z.clone())]
    }
}

#[test]
fn policy_extras_are_recorded_and_two_hop_links_drawn() {
    let be = CpuBackend::new();
    let cfg = smoke("coop_nav");
    let (e, t) = (2, 12);
    let mut p = GatedPolicy {
        inner: SimplePolicy::new(&be, PolicyKind::Random, cfg.spec(), e, 1),
        z: be.zeros(e * 4, "z"),
    };
    let path = tmp("gated.safetensors");
    rollout::run(&be, &cfg, e, t, 1, &mut p)
        .unwrap()
        .write(&path)
        .unwrap();
    let f = RolloutFile::open(&path).unwrap();
    let (shape, z) = f.f32("z").unwrap();
    assert_eq!(shape, vec![t, e, 4]);
    assert_eq!(z[1], 1.0);
    assert_eq!(f.metadata()["policy"], "gated-test");
    let with_z = render_file(&path, &RenderOptions::default()).unwrap();
    assert!(
        with_z.contains("stroke-dasharray=\"4 3\""),
        "opened two-hop links drawn"
    );
}

#[test]
fn render_draws_one_episode() {
    let be = CpuBackend::new();
    for name in ["coop_nav", "predator_prey", "tj_medium"] {
        let cfg = smoke(name);
        let path = tmp(&format!("render-{name}.safetensors"));
        dump(&be, &cfg, 2, 30, 3, &path);
        let len = cfg.spec().episode_len as usize;
        let opts = RenderOptions {
            env: 1,
            episode: 1,
            frames: 6,
            cols: 3,
            animate: false,
        };
        let svg = render_file(&path, &opts).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.ends_with("</svg>"),
            "{name}: an SVG"
        );
        assert_eq!(
            svg.matches("<g transform").count(),
            6.min(len),
            "{name}: frames"
        );
        assert!(
            svg.contains(&format!("step {}", len - 1)),
            "{name}: last step drawn"
        );
        assert!(
            !svg.contains("stroke-dasharray=\"4 3\""),
            "{name}: no z, no two-hop links"
        );
        assert!(svg.contains("<line"), "{name}: one-hop links");
        let anim = render_file(
            &path,
            &RenderOptions {
                animate: true,
                ..opts
            },
        )
        .unwrap();
        assert_eq!(
            anim.matches("<animate ").count(),
            len,
            "{name}: one animated frame per step"
        );
        let bad = RenderOptions { env: 2, ..opts };
        assert!(
            render_file(&path, &bad).is_err(),
            "{name}: env out of range is an error"
        );
    }
}
