#!/usr/bin/env python3
"""The README's comparison with PyTorch, in one command: rounds of our `bench rollout` and `bench
update` and `pytorch_reference.py bench`, back to back on this machine, then the medians and the
per-round ratios against the issue's targets (rollout 2×, DDPG update 1.5×).

A shared host moves both sides by tens of per cent from one minute to the next, so a single pair
says little: each round puts the two sides next to each other (ours first in odd rounds, PyTorch
first in even ones) and the summary takes the median of the per-round ratios. PyTorch is timed
two ways each round for each side of the comparison and the faster one is compared:
  rollout: its actor forward with round two for the open rows only, or for every row times z;
  update:  its target actor with the run's gate (round two for the open rows only), or with every
           row open (z = 1, dense), which is the work `ac2c-gpu bench update` does from scratch
           (every gate open there, opening rate 1.0).

Standard library only; PyTorch runs under --python. Usage (after the README's set-up: a release
build, the venv with torch==2.15.0, a trained run and its E = 4096 dump):
    python3 benches/against_pytorch.py --run runs/cn --dump cn4096.safetensors --rounds 20 \
        --out against.jsonl
"""

import argparse
import json
import statistics
import subprocess
import sys


def json_lines(cmd):
    """The JSON objects a command prints on stdout (one per line; other lines are skipped)."""
    try:
        done = subprocess.run(cmd, capture_output=True, text=True)
    except FileNotFoundError:
        sys.exit(f"{cmd[0]}: not found (build with `cargo build --release`, or pass --bin / "
                 "--python)")
    if done.returncode != 0:
        # The error itself, without a backtrace after it (RUST_BACKTRACE set).
        err = done.stderr.split("Stack backtrace:")[0].strip().splitlines()
        tail = "\n".join(err[-8:])
        sys.exit(f"`{' '.join(cmd)}` failed (exit {done.returncode}):\n{tail}")
    out = done.stdout
    objs = []
    for line in out.splitlines():
        line = line.strip()
        if line.startswith("{"):
            objs.append(json.loads(line))
    return objs


def ours(args):
    roll = json_lines([args.bin, "bench", "rollout", "--policy", args.run, "--envs", str(args.envs),
                       "--device", "cpu", "--json"])
    upd = json_lines([args.bin, "bench", "update", "--config", args.config, "--batch",
                      str(args.batch), "--device", "cpu", "--json"])
    return dict(rollout=roll[-1]["agent_steps_per_s"], update=upd[-1]["agent_samples_per_s"])


def pytorch(args):
    rs = json_lines([args.python, "benches/pytorch_reference.py", "bench", "--run", args.run,
                     "--dump", args.dump, "--threads", str(args.threads), "--batch",
                     str(args.batch), "--json"])
    fwd = {r["round_two"]: r["agent_steps_per_s"] for r in rs if r["name"] == "actor_forward"}
    upd = {r["target_gate"]: r["agent_samples_per_s"] for r in rs if r["name"] == "ddpg_update"}
    if len(fwd) != 2 or len(upd) != 2:
        sys.exit(f"pytorch_reference.py printed {len(fwd)} forward and {len(upd)} update lines, "
                 "expected 2 and 2 (an older copy of the script?)")
    return dict(forward=fwd, update=upd)


def summary(rows):
    def line(name, xs):
        return f"{name:<56} {statistics.median(xs):>10.0f}  ({min(xs):.0f}–{max(xs):.0f})"

    def ratio(name, num, den, target):
        r = [a / b for a, b in zip(num, den)]
        hit = sum(x >= target for x in r)
        return (f"{name:<56} {statistics.median(r):>8.3f}×  ({min(r):.2f}–{max(r):.2f}×), "
                f"{hit} of {len(r)} at {target}× or more")

    roll = [r["ours"]["rollout"] for r in rows]
    upd = [r["ours"]["update"] for r in rows]
    f = {k: [r["pytorch"]["forward"][k] for r in rows] for k in rows[0]["pytorch"]["forward"]}
    u = {k: [r["pytorch"]["update"][k] for r in rows] for k in rows[0]["pytorch"]["update"]}
    f_best = [max(v) for v in zip(*f.values())]
    u_best = [max(v) for v in zip(*u.values())]
    print(f"\n{len(rows)} rounds; medians (ranges)")
    print(line("ours: rollout, agent-steps/s", roll))
    for k, v in f.items():
        print(line(f"PyTorch: actor forward, round two {k}", v))
    print(line("PyTorch: the faster forward of each round", f_best))
    print(line("ours: update, agent-samples/s", upd))
    for k, v in u.items():
        print(line(f"PyTorch: update, target gate {k}", v))
    print(line("PyTorch: the faster update of each round", u_best))
    print("\nper-round ratios: median (range)")
    print(ratio("rollout / PyTorch's faster forward", roll, f_best, 2.0))
    print(ratio("update / PyTorch's faster update", upd, u_best, 1.5))
    for k, v in u.items():
        print(ratio(f"update / PyTorch's, target gate {k}", upd, v, 1.5))


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", help="the trained run both sides load (runs/cn)")
    ap.add_argument("--dump", help="its `rollout --policy` dump at E = --envs")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--bin", default="target/release/ac2c-gpu")
    ap.add_argument("--python", default=".venv/bin/python", help="a Python with torch 2.15")
    ap.add_argument("--config", default="configs/coop_nav.toml", help="our `bench update` config")
    ap.add_argument("--envs", type=int, default=4096)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=2, help="PyTorch's threads")
    ap.add_argument("--out", help="also append each round as a JSON line to this file")
    ap.add_argument("--summarize", metavar="FILE",
                    help="run nothing: the summary of the rounds an earlier --out wrote")
    args = ap.parse_args()
    if args.summarize:
        with open(args.summarize) as fh:
            rows = [json.loads(line) for line in fh if line.strip()]
        if not rows:
            sys.exit(f"{args.summarize}: no rounds in it")
        summary(rows)
        return
    if not (args.run and args.dump):
        sys.exit("--run and --dump are needed to run rounds (or --summarize FILE)")
    if args.rounds < 1:
        sys.exit(f"--rounds {args.rounds}: must be at least 1")
    rows = []
    for i in range(1, args.rounds + 1):
        if i % 2:
            o = ours(args)
            p = pytorch(args)
        else:
            p = pytorch(args)
            o = ours(args)
        row = dict(round=i, ours_first=bool(i % 2), ours=o, pytorch=p)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(json.dumps(row) + "\n")
    summary(rows)


if __name__ == "__main__":
    main()
