//! The centralized critic (DESIGN §3) composed from the engine's kernels: forward and backward
//! on the GPU equal the CPU backend (every activation, every parameter gradient and ∂L/∂a) on
//! awkward sizes and with N = 1 (K = 0, self only); the backward accumulates parameter
//! gradients and writes ∂L/∂a; and on the CPU backend the backward is the gradient of the
//! forward (central differences w.r.t. entries of every tensor and of the actions).

mod common;
use ac2c_gpu::engine::{Backend, CpuBackend, GpuBackend};
use ac2c_gpu::model::critic::{self, full_lists, Critic, CriticActs, CriticDims};
use ac2c_gpu::model::init::init_uniform;
use common::*;

/// One problem: parameters, inputs, the upstream gradient ∂L/∂Q (L = Σ_r w_r Q_r).
struct Case {
    dims: CriticDims,
    envs: usize,
    params: Vec<f32>,
    obs: Vec<f32>,
    act: Vec<f32>,
    h: Vec<f32>,
    w: Vec<f32>,
}

impl Case {
    fn new(dims: CriticDims, envs: usize, seed: u64, scale: f32) -> Case {
        let rows = envs * dims.agents;
        let layout = critic::layout("critic", &dims);
        // PyTorch's init scaled so activations are far from trivially small.
        let params = init_uniform(&layout, seed as u32, |name, _| {
            scale * critic::init_bound("critic", &dims, name)
        });
        let mut r = rng(seed);
        Case {
            dims,
            envs,
            params,
            obs: uniform(&mut r, rows * dims.obs, -1.0, 1.0),
            act: uniform(&mut r, rows * dims.actions, -1.0, 1.0),
            h: uniform(&mut r, rows * dims.hidden, -1.0, 1.0),
            w: uniform(&mut r, rows, -1.0, 1.0),
        }
    }
    fn rows(&self) -> usize {
        self.envs * self.dims.agents
    }
}

struct Run<B: Backend> {
    acts: CriticActs<B>,
    /// Parameter gradients after one backward from zero.
    grads: Vec<f32>,
    d_action: Vec<f32>,
}

/// A critic with `params` after its forward on the case's inputs with actions `act`: what a
/// backward needs (the upstream ∂L/∂Q = w in `dq`).
struct Forwarded<B: Backend> {
    params: B::Buf,
    net: Critic<B>,
    lists: critic::FullLists<B::Buf>,
    acts: CriticActs<B>,
    scratch: critic::CriticGradScratch<B>,
    dq: B::Buf,
    /// The forward's obs, act, h (the backward reads them again).
    inputs: [B::Buf; 3],
}

impl<B: Backend> Forwarded<B> {
    fn inputs(&self) -> [&B::Buf; 3] {
        [&self.inputs[0], &self.inputs[1], &self.inputs[2]]
    }
}

fn forward<B: Backend>(be: &B, c: &Case, params: &[f32], act: &[f32]) -> Forwarded<B> {
    let rows = c.rows();
    let flat = be.upload(params, "params");
    let net = Critic::new(be, "critic", c.dims, &flat);
    let (obs, a, h) = (
        be.upload(&c.obs, "obs"),
        be.upload(act, "act"),
        be.upload(&c.h, "h"),
    );
    let lists = full_lists(be, c.envs, c.dims.agents);
    let mut acts = net.alloc_acts(be, rows);
    let scratch = net.alloc_grad_scratch(be, rows);
    net.forward(be, &obs, &a, &h, &lists, &mut acts);
    Forwarded {
        params: flat,
        net,
        lists,
        acts,
        scratch,
        dq: be.upload(&c.w, "dq"),
        inputs: [obs, a, h],
    }
}

/// Forward with `params` and `act` (overriding the case's), then one backward of L = Σ w Q.
fn run<B: Backend>(be: &B, c: &Case, params: &[f32], act: &[f32]) -> Run<B> {
    let f = forward(be, c, params, act);
    let grads = be.zeros(params.len(), "grads");
    let gv = f.net.grad_views(be, &grads);
    // Prefilled with NaN: the backward must write every entry.
    let da = be.upload(&vec![f32::NAN; c.rows() * c.dims.actions], "d_action");
    let (net, inputs) = (&f.net, f.inputs());
    net.backward(
        be,
        inputs,
        &f.lists,
        &f.acts,
        &f.dq,
        &gv,
        &f.scratch,
        Some(&da),
    );
    Run {
        acts: f.acts,
        grads: be.read(&grads),
        d_action: be.read(&da),
    }
}

