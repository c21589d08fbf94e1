//! The centralized critic of the DDPG envs (DESIGN §3), parameters shared by all agents, forward
//! and backward composed from the engine's kernels on either [`Backend`].
//!
//! For B = E·N agent rows with observation o [B, O], action a [B, U] and the actor's GRU state
//! h [B, D], and full lists (every other agent of the env, [`full_lists`]):
//! ```text
//!   in   = [o; a; h]                                              [B, O+U+D]
//!   e    = relu(W_e in + b_e)                                     [B, D]
//!   g1   = tanh(attention(Wq1 e,  Wk1 e,  Wv1 e;  all N agents))  [B, D]
//!   g2   = tanh(attention(Wq2 g1, Wk2 g1, Wv2 g1; all N agents))  [B, D]
//!   hid  = relu(W_1 [e; g1; g2] + b_1)                            [B, D]
//!   Q    = W_2 hid + b_2                                          [B]
//! ```
//! The attention is the actor's (q·k/√D, leaky relu 0.01, softmax over the set, self included),
//! with no range limit and no gate: the critic exists only in training.
//!
//! q and k have no bias, so each round is computed with the two folded (as the actor's acting
//! forward does): q'_i = M x_i with M = Wkᵀ Wq [D, D] scores against x_j itself
//! (q'_i · x_j = q_i · k_j), one [D, D] product per round instead of the k projection of every
//! row. The backward follows the fold: the attention gives ∂L/∂q' and ∂L/∂x_j through the keys;
//! ∂L/∂M = Σ_i (∂L/∂q'_i) x_iᵀ, and from it ∂L/∂Wq = Wk ∂L/∂M and ∂L/∂Wk = Wq (∂L/∂M)ᵀ, both
//! [D, D] products. Per round that is one row GEMM fewer in the forward and two fewer in the
//! backward (∂L/∂x from q' alone, one weight gradient for q and k). [`Critic::backward`]
//! takes ∂L/∂Q, accumulates (`+=`) every parameter gradient and, when asked, writes (`=`)
//! ∂L/∂a [B, U] — the DDPG actor loss −mean Q(o, μ(o)) flows into the actor through it.
//! Parameter names follow DESIGN §8 (PyTorch conventions, weight [out, in]): `critic.encoder`,
//! `critic.round1.{wq,wk,wv}`, `critic.round2.{wq,wk,wv}`, `critic.head.0`, `critic.head.1`.

use crate::cpu::activation::Act;
use crate::engine::{AttnRound, Backend, ParamLayout};
use crate::model::actor::{fold_qk, folded_round_backward};

/// Sizes of one critic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CriticDims {
    /// N agents per env.
    pub agents: usize,
    /// O observation features.
    pub obs: usize,
    /// U action size.
    pub actions: usize,
    /// D hidden size (128 in the paper; also the width of the actor's h fed in).
    pub hidden: usize,
}

impl CriticDims {
    /// K neighbour slots per row (N − 1: everyone else).
    pub fn slots(&self) -> usize {
        self.agents.saturating_sub(1)
    }
    /// Encoder input width O + U + D.
    pub fn input(&self) -> usize {
        self.obs + self.actions + self.hidden
    }
}

/// The parameter layout of the critic under `prefix` (e.g. "critic").
pub fn layout(prefix: &str, d: &CriticDims) -> ParamLayout {
    let h = d.hidden;
    let mut l = ParamLayout::new();
    let n = |s: &str| format!("{prefix}.{s}");
    l.add(&n("encoder.weight"), &[h, d.input()]);
    l.add(&n("encoder.bias"), &[h]);
    for r in ["round1", "round2"] {
        for w in ["wq", "wk", "wv"] {
            l.add(&n(&format!("{r}.{w}")), &[h, h]);
        }
    }
    l.add(&n("head.0.weight"), &[h, 3 * h]);
    l.add(&n("head.0.bias"), &[h]);
    l.add(&n("head.1.weight"), &[1, h]);
    l.add(&n("head.1.bias"), &[1]);
    l
}

