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
def _update(i, indptr, indices, log_p0, q, v, g, rho):   # pragma: no cover (compiled)
    """State i's log-space Bellman update from its successors' current values."""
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
            return c - (m + math.log(s)) if s > 0.0 else v[i]
        return c - (m + math.log(s)) + math.log1p(-stay)
    return c - (m + math.log(s))


@njit(cache=True)
def _sweep(order, indptr, indices, log_p0, q, v, g, rho, fixed):   # pragma: no cover (compiled)
    biggest = 0.0
    for k in range(order.size):
        i = order[k]
        if fixed[i]:
            continue
        new = _update(i, indptr, indices, log_p0, q, v, g, rho)
        d = abs(new - v[i])
        if d > biggest:
            biggest = d
        v[i] = new
    return biggest


@njit(cache=True)
def _ref_rho(indptr, indices, log_p0, q, v, ref):   # pragma: no cover (compiled)
    """Average cost: with v(ref) = 0, ref's own Bellman equation gives ρ."""
    m = -math.inf
    for e in range(indptr[ref], indptr[ref + 1]):
        a = log_p0[e] - v[indices[e]]
        if a > m:
            m = a
    s = 0.0
    for e in range(indptr[ref], indptr[ref + 1]):
        s += math.exp(log_p0[e] - v[indices[e]] - m)
    return q[ref] - (m + math.log(s))


@njit(cache=True)
def _march(indptr, indices, log_p0, q, v, g, fixed, ref, tol, width, max_updates, patience):   # pragma: no cover
    """Sweeps over a window of ``width`` consecutive states (in rank order) that slides up the
    ranking as its leading states settle; the window doubles when it stops moving. Returns
    (ρ, state updates, whether the window reached the last state)."""
    n = q.size
    lo, stuck, updates, rho = 0, 0, 0, 0.0
    while lo < n:
        if width >= n or updates > max_updates:
            return rho, updates, False
        hi = min(n, lo + width)
        if ref >= 0:
            rho = _ref_rho(indptr, indices, log_p0, q, v, ref)
        for i in range(lo, hi):
            if not fixed[i]:
                v[i] = _update(i, indptr, indices, log_p0, q, v, g, rho)
        if ref >= 0:
            rho = _ref_rho(indptr, indices, log_p0, q, v, ref)
        settled = hi         # the first state, from lo, that still moved in the backward pass
        for i in range(hi - 1, lo - 1, -1):
            if fixed[i]:
                continue
            new = _update(i, indptr, indices, log_p0, q, v, g, rho)
            if not abs(new - v[i]) <= tol * max(1.0, abs(new)):   # also catches nan
                settled = i
            v[i] = new
        updates += 2 * (hi - lo)
        if settled > lo:
            lo, stuck = settled, 0
        else:
            stuck += 1
            if stuck >= patience:
                width, stuck = 2 * width, 0
    return rho, updates, True


@njit(cache=True)
def _tree_levels(order, pred):   # pragma: no cover (compiled)
    level = np.zeros(pred.size, dtype=np.int64)
    for k in range(1, order.size):       # parents come before children in breadth-first order
        i = order[k]
        level[i] = level[pred[i]] + 1
    return level


def tree_depth(order: np.ndarray, pred: np.ndarray) -> int:
    """The depth of a breadth-first tree (``scipy.sparse.csgraph.breadth_first_order``'s
    order and predecessors) grown from a super-source joined to the targets: the largest
    number of steps from a state to its nearest target."""
    if order.size <= 1:
        return 0
    return int(_tree_levels(order.astype(np.int64), pred.astype(np.int64)).max()) - 1


def stay_cost(indptr, indices, log_p0, q) -> np.ndarray:
    """Average cost: q(x) − log P0(x|x), the average cost of the policy that stays at x forever
    (+inf without a self-loop; q where no state has one). Its minimiser pins the differential
    values: ρ* is at most its minimum, and a state whose stay is nearly as cheap as ρ* is one
    the optimal chain dwells in, so that pinning it keeps the iteration's ρ from running
    above that bound (where the cheapest state by q does not, the sweeps stalled at residual
    ~1 on rings with q ∈ (1, 10))."""
    row = np.repeat(np.arange(q.size), np.diff(indptr))
    loop = indices == row
    if not loop.any():
        return q
    cost = np.full(q.size, np.inf)
    cost[row[loop]] = q[row[loop]] - log_p0[loop]
    return cost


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


