"""Exact solvers on valid problems the default fuzz did not draw (docs/MATH.md §2a–2b).

Found by ``python benchmarks/exact_fuzz.py --classes ...`` (benchmarks/exact_fuzz_classes.py):
γ = 1 − 1e-8 … 1 − 1e-12, random policies of nearly split chains, long exit times, costs of
0 and 1e4 side by side. Every reference here is independent of the package: mpmath at 60
digits on the very float64 data the solver is given, or a closed form. float64 allows ~1e-13
on each case; the tolerances below are 1e-9 … 1e-11 relative. A test marked xfail documents a
defect that is not fixed (strict: it flips when fixed).
"""

from __future__ import annotations

import os

import mpmath as mp
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import NumericalError, evaluate_policy, kl_per_state
from nmdp_torch.problems.lmdp_file import load_lmdp_file
from nmdp_torch.problems.random_graph import sparse_random_rates
from nmdp_torch.problems.tabular import make_problem

DATA = os.path.join(os.path.dirname(__file__), "data", "fuzz_findings")
DPS = 60


def _rows(pi):
    n = len(pi)
    return [[(j, mp.mpf(float(pi[i][j]))) for j in range(n) if pi[i][j] > 0] for i in range(n)]


def mp_value(pi, c, gamma=None, terminal=None):
    """FE (``terminal`` given; v = c there) or IHD (``gamma``) value of the dense policy ``pi``
    with step costs ``c``, in mpmath. Each diagonal 1 − γΠ(x|x) is written
    (1 − γ) Σ Π + γ Σ_{x'≠x} Π: the rows taken as exactly stochastic, as the package takes them."""
    mp.mp.dps = DPS
    n = len(c)
    g = mp.mpf(1) if gamma is None else mp.mpf(gamma)
    T = np.zeros(n, bool) if terminal is None else terminal
    U = [i for i in range(n) if not T[i]]
    at = {i: a for a, i in enumerate(U)}
    rows = _rows(pi)
    A, b = mp.matrix(len(U), len(U)), mp.matrix(len(U), 1)
    for a, i in enumerate(U):
        off = mp.fsum(p for j, p in rows[i] if j != i)
        A[a, a] = (1 - g) * mp.fsum(p for _, p in rows[i]) + g * off
        b[a] = mp.mpf(float(c[i]))
        for j, p in rows[i]:
            if T[j]:
                b[a] += p * mp.mpf(float(c[j]))
            elif j != i:
                A[a, at[j]] -= g * p
    x = mp.lu_solve(A, b)
    v = np.array(c, dtype=float)
    for a, i in enumerate(U):
        v[i] = float(x[a])
    return v


def mp_average_cost(pi, c):
    """(ρ, v with v(0) = 0) of the dense unichain policy ``pi``: (I − Π)v + ρ1 = c in mpmath,
    diagonals as in :func:`mp_value`; unknown 0 is ρ (v(0) = 0 frees its column)."""
    mp.mp.dps = DPS
    n = len(c)
    rows = _rows(pi)
    A, b = mp.matrix(n, n), mp.matrix(n, 1)
    for i in range(n):
        A[i, 0] = 1
        b[i] = mp.mpf(float(c[i]))
        if i:
            A[i, i] += mp.fsum(p for j, p in rows[i] if j != i)
        for j, p in rows[i]:
            if j and j != i:
                A[i, j] -= p
    x = mp.lu_solve(A, b)
    return float(x[0]), np.array([0.0] + [float(x[i]) for i in range(1, n)])


def mp_discounted_optimum(P, q, gamma, iterations=40):
    """v* of IHD by soft policy iteration (Newton) in mpmath from the passive policy, with its
    own Bellman residual checked at 40 digits."""
    mp.mp.dps = DPS
    n = len(q)
    g = mp.mpf(gamma)
    logP = [{j: mp.log(mp.mpf(float(P[i, j]))) for j in range(n) if P[i, j] > 0} for i in range(n)]

    def tilt(v):
        pi = np.zeros((n, n), dtype=object)
        for i in range(n):
            w = {j: lp - g * v[j] for j, lp in logP[i].items()}
            top = max(w.values())
            z = mp.fsum(mp.exp(t - top) for t in w.values())
            for j, t in w.items():
                pi[i, j] = mp.exp(t - top) / z
        return pi

    def value(pi):
        c = [mp.mpf(float(q[i])) + mp.fsum(pi[i, j] * (mp.log(pi[i, j]) - logP[i][j]) for j in logP[i])
             for i in range(n)]
        A, b = mp.matrix(n, n), mp.matrix(n, 1)
        for i in range(n):
            A[i, i] = 1
            b[i] = c[i]
            for j in logP[i]:
                A[i, j] -= g * pi[i, j]
        x = mp.lu_solve(A, b)
        return [x[i] for i in range(n)]

    v = value(np.where(P > 0, np.vectorize(lambda p: mp.mpf(float(p)), otypes=[object])(P), 0))
    for _ in range(iterations):
        v = value(tilt(v))
    for i in range(n):
        w = [lp - g * v[j] for j, lp in logP[i].items()]
        top = max(w)
        r = v[i] - mp.mpf(float(q[i])) + top + mp.log(mp.fsum(mp.exp(t - top) for t in w))
        assert abs(r) < mp.mpf(10) ** -40 * max(1, abs(v[i])), "reference did not converge"
    return np.array([float(t) for t in v])