fn named_acts<B: Backend>(be: &B, a: &CriticActs<B>) -> Vec<(&'static str, Vec<f32>)> {
    vec![
        ("enc", be.read(&a.enc)),
        ("folded1", be.read(&a.folded[0])),
        ("q1", be.read(&a.qv1[0])),
        ("v1", be.read(&a.qv1[1])),
        ("g1", be.read(&a.g1)),
        ("scores1", be.read(&a.scores1)),
        ("weights1", be.read(&a.weights1)),
        ("folded2", be.read(&a.folded[1])),
        ("q2", be.read(&a.qv2[0])),
        ("v2", be.read(&a.qv2[1])),
        ("g2", be.read(&a.g2)),
        ("scores2", be.read(&a.scores2)),
        ("weights2", be.read(&a.weights2)),
        ("hid", be.read(&a.hid)),
        ("q", be.read(&a.q)),
    ]
}

fn check_gpu(test: &str, c: &Case) {
    let Some(g) = gpu(test) else {
        return;
    };
    let (gb, cb) = (GpuBackend::new(g), CpuBackend::new());
    let rows = c.rows();
    let want = run(&cb, c, &c.params, &c.act);
    let got = run(&gb, c, &c.params, &c.act);
    // Activations at the engine's default f32 tolerance, as in the actor test (sums over at most
    // 3D = 384 terms of O(1) products; measured errors are printed).
    for ((name, w), (_, gv)) in named_acts(&cb, &want.acts)
        .into_iter()
        .zip(named_acts(&gb, &got.acts))
    {
        let err = assert_close(name, &gv, &w, &[], ATOL, RTOL);
        eprintln!("  {name}: max err {err:e}");
    }
    let layout = critic::layout("critic", &c.dims);
    for e in layout.entries() {
        let (w, gv) = (
            &want.grads[e.offset..e.offset + e.len],
            &got.grads[e.offset..e.offset + e.len],
        );
        // Parameter gradients are sums over the B rows.
        let err = assert_close(
            &format!("grad {}", e.name),
            gv,
            w,
            &[],
            atol_for_sum(rows),
            RTOL,
        );
        eprintln!("  grad {}: max err {err:e}", e.name);
        // With N = 1 the softmax is over self alone (α ≡ 1): no gradient reaches Wq, Wk.
        let unreached = c.dims.agents == 1 && (e.name.ends_with(".wq") || e.name.ends_with(".wk"));
        assert_eq!(
            w.iter().any(|&v| v != 0.0),
            !unreached,
            "gradient of {} (N = {}): zero exactly when the tensor is unreached",
            e.name,
            c.dims.agents
        );
    }
    let err = assert_close(
        "d_action",
        &got.d_action,
        &want.d_action,
        &[("b", rows), ("u", c.dims.actions)],
        ATOL,
        RTOL,
    );
    eprintln!("  d_action: max err {err:e}");
    assert!(want.d_action.iter().any(|&v| v != 0.0), "d_action all zero");
}

#[test]
fn critic_forward_backward_matches_cpu() {
    // Sizes off every tile and workgroup multiple.
    let dims = CriticDims {
        agents: 5,
        obs: 7,
        actions: 2,
        hidden: 16,
    };
    check_gpu(
        "critic_forward_backward_matches_cpu",
        &Case::new(dims, 3, 31, 3.0),
    );
}

#[test]
fn critic_single_agent_matches_cpu() {
    // N = 1: K = 0, every agent attends to itself only (α = 1).
    let dims = CriticDims {
        agents: 1,
        obs: 7,
        actions: 2,
        hidden: 16,
    };
    let c = Case::new(dims, 3, 32, 3.0);
    check_gpu("critic_single_agent_matches_cpu", &c);
    let r = run(&CpuBackend::new(), &c, &c.params, &c.act);
    let be = CpuBackend::new();
    assert!(
        be.read(&r.acts.weights1).iter().all(|&w| w == 1.0),
        "self-only attention has weight 1"
    );
}

#[test]
fn critic_paper_width_matches_cpu() {
    // CN's shapes at the paper's D = 128 (the vec4 matmul paths), 10 agents.
    let dims = CriticDims {
        agents: 10,
        obs: 28,
        actions: 2,
        hidden: 128,
    };
    check_gpu(
        "critic_paper_width_matches_cpu",
        &Case::new(dims, 4, 33, 2.0),
    );
}

