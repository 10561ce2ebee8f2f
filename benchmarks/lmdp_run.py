"""What a trained continuous-LMDP policy does (README "Any MuJoCo model as a continuous LMDP").

From a checkpoint of ``problem=cartpole_lmdp`` (or any model with a hinge at ``--hinge``): the
fraction of time the pole is upright (cos θ < −0.9) in windows of the rollouts, the policy's J
(metrics.json of the run) beside the passive dynamics' J from the same Monte Carlo evaluation,
and a picture of a few rollouts.

    python benchmarks/lmdp_run.py outputs/train/cartpole_lmdp-ihd-candidate_actor_critic/<time>/checkpoint.pt
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import types

import torch
from omegaconf import OmegaConf

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])
from benchmarks._common import RESULTS, table, write_results  # noqa: E402
from nmdp_torch.checkpoint import load_checkpoint  # noqa: E402
from nmdp_torch.problems.mujoco_lmdp import plot_lmdp_rollouts  # noqa: E402
from nmdp_torch.rollouts.candidates import sample_candidate_trajectories  # noqa: E402
from nmdp_torch.trainers import build_trainer  # noqa: E402
from nmdp_torch.trainers.candidates import monte_carlo_objective  # noqa: E402


class Passive(torch.nn.Module):
    """f = 0: Π = P0, KL = 0."""

    def log_prob(self, succ):
        return succ.log_base

    def kl(self, succ):
        return torch.zeros(succ.num_sources, dtype=torch.float64)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--hinge", type=int, default=1, help="qpos index of the pole's hinge")
    ap.add_argument("--rollouts", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--name", default="cartpole_lmdp_run")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    ckpt = load_checkpoint(args.checkpoint)
    cfg = OmegaConf.create(ckpt["config"])
    trainer = build_trainer(cfg, os.path.dirname(os.path.abspath(args.checkpoint)))
    trainer.restore(ckpt)
    p, f = trainer.problem, trainer.formulation
    traj = sample_candidate_trajectories(p, trainer.policy, args.rollouts, args.steps, f, "cells", 128,
                                         torch.Generator().manual_seed(0), keep_candidates=False)
    up = (torch.cos(traj.states[..., args.hinge]) < -0.9).double()
    cuts = [0, 100, 200, 400, args.steps]
    rows = [{"steps": f"{a}-{b}", "seconds": f"{a * p.dt:g}-{b * p.dt:g}", "upright_fraction": float(up[:, a:b].mean())}
            for a, b in zip(cuts[:-1], cuts[1:]) if b <= args.steps]
    print(table(rows, ["steps", "seconds", "upright_fraction"]))
    a = cfg.algo
    passive = monte_carlo_objective(p, Passive(), f, None, int(a.eval_rollouts), int(a.eval_candidates),
                                    int(a.eval_kl_nodes), torch.Generator().manual_seed(1),
                                    burn_in=int(a.eval_burn_in), scheme=str(a.eval_scheme))
    with open(os.path.join(os.path.dirname(os.path.abspath(args.checkpoint)), "metrics.json")) as fh:
        m = json.load(fh)
    out = {"trained_J": m["objective"], "trained_se": m["objective_stderr"], "passive_J": passive["objective"],
           "passive_se": passive["stderr"], "iterations": m.get("iterations"), "config": OmegaConf.to_container(cfg.algo)}
    print(f"J trained {out['trained_J']:.4g} ± {out['trained_se']:.2g}, passive {out['passive_J']:.4g} ± {out['passive_se']:.2g}")
    png = plot_lmdp_rollouts(p, types.SimpleNamespace(states=traj.states[:6]), os.path.join(RESULTS, f"{args.name}.png"),
                             f"{p.name} {f.name}, {m.get('iterations')} iterations")
    print(write_results(args.name, {"windows": rows, **out, "figure": png}))


if __name__ == "__main__":
    main()
