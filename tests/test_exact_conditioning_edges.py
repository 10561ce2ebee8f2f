"""Exact solvers and evaluator at the edges of float64 (docs/MATH.md §2a).

Each case was found by fuzzing ``lmdp.solve`` and ``evaluate_policy`` against 50-digit
(mpmath) and independent log-space value-iteration references: a small Bellman residual that
hid a forward error (IHD at γ → 1, nearly absorbing zero-cost states), values past float64's
range that came back as NaN, an average-cost problem with no finite differential value that
passed validation, and a start that crashed instead of falling through to Newton.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from nmdp_torch.errors import ProblemError
from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import NumericalError, evaluate_policy
from nmdp_torch.problems.tabular import make_problem


def lazy_ring(seed: int, n: int | None, q_mode: str):
    """A ring whose states almost never move (self-loops 1 − 1e-6 … 1 − 1e-3); ``n=None``
    draws the size as the fuzzer that found these cases did."""
    rng = np.random.default_rng(seed)
    replay = n is None
    if replay:
        n = int(rng.choice([8, 15, 24, 60, 150, 400]))
    P = np.eye(n) + np.roll(np.eye(n), 1, 1) * 10.0 ** rng.uniform(-6, -3, n)[:, None] \
        + np.roll(np.eye(n), -1, 1) * 10.0 ** rng.uniform(-6, -3, n)[:, None]
    P /= P.sum(1, keepdims=True)
    if replay:     # the fuzzer drew every cost family, then kept one
        drawn = [rng.uniform(0, 5, n), rng.uniform(50, 300, n), rng.uniform(0, 1, n) * (rng.uniform(size=n) < .2) * 500,
                 10.0 ** rng.uniform(-6, 2, n)]
        q = drawn[3] if q_mode == "span" else drawn[2]
    else:
        q = 10.0 ** rng.uniform(-6, 2, n) if q_mode == "span" else \
            rng.uniform(0, 1, n) * (rng.uniform(size=n) < .2) * 500
    return P, q, rng.dirichlet(np.ones(n))


def log_space_value_iteration(P, q, gamma, tol=1e-15, max_iterations=2_000_000):
    """v = q − log Σ P e^{−γv}, dense, float64, independent of the package's solvers."""
    logP = np.where(P > 0, np.log(np.where(P > 0, P, 1.0)), -np.inf)
    v = q.copy()
    for _ in range(max_iterations):
        a = logP - gamma * v[None, :]
        m = a.max(1)
        new = q - (m + np.log(np.exp(a - m[:, None]).sum(1)))
        done = np.max(np.abs(new - v)) < tol * max(1.0, np.abs(new).max())
        v = new
        if done:
            return v
    raise AssertionError("reference value iteration did not converge")


def test_ihd_value_is_accurate_not_only_its_residual():
    """At γ = 0.999 a Bellman residual r allows an error r/(1 − γ): Newton now aims at the
    error (before: residual 5e-11 accepted, v off by 5e-8)."""
    gamma = 0.999
    P, q, mu0 = lazy_ring(1019, None, "span")
    problem = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(len(q), bool)).validate("ihd", gamma)
    sol = lmdp.solve(problem, "ihd", gamma)
    ref = log_space_value_iteration(P, q, gamma)
    assert np.max(np.abs(sol.v.numpy() - ref)) <= 2e-10 * max(1.0, np.abs(ref).max())


def test_nearly_absorbing_zero_cost_states_keep_their_value():
    """States that stay put with probability 1 − 1e-13 at zero cost, then exit at cost 1: every
    v is exactly 1. The z system's diagonal 1 − e^{−q}P0(x|x) is formed from the edges that
    leave, not by subtraction (which kept 3 digits of 1e-13)."""
    n, eps = 6, 1e-13
    P = np.zeros((n, n))
    for i in range(n - 1):
        P[i, i], P[i, i + 1] = 1 - eps, eps
    P[-1, -1] = 1.0
    q = np.zeros(n)
    q[-1] = 1.0
    T = np.zeros(n, bool)
    T[-1] = True
    problem = make_problem(sp.csr_matrix(P), q, np.full(n, 1 / n), T).validate("fe")
    sol = lmdp.solve(problem, "fe")
    assert np.max(np.abs(sol.v.numpy() - 1.0)) <= 1e-9
    ev = evaluate_policy(problem, sol.log_pi, "fe")
    assert abs(ev.objective - sol.objective) <= 1e-9