def dense(problem):
    P = np.zeros((problem.n, problem.n))
    P[problem.edge_row.numpy(), problem.indices.numpy()] = problem.p0.numpy()
    return P


def random_graph(n, seed, k=3):
    """k random successors per state and a weak ring through all (irreducible)."""
    rng = np.random.default_rng(seed)
    P = np.zeros((n, n))
    P[np.repeat(np.arange(n), k), rng.integers(0, n, n * k)] = rng.uniform(.01, 1, n * k)
    P += np.roll(np.eye(n), 1, 1) * .05
    return P / P.sum(1, keepdims=True), rng.uniform(0, 5, n)


def ring(n, seed, stay=0.3):
    rng = np.random.default_rng(seed)
    P = np.eye(n) * stay + np.roll(np.eye(n), 1, 1) * rng.uniform(.2, 1, n)[:, None] \
        + np.roll(np.eye(n), -1, 1) * rng.uniform(.2, 1, n)[:, None]
    return P / P.sum(1, keepdims=True), rng.uniform(0, 5, n)


def test_tilted_policy_rows_sum_to_one_under_a_huge_tilt():
    """f ≈ 2.5e10 (IHD's γv at γ = 1 − 1e-10): each row of Π ∝ P0 e^{−f} must still be
    normalised to rounding; the logsumexp at |f| was rounded to ulp(2.5e10) ≈ 4e-6."""
    P, _ = ring(12, 0)
    prob = make_problem(sp.csr_matrix(P), np.zeros(12), np.ones(12) / 12, np.zeros(12, bool))
    f = torch.as_tensor(2.5e10 + np.random.default_rng(1).uniform(-10, 10, 12))
    pi = torch.exp(lmdp.tilted_log_pi(prob, f))
    sums = torch.zeros(12, dtype=pi.dtype).index_add(0, prob.edge_row, pi)
    assert float((sums - 1).abs().max()) < 1e-14
    # and the same policy as a tilt by f − mean f (the tilt is shift-invariant)
    again = torch.exp(lmdp.tilted_log_pi(prob, f - f.mean()))
    assert torch.allclose(pi, again, rtol=1e-9, atol=0)


@pytest.mark.parametrize("graph", ["ring", "random"])
@pytest.mark.parametrize("gap, rtol", [(1e-10, 1e-11), (1e-12, 1e-8)])
def test_ihd_optimum_near_gamma_one_matches_mpmath(graph, gap, rtol):
    """γ = 1 − 1e-10: v* ≈ 1e10 was returned 1e-7 off (γ = 1 − 1e-12: 9e-5), its Bellman
    residual at rounding: every Newton iterate's policy summed to 1 ± 1e-6 per row, and the
    first iterate at the residual's rounding floor was returned (random graph, γ = 1 − 1e-12:
    3e-7 after the rows were normalised, as Newton kept that iterate). Now ≤ 1e-13 and 2e-9: at
    γ = 1 − 1e-12 the tilt γv ≈ 2.5e12 itself is rounded to 5e-4, so the Newton iterates'
    policies jitter by that much and their values by ~1e-9 relative."""
    P, q = ring(8, 0) if graph == "ring" else random_graph(10, 7)
    gamma = 1.0 - gap
    n = len(q)
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma)
    sol = lmdp.solve(prob, "ihd", gamma)
    ref = mp_discounted_optimum(dense(prob), q, gamma)
    err = float(np.max(np.abs(sol.v.numpy() - ref))) / float(np.abs(ref).max())
    assert err < rtol, err
    assert abs(sol.objective - float(prob.mu0.numpy() @ ref)) < rtol * abs(sol.objective)


