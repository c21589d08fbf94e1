//! The AC2C actor (DESIGN §2), parameters shared by all agents, forward and backward composed
//! from the engine's kernels on either [`Backend`].
//!
//! For B = E·N agent rows with observation o [B, O], GRU state h [B, D] and padded neighbour
//! lists (one-hop n1, two-hop n2: idx [B, K], count [B]):
//! ```text
//!   enc  = relu(W_enc o + b_enc)                                  [B, D]
//!   c0   = GRUCell(enc, h)                                        [B, D]   (also the new h)
//!   c1   = tanh(attention(Wq1 c0, Wk1 c0, Wv1 c0; S1 = N1 ∪ self)) [B, D]
//!   p    = sigmoid(W_c2 relu(W_c1 [c0; c1] + b_c1) + b_c2)        [B]
//!   z    = 1[p > T]                    (Gate::Learned; Open: z ≡ 1; Closed: z ≡ 0)
//!   c2   = z · tanh(attention(Wq2 c1, Wk2 c1, Wv2 c1; S2 = N2 ∪ self))   rows with z = 0 skipped
//!   hid  = relu(W_p1 [c0; c1; c2] + b_p1)                         [B, D]
//!   y    = W_p2 hid + b_p2                                        [B, U]   (pre tanh / softmax)
//!   value = W_v hid + b_v                                         [B]      (REINFORCE envs)
//! ```
//! The backward of the policy path ([`Actor::backward`]) takes ∂L/∂y (and ∂L/∂value) and
//! accumulates every parameter gradient reached through c0, c1, c2 (z is a hard gate: constant).
//! The controller learns only from its own loss ([`Actor::controller_backward`]): its inputs
//! [c0; c1] are detached (DESIGN §2), so that backward stops at W_c1.
//! Parameter names follow DESIGN §8 (PyTorch conventions, weight [out, in]).

use crate::cpu::activation::Act;
use crate::engine::{Backend, ParamLayout};

/// Sizes of one actor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActorDims {
    /// N agents per env.
    pub agents: usize,
    /// O observation features.
    pub obs: usize,
    /// D hidden size (128 in the paper).
    pub hidden: usize,
    /// U policy outputs.
    pub actions: usize,
    /// Whether the value head (REINFORCE baseline) exists.
    pub value_head: bool,
}

impl ActorDims {
    /// K neighbour slots per row (N − 1).
    pub fn slots(&self) -> usize {
        self.agents.saturating_sub(1)
    }
}

/// How the second round's gate is set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Gate {
    /// z = 1[p > T] from the controller (AC2C).
    Learned { threshold: f32 },
    /// z ≡ 1: round two for every agent (ablation "without controller"; controller labels).
    Open,
    /// z ≡ 0: round two skipped (ablation "one round").
    Closed,
}

/// The parameter layout of the actor under `prefix` (e.g. "actor").
pub fn layout(prefix: &str, d: &ActorDims) -> ParamLayout {
    let (o, h, u) = (d.obs, d.hidden, d.actions);
    let mut l = ParamLayout::new();
    let n = |s: &str| format!("{prefix}.{s}");
    l.add(&n("encoder.weight"), &[h, o]);
    l.add(&n("encoder.bias"), &[h]);
    l.add(&n("gru.weight_ih"), &[3 * h, h]);
    l.add(&n("gru.weight_hh"), &[3 * h, h]);
    l.add(&n("gru.bias_ih"), &[3 * h]);
    l.add(&n("gru.bias_hh"), &[3 * h]);
    for r in ["round1", "round2"] {
        for w in ["wq", "wk", "wv"] {
            l.add(&n(&format!("{r}.{w}")), &[h, h]);
        }
    }
    l.add(&n("controller.0.weight"), &[h, 2 * h]);
    l.add(&n("controller.0.bias"), &[h]);
    l.add(&n("controller.1.weight"), &[1, h]);
    l.add(&n("controller.1.bias"), &[1]);
    l.add(&n("policy.0.weight"), &[h, 3 * h]);
    l.add(&n("policy.0.bias"), &[h]);
    l.add(&n("policy.1.weight"), &[u, h]);
    l.add(&n("policy.1.bias"), &[u]);
    if d.value_head {
        l.add(&n("value.weight"), &[1, h]);
        l.add(&n("value.bias"), &[1]);
    }
    l
}