/// PyTorch's default init bound for a tensor of the critic: 1/√fan_in, where fan_in is the
/// weight's in-features (for a bias, its layer's).
pub fn init_bound(prefix: &str, d: &CriticDims, name: &str) -> f32 {
    let h = d.hidden as f32;
    let local = name
        .strip_prefix(prefix)
        .and_then(|s| s.strip_prefix('.'))
        .unwrap_or(name);
    let fan_in = match local.split('.').next().unwrap_or("") {
        "encoder" => d.input() as f32,
        "head" if local.starts_with("head.0") => 3.0 * h,
        _ => h,
    };
    1.0 / fan_in.max(1.0).sqrt()
}

/// Views of the critic's tensors in one flat buffer (parameters, or gradients: same layout).
#[derive(Clone, Debug)]
pub struct CriticTensors<T> {
    pub enc_w: T,
    pub enc_b: T,
    /// [Wq, Wk, Wv] of round one and round two.
    pub round1: [T; 3],
    pub round2: [T; 3],
    pub head0_w: T,
    pub head0_b: T,
    pub head1_w: T,
    pub head1_b: T,
}

impl<T> CriticTensors<T> {
    /// Views into `flat` (laid out by [`layout`]) through `view(offset, len)`.
    pub fn views(prefix: &str, l: &ParamLayout, view: impl Fn(usize, usize) -> T) -> Self {
        let v = |s: &str| {
            let e = l.entry(&format!("{prefix}.{s}"));
            view(e.offset, e.len)
        };
        CriticTensors {
            enc_w: v("encoder.weight"),
            enc_b: v("encoder.bias"),
            round1: [v("round1.wq"), v("round1.wk"), v("round1.wv")],
            round2: [v("round2.wq"), v("round2.wk"), v("round2.wv")],
            head0_w: v("head.0.weight"),
            head0_b: v("head.0.bias"),
            head1_w: v("head.1.weight"),
            head1_b: v("head.1.bias"),
        }
    }
}

/// The critic's attention sets: every other agent of the env, ascending (idx [B, K] u32 with
/// K = N − 1, count [B] u32 = N − 1). Built once per batch size with [`full_lists`].
#[derive(Clone, Debug)]
pub struct FullLists<T> {
    pub idx: T,
    pub count: T,
}

/// Full lists for `num_envs` envs of `n` agents: row e·N + i lists {0..N} \ {i} ascending.
/// N = 1 gives K = 0 (an empty idx, count 0: each agent attends to itself only).
pub fn full_lists<B: Backend>(be: &B, num_envs: usize, n: usize) -> FullLists<B::Buf> {
    let k = n.saturating_sub(1);
    let rows = num_envs * n;
    let mut idx = Vec::with_capacity(rows * k);
    for _ in 0..num_envs {
        for i in 0..n {
            idx.extend((0..n as u32).filter(|&j| j as usize != i));
        }
    }
    FullLists {
        idx: be.upload_u32(&idx, "critic.lists.idx"),
        count: be.upload_u32(&vec![k as u32; rows], "critic.lists.count"),
    }
}

/// Activations of one forward over `rows` rows, kept for the backward.
pub struct CriticActs<B: Backend> {
    pub rows: usize,
    /// The `cat` scratch of the encoder over in = [o; a; h] [B, O+U+D] (written by the GPU
    /// only; see [`Backend::linear_forward_cat`]).
    pub input: B::Buf,
    /// Pre-activation scratch [B, D] (shared by the two relu layers; the backwards read outputs).
    pub pre: B::Buf,
    /// e [B, D].
    pub enc: B::Buf,
    /// q' = M e and v of round one [B, D] each (the keys are e itself).
    pub qv1: [B::Buf; 2],
    pub g1: B::Buf,
    pub scores1: B::Buf,
    pub weights1: B::Buf,
    /// q' = M g1 and v of round two (the keys are g1).
    pub qv2: [B::Buf; 2],
    pub g2: B::Buf,
    pub scores2: B::Buf,
    pub weights2: B::Buf,
    /// [e; g1; g2] [B, 3D].
    pub cat: B::Buf,
    pub hid: B::Buf,
    /// Q [B].
    pub q: B::Buf,
    /// Each round's M = Wkᵀ Wq [D, D], folded by the forward from the parameters it ran with.
    pub folded: [B::Buf; 2],
}

