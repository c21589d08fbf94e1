//! The baselines' actors (DESIGN §7: TarMAC, SARNet, DICG, DGN), composed from the engine's
//! kernels: forward and backward through time on the GPU equal the CPU backend (every saved
//! activation, ∂L/∂h and every parameter gradient), and the CPU backward is the gradient of the
//! forward (central differences along the gradient and a random direction, for every parameter
//! tensor and for the input state h). AC2C's backward through time (REINFORCE's) gets the same
//! finite-difference check here; `kernels-tests/actor.rs` checks its DDPG backward.

mod common;
use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
use ac2c_gpu::model::actor::{self, Actor, ActorActs, ActorDims, Comm, Gate, Lists};
use ac2c_gpu::model::init::init_uniform;
use common::*;

const E: usize = 5;

const BASELINES: [Comm; 4] = [Comm::Tarmac, Comm::Sarnet, Comm::Dicg, Comm::Dgn];

/// One-hop lists (DESIGN §5) from random positions within `range`: idx [B, K] padded with
/// u32::MAX, count [B].
fn one_hop(n: usize, range: f32, seed: u64) -> (Vec<u32>, Vec<u32>) {
    let k = n - 1;
    let mut r = rng(seed);
    let pos = uniform(&mut r, E * n * 2, -1.0, 1.0);
    let (mut idx, mut count) = (vec![u32::MAX; E * n * k], vec![0u32; E * n]);
    for e in 0..E {
        for i in 0..n {
            let row = e * n + i;
            let near: Vec<usize> = (0..n)
                .filter(|&j| {
                    let (a, b) = (2 * (e * n + i), 2 * (e * n + j));
                    let (dx, dy) = (pos[a] - pos[b], pos[a + 1] - pos[b + 1]);
                    j != i && dx * dx + dy * dy <= range * range
                })
                .collect();
            for (s, &j) in near.iter().enumerate() {
                idx[row * k + s] = j as u32;
            }
            count[row] = near.len() as u32;
        }
    }
    (idx, count)
}

/// The inputs of one forward + backward.
#[derive(Clone)]
struct Inputs {
    params: Vec<f32>,
    obs: Vec<f32>,
    h: Vec<f32>,
    lists: (Vec<u32>, Vec<u32>),
    dy: Vec<f32>,
    dv: Vec<f32>,
    /// ∂L/∂h_next from the "next step".
    dn: Vec<f32>,
}

fn dims_of(comm: Comm, value_head: bool) -> ActorDims {
    // D = 20: five channels per DGN head, off every 4-wide tile; 6 agents, K = 5.
    ActorDims {
        agents: 6,
        obs: 11,
        hidden: 20,
        actions: 3,
        value_head,
        comm,
    }
}

/// Parameters at PyTorch's init × `scale`, queries and keys × `sharp` more.
fn inputs(dims: &ActorDims, seed: u64, scale: f32, sharp: f32) -> Inputs {
    let rows = E * dims.agents;
    let layout = actor::layout("actor", dims);
    let params = init_uniform(&layout, seed as u32, |name, _| {
        let qk = [".wq", ".wk", "attention.weight"]
            .iter()
            .any(|t| name.contains(t));
        scale * actor::init_bound("actor", dims, name) * if qk { sharp } else { 1.0 }
    });
    let mut r = rng(seed);
    let lists = one_hop(dims.agents, 0.8, seed + 1);
    assert!(
        lists.1.contains(&0) && lists.1.iter().any(|&c| c >= 2),
        "want isolated agents and agents with several neighbours"
    );
    Inputs {
        params,
        obs: uniform(&mut r, rows * dims.obs, -1.0, 1.0),
        h: uniform(&mut r, rows * dims.hidden, -1.0, 1.0),
        lists,
        dy: uniform(&mut r, rows * dims.actions, -1.0, 1.0),
        dv: uniform(&mut r, rows, -1.0, 1.0),
        dn: uniform(&mut r, rows * dims.hidden, -1.0, 1.0),
    }
}

struct Run<B: Backend> {
    acts: ActorActs<B>,
    grads: Vec<f32>,
    d_h: Vec<f32>,
}