/// PyTorch's default init bound for a tensor of the actor: 1/√fan_in, where fan_in is the
/// weight's in-features (for a bias, its layer's) and D for every GRU tensor.
pub fn init_bound(prefix: &str, d: &ActorDims, name: &str) -> f32 {
    let (o, h) = (d.obs as f32, d.hidden as f32);
    let local = name
        .strip_prefix(prefix)
        .and_then(|s| s.strip_prefix('.'))
        .unwrap_or(name);
    let fan_in = match local.split('.').next().unwrap_or("") {
        "encoder" => o,
        "gru" | "round1" | "round2" | "value" => h,
        "controller" if local.starts_with("controller.0") => 2.0 * h,
        "controller" => h,
        "policy" if local.starts_with("policy.0") => 3.0 * h,
        _ => h,
    };
    1.0 / fan_in.max(1.0).sqrt()
}

/// Views of the actor's tensors in one flat buffer (parameters, or gradients: same layout).
#[derive(Clone, Debug)]
pub struct ActorTensors<T> {
    pub enc_w: T,
    pub enc_b: T,
    pub gru_wih: T,
    pub gru_whh: T,
    pub gru_bih: T,
    pub gru_bhh: T,
    /// [Wq, Wk, Wv] of round one and round two.
    pub round1: [T; 3],
    pub round2: [T; 3],
    pub ctrl0_w: T,
    pub ctrl0_b: T,
    pub ctrl1_w: T,
    pub ctrl1_b: T,
    pub pol0_w: T,
    pub pol0_b: T,
    pub pol1_w: T,
    pub pol1_b: T,
    pub value: Option<(T, T)>,
}

impl<T> ActorTensors<T> {
    /// Views into `flat` (laid out by [`layout`]) through `view(offset, len)`.
    pub fn views(prefix: &str, l: &ParamLayout, view: impl Fn(usize, usize) -> T) -> Self {
        let v = |s: &str| {
            let e = l.entry(&format!("{prefix}.{s}"));
            view(e.offset, e.len)
        };
        let value = l
            .get(&format!("{prefix}.value.weight"))
            .map(|_| (v("value.weight"), v("value.bias")));
        ActorTensors {
            enc_w: v("encoder.weight"),
            enc_b: v("encoder.bias"),
            gru_wih: v("gru.weight_ih"),
            gru_whh: v("gru.weight_hh"),
            gru_bih: v("gru.bias_ih"),
            gru_bhh: v("gru.bias_hh"),
            round1: [v("round1.wq"), v("round1.wk"), v("round1.wv")],
            round2: [v("round2.wq"), v("round2.wk"), v("round2.wv")],
            ctrl0_w: v("controller.0.weight"),
            ctrl0_b: v("controller.0.bias"),
            ctrl1_w: v("controller.1.weight"),
            ctrl1_b: v("controller.1.bias"),
            pol0_w: v("policy.0.weight"),
            pol0_b: v("policy.0.bias"),
            pol1_w: v("policy.1.weight"),
            pol1_b: v("policy.1.bias"),
            value,
        }
    }
}

/// Activations of one forward over `rows` rows, kept for the backward.
pub struct ActorActs<B: Backend> {
    pub rows: usize,
    /// Pre-activation scratch [B, D] (shared by the layers; the backwards need only outputs).
    pub pre: B::Buf,
    pub enc: B::Buf,
    /// c0 = the new GRU state [B, D].
    pub c0: B::Buf,
    pub gru_saved: B::Buf,
    /// q, k, v of round one [B, D] each.
    pub qkv1: [B::Buf; 3],
    pub c1: B::Buf,
    pub scores1: B::Buf,
    pub weights1: B::Buf,
    /// [c0; c1] [B, 2D], the controller's input.
    pub cat01: B::Buf,
    pub ctrl_h: B::Buf,
    /// Controller logit [B] and p = sigmoid(logit) [B].
    pub logit: B::Buf,
    pub p: B::Buf,
    /// Gate z [B] (0 or 1).
    pub z: B::Buf,
    pub qkv2: [B::Buf; 3],
    pub c2: B::Buf,
    pub scores2: B::Buf,
    pub weights2: B::Buf,
    /// [c0; c1; c2] [B, 3D].
    pub cat012: B::Buf,
    pub hid: B::Buf,
    /// Policy output y [B, U] (before tanh / softmax).
    pub y: B::Buf,
    /// Value head [B] (when present).
    pub value: Option<B::Buf>,
    /// The gate the forward ran with.
    pub gate: Gate,
}