/// Gradient scratch of one backward over `rows` rows.
pub struct CriticGradScratch<B: Backend> {
    d_hid: B::Buf,
    d_pre: B::Buf,
    d_cat: B::Buf,
    /// ∂L/∂e, ∂L/∂g1, ∂L/∂g2.
    d_c: [B::Buf; 3],
    /// ∂L/∂q', ∂L/∂(keys), ∂L/∂v of one round [B, D] each.
    d_qkv: [B::Buf; 3],
    d_scores: B::Buf,
    d_in: B::Buf,
    /// ∂L/∂M and Wq (∂L/∂M)ᵀ [D, D] (the fold's backward).
    d_fold: [B::Buf; 2],
}

/// The critic: dims, layout and the views of its parameters in a flat buffer.
pub struct Critic<B: Backend> {
    pub dims: CriticDims,
    pub prefix: String,
    pub layout: ParamLayout,
    pub params: CriticTensors<B::Buf>,
}

impl<B: Backend> Critic<B> {
    /// A critic whose parameters live in `flat` (laid out by [`layout`]`(prefix, dims)`).
    pub fn new(be: &B, prefix: &str, dims: CriticDims, flat: &B::Buf) -> Self {
        let layout = layout(prefix, &dims);
        assert!(
            B::len(flat) >= layout.total(),
            "critic: parameter buffer too small"
        );
        let params = CriticTensors::views(prefix, &layout, |o, n| be.slice(flat, o, n));
        Critic {
            dims,
            prefix: prefix.to_string(),
            layout,
            params,
        }
    }

    /// Views of the gradient tensors in `grads` (same layout as the parameters).
    pub fn grad_views(&self, be: &B, grads: &B::Buf) -> CriticTensors<B::Buf> {
        CriticTensors::views(&self.prefix, &self.layout, |o, n| be.slice(grads, o, n))
    }

    /// Buffers for a forward over `rows` rows.
    pub fn alloc_acts(&self, be: &B, rows: usize) -> CriticActs<B> {
        let (d, ks) = (self.dims.hidden, self.dims.slots() + 1);
        let z = |n: usize, l: &str| be.zeros(n, l);
        CriticActs {
            rows,
            input: be.cat_scratch(rows * self.dims.input(), "critic.input"),
            pre: z(rows * d, "critic.pre"),
            enc: z(rows * d, "critic.enc"),
            qv1: [z(rows * d, "critic.q1"), z(rows * d, "critic.v1")],
            g1: z(rows * d, "critic.g1"),
            scores1: z(rows * ks, "critic.scores1"),
            weights1: z(rows * ks, "critic.weights1"),
            qv2: [z(rows * d, "critic.q2"), z(rows * d, "critic.v2")],
            g2: z(rows * d, "critic.g2"),
            scores2: z(rows * ks, "critic.scores2"),
            weights2: z(rows * ks, "critic.weights2"),
            cat: be.cat_scratch(rows * 3 * d, "critic.cat"),
            hid: z(rows * d, "critic.hid"),
            q: z(rows, "critic.q"),
            folded: [
                z(d * d, "critic.round1.folded"),
                z(d * d, "critic.round2.folded"),
            ],
        }
    }

    /// Gradient scratch for a backward over `rows` rows.
    pub fn alloc_grad_scratch(&self, be: &B, rows: usize) -> CriticGradScratch<B> {
        let (d, ks) = (self.dims.hidden, self.dims.slots() + 1);
        let z = |n: usize, l: &str| be.zeros(n, l);
        CriticGradScratch {
            d_hid: z(rows * d, "critic.d_hid"),
            d_pre: z(rows * d, "critic.d_pre"),
            d_cat: be.cat_scratch(rows * 3 * d, "critic.d_cat"),
            d_c: [
                z(rows * d, "critic.d_e"),
                z(rows * d, "critic.d_g1"),
                z(rows * d, "critic.d_g2"),
            ],
            d_qkv: [
                z(rows * d, "critic.dq"),
                z(rows * d, "critic.dk"),
                z(rows * d, "critic.dv"),
            ],
            d_scores: z(rows * ks, "critic.d_scores"),
            d_in: be.cat_scratch(rows * self.dims.input(), "critic.d_in"),
            d_fold: [z(d * d, "critic.d_fold"), z(d * d, "critic.d_fold_t")],
        }
    }

