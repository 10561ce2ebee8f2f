"""The dense GTH elimination the exact evaluator used before the band version (exact/gth.py),
kept verbatim so that ``benchmarks/gth.py`` can measure both in one run. Not used by the package."""

from __future__ import annotations

import numpy as np


class NumericalError(RuntimeError):
    pass


def gth_factor(A: np.ndarray, exit_prob: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LU of the M-matrix A = I − P̂ by Grassmann–Taksar–Heyman elimination.

    A's off-diagonal entries are ≤ 0 and its row sums are the exit probabilities
    ``exit_prob`` ≥ 0 (given, not recomputed). Each pivot is recomputed as exit + Σ|off| of
    its Schur-complement row, and every update adds numbers of one sign, so L and U are
    accurate componentwise whatever the conditioning. Returns L (unit lower) and U.
    """
    S = A.astype(np.float64, copy=True)
    e = exit_prob.astype(np.float64, copy=True)
    m = S.shape[0]
    L = np.eye(m)
    U = np.zeros((m, m))
    np.fill_diagonal(S, 0.0)   # diagonals are always recomputed
    for k in range(m):
        piv = e[k] - S[k, k + 1:].sum()          # S off-diagonals are ≤ 0
        if piv <= 0:
            raise NumericalError("GTH: the chain restricted to these states never exits (zero pivot)")
        U[k, k] = piv
        U[k, k + 1:] = S[k, k + 1:]
        l = S[k + 1:, k] / piv                    # ≤ 0
        L[k + 1:, k] = l
        S[k + 1:, k + 1:] -= np.outer(l, S[k, k + 1:])   # adds non-positive terms off the diagonal
        e[k + 1:] -= l * e[k]                     # adds non-negative terms
        idx = np.arange(k + 1, m)
        S[idx, idx] = 0.0
    return L, U


def gth_solve(L: np.ndarray, U: np.ndarray, b: np.ndarray, transpose: bool = False) -> np.ndarray:
    """Solve with GTH factors; b is split into its signs so each triangular solve is
    subtraction-free."""
    from scipy.linalg import solve_triangular
    out = np.zeros_like(b, dtype=np.float64)
    for sign in (1.0, -1.0):
        part = np.maximum(sign * b, 0.0)
        if not part.any():
            continue
        if transpose:   # Aᵀ = Uᵀ Lᵀ
            y = solve_triangular(U, part, trans="T", lower=False, check_finite=False)
            x = solve_triangular(L, y, trans="T", lower=True, unit_diagonal=True, check_finite=False)
        else:
            y = solve_triangular(L, part, lower=True, unit_diagonal=True, check_finite=False)
            x = solve_triangular(U, y, lower=False, check_finite=False)
        with np.errstate(over="ignore", invalid="ignore"):   # values past float64: the caller flags them
            out += sign * x
    return out


