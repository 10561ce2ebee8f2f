"""The large-problem paths of the exact solvers, exercised on small problems (docs/MATH.md §2b).

* Average cost: ordered sweeps that hand over to Newton steps (jump-chain systems solved by
  BiCGSTAB, or preconditioned by Ruge–Stüben AMG) — checked against the dense log-space value
  iteration of ``test_exact_robustness`` and against the direct (LU) solver, by their own
  Bellman residual.
* Policy evaluation above ``DIRECT_MAX_N`` (Krylov probe, then AMG, then LU), lowered here to
  a few hundred unknowns so that ~10⁴-state grids take that path — against the LU, on the
  passive policy, sharp tilts and nearly improper policies.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nmdp_torch.exact import evaluation, linalg, lmdp, sweeping
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.random_graph import random_graph

from test_exact_robustness import assert_matches_reference, reproducer_ih


def _newton_solve(p, monkeypatch, plain_first=True):
    monkeypatch.setattr(sweeping, "NEWTON_AFTER", 0)     # Newton from a poor start
    monkeypatch.setattr(sweeping._AverageCostNewton, "PLAIN_FIRST", plain_first)
    monkeypatch.setattr(sweeping._AverageCostNewton, "USE_AMG", True)
    return lmdp.solve(p, "ih", method="sweep")


def test_average_cost_newton_matches_value_iteration(monkeypatch):
    """v over hundreds of nats (q up to 100 on a slow ring), Newton from the cheapest-path
    start: the answer agrees with the dense log-space value iteration and verifies its own
    residual. (Where the start's policy never leaves a state, D = 0, the sweeps solve it.)"""
    monkeypatch.setattr(sweeping, "NEWTON_AFTER", 0)
    monkeypatch.setattr(sweeping._AverageCostNewton, "USE_AMG", True)   # where BiCGSTAB alone stalls
    methods = [assert_matches_reference(reproducer_ih(6100 + seed, n=40, q_range=(1, 100)), "ih",
                                        method="sweep").method for seed in range(6)]
    assert sum("newton" in m for m in methods) >= 4, methods


@pytest.mark.parametrize("plain_first", [True, False])
@pytest.mark.parametrize("family", ["rooms", "random"])
def test_average_cost_newton_agrees_with_the_direct_solver(family, plain_first, monkeypatch):
    """Grids (where BiCGSTAB alone stalls and AMG preconditions) and an expander, both with
    the AMG preconditioner forced: same ρ and v as the LU-based solver, residual at rounding."""
    p = (grid_world(40, 40, layout="rooms", formulation="ih") if family == "rooms"
         else random_graph(1500, 4, seed=3, formulation="ih")).validate("ih")
    sol = _newton_solve(p, monkeypatch, plain_first)
    assert sol.method.startswith("sweep+newton"), sol.method
    scale = max(1.0, float(sol.v.abs().max()))
    res = lmdp.bellman_residual(p, sol.v, "ih", rho=sol.rho).abs().max().item()
    assert res == pytest.approx(sol.residual, rel=1e-6, abs=1e-14 * scale)
    assert res <= 1e-11 * scale
    ref = lmdp.solve(p, "ih", method="direct")
    assert sol.objective == pytest.approx(ref.objective, rel=1e-11)
    dv = (sol.v - sol.v.mean()) - (ref.v - ref.v.mean())
    assert float(dv.abs().max()) <= 1e-9 * scale


def test_newton_that_cannot_converge_hands_back_to_the_sweeps(monkeypatch):
    """A linear solver that never converges: the sweeps finish the job, still verified."""
    p = reproducer_ih(6200, n=40, q_range=(1, 60))
    calls = []

    def broken(self, A, b, rtol=None, x0=None):
        calls.append(1)
        raise FloatingPointError("no convergence")
    monkeypatch.setattr(sweeping._AverageCostNewton, "_solve", broken)
    monkeypatch.setattr(sweeping, "NEWTON_AFTER", 0)
    sol = assert_matches_reference(p, "ih", method="sweep")
    assert calls and sol.method == "sweep"


# ---------------------------------------------------------------------- evaluation above DIRECT_MAX_N
def _evaluate_both(p, log_pi, form, monkeypatch, gamma=None):
    """(evaluation by the large-problem backends, evaluation by the LU, backends used)."""
    used = []
    solve = linalg.SparseSystem.solve

    def recording(self, *a, **k):
        x = solve(self, *a, **k)
        used.append(self.last_backend)
        return x
    with monkeypatch.context() as m:
        m.setattr(linalg, "DIRECT_MAX_N", 200)
        m.setattr(linalg.SparseSystem, "solve", recording)
        big = evaluate_policy(p, log_pi, form, gamma)
    with monkeypatch.context() as m:
        m.setattr(linalg, "KRYLOV_MIN_N", 10 ** 9)      # straight to the LU
        small = evaluate_policy(p, log_pi, form, gamma)
    return big, small, used


@pytest.mark.parametrize("policy", ["passive", "sharp", "nearly-trapped", "trapped"])
def test_evaluation_through_amg_matches_the_lu(policy, monkeypatch):
    """First exit on a 100×100 open grid (10⁴ states, exit times ~10⁵ steps: the Krylov probe
    stalls and AMG solves): values, visits and J as the LU gives them, J ≥ J*. A 3×3 pocket
    the policy leaves with probability ~e^{-12} per step ("nearly-trapped") still agrees; at
    ~e^{-30} ("trapped", ~10¹³ steps to leave) an answer may be +inf but never below the LU's."""
    p = grid_world(100, 100, formulation="fe").validate("fe")
    star = lmdp.solve(p, "fe")
    gen = torch.Generator().manual_seed(1)
    f = torch.zeros(p.n, dtype=torch.float64) if policy == "passive" else \
        star.v + 3.0 * torch.randn(p.n, generator=gen, dtype=torch.float64) if policy == "sharp" else 0.9 * star.v
    if policy in ("nearly-trapped", "trapped"):
        pocket = torch.as_tensor([r * 100 + c for r in range(40, 43) for c in range(40, 43)])
        inner = torch.as_tensor([41 * 100 + 41])
        f = f.clone()
        # the pocket's rim sits `depth` nats below everything around it
        depth = 12.0 if policy == "nearly-trapped" else 30.0
        f[pocket] = float(f[pocket].min()) - depth
        f[inner] = float(f[pocket].min())
    big, small, used = _evaluate_both(p, lmdp.tilted_log_pi(p, f), "fe", monkeypatch)
    if policy == "passive":
        assert "amg" in used, used
    assert big.objective >= star.objective * (1 - 1e-12)
    assert np.all(big.v.numpy()[p.nonterminal.numpy()] > 0)
    if policy == "trapped":
        assert np.all(big.v.numpy() >= small.v.numpy() * (1 - 1e-9))
        assert big.objective >= small.objective * (1 - 1e-9)
        # the states the LU gives up on are +inf here too: an iterative answer with a small
        # backward error once valued some of them at ~100 (the forward-error bound catches it)
        assert not torch.isfinite(big.v[~torch.isfinite(small.v)]).any()
        return
    # the pocket's exit time (~10⁹ steps) is the condition number: both answers carry ~1e-7
    rtol = 1e-6 if policy == "nearly-trapped" else 1e-9
    fin = torch.isfinite(small.v)
    assert torch.equal(fin, torch.isfinite(big.v))
    np.testing.assert_allclose(big.v[fin].numpy(), small.v[fin].numpy(), rtol=rtol)
    np.testing.assert_allclose(big.mu[fin].numpy(), small.mu[fin].numpy(), rtol=10 * rtol,
                               atol=1e-12 * float(small.mu[fin].abs().max()))
    assert big.objective == pytest.approx(small.objective, rel=rtol)


@pytest.mark.parametrize("form", ["ihd", "ih"])
def test_evaluation_of_other_formulations_through_the_large_path(form, monkeypatch):
    p = random_graph(1500, 4, seed=2, formulation=form).validate(form, 0.99)
    gen = torch.Generator().manual_seed(2)
    f = 5.0 * torch.randn(p.n, generator=gen, dtype=torch.float64)
    big, small, _ = _evaluate_both(p, lmdp.tilted_log_pi(p, f), form, monkeypatch, gamma=0.99)
    assert big.objective == pytest.approx(small.objective, rel=1e-10)
    scale = float(small.v.abs().max())
    assert float((big.v - small.v).abs().max()) <= 1e-9 * max(1.0, scale)
    assert math.isfinite(big.objective)
    assert big.objective >= lmdp.solve(p, form, 0.99).objective * (1 - 1e-12)


def test_a_stalled_krylov_probe_ends_early():
    """On a grid's long random-walk system the probe gives up after a few checks instead of
    running all its iterations."""
    p = grid_world(100, 100, formulation="fe").validate("fe")
    chain = evaluation._Chain(p, torch.exp(p.log_p0).numpy())
    system = chain.exit_system(p.nonterminal.numpy())
    calls = []
    A = system.A
    b = np.ones(A.shape[0])
    import scipy.sparse.linalg as spl
    monitor = linalg._probe_monitor(A, b)

    def counting(x):
        calls.append(1)
        monitor(x)
    with pytest.raises(linalg._ProbeStalled):
        spl.bicgstab(A, b, rtol=1e-14, atol=0.0, maxiter=linalg.KRYLOV_MAXITER, callback=counting)
    assert len(calls) < linalg.KRYLOV_MAXITER
