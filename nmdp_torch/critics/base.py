"""What every critic provides: the state value v of the *current* policy (MATH.md §6).

Critics see transitions and per-step costs, never the policy itself:

* ``fit(batch)`` with a :class:`CriticBatch` of transitions (x_t, c_t, x_{t+1}), where
  ``terminal_next`` marks first-exit arrivals whose value is the known terminal value;
* ``values(states)`` returns v at any states (table indices or continuous states).

Formulations: IHD discounts by γ; FE bootstraps to the terminal value at exits; IH
subtracts the running average cost ρ from each step cost and fixes the value's free
constant (μ·v = 0 over the visited states).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import distributed
from ..formulation import Formulation


@dataclass
class CriticBatch:
    states: torch.Tensor        # (B, L+1) states x_0..x_L (indices or (B, L+1, d))
    active: torch.Tensor        # (B, L) bool: transition t is real (not after exit)
    cost: torch.Tensor          # (B, L) step cost c_t
    terminal_next: torch.Tensor  # (B, L) bool: x_{t+1} is terminal (first exit)
    terminal_value: torch.Tensor  # (B, L) value at x_{t+1} where terminal_next
    stationary: torch.Tensor    # (B, L) bool: counts toward ρ and the IH constant

    @property
    def num(self) -> int:
        return int(self.active.sum())


class Critic:
    exact = False

    def __init__(self, formulation: Formulation | str, gamma: float | None = None):
        self.formulation = Formulation.of(formulation, gamma)
        self.gbar = self.formulation.gbar   # ḡ
        self.rho = 0.0                      # IH average cost

    def fit(self, batch: CriticBatch, reuse: bool = True) -> dict[str, float]:
        """Fit to ``batch``. ``reuse=False``: the policy just moved far, forget older data."""
        raise NotImplementedError

    def values(self, states: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass

    def average_cost(self, batch: CriticBatch) -> float:
        """Mean step cost over stationary transitions, pooled over torchrun workers."""
        mask = batch.stationary & batch.active
        t = torch.tensor([float(batch.cost[mask].sum()), float(mask.sum())], dtype=torch.float64)
        distributed.all_reduce_sum(t)
        return float(t[0] / t[1]) if t[1] > 0 else 0.0
