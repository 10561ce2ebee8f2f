"""The pendulum as a continuous LMDP (docs/pendulum_lmdp.md): discretised ground truth, candidates,
the shared Theorem 8 estimator on candidate sets, the candidate KL, and training."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.exact.pendulum_lmdp import reference
from nmdp_torch.gradients.infinite_horizon import exact_visitation, tabular_gradient, theorem8_gradient
from nmdp_torch.policies.tilted import FeatureMLPTilt, LookupFeatures, TiltedPolicy
from nmdp_torch.problems.pendulum import euler_step
from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP, gauss_hermite
from nmdp_torch.problems.successors import Successors
from nmdp_torch.rollouts.candidates import sample_candidate_trajectories

FORMS = [("ihd", 0.95), ("fe", None), ("ih", None)]


@pytest.fixture(scope="module")
def pend():
    return PendulumLMDP()


def mlp_policy(featurize, seed=0, scale=1.0):
    torch.manual_seed(seed)
    tilt = FeatureMLPTilt(featurize, 3, [16, 16])
    with torch.no_grad():
        for p in tilt.parameters():
            p.mul_(scale)
    return TiltedPolicy(tilt)


# ---------------------------------------------------------------------- discretisation
def test_discretisation_is_a_valid_lmdp_whose_angles_land_on_nodes(pend):
    tab = pend.discretise(0.8, "fe").validate("fe")
    na, nw = tab.grid_shape
    assert np.allclose(np.asarray(tab.scipy_P0().sum(1)).ravel(), 1.0, atol=1e-12)
    dw, da = tab.extras["d_omega"], 2 * math.pi / na
    assert da == pytest.approx(pend.dt * dw, rel=1e-12)
    # every successor of a non-terminal state: α' = α + dt ω' exactly (mod 2π), on a node
    st = tab.extras["states"]
    rows, cols = tab.edge_row, tab.indices
    live = ~tab.terminal[rows]
    a_next = st[rows, 0] + pend.dt * st[cols, 1]
    diff = torch.remainder(a_next - st[cols, 0] + math.pi, 2 * math.pi) - math.pi
    assert diff[live].abs().max() < 1e-9
    # ω' has the Gaussian's mean and (binned) variance σ² + Δω²/12 away from the ω edges
    P = tab.scipy_P0()
    i = (na // 4) * nw + nw // 2                     # α = −π/2, ω = 0: far from the ω edges
    w_next = st[P.indices[P.indptr[i]:P.indptr[i + 1]], 1].numpy()
    p = P.data[P.indptr[i]:P.indptr[i + 1]]
    m = float(st[i, 1] + pend.dt * (-pend.mgl * math.sin(float(st[i, 0]))))
    assert abs(p @ w_next - m) < 0.05 * dw
    var = p @ (w_next - p @ w_next) ** 2
    assert var == pytest.approx(pend.velocity_std ** 2 + dw ** 2 / 12, rel=0.02)
    assert tab.mu0[tab.mu0 > 0].item() == 1 and st[tab.mu0 > 0].abs().max() < 1e-12   # starts at (0, 0)


@pytest.mark.parametrize("formulation,gamma", FORMS)
def test_iterative_solver_matches_the_direct_solver(pend, formulation, gamma):
    tab = pend.discretise(0.8, formulation)
    direct = lmdp.solve(tab, formulation, gamma)
    it = lmdp.solve_by_iteration(tab, formulation, gamma, tol=1e-12)
    assert it.objective == pytest.approx(direct.objective, rel=1e-9)
    res = lmdp.bellman_residual(tab, it.v, formulation, gamma, it.rho).abs().max()
    assert res <= 1e-10 * max(1.0, float(it.v.abs().max()))
    # its policy attains J*
    J = evaluate_policy(tab, it.log_pi, formulation, gamma).objective
    assert J == pytest.approx(direct.objective, rel=1e-9)


def test_shipped_reference_is_refined_to_one_percent():
    for f, g in (("ihd", 0.99), ("fe", None), ("ih", None)):
        ref = reference(PendulumLMDP(), f, g, compute=False)       # shipped: no solve here
        assert ref["converged"] and ref["refinement"][-1]["relative_change"] < 0.01
        assert len(ref["refinement"]) >= 3 and ref["optimum_discretised"] == ref["refinement"][-1]["optimum"]


# ---------------------------------------------------------------------- candidates
def test_candidates_are_one_mujoco_step_of_the_passive_dynamics(pend):
    gen = torch.Generator().manual_seed(0)
    x = torch.tensor([[0.3, -1.0], [2.0, 4.0], [-3.0, 0.5]], dtype=torch.float64)
    for scheme in ("random", "gauss_hermite"):
        succ = pend.candidates(x, scheme, 7, gen)
        assert succ.num_sources == 3 and len(succ) == 21
        assert torch.allclose(torch.logsumexp(succ.log_base.view(3, 7), 1), torch.zeros(3, dtype=torch.float64))
        # recover the noise by inverse dynamics; the step is MuJoCo's semi-implicit Euler
        src = x[succ.seg]
        eps = pend.inertia * (succ.next[:, 1] - src[:, 1]) / pend.dt + pend.mgl * torch.sin(src[:, 0])
        a, w = euler_step(src[:, 0], src[:, 1], eps, pend.dt, pend.inertia, pend.mgl)
        assert torch.allclose(succ.next[:, 1], w, atol=1e-10)
        assert torch.allclose(torch.remainder(succ.next[:, 0] - a + math.pi, 2 * math.pi) - math.pi,
                              torch.zeros_like(a), atol=1e-10)
    sub = succ.take(torch.tensor([2, 0]))                      # a subset of sources, renumbered
    assert torch.equal(sub.next, torch.cat([succ.next[14:21], succ.next[0:7]])) and sub.num_sources == 2
    assert torch.equal(sub.seg, torch.arange(2).repeat_interleave(7)) and torch.equal(sub.source, x[[2, 0]])
    nodes, log_w = gauss_hermite(7)
    assert torch.allclose(eps.view(3, 7)[0] / pend.noise_std, nodes, atol=1e-8)
    assert float(torch.exp(log_w) @ nodes ** 2) == pytest.approx(1.0, rel=1e-12)    # N(0, 1) variance


def exact_continuous_kl(pend, policy, x, nodes=150):
    """KL(Π‖P0) of the continuous tilt by very fine Gauss–Hermite quadrature."""
    succ = pend.candidates(x, "gauss_hermite", nodes)
    with torch.no_grad():
        lp = policy.log_prob(succ)
    return succ.expect(torch.exp(lp), lp - succ.log_base)


def test_candidate_kl_converges_to_the_exact_kl(pend):
    class Tilt(torch.nn.Module):     # a strong, smooth tilt: KL of order 0.1–1
        def forward(self, s):
            return 3 * torch.sin(s[..., 0]) + 2 * s[..., 1]
    policy = TiltedPolicy(Tilt())
    x = torch.tensor([[0.0, 0.0], [1.5, 3.0], [3.0, -2.0], [-2.0, 5.0]], dtype=torch.float64)
    exact = exact_continuous_kl(pend, policy, x)
    assert exact.min() > 1e-3                                   # a real tilt
    gen = torch.Generator().manual_seed(0)
    errors = []
    for M in (4, 16, 64, 256, 1024):
        kls = torch.stack([policy.kl(pend.candidates(x, "random", M, gen)).detach() for _ in range(100)])
        errors.append(float(((kls - exact) ** 2).mean().sqrt() / exact.mean()))
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 0.1 and errors[0] > 4 * errors[-1], errors
    gh = [float((policy.kl(pend.candidates(x, "gauss_hermite", M)).detach() - exact).abs().max() / exact.mean())
          for M in (8, 16, 32)]
    assert gh[-1] < 1e-6 and gh[-1] < gh[0], gh
    # cells: a midpoint rule, second order in the cell width
    cells = [float((policy.kl(pend.candidates(x, "cells", M)).detach() - exact).abs().max() / exact.mean())
             for M in (64, 128, 256)]
    assert cells[-1] < 1e-3 and 3 < cells[0] / cells[1] < 5 and 3 < cells[1] / cells[2] < 5, cells


# ---------------------------------------------------------------------- Theorem 8 on candidates
def tabular_random_candidates(tab, states, M, gen):
    """M draws x' ~ P0(·|x) of each state of a table, as a weighted candidate set (weights 1/M)."""
    rows = tab.successors(states)
    draws = torch.stack([rows.next[rows.sample(rows.log_base, gen)] for _ in range(M)], 1)   # (S, M)
    S = states.numel()
    return Successors(seg=torch.arange(S).repeat_interleave(M), log_base=torch.full((S * M,), -math.log(M),
                      dtype=torch.float64), next=draws.reshape(-1), num_sources=S, source=states)