/// Gradient scratch of one backward over `rows` rows.
pub struct ActorGradScratch<B: Backend> {
    d_hid: B::Buf,
    d_pre: B::Buf,
    d_cat012: B::Buf,
    d_c: [B::Buf; 3],
    d_qkv: [B::Buf; 3],
    d_scores: B::Buf,
    tmp: B::Buf,
    d_enc: B::Buf,
    d_h: B::Buf,
}

impl<B: Backend> ActorGradScratch<B> {
    /// ∂L/∂h [B, D] of the last backward (the previous step's c0 gradient, for BPTT).
    pub fn d_h(&self) -> &B::Buf {
        &self.d_h
    }
}

/// How [`Actor::controller_labels`] turns a policy output into an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelAct {
    /// a = tanh(y) (CN, PP forces).
    Tanh,
    /// a = softmax(y) (TJ action probabilities).
    Softmax,
}

/// Scratch of [`Actor::controller_labels`]; `label` [B] is its output.
pub struct LabelScratch<B: Backend> {
    qkv: [B::Buf; 3],
    c2_open: B::Buf,
    c2_zero: B::Buf,
    scores: B::Buf,
    weights: B::Buf,
    cat: B::Buf,
    pre: B::Buf,
    hid: B::Buf,
    y: [B::Buf; 2],
    a: [B::Buf; 2],
    /// label [B] f32 (0 or 1).
    pub label: B::Buf,
}

/// Neighbour lists of one step: idx [B, K] u32 and count [B] u32 for one and two hops.
pub struct Lists<'a, T> {
    pub n1_idx: &'a T,
    pub n1_count: &'a T,
    pub n2_idx: &'a T,
    pub n2_count: &'a T,
}

// Four references: copyable whatever T is (a derive would demand T: Copy).
impl<T> Clone for Lists<'_, T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Lists<'_, T> {}

/// The actor: dims, layout and the views of its parameters in a flat buffer.
pub struct Actor<B: Backend> {
    pub dims: ActorDims,
    pub prefix: String,
    pub layout: ParamLayout,
    pub params: ActorTensors<B::Buf>,
}

impl<B: Backend> Actor<B> {
    /// An actor whose parameters live in `flat` (laid out by [`layout`]`(prefix, dims)`).
    pub fn new(be: &B, prefix: &str, dims: ActorDims, flat: &B::Buf) -> Self {
        let layout = layout(prefix, &dims);
        assert!(
            B::len(flat) >= layout.total(),
            "actor: parameter buffer too small"
        );
        let params = ActorTensors::views(prefix, &layout, |o, n| be.slice(flat, o, n));
        Actor {
            dims,
            prefix: prefix.to_string(),
            layout,
            params,
        }
    }

    /// Views of the gradient tensors in `grads` (same layout as the parameters).
    pub fn grad_views(&self, be: &B, grads: &B::Buf) -> ActorTensors<B::Buf> {
        ActorTensors::views(&self.prefix, &self.layout, |o, n| be.slice(grads, o, n))
    }

