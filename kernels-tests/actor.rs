//! A small AC2C actor (DESIGN §2) composed from the engine's kernels: forward and backward on
//! the GPU equal the CPU backend, every activation and every parameter gradient, for the three
//! gate modes; and the gate really gates (closed rows have c2 = 0, their round two is skipped).

mod common;
use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend, ParamLayout};
use ac2c_gpu::model::actor::{self, Actor, ActorActs, ActorDims, Comm, Gate, LabelAct, Lists};
use ac2c_gpu::model::init::init_uniform;
use common::*;

const E: usize = 7;

/// Brute-force one- and two-hop lists (DESIGN §5) from random positions: idx [B, K] padded with
/// u32::MAX, count [B].
fn lists(n: usize, range: f32, seed: u64) -> [Vec<u32>; 4] {
    let k = n - 1;
    let mut r = rng(seed);
    let pos = uniform(&mut r, E * n * 2, -1.0, 1.0);
    let near = |e: usize, i: usize, j: usize| {
        let (a, b) = (2 * (e * n + i), 2 * (e * n + j));
        let (dx, dy) = (pos[a] - pos[b], pos[a + 1] - pos[b + 1]);
        i != j && dx * dx + dy * dy <= range * range
    };
    let (mut i1, mut c1, mut i2, mut c2) = (
        vec![u32::MAX; E * n * k],
        vec![0; E * n],
        vec![u32::MAX; E * n * k],
        vec![0; E * n],
    );
    for e in 0..E {
        for i in 0..n {
            let row = e * n + i;
            let n1: Vec<usize> = (0..n).filter(|&j| near(e, i, j)).collect();
            let n2: Vec<usize> = (0..n)
                .filter(|&j| j != i && !n1.contains(&j) && n1.iter().any(|&m| near(e, m, j)))
                .collect();
            for (s, &j) in n1.iter().enumerate() {
                i1[row * k + s] = j as u32;
            }
            for (s, &j) in n2.iter().enumerate() {
                i2[row * k + s] = j as u32;
            }
            c1[row] = n1.len() as u32;
            c2[row] = n2.len() as u32;
        }
    }
    [i1, c1, i2, c2]
}

/// The four list arrays of [`lists`] on the device (n1_idx, n1_count, n2_idx, n2_count).
fn upload_lists<B: Backend>(be: &B, l: &[Vec<u32>; 4]) -> Vec<B::Buf> {
    l.iter().map(|v| be.upload_u32(v, "list")).collect()
}

/// The [`Lists`] view of [`upload_lists`]'s buffers.
fn lists_of<B: Backend>(lb: &[B::Buf]) -> Lists<'_, B::Buf> {
    Lists {
        n1_idx: &lb[0],
        n1_count: &lb[1],
        n2_idx: &lb[2],
        n2_count: &lb[3],
    }
}

struct Run<B: Backend> {
    acts: ActorActs<B>,
    grads: Vec<f32>,
}

#[allow(clippy::too_many_arguments)]
fn run<B: Backend>(
    be: &B,
    dims: ActorDims,
    params: &[f32],
    obs: &[f32],
    h: &[f32],
    l: &[Vec<u32>; 4],
    gate: Gate,
    dy: &[f32],
    dv: &[f32],
    dlogit: &[f32],
) -> Run<B> {
    let rows = E * dims.agents;
    let flat = be.upload(params, "params");
    let a = Actor::new(be, "actor", dims, &flat);
    let grads = be.zeros(params.len(), "grads");
    let gv = a.grad_views(be, &grads);
    let (obs, h) = (be.upload(obs, "obs"), be.upload(h, "h"));
    let lb = upload_lists(be, l);
    let lists = lists_of::<B>(&lb);
    let mut acts = a.alloc_acts(be, rows);
    let s = a.alloc_grad_scratch(be, rows);
    a.forward(be, &obs, &h, &lists, gate, &mut acts);
    let (dy, dv, dl) = (
        be.upload(dy, "dy"),
        be.upload(dv, "dvalue"),
        be.upload(dlogit, "dlogit"),
    );
    a.backward(
        be,
        &obs,
        &h,
        &lists,
        &acts,
        &dy,
        dims.value_head.then_some(&dv),
        &gv,
        &s,
    );
    a.controller_backward(be, &acts, &dl, &gv, &s);
    let grads = be.read(&grads);
    Run { acts, grads }
}

fn named_acts<B: Backend>(be: &B, a: &ActorActs<B>) -> Vec<(String, Vec<f32>)> {
    a.named()
        .into_iter()
        .map(|(name, b)| (name, be.read(b)))
        .collect()
}

/// A threshold in the widest gap of the CPU's p values around their median, so that rounding
/// differences between backends cannot flip a gate.
fn threshold_in_gap(p: &[f32]) -> f32 {
    let mut s = p.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).expect("finite p"));
    let (lo, hi) = (s.len() / 4, 3 * s.len() / 4);
    let (mut best, mut t) = (0.0, s[s.len() / 2]);
    for i in lo..hi {
        if s[i + 1] - s[i] > best {
            best = s[i + 1] - s[i];
            t = 0.5 * (s[i] + s[i + 1]);
        }
    }
    assert!(
        best > 1e-4,
        "p values too clustered to place a robust threshold"
    );
    t
}

