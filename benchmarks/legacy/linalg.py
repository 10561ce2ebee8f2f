"""Sparse linear systems for exact solvers: one factorisation, solves with A and Aᵀ.

Small and medium systems use a sparse LU (SuperLU); above ``DIRECT_MAX_N`` unknowns an
iterative solver (BiCGSTAB, then GMRES) is tried first, since the systems here are
usually well conditioned (I − γΠ with γ < 1, or first exit under a policy that heads for
the exit), and the LU is the fallback when it does not converge within its residual check.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

DIRECT_MAX_N = 300_000
RTOL = 1e-13


class SparseSystem:
    def __init__(self, A: sp.spmatrix, method: str = "auto"):
        self.A = sp.csr_matrix(A)
        self.n = self.A.shape[0]
        self.method = ("direct" if self.n <= DIRECT_MAX_N else "iterative") if method == "auto" else method
        self._lu = None

    def _factor(self):
        if self._lu is None:
            # Every system here is a nonsingular M-matrix (I − γΠ, I − Π_NN and their scaled
            # and pinned variants): elimination on the diagonal is stable for it, and unlike
            # row pivoting it keeps the *componentwise* accuracy that solutions spanning
            # hundreds of orders of magnitude (z = e^{−v}) need.
            self._lu = spl.splu(self.A.tocsc(), permc_spec="COLAMD", diag_pivot_thresh=0.0)
        return self._lu

    def solve(self, b: np.ndarray, transpose: bool = False) -> np.ndarray:
        b = np.asarray(b, dtype=np.float64)
        if self.n == 0:
            return b.copy()
        if self.method == "iterative":
            x = self._iterative(b, transpose)
            if x is not None:
                return x
        try:
            return self._factor().solve(b, trans="T" if transpose else "N")
        except RuntimeError:  # singular: e.g. a policy under which some states never exit
            return np.full_like(b, np.inf)

    def _iterative(self, b: np.ndarray, transpose: bool) -> np.ndarray | None:
        A = self.A.T.tocsr() if transpose else self.A
        d = A.diagonal()
        M = sp.diags(np.where(d != 0, 1.0 / np.where(d != 0, d, 1.0), 1.0))
        scale = max(np.abs(b).max(), 1e-300)
        x, info = spl.bicgstab(A, b, rtol=RTOL, atol=0.0, maxiter=300, M=M)
        if info == 0 and np.all(np.isfinite(x)) and np.abs(A @ x - b).max() <= 1e-10 * scale:
            return x
        return None