@pytest.mark.parametrize("formulation,gamma", [("ihd", 0.95), ("fe", None)])
def test_sampled_candidate_gradient_is_the_exact_theorem8_gradient_in_mean(pend, formulation, gamma):
    """On the discretised pendulum: the exact Theorem 8 gradient (enumerated successors, exact
    μ and v) against the mean of the same estimator on M random P0 draws per state."""
    tab = pend.discretise(0.8, formulation)
    policy = mlp_policy(LookupFeatures(tab.features), seed=2, scale=2.0)
    params = list(policy.parameters())
    with torch.no_grad():
        log_pi = policy.log_prob(tab.successors())
    ev = evaluate_policy(tab, log_pi, formulation, gamma)
    vis = exact_visitation(tab, ev, formulation)
    # the states that carry 99 % of μ (keeps the sample small); the exact gradient restricted to them
    order = torch.argsort(vis.weights, descending=True)
    keep = order[: int((torch.cumsum(vis.weights[order], 0) < 0.99 * vis.weights.sum()).sum()) + 1]
    sub = type(vis)(vis.states[keep], vis.weights[keep])
    exact = torch.cat([g.reshape(-1) for g in tabular_gradient("theorem8", policy, tab, sub, ev.v, formulation,
                                                               gamma, params)])
    gbar = gamma if formulation == "ihd" else 1.0
    gen = torch.Generator().manual_seed(0)
    draws = []
    for _ in range(30):
        succ = tabular_random_candidates(tab, sub.states, 128, gen)
        g = theorem8_gradient(policy, succ, sub.weights, ev.v[succ.next], gbar, params)
        draws.append(torch.cat([x.reshape(-1) for x in g]))
    draws = torch.stack(draws)
    mean, se = draws.mean(0), draws.std(0) / math.sqrt(draws.shape[0])
    # overall: the relative error is small, and per coordinate within sampling error + O(1/M) bias
    assert float((mean - exact).norm() / exact.norm()) < 0.05
    z = (mean - exact).abs() / (se + 1e-3 * exact.abs().max())
    assert float((z < 4).double().mean()) > 0.95


