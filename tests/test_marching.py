"""Marching sweeps (exact/sweeping.py: a window of ordered Gauss–Seidel updates that follows
the front of settled values outward from the exits, docs/MATH.md §2b): the same answers as the
direct solver and a dense log-space value iteration, on problems deep enough to march."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from nmdp_torch.exact import lmdp, sweeping
from nmdp_torch.exact.lmdp import _path_value
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.tabular import make_problem

from test_exact_robustness import assert_matches_reference, log_space_value_iteration


def _depth(p, form):
    targets = p.terminal.numpy() if form == "fe" else (p.q == p.q.min()).numpy()
    return _path_value(p, targets, with_hops=True)[1]


def test_depth_counts_hops_to_the_nearest_target():
    p = grid_world(30, 20, formulation="fe").validate("fe")          # goal in a corner
    assert _depth(p, "fe") == 29 + 19
    n = 50                                                             # a path 0 → 1 → … → 49
    P0 = sp.csr_matrix(np.eye(n, k=1) + np.eye(n, k=-1) * 0 + np.diag(np.r_[np.zeros(n - 1), 1.0]))
    T = np.zeros(n, bool)
    T[-1] = True
    q = np.ones(n)
    assert _depth(make_problem(P0, q, np.full(n, 1 / n), T).validate("fe"), "fe") == n - 1


@pytest.mark.parametrize("form", ["fe", "ih"])
@pytest.mark.parametrize("layout", ["open", "rooms"])
def test_marching_agrees_with_the_direct_solver(layout, form):
    p = grid_world(64, 64, layout=layout, formulation=form).validate(form)
    assert _depth(p, form) >= sweeping.MARCH_MIN_DEPTH
    sol = lmdp.solve(p, form, method="sweep")
    assert sol.method.startswith("march+sweep"), sol.method
    scale = max(1.0, float(sol.v.abs().max()))
    res = lmdp.bellman_residual(p, sol.v, form, rho=sol.rho).abs().max().item()
    assert res == pytest.approx(sol.residual, rel=1e-6, abs=1e-14 * scale)
    assert res <= 1e-11 * scale
    ref = lmdp.solve(p, form, method="direct")
    assert sol.objective == pytest.approx(ref.objective, rel=1e-11)
    dv = sol.v - ref.v
    if form == "ih":
        dv = dv - dv.mean()
    assert float(dv.abs().max()) <= 1e-9 * scale

def test_marching_needs_fewer_state_updates_than_full_sweeps(monkeypatch):
    """The point of it (counted in sweeps' worth of state updates, not timed): on a 128×128
    grid, average cost, 86 against 202 (first exit: 27 against 68)."""
    p = grid_world(128, 128, formulation="ih").validate("ih")
    marched = lmdp.solve(p, "ih", method="sweep")
    monkeypatch.setattr(sweeping, "MARCH_MIN_DEPTH", 10 ** 9)
    full = lmdp.solve(p, "ih", method="sweep")
    assert not full.method.startswith("march")
    assert marched.objective == pytest.approx(full.objective, rel=1e-12)
    assert marched.iterations < 0.6 * full.iterations, (marched.iterations, full.iterations)


def _ring(seed, n, q_range, formulation):
    """A ring with local edges (±2) and costs of hundreds of nats: v spans thousands."""
    rng = np.random.default_rng(seed)
    A = np.eye(n)
    r = np.repeat(np.arange(n), 3)
    A[r, (r + rng.integers(-2, 3, 3 * n)) % n] = 1
    A[np.arange(n), (np.arange(n) + 1) % n] = 1
    P0 = A * rng.uniform(.1, 1, (n, n))
    T = np.zeros(n, bool)
    if formulation == "fe":
        T[0] = True
        P0[0] = np.eye(n)[0]
    P0 /= P0.sum(1, keepdims=True)
    q = rng.uniform(*q_range, n)
    return make_problem(sp.csr_matrix(P0), q, rng.dirichlet(np.ones(n)), T).validate(formulation)


@pytest.mark.parametrize("seed", [0, 1])
def test_marching_on_a_long_ring_with_costs_of_hundreds(seed):
    """First exit through a ring ~170 hops deep, q up to 100: v spans thousands of nats."""
    p = _ring(300 + seed, 260, (0.5, 100.0), "fe")
    assert _depth(p, "fe") >= sweeping.MARCH_MIN_DEPTH
    sol = assert_matches_reference(p, "fe", method="sweep")
    assert sol.method.startswith("march+"), sol.method


def test_average_cost_sweeps_pin_the_cheapest_stay():
    """Average cost on 24 irreducible rings (300 states, ~150 hops deep, q in (1, 10), (1, 60),
    (0, 3)): pinned at the cheapest stay q(x) − log P0(x|x) (sweeping.stay_cost, a bound on
    ρ*), the sweeps alone verify on 22 of them; pinned at the cheapest state by q, on 7. The
    rest fall back, and every answer matches the dense log-space value iteration."""
    verified = 0
    for seed in range(8):
        for q_range in ((1, 10), (1, 60), (0, 3)):
            p = _ring(400 + seed, 300, q_range, "ih")
            verified += lmdp._verified(lmdp._sweep(p, "ih", None, 1e-12))
            if seed == 0:
                sol = lmdp.solve(p, "ih")
                v_ref, rho_ref = log_space_value_iteration(p, "ih")
                v = sol.v.numpy()
                scale = max(1.0, float(np.abs(v_ref).max()))
                assert np.abs((v - v[0]) - (v_ref - v_ref[0])).max() <= 1e-8 * scale
                assert sol.objective == pytest.approx(rho_ref, rel=1e-9)
    assert verified >= 20, verified


def test_a_march_out_of_budget_hands_over_to_the_full_sweeps(monkeypatch):
    monkeypatch.setattr(sweeping, "MARCH_BUDGET", 1)
    p = grid_world(64, 64, formulation="ih").validate("ih")
    sol = lmdp.solve(p, "ih", method="sweep")
    ref = lmdp.solve(p, "ih", method="direct")
    assert sol.objective == pytest.approx(ref.objective, rel=1e-11)
    assert sol.iterations > 60           # the full sweeps did the work
