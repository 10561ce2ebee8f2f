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


SCHEMAS = {
    "actor_critic": ActorCriticConfig,
}
