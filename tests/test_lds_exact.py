"""Exact LDS costs (MATH.md §8): closed forms against quadrature, Monte Carlo and Riccati;
the analytic gradient against the sampled Theorem 1 estimator; sparse against dense."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from nmdp_torch.exact.lds import (ExactLDS, SparseOperator, _Envelope, _Quadratic,
                                  gaussian_envelope_expectation, riccati, riccati_residual)
from nmdp_torch.policies.linear import LinearGains
from nmdp_torch.problems.lds import (DTYPE, LDSProblem, StateTerm, ring_network, sample_trajectories,
                                     scalar_example)
from nmdp_torch.trainers.lds import sampled_total_cost, theorem1_gradient

torch.set_num_threads(1)


def spd(n: int, gen: torch.Generator, scale: float = 1.0, rank: int | None = None) -> torch.Tensor:
    X = torch.randn(n, rank or n, dtype=DTYPE, generator=gen)
    return scale * (X @ X.T / (rank or n) + (0.0 if rank else 0.1) * torch.eye(n, dtype=DTYPE))


def small_system(family: str, seed: int = 0, T: int = 4) -> LDSProblem:
    """n = 3 states, p = 2 actuators, horizon T, with the cost family under test."""
    g = torch.Generator().manual_seed(seed)
    n, p = 3, 2
    A = 0.6 * torch.randn(n, n, dtype=DTYPE, generator=g)
    B = torch.randn(n, p, dtype=DTYPE, generator=g)
    running, terminal = tuple(range(T)), (T,)
    W1, W2 = spd(n, g, 0.5), spd(n, g, 0.8, rank=2)           # a full and a rank-2 envelope
    c1 = torch.randn(n, dtype=DTYPE, generator=g)
    R = None
    if family == "quadratic":
        terms = [StateTerm(running, P=spd(n, g)), StateTerm(terminal, P=spd(n, g, 2.0)),
                 StateTerm(running, p=torch.randn(n, dtype=DTYPE, generator=g), p0=0.3)]
        R = spd(p, g, 0.5)
    elif family == "gaussian":                                   # 1 − exp(−x_Tᵀ W x_T / 2)
        terms = [StateTerm(terminal, p0=1.0), StateTerm(terminal, weight=-1.0, p0=1.0, W=W1)]
    elif family == "gaussian_mixture":                           # running mixture with centres
        terms = [StateTerm(running + terminal, weight=-0.7, p0=1.0, W=W1, center=c1),
                 StateTerm((1, T - 1, T), weight=-0.4, p0=1.0, W=W2, center=-c1),
                 StateTerm(terminal, weight=-0.5, p0=1.0, W=torch.diag(torch.tensor([2.0, 0.0, 0.5], dtype=DTYPE)))]
    elif family == "quadratic_x_gaussian":                       # (xᵀPx + pᵀx + p0) exp(−½(x−c)ᵀW(x−c))
        terms = [StateTerm(running + terminal, weight=0.8, P=spd(n, g), p=torch.randn(n, dtype=DTYPE, generator=g),
                           p0=0.2, W=W1, center=c1),
                 StateTerm(terminal, weight=1.5, P=spd(n, g), W=W2)]
        R = spd(p, g, 0.2)
    else:
        raise ValueError(family)
    return LDSProblem(A=A, B=B, Sigma=spd(p, g, 0.3), m0=torch.randn(n, dtype=DTYPE, generator=g),
                      S0=spd(n, g, 0.2), horizon=T, terms=terms, R=R, gain_penalty=0.05,
                      name=family).validate()


def random_gains(problem: LDSProblem, seed: int, scale: float = 0.3, shared: bool = False) -> LinearGains:
    policy = LinearGains(problem, shared=shared)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        policy.values.copy_(scale * torch.randn(policy.values.shape, dtype=DTYPE, generator=g))
    return policy


FAMILIES = ["quadratic", "gaussian", "gaussian_mixture", "quadratic_x_gaussian"]


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("shared", [False, True])
def test_cost_family_matches_monte_carlo(family, shared):
    """The exact expected cost is within 3 standard errors of a 200 000-trajectory average."""
    problem = small_system(family)
    policy = random_gains(problem, seed=1, shared=shared)
    exact = float(ExactLDS(problem, policy.pattern).cost(policy.values.detach()))
    with torch.no_grad():
        xs = sample_trajectories(problem, policy.dense(), 200_000, torch.Generator().manual_seed(2))
        total = sampled_total_cost(problem, policy, xs)
    se = float(total.std()) / math.sqrt(total.numel())
    assert abs(float(total.mean()) - exact) < 3 * se, (family, exact, float(total.mean()), se)
    assert se < 0.01 * max(1.0, abs(exact))      # the check has teeth


def _gauss_hermite_2d(f, m: torch.Tensor, S: torch.Tensor, order: int = 60) -> float:
    x, w = np.polynomial.hermite_e.hermegauss(order)          # weight exp(−x²/2)
    w = w / w.sum()
    L = np.linalg.cholesky(S.numpy())
    X, Y = np.meshgrid(x, x, indexing="ij")
    Z = np.stack([X.ravel(), Y.ravel()], 1) @ L.T + m.numpy()
    return float((np.outer(w, w).ravel() * f(torch.as_tensor(Z)).numpy()).sum())


@pytest.mark.parametrize("with_poly", [False, True])
@pytest.mark.parametrize("diagonal_W", [False, True])
def test_gaussian_envelope_expectation_matches_quadrature(with_poly, diagonal_W):
    """The tilted-Gaussian closed form equals 2-D Gauss–Hermite quadrature to 1e-10."""
    g = torch.Generator().manual_seed(3)
    W = torch.diag(torch.tensor([0.7, 0.0], dtype=DTYPE)) if diagonal_W else spd(2, g, 0.9)
    term = StateTerm((0,), weight=1.3, W=W, center=torch.tensor([0.4, -0.2], dtype=DTYPE), p0=0.5,
                     P=spd(2, g) if with_poly else None,
                     p=torch.tensor([0.3, -0.8], dtype=DTYPE) if with_poly else None)
    m, S = torch.tensor([0.5, 1.0], dtype=DTYPE), spd(2, g, 0.6)
    closed = float(gaussian_envelope_expectation(term, _Envelope(term.W), _Quadratic(term.P) if with_poly else None, m, S))
    quad = _gauss_hermite_2d(term, m, S)
    assert abs(closed - quad) < 1e-10 * max(1.0, abs(quad))


def test_scalar_example_matches_independent_closed_form():
    """The paper's scalar example against its own formula: m_T = x0 Πθ, S_T = Σ_t Π_{s>t} θ_s²,
    J = 1 − exp(−m_T²/(2(1+S_T)))/√(1+S_T) + λ Σ(θ_t − 1)²."""
    problem = scalar_example(x0=2.5, horizon=7, lam=0.3)
    theta = torch.tensor([0.9, 1.2, 0.5, 1.0, 0.7, -0.3, 0.2], dtype=DTYPE)
    mT = 2.5 * theta.prod()
    ST = sum(float(theta[t + 1:].pow(2).prod()) for t in range(7))
    J = 1 - math.exp(-mT ** 2 / (2 * (1 + ST))) / math.sqrt(1 + ST) + 0.3 * float(((theta - 1) ** 2).sum())
    got = float(ExactLDS(problem).cost((theta - 1).reshape(7, 1)))
    assert abs(got - J) < 1e-13


def test_sandwich_gradcheck():
    """The sparse M S Mᵀ + C autograd Function (used for F S Fᵀ + BΣBᵀ) passes gradcheck,
    rectangular M too, under its contract: S symmetric, a symmetric gradient flowing back."""
    g = torch.Generator().manual_seed(4)
    for shape, rows, cols in [((5, 5), [0, 0, 1, 2, 3, 4, 4], [0, 3, 1, 2, 3, 0, 4]),
                              ((3, 5), [0, 0, 1, 2, 2], [1, 4, 2, 0, 3])]:
        op = SparseOperator(torch.tensor(rows), torch.tensor(cols), shape)
        values = torch.randn(len(rows), dtype=DTYPE, generator=g, requires_grad=True)
        X = torch.randn(5, 5, dtype=DTYPE, generator=g, requires_grad=True)
        weight = torch.randn(shape[0], shape[0], dtype=DTYPE, generator=g)
        C = torch.randn(shape[0], shape[0], dtype=DTYPE, generator=g)
        f = lambda v, X: (op.sandwich(v, X + X.T, C + C.T) * (weight + weight.T)).sum()  # noqa: E731
        assert torch.autograd.gradcheck(f, (values, X))
        assert torch.allclose(op.sandwich(values, X + X.T, C), op.dense(values) @ (X + X.T) @ op.dense(values).T + C)


def test_sparse_backend_matches_dense():
    """Cost and gradient of the sparse backend equal the dense one (masked, under-actuated ring,
    every cost family present)."""
    problem = ring_network(n=70, horizon=6, actuated_every=2, mask_radius=1, control_cost=0.5)
    n = problem.n
    eye = torch.eye(n, dtype=DTYPE)
    W = torch.diag(torch.linspace(0.1, 1.0, n, dtype=DTYPE))
    W[0, 1] = W[1, 0] = 0.05                                     # a non-diagonal envelope
    problem.terms += [StateTerm((3, 6), weight=-2.0, p0=1.0, W=W, center=0.1 * torch.ones(n, dtype=DTYPE)),
                      StateTerm((6,), weight=0.5, P=eye, p0=1.0, W=0.2 * eye)]
    policy = random_gains(problem, seed=5, scale=0.2)
    Jd, gd = ExactLDS(problem, policy.pattern, "dense").cost_and_grad(policy.values)
    sparse = ExactLDS(problem, policy.pattern, "sparse")
    Js, gs = sparse.cost_and_grad(policy.values)
    assert sparse.backend == "sparse" and sparse.F_density < 0.1
    assert abs(Jd - Js) <= 1e-12 * abs(Jd)
    assert float((gd - gs).abs().max()) <= 1e-10 * float(gd.abs().max())


def test_riccati_solution():
    """Riccati residual ≈ 0; the exact cost of the Riccati gains is the Riccati cost; the
    analytic gradient vanishes there."""
    g = torch.Generator().manual_seed(6)
    n, p, T = 4, 2, 6
    problem = LDSProblem(A=0.7 * torch.randn(n, n, dtype=DTYPE, generator=g), B=torch.randn(n, p, dtype=DTYPE, generator=g),
                         Sigma=spd(p, g, 0.5), m0=torch.randn(n, dtype=DTYPE, generator=g), S0=spd(n, g, 0.3),
                         horizon=T, terms=[StateTerm(tuple(range(T)), P=spd(n, g)), StateTerm((T,), P=spd(n, g, 3.0))],
                         R=spd(p, g, 0.5)).validate()
    sol = riccati(problem)
    assert riccati_residual(problem, sol) < 1e-12
    exact = ExactLDS(problem, problem.gain_pattern())
    J, grad = exact.cost_and_grad(problem.gain_pattern().values(sol.K))
    assert abs(J - sol.cost) < 1e-12 * abs(sol.cost)
    assert float(grad.abs().max()) < 1e-10
    # and any other gains cost more
    other = problem.gain_pattern().values(sol.K) + 0.01 * torch.randn(T, n * p, dtype=DTYPE, generator=g)
    assert float(exact.cost(other)) > sol.cost


def _hotelling_pvalue(samples: torch.Tensor, target: torch.Tensor) -> float:
    """p-value of H0: E[samples] = target (rows are i.i.d. vector samples), Hotelling's T²."""
    B, d = samples.shape
    diff = samples.mean(0) - target
    cov = torch.cov(samples.T)
    t2 = B * float(diff @ torch.linalg.solve(cov, diff))
    f = (B - d) / (d * (B - 1)) * t2
    return float(stats.f.sf(f, d, B - d))


@pytest.mark.parametrize("family", ["quadratic", "gaussian"])
def test_analytic_gradient_matches_sampled_theorem1(family):
    """The autograd gradient of the exact cost is the mean of the sampled NMDP-REINFORCE
    estimator (Theorem 1 + the pathwise term for u_tᵀRu_t and the penalty): Hotelling's test
    does not reject at 0.1 %, and the same test rejects a gradient 10 % off."""
    problem = small_system(family, seed=7, T=3)
    policy = random_gains(problem, seed=8, scale=0.2)
    _, exact_grad = ExactLDS(problem, policy.pattern).cost_and_grad(policy.values)
    batches = []
    for b in range(40):
        with torch.no_grad():
            xs = sample_trajectories(problem, policy.dense(), 5000, torch.Generator().manual_seed(100 + b))
        batches.append(theorem1_gradient(problem, policy, xs).reshape(-1))
    samples = torch.stack(batches)
    target = exact_grad.reshape(-1)
    assert _hotelling_pvalue(samples, target) > 1e-3
    assert _hotelling_pvalue(samples, 1.1 * target) < 1e-3
