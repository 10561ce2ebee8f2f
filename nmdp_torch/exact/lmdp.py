"""Exact optimal solutions of tabular LMDPs (MATH.md §2).

With z = exp(−v) and G[z](x) = Σ_{x'} P0(x'|x) z(x'):

* FE:  z_N = exp(−q_N) (P0_NN z_N + P0_N𝒯 exp(−q_𝒯)), one sparse linear solve.
* IH:  λ z = diag(exp(−q)) P0 z, the principal eigenvector; average cost c* = −log λ.
* IHD: z = exp(−q) ⊙ P0 z^γ, i.e. v = q − log G[exp(−γ v)], solved in log space.

The optimal policy is u*(x'|x) ∝ P0(x'|x) exp(−ḡ v*(x')) (ḡ = γ for IHD, 1 otherwise).

On large problems z underflows (v of a few hundred nats is e^{-700}), so every
formulation also has a log-space Newton solver, *soft policy iteration*: evaluate the
current tilted policy exactly (a sparse linear solve in v, no exponentials), re-tilt P0 by
exp(−ḡ v), repeat. It is Newton's method on the log-space Bellman equation and converges
in a handful of iterations. ``solve`` uses the z-space form where z is representable and
polishes with Newton steps until the Bellman residual is below ``tol``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
import torch
from scipy.sparse import csgraph

from ..problems.successors import segment_logsumexp
from ..problems.tabular import TabularProblem
from .evaluation import evaluate_policy, recurrent_state
from .linalg import SparseSystem

Z_MIN = 1e-250  # below this z-space solutions lose their digits to underflow


@dataclass
class Solution:
    v: torch.Tensor           # (n,) optimal value (IH: differential value with μ*·v = 0)
    tilt: torch.Tensor        # (n,) f* = ḡ v*, the optimal tilt (up to a constant)
    objective: float          # J* (FE/IHD: Σ μ0 v*, IH: c*)
    log_pi: torch.Tensor      # (nnz,) the optimal policy on P0's edges
    residual: float           # max |Bellman residual| (log space)
    iterations: int           # Newton (soft policy iteration) steps taken
    method: str
    rho: float | None = None  # IH: c*


def gbar(formulation: str, gamma: float | None) -> float:
    return float(gamma) if formulation == "ihd" else 1.0


def tilted_log_pi(problem: TabularProblem, f: torch.Tensor) -> torch.Tensor:
    """log Π(x'|x) of Π ∝ P0 exp(−f(x')) on every edge (logsumexp per row)."""
    logits = problem.log_p0 - f[problem.indices]
    return logits - segment_logsumexp(logits, problem.edge_row, problem.n)[problem.edge_row]


def bellman_residual(problem: TabularProblem, v: torch.Tensor, formulation: str,
                     gamma: float | None = None, rho: float | None = None) -> torch.Tensor:
    """Residual of the log-space Bellman equation at every relevant state.

    FE (non-terminal x): v − q + log G[e^{−v}];  IHD: v − q + log G[e^{−γv}];
    IH: v + c* − q + log G[e^{−v}].
    """
    g = gbar(formulation, gamma)
    logG = segment_logsumexp(problem.log_p0 - g * v[problem.indices], problem.edge_row, problem.n)
    r = v - problem.q + logG
    if formulation == "ih":
        r = r + rho
    if formulation == "fe":
        r = r[problem.nonterminal]
    return r


def solve(problem: TabularProblem, formulation: str, gamma: float | None = None, *,
          tol: float = 1e-12, max_newton: int = 100) -> Solution:
    """The optimal value, policy and objective of an LMDP (see module docstring)."""
    if problem.cost_type != "lmdp":
        raise ValueError("solve() is for LMDP costs; use exact.nmdp.solve for NMDPs")
    if formulation == "fe":
        v, method = _fe_z(problem)
    elif formulation == "ih":
        v, method = _ih_z(problem)
    elif formulation == "ihd":
        v, method = problem.q.clone(), "newton"
    else:
        raise ValueError(f"unknown formulation {formulation!r}")
    return _newton(problem, formulation, gamma, v, tol, max_newton, method)


def _fe_z(problem: TabularProblem) -> tuple[torch.Tensor, str]:
    """First exit in z space: one sparse linear solve. Falls back to Newton if z underflows."""
    N = problem.nonterminal.numpy()
    T = np.flatnonzero(problem.terminal.numpy())
    P = problem.scipy_P0()
    q = problem.q.numpy()
    eq = np.exp(-q[N])
    A = sp.identity(N.size, format="csr") - sp.diags(eq) @ P[N][:, N]
    b = eq * (P[N][:, T] @ np.exp(-q[T]))
    z = SparseSystem(A).solve(b)
    v = problem.q.clone()
    if np.all(z > Z_MIN):
        v[torch.from_numpy(N)] = torch.from_numpy(-np.log(z))
        return v, "z-linear-solve"
    # Underflow: start Newton from the cheapest deterministic paths instead.
    return _path_value(problem, problem.terminal.numpy()), "newton"


def _ih_z(problem: TabularProblem) -> tuple[torch.Tensor, str]:
    """Average cost in z space: principal eigenvector of diag(e^{−q}) P0."""
    G = (sp.diags(np.exp(-problem.q.numpy())) @ problem.scipy_P0()).tocsr()
    n = problem.n
    z = None
    if n <= 2:
        w, V = np.linalg.eig(G.toarray())
        z = np.abs(np.real(V[:, np.argmax(np.real(w))]))
    else:
        try:
            w, V = spl.eigs(G, k=1, which="LR", v0=np.ones(n), tol=1e-14, maxiter=20 * n)
            z = np.abs(np.real(V[:, 0]))
        except spl.ArpackNoConvergence:
            z = None
    if z is not None and np.all(z > Z_MIN * z.max()):
        v = -np.log(z / z.max())
        return torch.from_numpy(v), "eigenvector"
    q = problem.q.numpy()
    return _path_value(problem, q == q.min()), "newton"


def _passive_value(problem, formulation, gamma) -> torch.Tensor:
    return evaluate_policy(problem, problem.log_p0, formulation, gamma).v


def _path_value(problem: TabularProblem, targets: np.ndarray) -> torch.Tensor:
    """A starting point for Newton where z underflows: the cost of the cheapest deterministic
    path to ``targets``, each step x -> x' costing q(x) − log P0(x'|x) (the LMDP cost of moving
    there with certainty, an upper bound on v*). Dijkstra on the reversed graph; needs q ≥ 0,
    else the passive value is used."""
    q = problem.q.numpy()
    if q.min() < 0:
        return problem.q.clone()
    P = problem.scipy_P0().tocoo()
    n = problem.n
    w = q[P.row] - np.log(P.data) + 1e-300   # csgraph treats 0 weights as missing edges
    keep = P.row != P.col
    t = np.flatnonzero(targets)
    rows = np.concatenate([P.col[keep], np.full(t.size, n)])   # reversed: x' -> x
    cols = np.concatenate([P.row[keep], t])
    data = np.concatenate([w[keep], np.full(t.size, 1e-300)])
    G = sp.csr_matrix((data, (rows, cols)), shape=(n + 1, n + 1))
    d = csgraph.dijkstra(G, directed=True, indices=n)[:n]
    v = np.where(targets, q, d)
    return torch.from_numpy(np.where(np.isfinite(v), v, q.max() * n))


def _newton(problem, formulation, gamma, v, tol, max_newton, method) -> Solution:
    """Soft policy iteration: Π ← P0 exp(−ḡ v) normalised, v ← exact value of Π."""
    g = gbar(formulation, gamma)
    scale = max(1.0, float(v.abs().max()))
    it = 0
    rho = None
    if formulation == "ih":
        rho = evaluate_policy(problem, tilted_log_pi(problem, g * v), "ih").rho
    res = bellman_residual(problem, v, formulation, gamma, rho).abs().max().item()
    while res > tol * scale and it < max_newton:
        ev = evaluate_policy(problem, tilted_log_pi(problem, g * v), formulation, gamma, visitation=False)
        v, rho = ev.v, ev.rho
        it += 1
        res = bellman_residual(problem, v, formulation, gamma, rho).abs().max().item()
        scale = max(1.0, float(v.abs().max()))
    log_pi = tilted_log_pi(problem, g * v)
    ev = evaluate_policy(problem, log_pi, formulation, gamma, visitation=False)
    if formulation == "ih":
        v = ev.v  # normalised so that μ*·v = 0
    method = method if it == 0 else f"{method}+newton" if method != "newton" else "newton"
    return Solution(v=v, tilt=g * v, objective=ev.objective, log_pi=log_pi, residual=res,
                    iterations=it, method=method, rho=ev.rho)
