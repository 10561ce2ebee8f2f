"""Per-iteration diagnosis of a continuous-LMDP run (docs/mujoco_lmdp.md, "Why the acrobot did not
learn"): the rollouts' J beside the critic's v at the start state, its TD loss, the Theorem 8
gradient's norm, the step's KL, the largest speed visited and how many visited states are exactly
at rest (a silent MuJoCo reset, before the step recognised them).

    python benchmarks/lmdp_diagnose.py 10 problem=acrobot_lmdp critic.normalize=false critic.first_lam=null
"""

from __future__ import annotations

import os
import sys
import tempfile
import time

import torch

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    iters, overrides = int(argv[0]), argv[1:]
    torch.set_num_threads(1)
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from nmdp_torch import config
    from nmdp_torch.trainers import build_trainer
    config.register()
    GlobalHydra.instance().clear()
    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=conf, version_base=None):
        # a short final evaluation: the diagnosis is the per-iteration lines
        cfg = compose("train", overrides=["progress=false", f"algo.iterations={iters}", "algo.eval_rollouts=16",
                                          *overrides])
    tr = build_trainer(cfg, tempfile.mkdtemp(prefix="lmdp_diagnose_"))
    nq = tr.problem.nq
    clock = {"t": time.perf_counter()}

    def line(tr, iteration, info):       # after every iteration of fit()
        v0 = float(tr.critic.values(tr.problem.start[None])[0])
        s = tr.last_states
        print(f"it {iteration:3d} J {info['objective']:8.3f} v(x0) {v0:8.2f} td {info.get('critic_td_loss', float('nan')):9.3g} "
              f"grad {info['grad_norm']:9.3g} step_kl {info['step_kl']:8.2g} kl/step {info['kl_per_step']:8.3g} "
              f"q/step {info['state_cost_per_step']:6.3f} max|qvel| {float(s[..., nq:].abs().max()):8.3g} "
              f"at_rest {int((s[:, 1:].abs().sum(-1) == 0).sum())} {time.perf_counter() - clock['t']:5.1f}s", flush=True)
        clock["t"] = time.perf_counter()

    tr.fit(line)                         # the training loop train.py runs


if __name__ == "__main__":
    main()
