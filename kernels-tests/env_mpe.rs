//! `env_mpe` family: Cooperative Navigation and Predator Prey. GPU vs CPU trajectories (200
//! steps, same seed and seeded random actions: state, obs, rewards within 1e-5, done and
//! counters exactly, neighbour lists and cost counters exactly), a two-agent collision step and
//! the prey bot worked by hand, observations and rewards against a brute-force restatement of
//! DESIGN §6, vectorised vs one-env-at-a-time stepping (bit-identical), auto-reset, the landmark
//! layout, and the configs. The speed measurement is an ignored test (see `env_speed`).

mod common;
use ac2c_gpu::cpu::rng::rng_uniform;
use ac2c_gpu::env::coop_nav::{CoopNav, CoopNavConfig};
use ac2c_gpu::env::graph::{CommCounts, NeighbourLists};
use ac2c_gpu::env::mpe::{exp_nonpos, landmark_layout, log1p_unit, softplus, MpeEnv};
use ac2c_gpu::env::predator_prey::{PredatorPrey, PredatorPreyConfig};
use ac2c_gpu::env::{env_key, stream};
use ac2c_gpu::gpu::env_graph::GpuNeighbourLists;
use ac2c_gpu::gpu::env_mpe::GpuMpe;
use common::*;
use rand::rngs::StdRng;
use rand::Rng;

/// Tolerance of the CPU vs GPU trajectories (the issue's 1e-5; no relative slack).
const TRAJ_ATOL: f32 = 1e-5;

fn actions(r: &mut StdRng, e: usize, n: usize) -> Vec<f32> {
    // Beyond [−1, 1] on purpose: the envs clip.
    uniform(r, e * n * 2, -1.3, 1.3)
}

fn small_cn() -> CoopNavConfig {
    CoopNavConfig {
        agents: 2,
        landmarks: 1,
        obs_agents: 1,
        ..Default::default()
    }
}

// ------------------------------------------------------------------ hand-worked cases

#[test]
fn two_agent_collision_step_by_hand() {
    // Agents (size 0.05) at (0, 0) and (0.09, 0): 0.01 of overlap. Agent 0 moves with velocity
    // (0.1, −0.2) and acts (1.7, 0) (clipped to (1, 0)); agent 1 is at rest, action 0.
    let cfg = small_cn();
    let mut env = CoopNav::new(&cfg, 1, 3).unwrap();
    let pos0 = [0.0f32, 0.0, 0.09, 0.0];
    let vel0 = [0.1f32, -0.2, 0.0, 0.0];
    let act = [1.7f32, 0.0, 0.0, 0.0];
    env.pos_mut().copy_from_slice(&pos0);
    env.vel_mut().copy_from_slice(&vel0);

    // On paper (f64): δ = p0 − p1 = (−0.09, 0), d = 0.09, d_min = 0.05 + 0.05 = 0.1, k = 1e-3:
    //   z = (0.1 − 0.09)/1e-3 = 10,  pen = k·(10 + ln(1 + e^−10)) = 0.0100000454,
    //   s = 100·pen/d = 11.11116160,  contact on 0 = s·δ = (−1.00000454, 0), on 1 = +that.
    //   f0 = (1·5, 0·5) + contact = (3.99999546, 0),  f1 = (1.00000454, 0).
    //   v ← 0.75·v + f·0.1:  v0 = (0.075 + 0.399999546, −0.15) = (0.474999546, −0.15),
    //                        v1 = (0.100000454, 0);   p ← p + 0.1·v:
    //   p0 = (0.0474999546, −0.015), p1 = (0.1000000454, 0).
    let k = 1e-3f64;
    let d = 0.09f64;
    let z = (0.1 - d) / k;
    let pen = k * (z + (1.0 + (-z).exp()).ln());
    let s = 100.0 * pen / d;
    let c = s * -0.09;
    assert!((pen - 0.010_000_045_4).abs() < 1e-10, "pen {pen}");
    let f0 = [5.0 + c, 0.0];
    let f1 = [-c, 0.0];
    let v0 = [0.75 * 0.1 + f0[0] * 0.1, 0.75 * -0.2 + f0[1] * 0.1];
    let v1 = [f1[0] * 0.1, 0.0];
    let p0 = [v0[0] * 0.1, -0.0 + v0[1] * 0.1];
    let p1 = [0.09 + v1[0] * 0.1, 0.0];
    assert!((v0[0] - 0.474_999_546).abs() < 1e-8 && (v1[0] - 0.100_000_454).abs() < 1e-8);
    let want_pos = [p0[0], p0[1], p1[0], p1[1]];
    let want_vel = [v0[0], v0[1], v1[0], v1[1]];

    // Reward after the step: the agents are √(0.0525² + 0.015²) ≈ 0.0546 apart, so each has one
    // collision (< 0.1) and one neighbour within 0.5; detection by the nearest landmark.
    let lm = [env.landmarks()[0] as f64, env.landmarks()[1] as f64];
    let dist = |p: [f64; 2]| ((p[0] - lm[0]).powi(2) + (p[1] - lm[1]).powi(2)).sqrt();
    let dsum = dist(p0).min(dist(p1));
    let det = |p: [f64; 2]| {
        if dist(p) < 0.1 {
            1.0
        } else if dist(p) < 0.2 {
            0.5
        } else {
            0.0
        }
    };
    let d01 = ((p0[0] - p1[0]).powi(2) + (p0[1] - p1[1]).powi(2)).sqrt();
    assert!((d01 - 0.0546).abs() < 1e-4 && d01 < 0.1, "d01 {d01}");
    let want_rew = [
        0.01 * (-dsum - 1.0) + det(p0) - 0.25,
        0.01 * (-dsum - 1.0) + det(p1) - 0.25,
    ];

    let (mut rew, mut done) = (vec![0.0; 2], vec![0; 1]);
    env.step(&act, &mut rew, &mut done);
    let f = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    let dims = [("agent", 2), ("xy", 2)];
    assert_close("cpu pos", env.pos(), &f(&want_pos), &dims, 1e-6, 0.0);
    assert_close("cpu vel", env.vel(), &f(&want_vel), &dims, 1e-6, 0.0);
    assert_close(
        "cpu reward",
        &rew,
        &f(&want_rew),
        &[("agent", 2)],
        1e-6,
        0.0,
    );
    assert_eq!(done, [0]);

    let Some(g) = gpu("two_agent_collision_step_by_hand") else {
        return;
    };
    let mut ge = GpuMpe::coop_nav(&g, &cfg, 1, 3).unwrap();
    ge.write_bodies(&g, &pos0, &vel0, &[], &[]);
    let (rb, db) = (g.zeros(2, "reward"), g.zeros(1, "done"));
    ge.step(&g, &g.upload(&act, "act"), &rb, &db);
    let st = ge.read_state(&g);
    assert_close("gpu pos", &st.pos, &f(&want_pos), &dims, 1e-6, 0.0);
    assert_close("gpu vel", &st.vel, &f(&want_vel), &dims, 1e-6, 0.0);
    assert_close(
        "gpu reward",
        &g.read(&rb),
        &f(&want_rew),
        &[("agent", 2)],
        1e-6,
        0.0,
    );
    assert_eq!(g.read_u32(&db), [0]);
}

