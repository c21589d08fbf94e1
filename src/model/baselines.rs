//! The baselines' communication modules (DESIGN §7), forward and backward, composed from the
//! engine's kernels on either [`Backend`]: what each computes is documented on
//! [`crate::model::actor::Comm`]. Every
//! module reads c0 [B, D] and writes the head's c1, c2 [B, D] with two rounds of messages, round
//! one over the `n1` lists and round two over `n2` (the training code passes the one-hop lists
//! twice: the GNN protocol, cost Σ|N1|·w per round). The attention is the engine's masked
//! attention over neighbours ∪ self with plain scaled dot-product scores
//! ([`AttnOpts::PLAIN`]; DICG keeps the tanh of its GCN layers in the kernel).
//!
//! Backwards: the head's backward has written d_c0, d_c1, d_c2 (with the next step's gradient
//! already added to the carried state's); each module adds its contribution into d_c1 and d_c0
//! in reverse order of the forward and accumulates (`+=`) its parameter gradients.

use crate::cpu::activation::Act;
use crate::engine::{AttnOpts, Backend};
use crate::model::actor::{
    Actor, ActorActs, ActorGradScratch, ActorTensors, CommActs, CommTensors, Lists, RoundActs,
    DGN_HEADS,
};

/// DICG's GCN layers: plain scores, tanh(μ (E W + b)) as the kernel's output.
const DICG_OPTS: AttnOpts = AttnOpts {
    slope: 1.0,
    tanh: true,
};

impl<B: Backend> Actor<B> {
    /// One ungated attention call of this actor's N and K over `list` (idx, count), width `d`.
    #[allow(clippy::too_many_arguments)]
    fn attend(
        &self,
        be: &B,
        opts: AttnOpts,
        q: &B::Buf,
        k: &B::Buf,
        v: &B::Buf,
        list: (&B::Buf, &B::Buf),
        out: &B::Buf,
        scores: &B::Buf,
        weights: &B::Buf,
        d: usize,
    ) {
        be.attention_forward_with(
            opts,
            q,
            k,
            v,
            list.0,
            list.1,
            None,
            out,
            scores,
            weights,
            self.dims.agents,
            self.dims.slots(),
            d,
        );
    }

    /// Backward of [`Actor::attend`]: dq, dk, dv (written) from dout.
    #[allow(clippy::too_many_arguments)]
    fn attend_backward(
        &self,
        be: &B,
        opts: AttnOpts,
        (q, k, v): (&B::Buf, &B::Buf, &B::Buf),
        list: (&B::Buf, &B::Buf),
        (out, scores, weights): (&B::Buf, &B::Buf, &B::Buf),
        dout: &B::Buf,
        [dq, dk, dv]: [&B::Buf; 3],
        d_scores: &B::Buf,
        d: usize,
    ) {
        be.attention_backward_with(
            opts,
            q,
            k,
            v,
            list.0,
            list.1,
            None,
            out,
            scores,
            weights,
            dout,
            dq,
            dk,
            dv,
            d_scores,
            self.dims.agents,
            self.dims.slots(),
            d,
        );
    }

    /// q, k, v [B, D] = [Wq, Wk, Wv] x.
    fn project(&self, be: &B, x: &B::Buf, w: &[B::Buf; 3], qkv: &[B::Buf; 3], rows: usize) {
        let d = self.dims.hidden;
        for (w, t) in w.iter().zip(qkv) {
            be.linear_forward(x, w, None, t, rows, d, d);
        }
    }

    /// Backward of [`Actor::project`]: dx += Σ Wᵀ d(q, k, v); the weights' gradients +=.
    #[allow(clippy::too_many_arguments)]
    fn project_backward(
        &self,
        be: &B,
        x: &B::Buf,
        w: &[B::Buf; 3],
        gw: &[B::Buf; 3],
        dx: &B::Buf,
        s: &ActorGradScratch<B>,
        rows: usize,
    ) {
        let d = self.dims.hidden;
        for ((w, gw), dt) in w.iter().zip(gw).zip(&s.d_qkv) {
            be.linear_backward(x, w, dt, None, gw, None, rows, d, d);
            be.linear_backward_input_add(w, dt, dx, rows, d, d);
        }
    }

