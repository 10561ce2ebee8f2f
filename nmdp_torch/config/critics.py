"""Schemas for ``conf/critic``: how the state value v of the current policy is obtained."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import List, Optional

from .policies import Activation


class LinearFeatures(StrEnum):
    one_hot = "one_hot"   # exact representation on tables
    problem = "problem"   # the problem's own state features (plus a constant)
    rbf = "rbf"           # normalised Gaussian RBFs on an (α, ω) grid (continuous pendulum)
    fourier = "fourier"   # random Fourier features of the problem's observation (any continuous model)


@dataclass
class ExactCriticConfig:
    """Exact v and visitation μ by sparse linear solves (tabular problems only)."""
    name: str = "exact"


@dataclass
class LSTDCriticConfig:
    """LSTD(λ) with linear features and a ridge (MATH.md §6)."""
    name: str = "lstd"
    lam: float = 0.5
    ridge: float = 1e-3
    features: LinearFeatures = LinearFeatures.one_hot
    memory: float = 0.9                   # forgetting factor for A, b across iterations (0: this batch)
    memory_max_kl: float = 0.01           # ... reused only after a policy step with KL below this
    rbf_centres: List[int] = field(default_factory=lambda: [12, 12])  # features=rbf: α × ω centres
    rbf_omega_max: float = 8.0            # features=rbf: centres span ω ∈ [−rbf_omega_max, rbf_omega_max]
    fourier_features: int = 400           # features=fourier: how many cos(w·o + b) of the observation o
    fourier_bandwidth: float = 1.0        # ... w ~ N(0, bandwidth² I): a Gaussian kernel of width 1/bandwidth


@dataclass
class TDCriticConfig:
    """Neural value function fitted to TD(λ) targets."""
    name: str = "td"
    lam: float = 0.9
    hidden: List[int] = field(default_factory=lambda: [64, 64])
    activation: Activation = Activation.tanh
    lr: float = 3e-3
    epochs: int = 20                      # passes over each batch, targets recomputed per pass
    minibatch: int = 4096
    normalize: bool = False               # fit (v − m)/s, m, s the λ-returns' mean and std (Pop-Art)
    first_lam: Optional[float] = None     # λ of the first fit only (1.0: Monte Carlo returns); null: lam


@dataclass
class NoCriticConfig:
    """Finite-horizon algorithms use whole-trajectory costs and no critic."""
    name: str = "none"


SCHEMAS = {
    "exact": ExactCriticConfig,
    "lstd": LSTDCriticConfig,
    "td": TDCriticConfig,
    "none": NoCriticConfig,
}
