"""Ground truth that is never silently wrong (docs/MATH.md §2).

Random ill-conditioned LMDPs — q up to a few hundred, chains far from their exits, average
cost with v over hundreds of nats, γ = 0.999 — solved by ``lmdp.solve`` and checked against a
log-space value iteration written here (dense, independent of the package's solvers); policy
evaluation on nearly improper policies checked against 50-digit arithmetic (mpmath); J(π) ≥ J*
on random and nearly trapped policies.
"""

from __future__ import annotations

import math
import time

import mpmath
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from nmdp_torch.errors import ProblemError
from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import escape_probability, evaluate_policy
from nmdp_torch.problems.tabular import make_problem


# ---------------------------------------------------------------------- problem families
def reproducer_fe(seed=105, n=10, q_range=(100, 300), terminals=1):
    """The first-exit family that once broke the evaluator (docs/MATH.md §2a): a ring plus
    random edges, costs in the hundreds."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + np.roll(np.eye(n), 1, 1)
    A[np.repeat(np.arange(n), 3), rng.integers(0, n, 3 * n)] = 1
    P0 = A * rng.uniform(.1, 1, (n, n))
    T = np.zeros(n, bool)
    T[rng.choice(n, terminals, replace=False)] = True
    P0[T] = np.eye(n)[T]
    P0 /= P0.sum(1, keepdims=True)
    q = rng.uniform(*q_range, n)
    mu0 = rng.dirichlet(np.ones(n))
    return make_problem(sp.csr_matrix(P0), q, mu0, T).validate("fe")


def reproducer_ih(seed=202, n=20, q_range=(3, 10), formulation="ih"):
    """The average-cost family whose badly placed pin once broke the evaluator (docs/MATH.md
    §2a, IH): a ring with two local edges per state."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + np.roll(np.eye(n), 1, 1)
    r = np.repeat(np.arange(n), 2)
    A[r, (r + rng.integers(-2, 3, 2 * n)) % n] = 1
    P0 = A * rng.uniform(.1, 1, (n, n))
    P0 /= P0.sum(1, keepdims=True)
    q = rng.uniform(*q_range, n)
    mu0 = rng.dirichlet(np.ones(n))
    return make_problem(sp.csr_matrix(P0), q, mu0, np.zeros(n, bool)).validate(formulation, 0.999)


