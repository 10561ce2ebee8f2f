"""Exact solvers: Bellman residuals, J(π*) = J*, the gradient vanishes at f*, and the dense
autograd objective agrees with the sparse evaluation."""

from __future__ import annotations

import pytest
import torch

from nmdp_torch.exact import lmdp, nmdp
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.exact.objective import exact_objective
from nmdp_torch.gradients.infinite_horizon import exact_visitation, tabular_gradient
from nmdp_torch.policies.tilted import TableTilt, TiltedPolicy
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.random_graph import random_graph

GAMMA = 0.9
FORMS = ["fe", "ihd", "ih"]


def problems(form, cost_type="lmdp"):
    return [grid_world(7, 8, layout="rooms", formulation=form, cost_type=cost_type).validate(form, GAMMA),
            random_graph(60, 4, seed=2, formulation=form, cost_type=cost_type).validate(form, GAMMA)]


@pytest.mark.parametrize("form", FORMS)
def test_bellman_residual_and_optimal_objective(form):
    for p in problems(form):
        sol = lmdp.solve(p, form, GAMMA)
        res = lmdp.bellman_residual(p, sol.v, form, GAMMA, sol.rho)
        assert res.abs().max() <= 1e-10, (p.name, sol.method)
        ev = evaluate_policy(p, sol.log_pi, form, GAMMA)
        assert ev.objective == pytest.approx(sol.objective, rel=1e-12)
        # the optimal tilt is f* = ḡ v*: the Theorem 8 gradient vanishes there
        pol = TiltedPolicy(TableTilt(p.n))
        with torch.no_grad():
            pol.tilt.f.copy_(sol.tilt)
        g = tabular_gradient("theorem8", pol, p, exact_visitation(p, ev, form), ev.v, form, GAMMA,
                             list(pol.parameters()))[0]
        assert g.abs().max() <= 1e-10


@pytest.mark.parametrize("form", FORMS)
def test_optimum_beats_random_policies(form):
    p = problems(form)[1]
    sol = lmdp.solve(p, form, GAMMA)
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        f = torch.randn(p.n, generator=gen, dtype=torch.float64)
        J = evaluate_policy(p, lmdp.tilted_log_pi(p, f), form, GAMMA).objective
        assert J > sol.objective


def test_z_space_matches_log_space_newton():
    p = grid_world(9, 9, layout="rooms", formulation="fe").validate("fe")
    sol = lmdp.solve(p, "fe")
    assert sol.method == "gth-z-solve"
    z, label = lmdp._fe_z(p)                     # the pivoted-LU route, where GTH does not apply
    assert label == "z-linear-solve"
    newton = lmdp._newton(p, "fe", None, lmdp._passive_value(p, "fe", None), 1e-12, 100, "newton")
    assert torch.allclose(newton.v, z, rtol=1e-10, atol=1e-10)
    assert torch.allclose(newton.v, sol.v, rtol=1e-10, atol=1e-10)


def test_underflowing_desirability_is_solved_by_scaling():
    # v of several hundred nats: plain z = e^{-v} underflows; the scaled z solve does not,
    # and agrees with log-space Newton from the passive policy
    p = grid_world(3, 200, step_cost=3.0, formulation="fe").validate("fe")
    v, label = lmdp._fe_z(p)                     # the pivoted-LU route, where GTH does not apply
    assert label.startswith("scaled-z-solve") and float(v.max()) > 745
    assert lmdp.bellman_residual(p, v, "fe").abs().max() <= 1e-12 * float(v.max())
    newton = lmdp._newton(p, "fe", None, lmdp._passive_value(p, "fe", None), 1e-13, 100, "newton")
    assert torch.allclose(newton.v, v, rtol=1e-11)
    # GTH's log-space substitutions need no scaling guess at all
    sol = lmdp.solve(p, "fe")
    assert sol.method == "gth-z-solve"
    assert torch.allclose(newton.v, sol.v, rtol=1e-12)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("cost_type", ["lmdp", "nmdp"])
def test_dense_autograd_objective_equals_sparse_evaluation(form, cost_type):
    for p in problems(form, cost_type):
        f = torch.randn(p.n, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        log_pi = lmdp.tilted_log_pi(p, f)
        dense = exact_objective(p, log_pi, form, GAMMA)
        sparse = evaluate_policy(p, log_pi, form, GAMMA)
        assert float(dense) == pytest.approx(sparse.objective, rel=1e-11)


def test_visitation_conventions():
    """μ is unnormalised for IHD (μ = μ0 + γμΠ) and FE (visits before exit); stationary for IH;
    the FE occupancy puts the exit distribution on terminals."""
    f = torch.randn(60, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    for form in FORMS:
        p = problems(form)[1]
        log_pi = lmdp.tilted_log_pi(p, f)
        ev = evaluate_policy(p, log_pi, form, GAMMA)
        Pi = p.csr(torch.exp(log_pi))
        mu, mu0 = ev.mu.numpy(), p.mu0.numpy()
        if form == "ihd":
            assert abs(mu.sum() - 1 / (1 - GAMMA)) < 1e-9
            assert abs(mu - (mu0 + GAMMA * Pi.T @ mu)).max() < 1e-12
        elif form == "ih":
            assert abs(mu.sum() - 1) < 1e-12 and abs(mu - Pi.T @ mu).max() < 1e-12
            assert abs(float(ev.mu @ ev.v)) < 1e-10
        else:
            occ = ev.occupancy.numpy()
            assert abs(occ[p.terminal.numpy()].sum() - 1) < 1e-10  # every run exits
            assert (mu[p.terminal.numpy()] == 0).all()


@pytest.mark.parametrize("form", FORMS)
def test_nmdp_infimum_is_approached_by_sharpening_the_optimal_deterministic_tilt(form):
    p = random_graph(40, 3, seed=5, formulation=form, cost_type="nmdp").validate(form, GAMMA)
    inf = nmdp.solve(p, form, GAMMA)
    g = GAMMA if form == "ihd" else 1.0
    w = p.q + g * inf.v                 # the tilt that prefers the best successor
    gaps = []
    for beta in (1.0, 4.0, 16.0, 64.0):
        J = evaluate_policy(p, lmdp.tilted_log_pi(p, beta * w), form, GAMMA).objective
        gaps.append(J - inf.objective)
    assert all(x >= -1e-9 for x in gaps)
    assert gaps[-1] < 1e-3 * abs(inf.objective) and gaps[0] > gaps[-1]
