"""The first-exit certificate (MATH.md §10): Ĵ* = Σ μ0 (−log mean exp(−S_Π)) from rollouts of any
policy, against the exact J* of tabular LMDPs; its standard error, bias direction and gap."""

from __future__ import annotations

import functools
import math

import pytest
import torch

from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.random_graph import random_graph
from nmdp_torch.rollouts.certificate import (optimum_estimate, stratified_starts, tabular_optimum_estimate,
                                             tabular_path_costs)
from nmdp_torch.rollouts.tabular import sample_trajectories


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


PROBLEMS = {
    "grid": lambda: grid_world(6, 6, formulation="fe"),
    "rooms": lambda: grid_world(9, 9, layout="rooms", formulation="fe", goal_cost=2.0),
    "random_graph": lambda: random_graph(40, 4, seed=3, formulation="fe", terminal_cost=0.5),
}


@functools.lru_cache(maxsize=None)
def solve(name: str):
    p = PROBLEMS[name]().validate("fe")
    return p, lmdp.solve(p, "fe")


@pytest.fixture(scope="module", params=list(PROBLEMS))
def solved(request):
    return solve(request.param)


# ---------------------------------------------------------------------- the identity
def test_optimal_policy_gives_the_optimum_on_every_path(solved):
    """At Π*, S_Π* = v*(x0) on every path (the log-ratios telescope): the estimate is J* to
    rounding with zero spread, and the gap is zero."""
    p, sol = solved
    start = stratified_starts(p, 600)
    traj = sample_trajectories(p, sol.log_pi, start.numel(), 5000, "fe", gen(0), start=start)
    S = tabular_path_costs(p, traj, sol.log_pi)
    assert bool(traj.exited.all())
    assert torch.allclose(S, sol.v[start], rtol=0, atol=1e-9 * max(1.0, float(sol.v.abs().max())))
    est = optimum_estimate(S, traj.exited, start, p.mu0)
    assert est.estimate == pytest.approx(sol.objective, rel=1e-11)
    assert est.stderr < 1e-9 and abs(est.gap) < 1e-9


# (problem, λ): passive dynamics (λ = 0) where importance sampling from it works, partial tilts
CASES = [("random_graph", 0.0), ("random_graph", 0.5), ("random_graph", 0.9), ("grid", 0.5), ("grid", 0.9),
         ("rooms", 0.5), ("rooms", 0.9)]


@pytest.mark.parametrize("name,lam", CASES)
def test_any_policy_estimates_the_optimum_within_its_standard_error(name, lam):
    """Policies Π ∝ P0 exp(−λ f*): Ĵ* within 4 se of the exact J* (plus the O(se²) upward
    bias), the gap resolved, and J(Π) estimated by the same paths within its standard error."""
    p, sol = solve(name)
    log_pi = lmdp.tilted_log_pi(p, lam * sol.tilt)
    J = evaluate_policy(p, log_pi, "fe", None).objective
    est = tabular_optimum_estimate(p, log_pi, 8000, 20000, gen(1))
    assert est.unexited == 0 and est.ess > 4
    assert abs(est.estimate - sol.objective) < 4 * est.stderr + est.stderr ** 2
    assert est.stderr < 0.25 * (J - sol.objective)             # informative: the gap is resolved
    assert est.gap > 0 and est.metrics(objective=J)["estimated_gap"] == pytest.approx(J - est.estimate)
    assert abs(est.objective - J) < 4 * est.objective_stderr


def test_degenerate_weights_are_flagged_by_the_effective_sample_size():
    """Passive dynamics on a grid: the few cheap paths that dominate z are exponentially rare,
    the weights degenerate (ESS ≈ 1), the delta-method se is far too small — and the estimate
    is above J*, the direction Jensen predicts."""
    p, sol = solve("grid")
    est = tabular_optimum_estimate(p, p.log_p0, 3000, 20000, gen(1))
    assert est.ess < 2
    assert est.estimate > sol.objective + 3 * est.stderr
    # so metrics.json keeps the (upward-biased) estimate but reports no standard error for it
    m = est.metrics()
    assert m["optimum_estimate"] == est.estimate and m["optimum_estimate_se"] is None
    assert m["estimated_gap_se"] is None and m["certificate"]["reliable"] is False


