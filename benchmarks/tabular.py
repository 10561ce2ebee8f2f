#!/usr/bin/env python
"""Exact solvers and the exact-critic trainer on grid worlds from 10² to 10⁶ states.

    python benchmarks/tabular.py                 # sides 10 32 100 316 1000, trainer up to 316
    python benchmarks/tabular.py --quick         # sides 10 32

For each open grid world (goal bottom-right, step cost 1, γ = 0.95) and each formulation:
the exact solver's wall time (``nmdp_torch.exact.lmdp.solve``: z-space solve or
eigenvector, then log-space Newton until the Bellman residual is at rounding level), and
the ``critic=exact`` trainer's wall time and iterations from f = 0 to relative_gap ≤ 1e-6.
Prints a table and writes benchmarks/results/tabular.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from benchmarks._common import table, write_results  # noqa: E402
from nmdp_torch.exact import lmdp  # noqa: E402
from nmdp_torch.problems.gridworld import grid_world  # noqa: E402

GAMMA = 0.95


def train_exact(side: int, form: str) -> dict:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer
    config.register()
    GlobalHydra.instance().clear()
    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=conf, version_base=None):
        cfg = compose("train", overrides=[f"problem.height={side}", f"problem.width={side}", f"formulation={form}",
                                          f"formulation.gamma={GAMMA}", "critic=exact", "algo.iterations=100",
                                          "algo.target_gap=1e-6", "progress=false", "checkpoint_every=100000"])
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        m = build_trainer(cfg, d).fit()
        return {"train_s": time.perf_counter() - t, "train_iterations": m["iterations"],
                "train_gap": m["relative_gap"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sides", type=int, nargs="+", default=[10, 32, 100, 316, 1000])
    ap.add_argument("--max-train-side", type=int, default=316)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--formulations", nargs="+", default=["fe", "ihd", "ih"])
    ap.add_argument("--name", default="tabular", help="results file benchmarks/results/NAME.json")
    args = ap.parse_args()
    if args.quick:
        args.sides, args.max_train_side = [10, 32], 32
    torch.set_num_threads(1)
    rows = []
    for side in args.sides:
        for form in args.formulations:
            t = time.perf_counter()
            p = grid_world(side, side, formulation=form).validate(form, GAMMA)
            build = time.perf_counter() - t
            t = time.perf_counter()
            sol = lmdp.solve(p, form, GAMMA)
            row = {"states": p.n, "formulation": form, "build_s": build, "solve_s": time.perf_counter() - t,
                   "method": sol.method, "newton_steps": sol.iterations, "residual": sol.residual,
                   "optimum": sol.objective}
            if side <= args.max_train_side:
                row.update(train_exact(side, form))
            rows.append(row)
            print(table([row], list(row)), flush=True)
            write_results(args.name, {"gamma": GAMMA, "rows": rows, "complete": False})  # keep what is done
    cols = ["states", "formulation", "solve_s", "method", "newton_steps", "residual", "train_s",
            "train_iterations", "train_gap"]
    print("\n" + table(rows, cols))
    print("wrote", write_results(args.name, {"gamma": GAMMA, "rows": rows, "complete": True}))


if __name__ == "__main__":
    main()
