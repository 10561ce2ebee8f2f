#!/usr/bin/env python
"""Throughput of the pendulum rollout paths, environment steps per second, measured in one run.

* raw       — batched MuJoCo stepping with fixed controls: ONE ``mujoco.rollout`` call of T steps
              for k pendulums (no policy, no Python per step): the ceiling;
* stepwise  — the same fixed controls, one ``mujoco.rollout`` call per time step (the engine's
              stepping without the policy): isolates the per-call overhead;
* engine    — :meth:`PendulumProblem.rollout`: per step, the policy on torch for all k states,
              noise added, one batched MuJoCo step (what training uses);
* envbase   — torchrl ``PendulumEnv(num_envs=k).rollout(T, policy)``: the torchrl path (PPO's).

Ratios are to ``raw`` on the same k, timings interleaved (A B C D A B C D ...) and the median
of ``--repeats`` taken, one thread (torch.set_num_threads(1), MuJoCo nthread=0).

    python benchmarks/throughput.py [--quick]

Writes benchmarks/results/throughput.json and throughput.png.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict.nn import TensorDictModule  # noqa: E402

from nmdp_torch.policies.rbf import EnvCommand, PendulumMLP, RBFPolicy  # noqa: E402
from nmdp_torch.problems.pendulum import PendulumProblem  # noqa: E402
from nmdp_torch.problems.pendulum_env import PendulumEnv  # noqa: E402


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def measure(k: int, policy_name: str, repeats: int) -> dict:
    problem = PendulumProblem()
    T = problem.horizon
    g = torch.Generator().manual_seed(0)
    if policy_name == "rbf":
        policy = RBFPolicy(5.0, T)
        with torch.no_grad():
            policy.theta.copy_(torch.randn(policy.num_params, generator=g, dtype=torch.float64) * 3)
    else:
        policy = PendulumMLP(5.0, T, hidden=[32, 32])
        policy.init_(g)
    noise = problem.sample_noise(g, k)
    controls = (torch.rand(k, T, generator=g, dtype=torch.float64) * 2 - 1) * 5
    sim = problem.sim
    state0 = sim.new_state(k)
    out = np.empty((k, 1, sim.nstate))
    ctrl = np.ascontiguousarray(controls.numpy().reshape(k, T, 1))

    def stepwise():
        state = state0.copy()
        for t in range(T):
            sim.step_inplace(state, np.ascontiguousarray(ctrl[:, t:t + 1]), out)
            state[:] = out[:, 0]

    env = PendulumEnv(problem, num_envs=k, seed=0)
    actor = TensorDictModule(EnvCommand(policy), in_keys=["state", "time"], out_keys=["action"])
    fn = policy.command_fn()

    def envbase():
        with torch.no_grad():
            env.rollout(T, actor, break_when_any_done=False)

    paths = {"raw": lambda: sim.open_loop(0.0, 0.0, controls),
             "stepwise": stepwise,
             "engine": lambda: problem.rollout(fn, noise),
             "envbase": envbase}
    for f in paths.values():      # warm up
        f()
    times = {name: [] for name in paths}
    for _ in range(repeats):
        for name, f in paths.items():
            times[name].append(timed(f))
    steps = k * T
    row = {"k": k, "policy": policy_name}
    for name, ts in times.items():
        row[f"{name}_steps_per_s"] = steps / statistics.median(ts)
    for name in ("stepwise", "engine", "envbase"):
        row[f"{name}_ratio"] = row[f"{name}_steps_per_s"] / row["raw_steps_per_s"]
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ks", type=int, nargs="+", default=[10, 100, 1000, 4000])
    p.add_argument("--policies", nargs="+", default=["rbf", "mlp"])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "throughput.json"))
    args = p.parse_args()
    if args.quick:
        args.ks, args.policies, args.repeats = [100], ["rbf"], 2
    torch.set_num_threads(1)
    rows = []
    head = (f"{'k':>5s} {'policy':>6s} {'raw steps/s':>12s} {'stepwise':>9s} {'engine':>12s} {'ratio':>6s} "
            f"{'envbase':>10s} {'ratio':>6s}")
    print(head)
    print("-" * len(head))
    for policy in args.policies:
        for k in args.ks:
            r = measure(k, policy, args.repeats)
            rows.append(r)
            print(f"{k:5d} {policy:>6s} {r['raw_steps_per_s']:12.3e} {r['stepwise_ratio']:9.2f} "
                  f"{r['engine_steps_per_s']:12.3e} {r['engine_ratio']:6.2f} {r['envbase_steps_per_s']:10.3e} "
                  f"{r['envbase_ratio']:6.2f}", flush=True)
    print("(ratio = steps/s of the path over raw batched MuJoCo stepping with fixed controls, same run)")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"rows": rows, "args": vars(args), "torch_threads": torch.get_num_threads()}, f, indent=1)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, policy in enumerate(args.policies):
        rs = [r for r in rows if r["policy"] == policy]
        ks = [r["k"] for r in rs]
        for j, name in enumerate(("raw", "engine", "envbase")):
            ax.plot(ks, [r[f"{name}_steps_per_s"] for r in rs], marker="o", color=f"C{j}",
                    ls="-" if i == 0 else "--", label=f"{name} ({policy})")
    ax.set(xscale="log", yscale="log", xlabel="k pendulums stepped together", ylabel="environment steps / s")
    ax.legend(fontsize=8)
    ax.set_title("pendulum rollout throughput (1 thread)")
    fig.tight_layout()
    fig.savefig(os.path.splitext(args.out)[0] + ".png", dpi=110)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