def test_dropping_the_log_ratio_is_detected(solved):
    """The test above would fail if S omitted the log-ratio (S = Σ q + q_𝒯, the passive
    path-integral weight under the wrong measure)."""
    p, sol = solved
    log_pi = lmdp.tilted_log_pi(p, 0.5 * sol.tilt)
    start = stratified_starts(p, 8000)
    traj = sample_trajectories(p, log_pi, start.numel(), 20000, "fe", gen(1), start=start)
    # the path cost with log Π/P0 set to 0: Π's paths weighted as if they were P0's
    S_wrong = tabular_path_costs(p, traj, p.log_p0)
    bad = optimum_estimate(S_wrong, traj.exited, start, p.mu0)
    good = optimum_estimate(tabular_path_costs(p, traj, log_pi), traj.exited, start, p.mu0)
    assert abs(good.estimate - sol.objective) < 4 * good.stderr + good.stderr ** 2
    assert abs(bad.estimate - sol.objective) > 10 * max(bad.stderr, good.stderr)


def test_start_distribution_average_of_logs_not_log_of_average():
    """The certificate matches the trainers' objective Σ μ0 v*(x0) (one estimate per start);
    −log Σ μ0 z(x0) is a different (smaller) number and would fail this test."""
    p = random_graph(30, 3, seed=5, formulation="fe").validate("fe")
    sol = lmdp.solve(p, "fe")
    est = tabular_optimum_estimate(p, sol.log_pi, 200, 5000, gen(2))
    assert est.starts == int((p.mu0 > 0).sum())
    assert est.estimate == pytest.approx(float(p.mu0 @ sol.v), rel=1e-11)
    risk_seeking = -math.log(float(p.mu0 @ torch.exp(-sol.v)))
    assert est.estimate - risk_seeking > 0.05


def test_finite_sample_bias_is_upward_and_shrinks_with_n():
    """Jensen: E[Ĵ*] ≥ J*. Over 4000 repetitions of N = 4 paths from one start the mean
    estimate is above J* by many standard errors of that mean; at N = 256 the bias is far smaller
    (bias ≈ se²/2 = O(1/N))."""
    p = grid_world(5, 5, formulation="fe", start="corner").validate("fe")
    sol = lmdp.solve(p, "fe")
    log_pi = lmdp.tilted_log_pi(p, 0.5 * sol.tilt)
    start0 = int(torch.nonzero(p.mu0)[0])
    bias = {}
    for N, R in ((4, 4000), (256, 200)):
        traj = sample_trajectories(p, log_pi, N * R, 20000, "fe", gen(3), start=torch.full((N * R,), start0))
        S = tabular_path_costs(p, traj, log_pi).reshape(R, N)
        J_hat = -(torch.logsumexp(-S, 1) - math.log(N))
        bias[N] = (float(J_hat.mean()) - sol.objective, float(J_hat.std()) / math.sqrt(R))
    assert bias[4][0] > 5 * bias[4][1]
    assert abs(bias[256][0]) < 3 * bias[256][1] + 0.05 * bias[4][0]
    assert bias[256][0] < 0.2 * bias[4][0]


# ---------------------------------------------------------------------- the estimator itself
def test_estimator_is_shift_invariant_and_matches_the_delta_method():
    g = gen(4)
    S = 3.0 + torch.rand(50, generator=g, dtype=torch.float64)
    est = optimum_estimate(S)
    w = torch.exp(-S)
    assert est.estimate == pytest.approx(-math.log(float(w.mean())), rel=1e-14)
    assert est.stderr == pytest.approx(float(w.std()) / math.sqrt(50) / float(w.mean()), rel=1e-12)
    far = optimum_estimate(S + 1e4)              # exp(−1e4) underflows; the shift does not
    assert far.estimate == pytest.approx(est.estimate + 1e4, rel=1e-14)
    assert far.stderr == pytest.approx(est.stderr, rel=1e-10)
    assert est.gap >= 0 and est.objective == pytest.approx(float(S.mean()))
    # gap influence ψ = (S − S̄) + (w − w̄)/w̄
    psi = (S - S.mean()) + (w - w.mean()) / w.mean()
    assert est.gap_stderr == pytest.approx(float(psi.std()) / math.sqrt(50), rel=1e-12)


