"""Policies: how Π_θ is parameterised."""

from __future__ import annotations

from omegaconf import DictConfig

from ..errors import ConfigError
from ..problems.tabular import TabularProblem
from .tilted import (EdgeLogitPolicy, FeatureMLPTilt, LookupFeatures, TableTilt, TiltedPolicy,
                     mlp)

__all__ = ["TiltedPolicy", "TableTilt", "FeatureMLPTilt", "LookupFeatures", "EdgeLogitPolicy",
           "mlp", "build_tabular_policy"]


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