    /// Buffers for a forward over `rows` rows.
    pub fn alloc_acts(&self, be: &B, rows: usize) -> ActorActs<B> {
        let (d, ks, u) = (self.dims.hidden, self.dims.slots() + 1, self.dims.actions);
        let z = |n: usize, l: &str| be.zeros(n, l);
        ActorActs {
            rows,
            pre: z(rows * d, "actor.pre"),
            enc: z(rows * d, "actor.enc"),
            c0: z(rows * d, "actor.c0"),
            gru_saved: z(rows * 4 * d, "actor.gru_saved"),
            qkv1: [
                z(rows * d, "actor.q1"),
                z(rows * d, "actor.k1"),
                z(rows * d, "actor.v1"),
            ],
            c1: z(rows * d, "actor.c1"),
            scores1: z(rows * ks, "actor.scores1"),
            weights1: z(rows * ks, "actor.weights1"),
            cat01: z(rows * 2 * d, "actor.cat01"),
            ctrl_h: z(rows * d, "actor.ctrl_h"),
            logit: z(rows, "actor.logit"),
            p: z(rows, "actor.p"),
            z: z(rows, "actor.z"),
            qkv2: [
                z(rows * d, "actor.q2"),
                z(rows * d, "actor.k2"),
                z(rows * d, "actor.v2"),
            ],
            c2: z(rows * d, "actor.c2"),
            scores2: z(rows * ks, "actor.scores2"),
            weights2: z(rows * ks, "actor.weights2"),
            cat012: z(rows * 3 * d, "actor.cat012"),
            hid: z(rows * d, "actor.hid"),
            y: z(rows * u, "actor.y"),
            value: self.dims.value_head.then(|| z(rows, "actor.value")),
            gate: Gate::Closed,
        }
    }

    /// Gradient scratch for a backward over `rows` rows.
    pub fn alloc_grad_scratch(&self, be: &B, rows: usize) -> ActorGradScratch<B> {
        let (d, ks) = (self.dims.hidden, self.dims.slots() + 1);
        let z = |n: usize, l: &str| be.zeros(n, l);
        ActorGradScratch {
            d_hid: z(rows * d, "actor.d_hid"),
            d_pre: z(rows * d, "actor.d_pre"),
            d_cat012: z(rows * 3 * d, "actor.d_cat012"),
            d_c: [
                z(rows * d, "actor.d_c0"),
                z(rows * d, "actor.d_c1"),
                z(rows * d, "actor.d_c2"),
            ],
            d_qkv: [
                z(rows * d, "actor.dq"),
                z(rows * d, "actor.dk"),
                z(rows * d, "actor.dv"),
            ],
            d_scores: z(rows * ks, "actor.d_scores"),
            tmp: z(rows * d, "actor.tmp"),
            d_enc: z(rows * d, "actor.d_enc"),
            d_h: z(rows * d, "actor.d_h"),
        }
    }