def test_ihd_evaluation_near_gamma_one_matches_mpmath():
    """The LU of I − γP̂ sees the exit rate 1 − γ = 1e-8 only through its rounded entries
    (measured 6e-9 relative error on the passive policy); GTH is given the rates themselves."""
    n = 6
    P = np.zeros((n, n))
    P[0, [0, 1, 2]] = [.2, .5, .3]
    P[1, [0, 2]] = [.6, .4]
    P[2, [0, 1, 3]] = [.5, .5 - 1e-3, 1e-3]
    P[3, [2, 4]] = [1e-8, 1 - 1e-8]
    P[4, [3, 5]] = [.5, .5]
    P[5, [4, 3]] = [.7, .3]
    q = np.array([1., 2., .5, 3., 4., .1])
    gamma = 1 - 1e-8
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma)
    ev = evaluate_policy(prob, prob.log_p0, "ihd", gamma)
    ref = mp_value(dense(prob), q, gamma=gamma)
    assert float(np.max(np.abs(ev.v.numpy() - ref) / ref)) < 1e-12


def test_fe_evaluation_with_long_exit_times_matches_mpmath():
    """A line drifting away from its exit (0.6 out, 0.4 back): 1e8 expected steps from the far
    end, under the LU's old trust limit (1e10 jumps), whose answer was 1.3e-9 off."""
    n = 40
    P = np.zeros((n, n))
    P[0, 0] = 1
    for i in range(1, n):
        P[i, i - 1] = 0.4
        P[i, min(i + 1, n - 1)] += 0.6
    T = np.zeros(n, bool)
    T[0] = True
    q = np.ones(n)
    q[0] = 0
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, T).validate("fe")
    ev = evaluate_policy(prob, prob.log_p0, "fe")
    ref = mp_value(dense(prob), q, terminal=T)
    assert ref.max() > 1e8
    assert float(np.max(np.abs(ev.v.numpy() - ref) / np.maximum(ref, 1))) < 1e-11


def zero_cost_exit_ring(n: int, seed: int, low: float):
    """A ring with self-loops 0.2 and rates uniform in (low, 1) each way (a random potential),
    zero costs, state 0 the absorbing exit: v* = 0 exactly."""
    rng = np.random.default_rng(seed)
    i = np.arange(n)
    right, left = rng.uniform(low, 1, n), rng.uniform(low, 1, n)   # the same draws as the dense form had
    total = .2 + right + left
    P = sp.csr_matrix((np.concatenate([np.full(n, .2), right, left]) / np.tile(total, 3),
                       (np.tile(i, 3), np.concatenate([i, (i + 1) % n, (i - 1) % n]))), shape=(n, n)).tolil()
    P[0, :] = 0
    P[0, 0] = 1
    T = np.zeros(n, bool)
    T[0] = True
    return make_problem(sp.csr_matrix(P), np.zeros(n), np.ones(n) / n, T).validate("fe")


@pytest.mark.parametrize("n, seed", [(200, 2), (800, 0)])
def test_fe_zero_costs_on_a_ring_of_random_rates_is_zero(n, seed):
    """Zero costs everywhere (terminal included): v* = 0 exactly (the passive policy is
    optimal, its KL 0). Rates uniform in (0.05, 1) make the ring a random-potential landscape
    whose exit times are beyond 1e10 steps: the z solve's smooth error (v = 4e-5 at n = 800,
    1e-8 at n = 200) was accepted on its Bellman residual (5e-16)."""
    sol = lmdp.solve(zero_cost_exit_ring(n, seed, low=.05), "fe")
    assert float(sol.v.abs().max()) < 1e-12, sol.method
    assert abs(sol.objective) < 1e-12


def test_ih_evaluation_of_a_nearly_split_policy_matches_mpmath():
    """A random tilt (scale 30) of a ring whose rows span 1e-283 … 1: its stationary
    distribution spans 1e-43 … 0.75; the pinned LU's ρ was 5.6e-9 off and v 1.2e-7 (of its
    spread), at ~1e9 jumps between returns. Problem read through the user-facing file path."""
    prob = load_lmdp_file(os.path.join(DATA, "ih_eval_nearly_split.npz")).validate("ih")
    f = torch.as_tensor(np.load(os.path.join(DATA, "ih_eval_nearly_split_tilt.npy")))
    lp = lmdp.tilted_log_pi(prob, f)
    ev = evaluate_policy(prob, lp, "ih")
    pi = dense(make_problem(prob.csr(torch.exp(lp)), prob.q, prob.mu0, prob.terminal))
    rho, v = mp_average_cost(pi, (prob.q + kl_per_state(prob, lp)).numpy())
    assert abs(ev.rho - rho) < 1e-12 * abs(rho)
    w = ev.v.numpy() - ev.v.numpy()[0]
    assert float(np.max(np.abs(w - v))) < 1e-10 * max(1.0, float(np.ptp(v)))


