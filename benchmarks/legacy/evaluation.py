"""Exact evaluation of any policy on a tabular problem (MATH.md §2, §4).

A policy is given by its log-probabilities on P0's CSR edges (``log_pi``, shape (nnz,)),
so this layer needs nothing from ``policies``. Conventions:

* IHD: v = (I − γΠ)⁻¹ c_Π; μ = μ0 + γ μΠ (unnormalised discounted visits); J = μ0·v.
* FE: on non-terminal N, v_N = (I − Π_NN)⁻¹ (c_N + Π_N𝒯 v_𝒯) with v_𝒯 the terminal value
  (q for LMDPs, 0 for NMDPs); μ = expected visits to N before exit; m = μ0 + μΠ the
  occupancy (on terminals: μ0 plus the exit distribution); J = μ0·v.
* IH: μ the stationary distribution, ρ = μ·c_Π (the objective), v the differential value
  from v = c_Π − ρ + Πv with μ·v = 0.

c_Π(x) = q(x) + KL(Π(·|x) ‖ P0(·|x)) for LMDPs, Σ_{x'} Π(x'|x) q(x') for NMDPs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from nmdp_torch.problems.tabular import TabularProblem
from .linalg import SparseSystem


@dataclass
class PolicyEvaluation:
    v: torch.Tensor                  # (n,) value (IH: differential value, μ·v = 0)
    mu: torch.Tensor                 # (n,) visitation weights of MATH.md §4
    cost: torch.Tensor               # (n,) expected one-step cost c_Π
    objective: float                 # J
    occupancy: torch.Tensor | None = None  # FE: m = μ0 + μΠ
    rho: float | None = None         # IH: average cost


def step_cost(problem: TabularProblem, log_pi: torch.Tensor) -> torch.Tensor:
    """c_Π(x): expected one-step cost of each state under the policy."""
    pi = torch.exp(log_pi)
    n = problem.n
    if problem.cost_type == "lmdp":
        kl = torch.zeros(n, dtype=pi.dtype).index_add(0, problem.edge_row, pi * (log_pi - problem.log_p0))
        return problem.q + kl
    return torch.zeros(n, dtype=pi.dtype).index_add(0, problem.edge_row, pi * problem.q[problem.indices])


def kl_per_state(problem: TabularProblem, log_pi: torch.Tensor) -> torch.Tensor:
    pi = torch.exp(log_pi)
    return torch.zeros(problem.n, dtype=pi.dtype).index_add(0, problem.edge_row, pi * (log_pi - problem.log_p0))


def evaluate_policy(problem: TabularProblem, log_pi: torch.Tensor, formulation: str,
                    gamma: float | None = None, visitation: bool = True) -> PolicyEvaluation:
    """v, μ and J of the policy with edge log-probabilities ``log_pi``.

    ``visitation=False`` skips μ (one transposed solve) for IHD and FE when only v is needed.
    """
    log_pi = log_pi.detach().to(torch.float64)
    c = step_cost(problem, log_pi)
    Pi = problem.csr(torch.exp(log_pi))
    n = problem.n
    I = sp.identity(n, format="csr")
    cn, mu0 = c.numpy(), problem.mu0.numpy()
    t = torch.as_tensor
    if formulation == "ihd":
        system = SparseSystem(I - gamma * Pi)
        v = system.solve(cn)
        mu = system.solve(mu0, transpose=True) if visitation else np.full(n, np.nan)
        return PolicyEvaluation(t(v), t(mu), c, float(mu0 @ v))
    if formulation == "fe":
        N = problem.nonterminal.numpy()
        vT = problem.terminal_value().numpy()
        PiN = Pi[N]
        system = SparseSystem(sp.identity(N.size, format="csr") - PiN[:, N])
        v = vT.copy()
        v[N] = system.solve(cn[N] + PiN @ vT)
        mu = np.zeros(n)
        mu[N] = system.solve(mu0[N], transpose=True) if visitation else np.nan
        occupancy = mu0 + Pi.T @ mu
        return PolicyEvaluation(t(v), t(mu), c, float(mu0 @ v), occupancy=t(occupancy))
    if formulation == "ih":
        mu, v, rho = _average_cost(problem, Pi, cn)
        return PolicyEvaluation(t(v), t(mu), c, rho, rho=rho)
    raise ValueError(f"unknown formulation {formulation!r}")


def _average_cost(problem: TabularProblem, Pi: sp.csr_matrix, c: np.ndarray):
    """Stationary μ, average cost ρ and differential v for a unichain policy.

    Pin a recurrent state k: the stationary equations with μ_k = 1 and the Poisson
    equation with v_k = 0 share the matrix M = (I − Π) without row and column k.
    """
    n = problem.n
    k = recurrent_state(problem)
    keep = np.delete(np.arange(n), k)
    M = (sp.identity(n, format="csr") - Pi)[keep][:, keep]
    system = SparseSystem(M)
    mu = np.empty(n)
    mu[k] = 1.0
    mu[keep] = system.solve(np.asarray(Pi[k, keep].todense()).ravel(), transpose=True)
    mu /= mu.sum()
    rho = float(mu @ c)
    v = np.zeros(n)
    v[keep] = system.solve(c[keep] - rho)
    v -= mu @ v
    return mu, v, rho


def recurrent_state(problem: TabularProblem) -> int:
    """A state of the passive chain's single closed class (tilted policies share P0's graph)."""
    if "recurrent_state" not in problem.extras:
        from scipy.sparse import csgraph
        P = problem.scipy_P0()
        ncomp, labels = csgraph.connected_components(P, directed=True, connection="strong")
        P = P.tocoo()
        leaves = np.zeros(ncomp, dtype=bool)
        leaves[labels[P.row[labels[P.row] != labels[P.col]]]] = True
        closed = np.flatnonzero(~leaves)
        members = np.flatnonzero(labels == closed[0])
        problem.extras["recurrent_state"] = int(members[np.argmin(problem.q.numpy()[members])])
    return problem.extras["recurrent_state"]
