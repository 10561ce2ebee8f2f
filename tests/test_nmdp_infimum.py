"""exact.nmdp: the NMDP infimum by finite algorithms, against brute force on small graphs."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.sparse as sp

from nmdp_torch.exact import nmdp
from nmdp_torch.exact.evaluation import NumericalError
from nmdp_torch.problems.tabular import make_problem


def random_graph(n, seed, p=0.35, loops=True):
    rng = np.random.default_rng(seed)
    A = (rng.uniform(size=(n, n)) < p).astype(float)
    A[np.arange(n), (np.arange(n) + 1) % n] = 1          # a ring: irreducible
    if loops:
        A[np.arange(n), np.arange(n)] = 1
    P = A * rng.uniform(.1, 1, (n, n))
    return P / P.sum(1, keepdims=True)


def choices(P):
    return [np.flatnonzero(P[x]) for x in range(len(P))]


def brute_discounted(P, q, gamma):
    """min over every deterministic choice of its exact value (a dense solve each)."""
    n = len(q)
    best = np.full(n, np.inf)
    for pick in itertools.product(*choices(P)):
        S = np.zeros((n, n))
        S[np.arange(n), pick] = 1
        best = np.minimum(best, np.linalg.solve(np.eye(n) - gamma * S, q[list(pick)]))
    return best


def brute_mean_cycle(P, q):
    """min over simple cycles of the mean of q(x') along them."""
    n, best = len(q), np.inf
    succ = choices(P)

    def walk(path, on):
        nonlocal best
        for y in succ[path[-1]]:
            if y == path[0]:
                best = min(best, np.mean([q[z] for z in path[1:] + [y]]))
            elif y > path[0] and y not in on:
                walk(path + [y], on | {y})
    for s in range(n):
        walk([s], {s})
    return best


@pytest.mark.parametrize("seed", range(6))
def test_discounted_infimum_is_the_best_deterministic_choice(seed):
    n = 6
    P = random_graph(n, seed)
    q = np.random.default_rng(seed + 100).uniform(-1, 3, n)
    for gamma in (0.5, 0.95, 1 - 1e-7):
        prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp") \
            .validate("ihd", gamma)
        out = nmdp.solve(prob, "ihd", gamma)
        ref = brute_discounted(P, q, gamma)
        assert np.max(np.abs(out.v.numpy() - ref)) < 1e-11 * max(1.0, np.abs(ref).max()), gamma


@pytest.mark.parametrize("seed", range(6))
def test_average_cost_infimum_is_the_minimum_mean_cycle(seed):
    n = 7
    P = random_graph(n, seed, loops=bool(seed % 2))
    q = np.random.default_rng(seed + 200).uniform(0, 10, n)
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp").validate("ih")
    out = nmdp.solve(prob, "ih")
    assert abs(out.objective - brute_mean_cycle(P, q)) < 1e-12 * 10
    assert out.residual < 1e-11


@pytest.mark.parametrize("seed", range(4))
def test_first_exit_infimum_is_the_cheapest_path_to_an_exit(seed):
    n = 12
    rng = np.random.default_rng(seed)
    P = random_graph(n, seed, p=0.2)
    T = np.zeros(n, bool)
    T[:2] = True
    P[T] = 0
    P[T, T] = 1
    q = rng.uniform(0, 4, n)
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, T, cost_type="nmdp").validate("fe")
    out = nmdp.solve(prob, "fe")
    W = np.where(P > 0, q[None, :], np.inf)          # Floyd–Warshall on x → x' costing q(x')
    np.fill_diagonal(W, np.minimum(np.diag(W), 0.0))
    D = W.copy()
    for k in range(n):
        D = np.minimum(D, D[:, [k]] + D[[k], :])
    ref = np.where(T, 0.0, D[:, T].min(1))
    assert np.max(np.abs(out.v.numpy() - ref)) < 1e-12


def test_first_exit_with_a_negative_cycle_is_refused():
    n = 4
    P = np.zeros((n, n))
    P[0, 0] = 1                                       # the exit
    P[1, [0, 2]] = .5
    P[2, [1, 3]] = .5
    P[3, [2]] = 1
    T = np.array([True, False, False, False])
    q = np.array([0.0, -1.0, -1.0, 1.0])
    prob = make_problem(sp.csr_matrix(P), q, np.ones(n) / n, T, cost_type="nmdp").validate("fe")
    with pytest.raises(NumericalError, match="negative total cost"):
        nmdp.solve(prob, "fe")


def line(n):
    i = np.arange(n)
    return sp.csr_matrix((np.full(2 * n, .5), (np.repeat(i, 2), np.stack([np.maximum(i - 1, 0),
                                                                         np.minimum(i + 1, n - 1)], 1).ravel())),
                         shape=(n, n))


@pytest.mark.parametrize("n", [1000, 1_000_000])
def test_a_long_line_near_gamma_one(n):
    """q = 1 except 0 at the middle m of a line: walk to m, then shuttle m → m ± 1 → m, so
    v(m) = 1/(1 − γ²), v(d) = (1 − γ^{d−1})/(1 − γ) + γ^d/(1 − γ²) at distance d ≥ 1, and the
    average cost is 1/2. Value iteration at γ = 1 − 1e-9 needed ~10¹⁰ sweeps; Howard's steps
    carry an improvement one state per iteration along a line (~n/2 of them), the
    Gauss–Seidel sweeps before each across all of it."""
    m = n // 2
    q = np.ones(n)
    q[m] = 0.0
    gamma = 1 - 1e-9
    P = line(n)
    prob = make_problem(P, q, np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp").validate("ihd", gamma)
    out = nmdp.solve(prob, "ihd", gamma)
    d = np.abs(np.arange(n) - m).astype(float)
    ref = np.where(d == 0, 1 / (1 - gamma ** 2),
                   -np.expm1((d - 1) * np.log1p(-(1 - gamma))) / (1 - gamma) + gamma ** d / (1 - gamma ** 2))
    assert np.max(np.abs(out.v.numpy() / ref - 1)) < 1e-9
    assert out.iterations <= 5
    avg = nmdp.solve(make_problem(P, q, np.ones(n) / n, np.zeros(n, bool), cost_type="nmdp").validate("ih"), "ih")
    assert abs(avg.objective - 0.5) < 1e-15
