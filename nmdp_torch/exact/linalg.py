"""Sparse M-matrix systems for the exact solvers: one factorisation (or AMG hierarchy),
solves with A and Aᵀ, each answer checked by its own residual.

Every system here is a nonsingular M-matrix (I − P̂ with P̂ ≥ 0 substochastic, and its
shifted relatives). Two backends:

* ``direct``: a sparse LU (SuperLU) with diagonal pivots. Elimination on the diagonal is
  stable for M-matrices and, unlike row pivoting, keeps the *componentwise* accuracy that
  solutions spanning hundreds of orders of magnitude (z = e^{−v}) need. Each solve is
  followed by iterative refinement until the componentwise backward error is at rounding.
* ``krylov``: BiCGSTAB without preconditioner, for systems that are strongly diagonally
  dominant already (discounted: every row's exit rate is at least 1 − γ).
* ``amg``: classical (Ruge–Stüben) algebraic multigrid from pyamg as the preconditioner of a
  Krylov method, for large systems where the LU fills in (2-D stencils at 10⁶ states). It
  warm-starts from ``x0`` (the previous Newton iterate's value) and is accepted only when
  the max-norm residual check passes; otherwise the LU takes over.

``solve`` records ``backward_error`` (componentwise: max |b − Ax| / (|A||x| + |b|)) so the
caller can tell a verified answer from a doubtful one.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

DIRECT_MAX_N = 200_000     # above this many unknowns "auto" uses AMG before the LU
KRYLOV_MIN_N = 2_000       # above this, "auto" tries a short Krylov run first
KRYLOV_MAXITER = 150
ITERATIVE_ACCEPT = 1e-12   # componentwise backward error an iterative answer must reach
REFINE_STEPS = 4
ROUNDING = 1e-14           # componentwise backward error counted as rounding
UNDERFLOW = 1e-290         # componentwise checks stop where doubles lose digits (2.2e-308 · 1e18)
AMG_TOL = 1e-13            # AMG's acceptance: ‖b − Ax‖∞ ≤ AMG_TOL · max(‖b‖∞, ‖|A||x|‖∞)


class SingularSystemError(RuntimeError):
    """The LU met a zero pivot: the M-matrix is singular to working precision."""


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
        if method not in ("auto", "direct", "amg", "krylov"):
            raise ValueError(f"unknown linear solver {method!r}")
        # "auto": small systems go straight to the LU; larger ones try a short Krylov run
        # first (expanders and discounted systems converge in tens of iterations, where the LU
        # fills in), then AMG above DIRECT_MAX_N, and the LU last
        if method == "auto":
            self.backends = ["direct"] if self.n <= KRYLOV_MIN_N else \
                ["krylov", "direct"] if self.n <= DIRECT_MAX_N else ["krylov", "amg", "direct"]
        else:
            self.backends = [method] if method == "direct" else [method, "direct"]
        self._lu = None
        self._amg: dict[bool, object] = {}
        self._absA = None
        self._krylov_failed = False
        self.backward_error = 0.0
        self.last_backend: str | None = None   # the backend whose answer the last solve returned

    # ------------------------------------------------------------------ backends
    def _factor(self):
        if self._lu is None:
            try:
                self._lu = spl.splu(self.A.tocsc(), permc_spec="COLAMD", diag_pivot_thresh=0.0)
            except RuntimeError as e:   # "Factor is exactly singular"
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
            if backend == "krylov" and self._krylov_failed:
                continue   # it did not converge on this matrix before: do not pay for it again
            x = self._solve_iterative(b, transpose, x0, backend)
            if x is not None:
                self.last_backend = backend
                return x
            if backend == "krylov":
                self._krylov_failed = True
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

    def _solve_iterative(self, b: np.ndarray, transpose: bool, x0: np.ndarray | None,
                         backend: str) -> np.ndarray | None:
        A = self.A.T.tocsr() if transpose else self.A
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