#[test]
fn prey_bot_by_hand() {
    // Two predators, three prey, no prey collisions (so nothing but the bot moves the prey).
    let cfg = PredatorPreyConfig {
        predators: 2,
        prey: 3,
        obs_prey: 1,
        obs_predators: 1,
        prey_collide: false,
        ..Default::default()
    };
    // Predators at (0, 0) and (−0.9, 0.9).
    // prey 0 at (0.5, 0.1): nearest predator 0, δ = (0.5, 0.1), x dominant → u = (+1, 0).
    // prey 1 at (0.2, 0.85): nearest predator 0 (0.7625 < 1.2125), y dominant → (0, +1), but
    //   y > 0.8 → pushed inward: u = (0, −1).
    // prey 2 at (−0.84, 0.9): 0.06 from predator 1 ≤ 0.04 + 0.05 → caught, u = 0.
    // Zero velocities, so v = u·7·(dt/mass) = u·(7·0.1) exactly in f32.
    let pos = [0.0f32, 0.0, -0.9, 0.9];
    let prey = [0.5f32, 0.1, 0.2, 0.85, -0.84, 0.9];
    let zeros2 = [0.0f32; 4];
    let zeros3 = [0.0f32; 6];
    let s = 7.0f32 * 0.1f32;
    let want_prey_vel = [s, 0.0, 0.0, -s, 0.0, 0.0];
    let mut env = PredatorPrey::new(&cfg, 1, 1).unwrap();
    {
        let (p, v, pp, pv) = env.state_mut();
        p.copy_from_slice(&pos);
        v.copy_from_slice(&zeros2);
        pp.copy_from_slice(&prey);
        pv.copy_from_slice(&zeros3);
    }
    let (mut rew, mut done) = (vec![0.0; 2], vec![0; 1]);
    env.step(&zeros2, &mut rew, &mut done);
    assert_eq!(env.prey_vel(), &want_prey_vel);
    assert_eq!(env.vel(), &zeros2, "predators at rest, no contacts");

    let Some(g) = gpu("prey_bot_by_hand") else {
        return;
    };
    let mut ge = GpuMpe::predator_prey(&g, &cfg, 1, 1).unwrap();
    ge.write_bodies(&g, &pos, &zeros2, &prey, &zeros3);
    let (rb, db) = (g.zeros(2, "reward"), g.zeros(1, "done"));
    ge.step(&g, &g.upload(&zeros2, "act"), &rb, &db);
    let st = ge.read_state(&g);
    assert_eq!(st.prey_vel, want_prey_vel);
    assert_close("gpu prey_pos", &st.prey_pos, env.prey_pos(), &[], 0.0, 0.0);
    assert_close("gpu reward", &g.read(&rb), &rew, &[], TRAJ_ATOL, 0.0);
}

#[test]
fn contact_math_matches_f64() {
    // The portable exp / ln(1 + ·) of the contact force against f64 libm: a few ulps (t ≥ e^-80
    // in use, where s = t/(2 + t) is a normal f32).
    let rel = |got: f32, want: f64| ((got as f64 - want) / want).abs();
    let mut worst = [0.0f64; 3];
    for i in 0..=200_000 {
        let x = -80.0 * i as f64 / 200_000.0;
        worst[0] = worst[0].max(rel(exp_nonpos(x as f32), (x as f32 as f64).exp()));
        let t = if i % 2 == 0 {
            i as f64 / 200_000.0
        } else {
            (-(i as f64) / 4000.0).exp()
        };
        if t > 0.0 {
            worst[1] = worst[1].max(rel(log1p_unit(t as f32), (t as f32 as f64).ln_1p()));
        }
        let z = -30.0 + 130.0 * i as f64 / 200_000.0;
        let zf = z as f32 as f64;
        let want = zf.max(0.0) + (-zf.abs()).exp().ln_1p();
        worst[2] = worst[2].max(rel(softplus(z as f32), want));
    }
    eprintln!(
        "max relative error: exp {:e}, log1p {:e}, softplus {:e}",
        worst[0], worst[1], worst[2]
    );
    assert!(worst[0] < 4e-7, "exp_nonpos: {:e}", worst[0]);
    assert!(worst[1] < 4e-7, "log1p_unit: {:e}", worst[1]);
    assert!(worst[2] < 4e-7, "softplus: {:e}", worst[2]);
    assert_eq!(exp_nonpos(0.0), 1.0);
    assert_eq!(log1p_unit(0.0), 0.0);
}

