//! REINFORCE with a value-head baseline for Traffic Junction (DESIGN §4): each iteration runs
//! one whole episode in every env (episodes have a fixed length and all envs start together),
//! storing the rollout compactly (obs, keep, active mask, actions, rewards, neighbour lists);
//! returns G_t per car (cut where the slot's car changes: keep = 0); then, per minibatch of envs,
//! the activations are recomputed window by window (`bptt_window` steps, backprop through the
//! GRU inside a window, h carried detached across windows) and the loss
//! −(G − b)·log π(a) + c_v (G − b)² − c_ent H(π), summed over the active car-steps and divided
//! by the T·G·N slot-steps of its group of G envs, is backpropagated; the controller learns from
//! its own labels; one Adam step per group (`update_envs`; by default one group of all E envs,
//! one step per iteration), `update_epochs` passes over the episodes. With `pg_clip` = ε > 0 the
//! rollout also keeps the sampling policy's log-probs and the policy term is PPO's clipped
//! surrogate −min(ρA, clamp(ρ, 1 − ε, 1 + ε)A), ρ = π(a)/π_old(a).

use anyhow::Result;

use crate::engine::Backend;
use crate::env::batch::{EnvBackend, EnvBatch};
use crate::env::stream;
use crate::model::actor::{self, Actor, ActorActs, LabelAct, Lists};
use crate::model::init::init_uniform;
use crate::train::checkpoint::Checkpoint;
use crate::train::config::{divisor_up_to, Method, RunConfig};
use crate::train::{
    check_finite, comm_overhead, counts_per, gate_of, memory_metrics, method_lists, EmptyLists,
    Net, RunCtx, RunState, ALIGN,
};

/// Fewer Adam steps than this in a whole run draw a warning.
const FEW_ADAM_STEPS: u64 = 200;

/// The warning for a config whose fresh run would take fewer than [`FEW_ADAM_STEPS`] Adam steps
/// (None when it takes enough, or trains nothing: `total_env_steps = 0`).
pub fn step_warning(cfg: &RunConfig) -> Option<String> {
    let t = &cfg.train;
    let (iterations, steps) = cfg.reinforce_plan();
    (t.total_env_steps > 0 && steps < FEW_ADAM_STEPS).then(|| {
        format!(
            "warning: {} env-steps at {} envs make {iterations} iterations (one {}-step episode \
             of every env each) and {steps} Adam steps, too few to learn much; raise \
             --total-env-steps with --envs, or split each iteration into Adam steps with \
             [train] update_envs and pg_clip (README, How training works)",
            t.total_env_steps,
            t.envs,
            cfg.env.spec().episode_len
        )
    })
}

