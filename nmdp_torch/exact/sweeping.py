"""Ordered Gauss–Seidel value iteration in log space ("fast sweeping") for large LMDPs.

The log-space Bellman operator (docs/MATH.md §2)

    v(x) = q(x) − ρ − log Σ_{x'} P0(x'|x) exp(−ḡ v(x'))      (ρ = 0 except for IH)

is applied state by state *in place*, visiting states in increasing order of the current v.
The optimal policy moves mostly downhill in v, so one sweep in that order carries the
values from the exits (or the cheapest states) outward the way Dijkstra's algorithm does,
where Jacobi-style value iteration needs as many sweeps as the longest path. Each state's
self-loop is solved exactly for ḡ = 1: e^{−v} = e^{−q+ρ}(P0(x|x) e^{−v} + S) gives
v = q − ρ − log S + log1p(−P0(x|x) e^{−q+ρ}).

It needs no linear algebra, so it reaches 10⁶–10⁷ states in seconds where a sparse LU fills
in; the caller verifies the Bellman residual of what it returns (``lmdp.solve``), and falls
back to Newton's method if the sweeps stall.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..formulation import Formulation


@njit(cache=True)
def _sweep(order, indptr, indices, log_p0, q, v, g, rho, fixed):   # pragma: no cover (compiled)
    biggest = 0.0
    for k in range(order.size):
        i = order[k]
        if fixed[i]:
            continue
        m = -math.inf
        self_lp = -math.inf
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if j == i and g == 1.0:
                self_lp = log_p0[e]
                continue
            a = log_p0[e] - g * v[j]
            if a > m:
                m = a
        s = 0.0
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if j == i and g == 1.0:
                continue
            s += math.exp(log_p0[e] - g * v[j] - m)
        c = q[i] - rho
        if g == 1.0 and self_lp > -math.inf:
            stay = math.exp(self_lp - c)
            if stay >= 1.0 or s == 0.0:     # staying is free: this update cannot be solved locally
                new = c - (m + math.log(s)) if s > 0.0 else v[i]
            else:
                new = c - (m + math.log(s)) + math.log1p(-stay)
        else:
            new = c - (m + math.log(s))
        d = abs(new - v[i])
        if d > biggest:
            biggest = d
        v[i] = new
    return biggest


def _renumbered(problem, rank: np.ndarray):
    """P0's CSR arrays with the states renumbered in increasing ``rank``: sweeping them in
    index order then follows the ranking *and* reads memory sequentially."""
    perm = np.argsort(rank, kind="stable")
    inv = np.empty_like(perm)
    inv[perm] = np.arange(perm.size)
    indptr = problem.indptr.numpy()
    deg = np.diff(indptr)[perm]
    new_ptr = np.zeros(perm.size + 1, dtype=np.int64)
    np.cumsum(deg, out=new_ptr[1:])
    # edge ids of the old rows, in the new row order
    starts = np.repeat(indptr[:-1][perm] - new_ptr[:-1], deg)
    edges = np.arange(new_ptr[-1]) + starts
    return perm, inv, new_ptr, inv[problem.indices.numpy()[edges]], problem.log_p0.numpy()[edges]


def sweep_solve(problem, formulation, gamma: float | None, v0: np.ndarray, *, tol: float = 1e-12,
                max_sweeps: int = 20000, rank: np.ndarray | None = None):
    """Symmetric ordered Gauss–Seidel value iteration from ``v0``: states renumbered by
    ``rank`` (default: v0; a proxy for v* such as the cheapest-path cost), swept forward
    (downhill information travels outward in one sweep) and backward in turn, Anderson-
    accelerated for IHD. Returns (v, ρ, sweeps); stops when a double sweep changes no value
    by more than ``tol`` × max(1, max|v|)."""
    formulation = Formulation.of(formulation, gamma)
    g = formulation.gbar
    perm, inv, indptr, indices, log_p0 = _renumbered(problem, np.asarray(v0 if rank is None else rank))
    q = problem.q.numpy()[perm]
    fixed = (problem.terminal.numpy()[perm].copy() if formulation.first_exit
             else np.zeros(problem.n, dtype=bool))
    v = np.array(v0, dtype=np.float64)[perm]
    v[fixed] = q[fixed]
    rho = 0.0
    ref = int(np.argmin(q)) if formulation.average_cost else -1
    if ref >= 0:
        fixed[ref] = True
        v -= v[ref]
    forward = np.arange(problem.n)
    backward = forward[::-1].copy()

    def ref_rho(v):
        # relative value iteration: v(ref) stays 0 and its own Bellman equation gives ρ
        s, e = indptr[ref], indptr[ref + 1]
        a = log_p0[s:e] - v[indices[s:e]]
        m = a.max()
        return q[ref] - (m + math.log(np.exp(a - m).sum()))

    def double_sweep(v):
        """One forward and one backward sweep from v (a copy): the fixed-point map."""
        w = v.copy()
        r = ref_rho(w) if ref >= 0 else 0.0
        _sweep(forward, indptr, indices, log_p0, q, w, g, r, fixed)
        r = ref_rho(w) if ref >= 0 else 0.0
        _sweep(backward, indptr, indices, log_p0, q, w, g, r, fixed)
        return w, r

    # Anderson acceleration of the double sweep (depth ``memory``), restarted whenever it
    # does not shrink the fixed-point residual: plain sweeps are the safe fallback
    # (measured: 4× fewer sweeps for discounting, where plain sweeps contract only by ~γ;
    # none for first exit and average cost, where the ordering already carries the values)
    memory, dF, dG = (5 if formulation.discounted else 0), [], []
    sweeps, g_prev, f_prev, best = max_sweeps, None, None, math.inf
    for it in range(1, max_sweeps // 2 + 1):
        gv, rho = double_sweep(v)
        f = gv - v
        size = float(np.abs(f).max())
        if not np.isfinite(size):    # diverged: hand back what it had, marked as such
            v[:] = np.nan
            sweeps = 2 * it
            break
        if size <= tol * max(1.0, float(np.abs(gv).max())):
            v, sweeps = gv, 2 * it
            break
        if size > best * 0.999 and dF:    # no progress: forget the history
            dF.clear(), dG.clear()
        best = min(best, size)
        if f_prev is not None and memory:
            dF.append(f - f_prev), dG.append(gv - g_prev)
            if len(dF) > memory:
                dF.pop(0), dG.pop(0)
        f_prev, g_prev = f, gv
        if dF:
            F = np.stack(dF, axis=1)
            coef = np.linalg.lstsq(F, f, rcond=None)[0]
            v = gv - np.stack(dG, axis=1) @ coef
            v[fixed] = gv[fixed]
        else:
            v = gv
    out = np.empty_like(v)
    out[perm] = v
    return out, rho, sweeps