// ------------------------------------------------------------------ brute-force restatement

/// Indices of the k nearest of `cands` to `p` by f32 squared distance, ties to the lower index,
/// by sorting (independent of the envs' insertion).
fn nearest(p: [f32; 2], cands: &[(usize, [f32; 2])], k: usize) -> Vec<usize> {
    let mut v: Vec<(f32, usize)> = cands
        .iter()
        .map(|&(j, q)| {
            let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
            (dx * dx + dy * dy, j)
        })
        .collect();
    v.sort_by(|a, b| a.0.partial_cmp(&b.0).unwrap().then(a.1.cmp(&b.1)));
    v.iter().take(k).map(|x| x.1).collect()
}

fn pt(v: &[f32], i: usize) -> [f32; 2] {
    [v[2 * i], v[2 * i + 1]]
}

/// DESIGN §6's reward in f64 for agents `p [N]` and targets `t [M]` (default coefficients).
fn reward_ref(p: &[[f32; 2]], t: &[[f32; 2]], agent_size: f64) -> Vec<f64> {
    let d = |a: [f32; 2], b: [f32; 2]| {
        ((a[0] as f64 - b[0] as f64).powi(2) + (a[1] as f64 - b[1] as f64).powi(2)).sqrt()
    };
    let dsum: f64 = t
        .iter()
        .map(|&l| p.iter().map(|&a| d(a, l)).fold(f64::INFINITY, f64::min))
        .sum();
    (0..p.len())
        .map(|i| {
            let others = (0..p.len()).filter(|&j| j != i);
            let coll = others
                .clone()
                .filter(|&j| d(p[i], p[j]) < 2.0 * agent_size)
                .count();
            let near = others.filter(|&j| d(p[i], p[j]) < 0.5).count();
            let nl = t.iter().map(|&l| d(p[i], l)).fold(f64::INFINITY, f64::min);
            let det = if nl < 0.1 {
                1.0
            } else if nl < 0.2 {
                0.5
            } else {
                0.0
            };
            0.01 * (-dsum - coll as f64) + det - 0.25 * near as f64
        })
        .collect()
}

#[test]
fn coop_nav_obs_and_reward_match_bruteforce() {
    let cfg = CoopNavConfig::default();
    let (e, n, m) = (6, cfg.agents, cfg.landmarks);
    let o = cfg.obs_dim();
    assert_eq!(o, 28);
    let mut env = CoopNav::new(&cfg, e, 77).unwrap();
    let mut r = rng(1);
    let (mut rew, mut done, mut obs) = (vec![0.0; e * n], vec![0; e], vec![0.0; e * n * o]);
    let mut checked_det = 0;
    for t in 0..60 {
        // Pull agents towards the landmarks half of the time so detections and crowding occur.
        let mut a = actions(&mut r, e, n);
        if t % 2 == 0 {
            env.observe(&mut obs);
            for row in 0..e * n {
                let (dx, dy) = (
                    obs[row * o + 4 + 2 * (row % m)],
                    obs[row * o + 5 + 2 * (row % m)],
                );
                a[2 * row] = 4.0 * dx;
                a[2 * row + 1] = 4.0 * dy;
            }
        }
        env.step(&a, &mut rew, &mut done);
        let lm: Vec<[f32; 2]> = (0..m).map(|l| pt(env.landmarks(), l)).collect();
        for ei in 0..e {
            let p: Vec<[f32; 2]> = (0..n).map(|i| pt(env.pos(), ei * n + i)).collect();
            if done[ei] == 0 {
                let want = reward_ref(&p, &lm, 0.05);
                checked_det += want.iter().filter(|&&w| w > 0.0).count();
                let got: Vec<f32> = rew[ei * n..(ei + 1) * n].to_vec();
                let w32: Vec<f32> = want.iter().map(|&x| x as f32).collect();
                assert_close(
                    &format!("reward t={t} env={ei}"),
                    &got,
                    &w32,
                    &[],
                    1e-5,
                    0.0,
                );
            }
        }
        env.observe(&mut obs);
        for row in 0..e * n {
            let (ei, i) = (row / n, row % n);
            let pi = pt(env.pos(), row);
            let ob = &obs[row * o..(row + 1) * o];
            let mut want = vec![pi[0], pi[1], env.vel()[2 * row], env.vel()[2 * row + 1]];
            for l in &lm {
                want.extend([l[0] - pi[0], l[1] - pi[1]]);
            }
            let others: Vec<(usize, [f32; 2])> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (j, pt(env.pos(), ei * n + j)))
                .collect();
            for j in nearest(pi, &others, 2) {
                let pj = pt(env.pos(), ei * n + j);
                want.extend([pj[0] - pi[0], pj[1] - pi[1]]);
            }
            assert_eq!(ob, &want[..], "obs t={t} row={row}");
        }
    }
    assert!(checked_det > 0, "some agent must have reached a landmark");
}

