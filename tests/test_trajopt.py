"""The independent trajectory-optimisation references of the MuJoCo tasks (nmdp_torch.exact.trajopt)."""

import json
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from nmdp_torch import config
from nmdp_torch.exact.trajopt import (distinct_optima, ilqr, load_reference, optimise, reference_path,
                                      shooting_gradient)
from nmdp_torch.problems.mujoco_nmdp import build_mujoco_problem

torch.set_num_threads(1)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
config.register()


def task(name, *overrides):
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        cfg = compose("train", overrides=[f"problem={name}", *overrides])
    return build_mujoco_problem(cfg.problem)


@pytest.mark.parametrize("name,actuator", [("cartpole", "linear"), ("arm2", "linear"), ("acrobot", "tanh")])
def test_adjoint_gradient_matches_finite_differences(name, actuator):
    p = task(name, "problem.horizon=15", f"problem.actuator={actuator}")
    c = np.random.default_rng(0).uniform(-3, 3, (15, p.m))
    S, g = shooting_gradient(p, c)
    assert S == pytest.approx(float(p.open_loop_cost(torch.tensor(c).unsqueeze(0))[0]), abs=1e-12)
    for t, j in [(0, 0), (7, p.m - 1), (14, 0)]:
        e = np.zeros_like(c)
        e[t, j] = 1e-6
        fd = (shooting_gradient(p, c + e)[0] - shooting_gradient(p, c - e)[0]) / 2e-6
        assert g[t, j] == pytest.approx(fd, rel=1e-5, abs=1e-8)


def test_ilqr_and_multistart_on_a_short_horizon():
    p = task("cartpole", "problem.horizon=25")
    S0 = float(p.open_loop_cost(torch.zeros(1, 25, 1, dtype=torch.float64))[0])
    S, c, _ = ilqr(p, np.full((25, 1), 1.0), iterations=60)
    assert S < S0 and np.abs(c).max() <= 10
    assert S == pytest.approx(float(p.open_loop_cost(torch.tensor(c).unsqueeze(0))[0]), abs=1e-10)
    ref = optimise(p, starts=3, maxiter=40, polish=1)
    assert ref["J_star"] == pytest.approx(ref["J_optimiser"], abs=1e-9)    # replayed through mj_step
    assert ref["J_star"] <= min(ref["start_costs"]) + 1e-12 and 1 <= ref["distinct_optima"] <= 3
    assert distinct_optima([1.0, 1.0000001, 2.0, 2.5]) == 3


@pytest.mark.parametrize("name", ["cartpole", "acrobot", "arm2"])
def test_shipped_reference_replays_to_its_cost(name):
    """The cached best sequence of the default task replays through mj_step to J*, stays in the
    command box, is first-order optimal there, and the default config finds the cache."""
    p = task(name)
    ref = load_reference(p)
    assert ref is not None, f"run python -m nmdp_torch.exact.trajopt {name}"
    c = torch.tensor(ref["controls"], dtype=torch.float64)
    assert c.shape == (p.horizon, p.m)
    assert (c >= p.ctrl_low - 1e-12).all() and (c <= p.ctrl_high + 1e-12).all()
    assert float(p.open_loop_cost(c.unsqueeze(0))[0]) == pytest.approx(ref["J_star"], abs=1e-9)
    assert ref["starts"] >= 8 and ref["distinct_optima"] >= 1
    assert ref["projected_gradient"] < 0.05               # first-order optimal, to the polish reached
    assert load_reference(task(name, "problem.horizon=20")) is None        # other settings: not this cache
    with open(reference_path(name)) as f:
        assert json.load(f)["settings"]["model"] == name


def test_mujoco_tasks_benchmark_quick_smoke(tmp_path):
    import subprocess
    import sys
    out = tmp_path / "mt"
    r = subprocess.run([sys.executable, "benchmarks/mujoco_tasks.py", "--quick", "--tasks", "cartpole",
                        "--algos", "gauss_newton", "ppo", "--workers", "1", "--name", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    res = json.loads((tmp_path / "mt.json").read_text())
    assert {row["algo"] for row in res["rows"]} == {"gauss_newton", "ppo"} and res["versus_ppo"]
    assert res["rows"][0]["reference"] is None            # horizon 20: not the cached settings
    assert (tmp_path / "mt.png").exists()


def test_rk4_model_with_limits_gets_its_derivatives_and_an_optimum(tmp_path):
    """mjd_transitionFD refuses RK4: trajopt's own central differences take over (the adjoint
    gradient they give matches finite differences of the replayed cost), and iLQR improves."""
    from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf
    from test_mujoco_verified_recovery import RK4_CARTPOLE
    path = tmp_path / "rk4.xml"
    path.write_text(RK4_CARTPOLE)
    cost = lambda q, v, u: 10 * (1 - torch.cos(q[..., 1])) + q[..., 0] ** 2 + 0.01 * u[..., 0] ** 2
    p = MuJoCoNMDP(load_mjcf(str(path)), cost, horizon=20, sigma=0.3, init_qpos=[0.0, 0.4])
    c = np.random.default_rng(1).uniform(-1, 1, (20, 1))
    S, g = shooting_gradient(p, c)
    for t in (0, 9, 19):
        e = np.zeros_like(c)
        e[t, 0] = 1e-6
        fd = (shooting_gradient(p, c + e)[0] - shooting_gradient(p, c - e)[0]) / 2e-6
        assert g[t, 0] == pytest.approx(fd, rel=1e-4, abs=1e-7)
    S0 = float(p.open_loop_cost(torch.zeros(1, 20, 1, dtype=torch.float64))[0])
    S1, c1, _ = ilqr(p, np.full((20, 1), 0.5), iterations=30)
    assert S1 < S0 and S1 == pytest.approx(float(p.open_loop_cost(torch.tensor(c1).unsqueeze(0))[0]), abs=1e-10)
