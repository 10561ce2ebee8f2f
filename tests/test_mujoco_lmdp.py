"""Any MuJoCo model as a continuous LMDP (problems/mujoco_lmdp.py): the pendulum reproduced, m-dimensional
candidate schemes exact, the user's model and functions through the CLI, one-line errors."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch

from nmdp_torch.errors import ConfigError, UserError
from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP, tensor_nodes, tensor_size
from nmdp_torch.problems.mujoco_nmdp import load_mjcf
from nmdp_torch.problems.pendulum import wrap_angle
from nmdp_torch.problems.pendulum_lmdp import PendulumLMDP, gauss_hermite, noise_cells
from nmdp_torch.rollouts.candidates import sample_candidate_trajectories
from nmdp_torch.trainers.candidates import per_run_costs

D = torch.float64
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def pendulum_q(qpos, qvel):
    return 0.3 * (1 + torch.cos(qpos[..., 0]))


def arm_q(qpos, qvel):
    return 0.1 * (1 - torch.cos(qpos[..., 0] - 1.0)) + 0.01 * (qvel ** 2).sum(-1)


@pytest.fixture(scope="module")
def arm():
    return MuJoCoLMDP(load_mjcf("arm2"), arm_q, sigma0=[1.0, 0.5])


@pytest.mark.parametrize("scheme,M", [("random", 16), ("gauss_hermite", 16), ("cells", 64)])
def test_the_pendulum_model_reproduces_pendulum_lmdp(scheme, M):
    """The generic class on the shipped pendulum model draws the same candidates, weights and next
    states (including the cells redraw) as the hand-built PendulumLMDP, from the same generator."""
    ref = PendulumLMDP()
    gen = MuJoCoLMDP(load_mjcf("pendulum"), pendulum_q, sigma0=2.0, dt=0.05)
    x = torch.randn(40, 2, generator=torch.Generator().manual_seed(0), dtype=D) * 2
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    s1, s2 = ref.candidates(x, scheme, M, g1), gen.candidates(x, scheme, M, g2)
    d = s1.next - s2.next
    assert wrap_angle(d[:, 0]).abs().max() < 1e-12 and d[:, 1].abs().max() < 1e-12
    assert torch.allclose(s1.log_base, s2.log_base, atol=1e-14)
    pick = torch.arange(40) * M + torch.randint(0, M, (40,), generator=torch.Generator().manual_seed(1))
    n1, n2 = ref.next_states(x, s1, pick, scheme, M, g1), gen.next_states(x, s2, pick, scheme, M, g2)
    d = n1 - n2
    assert wrap_angle(d[:, 0]).abs().max() < 1e-12 and d[:, 1].abs().max() < 1e-12
    assert torch.allclose(ref.features(x), gen.features(x), atol=1e-14)
    assert torch.allclose(ref.q(x), gen.q(x), atol=1e-14)


def test_tensor_gauss_hermite_integrates_products_exactly(arm):
    """k nodes per actuator: E[ε_i] = 0, E[ε_i ε_j] = δ_ij s_i², E[ε_1² ε_2²] = s_1² s_2², E[ε_1⁴] = 3 s_1⁴."""
    eps, log_w = arm.noise_nodes("gauss_hermite", 25, 1)
    w, e = torch.exp(log_w[0]), eps[0]
    s = arm.noise_std
    assert abs(float(w.sum()) - 1) < 1e-13
    assert torch.allclose(w @ e, torch.zeros(2, dtype=D), atol=1e-12)
    cov = (e * w[:, None]).T @ e
    assert torch.allclose(cov, torch.diag(s ** 2), rtol=1e-12, atol=1e-10)
    assert abs(float(w @ (e[:, 0] ** 2 * e[:, 1] ** 2)) / float(s[0] ** 2 * s[1] ** 2) - 1) < 1e-12
    assert abs(float(w @ e[:, 0] ** 4) / float(3 * s[0] ** 4) - 1) < 1e-12


def test_tensor_products_and_sizes():
    x, lw = tensor_nodes(*gauss_hermite(3), 2)
    assert x.shape == (9, 2) and abs(float(torch.logsumexp(lw, 0))) < 1e-14
    assert torch.equal(x[1], torch.stack([gauss_hermite(3)[0][0], gauss_hermite(3)[0][1]]))  # last axis fastest
    c, lm = tensor_nodes(*noise_cells(4), 2)
    assert abs(float(torch.logsumexp(lm, 0))) < 1e-14
    assert tensor_size(64, 2, "cells") == 8 and tensor_size(27, 3, "gauss_hermite") == 3
    with pytest.raises(ConfigError, match="must be k\\^2"):
        tensor_size(50, 2, "cells")


def test_cells_redraw_is_exactly_the_passive_noise_in_two_dimensions(arm):
    """Draw cells by their mass, redraw inside: the recovered noise (inverse dynamics) must be
    N(0, diag s²) — mean, variance and the cross moment within 5 standard errors."""
    M, n = 36, 20000
    g = torch.Generator().manual_seed(2)
    x = arm.initial_states(n)
    _, log_mass = arm.noise_nodes("cells", M, 1)
    cells = torch.multinomial(torch.exp(log_mass[0]), n, replacement=True, generator=g)
    nxt = arm.redraw_in_cells(x, cells, M, g)
    qpos = torch.stack([x[:, :arm.nq], nxt[:, :arm.nq]], 1)
    qvel = torch.stack([x[:, arm.nq:], nxt[:, arm.nq:]], 1)
    eps = arm.sim.recover(qpos, qvel)[:, 0] / arm.noise_std            # standardised
    se = 1 / math.sqrt(n)
    assert (eps.mean(0).abs() < 5 * se).all()
    assert ((eps.var(0) - 1).abs() < 5 * math.sqrt(2) * se).all()
    assert abs(float((eps[:, 0] * eps[:, 1]).mean())) < 5 * se


def test_first_exit_charges_the_terminal_cost():
    """A terminal set entered on the first step and a terminal cost of 7: every run's cost is
    q(x0) + KL(x0) + 7 exactly."""
    prob = MuJoCoLMDP(load_mjcf("pendulum"), pendulum_q, sigma0=2.0, dt=0.05,
                      terminal=lambda q, v: v[..., 0].abs() > 0,
                      terminal_cost=lambda q, v: torch.full(q.shape[:-1], 7.0, dtype=D))

    class Passive(torch.nn.Module):           # f = 0: Π = P0, KL = 0
        def log_prob(self, succ):
            return succ.log_base
    traj = sample_candidate_trajectories(prob, Passive(), 5, 10, "fe", "gauss_hermite", 8,
                                         torch.Generator().manual_seed(0))
    runs = per_run_costs(traj, "fe", None)
    assert torch.allclose(runs, prob.q(prob.start) + 7.0, atol=1e-12)


def test_bad_user_functions_are_one_line_errors(tmp_path):
    model = lambda: load_mjcf("arm2")
    with pytest.raises(UserError, match=r"problem.q: must return a tensor of the batch shape"):
        MuJoCoLMDP(model(), lambda q, v: q.sum(), sigma0=1.0)
    with pytest.raises(UserError, match=r"problem.terminal: must return a bool tensor"):
        MuJoCoLMDP(model(), arm_q, sigma0=1.0, terminal=lambda q, v: q[..., 0])
    with pytest.raises(UserError, match=r"problem.q: calling it .* failed: ZeroDivisionError"):
        MuJoCoLMDP(model(), lambda q, v: 1 / 0, sigma0=1.0)
    with pytest.raises(ConfigError, match="problem.sigma0 must be positive"):
        MuJoCoLMDP(model(), arm_q, sigma0=[1.0, 0.0])
    arm = MuJoCoLMDP(model(), arm_q, sigma0=1.0)
    with pytest.raises(ConfigError, match="must be one of"):
        arm.noise_nodes("sobol", 16, 1)


def _run(args, cwd):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_a_user_model_and_state_cost_through_the_cli(tmp_path):
    """problem=mujoco_lmdp with the user's MJCF (the two-actuator arm, copied) and q file trains
    (cells candidates, M = 4²), writes metrics without an optimum, and evaluate.py draws it."""
    import shutil
    from nmdp_torch.problems.mujoco_nmdp import shipped_model_path
    xml = tmp_path / "my_arm.xml"
    shutil.copy(shipped_model_path("arm2"), xml)
    (tmp_path / "costs.py").write_text(
        "import torch\n"
        "def q(qpos, qvel):\n    return 0.1 * (1 - torch.cos(qpos[..., 0] - 1.0)) + 0.01 * (qvel ** 2).sum(-1)\n"
        "def near(qpos, qvel):\n    return (qpos[..., 0] - 1.0).abs() < 0.2\n")
    run = tmp_path / "run"
    r = _run([os.path.join(ROOT, "train.py"), "problem=mujoco_lmdp", f"problem.model={xml}",
              f"problem.q={tmp_path / 'costs.py'}:q", f"problem.terminal={tmp_path / 'costs.py'}:near",
              "problem.sigma0=[1.0,0.5]", "formulation=fe", "algo.iterations=2", "algo.num_trajectories=4",
              "algo.horizon=20", "algo.candidate_scheme=cells", "algo.candidates=16", "algo.eval_rollouts=4",
              "algo.eval_candidates=16", "progress=false", f"hydra.run.dir={run}"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads((run / "metrics.json").read_text())
    assert m["problem"] == "mujoco_lmdp" and m["optimum"] is None and math.isfinite(m["objective"])
    assert m["objective"] > 0 and m["env_steps"] > 0
    r = _run([os.path.join(ROOT, "evaluate.py"), f"checkpoint={run / 'checkpoint.pt'}", "num_rollouts=4",
              f"hydra.run.dir={tmp_path / 'eval'}"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "eval" / "evaluation.png").stat().st_size > 1000


def test_cli_refusals_are_one_line(tmp_path):
    base = [os.path.join(ROOT, "train.py"), "problem=mujoco_lmdp", "problem.model=arm2",
            "problem.q=nmdp_torch.problems.lmdp_tasks:acrobot_q", "algo.iterations=1", f"hydra.run.dir={tmp_path}/r"]
    r = _run(base + ["formulation=fe"], tmp_path)
    assert r.returncode != 0 and "needs a terminal set" in r.stderr
    r = _run(base + ["algo.candidate_scheme=cells", "algo.candidates=10"], tmp_path)
    assert r.returncode != 0 and "must be k^2" in r.stderr
    r = _run(base + ["critic=lstd", "critic.features=rbf"], tmp_path)
    assert r.returncode != 0 and "use critic.features=fourier or critic=td" in r.stderr
    for res in (r,):
        assert "Traceback" not in res.stderr


def test_device_other_than_cpu_is_refused_in_one_line(tmp_path):
    """device= is no longer accepted and ignored: a trainer without a GPU path says so."""
    from nmdp_torch.trainers.base import check_device
    check_device("cpu", "actor_critic")
    with pytest.raises(ConfigError, match="runs on the CPU only"):
        check_device("cuda", "candidate_actor_critic")
    with pytest.raises(ConfigError, match="is not a torch device"):
        check_device("gpu0", "ppo")
    r = _run([os.path.join(ROOT, "train.py"), "device=cuda", "algo.iterations=1", f"hydra.run.dir={tmp_path}/r"],
             tmp_path)
    assert r.returncode != 0 and "device=cuda: algo=actor_critic runs on the CPU only" in r.stderr
    assert "Traceback" not in r.stderr


def test_a_diverged_simulation_is_an_error_not_a_reset():
    """MuJoCo resets a diverged state to qpos0 with a warning: the LMDP step must refuse it loudly."""
    from nmdp_torch.errors import SimulationError
    acro = MuJoCoLMDP(load_mjcf("acrobot"), lambda q, v: q[..., 0] * 0, sigma0=1.0)
    x = torch.tensor([[0.3, 0.2, 0.0, 0.0], [0.3, 0.2, 1e6, -1e6]], dtype=D)
    with pytest.raises(SimulationError, match="integration diverged"):
        acro.step(x, torch.zeros(2, 1, dtype=D))
    ok = acro.step(x[:1], torch.zeros(1, 1, dtype=D))        # a sane state still steps
    assert torch.isfinite(ok).all()


def test_a_diverged_state_before_sane_ones_is_an_error():
    """The rollout's warning counter does not survive the rows stepped after the diverged one
    (measured: the reset came back at rest, counter 0); the reset is recognised by its result.
    A state that is at rest at qpos0 with no command, whose successor is the same, still steps."""
    from nmdp_torch.errors import SimulationError
    acro = MuJoCoLMDP(load_mjcf("acrobot"), lambda q, v: q[..., 0] * 0, sigma0=1.0)
    x = torch.zeros(64, 4, dtype=D)
    x[:, 0] = 0.3
    x[0, 2:] = torch.tensor([1e11, -1e11], dtype=D)
    with pytest.raises(SimulationError, match="integration diverged"):
        acro.step(x, torch.zeros(64, 1, dtype=D))
    rest = acro.step(torch.zeros(3, 4, dtype=D), torch.zeros(3, 1, dtype=D))
    assert torch.equal(rest, torch.zeros(3, 4, dtype=D))


def test_a_diverged_finite_horizon_step_is_an_error_too():
    from nmdp_torch.errors import SimulationError
    from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP
    p = MuJoCoNMDP(load_mjcf("acrobot"), lambda q, v, u: q[..., 0] * 0, horizon=5)
    q, v = torch.tensor([[0.3, 0.2]], dtype=D), torch.tensor([[1e6, -1e6]], dtype=D)
    with pytest.raises(SimulationError, match="integration diverged"):
        p.step(q, v, torch.zeros(1, 1, dtype=D))
