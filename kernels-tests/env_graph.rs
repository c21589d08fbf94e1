//! `env_graph` family: the communication graph (DESIGN §5) against an independent brute-force
//! O(N²) reference in f64 (random positions, inactive agents, L = 0, L = ∞), its set properties,
//! a hand-built chain with hand-computed costs for both protocols, the contraction-proof squared
//! distance, and GPU vs CPU lists and cost counters (exactly equal) on awkward shapes.

mod common;
use ac2c_gpu::env::graph::{self, dist2, msg_bits, CommCounts, NeighbourLists, PAD};
use ac2c_gpu::gpu::env_graph::GpuNeighbourLists;
use common::*;
use rand::Rng;

const RANGES: &[f32] = &[0.0, 0.3, 0.5, 1.0, 1.5, f32::INFINITY];

/// Random positions in [−1.5, 1.5]² and a random active mask (≈ 20% inactive, with every 5th
/// env fully active and every 7th env fully inactive).
fn scene(seed: u64, e: usize, n: usize) -> (Vec<f32>, Vec<u32>) {
    let mut r = rng(seed);
    let pos = uniform(&mut r, e * n * 2, -1.5, 1.5);
    let active = (0..e * n)
        .map(|row| {
            let env = row / n;
            if env % 7 == 6 {
                0
            } else if env % 5 == 4 {
                1
            } else {
                (r.random::<f32>() > 0.2) as u32
            }
        })
        .collect();
    (pos, active)
}

/// The reference: within range by exact f64 arithmetic on the f32 differences, r2 = L·L in f32.
fn within_ref(pos: &[f32], a: usize, b: usize, l: f32) -> bool {
    if l == f32::INFINITY {
        return true;
    }
    if l == 0.0 {
        return false;
    }
    let dx = (pos[2 * a] - pos[2 * b]) as f64;
    let dy = (pos[2 * a + 1] - pos[2 * b + 1]) as f64;
    dx * dx + dy * dy <= (l * l) as f64
}

/// Brute-force lists of one env, straight from the definitions: (N1, N2) per agent, ascending.
fn reference(pos: &[f32], active: &[u32], n: usize, l: f32) -> (Vec<Vec<u32>>, Vec<Vec<u32>>) {
    let link =
        |a: usize, b: usize| a != b && active[a] != 0 && active[b] != 0 && within_ref(pos, a, b, l);
    let n1: Vec<Vec<u32>> = (0..n)
        .map(|i| (0..n).filter(|&j| link(i, j)).map(|j| j as u32).collect())
        .collect();
    let n2 = (0..n)
        .map(|i| {
            (0..n)
                .filter(|&k| {
                    k != i
                        && !n1[i].contains(&(k as u32))
                        && n1[i].iter().any(|&j| link(j as usize, k))
                })
                .map(|k| k as u32)
                .collect()
        })
        .collect();
    (n1, n2)
}

fn check_against_reference(
    what: &str,
    lists: &NeighbourLists,
    pos: &[f32],
    active: &[u32],
    l: f32,
) {
    let n = lists.n;
    for e in 0..lists.num_envs {
        let (r1, r2) = reference(
            &pos[2 * n * e..2 * n * (e + 1)],
            &active[n * e..n * (e + 1)],
            n,
            l,
        );
        for i in 0..n {
            let row = e * n + i;
            assert_eq!(lists.n1(row), &r1[i][..], "{what}: N1 of env {e} agent {i}");
            assert_eq!(lists.n2(row), &r2[i][..], "{what}: N2 of env {e} agent {i}");
            let k = lists.k;
            let pad1 = &lists.n1_idx[row * k + r1[i].len()..(row + 1) * k];
            let pad2 = &lists.n2_idx[row * k + r2[i].len()..(row + 1) * k];
            assert!(
                pad1.iter().chain(pad2).all(|&x| x == PAD),
                "{what}: padding of env {e} agent {i}"
            );
        }
    }
}

#[test]
fn graph_matches_bruteforce() {
    let mut checked_links = 0usize;
    for (s, &(e, n)) in [(13, 1), (13, 2), (29, 10), (17, 20), (7, 32)]
        .iter()
        .enumerate()
    {
        let (pos, active) = scene(100 + s as u64, e, n);
        for &l in RANGES {
            let mut lists = NeighbourLists::new(e, n);
            lists.build(&pos, &active, l);
            check_against_reference(&format!("E={e} N={n} L={l}"), &lists, &pos, &active, l);
            checked_links += lists.n1_count.iter().sum::<u32>() as usize;
        }
    }
    assert!(checked_links > 1000, "the scenes must contain links");
}

