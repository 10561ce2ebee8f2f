"""Ground truth for the pendulum LMDP: the exact optimum of its discretisation, refined.

:meth:`~nmdp_torch.problems.pendulum_lmdp.PendulumLMDP.discretise` turns the continuous
passive dynamics into a tabular LMDP on an (α, ω) grid with ω step Δω (and α step dt Δω,
so that α' falls on a node). :func:`solve_on_grid` solves it with the foundation's LMDP
solvers — by log-space fixed-point iteration (:func:`nmdp_torch.exact.lmdp.solve_by_iteration`),
because the wide 2-D stencil makes sparse LU fill in badly (53 s against 1.8 s on the
14 130-state grid; both agree to 1e-9). :func:`refine` halves Δω until J* moves by less
than ``target`` (1 %) between consecutive grids; the finest value is the reference the
trainer reports its gap to.

The refinement of the default problem is cached in ``nmdp_torch/assets/pendulum_lmdp_reference.json``
(regenerate: ``python -m nmdp_torch.exact.pendulum_lmdp``); other settings are refined on
first use and cached under ``~/.cache/nmdp_torch``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass

import torch

from ..checkpoint import write_json
from ..formulation import Formulation
from ..problems.pendulum import asset_path
from ..problems.pendulum_lmdp import PendulumLMDP
from ..problems.tabular import TabularProblem
from . import lmdp

REFERENCE_FILE = "pendulum_lmdp_reference.json"
D_OMEGAS = (0.4, 0.2, 0.1, 0.05)      # the refinement sequence (Δω halves)
TARGET = 0.01                          # stop once J* moves by less than this (relative)
PLOT_GRID = (0.2,)                     # Δω of the grid evaluate.py draws v* from


@dataclass
class GridSolution:
    problem: TabularProblem
    solution: lmdp.Solution
    d_omega: float
    seconds: float


def solve_on_grid(problem: PendulumLMDP, formulation: str, gamma: float | None, d_omega: float,
                  tol: float = 1e-10) -> GridSolution:
    """Discretise with ω step ``d_omega`` and solve exactly (Bellman residual ≤ tol · max(1, |v|))."""
    t0 = time.perf_counter()
    tab = problem.discretise(d_omega, formulation)
    sol = lmdp.solve_by_iteration(tab, formulation, gamma, tol=tol)
    return GridSolution(tab, sol, float(tab.extras["d_omega"]), time.perf_counter() - t0)


def refine(problem: PendulumLMDP, formulation: str, gamma: float | None, d_omegas=D_OMEGAS,
           target: float = TARGET, min_grids: int = 3, log=print) -> dict:
    """Solve on successively finer grids (at least ``min_grids``) until J* moves by less than
    ``target`` between consecutive ones."""
    rows, previous = [], None
    for d in d_omegas:
        g = solve_on_grid(problem, formulation, gamma, d)
        J = float(g.solution.objective)
        change = None if previous is None else abs(J - previous) / max(abs(J), 1e-12)
        rows.append({"d_omega": g.d_omega, "grid": list(g.problem.grid_shape), "states": g.problem.n,
                     "nnz": g.problem.nnz, "optimum": J, "relative_change": change,
                     "residual": g.solution.residual, "sweeps": g.solution.iterations, "seconds": g.seconds})
        log(f"  {formulation}: Δω={g.d_omega:.4f} grid {g.problem.grid_shape[0]}×{g.problem.grid_shape[1]} "
            f"({g.problem.n} states) J*={J:.6g}" + ("" if change is None else f" (moved {100 * change:.2f} %)")
            + f" in {g.seconds:.1f} s")
        previous = J
        del g
        if change is not None and change < target and len(rows) >= min_grids:
            break
    last = rows[-1]
    formulation = Formulation.of(formulation, gamma)
    return {"formulation": formulation.name, "gamma": formulation.gamma, "optimum_discretised": last["optimum"],
            "grid": last["grid"], "d_omega": last["d_omega"], "converged": bool(
                last["relative_change"] is not None and last["relative_change"] < target),
            "target": target, "refinement": rows}


# ---------------------------------------------------------------------- the cache
def _key(problem: PendulumLMDP, formulation, gamma: float | None) -> dict:
    formulation = Formulation.of(formulation, gamma)
    return {**problem.settings(), "formulation": formulation.name, "gamma": formulation.gamma}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        (a[k] is None and b[k] is None) or (a[k] is not None and b[k] is not None and
                                           (a[k] == b[k] or (isinstance(a[k], float) and math.isclose(a[k], b[k], rel_tol=1e-12))))
        for k in a)


def _cache_paths() -> list[str]:
    user = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "nmdp_torch", REFERENCE_FILE)
    return [asset_path(REFERENCE_FILE), user]


def _load(path: str) -> list[dict]:
    try:
        with open(path) as f:
            return json.load(f)["entries"]
    except (OSError, ValueError, KeyError):
        return []


def reference(problem: PendulumLMDP, formulation: str, gamma: float | None, *, compute: bool = True) -> dict:
    """The refined discretised optimum for these settings: from the shipped or user cache,
    else computed now (with progress on stderr) and added to the user cache."""
    key = _key(problem, formulation, gamma)
    for path in _cache_paths():
        for entry in _load(path):
            if _same(entry["settings"], key):
                return entry
    if not compute:
        raise KeyError(f"no cached pendulum_lmdp reference for {key}")
    print(f"pendulum_lmdp: no cached ground truth for these settings; refining the discretisation "
          f"({formulation}) ...", file=sys.stderr)
    entry = {"settings": key, **refine(problem, formulation, gamma, log=lambda s: print(s, file=sys.stderr))}
    path = _cache_paths()[1]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_json(path, {"entries": _load(path) + [entry]})
    return entry


def main(argv=None) -> None:
    """Regenerate the shipped reference for the default problem (all three formulations)."""
    ap = argparse.ArgumentParser(description="Refine the pendulum LMDP's discretised ground truth")
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--out", default=asset_path(REFERENCE_FILE))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    problem = PendulumLMDP()
    entries = []
    for name in ("ihd", "fe", "ih"):
        f = Formulation(name, args.gamma)     # γ is kept for ihd only
        entries.append({"settings": _key(problem, f, None), **refine(problem, f, None)})
    write_json(args.out, {"entries": entries})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