/// Train TJ with REINFORCE; returns when `total_env_steps` are done or Ctrl-C was pressed.
pub fn run<B: EnvBackend>(be: &B, env: &mut dyn EnvBatch<B>, ctx: &mut RunCtx) -> Result<()> {
    let cfg = ctx.cfg.clone();
    let (tc, mc) = (&cfg.train, &cfg.model);
    let spec = env.spec();
    let (e, n, o, u, d) = (
        env.num_envs(),
        spec.agents,
        spec.obs,
        spec.actions.width(),
        mc.hidden,
    );
    let k = n.saturating_sub(1);
    let rows = e * n;
    let steps = spec.episode_len as usize;
    let method = mc.method;
    let learned = gate_of(method, mc.threshold);

    let dims = ctx.cfg.actor_dims();
    debug_assert!(dims.value_head, "REINFORCE runs on discrete actions");
    let lay = actor::layout("actor", &dims);
    let init = init_uniform(&lay, tc.seed, |name, _| {
        actor::init_bound("actor", &dims, name)
    });
    let mut net = Net::new(be, lay.clone(), &init, tc.lr_actor, tc.grad_clip, "actor");
    if tc.log_tensor_grad_norms {
        net.track_tensor_norms(be, "actor");
    }
    let mut st = RunState::default();
    let resuming = ctx.resume_from.is_some();
    if let Some((ck, s)) = ctx.resume_from.take() {
        let f = ctx.resume_source();
        net.load(be, &ck, &f, s.actor_t)?;
        st = s;
        // Every iteration is one episode of every env: continue at episode `updates`.
        env.set_episode(be, st.updates as u32)?;
        check_finite(
            be,
            "the resumed checkpoint",
            &[("actor parameters", &net.params, Some(&lay))],
            || ctx.resumed_nan_advice(),
        )?;
    }
    let actor = Actor::new(be, "actor", dims, &net.params);
    let g = actor.grad_views(be, &net.grads);

    // ---------------------------------------------------------------- rollout storage [T, B, ..]
    // Step t of a [T, B, w] tensor starts at t·plane(w) words: planes are padded to 256 bytes so
    // every step's view can be bound on the GPU (storage offset alignment).
    let plane = |w: usize| (rows * w).next_multiple_of(ALIGN);
    let z = |len: usize, l: &str| be.zeros(len.max(1), l);
    let obs = z(steps * plane(o), "ro.obs");
    let keep = z(steps * plane(1), "ro.keep");
    let mask = z(steps * plane(1), "ro.mask");
    let acts = z(steps * plane(1), "ro.actions");
    let rew = z(steps * plane(1), "ro.reward");
    // The sampling policy's log-probs [T, B, U], for the clipped surrogate only.
    let ppo = tc.pg_clip > 0.0;
    let old_logp = ppo.then(|| z(steps * plane(u), "ro.logp_old"));
    let ret = z(steps * plane(1), "ro.return");
    let lists_st: [B::Buf; 4] = [
        z(steps * plane(k), "ro.n1_idx"),
        z(steps * plane(1), "ro.n1_count"),
        z(steps * plane(k), "ro.n2_idx"),
        z(steps * plane(1), "ro.n2_count"),
    ];
    let done = be.zeros(e, "done");
    // return_scale as a [T, plane] factor for `mul` (only when it is not 1).
    let reward_scale = (tc.return_scale != 1.0)
        .then(|| be.upload(&vec![tc.return_scale; steps * plane(1)], "ro.reward_scale"));
    let h_roll = [z(rows * d, "ro.h0"), z(rows * d, "ro.h1")];
    let mut roll = actor.alloc_acts(be, rows);
    let empty_roll = EmptyLists::new(be, rows, k);

    // ---------------------------------------------------------------- update buffers
    // Groups of envs per Adam step (`update_envs`), then minibatches of equal size within a
    // group: each the largest divisor that fits.
    let group = tc.update_group(e);
    let mbe = divisor_up_to(group, tc.minibatch_envs);
    // A fresh run that would take few Adam steps (`--envs 4096` on a config sized for 256 envs)
    // or whose groups come out smaller than `update_envs` is told so before it trains.
    if !resuming {
        if let Some(w) = step_warning(&cfg) {
            ctx.bar.suspend(|| eprintln!("{w}"));
        }
    }
    if tc.update_envs > 0 && group < tc.update_envs.min(e) && !resuming {
        ctx.bar.suspend(|| {
            eprintln!(
                "warning: update_envs = {} does not divide --envs {e}: the groups are of {group} \
                 envs (the largest divisor of {e} that is at most {}), {} Adam steps per \
                 iteration; choose --envs a multiple of update_envs",
                tc.update_envs,
                tc.update_envs,
                e / group * tc.update_epochs
            )
        });
    }
    let rb = mbe * n;
    let win = if tc.bptt_window == 0 {
        steps
    } else {
        tc.bptt_window.min(steps)
    };
    let mut wa: Vec<ActorActs<B>> = (0..win).map(|_| actor.alloc_acts(be, rb)).collect();
    // Each window step's slice of the rollout, copied to buffers of its own (copies need only
    // 4-byte alignment; a minibatch's rows may start anywhere in a plane).
    let mbs: Vec<MbStep<B>> = (0..win)
        .map(|_| MbStep {
            obs: z(rb * o, "up.obs"),
            keep: z(rb, "up.keep"),
            mask: z(rb, "up.mask"),
            act: z(rb, "up.act"),
            ret: z(rb, "up.ret"),
            old: ppo.then(|| z(rb * u, "up.logp_old")),
            lists: [
                z(rb * k, "up.n1_idx"),
                z(rb, "up.n1_count"),
                z(rb * k, "up.n2_idx"),
                z(rb, "up.n2_count"),
            ],
        })
        .collect();
    let h_in: Vec<B::Buf> = (0..win).map(|_| z(rb * d, "up.h_in")).collect();
    let h_carry = z(rb * d, "up.h_carry");
    let dc0 = [z(rb * d, "up.dc0_a"), z(rb * d, "up.dc0_b")];
    let gs = actor.alloc_grad_scratch(be, rb);
    let ls = actor.alloc_label_scratch(be, rb);
    let empty_mb = EmptyLists::new(be, rb, k);
    let logp = z(rb * u, "up.logp");
    let dlogp = z(rb * u, "up.dlogp");
    let dy = z(rb * u, "up.dy");
    let dy_ent = z(rb * u, "up.dy_ent");
    let dvalue = z(rb, "up.dvalue");
    let dh_ent = z(rb, "up.dh_ent");
    let dlogit = z(rb, "up.dlogit");
    let loss = z(rb, "up.loss");
    // The clipped surrogate's per-row flags for a window's steps, summed once per window: step
    // j's rows start at j·cstride (padded so each step's view can be bound on the GPU; the
    // padding stays 0).
    let cstride = rb.next_multiple_of(ALIGN);
    let clipped = ppo.then(|| z(win * cstride, "up.clipped"));
    let loss_one = be.zeros(1, "loss_one");
    // Sums since the last row: policy loss, entropy, controller loss, pre-clip gradient norm,
    // and for the clipped surrogate the clipped car-steps and the active ones.
    let loss_acc = be.zeros(if ppo { 6 } else { 4 } * ALIGN, "loss_acc");
    // loss_acc[slot] += weight · Σ x over `rows` rows (through `loss_one`).
    let accumulate = |x: &B::Buf, rows: usize, slot: usize, weight: f32| {
        be.sum_rows(x, &loss_one, rows, 1);
        be.add(&loss_one, &be.slice(&loss_acc, slot * ALIGN, 1), 1, weight);
    };
    let rew_acc = be.zeros(1, "reward_acc");
    // Each group's loss is its mean over its T·group·N slot-steps.
    let scale = 1.0 / (steps * group * n) as f32;
    let groups = e / group;
    let epochs = tc.update_epochs;

    let mut iters_since_log = 0u64;
    let mut steps_since_log = 0u64;
    let mut t_log = std::time::Instant::now();
    let mut counters_log = be.device_counters();
    // The arrival-rate curriculum ramps TJ's p_arrive to the env's own (a function of the
    // env-steps done, so a resumed run follows the same schedule).
    let p_final = match &cfg.env {
        crate::env::batch::EnvConfig::TrafficJunction(c) => c.p_arrive,
        _ => anyhow::bail!("REINFORCE trains Traffic Junction only"),
    };
    while st.env_steps < tc.total_env_steps && !ctx.stopped(st.env_steps) {
        let iter = st.updates as u32;
        // p_final itself without a curriculum.
        let p_arrive = tc.p_arrive_at(st.env_steps, p_final);
        env.set_p_arrive(be, p_arrive)?;
        // This iteration's gate, in its rollout and its update (`gate_open_until`).
        let gate = tc.gate_at(st.env_steps, learned);
        // ---------------------------------------------------------------- collect one episode
        be.clear(&h_roll[0]);
        for t in 0..steps {
            let at = |b: &B::Buf, w: usize| be.slice(b, t * plane(w), rows * w);
            let (obs_t, keep_t) = (at(&obs, o), at(&keep, 1));
            env.observe(be, &obs_t, &keep_t);
            env.build_lists(be);
            {
                let l = env.lists();
                if k > 0 {
                    for (src, (dst, w)) in [l.n1_idx, l.n1_count, l.n2_idx, l.n2_count]
                        .into_iter()
                        .zip(lists_st.iter().zip([k, 1, k, 1]))
                    {
                        be.copy(src, &at(dst, w));
                    }
                }
            }
            be.cast_u32_f32(&env.active(), &at(&mask, 1), rows);
            let (h_prev, h_t) = (&h_roll[t % 2], &h_roll[(t + 1) % 2]);
            be.scale_rows(h_prev, &keep_t, h_t, rows, d, false);
            {
                let lists = method_lists(method, env.lists(), empty_roll.lists());
                actor.forward_inference(be, &obs_t, h_t, &lists, gate, &mut roll);
            }
            if let Some(old) = &old_logp {
                be.log_softmax_forward(&roll.y, &at(old, u), rows, u);
            }
            let act_t = at(&acts, 1);
            let key = [tc.seed, stream::POLICY, iter, t as u32];
            be.categorical_sample(&roll.y, &act_t, rows, u, key, 0);
            // z holds the gate the forward ran with (0/1 for every gate mode).
            env.accumulate_cost(be, Some(&roll.z));
            let rew_t = at(&rew, 1);
            env.step(be, &act_t, &rew_t, &done);
            be.sum_rows(&rew_t, &loss_one, rows, 1);
            be.add(&loss_one, &rew_acc, 1, 1.0);
            // The carried state (c0; c2 for TarMAC and SARNet) is the next step's h (before
            // keep); it replaces h_t, which is no longer needed.
            be.copy(roll.h_next(), h_t);
        }
        // Over [T, plane(1)]: the padding rows have zero reward and keep, so zero returns.
        if let Some(scale) = &reward_scale {
            be.mul(scale, &rew, steps * plane(1));
        }
        be.discounted_returns(&rew, &keep, &ret, steps, plane(1), tc.gamma);
        if ppo {
            // The active car-steps (padding rows hold mask 0), once per pass: the clip
            // fraction's denominator.
            accumulate(&mask, steps * plane(1), 5, epochs as f32);
        }
        st.env_steps += (steps * e) as u64;
        steps_since_log += (steps * e) as u64;
        ctx.bar.set_position(st.env_steps);

        // ---------------------------------------------------------------- update
        for e0 in (0..epochs).flat_map(|_| (0..e).step_by(mbe)) {
            let last_of_group = (e0 + mbe).is_multiple_of(group);
            let r = rb;
            // Views of step t for this minibatch's rows (width w per row).
            let view =
                |b: &B::Buf, t: usize, w: usize| be.slice(b, t * plane(w) + e0 * n * w, r * w);
            let sub = |b: &B::Buf, w: usize| be.slice(b, 0, r * w);
            be.clear(&h_carry);
            for w0 in (0..steps).step_by(win) {
                let w1 = (w0 + win).min(steps);
                // Forward the window, keeping every step's activations.
                for t in w0..w1 {
                    let j = t - w0;
                    let m = &mbs[j];
                    for (src, dst, w) in [
                        (&obs, &m.obs, o),
                        (&keep, &m.keep, 1),
                        (&mask, &m.mask, 1),
                        (&acts, &m.act, 1),
                        (&ret, &m.ret, 1),
                    ] {
                        be.copy(&view(src, t, w), dst);
                    }
                    if let (Some(src), Some(dst)) = (&old_logp, &m.old) {
                        be.copy(&view(src, t, u), dst);
                    }
                    if k > 0 {
                        for ((src, dst), w) in lists_st.iter().zip(&m.lists).zip([k, 1, k, 1]) {
                            be.copy(&view(src, t, w), dst);
                        }
                    }
                    let prev = if j == 0 {
                        sub(&h_carry, d)
                    } else {
                        sub(wa[j - 1].h_next(), d)
                    };
                    be.scale_rows(&prev, &m.keep, &sub(&h_in[j], d), r, d, false);
                    let l = window_lists(m, &empty_mb, method, k);
                    let a = &mut wa[j];
                    actor.forward(be, &m.obs, &sub(&h_in[j], d), &l, gate, a);
                }
                be.copy(&sub(wa[w1 - w0 - 1].h_next(), d), &sub(&h_carry, d));
                // Backward, last step first, carrying ∂L/∂(carried state) through h.
                for t in (w0..w1).rev() {
                    let j = t - w0;
                    let a = &wa[j];
                    let m = &mbs[j];
                    let (mask_t, act_t, ret_t) = (&m.mask, &m.act, &m.ret);
                    let value = a.value.as_ref().expect("value head");
                    be.log_softmax_forward(&a.y, &sub(&logp, u), r, u);
                    if let (Some(old), Some(clipped)) = (&m.old, &clipped) {
                        let (lp, old) = (&sub(&logp, u), &sub(old, u));
                        be.pg_clip_forward(
                            lp,
                            old,
                            act_t,
                            ret_t,
                            value,
                            Some(mask_t),
                            &sub(&loss, 1),
                            &be.slice(clipped, j * cstride, r),
                            r,
                            u,
                            scale,
                            tc.value_coef,
                            tc.pg_clip,
                        );
                        be.pg_clip_backward(
                            lp,
                            old,
                            act_t,
                            ret_t,
                            value,
                            Some(mask_t),
                            &sub(&dlogp, u),
                            &sub(&dvalue, 1),
                            r,
                            u,
                            scale,
                            tc.value_coef,
                            tc.pg_clip,
                        );
                    } else {
                        be.pg_forward(
                            &sub(&logp, u),
                            act_t,
                            ret_t,
                            value,
                            Some(mask_t),
                            &sub(&loss, 1),
                            r,
                            u,
                            scale,
                            tc.value_coef,
                        );
                        be.pg_backward(
                            act_t,
                            ret_t,
                            value,
                            Some(mask_t),
                            &sub(&dlogp, u),
                            &sub(&dvalue, 1),
                            r,
                            u,
                            scale,
                            tc.value_coef,
                        );
                    }
                    accumulate(&sub(&loss, 1), r, 0, 1.0);
                    be.log_softmax_backward(&sub(&logp, u), &sub(&dlogp, u), &sub(&dy, u), r, u);
                    // Entropy bonus: L −= c_ent · H over active rows.
                    be.entropy_forward(&a.y, &sub(&loss, 1), r, u);
                    be.mul(mask_t, &sub(&loss, 1), r);
                    accumulate(&sub(&loss, 1), r, 1, 1.0);
                    be.fill(&sub(&dh_ent, 1), r, 0.0);
                    be.add(mask_t, &sub(&dh_ent, 1), r, -tc.entropy_coef * scale);
                    be.entropy_backward(&a.y, &sub(&dh_ent, 1), &sub(&dy_ent, u), r, u);
                    be.add(&sub(&dy_ent, u), &sub(&dy, u), r * u, 1.0);
                    let l = window_lists(m, &empty_mb, method, k);
                    let next = (t + 1 < w1).then(|| sub(&dc0[(t + 1) % 2], d));
                    actor.backward_through_time(
                        be,
                        &m.obs,
                        &sub(&h_in[j], d),
                        &l,
                        a,
                        &sub(&dy, u),
                        Some(&sub(&dvalue, 1)),
                        next.as_ref(),
                        &g,
                        &gs,
                    );
                    // h_in(t) = keep_t ⊙ h_next(t − 1): the gradient reaching h_next(t − 1).
                    be.scale_rows(
                        &sub(gs.d_h(), d),
                        &m.keep,
                        &sub(&dc0[t % 2], d),
                        r,
                        d,
                        false,
                    );
                    if method.has_controller() {
                        actor.controller_labels(be, &l, a, LabelAct::Softmax, mc.label_t(), &ls);
                        be.bce_forward(
                            a.logit(),
                            &sub(&ls.label, 1),
                            None,
                            Some(mask_t),
                            &sub(&loss, 1),
                            r,
                            scale,
                        );
                        accumulate(&sub(&loss, 1), r, 2, 1.0);
                        be.bce_backward(
                            a.logit(),
                            &sub(&ls.label, 1),
                            None,
                            Some(mask_t),
                            &sub(&dlogit, 1),
                            r,
                            scale,
                        );
                        actor.controller_backward(be, a, &sub(&dlogit, 1), &g, &gs);
                    }
                }
                if let Some(c) = &clipped {
                    let n_rows = (w1 - w0) * cstride;
                    accumulate(&be.slice(c, 0, n_rows), n_rows, 4, 1.0);
                }
            }
            if last_of_group {
                net.adam(be);
                be.add(&net.norm, &be.slice(&loss_acc, 3 * ALIGN, 1), 1, 1.0);
            }
        }
        st.updates += 1;
        iters_since_log += 1;
        be.submit();

        // ---------------------------------------------------------------- log, checkpoint
        let log_now = st.updates % tc.log_every == 0;
        let ck_now = st.updates % tc.checkpoint_every == 0;
        if log_now || ck_now {
            check_finite(
                be,
                &format!("update {}", st.updates),
                &[
                    ("actor parameters", &net.params, Some(&lay)),
                    (
                        "losses (policy, entropy, controller, gradient norm)",
                        &loss_acc,
                        None,
                    ),
                ],
                || ctx.nan_advice(),
            )?;
        }
        if log_now {
            let la: Vec<f32> = be.read(&loss_acc).into_iter().step_by(ALIGN).collect();
            let ra = be.read(&rew_acc)[0] as f64;
            let cost = env.take_cost(be);
            let stats = env.take_stats(be);
            let c = cost.report(crate::env::graph::msg_bits(d), e);
            let dt = t_log.elapsed().as_secs_f64();
            let it = iters_since_log.max(1) as f64;
            // Adam steps since the last row (the losses are sums of each group's means).
            let steps_taken = it * (groups * epochs) as f64;
            let comm_total = comm_overhead(method, &c);
            let success = if stats.episodes == 0 {
                f64::NAN
            } else {
                stats.successes as f64 / stats.episodes as f64
            };
            let grads = net.take_tensor_norms(be, steps_taken);
            let per_update = counts_per(counters_log, be.device_counters(), iters_since_log)
                .unwrap_or((f64::NAN, f64::NAN));
            let mut row = vec![
                ("global_step", st.env_steps as f64),
                ("updates", st.updates as f64),
                ("charts/success_rate", success),
                ("charts/episodes", stats.episodes as f64),
                (
                    "charts/collisions_per_episode",
                    stats.collisions as f64 / (stats.episodes.max(1)) as f64,
                ),
                ("charts/episode_reward", ra / (cost.agents.max(1)) as f64),
                ("charts/p_arrive", p_arrive as f64),
                ("comm/overhead_1e5_bits", comm_total),
                ("comm/opening_rate", c.opening_rate),
                ("losses/actor", la[0] as f64 / steps_taken),
                (
                    "losses/entropy",
                    la[1] as f64 / (it * epochs as f64) / (steps * rows) as f64,
                ),
                ("losses/controller", la[2] as f64 / steps_taken),
                ("losses/actor_grad_norm", la[3] as f64 / steps_taken),
                (
                    "perf/env_steps_per_s",
                    steps_since_log as f64 / dt.max(1e-9),
                ),
                ("perf/elapsed_s", ctx.start.elapsed().as_secs_f64()),
                ("perf/dispatches_per_update", per_update.0),
                ("perf/bytes_read_back_per_update", per_update.1),
            ];
            if ppo {
                row.push(("losses/clip_fraction", la[4] as f64 / la[5] as f64));
            }
            row.extend(memory_metrics(be));
            row.extend(grads);
            ctx.log(row)?;
            be.clear(&loss_acc);
            be.clear(&rew_acc);
            iters_since_log = 0;
            counters_log = be.device_counters();
            steps_since_log = 0;
            t_log = std::time::Instant::now();
        }
        if ck_now {
            save(be, ctx, &net, st)?;
        }
    }
    check_finite(
        be,
        "end of training",
        &[("actor parameters", &net.params, Some(&lay))],
        || ctx.nan_advice(),
    )?;
    save(be, ctx, &net, st)?;
    Ok(())
}

/// One window step's slice of the rollout for one minibatch of envs.
struct MbStep<B: Backend> {
    obs: B::Buf,
    keep: B::Buf,
    mask: B::Buf,
    act: B::Buf,
    ret: B::Buf,
    /// The sampling policy's log-probs (the clipped surrogate only).
    old: Option<B::Buf>,
    lists: [B::Buf; 4],
}

/// The lists the actor sees at a window step: the stored ones, or empty ones for `no_comm`.
fn window_lists<'a, B: Backend>(
    m: &'a MbStep<B>,
    empty: &'a EmptyLists<B>,
    method: Method,
    k: usize,
) -> Lists<'a, B::Buf> {
    if k == 0 {
        return empty.lists();
    }
    let stored = Lists {
        n1_idx: &m.lists[0],
        n1_count: &m.lists[1],
        n2_idx: &m.lists[2],
        n2_count: &m.lists[3],
    };
    method_lists(method, stored, empty.lists())
}

fn save<B: Backend>(be: &B, ctx: &mut RunCtx, net: &Net<B>, mut st: RunState) -> Result<()> {
    let mut ck = Checkpoint::default();
    net.save(be, &mut ck);
    st.actor_t = net.t;
    ctx.save(ck, st)
}
