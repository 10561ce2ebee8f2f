"""The natural gradient (Fisher products, the table closed form) and the tabular sampler."""

from __future__ import annotations

import pytest
import torch

from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.gradients.infinite_horizon import exact_visitation, tabular_gradient, theorem8_w
from nmdp_torch.gradients.natural import (conjugate_gradient_direction, fisher_vector_product,
                                          table_natural_direction)
from nmdp_torch.policies.tilted import FeatureMLPTilt, LookupFeatures, TableTilt, TiltedPolicy
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.random_graph import random_graph
from nmdp_torch.rollouts.tabular import EdgeSampler, sample_trajectories
from nmdp_torch.seeding import generator


def _setup(form="ihd", policy="table"):
    p = random_graph(30, 3, seed=4, formulation=form).validate(form, 0.9)
    torch.manual_seed(0)
    tilt = TableTilt(p.n) if policy == "table" else FeatureMLPTilt(LookupFeatures(p.features), 8, [8])
    pol = TiltedPolicy(tilt)
    with torch.no_grad():
        for prm in pol.parameters():
            prm.add_(0.3 * torch.randn_like(prm))
    ev = evaluate_policy(p, pol.log_prob(p.successors()).detach(), form, 0.9)
    return p, pol, ev


@pytest.mark.parametrize("policy", ["table", "mlp"])
def test_fisher_vector_product_matches_the_explicit_fisher(policy):
    p, pol, ev = _setup(policy=policy)
    succ = p.successors()
    params = list(pol.parameters())
    flat = torch.cat([q.reshape(-1) for q in params])
    # explicit F = Σ_x μ(x) Σ_x' Π (∇log Π)(∇log Π)ᵀ from per-edge Jacobians
    log_pi = pol.log_prob(succ)
    rows = []
    for e in range(log_pi.numel()):
        g = torch.autograd.grad(log_pi[e], params, retain_graph=True)
        rows.append(torch.cat([x.reshape(-1) for x in g]))
    Jac = torch.stack(rows)
    w = ev.mu[succ.seg] * torch.exp(log_pi.detach())
    F = Jac.T @ (w[:, None] * Jac)
    v = [torch.randn_like(q) for q in params]
    Fv = torch.cat([x.reshape(-1) for x in fisher_vector_product(pol, succ, ev.mu, v)])
    assert torch.allclose(Fv, F @ torch.cat([x.reshape(-1) for x in v]), rtol=1e-10, atol=1e-12)
    assert flat.numel() == F.shape[0]


def test_table_closed_form_is_the_natural_direction():
    """Theorem 8 on a table reads g = −F w, so F⁻¹g = −w up to constants: CG agrees."""
    p, pol, ev = _setup()
    params = list(pol.parameters())
    vis = exact_visitation(p, ev, "ihd")
    succ = p.successors(vis.states)
    g = tabular_gradient("theorem8", pol, p, vis, ev.v, "ihd", 0.9, params, succ=succ)
    w = theorem8_w(pol.f(torch.arange(p.n)).detach(), ev.v, 0.9)
    support = torch.zeros(p.n, dtype=torch.bool)
    support[succ.next] = True
    closed = table_natural_direction(w, support)[0]
    cg, _ = conjugate_gradient_direction(pol, succ, vis.weights, g, damping=1e-12, max_iter=500, rtol=1e-13)
    diff = closed - cg[0]
    assert float((diff - diff.mean()).abs().max()) < 1e-6 * float(closed.abs().max())


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
def test_unit_natural_step_is_soft_policy_iteration(form):
    p = grid_world(6, 6, layout="rooms", formulation=form).validate(form, 0.9)
    f = torch.zeros(p.n, dtype=torch.float64)
    g_bar = 0.9 if form == "ihd" else 1.0
    sol = lmdp.solve(p, form, 0.9)
    for _ in range(12):
        v = evaluate_policy(p, lmdp.tilted_log_pi(p, f), form, 0.9).v
        f = f + (g_bar * v - f)       # f − F⁻¹g with unit step
    J = evaluate_policy(p, lmdp.tilted_log_pi(p, f), form, 0.9).objective
    assert J == pytest.approx(sol.objective, rel=1e-12)


def test_edge_sampler_draws_from_the_policy():
    p = random_graph(6, 3, seed=1, formulation="ih")
    f = torch.tensor([0.0, 1.0, -1.0, 0.5, 2.0, 0.0], dtype=torch.float64)
    log_pi = lmdp.tilted_log_pi(p, f)
    sampler = EdgeSampler(p, log_pi)
    N = 200_000
    gen = torch.Generator().manual_seed(0)
    for s in range(p.n):
        nxt = sampler.step(torch.full((N,), s), gen)
        lo, hi = int(p.indptr[s]), int(p.indptr[s + 1])
        probs = torch.exp(log_pi[lo:hi])
        counts = torch.stack([(nxt == c).sum() for c in p.indices[lo:hi]]).double()
        assert int(counts.sum()) == N
        se = torch.sqrt(probs * (1 - probs) / N)
        assert float(((counts / N - probs).abs() / (se + 1e-12)).max()) < 5


def test_first_exit_rollouts_stop_at_terminals_and_are_reproducible():
    p = grid_world(5, 5, formulation="fe").validate("fe")
    log_pi = lmdp.solve(p, "fe").log_pi
    a = sample_trajectories(p, log_pi, 32, 500, "fe", generator(7, "rollout", 0, 3))
    b = sample_trajectories(p, log_pi, 32, 500, "fe", generator(7, "rollout", 0, 3))
    c = sample_trajectories(p, log_pi, 32, 500, "fe", generator(7, "rollout", 1, 3))
    assert torch.equal(a.states, b.states) and not torch.equal(a.states, c.states)
    assert bool(a.exited.all())
    last = a.states[torch.arange(32), a.active.sum(1)]
    assert bool(p.terminal[last].all())
    assert not bool(p.terminal[a.states[:, :-1][a.active]].any())


def test_policy_kl_expectation_and_sampling_are_batched_and_exact():
    from nmdp_torch.exact.evaluation import kl_per_state
    p = random_graph(20, 3, seed=2, formulation="ih")
    pol = TiltedPolicy(TableTilt(p.n))
    with torch.no_grad():
        pol.tilt.f.copy_(torch.randn(p.n, generator=torch.Generator().manual_seed(5), dtype=torch.float64))
    succ = p.successors()
    assert torch.allclose(pol.kl(succ), kl_per_state(p, pol.log_prob(succ)), atol=1e-14)
    h = torch.randn(p.n, dtype=torch.float64)
    dense = torch.zeros(p.n, p.n, dtype=torch.float64)
    dense[p.edge_row, p.indices] = torch.exp(pol.log_prob(succ))
    assert torch.allclose(pol.expect(succ, h[succ.next]), dense @ h, atol=1e-14)
    states = torch.tensor([3] * 40000)
    draws = pol.sample(p.successors(states), torch.Generator().manual_seed(0))
    freq = torch.bincount(draws, minlength=p.n).double() / draws.numel()
    assert torch.allclose(freq, dense[3], atol=0.01)