def test_gauss_hermite_gradient_is_deterministic_and_close_to_the_random_mean(pend):
    """Continuous states: with a fixed smooth v and a batch of states, Gauss–Hermite candidates
    give the continuous Theorem 8 gradient to quadrature accuracy; random candidates agree in mean."""
    policy = mlp_policy(pend.features, seed=3, scale=2.0)
    params = list(policy.parameters())
    v = lambda s: 3 * torch.cos(s[..., 0]) + 0.1 * s[..., 1] ** 2
    gen = torch.Generator().manual_seed(1)
    x = torch.stack([torch.rand(64, generator=gen, dtype=torch.float64) * 2 * math.pi - math.pi,
                     torch.randn(64, generator=gen, dtype=torch.float64) * 3], -1)
    mu = torch.full((64,), 1 / 64, dtype=torch.float64)

    def grad(scheme, M):
        succ = pend.candidates(x, scheme, M, gen)
        return torch.cat([g.reshape(-1) for g in theorem8_gradient(policy, succ, mu, v(succ.next), 0.99, params)])

    fine = grad("gauss_hermite", 200)
    gh = grad("gauss_hermite", 24)
    assert torch.equal(gh, grad("gauss_hermite", 24))                     # deterministic
    assert float((gh - fine).norm() / fine.norm()) < 1e-6
    cells = grad("cells", 256)
    assert torch.equal(cells, grad("cells", 256))
    assert float((cells - fine).norm() / fine.norm()) < 1e-3
    draws = torch.stack([grad("random", 64) for _ in range(60)])
    mean = draws.mean(0)
    assert float((mean - fine).norm() / fine.norm()) < 0.05