/// Forward (both rounds over the one-hop lists: the GNN protocol) and backward through time.
fn run<B: Backend>(be: &B, dims: ActorDims, x: &Inputs) -> Run<B> {
    let rows = E * dims.agents;
    let flat = be.upload(&x.params, "params");
    let a = Actor::new(be, "actor", dims, &flat);
    let grads = be.zeros(x.params.len(), "grads");
    let gv = a.grad_views(be, &grads);
    let (obs, h) = (be.upload(&x.obs, "obs"), be.upload(&x.h, "h"));
    let (idx, count) = (
        be.upload_u32(&x.lists.0, "n1_idx"),
        be.upload_u32(&x.lists.1, "n1_count"),
    );
    let lists = Lists {
        n1_idx: &idx,
        n1_count: &count,
        n2_idx: &idx,
        n2_count: &count,
    };
    let mut acts = a.alloc_acts(be, rows);
    let s = a.alloc_grad_scratch(be, rows);
    a.forward(be, &obs, &h, &lists, Gate::Open, &mut acts);
    let (dy, dv, dn) = (
        be.upload(&x.dy, "dy"),
        be.upload(&x.dv, "dvalue"),
        be.upload(&x.dn, "dh_next"),
    );
    a.backward_through_time(
        be,
        &obs,
        &h,
        &lists,
        &acts,
        &dy,
        dims.value_head.then_some(&dv),
        Some(&dn),
        &gv,
        &s,
    );
    Run {
        d_h: be.read(s.d_h()),
        grads: be.read(&grads),
        acts,
    }
}

#[test]
fn baseline_actors_match_cpu() {
    let Some(g) = gpu("baseline_actors_match_cpu") else {
        return;
    };
    let gpu_be = GpuBackend::new(g);
    let cpu_be = CpuBackend::new();
    for (i, comm) in BASELINES.into_iter().enumerate() {
        let dims = dims_of(comm, i % 2 == 0);
        let rows = E * dims.agents;
        // PyTorch's init scaled ×3 so activations are far from trivially small.
        let x = inputs(&dims, 30 + i as u64, 3.0, 1.0);
        let (c, gr) = (run(&cpu_be, dims, &x), run(&gpu_be, dims, &x));
        let (want, got) = (c.acts.named(), gr.acts.named());
        assert_eq!(want.len(), got.len());
        for ((name, w), (_, gb)) in want.into_iter().zip(got) {
            let err = assert_close(
                &format!("{comm:?} {name}"),
                &gpu_be.read(gb),
                &cpu_be.read(w),
                &[],
                ATOL,
                RTOL,
            );
            eprintln!("  {comm:?} {name}: max err {err:e}");
        }
        assert!(
            cpu_be.read(&c.acts.z).iter().all(|&z| z == 1.0),
            "{comm:?}: the baselines' second round happens for every agent"
        );
        let err = assert_close(&format!("{comm:?} d_h"), &gr.d_h, &c.d_h, &[], ATOL, RTOL);
        eprintln!("  {comm:?} d_h: max err {err:e}");
        let layout = actor::layout("actor", &dims);
        for e in layout.entries() {
            let (want, got) = (
                &c.grads[e.offset..e.offset + e.len],
                &gr.grads[e.offset..e.offset + e.len],
            );
            let err = assert_close(
                &format!("{comm:?} grad {}", e.name),
                got,
                want,
                &[],
                atol_for_sum(rows),
                RTOL,
            );
            eprintln!("  {comm:?} grad {}: max err {err:e}", e.name);
            assert!(
                want.iter().any(|&v| v != 0.0),
                "{comm:?}: gradient of {} is all zero",
                e.name
            );
        }
    }
}

/// Σ dy ⊙ y + Σ dv ⊙ value + Σ dn ⊙ h_next: the loss whose gradient `backward_through_time`
/// computes, on the CPU backend.
fn loss(dims: ActorDims, x: &Inputs) -> f64 {
    let be = CpuBackend::new();
    let r = run(&be, dims, x);
    let dot = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(p, q)| *p as f64 * *q as f64)
            .sum::<f64>()
    };
    let mut l = dot(&be.read(&r.acts.y), &x.dy) + dot(&be.read(r.acts.h_next()), &x.dn);
    if let Some(v) = &r.acts.value {
        l += dot(&be.read(v), &x.dv);
    }
    l
}

fn unit(v: Vec<f64>) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-30);
    v.into_iter().map(|x| x / n).collect()
}

