//! The AC2C actor (DESIGN §2) and the baselines' actors (§7), parameters shared by all agents, forward and backward composed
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
//!
//! The baselines of DESIGN §7 (TarMAC, SARNet, DICG, DGN) share the encoder, the GRU and the
//! head, and replace steps 3–5 by their own two rounds of messages ([`Comm`]; their forward and
//! backward are in `model::baselines`). Their parameters live under `actor.<module>.…`.

use crate::cpu::activation::Act;
use crate::engine::{AttnOpts, AttnRound, Backend, ParamLayout};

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
    /// The communication module.
    pub comm: Comm,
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

/// The communication module between the GRU and the policy head. Every module turns c0 into
/// the head's c1 and c2 with two rounds over the step's lists (round one over `n1`, round two
/// over `n2`; the baselines are given the one-hop lists twice, DESIGN §7).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Comm {
    /// AC2C (DESIGN §2): round one over one hop, the controller, round two over two hops gated.
    Ac2c,
    /// TarMAC: per round r, signature k, query q and value v of the state h_{r−1} (h_0 = c0),
    /// m_r = Σ softmax(q·k/√D) v (plain dot-product attention, linear output), and the
    /// message updates the state through a GRU cell: h_r = GRU_u(m_r, h_{r−1}); c1 = h_1,
    /// c2 = h_2, and h_2 is the state carried to the next step (messages feed the recurrent
    /// state).
    Tarmac,
    /// SARNet: a memory m_0 = c0; per round the control (the query of the memory) reads the
    /// neighbours' keys and values of their memories, r_r = Σ softmax(q·k/√D) v, and the write
    /// unit updates the memory, m_r = tanh(W_w [m_{r−1}; r_r] + b_w) (W_w shared by the rounds);
    /// c1 = m_1, c2 = m_2, and m_2 is carried to the next step.
    Sarnet,
    /// DICG: the coordination graph μ_ij = softmax_j (e_iᵀ W_a e_j / √D) over S1 (e = c0, the
    /// query W_a e, the key e itself), two GCN layers E^l = tanh(μ (E^{l−1} W_l + b_l)) (E^0 = e),
    /// c1 = E^1, c2 = e + E^2 (the residual).
    Dicg,
    /// DGN: two layers of multi-head ([`DGN_HEADS`]) dot-product attention convolution over
    /// neighbours ∪ self, h_l = relu(W_o,l concat_heads(Σ softmax(q·k/√(D/H)) v) + b_o,l)
    /// (h_0 = c0); the head on [c0; h_1; h_2] is DGN's Q head on [h, h', h''].
    Dgn,
}

/// DGN's attention heads (D must be a multiple).
pub const DGN_HEADS: usize = 4;

impl Comm {
    /// The module name of its parameters (`actor.<module>.…`; AC2C keeps DESIGN §8's names).
    pub fn module(self) -> Option<&'static str> {
        match self {
            Comm::Ac2c => None,
            Comm::Tarmac => Some("tarmac"),
            Comm::Sarnet => Some("sarnet"),
            Comm::Dicg => Some("dicg"),
            Comm::Dgn => Some("dgn"),
        }
    }

    /// Whether the state carried to the next step is c2 (the state after the messages) rather
    /// than c0 (the GRU's output).
    pub fn carries_messages(self) -> bool {
        matches!(self, Comm::Tarmac | Comm::Sarnet)
    }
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
    let qkv = |l: &mut ParamLayout, r: &str| {
        for w in ["wq", "wk", "wv"] {
            l.add(&n(&format!("{r}.{w}")), &[h, h]);
        }
    };
    match d.comm {
        Comm::Ac2c => {
            qkv(&mut l, "round1");
            qkv(&mut l, "round2");
            l.add(&n("controller.0.weight"), &[h, 2 * h]);
            l.add(&n("controller.0.bias"), &[h]);
            l.add(&n("controller.1.weight"), &[1, h]);
            l.add(&n("controller.1.bias"), &[1]);
        }
        Comm::Tarmac => {
            qkv(&mut l, "tarmac.round1");
            qkv(&mut l, "tarmac.round2");
            l.add(&n("tarmac.update.weight_ih"), &[3 * h, h]);
            l.add(&n("tarmac.update.weight_hh"), &[3 * h, h]);
            l.add(&n("tarmac.update.bias_ih"), &[3 * h]);
            l.add(&n("tarmac.update.bias_hh"), &[3 * h]);
        }
        Comm::Sarnet => {
            qkv(&mut l, "sarnet.round1");
            qkv(&mut l, "sarnet.round2");
            l.add(&n("sarnet.write.weight"), &[h, 2 * h]);
            l.add(&n("sarnet.write.bias"), &[h]);
        }
        Comm::Dicg => {
            l.add(&n("dicg.attention.weight"), &[h, h]);
            for g in ["gcn1", "gcn2"] {
                l.add(&n(&format!("dicg.{g}.weight")), &[h, h]);
                l.add(&n(&format!("dicg.{g}.bias")), &[h]);
            }
        }
        Comm::Dgn => {
            for layer in ["layer1", "layer2"] {
                qkv(&mut l, &format!("dgn.{layer}"));
                l.add(&n(&format!("dgn.{layer}.out.weight")), &[h, h]);
                l.add(&n(&format!("dgn.{layer}.out.bias")), &[h]);
            }
        }
    }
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
        "sarnet" if local.starts_with("sarnet.write") => 2.0 * h,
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
    /// The communication module's tensors.
    pub comm: CommTensors<T>,
    pub pol0_w: T,
    pub pol0_b: T,
    pub pol1_w: T,
    pub pol1_b: T,
    pub value: Option<(T, T)>,
}

/// The tensors of each [`Comm`] module. `[Wq, Wk, Wv]` per round (or layer).
#[derive(Clone, Debug)]
pub enum CommTensors<T> {
    Ac2c {
        round1: [T; 3],
        round2: [T; 3],
        ctrl0_w: T,
        ctrl0_b: T,
        ctrl1_w: T,
        ctrl1_b: T,
    },
    Tarmac {
        rounds: [[T; 3]; 2],
        /// The state-update GRU cell: weight_ih, weight_hh, bias_ih, bias_hh.
        update: [T; 4],
    },
    Sarnet {
        rounds: [[T; 3]; 2],
        write_w: T,
        write_b: T,
    },
    Dicg {
        /// W_a of the coordination graph's scores (applied as q = W_a e).
        attn_w: T,
        /// (weight, bias) of the two GCN layers.
        gcn: [(T, T); 2],
    },
    Dgn {
        layers: [[T; 3]; 2],
        /// (weight, bias) of each layer's output projection W_o.
        out: [(T, T); 2],
    },
}