#[test]
fn predator_prey_obs_and_reward_match_bruteforce() {
    let cfg = PredatorPreyConfig::default();
    let (e, n, m) = (6, cfg.predators, cfg.prey);
    let o = cfg.obs_dim();
    assert_eq!(o, 16);
    let mut env = PredatorPrey::new(&cfg, e, 78).unwrap();
    let mut r = rng(2);
    let (mut rew, mut done, mut obs) = (vec![0.0; e * n], vec![0; e], vec![0.0; e * n * o]);
    for t in 0..60 {
        // Chase the nearest prey half of the time.
        let mut a = actions(&mut r, e, n);
        if t % 2 == 0 {
            env.observe(&mut obs);
            for row in 0..e * n {
                a[2 * row] = 4.0 * obs[row * o + 4];
                a[2 * row + 1] = 4.0 * obs[row * o + 5];
            }
        }
        env.step(&a, &mut rew, &mut done);
        for ei in 0..e {
            let p: Vec<[f32; 2]> = (0..n).map(|i| pt(env.pos(), ei * n + i)).collect();
            let q: Vec<[f32; 2]> = (0..m).map(|l| pt(env.prey_pos(), ei * m + l)).collect();
            if done[ei] == 0 {
                let want: Vec<f32> = reward_ref(&p, &q, 0.04).iter().map(|&x| x as f32).collect();
                let got = &rew[ei * n..(ei + 1) * n];
                assert_close(
                    &format!("reward t={t} env={ei}"),
                    got,
                    &want,
                    &[],
                    1e-5,
                    0.0,
                );
            }
        }
        env.observe(&mut obs);
        for row in 0..e * n {
            let (ei, i) = (row / n, row % n);
            let pi = pt(env.pos(), row);
            let mut want = vec![pi[0], pi[1], env.vel()[2 * row], env.vel()[2 * row + 1]];
            let prey: Vec<(usize, [f32; 2])> = (0..m)
                .map(|l| (l, pt(env.prey_pos(), ei * m + l)))
                .collect();
            for l in nearest(pi, &prey, 3) {
                let q = prey[l].1;
                want.extend([q[0] - pi[0], q[1] - pi[1]]);
            }
            let others: Vec<(usize, [f32; 2])> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (j, pt(env.pos(), ei * n + j)))
                .collect();
            for j in nearest(pi, &others, 3) {
                let pj = pt(env.pos(), ei * n + j);
                want.extend([pj[0] - pi[0], pj[1] - pi[1]]);
            }
            assert_eq!(
                &obs[row * o..(row + 1) * o],
                &want[..],
                "obs t={t} row={row}"
            );
        }
    }
}

// ------------------------------------------------------------------ vectorised, auto-reset

fn vectorised_vs_single<E: MpeEnv>(make: impl Fn(usize, u32) -> E, e: usize, steps: usize) {
    let mut batch = make(e, 0);
    let mut singles: Vec<E> = (0..e).map(|i| make(1, i as u32)).collect();
    let (n, o) = (batch.num_agents(), batch.obs_dim());
    let mut r = rng(5);
    let (mut rew, mut done, mut obs) = (vec![0.0; e * n], vec![0; e], vec![0.0; e * n * o]);
    let (mut r1, mut d1, mut o1) = (vec![0.0; n], vec![0; 1], vec![0.0; n * o]);
    let mut dones = 0;
    for t in 0..steps {
        let a = actions(&mut r, e, n);
        batch.observe(&mut obs);
        batch.step(&a, &mut rew, &mut done);
        for (i, s) in singles.iter_mut().enumerate() {
            s.observe(&mut o1);
            assert_eq!(
                &o1[..],
                &obs[i * n * o..(i + 1) * n * o],
                "obs t={t} env={i}"
            );
            s.step(&a[2 * n * i..2 * n * (i + 1)], &mut r1, &mut d1);
            assert_eq!(&r1[..], &rew[n * i..n * (i + 1)], "reward t={t} env={i}");
            assert_eq!(d1[0], done[i], "done t={t} env={i}");
            assert_eq!(
                s.pos(),
                &batch.pos()[2 * n * i..2 * n * (i + 1)],
                "pos t={t} env={i}"
            );
            assert_eq!(
                s.vel(),
                &batch.vel()[2 * n * i..2 * n * (i + 1)],
                "vel t={t} env={i}"
            );
            assert_eq!(s.episodes()[0], batch.episodes()[i]);
        }
        dones += done.iter().sum::<u32>();
    }
    assert!(
        dones as usize >= e,
        "every env must have reset at least once"
    );
}

#[test]
fn coop_nav_vectorised_matches_one_env_at_a_time() {
    // 75 envs span several rayon chunks (32 envs each) with a ragged last one.
    let cfg = CoopNavConfig::default();
    vectorised_vs_single(
        |e, first| CoopNav::with_first_env(&cfg, e, 9, first).unwrap(),
        75,
        110,
    );
}

