"""Noise recovery on any MJCF models: accuracy of ε recovered from the states alone, and its cost
against the rollouts that produced the states (README "Any MuJoCo model").

    python benchmarks/recovery.py                                  # the shipped models
    python benchmarks/recovery.py path/to/dm_control/suite/*.xml   # anyone's models
        [--rollouts 100] [--horizon 150] [--sigma 0.5] [--seeds 0 1 2 3] [--name recovery]

Per model and seed: 100 rollouts of a random smooth policy (u_c = squash(3 sin(x) W)), then
``MuJoCoNMDP.recover_noise``; a model the problem layer refuses is listed with its one-line reason.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks._common import table, write_results  # noqa: E402
from nmdp_torch.errors import UserError  # noqa: E402
from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf, shipped_models  # noqa: E402

D = torch.float64


def measure(model: str, seed: int, rollouts: int, horizon: int, sigma: float) -> dict:
    name = os.path.splitext(os.path.basename(model))[0]
    try:
        p = MuJoCoNMDP(load_mjcf(model), lambda q, v, u: (q ** 2).sum(-1), horizon=horizon, sigma=sigma)
    except UserError as e:
        return {"model": name, "seed": seed, "refused": str(e)}
    g = torch.Generator().manual_seed(seed)
    W = torch.randn(p.n, p.m, generator=g, dtype=D)
    noise = p.sample_noise(g, rollouts)
    t0 = time.perf_counter()
    traj = p.rollout(lambda s, t: p.squash(3 * torch.sin(s) @ W), noise)
    t1 = time.perf_counter()
    eps = p.recover_noise(traj)
    t2 = time.perf_counter()
    return {"model": name, "seed": seed, "nv": p.nv, "m": p.m,
            "integrator": ["Euler", "RK4", "implicit", "implicitfast"][int(p.model.opt.integrator)],
            "path": "inverse dynamics" if p.exact_inverse else "verified replay",
            "eps_error": float((eps - noise).abs().max()), "rollout_s": t1 - t0, "recover_s": t2 - t1,
            "ratio": (t2 - t1) / (t1 - t0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", help="MJCF paths or shipped model names (default: the shipped ones)")
    ap.add_argument("--rollouts", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=150)
    ap.add_argument("--sigma", type=float, default=0.5)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--name", default="recovery")
    args = ap.parse_args()
    torch.set_num_threads(1)
    models = args.models or shipped_models()
    rows = []
    for model in models:
        for seed in args.seeds:
            row = measure(model, seed, args.rollouts, args.horizon, args.sigma)
            rows.append(row)
            if "refused" in row:
                print(f"{row['model']}: refused: {row['refused']}", flush=True)
                break
            print(f"{row['model']} seed {seed}: ε error {row['eps_error']:.2e}, recovery "
                  f"{row['recover_s']:.2f} s, rollouts {row['rollout_s']:.2f} s", flush=True)
    done = [r for r in rows if "refused" not in r]
    print(table(done, ["model", "seed", "nv", "m", "integrator", "path", "eps_error", "rollout_s", "recover_s", "ratio"]))
    print("written", write_results(args.name, {"args": vars(args), "rows": rows}))


if __name__ == "__main__":
    main()