/// Parameters (PyTorch's init scaled ×3 so activations and gates are far from trivially small),
/// obs and h in [−1, 1] for E envs of `dims`, and the RNG to draw more from.
fn actor_inputs(dims: ActorDims, seed: u64) -> (Vec<f32>, Vec<f32>, Vec<f32>, rand::rngs::StdRng) {
    let rows = E * dims.agents;
    let layout = actor::layout("actor", &dims);
    let params = init_uniform(&layout, seed as u32, |name, _| {
        3.0 * actor::init_bound("actor", &dims, name)
    });
    let mut r = rng(seed);
    let obs = uniform(&mut r, rows * dims.obs, -1.0, 1.0);
    let h = uniform(&mut r, rows * dims.hidden, -1.0, 1.0);
    (params, obs, h, r)
}

fn check(dims: ActorDims, seed: u64) {
    let Some(g) = gpu("actor_forward_backward_matches_cpu") else {
        return;
    };
    let gpu_be = GpuBackend::new(g);
    let cpu_be = CpuBackend::new();
    let rows = E * dims.agents;
    let layout = actor::layout("actor", &dims);
    let (params, obs, h, mut r) = actor_inputs(dims, seed);
    let dy = uniform(&mut r, rows * dims.actions, -1.0, 1.0);
    let dv = uniform(&mut r, rows, -1.0, 1.0);
    let dl = uniform(&mut r, rows, -1.0, 1.0);
    let l = lists(dims.agents, 0.8, seed + 1);
    assert!(
        l[1].contains(&0) && l[3].iter().any(|&c| c > 0),
        "want isolated agents and two-hop links"
    );

    // The gate threshold from a first CPU pass.
    let probe = run(
        &cpu_be,
        dims,
        &params,
        &obs,
        &h,
        &l,
        Gate::Open,
        &dy,
        &dv,
        &dl,
    );
    let t = threshold_in_gap(&cpu_be.read(&probe.acts.p));

    for gate in [Gate::Learned { threshold: t }, Gate::Open, Gate::Closed] {
        let c = run(&cpu_be, dims, &params, &obs, &h, &l, gate, &dy, &dv, &dl);
        let gr = run(&gpu_be, dims, &params, &obs, &h, &l, gate, &dy, &dv, &dl);
        // Activations at the engine's default f32 tolerance (measured max error ~1.5e-6 through
        // all eight layers); parameter gradients are sums over the B rows: atol_for_sum(B).
        let atol = ATOL;
        for ((name, want), (_, got)) in named_acts(&cpu_be, &c.acts)
            .into_iter()
            .zip(named_acts(&gpu_be, &gr.acts))
        {
            let err = assert_close(&format!("{gate:?} {name}"), &got, &want, &[], atol, RTOL);
            eprintln!("  {gate:?} {name}: max err {err:e}");
        }
        let z = cpu_be.read(&c.acts.z);
        let c2 = cpu_be.read(&c.acts.c2);
        let open = z.iter().filter(|&&v| v == 1.0).count();
        match gate {
            Gate::Learned { .. } => assert!(
                open > 0 && open < rows,
                "learned gate should open some rows, not all"
            ),
            Gate::Open => assert_eq!(open, rows),
            Gate::Closed => assert_eq!(open, 0),
        }
        for (row, &zv) in z.iter().enumerate() {
            if zv == 0.0 {
                assert!(
                    c2[row * dims.hidden..(row + 1) * dims.hidden]
                        .iter()
                        .all(|&v| v == 0.0),
                    "closed row {row} has c2 ≠ 0"
                );
            }
        }
        for e in layout.entries() {
            let (want, got) = (
                &c.grads[e.offset..e.offset + e.len],
                &gr.grads[e.offset..e.offset + e.len],
            );
            let err = assert_close(
                &format!("{gate:?} grad {}", e.name),
                got,
                want,
                &[],
                atol_for_sum(rows),
                RTOL,
            );
            eprintln!("  {gate:?} grad {}: max err {err:e}", e.name);
            // Every parameter the gate mode reaches gets a non-zero gradient.
            let reached = !(gate == Gate::Closed && e.name.contains("round2"));
            if reached {
                assert!(
                    want.iter().any(|&v| v != 0.0),
                    "{gate:?}: gradient of {} is all zero",
                    e.name
                );
            } else {
                assert!(
                    want.iter().all(|&v| v == 0.0),
                    "{gate:?}: closed gate but {} has a gradient",
                    e.name
                );
            }
        }
    }
}

#[test]
fn actor_forward_backward_matches_cpu() {
    // DDPG-style actor (U = 2 forces), hidden size off the 4-wide tiles.
    check(actor_shapes()[0], 11);
}

#[test]
fn actor_with_value_head_matches_cpu() {
    // REINFORCE-style actor (gas/brake logits + value), the model's D = 128, vec4 matmul paths.
    check(actor_shapes()[1], 12);
}

