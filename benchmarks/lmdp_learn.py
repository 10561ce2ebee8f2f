"""Does a continuous-LMDP task learn through the generic path? Learning curves, the final policy's J
against the passive dynamics' J (P0 itself: the initial policy), and the swing-up fraction
(README "Any MuJoCo model as a continuous LMDP", docs/mujoco_lmdp.md).

Per seed: train ``problem=TASK`` with the given overrides, logging each iteration's rollout
estimate of J, KL per step, critic TD loss and the fraction of visited states that are upright;
then one Monte Carlo evaluation (cells, the trainer's own evaluator) of the trained policy and of
f = 0 (P0) from the same generator seed, and the swing-up fraction of the evaluation's rollouts.

    python benchmarks/lmdp_learn.py --task acrobot_lmdp --seeds 0 1 --iterations 60 \\
        --name acrobot_lmdp_learn -- critic.normalize=true critic.first_lam=1.0
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

import torch

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])
from benchmarks._common import RESULTS, table, write_results  # noqa: E402
from benchmarks.lmdp_run import Passive  # noqa: E402


def upright(task: str, states: torch.Tensor) -> torch.Tensor:
    """Bool (..., ): the task's upright set for the swing-up fraction (every link within ~25° of up)."""
    if task.startswith("acrobot"):
        q1, q2 = states[..., 0], states[..., 1]
        return (torch.cos(q1) < -0.9) & (torch.cos(q1 + q2) < -0.9)
    if task.startswith("cartpole"):
        return torch.cos(states[..., 1]) < -0.9
    raise ValueError(f"no upright set for {task}")


def build(task: str, seed: int, iterations: int, overrides) :
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer
    config.register()
    GlobalHydra.instance().clear()
    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=conf, version_base=None):
        cfg = compose("train", overrides=[f"problem={task}", f"algo.iterations={iterations}", f"seed={seed}",
                                          "progress=false", *overrides])
    return build_trainer(cfg, tempfile.mkdtemp(prefix="lmdp_learn_"))


def evaluate(trainer, policy, num: int, seed: int, horizon: int | None) -> dict:
    """J (cells, the trainer's evaluator) and, from the same rollouts, swing-up statistics."""
    from nmdp_torch.rollouts.candidates import sample_candidate_trajectories
    from nmdp_torch.trainers.candidates import batch_objective, evaluation_horizon
    a, f, p = trainer.cfg.algo, trainer.formulation, trainer.problem
    H = horizon or evaluation_horizon(f, None, int(a.eval_burn_in))
    traj = sample_candidate_trajectories(p, policy, num, H, f, "cells", int(a.eval_candidates),
                                         torch.Generator().manual_seed(seed), burn_in=f.burn_in(int(a.eval_burn_in)),
                                         keep_candidates=False)
    J, se = batch_objective(traj, f)
    x = traj.states[:, :-1]
    up = upright(trainer.cfg.problem.name, x).double()
    late = int(round(4.0 / p.dt))
    out = {"J": J, "se": se, "horizon": H, "rollouts": num,
           "reached_upright": float(up.amax(1).mean()),
           "upright_time_after_4s": float(up[:, late:].mean()) if up.shape[1] > late else None,
           "max_abs_qvel": float(traj.states[..., p.nq:].abs().max()),
           "mean_abs_qvel_after_4s": [float(v) for v in x[:, late:, p.nq:].abs().mean((0, 1))],
           "state_cost_per_step_after_4s": float(p.q(x[:, late:]).mean()),
           "kl_per_step": float(traj.kl.mean())}
    if f.first_exit:
        out["exit_fraction"] = float(traj.exited.double().mean())
    if trainer.cfg.problem.name.startswith("acrobot"):     # which link points up, after 4 s
        q1, q2 = x[:, late:, 0], x[:, late:, 1]
        out["upper_link_up_after_4s"] = float((torch.cos(q1) < -0.9).double().mean())
        out["lower_link_up_after_4s"] = float((torch.cos(q1 + q2) < -0.9).double().mean())
    return out