def test_ih_optimum_with_costs_0_and_1e4_side_by_side():
    """Valid (validated, unichain), and c* = 0.2198049391521908 with v* spanning 2.4e4 nats is
    representable; the reference is mpmath soft policy iteration at 6000 digits
    (benchmarks/exact_fuzz_classes.py ``mp_optimum``, class extreme_q, seed 7, 75 s), stored
    here because 60 digits cannot resolve e^-6000; its own Bellman residual there was 0.
    The optimal policy's crossing probabilities (e^-6000) underflow, so every route that
    evaluates a policy refuses; the renewal, which evaluates none, ended at a trial rate whose
    first-exit system was exactly singular (SingularSystemError) until such a rate counted as
    one past c_N; it now verifies by renewal, c* to rounding."""
    prob = load_lmdp_file(os.path.join(DATA, "ih_costs_0_and_1e4.npz")).validate("ih")
    sol = lmdp.solve(prob, "ih")
    assert abs(sol.rho - 0.2198049391521908) < 1e-13
    assert sol.residual <= 1e-12 * max(1.0, float(sol.v.abs().max()))


def test_ihd_gamma_near_one_on_a_long_ring_equal_costs():
    """All costs 2.5 on a 2600-state ring: v = 2.5/(1 − γ) = 2.5e10 exactly (the passive
    policy is optimal, its KL 0). The sweeps contract by γ per sweep and every evaluation's
    LU is untrusted at 1/(1 − γ) = 1e10 steps; the dense GTH stopped at 2500 unknowns, so this
    was refused after ~25 s. Band GTH (bandwidth 2 after renumbering) evaluates it exactly."""
    n = 2600
    P, _ = ring(n, 0)
    gamma = 1 - 1e-10
    prob = make_problem(sp.csr_matrix(P), np.full(n, 2.5), np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma)
    sol = lmdp.solve(prob, "ihd", gamma)
    assert float(np.max(np.abs(sol.v.numpy() / (2.5 / (1 - gamma)) - 1))) < 1e-9


def karp_min_mean_cycle(P, q):
    """min over cycles of the mean of q(x') along them (Karp), the NMDP average-cost infimum."""
    n = len(q)
    W = np.where(P > 0, q[None, :], np.inf)
    D = np.full((n + 1, n), np.inf)
    D[0] = 0
    for k in range(1, n + 1):
        D[k] = np.min(D[k - 1][:, None] + W, axis=0)
    with np.errstate(invalid="ignore"):
        ratios = (D[n][None, :] - D[:n]) / (n - np.arange(n))[:, None]
    return float(np.min(np.where(np.isfinite(D[n]), np.max(ratios, axis=0), np.inf)))


def test_nmdp_average_cost_infimum_with_costs_up_to_1e4():
    """Relative value iteration stopped at an absolute spread of 1e-12, below the rounding of
    values ~1e4, and raised after 1e6 sweeps; Howard's policy iteration is finite."""
    from nmdp_torch.exact import nmdp
    n = 8
    P = np.eye(n) * .3 + np.roll(np.eye(n), 1, 1) * .4 + np.roll(np.eye(n), -1, 1) * .3
    rng = np.random.default_rng(0)
    rng.uniform(0, 1, n)
    q = rng.uniform(0, 1e4, n)
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp").validate("ih")
    out = nmdp.solve(prob, "ih")
    assert abs(out.objective - karp_min_mean_cycle(P, q)) < 1e-9 * karp_min_mean_cycle(P, q)