/// Σ dy ⊙ y + Σ dv ⊙ value (the policy-path loss whose gradient `backward` computes) and
/// Σ dl ⊙ logit (the controller's), for given parameters, on the CPU backend, with the gate z
/// the forward ran with.
#[allow(clippy::too_many_arguments)]
fn losses(
    dims: ActorDims,
    params: &[f32],
    obs: &[f32],
    h: &[f32],
    l: &[Vec<u32>; 4],
    gate: Gate,
    dy: &[f32],
    dv: &[f32],
    dl: &[f32],
) -> (f64, f64, Vec<f32>) {
    let be = CpuBackend::new();
    let r = run(&be, dims, params, obs, h, l, gate, dy, dv, dl);
    let dot32 = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| *x as f64 * *y as f64)
            .sum::<f64>()
    };
    let mut lp = dot32(&be.read(&r.acts.y), dy);
    if let Some(v) = &r.acts.value {
        lp += dot32(&be.read(v), dv);
    }
    (lp, dot32(&be.read(r.acts.logit()), dl), be.read(&r.acts.z))
}

/// The composition is right, not only equal on both backends: for each parameter tensor, the
/// directional derivative by central differences (f32 forwards) along two unit directions — the
/// tensor's own gradient and a random one — matches ⟨gradient, direction⟩ from the hand-written
/// backward to 2 % of ‖gradient‖ (the largest any unit direction can give). The f32 loss has
/// noise ~1e-5 and ReLU kinks bound how small and how large ε can be; ε = 1e-3 sits between.
/// Under the learned gate (threshold in a gap of p: some rows open, some shut) a policy-path
/// direction whose ±ε moves a gate is skipped (the loss jumps there), and most must not be.
#[test]
fn actor_backward_is_the_gradient_of_forward() {
    let dims = ActorDims {
        agents: 4,
        obs: 7,
        hidden: 12,
        actions: 2,
        value_head: true,
        comm: Comm::Ac2c,
    };
    let rows = E * dims.agents;
    let layout = actor::layout("actor", &dims);
    let params = init_uniform(&layout, 5, |name, _| {
        2.0 * actor::init_bound("actor", &dims, name)
    });
    let mut r = rng(21);
    let obs = uniform(&mut r, rows * dims.obs, -1.0, 1.0);
    let h = uniform(&mut r, rows * dims.hidden, -1.0, 1.0);
    let dy = uniform(&mut r, rows * dims.actions, -1.0, 1.0);
    let dv = uniform(&mut r, rows, -1.0, 1.0);
    let dl = uniform(&mut r, rows, -1.0, 1.0);
    let l = lists(dims.agents, 0.9, 22);
    let unit = |v: Vec<f64>| {
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-30);
        v.into_iter().map(|x| x / n).collect::<Vec<f64>>()
    };
    // Third case: round one's Wq, Wk at 4× (sharp attention), so that its scores' gradient
    // (through q' and through the keys, which are c0 itself) weighs in the encoder's and the
    // GRU's gradients.
    let mut sharp = params.clone();
    for e in layout.entries() {
        if e.name.ends_with("round1.wq") || e.name.ends_with("round1.wk") {
            for x in &mut sharp[e.offset..e.offset + e.len] {
                *x *= 4.0;
            }
        }
    }
    let learned = {
        let be = CpuBackend::new();
        let r = run(&be, dims, &params, &obs, &h, &l, Gate::Open, &dy, &dv, &dl);
        Gate::Learned {
            threshold: threshold_in_gap(&be.read(&r.acts.p)),
        }
    };
    let (mut checked, mut skipped) = (0, 0);
    for (gate, params) in [
        (Gate::Open, &params),
        (Gate::Closed, &params),
        (Gate::Open, &sharp),
        (learned, &params),
    ] {
        let be = CpuBackend::new();
        let base = run(&be, dims, params, &obs, &h, &l, gate, &dy, &dv, &dl);
        let (grads, z0) = (base.grads, be.read(&base.acts.z));
        if let Gate::Learned { .. } = gate {
            let open = z0.iter().filter(|&&z| z == 1.0).count();
            assert!(
                0 < open && open < rows,
                "learned gate: {open} of {rows} open"
            );
        }
        for e in layout.entries() {
            if gate == Gate::Closed && e.name.contains("round2") {
                continue;
            }
            let g: Vec<f64> = grads[e.offset..e.offset + e.len]
                .iter()
                .map(|&x| x as f64)
                .collect();
            let gnorm = g.iter().map(|x| x * x).sum::<f64>().sqrt();
            let random: Vec<f64> = uniform(&mut r, e.len, -1.0, 1.0)
                .iter()
                .map(|&x| x as f64)
                .collect();
            for (what, dir) in [("gradient", unit(g.clone())), ("random", unit(random))] {
                let eps = 1e-3;
                let shifted = |sign: f64| {
                    let mut p = params.clone();
                    for (x, d) in p[e.offset..e.offset + e.len].iter_mut().zip(&dir) {
                        *x = (*x as f64 + sign * eps * d) as f32;
                    }
                    losses(dims, &p, &obs, &h, &l, gate, &dy, &dv, &dl)
                };
                let (plus, minus) = (shifted(1.0), shifted(-1.0));
                let controller = e.name.contains("controller");
                if !controller && (plus.2 != z0 || minus.2 != z0) {
                    skipped += 1;
                    continue;
                }
                checked += 1;
                let pick = |v: (f64, f64, Vec<f32>)| if controller { v.1 } else { v.0 };
                let numeric = (pick(plus) - pick(minus)) / (2.0 * eps);
                let analytic: f64 = g.iter().zip(&dir).map(|(a, b)| a * b).sum();
                let err = (numeric - analytic).abs() / gnorm.max(1e-3);
                assert!(
                    err < 2e-2,
                    "{gate:?} {} along the {what} direction: numeric {numeric:e} vs analytic {analytic:e} (‖g‖ {gnorm:e}, err {err:e})",
                    e.name
                );
            }
        }
    }
    assert!(
        skipped * 10 <= checked,
        "{skipped} directions moved a gate, {checked} checked: the threshold's gap is too small"
    );
    eprintln!("  {checked} directions checked, {skipped} skipped (a gate moved)");
}