def test_values_beyond_float64_are_flagged_infinite_never_nan():
    """A tilted policy whose expected exit time is beyond 1e300 steps: GTH's triangular solves
    met 0·inf and J came back NaN. Such states are now +inf (an upper bound) and listed
    among the improper ones."""
    P = np.array([[1, 0, 6.926e-84, 0, 0, 0],
                  [2.136e-275, 1, 3.136e-262, 0, 0, 0],
                  [0, 0, 1, 6.056e-210, 6.396e-83, 0],
                  [0, 0, 0, 1, 0, 0],
                  [3.646e-293, 0, 0, 0, 1, 0],
                  [0, 0, 0, 0, 0, 1]])
    q = np.array([2.22, 1.416, 4.057, 2.848, 1.398, 3.046])
    T = np.array([False, False, False, True, False, True])
    problem = make_problem(sp.csr_matrix(P), q, np.full(6, 1 / 6), T).validate("fe")
    f = torch.tensor([11.095, -1.794, -30.049, 1.765, -10.986, 5.473], dtype=torch.float64)
    ev = evaluate_policy(problem, lmdp.tilted_log_pi(problem, f), "fe")
    v = ev.v.numpy()
    assert not np.isnan(v).any() and not math.isnan(ev.objective)
    infinite = np.flatnonzero(np.isinf(v))
    assert infinite.size and set(infinite) <= set(ev.improper.tolist())
    assert ev.objective == math.inf
    assert np.all(v[T] == q[T])


def transient_pocket(q_pocket: float, q_closed: float):
    """States 0, 1 cycle between themselves and leak 1e-6 per step into the absorbing state 2."""
    P = np.array([[0.5, 0.5 - 1e-6, 1e-6],
                  [0.5 - 1e-6, 0.5, 1e-6],
                  [0.0, 0.0, 1.0]])
    return make_problem(sp.csr_matrix(P), np.array([q_pocket, q_pocket, q_closed]), np.full(3, 1 / 3),
                        np.zeros(3, bool))


def test_average_cost_refuses_a_cheaper_transient_component():
    """λz = Gz has no positive solution when staying among transient states is cheaper than the
    closed class: the optimum lingers there and v is infinite on the closed class. Refused in
    one line at validation (before: 'could not verify any answer')."""
    with pytest.raises(ProblemError, match="cost rate"):
        transient_pocket(0.1, 1.0).validate("ih")
    with pytest.raises(ProblemError, match="cost rate"):   # a tie has no finite v either
        transient_pocket(1.0, 1.0 - math.log1p(-1e-6)).validate("ih")
    # the same chain with the closed class cheapest is a proper average-cost problem
    problem = transient_pocket(1.0, 0.1).validate("ih")
    sol = lmdp.solve(problem, "ih")
    assert abs(sol.objective - 0.1) <= 1e-9
    assert lmdp.bellman_residual(problem, sol.v, "ih", rho=sol.rho).abs().max() <= 1e-9


def test_average_cost_solver_raises_not_crashes_when_no_eigenvector_start_settles():
    """A lazy ring with 500-nat cost spikes: the z-space start found nothing settled to fit
    its scaling to and crashed (torch max of an empty tensor); it now hands over to Newton,
    and what cannot be verified is a NumericalError."""
    P, q, mu0 = lazy_ring(11, 60, "spikes")
    problem = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(60, bool)).validate("ih")
    try:
        sol = lmdp.solve(problem, "ih")
    except NumericalError:
        return
    assert lmdp.bellman_residual(problem, sol.v, "ih", rho=sol.rho).abs().max() <= 1e-9 * max(1, sol.v.abs().max())


