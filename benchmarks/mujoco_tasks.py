#!/usr/bin/env python
"""The MuJoCo tasks: every finite-horizon algorithm and torchrl PPO against the trajectory-
optimisation reference (nmdp_torch.exact.trajopt), and the tanh actuator (beyond control-affine).

For each task × algorithm × seed the default config of ``problem=<task>`` is trained (same random
initial policy per seed); recorded per iteration: the noiseless cost and the environment steps.
Reported: final noiseless cost / reference, iterations and env steps to 1.10 × reference, and,
per task, the best finite-horizon algorithm against PPO at PPO's env steps.

    python benchmarks/mujoco_tasks.py                                  # 3 seeds, all (hours on 2 cores)
    python benchmarks/mujoco_tasks.py --quick                          # smoke run
    python benchmarks/mujoco_tasks.py --tasks cartpole --iterations 60 --seeds 2 --algos nmdp_reinforce ppo
    python benchmarks/mujoco_tasks.py --tanh --tasks pendulum cartpole # the tanh actuator study
    python benchmarks/mujoco_tasks.py --merge mujoco_tasks_grid mujoco_tasks_vs_ppo --name all  # one report

Writes benchmarks/results/mujoco_tasks[_tanh].json and .png, prints the table.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from multiprocessing import get_context

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks._common import table, write_results  # noqa: E402

VARIANTS = {
    "nmdp_reinforce": ["algo=nmdp_reinforce"],
    "gauss_newton": ["algo=gauss_newton"],
    "pi2_paper": ["algo=pi2", "algo.form=paper"],
    "pi2_reference": ["algo=pi2", "algo.form=reference"],
    "reinforce": ["algo=reinforce"],
    "ppo": ["algo=ppo"],
}
TANH = ["nmdp_reinforce", "gauss_newton", "pi2_paper", "pi2_reference"]


def job_path(cache: str, job: dict) -> str:
    """One finished run's JSON in the cache folder, named by what defines it."""
    import hashlib
    import json
    key = json.dumps({k: job[k] for k in ("task", "algo", "seed", "iterations", "extra")}, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    return os.path.join(cache, f"{job['task']}_{job['algo']}_s{job['seed']}_{digest}.json")


def run_cached(job: dict) -> dict:
    """run_one, or its result from job["cache"] when that run finished before (a grid on a
    shared machine is built up over several invocations; each run is written as it ends)."""
    import json
    cache = job.get("cache")
    if cache:
        path = job_path(cache, job)
        if os.path.exists(path):
            with open(path) as f:
                return json.load(f)
    out = run_one(job)
    if cache:
        os.makedirs(cache, exist_ok=True)
        with open(path + ".tmp", "w") as f:
            json.dump(out, f, default=float)
        os.replace(path + ".tmp", path)
    print(f"done {job['task']} {job['algo']} seed {job['seed']}: {out['costs'][-1]:.4f} "
          f"({out['wall_s']:.0f} s)", flush=True)
    return out


def run_one(job: dict) -> dict:
    import torch
    from hydra import compose, initialize_config_dir

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer

    torch.set_num_threads(1)
    config.register()
    # PPO's length is its env-step budget; the others run job["iterations"]
    length = [] if job["algo"] == "ppo" else [f"algo.iterations={job['iterations']}"]
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        cfg = compose("train", overrides=[f"problem={job['task']}", "progress=false", f"seed={job['seed']}",
                                          *VARIANTS[job["algo"]], *length, *job["extra"]])
    run_dir = job.get("run_dir") or os.path.join("/tmp", "mujoco_tasks", job["task"], job["algo"], str(job["seed"]))
    trainer = build_trainer(cfg, run_dir)
    costs, steps = [trainer.noiseless_cost], [0]

    def record(tr, iteration, metrics):       # the learning curve, read after every iteration
        costs.append(tr.noiseless_cost)
        steps.append(tr.samples)

    t0 = time.perf_counter()
    trainer.fit(record)                       # the training loop train.py runs
    ref = trainer.reference
    job = {k: v for k, v in job.items() if k not in ("cache", "run_dir")}
    return {**job, "costs": costs, "env_steps": steps, "wall_s": time.perf_counter() - t0,
            "optimum": None if ref is None else float(ref["J_star"])}


def first(xs, level):
    return next((i for i, c in enumerate(xs) if c <= level), None)


def summarise(runs: list[dict]) -> list[dict]:
    rows = []
    # one row per task, algorithm and overrides (a screen of settings merged into one file)
    keys = sorted({(r["task"], r["algo"], tuple(r["extra"])) for r in runs},
                  key=lambda k: (k[0], list(VARIANTS).index(k[1]), k[2]))
    for task, algo, extra in keys:
        rs = [r for r in runs if r["task"] == task and r["algo"] == algo and tuple(r["extra"]) == extra]
        J = rs[0]["optimum"]
        finals = sorted(r["costs"][-1] for r in rs)
        row = {"task": task, "algo": algo, "extra": " ".join(extra), "seeds": len(rs),
               "iterations": len(rs[0]["costs"]) - 1,
               "env_steps": rs[0]["env_steps"][-1], "final_median": finals[len(finals) // 2],
               "final_best": finals[0], "reference": J}
        if J:
            row["ratio_median"] = row["final_median"] / J
            row["ratio_best"] = finals[0] / J
            hits = [first(r["costs"], 1.10 * J) for r in rs]
            ok = [h for h in hits if h is not None]
            row["reached_1.10"] = f"{len(ok)}/{len(rs)}"
            row["iters_to_1.10"] = sorted(ok)[len(ok) // 2] if ok else None
            row["steps_to_1.10"] = (sorted(r["env_steps"][h] for r, h in zip(rs, hits) if h is not None)[len(ok) // 2]
                                    if ok else None)
        row["wall_s_median"] = sorted(r["wall_s"] for r in rs)[len(rs) // 2]
        rows.append(row)
    return rows


def cost_at_steps(run: dict, steps: int) -> float:
    """The noiseless cost after the last iteration that used at most ``steps`` env steps."""
    i = max(j for j, s in enumerate(run["env_steps"]) if s <= steps)
    return run["costs"][i]


def versus_ppo(runs: list[dict], budgets=()) -> list[dict]:
    """Per task, PPO seed and budget (each of ``budgets`` within PPO's run, and PPO's final env
    steps): the best finite-horizon run's cost at that many env steps (same seed, its last
    iteration within the budget) against PPO's at the same budget."""
    out = []
    for task in sorted({r["task"] for r in runs}):
        ppo = [r for r in runs if r["task"] == task and r["algo"] == "ppo"]
        for p in ppo:
            ours = [r for r in runs if r["task"] == task and r["algo"] != "ppo" and r["seed"] == p["seed"]]
            if not ours:
                continue
            final = p["env_steps"][-1]
            for steps in sorted({b for b in budgets if b < final} | {final}):
                best = min(ours, key=lambda r: cost_at_steps(r, steps))
                mine = cost_at_steps(best, steps)
                theirs = cost_at_steps(p, steps)
                out.append({"task": task, "seed": p["seed"], "env_steps": steps, "ppo": theirs,
                            "best_ours": mine, "best_algo": best["algo"], "ours_lower": mine < theirs})
    return out


def plot(runs, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tasks = sorted({r["task"] for r in runs})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 4), squeeze=False)
    colours = dict(zip(VARIANTS, ["C0", "C1", "C2", "C3", "C4", "C5"]))
    for ax, task in zip(axes[0], tasks):
        for algo in VARIANTS:
            rs = [r for r in runs if r["task"] == task and r["algo"] == algo]
            for i, r in enumerate(rs):
                ax.plot(r["env_steps"], r["costs"], color=colours[algo], lw=1, alpha=0.8,
                        label=algo if i == 0 else None)
        J = next((r["optimum"] for r in runs if r["task"] == task and r["optimum"]), None)
        if J:
            ax.axhline(J, color="k", ls="--", lw=1, label="reference J*")
            ax.axhline(1.1 * J, color="k", ls=":", lw=1, label="1.10 J*")
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("noiseless cost")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def merge(paths: list[str], name: str, budgets, tasks=None) -> None:
    """One report (table, versus_ppo, curves) from the runs of several result files (of ``tasks``
    only, if given); a run that appears in more than one (same task, algorithm, seed, iterations
    and overrides) counts once."""
    import json
    runs, seen, sources = [], set(), []
    for path in paths:
        if not os.path.isfile(path):
            path = os.path.join(ROOT, "benchmarks", "results", f"{path}.json")
        with open(path) as f:
            data = json.load(f)
        sources.append(os.path.relpath(path, ROOT) if path.startswith(ROOT) else path)
        for r in data["runs"]:
            key = (r["task"], r["algo"], r["seed"], r["iterations"], tuple(r["extra"]))
            if key not in seen and (not tasks or r["task"] in tasks):
                seen.add(key)
                runs.append(r)
    rows, vs = summarise(runs), versus_ppo(runs, budgets)
    print(table(rows, ["task", "algo", "extra", "seeds", "env_steps", "final_median", "ratio_median",
                       "ratio_best", "reached_1.10", "steps_to_1.10"]))
    if vs:
        print(table(vs, ["task", "seed", "env_steps", "ppo", "best_ours", "best_algo", "ours_lower"]))
    path = write_results(name, {"merged_from": sources, "rows": rows, "versus_ppo": vs, "runs": runs})
    plot(runs, path[:-5] + ".png")
    print(f"wrote {path} and {path[:-5]}.png")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=None, help="default: cartpole acrobot (--merge: every task)")
    ap.add_argument("--algos", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--ppo-steps", type=int, default=None, help="PPO env steps (default: its config's)")
    ap.add_argument("--ppo-extra", nargs="*", default=[],
                    help="overrides for the PPO runs only (e.g. algo.frames_per_batch=15000 for 150-step tasks)")
    ap.add_argument("--ppo-budgets", type=int, nargs="*", default=[750000, 1500000, 3000000],
                    help="env-step budgets (besides PPO's final) at which versus_ppo compares")
    ap.add_argument("--tanh", action="store_true", help="problem.actuator=tanh, NMDP-REINFORCE, GN, PI² only")
    ap.add_argument("--extra", nargs="*", default=[], help="overrides for every run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--name", default=None)
    ap.add_argument("--cache", default=os.path.join("/tmp", "mujoco_tasks_cache"),
                    help="folder of finished runs, reused when the same run is asked for again ('' : none)")
    ap.add_argument("--cached-only", action="store_true",
                    help="report only the runs already in --cache; list the missing cells")
    ap.add_argument("--seed-list", type=int, nargs="+", default=None, help="these seeds instead of 0..seeds-1")
    ap.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                    help="no training: report the runs of these result files together (grids whose tasks "
                         "need different PPO budgets), written as --name")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.name or "mujoco_tasks_merged", args.ppo_budgets, args.tasks)
    args.tasks = args.tasks or ["cartpole", "acrobot"]
    extra = list(args.extra)
    algos = args.algos
    if args.tanh:
        extra.append("problem.actuator=tanh")
        algos = [a for a in algos if a in TANH]
    if args.quick:
        args.seeds, args.iterations = 1, 3
        extra += ["problem.horizon=20", "algo.num_rollouts=8", "algo.ls_rollouts=2"]
    jobs = []
    for task in args.tasks:
        for algo in algos:
            for seed in (args.seed_list if args.seed_list is not None else range(args.seeds)):
                e = list(extra)
                if algo == "ppo":
                    e = [x for x in e if not x.startswith(("algo.num_rollouts", "algo.ls_rollouts"))]
                    if args.quick:
                        e += ["algo.num_envs=4", "algo.frames_per_batch=80", "algo.minibatch=40",
                              "algo.env_steps=160", "algo.epochs=1"]
                    elif args.ppo_steps:
                        e.append(f"algo.env_steps={args.ppo_steps}")
                    e += list(args.ppo_extra)
                jobs.append({"task": task, "algo": algo, "seed": seed, "iterations": args.iterations, "extra": e,
                             "cache": args.cache if not args.quick else ""})
    t0 = time.perf_counter()
    missing = []
    if args.cached_only:
        missing = [f"{j['task']}/{j['algo']}/seed {j['seed']}" for j in jobs if not os.path.exists(job_path(args.cache, j))]
        jobs = [j for j in jobs if os.path.exists(job_path(args.cache, j))]
        if missing:
            print("missing (not run):", ", ".join(missing))
    if args.workers > 1 and not args.cached_only:
        with get_context("spawn").Pool(args.workers) as pool:
            runs = pool.map(run_cached, jobs, chunksize=1)
    else:
        runs = [run_cached(j) for j in jobs]
    rows = summarise(runs)
    vs = versus_ppo(runs, args.ppo_budgets)
    name = args.name or ("mujoco_tasks_tanh" if args.tanh else "mujoco_tasks") + ("_quick" if args.quick else "")
    cols = ["task", "algo", "seeds", "iterations", "env_steps", "final_median", "ratio_median", "ratio_best",
            "reached_1.10", "iters_to_1.10", "steps_to_1.10", "wall_s_median"]
    print(table(rows, cols))
    if vs:
        print(table(vs, ["task", "seed", "env_steps", "ppo", "best_ours", "best_algo", "ours_lower"]))
    path = write_results(name, {"args": vars(args), "rows": rows, "versus_ppo": vs, "missing": missing, "runs": runs,
                                "wall_s": time.perf_counter() - t0})
    png = path[:-5] + ".png"
    plot(runs, png)
    print(f"wrote {path} and {png}")


if __name__ == "__main__":
    main()
