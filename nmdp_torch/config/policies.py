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


@dataclass
class GainsPolicyConfig:
    """Linear feedback u_t = K_t x_t on a linear dynamical system (problem=lds*)."""
    name: str = "gains"
    shared: bool = False                  # one K for all t instead of K_0 … K_{T−1}
    masked: bool = True                   # keep the problem's sparsity mask (false: centralised)
    init: float = 0.0                     # initial value of every free gain entry
    riccati_init: bool = False            # start from the centralised Riccati gains on the mask (quadratic costs)


@dataclass
class RBFPolicyConfig:
    """Pendulum: normalised RBF mixture on an n_alpha × n_omega grid (paper §5.1)."""
    name: str = "rbf"
    n_alpha: int = 10                     # centres over α ∈ [−π, π) (periodic)
    n_omega: int = 10                     # centres over ω ∈ [−omega_max, omega_max]
    omega_max: float = 8.0
    width: float = 1.0                    # Gaussian width in grid spacings
    time_varying: bool = False            # one weight vector per time step
    init_std: float = 1.0                 # random initial weights ~ N(0, init_std²)


@dataclass
class PendulumMLPPolicyConfig:
    """Pendulum: an MLP on (cos α, sin α, ω/8), command bounded by u_max tanh."""
    name: str = "pendulum_mlp"
    hidden: List[int] = field(default_factory=lambda: [32, 32])
    activation: Activation = Activation.tanh


@dataclass
class MuJoCoMLPPolicyConfig:
    """Any MuJoCo model: an MLP on the observation built from the model (hinge angles as cos/sin,
    slides raw, velocities / vel_scale), m outputs squashed into the command bounds."""
    name: str = "mujoco_mlp"
    hidden: List[int] = field(default_factory=lambda: [32, 32])
    activation: Activation = Activation.tanh
    vel_scale: float = 8.0
    time_varying: bool = False            # t/T as an extra input


SCHEMAS = {
    "table": TablePolicyConfig,
    "mlp": MLPPolicyConfig,
    "edge": EdgePolicyConfig,
    "gains": GainsPolicyConfig,
    "rbf": RBFPolicyConfig,
    "pendulum_mlp": PendulumMLPPolicyConfig,
    "mujoco_mlp": MuJoCoMLPPolicyConfig,
}