def run_seed(task: str, seed: int, iterations: int, overrides, eval_rollouts: int, eval_horizon: int | None,
             save_dir: str | None = None) -> dict:
    torch.set_num_threads(1)
    # the trainer's own final evaluation (metrics.json) uses as many rollouts as ours below
    trainer = build(task, seed, iterations, [f"algo.eval_rollouts={eval_rollouts}", *overrides])
    curve, t0 = [], time.perf_counter()
    error, metrics = None, None

    def record(tr, iteration, s):        # after every iteration of fit(): the curve, from its rollouts
        st = tr.last_states[:, :-1][tr.last_active]
        curve.append({"iteration": iteration, "objective": s["objective"], "kl_per_step": s["kl_per_step"],
                      "state_cost_per_step": s["state_cost_per_step"], "critic_td_loss": s.get("critic_td_loss"),
                      "step_kl": s["step_kl"], "upright_fraction": float(upright(task, st).double().mean()),
                      "seconds": time.perf_counter() - t0})
        print(f"seed {seed} it {iteration:4d} J {s['objective']:9.3f} kl/step {s['kl_per_step']:.3g} "
              f"td {s.get('critic_td_loss', math.nan):.3g} up {curve[-1]['upright_fraction']:.3f} "
              f"{curve[-1]['seconds']:.0f}s", flush=True)

    try:
        metrics = trainer.fit(record)     # the training loop train.py runs
    except Exception as e:            # a diverged simulation: report where, keep the curve
        error = f"{type(e).__name__}: {e}"
        print(f"seed {seed}: stopped at iteration {len(curve) + 1}: {error}", flush=True)
    train_s = curve[-1]["seconds"] if curve else 0.0     # the iterations (not the final evaluation)
    trained = evaluate(trainer, trainer.policy, eval_rollouts, 10_000 + seed, eval_horizon) if error is None else None
    if save_dir:
        os.makedirs(save_dir, exist_ok=True)
        torch.save({"policy": trainer.policy.state_dict(), "critic": trainer.critic.state_dict(),
                    "overrides": list(overrides)}, os.path.join(save_dir, f"{task}_seed{seed}.pt"))
    passive = evaluate(trainer, Passive(), eval_rollouts, 10_000 + seed, eval_horizon)
    return {"seed": seed, "iterations_done": len(curve), "error": error, "train_s": train_s,
            "trainer_objective": None if metrics is None else {k: metrics.get(k) for k in
                                                               ("objective", "objective_stderr", "optimum_estimate",
                                                               "optimum_estimate_se", "estimated_gap",
                                                               "estimated_gap_se", "certificate")},
            "trained": trained, "passive": passive, "curve": curve}


def plot(results: list[dict], path: str, title: str) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    for k, r in enumerate(results):
        it = [c["iteration"] for c in r["curve"]]
        ax[0].plot(it, [c["objective"] for c in r["curve"]], label=f"seed {r['seed']}: rollouts of the iteration")
        ax[1].plot(it, [c["upright_fraction"] for c in r["curve"]], label=f"seed {r['seed']}")
        if r["trained"]:
            ax[0].errorbar([it[-1] + 1.5 * k], [r["trained"]["J"]], yerr=[2 * r["trained"]["se"]], fmt="o", color="k",
                           ms=3, label="final policy, full evaluation ± 2 se" if k == 0 else None)
        ax[0].axhline(r["passive"]["J"], ls="--", color="gray", lw=0.8,
                      label="P0 (f = 0), full evaluation" if k == 0 else None)
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("J")
    ax[0].set_title(f"{title}\niteration curves: the batch's own (truncated) estimate", fontsize=9)
    ax[1].set_xlabel("iteration")
    ax[1].set_ylabel("fraction of visited states upright")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="acrobot_lmdp")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--iterations", type=int, default=60)
    ap.add_argument("--eval-rollouts", type=int, default=128)
    ap.add_argument("--eval-horizon", type=int, default=None, help="default: the trainer's (IHD: γ^t < 1e-3)")
    ap.add_argument("--name", default=None)
    ap.add_argument("--save", default=None, help="a folder for each seed's final policy and critic (state dicts)")
    ap.add_argument("--combine", nargs="+", default=None,
                    help="no training: merge these results/NAME.json (same task and overrides) into --name")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides after --")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    name = args.name or f"{args.task}_learn"
    if args.combine:
        import json
        parts = [json.load(open(os.path.join(RESULTS, f"{n}.json"))) for n in args.combine]
        if len({(p["task"], tuple(p["overrides"]), p["iterations"]) for p in parts}) != 1:
            raise SystemExit("--combine: the runs differ in task, overrides or iterations")
        results = [r for p in parts for r in p["results"]]
        png = plot(results, os.path.join(RESULTS, f"{name}.png"), f"{parts[0]['task']}: {' '.join(parts[0]['overrides'])}")
        print(write_results(name, {**{k: parts[0][k] for k in ("task", "overrides", "iterations", "eval_rollouts")},
                                   "combined_from": args.combine, "results": results, "figure": png}))
        return
    results = [run_seed(args.task, s, args.iterations, args.overrides, args.eval_rollouts, args.eval_horizon, args.save)
               for s in args.seeds]
    rows = [{"seed": r["seed"], "iterations": r["iterations_done"],
             "J_trained": None if r["trained"] is None else f"{r['trained']['J']:.2f} ± {r['trained']['se']:.2f}",
             "J_passive": f"{r['passive']['J']:.2f} ± {r['passive']['se']:.2f}",
             "reached_upright": None if r["trained"] is None else r["trained"]["reached_upright"],
             "upright_after_4s": None if r["trained"] is None else r["trained"]["upright_time_after_4s"],
             "train_s": round(r["train_s"]), "error": r["error"]} for r in results]
    print(table(rows, list(rows[0])))
    png = plot(results, os.path.join(RESULTS, f"{name}.png"), f"{args.task}: {' '.join(args.overrides)}")
    print(write_results(name, {"task": args.task, "overrides": args.overrides, "iterations": args.iterations,
                               "eval_rollouts": args.eval_rollouts, "results": results, "figure": png}))


if __name__ == "__main__":
    main()
