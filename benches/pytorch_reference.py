#!/usr/bin/env python3
"""An independent PyTorch implementation of ac2c-gpu's AC2C actor (DESIGN §2) and DDPG update
(DESIGN §3–§4), for two jobs the Rust program cannot do for itself:

  check  Rebuild the actor with torch.nn from a run's checkpoint (DESIGN §8's names), replay a
         `rollout --policy runs/NAME` dump (observations, GRU keep mask, one- and two-hop lists)
         in float64, and compare the dump's y, p and z with PyTorch's. A second implementation
         of the model, written from DESIGN.md and not from the Rust code, checks every number the
         actor produced. Exits 1 when they disagree.

  bench  Time the same actor forward (agent-steps/s, the rollout target's baseline) and one DDPG
         update at B transitions (agent-samples/s, the update target's baseline) with PyTorch on
         this machine's CPU, T threads, so that `ac2c-gpu bench rollout` / `bench update` have a
         ratio measured on the same machine.

Not part of the build or the tests (no Python in CI). Setup, once:
    python3 -m venv .venv && .venv/bin/pip install torch==2.15.0 safetensors numpy
Usage:
    ac2c-gpu rollout --config configs/coop_nav.toml --policy runs/cn --envs 64 --steps 100 \
        --out cn.safetensors
    .venv/bin/python benches/pytorch_reference.py check --run runs/cn --dump cn.safetensors
    ac2c-gpu rollout --config configs/coop_nav.toml --policy runs/cn --envs 4096 --steps 4 \
        --out cn4096.safetensors
    .venv/bin/python benches/pytorch_reference.py bench --run runs/cn --dump cn4096.safetensors \
        --threads 2 --json
"""

import argparse
import json
import math
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.numpy import load_file

SLOPE = 0.01  # leaky relu on the attention scores (DESIGN §2)


def load_run(run):
    """The actor's tensors (`actor.*`), the critic's (`critic.*`) and the run's config."""
    path = f"{run}/checkpoint.safetensors"
    with safe_open(path, "np") as f:
        config = json.loads(f.metadata()["config"])
    tensors = load_file(path)
    return tensors, config


def masks(idx, count):
    """Dense attention sets [E, N, N] (bool) from padded lists idx [E, N, K], count [E, N]:
    S(i) = {i} ∪ {idx[i, s] : s < count[i]}."""
    e, n, k = idx.shape
    m = np.zeros((e, n, n), dtype=bool)
    m[:, np.arange(n), np.arange(n)] = True
    slot = np.arange(k)[None, None, :] < count[:, :, None]
    ei, ai, si = np.nonzero(slot)
    m[ei, ai, idx[ei, ai, si].astype(np.int64)] = True
    return torch.from_numpy(m)


def attend(q, k, v, mask, d):
    """tanh(Σ_j α_ij v_j), α = softmax over S(i) of leaky_relu(q_i·k_j/√D); q [R, D] against
    k, v [R, N, D] (the rows of the query's env), mask [R, N]."""
    e = F.leaky_relu(torch.bmm(q.unsqueeze(1), k.transpose(1, 2)).squeeze(1) / math.sqrt(d), SLOPE)
    a = torch.softmax(e.masked_fill(~mask, float("-inf")), dim=-1)
    return torch.tanh(torch.bmm(a.unsqueeze(1), v).squeeze(1))


