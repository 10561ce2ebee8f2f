"""Sparse M-matrix systems for the exact solvers: one factorisation (or AMG hierarchy),
solves with A and Aᵀ, each answer checked by its own residual.

Every system here is a nonsingular M-matrix (I − P̂ with P̂ ≥ 0 substochastic, and its
shifted relatives). Backends, tried in turn by ``"auto"``:

* ``krylov``: a short BiCGSTAB run without preconditioner (a probe that ends itself when it
  stops gaining), for systems that are well conditioned already: discounted ones (every
  row's exit rate is at least 1 − γ) and expanders.
* ``ordered`` (where an order is known): restarted GMRES, right-preconditioned by one
  forward Gauss–Seidel sweep in ``SparseSystem.order`` (increasing value for A, the reverse
  for Aᵀ). Where the policy moves downhill in value the matrix is nearly triangular in that
  order: 35–40 iterations on a 10⁴–10⁵-state grid under a near-optimal policy. Each sweep
  carries an error across one uphill step only, so on a 10⁶-state grid (paths of ~2000
  steps, ~12 % of them uphill) it stalls and ends itself.
* ``amg``: classical (Ruge–Stüben) algebraic multigrid from pyamg, one V-cycle per iteration
  of the same GMRES (``AMG_OWN_GMRES``; else pyamg's BiCGSTAB/GMRES), for large systems where
  the LU fills in (2-D stencils at 10⁶ states). Warm-starts from ``x0``.
* ``direct``: a sparse LU (SuperLU) with diagonal pivots. Elimination on the diagonal is
  stable for M-matrices and, unlike row pivoting, keeps the *componentwise* accuracy that
  solutions spanning hundreds of orders of magnitude (z = e^{−v}) need. Each solve is
  followed by iterative refinement until the componentwise backward error is at rounding.
  It factors under an address-space cap (``LU_MEMORY_FRACTION`` of the memory available):
  a fill-in that would exhaust memory (expanders: 10⁵ states) raises
  ``FactorizationTooLarge`` instead of getting the process killed.

An iterative answer is accepted only when its max-norm residual is at rounding and its
componentwise backward error is at most ``ITERATIVE_ACCEPT`` (after a few Gauss–Seidel
sweeps, which give small entries their relative digits back); otherwise the next backend runs.
``solve`` records ``backward_error`` (componentwise: max |b − Ax| / (|A||x| + |b|)) so the
caller can tell a verified answer from a doubtful one.
"""

from __future__ import annotations

import math
import resource

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl
from numba import njit

DIRECT_MAX_N = 200_000     # above this many unknowns "auto" uses AMG before the LU
KRYLOV_MIN_N = 2_000       # above this, "auto" tries a short Krylov run first
KRYLOV_MAXITER = 150
ITERATIVE_ACCEPT = 1e-12   # componentwise backward error an iterative answer must reach
REFINE_STEPS = 4
ROUNDING = 1e-14           # componentwise backward error counted as rounding
UNDERFLOW = 1e-290         # componentwise checks stop where doubles lose digits (2.2e-308 · 1e18)
AMG_OWN_GMRES = True       # AMG preconditions this module's GMRES (one V-cycle per iteration)
AMG_TOL = 1e-13            # AMG's acceptance: ‖b − Ax‖∞ ≤ AMG_TOL · max(‖b‖∞, ‖|A||x|‖∞)


GMRES_RESTART = 60         # Krylov vectors kept (fewer above 3·10⁶ unknowns: memory)
GMRES_MAXITER = 400        # total inner iterations of one GMRES solve
GMRES_CHECK_EVERY = 5      # it looks for the rounding floor this often, and ends itself
GMRES_MIN_GAIN = 0.1       # unless the residual shrank this much over the last GMRES_WINDOW
GMRES_WINDOW = 30          # iterations (AMG on a 10⁶-state grid gains 1.2× in its first 10)
LU_MEMORY_FRACTION = 0.7   # the LU may use at most this share of the memory available


class SingularSystemError(RuntimeError):
    """The LU met a zero pivot: the M-matrix is singular to working precision."""


class FactorizationTooLarge(RuntimeError):
    """The sparse LU's fill-in would exhaust the memory (it was stopped before it could)."""


