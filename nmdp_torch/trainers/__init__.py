"""Trainers: one family per module, picked by ``cfg.algo.name``.

Imports are lazy (module paths below) so that, say, a tabular run never imports MuJoCo.
"""

from __future__ import annotations

import importlib

from omegaconf import DictConfig

from ..errors import ConfigError
from .base import Trainer

#: algo name -> "module:Class"
TRAINERS = {
    "actor_critic": "nmdp_torch.trainers.actor_critic:ActorCriticTrainer",
    "candidate_actor_critic": "nmdp_torch.trainers.candidates:CandidateActorCriticTrainer",
    "analytic": "nmdp_torch.trainers.lds:AnalyticLDSTrainer",
    "nmdp_reinforce_lds": "nmdp_torch.trainers.lds:SampledLDSTrainer",
    "nmdp_reinforce": "nmdp_torch.trainers.finite_horizon:FiniteHorizonTrainer",
    "gauss_newton": "nmdp_torch.trainers.finite_horizon:FiniteHorizonTrainer",
    "pi2": "nmdp_torch.trainers.finite_horizon:FiniteHorizonTrainer",
    "reinforce": "nmdp_torch.trainers.finite_horizon:FiniteHorizonTrainer",
    "ppo": "nmdp_torch.trainers.ppo:PPOTrainer",
}


def trainer_class(algo: str) -> type[Trainer]:
    if algo not in TRAINERS:
        raise ConfigError(f"algo={algo!r} has no trainer (known: {', '.join(sorted(TRAINERS))})")
    module, cls = TRAINERS[algo].split(":")
    return getattr(importlib.import_module(module), cls)


def build_trainer(cfg: DictConfig, run_dir: str) -> Trainer:
    cls = trainer_class(cfg.algo.name)
    problem = cfg.problem.name
    # a shipped task is a config of problem=mujoco (a cost) or problem=mujoco_lmdp (a state cost q)
    family = ("mujoco_lmdp" if "q" in cfg.problem else "mujoco") if "model" in cfg.problem else problem
    if cls.problems and problem not in cls.problems and family not in cls.problems:
        raise ConfigError(f"algo={cfg.algo.name} does not train problem={problem} "
                          f"(it trains: {', '.join(cls.problems)})")
    formulation = str(cfg.formulation.name)
    if cls.formulations and formulation not in cls.formulations:
        raise ConfigError(f"algo={cfg.algo.name} on problem={problem} needs formulation="
                          f"{' or '.join(cls.formulations)} (got formulation={formulation})")
    return cls(cfg, run_dir)
