"""Subtraction-free LU (Grassmann–Taksar–Heyman elimination) of sparse M-matrices, in band form.

The exact solvers' systems are A = I − P̂ (or its z-space relatives) with P̂ ≥ 0 and row sums of
A equal to exit rates e ≥ 0 that are known to full relative precision (summed from the edges,
docs/MATH.md §2). Eliminating on the diagonal in any order keeps that structure: each Schur
complement's off-diagonals stay ≤ 0 and its rows keep exit rates ≥ 0, so GTH **recomputes each
pivot as exit + Σ|off|** instead of subtracting, and every update adds numbers of one sign. The
factors, and the solutions of A x = b for b ≥ 0 (forward and back substitution also add terms of
one sign), are then accurate *componentwise* to a small multiple of n·ε whatever A's condition
number: a chain whose exit takes 10³⁰ steps is solved as accurately as one that exits at once,
where a pivoting LU loses everything (its error grows like ε × the expected exit time).

Sparse matrices are eliminated in a band: the states are renumbered by reverse Cuthill–McKee,
which keeps fill-in inside the bandwidth β (a ring: β = 2; a w × h grid: β ≈ w; an expander:
β ≈ n, i.e. dense). Storage is n(2β + 1) doubles and work ~ Σ_k min(β, n − k)² multiply-adds,
compiled by numba: a 2500-state ring factors in microseconds, a dense 2500-state system in a few
seconds. ``gth_plan`` says beforehand whether a system is within ``GTH_MAX_WORK`` and
``GTH_MAX_BYTES``, so callers pick GTH by its cost, not by a state count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.sparse.csgraph import reverse_cuthill_mckee

GTH_MAX_WORK = 1e10        # multiply-adds of one factorisation (~10 s compiled; a dense 2500: 5e9)
GTH_MAX_BYTES = 2 ** 30    # band storage of one factorisation


class GTHZeroPivot(ArithmeticError):
    """A Schur-complement row with no exit: the chain restricted to these states never leaves."""


@dataclass
class GTHPlan:
    perm: np.ndarray           # new index → old index (reverse Cuthill–McKee or the given order)
    beta: int                  # bandwidth after the renumbering
    work: float                # multiply-adds of the factorisation
    nbytes: int                # band storage

    @property
    def feasible(self) -> bool:
        return self.work <= GTH_MAX_WORK and self.nbytes <= GTH_MAX_BYTES


def _bandwidth(A: sp.coo_matrix, where: np.ndarray) -> int:
    return int(np.abs(where[A.row] - where[A.col]).max(initial=0))


def gth_plan(A: sp.spmatrix) -> GTHPlan:
    """The renumbering (reverse Cuthill–McKee, or the given order where its band is narrower)
    and the cost of a band GTH factorisation of ``A``."""
    n = A.shape[0]
    coo = sp.coo_matrix(A)
    off = coo.row != coo.col
    coo = sp.coo_matrix((np.ones(int(off.sum())), (coo.row[off], coo.col[off])), shape=A.shape)
    identity = np.arange(n)
    best_perm, best_beta = identity, _bandwidth(coo, identity)
    if best_beta > 2 and n > 2:
        perm = np.asarray(reverse_cuthill_mckee(coo.tocsr(), symmetric_mode=False), dtype=np.int64)
        where = np.empty(n, dtype=np.int64)
        where[perm] = identity
        beta = _bandwidth(coo, where)
        if beta < best_beta:
            best_perm, best_beta = perm, beta
    reach = np.minimum(best_beta, n - 1 - np.arange(n)).astype(np.float64)
    return GTHPlan(perm=best_perm, beta=best_beta, work=float((reach * reach).sum()),
                   nbytes=8 * n * (2 * best_beta + 1))


@njit(cache=True)
def _factor(W, e, beta):   # pragma: no cover (compiled)
    """In place: W[i, β + j − i] = |A_ij| (off-diagonal magnitudes), e = exit rates. On return
    W[k, β] is U's pivot, W[k, β + j − k] (j > k) U's |off-diagonals| and W[i, β + k − i]
    (k < i) L's |multipliers|. Returns the first zero pivot's index, or −1."""
    n = e.size
    for k in range(n):
        hi = min(n, k + beta + 1)
        piv = e[k]
        for j in range(k + 1, hi):
            piv += W[k, beta + j - k]
        if not piv > 0.0:
            return k
        W[k, beta] = piv
        for i in range(k + 1, hi):
            a = W[i, beta + k - i]
            if a == 0.0:
                continue
            l = a / piv
            W[i, beta + k - i] = l
            for j in range(k + 1, hi):
                if j != i:
                    W[i, beta + j - i] += l * W[k, beta + j - k]
            e[i] += l * e[k]          # the share of row i's mass that exits through k
    return -1


@njit(cache=True)
def _solve(W, beta, b, transpose):   # pragma: no cover (compiled)
    """x with A x = b (or Aᵀ x = b) for b ≥ 0, every step a sum of non-negative terms."""
    n = b.size
    x = b.copy()
    if not transpose:        # L y = b, then U x = y
        for i in range(n):
            s = x[i]
            for k in range(max(0, i - beta), i):
                s += W[i, beta + k - i] * x[k]
            x[i] = s
        for k in range(n - 1, -1, -1):
            s = x[k]
            for j in range(k + 1, min(n, k + beta + 1)):
                s += W[k, beta + j - k] * x[j]
            x[k] = s / W[k, beta]
    else:                    # Aᵀ = Uᵀ Lᵀ: Uᵀ w = b, then Lᵀ x = w
        for j in range(n):
            s = x[j]
            for k in range(max(0, j - beta), j):
                s += W[k, beta + j - k] * x[k]
            x[j] = s / W[j, beta]
        for k in range(n - 1, -1, -1):
            s = x[k]
            for i in range(k + 1, min(n, k + beta + 1)):
                s += W[i, beta + k - i] * x[i]
            x[k] = s
    return x


class GTHFactors:
    """Band GTH factors of an M-matrix ``A`` whose row sums are ``exit_rate`` (given to full
    relative precision, not recomputed from A's rounded diagonal, which carries no information
    where the exit rate is below ε)."""

    def __init__(self, A: sp.spmatrix, exit_rate: np.ndarray, plan: GTHPlan | None = None):
        n = A.shape[0]
        self.plan = plan if plan is not None else gth_plan(A)
        if not self.plan.feasible:
            raise MemoryError(f"GTH on {n} unknowns needs bandwidth {self.plan.beta}: {self.plan.work:.2g} "
                              f"operations and {self.plan.nbytes / 2**20:.0f} MiB, beyond its caps")
        perm, beta = self.plan.perm, self.plan.beta
        where = np.empty(n, dtype=np.int64)
        where[perm] = np.arange(n)
        coo = sp.coo_matrix(A)
        off = coo.row != coo.col
        r, c, d = where[coo.row[off]], where[coo.col[off]], coo.data[off]
        if np.any(d > 0):
            raise ValueError("GTH needs an M-matrix: an off-diagonal entry is positive")
        W = np.zeros((n, 2 * beta + 1))
        np.add.at(W, (r, beta + c - r), -d)
        e = np.asarray(exit_rate, dtype=np.float64)[perm].copy()
        if np.any(e < 0) or not np.all(np.isfinite(e)):
            raise ValueError("GTH needs exit rates ≥ 0")
        k = _factor(W, e, beta)
        if k >= 0:
            raise GTHZeroPivot(f"GTH: the chain restricted to these {n} states never exits "
                               f"(zero pivot at state {int(perm[k])})")
        self.W, self.n = W, n

    def solve(self, b: np.ndarray, transpose: bool = False) -> np.ndarray:
        """x = A⁻¹ b (or A⁻ᵀ b); b is split into its signs so each solve adds terms of one sign."""
        perm, beta = self.plan.perm, self.plan.beta
        b = np.asarray(b, dtype=np.float64)
        out = np.zeros(self.n)
        for sign in (1.0, -1.0):
            part = np.maximum(sign * b, 0.0)
            if not part.any():
                continue
            with np.errstate(over="ignore", invalid="ignore"):   # past float64: the caller flags it
                out[perm] += sign * _solve(self.W, beta, np.ascontiguousarray(part[perm]), transpose)
        return out


@njit(cache=True)
def _lse_row(first, W, row, lo, hi, beta, offset, lx):   # pragma: no cover (compiled)
    """log(e^first + Σ_{j∈[lo, hi)} W[row, β + j − offset] e^{lx[j]}), with W's entries ≥ 0."""
    top = first
    for j in range(lo, hi):
        w = W[row, beta + j - offset]
        if w > 0.0 and lx[j] > -np.inf:
            t = np.log(w) + lx[j]
            if t > top:
                top = t
    if top == -np.inf:
        return -np.inf
    s = np.exp(first - top)
    for j in range(lo, hi):
        w = W[row, beta + j - offset]
        if w > 0.0 and lx[j] > -np.inf:
            s += np.exp(np.log(w) + lx[j] - top)
    return top + np.log(s)


@njit(cache=True)
def _solve_log(W, beta, log_b):   # pragma: no cover (compiled)
    """log x with A x = b, from log b (−inf where b = 0): the substitutions of ``_solve`` with
    every sum a logsumexp of non-negative terms, so x may span any range (z = e^{−v} with v
    of 10⁵ nats) without a scaling guess."""
    n = log_b.size
    lx = log_b.copy()
    for i in range(n):
        lx[i] = _lse_row(lx[i], W, i, max(0, i - beta), i, beta, i, lx)
    for k in range(n - 1, -1, -1):
        lx[k] = _lse_row(lx[k], W, k, k + 1, min(n, k + beta + 1), beta, k, lx) - np.log(W[k, beta])
    return lx


def solve_log(factors: "GTHFactors", log_b: np.ndarray) -> np.ndarray:
    """log A⁻¹b for b = e^{log_b} ≥ 0 (see ``_solve_log``)."""
    perm = factors.plan.perm
    out = np.empty(factors.n)
    out[perm] = _solve_log(factors.W, factors.plan.beta, np.ascontiguousarray(np.asarray(log_b, np.float64)[perm]))
    return out
