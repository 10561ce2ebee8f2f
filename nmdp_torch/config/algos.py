"""Schemas for ``conf/algo``: the training algorithm and its loop."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Optional


class Estimator(StrEnum):
    theorem8 = "theorem8"          # covariance form for tilted policies (MATH.md §5)
    state_value = "state_value"    # Theorems 5–7, any parameterisation (MATH.md §4)


class Optimizer(StrEnum):
    natural = "natural"  # natural gradient F⁻¹g (closed form on tables), line search with critic=exact
    adam = "adam"
    sgd = "sgd"
    lbfgs = "lbfgs"      # strong-Wolfe L-BFGS on the exact J (critic=exact only)


@dataclass
class ActorCriticConfig:
    """Infinite-horizon actor-critic: rollouts -> critic -> Theorem 5–8 gradient -> step."""
    name: str = "actor_critic"
    estimator: Estimator = Estimator.theorem8
    optimizer: Optimizer = Optimizer.natural
    lr: float = 0.5                # step size (natural: fraction of the natural step; ignored
                                   # with critic=exact, which line-searches the exact J)
    iterations: int = 150
    num_trajectories: int = 64     # rollouts per iteration (per worker under torchrun)
    horizon: int = 200             # max steps per rollout (FE truncates, IHD: γ^horizon is the bias)
    burn_in: int = 50              # IH: steps discarded before visits count as stationary
    max_kl: Optional[float] = 0.1   # trust region for sampled steps: mean KL(Π_old‖Π_new) per visited state
    weight_decay: float = 0.0      # L2 penalty on θ; needed for NMDP costs (see README)
    grad_clip: Optional[float] = None
    eval_every: int = 1            # iterations between exact evaluations (tabular)
    target_gap: Optional[float] = None  # stop early once the exact relative gap is below this


class LDSBackend(StrEnum):
    auto = "auto"       # sparse for large systems with a sparse closed loop A + BK, else dense
    dense = "dense"
    sparse = "sparse"


class LDSBaseline(StrEnum):
    loo = "loo"         # leave-one-out mean (unbiased)
    mean = "mean"
    none = "none"


class LDSSampledOptimizer(StrEnum):
    adam = "adam"
    sgd = "sgd"


@dataclass
class AnalyticConfig:
    """L-BFGS (strong-Wolfe line search) on the exact expected cost of an LDS; one
    iteration per train step (paper §5.2: the analytic NMDP-REINFORCE gradient)."""
    name: str = "analytic"
    iterations: int = 500          # the most L-BFGS iterations
    history_size: int = 50
    max_eval: int = 25             # cost evaluations allowed per iteration (line search)
    lr: float = 1.0                # initial step of each line search
    tolerance_grad: float = 1e-9   # stop when max |∂J/∂K| falls below this
    tolerance_change: float = 1e-13  # ... or when an iteration lowers J by less than this × max(1, |J|)
    backend: LDSBackend = LDSBackend.auto


@dataclass
class NMDPReinforceLDSConfig:
    """Sampled NMDP-REINFORCE (Theorem 1) on an LDS, to compare with algo=analytic."""
    name: str = "nmdp_reinforce_lds"
    iterations: int = 300
    num_rollouts: int = 256        # trajectories per iteration (per worker under torchrun)
    optimizer: LDSSampledOptimizer = LDSSampledOptimizer.adam
    lr: float = 0.02
    baseline: LDSBaseline = LDSBaseline.loo
    causal: bool = True
    eval_every: int = 1            # iterations between exact evaluations of the current gains
    backend: LDSBackend = LDSBackend.auto


SCHEMAS = {
    "actor_critic": ActorCriticConfig,
    "analytic": AnalyticConfig,
    "nmdp_reinforce_lds": NMDPReinforceLDSConfig,
}