/// The CPU backward through time along central differences of the forward (f32 forwards), for
/// each parameter tensor and for h: along the gradient's own direction and a random one,
/// ⟨gradient, direction⟩ from the hand-written backward matches to 0.5 % of ‖gradient‖. The
/// tensors `no_gradient` names must get none (exactly zero).
fn assert_backward_is_the_gradient(
    dims: ActorDims,
    x: &Inputs,
    seed: u64,
    no_gradient: &dyn Fn(&str) -> bool,
) {
    let comm = dims.comm;
    let be = CpuBackend::new();
    let base = run(&be, dims, x);
    let mut r = rng(seed);
    let layout = actor::layout("actor", &dims);
    let mut targets: Vec<(String, usize, usize)> = layout
        .entries()
        .iter()
        .map(|e| (e.name.clone(), e.offset, e.len))
        .collect();
    targets.push(("h".into(), usize::MAX, x.h.len()));
    for (name, offset, len) in targets {
        let g: Vec<f64> = if offset == usize::MAX {
            f64s(&base.d_h)
        } else {
            f64s(&base.grads[offset..offset + len])
        };
        if no_gradient(&name) {
            assert!(
                g.iter().all(|&v| v == 0.0),
                "{comm:?}: {name} gets a gradient"
            );
            continue;
        }
        let gnorm = g.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(gnorm > 0.0, "{comm:?}: gradient of {name} is zero");
        let random = f64s(&uniform(&mut r, len, -1.0, 1.0));
        for (what, dir) in [("gradient", unit(g.clone())), ("random", unit(random))] {
            let eps = 1e-3;
            let shifted = |sign: f64| {
                let mut y = x.clone();
                let t = if offset == usize::MAX {
                    &mut y.h[..]
                } else {
                    &mut y.params[offset..offset + len]
                };
                for (v, d) in t.iter_mut().zip(&dir) {
                    *v = (*v as f64 + sign * eps * d) as f32;
                }
                loss(dims, &y)
            };
            let numeric = (shifted(1.0) - shifted(-1.0)) / (2.0 * eps);
            let analytic: f64 = g.iter().zip(&dir).map(|(a, b)| a * b).sum();
            let err = (numeric - analytic).abs() / gnorm.max(1e-3);
            assert!(
                err < 5e-3,
                "{comm:?} {name} along the {what} direction: numeric {numeric:e} vs analytic \
                 {analytic:e} (‖g‖ {gnorm:e}, err {err:e})"
            );
        }
    }
}

/// The composition is right, not only equal on both backends: each baseline's backward through
/// time is the gradient of its forward ([`assert_backward_is_the_gradient`]). ε = 1e-3 sits
/// between the f32 loss noise and the ReLU kinks; the largest error measured is 1.4e-3, and each
/// of four broken backwards tried (DICG without its key's gradient or its residual's, SARNet's
/// memory split overwritten, a DGN head's split at the wrong offset) fails it.
#[test]
fn baseline_backward_is_the_gradient_of_forward() {
    for (i, comm) in BASELINES.into_iter().enumerate() {
        let dims = dims_of(comm, i % 2 == 1);
        // Queries and keys ×4: sharp attention, so that the score path's share of each gradient
        // is large enough for central differences to see (a dropped key gradient fails).
        let x = inputs(&dims, 50 + i as u64, 2.0, 4.0);
        assert_backward_is_the_gradient(dims, &x, 60 + i as u64, &|_| false);
    }
}

/// AC2C's backward through time (REINFORCE's: the value head, ∂L/∂h_next into the GRU's output,
/// ∂L/∂h) is the gradient of its forward too, with round two open for every row; the policy's
/// loss gives the controller no gradient (it learns from its own labels only, DESIGN §2).
#[test]
fn ac2c_backward_through_time_is_the_gradient_of_forward() {
    let dims = dims_of(Comm::Ac2c, true);
    let x = inputs(&dims, 90, 2.0, 4.0);
    assert_backward_is_the_gradient(dims, &x, 91, &|name| name.contains(".controller."));
}

/// DGN's heads really are separate: one head's query only moves that head's channels of the
/// concatenated attention output (a wrong split offset would move others).
#[test]
fn dgn_heads_are_independent() {
    let dims = dims_of(Comm::Dgn, false);
    let x = inputs(&dims, 77, 2.0, 1.0);
    let be = CpuBackend::new();
    let layout = actor::layout("actor", &dims);
    let wq = layout.entry("actor.dgn.layer1.wq");
    let dh = dims.hidden / actor::DGN_HEADS;
    let cat = |p: &[f32]| {
        let y = Inputs {
            params: p.to_vec(),
            ..x.clone()
        };
        let r = run(&be, dims, &y);
        let named = r.acts.named();
        let (_, b) = named
            .iter()
            .find(|(n, _)| n == "layer1.cat")
            .expect("layer1.cat");
        be.read(b)
    };
    let before = cat(&x.params);
    // Perturb the rows of Wq (output channels) of head 2 only.
    let mut p = x.params.clone();
    for row in 2 * dh..3 * dh {
        for col in 0..dims.hidden {
            p[wq.offset + row * dims.hidden + col] += 0.5;
        }
    }
    let after = cat(&p);
    let d = dims.hidden;
    let mut moved_inside = false;
    for (i, (a, b)) in before.iter().zip(&after).enumerate() {
        let ch = i % d;
        if (2 * dh..3 * dh).contains(&ch) {
            moved_inside |= a != b;
        } else {
            assert_eq!(a, b, "channel {ch} (not head 2's) moved");
        }
    }
    assert!(moved_inside, "head 2's own channels did not move");
}
