"""Fingerprints of the neural trainers' state after a few iterations on the CPU, to check that
the device code paths leave ``device=cpu`` bit-identical to the code before them.

``python tests/device_reference.py`` prints the fingerprints as JSON; the shipped
``tests/data/device_cpu_reference.json`` was written by it at the commit it names, before any
device code existed (tests/test_device.py compares against it).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PENDULUM = ["problem=pendulum", "problem.horizon=20", "algo.num_rollouts=8", "algo.ls_rollouts=2"]
#: name -> (overrides, iterations)
CASES = {
    "nmdp_reinforce_rbf": (PENDULUM + ["algo=nmdp_reinforce"], 3),
    "nmdp_reinforce_noiseless_mlp": (PENDULUM + ["algo=nmdp_reinforce", "policy=pendulum_mlp",
                                                 "algo.linesearch=noiseless"], 3),
    "gauss_newton_rbf": (PENDULUM + ["algo=gauss_newton"], 3),
    "pi2_paper_rbf": (PENDULUM + ["algo=pi2", "algo.form=paper"], 3),
    "pi2_reference_mlp": (PENDULUM + ["algo=pi2", "algo.form=reference", "policy=pendulum_mlp",
                                      "algo.linesearch=none"], 3),
    "pi2_reference_rbf_tv": (PENDULUM + ["algo=pi2", "algo.form=reference", "policy.time_varying=true"], 2),
    "reinforce_rbf": (PENDULUM + ["algo=reinforce"], 3),
    "cartpole_mlp_nmdp_reinforce": (["problem=cartpole", "problem.horizon=15", "algo=nmdp_reinforce",
                                     "algo.num_rollouts=8", "algo.ls_rollouts=2"], 2),
    "ppo_pendulum": (["problem=pendulum", "algo=ppo", "problem.horizon=20", "algo.num_envs=4",
                      "algo.frames_per_batch=80", "algo.minibatch=40", "algo.epochs=2",
                      "algo.env_steps=240"], 3),
    "candidates_ihd_natural": (["problem=pendulum_lmdp", "formulation=ihd", "algo.num_trajectories=4",
                                "algo.horizon=20", "algo.candidates=4", "algo.fisher_sources=32",
                                "critic.epochs=2", "policy.hidden=[8]", "critic.hidden=[8]"], 2),
    "candidates_fe_adam": (["problem=pendulum_lmdp", "formulation=fe", "algo.num_trajectories=4",
                            "algo.horizon=20", "algo.candidates=4", "algo.optimizer=adam",
                            "critic.epochs=2", "policy.hidden=[8]", "critic.hidden=[8]"], 2),
}


def compose(*overrides: str):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from nmdp_torch import config
    config.register()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        return hydra_compose("train", overrides=["progress=false", *overrides])


def _feed(h, x) -> None:
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    elif isinstance(x, dict):
        for k in sorted(x, key=str):
            h.update(f"K{k}".encode())
            _feed(h, x[k])
    elif isinstance(x, (list, tuple)):
        h.update(f"L{len(x)}".encode())
        for v in x:
            _feed(h, v)
    else:
        h.update(f"V{x!r}".encode())


def fingerprint(state) -> str:
    """sha256 of every tensor's bytes, dtype and shape and every other value's repr, in key order."""
    h = hashlib.sha256()
    _feed(h, state)
    return h.hexdigest()


def run_case(name: str, run_dir: str, *extra: str) -> str:
    """The fingerprint of the trainer's state_dict after the case's iterations (train_step only)."""
    from nmdp_torch.seeding import seed_everything
    from nmdp_torch.trainers import build_trainer

    overrides, iterations = CASES[name]
    cfg = compose(*overrides, *extra)
    seed_everything(int(cfg.seed))
    trainer = build_trainer(cfg, run_dir)
    for it in range(iterations):
        trainer.train_step(it)
        trainer.iteration = it + 1
    return fingerprint(trainer.state_dict())


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.path.insert(0, ROOT)
    out = {}
    for name in CASES:
        with tempfile.TemporaryDirectory() as d:
            out[name] = run_case(name, d)
        print(name, out[name], file=sys.stderr)
    print(json.dumps(out, indent=2, sort_keys=True))