@pytest.mark.parametrize("scale", [1e-9, 1e-3, 1.0, 60.0])
def test_kl_per_state_has_relative_accuracy(scale):
    """KL(Π(·|x) ‖ P0(·|x)) against 50-digit arithmetic, from tilts tiny (KL down to 1e-35, where
    Σ π log(π/p0) kept no digit) to ones that put all mass on a 1e-80 edge."""
    import mpmath
    from nmdp_torch.exact.evaluation import kl_per_state
    mpmath.mp.dps = 50
    rng = np.random.default_rng(7)
    n = 12
    P = (rng.uniform(size=(n, n)) < 0.4) * 10.0 ** rng.uniform(-80, 0, (n, n)) + np.eye(n)
    P /= P.sum(1, keepdims=True)
    problem = make_problem(sp.csr_matrix(P), np.zeros(n), np.full(n, 1 / n), np.zeros(n, bool))
    f = torch.as_tensor(rng.normal(0, scale, n))
    log_pi = lmdp.tilted_log_pi(problem, f)
    kl = kl_per_state(problem, log_pi).numpy()
    row, col = problem.edge_row.numpy(), problem.indices.numpy()
    for i in range(n):
        e = np.flatnonzero(row == i)
        p0 = [mpmath.mpf(P[i, col[k]]) for k in e]
        p0 = [p / sum(p0) for p in p0]          # rows exactly stochastic, as the solvers take them
        w = [mpmath.exp(mpmath.mpf(float(log_pi[k]))) for k in e]   # the policy as given
        Z = sum(w)
        exact = sum(wk / Z * mpmath.log(wk / Z / p) for wk, p in zip(w, p0))
        # the old Σ π log(π/p0) was off by ~1e-17 absolute. What is left is the rows' own
        # rounding (Σ p0 = 1 ± 1e-16, times the tilt): ~1e-25 absolute where the tilts are 1e-9
        assert abs(kl[i] - float(exact)) <= 1e-9 * float(exact) + 1e-24, (i, kl[i], float(exact))


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5, 13, 14])
def test_average_cost_on_a_nearly_splitting_chain_by_renewal(seed):
    """A lazy ring with 400–500-nat cost spikes: the optimal chain nearly splits at the spikes
    (crossing probabilities below float64's range), so Newton's policy evaluations fail and the
    eigenvector starts underflow. c* is then found as the rate at which the cycle from a
    recurrent state back to itself is fair (a first-exit solve per trial rate, bisection;
    docs/MATH.md §2b). Seeds 4, 5, 13 and 14 raised until the renewal was re-anchored in the
    block that is cheapest to stay in (the first reference lay outside it: r's own equation
    stayed off by 2e-6 … 5e-6)."""
    P, q, mu0 = lazy_ring(seed, 60, "spikes")
    problem = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(60, bool)).validate("ih")
    sol = lmdp.solve(problem, "ih")
    rho = max(abs(np.linalg.eigvals(np.exp(-q)[:, None] * P)))      # Perron root, dense
    # absolute: c* is ~1e-7 here and comes from quantities of order 1 (60-digit eigenvalues
    # agree with ours to ~1e-16 absolute, 3e-7 relative)
    assert abs(sol.objective + math.log(rho)) <= 1e-13
    scale = max(1.0, float(sol.v.abs().max()))
    assert lmdp.bellman_residual(problem, sol.v, "ih", rho=sol.rho).abs().max() <= 1e-9 * scale


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_average_cost_on_long_lazy_spike_rings(seed):
    """150-state lazy spike rings: v spans 3000–5000 nats. The renewal's first scaling (cheapest
    path costs of the step chain) drifted from v by ~log(1/(1 − P0(x|x))) per lazy state, and y
    left float64's range (3 of 4 raised); path costs of the jump chain (the stay folded in as a
    geometric series) keep y representable, and the answer is at rounding."""
    P, q, mu0 = lazy_ring(seed, 150, "spikes")
    problem = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(150, bool)).validate("ih")
    sol = lmdp.solve(problem, "ih")
    scale = max(1.0, float(sol.v.abs().max()))
    assert scale > 2000
    assert sol.residual <= 1e-12 * scale
    rho = max(abs(np.linalg.eigvals(np.exp(-q)[:, None] * P)))
    assert abs(sol.objective + math.log(rho)) <= 1e-13


