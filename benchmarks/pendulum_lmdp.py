#!/usr/bin/env python
"""Theorem 8 on the MuJoCo pendulum LMDP: learning curves against the discretised optimum,
and the candidate step's throughput against raw batched MuJoCo.

    python benchmarks/pendulum_lmdp.py                   # 3 formulations × 2 schemes × M ∈ {4, 16}
    python benchmarks/pendulum_lmdp.py --quick           # IHD only, gauss_hermite M=16, few iterations
    python benchmarks/pendulum_lmdp.py --throughput-only
    python benchmarks/pendulum_lmdp.py --formulations fe --part fe ...; --merge fe ihd ih   # in parallel

Learning curves: ``train.py problem=pendulum_lmdp`` (default config) for each formulation,
candidate scheme (random, gauss_hermite) and number of candidates M, one seed; the rollouts'
own objective estimate per iteration and, at the end, the Monte Carlo J of the final policy on
MuJoCo (``metrics.json``), with the refined discretised optimum J* drawn as the limit.

Throughput, in one run: transitions per second of the candidate step (B states × M
candidates through one batched MuJoCo step, f_θ on all of them, softmax, one draw per state;
``cells`` adds the redraw inside the chosen cell, one more MuJoCo step of the B states)
against raw batched MuJoCo stepping of the same B·M states with fixed torques (the ratio is
what the policy-in-the-loop costs). Prints tables, writes benchmarks/results/pendulum_lmdp.json
and pendulum_lmdp.png.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks._common import RESULTS, table, write_results  # noqa: E402


def train(formulation: str, scheme: str, M: int, iterations: int, seed: int, extra=()) -> dict:
    import tempfile

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer
    config.register()
    GlobalHydra.instance().clear()
    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=conf, version_base=None):
        cfg = compose("train", overrides=["problem=pendulum_lmdp", f"formulation={formulation}",
                                          f"algo.candidate_scheme={scheme}", f"algo.candidates={M}",
                                          f"algo.iterations={iterations}", f"seed={seed}", "progress=false",
                                          *extra])
    trainer = build_trainer(cfg, tempfile.mkdtemp(prefix="pendulum_lmdp_bench_"))
    curve = []
    t0 = time.perf_counter()

    def logged(trainer, iteration, s):
        curve.append({"iteration": iteration, "objective": s["objective"], "kl_per_step": s["kl_per_step"],
                      "seconds": time.perf_counter() - t0})
    m = trainer.fit(callbacks=logged)
    return {"formulation": formulation, "scheme": scheme, "M": M, "seed": seed, "iterations": m["iterations"],
            "objective": m["objective"], "objective_stderr": m["objective_stderr"],
            "optimum_discretised": m["optimum_discretised"], "relative_gap": m["relative_gap"],
            "env_steps": m["env_steps"], "wall_time_s": m["wall_time_s"], "curve": curve,
            **({"exit_fraction": m["evaluation"]["exit_fraction"]} if formulation == "fe" else {})}


def throughput(B: int, M: int, repeats: int) -> dict:
    from nmdp_torch.policies import build_continuous_policy
    from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP
    from omegaconf import OmegaConf
    problem = PendulumLMDP()
    policy = build_continuous_policy(OmegaConf.create({"name": "mlp", "hidden": [64, 64], "activation": "tanh"}),
                                     problem)
    gen = torch.Generator().manual_seed(0)
    x = torch.stack([torch.rand(B, generator=gen, dtype=torch.float64) * 6 - 3,
                     torch.randn(B, generator=gen, dtype=torch.float64) * 2], -1)
    sim = problem.sim
    n = B * M
    state = sim.new_state(n)
    state[:, sim.iq] = np.repeat(x[:, 0].numpy(), M)
    state[:, sim.iv] = np.repeat(x[:, 1].numpy(), M)
    ctrl = np.random.default_rng(0).normal(size=(n, 1, 1))
    out = np.empty((n, 1, sim.nstate))
    steps = 20

    def raw():
        for _ in range(steps):
            sim.step_inplace(state, ctrl, out)

    def candidate_step(scheme):
        def run():
            y = x
            with torch.no_grad():
                for _ in range(steps):
                    succ = problem.candidates(y, scheme, M, gen)
                    lp = policy.log_prob(succ)
                    y = problem.next_states(y, succ, succ.sample(lp, gen), scheme, M, gen)
        return run

    def best(fn):
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return min(ts), statistics.median(ts)

    r_raw = best(raw)
    r_rand = best(candidate_step("random"))
    r_gh = best(candidate_step("gauss_hermite"))
    r_cells = best(candidate_step("cells"))
    sps = lambda t: steps * n / t
    return {"B": B, "M": M, "raw_mujoco_steps_per_s": sps(r_raw[0]),
            "candidate_random_steps_per_s": sps(r_rand[0]), "candidate_gh_steps_per_s": sps(r_gh[0]),
            "candidate_cells_steps_per_s": sps(r_cells[0]),
            "ratio_random": r_raw[0] / r_rand[0], "ratio_gauss_hermite": r_raw[0] / r_gh[0],
            "ratio_cells": r_raw[0] / r_cells[0]}


def plot(runs: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    forms = [f for f in ("ihd", "fe", "ih") if any(r["formulation"] == f for r in runs)]
    fig, axes = plt.subplots(1, len(forms), figsize=(5.5 * len(forms), 4.2), squeeze=False)
    for ax, f in zip(axes[0], forms):
        rs = [r for r in runs if r["formulation"] == f]
        for r in rs:
            it = [c["iteration"] for c in r["curve"]]
            ob = [c["objective"] for c in r["curve"]]
            line, = ax.plot(it, ob, lw=1.2, ls="-" if r["scheme"] == "gauss_hermite" else "--",
                            label=f"{r['scheme']} M={r['M']} (final MC {r['objective']:.4g})")
            ax.errorbar([it[-1] + 1], [r["objective"]], yerr=[2 * r["objective_stderr"]], fmt="o",
                        color=line.get_color(), ms=4)
        ax.axhline(rs[0]["optimum_discretised"], color="k", lw=1, label="discretised J*")
        ax.axhline(1.05 * rs[0]["optimum_discretised"], color="k", lw=0.8, ls=":", label="1.05 J*")
        lo = rs[0]["optimum_discretised"]
        ax.set_ylim(0.9 * lo if lo > 0 else None, max(max(c["objective"] for c in r["curve"]) for r in rs) * 1.05)
        ax.set(xlabel="iteration", ylabel="J (rollout estimate; dots: final Monte Carlo ± 2 se)",
               title=f"pendulum_lmdp, {f}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--formulations", nargs="+", default=["ihd", "fe", "ih"])
    ap.add_argument("--schemes", nargs="+", default=["random", "gauss_hermite"])
    ap.add_argument("--M", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--iterations", type=int, default=None, help="default: the config's algo.iterations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--throughput-only", action="store_true")
    ap.add_argument("--override", nargs="*", default=[], help="extra train.py overrides, e.g. algo.num_trajectories=32")
    ap.add_argument("--part", default=None, help="write results/pendulum_lmdp_PART.json only (run parts in parallel)")
    ap.add_argument("--merge", nargs="+", default=None, help="merge these parts into pendulum_lmdp.json/.png")
    args = ap.parse_args()
    if args.merge:
        import json
        parts = [json.load(open(os.path.join(RESULTS, f"pendulum_lmdp_{p}.json"))) for p in args.merge]
        runs = [r for p in parts for r in p["runs"]]
        tput = next((p["throughput"] for p in parts if p.get("throughput")), [])
        if tput:
            print(table(tput, list(tput[0])))
        print(table(runs, RUN_COLUMNS))
        plot(runs, os.path.join(RESULTS, "pendulum_lmdp.png"))
        print("wrote", write_results("pendulum_lmdp", {"throughput": tput, "runs": runs, "overrides": next((p.get("overrides") for p in parts if p["runs"]), [])}))
        return
    torch.set_num_threads(1)
    if args.quick:
        args.formulations, args.schemes, args.M, args.iterations = ["ihd"], ["gauss_hermite"], [16], 10
    tput = [] if args.part and args.part != "throughput" else [throughput(B, M, 5) for B, M in ((64, 16), (256, 16), (64, 64))]
    if tput:
        print(table(tput, list(tput[0])))
    runs = []
    if not args.throughput_only:
        from nmdp_torch.logger import eta_text
        n_runs, t0 = len(args.formulations) * len(args.schemes) * len(args.M), time.perf_counter()
        for f in args.formulations:
            for scheme in args.schemes:
                for M in args.M:
                    print(f"training {f} {scheme} M={M} (run {len(runs) + 1}/{n_runs}; "
                          f"{eta_text(len(runs), 0, n_runs, time.perf_counter() - t0)}) ...", file=sys.stderr, flush=True)
                    runs.append(train(f, scheme, M, args.iterations or default_iterations(), args.seed,
                                      args.override))
                    r = runs[-1]
                    print(f"  J={r['objective']:.5g} ± {r['objective_stderr']:.2g}  J*={r['optimum_discretised']:.5g}"
                          f"  gap={100 * r['relative_gap']:.2f} %  {r['wall_time_s']:.0f} s", file=sys.stderr)
        print(table(runs, RUN_COLUMNS))
        if not args.part:
            plot(runs, os.path.join(RESULTS, "pendulum_lmdp.png"))
    name = f"pendulum_lmdp_{args.part}" if args.part else "pendulum_lmdp"
    path = write_results(name, {"throughput": tput, "runs": runs, "overrides": args.override})
    print(f"wrote {path}")


RUN_COLUMNS = ["formulation", "scheme", "M", "iterations", "objective", "objective_stderr",
               "optimum_discretised", "relative_gap", "env_steps", "wall_time_s"]


def default_iterations() -> int:
    from nmdp_torch.config.algos import CandidateActorCriticConfig
    return CandidateActorCriticConfig.iterations


if __name__ == "__main__":
    main()