    /// The forward of the module docs. `obs` [B, O], `h` [B, D]; writes every buffer of `a`.
    pub fn forward(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        gate: Gate,
        a: &mut ActorActs<B>,
    ) {
        let (rows, d, o) = (a.rows, self.dims.hidden, self.dims.obs);
        let (n, k) = (self.dims.agents, self.dims.slots());
        assert_eq!(
            rows % n.max(1),
            0,
            "actor: rows {rows} is not a multiple of N = {n}"
        );
        let p = &self.params;
        a.gate = gate;

        // 1. Encoder.
        be.linear_forward(obs, &p.enc_w, Some(&p.enc_b), &a.pre, rows, o, d);
        be.act_forward(Act::Relu, &a.pre, &a.enc, rows * d);
        // 2. GRU: c0 = h'.
        be.gru_forward(
            &a.enc,
            h,
            &p.gru_wih,
            &p.gru_whh,
            &p.gru_bih,
            &p.gru_bhh,
            &a.c0,
            &a.gru_saved,
            rows,
            d,
            d,
        );
        // 3. Round one over N1 ∪ self.
        for (w, t) in p.round1.iter().zip(&a.qkv1) {
            be.linear_forward(&a.c0, w, None, t, rows, d, d);
        }
        let [q1, k1, v1] = &a.qkv1;
        be.attention_forward(
            q1,
            k1,
            v1,
            lists.n1_idx,
            lists.n1_count,
            None,
            &a.c1,
            &a.scores1,
            &a.weights1,
            n,
            k,
            d,
        );
        // 4. Controller: p = sigmoid(W_c2 relu(W_c1 [c0; c1] + b) + b), z.
        be.concat(&a.c0, &a.cat01, rows, d, 2 * d, 0);
        be.concat(&a.c1, &a.cat01, rows, d, 2 * d, d);
        be.linear_forward(
            &a.cat01,
            &p.ctrl0_w,
            Some(&p.ctrl0_b),
            &a.pre,
            rows,
            2 * d,
            d,
        );
        be.act_forward(Act::Relu, &a.pre, &a.ctrl_h, rows * d);
        be.linear_forward(
            &a.ctrl_h,
            &p.ctrl1_w,
            Some(&p.ctrl1_b),
            &a.logit,
            rows,
            d,
            1,
        );
        be.act_forward(Act::Sigmoid, &a.logit, &a.p, rows);
        match gate {
            Gate::Learned { threshold } => be.threshold(&a.p, &a.z, rows, threshold),
            Gate::Open => be.fill(&a.z, rows, 1.0),
            Gate::Closed => be.fill(&a.z, rows, 0.0),
        }
        // 5. Round two over N2 ∪ self, gated (rows with z = 0 do no work).
        if gate == Gate::Closed {
            be.clear(&a.c2);
        } else {
            for (w, t) in p.round2.iter().zip(&a.qkv2) {
                be.linear_forward(&a.c1, w, None, t, rows, d, d);
            }
            let [q2, k2, v2] = &a.qkv2;
            let z = (gate != Gate::Open).then_some(&a.z);
            be.attention_forward(
                q2,
                k2,
                v2,
                lists.n2_idx,
                lists.n2_count,
                z,
                &a.c2,
                &a.scores2,
                &a.weights2,
                n,
                k,
                d,
            );
        }
        // 6. Policy (and value) head on [c0; c1; c2].
        self.head(
            be,
            rows,
            [&a.c0, &a.c1, &a.c2],
            &a.cat012,
            &a.pre,
            &a.hid,
            &a.y,
        );
        if let (Some((w, b)), Some(v)) = (&p.value, &a.value) {
            be.linear_forward(&a.hid, w, Some(b), v, rows, d, 1);
        }
    }

    /// The policy head: y [B, U] = W_p2 relu(W_p1 [c0; c1; c2] + b_p1) + b_p2, through the
    /// scratch cat [B, 3D], pre [B, D] and hid [B, D].
    #[allow(clippy::too_many_arguments)]
    fn head(
        &self,
        be: &B,
        rows: usize,
        c: [&B::Buf; 3],
        cat: &B::Buf,
        pre: &B::Buf,
        hid: &B::Buf,
        y: &B::Buf,
    ) {
        let (d, u) = (self.dims.hidden, self.dims.actions);
        let p = &self.params;
        for (i, ci) in c.iter().enumerate() {
            be.concat(ci, cat, rows, d, 3 * d, i * d);
        }
        be.linear_forward(cat, &p.pol0_w, Some(&p.pol0_b), pre, rows, 3 * d, d);
        be.act_forward(Act::Relu, pre, hid, rows * d);
        be.linear_forward(hid, &p.pol1_w, Some(&p.pol1_b), y, rows, d, u);
    }

    /// Scratch for [`Actor::controller_labels`] over `rows` rows.
    pub fn alloc_label_scratch(&self, be: &B, rows: usize) -> LabelScratch<B> {
        let (d, ks, u) = (self.dims.hidden, self.dims.slots() + 1, self.dims.actions);
        let z = |n: usize, l: &str| be.zeros(n, l);
        LabelScratch {
            qkv: [
                z(rows * d, "label.q"),
                z(rows * d, "label.k"),
                z(rows * d, "label.v"),
            ],
            c2_open: z(rows * d, "label.c2_open"),
            c2_zero: z(rows * d, "label.c2_zero"),
            scores: z(rows * ks, "label.scores"),
            weights: z(rows * ks, "label.weights"),
            cat: z(rows * 3 * d, "label.cat"),
            pre: z(rows * d, "label.pre"),
            hid: z(rows * d, "label.hid"),
            y: [z(rows * u, "label.y1"), z(rows * u, "label.y2")],
            a: [z(rows * u, "label.a1"), z(rows * u, "label.a2")],
            label: z(rows, "label"),
        }
    }