/// Under the learned gate round two projects only the open rows: q' = (Wk2ᵀ Wq2) c1 there
/// (against its definition in f64) and 0 elsewhere, the sum Σ α c1 0 on the shut rows; c2
/// equals a dense unfolded round two (q, k, v projected on every row, then the gated attention)
/// on the same c1.
/// A small AC2C actor with weights at 3× their init bound (so the gate and round two move the
/// outputs) on random inputs, with [`lists`] at range 0.7: what the gate and label tests share.
struct GateCase<B: Backend> {
    dims: ActorDims,
    layout: ParamLayout,
    params: Vec<f32>,
    /// The device copies of the lists ([`lists`]).
    lb: Vec<B::Buf>,
    a: Actor<B>,
    obs: B::Buf,
    h: B::Buf,
}

fn gate_case<B: Backend>(be: &B, actions: usize, seed: u64) -> GateCase<B> {
    let dims = ActorDims {
        agents: 6,
        obs: 9,
        hidden: 20,
        actions,
        value_head: false,
        comm: Comm::Ac2c,
    };
    let rows = E * dims.agents;
    let layout = actor::layout("actor", &dims);
    let params = init_uniform(&layout, seed as u32, |name, _| {
        3.0 * actor::init_bound("actor", &dims, name)
    });
    let mut r = rng(seed);
    let obs = uniform(&mut r, rows * dims.obs, -1.0, 1.0);
    let h = uniform(&mut r, rows * dims.hidden, -1.0, 1.0);
    let l = lists(dims.agents, 0.7, seed + 1);
    let flat = be.upload(&params, "params");
    GateCase {
        dims,
        layout,
        params,
        lb: upload_lists(be, &l),
        a: Actor::new(be, "actor", dims, &flat),
        obs: be.upload(&obs, "obs"),
        h: be.upload(&h, "h"),
    }
}

fn check_learned_gate_rows<B: Backend>(be: &B, seed: u64) {
    let GateCase {
        dims,
        layout,
        params,
        lb,
        a,
        obs: ob,
        h: hb,
    } = gate_case(be, 2, seed);
    let (n, d, k) = (dims.agents, dims.hidden, dims.agents - 1);
    let rows = E * n;
    let lists = lists_of::<B>(&lb);
    let mut acts = a.alloc_acts(be, rows);
    a.forward(be, &ob, &hb, &lists, Gate::Open, &mut acts);
    // A threshold that opens about a sixth of the rows, in a gap of the p values.
    let mut p = be.read(&acts.p);
    p.sort_by(|x, y| x.partial_cmp(y).unwrap());
    let at = rows - rows / 6;
    let t = 0.5 * (p[at - 1] + p[at]);
    assert!(p[at] - p[at - 1] > 1e-5, "p too clustered");
    a.forward(
        be,
        &ob,
        &hb,
        &lists,
        Gate::Learned { threshold: t },
        &mut acts,
    );
    let named: std::collections::HashMap<String, Vec<f32>> = acts
        .named()
        .into_iter()
        .map(|(name, b)| (name, be.read(b)))
        .collect();
    let z = &named["z"];
    let open = z.iter().filter(|&&v| v == 1.0).count();
    assert!(
        0 < open && open < rows,
        "want open and shut rows: {open} of {rows}"
    );
    // The dense round two on the same c1 (every row projected, the unfolded q, k, v).
    let c1 = be.upload(&named["c1"], "c1");
    let w = |name: &str| {
        let e = layout.entry(&format!("actor.round2.{name}"));
        be.upload(&params[e.offset..e.offset + e.len], name)
    };
    let dense: Vec<B::Buf> = ["wq", "wk", "wv"]
        .iter()
        .map(|name| {
            let y = be.zeros(rows * d, "dense");
            be.linear_forward(&c1, &w(name), None, &y, rows, d, d);
            y
        })
        .collect();
    // q' = (Wk2ᵀ Wq2) c1 on the open rows, 0 elsewhere: q'_i · c1_j = q_i · k_j.
    let (wq, wk) = (be.read(&w("wq")), be.read(&w("wk")));
    let c1h = &named["c1"];
    let want_q: Vec<f32> = (0..rows * d)
        .map(|x| {
            let (row, o) = (x / d, x % d);
            if z[row] == 0.0 {
                return 0.0;
            }
            (0..d)
                .map(|i| {
                    let m: f64 = (0..d)
                        .map(|r| wk[r * d + o] as f64 * wq[r * d + i] as f64)
                        .sum();
                    m * c1h[row * d + i] as f64
                })
                .sum::<f64>() as f32
        })
        .collect();
    let got_q = &named["round2.q"];
    assert_close(
        "round2.q",
        got_q,
        &want_q,
        &[("row", rows), ("ch", d)],
        ATOL,
        RTOL,
    );
    for (t, got) in [("q", got_q), ("sum", &named["round2.sum"])] {
        for row in (0..rows).filter(|&row| z[row] == 0.0) {
            assert!(
                got[row * d..(row + 1) * d].iter().all(|&v| v == 0.0),
                "round2.{t} row {row}: not 0 on a shut row"
            );
        }
    }
    let (c2, sc, wt) = (
        be.zeros(rows * d, "c2"),
        be.zeros(rows * (k + 1), "s"),
        be.zeros(rows * (k + 1), "w"),
    );
    let zb = be.upload(z, "z");
    be.attention_forward(
        &dense[0],
        &dense[1],
        &dense[2],
        &lb[2],
        &lb[3],
        Some(&zb),
        &c2,
        &sc,
        &wt,
        n,
        k,
        d,
    );
    assert_close(
        "c2",
        &named["c2"],
        &be.read(&c2),
        &[("row", rows), ("ch", d)],
        ATOL,
        RTOL,
    );
}

