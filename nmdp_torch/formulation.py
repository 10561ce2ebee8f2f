"""Which objective is being optimised (docs/MATH.md §1): one object that says everything
the rest of the code needs to know about it.

* **FE** first exit: runs end on entering the terminal set 𝒯 (absorbing, terminal value
  q_𝒯); J = Σ_x μ0(x) v(x).
* **IHD** discounted by γ ∈ (0, 1): J = Σ_x μ0(x) v(x), v = c_Π + γ Π v.
* **IH** average cost: J = ρ = μ·c_Π under the stationary μ; v is the differential value,
  defined up to a constant.
* **FH** finite horizon T (the horizon belongs to the problem).

ḡ = γ for IHD and 1 otherwise: the factor in front of v(x') in every Bellman equation,
critic target and policy gradient of the infinite-horizon formulations (MATH.md §4–6).

Functions that used to take ``(formulation: str, gamma)`` still do: pass the name and γ,
or a :class:`Formulation` (γ then comes with it), and coerce with :meth:`Formulation.of`.
A Formulation never compares equal to a string — ``Formulation("fe") == "fe"`` raises —
so a leftover string switch fails loudly instead of silently taking the wrong branch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

NAMES = ("fe", "ihd", "ih", "fh")


@dataclass(frozen=True, eq=False)
class Formulation:
    name: str
    gamma: float | None = None     # γ for IHD; None for the others (a γ given with them is ignored)

    def __post_init__(self):
        name = str(getattr(self.name, "value", self.name))
        if name not in NAMES:
            raise ValueError(f"unknown formulation {name!r} (one of {', '.join(NAMES)})")
        object.__setattr__(self, "name", name)
        gamma = float(self.gamma) if name == "ihd" and self.gamma is not None else None
        object.__setattr__(self, "gamma", gamma)

    # ------------------------------------------------------------------ coercion
    @classmethod
    def of(cls, formulation: "Formulation | str", gamma: float | None = None) -> "Formulation":
        """``formulation`` as a Formulation: a name (with ``gamma`` for IHD), a config enum
        value, or a Formulation (a ``gamma`` given with one must agree with its own)."""
        if isinstance(formulation, Formulation):
            if gamma is not None and formulation.discounted and float(gamma) != formulation.gamma:
                raise ValueError(f"gamma={gamma} disagrees with the formulation's own γ = {formulation.gamma}")
            return formulation
        return cls(formulation, gamma)

    @classmethod
    def from_config(cls, cfg: Any) -> "Formulation":
        """From the ``formulation`` config group (``name``, ``gamma``)."""
        return cls(cfg.name, cfg.get("gamma") if hasattr(cfg, "get") else getattr(cfg, "gamma", None))

    # ------------------------------------------------------------------ what it is
    @property
    def first_exit(self) -> bool:
        """FE: runs end at the terminal set, whose states keep their terminal value."""
        return self.name == "fe"

    @property
    def discounted(self) -> bool:
        return self.name == "ihd"

    @property
    def average_cost(self) -> bool:
        """IH: J is the stationary average cost ρ; values are differential (free constant)."""
        return self.name == "ih"

    @property
    def finite_horizon(self) -> bool:
        return self.name == "fh"

    @property
    def gbar(self) -> float:
        """ḡ: γ for IHD, 1 for FE and IH (MATH.md §1)."""
        if not self.discounted:
            return 1.0
        if self.gamma is None:
            raise ValueError("the discounted formulation needs gamma (formulation.gamma)")
        return self.gamma

    # ------------------------------------------------------------------ what it does to samples
    def burn_in(self, steps: int) -> int:
        """Leading steps of a run not counted as stationary (IH only; 0 for the others)."""
        return int(steps) if self.average_cost else 0

    def exits(self, arrivals):
        """The arrivals that end a run: ``arrivals`` (a bool mask of entries into 𝒯) under FE,
        none under the other formulations (there 𝒯 is an ordinary set of states)."""
        return arrivals & self.first_exit

    def discounts(self, length: int) -> torch.Tensor:
        """ḡ^t for t = 0..length−1 (ones except under IHD)."""
        return self.gbar ** torch.arange(length, dtype=torch.float64)

    def visit_weights(self, active: torch.Tensor, burn_in: int = 0) -> torch.Tensor:
        """Monte-Carlo weight (B, L) of each source x_t of B runs, whose per-state sums estimate
        the visitation μ of MATH.md §4: γ^t / B (IHD, unnormalised), 1 / B for every visit before
        exit (FE), 1 / (B (L − burn-in)) after the burn-in (IH, the stationary distribution)."""
        B, L = active.shape
        w = active.to(torch.float64) / B
        if self.average_cost:
            keep = torch.arange(L) >= burn_in
            return w * keep / max(1, L - burn_in)
        return w * self.discounts(L)

    def per_run_cost(self, cost: torch.Tensor, burn_in: int = 0,
                     terminal: torch.Tensor | None = None) -> torch.Tensor:
        """Each run's realised objective from its step costs ``cost`` (B, L) (0 after an exit):
        Σ_t γ^t c_t (IHD), Σ_t c_t plus the ``terminal`` value reached (FE, FH), or the average
        cost after the burn-in (IH)."""
        L = cost.shape[1]
        if self.average_cost:
            keep = torch.arange(L) >= burn_in
            return (cost * keep).sum(1) / max(1, L - burn_in)
        runs = (cost * self.discounts(L)).sum(1)
        return runs if terminal is None or self.discounted else runs + terminal

    def horizon_for(self, tail: float) -> int:
        """IHD: the steps after which γ^t < ``tail`` (the truncated part of J is below that
        fraction); not defined for the undiscounted formulations."""
        if not self.discounted:
            raise ValueError(f"horizon_for is for the discounted formulation, not {self.name}")
        return int(math.ceil(math.log(tail) / math.log(self.gbar)))

    # ------------------------------------------------------------------ display
    def __str__(self) -> str:
        return self.name

    def __repr__(self) -> str:
        return f"Formulation({self.name!r}" + (f", gamma={self.gamma})" if self.discounted else ")")

    def __eq__(self, other) -> bool:
        if isinstance(other, str):
            raise TypeError(f"compare a Formulation by its attributes (first_exit, discounted, average_cost) "
                            f"or its .name, not with the string {other!r}")
        if not isinstance(other, Formulation):
            return NotImplemented
        return (self.name, self.gamma) == (other.name, other.gamma)

    def __hash__(self) -> int:
        return hash((self.name, self.gamma))