def far_chain(seed, n=30, q_range=(50, 250)):
    """A lazy chain whose only exit is at one end, with a few random back edges: the far
    states are hundreds of steps and tens of thousands of nats from the exit."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + np.eye(n, k=1) + np.eye(n, k=-1)
    A[rng.integers(1, n, n // 3), rng.integers(0, n, n // 3)] = 1
    P0 = A * rng.uniform(.05, 1, (n, n))
    T = np.zeros(n, bool)
    T[0] = True
    P0[T] = np.eye(n)[T]
    P0 /= P0.sum(1, keepdims=True)
    q = rng.uniform(*q_range, n)
    mu0 = np.zeros(n)
    mu0[-3:] = 1 / 3
    return make_problem(sp.csr_matrix(P0), q, mu0, T).validate("fe")


# ---------------------------------------------------------------------- the reference
def log_space_value_iteration(problem, formulation, gamma=None, tol=1e-13, max_sweeps=2_000_000):
    """v ← q − log Σ P0 e^{−ḡ v} on dense arrays (IH: relative, pinned at state 0). Returns
    (v, objective)."""
    n = problem.n
    logP = np.full((n, n), -np.inf)
    P = problem.scipy_P0().tocoo()
    logP[P.row, P.col] = np.log(P.data)
    q = problem.q.numpy()
    g = gamma if formulation == "ihd" else 1.0
    term = problem.terminal.numpy() if formulation == "fe" else np.zeros(n, bool)
    v = q.copy()
    rho = 0.0
    for _ in range(max_sweeps):
        a = logP - g * v[None, :]
        m = a.max(1, keepdims=True)
        new = q - (m[:, 0] + np.log(np.exp(a - m).sum(1)))
        new[term] = q[term]
        if formulation == "ih":
            rho = new[0] - v[0]
            new -= new[0]
        if np.abs(new - v).max() <= tol * max(1.0, np.abs(new).max()):
            v = new
            break
        v = new
    else:
        raise AssertionError("reference value iteration did not converge")
    return v, (rho if formulation == "ih" else float(problem.mu0.numpy() @ v))


def assert_matches_reference(problem, formulation, gamma=None, method="auto"):
    sol = lmdp.solve(problem, formulation, gamma, method=method)
    v_ref, J_ref = log_space_value_iteration(problem, formulation, gamma)
    scale = max(1.0, float(np.abs(v_ref).max()))
    # the residual reported is the residual of the v returned, and it is at rounding
    res = lmdp.bellman_residual(problem, sol.v, formulation, gamma, sol.rho).abs().max().item()
    assert res == pytest.approx(sol.residual, rel=1e-6, abs=1e-13 * scale)
    assert res <= 1e-10 * scale, (sol.method, res)
    v = sol.v.numpy()
    if formulation == "ih":   # differential values: compare up to the constant
        v, v_ref = v - v[0], v_ref - v_ref[0]
    assert np.abs(v - v_ref).max() <= 1e-8 * scale, sol.method
    assert sol.objective == pytest.approx(J_ref, rel=1e-9, abs=1e-12)
    assert math.isfinite(sol.objective)
    # the policy it returns attains it
    ev = evaluate_policy(problem, sol.log_pi, formulation, gamma)
    assert ev.objective == pytest.approx(sol.objective, rel=1e-9)
    return sol


# ---------------------------------------------------------------------- reproducers
def test_first_exit_reproducer_is_finite_and_right():
    p = reproducer_fe()
    sol = assert_matches_reference(p, "fe")
    assert sol.objective == pytest.approx(494.690014115, rel=1e-10)


def test_average_cost_reproducer_values_are_right():
    p = reproducer_ih()
    sol = assert_matches_reference(p, "ih")
    assert lmdp.bellman_residual(p, sol.v, "ih", rho=sol.rho).abs().max() <= 1e-12


# ---------------------------------------------------------------------- sweeps
@pytest.mark.parametrize("seed", range(12))
def test_first_exit_sweep(seed):
    n = 8 + 4 * (seed % 4)
    assert_matches_reference(reproducer_fe(1000 + seed, n=n, terminals=1 + seed % 2), "fe")


@pytest.mark.parametrize("seed", range(6))
def test_first_exit_far_from_the_exit(seed):
    p = far_chain(seed)
    sol = assert_matches_reference(p, "fe")
    assert float(sol.v.max()) > 1000   # z = e^{-v} underflows by far


@pytest.mark.parametrize("seed", range(10))
def test_average_cost_sweep(seed):
    # v spans hundreds of nats when q does (cheap states far apart on a ring)
    n = 12 + 4 * (seed % 5)
    sol = assert_matches_reference(reproducer_ih(2000 + seed, n=n, q_range=(1, 40 + 30 * (seed % 4))), "ih")
    if seed % 4 == 3:
        assert float(sol.v.max() - sol.v.min()) > 100


@pytest.mark.parametrize("seed", range(4))
def test_discounted_sweep_gamma_0999(seed):
    p = reproducer_ih(3000 + seed, n=10 + 3 * seed, q_range=(1, 300), formulation="ihd")
    assert_matches_reference(p, "ihd", 0.999)


# ---------------------------------------------------------------------- evaluation
def _mp_first_exit_values(problem, logits):
    """v of the tilted policy with these edge logits, in 60-digit arithmetic."""
    mpmath.mp.dps = 60
    n = problem.n
    rows, cols = problem.edge_row.numpy(), problem.indices.numpy()
    lp0 = problem.log_p0.numpy()
    Pi = [[mpmath.mpf(0)] * n for _ in range(n)]
    for i in range(n):
        e = np.flatnonzero(rows == i)
        w = [mpmath.exp(mpmath.mpf(float(logits[k]))) for k in e]
        Z = sum(w)
        for k, wk in zip(e, w):
            Pi[i][cols[k]] = wk / Z
    c = []
    for i in range(n):
        e = np.flatnonzero(rows == i)
        kl = sum(Pi[i][cols[k]] * (mpmath.log(Pi[i][cols[k]]) - mpmath.mpf(float(lp0[k]))) for k in e)
        c.append(mpmath.mpf(float(problem.q[i])) + kl)
    N = [i for i in range(n) if not bool(problem.terminal[i])]
    T = [i for i in range(n) if bool(problem.terminal[i])]
    A = mpmath.matrix(len(N), len(N))
    b = mpmath.matrix(len(N), 1)
    for a, i in enumerate(N):
        for bb, j in enumerate(N):
            A[a, bb] = (1 if i == j else 0) - Pi[i][j]
        b[a] = c[i] + sum(Pi[i][j] * mpmath.mpf(float(problem.q[j])) for j in T)
    x = mpmath.lu_solve(A, b)
    v = np.array([float(problem.q[i]) for i in range(n)])
    for a, i in enumerate(N):
        v[i] = float(x[a])
    return v


@pytest.mark.parametrize("depth", [10.0, 30.0, 45.0, 80.0])
@pytest.mark.parametrize("cluster", [1, 3])
def test_nearly_trapped_policy_gets_its_accurate_large_value(depth, cluster):
    """f = −depth on a cluster of states: the policy leaves the cluster with probability
    ~e^{−depth} per step (below machine epsilon from depth 37 on). The value is that of the
    trap, accurate to 1e-9, never negative; from depth ~37 on a plain LU fails outright."""
    p = reproducer_fe(7, n=9, q_range=(1, 5))
    rng = np.random.default_rng(int(depth) + cluster)
    N = p.nonterminal.numpy()
    f = torch.zeros(p.n, dtype=torch.float64)
    f[torch.as_tensor(rng.choice(N, cluster, replace=False))] = -depth
    logits = (p.log_p0 - f[p.indices]).numpy()
    ev = evaluate_policy(p, lmdp.tilted_log_pi(p, f), "fe")
    v_ref = _mp_first_exit_values(p, logits)
    assert np.all(ev.v.numpy() > 0)
    np.testing.assert_allclose(ev.v.numpy(), v_ref, rtol=1e-9)
    J_star = lmdp.solve(p, "fe").objective
    assert ev.objective >= J_star


def test_policy_that_cannot_exit_gets_inf_with_the_states_named():
    p = reproducer_fe(7, n=9, q_range=(1, 5))
    f = torch.zeros(p.n, dtype=torch.float64)
    trap = int(p.nonterminal[0])
    f[trap] = -2000.0      # e^{-2000} underflows: the policy stays there for ever
    ev = evaluate_policy(p, lmdp.tilted_log_pi(p, f), "fe")
    assert trap in ev.improper.tolist()
    assert math.isinf(ev.v[trap]) and ev.v[trap] > 0
    assert ev.objective == math.inf or p.mu0[torch.as_tensor(ev.improper)].sum() == 0
    assert torch.isfinite(ev.v[~torch.isin(torch.arange(p.n), torch.as_tensor(ev.improper))]).all()


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
def test_random_policies_never_beat_the_optimum(form):
    gamma = 0.99
    for seed in range(6):
        if form == "fe":
            p = reproducer_fe(500 + seed, n=12, q_range=(0.5, 200))
        else:
            p = reproducer_ih(500 + seed, n=14, q_range=(0.5, 60), formulation=form)
        J_star = lmdp.solve(p, form, gamma).objective
        gen = torch.Generator().manual_seed(seed)
        for scale in (1.0, 10.0, 40.0, 200.0):    # ever sharper tilts: nearly deterministic, nearly trapped
            f = scale * torch.randn(p.n, generator=gen, dtype=torch.float64)
            ev = evaluate_policy(p, lmdp.tilted_log_pi(p, f), form, gamma)
            assert ev.objective >= J_star * (1 - 1e-12) - 1e-12, (seed, scale, ev.objective, J_star)


def test_escape_probability_is_exact_where_staying_rounds_to_one():
    p = reproducer_fe(7, n=9, q_range=(1, 5))
    x = int(p.nonterminal[0])
    f = torch.zeros(p.n, dtype=torch.float64)
    f[x] = -50.0
    esc = escape_probability(p, lmdp.tilted_log_pi(p, f))[x]
    assert 0 < float(esc) < 1e-20     # 1 − Π(x|x) would be exactly 0 here


# ---------------------------------------------------------------------- the large-problem path
@pytest.mark.parametrize("family", ["fe", "far", "ih", "ihd"])
def test_ordered_sweeps_match_the_reference(family):
    """The solver used above 5·10⁴ states (ordered Gauss–Seidel in log space, no linear
    algebra), on the same ill-conditioned families."""
    for seed in range(4):
        if family == "fe":
            p, form, gamma = reproducer_fe(4000 + seed, n=10 + 5 * seed), "fe", None
        elif family == "far":
            p, form, gamma = far_chain(4000 + seed), "fe", None
        elif family == "ih":
            p, form, gamma = reproducer_ih(4000 + seed, n=16, q_range=(1, 100)), "ih", None
        else:
            p, form, gamma = reproducer_ih(4000 + seed, n=16, q_range=(1, 300), formulation="ihd"), "ihd", 0.99
        sol = assert_matches_reference(p, form, gamma, method="sweep")
        assert sol.method.startswith("sweep"), sol.method   # verified by itself, no fallback needed


def test_sweeps_agree_with_the_direct_solver_on_a_four_room_grid():
    from nmdp_torch.problems.gridworld import grid_world
    for form in ("fe", "ihd", "ih"):
        p = grid_world(40, 40, layout="rooms", formulation=form).validate(form, 0.99)
        a, b = lmdp.solve(p, form, 0.99, method="sweep"), lmdp.solve(p, form, 0.99, method="direct")
        assert a.method.startswith("sweep"), a.method
        assert a.objective == pytest.approx(b.objective, rel=1e-10)
        assert torch.allclose(a.v - a.v.mean(), b.v - b.v.mean(), atol=1e-8 * float(b.v.abs().max()))


def _walk(n: int, ends: dict[int, int]) -> sp.lil_matrix:
    """A ±1 random walk on 0..n−1 whose end rows go where ``ends`` says (row → its one successor)."""
    P = sp.diags([np.full(n - 1, 0.5), np.full(n - 1, 0.5)], [-1, 1]).tolil()
    for row, to in ends.items():
        P[row, :] = 0
        P[row, to] = 1.0
    return P


def test_an_average_cost_solve_refuses_two_closed_classes_at_once():
    # a discretised Gaussian chain built with Φ's plain differences had this shape (its end cells'
    # far mass rounded to 0, so both ends absorb): no single average cost, and solve() ran value
    # iteration for minutes before it said so (tests/test_balance_rate.py builds it from the tails)
    n = 301
    prob = make_problem(_walk(n, {0: 0, n - 1: n - 1}).tocsr(), np.linspace(0, 1, n), np.full(n, 1.0 / n),
                        np.zeros(n, dtype=bool))
    t0 = time.perf_counter()
    with pytest.raises(ProblemError, match="2 closed classes"):
        lmdp.solve(prob, "ih")
    assert time.perf_counter() - t0 < 5


def test_a_first_exit_solve_refuses_a_state_that_cannot_reach_a_terminal_by_name():
    # solve() called directly (not through validate) ran value iteration and ended with "the policy
    # never exits from state 2, whose cost is not positive" on q = 1 everywhere
    n = 200
    P = _walk(n, {0: 0, n - 1: n - 2, 150: 151})       # 150..199 never come back below 150
    prob = make_problem(P.tocsr(), np.ones(n), np.full(n, 1.0 / n), np.arange(n) == 0)
    t0 = time.perf_counter()
    with pytest.raises(ProblemError, match=r"terminal\[150\]: no terminal state is reachable"):
        lmdp.solve(prob, "fe")
    assert time.perf_counter() - t0 < 5
    assert lmdp.solve(prob, "ihd", 0.99).objective == pytest.approx(100.0)