@njit(cache=True)
def _gs_sweep(order, indptr, indices, data, r, z, forward):   # pragma: no cover (compiled)
    """One in-place Gauss–Seidel sweep on A z = r, visiting ``order`` forward or backward."""
    m = order.size
    for k in range(m):
        i = order[k] if forward else order[m - 1 - k]
        s = r[i]
        d = 0.0
        for e in range(indptr[i], indptr[i + 1]):
            j = indices[e]
            if j == i:
                d += data[e]
            else:
                s -= data[e] * z[j]
        z[i] = s / d


def gs_preconditioner(A: sp.csr_matrix, order: np.ndarray):
    """z = (D − L)⁻¹ r: one forward Gauss–Seidel sweep from zero in ``order`` (L: the part of
    A below the diagonal in that order). Exact where A is triangular in that order."""
    A = sp.csr_matrix(A)
    indptr, indices, data = A.indptr, A.indices, A.data
    order = np.ascontiguousarray(order, dtype=np.int64)

    def apply(r):
        z = np.zeros_like(r)
        _gs_sweep(order, indptr, indices, data, np.ascontiguousarray(r), z, True)
        return z
    return apply


class _Stalled(Exception):
    pass


def gmres(matvec, precond, b: np.ndarray, x0: np.ndarray | None = None, abs_matvec=None,
          restart: int | None = None, maxiter: int = GMRES_MAXITER, check_every: int = GMRES_CHECK_EVERY,
          min_gain: float = GMRES_MIN_GAIN, window: int = GMRES_WINDOW,
          floor: float = 1e-14) -> tuple[np.ndarray, int]:
    """Restarted GMRES, right-preconditioned (its residual estimate is the true ‖b − Ax‖₂),
    Gram–Schmidt twice, Givens rotations.

    Stops when the residual is at the rounding floor, ‖r‖₂ ≤ ``floor``·‖|A||x| + |b|‖₂ and
    ‖r‖∞ ≤ ``floor``·max(‖b‖∞, ‖|A||x|‖∞) (|A| applied by ``abs_matvec``; without it,
    ‖r‖₂ ≤ ``floor``·‖b‖₂), looked at every ``check_every`` iterations;
    raises ``_Stalled`` when the last ``window`` iterations shrank the residual by less than
    ``min_gain`` short of that floor, or after ``maxiter`` iterations.
    Returns (x, iterations)."""
    n = b.size
    if restart is None:
        restart = int(min(GMRES_RESTART, max(20, 2e8 // max(n, 1))))
    x = np.zeros(n) if x0 is None else np.array(x0, dtype=np.float64)
    bnorm = float(np.linalg.norm(b)) or 1e-300
    absb = np.abs(b)

    def at_floor(x, res):
        """The 2-norm estimate first (cheap), then the max norm, which is what the callers
        accept: ‖b − Ax‖∞ ≤ floor·max(‖b‖∞, ‖|A||x|‖∞)."""
        if abs_matvec is None:
            return res <= floor * bnorm
        ax = abs_matvec(np.abs(x))
        if res > floor * float(np.linalg.norm(ax + absb)):
            return False
        return float(np.abs(b - matvec(x)).max()) <= floor * max(float(absb.max()), float(ax.max()))

    its, seen = 0, {}          # residual at each look, by iteration
    while True:
        r = b - matvec(x) if its or x0 is not None else b.copy()
        beta = float(np.linalg.norm(r))
        if not math.isfinite(beta):
            raise _Stalled
        if at_floor(x, beta):
            return x, its
        if its >= maxiter:
            raise _Stalled
        seen.setdefault(its, beta)
        V = np.empty((restart + 1, n))
        Z = np.empty((restart, n))
        H = np.zeros((restart + 1, restart))
        cs, sn = np.zeros(restart), np.zeros(restart)
        g = np.zeros(restart + 1)
        g[0] = beta
        V[0] = r / beta
        k, done = 0, False

        def update(k):
            y = np.linalg.solve(np.triu(H[:k, :k]), g[:k]) if k else np.zeros(0)
            return x + y @ Z[:k]
        while k < restart and its < maxiter:
            Z[k] = precond(V[k])
            w = matvec(Z[k])
            for _ in range(2):           # classical Gram–Schmidt, twice (as stable as modified)
                h = V[:k + 1] @ w
                w -= h @ V[:k + 1]
                H[:k + 1, k] += h
            H[k + 1, k] = float(np.linalg.norm(w))
            breakdown = not H[k + 1, k] > 0          # the Krylov space is invariant: x is exact
            if not breakdown:
                V[k + 1] = w / H[k + 1, k]
            for j in range(k):
                a, c = H[j, k], H[j + 1, k]
                H[j, k], H[j + 1, k] = cs[j] * a + sn[j] * c, -sn[j] * a + cs[j] * c
            d = math.hypot(H[k, k], H[k + 1, k])
            if d == 0.0 or not math.isfinite(d):
                raise _Stalled
            cs[k], sn[k] = H[k, k] / d, H[k + 1, k] / d
            H[k, k], H[k + 1, k] = d, 0.0
            g[k + 1] = -sn[k] * g[k]
            g[k] = cs[k] * g[k]
            k += 1
            its += 1
            res = abs(g[k])
            if breakdown:
                break
            if its % check_every == 0:
                trial = update(k)
                if at_floor(trial, res):
                    return trial, its
                seen[its] = res
                before = seen.get(its - window)
                if before is not None and res > min_gain * before:
                    raise _Stalled
        x = update(k)


PROBE_CHECK_EVERY = 25     # the Krylov probe looks at its residual this often ...
PROBE_MIN_GAIN = 1e-2      # ... and gives up unless each look finds it 100× smaller than the last
PROBE_NEAR_DONE = 1e-10    # (relative max-norm residual) or it is this close already


class _ProbeStalled(Exception):
    pass


def _probe_monitor(A, b):
    """BiCGSTAB callback that ends a probe which is not converging: on a 2-D grid's long
    random-walk systems the unpreconditioned run gains next to nothing in 150 iterations
    (measured: 80 s wasted per solve at 10⁶ states before AMG took over), where expanders
    and discounted systems gain orders of magnitude every 25."""
    bn = max(float(np.abs(b).max()), 1e-300)
    state = {"it": 0, "last": 1.0}

    def callback(x):
        state["it"] += 1
        if state["it"] % PROBE_CHECK_EVERY:
            return
        r = float(np.abs(b - A @ x).max()) / bn
        # near rounding there is nothing left to gain: only a run still far from it is ended
        if r > PROBE_NEAR_DONE and not r <= PROBE_MIN_GAIN * state["last"]:
            raise _ProbeStalled
        state["last"] = r
    return callback


class SparseSystem:
    def __init__(self, A: sp.spmatrix, method: str = "auto"):
        self.A = sp.csr_matrix(A)
        self.n = self.A.shape[0]
        if method not in ("auto", "direct", "amg", "krylov", "ordered"):
            raise ValueError(f"unknown linear solver {method!r}")
        # "auto": small systems go straight to the LU; larger ones try a short Krylov run first
        # (expanders and discounted systems converge in tens of iterations, where the LU fills
        # in), then the ordered GMRES where an order is known (downhill policies), then AMG
        # above DIRECT_MAX_N, and the LU last
        if method == "auto":
            self.backends = ["direct"] if self.n <= KRYLOV_MIN_N else \
                ["krylov", "ordered", "direct"] if self.n <= DIRECT_MAX_N else ["krylov", "ordered", "amg", "direct"]
        else:
            self.backends = [method] if method == "direct" else [method, "direct"]
        self._lu = None
        self._amg: dict[bool, object] = {}
        self._absA = None
        self._AT = None
        self._failed: set[tuple[str, bool]] = set()
        self.order: np.ndarray | None = None   # the ordered backend's sweep order for A (Aᵀ: reversed)
        self.backward_error = 0.0
        self.last_backend: str | None = None   # the backend whose answer the last solve returned
        self.iterations = 0                    # inner iterations of the last iterative answer

    # ------------------------------------------------------------------ backends
    def _factor(self):
        if self._lu is None:
            with _memory_cap(LU_MEMORY_FRACTION):
                try:
                    self._lu = spl.splu(self.A.tocsc(), permc_spec="COLAMD", diag_pivot_thresh=0.0)
                except MemoryError:
                    raise FactorizationTooLarge(
                        f"the sparse LU of a {self.n}-unknown system needs more memory than is available "
                        "(its fill-in: an expander-like graph)") from None
                except RuntimeError as e:   # "Factor is exactly singular", or SuperLU out of memory
                    if "memory" in str(e).lower():
                        raise FactorizationTooLarge(
                            f"the sparse LU of a {self.n}-unknown system needs more memory than is "
                            f"available ({e})") from None
                    raise SingularSystemError(str(e)) from None
        return self._lu

    def _hierarchy(self, transpose: bool):
        """The Ruge–Stüben hierarchy of A (or Aᵀ), or None where its coarsening breaks down
        (rows whose strong connections vanish give pyamg non-finite coarse operators)."""
        if transpose not in self._amg:
            import contextlib
            import io

            import pyamg
            A = self.A.T.tocsr() if transpose else self.A
            try:
                with contextlib.redirect_stdout(io.StringIO()), np.errstate(all="ignore"):
                    ml = pyamg.ruge_stuben_solver(A, max_coarse=500)
                coarse = ml.levels[-1].A
                if not np.all(np.isfinite(coarse.data)):
                    ml = None
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                ml = None
            self._amg[transpose] = ml
        return self._amg[transpose]

    # ------------------------------------------------------------------ checks
    def residual_check(self, x: np.ndarray, b: np.ndarray, transpose: bool) -> float:
        """Componentwise backward error of x (0 where both sides vanish)."""
        A = self.A.T if transpose else self.A
        if self._absA is None:
            self._absA = abs(self.A)
        absA = self._absA.T if transpose else self._absA
        r = np.abs(b - A @ x)
        # below UNDERFLOW the terms have lost relative precision to the floating-point format
        # itself (solutions spanning hundreds of orders of magnitude reach it): not a solve error
        denom = np.maximum(absA @ np.abs(x) + np.abs(b), UNDERFLOW)
        return float((r / denom).max()) if r.size else 0.0

    # ------------------------------------------------------------------ solve
    def solve(self, b: np.ndarray, transpose: bool = False, x0: np.ndarray | None = None) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if self.n == 0:
            self.backward_error = 0.0
            return b.copy()
        for backend in self.backends:
            if backend == "direct":
                break
            if (backend, transpose) in self._failed or backend == "ordered" and self.order is None \
                    and "ordered" not in self.backends[:1]:
                continue   # it did not converge on this matrix before (or has no order): do not pay for it
            x = self._solve_iterative(b, transpose, x0, backend)
            if x is not None:
                self.last_backend = backend
                return x
            if backend in ("krylov", "ordered"):
                self._failed.add((backend, transpose))
        self.last_backend = "direct"
        return self._solve_direct(b, transpose)

    def _solve_direct(self, b: np.ndarray, transpose: bool) -> np.ndarray:
        lu = self._factor()
        trans = "T" if transpose else "N"
        with np.errstate(all="ignore"):
            x = lu.solve(b, trans=trans)
            A = self.A.T if transpose else self.A
            for _ in range(REFINE_STEPS):
                if not np.all(np.isfinite(x)):
                    break
                self.backward_error = self.residual_check(x, b, transpose)
                if self.backward_error <= ROUNDING:
                    return x
                x = x + lu.solve(b - A @ x, trans=trans)
        self.backward_error = self.residual_check(x, b, transpose) if np.all(np.isfinite(x)) else np.inf
        return x

    def _abs(self, transpose: bool):
        if self._absA is None:
            self._absA = abs(self.A)
        return self._absA.T if transpose else self._absA

    def _transposed(self) -> sp.csr_matrix:
        if self._AT is None:
            self._AT = self.A.T.tocsr()
        return self._AT

    def _solve_ordered(self, b: np.ndarray, transpose: bool, x0: np.ndarray | None,
                       precond=None) -> np.ndarray | None:
        """GMRES preconditioned by an ordered Gauss–Seidel sweep (or by ``precond``: an AMG
        V-cycle); polished by a few more sweeps where the normwise answer misses the
        componentwise check."""
        A = self._transposed() if transpose else self.A
        order = np.arange(self.n) if self.order is None else self.order
        if transpose:
            order = order[::-1]
        order = np.ascontiguousarray(order, dtype=np.int64)
        try:
            with np.errstate(all="ignore"):
                absA = self._abs(transpose)
                x, its = gmres(lambda y: A @ y, precond or gs_preconditioner(A, order), b, x0=x0,
                               abs_matvec=lambda y: absA @ y)
        except (_Stalled, np.linalg.LinAlgError, ValueError, ArithmeticError):
            return None
        if not np.all(np.isfinite(x)):
            return None
        self.iterations = its
        scale = max(float(np.abs(b).max()), float((absA @ np.abs(x)).max()), 1e-300)
        if np.abs(b - A @ x).max() > AMG_TOL * scale:
            return None
        self.backward_error = self.residual_check(x, b, transpose)
        for _ in range(REFINE_STEPS):
            if self.backward_error <= ITERATIVE_ACCEPT:
                return x
            # each sweep recomputes every entry from its neighbours: the small entries that a
            # normwise solve leaves inaccurate get their relative digits back
            _gs_sweep(order, A.indptr, A.indices, A.data, b, x, True)
            _gs_sweep(order, A.indptr, A.indices, A.data, b, x, False)
            self.backward_error = self.residual_check(x, b, transpose)
        return x if self.backward_error <= ITERATIVE_ACCEPT else None

    def _solve_iterative(self, b: np.ndarray, transpose: bool, x0: np.ndarray | None,
                         backend: str) -> np.ndarray | None:
        if backend == "ordered":
            return self._solve_ordered(b, transpose, x0)
        if backend == "amg" and AMG_OWN_GMRES:
            ml = self._hierarchy(transpose)
            if ml is None:
                return None
            x = self._solve_ordered(b, transpose, x0, ml.aspreconditioner(cycle="V"))
            if x is not None:
                return x     # else pyamg's own Krylov loop below has its try
        A = self._transposed() if transpose else self.A
        if backend == "krylov":   # the jump-chain systems have unit diagonals: no preconditioner
            class _Plain:
                @staticmethod
                def solve(b, x0=None, tol=1e-14, maxiter=200, accel="bicgstab"):
                    return spl.bicgstab(A, b, x0=x0, rtol=tol, atol=0.0, maxiter=KRYLOV_MAXITER,
                                        callback=_probe_monitor(A, b))[0]
            ml = _Plain()
        else:
            ml = self._hierarchy(transpose)
            if ml is None:
                return None
        if self._absA is None:
            self._absA = abs(self.A)
        absA = self._absA.T if transpose else self._absA
        x = None if x0 is None else np.asarray(x0, dtype=np.float64)
        # a short unpreconditioned run is a probe (does it converge at all?): BiCGSTAB only;
        # AMG may also try GMRES
        for accel in (("bicgstab",) if backend == "krylov" else ("bicgstab", "gmres")):
            try:
                with np.errstate(all="ignore"):
                    x = ml.solve(b, x0=x, tol=1e-14, maxiter=200, accel=accel)
            except _ProbeStalled:
                return None
            except (ValueError, ArithmeticError, np.linalg.LinAlgError):
                x = None
                continue
            # normwise in the max norm, against the size of the terms that cancel
            scale = max(float(np.abs(b).max()), float((absA @ np.abs(x)).max()), 1e-300)
            if np.all(np.isfinite(x)) and np.abs(b - A @ x).max() <= AMG_TOL * scale:
                # normwise is not enough for solutions spanning orders of magnitude
                self.backward_error = self.residual_check(x, b, transpose)
                if self.backward_error <= ITERATIVE_ACCEPT:
                    return x
            if not np.all(np.isfinite(x)):
                x = None
        return None


class _memory_cap:
    """Cap the address space while the LU factors, so that a fill-in that would exhaust the
    memory makes SuperLU's allocation fail (an exception) instead of the kernel killing the
    process. The cap is the current size plus ``fraction`` of the memory available."""

    def __init__(self, fraction: float):
        self.fraction = fraction
        self.old = None

    def __enter__(self):
        try:
            with open("/proc/self/status") as f:
                vm = next(int(line.split()[1]) for line in f if line.startswith("VmSize:")) * 1024
            with open("/proc/meminfo") as f:
                avail = next(int(line.split()[1]) for line in f if line.startswith("MemAvailable:")) * 1024
            self.old = resource.getrlimit(resource.RLIMIT_AS)
            cap = vm + int(self.fraction * avail)
            if self.old[1] != resource.RLIM_INFINITY:
                cap = min(cap, self.old[1])
            resource.setrlimit(resource.RLIMIT_AS, (cap, self.old[1]))
        except (OSError, ValueError, StopIteration):   # no /proc (not Linux): no cap
            self.old = None
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            resource.setrlimit(resource.RLIMIT_AS, self.old)
        return False
