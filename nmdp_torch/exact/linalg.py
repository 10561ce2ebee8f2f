"""Sparse M-matrix systems for the exact solvers: one factorisation (or AMG hierarchy),
solves with A and Aᵀ, each answer checked by its own residual.

Every system here is a nonsingular M-matrix (I − P̂ with P̂ ≥ 0 substochastic, and its
shifted relatives). Two backends:

* ``direct``: a sparse LU (SuperLU) with diagonal pivots. Elimination on the diagonal is
  stable for M-matrices and, unlike row pivoting, keeps the *componentwise* accuracy that
  solutions spanning hundreds of orders of magnitude (z = e^{−v}) need. Each solve is
  followed by iterative refinement until the componentwise backward error is at rounding.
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

DIRECT_MAX_N = 200_000     # above this many unknowns "auto" uses AMG first
REFINE_STEPS = 4
ROUNDING = 1e-14           # componentwise backward error counted as rounding
AMG_TOL = 1e-13            # AMG's acceptance: ‖b − Ax‖∞ ≤ AMG_TOL · max(‖b‖∞, ‖|A||x|‖∞)


class SingularSystemError(RuntimeError):
    """The LU met a zero pivot: the M-matrix is singular to working precision."""


class SparseSystem:
    def __init__(self, A: sp.spmatrix, method: str = "auto"):
        self.A = sp.csr_matrix(A)
        self.n = self.A.shape[0]
        self.method = ("direct" if self.n <= DIRECT_MAX_N else "amg") if method == "auto" else method
        if self.method not in ("direct", "amg"):
            raise ValueError(f"unknown linear solver {method!r}")
        self._lu = None
        self._amg: dict[bool, object] = {}
        self._absA = None
        self.backward_error = 0.0
        self.used = self.method

    # ------------------------------------------------------------------ backends
    def _factor(self):
        if self._lu is None:
            try:
                self._lu = spl.splu(self.A.tocsc(), permc_spec="COLAMD", diag_pivot_thresh=0.0)
            except RuntimeError as e:   # "Factor is exactly singular"
                raise SingularSystemError(str(e)) from None
        return self._lu

    def _hierarchy(self, transpose: bool):
        if transpose not in self._amg:
            import pyamg
            A = self.A.T.tocsr() if transpose else self.A
            self._amg[transpose] = pyamg.ruge_stuben_solver(A, max_coarse=500)
        return self._amg[transpose]

    # ------------------------------------------------------------------ checks
    def residual_check(self, x: np.ndarray, b: np.ndarray, transpose: bool) -> float:
        """Componentwise backward error of x (0 where both sides vanish)."""
        A = self.A.T if transpose else self.A
        if self._absA is None:
            self._absA = abs(self.A)
        absA = self._absA.T if transpose else self._absA
        r = np.abs(b - A @ x)
        denom = absA @ np.abs(x) + np.abs(b)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(denom > 0, r / np.where(denom > 0, denom, 1.0), np.where(r > 0, np.inf, 0.0))
        return float(w.max()) if w.size else 0.0

    # ------------------------------------------------------------------ solve
    def solve(self, b: np.ndarray, transpose: bool = False, x0: np.ndarray | None = None) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if self.n == 0:
            self.backward_error = 0.0
            return b.copy()
        if self.method == "amg":
            x = self._solve_amg(b, transpose, x0)
            if x is not None:
                self.used = "amg"
                return x
        self.used = "direct"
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

    def _solve_amg(self, b: np.ndarray, transpose: bool, x0: np.ndarray | None) -> np.ndarray | None:
        ml = self._hierarchy(transpose)
        A = self.A.T.tocsr() if transpose else self.A
        if self._absA is None:
            self._absA = abs(self.A)
        absA = self._absA.T if transpose else self._absA
        x = None if x0 is None else np.asarray(x0, dtype=np.float64)
        for accel in ("bicgstab", "gmres"):
            with np.errstate(all="ignore"):
                x = ml.solve(b, x0=x, tol=1e-14, maxiter=200, accel=accel)
            # normwise in the max norm, against the size of the terms that cancel
            scale = max(float(np.abs(b).max()), float((absA @ np.abs(x)).max()), 1e-300)
            if np.all(np.isfinite(x)) and np.abs(b - A @ x).max() <= AMG_TOL * scale:
                self.backward_error = self.residual_check(x, b, transpose)
                return x
            if not np.all(np.isfinite(x)):
                x = None
        return None
