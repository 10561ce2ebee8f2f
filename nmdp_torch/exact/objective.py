"""The exact objective J(θ) as a float64 function that autograd can differentiate.

Dense linear algebra on purpose: this is the independent reference that every
infinite-horizon gradient estimator is tested against (MATH.md §2 conventions), so it
shares nothing with them beyond the policy's log-probabilities. For n up to a few
thousand states.
"""

from __future__ import annotations

import torch

from ..formulation import Formulation
from ..problems.tabular import TabularProblem

MAX_DENSE_N = 5000


def dense_policy(problem: TabularProblem, log_pi: torch.Tensor) -> torch.Tensor:
    n = problem.n
    Pi = torch.zeros(n, n, dtype=log_pi.dtype)
    return Pi.index_put((problem.edge_row, problem.indices), torch.exp(log_pi))


def exact_objective(problem: TabularProblem, log_pi: torch.Tensor, formulation: Formulation | str,
                    gamma: float | None = None) -> torch.Tensor:
    """J of the policy with edge log-probabilities ``log_pi`` (differentiable)."""
    formulation = Formulation.of(formulation, gamma)
    n = problem.n
    if n > MAX_DENSE_N:
        raise ValueError(f"exact_objective is dense; n={n} > {MAX_DENSE_N}")
    Pi = dense_policy(problem, log_pi)
    pi = torch.exp(log_pi)
    if problem.cost_type == "lmdp":
        c = problem.q + torch.zeros(n, dtype=pi.dtype).index_add(0, problem.edge_row,
                                                                 pi * (log_pi - problem.log_p0))
    else:
        c = Pi @ problem.q
    I = torch.eye(n, dtype=Pi.dtype)
    if formulation.discounted:
        v = torch.linalg.solve(I - formulation.gamma * Pi, c)
        return problem.mu0 @ v
    if formulation.first_exit:
        N = problem.nonterminal
        T = torch.nonzero(problem.terminal).squeeze(-1)
        vT = problem.terminal_value()[T]
        PiN = Pi[N]
        v_N = torch.linalg.solve(I[: N.numel(), : N.numel()] - PiN[:, N], c[N] + PiN[:, T] @ vT)
        return problem.mu0[N] @ v_N + problem.mu0[T] @ vT
    if formulation.average_cost:
        # μ(I − Π) = 0 with one equation replaced by Σμ = 1 (any one: the chain is unichain).
        A = (I - Pi).T.clone()
        A[0] = 1.0
        b = torch.zeros(n, dtype=Pi.dtype)
        b[0] = 1.0
        mu = torch.linalg.solve(A, b)
        return mu @ c
    raise ValueError(f"formulation {formulation} has no exact objective here (fe, ihd, ih)")