def test_stratified_weights_and_unexited_paths():
    S = torch.tensor([1.0, 2.0, 5.0, 5.0, 7.0, 9.0], dtype=torch.float64)
    start = torch.tensor([0, 0, 2, 2, 2, 2])
    mu0 = torch.tensor([0.25, 0.0, 0.75], dtype=torch.float64)
    exited = torch.tensor([True, True, True, True, True, False])
    est = optimum_estimate(S, exited, start, mu0)
    J0 = -math.log((math.exp(-1) + math.exp(-2)) / 2)
    J2 = -math.log((2 * math.exp(-5) + math.exp(-7)) / 4)      # the unexited path weighs 0
    assert est.estimate == pytest.approx(0.25 * J0 + 0.75 * J2, rel=1e-14)
    assert est.unexited == 1 and est.starts == 2 and est.paths == 6
    with pytest.raises(ValueError, match="start state 2"):
        optimum_estimate(S[:3], None, start[:3], mu0)          # one path from state 2
    with pytest.raises(ValueError, match="μ0 = 0"):
        optimum_estimate(S, None, torch.tensor([0, 0, 2, 2, 1, 1]), mu0)
    with pytest.raises(ValueError, match="not finite"):
        optimum_estimate(torch.tensor([1.0, math.nan]))
    none = optimum_estimate(S[:2], torch.tensor([False, False]))
    assert none.estimate == math.inf and none.stderr == math.inf


def test_nmdp_costs_are_refused():
    p = grid_world(4, 4, formulation="fe", cost_type="nmdp").validate("fe")
    with pytest.raises(Exception, match="LMDP"):
        tabular_optimum_estimate(p, p.log_p0, 10, 100, gen(0))


# ---------------------------------------------------------------------- candidates (pendulum LMDP)
class _Tilt(torch.nn.Module):
    """A fixed tilt of the pendulum's next states, non-linear on the scale of one step's noise."""

    def __init__(self, scale: float):
        super().__init__()
        self.scale = scale

    def forward(self, states):
        u = states[..., 1] / self.scale
        return 1.5 * u + torch.cos(2 * u)


@pytest.mark.parametrize("scheme", ["cells", "random"])
def test_candidate_log_ratio_is_the_density_ratio_of_the_process_followed(scheme):
    """One step from the start, 4000 rollouts: the recorded log Π/P0 of the drawn next state
    satisfies the one-step identity E_Π[exp(−log Π/P0)] = 1 (exactly per candidate set for
    ``random``, over the cells for ``cells``) and its mean is the step's KL. A sign error or
    the KL in place of the realised ratio breaks the first."""
    from nmdp_torch.policies import TiltedPolicy
    from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP
    from nmdp_torch.rollouts.candidates import sample_candidate_trajectories
    problem = PendulumLMDP()
    policy = TiltedPolicy(_Tilt(problem.velocity_std))
    B = 4000
    traj = sample_candidate_trajectories(problem, policy, B, 1, "ihd", scheme, 32, gen(7), keep_candidates=False)
    lr, kl = traj.log_ratio[:, 0], traj.kl[:, 0]
    ratio = torch.exp(-lr)
    assert float(kl.mean()) > 0.3                                    # the tilt matters
    if scheme == "random":
        # Σ_i w_i · 1/(M w_i) = 1 for every candidate set: the draw's weight averages to 1
        assert float(ratio.mean()) == pytest.approx(1.0, abs=4 * float(ratio.std()) / math.sqrt(B))
    else:
        assert abs(float(ratio.mean()) - 1.0) < 4 * float(ratio.std()) / math.sqrt(B)
    assert abs(float(lr.mean()) - float(kl.mean())) < 4 * float(lr.std()) / math.sqrt(B)


