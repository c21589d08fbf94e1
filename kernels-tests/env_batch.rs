//! `env_batch` family: the [`EnvBatch`] interface on both backends. CPU vs GPU over 100 steps of
//! each task (configs/smoke/*.toml and a small tj_hard), same seed and same action and gate
//! sequences: observations (CN/PP within 1e-5, TJ exactly), keep masks, active, neighbour lists,
//! rewards, dones, cost counters, episode statistics and the final snapshot. Hand checks of the
//! keep mask: 0 at the first observe, 0 after a done, 0 for a TJ car that just entered and 1 for
//! it one step later. Those run on the CPU backend always and on the GPU when one exists.

mod common;
use std::path::Path;

use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
use ac2c_gpu::env::batch::{ActionSpace, EnvBackend, EnvBatch, EnvConfig};
use ac2c_gpu::env::traffic_junction::TjConfig;
use common::*;
use rand::Rng;

/// Tolerance of the CPU vs GPU MPE trajectories (the issue's 1e-5; no relative slack).
const TRAJ_ATOL: f32 = 1e-5;

fn smoke(name: &str) -> EnvConfig {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("configs/smoke/{name}.toml"));
    EnvConfig::from_file(&p).unwrap()
}

fn tj_hard_small() -> EnvConfig {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tj_hard.toml");
    let mut c = EnvConfig::from_file(&p).unwrap();
    if let EnvConfig::TrafficJunction(t) = &mut c {
        // Short episodes so that 100 steps cross several resets; busy roads for collisions.
        t.episode_len = 30;
        t.p_arrive = 0.4;
    }
    c
}

/// Buffers of one env loop on backend `B`.
struct Io<B: Backend> {
    obs: B::Buf,
    keep: B::Buf,
    actions: B::Buf,
    reward: B::Buf,
    done: B::Buf,
    z: B::Buf,
}

impl<B: Backend> Io<B> {
    fn new(be: &B, env: &dyn EnvBatch<B>) -> Self {
        let s = env.spec();
        let b = env.num_envs() * s.agents;
        let u = match s.actions {
            ActionSpace::Continuous { dims } => dims,
            ActionSpace::Discrete { .. } => 1,
        };
        Io {
            obs: be.zeros(b * s.obs, "obs"),
            keep: be.zeros(b, "keep"),
            actions: be.zeros(b * u, "actions"),
            reward: be.zeros(b, "reward"),
            done: be.zeros(env.num_envs(), "done"),
            z: be.zeros(b, "z"),
        }
    }
}

/// What one backend produced in one step, read back.
struct Obs {
    obs: Vec<f32>,
    keep: Vec<f32>,
    active: Vec<u32>,
    lists: [Vec<u32>; 4],
}

fn observe<B: Backend>(be: &B, env: &mut dyn EnvBatch<B>, io: &Io<B>) -> Obs {
    env.observe(be, &io.obs, &io.keep);
    env.build_lists(be);
    let l = env.lists();
    Obs {
        obs: be.read(&io.obs),
        keep: be.read(&io.keep),
        active: be.read_u32(&env.active()),
        lists: [
            be.read_u32(l.n1_idx),
            be.read_u32(l.n1_count),
            be.read_u32(l.n2_idx),
            be.read_u32(l.n2_count),
        ],
    }
}

/// Random actions of step t for `env`'s action space: MPE forces beyond [−1, 1] (the envs clip),
/// TJ gas (0) or brake (1).
fn write_actions<B: Backend>(
    be: &B,
    env: &dyn EnvBatch<B>,
    io: &Io<B>,
    r: &mut rand::rngs::StdRng,
) {
    let b = env.num_envs() * env.spec().agents;
    match env.spec().actions {
        ActionSpace::Continuous { dims } => be.write(&io.actions, &uniform(r, b * dims, -1.3, 1.3)),
        ActionSpace::Discrete { .. } => {
            let a: Vec<u32> = (0..b).map(|_| r.random_bool(0.3) as u32).collect();
            be.write_u32(&io.actions, &a)
        }
    }
}

