"""The infimum of an NMDP over tilted policies, for reporting optimality gaps.

With state cost only (ℓ(x, x') = q(x')) the tilted family Π ∝ P0 exp(−f) can put almost all
mass on any successor, so its infimum is the deterministic best-successor problem

    FE:  v(x) = min_{x' ∈ Next(x)} q(x') + v(x'),   v = 0 on terminals
    IHD: v(x) = min_{x'} q(x') + γ v(x')
    IH:  ρ + h(x) = min_{x'} q(x') + h(x')

which no tilted policy attains (MATH.md §5, "NMDP caveat"). Each is solved by a finite
algorithm, not by iterating to a tolerance (value iteration needed ~3e7 sweeps at
γ = 1 − 1e-6 and never met an absolute stopping spread with costs ~1e4):

* FE: a shortest path to the terminals, edge x → x' weighing q(x') (Dijkstra; Bellman–Ford
  where some q < 0, which refuses a negative cycle: the infimum is −∞ there);
* IHD and IH: policy iteration over deterministic successor choices (Howard), each choice
  evaluated exactly on its functional graph (every state's path ends in one cycle: the cycle's
  value in closed form, then back along the trees), a switch made only where it gains more
  than rounding. IH is the minimum mean cycle problem; its gain is that of the best cycle
  reachable from each state, and P0's one closed class fixes the infimum over tilted policies
  (whose long-run average lives there).

The answer's own Bellman residual is checked and reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from numba import njit
from scipy.sparse import csgraph

from ..formulation import Formulation
from ..problems.tabular import TabularProblem
from .evaluation import NumericalError

RESIDUAL_ACCEPT = 1e-12   # the answer's Bellman residual, relative to max(1, max|q|, max|v|)


@dataclass
class NMDPInfimum:
    v: torch.Tensor
    objective: float
    iterations: int
    residual: float


def _min_over_successors(problem: TabularProblem, values_on_edges: np.ndarray) -> np.ndarray:
    return np.minimum.reduceat(values_on_edges, problem.indptr.numpy()[:-1])


@njit(cache=True)
def _evaluate_choice(succ, w, gamma):   # pragma: no cover (compiled)
    """Exact value of the deterministic choice x → succ[x] with step cost w[x]: for γ < 1,
    v = w + γ v∘succ; for γ = 1, the gain g (mean of w on the cycle each path ends in) and the
    bias h = w − g + h∘succ with h = 0 at one node of each cycle."""
    n = succ.size
    state = np.zeros(n, np.int64)        # 0 unvisited, 1 on the current path, 2 done
    pos = np.zeros(n, np.int64)
    path = np.zeros(n, np.int64)
    v = np.zeros(n)
    g = np.zeros(n)
    if gamma < 1.0:
        log_gamma = math.log1p(-(1.0 - gamma))
    for s in range(n):
        if state[s] != 0:
            continue
        length = 0
        x = s
        while state[x] == 0:
            state[x] = 1
            pos[x] = length
            path[length] = x
            length += 1
            x = succ[x]
        end = length
        if state[x] == 1:                # a new cycle: path[pos[x]:length]
            start = pos[x]
            L = length - start
            if gamma < 1.0:
                total = 0.0
                discount = 1.0
                for k in range(L):
                    total += discount * w[path[start + k]]
                    discount *= gamma
                head = path[start]
                v[head] = total / -math.expm1(L * log_gamma)
                for k in range(L - 1, 0, -1):
                    y = path[start + k]
                    v[y] = w[y] + gamma * v[succ[y]]
            else:
                total = 0.0
                for k in range(L):
                    total += w[path[start + k]]
                gain = total / L
                head = path[start]
                g[head] = gain
                v[head] = 0.0
                for k in range(L - 1, 0, -1):
                    y = path[start + k]
                    g[y] = gain
                    v[y] = w[y] - gain + v[succ[y]]
            for k in range(start, length):
                state[path[k]] = 2
            end = start
        for k in range(end - 1, -1, -1):  # the tree part, from the cycle (or a done node) back
            y = path[k]
            if gamma < 1.0:
                v[y] = w[y] + gamma * v[succ[y]]
            else:
                g[y] = g[succ[y]]
                v[y] = w[y] - g[y] + v[succ[y]]
            state[y] = 2
    return v, g


@njit(cache=True)
def _greedy(indptr, indices, q, gamma, v, g, succ, tol):   # pragma: no cover (compiled)
    """Howard's improvement, in place: each state's best successor w.r.t. (g, v), kept unless
    another gains more than ``tol`` × the scale (γ < 1: q + γv; γ = 1: the lowest gain first,
    then q + h among successors of that gain). Returns how many choices changed."""
    n = indptr.size - 1
    scale = 1.0
    for x in range(n):
        scale = max(scale, abs(v[x]), abs(q[x]))
    changed = 0
    for x in range(n):
        cur = succ[x]
        best = cur
        if gamma < 1.0:
            best_val = q[cur] + gamma * v[cur]
            for e in range(indptr[x], indptr[x + 1]):
                y = indices[e]
                val = q[y] + gamma * v[y]
                if val < best_val - tol * scale:
                    best_val, best = val, y
        else:
            g_min = g[cur]
            gscale = 1.0
            for e in range(indptr[x], indptr[x + 1]):
                g_min = min(g_min, g[indices[e]])
                gscale = max(gscale, abs(g[indices[e]]))
            if g_min < g[cur] - tol * gscale:          # a cheaper cycle is reachable
                best_val = np.inf
                for e in range(indptr[x], indptr[x + 1]):
                    y = indices[e]
                    if g[y] <= g_min + tol * gscale and q[y] + v[y] < best_val:
                        best_val, best = q[y] + v[y], y
            else:
                best_val = q[cur] + v[cur]
                for e in range(indptr[x], indptr[x + 1]):
                    y = indices[e]
                    if g[y] <= g[cur] + tol * gscale and q[y] + v[y] < best_val - tol * scale:
                        best_val, best = q[y] + v[y], y
        if best != cur:
            succ[x] = best
            changed += 1
    return changed


@njit(cache=True)
def _gauss_seidel(indptr, indices, q, gamma, v):   # pragma: no cover (compiled)
    """One forward and one backward in-place sweep v(x) ← min(v(x), min_y q(y) + γ v(y)).
    From a supersolution (Tv ≤ v: the exact value of a choice) v stays one and only
    decreases, so the greedy choice w.r.t. it is no worse than the choice it came from
    (v_σ' ≤ v); along a chain it carries an improvement across every state in one sweep,
    where Howard's step moves it one state per iteration."""
    n = indptr.size - 1
    for sweep in range(2):
        for k in range(n):
            x = k if sweep == 0 else n - 1 - k
            for e in range(indptr[x], indptr[x + 1]):
                y = indices[e]
                val = q[y] + gamma * v[y]
                if val < v[x]:
                    v[x] = val


@njit(cache=True)
def _policy_iteration(indptr, indices, q, gamma, tol, max_iter, succ):   # pragma: no cover (compiled)
    """Howard's policy iteration for min over successors from the choice ``succ`` (γ < 1:
    discounted, each improvement preceded by Gauss–Seidel sweeps; γ = 1: mean payoff). Stops
    when no choice gains more than rounding; returns (v, g, iterations, −1 if it did not)."""
    n = indptr.size - 1
    w = np.empty(n)
    g = np.zeros(n)
    for it in range(1, max_iter + 1):
        for x in range(n):
            w[x] = q[succ[x]]
        v, g = _evaluate_choice(succ, w, gamma)
        if _greedy(indptr, indices, q, gamma, v, g, succ.copy(), tol) == 0:
            return v, g, it
        if gamma < 1.0:
            _gauss_seidel(indptr, indices, q, gamma, v)
        _greedy(indptr, indices, q, gamma, v, g, succ, tol)
    return v, g, -1


def _cheapest_successor(indptr: np.ndarray, indices: np.ndarray, q: np.ndarray) -> np.ndarray:
    rows = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
    order = np.lexsort((q[indices], rows))           # by row, then by q of the successor
    return indices[order[indptr[:-1]]].astype(np.int64)


def solve(problem: TabularProblem, formulation: Formulation | str, gamma: float | None = None, *,
          max_iter: int = 100_000) -> NMDPInfimum:
    formulation = Formulation.of(formulation, gamma)
    q = problem.q.numpy().astype(np.float64)
    indptr = problem.indptr.numpy().astype(np.int64)
    indices = problem.indices.numpy().astype(np.int64)
    n = problem.n
    scale = max(1.0, float(np.abs(q).max()))
    if formulation.first_exit:
        v, iterations = _first_exit(problem, q), 1
        with np.errstate(invalid="ignore"):
            res_v = _min_over_successors(problem, q[indices] + v[indices]) - v
        res_v[problem.terminal.numpy()] = 0.0
        objective = float(problem.mu0.numpy() @ v)
    elif formulation.discounted or formulation.average_cost:
        succ = _cheapest_successor(indptr, indices, q)
        if formulation.average_cost:
            # a discounted optimum near γ = 1 is average-optimal (Blackwell) or close to it: a
            # start from which Howard's mean-payoff steps are few
            _policy_iteration(indptr, indices, q, 1.0 - 1e-6, 1e-14, max_iter, succ)
        g1 = formulation.gamma if formulation.discounted else 1.0
        v, gain, iterations = _policy_iteration(indptr, indices, q, g1, 1e-14, max_iter, succ)
        if iterations < 0:
            raise NumericalError(f"NMDP infimum ({formulation}): policy iteration did not settle in {max_iter} "
                                 "iterations")
        if formulation.discounted:
            res_v = _min_over_successors(problem, q[indices] + g1 * v[indices]) - v
            objective = float(problem.mu0.numpy() @ v)
        else:
            closed = _closed_class(problem)
            rho = float(gain[closed].max())
            spread = float(gain[closed].max() - gain[closed].min())
            if spread > 1e-12 * max(1.0, abs(rho)) or float(gain.min()) < rho - 1e-12 * max(1.0, abs(rho)):
                raise NumericalError(f"NMDP average-cost infimum: states reach cycles cheaper (mean {gain.min():.6g}) "
                                     f"than P0's closed class's best ({rho:.6g}); no tilted policy stays on them, "
                                     "and their differential value is unbounded")
            res_v = _min_over_successors(problem, q[indices] + v[indices]) - v - rho
            v = v - v.mean()
            objective = rho
    else:
        raise ValueError(f"formulation {formulation} has no NMDP infimum here (fe, ihd, ih)")
    finite = np.isfinite(v)
    residual = float(np.abs(res_v[finite]).max(initial=0.0))
    bound = RESIDUAL_ACCEPT * max(scale, float(np.abs(v[finite]).max(initial=0.0)))
    if not (math.isfinite(objective) and residual <= bound):
        raise NumericalError(f"NMDP infimum ({formulation}) failed its own check: Bellman residual {residual:.3g}")
    return NMDPInfimum(torch.from_numpy(np.ascontiguousarray(v)), objective, int(iterations), residual)


def _first_exit(problem: TabularProblem, q: np.ndarray) -> np.ndarray:
    """v(x) = the cheapest path to a terminal, each step x → x' costing q(x'): shortest paths
    on the reversed graph from a source joined to every terminal (Bellman–Ford if some q < 0)."""
    n = problem.n
    terminal = problem.terminal.numpy()
    P = problem.scipy_P0().tocoo()
    loops = ~terminal[P.row] & (P.row == P.col) & (q[P.row] < 0)
    if loops.any():
        x = int(P.row[loops][0])
        raise NumericalError(f"NMDP first-exit infimum: staying at state {x} costs q = {q[x]:.6g} per step "
                             "for ever, so the infimum is −∞ (a cycle of negative total cost)")
    keep = ~terminal[P.row] & (P.row != P.col)           # terminals keep v = 0; loops of q ≥ 0 never help
    rows, cols = P.row[keep], P.col[keep]
    # reversed: x' → x with weight q(x'); node n is the source, joined to the terminals at cost 0
    src = np.concatenate([cols, np.full(int(terminal.sum()), n)])
    dst = np.concatenate([rows, np.flatnonzero(terminal)])
    weight = np.concatenate([q[cols], np.zeros(int(terminal.sum()))])
    G = sp.csr_matrix((weight, (src, dst)), shape=(n + 1, n + 1))
    if float(weight.min(initial=0.0)) >= 0:
        dist = csgraph.dijkstra(G, directed=True, indices=n)
    else:
        try:
            dist = csgraph.bellman_ford(G, directed=True, indices=n)
        except csgraph.NegativeCycleError:
            raise NumericalError("NMDP first-exit infimum: a cycle of negative total cost q can be followed "
                                 "for ever, so the infimum is −∞") from None
    v = dist[:n]
    v[terminal] = 0.0
    return v


def _closed_class(problem: TabularProblem) -> np.ndarray:
    """The states of P0's closed communicating classes (one, for a validated IH problem)."""
    P = problem.scipy_P0()
    ncomp, labels = csgraph.connected_components(P, directed=True, connection="strong")
    C = sp.coo_matrix(P)
    leaves = np.zeros(ncomp, bool)
    leaves[labels[C.row][labels[C.row] != labels[C.col]]] = True
    return ~leaves[labels]
