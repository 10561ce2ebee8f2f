"""Batched on-policy rollouts on tabular problems, all on torch.

A rollout is a pure function of (policy, problem, seed stream): pass a generator from
:func:`nmdp_torch.seeding.generator` (seed, "rollout", rank, iteration) and the same
trajectories come back, on any worker, after any resume.

Sampling a successor of B states at once: with Π's CSR values p and within-row cumulative
sums, the keys ``row + cumsum_in_row`` increase along the whole edge array, so one
``searchsorted`` of ``x + u`` finds every next edge (inverse CDF), O(B log nnz) per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..formulation import Formulation
from ..problems.tabular import TabularProblem


@dataclass
class Trajectories:
    states: torch.Tensor   # (B, L+1) long: x_0 .. x_L (absorbed runs repeat their terminal)
    active: torch.Tensor   # (B, L) bool: transition t left a live non-terminal state
    burn_in: int = 0       # IH: leading steps not counted as stationary visits
    exited: torch.Tensor | None = None  # (B,) first exit: the run reached a terminal state

    @property
    def num_transitions(self) -> int:
        return int(self.active.sum())

    def visit_weights(self, formulation: Formulation | str, gamma: float | None = None) -> torch.Tensor:
        """Monte-Carlo weight of each source state x_t (B, L), whose per-state sums estimate μ
        (:meth:`Formulation.visit_weights`)."""
        return Formulation.of(formulation, gamma).visit_weights(self.active, self.burn_in)


class EdgeSampler:
    """Draws successors of a fixed policy given by its CSR edge log-probabilities."""

    def __init__(self, problem: TabularProblem, log_pi: torch.Tensor):
        p = torch.exp(log_pi.detach())
        csum = torch.cumsum(p, 0)
        start = problem.indptr[:-1]
        before = torch.where(start > 0, csum[(start - 1).clamp(min=0)], torch.zeros_like(csum[:1]).expand(problem.n))
        within = csum - before[problem.edge_row]
        self.keys = problem.edge_row.to(torch.float64) + within
        self.total = within[problem.indptr[1:] - 1]       # ≈ 1: each row's probability mass
        self.lo, self.hi = start, problem.indptr[1:] - 1
        self.indices = problem.indices

    def step(self, x: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        u = torch.rand(x.shape, generator=generator, dtype=torch.float64)
        e = torch.searchsorted(self.keys, x.to(torch.float64) + u * self.total[x], right=True)
        e = torch.minimum(torch.maximum(e, self.lo[x]), self.hi[x])
        return self.indices[e]


def sample_initial(problem: TabularProblem, num: int, generator: torch.Generator | None) -> torch.Tensor:
    return torch.multinomial(problem.mu0, num, replacement=True, generator=generator)


def sample_trajectories(problem: TabularProblem, log_pi: torch.Tensor, num: int, horizon: int,
                        formulation: Formulation | str, generator: torch.Generator | None = None, *,
                        burn_in: int = 0, start: torch.Tensor | None = None) -> Trajectories:
    """``num`` rollouts of at most ``horizon`` steps from μ0 (or ``start``).

    First exit stops a run at its first terminal state (and the whole batch once all have
    exited); the discounted and average-cost formulations run the full horizon.
    """
    sampler = EdgeSampler(problem, log_pi)
    x = sample_initial(problem, num, generator) if start is None else start.clone()
    fe = Formulation.of(formulation).first_exit
    live = ~problem.terminal[x] if fe else torch.ones(num, dtype=torch.bool)
    states, active = [x], []
    for _ in range(horizon):
        if fe and not bool(live.any()):
            break
        nxt = sampler.step(x, generator)
        if fe:
            nxt = torch.where(live, nxt, x)
        active.append(live)
        states.append(nxt)
        x = nxt
        if fe:
            live = live & ~problem.terminal[x]
    act = torch.stack(active, 1) if active else torch.zeros(num, 0, dtype=torch.bool)
    return Trajectories(torch.stack(states, 1), act, burn_in=burn_in, exited=~live if fe else None)
