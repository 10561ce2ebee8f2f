#!/usr/bin/env python
"""Exact LMDP solvers from 10⁴ to 10⁷ states: the current solver beside the one before
the self-checking rewrite (``benchmarks/legacy``, commit bcd1838), in one run.

    python benchmarks/tabular.py                       # 10⁴ … 10⁶ states, old solver up to 10⁵
    python benchmarks/tabular.py --sizes 1e4 1e5 1e6 1e7 --old-max 1e6
    python benchmarks/tabular.py --quick               # 10⁴ only (a smoke test)
    python benchmarks/tabular.py --train-max 1e5       # also the critic=exact trainer up to 10⁵
    python benchmarks/tabular.py --sizes 1e6 --families open --formulations fe --old-max 0 \
        --train-max 1e6 --train-gap 0.01 --name tabular_train_1e6   # the trainer at 10⁶, to a 1 % gap

Problems, each at every size and formulation (FE, IHD with γ = 0.95, IH):
open grids and four-room grids (goal bottom-right, step cost 1, passive random walk over
stay + 4 neighbours) and random graphs (self-loop, ring edge and 4 random successors per
state: an expander, where multigrid-style methods behave differently from grids).

Each solve runs in a fresh process, so the peak memory reported (resident set size) is that
solve's: problem construction included. The Bellman residual is recomputed here on the v
each solver returns, relative to max|v|. Prints a table, writes benchmarks/results/NAME.json
after every row.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks._common import table, write_results  # noqa: E402

GAMMA = 0.95
FAMILIES = ("open", "rooms", "random")


def build(family: str, states: int, form: str):
    from nmdp_torch.problems.gridworld import grid_world
    from nmdp_torch.problems.random_graph import random_graph
    if family == "random":
        return random_graph(states, 4, seed=0, formulation=form)
    side = int(round(math.sqrt(states)))
    return grid_world(side, side, layout="open" if family == "open" else "rooms", formulation=form)


def one(spec: dict) -> dict:
    """Run one solve in this process (called in a child) and return its row."""
    import torch
    torch.set_num_threads(1)
    from nmdp_torch.exact import lmdp
    t = time.perf_counter()
    p = build(spec["family"], spec["states"], spec["form"]).validate(spec["form"], GAMMA)
    build_s = time.perf_counter() - t
    if spec["solver"] == "old":
        sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
        from legacy import lmdp as solver
    else:
        solver = lmdp
        if spec.get("no_march"):     # the full sweeps alone, for the update counts beside the march
            from nmdp_torch.exact import sweeping
            sweeping.MARCH_MIN_DEPTH = 10 ** 18
    t = time.perf_counter()
    error = None
    try:
        sol = solver.solve(p, spec["form"], GAMMA)
    except Exception as e:   # an old-solver failure is a result, not a crash
        sol, error = None, f"{type(e).__name__}: {e}"[:200]
    solve_s = time.perf_counter() - t
    row = {**spec, "n": p.n, "build_s": build_s, "solve_s": solve_s,
           "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20}
    if sol is None:
        return {**row, "error": error}
    v = sol.v
    finite = bool(torch.isfinite(v).all())
    res = lmdp.bellman_residual(p, v, spec["form"], GAMMA, sol.rho).abs().max().item() if finite else math.inf
    # sweeps: sweeps' worth of state updates (a march's partial sweeps counted by updates / n)
    row.update(method=sol.method, sweeps=sol.iterations, optimum=sol.objective, reported_residual=sol.residual,
               relative_residual=res / max(1.0, float(v.abs().max())) if finite else math.inf)
    if spec.get("train"):
        row.update(train_exact(spec))
    return row


def train_exact(spec: dict) -> dict:
    """The critic=exact trainer from f = 0 to the relative gap ``spec["train_gap"]`` (default
    1e-6; grids only). Records its wall time, iterations, final gap and how many policy
    evaluations it solved (the rest came from its cache)."""
    import tempfile

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer
    config.register()
    GlobalHydra.instance().clear()
    side = int(round(math.sqrt(spec["states"])))
    layout = "open" if spec["family"] == "open" else "rooms"
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        cfg = compose("train", overrides=[f"problem.height={side}", f"problem.width={side}",
                                          f"problem.layout={layout}", f"formulation={spec['form']}",
                                          f"formulation.gamma={GAMMA}", "critic=exact",
                                          f"algo.iterations={spec.get('train_iterations', 100)}",
                                          f"algo.target_gap={spec.get('train_gap', 1e-6)}", "progress=false",
                                          "checkpoint_every=100000"])
    from nmdp_torch.trainers.base import Callback
    history: list[dict] = []

    class Record(Callback):
        """Each iteration's exact J, gap, step and time, written as it goes (a run stopped
        early still leaves its progress in benchmarks/results/NAME_history.json)."""

        def on_step_end(self, trainer, iteration, metrics):
            history.append({"iteration": iteration, "objective": metrics.get("objective"),
                            "relative_gap": metrics.get("relative_gap"), "step_size": metrics.get("step_size"),
                            "wall_time_s": time.perf_counter() - t, "evaluations_solved": trainer.evaluations.solves})
            print(json.dumps(history[-1]), file=sys.stderr, flush=True)
            if spec.get("train_history"):
                write_results(spec["train_history"], {"spec": spec, "history": history})

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        trainer = build_trainer(cfg, d)
        setup_s = time.perf_counter() - t       # problem and J* (the trainer solves it itself)
        m = trainer.fit(Record())
        return {"train_s": time.perf_counter() - t, "train_setup_s": setup_s, "train_iterations": m["iterations"],
                "train_history": history,
                "train_gap": m["relative_gap"], "train_objective": m["objective"], "train_optimum": m["optimum"],
                "train_target_gap": spec.get("train_gap", 1e-6),
                "train_evaluations_solved": trainer.evaluations.solves}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e5, 1e6])
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--formulations", nargs="+", default=["fe", "ihd", "ih"])
    ap.add_argument("--old-max", type=float, default=1e5, help="run the old solver up to this many states")
    ap.add_argument("--train-max", type=float, default=0, help="run the critic=exact trainer up to this many states")
    ap.add_argument("--train-gap", type=float, default=1e-6, help="the trainer's target relative gap")
    ap.add_argument("--train-iterations", type=int, default=100, help="the trainer's iteration budget")
    ap.add_argument("--timeout", type=float, default=3600, help="seconds per solve")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-march", action="store_true", help="the new solver without marching (full sweeps only)")
    ap.add_argument("--name", default="tabular", help="results file benchmarks/results/NAME.json")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(one(json.loads(args.one)), default=float))
        return
    if args.quick:
        args.sizes, args.families = [1e4], ["open", "random"]
    rows = []
    cols = ["family", "states", "form", "solver", "solve_s", "peak_rss_gb", "relative_residual", "method", "sweeps",
            "optimum"]
    if args.train_max:
        cols += ["train_s", "train_iterations", "train_gap", "train_evaluations_solved"]
    for states in [int(s) for s in args.sizes]:
        for family in args.families:
            for form in args.formulations:
                for solver in ("new", "old"):
                    if solver == "old" and states > args.old_max:
                        continue
                    spec = {"family": family, "states": states, "form": form, "solver": solver,
                            "no_march": args.no_march,
                            "train": solver == "new" and family != "random" and states <= args.train_max}
                    if spec["train"]:
                        spec.update(train_gap=args.train_gap, train_iterations=args.train_iterations,
                                    train_history=f"{args.name}_history")
                    t = time.perf_counter()
                    try:
                        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--one", json.dumps(spec)],
                                             capture_output=True, text=True, timeout=args.timeout)
                        row = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else \
                            {**spec, "error": out.stderr.strip().splitlines()[-1][:200] if out.stderr else "failed"}
                    except subprocess.TimeoutExpired:
                        row = {**spec, "error": f"timed out after {args.timeout:.0f} s"}
                    row["wall_s"] = time.perf_counter() - t
                    rows.append(row)
                    print(table([row], cols + (["error"] if "error" in row else [])), flush=True)
                    write_results(args.name, {"gamma": GAMMA, "rows": rows, "complete": False})
    print("\n" + table(rows, cols))
    print("wrote", write_results(args.name, {"gamma": GAMMA, "rows": rows, "complete": True}))


if __name__ == "__main__":
    main()