#[test]
fn predator_prey_vectorised_matches_one_env_at_a_time() {
    let cfg = PredatorPreyConfig::default();
    vectorised_vs_single(
        |e, first| PredatorPrey::with_first_env(&cfg, e, 9, first).unwrap(),
        75,
        110,
    );
    // Prey state too (not in the trait).
    let mut batch = PredatorPrey::new(&cfg, 40, 4).unwrap();
    let mut single = PredatorPrey::with_first_env(&cfg, 1, 4, 33).unwrap();
    let a = vec![0.3f32; 40 * 10 * 2];
    let (mut rew, mut done) = (vec![0.0; 400], vec![0; 40]);
    let (mut r1, mut d1) = (vec![0.0; 10], vec![0; 1]);
    for _ in 0..60 {
        batch.step(&a, &mut rew, &mut done);
        single.step(&a[..20], &mut r1, &mut d1);
        assert_eq!(single.prey_pos(), &batch.prey_pos()[33 * 20..34 * 20]);
        assert_eq!(single.prey_vel(), &batch.prey_vel()[33 * 20..34 * 20]);
    }
}

/// Reset positions of (global env, episode, body b): the documented draws.
fn reset_draw(seed: u32, env: u32, episode: u32, b: usize) -> [f32; 2] {
    let key = env_key(seed, stream::RESET, env, episode);
    let c = 2 * b as u32;
    [
        2.0 * rng_uniform(key, c) - 1.0,
        2.0 * rng_uniform(key, c + 1) - 1.0,
    ]
}

#[test]
fn auto_reset_starts_a_new_episode() {
    let cfg = CoopNavConfig {
        episode_len: 5,
        ..Default::default()
    };
    let (e, n, seed) = (3, 10, 21);
    let mut env = CoopNav::new(&cfg, e, seed).unwrap();
    for i in 0..n {
        assert_eq!(
            pt(env.pos(), n + i),
            reset_draw(seed, 1, 0, i),
            "episode 0 draw"
        );
    }
    let a = vec![1.0f32; e * n * 2];
    let (mut rew, mut done) = (vec![0.0; e * n], vec![0; e]);
    for t in 1..=5 {
        env.step(&a, &mut rew, &mut done);
        let want = if t == 5 { 1 } else { 0 };
        assert_eq!(done, vec![want; e], "done after step {t}");
        assert_eq!(env.steps(), &vec![t % 5; e][..]);
    }
    assert_eq!(env.episodes(), &[1, 1, 1]);
    assert!(env.vel().iter().all(|&v| v == 0.0), "velocities reset");
    for ei in 0..e {
        for i in 0..n {
            assert_eq!(pt(env.pos(), ei * n + i), reset_draw(seed, ei as u32, 1, i));
            assert_ne!(
                reset_draw(seed, ei as u32, 1, i),
                reset_draw(seed, ei as u32, 0, i)
            );
        }
    }
    // The observation after the done is the fresh episode's.
    let mut obs = vec![0.0; e * n * cfg.obs_dim()];
    env.observe(&mut obs);
    assert_eq!(&obs[..2], &reset_draw(seed, 0, 1, 0));
    assert_eq!(&obs[2..4], &[0.0, 0.0]);

    // PP: predators then prey at bodies N.. of the same stream.
    let pcfg = PredatorPreyConfig {
        episode_len: 3,
        ..Default::default()
    };
    let mut pp = PredatorPrey::new(&pcfg, 2, seed).unwrap();
    let (mut rew, mut done) = (vec![0.0; 20], vec![0; 2]);
    for _ in 0..3 {
        pp.step(&[0.5; 40], &mut rew, &mut done);
    }
    assert_eq!(done, [1, 1]);
    assert_eq!(pp.episodes(), &[1, 1]);
    for l in 0..10 {
        assert_eq!(pt(pp.prey_pos(), 10 + l), reset_draw(seed, 1, 1, 10 + l));
    }
    assert!(pp.prey_vel().iter().all(|&v| v == 0.0));

    let Some(g) = gpu("auto_reset_starts_a_new_episode") else {
        return;
    };
    let mut ge = GpuMpe::coop_nav(&g, &cfg, e, seed).unwrap();
    let (ab, rb, db) = (g.upload(&a, "a"), g.zeros(e * n, "r"), g.zeros(e, "d"));
    for t in 1..=5 {
        ge.step(&g, &ab, &rb, &db);
        assert_eq!(
            g.read_u32(&db),
            vec![(t == 5) as u32; e],
            "gpu done after step {t}"
        );
    }
    let st = ge.read_state(&g);
    assert_eq!(st.episode, vec![1; e]);
    assert_eq!(st.step, vec![0; e]);
    assert_eq!(st.pos, env.pos(), "gpu reset draws equal the CPU's exactly");
}

#[test]
fn landmark_layout_keeps_its_distance() {
    for seed in 0..50u32 {
        let lm = landmark_layout(seed, 10, 0.22).unwrap();
        assert_eq!(lm.len(), 20);
        assert!(lm.iter().all(|&x| (-1.0..1.0).contains(&x)));
        for a in 0..10 {
            for b in a + 1..10 {
                let (dx, dy) = (lm[2 * a] - lm[2 * b], lm[2 * a + 1] - lm[2 * b + 1]);
                assert!(
                    (dx * dx + dy * dy).sqrt() >= 0.22 - 1e-6,
                    "seed {seed}: {a}, {b}"
                );
            }
        }
        assert_eq!(
            lm,
            landmark_layout(seed, 10, 0.22).unwrap(),
            "deterministic"
        );
    }
    assert_ne!(
        landmark_layout(1, 10, 0.22).unwrap(),
        landmark_layout(2, 10, 0.22).unwrap()
    );
    let err = landmark_layout(0, 32, 1.5).unwrap_err().to_string();
    assert!(err.contains("landmark_min_dist"), "{err}");
}