/// Full lists: every other agent ascending, count N − 1; K = 0 for N = 1.
#[test]
fn full_lists_list_every_other_agent() {
    let be = CpuBackend::new();
    let l = full_lists(&be, 2, 3);
    assert_eq!(
        be.read_u32(&l.idx),
        vec![1, 2, 0, 2, 0, 1, 1, 2, 0, 2, 0, 1]
    );
    assert_eq!(be.read_u32(&l.count), vec![2; 6]);
    let l1 = full_lists(&be, 4, 1);
    assert!(be.read_u32(&l1.idx).is_empty());
    assert_eq!(be.read_u32(&l1.count), vec![0; 4]);
}

/// Parameter gradients accumulate (`+=`: a second backward doubles them), ∂L/∂a is written
/// (`=`: a second backward leaves it unchanged), and without `d_action` nothing else changes.
#[test]
fn critic_backward_accumulates_parameters_and_writes_d_action() {
    let dims = CriticDims {
        agents: 4,
        obs: 5,
        actions: 2,
        hidden: 8,
    };
    let c = Case::new(dims, 3, 34, 2.0);
    let be = CpuBackend::new();
    let f = forward(&be, &c, &c.params, &c.act);
    let inputs = f.inputs();
    let Forwarded {
        net,
        lists,
        acts,
        scratch: s,
        dq,
        ..
    } = &f;
    let grads = be.zeros(c.params.len(), "grads");
    let gv = net.grad_views(&be, &grads);
    let da = be.zeros(c.rows() * dims.actions, "d_action");
    net.backward(&be, inputs, lists, acts, dq, &gv, s, Some(&da));
    let (g1, d1) = (be.read(&grads), be.read(&da));
    net.backward(&be, inputs, lists, acts, dq, &gv, s, Some(&da));
    let (g2, d2) = (be.read(&grads), be.read(&da));
    let twice: Vec<f32> = g1.iter().map(|&x| 2.0 * x).collect();
    assert_close("grads after two backwards", &g2, &twice, &[], ATOL, RTOL);
    assert_eq!(d1, d2, "d_action is written, not accumulated");
    net.backward(&be, inputs, lists, acts, dq, &gv, s, None);
    let thrice: Vec<f32> = g1.iter().map(|&x| 3.0 * x).collect();
    assert_close(
        "grads without d_action",
        &be.read(&grads),
        &thrice,
        &[],
        ATOL,
        RTOL,
    );
}

/// L = Σ_r w_r Q_r (f64 sum of the f32 Q) and the ReLU / leaky-ReLU sign pattern of the forward
/// (e > 0, hid > 0, scores > 0), on the CPU backend.
fn loss_and_kinks(c: &Case, params: &[f32], act: &[f32]) -> (f64, Vec<bool>) {
    let be = CpuBackend::new();
    let rows = c.rows();
    let flat = be.upload(params, "params");
    let net = Critic::new(&be, "critic", c.dims, &flat);
    let (obs, a, h) = (
        be.upload(&c.obs, "obs"),
        be.upload(act, "act"),
        be.upload(&c.h, "h"),
    );
    let lists = full_lists(&be, c.envs, c.dims.agents);
    let mut acts = net.alloc_acts(&be, rows);
    net.forward(&be, &obs, &a, &h, &lists, &mut acts);
    let q = be.read(&acts.q);
    let l = q.iter().zip(&c.w).map(|(&q, &w)| q as f64 * w as f64).sum();
    let mut signs = Vec::new();
    for b in [&acts.enc, &acts.hid, &acts.scores1, &acts.scores2] {
        signs.extend(be.read(b).iter().map(|&v| v > 0.0));
    }
    (l, signs)
}