impl<T> ActorTensors<T> {
    /// Views into `flat` (laid out by [`layout`]) through `view(offset, len)`.
    pub fn views(prefix: &str, l: &ParamLayout, view: impl Fn(usize, usize) -> T) -> Self {
        let v = |s: &str| {
            let e = l.entry(&format!("{prefix}.{s}"));
            view(e.offset, e.len)
        };
        let qkv = |r: &str| {
            [
                v(&format!("{r}.wq")),
                v(&format!("{r}.wk")),
                v(&format!("{r}.wv")),
            ]
        };
        let has = |s: &str| l.get(&format!("{prefix}.{s}")).is_some();
        let value = has("value.weight").then(|| (v("value.weight"), v("value.bias")));
        let comm = if has("round1.wq") {
            CommTensors::Ac2c {
                round1: qkv("round1"),
                round2: qkv("round2"),
                ctrl0_w: v("controller.0.weight"),
                ctrl0_b: v("controller.0.bias"),
                ctrl1_w: v("controller.1.weight"),
                ctrl1_b: v("controller.1.bias"),
            }
        } else if has("tarmac.round1.wq") {
            CommTensors::Tarmac {
                rounds: [qkv("tarmac.round1"), qkv("tarmac.round2")],
                update: ["weight_ih", "weight_hh", "bias_ih", "bias_hh"]
                    .map(|t| v(&format!("tarmac.update.{t}"))),
            }
        } else if has("sarnet.round1.wq") {
            CommTensors::Sarnet {
                rounds: [qkv("sarnet.round1"), qkv("sarnet.round2")],
                write_w: v("sarnet.write.weight"),
                write_b: v("sarnet.write.bias"),
            }
        } else if has("dicg.attention.weight") {
            CommTensors::Dicg {
                attn_w: v("dicg.attention.weight"),
                gcn: ["gcn1", "gcn2"]
                    .map(|g| (v(&format!("dicg.{g}.weight")), v(&format!("dicg.{g}.bias")))),
            }
        } else {
            CommTensors::Dgn {
                layers: [qkv("dgn.layer1"), qkv("dgn.layer2")],
                out: ["layer1", "layer2"].map(|g| {
                    (
                        v(&format!("dgn.{g}.out.weight")),
                        v(&format!("dgn.{g}.out.bias")),
                    )
                }),
            }
        };
        ActorTensors {
            enc_w: v("encoder.weight"),
            enc_b: v("encoder.bias"),
            gru_wih: v("gru.weight_ih"),
            gru_whh: v("gru.weight_hh"),
            gru_bih: v("gru.bias_ih"),
            gru_bhh: v("gru.bias_hh"),
            comm,
            pol0_w: v("policy.0.weight"),
            pol0_b: v("policy.0.bias"),
            pol1_w: v("policy.1.weight"),
            pol1_b: v("policy.1.bias"),
            value,
        }
    }
}

/// The saved activations of one attention round: q, k, v (the inputs the attention read; AC2C's
/// folded rounds keep other tensors in the slots, see [`CommActs::Ac2c`]'s `folded`), scores
/// and weights [B, K+1].
pub struct RoundActs<B: Backend> {
    pub qkv: [B::Buf; 3],
    pub scores: B::Buf,
    pub weights: B::Buf,
}

impl<B: Backend> RoundActs<B> {
    fn alloc(be: &B, rows: usize, width: usize, ks: usize, label: &str) -> Self {
        let z = |n: usize, l: &str| be.zeros(n, &format!("{label}.{l}"));
        RoundActs {
            qkv: [
                z(rows * width, "q"),
                z(rows * width, "k"),
                z(rows * width, "v"),
            ],
            scores: z(rows * ks, "scores"),
            weights: z(rows * ks, "weights"),
        }
    }
}

/// What each [`Comm`] module keeps for its backward (besides c0, c1, c2).
pub enum CommActs<B: Backend> {
    Ac2c {
        round1: RoundActs<B>,
        round2: RoundActs<B>,
        /// [c0; c1] [B, 2D], the controller's input.
        cat01: B::Buf,
        ctrl_h: B::Buf,
        /// Controller logit [B] (p = sigmoid(logit) is [`ActorActs::p`]).
        logit: B::Buf,
        /// [Wk1ᵀ Wq1, Wk2ᵀ Wq2] [D, D]: each round's q and k folded into one matrix
        /// ([`fold_qk`]: q' = (Wkᵀ Wq) c scores against c itself). Both are written by
        /// [`Actor::forward`] (round two's also for the labels' pass when the gate is shut),
        /// by [`Actor::forward_inference`] round two's only when its gate is not shut. The
        /// rounds' q, k, v buffers hold: round one q' and v (k unused: the keys are c0);
        /// round two q', Wv2 s (tanh's input, written by the GPU only under a mask) and
        /// s = Σ α c1 (see [`Actor::forward_inference`]).
        folded: [B::Buf; 2],
    },
    Tarmac {
        rounds: [RoundActs<B>; 2],
        /// The aggregated messages m_1, m_2 [B, D].
        msg: [B::Buf; 2],
        /// The update GRU's saved gates [B, 4D] per round.
        update_saved: [B::Buf; 2],
    },
    Sarnet {
        rounds: [RoundActs<B>; 2],
        /// The reads r_1, r_2 [B, D].
        read: [B::Buf; 2],
        /// The write unit's inputs [m_{r−1}; r_r] [B, 2D].
        write_in: [B::Buf; 2],
    },
    Dicg {
        /// q = W_a e [B, D], shared by both layers (the key is e = c0 itself).
        q: B::Buf,
        /// Layer l's v = E^{l−1} W_l + b_l [B, D].
        v: [B::Buf; 2],
        /// Layer l's scores and μ (the weights) [B, K+1]; μ is the same in both layers.
        scores: [B::Buf; 2],
        weights: [B::Buf; 2],
        /// E^2 [B, D] (c2 = e + E^2; the attention's backward reads its own output).
        e2: B::Buf,
    },
    Dgn {
        /// The full-width q, k, v [B, D] of each layer (split into the heads' below).
        qkv: [[B::Buf; 3]; 2],
        /// Per layer, per head: the head's q, k, v [B, D/H] with its scores and weights.
        heads: [Vec<RoundActs<B>>; 2],
        /// Per layer, per head: the head's attention output [B, D/H].
        head_out: [Vec<B::Buf>; 2],
        /// Per layer: the heads concatenated [B, D] (the output projection's input).
        cat: [B::Buf; 2],
    },
}

/// Activations of one forward over `rows` rows, kept for the backward.
pub struct ActorActs<B: Backend> {
    pub rows: usize,
    /// Pre-activation scratch [B, D] (shared by the layers; the backwards need only outputs).
    pub pre: B::Buf,
    pub enc: B::Buf,
    /// c0 = the GRU's new state [B, D].
    pub c0: B::Buf,
    pub gru_saved: B::Buf,
    /// The communication module's two outputs [B, D] each (AC2C: c2 = 0 where z = 0).
    pub c1: B::Buf,
    pub c2: B::Buf,
    /// p = sigmoid(controller logit) [B] (AC2C; 1 for the baselines, which have no controller:
    /// set once by [`Actor::alloc_acts`]).
    pub p: B::Buf,
    /// Gate z [B] (0 or 1): whether the agent's second round happened (1 for the baselines).
    pub z: B::Buf,
    /// The module's saved activations.
    pub comm: CommActs<B>,
    /// [c0; c1; c2] [B, 3D].
    pub cat012: B::Buf,
    /// The share of [c0; c1] in the head's first layer [B, D], kept by AC2C's training forward
    /// for the labels' pass ([`Backend::linear_forward_cat_relu_keep`]; the CPU writes it, the GPU
    /// forms the whole layer each time and leaves it empty: [`Backend::part_scratch`]).
    head_part: B::Buf,
    pub hid: B::Buf,
    /// Policy output y [B, U] (before tanh / softmax).
    pub y: B::Buf,
    /// Value head [B] (when present).
    pub value: Option<B::Buf>,
    /// The gate the forward ran with.
    pub gate: Gate,
    /// Whether the carried state is c2 ([`Comm::carries_messages`]).
    carries: bool,
    /// Written by [`Actor::forward_inference`]: no backward or labels can follow.
    inference: bool,
}

/// m = Wkᵀ Wq [D, D] (m[o, i] = Σ_r Wk[r, o] Wq[r, i]: the weight gradient of rows Wq with dy
/// Wk): an attention round's q and k folded, q' = m x scoring against x itself
/// (q'_i · x_j = (Wq x_i) · (Wk x_j)). Shared by the actor and the critic.
pub fn fold_qk<B: Backend>(be: &B, wq: &B::Buf, wk: &B::Buf, m: &B::Buf, d: usize) {
    be.clear(m);
    be.linear_weight_grads_many(wq, &[wk], &[wk], &[m], d, d, d);
}