#[test]
fn graph_properties() {
    let (e, n) = (31, 20);
    let (pos, active) = scene(7, e, n);
    let mut prev: Option<NeighbourLists> = None;
    for &l in RANGES {
        let mut g = NeighbourLists::new(e, n);
        g.build(&pos, &active, l);
        for env in 0..e {
            let act = |i: usize| active[env * n + i] != 0;
            let n_active = (0..n).filter(|&i| act(i)).count();
            for i in 0..n {
                let row = env * n + i;
                let (n1, n2) = (g.n1(row), g.n2(row));
                assert!(n1.windows(2).all(|w| w[0] < w[1]), "N1 ascending");
                assert!(n2.windows(2).all(|w| w[0] < w[1]), "N2 ascending");
                assert!(
                    !n1.contains(&(i as u32)) && !n2.contains(&(i as u32)),
                    "self excluded"
                );
                assert!(n1.iter().all(|j| !n2.contains(j)), "N1 ∩ N2 = ∅");
                assert!(
                    n1.iter().chain(n2).all(|&j| act(j as usize)),
                    "only active agents"
                );
                if !act(i) {
                    assert!(
                        n1.is_empty() && n2.is_empty(),
                        "inactive agent has no lists"
                    );
                }
                for &j in n1 {
                    assert!(
                        g.n1(env * n + j as usize).contains(&(i as u32)),
                        "N1 symmetric"
                    );
                }
                for &k in n2 {
                    // k is a neighbour of some one-hop neighbour of i
                    assert!(n1.iter().any(|&j| g.n1(env * n + j as usize).contains(&k)));
                }
                if l == 0.0 {
                    assert!(n1.is_empty() && n2.is_empty(), "L = 0: nobody");
                }
                if l == f32::INFINITY && act(i) {
                    assert_eq!(n1.len(), n_active - 1, "L = ∞: every other active agent");
                    assert!(n2.is_empty(), "L = ∞: nothing left for two hops");
                }
                if let Some(p) = &prev {
                    assert!(p.n1(row).iter().all(|j| n1.contains(j)), "N1 grows with L");
                }
            }
        }
        prev = Some(g);
    }
}