#[test]
fn learned_gate_projects_only_the_open_rows() {
    check_learned_gate_rows(&CpuBackend::new(), 31);
    if let Some(g) = gpu("learned_gate_projects_only_the_open_rows") {
        check_learned_gate_rows(&GpuBackend::new(g), 31);
    }
}

/// The controller's labels against their definition: a_II from the forward with every gate
/// open, a_I from the forward with every gate shut, label = 1[‖a_I − a_II‖ > t], whatever gate
/// the forward the labels read ran with (the labels compute only the pass that forward did not
/// run), for both action maps.
fn check_labels<B: Backend>(be: &B, seed: u64) {
    let GateCase {
        dims,
        lb,
        a,
        obs: ob,
        h: hb,
        ..
    } = gate_case(be, 3, seed);
    let (n, u) = (dims.agents, dims.actions);
    let rows = E * n;
    let lists = lists_of::<B>(&lb);
    let mut acts = a.alloc_acts(be, rows);
    a.forward(be, &ob, &hb, &lists, Gate::Open, &mut acts);
    let (y_open, p) = (be.read(&acts.y), be.read(&acts.p));
    a.forward(be, &ob, &hb, &lists, Gate::Closed, &mut acts);
    let y_shut = be.read(&acts.y);
    // A gate threshold that opens about half the rows, in a gap of the p values.
    let t_gate = threshold_in_gap(&p);
    let gates = [
        Gate::Open,
        Gate::Closed,
        Gate::Learned { threshold: t_gate },
    ];
    for act in [LabelAct::Tanh, LabelAct::Softmax] {
        let map = |y: &[f32]| -> Vec<f64> {
            y.chunks_exact(u)
                .flat_map(|row| {
                    let row: Vec<f64> = row.iter().map(|&x| x as f64).collect();
                    match act {
                        LabelAct::Tanh => row.iter().map(|x| x.tanh()).collect::<Vec<_>>(),
                        LabelAct::Softmax => {
                            let m = row.iter().cloned().fold(f64::MIN, f64::max);
                            let e: Vec<f64> = row.iter().map(|x| (x - m).exp()).collect();
                            let s: f64 = e.iter().sum();
                            e.iter().map(|x| x / s).collect()
                        }
                    }
                })
                .collect()
        };
        let (a2, a1) = (map(&y_open), map(&y_shut));
        let dist: Vec<f32> = (0..rows)
            .map(|r| {
                let s: f64 = (0..u)
                    .map(|c| (a2[r * u + c] - a1[r * u + c]).powi(2))
                    .sum();
                s.sqrt() as f32
            })
            .collect();
        // A label threshold in a gap of the distances, so rounding cannot flip a label.
        let t = threshold_in_gap(&dist);
        let want: Vec<f32> = dist.iter().map(|&x| (x > t) as u8 as f32).collect();
        let ones = want.iter().filter(|&&x| x == 1.0).count();
        assert!(
            0 < ones && ones < rows,
            "labels all alike: {ones} of {rows}"
        );
        for gate in gates {
            // Fresh activations: nothing (a fold, a kept head share) left over from another
            // gate's forward.
            let mut acts = a.alloc_acts(be, rows);
            a.forward(be, &ob, &hb, &lists, gate, &mut acts);
            if let Gate::Learned { .. } = gate {
                let open = be.read(&acts.z).iter().filter(|&&z| z == 1.0).count();
                assert!(0 < open && open < rows, "{open} of {rows} rows open");
            }
            // Fresh scratch: nothing left over from another gate's labels.
            let ls = a.alloc_label_scratch(be, rows);
            a.controller_labels(be, &lists, &acts, act, t, &ls);
            assert_eq!(be.read(&ls.label), want, "labels, {act:?}, {gate:?}");
            // The actions compared: the forward's own pass and the other, row by row.
            let z = be.read(&acts.z);
            let [own, other] = ls.actions().map(|b| be.read(b));
            let pick = |open: bool| -> Vec<f32> {
                (0..rows * u)
                    .map(|e| {
                        let two = (z[e / u] == 1.0) == open;
                        (if two { a2[e] } else { a1[e] }) as f32
                    })
                    .collect()
            };
            let dims = [("row", rows), ("action", u)];
            let what = format!("{act:?}, {gate:?}");
            assert_close(
                &format!("own, {what}"),
                &own,
                &pick(true),
                &dims,
                ATOL,
                RTOL,
            );
            assert_close(
                &format!("other, {what}"),
                &other,
                &pick(false),
                &dims,
                ATOL,
                RTOL,
            );
        }
    }
}

