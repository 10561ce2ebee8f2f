"""Schemas for ``conf/policy``: how Π_θ is parameterised."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import List


class Activation(StrEnum):
    tanh = "tanh"
    relu = "relu"
    elu = "elu"
    silu = "silu"


@dataclass
class TablePolicyConfig:
    """Tilted policy Π ∝ P0 exp(−f) with f a table over states (Theorem 8)."""
    name: str = "table"
    init: float = 0.0


@dataclass
class MLPPolicyConfig:
    """Tilted policy Π ∝ P0 exp(−f_θ) with f_θ an MLP on state features (Theorem 8)."""
    name: str = "mlp"
    hidden: List[int] = field(default_factory=lambda: [64, 64])
    activation: Activation = Activation.tanh


@dataclass
class EdgePolicyConfig:
    """Π ∝ P0(x'|x) exp(−θ(x, x')): one logit per transition. Not a tilt, so only
    Theorems 5–7 (any parameterisation) apply."""
    name: str = "edge"


SCHEMAS = {
    "table": TablePolicyConfig,
    "mlp": MLPPolicyConfig,
    "edge": EdgePolicyConfig,
}