/// The composition is right, not only equal on both backends: for a handful of entries of every
/// parameter tensor (its largest-gradient entry and three spread ones) and of the actions,
/// central differences of L = Σ w Q with f32 forwards match the hand-written backward.
///
/// Tolerance: |num − ana| ≤ 2e-3 + 1e-2·|ana|. With ε = 1e-3 the f32 loss (|L| ~ 1, B ≤ 15
/// rows) carries rounding noise ~1e-6, i.e. ~5e-4 in the difference quotient; the truncation
/// error ε²·L'''/6 is ~1e-7. A perturbation that moves a pre-activation across a ReLU or
/// leaky-ReLU kink makes the quotient a chord, not a derivative: such coordinates are detected
/// (the sign pattern differs between the ±ε forwards) and skipped, and at most a quarter may be.
/// Each kernel's own backward is checked in f64 to 1e-6 in its family's test.
fn check_fd(c: &Case) {
    let be = CpuBackend::new();
    let base = run(&be, c, &c.params, &c.act);
    let layout = critic::layout("critic", &c.dims);
    let eps = 1e-3f32;
    let (mut checked, mut skipped) = (0, 0);
    let mut worst = 0.0f64;
    let mut probe = |what: String,
                     ana: f64,
                     shift: &dyn Fn(f32) -> (Vec<f32>, Vec<f32>),
                     checked: &mut usize,
                     skipped: &mut usize| {
        let (pp, ap) = shift(eps);
        let (pm, am) = shift(-eps);
        let (lp, sp) = loss_and_kinks(c, &pp, &ap);
        let (lm, sm) = loss_and_kinks(c, &pm, &am);
        if sp != sm {
            *skipped += 1;
            return;
        }
        *checked += 1;
        let num = (lp - lm) / (2.0 * eps as f64);
        let err = (num - ana).abs();
        worst = worst.max(err / (2e-3 + 1e-2 * ana.abs()));
        assert!(
            err <= 2e-3 + 1e-2 * ana.abs(),
            "{what}: numeric {num:e}, analytic {ana:e} (err {err:e})"
        );
    };
    for e in layout.entries() {
        let g = &base.grads[e.offset..e.offset + e.len];
        let argmax = (0..e.len)
            .max_by(|&a, &b| g[a].abs().partial_cmp(&g[b].abs()).expect("finite"))
            .expect("non-empty tensor");
        let mut picks = vec![argmax];
        for k in 1..=3 {
            let i = (k * e.len / 4 + k) % e.len;
            if !picks.contains(&i) {
                picks.push(i);
            }
        }
        for i in picks {
            let shift = |d: f32| {
                let mut p = c.params.clone();
                p[e.offset + i] += d;
                (p, c.act.clone())
            };
            probe(
                format!("{}[{i}]", e.name),
                g[i] as f64,
                &shift,
                &mut checked,
                &mut skipped,
            );
        }
    }
    let n_act = c.act.len();
    for k in 0..6 {
        let i = (k * 7 + 1) % n_act;
        let shift = |d: f32| {
            let mut a = c.act.clone();
            a[i] += d;
            (c.params.clone(), a)
        };
        probe(
            format!("action[{i}]"),
            base.d_action[i] as f64,
            &shift,
            &mut checked,
            &mut skipped,
        );
    }
    eprintln!(
        "  N={}: {checked} coordinates checked, {skipped} skipped at kinks, worst err / tol {worst:.3}",
        c.dims.agents
    );
    assert!(
        skipped * 4 <= checked + skipped,
        "too many coordinates at kinks ({skipped} of {})",
        checked + skipped
    );
}

#[test]
fn critic_backward_is_the_gradient_of_forward() {
    let dims = CriticDims {
        agents: 4,
        obs: 5,
        actions: 2,
        hidden: 8,
    };
    check_fd(&Case::new(dims, 3, 41, 2.0));
    // N = 1 (self-only attention).
    check_fd(&Case::new(CriticDims { agents: 1, ..dims }, 5, 42, 2.0));
}

/// The actor's step needs ∂Q/∂a only: `backward_action` writes the same ∂L/∂a as `backward`
/// (bit-equal: the same calls) and touches no parameter gradient, on each backend.
fn check_backward_action<B: Backend>(be: &B) {
    let dims = CriticDims {
        agents: 5,
        obs: 7,
        actions: 2,
        hidden: 12,
    };
    let c = Case::new(dims, 3, 35, 2.0);
    let want = run(be, &c, &c.params, &c.act);
    let f = forward(be, &c, &c.params, &c.act);
    let da = be.upload(&vec![f32::NAN; c.rows() * dims.actions], "d_action");
    let (net, inputs) = (&f.net, f.inputs());
    net.backward_action(be, inputs, &f.lists, &f.acts, &f.dq, &f.scratch, &da);
    let got = be.read(&da);
    assert!(
        got == want.d_action,
        "backward_action's ∂L/∂a differs from backward's"
    );
    assert!(got.iter().any(|&v| v != 0.0), "d_action all zero");
    assert_eq!(
        be.read(&f.params),
        c.params,
        "backward_action changed the parameters"
    );
}

#[test]
fn critic_backward_action_matches_backward() {
    check_backward_action(&CpuBackend::new());
    if let Some(g) = gpu("critic_backward_action_matches_backward") {
        check_backward_action(&GpuBackend::new(g));
    }
}