/// The keep rules every step must satisfy, checked from the outside (backend-independent):
/// 0 at the first observe, 0 in an env whose previous step reported done, 0 for a slot that was
/// empty at the previous observe and 1 only where the slot is active.
fn check_keep(what: &str, o: &Obs, prev: Option<(&Obs, &[u32])>, n: usize) {
    for (r, &k) in o.keep.iter().enumerate() {
        assert!(k == 0.0 || k == 1.0, "{what}: keep[{r}] = {k} is not 0/1");
        if k == 1.0 {
            assert_eq!(o.active[r], 1, "{what}: keep = 1 on empty slot {r}");
        }
        match prev {
            None => assert_eq!(k, 0.0, "{what}: keep[{r}] must be 0 at the first observe"),
            Some((p, done)) => {
                if done[r / n] == 1 {
                    assert_eq!(k, 0.0, "{what}: keep[{r}] must be 0 after a done");
                }
                if p.active[r] == 0 {
                    assert_eq!(k, 0.0, "{what}: slot {r} was empty at the previous observe");
                }
            }
        }
    }
}

fn cpu_vs_gpu(test: &str, cfg: EnvConfig, num_envs: usize, steps: usize, seed: u32) {
    let Some(g) = gpu(test) else { return };
    let gb = GpuBackend::new(g);
    let cb = CpuBackend::new();
    let mut ce = cb.make_env(&cfg, num_envs, seed).unwrap();
    let mut ge = gb.make_env(&cfg, num_envs, seed).unwrap();
    let spec = ce.spec();
    assert_eq!(spec, ge.spec());
    let (n, o) = (spec.agents, spec.obs);
    let k = n - 1;
    let exact = matches!(cfg, EnvConfig::TrafficJunction(_));
    let obs_tol = if exact { 0.0 } else { TRAJ_ATOL };
    let (ci, gi) = (Io::new(&cb, ce.as_ref()), Io::new(&gb, ge.as_ref()));
    let mut r = rng(seed as u64 + 11);
    let mut prev: Option<(Obs, Vec<u32>)> = None;
    let mut episodes = 0;
    let dims_obs = [("env", num_envs), ("agent", n), ("o", o)];
    let dims_row = [("env", num_envs), ("agent", n)];
    let dims_list = [("env", num_envs), ("agent", n), ("slot", k)];
    for t in 0..steps {
        let what = |x: &str| format!("{test} step {t}: {x}");
        let co = observe(&cb, ce.as_mut(), &ci);
        let go = observe(&gb, ge.as_mut(), &gi);
        check_keep(
            &what("cpu"),
            &co,
            prev.as_ref().map(|(p, d)| (p, &d[..])),
            n,
        );
        assert_close(&what("obs"), &go.obs, &co.obs, &dims_obs, obs_tol, 0.0);
        assert_close(&what("keep"), &go.keep, &co.keep, &dims_row, 0.0, 0.0);
        assert_equal_u32(&what("active"), &go.active, &co.active, &dims_row);
        let names = ["n1_idx", "n1_count", "n2_idx", "n2_count"];
        for (j, name) in names.iter().enumerate() {
            let d: &[(&str, usize)] = if j % 2 == 0 { &dims_list } else { &dims_row };
            assert_equal_u32(&what(name), &go.lists[j], &co.lists[j], d);
        }

        // The gate: random on even steps, z ≡ 0 (None) on odd ones.
        if t % 2 == 0 {
            let z: Vec<f32> = (0..num_envs * n)
                .map(|_| r.random_bool(0.5) as u32 as f32)
                .collect();
            cb.write(&ci.z, &z);
            gb.write(&gi.z, &z);
            ce.accumulate_cost(&cb, Some(&ci.z));
            ge.accumulate_cost(&gb, Some(&gi.z));
        } else {
            ce.accumulate_cost(&cb, None);
            ge.accumulate_cost(&gb, None);
        }

        write_actions(&cb, ce.as_ref(), &ci, &mut r);
        gb.write_u32(&gi.actions, &cb.read_u32(&ci.actions));
        ce.step(&cb, &ci.actions, &ci.reward, &ci.done);
        ge.step(&gb, &gi.actions, &gi.reward, &gi.done);
        let (cr, gr) = (cb.read(&ci.reward), gb.read(&gi.reward));
        let rtol = if exact { 0.0 } else { TRAJ_ATOL };
        assert_close(&what("reward"), &gr, &cr, &dims_row, rtol, 0.0);
        let (cd, gd) = (cb.read_u32(&ci.done), gb.read_u32(&gi.done));
        assert_equal_u32(&what("done"), &gd, &cd, &[("env", num_envs)]);

        if t % 7 == 6 || t + 1 == steps {
            let (cc, gc) = (ce.take_cost(&cb), ge.take_cost(&gb));
            assert_eq!(gc, cc, "{}", what("cost counters"));
            assert!(cc.steps > 0 && cc.agents > 0, "{}", what("counters count"));
            let (cs, gs) = (ce.take_stats(&cb), ge.take_stats(&gb));
            assert_eq!(gs, cs, "{}", what("episode stats"));
            episodes += cs.episodes;
        }
        prev = Some((co, cd));
    }
    let ep_len = spec.episode_len as u64;
    assert_eq!(
        episodes,
        num_envs as u64 * (steps as u64 / ep_len),
        "{test}: every env finishes an episode every episode_len steps"
    );
    let (cs, gs) = (ce.snapshot(&cb), ge.snapshot(&gb));
    assert_close("snapshot pos", &gs.pos, &cs.pos, &[], obs_tol, 0.0);
    assert_close("snapshot vel", &gs.vel, &cs.vel, &[], obs_tol, 0.0);
    assert_close(
        "snapshot targets",
        &gs.targets,
        &cs.targets,
        &[],
        obs_tol,
        0.0,
    );
    assert_eq!(gs.active, cs.active, "snapshot active");
    assert_eq!(gs.step, cs.step, "snapshot step");
    assert_eq!(gs.episode, cs.episode, "snapshot episode");
}