// ------------------------------------------------------------------ GPU vs CPU trajectories

/// 200 steps of a CPU env and its GPU twin from the same seed and actions: each step compares
/// obs, the neighbour lists built from each side's positions, rewards, done, the bodies and
/// the counters; the cost counters (random gates) are compared at the end.
#[allow(clippy::too_many_arguments)]
fn trajectory_matches<E: MpeEnv>(
    what: &str,
    g: &Gpu,
    cpu: &mut E,
    gpu_env: &mut GpuMpe,
    cpu_prey: impl Fn(&E) -> (Vec<f32>, Vec<f32>),
    steps: usize,
) {
    let (e, n, o) = (cpu.num_envs(), cpu.num_agents(), cpu.obs_dim());
    let range = cpu.comm_range();
    let mut r = rng(42);
    let (mut rew, mut done, mut obs) = (vec![0.0; e * n], vec![0; e], vec![0.0; e * n * o]);
    let (ab, rb, db, ob) = (
        g.zeros(e * n * 2, "actions"),
        g.zeros(e * n, "reward"),
        g.zeros(e, "done"),
        g.zeros(e * n * o, "obs"),
    );
    let zb = g.zeros(e * n, "z");
    let mut lists = NeighbourLists::new(e, n);
    let glists = GpuNeighbourLists::new(g, e, n);
    let mut counts = CommCounts::default();
    let dims_o = [("env", e), ("agent", n), ("obs", o)];
    let dims_p = [("env", e), ("agent", n), ("xy", 2)];
    let dims_r = [("env", e), ("agent", n)];
    let mut max_err = 0.0f32;
    let mut dones = 0;
    for t in 0..steps {
        cpu.observe(&mut obs);
        gpu_env.observe(g, &ob);
        max_err = max_err.max(assert_close(
            &format!("{what} obs t={t}"),
            &g.read(&ob),
            &obs,
            &dims_o,
            TRAJ_ATOL,
            0.0,
        ));
        lists.build(cpu.pos(), cpu.active(), range);
        glists.build(g, gpu_env.pos(), gpu_env.active(), range);
        let k = lists.k;
        let dl = [("env", e), ("agent", n), ("slot", k)];
        assert_equal_u32(
            &format!("{what} n1_idx t={t}"),
            &g.read_u32(&glists.n1_idx),
            &lists.n1_idx,
            &dl,
        );
        assert_equal_u32(
            &format!("{what} n2_idx t={t}"),
            &g.read_u32(&glists.n2_idx),
            &lists.n2_idx,
            &dl,
        );
        assert_equal_u32(
            &format!("{what} n1_count t={t}"),
            &g.read_u32(&glists.n1_count),
            &lists.n1_count,
            &dims_r,
        );
        assert_equal_u32(
            &format!("{what} n2_count t={t}"),
            &g.read_u32(&glists.n2_count),
            &lists.n2_count,
            &dims_r,
        );
        let z: Vec<f32> = (0..e * n)
            .map(|_| (r.random::<f32>() < 0.5) as u32 as f32)
            .collect();
        counts.accumulate(&lists.n1_count, &lists.n2_count, &z, cpu.active());
        g.write(&zb, &z);
        glists.accumulate_cost(g, &zb, gpu_env.active());

        let a = actions(&mut r, e, n);
        g.write(&ab, &a);
        cpu.step(&a, &mut rew, &mut done);
        gpu_env.step(g, &ab, &rb, &db);
        max_err = max_err.max(assert_close(
            &format!("{what} reward t={t}"),
            &g.read(&rb),
            &rew,
            &dims_r,
            TRAJ_ATOL,
            0.0,
        ));
        assert_equal_u32(
            &format!("{what} done t={t}"),
            &g.read_u32(&db),
            &done,
            &[("env", e)],
        );
        let st = gpu_env.read_state(g);
        if std::env::var("TRAJ_DEBUG").is_ok() {
            let m = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max)
            };
            let (pp, pv) = cpu_prey(cpu);
            eprintln!(
                "t={t} pos {:e} vel {:e} prey {:e} {:e} obs {:e}",
                m(&st.pos, cpu.pos()),
                m(&st.vel, cpu.vel()),
                m(&st.prey_pos, &pp),
                m(&st.prey_vel, &pv),
                m(&g.read(&ob), &obs)
            );
        }
        max_err = max_err.max(assert_close(
            &format!("{what} pos t={t}"),
            &st.pos,
            cpu.pos(),
            &dims_p,
            TRAJ_ATOL,
            0.0,
        ));
        max_err = max_err.max(assert_close(
            &format!("{what} vel t={t}"),
            &st.vel,
            cpu.vel(),
            &dims_p,
            TRAJ_ATOL,
            0.0,
        ));
        let (pp, pv) = cpu_prey(cpu);
        max_err = max_err.max(assert_close(
            &format!("{what} prey_pos t={t}"),
            &st.prey_pos,
            &pp,
            &[],
            TRAJ_ATOL,
            0.0,
        ));
        max_err = max_err.max(assert_close(
            &format!("{what} prey_vel t={t}"),
            &st.prey_vel,
            &pv,
            &[],
            TRAJ_ATOL,
            0.0,
        ));
        assert_eq!(st.step, cpu.steps(), "{what} steps t={t}");
        assert_eq!(st.episode, cpu.episodes(), "{what} episodes t={t}");
        dones += done.iter().sum::<u32>();
    }
    assert_eq!(glists.read_counts(g), counts, "{what}: cost counters");
    assert_eq!(
        dones as usize,
        e * (steps / 50),
        "{what}: episodes of 50 steps"
    );
    assert!(
        counts.n1 > 0 && counts.n2_open > 0,
        "{what}: the graph must have links"
    );
    eprintln!("{what}: {steps} steps, max |gpu − cpu| = {max_err:e}");
}

