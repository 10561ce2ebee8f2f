#!/usr/bin/env python
"""Seconds per training iteration of each neural trainer on a device (``--device cpu|cuda``).

Each case is a trainer at its default settings on its problem (overrides below); one warm-up
iteration, then ``--iterations`` timed ones (median reported; CUDA synchronised before each
clock read). The device holds the networks, critics and gradients; MuJoCo steps on the CPU
(README, "Devices"). Compare devices only within one machine.

    python benchmarks/device_iteration.py --device cpu  [--cases ...] [--iterations 3]
    python benchmarks/device_iteration.py --device cuda

Writes benchmarks/results/device_iteration_<device>.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import torch  # noqa: E402

from _common import table, write_results  # noqa: E402

#: name -> train.py overrides (defaults otherwise)
CASES = {
    "fh_pendulum_rbf_nmdp_reinforce": ["problem=pendulum", "algo=nmdp_reinforce"],
    "fh_cartpole_mlp_nmdp_reinforce": ["problem=cartpole", "algo=nmdp_reinforce"],
    "fh_cartpole_mlp_gauss_newton": ["problem=cartpole", "algo=gauss_newton"],
    "ppo_cartpole": ["problem=cartpole", "algo=ppo"],
    "candidates_pendulum_lmdp_ihd": ["problem=pendulum_lmdp", "formulation=ihd"],
}


def compose(*overrides: str):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from nmdp_torch import config
    config.register()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        return hydra_compose("train", overrides=["progress=false", *overrides])


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_case(name: str, device: str, iterations: int) -> dict:
    from nmdp_torch.seeding import seed_everything
    from nmdp_torch.trainers import build_trainer

    cfg = compose(*CASES[name], f"device={device}")
    seed_everything(int(cfg.seed))
    with tempfile.TemporaryDirectory() as d:
        trainer = build_trainer(cfg, d)
        times = []
        for it in range(iterations + 1):
            sync(trainer.device)
            t0 = time.perf_counter()
            trainer.train_step(it)
            sync(trainer.device)
            if it:                       # the first iteration warms up (allocations, CUDA kernels)
                times.append(time.perf_counter() - t0)
            trainer.iteration = it + 1
    return {"case": name, "device": str(trainer.device), "iterations_timed": iterations,
            "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "overrides": " ".join(CASES[name])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for name in args.cases:
        rows.append(time_case(name, args.device, args.iterations))
        print(f"{name}: {rows[-1]['median_s']:.3f} s per iteration", flush=True)
    print(table(rows, ["case", "device", "median_s", "min_s", "max_s"]))
    gpu = torch.cuda.get_device_name() if torch.device(args.device).type == "cuda" else None
    path = write_results(f"device_iteration_{args.device.replace(':', '')}",
                         {"device": args.device, "gpu": gpu, "threads": args.threads, "rows": rows,
                          "note": None if gpu else "CPU run; no GPU was available to this project, "
                                                   "so --device cuda has not been run on hardware"})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