# Marching (docs/MATH.md §2b): where the exits (IH: the cheapest states) lie many hops deep,
# the sweeps' information travels a bounded number of hops per sweep wherever the policy is
# diffusive (measured, IH on a 10⁶-state open grid: ~7 cells per sweep, 1084 full sweeps),
# and the states behind that front have settled. A window that follows the front updates only
# the states that still move: 90 state updates per state there instead of 1084.
MARCH_MIN_DEPTH = 100       # march only where the targets are at least this many hops deep
MARCH_WIDTH_LEVELS = 30     # first window: about this many hop levels' worth of states
MARCH_PATIENCE = 10         # double sweeps without progress before the window doubles
MARCH_BUDGET = 150          # state updates per state before the march gives up to full sweeps
MARCH_TOL = 0.01            # the window settles states to this fraction of the final tolerance

NEWTON_SWITCH = 1e-6   # IH: Newton takes over once a double sweep changes v by less than this (relative)
NEWTON_AFTER = 60      # ... or after this many double sweeps


def sweep_solve(problem, formulation, gamma: float | None, v0: np.ndarray, *, tol: float = 1e-12,
                max_sweeps: int = 20000, rank: np.ndarray | None = None, newton_after: int | None = None,
                depth: int = 0):
    """Symmetric ordered Gauss–Seidel value iteration from ``v0``: states renumbered by
    ``rank`` (default: v0; a proxy for v* such as the cheapest-path cost), swept forward
    (downhill information travels outward in one sweep) and backward in turn, Anderson-
    accelerated for IHD. Returns (v, ρ, sweeps, Newton steps); stops when a double sweep changes no value
    by more than ``tol`` × max(1, max|v|). IH hands over to Newton steps
    (:class:`_AverageCostNewton`) after at most ``newton_after`` double sweeps (default
    ``NEWTON_AFTER``; 0: from v0 itself). First exit and average cost first *march*
    (:func:`_march`) where ``depth``, the number of hops from the farthest state to the
    targets that ``rank`` measures distance to, is at least ``MARCH_MIN_DEPTH``; the full
    sweeps then start from the marched values. The sweep count returned counts a march's
    state updates as sweeps' worth (updates / n)."""
    formulation = Formulation.of(formulation, gamma)
    g = formulation.gbar
    perm, inv, indptr, indices, log_p0 = _renumbered(problem, np.asarray(v0 if rank is None else rank))
    q = problem.q.numpy()[perm]
    fixed = (problem.terminal.numpy()[perm].copy() if formulation.first_exit
             else np.zeros(problem.n, dtype=bool))
    v = np.array(v0, dtype=np.float64)[perm]
    v[fixed] = q[fixed]
    rho = 0.0
    ref = int(np.argmin(stay_cost(indptr, indices, log_p0, q))) if formulation.average_cost else -1
    if ref >= 0:
        fixed[ref] = True
        v -= v[ref]
    forward = np.arange(problem.n)
    backward = forward[::-1].copy()
    marched = 0
    if depth >= MARCH_MIN_DEPTH and not formulation.discounted:
        width = max(64, int(MARCH_WIDTH_LEVELS * problem.n / depth))
        w = v.copy()
        # settle each state well below tol, so that the full sweeps after it have little to do
        _, updates, _ = _march(indptr, indices, log_p0, q, w, g, fixed, ref, MARCH_TOL * tol, width,
                               MARCH_BUDGET * problem.n, MARCH_PATIENCE)
        marched = -(-updates // problem.n)
        if np.all(np.isfinite(w)):   # else the full sweeps start from v0 as before
            v = w

    def ref_rho(v):
        # relative value iteration: v(ref) stays 0 and its own Bellman equation gives ρ
        return _ref_rho(indptr, indices, log_p0, q, v, ref)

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
                v, rho, sweeps = polished, rho_n, marched + 2 * (it - 1)
                break
            v = polished
            continue
        gv, rho = double_sweep(v)
        f = gv - v
        size = float(np.abs(f).max())
        if not np.isfinite(size):    # diverged: hand back what it had, marked as such
            v[:] = np.nan
            sweeps = marched + 2 * it
            break
        if size <= tol * max(1.0, float(np.abs(gv).max())):
            v, sweeps = gv, marched + 2 * it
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
    return out, rho, sweeps, newton_steps, marched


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