def test_passive_cells_have_zero_log_ratio():
    from nmdp_torch.policies import TiltedPolicy
    from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP
    from nmdp_torch.rollouts.candidates import sample_candidate_trajectories
    from nmdp_torch.rollouts.certificate import candidate_path_costs

    class Zero(torch.nn.Module):
        def forward(self, states):
            return torch.zeros(states.shape[:-1], dtype=torch.float64)

    problem = PendulumLMDP()
    traj = sample_candidate_trajectories(problem, TiltedPolicy(Zero()), 16, 20, "fe", "cells", 16, gen(8),
                                         keep_candidates=False)
    assert float(traj.log_ratio.abs().max()) < 1e-12
    S = candidate_path_costs(traj)
    assert torch.allclose(S, (traj.q * traj.active).sum(1), rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- in the trainers' metrics
def test_tabular_first_exit_run_reports_the_certificate_beside_j(tmp_path):
    """A few exact-critic steps from f = 0 (a policy between P0 and Π*): metrics.json has Ĵ*
    within its standard error of the exact optimum, and the gap J − Ĵ*; other formulations and
    certificate_rollouts=0 report none."""
    import json
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    cfg = compose("problem=random_graph", "formulation=fe", "critic=exact", "algo.iterations=2",
                  "algo.certificate_rollouts=4000", "progress=false", "checkpoint_every=100000")
    m = build_trainer(cfg, str(tmp_path)).fit()
    assert m["relative_gap"] > 1e-3                      # not yet optimal: the estimate has spread
    se = m["optimum_estimate_se"]
    assert 0 < se < 0.5 * (m["objective"] - m["optimum"])
    assert abs(m["optimum_estimate"] - m["optimum"]) < 4 * se + se ** 2
    assert m["estimated_gap"] == pytest.approx(m["objective"] - m["optimum_estimate"])
    assert json.loads((tmp_path / "metrics.json").read_text())["optimum_estimate"] == m["optimum_estimate"]
    off = build_trainer(compose("problem=random_graph", "formulation=fe", "critic=exact", "algo.iterations=1",
                                "algo.certificate_rollouts=0", "progress=false"), str(tmp_path / "off")).fit()
    ihd = build_trainer(compose("problem=random_graph", "formulation=ihd", "critic=exact", "algo.iterations=1",
                                "progress=false"), str(tmp_path / "ihd")).fit()
    assert "optimum_estimate" not in off and "optimum_estimate" not in ihd
    few = build_trainer(compose("problem=random_graph", "formulation=fe", "critic=exact", "algo.iterations=1",
                                "algo.certificate_rollouts=100", "progress=false"), str(tmp_path / "few")).fit()
    assert "optimum_estimate" not in few and few["certificate"].startswith("skipped: μ0 has 97 start states")


@pytest.mark.slow
def test_pendulum_first_exit_run_reports_the_certificate(tmp_path):
    """The candidate trainer's final evaluation rollouts (cells) carry the certificate into
    metrics.json; its gap is paired with the reported J from the same rollouts."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    cfg = compose("problem=pendulum_lmdp", "formulation=fe", "algo.iterations=1", "algo.num_trajectories=4",
                  "algo.horizon=20", "algo.candidates=4", "algo.eval_rollouts=16", "algo.eval_candidates=16",
                  "critic.epochs=2", "critic.hidden=[16,16]", "policy.hidden=[16,16]", "progress=false")
    m = build_trainer(cfg, str(tmp_path)).fit()
    assert m["certificate"]["paths"] == 16 and m["certificate"]["unexited"] < 16
    assert m["optimum_estimate"] < m["objective"] and m["optimum_estimate_se"] > 0
    assert m["estimated_gap"] == pytest.approx(m["objective"] - m["optimum_estimate"], rel=1e-9)
