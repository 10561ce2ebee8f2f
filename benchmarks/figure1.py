#!/usr/bin/env python
"""Figure 1 of the paper, reproduced: noiseless cost against iterations on the pendulum swing-up.

Every algorithm starts from the same random initial policy (the RBF θ of ``seed``), 100 rollouts
per iteration, for several seeds. Two line-search protocols:

* ``noiseless`` — the paper's (§5.1): the step length minimises the cost of one noiseless rollout;
* ``crn``       — ours (the default of train.py): the mean cost of 10 noisy rollouts with common
                  random numbers, i.e. the expected cost the gradient descends.

PPO (torchrl, no line search) runs on the same number of environment steps as the default
nmdp_reinforce run and is compared per environment step.

    python benchmarks/figure1.py                      # everything (~1 h on 2 cores)
    python benchmarks/figure1.py --quick              # smoke run
    python benchmarks/figure1.py --protocols crn --algos nmdp_reinforce pi2_paper --seeds 3

Writes benchmarks/results/figure1.json and figure1.png and prints the table: final noiseless cost,
multiple of J*, iterations (and env steps, wall time) to reach 1.05 J* and 1.01 J*.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from multiprocessing import get_context

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

VARIANTS = {
    "nmdp_reinforce": ["algo=nmdp_reinforce"],
    "gauss_newton": ["algo=gauss_newton"],
    "pi2_paper": ["algo=pi2", "algo.form=paper"],
    "pi2_reference": ["algo=pi2", "algo.form=reference"],
    "reinforce": ["algo=reinforce"],
    "ppo": ["algo=ppo"],
}


def run_one(job: dict) -> dict:
    import torch
    from hydra import compose, initialize_config_dir

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer

    torch.set_num_threads(1)
    config.register()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        cfg = compose("train", overrides=["problem=pendulum", "progress=false", f"seed={job['seed']}",
                                          *job["overrides"],
                                          # PPO counts its iterations from algo.env_steps (as the job does)
                                          *([] if job["name"] == "ppo" else [f"algo.iterations={job['iterations']}"])])
    trainer = build_trainer(cfg, os.path.join("/tmp", "figure1", job["name"], str(job["seed"])))
    costs, steps, walls = [trainer.noiseless_cost], [0], [0.0]
    t0 = time.perf_counter()

    def record(trainer, iteration, metrics):
        costs.append(trainer.noiseless_cost)
        steps.append(trainer.samples)
        walls.append(time.perf_counter() - t0)
    trainer.fit(callbacks=record)
    return {**job, "costs": costs, "env_steps": steps, "wall_s": walls}


def first_below(costs, level):
    return next((i for i, c in enumerate(costs) if c <= level), None)


def summarise(runs: list[dict], J: float) -> dict:
    out = {}
    for r in runs:
        out.setdefault(r["name"], []).append(r)
    table = {}
    for name, rs in out.items():
        finals = [r["costs"][-1] for r in rs]
        row = {"seeds": len(rs), "iterations": rs[0]["iterations"],
               "final_mean": sum(finals) / len(finals),
               "final_sd": (sum((f - sum(finals) / len(finals)) ** 2 for f in finals) / max(1, len(finals) - 1)) ** 0.5,
               "final_over_J": sum(finals) / len(finals) / J, "final_min": min(finals), "final_max": max(finals)}
        for level, tag in ((1.05, "105"), (1.01, "101")):
            its = [first_below(r["costs"], level * J) for r in rs]
            hit = [i for i in its if i is not None]
            row[f"reached_{tag}"] = f"{len(hit)}/{len(rs)}"
            row[f"iters_to_{tag}"] = sorted(hit)[len(hit) // 2] if len(hit) * 2 > len(rs) else None
            row[f"iters_to_{tag}_all"] = its
            steps = [r["env_steps"][i] for r, i in zip(rs, its) if i is not None]
            walls = [r["wall_s"][i] for r, i in zip(rs, its) if i is not None]
            row[f"steps_to_{tag}"] = sorted(steps)[len(steps) // 2] if len(steps) * 2 > len(rs) else None
            row[f"wall_to_{tag}"] = sorted(walls)[len(walls) // 2] if len(walls) * 2 > len(rs) else None
        table[name] = row
    return table


def plot(path: str, runs: list[dict], J: float, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    groups = {}
    for r in runs:
        groups.setdefault(r["name"], []).append(r)
    fig, axes = plt.subplots(1, 3, figsize=(19, 5.8))
    colors = {algo: f"C{i}" for i, algo in enumerate(VARIANTS)}
    for name, rs in sorted(groups.items()):
        style = dict(color=colors.get(name.split("/")[-1], "k"), ls="--" if name.startswith("noiseless/") else "-")
        C = np.array([r["costs"] for r in rs])
        S = np.array([r["env_steps"] for r in rs]).mean(0)
        panels = [(axes[2], S, C)]
        if name != "ppo":
            x = np.arange(C.shape[1])
            panels += [(axes[0], x, C), (axes[1], x, C / J - 1)]
        for ax, x, Y in panels:
            if ax is axes[1]:
                Y = C / J - 1
            ax.plot(x, Y.mean(0), label=name, **style)
            ax.fill_between(x, Y.min(0), Y.max(0), color=style["color"], alpha=0.12)
    axes[0].axhline(J, color="k", lw=1.2, label=f"DP optimum J* = {J:.4f}")
    axes[0].axhline(1.05 * J, color="k", ls=":", lw=0.8, label="1.05 J*")
    axes[0].set(yscale="log", ylabel="noiseless cost", xlabel="iteration (100 noisy rollouts each)",
                title="noiseless cost (mean over seeds, band min–max)")
    axes[1].axhline(0.05, color="k", ls=":", lw=0.8, label="1.05 J*")
    axes[1].axhline(0.01, color="k", ls="-.", lw=0.8, label="1.01 J*")
    axes[1].set(yscale="log", ylabel="noiseless cost / J* − 1", xlabel="iteration",
                title="excess over the DP optimum")
    axes[2].axhline(J, color="k", lw=1.2, label="J*")
    axes[2].set(yscale="log", ylabel="noiseless cost", xlabel="environment steps (rollouts + line search)",
                title="per environment step (PPO included)")
    for ax in axes:
        ax.legend(fontsize=6.5)
    fig.suptitle(title + "   (solid: CRN line search, dashed: the paper's noiseless line search)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fmt(v, spec="{:.0f}"):
    return "-" if v is None else spec.format(v)


def print_table(table: dict) -> None:
    head = (f"{'algorithm':28s} {'final cost':>16s} {'x J*':>7s} {'it→1.05':>8s} {'it→1.01':>8s} "
            f"{'steps→1.05':>11s} {'s→1.05':>7s} {'reached 1.05/1.01':>18s}")
    print(head)
    print("-" * len(head))
    for name, row in sorted(table.items()):
        print(f"{name:28s} {row['final_mean']:9.4f} ± {row['final_sd']:.4f} {row['final_over_J']:7.4f} "
              f"{fmt(row['iters_to_105']):>8s} {fmt(row['iters_to_101']):>8s} "
              f"{fmt(row['steps_to_105'], '{:.2e}'):>11s} {fmt(row['wall_to_105'], '{:.0f}'):>7s} "
              f"{row['reached_105'] + ' / ' + row['reached_101']:>18s}")
    print("(it→x: median over seeds of the first iteration at or below x·J*, '-' if half the seeds never "
          "get there; s→1.05: wall seconds, 2 processes on a shared 2-core machine)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--iterations", type=int, default=400)
    p.add_argument("--protocols", nargs="+", default=["noiseless", "crn"])
    p.add_argument("--algos", nargs="+", default=list(VARIANTS))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="2 seeds, 15 iterations, PPO 1 batch")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "figure1.json"))
    p.add_argument("--replot", action="store_true", help="redraw the PNG and table from --out")
    args = p.parse_args()
    title = "Pendulum swing-up: {} seeds, 100 rollouts/iteration, same initial policy per seed"
    if args.replot:
        with open(args.out) as f:
            d = json.load(f)
        print_table(d["table"])
        plot(os.path.splitext(args.out)[0] + ".png", d["runs"], d["J_star"], title.format(d["args"]["seeds"]))
        return
    if args.quick:
        args.seeds, args.iterations = 2, 15

    from nmdp_torch.exact.pendulum_dp import load_reference
    from nmdp_torch.logger import eta_text
    from nmdp_torch.problems.pendulum import PendulumProblem
    J = load_reference(PendulumProblem())["J_star"]

    jobs = []
    for algo in args.algos:
        for seed in range(args.seeds):
            if algo == "ppo":
                over = list(VARIANTS["ppo"])
                if args.quick:
                    over.append("algo.env_steps=10000")
                from hydra import compose, initialize_config_dir
                from nmdp_torch import config
                config.register()
                with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
                    c = compose("train", overrides=["problem=pendulum", *over])
                from nmdp_torch.trainers.ppo import frames_per_batch
                n = math.ceil(c.algo.env_steps / frames_per_batch(c.algo, c.problem.horizon))
                jobs.append({"name": "ppo", "seed": seed, "overrides": over, "iterations": n})
                continue
            for proto in args.protocols:
                jobs.append({"name": f"{proto}/{algo}", "seed": seed, "iterations": args.iterations,
                             "overrides": [*VARIANTS[algo], f"algo.linesearch={proto}"]})
    print(f"{len(jobs)} runs on {args.jobs} processes; J* = {J:.6f}", file=sys.stderr)
    t0 = time.perf_counter()
    runs = []
    with get_context("spawn").Pool(args.jobs) as pool:
        for r in pool.imap_unordered(run_one, jobs):
            runs.append(r)
            print(f"  [{len(runs)}/{len(jobs)}] {r['name']} seed {r['seed']}: final {r['costs'][-1]:.4f} "
                  f"({r['costs'][-1] / J:.4f} J*) in {r['wall_s'][-1]:.0f} s  "
                  f"[{eta_text(len(runs), 0, len(jobs), time.perf_counter() - t0)}]", file=sys.stderr, flush=True)
    runs.sort(key=lambda r: (r["name"], r["seed"]))
    table = summarise(runs, J)
    print_table(table)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"J_star": J, "args": vars(args), "table": table, "runs": runs,
                   "total_wall_s": time.perf_counter() - t0}, f)
    png = os.path.splitext(args.out)[0] + ".png"
    plot(png, runs, J, title.format(args.seeds))
    print(f"wrote {args.out} and {png}", file=sys.stderr)


if __name__ == "__main__":
    main()
