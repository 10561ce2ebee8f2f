"""Typed Hydra config schemas, one module per layer, mirroring ``conf/``.

Every yaml in ``conf/<group>/`` starts from a dataclass schema registered here (under
``schema/<group>/<name>``), so a wrong type, an unknown key or a bad enum value fails when
Hydra composes the config, with Hydra's own message, before any work starts. Range checks
that a type cannot express (γ ∈ (0, 1), say) are made by the layer that reads the value
and reported as one-line :class:`~nmdp_torch.errors.ConfigError`.

To add an option to a group: write its dataclass in the group's module below, add it to
that module's ``SCHEMAS``, and write ``conf/<group>/<name>.yaml`` with
``defaults: [/schema/<group>@_here_: <name>, _self_]``. Defaults live in the dataclass only:
the yaml sets just what differs from it (``tests/test_config_defaults.py`` checks).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from . import algos, critics, formulations, policies, problems

GROUPS = {"problem": problems, "formulation": formulations, "policy": policies,
          "critic": critics, "algo": algos}


@dataclass
class TrainConfig:
    problem: Any = MISSING
    formulation: Any = MISSING
    policy: Any = MISSING
    critic: Any = MISSING
    algo: Any = MISSING
    seed: int = 0
    resume: Optional[str] = None         # a checkpoint.pt to continue from
    checkpoint_every: int = 50           # iterations between checkpoints (and one at the end)
    log_every: int = 10                  # iterations between console progress lines
    num_threads: int = 1                 # torch intra-op threads; small tensor work is faster on 1
    device: str = "cpu"
    progress: bool = True


@dataclass
class EvaluateConfig:
    checkpoint: str = MISSING            # path to a checkpoint.pt written by train.py
    num_rollouts: int = 1000             # Monte Carlo rollouts for the sampled estimate
    seed: int = 0
    animate: bool = True                 # MuJoCo problems: render an animation when OpenGL is available
    num_threads: int = 1
    device: str = "cpu"


_registered = False


def register() -> None:
    """Store every schema in Hydra's ConfigStore (idempotent; call before composing)."""
    global _registered
    if _registered:
        return
    # --help lists each group's options from conf/ (the schema/* groups are an implementation detail)
    OmegaConf.register_new_resolver("options", _group_options, replace=True)
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)
    cs.store(name="evaluate_schema", node=EvaluateConfig)
    for group, module in GROUPS.items():
        for name, schema in module.SCHEMAS.items():
            cs.store(group=f"schema/{group}", name=name, node=schema)
    _registered = True


def _group_options(group: str) -> str:
    from hydra.core.global_hydra import GlobalHydra
    gh = GlobalHydra.instance()
    if not gh.is_initialized():
        return "(see conf/" + group + "/)"
    return ", ".join(gh.config_loader().get_group_options(group))


def plain(node: Any) -> Any:
    """A config node as plain Python (dicts, lists, enums as their string values)."""
    if isinstance(node, DictConfig) or OmegaConf.is_config(node):
        return OmegaConf.to_container(node, resolve=True, enum_to_str=True)
    if isinstance(node, Enum):
        return node.value
    return node


def value(x: Any) -> Any:
    """An enum config value as its string; anything else unchanged."""
    return x.value if isinstance(x, Enum) else x