#[test]
fn coop_nav_matches_cpu() {
    let Some(g) = gpu("coop_nav_matches_cpu") else {
        return;
    };
    let cfg = CoopNavConfig::default();
    let e = 67;
    let mut cpu = CoopNav::new(&cfg, e, 2023).unwrap();
    let mut ge = GpuMpe::coop_nav(&g, &cfg, e, 2023).unwrap();
    assert_eq!(ge.landmarks(), cpu.landmarks());
    trajectory_matches("cn", &g, &mut cpu, &mut ge, |_| (vec![], vec![]), 200);
}

#[test]
fn predator_prey_matches_cpu() {
    let Some(g) = gpu("predator_prey_matches_cpu") else {
        return;
    };
    let cfg = PredatorPreyConfig::default();
    let e = 67;
    let mut cpu = PredatorPrey::new(&cfg, e, 2024).unwrap();
    let mut ge = GpuMpe::predator_prey(&g, &cfg, e, 2024).unwrap();
    trajectory_matches(
        "pp",
        &g,
        &mut cpu,
        &mut ge,
        |c: &PredatorPrey| (c.prey_pos().to_vec(), c.prey_vel().to_vec()),
        200,
    );
}

#[test]
fn predator_prey_without_prey_collisions_matches_cpu() {
    let Some(g) = gpu("predator_prey_without_prey_collisions_matches_cpu") else {
        return;
    };
    let cfg = PredatorPreyConfig {
        prey_collide: false,
        predators: 7,
        prey: 5,
        obs_prey: 2,
        obs_predators: 2,
        comm_range: 0.5,
        ..Default::default()
    };
    let e = 13;
    let mut cpu = PredatorPrey::new(&cfg, e, 5).unwrap();
    let mut ge = GpuMpe::predator_prey(&g, &cfg, e, 5).unwrap();
    trajectory_matches(
        "pp (no prey collisions)",
        &g,
        &mut cpu,
        &mut ge,
        |c: &PredatorPrey| (c.prey_pos().to_vec(), c.prey_vel().to_vec()),
        100,
    );
}

// ------------------------------------------------------------------ configs

fn env_table(path: &str) -> toml::Table {
    let full = format!("{}/{path}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&full).unwrap_or_else(|e| panic!("{full}: {e}"));
    let top: toml::Table = toml::from_str(&text).unwrap_or_else(|e| panic!("{full}: {e}"));
    match top.get("env") {
        Some(toml::Value::Table(t)) => t.clone(),
        _ => panic!("{full}: no [env] table"),
    }
}

#[test]
fn configs_load_and_defaults_are_design_values() {
    let cn = CoopNavConfig::from_toml_table(&env_table("configs/coop_nav.toml")).unwrap();
    assert_eq!(
        cn,
        CoopNavConfig::default(),
        "configs/coop_nav.toml holds the defaults"
    );
    assert_eq!(
        (cn.agents, cn.landmarks, cn.obs_dim(), cn.episode_len),
        (10, 10, 28, 50)
    );
    assert_eq!(
        (cn.agent_size, cn.accel, cn.comm_range, cn.landmark_min_dist),
        (0.05, 5.0, 1.0, 0.22)
    );
    assert_eq!(
        (cn.dt, cn.damping, cn.contact_force, cn.contact_margin),
        (0.1, 0.25, 100.0, 1e-3)
    );
    let pp = PredatorPreyConfig::from_toml_table(&env_table("configs/predator_prey.toml")).unwrap();
    assert_eq!(pp, PredatorPreyConfig::default());
    assert_eq!(
        (pp.predators, pp.prey, pp.obs_dim(), pp.episode_len),
        (10, 10, 16, 50)
    );
    assert_eq!(
        (pp.predator_size, pp.prey_size, pp.accel, pp.prey_accel),
        (0.04, 0.05, 5.0, 7.0)
    );
    for (path, is_cn) in [
        ("configs/smoke/coop_nav.toml", true),
        ("configs/smoke/predator_prey.toml", false),
    ] {
        let t = env_table(path);
        if is_cn {
            let c = CoopNavConfig::from_toml_table(&t).unwrap();
            let mut env = CoopNav::new(&c, 4, 1).unwrap();
            let (mut r, mut d) = (vec![0.0; 4 * c.agents], vec![0; 4]);
            env.step(&vec![0.0; 8 * c.agents], &mut r, &mut d);
        } else {
            let c = PredatorPreyConfig::from_toml_table(&t).unwrap();
            let mut env = PredatorPrey::new(&c, 4, 1).unwrap();
            let (mut r, mut d) = (vec![0.0; 4 * c.predators], vec![0; 4]);
            env.step(&vec![0.0; 8 * c.predators], &mut r, &mut d);
        }
    }
}

#[test]
fn config_errors_name_the_key() {
    let parse = |s: &str| -> toml::Table { toml::from_str(s).unwrap() };
    let err = |r: anyhow::Result<CoopNavConfig>| format!("{:#}", r.unwrap_err());
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\nagentz = 3",
    )));
    assert!(e.contains("agentz"), "{e}");
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\nagents = 40",
    )));
    assert!(e.contains("env.agents"), "{e}");
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\ncomm_range = -1.0",
    )));
    assert!(e.contains("env.comm_range"), "{e}");
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\nagents = 2",
    )));
    assert!(
        e.contains("env.obs_agents") && e.contains("in 1..=1"),
        "2 agents cannot observe 2 others: {e}"
    );
    // One agent is refused by its own key, not by obs_agents' (empty) range.
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\nagents = 1\nobs_agents = 1",
    )));
    assert!(e.contains("env.agents = 1") && e.contains("2..=32"), "{e}");
    let e = format!(
        "{:#}",
        PredatorPreyConfig::from_toml_table(&parse(
            "kind = \"predator_prey\"\npredators = 1\nobs_predators = 1",
        ))
        .unwrap_err()
    );
    assert!(
        e.contains("env.predators = 1") && e.contains("2..=32"),
        "{e}"
    );
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"predator_prey\"",
    )));
    assert!(e.contains("env.kind"), "{e}");
    let e = err(CoopNavConfig::from_toml_table(&parse("agents = 3")));
    assert!(e.contains("env.kind"), "{e}");
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\ndamping = 1.5",
    )));
    assert!(e.contains("env.damping"), "{e}");
    let e = err(CoopNavConfig::from_toml_table(&parse(
        "kind = \"coop_nav\"\nagents = \"ten\"",
    )));
    assert!(e.contains("agents"), "{e}");
    let ok =
        CoopNavConfig::from_toml_table(&parse("kind = \"coop_nav\"\ncomm_range = inf")).unwrap();
    assert_eq!(ok.comm_range, f32::INFINITY);
    let perr = |s: &str| {
        format!(
            "{:#}",
            PredatorPreyConfig::from_toml_table(&parse(s)).unwrap_err()
        )
    };
    let e = perr("kind = \"predator_prey\"\nobs_prey = 11");
    assert!(e.contains("env.obs_prey"), "{e}");
    let e = perr("kind = \"predator_prey\"\nprey_size = 0");
    assert!(e.contains("env.prey_size"), "{e}");
    let e = perr("kind = \"predator_prey\"\nlandmarks = 3");
    assert!(e.contains("landmarks"), "{e}");
}