class Actor(torch.nn.Module):
    """DESIGN §2, parameters named as DESIGN §8 (weight [out, in], applied as W·x)."""

    def __init__(self, t, value_head):
        super().__init__()
        self.w = torch.nn.ParameterDict(
            {k[len("actor."):].replace(".", "_"): torch.nn.Parameter(torch.from_numpy(v.copy()))
             for k, v in t.items() if k.startswith("actor.")})
        self.d = self.w["encoder_weight"].shape[0]
        self.value_head = value_head

    def p(self, name):
        return self.w[name.replace(".", "_")]

    def linear(self, x, name):
        return F.linear(x, self.p(f"{name}.weight"), self.p(f"{name}.bias"))

    def encode(self, obs, h):
        """x = relu(W_enc o + b); c0 = GRUCell(x, h) (gates r, z, n)."""
        x = F.relu(self.linear(obs, "encoder"))
        return torch.gru_cell(x, h, self.p("gru.weight_ih"), self.p("gru.weight_hh"),
                              self.p("gru.bias_ih"), self.p("gru.bias_hh"))

    def round(self, c, mask, r, rows=None):
        """One attention round on c [E, N, D] over the sets mask [E, N, N]; only the rows
        `rows` (flat indices) when given, else all. Returns [R, D]."""
        e, n, d = c.shape
        wq, wk, wv = (self.p(f"round{r}.{w}") for w in ("wq", "wk", "wv"))
        flat = c.reshape(e * n, d)
        if rows is None:
            q, k, v = (c @ w.T for w in (wq, wk, wv))
            s = F.leaky_relu(q @ k.transpose(1, 2) / math.sqrt(d), SLOPE)
            a = torch.softmax(s.masked_fill(~mask, float("-inf")), dim=-1)
            return torch.tanh(a @ v).reshape(e * n, d)
        envs, inv = torch.unique(rows // n, return_inverse=True)
        ce = c[envs]
        k, v = ce @ wk.T, ce @ wv.T
        return attend(flat[rows] @ wq.T, k[inv], v[inv], mask.reshape(e * n, n)[rows], d)

    def head(self, c0, c1, c2):
        hid = F.relu(self.linear(torch.cat([c0, c1, c2], -1), "policy.0"))
        y = self.linear(hid, "policy.1")
        value = self.linear(hid, "value").squeeze(-1) if self.value_head else None
        return y, value

    def forward(self, obs, h, m1, m2, threshold, z=None, skip=True, labels=False):
        """obs [E, N, O], h [E, N, D] → y, value, p, z, c0 (flat rows). z given: use it as the
        gate (the check replays the dump's gate), else z = 1[p > T]. skip: round two only for
        the open rows (the gate skipping it, as acting does), else for all rows times z.
        labels: also return the policy with c2 = round two on every row (a_II of the
        controller) and with c2 = 0 (a_I); y is then the one of the two its gate picks (two head
        passes, not three)."""
        e, n, _ = obs.shape
        c0 = self.encode(obs.reshape(e * n, -1), h.reshape(e * n, -1))
        c1 = self.round(c0.reshape(e, n, -1), m1, 1)
        # The controller's inputs are detached (DESIGN §2): only it learns from its loss.
        hid = F.relu(self.linear(torch.cat([c0, c1], -1).detach(), "controller.0"))
        p = torch.sigmoid(self.linear(hid, "controller.1")).squeeze(-1)
        if z is None:
            z = (p > threshold).to(c0.dtype)
        c1e = c1.reshape(e, n, -1)
        logit = self.linear(hid, "controller.1")
        if labels:
            full = self.round(c1e, m2, 2)
            y_full, v_full = self.head(c0, c1, full)
            y_none, v_none = self.head(c0, c1, torch.zeros_like(c1))
            open_ = z.unsqueeze(1) > 0
            y = torch.where(open_, y_full, y_none)
            value = None if v_full is None else torch.where(z > 0, v_full, v_none)
            return dict(y=y, value=value, p=p, z=z, c0=c0, c1=c1, logit=logit,
                        y_full=y_full, y_none=y_none)
        if skip:
            rows = torch.nonzero(z).squeeze(1)
            c2 = torch.zeros_like(c1)
            if rows.numel():
                c2[rows] = self.round(c1e, m2, 2, rows)
        else:
            c2 = z.unsqueeze(1) * self.round(c1e, m2, 2)
        y, value = self.head(c0, c1, c2)
        return dict(y=y, value=value, p=p, z=z, c0=c0, c1=c1, logit=logit)


def check(args):
    t, config = load_run(args.run)
    model = config["model"]
    if model["method"] != "ac2c":
        sys.exit(f"check: {args.run} is method {model['method']!r}; this checks AC2C only")
    threshold = model["threshold"] if args.threshold is None else args.threshold
    dump = load_file(args.dump)
    for key in ("obs", "keep", "n1_idx", "n1_count", "n2_idx", "n2_count", "y", "p", "z"):
        if key not in dump:
            sys.exit(f"check: {args.dump} has no tensor {key!r}; write it with "
                     f"`ac2c-gpu rollout --policy {args.run}`")
    actor = Actor(t, "actor.value.weight" in t).double()
    steps, e, n, _ = dump["obs"].shape
    d = actor.d
    h = torch.zeros(e, n, d, dtype=torch.float64)
    worst = dict(y=0.0, p=0.0)
    flips = near = 0
    with torch.no_grad():
        for s in range(steps):
            obs = torch.from_numpy(dump["obs"][s]).double()
            keep = torch.from_numpy(dump["keep"][s]).double().unsqueeze(-1)
            m1 = masks(dump["n1_idx"][s], dump["n1_count"][s])
            m2 = masks(dump["n2_idx"][s], dump["n2_count"][s])
            z_rust = torch.from_numpy(dump["z"][s]).double().reshape(-1)
            # The dump's gate drives round two, so that a z within rounding of T does not move
            # y; the gate itself is compared on its own below.
            out = actor(obs, h * keep, m1, m2, threshold, z=z_rust, skip=False)
            h = out["c0"].reshape(e, n, d)
            p = out["p"]
            worst["y"] = max(worst["y"], (out["y"] - torch.from_numpy(dump["y"][s]).reshape(e * n, -1)).abs().max().item())
            worst["p"] = max(worst["p"], (p - torch.from_numpy(dump["p"][s]).reshape(-1)).abs().max().item())
            z_torch = (p > threshold).double()
            differ = z_torch != z_rust
            close = (p - threshold).abs() <= args.p_tol
            flips += int((differ & ~close).sum())
            near += int((differ & close).sum())
    rows = steps * e * n
    ok = worst["y"] <= args.y_tol and worst["p"] <= args.p_tol and flips == 0
    result = dict(rows=rows, steps=steps, envs=e, agents=n, threshold=threshold,
                  max_abs_err_y=worst["y"], max_abs_err_p=worst["p"],
                  gate_flips=flips, gate_flips_within_p_tol=near,
                  opening_rate=float(dump["z"].mean()), y_tol=args.y_tol, p_tol=args.p_tol,
                  agree=ok)
    print(json.dumps(result))
    if not ok:
        sys.exit(1)


def timed(f, min_time):
    """Seconds per call of f: one warm-up call, then calls until min_time has passed."""
    f()
    calls, start = 0, time.perf_counter()
    while True:
        f()
        calls += 1
        dt = time.perf_counter() - start
        if dt >= min_time:
            return dt / calls


class Critic(torch.nn.Module):
    """DESIGN §3: e = relu(W_e [o; a; h] + b); g1, g2 = two attention rounds over all N agents;
    Q = W_2 relu(W_1 [e; g1; g2] + b) + b. Parameters as the run's checkpoint names them."""

    def __init__(self, t):
        super().__init__()
        self.w = torch.nn.ParameterDict(
            {k[len("critic."):].replace(".", "_"): torch.nn.Parameter(torch.from_numpy(v.copy()))
             for k, v in t.items() if k.startswith("critic.")})

    def p(self, name):
        return self.w[name.replace(".", "_")]

    def forward(self, obs, act, h):
        en, n, _ = obs.shape
        x = F.relu(F.linear(torch.cat([obs, act, h], -1), self.p("encoder.weight"),
                            self.p("encoder.bias")))
        g = [x]
        for r in (1, 2):
            c = g[-1]
            q, k, v = (c @ self.p(f"round{r}.{w}").T for w in ("wq", "wk", "wv"))
            e = F.leaky_relu(q @ k.transpose(1, 2) / math.sqrt(c.shape[-1]), SLOPE)
            g.append(torch.tanh(torch.softmax(e, -1) @ v))
        hid = F.relu(F.linear(torch.cat(g, -1), self.p("head.0.weight"), self.p("head.0.bias")))
        return F.linear(hid, self.p("head.1.weight"), self.p("head.1.bias")).squeeze(-1)


def bench(args):
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    t, config = load_run(args.run)
    threshold = config["model"]["threshold"]
    label_t = config["model"]["label_threshold"]
    label_t = threshold if label_t < 0 else label_t
    train = config["train"]
    gamma, tau, clip = train["gamma"], train["tau"], train["grad_clip"]
    action_reg = train["action_reg"]
    dump = load_file(args.dump)
    steps, e, n, o = dump["obs"].shape
    actor = Actor(t, "actor.value.weight" in t)
    d = actor.d
    s = min(1, steps - 1)
    s2 = min(s + 1, steps - 1)  # the transitions' next step
    obs = torch.from_numpy(dump["obs"][s])
    m1 = masks(dump["n1_idx"][s], dump["n1_count"][s])
    m2 = masks(dump["n2_idx"][s], dump["n2_count"][s])
    g = torch.Generator().manual_seed(0)
    h = torch.randn(e, n, d, generator=g).tanh()
    results = []

    for skip in (True, False):
        def step():
            with torch.inference_mode():
                out = actor(obs, h, m1, m2, threshold, skip=skip)
                torch.tanh(out["y"])
        sec = timed(step, args.min_time)
        with torch.inference_mode():
            rate = float(actor(obs, h, m1, m2, threshold)["z"].mean())
        results.append(dict(suite="pytorch", name="actor_forward", threads=args.threads,
                            envs=e, agents=n, round_two="open rows only" if skip else "every row, times z",
                            opening_rate=rate, agent_steps_per_s=e * n / sec))

    # One DDPG update (DESIGN §4) at B env transitions, drawn from the dump's step as a replay.
    b = args.batch
    if "critic.encoder.weight" in t:
        critic = Critic(t)
        t_actor, t_critic = Actor(t, False), Critic(t)
        for p in list(t_actor.parameters()) + list(t_critic.parameters()):
            p.requires_grad_(False)
        a_opt = torch.optim.Adam(actor.parameters(), lr=train["lr_actor"])
        c_opt = torch.optim.Adam(critic.parameters(), lr=train["lr_critic"])
        u = dump["y"].shape[-1]
        pick = torch.randint(0, e, (b,), generator=g)
        mb = dict(obs=obs[pick], obs2=torch.from_numpy(dump["obs"][s2])[pick],
                  h=h[pick], h2=torch.randn(b, n, d, generator=g).tanh(),
                  act=torch.rand(b, n, u, generator=g) * 2 - 1, rew=torch.randn(b, n, generator=g),
                  keep2=torch.ones(b, n), m1=m1[pick], m2=m2[pick],
                  m1_2=masks(dump["n1_idx"][s2], dump["n1_count"][s2])[pick],
                  m2_2=masks(dump["n2_idx"][s2], dump["n2_count"][s2])[pick])
        period = train["target_update_period"]
        count = [0]

        def update(every_row_open):
            with torch.no_grad():
                # Every row open: z = 1 on every row (threshold −∞) and round two dense over
                # all of them, the target actor's work when every gate is open, as in
                # `ac2c-gpu bench update` from scratch (its opening rate 1.0). Else the run's
                # gate: round two for the open rows only (skip, by index-select).
                ta = t_actor(mb["obs2"], mb["h2"], mb["m1_2"], mb["m2_2"],
                             -math.inf if every_row_open else threshold, skip=not every_row_open)
                q2 = t_critic(mb["obs2"], torch.tanh(ta["y"]).reshape(b, n, u), mb["h2"])
                y_td = mb["rew"] + gamma * mb["keep2"] * q2
            c_loss = F.mse_loss(critic(mb["obs"], mb["act"], mb["h"]), y_td)
            c_opt.zero_grad(set_to_none=True)
            c_loss.backward()
            torch.nn.utils.clip_grad_norm_(critic.parameters(), clip)
            c_opt.step()
            out = actor(mb["obs"], mb["h"], mb["m1"], mb["m2"], threshold, labels=True)
            for p in critic.parameters():
                p.requires_grad_(False)
            pi = torch.tanh(out["y"]).reshape(b, n, u)
            a_loss = -critic(mb["obs"], pi, mb["h"]).mean() + action_reg * out["y"].pow(2).sum(-1).mean()
            for p in critic.parameters():
                p.requires_grad_(True)
            with torch.no_grad():
                label = (torch.tanh(out["y_full"]) - torch.tanh(out["y_none"])).norm(dim=-1) > label_t
            ctrl = F.binary_cross_entropy_with_logits(out["logit"].squeeze(-1), label.float())
            a_opt.zero_grad(set_to_none=True)
            (a_loss + ctrl).backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), clip)
            a_opt.step()
            count[0] += 1
            if count[0] % period == 0:
                with torch.no_grad():
                    for net, targ in ((actor, t_actor), (critic, t_critic)):
                        for p, q in zip(net.parameters(), targ.parameters()):
                            q.lerp_(p, tau)

        # The target actor's gate: the run's own (round two for its open rows only), then every
        # row open, the same work as `ac2c-gpu bench update --config ...` (trained from scratch,
        # every gate open), for a like-for-like ratio.
        for every_row_open in (False, True):
            sec = timed(lambda: update(every_row_open), args.min_time)
            with torch.no_grad():
                rate = 1.0 if every_row_open else float(
                    t_actor(mb["obs2"], mb["h2"], mb["m1_2"], mb["m2_2"], threshold)["z"].mean())
            results.append(dict(suite="pytorch", name="ddpg_update", threads=args.threads, batch=b,
                                agents=n, target_gate="every row open" if every_row_open else "the run's",
                                target_opening_rate=rate, agent_samples_per_s=b * n / sec))
    for r in results:
        if args.json:
            print(json.dumps(r))
        else:
            rate = r.get("agent_steps_per_s", r.get("agent_samples_per_s"))
            what = r.get("round_two") or f"B = {b}, target gate: {r['target_gate']}"
            print(f"{r['name']:<14} {what:<44} {rate:>12.0f} /s")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check", help="compare a rollout dump with PyTorch's actor (float64)")
    c.add_argument("--run", required=True, help="run folder with checkpoint.safetensors")
    c.add_argument("--dump", required=True, help="`ac2c-gpu rollout --policy RUN` output")
    c.add_argument("--threshold", type=float, help="the gate threshold the dump used, if overridden")
    c.add_argument("--y-tol", type=float, default=1e-4, help="max |Δy| allowed (f32 against f64)")
    c.add_argument("--p-tol", type=float, default=1e-5, help="max |Δp| allowed")
    b = sub.add_parser("bench", help="time PyTorch's actor forward and DDPG update")
    b.add_argument("--run", required=True)
    b.add_argument("--dump", required=True, help="a dump at the E to measure (its lists and obs)")
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--batch", type=int, default=1024, help="env transitions per DDPG update")
    b.add_argument("--min-time", type=float, default=3.0)
    b.add_argument("--json", action="store_true")
    args = ap.parse_args()
    (check if args.cmd == "check" else bench)(args)


if __name__ == "__main__":
    main()