    /// The forward of the module docs. `obs` [B, O], `act` [B, U], `h` [B, D], `lists` from
    /// [`full_lists`] for B / N envs; writes every buffer of `a` (Q in `a.q`).
    pub fn forward(
        &self,
        be: &B,
        obs: &B::Buf,
        act: &B::Buf,
        h: &B::Buf,
        lists: &FullLists<B::Buf>,
        a: &mut CriticActs<B>,
    ) {
        let (rows, d, o, u) = (a.rows, self.dims.hidden, self.dims.obs, self.dims.actions);
        let (n, k) = (self.dims.agents, self.dims.slots());
        assert_eq!(
            rows % n.max(1),
            0,
            "critic: rows {rows} is not a multiple of N = {n}"
        );
        let p = &self.params;

        // e = relu(W_e [o; a; h] + b_e), over the three blocks as they are.
        let input = [(obs, o), (act, u), (h, d)];
        be.linear_forward_cat_relu(
            &input,
            &a.input,
            &p.enc_w,
            Some(&p.enc_b),
            &a.pre,
            &a.enc,
            rows,
            d,
        );
        // Round one on e, round two on g1, both over every agent of the env; q and k folded
        // (M = Wkᵀ Wq: the weight gradient of rows Wq with dy Wk), the keys x itself.
        for (x, [wq, wk, wv], m, [q, v], out, scores, weights) in [
            (
                &a.enc,
                &p.round1,
                &a.folded[0],
                &a.qv1,
                &a.g1,
                &a.scores1,
                &a.weights1,
            ),
            (
                &a.g1,
                &p.round2,
                &a.folded[1],
                &a.qv2,
                &a.g2,
                &a.scores2,
                &a.weights2,
            ),
        ] {
            fold_qk(be, wq, wk, m, d);
            be.attention_round_forward(&AttnRound {
                x,
                m,
                wv,
                idx: &lists.idx,
                count: &lists.count,
                qv: [q, v],
                saved: [out, scores, weights],
                rows,
                n_agents: n,
                k_slots: k,
                d,
            });
        }
        // hid = relu(W_1 [e; g1; g2] + b_1); Q = W_2 hid + b_2.
        let c = [(&a.enc, d), (&a.g1, d), (&a.g2, d)];
        be.linear_forward_cat_relu(
            &c,
            &a.cat,
            &p.head0_w,
            Some(&p.head0_b),
            &a.pre,
            &a.hid,
            rows,
            d,
        );
        be.linear_forward(&a.hid, &p.head1_w, Some(&p.head1_b), &a.q, rows, d, 1);
    }

