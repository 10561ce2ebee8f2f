"""Policies: how Π_θ is parameterised."""

from __future__ import annotations

import torch
from omegaconf import DictConfig

from ..errors import ConfigError
from ..problems.tabular import TabularProblem
from .tilted import (EdgeLogitPolicy, FeatureMLPTilt, LookupFeatures, TableTilt, TiltedPolicy,
                     mlp)

__all__ = ["TiltedPolicy", "TableTilt", "FeatureMLPTilt", "LookupFeatures", "EdgeLogitPolicy",
           "mlp", "build_tabular_policy", "build_continuous_policy"]


def build_tabular_policy(cfg: DictConfig, problem: TabularProblem):
    """The policy of ``conf/policy/<name>.yaml`` for a tabular problem."""
    name = cfg.name
    if name == "table":
        return TiltedPolicy(TableTilt(problem.n, cfg.init))
    if name == "mlp":
        if problem.features is None:
            raise ConfigError("policy=mlp needs state features; this problem has none "
                              "(add a 'features' array to the file, or use policy=table)")
        feats = problem.features
        return TiltedPolicy(FeatureMLPTilt(LookupFeatures(feats), feats.shape[1],
                                           list(cfg.hidden), str(getattr(cfg.activation, "value", cfg.activation))))
    if name == "edge":
        return EdgeLogitPolicy(problem.nnz)
    raise ConfigError(f"policy={name} is not a tabular policy (table, mlp, edge)")


def build_continuous_policy(cfg: DictConfig, problem):
    """A tilted policy for a continuous LMDP: f_θ an MLP on the problem's features
    (the pendulum: (cos α, sin α, ω/8)). The last layer starts at zero, so training starts
    from the passive dynamics (f = 0), as on tables."""
    if cfg.name != "mlp":
        raise ConfigError(f"policy={cfg.name} does not apply to problem={problem.name} (use policy=mlp)")
    dim = problem.features(problem.start).shape[-1]
    tilt = FeatureMLPTilt(problem.features, dim, list(cfg.hidden), str(getattr(cfg.activation, "value", cfg.activation)))
    last = tilt.net[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    return TiltedPolicy(tilt)