    /// One round of plain dot-product messages over `list`: q, k, v = [Wq, Wk, Wv] x into `r`,
    /// out = att(q, k, v) (TarMAC's message, SARNet's read).
    #[allow(clippy::too_many_arguments)]
    fn message_round(
        &self,
        be: &B,
        x: &B::Buf,
        w: &[B::Buf; 3],
        r: &RoundActs<B>,
        list: (&B::Buf, &B::Buf),
        out: &B::Buf,
        rows: usize,
    ) {
        self.project(be, x, w, &r.qkv, rows);
        let [q, k, v] = &r.qkv;
        let d = self.dims.hidden;
        self.attend(
            be,
            AttnOpts::PLAIN,
            q,
            k,
            v,
            list,
            out,
            &r.scores,
            &r.weights,
            d,
        );
    }

    /// Backward of [`Actor::message_round`]: from dout (∂L/∂out), dx += the gradient through
    /// q, k, v; the projections' gradients `gw` +=.
    #[allow(clippy::too_many_arguments)]
    fn message_round_backward(
        &self,
        be: &B,
        x: &B::Buf,
        (w, gw): (&[B::Buf; 3], &[B::Buf; 3]),
        r: &RoundActs<B>,
        list: (&B::Buf, &B::Buf),
        (out, dout): (&B::Buf, &B::Buf),
        dx: &B::Buf,
        s: &ActorGradScratch<B>,
        rows: usize,
    ) {
        let [q, k, v] = &r.qkv;
        let [dq, dk, dv] = &s.d_qkv;
        self.attend_backward(
            be,
            AttnOpts::PLAIN,
            (q, k, v),
            list,
            (out, &r.scores, &r.weights),
            dout,
            [dq, dk, dv],
            &s.d_scores,
            self.dims.hidden,
        );
        self.project_backward(be, x, w, gw, dx, s, rows);
    }

    /// The baselines' steps 3–5: c1, c2 from c0 (see [`Comm`]).
    pub(super) fn baseline_forward(&self, be: &B, lists: &Lists<B::Buf>, a: &ActorActs<B>) {
        let (rows, d) = (a.rows, self.dims.hidden);
        let l = [
            (lists.n1_idx, lists.n1_count),
            (lists.n2_idx, lists.n2_count),
        ];
        let outs = [&a.c1, &a.c2];
        let plain = AttnOpts::PLAIN;
        match (&self.params.comm, &a.comm) {
            (
                CommTensors::Tarmac { rounds: w, update },
                CommActs::Tarmac {
                    rounds,
                    msg,
                    update_saved,
                },
            ) => {
                // h_r = GRU_u(m_r, h_{r−1}), m_r = att(Wq h, Wk h, Wv h), h_0 = c0.
                let mut prev = &a.c0;
                for r in 0..2 {
                    self.message_round(be, prev, &w[r], &rounds[r], l[r], &msg[r], rows);
                    let [wih, whh, bih, bhh] = update;
                    be.gru_forward(
                        &msg[r],
                        prev,
                        wih,
                        whh,
                        bih,
                        bhh,
                        outs[r],
                        &update_saved[r],
                        rows,
                        d,
                        d,
                    );
                    prev = outs[r];
                }
            }
            (
                CommTensors::Sarnet {
                    rounds: w,
                    write_w,
                    write_b,
                },
                CommActs::Sarnet {
                    rounds,
                    read,
                    write_in,
                },
            ) => {
                // m_r = tanh(W_w [m_{r−1}; r_r] + b_w), r_r = att(Wq m, Wk m, Wv m), m_0 = c0.
                let mut prev = &a.c0;
                for r in 0..2 {
                    self.message_round(be, prev, &w[r], &rounds[r], l[r], &read[r], rows);
                    be.concat(prev, &write_in[r], rows, d, 2 * d, 0);
                    be.concat(&read[r], &write_in[r], rows, d, 2 * d, d);
                    be.linear_forward(&write_in[r], write_w, Some(write_b), &a.pre, rows, 2 * d, d);
                    be.act_forward(Act::Tanh, &a.pre, outs[r], rows * d);
                    prev = outs[r];
                }
            }
            (
                CommTensors::Dicg { attn_w, gcn },
                CommActs::Dicg {
                    q,
                    v,
                    scores,
                    weights,
                    e2,
                },
            ) => {
                // μ from q = W_a e and the key e = c0; E^l = tanh(μ (E^{l−1} W_l + b_l)).
                be.linear_forward(&a.c0, attn_w, None, q, rows, d, d);
                let e_out = [&a.c1, e2];
                let mut prev = &a.c0;
                for r in 0..2 {
                    let (gw, gb) = &gcn[r];
                    be.linear_forward(prev, gw, Some(gb), &v[r], rows, d, d);
                    self.attend(
                        be,
                        DICG_OPTS,
                        q,
                        &a.c0,
                        &v[r],
                        l[r],
                        e_out[r],
                        &scores[r],
                        &weights[r],
                        d,
                    );
                    prev = e_out[r];
                }
                // c2 = e + E^2.
                be.copy(e2, &a.c2);
                be.add(&a.c0, &a.c2, rows * d, 1.0);
            }
            (
                CommTensors::Dgn { layers: w, out },
                CommActs::Dgn {
                    qkv,
                    heads,
                    head_out,
                    cat,
                },
            ) => {
                // h_l = relu(W_o concat_heads(att_h(q_h, k_h, v_h)) + b_o), h_0 = c0.
                let dh = d / DGN_HEADS;
                let mut prev = &a.c0;
                for r in 0..2 {
                    self.project(be, prev, &w[r], &qkv[r], rows);
                    for (hd, (ha, ho)) in heads[r].iter().zip(&head_out[r]).enumerate() {
                        for (full, part) in qkv[r].iter().zip(&ha.qkv) {
                            be.split(full, part, rows, d, hd * dh, dh, false);
                        }
                        let [q, k, v] = &ha.qkv;
                        self.attend(be, plain, q, k, v, l[r], ho, &ha.scores, &ha.weights, dh);
                        be.concat(ho, &cat[r], rows, dh, d, hd * dh);
                    }
                    let (ow, ob) = &out[r];
                    be.linear_forward_relu(&cat[r], ow, Some(ob), &a.pre, outs[r], rows, d, d);
                    prev = outs[r];
                }
            }
            _ => unreachable!("actor: parameters and activations of different modules"),
        }
    }