// ------------------------------------------------------------------ speed (run by hand)

fn time_env<E: MpeEnv>(what: &str, env: &mut E, steps: usize) {
    let (e, n, o) = (env.num_envs(), env.num_agents(), env.obs_dim());
    let mut r = rng(3);
    let acts: Vec<Vec<f32>> = (0..8).map(|_| actions(&mut r, e, n)).collect();
    let (mut rew, mut done, mut obs) = (vec![0.0; e * n], vec![0; e], vec![0.0; e * n * o]);
    let mut lists = NeighbourLists::new(e, n);
    let range = env.comm_range();
    let mut run = |env: &mut E, steps: usize| {
        let mut phase = [0.0f64; 3];
        for t in 0..steps {
            let t0 = std::time::Instant::now();
            env.observe(&mut obs);
            let t1 = std::time::Instant::now();
            lists.build(env.pos(), env.active(), range);
            let t2 = std::time::Instant::now();
            env.step(&acts[t % acts.len()], &mut rew, &mut done);
            let t3 = std::time::Instant::now();
            phase[0] += (t1 - t0).as_secs_f64();
            phase[1] += (t2 - t1).as_secs_f64();
            phase[2] += (t3 - t2).as_secs_f64();
        }
        phase
    };
    run(env, 20);
    let t0 = std::time::Instant::now();
    let phase = run(env, steps);
    let dt = t0.elapsed().as_secs_f64();
    let sps = (steps * e) as f64 / dt;
    println!(
        "{what}: E = {e}, {steps} steps (observe + one/two-hop lists + step): {sps:.0} env-steps/s, \
         {:.0} agent-steps/s, on {} threads; time split observe {:.0}% lists {:.0}% step {:.0}%",
        sps * n as f64,
        rayon::current_num_threads(),
        100.0 * phase[0] / dt,
        100.0 * phase[1] / dt,
        100.0 * phase[2] / dt,
    );
}

/// `cargo test --release --test env_mpe -- --ignored env_speed --nocapture`
/// (`ENV_SPEED_E=4096` limits the env counts, `ENV_SPEED_ONLY=coop_nav|predator_prey` the envs).
#[test]
#[ignore]
fn env_speed() {
    let es: Vec<usize> = std::env::var("ENV_SPEED_E")
        .unwrap_or_else(|_| "64,512,4096".into())
        .split(',')
        .map(|x| {
            x.trim()
                .parse()
                .expect("ENV_SPEED_E: comma-separated env counts")
        })
        .collect();
    let only = std::env::var("ENV_SPEED_ONLY").unwrap_or_default();
    for e in es {
        let steps = (2_000_000 / e).clamp(200, 2000);
        if only.is_empty() || only == "coop_nav" {
            let mut env = CoopNav::new(&CoopNavConfig::default(), e, 1).unwrap();
            time_env("coop_nav", &mut env, steps);
        }
        if only.is_empty() || only == "predator_prey" {
            let mut env = PredatorPrey::new(&PredatorPreyConfig::default(), e, 1).unwrap();
            time_env("predator_prey", &mut env, steps);
        }
    }
}