# ---------------------------------------------------------------------- rollouts and training
def test_candidate_rollouts_are_reproducible_and_stop_at_exit(pend):
    policy = mlp_policy(pend.features, seed=4)
    run = lambda: sample_candidate_trajectories(pend, policy, 8, 50, "fe", "random", 8,
                                                torch.Generator().manual_seed(5))
    a, b = run(), run()
    assert torch.equal(a.states, b.states)
    assert a.succ.num_sources == int(a.active.sum()) and len(a.succ) == 8 * a.succ.num_sources
    start = pend.is_terminal(torch.tensor([[math.pi, 0.0]], dtype=torch.float64))
    assert bool(start.all())
    up = sample_candidate_trajectories(pend, policy, 4, 10, "fe", "random", 8, torch.Generator().manual_seed(0),
                                       start=torch.tensor([[math.pi, 0.0]] * 4, dtype=torch.float64))
    assert up.active.numel() == 0 or not bool(up.active.any())


def test_a_short_training_run_lowers_the_objective(tmp_path):
    """Average cost (no truncation to choose, reference shipped): 15 small iterations beat the
    passive dynamics (f = 0) clearly, by the Monte Carlo J on MuJoCo."""
    from conftest import compose
    from nmdp_torch.trainers import build_trainer
    from nmdp_torch.trainers.candidates import monte_carlo_objective
    cfg = compose("problem=pendulum_lmdp", "formulation=ih", "algo.iterations=15", "algo.num_trajectories=32",
                  "algo.horizon=100", "algo.burn_in=30", "algo.candidates=8", "algo.eval_rollouts=32",
                  "algo.eval_burn_in=50", "algo.eval_candidates=32", "algo.eval_kl_nodes=16", "critic.epochs=10")
    trainer = build_trainer(cfg, str(tmp_path))
    before = monte_carlo_objective(trainer.problem, trainer.policy, "ih", None, 32, 32, 16,
                                   torch.Generator().manual_seed(9), burn_in=50)
    metrics = trainer.fit()
    assert metrics["objective"] < before["objective"] - 3 * (before["stderr"] + metrics["objective_stderr"])
    for key in ("objective", "objective_stderr", "optimum_discretised", "relative_gap", "iterations",
                "env_steps", "wall_time_s"):
        assert key in metrics
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["optimum_discretised"] == pytest.approx(reference(trainer.problem, "ih", None)["optimum_discretised"])
    assert metrics["objective"] > 0.95 * on_disk["optimum_discretised"]      # cannot beat the optimum
    steps = on_disk["candidate_steps"]                  # candidates by the affine path (MATH.md §7a)
    assert steps["affine_refused"] is None and steps["affine_candidate_batches"] > 0 and steps["full_candidate_batches"] == 0


TINY = ["problem=pendulum_lmdp", "formulation=fe", "algo.num_trajectories=4", "algo.horizon=20",
        "algo.candidates=4", "algo.eval_rollouts=8", "algo.eval_candidates=8", "algo.eval_kl_nodes=8",
        "critic.epochs=2", "critic.hidden=[16,16]", "policy.hidden=[16,16]"]