/// The backward of round two's folded projections (q' = m x with m = [`fold_qk`]'s, the keys
/// and the values x itself: AC2C's round two, whose Wv2 comes after the sum, its gradient the
/// caller's), after the attention's backward wrote dq' (for q'), dk (for the keys) and dv (for
/// the values): dx += dq'·m + dk + dv. With `grads` = [∂Wq, ∂Wk], also, through ∂L/∂m = dq'ᵀ x
/// (into `d_m`), ∂L/∂Wq += Wk·∂L/∂m and ∂L/∂Wk += Wq·(∂L/∂m)ᵀ (`tmp` holds the second before
/// it is added). `d_m`, `tmp` [D, D]. The rounds with projected values go through
/// [`folded_round_backward`].
#[allow(clippy::too_many_arguments)]
pub fn folded_projections_backward<B: Backend>(
    be: &B,
    x: &B::Buf,
    [wq, wk]: [&B::Buf; 2],
    m: &B::Buf,
    [dq, dk, dv]: [&B::Buf; 3],
    dx: &B::Buf,
    grads: Option<[&B::Buf; 2]>,
    [d_m, tmp]: [&B::Buf; 2],
    rows: usize,
    d: usize,
) {
    match grads {
        Some([gq, gk]) => {
            be.clear(d_m);
            be.linear_backward_many(x, &[m], &[dq], dx, Some(&[d_m]), rows, d, d);
            unfold_grads(be, [wq, wk], d_m, tmp, [gq, gk], d);
        }
        None => be.linear_backward_many(x, &[m], &[dq], dx, None, rows, d, d),
    }
    be.add(dk, dx, rows * d, 1.0);
    be.add(dv, dx, rows * d, 1.0);
}

/// ∂L/∂Wq += Wk·∂L/∂m and ∂L/∂Wk += Wq·(∂L/∂m)ᵀ from ∂L/∂m (`d_m`) of a fold m = Wkᵀ Wq
/// (`tmp` [D, D] holds the second before it is added).
fn unfold_grads<B: Backend>(
    be: &B,
    [wq, wk]: [&B::Buf; 2],
    d_m: &B::Buf,
    tmp: &B::Buf,
    [gq, gk]: [&B::Buf; 2],
    d: usize,
) {
    be.linear_backward_input_add(d_m, wk, gq, d, d, d);
    be.linear_forward(wq, d_m, None, tmp, d, d, d);
    be.add(tmp, gk, d * d, 1.0);
}

/// The backward of a folded round with projected values ([`AttnRound`]; Wq and Wk the weights
/// its fold m came from) from ∂L/∂out (`dout`): the attention's backward and the projections'
/// input gradient in one call ([`Backend::attention_round_backward`]: dq', dk, dv, `d_scores`
/// written, dx += dq'·m + dv·Wv + dk), then, with `grads` = [∂Wq, ∂Wk, ∂Wv], the weight
/// gradients (∂L/∂Wv += dvᵀ x; through ∂L/∂m = dq'ᵀ x into `d_m`, ∂Wq and ∂Wk):
/// [`Backend::attention_backward`], then the projections' input and weight gradients, the
/// same results whichever comes first. `d_m`, `tmp` [D, D].
#[allow(clippy::too_many_arguments)]
pub fn folded_round_backward<B: Backend>(
    be: &B,
    r: &AttnRound<'_, B::Buf>,
    [wq, wk]: [&B::Buf; 2],
    dout: &B::Buf,
    [dq, dk, dv]: [&B::Buf; 3],
    d_scores: &B::Buf,
    dx: &B::Buf,
    grads: Option<[&B::Buf; 3]>,
    [d_m, tmp]: [&B::Buf; 2],
) {
    be.attention_round_backward(r, dout, [dq, dk, dv], d_scores, dx);
    if let Some([gq, gk, gv]) = grads {
        let d = r.d;
        be.clear(d_m);
        be.linear_weight_grads_many(r.x, &[r.m, r.wv], &[dq, dv], &[d_m, gv], r.rows, d, d);
        unfold_grads(be, [wq, wk], d_m, tmp, [gq, gk], d);
    }
}

/// Rows r0 .. r0 + len of `b`, a per-row buffer of `rows` rows (its width is its length over
/// `rows`). A buffer of width 0 stays itself: empty (the CPU's [`Backend::cat_scratch`]) or a
/// one-word placeholder (the lists of K = 0 slots, as [`crate::train::EmptyLists`] makes them).
fn rows_of<B: Backend>(be: &B, b: &B::Buf, rows: usize, r0: usize, len: usize) -> B::Buf {
    let n = B::len(b);
    if n < rows {
        assert!(
            n <= 1,
            "actor: a buffer of {n} values is not per row of {rows} rows"
        );
        return b.clone();
    }
    assert!(
        n.is_multiple_of(rows),
        "actor: a buffer of {n} values is not per row of {rows} rows"
    );
    let w = n / rows;
    be.slice(b, r0 * w, len * w)
}

impl<B: Backend> RoundActs<B> {
    /// The views of rows r0 .. r0 + len of every buffer (`rows` rows in all).
    fn rows_view(&self, be: &B, rows: usize, r0: usize, len: usize) -> Self {
        let cut = |b: &B::Buf| rows_of(be, b, rows, r0, len);
        RoundActs {
            qkv: self.qkv.each_ref().map(cut),
            scores: cut(&self.scores),
            weights: cut(&self.weights),
        }
    }
}

impl<B: Backend> ActorActs<B> {
    /// Activations for rows r0 .. r0 + len alone, as views into these (the same memory): what a
    /// forward over those rows writes lands in this one's rows. The [D, D] folds are shared.
    fn rows_view(&self, be: &B, r0: usize, len: usize) -> Self {
        let rows = self.rows;
        let cut = |b: &B::Buf| rows_of(be, b, rows, r0, len);
        let round = |r: &RoundActs<B>| r.rows_view(be, rows, r0, len);
        let comm = match &self.comm {
            CommActs::Ac2c {
                round1,
                round2,
                cat01,
                ctrl_h,
                logit,
                folded,
            } => CommActs::Ac2c {
                round1: round(round1),
                round2: round(round2),
                cat01: cut(cat01),
                ctrl_h: cut(ctrl_h),
                logit: cut(logit),
                folded: folded.clone(),
            },
            CommActs::Tarmac {
                rounds,
                msg,
                update_saved,
            } => CommActs::Tarmac {
                rounds: rounds.each_ref().map(round),
                msg: msg.each_ref().map(cut),
                update_saved: update_saved.each_ref().map(cut),
            },
            CommActs::Sarnet {
                rounds,
                read,
                write_in,
            } => CommActs::Sarnet {
                rounds: rounds.each_ref().map(round),
                read: read.each_ref().map(cut),
                write_in: write_in.each_ref().map(cut),
            },
            CommActs::Dicg {
                q,
                v,
                scores,
                weights,
                e2,
            } => CommActs::Dicg {
                q: cut(q),
                v: v.each_ref().map(cut),
                scores: scores.each_ref().map(cut),
                weights: weights.each_ref().map(cut),
                e2: cut(e2),
            },
            CommActs::Dgn {
                qkv,
                heads,
                head_out,
                cat,
            } => CommActs::Dgn {
                qkv: qkv.each_ref().map(|l| l.each_ref().map(cut)),
                heads: heads.each_ref().map(|l| l.iter().map(round).collect()),
                head_out: head_out.each_ref().map(|l| l.iter().map(cut).collect()),
                cat: cat.each_ref().map(cut),
            },
        };
        ActorActs {
            rows: len,
            pre: cut(&self.pre),
            enc: cut(&self.enc),
            c0: cut(&self.c0),
            gru_saved: cut(&self.gru_saved),
            c1: cut(&self.c1),
            c2: cut(&self.c2),
            p: cut(&self.p),
            z: cut(&self.z),
            comm,
            cat012: cut(&self.cat012),
            head_part: cut(&self.head_part),
            hid: cut(&self.hid),
            y: cut(&self.y),
            value: self.value.as_ref().map(cut),
            gate: self.gate,
            carries: self.carries,
            inference: self.inference,
        }
    }