    /// Backward: given dq = ∂L/∂Q [B], accumulate (`+=`) every parameter gradient into `g`
    /// (views from [`Critic::grad_views`]) and, if `d_action` [B, U] is given, write ∂L/∂a
    /// into it. `obs`, `act`, `h`, `lists` and `a` are the forward's (the inputs unchanged since).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        be: &B,
        [obs, act, h]: [&B::Buf; 3],
        lists: &FullLists<B::Buf>,
        a: &CriticActs<B>,
        dq: &B::Buf,
        g: &CriticTensors<B::Buf>,
        s: &CriticGradScratch<B>,
        d_action: Option<&B::Buf>,
    ) {
        self.backward_impl(be, [obs, act, h], lists, a, dq, Some(g), s, d_action);
    }

    /// ∂L/∂a [B, U] alone (written into `d_action`), no parameter gradients: the actor's step
    /// moves the actor along ∂Q/∂a and leaves the critic as it is, so the critic's dW/db GEMMs
    /// of that pass are not computed. Same ∂L/∂a as [`Critic::backward`] (the same calls).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_action(
        &self,
        be: &B,
        [obs, act, h]: [&B::Buf; 3],
        lists: &FullLists<B::Buf>,
        a: &CriticActs<B>,
        dq: &B::Buf,
        s: &CriticGradScratch<B>,
        d_action: &B::Buf,
    ) {
        self.backward_impl(be, [obs, act, h], lists, a, dq, None, s, Some(d_action));
    }

    /// [`Critic::backward`] with the parameter gradients optional (`g = None`: only the input
    /// gradients flow).
    #[allow(clippy::too_many_arguments)]
    fn backward_impl(
        &self,
        be: &B,
        [obs, act, h]: [&B::Buf; 3],
        lists: &FullLists<B::Buf>,
        a: &CriticActs<B>,
        dq: &B::Buf,
        g: Option<&CriticTensors<B::Buf>>,
        s: &CriticGradScratch<B>,
        d_action: Option<&B::Buf>,
    ) {
        let (rows, d, o, u) = (a.rows, self.dims.hidden, self.dims.obs, self.dims.actions);
        let (n, k) = (self.dims.agents, self.dims.slots());
        let p = &self.params;
        let [d_e, d_g1, d_g2] = &s.d_c;
        let [dqq, dk, dv] = &s.d_qkv;

        // A linear layer's backward: dx written; dW, db accumulated only when `g` is given.
        let linear = |x: &B::Buf,
                      w: &B::Buf,
                      dy: &B::Buf,
                      dx: &B::Buf,
                      grads: Option<(&B::Buf, Option<&B::Buf>)>,
                      din: usize,
                      dout: usize| match grads {
            Some((dw, db)) => be.linear_backward(x, w, dy, Some(dx), dw, db, rows, din, dout),
            None => be.linear_backward_input(w, dy, dx, rows, din, dout),
        };
        // Q = W_2 hid + b_2; hid = relu(W_1 cat + b_1).
        linear(
            &a.hid,
            &p.head1_w,
            dq,
            &s.d_hid,
            g.map(|g| (&g.head1_w, Some(&g.head1_b))),
            d,
            1,
        );
        be.act_backward(Act::Relu, &a.hid, &s.d_hid, &s.d_pre, rows * d);
        be.linear_backward_cat(
            &[(&a.enc, d), (&a.g1, d), (&a.g2, d)],
            &a.cat,
            &p.head0_w,
            &s.d_pre,
            &[Some(d_e), Some(d_g1), Some(d_g2)],
            &s.d_cat,
            g.map(|g| &g.head0_w),
            g.map(|g| &g.head0_b),
            rows,
            d,
        );
        // g2 = tanh(att(Wq2 g1, Wk2 g1, Wv2 g1)) into d_g1, then
        // g1 = tanh(att(Wq1 e, Wk1 e, Wv1 e)) into d_e.
        for (x, ws, gws, m, [q, v], out, scores, weights, dout, dx) in [
            (
                &a.g1,
                &p.round2,
                g.map(|g| &g.round2),
                &a.folded[1],
                &a.qv2,
                &a.g2,
                &a.scores2,
                &a.weights2,
                d_g2,
                d_g1,
            ),
            (
                &a.enc,
                &p.round1,
                g.map(|g| &g.round1),
                &a.folded[0],
                &a.qv1,
                &a.g1,
                &a.scores1,
                &a.weights1,
                d_g1,
                d_e,
            ),
        ] {
            let [wq, wk, wv] = ws.each_ref();
            let round = AttnRound {
                x,
                m,
                wv,
                idx: &lists.idx,
                count: &lists.count,
                qv: [q, v],
                saved: [out, scores, weights],
                rows,
                n_agents: n,
                k_slots: k,
                d,
            };
            folded_round_backward(
                be,
                &round,
                [wq, wk],
                dout,
                [dqq, dk, dv],
                &s.d_scores,
                dx,
                gws.map(|g| g.each_ref()),
                s.d_fold.each_ref(),
            );
        }
        // e = relu(W_e [o; a; h] + b_e): ∂L/∂a is the action block's input gradient (the
        // observation's and h's are not wanted).
        be.act_backward(Act::Relu, &a.enc, d_e, &s.d_pre, rows * d);
        be.linear_backward_cat(
            &[(obs, o), (act, u), (h, d)],
            &a.input,
            &p.enc_w,
            &s.d_pre,
            &[None, d_action, None],
            &s.d_in,
            g.map(|g| &g.enc_w),
            g.map(|g| &g.enc_b),
            rows,
            d,
        );
    }
}