def test_nmdp_discounted_infimum_near_gamma_one():
    """Equal costs 1: every successor is as good, v = 1/(1 − γ) = 1e6 exactly (value
    iteration needed ~3e7 sweeps and raised after 1e6)."""
    from nmdp_torch.exact import nmdp
    n = 8
    P, _ = ring(n, 0)
    gamma = 1 - 1e-6
    prob = make_problem(sp.csr_matrix(P), np.ones(n), np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp") \
        .validate("ihd", gamma)
    out = nmdp.solve(prob, "ihd", gamma)
    assert float(np.max(np.abs(out.v.numpy() * (1 - gamma) - 1))) < 1e-9


@pytest.mark.xfail(strict=True, reason="average cost: the z-space eigenvector's smooth error (spread 1.6e-8 where "
                                       "v* = 0; 2.7e-6 at 2500 states) is accepted on its Bellman residual (4e-16); "
                                       "Newton steps from it do not help: the KL of a policy rounded to 1e-16, times "
                                       "the ~1e9-step mixing time, is already 1e-7 of v (measured)")
def test_ih_equal_costs_on_a_ring_of_random_rates_has_zero_differential_value():
    """All costs 2.5: c* = 2.5 and v* = 0 exactly (the passive policy is optimal, its KL 0);
    the ring's random rates make its mixing time beyond 1e10 steps (as in the FE test above)."""
    n = 800
    rng = np.random.default_rng(0)
    P = np.eye(n) * .2 + np.roll(np.eye(n), 1, 1) * rng.uniform(.05, 1, n)[:, None] \
        + np.roll(np.eye(n), -1, 1) * rng.uniform(.05, 1, n)[:, None]
    P /= P.sum(1, keepdims=True)
    prob = make_problem(sp.csr_matrix(P), np.full(n, 2.5), np.ones(n) / n, np.zeros(n, bool)).validate("ih")
    sol = lmdp.solve(prob, "ih")
    assert abs(sol.rho - 2.5) < 1e-14
    assert float(sol.v.max() - sol.v.min()) < 1e-10, sol.method


@pytest.mark.parametrize("n, low", [(2500, .2), (20000, .05)])
def test_fe_zero_costs_on_long_rings_of_random_rates_are_zero(n, low):
    """As the 800-state case above, at 2500 and 20 000 states. The pivoted LU's smooth error
    (v = 0.19 where v* = 0 at 2500 states, on a 4e-16 residual) was past its conditioning
    check's size; GTH elimination (exact/gth.py: bandwidth 2 on a ring) has no such error."""
    sol = lmdp.solve(zero_cost_exit_ring(n, 0, low=low), "fe")
    assert sol.method == "gth-z-solve"
    assert float(sol.v.abs().max()) < 1e-12, sol.method


def test_ihd_near_gamma_one_is_not_accepted_on_a_residual_that_cannot_bound_its_error():
    """γ = 1 − 1e-10 on a 2500-state random graph, costs uniform in (0, 5): the sweeps' v had a
    residual of 0.003 (within 1e-9 × max|v| = 4.7) while its error can be residual/(1 − γ):
    J(1 − γ) came out 4.7e-5 off the average-cost optimum c*. Now only Newton's exact
    evaluations certify v there. (1 − γ)v_γ = c* + (1 − γ)h* + O((1 − γ)²), so |J(1 − γ) − c*|
    is at most ~(1 − γ) max|h*| ≈ 2e-9 here."""
    n, gamma = 2500, 1 - 1e-10
    P = sparse_random_rates(n, 4, 0)
    q = np.random.default_rng(5).uniform(0, 5, n)
    ih = lmdp.solve(make_problem(P, q, np.ones(n) / n, np.zeros(n, bool)).validate("ih"), "ih")
    sol = lmdp.solve(make_problem(P, q, np.ones(n) / n, np.zeros(n, bool)).validate("ihd", gamma), "ihd", gamma)
    bound = (1 - gamma) * (float(ih.v.abs().max()) + 1.0)
    assert abs(sol.objective * (1 - gamma) - ih.rho) < bound, sol.method
    assert sol.by_step and "newton" in sol.method


def test_ihd_evaluation_near_gamma_one_beyond_gth_splits_off_the_average_cost(monkeypatch):
    """Where GTH is beyond its caps (here: switched off, so that 400 states stand for 8000) the
    LU's IHD answer at γ = 1 − 1e-10 fails its forward-error check and used to become +inf;
    v = ρ/(1 − γ) + h with (I − γΠ)h = c − ρ1 is accurate. Reference: the same evaluation by GTH."""
    from nmdp_torch.exact import gth
    n, gamma = 400, 1 - 1e-10
    P = sparse_random_rates(n, 4, 1)
    rng = np.random.default_rng(2)
    prob = make_problem(P, rng.uniform(0, 5, n), rng.dirichlet(np.ones(n)), np.zeros(n, bool)).validate("ihd", gamma)
    lp = lmdp.tilted_log_pi(prob, torch.as_tensor(rng.normal(0, 3, n)))
    ref = evaluate_policy(prob, lp, "ihd", gamma)
    assert ref.method == "gth"
    monkeypatch.setattr(gth, "GTH_MAX_WORK", 0.0)
    ev = evaluate_policy(prob, lp, "ihd", gamma)
    assert ev.method.startswith("average-cost split"), ev.method
    assert float(np.max(np.abs(ev.v.numpy() / ref.v.numpy() - 1))) < 1e-12
    assert float(np.max(np.abs(ev.mu.numpy() / ref.mu.numpy() - 1))) < 1e-10
    assert abs(ev.objective / ref.objective - 1) < 1e-12