#[test]
fn coop_nav_batch_matches_cpu() {
    cpu_vs_gpu("coop_nav_batch", smoke("coop_nav"), 13, 100, 7);
}

#[test]
fn predator_prey_batch_matches_cpu() {
    cpu_vs_gpu("predator_prey_batch", smoke("predator_prey"), 13, 100, 8);
}

#[test]
fn tj_medium_batch_matches_cpu() {
    cpu_vs_gpu("tj_medium_batch", smoke("tj_medium"), 37, 100, 9);
}

#[test]
fn ranges_nobody_and_everybody_match_cpu() {
    for l in [0.0, f32::INFINITY] {
        let mut cn = smoke("coop_nav");
        cn.set_comm_range(l);
        cpu_vs_gpu("coop_nav_range", cn, 5, 20, 12);
        let mut tj = smoke("tj_medium");
        tj.set_comm_range(l);
        cpu_vs_gpu("tj_medium_range", tj, 9, 24, 13);
    }
}

#[test]
fn tj_hard_batch_matches_cpu() {
    cpu_vs_gpu("tj_hard_batch", tj_hard_small(), 5, 100, 10);
}

// ------------------------------------------------------------------ keep by hand

/// MPE: keep is 0 at the first observe, 1 while the episode runs, 0 again after the done.
fn keep_mpe_by_hand<B: EnvBackend>(be: &B, cfg: EnvConfig) {
    let mut env = be.make_env(&cfg, 3, 5).unwrap();
    let io = Io::new(be, env.as_ref());
    let len = env.spec().episode_len as usize;
    let mut r = rng(5);
    for t in 0..2 * len + 1 {
        env.observe(be, &io.obs, &io.keep);
        let want = if t % len == 0 { 0.0 } else { 1.0 };
        let keep = be.read(&io.keep);
        assert!(
            keep.iter().all(|&k| k == want),
            "{} step {t}: keep {keep:?}, want all {want}",
            cfg.kind()
        );
        write_actions(be, env.as_ref(), &io, &mut r);
        env.step(be, &io.actions, &io.reward, &io.done);
        let done = be.read_u32(&io.done);
        let want_done = ((t + 1) % len == 0) as u32;
        assert!(
            done.iter().all(|&d| d == want_done),
            "step {t}: done {done:?}"
        );
    }
}