    /// The recurrent state to carry to the next step [B, D]: c0, or c2 for the modules whose
    /// messages feed the state ([`Comm::carries_messages`]).
    pub fn h_next(&self) -> &B::Buf {
        if self.carries {
            &self.c2
        } else {
            &self.c0
        }
    }

    /// Panics for the activations of [`Actor::forward_inference`], which keep nothing a
    /// backward or the controller's labels could read.
    fn check_not_inference(&self) {
        assert!(
            !self.inference,
            "actor: these activations are from forward_inference, which keeps nothing a backward \
             or the controller labels read; run Actor::forward for those"
        );
    }

    /// The controller's logit [B] (AC2C only).
    pub fn logit(&self) -> &B::Buf {
        match &self.comm {
            CommActs::Ac2c { logit, .. } => logit,
            _ => panic!("actor: only AC2C has a controller logit"),
        }
    }

    /// Every saved buffer with a name (for equivalence tests that compare every intermediate).
    pub fn named(&self) -> Vec<(String, &B::Buf)> {
        let mut v: Vec<(String, &B::Buf)> = vec![
            ("enc".into(), &self.enc),
            ("c0".into(), &self.c0),
            ("gru_saved".into(), &self.gru_saved),
            ("c1".into(), &self.c1),
            ("c2".into(), &self.c2),
            ("p".into(), &self.p),
            ("z".into(), &self.z),
            ("hid".into(), &self.hid),
            ("y".into(), &self.y),
        ];
        if let Some(x) = &self.value {
            v.push(("value".into(), x));
        }
        fn round<'a, B: Backend>(
            v: &mut Vec<(String, &'a B::Buf)>,
            name: &str,
            r: &'a RoundActs<B>,
        ) {
            for (t, b) in ["q", "k", "v"].iter().zip(&r.qkv) {
                v.push((format!("{name}.{t}"), b));
            }
            v.push((format!("{name}.scores"), &r.scores));
            v.push((format!("{name}.weights"), &r.weights));
        }
        let open = self.gate != Gate::Closed;
        match &self.comm {
            CommActs::Ac2c {
                round1,
                round2,
                ctrl_h,
                logit,
                folded,
                ..
            } => {
                // (cat01 and cat012 are scratch only some backends write: not listed; nor
                // round two's Wv2 s, which the CPU leaves alone under a mask.)
                round(&mut v, "round1", round1);
                v.push(("round1.folded".into(), &folded[0]));
                if open {
                    let [q, _, sum] = &round2.qkv;
                    v.push(("round2.q".into(), q));
                    v.push(("round2.sum".into(), sum));
                    v.push(("round2.scores".into(), &round2.scores));
                    v.push(("round2.weights".into(), &round2.weights));
                    v.push(("round2.folded".into(), &folded[1]));
                }
                v.push(("ctrl_h".into(), ctrl_h));
                v.push(("logit".into(), logit));
            }
            CommActs::Tarmac {
                rounds,
                msg,
                update_saved,
            } => {
                for r in 0..2 {
                    round(&mut v, &format!("round{}", r + 1), &rounds[r]);
                    v.push((format!("msg{}", r + 1), &msg[r]));
                    v.push((format!("update_saved{}", r + 1), &update_saved[r]));
                }
            }
            CommActs::Sarnet {
                rounds,
                read,
                write_in,
            } => {
                for r in 0..2 {
                    round(&mut v, &format!("round{}", r + 1), &rounds[r]);
                    v.push((format!("read{}", r + 1), &read[r]));
                    v.push((format!("write_in{}", r + 1), &write_in[r]));
                }
            }
            CommActs::Dicg {
                q,
                v: val,
                scores,
                weights,
                e2,
            } => {
                v.push(("q".into(), q));
                for l in 0..2 {
                    v.push((format!("layer{}.v", l + 1), &val[l]));
                    v.push((format!("layer{}.scores", l + 1), &scores[l]));
                    v.push((format!("layer{}.weights", l + 1), &weights[l]));
                }
                v.push(("e2".into(), e2));
            }
            CommActs::Dgn {
                qkv,
                heads,
                head_out,
                cat,
            } => {
                for l in 0..2 {
                    for (t, b) in ["q", "k", "v"].iter().zip(&qkv[l]) {
                        v.push((format!("layer{}.{t}", l + 1), b));
                    }
                    for (h, (ra, o)) in heads[l].iter().zip(&head_out[l]).enumerate() {
                        round(&mut v, &format!("layer{}.head{h}", l + 1), ra);
                        v.push((format!("layer{}.head{h}.out", l + 1), o));
                    }
                    v.push((format!("layer{}.cat", l + 1), &cat[l]));
                }
            }
        }
        v
    }
}

/// Gradient scratch of one backward over `rows` rows.
pub struct ActorGradScratch<B: Backend> {
    pub(super) d_hid: B::Buf,
    pub(super) d_pre: B::Buf,
    pub(super) d_cat012: B::Buf,
    pub(super) d_c: [B::Buf; 3],
    pub(super) d_qkv: [B::Buf; 3],
    pub(super) d_scores: B::Buf,
    pub(super) tmp: B::Buf,
    /// ∂L/∂(a round's message or read) [B, D] (baselines; DICG: ∂L/∂q summed over layers).
    pub(super) d_msg: B::Buf,
    /// DGN: ∂L/∂ of one head's output, q, k, v [B, D/H] (empty for the other modules).
    pub(super) d_head: Vec<B::Buf>,
    pub(super) d_enc: B::Buf,
    pub(super) d_h: B::Buf,
    /// AC2C: one round's ∂L/∂M and Wq (∂L/∂M)ᵀ [D, D] (its fold's backward; round two's,
    /// then round one's).
    pub(super) d_fold: [B::Buf; 2],
}

impl<B: Backend> ActorGradScratch<B> {
    /// ∂L/∂h [B, D] of the last [`Actor::backward_through_time`] (the previous step's carried
    /// state; [`Actor::backward`] does not write it).
    pub fn d_h(&self) -> &B::Buf {
        &self.d_h
    }
}

/// Round two's attention in the folded form ([`Actor::round_two`]): AC2C's scores, the plain
/// sum Σ α c1 out (its tanh comes after Wv2).
const ROUND_TWO_SUM: AttnOpts = AttnOpts {
    tanh: false,
    ..AttnOpts::AC2C
};

/// Which rows [`Actor`]'s round two runs for: none, every row, or the rows whose mask [B] is 1.
#[derive(Clone, Copy)]
enum RoundTwoRows<'a, T> {
    None,
    All,
    Masked(&'a T),
}