def test_an_impossible_answer_is_rejected_whatever_its_residual():
    """A residual bounds c*'s error only absolutely, so a verified residual can still carry an
    impossible value (sweeps on a 3000-state lazy ring returned c = −8.7e-9 with q ≥ 0, residual
    1.5e-5 ≤ 1e-9 × max|v|). The answers are bounded: min q ≤ c* ≤ the cheapest stay;
    min q/(1 − γ) ≤ v*_IHD ≤ max q/(1 − γ); v*_FE ≥ min(0, min terminal q) when q ≥ 0."""
    from dataclasses import replace
    from nmdp_torch.formulation import Formulation
    P, q, mu0 = lazy_ring(0, 12, "spikes")
    q = q + 1.0
    problem = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(12, bool)).validate("ih")
    ih = Formulation.of("ih")
    sol = lmdp.solve(problem, ih)
    assert lmdp._rejection(problem, ih, sol) is None
    below = replace(sol, objective=q.min() - 1e-6, rho=q.min() - 1e-6)
    assert "below min q" in lmdp._rejection(problem, ih, below)
    loops = P.diagonal() > 0
    stay = (q - np.log(np.where(loops, P.diagonal(), 1.0)))[loops].min()
    above = replace(sol, objective=stay + 1e-6, rho=stay + 1e-6)
    assert "staying at state" in lmdp._rejection(problem, ih, above)
    ihd = Formulation.of("ihd", 0.9)
    sol = lmdp.solve(problem, ihd)
    assert lmdp._rejection(problem, ihd, sol) is None
    assert "outside" in lmdp._rejection(problem, ihd, replace(sol, v=sol.v * 0 + q.min() / 0.1 - 1.0))
    assert "outside" in lmdp._rejection(problem, ihd, replace(sol, v=sol.v * 0 + q.max() / 0.1 + 1.0))
    # first exit: a negative terminal cost allows negative values (the bound once read the terminal
    # states through bitwise-negated indices and refused this valid problem in every route)
    n = 5
    P = np.zeros((n, n))
    for i in range(n):
        P[i, i], P[i, (i + 1) % n], P[i, (i - 1) % n] = .5, .25, .25
    T = np.zeros(n, bool)
    T[2] = True
    P[2] = np.eye(n)[2]
    q = np.array([0.1, 0.1, -5.0, 0.1, 0.1])
    problem = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, T).validate("fe")
    fe = Formulation.of("fe")
    sol = lmdp.solve(problem, fe)
    assert float(sol.v.min()) == -5.0 and float(sol.v[[0, 1, 3, 4]].max()) < 0
    assert "below -5" in lmdp._rejection(problem, fe, replace(sol, v=sol.v - 1.0))


@pytest.mark.slow
def test_average_cost_on_a_2100_state_random_graph_by_re_anchored_renewal():
    """The fuzzer's random graph (3 random successors and a 0.05 ring edge per state) with q in
    [50, 300], 2100 states: the optimal chain dwells on a cheap cycle and returns to the rest
    with probabilities e^{-hundreds}. The sweeps stall (residual ~100), Newton's evaluations
    cannot pin the chain, and the renewal's first reference lies off the cycle: its scaled z left
    float64's range there and it raised (a singular factor at one trial rate did too). Re-anchored
    where the failed solve points, it verifies (~4 min)."""
    rng = np.random.default_rng(5006)
    n = 2100
    P = np.zeros((n, n))
    P[np.repeat(np.arange(n), 3), rng.integers(0, n, n * 3)] = rng.uniform(.01, 1, n * 3)
    P += np.roll(np.eye(n), 1, 1) * .05
    P /= P.sum(1, keepdims=True)
    q = [rng.uniform(0, 5, n), rng.uniform(50, 300, n), rng.uniform(size=n), 10.0 ** rng.uniform(-6, 2, n)][1]
    problem = make_problem(sp.csr_matrix(P), q, rng.dirichlet(np.ones(n)), np.zeros(n, bool)).validate("ih")
    sol = lmdp.solve(problem, "ih")
    scale = max(1.0, float(sol.v.abs().max()))
    assert sol.residual <= 1e-12 * scale
    rho = max(abs(np.linalg.eigvals(np.exp(-q)[:, None] * problem.scipy_P0().toarray())))
    assert abs(sol.objective + math.log(rho)) <= 1e-12 * abs(sol.objective)