/// TJ with p_arrive = 1: every entry point spawns a car in step 1 (keep 0 for all of them, 1 at
/// the next observe while they stay); empty slots are 0; after the done the episode starts empty.
fn keep_tj_by_hand<B: EnvBackend>(be: &B) {
    let mut t = TjConfig::medium();
    t.max_cars = 6;
    t.p_arrive = 1.0;
    t.episode_len = 4;
    let cfg = EnvConfig::TrafficJunction(t);
    let mut env = be.make_env(&cfg, 2, 3).unwrap();
    let io = Io::new(be, env.as_ref());
    let n = 6;
    let gas = vec![0u32; 2 * n];
    let brake = vec![1u32; 2 * n];
    let step = |env: &mut Box<dyn EnvBatch<B>>, a: &[u32]| {
        be.write_u32(&io.actions, a);
        env.step(be, &io.actions, &io.reward, &io.done);
        be.read_u32(&io.done)
    };
    let observe = |env: &mut Box<dyn EnvBatch<B>>| {
        env.observe(be, &io.obs, &io.keep);
        (be.read(&io.keep), be.read_u32(&env.active()))
    };
    let (k0, a0) = observe(&mut env);
    assert!(a0.iter().all(|&a| a == 0) && k0.iter().all(|&k| k == 0.0));
    // Step 1: the 4 entry points each add a car (6 slots): 4 new cars per env, keep 0.
    step(&mut env, &gas);
    let (k1, a1) = observe(&mut env);
    for e in 0..2 {
        let act: u32 = a1[e * n..(e + 1) * n].iter().sum();
        assert_eq!(act, 4, "env {e}: 4 cars entered, active {a1:?}");
    }
    assert!(k1.iter().all(|&k| k == 0.0), "new cars: keep {k1:?}");
    // Step 2 (brake: nobody leaves): the 4 cars stay (keep 1), 2 more enter (keep 0).
    step(&mut env, &brake);
    let (k2, a2) = observe(&mut env);
    assert!(a2.iter().all(|&a| a == 1), "all 6 slots full: {a2:?}");
    for r in 0..2 * n {
        let want = if a1[r] == 1 { 1.0 } else { 0.0 };
        assert_eq!(
            k2[r], want,
            "row {r}: old car keeps, new car starts (keep {k2:?})"
        );
    }
    step(&mut env, &brake);
    let done = step(&mut env, &brake);
    assert_eq!(done, vec![1, 1], "episode_len 4");
    let (k4, a4) = observe(&mut env);
    assert!(
        a4.iter().all(|&a| a == 0) && k4.iter().all(|&k| k == 0.0),
        "fresh episode"
    );
}

#[test]
fn keep_by_hand_cpu() {
    let be = CpuBackend::new();
    keep_mpe_by_hand(&be, smoke("coop_nav"));
    keep_mpe_by_hand(&be, smoke("predator_prey"));
    keep_tj_by_hand(&be);
}

#[test]
fn keep_by_hand_gpu() {
    let Some(g) = gpu("keep_by_hand_gpu") else {
        return;
    };
    let be = GpuBackend::new(g);
    keep_mpe_by_hand(&be, smoke("coop_nav"));
    keep_mpe_by_hand(&be, smoke("predator_prey"));
    keep_tj_by_hand(&be);
}

#[test]
fn stats_count_episodes_and_reset_on_take() {
    let be = CpuBackend::new();
    let cfg = smoke("tj_medium");
    let mut env = be.make_env(&cfg, 4, 1).unwrap();
    let io = Io::new(&be, env.as_ref());
    let len = env.spec().episode_len as usize;
    for _ in 0..len {
        env.step(&be, &io.actions, &io.reward, &io.done);
    }
    let s = env.take_stats(&be);
    assert_eq!(s.episodes, 4);
    assert!(s.successes <= 4);
    assert_eq!(env.take_stats(&be).episodes, 0, "take_stats zeroes");
    env.accumulate_cost(&be, None);
    assert_eq!(env.take_cost(&be).steps, 1);
    assert_eq!(env.take_cost(&be).steps, 0, "take_cost zeroes");
}

// ------------------------------------------------------------------ vectorised nearest-k

#[test]
fn nearest_all_matches_one_agent_at_a_time() {
    use ac2c_gpu::env::mpe::{nearest_all, nearest_rel, MAX_N, MAX_OBS_K};
    let mut r = rng(3);
    for case in 0..300 {
        let n = 2 + case % 31;
        let m = 1 + (case * 7) % 32;
        // Coarse grid coordinates so that equal distances (ties) are common.
        let mut grid = |len: usize| -> Vec<[f32; 2]> {
            (0..len)
                .map(|_| {
                    [
                        r.random_range(-4i32..4) as f32 * 0.25,
                        r.random_range(-4i32..4) as f32 * 0.25,
                    ]
                })
                .collect()
        };
        let p = grid(n);
        let q = grid(m);
        let (mut px, mut py) = ([0.0f32; MAX_N], [0.0f32; MAX_N]);
        for (i, v) in p.iter().enumerate() {
            (px[i], py[i]) = (v[0], v[1]);
        }
        let qx: Vec<f32> = q.iter().map(|v| v[0]).collect();
        let qy: Vec<f32> = q.iter().map(|v| v[1]).collect();
        for (cands, cx, cy, skip) in [
            (&q, &qx[..], &qy[..], false),
            (&p, &px[..n], &py[..n], true),
        ] {
            let avail = if skip { n - 1 } else { m };
            let k = 1 + case % MAX_OBS_K.min(avail);
            let mut idx = [[0u32; MAX_N]; MAX_OBS_K];
            nearest_all(k, &px, &py, n, cx, cy, skip, &mut idx);
            for i in 0..n {
                let mut want = vec![0.0f32; 2 * k];
                nearest_rel(k, p[i], cands, if skip { i } else { usize::MAX }, &mut want);
                let got: Vec<f32> = (0..k)
                    .flat_map(|s| {
                        let j = idx[s][i] as usize;
                        [cands[j][0] - p[i][0], cands[j][1] - p[i][1]]
                    })
                    .collect();
                assert_eq!(
                    got, want,
                    "case {case} (n {n}, m {m}, k {k}, self {skip}) agent {i}"
                );
            }
        }
    }
}

