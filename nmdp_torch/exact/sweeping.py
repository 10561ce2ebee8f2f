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


NEWTON_SWITCH = 1e-6   # IH: Newton takes over once a double sweep changes v by less than this (relative)
NEWTON_AFTER = 60      # ... or after this many double sweeps


def sweep_solve(problem, formulation, gamma: float | None, v0: np.ndarray, *, tol: float = 1e-12,
                max_sweeps: int = 20000, rank: np.ndarray | None = None, newton_after: int | None = None):
    """Symmetric ordered Gauss–Seidel value iteration from ``v0``: states renumbered by
    ``rank`` (default: v0; a proxy for v* such as the cheapest-path cost), swept forward
    (downhill information travels outward in one sweep) and backward in turn, Anderson-
    accelerated for IHD. Returns (v, ρ, sweeps, Newton steps); stops when a double sweep changes no value
    by more than ``tol`` × max(1, max|v|). IH hands over to Newton steps
    (:class:`_AverageCostNewton`) after at most ``newton_after`` double sweeps (default
    ``NEWTON_AFTER``; 0: from v0 itself)."""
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
    newton_after = NEWTON_AFTER if newton_after is None else newton_after
    newton = _AverageCostNewton(indptr, indices, log_p0, q, ref) if ref >= 0 else None
    newton_steps = 0
    for it in range(1, max_sweeps // 2 + 1):
        if newton is not None and (it > newton_after or best <= NEWTON_SWITCH * max(1.0, float(np.abs(v).max()))):
            # average cost: the values near the cheap states settle diffusively (~1000 sweeps at
            # 10⁶ states); Newton steps with multigrid-preconditioned solves remove those smooth
            # errors (docs/MATH.md §2b). What they return is verified by the caller; if they
            # do not converge, the sweeps go on from their best iterate.
            polished, rho_n, ok, newton_steps = newton.polish(v, tol)
            newton = None
            if ok:
                v, rho, sweeps = polished, rho_n, 2 * (it - 1)
                break
            v = polished
            continue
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
    return out, rho, sweeps, newton_steps


class _AverageCostNewton:
    """Newton's method on the average-cost Bellman equation, docs/MATH.md §2b,

        B(v, ρ) = v + ρ − q + log Σ_{x'} P0(x'|x) e^{−v(x')} = 0,   v(ref) = 0,

    whose Jacobian is (I − Π, 1) with Π ∝ P0 e^{−v} the tilted policy: each step solves
    (I − Π) δv + δρ 1 = −B with δv(ref) = 0. Written off ref in jump-chain form (rows divided
    by the escape rate D = Σ_{x'≠x} Π(x'|x)), δv = a − δρ τ with (I − P̂) a = −B/D and
    (I − P̂) τ = 1/D (τ: expected time to reach ref), and ref's own row gives δρ. The solves
    are inexact (relative residual ``LINEAR_RTOL``): unpreconditioned BiCGSTAB where it
    converges (expanders: tens of iterations), else — only with ``USE_AMG`` — BiCGSTAB
    preconditioned by a Ruge–Stüben hierarchy built once and kept for the later steps (the
    policy hardly changes between them).
    τ is re-solved at every step, warm-started and loosely (``TAU_RTOL``; with the first
    step's τ kept, the steps diverged on a random graph).
    Arrays are those of the renumbered problem (:func:`_renumbered`).
    """

    LINEAR_RTOL = 1e-4
    PLAIN_FIRST = True  # try unpreconditioned BiCGSTAB before building the hierarchy
    # AMG-preconditioned steps converge (tested) but cost more than the sweeps they replace on
    # grids (measured, open grid, 10⁵ states, same load: 52 s against 19 s for sweeps alone;
    # 10⁶: 666 s at load 15 against 282 s at load 12), so by default a stalled BiCGSTAB
    # hands back to the sweeps
    USE_AMG = False
    TAU_RTOL = 1e-2     # τ only multiplies δρ, which is small once the sweeps have settled ρ
    MAX_STEPS = 10

    def __init__(self, indptr, indices, log_p0, q, ref):
        self.indptr, self.indices, self.log_p0, self.q, self.ref = indptr, indices, log_p0, q, ref
        n = q.size
        self.row = np.repeat(np.arange(n), np.diff(indptr))
        self.ml = None
        self.plain_failed = False

    def residual(self, v, rho):
        a = self.log_p0 - v[self.indices]
        m = np.maximum.reduceat(a, self.indptr[:-1])
        L = m + np.log(np.bincount(self.row, np.exp(a - m[self.row]), self.q.size))
        return v + rho - self.q + L, a - L[self.row]

    def _solve(self, A, b, rtol=None, x0=None):
        import scipy.sparse.linalg as spl
        rtol = self.LINEAR_RTOL if rtol is None else rtol
        bn = float(np.linalg.norm(b))
        if bn == 0.0:
            return np.zeros_like(b)

        def good(x):   # BiCGSTAB's own measure (2-norm), with room for its rounding
            return np.all(np.isfinite(x)) and float(np.linalg.norm(b - A @ x)) <= 10 * rtol * bn

        if self.PLAIN_FIRST and not self.plain_failed and self.ml is None:
            from .linalg import _probe_monitor, _ProbeStalled
            try:
                with np.errstate(all="ignore"):
                    x = spl.bicgstab(A, b, x0=x0, rtol=rtol, atol=0.0, maxiter=150,
                                     callback=_probe_monitor(A, b))[0]
                if good(x):
                    return x
            except _ProbeStalled:
                pass
            self.plain_failed = True
        if not self.USE_AMG:
            raise FloatingPointError("BiCGSTAB stalled on the Newton system")
        if self.ml is None:
            import contextlib
            import io

            import pyamg
            with contextlib.redirect_stdout(io.StringIO()), np.errstate(all="ignore"):
                self.ml = pyamg.ruge_stuben_solver(A, max_coarse=500)
            if not np.all(np.isfinite(self.ml.levels[-1].A.data)):
                raise FloatingPointError("AMG coarsening broke down")
        with np.errstate(all="ignore"):
            x = spl.bicgstab(A, b, x0=x0, rtol=rtol, atol=0.0, maxiter=100, M=self.ml.aspreconditioner())[0]
        if not good(x):
            raise FloatingPointError("the Newton system's solve did not converge")
        return x

    def polish(self, v, tol):
        """Newton steps from v (v(ref) = 0). Returns (v, ρ, converged, steps): the best
        iterate, whether its Bellman residual reached ``tol`` × max(1, max|v|), and the number
        of steps taken."""
        import scipy.sparse as sp
        ref, n = self.ref, self.q.size
        rho = 0.0
        B, _ = self.residual(v, rho)
        rho = -B[ref]                     # ref's own equation, as in the sweeps
        B, log_pi = self.residual(v, rho)
        size = float(np.abs(B).max())
        best = (size, v, rho)
        tau = None
        col, row = self.indices, self.row
        off = (row != col)
        inside = off & (row != ref) & (col != ref)
        steps = 0
        for _ in range(self.MAX_STEPS):
            if size <= tol * max(1.0, float(np.abs(v).max())):
                return v, rho, True, steps
            pi = np.exp(log_pi)
            D = np.bincount(row[off], pi[off], n)
            if not np.all(D > 0):
                break                      # a state the policy never leaves: no jump chain
            A = sp.identity(n, format="csr") - sp.csr_matrix(
                (pi[inside] / D[row[inside]], (row[inside], col[inside])), shape=(n, n))
            try:
                rhs = -B / D
                rhs[ref] = 0.0
                a = self._solve(A, rhs)
                t = 1.0 / D
                t[ref] = 0.0
                tau = self._solve(A, t, rtol=self.TAU_RTOL, x0=tau)
            except FloatingPointError:
                break
            s, e = self.indptr[ref], self.indptr[ref + 1]
            w = np.where(col[s:e] != ref, pi[s:e], 0.0)
            drho = (-B[ref] + w @ a[col[s:e]]) / (1.0 + w @ tau[col[s:e]])
            v = v + (a - drho * tau)
            v[ref] = 0.0
            rho = rho + drho
            steps += 1
            B, log_pi = self.residual(v, rho)
            size = float(np.abs(B).max())
            if not np.isfinite(size) or size > 1e3 * best[0]:   # from a poor start it may rise first
                break
            if size < best[0]:
                best = (size, v, rho)
        size, v, rho = best
        return v, rho, size <= tol * max(1.0, float(np.abs(v).max())), steps