#[test]
fn controller_labels_compare_the_policy_with_and_without_round_two() {
    check_labels(&CpuBackend::new(), 41);
    if let Some(g) = gpu("controller_labels_compare_the_policy_with_and_without_round_two") {
        check_labels(&GpuBackend::new(g), 41);
    }
}

/// The outputs of a forward that the acting code reads (and c1, c2, hid between them).
fn acting_outputs<B: Backend>(be: &B, a: &ActorActs<B>) -> Vec<(&'static str, Vec<f32>)> {
    let mut v = vec![
        ("c0", be.read(&a.c0)),
        ("c1", be.read(&a.c1)),
        ("p", be.read(&a.p)),
        ("z", be.read(&a.z)),
        ("c2", be.read(&a.c2)),
        ("hid", be.read(&a.hid)),
        ("y", be.read(&a.y)),
    ];
    if let Some(value) = &a.value {
        v.push(("value", be.read(value)));
    }
    v
}

/// `forward_inference` (q and k folded into Wkᵀ Wq, round two's Wv2 after the sum, the head
/// skipping c2 where it is 0) against `forward` on one backend, for the three gate modes: every
/// output within `tol` (atol, rtol) and z equal, closed rows' c2 exactly 0. The inference acts
/// first run on other inputs, so a buffer it failed to write would hold stale values.
fn check_inference<B: Backend>(be: &B, name: &str, dims: ActorDims, seed: u64, tol: (f32, f32)) {
    let rows = E * dims.agents;
    let (params, obs, h, mut r) = actor_inputs(dims, seed);
    let other_obs = uniform(&mut r, rows * dims.obs, -1.0, 1.0);
    let l = lists(dims.agents, 0.8, seed + 1);
    let flat = be.upload(&params, "params");
    let a = Actor::new(be, "actor", dims, &flat);
    let lb = upload_lists(be, &l);
    let lists = lists_of::<B>(&lb);
    let (obs, other_obs, h) = (
        be.upload(&obs, "obs"),
        be.upload(&other_obs, "other_obs"),
        be.upload(&h, "h"),
    );
    let mut probe = a.alloc_acts(be, rows);
    a.forward(be, &obs, &h, &lists, Gate::Open, &mut probe);
    let t = threshold_in_gap(&be.read(&probe.p));
    for gate in [Gate::Learned { threshold: t }, Gate::Open, Gate::Closed] {
        let mut f = a.alloc_acts(be, rows);
        a.forward(be, &obs, &h, &lists, gate, &mut f);
        let mut i = a.alloc_acts(be, rows);
        a.forward_inference(be, &other_obs, &h, &lists, Gate::Open, &mut i);
        a.forward_inference(be, &obs, &h, &lists, gate, &mut i);
        let (want, got) = (acting_outputs(be, &f), acting_outputs(be, &i));
        for ((what, w), (_, g)) in want.iter().zip(&got) {
            let label = format!("{name} {gate:?} {what}: inference vs forward");
            if *what == "z" || *what == "c0" {
                // c0 is the same GRU call; z the same threshold of p, placed in p's widest gap.
                assert_eq!(g, w, "{label}");
                continue;
            }
            let err = assert_close(&label, g, w, &[], tol.0, tol.1);
            eprintln!("  {label}: max err {err:e}");
        }
        let (z, c2) = (be.read(&i.z), be.read(&i.c2));
        let open = z.iter().filter(|&&v| v == 1.0).count();
        match gate {
            Gate::Learned { .. } => assert!(open > 0 && open < rows, "{name}: gate all one way"),
            Gate::Open => assert_eq!(open, rows),
            Gate::Closed => assert_eq!(open, 0),
        }
        for (row, &zv) in z.iter().enumerate() {
            let c2r = &c2[row * dims.hidden..(row + 1) * dims.hidden];
            if zv == 0.0 {
                assert!(
                    c2r.iter().all(|&v| v == 0.0),
                    "{name}: closed row {row} has c2 ≠ 0"
                );
            } else {
                assert!(
                    c2r.iter().any(|&v| v != 0.0),
                    "{name}: open row {row} has c2 = 0"
                );
            }
        }
    }
}