#[test]
fn bench_envs_measures_every_task() {
    use ac2c_gpu::bench_envs::{bench_configs, measure};
    let be = CpuBackend::new();
    for cfg in bench_configs() {
        let r = measure(&be, "cpu", &cfg, 3, std::time::Duration::ZERO).unwrap();
        assert_eq!((r.env.as_str(), r.envs), (cfg.kind(), 3));
        assert!(r.steps > 0 && r.env_steps_per_s() > 0.0, "{r:?}");
        let line: serde_json::Value = serde_json::from_str(&r.to_json_line()).unwrap();
        assert_eq!(line, r.to_json(), "the JSON line is the documented object");
    }
}

/// `set_episode(k)` at an episode boundary makes a TJ env play episode k: the same episode an env
/// that already ran k episodes plays (both backends), and mid-episode it is refused.
#[test]
fn set_episode_skips_to_that_episode() {
    fn run<B: EnvBackend>(be: &B, skip: bool) -> Vec<f32> {
        let cfg = smoke("tj_medium");
        let len = cfg.spec().episode_len as usize;
        let (e, n, o) = (3, cfg.spec().agents, cfg.spec().obs);
        let mut env = be.make_env(&cfg, e, 9).unwrap();
        let (obs, keep) = (be.zeros(e * n * o, "obs"), be.zeros(e * n, "keep"));
        let (act, rew, done) = (be.zeros(e * n, "a"), be.zeros(e * n, "r"), be.zeros(e, "d"));
        let episodes = 2;
        if skip {
            env.set_episode(be, episodes as u32).unwrap();
        } else {
            for _ in 0..episodes * len {
                env.observe(be, &obs, &keep);
                env.step(be, &act, &rew, &done);
            }
        }
        let mut seen = Vec::new();
        for t in 0..len {
            env.observe(be, &obs, &keep);
            seen.extend(be.read(&obs));
            env.step(be, &act, &rew, &done);
            seen.extend(be.read(&rew));
            if t == 0 {
                let err = env.set_episode(be, 0).unwrap_err().to_string();
                assert!(err.contains("mid-episode"), "{err}");
            }
        }
        seen
    }
    let cpu = CpuBackend::new();
    let want = run(&cpu, false);
    assert_eq!(
        run(&cpu, true),
        want,
        "CPU: set_episode(2) must replay episode 2"
    );
    assert!(
        want.iter().any(|&r| r != 0.0),
        "the episode should have cars"
    );
    if let Some(g) = gpu("set_episode_skips_to_that_episode") {
        let gb = GpuBackend::new(g);
        assert_eq!(
            run(&gb, true),
            want,
            "GPU: set_episode(2) must replay the CPU's episode 2"
        );
    }
}

