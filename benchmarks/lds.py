#!/usr/bin/env python
"""Linear dynamical systems: exact cost + gradient at scale, L-BFGS convergence, masked gaps.

    python benchmarks/lds.py            # the full run (about 20 minutes on 2 shared cores)
    python benchmarks/lds.py --quick    # smoke run (n = 10, 50; a few seconds)

Tables (printed, and written to benchmarks/results/lds.json):

1. scale: the ring (problem=lds_ring defaults: strongly coupled a = 1, c = 0.5; every other
   agent actuated; each actuator sees its two neighbours), T = 50, masked time-varying gains,
   n = 10, 50, 200, 1000: time per exact cost + gradient (sparse and dense backends, same
   process), L-BFGS iterations to converge, the masked cost and its gap to the centralised
   Riccati cost (a lower bound).
2. gap: the same strongly coupled ring at n = 50 under masks of growing radius, and a fully
   actuated ring whose optimal gains are already nearly banded.
3. sampled: algo=analytic against algo=nmdp_reinforce_lds on the paper's scalar example.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

from nmdp_torch import config  # noqa: E402
from nmdp_torch.exact.lds import ExactLDS  # noqa: E402
from nmdp_torch.trainers import build_trainer  # noqa: E402

TOLERANCE_CHANGE = 1e-10      # benchmark stopping rule: J changes < 1e-10 relative, 3 iterations running


def make_trainer(*overrides: str):
    config.register()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        # one checkpoint at the end only: the gains of a large ring take a while to write
        cfg = compose(config_name="train", overrides=["progress=false", "checkpoint_every=1000000", *overrides])
    return build_trainer(cfg, tempfile.mkdtemp(prefix="lds-bench-"))


def time_cost_and_grad(exact: ExactLDS, values: torch.Tensor, reps: int) -> float:
    exact.cost_and_grad(values)                                  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        exact.cost_and_grad(values)
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def run_lbfgs(trainer, max_iterations: int, label: str) -> dict:
    """Train the analytic trainer (it stops once L-BFGS converges, or after ``max_iterations``);
    record J per iteration and the time to the last one."""
    costs, t0, last = [], time.perf_counter(), [0.0]

    def record(trainer, iteration, scalars):
        costs.append(scalars["cost"])
        last[0] = time.perf_counter() - t0
        if (iteration - 1) % 50 == 0:
            print(f"  [{label}] iteration {iteration}: J = {scalars['cost']:.10g}, |g|max = {scalars['grad_max']:.2e}, "
                  f"{last[0]:.0f}s", file=sys.stderr, flush=True)
        return iteration >= max_iterations
    trainer.fit(callbacks=record)
    final = costs[-1]
    return {"iterations": len(costs), "converged": trainer.converged, "stop_reason": trainer.stop_reason,
            "function_evals": trainer.function_evals, "objective": final,
            "iterations_to_1e-4": first_within(costs, final, 1e-4),
            "iterations_to_1e-6": first_within(costs, final, 1e-6),
            "wall_time_s": last[0], "costs": costs}


def scale_table(sizes, horizon, max_iterations, dense_up_to, reps) -> list[dict]:
    rows = []
    for n in sizes:
        trainer = make_trainer("problem=lds_ring", f"problem.n={n}", f"problem.horizon={horizon}",
                               "policy.riccati_init=true", f"algo.tolerance_change={TOLERANCE_CHANGE}",
                               f"algo.iterations={max_iterations}")
        values = trainer.policy.values.detach().clone()
        row = {"n": n, "p": trainer.problem.p, "horizon": horizon, "parameters": values.numel(),
               "backend": trainer.exact.backend, "F_density": trainer.exact.F_density}
        sparse = ExactLDS(trainer.problem, trainer.policy.pattern, "sparse")
        row["sparse_s"] = time_cost_and_grad(sparse, values, reps)
        if n <= dense_up_to:
            dense = ExactLDS(trainer.problem, trainer.policy.pattern, "dense")
            row["dense_s"] = time_cost_and_grad(dense, values, 1 if n >= 1000 else reps)
        row["initial_cost"] = float(trainer.exact.cost(values))
        res = run_lbfgs(trainer, max_iterations, f"n={n}")
        res.pop("costs")
        row.update(res)
        row["riccati_lower_bound"] = trainer.riccati.cost
        row["gap_to_riccati"] = (row["objective"] - trainer.riccati.cost) / trainer.riccati.cost
        rows.append(row)
        print(f"n={n}: {json.dumps({k: v for k, v in row.items() if not isinstance(v, float) or math.isfinite(v)})}",
              file=sys.stderr, flush=True)
    return rows


def gap_table(n, horizon, max_iterations) -> list[dict]:
    cases = [("strong, under-actuated", ["problem.mask_radius=0"]),
             ("strong, under-actuated", ["problem.mask_radius=1"]),
             ("strong, under-actuated", ["problem.mask_radius=2"]),
             ("strong, under-actuated", ["problem.mask_radius=3"]),
             ("strong, under-actuated", ["policy.masked=false"]),
             ("fully actuated (c = 0.4)", ["problem.actuated_every=1", "problem.neighbour_coupling=0.4",
                                           "problem.mask_radius=1"])]
    rows = []
    for system, extra in cases:
        trainer = make_trainer("problem=lds_ring", f"problem.n={n}", f"problem.horizon={horizon}", *extra,
                               "policy.riccati_init=true", f"algo.tolerance_change={TOLERANCE_CHANGE}",
                               f"algo.iterations={max_iterations}")
        res = run_lbfgs(trainer, max_iterations, f"gap {system} {' '.join(extra)}")
        masked = not trainer.policy.pattern.is_full
        radius = trainer.cfg.problem.mask_radius if masked else None
        rows.append({"system": system, "mask_radius": radius, "p": trainer.problem.p, "objective": res["objective"],
                     "riccati": trainer.riccati.cost,
                     "gap_to_riccati": (res["objective"] - trainer.riccati.cost) / trainer.riccati.cost,
                     "iterations": res["iterations"], "converged": res["converged"]})
    return rows


def first_within(costs: list[float], target: float, eps: float) -> int | None:
    return next((i + 1 for i, c in enumerate(costs) if c <= target + eps * abs(target)), None)


def sampled_table(sampled_iterations) -> dict:
    analytic = make_trainer("problem=lds")
    res = run_lbfgs(analytic, 500, "scalar analytic")
    optimum = res["objective"]
    sampled = make_trainer("problem=lds", "algo=nmdp_reinforce_lds", f"algo.iterations={sampled_iterations}")
    costs, t0, last = [], time.perf_counter(), [0.0]

    def record(trainer, iteration, scalars):
        costs.append(scalars["cost"])
        last[0] = time.perf_counter() - t0
    sampled.fit(callbacks=record)
    tail = costs[-20:]
    return {"optimum": optimum, "analytic_iterations": res["iterations"],
            "analytic_function_evals": res["function_evals"], "analytic_wall_time_s": res["wall_time_s"],
            "analytic_iterations_to_1e-2": first_within(res["costs"], optimum, 1e-2),
            "analytic_iterations_to_1e-3": first_within(res["costs"], optimum, 1e-3),
            "sampled_iterations": sampled_iterations,
            "sampled_rollouts_per_iteration": int(sampled.cfg.algo.num_rollouts),
            "sampled_wall_time_s": last[0],
            "sampled_iterations_to_1e-2": first_within(costs, optimum, 1e-2),
            "sampled_iterations_to_1e-3": first_within(costs, optimum, 1e-3),
            "sampled_final_gap_mean_last20": (sum(tail) / len(tail) - optimum) / optimum}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smoke run: small sizes, few iterations")
    parser.add_argument("--out", help="where to write the JSON (default benchmarks/results/lds.json, "
                                      "lds_quick.json with --quick)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.quick:
        horizon, gap_n = 20, 10
        scale = scale_table([10, 50], horizon=horizon, max_iterations=30, dense_up_to=50, reps=2)
        gap = gap_table(gap_n, horizon=horizon, max_iterations=30)
        sampled = sampled_table(20)
    else:
        horizon, gap_n = 50, 50
        scale = scale_table([10, 50, 200, 1000], horizon=horizon, max_iterations=1500, dense_up_to=1000, reps=3)
        gap = gap_table(gap_n, horizon=horizon, max_iterations=1500)
        sampled = sampled_table(300)
    results = {"quick": args.quick, "threads": 1, "torch": torch.__version__, "scale": scale, "gap": gap,
               "sampled_vs_analytic": sampled, "tolerance_change": TOLERANCE_CHANGE}

    print(f"\n1. ring, masked (radius 1), T = {horizon}, time-varying gains, warm start = truncated Riccati gains")
    print(f"{'n':>5} {'p':>4} {'params':>7} {'sparse s':>9} {'dense s':>9} {'ratio':>6} {'iters':>6} "
          f"{'it→1e-6':>8} {'L-BFGS s':>9} {'J masked':>13} {'J Riccati':>13} {'gap':>8}")
    for r in scale:
        dense = r.get("dense_s")
        dense_s = f"{dense:.4f}" if dense else "-"
        ratio = f"{dense / r['sparse_s']:.1f}" if dense else "-"
        print(f"{r['n']:>5} {r['p']:>4} {r['parameters']:>7} {r['sparse_s']:>9.4f} {dense_s:>9} {ratio:>6} "
              f"{r['iterations']:>6} {r['iterations_to_1e-6']:>8} {r['wall_time_s']:>9.1f} {r['objective']:>13.6f} "
              f"{r['riccati_lower_bound']:>13.6f} {r['gap_to_riccati']:>8.2%}")
    print(f"\n2. gap to centralised Riccati, ring n = {gap_n}, T = {horizon}, warm start = truncated Riccati gains")
    print(f"{'system':>26} {'radius':>7} {'p':>4} {'J':>13} {'J Riccati':>13} {'gap':>8} {'iters':>6}")
    for r in gap:
        radius = "all" if r["mask_radius"] is None else r["mask_radius"]
        print(f"{r['system']:>26} {radius:>7} {r['p']:>4} {r['objective']:>13.6f} {r['riccati']:>13.6f} "
              f"{r['gap_to_riccati']:>8.2%} {r['iterations']:>6}")
    s = sampled
    print("\n3. scalar example (problem=lds): analytic L-BFGS vs sampled NMDP-REINFORCE")
    print(f"  optimum J* = {s['optimum']:.8f}; analytic: within 1% after {s['analytic_iterations_to_1e-2']} "
          f"iterations, within 0.1% after {s['analytic_iterations_to_1e-3']}, converged after "
          f"{s['analytic_iterations']} ({s['analytic_function_evals']} cost evaluations, {s['analytic_wall_time_s']:.2f}s)")
    print(f"  sampled ({s['sampled_rollouts_per_iteration']} rollouts/iteration, Adam): within 1% after "
          f"{s['sampled_iterations_to_1e-2']} iterations, within 0.1% after {s['sampled_iterations_to_1e-3']}; "
          f"mean gap over the last 20 of {s['sampled_iterations']}: {s['sampled_final_gap_mean_last20']:.3%} "
          f"({s['sampled_wall_time_s']:.1f}s)")
    out = args.out or os.path.join(ROOT, "benchmarks", "results", "lds_quick.json" if args.quick else "lds.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump(results, f, indent=2)
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