/// The two actor shapes of these tests: DDPG-style off the 4-wide tiles, REINFORCE-style at
/// the model's D = 128 with the value head.
fn actor_shapes() -> [ActorDims; 2] {
    [
        ActorDims {
            agents: 5,
            obs: 13,
            hidden: 30,
            actions: 2,
            value_head: false,
            comm: Comm::Ac2c,
        },
        ActorDims {
            agents: 6,
            obs: 29,
            hidden: 128,
            actions: 2,
            value_head: true,
            comm: Comm::Ac2c,
        },
    ]
}

#[test]
fn forward_inference_is_forward() {
    let cpu_be = CpuBackend::new();
    let g = gpu("forward_inference_is_forward").map(GpuBackend::new);
    for (j, dims) in actor_shapes().into_iter().enumerate() {
        let seed = 40 + j as u64;
        check_inference(&cpu_be, "cpu", dims, seed, (ATOL, RTOL));
        if let Some(g) = &g {
            check_inference(g, "gpu", dims, seed, (ATOL, RTOL));
        }
    }
}

/// The CPU runs an acting forward over more rows than [`CpuBackend::with_inference_rows`] as
/// chunks of whole envs (here 2 of E = 7 envs: chunks of 2, 2, 2 and 1), each written into the
/// whole batch's activations: for every method and gate mode, z must be the one call's and every
/// other output within f32 rounding of it (the rows of one env never meet another's, but the
/// matrix products may pick other kernels at a chunk's row count, or at the row-masked products'
/// kept rows: measured ≤ 4.8e-7, and bit for bit where the shapes pick the same kernels). The
/// chunked acts first run on other inputs, so a chunk left unwritten would hold stale values.
#[test]
fn forward_inference_in_chunks_is_one_call() {
    let whole = CpuBackend::new().with_inference_rows(usize::MAX);
    let [small, d128] = actor_shapes();
    // N = 1 too: K = 0 slots, lists of width 0.
    let mut shapes = vec![small, ActorDims { agents: 1, ..small }];
    for comm in [
        Comm::Ac2c,
        Comm::Tarmac,
        Comm::Sarnet,
        Comm::Dicg,
        Comm::Dgn,
    ] {
        shapes.push(ActorDims { comm, ..d128 });
    }
    for (j, dims) in shapes.into_iter().enumerate() {
        let n = dims.agents;
        let chunked = CpuBackend::new().with_inference_rows(2 * n + 1);
        let rows = E * n;
        let (params, obs, h, mut r) = actor_inputs(dims, 60 + j as u64);
        let other_obs = uniform(&mut r, rows * dims.obs, -1.0, 1.0);
        let l = lists(n, 0.8, 61 + j as u64);
        let run = |be: &CpuBackend, gate: Gate, stale: bool| {
            let flat = be.upload(&params, "params");
            let a = Actor::new(be, "actor", dims, &flat);
            let lb = upload_lists(be, &l);
            let lists = lists_of::<CpuBackend>(&lb);
            let (o, other, hb) = (
                be.upload(&obs, "obs"),
                be.upload(&other_obs, "other_obs"),
                be.upload(&h, "h"),
            );
            let mut acts = a.alloc_acts(be, rows);
            if stale {
                a.forward_inference(be, &other, &hb, &lists, Gate::Open, &mut acts);
            }
            a.forward_inference(be, &o, &hb, &lists, gate, &mut acts);
            acting_outputs(be, &acts)
        };
        let p = run(&whole, Gate::Open, false)
            .into_iter()
            .find(|(w, _)| *w == "p")
            .expect("p")
            .1;
        let gates = if dims.comm == Comm::Ac2c {
            vec![
                Gate::Learned {
                    threshold: threshold_in_gap(&p),
                },
                Gate::Open,
                Gate::Closed,
            ]
        } else {
            vec![Gate::Open]
        };
        for gate in gates {
            let want = run(&whole, gate, false);
            let got = run(&chunked, gate, true);
            for ((what, w), (_, g)) in want.iter().zip(&got) {
                let label = format!("{:?} {gate:?} {what}: chunked vs one call", dims.comm);
                if *what == "z" {
                    assert_eq!(g, w, "{label}");
                } else {
                    assert_close(&label, g, w, &[], 2e-6, 1e-5);
                }
            }
            let z = &want.iter().find(|(w, _)| *w == "z").expect("z").1;
            if let Gate::Learned { .. } = gate {
                let open = z.iter().filter(|&&v| v == 1.0).count();
                assert!(open > 0 && open < rows, "gate all one way");
            }
        }
    }
}