/// `save_state` → a fresh env of the same task and seed → `load_state` continues exactly: after
/// 23 steps (mid-episode, cost counters and the stats baseline mid-interval) the restored env's
/// observation, keep, active and rebuilt lists are bit-equal to the original's, and so are 15
/// more steps of rewards, dones, observations and lists, the cost counters, the episode stats
/// and the final snapshot. Returns the saved state (for the cross-backend check).
fn state_round_trip<B: EnvBackend>(
    be: &B,
    cfg: &EnvConfig,
    e: usize,
) -> ac2c_gpu::env::batch::EnvState {
    let seed = 5;
    let mut a = be.make_env(cfg, e, seed).unwrap();
    let mut b = be.make_env(cfg, e, seed).unwrap();
    let (ia, ib) = (Io::new(be, a.as_ref()), Io::new(be, b.as_ref()));
    let mut r = rng(17);
    let n = a.spec().agents;
    let step = |env: &mut dyn EnvBatch<B>, io: &Io<B>, z: &[f32], acts: &[u32]| {
        be.write(&io.z, z);
        env.accumulate_cost(be, Some(&io.z));
        be.write_u32(&io.actions, acts);
        env.step(be, &io.actions, &io.reward, &io.done);
        (be.read(&io.reward), be.read_u32(&io.done))
    };
    let draw = |r: &mut rand::rngs::StdRng, env: &dyn EnvBatch<B>, io: &Io<B>| {
        write_actions(be, env, io, r);
        let z: Vec<f32> = (0..e * n)
            .map(|_| r.random_bool(0.5) as u32 as f32)
            .collect();
        (z, be.read_u32(&io.actions))
    };
    for t in 0..23 {
        observe(be, a.as_mut(), &ia);
        let (z, acts) = draw(&mut r, a.as_ref(), &ia);
        step(a.as_mut(), &ia, &z, &acts);
        if t == 9 {
            a.take_cost(be);
            a.take_stats(be);
        }
    }
    let mut state = a.save_state(be).unwrap();
    state.source = "test state".into();
    b.load_state(be, &state).unwrap();
    let mut again = b.save_state(be).unwrap();
    again.source = state.source.clone();
    assert_eq!(again, state, "save_state after load_state");
    for t in 0..15 {
        let (oa, ob) = (observe(be, a.as_mut(), &ia), observe(be, b.as_mut(), &ib));
        let what = format!("{} step {t} after the restore", cfg.kind());
        assert_eq!(ob.obs, oa.obs, "{what}: obs");
        assert_eq!(ob.keep, oa.keep, "{what}: keep");
        assert_eq!(ob.active, oa.active, "{what}: active");
        assert_eq!(ob.lists, oa.lists, "{what}: lists");
        let (z, acts) = draw(&mut r, a.as_ref(), &ia);
        assert_eq!(
            step(b.as_mut(), &ib, &z, &acts),
            step(a.as_mut(), &ia, &z, &acts),
            "{what}: reward, done"
        );
    }
    assert_eq!(b.take_cost(be), a.take_cost(be), "cost counters");
    let (sa, sb) = (a.take_stats(be), b.take_stats(be));
    assert_eq!(sb, sa, "episode stats");
    assert!(sa.episodes > 0, "episodes ended after the restore");
    assert_eq!(b.snapshot(be), a.snapshot(be), "snapshot");
    state
}

#[test]
fn env_state_round_trips_exactly() {
    let be = CpuBackend::new();
    let cfgs = [
        smoke("coop_nav"),
        smoke("predator_prey"),
        smoke("tj_medium"),
    ];
    let states: Vec<_> = cfgs.iter().map(|c| state_round_trip(&be, c, 6)).collect();
    // A state of another task or another E is refused, naming the source and the tensor.
    let mut pp = be.make_env(&cfgs[1], 6, 5).unwrap();
    let err = format!("{:#}", pp.load_state(&be, &states[0]).unwrap_err());
    assert!(
        err.contains("test state") && err.contains("env.prey_pos"),
        "{err}"
    );
    let mut cn7 = be.make_env(&cfgs[0], 7, 5).unwrap();
    let err = format!("{:#}", cn7.load_state(&be, &states[0]).unwrap_err());
    assert!(
        err.contains("env.pos") && err.contains("[6, 4, 2]") && err.contains("[7, 4, 2]"),
        "{err}"
    );
    let mut tj = be.make_env(&cfgs[2], 6, 5).unwrap();
    let err = format!("{:#}", tj.load_state(&be, &states[0]).unwrap_err());
    assert!(err.contains("env.vel"), "{err}");
    let Some(g) = gpu("env_state_round_trips_exactly") else {
        return;
    };
    let gb = GpuBackend::new(g);
    for (c, cpu_state) in cfgs.iter().zip(&states) {
        let gpu_state = state_round_trip(&gb, c, 6);
        // Both backends save the same tensors (names, types, shapes); TJ's values agree exactly.
        let layout = |s: &ac2c_gpu::env::batch::EnvState| -> Vec<(String, Vec<usize>)> {
            s.tensors
                .iter()
                .map(|t| (t.name.clone(), t.shape.clone()))
                .collect()
        };
        assert_eq!(layout(&gpu_state), layout(cpu_state), "{}", c.kind());
        if matches!(c, EnvConfig::TrafficJunction(_)) {
            assert_eq!(&gpu_state, cpu_state, "TJ state on the GPU");
        }
    }
}
