#!/usr/bin/env python
"""Remark 1: variance of NMDP-REINFORCE against classical REINFORCE at matched exploration.

At a fixed θ (the RBF policy of seed 0: at its random initialisation, and after 60 default
training iterations) both estimators target the SAME gradient: the total torque noise is
N(0, V), V = σ²/dt, in both cases —

* NMDP-REINFORCE: a deterministic policy, all of V is actuator noise; the score is that of the
  next state, with ε recovered by inverse dynamics (Theorem 1/3);
* classical REINFORCE: a Gaussian policy N(f_θ(x), fV) on a system that keeps (1 − f)V of
  actuator noise; the score is that of the sampled action only (Remark 1).

For f = 1 the two coincide (a check); for f < 1 REINFORCE cannot use the part of the noise it
did not choose. Each estimate uses k = 100 rollouts; the variance is the trace of the
covariance over ``--batches`` independent estimates; both estimators use the same weighting
(baseline, causality). The means are compared too (both unbiased).

    python benchmarks/variance.py [--quick]

Writes benchmarks/results/variance.json and variance.png.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

from nmdp_torch import config  # noqa: E402
from nmdp_torch.gradients.finite_horizon import theorem1_surrogate  # noqa: E402
from nmdp_torch.problems.pendulum import PendulumProblem  # noqa: E402
from nmdp_torch.trainers import build_trainer  # noqa: E402


def estimates(policy, sigma_total: float, fraction: float, batches: int, k: int, weighting: dict, seed: int):
    """(batches, P) gradient estimates. fraction = share of the noise variance in the policy
    (None: NMDP-REINFORCE, all in the system, score of the next state)."""
    base = PendulumProblem(sigma=sigma_total)
    V = base.noise_std ** 2
    system = PendulumProblem(sigma=sigma_total * math.sqrt(1 - (fraction or 0.0)))
    gen = torch.Generator().manual_seed(seed)
    T = base.horizon
    out = []
    for _ in range(batches):
        noise = system.sample_noise(gen, k)
        action_noise = None if fraction is None else system.sample_noise(gen, k, std=math.sqrt(fraction * V))
        traj = system.rollout(policy.command_fn(), noise, action_noise=action_noise)
        torque = system.recover_torque(traj.alpha, traj.omega)
        step = system.step_costs(traj.alpha, torque)
        rows = policy.theta.detach().expand(k, -1).clone().requires_grad_(True)
        u_c = policy.command(traj.alpha[:, :T], traj.omega[:, :T], torch.arange(T).expand(k, T), theta=rows)
        if fraction is None:
            log_prob = base.log_prob(u_c, torque)                       # Π(x'|x), all noise V
        else:
            log_prob = -0.5 * (traj.action - u_c) ** 2 / (fraction * V)  # π(a|x), its own noise fV
        sur = theorem1_surrogate(log_prob, step, **weighting)
        out.append(torch.autograd.grad(sur, rows)[0].sum(0))
    return torch.stack(out)


def trace_var(G):
    return float(((G - G.mean(0)) ** 2).sum(1).mean() * G.shape[0] / (G.shape[0] - 1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, default=200)
    p.add_argument("--rollouts", type=int, default=100)
    p.add_argument("--fractions", type=float, nargs="+", default=[0.1, 0.25, 0.5, 0.75, 1.0])
    p.add_argument("--train-iterations", type=int, default=60)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "variance.json"))
    args = p.parse_args()
    if args.quick:
        args.batches, args.fractions, args.train_iterations = 20, [0.5, 1.0], 3
    torch.set_num_threads(1)
    config.register()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        # the (α, ω) RBF policy: the estimators below call PendulumProblem's rollout and
        # policy.command(α, ω, t) directly
        cfg = compose("train", overrides=["problem=pendulum", "policy=rbf", "progress=false",
                                          f"algo.iterations={args.train_iterations}"])
    trainer = build_trainer(cfg, "/tmp/variance-bench")
    sigma = float(cfg.problem.sigma)
    thetas = {"initial": trainer.theta.detach().clone()}
    trainer.fit()
    thetas[f"after {args.train_iterations} iterations"] = trainer.theta.detach().clone()
    weightings = {"loo baseline, causal": {"baseline": "loo", "causal": True},
                  "no baseline, whole-trajectory S": {"baseline": "none", "causal": False}}
    rows = []
    t0 = time.perf_counter()
    head = f"{'θ':>24s} {'weighting':>32s} {'f':>5s} {'var NMDP':>10s} {'var REINF':>10s} {'ratio':>7s} {'mean gap/SE':>11s}"
    print(head)
    print("-" * len(head))
    policy = getattr(trainer.policy, "inner", trainer.policy)   # the (α, ω) policy, sharing θ
    for where, theta in thetas.items():
        with torch.no_grad():
            policy.theta.copy_(theta)
        for wname, w in weightings.items():
            G_n = estimates(policy, sigma, None, args.batches, args.rollouts, w, seed=1)
            var_n = trace_var(G_n)
            for f in args.fractions:
                G_r = estimates(policy, sigma, f, args.batches, args.rollouts, w, seed=2)
                var_r = trace_var(G_r)
                diff = G_r.mean(0) - G_n.mean(0)
                se = math.sqrt((var_r + var_n) / args.batches / diff.numel())
                gap = float(diff.norm()) / math.sqrt(diff.numel()) / se   # RMS gap in SE units (≈1 if unbiased)
                rows.append({"theta": where, "weighting": wname, "policy_noise_fraction": f,
                             "var_nmdp": var_n, "var_reinforce": var_r, "ratio": var_r / var_n,
                             "mean_gap_rms_over_se": gap, "grad_norm_nmdp": float(G_n.mean(0).norm())})
                print(f"{where:>24s} {wname:>32s} {f:5.2f} {var_n:10.3e} {var_r:10.3e} {var_r / var_n:7.2f} {gap:11.2f}",
                      flush=True)
    print(f"(ratio = tr Cov[REINFORCE] / tr Cov[NMDP-REINFORCE], k = {args.rollouts} rollouts per estimate, "
          f"{args.batches} estimates; f = share of the total noise variance σ²/dt that is the policy's own)")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump({"rows": rows, "args": vars(args), "sigma": sigma, "wall_s": time.perf_counter() - t0}, fh, indent=1)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, where in enumerate(thetas):
        for j, wname in enumerate(weightings):
            rs = [r for r in rows if r["theta"] == where and r["weighting"] == wname]
            ax.plot([r["policy_noise_fraction"] for r in rs], [r["ratio"] for r in rs], marker="o",
                    color=f"C{i}", ls="-" if j == 0 else "--", label=f"{where}, {wname}")
    ax.axhline(1, color="k", lw=0.8)
    ax.set(yscale="log", xlabel="f: policy's share of the exploration noise (REINFORCE)",
           ylabel="variance ratio REINFORCE / NMDP-REINFORCE")
    ax.legend(fontsize=7)
    ax.set_title("Remark 1 at matched total noise (same expected-cost gradient)")
    fig.tight_layout()
    fig.savefig(os.path.splitext(args.out)[0] + ".png", dpi=110)
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
