"""Band GTH elimination (nmdp_torch/exact/gth.py) against 60-digit mpmath on systems that no
pivoting LU can solve in float64."""

from __future__ import annotations

import mpmath as mp
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spl

from nmdp_torch.exact.gth import GTHFactors, GTHZeroPivot, gth_plan, solve_log


def nearly_closed_ring(n: int, seed: int, leak: float):
    """A shuffled ring of random rates (a random potential) whose only exit is a ``leak`` at
    one state: A = diag(rates out + exit) − rates, cond(A) ~ 1/leak × the crossing time."""
    rng = np.random.default_rng(seed)
    label = rng.permutation(n)                 # scrambled numbering: the band is found by RCM
    i = np.arange(n)
    right, left = rng.uniform(.05, 1, n), rng.uniform(.05, 1, n)
    rows = np.concatenate([label[i], label[i]])
    cols = np.concatenate([label[(i + 1) % n], label[(i - 1) % n]])
    rates = sp.csr_matrix((np.concatenate([right, left]), (rows, cols)), shape=(n, n))
    exit_rate = np.zeros(n)
    exit_rate[label[n // 2]] = leak
    A = sp.diags(np.asarray(rates.sum(1)).ravel() + exit_rate) - rates
    return sp.csr_matrix(A), exit_rate, rates


def mp_solve(rates, exit_rate, b, transpose=False):
    """The same system at 60 digits, its diagonal formed from the rates and exits as GTH is given them."""
    mp.mp.dps = 60
    n = b.size
    R = rates.toarray()
    A = mp.matrix(n, n)
    for i in range(n):
        A[i, i] = mp.fsum(mp.mpf(float(x)) for x in R[i]) + mp.mpf(float(exit_rate[i]))
        for j in range(n):
            if j != i and R[i, j]:
                A[i, j] = -mp.mpf(float(R[i, j]))
    if transpose:
        A = A.T
    x = mp.lu_solve(A, mp.matrix([mp.mpf(float(v)) for v in b]))
    return np.array([float(v) for v in x])


@pytest.mark.parametrize("leak", [1e-3, 1e-14, 1e-30])
def test_componentwise_accuracy_at_any_conditioning(leak):
    n = 60
    A, exit_rate, rates = nearly_closed_ring(n, 0, leak)
    b = np.random.default_rng(1).uniform(0, 1, n)
    F = GTHFactors(A, exit_rate)
    assert F.plan.beta == 2                   # the ring, renumbered
    for transpose in (False, True):
        ref = mp_solve(rates, exit_rate, b, transpose)
        x = F.solve(b, transpose=transpose)
        assert np.max(np.abs(x / ref - 1)) < 1e-12, (leak, transpose)
    if leak <= 1e-14:
        # what a pivoting LU does with the same matrix (its diagonal rounded: the leak is lost)
        lu = spl.splu(sp.csc_matrix(A)).solve(b)
        assert not np.max(np.abs(lu / ref - 1)) < 1e-6


def test_mixed_sign_right_hand_side_and_log_space_solve():
    n = 60
    A, exit_rate, rates = nearly_closed_ring(n, 3, 1e-2)
    rng = np.random.default_rng(2)
    b = rng.uniform(-1, 1, n)
    F = GTHFactors(A, exit_rate)
    ref = mp_solve(rates, exit_rate, b)
    assert np.max(np.abs(F.solve(b) - ref)) < 1e-12 * np.max(np.abs(ref))
    # log space: a right-hand side spanning e^{-5000} … 1 (past float64), against the linear
    # solve of the same system scaled so that it is representable
    log_b = -rng.uniform(0, 5000, n)
    log_b[rng.uniform(size=n) < .5] = -np.inf          # zeros
    lx = solve_log(F, log_b)
    shift = log_b.max()
    x = F.solve(np.exp(log_b - shift))
    big = x > 1e-250
    assert big.any() and np.max(np.abs(lx[big] - shift - np.log(x[big]))) < 1e-12
    assert np.all(np.isfinite(lx))                     # every state reaches a positive b


def test_plan_costs_and_refusals():
    n = 400
    A, exit_rate, _ = nearly_closed_ring(n, 0, 1e-3)
    plan = gth_plan(A)
    assert plan.beta == 2 and plan.work <= 4 * n and plan.feasible
    closed = A + sp.diags(-exit_rate)             # no exit left: the last pivot is 0
    with pytest.raises(GTHZeroPivot):
        GTHFactors(sp.csr_matrix(closed), np.zeros(n))
    with pytest.raises(ValueError, match="M-matrix"):
        GTHFactors(sp.csr_matrix(-A), exit_rate)
    dense = sp.csr_matrix(np.ones((3000, 3000)) - 3001 * np.eye(3000))
    plan = gth_plan(dense)
    assert plan.beta == 2999 and plan.work > 8e9


def test_first_exit_takes_gth_past_its_cheap_size_only_where_the_exits_are_rare(monkeypatch):
    """With every exit rate −expm1(−q) + e^{−q} P0(x → 𝒯) ≥ 1e-6, ‖A⁻¹‖∞ ≤ 1e6 and the other
    routes are accurate, so GTH runs first only while cheap; where states cost ~0 it runs up to
    its own caps. (The cheap size is set to 0 here so that a small grid stands for a large one.)"""
    import torch

    from nmdp_torch.exact import lmdp
    from nmdp_torch.problems.gridworld import grid_world
    monkeypatch.setattr(lmdp, "GTH_FIRST_MAX_WORK", 0.0)
    costly = grid_world(12, 12, formulation="fe").validate("fe")
    assert float(costly.q[costly.nonterminal].min()) > 1e-3
    assert lmdp._fe_gth(costly) is None
    assert lmdp.solve(costly, "fe").method != "gth-z-solve"
    free = grid_world(12, 12, formulation="fe")
    free.q = torch.zeros_like(free.q)
    free = free.validate("fe")
    sol = lmdp.solve(free, "fe")
    assert sol.method == "gth-z-solve" and float(sol.v.abs().max()) < 1e-13