    /// The controller's self-supervised labels (DESIGN §2, paper eq. 10–13) for the rows of the
    /// forward `a`: a_I = act(policy(c0, c1, 0)), a_II = act(policy(c0, c1, c2)) with c2
    /// computed for every agent (gate open), label = 1[‖a_I − a_II‖₂ > t] in `s.label`.
    /// `act` maps the policy output to the action the agent takes: tanh (forces) or softmax.
    pub fn controller_labels(
        &self,
        be: &B,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        act: LabelAct,
        t: f32,
        s: &LabelScratch<B>,
    ) {
        let (rows, d, u) = (a.rows, self.dims.hidden, self.dims.actions);
        let (n, k) = (self.dims.agents, self.dims.slots());
        let p = &self.params;
        for (w, q) in p.round2.iter().zip(&s.qkv) {
            be.linear_forward(&a.c1, w, None, q, rows, d, d);
        }
        let [q2, k2, v2] = &s.qkv;
        be.attention_forward(
            q2,
            k2,
            v2,
            lists.n2_idx,
            lists.n2_count,
            None,
            &s.c2_open,
            &s.scores,
            &s.weights,
            n,
            k,
            d,
        );
        be.clear(&s.c2_zero);
        for (c2, (y, ai)) in [&s.c2_zero, &s.c2_open]
            .into_iter()
            .zip(s.y.iter().zip(&s.a))
        {
            self.head(be, rows, [&a.c0, &a.c1, c2], &s.cat, &s.pre, &s.hid, y);
            match act {
                LabelAct::Tanh => be.act_forward(Act::Tanh, y, ai, rows * u),
                LabelAct::Softmax => be.softmax_forward(y, ai, rows, u),
            }
        }
        be.controller_label(&s.a[0], &s.a[1], &s.label, rows, u, t);
    }

