"""LDS trainers: algo=analytic reaches the Riccati optimum and the scalar example's optimum,
masked gains stay above the centralised Riccati bound, the sampled NMDP-REINFORCE trainer
improves, resume repeats an uninterrupted run, and bad problem files are rejected by name."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from scipy import optimize

from nmdp_torch import config
from nmdp_torch.errors import ConfigError, ProblemError
from nmdp_torch.problems.lds import load_lds_file
from nmdp_torch.trainers import build_trainer

torch.set_num_threads(1)
CONF = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")


def make_cfg(*overrides: str):
    config.register()
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose(config_name="train", overrides=["progress=false", *overrides])


def fit(tmp_path, *overrides: str, name: str = "run"):
    trainer = build_trainer(make_cfg(*overrides), str(tmp_path / name))
    return trainer, trainer.fit()


def write_system(path, seed: int = 0, n: int = 4, p: int = 2, T: int = 8, **extra) -> str:
    rng = np.random.default_rng(seed)
    def spd(k, scale=1.0):
        X = rng.standard_normal((k, k))
        return scale * (X @ X.T / k + 0.1 * np.eye(k))
    arrays = dict(A=0.8 * rng.standard_normal((n, n)), B=rng.standard_normal((n, p)), Sigma=spd(p, 0.3),
                  m0=rng.standard_normal(n), S0=spd(n, 0.2), T=np.int64(T), Q=spd(n), R=spd(p, 0.5), QT=spd(n, 2.0))
    arrays.update(extra)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path, **arrays)
    return str(path)


def test_analytic_reaches_riccati(tmp_path):
    """Quadratic cost, no mask, time-varying gains: L-BFGS on the exact cost reaches the
    Riccati cost to relative 1e-8 and the Riccati gains to 1e-4."""
    path = write_system(tmp_path / "sys.npz")
    trainer, metrics = fit(tmp_path, "problem=lds_file", f"problem.path={path}")
    assert metrics["optimum"] is not None and metrics["optimum"] == pytest.approx(trainer.riccati.cost)
    assert metrics["relative_gap"] <= 1e-8
    assert metrics["gain_error_max"] <= 1e-4
    assert metrics["converged"]
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    for key in ("objective", "optimum", "relative_gap", "iterations", "wall_time_s"):
        assert key in saved


def test_masked_gains_have_a_visible_gap_to_riccati(tmp_path):
    """On the strongly coupled, under-actuated ring (the lds_ring defaults), nearest-neighbour
    gains converge, from two different starts, to the same cost, visibly above the centralised
    Riccati bound (that lifting the mask reaches the bound is test_analytic_reaches_riccati)."""
    ring = ["problem=lds_ring", "problem.n=10", "problem.horizon=12"]
    trainer, metrics = fit(tmp_path, *ring)
    assert trainer.problem.p == 5 and metrics["optimum"] is None and metrics["masked"]
    assert metrics["converged"] and metrics["grad_max"] < 1e-4
    assert metrics["gap_to_riccati"] > 0.01
    _, other_start = fit(tmp_path, *ring, "policy.init=-0.3", name="other")
    assert other_start["objective"] == pytest.approx(metrics["objective"], rel=1e-8)


def test_scalar_example_reaches_its_optimum(tmp_path):
    """problem=lds (the paper's scalar example) reaches the minimiser that scipy's BFGS finds
    on an independent closed form of the same cost."""
    trainer, metrics = fit(tmp_path, "problem=lds")
    x0, T, lam = (float(trainer.cfg.problem.x0), int(trainer.cfg.problem.horizon), float(trainer.cfg.problem.lam))

    def cost(theta):
        mT = x0 * np.prod(theta)
        ST = sum(np.prod(theta[t + 1:] ** 2) for t in range(T))
        return 1 - np.exp(-mT ** 2 / (2 * (1 + ST))) / np.sqrt(1 + ST) + lam * np.sum((theta - 1) ** 2)

    ref = optimize.minimize(cost, np.ones(T), method="BFGS", options={"gtol": 1e-11})
    assert metrics["objective"] == pytest.approx(ref.fun, rel=1e-9)
    assert np.allclose(metrics["theta"], ref.x, atol=1e-5)


def test_sampled_nmdp_reinforce_improves(tmp_path):
    """algo=nmdp_reinforce_lds on the scalar example gets within 3 % of the analytic optimum."""
    _, analytic = fit(tmp_path, "problem=lds", name="analytic")
    _, sampled = fit(tmp_path, "problem=lds", "algo=nmdp_reinforce_lds", "algo.iterations=150", name="sampled")
    start = make_cfg("problem=lds")
    initial = build_trainer(start, str(tmp_path / "init")).exact.cost(torch.zeros(10, 1, dtype=torch.float64))
    assert sampled["objective"] < float(initial)
    assert (sampled["objective"] - analytic["objective"]) / analytic["objective"] < 0.03
    assert sampled["samples"] == 150 * 256 * 10


@pytest.mark.parametrize("algo", ["analytic", "nmdp_reinforce_lds"])
def test_resume_repeats_uninterrupted_run(tmp_path, algo):
    common = ["problem=lds_ring", "problem.n=5", "problem.horizon=6", f"algo={algo}", "checkpoint_every=5"]
    if algo == "nmdp_reinforce_lds":
        common.append("algo.num_rollouts=32")
    whole, _ = fit(tmp_path, *common, "algo.iterations=12", name="whole")
    first, _ = fit(tmp_path, *common, "algo.iterations=5", name="first")
    ckpt = torch.load(first.checkpoint_path, weights_only=True)
    second = build_trainer(make_cfg(*common, "algo.iterations=12"), str(tmp_path / "second"))
    second.restore(ckpt)
    second.fit()
    assert second.iteration == whole.iteration
    assert torch.equal(second.policy.values, whole.policy.values)


@pytest.mark.parametrize("change, array", [
    (dict(Sigma=np.array([[1.0, 0.0], [0.0, -0.5]])), "Sigma"),            # not PSD
    (dict(S0=np.triu(np.ones((4, 4)))), "S0"),                              # not symmetric
    (dict(B=np.ones((3, 2))), "B"),                                         # shape mismatch
    (dict(mask=np.ones((4, 4), dtype=bool)), "mask"),                       # wrong mask shape
    (dict(QT=None), "QT"),                                                  # incomplete quadratic cost
    (dict(W=np.eye(4)), "W"),                                               # both cost kinds
    (dict(T=np.int64(0)), "T"),
    (dict(A=np.full((4, 4), np.nan)), "A"),
])
def test_bad_problem_file_names_the_array(tmp_path, change, array):
    path = write_system(tmp_path / "bad.npz", **change)
    with pytest.raises(ProblemError) as err:
        load_lds_file(path)
    assert err.value.array == array
    assert "\n" not in str(err.value)


def test_gaussian_cost_file_with_mask_loads(tmp_path):
    path = write_system(tmp_path / "w.npz", Q=None, R=None, QT=None, W=np.eye(4),
                        mask=np.array([[1, 1, 0, 0], [0, 0, 1, 1]]))
    problem = load_lds_file(path)
    assert problem.quadratic_costs() is None and problem.gain_pattern().nnz == 4


def test_riccati_init(tmp_path):
    """policy.riccati_init starts from the centralised gains (truncated to the mask)."""
    ring = ["problem=lds_ring", "problem.n=6", "problem.horizon=8", "policy.riccati_init=true"]
    free = build_trainer(make_cfg(*ring, "policy.masked=false"), str(tmp_path / "free"))
    assert float(free.exact.cost(free.policy.values.detach())) == pytest.approx(free.optimum, rel=1e-12)
    masked, metrics = fit(tmp_path, *ring, name="masked")
    start = build_trainer(make_cfg(*ring), str(tmp_path / "start"))
    assert torch.equal(start.policy.values, start.policy.pattern.values(start.riccati.K))
    assert metrics["objective"] < float(start.exact.cost(start.policy.values.detach()))
    with pytest.raises(ConfigError):
        build_trainer(make_cfg("problem=lds", "policy.riccati_init=true"), str(tmp_path / "scalar"))


def test_shared_gains(tmp_path):
    """One K for all t: optimum is null, the cost stays above Riccati, the gradient vanishes."""
    trainer, metrics = fit(tmp_path, "problem=lds_ring", "problem.n=6", "problem.horizon=8", "policy.shared=true",
                           "policy.masked=false")
    assert trainer.policy.values.shape == (1, trainer.problem.p * trainer.problem.n)
    assert metrics["shared_gains"] and metrics["optimum"] is None and metrics["relative_gap"] is None
    assert metrics["gap_to_riccati"] > 0 and metrics["grad_max"] < 1e-5
