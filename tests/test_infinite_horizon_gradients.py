"""Theorems 5–8 against autograd of the exact objective, in float64 (MATH.md §4–5)."""

from __future__ import annotations

import pytest
import torch

from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.exact.objective import exact_objective
from nmdp_torch.gradients.infinite_horizon import (exact_visitation, sampled_visitation, tabular_gradient,
                                                   theorem8_gradient_expanded)
from nmdp_torch.policies.tilted import (EdgeLogitPolicy, FeatureMLPTilt, LookupFeatures, TableTilt,
                                        TiltedPolicy)
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.random_graph import random_graph
from nmdp_torch.rollouts.tabular import sample_trajectories
from nmdp_torch.seeding import generator

GAMMA = 0.9


def make_problem(kind, form, cost_type):
    if kind == "grid":  # walls: a four-rooms layout
        return grid_world(7, 7, layout="rooms", formulation=form, cost_type=cost_type).validate(form, GAMMA)
    return random_graph(40, 4, seed=7, formulation=form, cost_type=cost_type).validate(form, GAMMA)


def make_policy(kind, p, seed=0):
    torch.manual_seed(seed)
    if kind == "table":
        pol = TiltedPolicy(TableTilt(p.n))
    elif kind == "mlp":
        pol = TiltedPolicy(FeatureMLPTilt(LookupFeatures(p.features), p.features.shape[1], [16, 16]))
    else:
        pol = EdgeLogitPolicy(p.nnz)
    with torch.no_grad():  # away from the passive dynamics, where gradients are generic
        for prm in pol.parameters():
            prm.add_(torch.randn_like(prm))
    return pol


def autograd_reference(p, pol, form):
    params = list(pol.parameters())
    J = exact_objective(p, pol.log_prob(p.successors()), form, GAMMA)
    return torch.autograd.grad(J, params)


def rel_err(a, b):
    num = sum(float(((x - y) ** 2).sum()) for x, y in zip(a, b)) ** 0.5
    return num / sum(float((y ** 2).sum()) for y in b) ** 0.5


@pytest.mark.parametrize("form", ["ihd", "fe", "ih"])
@pytest.mark.parametrize("cost_type", ["lmdp", "nmdp"])
@pytest.mark.parametrize("policy", ["table", "mlp", "edge"])
@pytest.mark.parametrize("problem", ["random_graph", "grid"])
def test_exact_mode_equals_autograd(form, cost_type, policy, problem):
    p = make_problem(problem, form, cost_type)
    pol = make_policy(policy, p)
    ref = autograd_reference(p, pol, form)
    ev = evaluate_policy(p, pol.log_prob(p.successors()).detach(), form, GAMMA)
    vis = exact_visitation(p, ev, form)
    estimators = ["state_value"] + (["theorem8"] if pol.is_tilted else [])
    for est in estimators:
        g = tabular_gradient(est, pol, p, vis, ev.v, form, GAMMA, list(pol.parameters()))
        assert rel_err(g, ref) <= 1e-8, est


def test_theorem8_needs_a_tilted_policy():
    p = make_problem("random_graph", "ihd", "lmdp")
    pol = make_policy("edge", p)
    ev = evaluate_policy(p, pol.log_prob(p.successors()).detach(), "ihd", GAMMA)
    with pytest.raises(ValueError, match="tilted"):
        tabular_gradient("theorem8", pol, p, exact_visitation(p, ev, "ihd"), ev.v, "ihd", GAMMA,
                         list(pol.parameters()))


@pytest.mark.parametrize("form", ["ihd", "fe", "ih"])
def test_expanded_form_needs_the_right_nu(form):
    """MATH.md §9.1: ν = (μ−μ0)/γ (IHD), m − μ0 with exits (FE), μ (IH). The paper's
    "similar results hold" (γ = 1 in (μ − μ0)/γ) is wrong for FE and IH."""
    p = make_problem("random_graph", form, "lmdp")
    pol = make_policy("table", p)
    ref = autograd_reference(p, pol, form)
    ev = evaluate_policy(p, pol.log_prob(p.successors()).detach(), form, GAMMA)
    g_bar = GAMMA if form == "ihd" else 1.0
    mu = ev.mu
    right = {"ihd": (mu - p.mu0) / GAMMA, "fe": ev.occupancy - p.mu0 if ev.occupancy is not None else None,
             "ih": mu}[form]
    params = list(pol.parameters())
    g = theorem8_gradient_expanded(pol, p, mu, right, ev.v, g_bar, params)
    assert rel_err(g, ref) <= 1e-8
    if form != "ihd":
        naive = (mu - p.mu0) / 1.0   # the paper's form with γ = 1
        g_naive = theorem8_gradient_expanded(pol, p, mu, naive, ev.v, g_bar, params)
        assert rel_err(g_naive, ref) > 0.2


def test_normalised_discounted_visitation_gives_a_wrong_direction():
    """MATH.md §9.2: μ must be the unnormalised Σ_t γ^t P(x_t = x); (1 − γ)μ is not just a scale."""
    p = make_problem("random_graph", "ihd", "lmdp")
    pol = make_policy("table", p)
    ref = autograd_reference(p, pol, "ihd")[0]
    ev = evaluate_policy(p, pol.log_prob(p.successors()).detach(), "ihd", GAMMA)
    mu_n = (1 - GAMMA) * ev.mu
    nu_wrong = (mu_n - p.mu0) / GAMMA   # the expanded form with the normalised μ
    g = theorem8_gradient_expanded(pol, p, mu_n, nu_wrong, ev.v, GAMMA, list(pol.parameters()))[0]
    cos = float(g @ ref / (g.norm() * ref.norm()))
    assert cos < 0.99


@pytest.mark.parametrize("form", ["ihd", "fe", "ih"])
def test_sampled_mode_is_unbiased(form):
    """With the exact v, the sampled estimator (μ from rollouts, Next(x) enumerated) averages
    to the exact gradient: its mean over independent batches lies within 4 standard errors."""
    p = make_problem("grid", form, "lmdp")
    pol = TiltedPolicy(TableTilt(p.n))
    with torch.no_grad():   # a perturbed optimal tilt: runs exit quickly in first exit
        pol.tilt.f.copy_(lmdp.solve(p, form, GAMMA).tilt
                         + 0.5 * torch.randn(p.n, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    params = list(pol.parameters())
    log_pi = pol.log_prob(p.successors()).detach()
    ev = evaluate_policy(p, log_pi, form, GAMMA)
    exact = tabular_gradient("theorem8", pol, p, exact_visitation(p, ev, form), ev.v, form, GAMMA, params)[0]
    horizon = {"ihd": 250, "fe": 2000, "ih": 400}[form]
    samples = []
    for k in range(40):
        traj = sample_trajectories(p, log_pi, 64, horizon, form, generator(0, "rollout", 0, k),
                                   burn_in=200 if form == "ih" else 0)
        if form == "fe":
            assert bool(traj.exited.all())
        vis = sampled_visitation(traj, form, GAMMA, p.n)
        samples.append(tabular_gradient("theorem8", pol, p, vis, ev.v, form, GAMMA, params)[0])
    S = torch.stack(samples)
    mean, se = S.mean(0), S.std(0) / len(samples) ** 0.5
    z = (mean - exact).abs() / (se + 1e-12 * exact.abs().max())
    big = exact.abs() > 1e-3 * exact.abs().max()
    # IH: the chains start from μ0, so a small burn-in bias remains; allow a little slack
    assert float(z[big].max()) < (4.0 if form != "ih" else 5.0)
    assert rel_err([mean], [exact]) < 0.1
