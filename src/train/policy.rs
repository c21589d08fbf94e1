//! A trained run's actor as a [`RolloutPolicy`], for `ac2c-gpu rollout --policy runs/NAME`: it
//! acts greedily (tanh of the policy output for forces, argmax for TJ), applies the round-two
//! gate as execution does, carries the GRU state (reset where keep = 0), and records per step
//! `z [E, N]` (the gate), `p [E, N]` (the controller's probability) and `y [E, N, U]` (the policy
//! output before tanh / softmax).

use std::path::Path;

use anyhow::{ensure, Result};

use crate::cpu::activation::Act;
use crate::engine::Backend;
use crate::env::batch::EnvConfig;
use crate::model::actor::{self, Actor, ActorActs, Gate, Lists};
use crate::rollout::RolloutPolicy;
use crate::train::checkpoint::Checkpoint;
use crate::train::config::{Method, RunConfig};
use crate::train::eval::load_run;
use crate::train::{checkpoint_path, gate_of, EmptyLists};

pub struct ActorPolicy<B: Backend> {
    name: String,
    actor: Actor<B>,
    _params: B::Buf,
    acts: ActorActs<B>,
    h: [B::Buf; 2],
    act: B::Buf,
    empty: EmptyLists<B>,
    gate: Gate,
    method: Method,
    discrete: bool,
    rows: usize,
    hidden: usize,
    actions: usize,
    agents: usize,
    step: usize,
}

impl<B: Backend> ActorPolicy<B> {
    /// Load the actor of run folder `run` for `num_envs` envs of `env` (which must be the run's
    /// task: same N, O, U); `threshold` overrides the controller's T.
    pub fn load(
        be: &B,
        run: &Path,
        env: &EnvConfig,
        num_envs: usize,
        threshold: Option<f32>,
    ) -> Result<Self> {
        let (cfg, ck) = load_run(run)?;
        Self::from_run(be, run, &cfg, &ck, env, num_envs, threshold)
    }

    /// [`ActorPolicy::load`] from a run's config and checkpoint already read (`run` names it).
    pub fn from_run(
        be: &B,
        run: &Path,
        cfg: &RunConfig,
        ck: &Checkpoint,
        env: &EnvConfig,
        num_envs: usize,
        threshold: Option<f32>,
    ) -> Result<Self> {
        let (spec, rspec) = (env.spec(), cfg.env.spec());
        ensure!(
            spec.agents == rspec.agents && spec.obs == rspec.obs && spec.actions == rspec.actions,
            "{}: the run was trained on {} (N = {}, O = {}), not on this env {} (N = {}, O = {})",
            run.display(),
            cfg.env.kind(),
            rspec.agents,
            rspec.obs,
            env.kind(),
            spec.agents,
            spec.obs
        );
        let lay = actor::layout("actor", &cfg.actor_dims());
        let params = ck.read_flat("", &lay, &checkpoint_path(run).display().to_string())?;
        let name = format!("{} ({})", run.display(), cfg.model.method.name());
        Ok(Self::with_params(
            be, name, cfg, &params, num_envs, threshold,
        ))
    }

    /// The actor of `cfg`'s task and model with parameters `params` (flat, in
    /// [`actor::layout`]'s order) for `num_envs` envs; `threshold` overrides the controller's T.
    pub fn with_params(
        be: &B,
        name: String,
        cfg: &RunConfig,
        params: &[f32],
        num_envs: usize,
        threshold: Option<f32>,
    ) -> Self {
        let dims = cfg.actor_dims();
        let (n, u, d) = (dims.agents, dims.actions, dims.hidden);
        let params = be.upload(params, "policy.actor");
        let actor = Actor::new(be, "actor", dims, &params);
        let rows = num_envs * n;
        let discrete = dims.value_head;
        ActorPolicy {
            name,
            acts: actor.alloc_acts(be, rows),
            actor,
            _params: params,
            h: [
                be.zeros(rows * d, "policy.h0"),
                be.zeros(rows * d, "policy.h1"),
            ],
            act: be.zeros(if discrete { rows } else { rows * u }, "policy.act"),
            empty: EmptyLists::new(be, rows, n.saturating_sub(1)),
            gate: gate_of(cfg.model.method, threshold.unwrap_or(cfg.model.threshold)),
            method: cfg.model.method,
            discrete,
            rows,
            hidden: d,
            actions: u,
            agents: n,
            step: 0,
        }
    }
}

impl<B: Backend> ActorPolicy<B> {
    /// The round-two gate z [E, N] of the last `act` (0/1 in every gate mode).
    pub fn z(&self) -> &B::Buf {
        &self.acts.z
    }
}

impl<B: Backend> RolloutPolicy<B> for ActorPolicy<B> {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn act(
        &mut self,
        be: &B,
        obs: &B::Buf,
        keep: &B::Buf,
        lists: &Lists<'_, B::Buf>,
        _t: usize,
    ) -> B::Buf {
        let (rows, d, u) = (self.rows, self.hidden, self.actions);
        let (h_prev, h_t) = (&self.h[self.step % 2], &self.h[(self.step + 1) % 2]);
        be.scale_rows(h_prev, keep, h_t, rows, d, false);
        let l = &crate::train::method_lists(self.method, *lists, self.empty.lists());
        self.actor
            .forward_inference(be, obs, h_t, l, self.gate, &mut self.acts);
        be.copy(self.acts.h_next(), h_t);
        self.step += 1;
        if self.discrete {
            be.argmax_rows(&self.acts.y, &self.act, rows, u);
        } else {
            be.act_forward(Act::Tanh, &self.acts.y, &self.act, rows * u);
        }
        self.act.clone()
    }

    fn extras(&self) -> Vec<(String, Vec<usize>, B::Buf)> {
        let (e, n) = (self.rows / self.agents.max(1), self.agents);
        vec![
            ("z".into(), vec![e, n], self.acts.z.clone()),
            ("p".into(), vec![e, n], self.acts.p.clone()),
            ("y".into(), vec![e, n, self.actions], self.acts.y.clone()),
        ]
    }
}