    /// Backward of [`Actor::baseline_forward`]: d_c2 and d_c1 into d_c0.
    pub(super) fn baseline_backward(
        &self,
        be: &B,
        lists: &Lists<B::Buf>,
        a: &ActorActs<B>,
        g: &ActorTensors<B::Buf>,
        s: &ActorGradScratch<B>,
    ) {
        let (rows, d) = (a.rows, self.dims.hidden);
        let l = [
            (lists.n1_idx, lists.n1_count),
            (lists.n2_idx, lists.n2_count),
        ];
        let [d_c0, d_c1, d_c2] = &s.d_c;
        let d_out = [d_c1, d_c2];
        let d_in = [d_c0, d_c1];
        let ins = [&a.c0, &a.c1];
        let outs = [&a.c1, &a.c2];
        let [dq, dk, dv] = &s.d_qkv;
        let plain = AttnOpts::PLAIN;
        match (&self.params.comm, &g.comm, &a.comm) {
            (
                CommTensors::Tarmac { rounds: w, update },
                CommTensors::Tarmac {
                    rounds: gw,
                    update: gu,
                },
                CommActs::Tarmac {
                    rounds,
                    msg,
                    update_saved,
                },
            ) => {
                for r in (0..2).rev() {
                    // h_r = GRU_u(m_r, h_{r−1}): d_m (written), d_{h_{r−1}} += dh.
                    be.gru_backward(
                        &msg[r],
                        ins[r],
                        &update[0],
                        &update[1],
                        &update_saved[r],
                        d_out[r],
                        Some(&s.d_msg),
                        Some(&s.tmp),
                        [&gu[0], &gu[1], &gu[2], &gu[3]],
                        rows,
                        d,
                        d,
                    );
                    be.add(&s.tmp, d_in[r], rows * d, 1.0);
                    // m_r = att(q, k, v).
                    self.message_round_backward(
                        be,
                        ins[r],
                        (&w[r], &gw[r]),
                        &rounds[r],
                        l[r],
                        (&msg[r], &s.d_msg),
                        d_in[r],
                        s,
                        rows,
                    );
                }
            }
            (
                CommTensors::Sarnet {
                    rounds: w, write_w, ..
                },
                CommTensors::Sarnet {
                    rounds: gw,
                    write_w: gww,
                    write_b: gwb,
                },
                CommActs::Sarnet {
                    rounds,
                    read,
                    write_in,
                },
            ) => {
                for r in (0..2).rev() {
                    // m_r = tanh(W_w [m_{r−1}; r_r] + b_w).
                    be.act_backward(Act::Tanh, outs[r], d_out[r], &s.d_pre, rows * d);
                    be.linear_backward(
                        &write_in[r],
                        write_w,
                        &s.d_pre,
                        Some(&s.d_cat012),
                        gww,
                        Some(gwb),
                        rows,
                        2 * d,
                        d,
                    );
                    be.split(&s.d_cat012, d_in[r], rows, 2 * d, 0, d, true);
                    be.split(&s.d_cat012, &s.d_msg, rows, 2 * d, d, d, false);
                    // r_r = att(q, k, v).
                    self.message_round_backward(
                        be,
                        ins[r],
                        (&w[r], &gw[r]),
                        &rounds[r],
                        l[r],
                        (&read[r], &s.d_msg),
                        d_in[r],
                        s,
                        rows,
                    );
                }
            }
            (
                CommTensors::Dicg { attn_w, gcn },
                CommTensors::Dicg {
                    attn_w: gaw,
                    gcn: ggcn,
                },
                CommActs::Dicg {
                    q,
                    v,
                    scores,
                    weights,
                    e2,
                },
            ) => {
                // c2 = e + E^2: d_c0 += d_c2, and d_c2 is ∂L/∂E^2.
                be.add(d_c2, d_c0, rows * d, 1.0);
                let e_out = [&a.c1, e2];
                for r in (0..2).rev() {
                    // E^r = tanh(μ(q, e) v_r), v_r = E^{r−1} W_r + b_r.
                    self.attend_backward(
                        be,
                        DICG_OPTS,
                        (q, &a.c0, &v[r]),
                        l[r],
                        (e_out[r], &scores[r], &weights[r]),
                        d_out[r],
                        [dq, dk, dv],
                        &s.d_scores,
                        d,
                    );
                    // The key is e itself; q is shared by both layers (summed in d_msg).
                    be.add(dk, d_c0, rows * d, 1.0);
                    if r == 1 {
                        be.copy(dq, &s.d_msg);
                    } else {
                        be.add(dq, &s.d_msg, rows * d, 1.0);
                    }
                    let (gw, _) = &gcn[r];
                    let (ggw, ggb) = &ggcn[r];
                    be.linear_backward(ins[r], gw, dv, None, ggw, Some(ggb), rows, d, d);
                    be.linear_backward_input_add(gw, dv, d_in[r], rows, d, d);
                }
                // q = W_a e.
                be.linear_backward(&a.c0, attn_w, &s.d_msg, None, gaw, None, rows, d, d);
                be.linear_backward_input_add(attn_w, &s.d_msg, d_c0, rows, d, d);
            }
            (
                CommTensors::Dgn { layers: w, out },
                CommTensors::Dgn {
                    layers: gw,
                    out: gout,
                },
                CommActs::Dgn {
                    heads,
                    head_out,
                    cat,
                    ..
                },
            ) => {
                let dh = d / DGN_HEADS;
                let [d_ho, d_hq, d_hk, d_hv] = &s.d_head[..] else {
                    unreachable!("DGN scratch")
                };
                for r in (0..2).rev() {
                    // h_l = relu(W_o cat + b_o).
                    be.act_backward(Act::Relu, outs[r], d_out[r], &s.d_pre, rows * d);
                    let (ow, _) = &out[r];
                    let (gow, gob) = &gout[r];
                    be.linear_backward(
                        &cat[r],
                        ow,
                        &s.d_pre,
                        Some(&s.d_msg),
                        gow,
                        Some(gob),
                        rows,
                        d,
                        d,
                    );
                    // Each head: its columns of d_cat → d(q, k, v) of its columns.
                    for (hd, (ha, ho)) in heads[r].iter().zip(&head_out[r]).enumerate() {
                        be.split(&s.d_msg, d_ho, rows, d, hd * dh, dh, false);
                        let [q, k, v] = &ha.qkv;
                        self.attend_backward(
                            be,
                            plain,
                            (q, k, v),
                            l[r],
                            (ho, &ha.scores, &ha.weights),
                            d_ho,
                            [d_hq, d_hk, d_hv],
                            &s.d_scores,
                            dh,
                        );
                        for (part, full) in [d_hq, d_hk, d_hv].into_iter().zip([dq, dk, dv]) {
                            be.concat(part, full, rows, dh, d, hd * dh);
                        }
                    }
                    self.project_backward(be, ins[r], &w[r], &gw[r], d_in[r], s, rows);
                }
            }
            _ => unreachable!("actor: parameters and activations of different modules"),
        }
    }
}
