"""The infimum of an NMDP over tilted policies, for reporting optimality gaps.

With state cost only (ℓ(x, x') = q(x')) the tilted family Π ∝ P0 exp(−f) can put almost all
mass on any successor, so its infimum is the deterministic best-successor problem

    FE:  v(x) = min_{x' ∈ Next(x)} q(x') + v(x'),   v = 0 on terminals
    IHD: v(x) = min_{x'} q(x') + γ v(x')
    IH:  ρ + h(x) = min_{x'} q(x') + h(x')

which no tilted policy attains (MATH.md §5, "NMDP caveat"). Solved by value iteration
(relative value iteration with an aperiodicity mix for IH); meant for small problems.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..formulation import Formulation
from ..problems.tabular import TabularProblem


@dataclass
class NMDPInfimum:
    v: torch.Tensor
    objective: float
    iterations: int
    residual: float


def _min_over_successors(problem: TabularProblem, values_on_edges: np.ndarray) -> np.ndarray:
    return np.minimum.reduceat(values_on_edges, problem.indptr.numpy()[:-1])


def solve(problem: TabularProblem, formulation: Formulation | str, gamma: float | None = None, *,
          tol: float = 1e-12, max_iter: int = 1_000_000) -> NMDPInfimum:
    formulation = Formulation.of(formulation, gamma)
    q_next = problem.q.numpy()[problem.indices.numpy()]
    cols = problem.indices.numpy()
    n = problem.n
    v = np.zeros(n)
    terminal = problem.terminal.numpy()
    for it in range(1, max_iter + 1):
        if formulation.first_exit:
            new = _min_over_successors(problem, q_next + v[cols])
            new[terminal] = 0.0
        elif formulation.discounted:
            new = _min_over_successors(problem, q_next + formulation.gamma * v[cols])
        elif formulation.average_cost:
            Tv = _min_over_successors(problem, q_next + v[cols])
            diff = Tv - v
            if diff.max() - diff.min() < tol:
                rho = 0.5 * (diff.max() + diff.min())
                return NMDPInfimum(torch.from_numpy(v - v.mean()), float(rho), it,
                                   float(diff.max() - diff.min()))
            new = 0.5 * v + 0.5 * Tv   # aperiodicity transform: same gain, converges
            new -= new[0]
        else:
            raise ValueError(f"formulation {formulation} has no NMDP infimum here (fe, ihd, ih)")
        if not formulation.average_cost and np.abs(new - v).max() < tol * max(1.0, np.abs(new).max()):
            v = new
            return NMDPInfimum(torch.from_numpy(v), float(problem.mu0.numpy() @ v), it,
                               float(np.abs(new - v).max()))
        v = new
    raise RuntimeError(f"NMDP value iteration did not converge in {max_iter} iterations")