/// Whether [`Actor`]'s policy head keeps the share of [c0; c1] of its first layer (the training
/// forward, for the labels), starts from it (the labels' pass: only c2 differs), or neither.
#[derive(Clone, Copy)]
enum HeadPart<'a, T> {
    Once,
    Keep(&'a T),
    Again(&'a T),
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
    /// 1 − z [B]: the rows of the other pass's round two.
    closed: B::Buf,
    /// c2 of the pass the forward did not run [B, D].
    c2_other: B::Buf,
    scores: B::Buf,
    weights: B::Buf,
    cat: B::Buf,
    pre: B::Buf,
    hid: B::Buf,
    y_other: B::Buf,
    /// act of the forward's y and of y_other [B, U].
    a: [B::Buf; 2],
    /// label [B] f32 (0 or 1).
    pub label: B::Buf,
}

impl<B: Backend> LabelScratch<B> {
    /// The actions [B, U] the labels compared: of the forward's own pass (a_II where z = 1,
    /// a_I where z = 0), and of the other pass.
    pub fn actions(&self) -> [&B::Buf; 2] {
        [&self.a[0], &self.a[1]]
    }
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
        assert!(
            dims.comm != Comm::Dgn || dims.hidden.is_multiple_of(DGN_HEADS),
            "actor: DGN needs the hidden size {} to be a multiple of its {DGN_HEADS} heads",
            dims.hidden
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
        let round = |l: &str| RoundActs::alloc(be, rows, d, ks, l);
        let comm = match self.dims.comm {
            Comm::Ac2c => CommActs::Ac2c {
                round1: round("actor.round1"),
                round2: round("actor.round2"),
                cat01: be.cat_scratch(rows * 2 * d, "actor.cat01"),
                ctrl_h: z(rows * d, "actor.ctrl_h"),
                logit: z(rows, "actor.logit"),
                folded: [
                    z(d * d, "actor.round1.folded"),
                    z(d * d, "actor.round2.folded"),
                ],
            },
            Comm::Tarmac => CommActs::Tarmac {
                rounds: [round("actor.tarmac.round1"), round("actor.tarmac.round2")],
                msg: [
                    z(rows * d, "actor.tarmac.m1"),
                    z(rows * d, "actor.tarmac.m2"),
                ],
                update_saved: [
                    z(rows * 4 * d, "actor.tarmac.update_saved1"),
                    z(rows * 4 * d, "actor.tarmac.update_saved2"),
                ],
            },
            Comm::Sarnet => CommActs::Sarnet {
                rounds: [round("actor.sarnet.round1"), round("actor.sarnet.round2")],
                read: [
                    z(rows * d, "actor.sarnet.r1"),
                    z(rows * d, "actor.sarnet.r2"),
                ],
                write_in: [
                    z(rows * 2 * d, "actor.sarnet.write_in1"),
                    z(rows * 2 * d, "actor.sarnet.write_in2"),
                ],
            },
            Comm::Dicg => CommActs::Dicg {
                q: z(rows * d, "actor.dicg.q"),
                v: [z(rows * d, "actor.dicg.v1"), z(rows * d, "actor.dicg.v2")],
                scores: [
                    z(rows * ks, "actor.dicg.scores1"),
                    z(rows * ks, "actor.dicg.scores2"),
                ],
                weights: [
                    z(rows * ks, "actor.dicg.weights1"),
                    z(rows * ks, "actor.dicg.weights2"),
                ],
                e2: z(rows * d, "actor.dicg.e2"),
            },
            Comm::Dgn => {
                let dh = d / DGN_HEADS;
                let heads = |l: usize| -> Vec<RoundActs<B>> {
                    (0..DGN_HEADS)
                        .map(|h| RoundActs::alloc(be, rows, dh, ks, &format!("actor.dgn.l{l}h{h}")))
                        .collect()
                };
                let outs = |l: usize| -> Vec<B::Buf> {
                    (0..DGN_HEADS)
                        .map(|h| z(rows * dh, &format!("actor.dgn.l{l}h{h}.out")))
                        .collect()
                };
                let qkv =
                    |l: usize| ["q", "k", "v"].map(|t| z(rows * d, &format!("actor.dgn.l{l}.{t}")));
                CommActs::Dgn {
                    qkv: [qkv(1), qkv(2)],
                    heads: [heads(1), heads(2)],
                    head_out: [outs(1), outs(2)],
                    cat: [z(rows * d, "actor.dgn.cat1"), z(rows * d, "actor.dgn.cat2")],
                }
            }
        };
        let acts = ActorActs {
            rows,
            pre: z(rows * d, "actor.pre"),
            enc: z(rows * d, "actor.enc"),
            c0: z(rows * d, "actor.c0"),
            gru_saved: z(rows * 4 * d, "actor.gru_saved"),
            c1: z(rows * d, "actor.c1"),
            c2: z(rows * d, "actor.c2"),
            p: z(rows, "actor.p"),
            z: z(rows, "actor.z"),
            comm,
            cat012: be.cat_scratch(rows * 3 * d, "actor.cat012"),
            head_part: be.part_scratch(
                if self.dims.comm == Comm::Ac2c {
                    rows * d
                } else {
                    0
                },
                "actor.head_part",
            ),
            hid: z(rows * d, "actor.hid"),
            y: z(rows * u, "actor.y"),
            value: self.dims.value_head.then(|| z(rows, "actor.value")),
            gate: Gate::Closed,
            carries: self.dims.comm.carries_messages(),
            inference: false,
        };
        if self.dims.comm != Comm::Ac2c {
            // The baselines never write p or z: no controller, the second round for everyone.
            be.fill(&acts.p, rows, 1.0);
            be.fill(&acts.z, rows, 1.0);
        }
        acts
    }

    /// Gradient scratch for a backward over `rows` rows.
    pub fn alloc_grad_scratch(&self, be: &B, rows: usize) -> ActorGradScratch<B> {
        let (d, ks) = (self.dims.hidden, self.dims.slots() + 1);
        let z = |n: usize, l: &str| be.zeros(n, l);
        let d_head = if self.dims.comm == Comm::Dgn {
            ["out", "q", "k", "v"]
                .iter()
                .map(|t| z(rows * d / DGN_HEADS, &format!("actor.d_head_{t}")))
                .collect()
        } else {
            Vec::new()
        };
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
            d_msg: z(rows * d, "actor.d_msg"),
            d_head,
            d_enc: z(rows * d, "actor.d_enc"),
            d_h: z(rows * d, "actor.d_h"),
            d_fold: [z(d * d, "actor.d_fold"), z(d * d, "actor.d_fold_t")],
        }
    }

    /// The forward of the module docs. `obs` [B, O], `h` [B, D]; writes the buffers of `a` a
    /// backward and the labels read (AC2C runs both rounds folded, as
    /// [`Actor::forward_inference`] does: round one's k buffer is not written, nor round two's
    /// Wv2 s on the CPU under a mask, nor the head's kept share on the GPU).
    /// The baselines run both rounds for every agent whatever `gate` says (z ≡ 1, p ≡ 1).
    pub fn forward(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        gate: Gate,
        a: &mut ActorActs<B>,
    ) {
        // Round two's fold whatever the gate: the labels' pass runs round two for the rows the
        // gate shut.
        self.fold(be, true, a);
        self.forward_mode(be, obs, h, lists, gate, a, false);
    }

    /// The forward for acting, where no backward follows (rollouts, evaluation, the target
    /// actor): the same computation as [`Actor::forward`] (AC2C's attention is linear in q and k
    /// and in v, DESIGN §2: no bias, so both score q'_i = (Wkᵀ Wq) c_i against c_j itself and
    /// apply Wv2 after round two's sum, on the open rows only, and the head skips c2's product
    /// where it is 0), keeping nothing for a backward or the labels: no round-two fold when its
    /// gate is shut, no share of the head kept. Its y, value, p, c0, c1, c2 are the forward's
    /// within the products' rounding (the chunks below). z is the threshold of p, so it can
    /// differ where p is within that rounding of T (and that row's c2 and y with it), as it
    /// already can between forwards over different row counts.
    ///
    /// The baselines run [`Actor::forward`]. `a` can go to no backward or label pass.
    ///
    /// Where the backend asks for it ([`Backend::inference_rows`]: the CPU), a batch larger than
    /// that runs as consecutive chunks of whole envs, each through every layer before the next
    /// starts, so that one layer's output is still in cache when the next reads it. Rows never
    /// meet across envs, so the chunks compute the same function as one call; the products may
    /// round differently at a chunk's row count (the GEMM's kernels depend on the shape).
    pub fn forward_inference(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        gate: Gate,
        a: &mut ActorActs<B>,
    ) {
        // The folds once for the whole batch (the chunks' views share them).
        self.fold(be, gate != Gate::Closed, a);
        let n = self.dims.agents.max(1);
        let chunk = (be.inference_rows() / n).max(1) * n;
        if a.rows <= chunk {
            self.forward_mode(be, obs, h, lists, gate, a, true);
            return;
        }
        let rows = a.rows;
        for r0 in (0..rows).step_by(chunk) {
            let len = chunk.min(rows - r0);
            let cut = |b: &B::Buf| rows_of(be, b, rows, r0, len);
            let (i1, c1, i2, c2) = (
                cut(lists.n1_idx),
                cut(lists.n1_count),
                cut(lists.n2_idx),
                cut(lists.n2_count),
            );
            let l = Lists {
                n1_idx: &i1,
                n1_count: &c1,
                n2_idx: &i2,
                n2_count: &c2,
            };
            let mut part = a.rows_view(be, r0, len);
            self.forward_mode(be, &cut(obs), &cut(h), &l, gate, &mut part, true);
            a.gate = part.gate;
        }
        a.inference = true;
    }

    /// AC2C's folds into `a`'s `folded`: round one's, and with `round_two` round two's (no-op
    /// for the baselines).
    fn fold(&self, be: &B, round_two: bool, a: &ActorActs<B>) {
        if let (
            CommTensors::Ac2c {
                round1: [wq1, wk1, _],
                round2: [wq2, wk2, _],
                ..
            },
            CommActs::Ac2c { folded, .. },
        ) = (&self.params.comm, &a.comm)
        {
            let d = self.dims.hidden;
            fold_qk(be, wq1, wk1, &folded[0], d);
            if round_two {
                fold_qk(be, wq2, wk2, &folded[1], d);
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn forward_mode(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        gate: Gate,
        a: &mut ActorActs<B>,
        inference: bool,
    ) {
        let (rows, d, o) = (a.rows, self.dims.hidden, self.dims.obs);
        let n = self.dims.agents;
        assert_eq!(
            rows % n.max(1),
            0,
            "actor: rows {rows} is not a multiple of N = {n}"
        );
        let p = &self.params;
        a.gate = gate;
        a.inference = inference;

        // 1–2. Encoder and GRU: c0 = h'.
        be.encoder_gru_forward(
            [obs, &p.enc_w, &p.enc_b],
            &a.pre,
            &a.enc,
            h,
            [&p.gru_wih, &p.gru_whh, &p.gru_bih, &p.gru_bhh],
            &a.c0,
            &a.gru_saved,
            rows,
            o,
            d,
            d,
        );
        // 3–5. Communication: c1, c2 (and p, z).
        if self.dims.comm == Comm::Ac2c {
            self.ac2c_forward(be, lists, gate, a);
        } else {
            // p and z are ones from the allocation on (no controller, both rounds always).
            a.gate = Gate::Open;
            self.baseline_forward(be, lists, a);
        }
        // 6. Policy (and value) head on [c0; c1; c2], c2's product skipped where z = 0 (c2 is
        // 0 there).
        // AC2C's training forward keeps the share of [c0; c1] for the labels' pass.
        let c2_rows = (a.gate != Gate::Open).then_some(&a.z);
        let c = [&a.c0, &a.c1, &a.c2];
        let part = match self.dims.comm {
            Comm::Ac2c if !inference => HeadPart::Keep(&a.head_part),
            _ => HeadPart::Once,
        };
        self.head(be, rows, c, c2_rows, part, &a.cat012, &a.pre, &a.hid, &a.y);
        if let (Some((w, b)), Some(v)) = (&p.value, &a.value) {
            be.linear_forward(&a.hid, w, Some(b), v, rows, d, 1);
        }
    }

    /// AC2C's step 3, folded: q' = M1 c0 and v = Wv1 c0 from the round's fold M1 = Wk1ᵀ Wq1
    /// (`folded[0]`, written by the caller), then the attention over N1 ∪ self with c0 as the keys
    /// into c1 (scores and weights into the round's buffers). Both forwards.
    fn round_one(&self, be: &B, lists: &Lists<B::Buf>, a: &ActorActs<B>) {
        let (CommTensors::Ac2c { round1: w1, .. }, CommActs::Ac2c { round1, folded, .. }) =
            (&self.params.comm, &a.comm)
        else {
            unreachable!("AC2C tensors")
        };
        let (rows, d) = (a.rows, self.dims.hidden);
        let [q, _, v] = &round1.qkv;
        be.attention_round_forward(&AttnRound {
            x: &a.c0,
            m: &folded[0],
            wv: &w1[2],
            idx: lists.n1_idx,
            count: lists.n1_count,
            qv: [q, v],
            saved: [&a.c1, &round1.scores, &round1.weights],
            rows,
            n_agents: self.dims.agents,
            k_slots: self.dims.slots(),
            d,
        });
    }

    /// AC2C's step 4: p = sigmoid(W_c2 relu(W_c1 [c0; c1] + b) + b) and z by `gate`.
    fn controller(&self, be: &B, gate: Gate, a: &ActorActs<B>) {
        let (rows, d) = (a.rows, self.dims.hidden);
        let CommTensors::Ac2c {
            ctrl0_w,
            ctrl0_b,
            ctrl1_w,
            ctrl1_b,
            ..
        } = &self.params.comm
        else {
            unreachable!("AC2C parameters")
        };
        let CommActs::Ac2c {
            cat01,
            ctrl_h,
            logit,
            ..
        } = &a.comm
        else {
            unreachable!("AC2C activations")
        };
        let c01 = [(&a.c0, d), (&a.c1, d)];
        be.linear_forward_cat_relu(&c01, cat01, ctrl0_w, Some(ctrl0_b), &a.pre, ctrl_h, rows, d);
        be.linear_forward(ctrl_h, ctrl1_w, Some(ctrl1_b), logit, rows, d, 1);
        be.act_forward(Act::Sigmoid, logit, &a.p, rows);
        match gate {
            Gate::Learned { threshold } => be.threshold(&a.p, &a.z, rows, threshold),
            Gate::Open => be.fill(&a.z, rows, 1.0),
            Gate::Closed => be.fill(&a.z, rows, 0.0),
        }
    }

    /// AC2C's steps 3–5 (both forwards; the folds are the caller's, [`Actor::fold`]): round
    /// one, the controller, round two gated by z.
    fn ac2c_forward(&self, be: &B, lists: &Lists<B::Buf>, gate: Gate, a: &ActorActs<B>) {
        let CommActs::Ac2c { round2, folded, .. } = &a.comm else {
            unreachable!("AC2C activations")
        };
        // 3. Round one over N1 ∪ self: keys c0.
        self.round_one(be, lists, a);
        // 4. Controller.
        self.controller(be, gate, a);
        // 5. Round two over N2 ∪ self. `a.pre` is free between the controller and the head.
        let open = match gate {
            Gate::Closed => RoundTwoRows::None,
            Gate::Open => RoundTwoRows::All,
            Gate::Learned { .. } => RoundTwoRows::Masked(&a.z),
        };
        self.round_two(
            be,
            lists,
            &a.c1,
            open,
            &folded[1],
            round2.qkv.each_ref(),
            [&round2.scores, &round2.weights],
            &a.pre,
            &a.c2,
            a.rows,
        );
    }

    /// AC2C's step 5, folded: round two over N2 ∪ self from c1 into `c2` [B, D] for the rows
    /// `open` names, 0 on the others, which do no work. It scores q' = M2 c1 (`m2` =
    /// [`fold_qk`] of Wq2, Wk2) against c1 itself and sums c1 itself, then applies Wv2 to the
    /// sum: c2 = tanh(Wv2 s), s = Σ_j α_ij c1_j = the round with v = Wv2 c1, as the attention is
    /// linear in v (DESIGN §2: no bias). So only the open rows are projected (q' and Wv2 s),
    /// not the rows their lists read. Writes `q2` (q', 0 off the open rows), `sum` (s), `wv_sum`
    /// (Wv2 s: on the GPU, or every row open), `scores`, `weights`; `tmp` [B, D] is the
    /// row-masked products' scratch.
    #[allow(clippy::too_many_arguments)]
    fn round_two(
        &self,
        be: &B,
        lists: &Lists<B::Buf>,
        c1: &B::Buf,
        open: RoundTwoRows<'_, B::Buf>,
        m2: &B::Buf,
        [q2, wv_sum, sum]: [&B::Buf; 3],
        [scores, weights]: [&B::Buf; 2],
        tmp: &B::Buf,
        c2: &B::Buf,
        rows: usize,
    ) {
        let (d, n, k) = (self.dims.hidden, self.dims.agents, self.dims.slots());
        let CommTensors::Ac2c {
            round2: [_, _, wv2],
            ..
        } = &self.params.comm
        else {
            unreachable!("AC2C parameters")
        };
        let gate = match open {
            RoundTwoRows::None => {
                be.clear(c2);
                return;
            }
            RoundTwoRows::All => None,
            RoundTwoRows::Masked(m) => Some(m),
        };
        match gate {
            None => be.linear_forward(c1, m2, None, q2, rows, d, d),
            Some(z) => be.linear_forward_rows(c1, &[m2], z, &[q2], tmp, rows, d, d),
        }
        be.attention_forward_with(
            ROUND_TWO_SUM,
            q2,
            c1,
            c1,
            lists.n2_idx,
            lists.n2_count,
            gate,
            sum,
            scores,
            weights,
            n,
            k,
            d,
        );
        match gate {
            None => {
                be.linear_forward(sum, wv2, None, wv_sum, rows, d, d);
                be.act_forward(Act::Tanh, wv_sum, c2, rows * d);
            }
            Some(z) => be.linear_forward_rows_tanh(sum, wv2, z, wv_sum, tmp, c2, rows, d, d),
        }
    }

    /// The policy head: y [B, U] = W_p2 relu(W_p1 [c0; c1; c2] + b_p1) + b_p2, through the
    /// scratch cat [B, 3D], pre [B, D] and hid [B, D]. With `c2_rows` (c2 is 0 where it is 0),
    /// c2's product is formed on its kept rows only ([`Backend::linear_forward_cat_relu_rows`]).
    /// `part` keeps the share of [c0; c1] for a second pass that differs in c2 alone, or starts
    /// from it ([`Backend::linear_forward_cat_relu_keep`], `_again`).
    #[allow(clippy::too_many_arguments)]
    fn head(
        &self,
        be: &B,
        rows: usize,
        c: [&B::Buf; 3],
        c2_rows: Option<&B::Buf>,
        part: HeadPart<'_, B::Buf>,
        cat: &B::Buf,
        pre: &B::Buf,
        hid: &B::Buf,
        y: &B::Buf,
    ) {
        let (d, u) = (self.dims.hidden, self.dims.actions);
        let p = &self.params;
        let c = c.map(|ci| (ci, d));
        let (w, b) = (&p.pol0_w, Some(&p.pol0_b));
        match (part, c2_rows) {
            (HeadPart::Once, Some(m)) => {
                be.linear_forward_cat_relu_rows(&c, m, cat, w, b, pre, hid, rows, d)
            }
            (HeadPart::Once, None) => be.linear_forward_cat_relu(&c, cat, w, b, pre, hid, rows, d),
            (HeadPart::Keep(k), m) => {
                be.linear_forward_cat_relu_keep(&c, m, cat, w, b, pre, k, hid, rows, d)
            }
            (HeadPart::Again(k), m) => {
                be.linear_forward_cat_relu_again(&c, m, k, cat, w, b, pre, hid, rows, d)
            }
        }
        be.linear_forward(hid, &p.pol1_w, Some(&p.pol1_b), y, rows, d, u);
    }

    /// Scratch for [`Actor::controller_labels`] over `rows` rows.
    pub fn alloc_label_scratch(&self, be: &B, rows: usize) -> LabelScratch<B> {
        let (d, ks, u) = (self.dims.hidden, self.dims.slots() + 1, self.dims.actions);
        let z = |n: usize, l: &str| be.zeros(n, l);
        LabelScratch {
            qkv: [
                z(rows * d, "label.q"),
                z(rows * d, "label.wv_sum"),
                z(rows * d, "label.sum"),
            ],
            closed: z(rows, "label.closed"),
            c2_other: z(rows * d, "label.c2_other"),
            scores: z(rows * ks, "label.scores"),
            weights: z(rows * ks, "label.weights"),
            cat: be.cat_scratch(rows * 3 * d, "label.cat"),
            pre: z(rows * d, "label.pre"),
            hid: z(rows * d, "label.hid"),
            y_other: z(rows * u, "label.y_other"),
            a: [z(rows * u, "label.a1"), z(rows * u, "label.a2")],
            label: z(rows, "label"),
        }
    }

    /// The controller's self-supervised labels (DESIGN §2, paper eq. 10–13) for the rows of the
    /// forward `a`: a_I = act(policy(c0, c1, 0)), a_II = act(policy(c0, c1, c2)) with c2 round
    /// two over N2 ∪ self (every agent's, gate open), label = 1[‖a_I − a_II‖₂ > t] in `s.label`.
    /// `act` maps the policy output to the action the agent takes: tanh (forces) or softmax.
    /// AC2C only (the baselines have no controller).
    ///
    /// The forward already ran one of the two passes on each row: a_II where z = 1, a_I where
    /// z = 0 (its c2 is z · round two). Only the other pass is computed: its c2 is 0 on the open
    /// rows and round two on the closed ones, that is round two gated by 1 − z, which projects
    /// and attends only for the closed rows (as the forward's gate does for the open ones).
    /// The label is symmetric in a_I and a_II, so the two need no sorting out.
    pub fn controller_labels(
        &self,
        be: &B,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        act: LabelAct,
        t: f32,
        s: &LabelScratch<B>,
    ) {
        a.check_not_inference();
        let (rows, u) = (a.rows, self.dims.actions);
        let CommActs::Ac2c { folded, .. } = &a.comm else {
            panic!("actor: controller labels need AC2C's controller")
        };
        // The other pass: round two for the rows the forward shut (closed = 1 − z), and the
        // head from the forward's share of [c0; c1] plus this pass's c2 where it is not 0.
        let (open, c2_rows) = match a.gate {
            Gate::Open => {
                be.fill(&s.closed, rows, 0.0);
                (RoundTwoRows::None, Some(&s.closed))
            }
            Gate::Closed => (RoundTwoRows::All, None),
            Gate::Learned { .. } => {
                be.fill(&s.closed, rows, 1.0);
                be.add(&a.z, &s.closed, rows, -1.0);
                (RoundTwoRows::Masked(&s.closed), Some(&s.closed))
            }
        };
        self.round_two(
            be,
            lists,
            &a.c1,
            open,
            &folded[1],
            s.qkv.each_ref(),
            [&s.scores, &s.weights],
            &s.pre,
            &s.c2_other,
            rows,
        );
        self.head(
            be,
            rows,
            [&a.c0, &a.c1, &s.c2_other],
            c2_rows,
            HeadPart::Again(&a.head_part),
            &s.cat,
            &s.pre,
            &s.hid,
            &s.y_other,
        );
        for (y, ai) in [&a.y, &s.y_other].into_iter().zip(&s.a) {
            match act {
                LabelAct::Tanh => be.act_forward(Act::Tanh, y, ai, rows * u),
                LabelAct::Softmax => be.softmax_forward(y, ai, rows, u),
            }
        }
        be.controller_label(&s.a[0], &s.a[1], &s.label, rows, u, t);
    }

    /// Backward of the policy path: given dy = ∂L/∂y [B, U] (and ∂L/∂value [B] when the value
    /// head exists), accumulate (`+=`) the gradients of every parameter except the controller's
    /// into `g` (views from [`Actor::grad_views`]). `obs`, `h` are the forward's inputs. ∂L/∂h
    /// is not formed (DDPG stores h with each transition, DESIGN §4):
    /// [`ActorGradScratch::d_h`] is left as it was.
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
        self.backward_impl(be, obs, h, lists, a, dy, dvalue, None, false, g, s);
    }

    /// [`Actor::backward`] for backprop through time: `dh_next` [B, D] (if given) is ∂L/∂ of the
    /// carried state ([`ActorActs::h_next`]: c0, or c2 for the modules that carry their
    /// messages) arriving from the next step; afterwards [`ActorGradScratch::d_h`] holds ∂L/∂h
    /// [B, D] for the previous step.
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
        dh_next: Option<&B::Buf>,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        self.backward_impl(be, obs, h, lists, a, dy, dvalue, dh_next, true, g, s);
    }

    /// The backward of both: with `want_dh`, ∂L/∂h into [`ActorGradScratch::d_h`].
    #[allow(clippy::too_many_arguments)]
    fn backward_impl(
        &self,
        be: &B,
        obs: &B::Buf,
        h: &B::Buf,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        dy: &B::Buf,
        dvalue: Option<&B::Buf>,
        dh_next: Option<&B::Buf>,
        want_dh: bool,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        a.check_not_inference();
        let (rows, d, o, u) = (a.rows, self.dims.hidden, self.dims.obs, self.dims.actions);
        let p = &self.params;
        let [d_c0, _, d_c2] = &s.d_c;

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
            be.linear_backward(&a.hid, w, dval, None, gw, Some(gb), rows, d, 1);
            be.linear_backward_input_add(w, dval, &s.d_hid, rows, d, 1);
        }
        be.act_backward(Act::Relu, &a.hid, &s.d_hid, &s.d_pre, rows * d);
        let [d_c0w, d_c1w, d_c2w] = &s.d_c;
        be.linear_backward_cat(
            &[(&a.c0, d), (&a.c1, d), (&a.c2, d)],
            &a.cat012,
            &p.pol0_w,
            &s.d_pre,
            &[Some(d_c0w), Some(d_c1w), Some(d_c2w)],
            &s.d_cat012,
            Some(&g.pol0_w),
            Some(&g.pol0_b),
            rows,
            d,
        );
        // The carried state's gradient from the next step.
        let carries = self.dims.comm.carries_messages();
        if let Some(dn) = dh_next {
            be.add(dn, if carries { d_c2 } else { d_c0 }, rows * d, 1.0);
        }
        // 5–3. Communication: d_c2, d_c1 into d_c0.
        if self.dims.comm == Comm::Ac2c {
            self.ac2c_backward(be, lists, a, g, s);
        } else {
            self.baseline_backward(be, lists, a, g, s);
        }
        // 2. c0 = GRUCell(enc, h). d_h goes to the caller (BPTT) or is not formed (DDPG, DESIGN §4).
        be.gru_backward(
            &a.enc,
            h,
            &p.gru_wih,
            &p.gru_whh,
            &a.gru_saved,
            d_c0,
            Some(&s.d_enc),
            want_dh.then_some(&s.d_h),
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

    /// AC2C's steps 5 and 3 backwards: from d_c2, d_c1 (split from the head) into d_c0.
    fn ac2c_backward(
        &self,
        be: &B,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        let (rows, d) = (a.rows, self.dims.hidden);
        let (n, k) = (self.dims.agents, self.dims.slots());
        let [d_c0, d_c1, d_c2] = &s.d_c;
        let [dq, dk, dv] = &s.d_qkv;
        let (
            CommTensors::Ac2c {
                round1: w1,
                round2: w2,
                ..
            },
            CommTensors::Ac2c {
                round1: g1,
                round2: g2,
                ..
            },
            CommActs::Ac2c {
                round1,
                round2,
                folded,
                ..
            },
        ) = (&self.params.comm, &g.comm, &a.comm)
        else {
            unreachable!("AC2C tensors")
        };
        // 5. c2 = z · tanh(u), u = Wv2 s, s = Σ_j α_ij c1_j scored by q' = M2 c1 against c1
        // ([`Actor::round_two`]): into d_c1.
        if a.gate != Gate::Closed {
            let [wq2, wk2, wv2] = w2.each_ref();
            let [gq2, gk2, gv2] = g2.each_ref();
            let [q2, _, sum] = &round2.qkv;
            let z = (a.gate != Gate::Open).then_some(&a.z);
            // du = dc2 ⊙ (1 − c2²): not masked by z, as s is 0 on the closed rows (so is their
            // share of ∂L/∂Wv2) and the attention's backward drops their ds.
            let (du, ds) = (&s.d_pre, &s.tmp);
            be.act_backward(Act::Tanh, &a.c2, d_c2, du, rows * d);
            be.linear_backward(sum, wv2, du, Some(ds), gv2, None, rows, d, d);
            be.attention_backward_with(
                ROUND_TWO_SUM,
                q2,
                &a.c1,
                &a.c1,
                lists.n2_idx,
                lists.n2_count,
                z,
                sum,
                &round2.scores,
                &round2.weights,
                ds,
                dq,
                dk,
                dv,
                &s.d_scores,
                n,
                k,
                d,
            );
            // c1 is q's input, the keys and the values: d_c1 += dq' M2 + dk + dv; ∂L/∂M2 into
            // ∂L/∂Wq2, ∂L/∂Wk2.
            folded_projections_backward(
                be,
                &a.c1,
                [wq2, wk2],
                &folded[1],
                [dq, dk, dv],
                d_c1,
                Some([gq2, gk2]),
                s.d_fold.each_ref(),
                rows,
                d,
            );
        }
        // 3. c1 = tanh(att(Wq1 c0, Wk1 c0, Wv1 c0)), run folded (q' = M c0, keys c0): into
        // d_c0 through q', v and the keys; ∂L/∂M into ∂L/∂Wq1, ∂L/∂Wk1.
        let [q1, _, v1] = &round1.qkv;
        let ([wq1, wk1, wv1], [gq1, gk1, gv1]) = (w1.each_ref(), g1.each_ref());
        let round = AttnRound {
            x: &a.c0,
            m: &folded[0],
            wv: wv1,
            idx: lists.n1_idx,
            count: lists.n1_count,
            qv: [q1, v1],
            saved: [&a.c1, &round1.scores, &round1.weights],
            rows,
            n_agents: n,
            k_slots: k,
            d,
        };
        folded_round_backward(
            be,
            &round,
            [wq1, wk1],
            d_c1,
            [dq, dk, dv],
            &s.d_scores,
            d_c0,
            Some([gq1, gk1, gv1]),
            s.d_fold.each_ref(),
        );
    }

    /// Backward of the controller's own loss: given ∂L/∂logit [B] (from the BCE on p), accumulate
    /// the gradients of W_c1, b_c1, W_c2, b_c2. Its input [c0; c1] is detached (DESIGN §2).
    /// AC2C only.
    pub fn controller_backward(
        &self,
        be: &B,
        a: &ActorActs<B>,
        dlogit: &B::Buf,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        a.check_not_inference();
        let (rows, d) = (a.rows, self.dims.hidden);
        let (
            CommTensors::Ac2c {
                ctrl0_w, ctrl1_w, ..
            },
            CommTensors::Ac2c {
                ctrl0_w: g0w,
                ctrl0_b: g0b,
                ctrl1_w: g1w,
                ctrl1_b: g1b,
                ..
            },
            CommActs::Ac2c { cat01, ctrl_h, .. },
        ) = (&self.params.comm, &g.comm, &a.comm)
        else {
            panic!("actor: the controller's backward needs AC2C's controller")
        };
        // logit = W_c2 ctrl_h + b_c2; ctrl_h = relu(W_c1 cat01 + b_c1).
        be.linear_backward(
            ctrl_h,
            ctrl1_w,
            dlogit,
            Some(&s.d_hid),
            g1w,
            Some(g1b),
            rows,
            d,
            1,
        );
        be.act_backward(Act::Relu, ctrl_h, &s.d_hid, &s.d_pre, rows * d);
        be.linear_backward_cat(
            &[(&a.c0, d), (&a.c1, d)],
            cat01,
            ctrl0_w,
            &s.d_pre,
            &[None, None],
            &s.d_cat012,
            Some(g0w),
            Some(g0b),
            rows,
            d,
        );
    }
}