def test_renewal_values_against_1000_digit_noda_iteration():
    """v on a nearly splitting ring (seed 4: v spans ~1580 nats, z down to e^{-1580}), against
    Noda's inverse iteration (shift = the Collatz–Wielandt bound max (Gz)/z ≥ λ, so it converges
    quadratically from above) in 1000-digit arithmetic, which resolves every component of z.
    60 digits do not: there every z below e^{-140} is noise (v off by 1400 nats)."""
    import mpmath
    P, q, mu0 = lazy_ring(4, 60, "spikes")
    problem = make_problem(sp.csr_matrix(P), q, mu0, np.zeros(60, bool)).validate("ih")
    sol = lmdp.solve(problem, "ih")
    assert sol.method == "renewal"
    Pn = problem.scipy_P0().toarray()          # rows exactly as the solver takes them
    n = 60
    with mpmath.workdps(1000):
        G = mpmath.matrix(n, n)
        for i, j in zip(*np.nonzero(Pn)):
            G[i, j] = mpmath.exp(-mpmath.mpf(q[i])) * mpmath.mpf(Pn[i, j])
        z = mpmath.matrix([1] * n)
        shift = max(sum(G[i, j] for j in range(n)) for i in range(n))     # ≥ λ (row sums)
        for _ in range(60):
            z = mpmath.lu_solve(shift * mpmath.eye(n) - G, z)
            z = z / max(abs(zi) for zi in z)
            Gz = G * z
            new = max(Gz[i] / z[i] for i in range(n))
            if abs(new - shift) < mpmath.mpf(10) ** -900:
                break
            shift = new
        c_ref = float(-mpmath.log(shift))
        v_ref = np.array([float(-mpmath.log(zi)) for zi in z])
    v = sol.v.numpy()
    assert v.max() - v.min() > 1000                                     # the hard regime
    assert abs(sol.objective - c_ref) <= 1e-15                          # c* ~ 1.3e-8; 2.6e-17 measured
    assert np.abs((v - v[0]) - (v_ref - v_ref[0])).max() <= 1e-6       # 1.3e-8 measured


def weak_blocks(seed: int):
    """Two blocks of states linked by 1e-14 … 1e-8, zero cost but for one 50-nat state (the
    fuzzer's 'weak' family, drawn in its order)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 22))
    P = rng.uniform(0, 1, (n, n)) * (rng.uniform(size=(n, n)) < .3)
    h = n // 2
    P[:h, h:] *= 10.0 ** rng.uniform(-14, -8, (h, n - h))
    P[h:, :h] *= 10.0 ** rng.uniform(-14, -8, (n - h, h))
    P += np.eye(n) * 1e-3
    T = np.zeros(n, bool)
    T[rng.integers(h, n)] = True
    P[T] = np.eye(n)[T]
    P /= P.sum(1, keepdims=True)
    q = np.zeros(n)
    q[rng.integers(n)] = 50
    return make_problem(sp.csr_matrix(P), q, rng.dirichlet(np.ones(n)), T).validate("fe")


def test_the_optimal_policy_of_a_nearly_closed_zero_cost_pocket_evaluates_to_j_star():
    """A zero-cost state escaping with 3e-10 per step under Π*: the sparse solve's forward-error
    bound was loose there and the evaluator returned +inf (J(Π*) = inf against J* = 8.02). A
    system that small goes to GTH, exact at any conditioning, instead of +inf."""
    problem = weak_blocks(31)
    sol = lmdp.solve(problem, "fe")
    ev = evaluate_policy(problem, sol.log_pi, "fe")
    assert ev.improper.size == 0 and math.isfinite(ev.objective)
    assert abs(ev.objective - sol.objective) <= 1e-7 * sol.objective


def test_a_cheaper_transient_pocket_is_refused_beside_a_closed_class_too_large_to_eigensolve():
    """The closed class here has 2500 states with unequal costs (no dense eigensolve): its
    Collatz–Wielandt upper bound on the Perron root still settles it."""
    rng = np.random.default_rng(0)
    n_ring = 2500
    n = n_ring + 2
    P = np.zeros((n, n))
    ring = np.arange(n_ring)
    P[ring, ring] = 0.5
    P[ring, (ring + 1) % n_ring] = 0.5
    P[n_ring:, n_ring:] = [[0.5, 0.5 - 1e-6], [0.5 - 1e-6, 0.5]]
    P[n_ring:, 0] = 1e-6
    q = np.concatenate([rng.uniform(1, 2, n_ring), [0.1, 0.1]])
    problem = make_problem(sp.csr_matrix(P), q, np.full(n, 1 / n), np.zeros(n, bool))
    with pytest.raises(ProblemError, match="cost rate"):
        problem.validate("ih")
    q[n_ring:] = 3.0                # now lingering in the pocket is the dearer choice
    make_problem(sp.csr_matrix(P), q, np.full(n, 1 / n), np.zeros(n, bool)).validate("ih")