def test_cli_train_resume_evaluate(cli, tmp_path):
    a = cli("train.py", *TINY, "algo.iterations=4", "hydra.run.dir=a")
    b = cli("train.py", *TINY, "algo.iterations=2", "hydra.run.dir=b")
    assert a.returncode == b.returncode == 0, a.stderr + b.stderr
    c = cli("train.py", f"resume={tmp_path / 'b' / 'checkpoint.pt'}", "algo.iterations=4", "hydra.run.dir=c")
    assert c.returncode == 0, c.stderr
    ma, mc = (json.loads((tmp_path / d / "metrics.json").read_text()) for d in ("a", "c"))
    assert mc["objective"] == ma["objective"] and mc["env_steps"] == ma["env_steps"]
    for key in ("objective", "objective_stderr", "optimum_discretised", "relative_gap", "iterations",
                "env_steps", "wall_time_s"):
        assert key in ma
    assert ma["optimum_discretised"] == pytest.approx(18.6925, rel=1e-4)
    e = cli("evaluate.py", f"checkpoint={tmp_path / 'a' / 'checkpoint.pt'}", "num_rollouts=8", "animate=false",
            "hydra.run.dir=eval")
    assert e.returncode == 0, e.stderr
    m = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert m["objective"] > 0 and m["objective_stderr"] >= 0 and "exit_fraction" in m
    assert (tmp_path / "eval" / "evaluation.png").stat().st_size > 20_000


@pytest.mark.parametrize("formulation,expected", [("fe", 256), ("ihd", 64), ("ih", 64)])
def test_rollouts_per_iteration_default_by_formulation(tmp_path, formulation, expected):
    """FE runs exit after ~26 steps, so its default batch is 256 rollouts (64 elsewhere)."""
    from conftest import compose
    from nmdp_torch.errors import ConfigError
    from nmdp_torch.trainers import build_trainer
    assert build_trainer(compose("problem=pendulum_lmdp", f"formulation={formulation}"),
                         str(tmp_path)).num_trajectories == expected
    assert build_trainer(compose("problem=pendulum_lmdp", f"formulation={formulation}", "algo.num_trajectories=8"),
                         str(tmp_path)).num_trajectories == 8
    with pytest.raises(ConfigError, match="algo.num_trajectories"):
        build_trainer(compose("problem=pendulum_lmdp", f"formulation={formulation}", "algo.num_trajectories=0"),
                      str(tmp_path))


def test_bad_candidate_settings_fail_with_one_line(cli, tmp_path):
    r = cli("train.py", *TINY, "algo.candidates=0")
    assert r.returncode != 0 and r.stderr.strip().splitlines()[-1].startswith("error:")
    assert "algo.candidates" in r.stderr
    r = cli("train.py", *TINY, "algo.candidate_scheme=sobol")
    assert r.returncode != 0 and "Invalid value 'sobol'" in r.stderr
    r = cli("train.py", *TINY, "algo.eval_scheme=sir")
    assert r.returncode != 0 and "Invalid value 'sir'" in r.stderr
    r = cli("train.py", *TINY, "algo.eval_candidates=1")
    assert r.returncode != 0 and "algo.eval_candidates" in r.stderr.strip().splitlines()[-1]
    r = cli("train.py", *TINY, "algo.candidate_scheme=cells", "algo.candidates=1")
    assert r.returncode != 0 and "cells" in r.stderr.strip().splitlines()[-1]
    r = cli("train.py", *TINY, "problem.sigma0=-1")
    assert r.returncode != 0 and "problem.sigma0" in r.stderr.strip().splitlines()[-1]
    r = cli("train.py", *TINY, "problem.alpha0=3.14159")
    assert r.returncode != 0 and "first-exit target" in r.stderr.strip().splitlines()[-1]


class _LinearOmegaTilt(torch.nn.Module):
    """f(x') = β ω': the exact tilt of P0 is again Gaussian in ω', mean shifted by −β s²."""

    def __init__(self, beta):
        super().__init__()
        self.beta = beta

    def forward(self, states):
        return self.beta * states[..., 1]