    /// Backward of the policy path: given dy = ∂L/∂y [B, U] (and ∂L/∂value [B] when the value
    /// head exists), accumulate (`+=`) the gradients of every parameter except the controller's
    /// into `g` (views from [`Actor::grad_views`]). `obs`, `h` are the forward's inputs.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        dy: &B::Buf,
        dvalue: Option<&B::Buf>,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        self.backward_through_time(be, obs, h, lists, a, dy, dvalue, None, g, s);
    }

    /// [`Actor::backward`] for backprop through time: `dc0_next` [B, D] (if given) is ∂L/∂c0
    /// arriving from the next step (c0 is the next step's h), added before the GRU backward;
    /// afterwards [`ActorGradScratch::d_h`] holds ∂L/∂h [B, D] for the previous step.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_through_time(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        dy: &B::Buf,
        dvalue: Option<&B::Buf>,
        dc0_next: Option<&B::Buf>,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        let (rows, d, o, u) = (a.rows, self.dims.hidden, self.dims.obs, self.dims.actions);
        let (n, k) = (self.dims.agents, self.dims.slots());
        let p = &self.params;
        let [d_c0, d_c1, d_c2] = &s.d_c;
        let [dq, dk, dv] = &s.d_qkv;

        // 6. y = W_p2 hid + b_p2; value = W_v hid + b_v; hid = relu(W_p1 cat012 + b_p1).
        be.linear_backward(
            &a.hid,
            &p.pol1_w,
            dy,
            Some(&s.d_hid),
            &g.pol1_w,
            Some(&g.pol1_b),
            rows,
            d,
            u,
        );
        if let (Some((w, _)), Some((gw, gb)), Some(dval)) = (&p.value, &g.value, dvalue) {
            be.linear_backward(&a.hid, w, dval, Some(&s.tmp), gw, Some(gb), rows, d, 1);
            be.add(&s.tmp, &s.d_hid, rows * d, 1.0);
        }
        be.act_backward(Act::Relu, &a.hid, &s.d_hid, &s.d_pre, rows * d);
        be.linear_backward(
            &a.cat012,
            &p.pol0_w,
            &s.d_pre,
            Some(&s.d_cat012),
            &g.pol0_w,
            Some(&g.pol0_b),
            rows,
            3 * d,
            d,
        );
        for (i, dc) in s.d_c.iter().enumerate() {
            be.split(&s.d_cat012, dc, rows, 3 * d, i * d, d, false);
        }
        // 5. c2 = z · tanh(att(Wq2 c1, Wk2 c1, Wv2 c1)): into d_c1.
        if a.gate != Gate::Closed {
            let [q2, k2, v2] = &a.qkv2;
            let z = (a.gate != Gate::Open).then_some(&a.z);
            be.attention_backward(
                q2,
                k2,
                v2,
                lists.n2_idx,
                lists.n2_count,
                z,
                &a.c2,
                &a.scores2,
                &a.weights2,
                d_c2,
                dq,
                dk,
                dv,
                &s.d_scores,
                n,
                k,
                d,
            );
            for ((w, gw), dt) in p.round2.iter().zip(&g.round2).zip([dq, dk, dv]) {
                be.linear_backward(&a.c1, w, dt, Some(&s.tmp), gw, None, rows, d, d);
                be.add(&s.tmp, d_c1, rows * d, 1.0);
            }
        }
        // 3. c1 = tanh(att(Wq1 c0, Wk1 c0, Wv1 c0)): into d_c0.
        let [q1, k1, v1] = &a.qkv1;
        be.attention_backward(
            q1,
            k1,
            v1,
            lists.n1_idx,
            lists.n1_count,
            None,
            &a.c1,
            &a.scores1,
            &a.weights1,
            d_c1,
            dq,
            dk,
            dv,
            &s.d_scores,
            n,
            k,
            d,
        );
        for ((w, gw), dt) in p.round1.iter().zip(&g.round1).zip([dq, dk, dv]) {
            be.linear_backward(&a.c0, w, dt, Some(&s.tmp), gw, None, rows, d, d);
            be.add(&s.tmp, d_c0, rows * d, 1.0);
        }
        // 2. c0 = GRUCell(enc, h). d_h goes to the caller (BPTT) or is dropped (DDPG, DESIGN §4).
        if let Some(dn) = dc0_next {
            be.add(dn, d_c0, rows * d, 1.0);
        }
        be.gru_backward(
            &a.enc,
            h,
            &p.gru_wih,
            &p.gru_whh,
            &a.gru_saved,
            d_c0,
            Some(&s.d_enc),
            &s.d_h,
            [&g.gru_wih, &g.gru_whh, &g.gru_bih, &g.gru_bhh],
            rows,
            d,
            d,
        );
        // 1. enc = relu(W_enc o + b_enc).
        be.act_backward(Act::Relu, &a.enc, &s.d_enc, &s.d_pre, rows * d);
        be.linear_backward(
            obs,
            &p.enc_w,
            &s.d_pre,
            None,
            &g.enc_w,
            Some(&g.enc_b),
            rows,
            o,
            d,
        );
    }

    /// Backward of the controller's own loss: given ∂L/∂logit [B] (from the BCE on p), accumulate
    /// the gradients of W_c1, b_c1, W_c2, b_c2. Its input [c0; c1] is detached (DESIGN §2).
    pub fn controller_backward(
        &self,
        be: &B,
        a: &ActorActs<B>,
        dlogit: &B::Buf,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        let (rows, d) = (a.rows, self.dims.hidden);
        let p = &self.params;
        // logit = W_c2 ctrl_h + b_c2; ctrl_h = relu(W_c1 cat01 + b_c1).
        be.linear_backward(
            &a.ctrl_h,
            &p.ctrl1_w,
            dlogit,
            Some(&s.d_hid),
            &g.ctrl1_w,
            Some(&g.ctrl1_b),
            rows,
            d,
            1,
        );
        be.act_backward(Act::Relu, &a.ctrl_h, &s.d_hid, &s.d_pre, rows * d);
        be.linear_backward(
            &a.cat01,
            &p.ctrl0_w,
            &s.d_pre,
            None,
            &g.ctrl0_w,
            Some(&g.ctrl0_b),
            rows,
            2 * d,
            d,
        );
    }
}