/// In bf16 the folded products round differently from the forward's (Wkᵀ Wq is rounded to
/// bf16 once, q and k are not): the inference outputs must be as close to the f32 forward as
/// the bf16 forward's are (within twice its error, plus an f32-sized slack), in all three gate
/// modes.
#[test]
fn forward_inference_in_bf16_is_as_close_to_f32_as_forward() {
    if !amx("forward_inference_in_bf16_is_as_close_to_f32_as_forward") {
        return;
    }
    let (f32_be, bf16_be) = (CpuBackend::new(), CpuBackend::bf16().expect("AMX"));
    for (j, dims) in actor_shapes().into_iter().enumerate() {
        let seed = 40 + j as u64;
        let rows = E * dims.agents;
        let (params, obs, h, _) = actor_inputs(dims, seed);
        let l = lists(dims.agents, 0.8, seed + 1);
        let run = |be: &CpuBackend, inference: bool, gate: Gate| {
            let flat = be.upload(&params, "params");
            let a = Actor::new(be, "actor", dims, &flat);
            let lb = upload_lists(be, &l);
            let lists = lists_of::<CpuBackend>(&lb);
            let (o, hb) = (be.upload(&obs, "obs"), be.upload(&h, "h"));
            let mut acts = a.alloc_acts(be, rows);
            if inference {
                a.forward_inference(be, &o, &hb, &lists, gate, &mut acts);
            } else {
                a.forward(be, &o, &hb, &lists, gate, &mut acts);
            }
            acting_outputs(be, &acts)
        };
        // The learned gate's threshold in the widest gap of the f32 p, asserted wider than
        // bf16's error on p (so no z flips between the three runs), and the gates open or shut
        // everywhere.
        let p_of =
            |out: &[(&str, Vec<f32>)]| out.iter().find(|(w, _)| *w == "p").expect("p").1.clone();
        let p32 = p_of(&run(&f32_be, false, Gate::Open));
        let t = threshold_in_gap(&p32);
        for gate in [Gate::Learned { threshold: t }, Gate::Open, Gate::Closed] {
            let truth = run(&f32_be, false, gate);
            let fwd = run(&bf16_be, false, gate);
            let inf = run(&bf16_be, true, gate);
            if let Gate::Learned { .. } = gate {
                let margin = p32.iter().map(|&p| (p - t).abs()).fold(f32::MAX, f32::min);
                for (name, out) in [("forward", &fwd), ("inference", &inf)] {
                    let err = p_of(out)
                        .iter()
                        .zip(&p32)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0f32, f32::max);
                    assert!(
                        err < margin,
                        "bf16 {name}'s p is {err:e} from f32's, more than the threshold's margin {margin:e}"
                    );
                }
            }
            for ((what, t), ((_, f), (_, i))) in truth.iter().zip(fwd.iter().zip(&inf)) {
                let max_err = |x: &[f32]| {
                    x.iter()
                        .zip(t)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0f32, f32::max)
                };
                let (ef, ei) = (max_err(f), max_err(i));
                eprintln!("  {dims:?} {gate:?} {what}: bf16 forward {ef:e}, inference {ei:e}");
                assert!(
                    ei <= 2.0 * ef + 1e-5,
                    "{gate:?} {what}: the bf16 inference is {ei:e} from f32, the bf16 forward {ef:e}"
                );
            }
        }
    }
}

/// Activations of `forward_inference` refuse the backward, the controller's labels and its
/// backward (each a panic naming forward_inference); a `forward` into the same buffers afterwards
/// makes them usable again.
#[test]
fn inference_activations_refuse_a_backward() {
    use std::panic::{catch_unwind, AssertUnwindSafe};
    let be = CpuBackend::new();
    let dims = actor_shapes()[0];
    let rows = E * dims.agents;
    let (params, obs, h, _) = actor_inputs(dims, 3);
    let flat = be.upload(&params, "params");
    let a = Actor::new(&be, "actor", dims, &flat);
    let lb = upload_lists(&be, &lists(dims.agents, 0.8, 4));
    let lists = lists_of::<CpuBackend>(&lb);
    let (obs, h) = (be.upload(&obs, "obs"), be.upload(&h, "h"));
    let grads = be.zeros(params.len(), "grads");
    let gv = a.grad_views(&be, &grads);
    let s = a.alloc_grad_scratch(&be, rows);
    let ls = a.alloc_label_scratch(&be, rows);
    let dy = be.zeros(rows * dims.actions, "dy");
    let dlogit = be.zeros(rows, "dlogit");
    let mut acts = a.alloc_acts(&be, rows);
    a.forward_inference(&be, &obs, &h, &lists, Gate::Open, &mut acts);
    type Pass<'a> = &'a dyn Fn(&ActorActs<CpuBackend>);
    let passes: [(&str, Pass); 3] = [
        ("backward", &|acts| {
            a.backward(&be, &obs, &h, &lists, acts, &dy, None, &gv, &s)
        }),
        ("controller_labels", &|acts| {
            a.controller_labels(&be, &lists, acts, LabelAct::Tanh, 0.1, &ls)
        }),
        ("controller_backward", &|acts| {
            a.controller_backward(&be, acts, &dlogit, &gv, &s)
        }),
    ];
    for (name, pass) in &passes {
        let err = catch_unwind(AssertUnwindSafe(|| pass(&acts)))
            .expect_err(&format!("{name} ran on forward_inference's activations"));
        let msg = err
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| err.downcast_ref::<&str>().copied())
            .unwrap_or("");
        assert!(
            msg.contains("forward_inference"),
            "{name}: panicked with {msg:?}"
        );
    }
    a.forward(&be, &obs, &h, &lists, Gate::Open, &mut acts);
    for (_, pass) in &passes {
        pass(&acts);
    }
}