@pytest.mark.parametrize("M", [32, 128])
def test_cells_scheme_samples_the_exact_tilt_and_charges_its_kl(pend, M):
    """The ``cells`` evaluation draws next states from P0·exp(−f) itself (noise redrawn in the
    chosen cell) and charges that policy's KL: with f = β ω' both are known in closed form."""
    beta, n = 3.0, 10000
    policy = TiltedPolicy(_LinearOmegaTilt(beta))
    x = torch.tensor([[1.0, 0.5]], dtype=torch.float64)
    s = pend.velocity_std
    mean0 = float(pend.step(x, torch.zeros(1))[0, 1])                   # ω' under zero noise
    traj = sample_candidate_trajectories(pend, policy, n, 1, "ihd", "cells", M, torch.Generator().manual_seed(0),
                                         start=x.expand(n, 2), keep_candidates=False)
    w = traj.states[:, 1, 1]
    assert abs(float(w.mean()) - (mean0 - beta * s * s)) < 4 * s / math.sqrt(n)
    assert abs(float(w.std()) / s - 1) < 4 / math.sqrt(2 * n)          # 4 standard errors of a std
    # the sampled ω' are continuous (redrawn inside cells), not M node values
    assert torch.unique(w).numel() > n // 2
    # f held constant over cells of width h (in σ) changes the KL by about (β s h)²/24
    h = 2 * 6.0 / M
    assert abs(float(traj.kl[0, 0]) - (beta * s) ** 2 / 2) < 2 * (beta * s * h) ** 2 / 24 + 1e-6
    # the within-cell redraw is exactly P0: with f ≡ 0 the noise is N(0, s²)
    flat = sample_candidate_trajectories(pend, TiltedPolicy(_LinearOmegaTilt(0.0)), n, 1, "ihd", "cells", M,
                                         torch.Generator().manual_seed(1), start=x.expand(n, 2),
                                         keep_candidates=False)
    z = (flat.states[:, 1, 1] - mean0) / s
    assert abs(float(z.mean())) < 4 / math.sqrt(n) and abs(float(z.std()) - 1) < 4 / math.sqrt(2 * n)
    assert float(flat.kl.abs().max()) < 1e-12


def test_init_policy_starts_a_first_exit_run_from_another_runs_tilt(cli, tmp_path):
    # an IHD run's f_θ as the first-exit start (cart-pole FE: P0 almost never exits, so the FE
    # gradient from f = 0 has no signal; docs/mujoco_lmdp.md); a misfit says so in one line
    ihd = [a for a in TINY if a != "formulation=fe"] + ["formulation=ihd"]
    a = cli("train.py", *ihd, "algo.iterations=2", "hydra.run.dir=ihd")
    assert a.returncode == 0, a.stderr
    ckpt = tmp_path / "ihd" / "checkpoint.pt"
    from conftest import compose
    from nmdp_torch.checkpoint import load_checkpoint
    from nmdp_torch.trainers import build_trainer
    trainer = build_trainer(compose(*TINY, "algo.iterations=1", f"algo.init_policy={ckpt}"), str(tmp_path / "fe"))
    trainer.start_fresh()                  # what fit() does first in a run that restored no state
    saved = load_checkpoint(str(ckpt))["state"]["policy"]
    assert all(torch.equal(trainer.policy.state_dict()[k], v) for k, v in saved.items())
    fresh = build_trainer(compose(*TINY, "algo.iterations=1"), str(tmp_path / "fresh"))
    assert not all(torch.equal(fresh.policy.state_dict()[k], v) for k, v in saved.items())
    bad = cli("train.py", *TINY, "policy.hidden=[8]", f"algo.init_policy={ckpt}", "hydra.run.dir=bad")
    assert bad.returncode != 0 and "algo.init_policy" in bad.stderr and "policy config" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "Unexpected key" in bad.stderr and not (tmp_path / "bad").exists()   # what is wrong; no run folder left
    missing = cli("train.py", *TINY, f"algo.init_policy={tmp_path / 'nope.pt'}", "hydra.run.dir=missing")
    assert missing.returncode != 0 and "checkpoint not found" in missing.stderr

    # resume and evaluate never read it again: the IHD checkpoint may be gone by then
    fe = cli("train.py", *TINY, "algo.iterations=1", f"algo.init_policy={ckpt}", "hydra.run.dir=fe")
    assert fe.returncode == 0, fe.stderr
    ckpt.rename(tmp_path / "moved.pt")
    again = cli("train.py", f"resume={tmp_path / 'fe' / 'checkpoint.pt'}", "algo.iterations=2", "hydra.run.dir=fe2")
    assert again.returncode == 0, again.stderr
    ev = cli("evaluate.py", f"checkpoint={tmp_path / 'fe2' / 'checkpoint.pt'}", "num_rollouts=4", "hydra.run.dir=ev")
    assert ev.returncode == 0, ev.stderr