/// Chain 0–1–2–3 on the x axis at unit spacing with L = 1 (distance exactly L is in range).
#[test]
fn graph_chain_hand_built() {
    let pos = vec![0.0, 0.0, 1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
    let active = vec![1u32; 4];
    let mut g = NeighbourLists::new(1, 4);
    g.build(&pos, &active, 1.0);
    let n1: Vec<&[u32]> = (0..4).map(|i| g.n1(i)).collect();
    let n2: Vec<&[u32]> = (0..4).map(|i| g.n2(i)).collect();
    assert_eq!(n1, vec![&[1][..], &[0, 2], &[1, 3], &[2]]);
    assert_eq!(n2, vec![&[2][..], &[3], &[0], &[1]]);
    assert_eq!(&g.n1_idx[..3], &[1, PAD, PAD]);

    // Costs with D = 128: w = 32·128 = 4096 bits. Σ|N1| = 1 + 2 + 2 + 1 = 6.
    // Cost1 = 6·4096 = 24576 bits; GNN Cost2 = Cost1 = 24576.
    // z = (1, 0, 1, 0): AC2C Cost2 = (|N2(0)| + |N2(2)|)·2·4096 = 2·8192 = 16384 bits.
    // One step, one env, reported in 1e5 bits: 0.24576 and 0.16384; opening rate 2/4.
    let w = msg_bits(128);
    assert_eq!(w, 4096.0);
    let z = [1.0f32, 0.0, 1.0, 0.0];
    let mut cc = CommCounts::default();
    cc.accumulate(&g.n1_count, &g.n2_count, &z, &active);
    assert_eq!(
        cc,
        CommCounts {
            n1: 6,
            n2_open: 2,
            n2_all: 4,
            opened: 2,
            agents: 4,
            steps: 1
        }
    );
    let r = cc.report(w, 1);
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    assert!(close(r.cost1, 0.24576), "{r:?}");
    assert!(close(r.cost2_gnn, 0.24576), "{r:?}");
    assert!(close(r.cost2_ac2c, 0.16384), "{r:?}");
    assert!(close(r.cost2_ac2c_open, 4.0 * 8192.0 / 1e5), "{r:?}");
    assert!(close(r.total_ac2c, 0.4096), "{r:?}");
    assert!(close(r.total_gnn, 0.49152), "{r:?}");
    assert!(close(r.opening_rate, 0.5), "{r:?}");
    // A second identical step in a 2-env accounting halves nothing per env-step: same report
    // for (2 steps, E = 1); over E = 2 envs of which one is this chain, per env halves.
    let mut cc2 = cc;
    cc2.accumulate(&g.n1_count, &g.n2_count, &z, &active);
    assert!(close(cc2.report(w, 1).cost1, 0.24576));
    assert!(close(cc.report(w, 2).cost1, 0.12288));

    // Agent 2 leaves: 0–1 and 3 alone; no two-hop paths.
    let active2 = vec![1, 1, 0, 1];
    g.build(&pos, &active2, 1.0);
    let n1: Vec<&[u32]> = (0..4).map(|i| g.n1(i)).collect();
    assert_eq!(n1, vec![&[1][..], &[0], &[], &[]]);
    assert!(g.n2_count.iter().all(|&c| c == 0));
    // Just under the spacing: nobody; two spacings: N1 = the two nearest on each side.
    g.build(&pos, &active, 0.999_999);
    assert!(g.n1_count.iter().all(|&c| c == 0));
    g.build(&pos, &active, 2.0);
    assert_eq!(g.n1(0), &[1, 2]);
    assert_eq!(g.n2(0), &[3]);
    assert_eq!(g.n1(1), &[0, 2, 3]);
    assert!(g.n2(1).is_empty());

    // The same chain on the GPU.
    let Some(gpu) = gpu("graph_chain_hand_built") else {
        return;
    };
    let gl = GpuNeighbourLists::new(&gpu, 1, 4);
    gl.build(
        &gpu,
        &gpu.upload(&pos, "pos"),
        &gpu.upload(&active, "active"),
        1.0,
    );
    gl.accumulate_cost(&gpu, &gpu.upload(&z, "z"), &gpu.upload(&active, "active"));
    let mut cpu = NeighbourLists::new(1, 4);
    cpu.build(&pos, &active, 1.0);
    assert_equal_u32("n1_idx", &gpu.read_u32(&gl.n1_idx), &cpu.n1_idx, &[]);
    assert_equal_u32("n2_idx", &gpu.read_u32(&gl.n2_idx), &cpu.n2_idx, &[]);
    assert_eq!(gl.read_counts(&gpu), cc);
}

#[test]
fn dist2_is_contraction_proof() {
    // dist2 must give the same bits whether or not a compiler fuses a·b + c into fma(a, b, c):
    // every product in it is exact. Check the products are exact (in f64) and that every fused
    // variant (f32::mul_add is a true fma) equals the unfused one, and that dist2 is within a few
    // ulps of the exact squared length.
    let mut r = rng(11);
    for t in 0..200_000 {
        let scale = [1e-6f32, 1e-3, 0.1, 1.0, 3.0, 100.0][t % 6];
        let dx = r.random_range(-1.0..1.0f32) * scale;
        let dy = r.random_range(-1.0..1.0f32) * scale;
        let split = |d: f32| {
            let hi = f32::from_bits(d.to_bits() & 0xFFFF_F000);
            (hi, d - hi)
        };
        let (hx, lx) = split(dx);
        let (hy, ly) = split(dy);
        for (a, b) in [
            (hx, hx),
            (hx + hx, lx),
            (lx, lx),
            (hy, hy),
            (hy + hy, ly),
            (ly, ly),
        ] {
            assert_eq!(
                (a * b) as f64,
                a as f64 * b as f64,
                "product {a}·{b} not exact"
            );
        }
        let fused = |h: f32, l: f32| h.mul_add(h, (h + h).mul_add(l, l * l));
        let fused2 = |h: f32, l: f32| h.mul_add(h, l.mul_add(l, (h + h) * l));
        let want = dist2(dx, dy);
        assert_eq!(fused(hx, lx) + fused(hy, ly), want);
        assert_eq!(fused2(hx, lx) + fused2(hy, ly), want);
        let exact = (dx as f64).powi(2) + (dy as f64).powi(2);
        assert!(
            ((want as f64) - exact).abs() <= 4.0 * f32::EPSILON as f64 * exact,
            "dist2({dx}, {dy}) = {want}, exact {exact}"
        );
    }
}

fn dims(e: usize, n: usize, k: usize) -> [(&'static str, usize); 3] {
    [("env", e), ("agent", n), ("slot", k)]
}

#[test]
fn graph_build_matches_cpu() {
    let Some(g) = gpu("graph_build_matches_cpu") else {
        return;
    };
    for (s, &(e, n)) in [(67, 10), (67, 20), (3, 1), (5, 2), (9, 32), (131, 7)]
        .iter()
        .enumerate()
    {
        let (pos, active) = scene(300 + s as u64, e, n);
        let (pb, ab) = (g.upload(&pos, "pos"), g.upload(&active, "active"));
        let gl = GpuNeighbourLists::new(&g, e, n);
        let mut cpu = NeighbourLists::new(e, n);
        let mut counts = CommCounts::default();
        let mut r = rng(400 + s as u64);
        for &l in RANGES {
            cpu.build(&pos, &active, l);
            gl.build(&g, &pb, &ab, l);
            let k = cpu.k;
            let what = format!("E={e} N={n} L={l}");
            assert_equal_u32(
                &format!("{what} n1_idx"),
                &g.read_u32(&gl.n1_idx),
                &cpu.n1_idx,
                &dims(e, n, k),
            );
            assert_equal_u32(
                &format!("{what} n2_idx"),
                &g.read_u32(&gl.n2_idx),
                &cpu.n2_idx,
                &dims(e, n, k),
            );
            assert_equal_u32(
                &format!("{what} n1_count"),
                &g.read_u32(&gl.n1_count),
                &cpu.n1_count,
                &dims(e, n, 1),
            );
            assert_equal_u32(
                &format!("{what} n2_count"),
                &g.read_u32(&gl.n2_count),
                &cpu.n2_count,
                &dims(e, n, 1),
            );
            let z: Vec<f32> = (0..e * n)
                .map(|_| (r.random::<f32>() < 0.4) as u32 as f32)
                .collect();
            counts.accumulate(&cpu.n1_count, &cpu.n2_count, &z, &active);
            gl.accumulate_cost(&g, &g.upload(&z, "z"), &ab);
        }
        assert_eq!(gl.read_counts(&g), counts, "E={e} N={n}: cost counters");
        gl.clear_counts(&g);
        assert_eq!(gl.read_counts(&g), CommCounts::default(), "cleared");
    }
}

#[test]
fn cost_counters_carry_into_the_high_word() {
    // Start the device accumulator 5 below 2^32 in every low word: the next step must carry.
    let Some(g) = gpu("cost_counters_carry_into_the_high_word") else {
        return;
    };
    let (e, n) = (67, 10);
    let (pos, active) = scene(9, e, n);
    let mut cpu = NeighbourLists::new(e, n);
    cpu.build(&pos, &active, 1.0);
    let z: Vec<f32> = (0..e * n).map(|i| (i % 3 == 0) as u32 as f32).collect();
    let mut want = CommCounts::default();
    want.accumulate(&cpu.n1_count, &cpu.n2_count, &z, &active);
    let ab = g.upload(&active, "active");
    let gl = GpuNeighbourLists::new(&g, e, n);
    gl.build(&g, &g.upload(&pos, "pos"), &ab, 1.0);
    let start = u32::MAX - 4;
    let mut init = [0u32; CommCounts::WORDS];
    for w in (0..CommCounts::WORDS).step_by(2) {
        init[w] = start;
        init[w + 1] = 7;
    }
    g.write(&gl.acc, &init);
    gl.accumulate_cost(&g, &g.upload(&z, "z"), &ab);
    let base = start as u64 + (7u64 << 32);
    let got = gl.read_counts(&g);
    assert_eq!(got.n1, base + want.n1);
    assert_eq!(got.n2_open, base + want.n2_open);
    assert_eq!(got.n2_all, base + want.n2_all);
    assert_eq!(got.opened, base + want.opened);
    assert_eq!(got.agents, base + want.agents);
    assert_eq!(got.steps, base + 1);
    assert!(
        want.n1 > 5 && want.agents > 5,
        "the step must wrap the low words"
    );
}

#[test]
fn graph_free_function_matches_owned_lists() {
    // graph::build (slices) and NeighbourLists::build agree, and rebuilding overwrites stale
    // entries (a dense graph followed by an empty one).
    let (e, n) = (10, 12);
    let (pos, active) = scene(5, e, n);
    let mut lists = NeighbourLists::new(e, n);
    lists.build(&pos, &active, f32::INFINITY);
    lists.build(&pos, &active, 0.4);
    let k = n - 1;
    let (mut i1, mut c1, mut i2, mut c2) = (
        vec![0; e * n * k],
        vec![0; e * n],
        vec![0; e * n * k],
        vec![0; e * n],
    );
    graph::build(&pos, &active, e, n, 0.4, &mut i1, &mut c1, &mut i2, &mut c2);
    assert_eq!(
        (i1, c1, i2, c2),
        (
            lists.n1_idx.clone(),
            lists.n1_count.clone(),
            lists.n2_idx.clone(),
            lists.n2_count.clone()
        )
    );
    check_against_reference("rebuilt", &lists, &pos, &active, 0.4);
}
