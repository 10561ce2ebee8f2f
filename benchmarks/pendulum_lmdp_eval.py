#!/usr/bin/env python
"""Re-evaluate a pendulum_lmdp checkpoint's continuous policy with other sample sizes.

    python benchmarks/pendulum_lmdp_eval.py CHECKPOINT [--schemes cells random] [--candidates 64 256 1024]
                                                       [--rollouts 256] [--seed 0]

For each evaluation scheme and number of candidates, the Monte Carlo J of Π_θ ∝ P0 exp(−f_θ)
on MuJoCo (:func:`nmdp_torch.trainers.candidates.monte_carlo_objective`: ``cells`` follows the
cell-wise tilt exactly and charges its exact KL; ``random`` resamples P0 draws and charges the
Gauss–Hermite KL), on the random stream ``seeding.generator(seed, "eval")``. Shows whether an
evaluation is biased (J should not move with the candidates) and how much the estimate moves
between samples. Prints a table and writes benchmarks/results/pendulum_lmdp_eval.json.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from benchmarks._common import table, write_results  # noqa: E402
from nmdp_torch.checkpoint import load_checkpoint  # noqa: E402
from nmdp_torch.seeding import generator  # noqa: E402
from nmdp_torch.trainers import build_trainer  # noqa: E402
from nmdp_torch.trainers.candidates import monte_carlo_objective  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--schemes", nargs="+", default=["cells", "random"], choices=["cells", "random"])
    ap.add_argument("--candidates", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--rollouts", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ckpt = load_checkpoint(args.checkpoint)
    trainer = build_trainer(OmegaConf.create(ckpt["config"]), tempfile.mkdtemp())
    trainer.restore(ckpt)
    rows = []
    for scheme, M in [(s, M) for s in args.schemes for M in args.candidates]:
        t0 = time.perf_counter()
        r = monte_carlo_objective(trainer.problem, trainer.policy, trainer.formulation, None,
                                  args.rollouts, M, 32, generator(args.seed, "eval"), scheme=scheme)
        rows.append({"formulation": trainer.formulation.name, "scheme": scheme, "candidates": M,
                     "rollouts": args.rollouts, "seconds": time.perf_counter() - t0,
                     "objective": r["objective"], "stderr": r["stderr"], "optimum_discretised": trainer.optimum,
                     "relative_gap": r["objective"] / trainer.optimum - 1})
        print(table(rows[-1:], list(rows[-1])), flush=True)
    print(table(rows, list(rows[0])))
    print("wrote", write_results("pendulum_lmdp_eval", {"checkpoint": os.path.abspath(args.checkpoint),
                                                         "iteration": trainer.iteration, "rows": rows}))


if __name__ == "__main__":
    main()
